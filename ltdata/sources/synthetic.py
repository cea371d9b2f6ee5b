"""Synthetic raw episodes with ground truth: a rendered marker follows a known effector path.

Used by `ltdata demo`, the tests and the benchmarks. The commanded target follows random
waypoints (with still spells); the measured effector tracks it with a lag. Frames are captured on
a perfect camera clock, some are dropped, and each is received ``latency + jitter`` later. The
truth (capture times, latency, the continuous path) lands in ``truth.npz`` beside the manifest,
where ingest never looks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..workspace import TARGET_X as WORKSPACE_X
from ..workspace import TARGET_Y as WORKSPACE_Y
from .raw import RawEpisodeWriter

TRACKING_LAG_S = 0.06


@dataclass(frozen=True)
class SyntheticSpec:
    episode_id: str
    duration_s: float = 10.0
    fps: float = 30.0
    width: int = 320
    height: int = 180
    robot_hz: float = 100.0
    latency_s: float = 0.08
    jitter_s: float = 0.005
    drop_rate: float = 0.02
    still_share: float = 0.2
    seed: int = 0
    bit_rate: int | None = None  # fixed bitrate (bits/s); None = CRF 23
    epoch_ns: int = 1_700_000_000_000_000_000
    robot_id: str = "synthetic-arm"
    camera_start_delay_s: float = 0.3
    camera_dropouts: tuple[tuple[float, float], ...] = ()  # (start, end) s: the camera delivers nothing


@dataclass
class Truth:
    latency_s: float
    capture_ns: np.ndarray  # true capture time of every frame in the video (drops removed)
    robot_ns: np.ndarray
    waypoint_t: np.ndarray  # seconds from epoch_ns
    waypoints: np.ndarray  # (n, 2)
    epoch_ns: int

    def target_at(self, t_ns: np.ndarray) -> np.ndarray:
        return _path(self.waypoint_t, self.waypoints, (np.asarray(t_ns) - self.epoch_ns) / 1e9)

    def effector_at(self, t_ns: np.ndarray) -> np.ndarray:
        return self.target_at(np.asarray(t_ns) - int(TRACKING_LAG_S * 1e9))

    def save(self, path: Path) -> None:
        np.savez(path, latency_s=self.latency_s, capture_ns=self.capture_ns, robot_ns=self.robot_ns,
                 waypoint_t=self.waypoint_t, waypoints=self.waypoints, epoch_ns=self.epoch_ns)

    @classmethod
    def load(cls, path: Path) -> Truth:
        d = np.load(path)
        return cls(float(d["latency_s"]), d["capture_ns"], d["robot_ns"], d["waypoint_t"], d["waypoints"],
                   int(d["epoch_ns"]))


def _path(wt: np.ndarray, wp: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Smooth (cosine-eased) moves between waypoints; position at times t (seconds)."""
    t = np.clip(t, wt[0], wt[-1])
    i = np.clip(np.searchsorted(wt, t, side="right") - 1, 0, wt.size - 2)
    u = (t - wt[i]) / (wt[i + 1] - wt[i])
    s = (0.5 - 0.5 * np.cos(np.pi * u))[..., None]
    return wp[i] + s * (wp[i + 1] - wp[i])


def _waypoints(rng: np.random.Generator, duration_s: float, still_share: float) -> tuple[np.ndarray, np.ndarray]:
    times, points = [-1.0], [[0.35, 0.0]]
    t = -1.0
    while t < duration_s + 2.0:
        t += float(rng.uniform(0.8, 2.5))
        if rng.random() < still_share:
            points.append(points[-1])
        else:  # pushes of up to ~0.2 m: peak speeds of a teleoperated arm (~0.1-0.4 m/s)
            step = rng.uniform(-0.2, 0.2, 2)
            low, high = [WORKSPACE_X[0], WORKSPACE_Y[0]], [WORKSPACE_X[1], WORKSPACE_Y[1]]
            points.append(np.clip(np.asarray(points[-1]) + step, low, high).tolist())
        times.append(t)
    return np.asarray(times), np.asarray(points, dtype=np.float64)


def _background(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A static textured board (soft blobs), so only the marker moves."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.full((height, width, 3), (90, 110, 95), np.float32)
    for _ in range(12):
        cx, cy, r = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(0.05, 0.2) * width
        colour = rng.uniform(-40, 40, 3)
        img += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))[..., None] * colour
    return np.clip(img, 0, 255).astype(np.uint8)


def xy_to_pixel(xy: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """Top-down view: image up = -x, image left = -y (Language-Table camera convention)."""
    mx, my = 0.08 * width, 0.12 * height  # the board sits inside the view with a margin
    u = mx + (xy[1] - WORKSPACE_Y[0]) / (WORKSPACE_Y[1] - WORKSPACE_Y[0]) * (width - 1 - 2 * mx)
    v = my + (xy[0] - WORKSPACE_X[0]) / (WORKSPACE_X[1] - WORKSPACE_X[0]) * (height - 1 - 2 * my)
    return u, v


def render_marker(background: np.ndarray, xy: np.ndarray) -> np.ndarray:
    h, w = background.shape[:2]
    img = background.copy()
    u, v = xy_to_pixel(xy, w, h)
    r = max(4.0, 0.03 * w)
    x0, x1 = int(max(0, u - r - 1)), int(min(w, u + r + 2))
    y0, y1 = int(max(0, v - r - 1)), int(min(h, v + r + 2))
    if x1 > x0 and y1 > y0:
        yy, xx = np.mgrid[y0:y1, x0:x1]
        # anti-aliased edge (about one pixel wide), like a real lens
        alpha = np.clip(r + 0.5 - np.sqrt((xx - u) ** 2 + (yy - v) ** 2), 0.0, 1.0)[..., None]
        patch = img[y0:y1, x0:x1].astype(np.float32)
        img[y0:y1, x0:x1] = (patch * (1 - alpha) + np.float32([240, 240, 60]) * alpha).astype(np.uint8)
    return img


def write_synthetic_episode(raw_dir: str | Path, spec: SyntheticSpec) -> Truth:
    rng = np.random.default_rng(spec.seed)
    wt, wp = _waypoints(rng, spec.duration_s, spec.still_share)
    epoch = spec.epoch_ns + int(rng.integers(0, 10**9))
    # Robot log: 100 Hz with sub-ms scheduling jitter.
    n_robot = int(spec.duration_s * spec.robot_hz) + 1
    robot_ns = epoch + (np.arange(n_robot) * (1e9 / spec.robot_hz) + rng.normal(0, 2e5, n_robot)).astype(np.int64)
    robot_ns = np.maximum.accumulate(robot_ns)
    robot_ns[1:] = np.maximum(robot_ns[1:], robot_ns[:-1] + 1)
    truth_path = lambda t_ns: _path(wt, wp, (t_ns - epoch) / 1e9)  # noqa: E731
    target = truth_path(robot_ns)
    effector = truth_path(robot_ns - int(TRACKING_LAG_S * 1e9))
    # Camera: perfect clock from a start delay, drops, receive = capture + latency + jitter.
    start = epoch + int(spec.camera_start_delay_s * 1e9)
    n_slots = int((spec.duration_s - spec.camera_start_delay_s) * spec.fps)
    capture_all = start + np.rint(np.arange(n_slots) * (1e9 / spec.fps)).astype(np.int64)
    keep = rng.random(n_slots) >= spec.drop_rate
    for lo, hi in spec.camera_dropouts:
        t_rel = (capture_all - epoch) / 1e9
        keep &= ~((t_rel >= lo) & (t_rel < hi))
    keep[0] = keep[-1] = True
    capture = capture_all[keep]
    jitter = np.rint(rng.normal(0, spec.jitter_s * 1e9, capture.size)).astype(np.int64)
    receive = capture + int(spec.latency_s * 1e9) + jitter
    receive = np.maximum.accumulate(receive)
    receive[1:] = np.maximum(receive[1:], receive[:-1] + 1)

    bg = _background(spec.width, spec.height, rng)
    with RawEpisodeWriter(raw_dir, spec.episode_id, robot_id=spec.robot_id, operator="synthetic",
                          prompts=["follow the waypoints"],
                          extra={"generator": "ltdata.sources.synthetic", "seed": spec.seed}) as writer:
        for i in range(n_robot):
            writer.add_robot_sample(int(robot_ns[i]), effector[i], target[i], joint_1=float(np.sin(i / 50.0)))
        cam = writer.add_camera("main", spec.width, spec.height, spec.fps, primary=True, bit_rate=spec.bit_rate,
                                crf=None if spec.bit_rate else 23)
        frame_xy = truth_path(capture - int(TRACKING_LAG_S * 1e9))
        for j in range(capture.size):
            cam.add_frame(render_marker(bg, frame_xy[j]), int(receive[j]))
    truth = Truth(spec.latency_s, capture, robot_ns, wt, wp, epoch)
    truth.save(Path(raw_dir) / spec.episode_id / "truth.npz")
    return truth


def generate_corpus(raw_dir: str | Path, n: int, *, seed: int = 0, latency_range: tuple[float, float] = (0.08, 0.08),
                    **kw) -> list[Truth]:
    """`n` episodes named ep0000.. with latencies drawn uniformly from `latency_range`."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        lat = float(rng.uniform(*latency_range))
        spec = SyntheticSpec(episode_id=f"ep{i:04d}", latency_s=lat, seed=seed * 1000 + i, **kw)
        out.append(write_synthetic_episode(raw_dir, spec))
    return out
