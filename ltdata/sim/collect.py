"""`ltdata collect --sim`: simulated play written as real raw episodes plus hindsight labels.

Per episode (no resets) the play operator (`play.py`) drives the simulated arm for the episode's
length while the recorder logs what real hardware would give:

- robot log at ~`robot_hz` on the host clock: physics runs at 240 Hz, so a sample sits on the
  substep nearest each 1/robot_hz instant (at 100 Hz: 2 or 3 substeps apart, 8.3 / 12.5 ms) and on
  every control tick (so a held target is exact); measured and commanded effector xy, joint angles;
- one camera at `fps` (30 Hz = every 8th substep) rendering the state of its capture substep; its
  receive times are capture + `latency_s` + zero-mean jitter, and a share `drop_rate` of frames never
  arrives;
- the prompts in the manifest, and per episode a native label file (`labels/<episode>.csv`:
  frame numbers of the primary video) with short (one behaviour) and medium (2-3 consecutive
  behaviours) hindsight labels, some of them noisy.

The ground truth lands beside the manifest, where ingest never looks: `truth.npz` (every substep's
host time, block xy/yaw, effector and target; true capture and receive times) and `truth.json`
(prompts, behaviours, and per label its conditions and success by the family rules).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ..errors import LtdataError
from ..executor import Executor, LocalExecutor, task_resources
from ..files import atomic_write_bytes, atomic_write_json, fingerprint, remove_leftover_dirs
from ..sources.raw import MANIFEST, RawEpisodeWriter
from . import constants as C
from .env import EnvConfig, LanguageTableEnv
from .instructions import generate
from .play import Behaviour, PlayOperator, PlayParams
from .recorder import TRUTH_ARRAYS, Recording, csv_bytes, host_times, joint_columns, label_table, rate_mask
from .state import SimState
from .tasks import Condition, bind_task

RAW_DIR = "raw"
LABELS_DIR = "labels"
TRUTH_JSON = "truth.json"
COLLECT_VERSION = 2  # 2: the parity simulator (public resets, IK, looks); relative moves carry their distance
ANNOTATOR = "sim-hindsight"
MEDIUM_JOINERS = (" and then ", " then ", " and ")


@dataclass(frozen=True)
class CollectConfig:
    """What a simulated collection is. Episodes split `minutes` evenly, none longer than `episode_minutes`."""

    minutes: float = 1.0  # simulated minutes in total
    episode_minutes: float = 10.0  # the paper's ~10 min collect episodes
    block_set: str = "BLOCK_8"
    width: int = C.IMAGE_WIDTH  # 320x180 by default; 640x360 is the real camera
    height: int = C.IMAGE_HEIGHT
    fps: float = 30.0
    robot_hz: float = 100.0
    command_hz: float = 100.0  # the operator streams targets this often (each is also a robot-log sample)
    latency_s: float = 0.08
    jitter_s: float = 0.005  # std of the zero-mean receive jitter
    drop_rate: float = 0.02
    labels_per_episode: int = 24  # half short, half medium horizon (as many as the episode holds)
    noisy_share: float = 0.1  # labels with a typo or stray punctuation
    seed: int = 0
    crf: int = 23
    play: PlayParams = PlayParams()
    robot_id: str = "xarm6-sim"
    epoch_ns: int = 1_700_000_000_000_000_000

    def validate(self) -> CollectConfig:
        if not self.minutes > 0 or not self.episode_minutes > 0:
            raise LtdataError(f"minutes ({self.minutes}) and episode minutes ({self.episode_minutes}) must be > 0")
        per_frame = 1.0 / (self.fps * C.TIME_STEP) if self.fps > 0 else 0.0
        if self.fps <= 0 or abs(per_frame - round(per_frame)) > 1e-9:
            raise LtdataError(f"camera rate {self.fps:g} Hz must divide the 240 Hz physics rate (e.g. 30, 24, 15)")
        if not 0 < self.robot_hz <= 1 / C.TIME_STEP:
            raise LtdataError(f"robot log rate {self.robot_hz:g} Hz must be in (0, 240]")
        if not 0 < self.command_hz <= 1 / C.TIME_STEP:
            raise LtdataError(f"command rate {self.command_hz:g} Hz must be in (0, 240]")
        if self.width < 16 or self.height < 16 or self.width % 2 or self.height % 2:
            raise LtdataError(f"camera size {self.width}x{self.height}: width and height must be even and >= 16")
        if not (0 <= self.drop_rate < 0.5 and self.latency_s >= 0 and self.jitter_s >= 0
                and 0 <= self.noisy_share <= 1):
            raise LtdataError("need 0 <= drop_rate < 0.5, latency_s >= 0, jitter_s >= 0, 0 <= noisy_share <= 1")
        if self.labels_per_episode < 0:
            raise LtdataError("labels_per_episode must be >= 0")
        EnvConfig(block_set=self.block_set, family=None, render_mode="none").validate()
        return self

    def episode_plan(self) -> list[tuple[str, float]]:
        """(episode id, duration in seconds) of every episode."""
        n = max(1, math.ceil(self.minutes / self.episode_minutes - 1e-9))
        return [(f"sim-s{self.seed}-e{i:04d}", 60.0 * self.minutes / n) for i in range(n)]


@dataclass(frozen=True)
class EpisodeTask:
    out: Path
    config: CollectConfig
    index: int
    episode_id: str
    duration_s: float


@dataclass
class CollectedEpisode:
    episode_id: str
    sim_s: float
    wall_s: float
    render_s: float  # of wall_s, spent rendering camera frames
    behaviours: int
    outcomes: dict[str, int]
    labels: int
    frames: int
    resumed: bool = False


@dataclass
class CollectReport:
    out: Path
    episodes: list[CollectedEpisode] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        eps = self.episodes
        outcomes: dict[str, int] = {}
        for e in eps:
            for k, v in e.outcomes.items():
                outcomes[k] = outcomes.get(k, 0) + v
        wall = sum(e.wall_s for e in eps if not e.resumed)
        return {"out": str(self.out), "episodes": len(eps), "resumed": sum(e.resumed for e in eps),
                "sim_minutes": round(sum(e.sim_s for e in eps) / 60, 3), "behaviours": sum(e.behaviours for e in eps),
                "outcomes": outcomes, "labels": sum(e.labels for e in eps), "frames": sum(e.frames for e in eps),
                "render_share": round(sum(e.render_s for e in eps if not e.resumed) / wall, 3) if wall else 0.0}


# ---------------------------------------------------------------------------- ground truth


@dataclass
class CollectTruth:
    """An episode's ground truth; substep k is the state after k physics substeps."""

    latency_s: float
    substep_ns: np.ndarray  # (n,) host time of every substep
    blocks: tuple[str, ...]
    block_xy: np.ndarray  # (n, k, 2)
    block_yaw: np.ndarray  # (n, k)
    effector: np.ndarray  # (n, 2) measured
    target: np.ndarray  # (n, 2) commanded (after that substep's command, if any)
    capture_substep: np.ndarray  # substep of every frame in the video (drops removed)
    capture_ns: np.ndarray
    receive_ns: np.ndarray
    robot_ns: np.ndarray  # robot-log sample times
    meta: dict[str, Any]  # truth.json: prompts, behaviours, labels

    @classmethod
    def load(cls, episode_dir: str | Path) -> CollectTruth:
        d = np.load(Path(episode_dir) / TRUTH_ARRAYS)
        meta = json.loads((Path(episode_dir) / TRUTH_JSON).read_text())
        return cls(float(d["latency_s"]), d["substep_ns"], tuple(meta["blocks"]), d["block_xy"], d["block_yaw"],
                   d["effector"],
                   d["target"], d["capture_substep"], d["capture_ns"], d["receive_ns"], d["robot_ns"], meta)

    @property
    def labels(self) -> list[dict[str, Any]]:
        return self.meta["labels"]

    def state_at(self, substep: int) -> SimState:
        k = int(substep)
        return SimState(self.blocks, self.block_xy[k], self.block_yaw[k], self.effector[k], self.target[k],
                        k * C.TIME_STEP)

    def effector_at(self, t_ns: np.ndarray) -> np.ndarray:
        t = np.asarray(t_ns, np.float64)
        s = self.substep_ns.astype(np.float64)
        return np.stack([np.interp(t, s, self.effector[:, i]) for i in range(2)], axis=-1)

    def target_at(self, t_ns: np.ndarray) -> np.ndarray:
        """The commanded target in effect at each time (the last command at or before it)."""
        i = np.searchsorted(self.substep_ns, np.asarray(t_ns), side="right") - 1
        return self.target[np.clip(i, 0, self.target.shape[0] - 1)]

    def frame_at(self, t_ns: np.ndarray) -> np.ndarray:
        """Video frame index of the latest frame captured at or before each time (-1: none yet)."""
        return np.searchsorted(self.capture_ns, np.asarray(t_ns), side="right") - 1


def _condition(d: dict[str, Any]) -> Condition:
    # Collections of version 1 name no distance: their relative moves were all near ones.
    distance = d.get("distance") or ("near" if d["family"] == "block2relativelocation" else None)
    return Condition(d["family"], d["block"], d.get("other"), d.get("where"), distance)


def success_agreement(truth: CollectTruth) -> tuple[int, int]:
    """(agreeing, total): each label's recorded success against its family rules re-evaluated here,
    on the stored states: tasks bound at the label's start frame, judged at its end frame."""
    agree = 0
    for lab in truth.labels:
        start = truth.state_at(truth.capture_substep[lab["start_frame"]])
        end = truth.state_at(truth.capture_substep[lab["end_frame"]])
        ok = all(bind_task(_condition(c), start, "").success(end) for c in lab["conditions"])
        agree += ok == lab["success"]
    return agree, len(truth.labels)


# ---------------------------------------------------------------------------- labels


def noisy_text(text: str, rng: np.random.Generator) -> str:
    """What hurried typing does to a command: a typo (kept by cleaning) or stray punctuation."""
    kind = int(rng.integers(6))
    words = text.split(" ")
    if kind == 0 and len(words) > 1:  # a missing space: "staryellow"
        i = int(rng.integers(len(words) - 1))
        return " ".join(words[:i] + [words[i] + words[i + 1]] + words[i + 2:])
    if kind in (1, 2, 3):  # swapped, dropped or doubled letter inside a word
        long = [i for i, w in enumerate(words) if len(w) >= 4]
        if long:
            i = long[int(rng.integers(len(long)))]
            w = words[i]
            j = int(rng.integers(1, len(w) - 1))
            swapped, dropped, doubled = w[:j] + w[j + 1] + w[j] + w[j + 2:], w[:j] + w[j + 1:], w[:j] + w[j] + w[j:]
            words[i] = swapped if kind == 1 else dropped if kind == 2 else doubled
            return " ".join(words)
    if kind == 4:
        return text[0].upper() + text[1:] + str(rng.choice([".", "!", " .", "..."]))
    return words[0] + ", " + " ".join(words[1:]) + str(rng.choice(["", "?", " !"]))


@dataclass(frozen=True)
class _Span:
    behaviours: tuple[Behaviour, ...]
    start_frame: int
    end_frame: int


def _spans(behaviours: list[Behaviour], capture_substep: np.ndarray, sizes: tuple[int, ...],
           min_frames: int) -> list[_Span]:
    out = []
    last = capture_substep.size - 1
    for size in sizes:
        for i in range(len(behaviours) - size + 1):
            group = tuple(behaviours[i: i + size])
            f0 = int(np.searchsorted(capture_substep, group[0].start, side="left"))
            f1 = min(int(np.searchsorted(capture_substep, group[-1].end, side="left")), last)
            if f1 - f0 >= min_frames:
                out.append(_Span(group, f0, f1))
    return out


def make_labels(episode_id: str, behaviours: list[Behaviour], truth: CollectTruth, cfg: CollectConfig,
                rng: np.random.Generator) -> tuple[pa.Table, list[dict[str, Any]]]:
    """Hindsight labels (native columns, frame numbers) and their ground truth."""
    min_frames = max(1, int(round(0.5 * cfg.fps)))
    short = _spans(behaviours, truth.capture_substep, (1,), min_frames)
    medium = _spans(behaviours, truth.capture_substep, (2, 3), min_frames)
    k = cfg.labels_per_episode
    n_medium = min(k // 2, len(medium))
    n_short = min(k - n_medium, len(short))
    n_medium = min(k - n_short, len(medium))
    picked = [("short", short[i]) for i in rng.choice(len(short), n_short, replace=False)] if n_short else []
    picked += [("medium", medium[i]) for i in rng.choice(len(medium), n_medium, replace=False)] if n_medium else []
    picked.sort(key=lambda hs: (hs[1].start_frame, hs[1].end_frame, hs[0]))
    rows = []
    truths = []
    for j, (horizon, span) in enumerate(picked):
        parts = [generate(rng, "ltdata", b.condition.wording(tuple(b.task.start_xy),
                                                             b.task.avoid)) for b in span.behaviours]
        clean = parts[0]
        for p in parts[1:]:
            clean += str(rng.choice(MEDIUM_JOINERS)) + p
        noisy = bool(rng.random() < cfg.noisy_share)
        text = noisy_text(clean, rng) if noisy else clean
        end_state = truth.state_at(span.behaviours[-1].end)
        each = [bool(b.task.success(end_state)) for b in span.behaviours]
        label_id = f"{episode_id}-L{j:03d}"
        rows.append((episode_id, span.start_frame, span.end_frame, text, ANNOTATOR, label_id))
        truths.append({
            "label_id": label_id, "horizon": horizon, "behaviours": [b.index for b in span.behaviours],
            "conditions": [asdict(b.condition) for b in span.behaviours], "start_frame": span.start_frame,
            "end_frame": span.end_frame, "start_substep": span.behaviours[0].start,
            "end_substep": span.behaviours[-1].end,
            "instruction": text, "clean_instruction": clean, "noisy": noisy, "success": all(each), "each_success": each,
        })
    return label_table(rows), truths


# ---------------------------------------------------------------------------- one episode


def _fingerprint(task: EpisodeTask) -> str:
    cfg = asdict(replace(task.config, minutes=0.0, episode_minutes=0.0))  # the split shows in index + duration
    return fingerprint({"collect": cfg, "index": task.index, "duration_s": task.duration_s, "version": COLLECT_VERSION})


def _done(task: EpisodeTask, fp: str) -> CollectedEpisode | None:
    manifest = task.out / RAW_DIR / task.episode_id / MANIFEST
    labels = task.out / LABELS_DIR / f"{task.episode_id}.csv"
    if not (manifest.exists() and labels.exists()):
        return None
    extra = json.loads(manifest.read_text()).get("extra", {})
    if extra.get("fingerprint") != fp:
        return None
    return CollectedEpisode(task.episode_id, wall_s=0.0, render_s=0.0, resumed=True, **extra["result"])


@task_resources(num_cpus=1, memory_mb=1024)
def record_episode(task: EpisodeTask) -> CollectedEpisode:
    """Simulate, record and label one episode (resumed when an identical one is already written)."""
    cfg = task.config
    fp = _fingerprint(task)
    done = _done(task, fp)
    if done is not None:
        return done
    t_wall = time.perf_counter()
    play_seq, cam_seq, label_seq, env_seq = np.random.SeedSequence([cfg.seed, task.index]).spawn(4)
    cam_rng, label_rng = np.random.default_rng(cam_seq), np.random.default_rng(label_seq)
    env = LanguageTableEnv(EnvConfig(block_set=cfg.block_set, family=None, render_mode="none"))
    try:
        env.reset(seed=int(env_seq.generate_state(1)[0]))
        operator = PlayOperator(np.random.default_rng(play_seq), cfg.play)
        n = int(round(task.duration_s / C.TIME_STEP)) + 1  # substeps 0..n-1
        epoch = cfg.epoch_ns + task.index * 10**12 + int(cam_rng.integers(0, 10**9))
        command = rate_mask(n, cfg.command_hz)
        sample = rate_mask(n, cfg.robot_hz) | command  # a held target is exact at every tick
        with RawEpisodeWriter(task.out / RAW_DIR, task.episode_id, robot_id=cfg.robot_id, operator="scripted-play",
                              time_unit="ns") as writer:
            rec = Recording(writer, cfg, host_times(epoch, n), sample, len(env.blocks), cam_rng)
            _play(env, operator, rec, command)
            counts = _write_episode(task, fp, env, operator, rec, epoch, label_rng)
    finally:
        env.close()
    return CollectedEpisode(task.episode_id, wall_s=time.perf_counter() - t_wall, render_s=rec.camera.render_s,
                            **counts)


def _play(env: LanguageTableEnv, operator: PlayOperator, rec: Recording, command: np.ndarray) -> None:
    """Let the operator drive every substep of the recording (targets at `command` substeps), then
    close its last behaviour."""
    n = rec.substep_ns.size
    state = env.state()
    for s in range(n):
        if s:
            env.substep()
            state = env.state()
        if command[s]:
            env.set_target(operator.act(state, s))
            state = replace(state, target_xy=env.state().target_xy)
        if rec.sample[s]:
            rec.log(s, state, joint_columns(env))
        rec.end_substep(env, s, state)
    operator.close(state, n - 1)


def _write_episode(task: EpisodeTask, fp: str, env: LanguageTableEnv, operator: PlayOperator, rec: Recording,
                   epoch: int, label_rng: np.random.Generator) -> dict[str, Any]:
    """Label the played episode and write its ground truth, label file and metadata; its counts."""
    cfg = task.config
    n = rec.substep_ns.size
    truth = CollectTruth(blocks=env.blocks, meta={}, **rec.save_truth(cfg.latency_s, n))
    labels, label_truth = make_labels(task.episode_id, operator.behaviours, truth, cfg, label_rng)
    outcomes: dict[str, int] = {}
    for b in operator.behaviours:
        outcomes[b.outcome] = outcomes.get(b.outcome, 0) + 1
    counts = {"sim_s": (n - 1) * C.TIME_STEP, "behaviours": len(operator.behaviours), "outcomes": outcomes,
              "labels": labels.num_rows, "frames": int(truth.capture_substep.size)}
    atomic_write_json(rec.writer.tmp_dir / TRUTH_JSON, {
        "episode_id": task.episode_id, "blocks": list(env.blocks), "latency_s": cfg.latency_s,
        "jitter_s": cfg.jitter_s, "drop_rate": cfg.drop_rate, "time_step_s": C.TIME_STEP, "epoch_ns": epoch,
        "prompts": [{"kind": p.kind, "text": p.text, "start_substep": p.start} for p in operator.prompts],
        "behaviours": [_behaviour_dict(b) for b in operator.behaviours], "labels": label_truth,
    })
    atomic_write_bytes(task.out / LABELS_DIR / f"{task.episode_id}.csv", csv_bytes(labels))
    rec.writer.set_metadata(prompts=[p.text for p in operator.prompts], extra={
        "generator": "ltdata.sim.collect", "seed": cfg.seed, "index": task.index, "fingerprint": fp,
        "block_set": cfg.block_set, "blocks": list(env.blocks), "physics_hz": 1 / C.TIME_STEP,
        "prompt_times_s": [p.start * C.TIME_STEP for p in operator.prompts], "result": counts,
    })
    return counts

def _behaviour_dict(b: Behaviour) -> dict[str, Any]:
    return {"index": b.index, "prompt": b.prompt, "condition": asdict(b.condition), "instruction": b.task.instruction,
            "start_substep": b.start, "end_substep": b.end, "outcome": b.outcome, "success": b.success}


# ---------------------------------------------------------------------------- the collection


def collect(out: str | Path, cfg: CollectConfig, *, executor: Executor | None = None,
            progress: Callable[[CollectedEpisode], None] | None = None) -> CollectReport:
    """Collect every episode of the plan under `out` (raw/ and labels/); finished ones are kept."""
    cfg.validate()
    out = Path(out).resolve()
    remove_leftover_dirs(out / RAW_DIR)  # of a collection that crashed
    tasks = [EpisodeTask(out, cfg, i, eid, dur) for i, (eid, dur) in enumerate(cfg.episode_plan())]
    return CollectReport(out, run_episodes(record_episode, tasks, executor, progress))


def run_episodes(record: Callable[[Any], Any], tasks: list[Any], executor: Executor | None,
                 progress: Callable[[Any], None] | None) -> list[Any]:
    """Record every task's episode over the executor (as they finish: `progress`); sorted by episode id."""
    done = []
    for result in (executor or LocalExecutor(1)).map_unordered(record, tasks):
        done.append(result)
        if progress:
            progress(result)
    return sorted(done, key=lambda e: e.episode_id)
