"""Recording a session as raw collect episodes (the data engine), through `RawEpisodeWriter`.

Per robot, one episode: a ~100 Hz sampler logs measured and commanded positions with host times,
every camera frame is encoded with its host receive time (and the camera's hardware time when it
has one), and the manifest carries the operator, the prompts shown and the instruction timeline.
The camera only enqueues frames; an encoder thread writes them, so recording never delays capture
or control. A full queue drops a frame and says so (the count lands in the manifest and the log).
`ltdata ingest` reads the result unchanged.
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Any

from ..sources.raw import RawEpisodeWriter
from .cameras import Frame
from .runner import RobotRunner
from .timebase import now_ns, sleep_until, to_host_ns

POLL_HZ = 200.0  # twice the arms' ~100 Hz state reports; each report is logged once (by its time)
QUEUE_FRAMES = 120  # four seconds at 30 Hz


class Recorder:
    def __init__(self, raw_dir: Path, runner: RobotRunner, episode_id: str, *, operator: str = "",
                 prompts: list[str] | None = None, extra: dict[str, Any] | None = None):
        self.runner = runner
        self.episode_id = episode_id
        cam = runner.camera
        self.writer = RawEpisodeWriter(raw_dir, episode_id, robot_id=runner.name, operator=operator,
                                       prompts=prompts, time_unit="ns", extra=extra)
        self.size = (cam.height, cam.width)
        self.video = self.writer.add_camera("main", cam.width, cam.height, cam.fps, primary=True)
        self._frames: queue.Queue[Frame | None] = queue.Queue(QUEUE_FRAMES)
        self.dropped_frames = 0
        self.frames_written = 0
        self.samples = 0
        self.capture_ns: list[int] = []  # the capture stamp of every written frame (for checks)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._sample_loop, name=f"rec-state-{runner.name}", daemon=True),
                         threading.Thread(target=self._encode_loop, name=f"rec-video-{runner.name}", daemon=True)]

    def _on_frame(self, frame: Frame) -> None:
        try:
            self._frames.put_nowait(frame)
        except queue.Full:
            self.dropped_frames += 1
            if self.dropped_frames in (1, 10) or self.dropped_frames % 100 == 0:
                self.runner.events.add(self.runner.name, "recorder", f"video encoder behind: {self.dropped_frames} "
                                       "frame(s) dropped from the recording")

    def start(self) -> None:
        for t in self._threads:
            t.start()
        self.runner.camera.subscribe(self._on_frame)

    def _sample_loop(self) -> None:
        period = round(1e9 / POLL_HZ)
        due = now_ns()
        last_t = None
        while not self._stop.is_set():
            s = self.runner.arm.state()
            if s.time_ns != last_t:  # a new state report (the sim's arrive at ~100 Hz too)
                last_t = s.time_ns
                command = self.runner.target
                self.writer.add_robot_sample(to_host_ns(s.time_ns), s.effector, s.target, command_x=float(command[0]),
                                             command_y=float(command[1]), error_code=float(s.error_code))
                self.samples += 1
            due += period
            if due < now_ns():
                due = now_ns() + period
            sleep_until(due)

    def _encode_loop(self) -> None:
        hardware = None
        while True:
            frame = self._frames.get()
            if frame is None:
                return
            if hardware is None:
                hardware = frame.hardware_ns is not None  # a camera gives hardware times always or never
            if frame.rgb.shape[:2] != self.size:
                self.dropped_frames += 1
                self.runner.events.add(self.runner.name, "recorder", f"frame {frame.index} is {frame.rgb.shape[:2]}, "
                                       f"the recording {self.size}: dropped")
                continue
            self.video.add_frame(frame.rgb, to_host_ns(frame.receive_ns), frame.hardware_ns if hardware else None)
            self.capture_ns.append(frame.capture_ns)
            self.frames_written += 1

    def close(self, extra: dict[str, Any] | None = None) -> Path:
        """Stop, drain the frame queue and write the episode atomically."""
        self.runner.camera.unsubscribe(self._on_frame)
        self._stop.set()
        self._threads[0].join(timeout=2.0)
        self._frames.put(None)
        self._threads[1].join()
        meta = self.writer.meta["extra"]
        meta.update(extra or {})
        meta["dropped_frames"] = self.dropped_frames
        return self.writer.close()

    def abort(self) -> None:
        self.runner.camera.unsubscribe(self._on_frame)
        self._stop.set()
        self._frames.put(None)
        self.writer.abort()


def session_extra(runner: RobotRunner, timeline: list, policy: str, session_id: str) -> dict[str, Any]:
    """What a recorded episode's manifest `extra` says about the session it came from."""
    mine = [e.to_dict() for e in timeline if runner.name in e.robots]
    st = runner.stats
    return {
        "session": session_id, "policy": policy, "control_rate_hz": runner.policy.control_rate_hz,
        "camera_latency_s": runner.camera.latency_ns / 1e9, "dry_run": runner.safety.dry_run,
        "max_speed_m_s": runner.safety.max_speed_m_s, "max_step_m": runner.max_step_m, "instruction_timeline": mine,
        "counts": {"ticks": st.ticks, "actions": st.actions_sent, "watchdog": st.watchdog_fires,
                   "slow_steps": st.slow_steps, "stale_frames": st.stale_frames, "clamped": st.clamped,
                   "step_limited": st.step_limited},
    }
