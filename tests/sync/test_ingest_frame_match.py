"""The frame-match rule the ingest benchmark and the sync tests score against (tests/support/frame_truth.py):
one frame off is excused only across the capture boundary that lies between the two frames."""

from __future__ import annotations

import numpy as np

from tests.support.frame_truth import frame_ok, schedule, true_frames

MS = 1_000_000
CAP = np.array([0, 33, 66, 100]) * MS  # four recorded frames


def test_one_off_only_across_the_boundary_near_the_tick():
    ticks = np.array([34, 34, 34, 65, 65, 65]) * MS
    picked = np.array([1, 0, 2, 1, 2, 0])
    np.testing.assert_array_equal(true_frames(CAP, ticks), [1, 1, 1, 1, 1, 1])
    # 1 ms after frame 1's capture: frame 0 is excused (its boundary is 1 ms away), frame 2 is not (32 ms);
    # 1 ms before frame 2's capture: frame 2 is excused, frame 0 is not. A capture within 2 ms on the
    # wrong side used to excuse both.
    np.testing.assert_array_equal(frame_ok(CAP, ticks, picked), [True, True, False, True, True, False])


def test_never_two_off_and_never_beyond_two_ms():
    ticks = np.array([34, 36, 67]) * MS
    np.testing.assert_array_equal(frame_ok(CAP, ticks, np.array([3, 0, 1])), [False, False, True])


def test_a_dropped_frame_is_no_candidate():
    recorded = np.array([0, 33, 100]) * MS  # the frame of 66 ms was dropped
    ticks = np.array([67, 99]) * MS
    np.testing.assert_array_equal(true_frames(recorded, ticks), [1, 1])
    np.testing.assert_array_equal(frame_ok(recorded, ticks, np.array([2, 2])), [False, True])


def test_capture_jitter_is_judged_at_the_schedule_only_when_asked():
    slot = np.arange(0, 300)
    slot = slot[slot % 7 != 3]  # drops leave holes in the slots
    nominal = 5 * MS + slot * 33_333_333
    jitter = np.random.default_rng(1).normal(0, MS, slot.size).astype(np.int64)
    jitter[100] = int(2.6 * MS)  # one frame captured 2.6 ms late
    cap = nominal + jitter
    sched = schedule(cap, slot)
    assert np.max(np.abs(sched - nominal)) < 0.3 * MS
    tick = np.array([nominal[100] + MS // 2])  # 0.5 ms after frame 100 was due, 2.1 ms before it came
    assert true_frames(cap, tick)[0] == 99
    assert not frame_ok(cap, tick, np.array([100]))[0]
    assert frame_ok(cap, tick, np.array([100]), sched)[0]
