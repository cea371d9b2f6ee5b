"""The stages, one module each (the CLI commands): `ingest` (raw episodes -> store; with its reading,
latency and table modules `ingest_read`, `ingest_latency`, `ingest_tables`), `import_rlds` (``ingest
--from rlds``), `relabel_join` (labels -> segments; `relabel_map`, `relabel_segments`) and `publish`.
Each stage takes a `Pipeline`, reports through one `ltdata.progress.Progress` callback, asks the
`Store` for every path, and writes its rejects under its `ltdata.schema.Stage` name. The stage
functions share their module's name, so import them from it (``from ltdata.stages.ingest import
ingest``) or take them from the top level (``ltdata.ingest``)."""

__all__ = ["import_rlds", "ingest", "publish", "relabel_join"]  # the stage modules
