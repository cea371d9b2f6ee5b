"""Dataset formats (the layer below the stages): `plan` (the data the publish stage hands a format),
`base` (the `Format` protocol), one package per format (`lerobot`, `rlds`), and `registry` (FORMATS).
Formats import `store`, `config`, `schema`, `executor`; never a stage. A new format: a package beside
`lerobot/` and `rlds/` whose format class meets `base.Format`, and one line in `registry.py`."""

__all__ = ["base", "lerobot", "plan", "registry", "rlds"]  # the submodules (import them by name)
