"""The pipelines tests run with (no network, small frames)."""

from __future__ import annotations

from ltdata.config import Pipeline, apply_overrides, load_pipeline


def small_pipeline(**overrides) -> Pipeline:
    """The real pipeline at the synthetic corpus' 320x180 camera size."""
    base = {"camera.width": 320, "camera.height": 180}
    base.update(overrides)
    return apply_overrides(load_pipeline("language_table_real"), base)

