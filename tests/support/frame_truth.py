"""A frame choice scored against the truth (issue 13): per tick, the latest frame truly captured at or
before it; one frame off is allowed only across a boundary within 2 ms of the tick.

The boundary between frames k-1 and k is frame k's capture, so a pick one *later* than the truth is
excused only when the next capture is within 2 ms after the tick, and one *earlier* only when the true
frame's own capture is within 2 ms before it. (Counting a capture within 2 ms on either side excused
a pick one late when the tick sat just after the true frame's capture: across no boundary near it.)
Frame numbers are those of the recorded video: a dropped frame is never a candidate.
"""

from __future__ import annotations

import numpy as np

NEAR_NS = 2_000_000


def true_frames(capture_ns: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """Index of the latest frame truly captured at or before each tick (-1: none yet)."""
    return np.searchsorted(capture_ns, ticks, side="right") - 1


def frame_ok(capture_ns: np.ndarray, ticks: np.ndarray, picked: np.ndarray,
             boundary_ns: np.ndarray | None = None) -> np.ndarray:
    """Per tick: the pick is the true frame, or one off across a boundary within `NEAR_NS` of the tick.
    `boundary_ns`: where each frame's capture boundary is judged (default: its true capture)."""
    truth = true_frames(capture_ns, ticks)
    bound = capture_ns if boundary_ns is None else boundary_ns
    later = np.clip(np.maximum(picked, truth), 0, bound.size - 1)  # the frame whose capture lies between
    return (picked == truth) | ((np.abs(picked - truth) == 1) & (np.abs(bound[later] - ticks) < NEAR_NS))


def schedule(capture_ns: np.ndarray, slot: np.ndarray) -> np.ndarray:
    """The camera's own jitter-free schedule: the least-squares line of true capture time against slot
    (what a frame clock can know; the capture jitter about it cannot be seen in receive times)."""
    s = slot.astype(np.float64)
    b, a = np.polyfit(s, (capture_ns - capture_ns[0]).astype(np.float64), 1)
    return capture_ns[0] + np.rint(a + b * s).astype(np.int64)
