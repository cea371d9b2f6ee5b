"""The `ltdata` command-line app (installed as the `ltdata_cli` package)."""
