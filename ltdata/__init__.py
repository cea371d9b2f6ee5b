"""ltdata: raw robot teleoperation logs -> language-conditioned training data.

Stages: ingest -> relabel-join -> publish (LeRobot / RLDS) -> train / eval / run.
"""

__version__ = "0.2.0"


def __getattr__(name: str):
    """`ltdata.load` imported lazily (keeps `import ltdata` light); the module itself is callable."""
    if name == "load":
        import importlib

        return importlib.import_module(".load", __name__)
    raise AttributeError(f"module 'ltdata' has no attribute {name!r}")
