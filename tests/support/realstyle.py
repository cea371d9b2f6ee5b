"""Raw episodes as an independent recorder writes them: what real logs have, with the truth beside them.

Written with PyAV, pyarrow and json directly (never ltdata's raw writer or its synthetic generator), so
ingest is tried on files it did not make:

- robot log at ~100 Hz under other column names (``stamp_ns``, ``ee_x``, ``ee_y``, ``cmd_x``, ``cmd_y``,
  joints, gripper); the commanded target comes from a teleop device polled at 50 Hz (held in between),
  the arm follows it with a first-order lag (time constant ``lag_tau_s``), and the measured effector
  carries Gaussian sensor noise (``sensor_noise_m`` per axis and row);
- still spells of 1-4 s between moves of a few seconds;
- a camera whose clock runs a few ppm off the host's, capture jitter (~1 ms), dropped frames,
  receive = capture + latency + receive jitter (~5 ms);
- camera and robot streams that start and stop up to +-1 s apart (they overlap only partly);
- H.264 from libx264 with its default B-frames (edit list, composition offsets), the moov atom at the
  end or (``faststart``) at the front;
- a frame-time table with its own column name (``receive_time_ns``), or none: then the video's PTS
  carry the timing (camera clock) and the manifest gives the first frame's receive time.

``truth.npz`` beside the manifest holds what ingest must find: the latency, each video frame's true
capture time and camera slot. `PIPELINE_OVERRIDES` maps the recorder's names for ``apply_overrides``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

EPOCH_NS = 1_712_000_000_000_000_000
WORKSPACE_X = (0.15, 0.6)
WORKSPACE_Y = (-0.3, 0.3)
RECEIVE_COLUMN = "receive_time_ns"
PIPELINE_OVERRIDES = {
    "robot_log.columns": {"time": "stamp_ns", "effector_x": "ee_x", "effector_y": "ee_y", "target_x": "cmd_x",
                          "target_y": "cmd_y"},
    "robot_log.time_unit": "ns",
    "camera.frame_times.columns": {"receive_time": RECEIVE_COLUMN},
    "camera.time_unit": "ns",
}
_SIM_HZ = 1000  # the arm's motion is integrated at 1 kHz
_TELEOP_HZ = 50


@dataclass(frozen=True)
class RealStyleSpec:
    episode_id: str
    duration_s: float = 60.0  # of the robot log
    seed: int = 0
    robot_id: str = "arm-a"
    latency_s: float = 0.08
    fps: float = 30.0
    width: int = 640
    height: int = 360
    robot_hz: float = 100.0
    lag_tau_s: float = 0.05
    sensor_noise_m: float = 0.0002
    capture_jitter_s: float = 0.001
    receive_jitter_s: float = 0.005
    drop_rate: float = 0.02
    clock_ppm: float = 40.0  # camera clock rate error bound (drawn in +-clock_ppm)
    overlap_s: float = 1.0  # camera start and end drawn in +-overlap_s of the robot log's
    faststart: bool = False
    frame_table: bool = True  # False: timing from the PTS + the manifest's start_time


@dataclass
class RealStyleTruth:
    latency_s: float
    capture_ns: np.ndarray  # true capture time of each frame in the video
    slot: np.ndarray  # camera frame number of each frame in the video (drops leave holes)
    lag_tau_s: float

    @classmethod
    def load(cls, episode_dir: Path) -> RealStyleTruth:
        d = np.load(episode_dir / "truth.npz")
        return cls(float(d["latency_s"]), d["capture_ns"], d["slot"], float(d["lag_tau_s"]))


def _teleop_target(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """Commanded xy at times t (s): moves of smoothly turning velocity between still spells of 1-4 s."""
    vel = np.zeros((t.size, 2))
    now = float(rng.uniform(0.2, 1.5))
    while now < t[-1]:
        move = float(rng.uniform(1.5, 4.0))
        sel = (t >= now) & (t < now + move)
        u = (t[sel] - now) / move
        envelope = np.sin(np.pi * u) ** 0.5  # ramps in and out
        keys = int(np.ceil(move / 0.6)) + 1
        speeds = rng.uniform(0.06, 0.3, keys)
        angles = np.cumsum(rng.normal(0, 1.2, keys)) + rng.uniform(0, 2 * np.pi)
        kt = np.linspace(0, 1, keys)
        sp, an = np.interp(u, kt, speeds), np.interp(u, kt, angles)
        vel[sel] = (envelope * sp)[:, None] * np.stack([np.cos(an), np.sin(an)], 1)
        now += move + float(rng.uniform(1.0, 4.0))  # a still spell
    pos = np.empty_like(vel)
    p = np.array([0.38, 0.0])
    dt = np.diff(t, prepend=t[0])
    for i in range(t.size):  # integrate; bounce off the workspace walls
        p = p + vel[i] * dt[i]
        for k, (lo, hi) in enumerate((WORKSPACE_X, WORKSPACE_Y)):
            if not lo <= p[k] <= hi:
                p[k] = np.clip(p[k], lo, hi)
                vel[i:, k] *= -1
        pos[i] = p
    return pos


def _increasing(t: np.ndarray) -> np.ndarray:
    """Strictly increasing integer times: each at least one unit after the one before."""
    out = t.copy()
    for i in range(1, out.size):
        out[i] = max(out[i], out[i - 1] + 1)
    return out


def _arm(target: np.ndarray, tau_s: float) -> np.ndarray:
    """First-order lag of the (held) command, exact per 1 kHz step."""
    alpha = 1.0 - np.exp(-1.0 / (_SIM_HZ * tau_s))
    out = np.empty_like(target)
    e = target[0].copy()
    for i in range(target.shape[0]):
        e += alpha * (target[i] - e)
        out[i] = e
    return out


class _Scene:
    """Top-down view of a textured table with blocks and the arm (a link from an off-view base to the tool)."""

    def __init__(self, rng: np.random.Generator, width: int, height: int):
        self.w, self.h = width, height
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        img = np.full((height, width, 3), (150, 140, 120), np.float32)
        for _ in range(18):
            cx, cy, r = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(0.03, 0.25) * width
            img += np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))[..., None] * rng.uniform(-35, 35, 3)
        img += rng.normal(0, 4, (height, width, 1)).astype(np.float32)  # wood grain-ish fine texture
        for _ in range(5):
            x0, y0 = int(rng.uniform(0, width - 40)), int(rng.uniform(0, height - 40))
            s = int(0.05 * width)
            img[y0:y0 + s, x0:x0 + s] = rng.uniform(30, 230, 3)
        # sensor noise: a bank of noisy copies of the static view, cycled
        self.views = [np.clip(img + rng.normal(0, 2.0, (height, width, 1)), 0, 255).astype(np.uint8) for _ in range(8)]
        self.base = self.pixel(np.array([0.0, 0.0]))
        self.r_link, self.r_tool = 0.022 * width, 0.03 * width

    def pixel(self, xy: np.ndarray) -> np.ndarray:
        u = (xy[1] - WORKSPACE_Y[0]) / (WORKSPACE_Y[1] - WORKSPACE_Y[0]) * (self.w * 0.84) + 0.08 * self.w
        v = (xy[0] - WORKSPACE_X[0]) / (WORKSPACE_X[1] - WORKSPACE_X[0]) * (self.h * 0.76) + 0.12 * self.h
        return np.array([u, v])

    def render(self, xy: np.ndarray, k: int) -> np.ndarray:
        tool = self.pixel(xy)
        r = self.r_tool + 1
        x0 = int(max(0, min(self.base[0], tool[0]) - r))
        x1 = int(min(self.w, max(self.base[0], tool[0]) + r + 1))
        y0 = int(max(0, min(self.base[1], tool[1]) - r))
        y1 = int(min(self.h, max(self.base[1], tool[1]) + r + 1))
        img = self.views[k % len(self.views)].copy()
        if x1 > x0 and y1 > y0:
            yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
            d = tool - self.base
            s = np.clip(((xx - self.base[0]) * d[0] + (yy - self.base[1]) * d[1]) / max(float(d @ d), 1e-6), 0, 1)
            dist_link = np.hypot(xx - self.base[0] - s * d[0], yy - self.base[1] - s * d[1])
            dist_tool = np.hypot(xx - tool[0], yy - tool[1])
            a_link = np.clip(self.r_link + 0.5 - dist_link, 0, 1)[..., None]
            a_tool = np.clip(self.r_tool + 0.5 - dist_tool, 0, 1)[..., None]
            patch = img[y0:y1, x0:x1].astype(np.float32)
            patch = patch * (1 - a_link) + np.float32([70, 72, 80]) * a_link
            patch = patch * (1 - a_tool) + np.float32([40, 40, 45]) * a_tool
            img[y0:y1, x0:x1] = patch.astype(np.uint8)
        return img


def _encode(path: Path, scene: _Scene, xy: np.ndarray, pts: np.ndarray, time_base: Fraction, fps: float,
            faststart: bool) -> None:
    """libx264 with its defaults (B-frames, CRF 23, preset medium): what a recorder gets from FFmpeg."""
    import av

    with av.open(str(path), "w", options={"movflags": "faststart"} if faststart else {}) as out:
        stream = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = scene.w, scene.h, "yuv420p"
        stream.time_base = stream.codec_context.time_base = time_base
        for k in range(xy.shape[0]):
            frame = av.VideoFrame.from_ndarray(scene.render(xy[k], k), format="rgb24")
            frame.pts = int(pts[k])
            frame.time_base = time_base
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def write_episode(raw_dir: str | Path, spec: RealStyleSpec) -> RealStyleTruth:
    """One episode directory `raw_dir/<episode_id>` (manifest.json, arm_state.parquet, cam0.mp4, ...)."""
    rng = np.random.default_rng(spec.seed)
    ep = Path(raw_dir) / spec.episode_id
    ep.mkdir(parents=True, exist_ok=True)
    start_ns = EPOCH_NS + int(rng.integers(0, 10**12))
    pad = spec.overlap_s + 1.0
    t_sim = np.arange(-pad * _SIM_HZ, (spec.duration_s + pad) * _SIM_HZ) / _SIM_HZ  # s from the log's start
    smooth_cmd = _teleop_target(rng, t_sim)
    held = np.floor(t_sim * _TELEOP_HZ) / _TELEOP_HZ  # teleop polled at 50 Hz, held in between
    command = smooth_cmd[np.clip(np.searchsorted(t_sim, held), 0, t_sim.size - 1)]
    true_xy = _arm(command, spec.lag_tau_s)

    # robot log: ~100 Hz with scheduling jitter
    n = int(spec.duration_s * spec.robot_hz) + 1
    t_log = np.arange(n) / spec.robot_hz + rng.normal(0, 3e-4, n)
    stamp = _increasing(start_ns + np.rint(np.clip(t_log, 0, None) * 1e9).astype(np.int64))
    t_log = (stamp - start_ns) / 1e9
    idx = np.clip(np.searchsorted(t_sim, t_log, side="right") - 1, 0, t_sim.size - 1)
    meas = np.stack([np.interp(t_log, t_sim, true_xy[:, k]) for k in range(2)], 1)
    meas += rng.normal(0, spec.sensor_noise_m, meas.shape)
    cmd = command[idx]
    q = np.arctan2(meas[:, 1], meas[:, 0])
    log = pa.table({
        "stamp_ns": pa.array(stamp, pa.int64()),
        "ee_x": meas[:, 0], "ee_y": meas[:, 1], "cmd_x": cmd[:, 0], "cmd_y": cmd[:, 1],
        "j1": q, "j2": 0.4 + 0.8 * np.hypot(meas[:, 0], meas[:, 1]), "gripper": np.zeros(n),
        "mode": pa.array(["teleop"] * n),
    })
    pq.write_table(log, ep / "arm_state.parquet")

    # camera: own clock (ppm off), capture jitter, drops, partial overlap, receive jitter
    cam_t0 = float(rng.uniform(-spec.overlap_s, spec.overlap_s))
    cam_t1 = spec.duration_s + float(rng.uniform(-spec.overlap_s, spec.overlap_s))
    period = (1.0 + rng.uniform(-spec.clock_ppm, spec.clock_ppm) * 1e-6) / spec.fps
    slots_all = np.arange(int((cam_t1 - cam_t0) / period))
    keep = rng.random(slots_all.size) >= spec.drop_rate
    keep[0] = keep[-1] = True
    slot = slots_all[keep]
    capture_s = cam_t0 + slot * period + rng.normal(0, spec.capture_jitter_s, slot.size)
    capture_ns = start_ns + np.rint(capture_s * 1e9).astype(np.int64)
    jitter = np.rint(rng.normal(0, spec.receive_jitter_s * 1e9, slot.size)).astype(np.int64)
    receive = capture_ns + int(round(spec.latency_s * 1e9)) + jitter
    receive = _increasing(receive)  # frames arrive in order: a late frame holds up the next
    frame_xy = np.stack([np.interp(capture_s, t_sim, true_xy[:, k]) for k in range(2)], 1)

    scene = _Scene(rng, spec.width, spec.height)
    if spec.frame_table:  # the encoder numbers the frames it got; the table has the times
        time_base, pts = Fraction(1, 15360), np.arange(slot.size) * int(15360 / spec.fps)
    else:  # PTS from the capture times (90 kHz), relative to the first frame
        time_base = Fraction(1, 90000)
        pts = _increasing(np.rint((capture_s - capture_s[0]) * 90000).astype(np.int64))
    _encode(ep / "cam0.mp4", scene, frame_xy, pts, time_base, spec.fps, spec.faststart)
    camera = {"name": "cam0", "path": "cam0.mp4", "primary": True}
    if spec.frame_table:
        table = pa.table({"frame": pa.array(np.arange(slot.size), pa.int32()),
                          RECEIVE_COLUMN: pa.array(receive, pa.int64())})
        pq.write_table(table, ep / "cam0_timestamps.parquet")
        camera["frame_times"] = "cam0_timestamps.parquet"
    else:
        camera["start_time"] = int(receive[0])
    manifest = {
        "format": "ltdata-raw", "version": 1, "episode_id": spec.episode_id, "robot_id": spec.robot_id,
        "operator": "teleop-1", "prompts": ["push the blocks around"], "time_unit": "ns",
        "robot_log": {"path": "arm_state.parquet", "format": "parquet"}, "cameras": [camera],
        "extra": {"recorder": "realstyle", "spec": asdict(spec)},
    }
    (ep / "manifest.json").write_text(json.dumps(manifest, indent=1))
    # Without a table the first frame's receive jitter is part of the latency ingest can see.
    latency = spec.latency_s if spec.frame_table else (int(receive[0]) - int(capture_ns[0])) / 1e9
    np.savez(ep / "truth.npz", latency_s=latency, capture_ns=capture_ns, slot=slot, lag_tau_s=spec.lag_tau_s)
    return RealStyleTruth(latency, capture_ns, slot, spec.lag_tau_s)


def write_corpus(raw_dir: str | Path, n: int, *, seed: int = 0, latency_range: tuple[float, float] = (0.0, 0.3),
                 prefix: str = "rs", robot_ids: list[str] | None = None, **kw) -> list[RealStyleTruth]:
    """`n` episodes `<prefix>000..` with latencies uniform in `latency_range`. Per episode i: moov at the
    front when i is odd, no dropped frames when i % 4 == 2, no frame-time table (PTS timing) when
    i % 10 == 7; each episode its own robot unless `robot_ids` are given (cycled)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        lat = float(rng.uniform(*latency_range))
        fields = {"faststart": i % 2 == 1, "frame_table": i % 10 != 7, **kw}
        if i % 4 == 2:
            fields["drop_rate"] = 0.0
        robot = robot_ids[i % len(robot_ids)] if robot_ids else f"{prefix}-arm{i:02d}"
        spec = RealStyleSpec(episode_id=f"{prefix}{i:03d}", latency_s=lat, seed=seed * 1000 + i, robot_id=robot,
                             **fields)
        out.append(write_episode(raw_dir, spec))
    return out
