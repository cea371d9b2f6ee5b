"""ltdata: raw robot teleoperation logs -> language-conditioned training data.

Stages: ingest -> relabel-join -> publish (LeRobot / RLDS) -> train / eval / run. The names below are
the library's public surface; each is imported on first use (``import ltdata`` stays light).
``ltdata.load(path)`` opens a store or a LeRobot v3.0 dataset (the module itself is callable).
"""

from ._lazy import lazy_exports

__version__ = "0.2.0"

_EXPORTS = {
    "Store": ".store", "StoreInfo": ".store",
    "Pipeline": ".config", "load_pipeline": ".config", "apply_overrides": ".config", "Override": ".config",
    "ingest": ".stages.ingest", "relabel_join": ".stages.relabel_join", "publish": ".stages.publish",
    "Reject": ".schema", "Reason": ".schema", "Stage": ".schema",
    "ProgressEvent": ".progress",
    "to_ray_dataset": ".load_ray",
    "LtdataError": ".errors", "UsageError": ".errors", "InputError": ".errors", "OutputError": ".errors",
    "RejectError": ".errors", "StrictError": ".errors",
}
__all__ = ["__version__", "load", *sorted(_EXPORTS)]
_getattr, __dir__ = lazy_exports(__name__, _EXPORTS)


def __getattr__(name: str):
    """`ltdata.load` is a module (callable); the other public names come from `_EXPORTS`."""
    if name == "load":
        import importlib

        return importlib.import_module(".load", __name__)
    return _getattr(name)
