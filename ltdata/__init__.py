"""ltdata: raw robot teleoperation logs -> language-conditioned training data.

Stages: ingest -> relabel-join -> publish (LeRobot / RLDS) -> train / eval / run.
"""

__version__ = "0.1.0"
