"""Hindsight labels: reading label files (native CSV/JSONL/Parquet, Label Studio exports) into one
raw-label table, cleaning instruction text, the primary camera's timeline index, Label Studio tasks."""

from .._lazy import lazy_exports

_EXPORTS = {
    "LABEL_INPUT_SCHEMA": ".input", "LabelFile": ".input",
    "read_label_file": ".readers", "read_export": ".label_studio", "export_tasks": ".label_studio",
    "clean_text": ".text", "cleaning_spec": ".text",
    "Timelines": ".timeline", "load_index": ".timeline",
    "generate_labels": ".synthetic", "write_labels": ".synthetic",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
