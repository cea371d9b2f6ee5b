"""`ltdata annotate` and `ltdata view`: the event-selectable relabeling interface and a dataset viewer.

One local web app (starlette behind ``ltdata/web``'s guard) over a store or a LeRobot dataset:
``labellog`` keeps every annotator's labels (append-only log per episode + the native label file
relabel-join reads), ``video`` serves any frame of an episode as JPEG (keyframe-dense proxy and a
decoded-GOP cache), ``catalog`` reads episodes, steps and sync decisions, ``app`` is the HTTP API
and ``static/`` the page (plain HTML/JS/CSS, no build step, nothing fetched from elsewhere).
"""
