"""`ltdata annotate` and `ltdata view`: the event-selectable relabeling interface and a dataset viewer.

One local web app (starlette behind ``ltdata/web``'s guard) over a store or a LeRobot dataset:
``labellog`` keeps every annotator's labels (append-only log per episode + the native label file
relabel-join reads), ``video`` serves any frame of an episode as JPEG (keyframe-dense proxy and a
decoded-GOP cache), ``catalog`` reads episodes, steps and sync decisions, ``app`` is the HTTP API
and ``static/`` the page (plain HTML/JS/CSS, no build step, nothing fetched from elsewhere).
"""

from .._lazy import lazy_exports

_EXPORTS = {"Session": ".app", "annotate_session": ".app", "view_session": ".app", "build_app": ".app",
            "serve": ".app", "Label": ".labellog", "LabelLog": ".labellog", "FrameReader": ".video"}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
