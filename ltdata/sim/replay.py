"""Action replay: does a published dataset of simulated collection mean what it claims?

For each episode whose provenance (the sidecar's `source_sim`: seed, scene, task, outcome) says it
starts at a recorded scene, `replay_dataset` resets the simulator to that scene (`Layout`: block
poses, arm joints, effector, commanded target), applies the dataset's actions at the dataset's
control rate (`env.step`: the commanded target moves by the action, IK, physics), and compares
the replayed block, effector and target trajectories at every step with the recorded ones
(`observation.block<i>_x/_y`, `observation.state`, `observation.effector_target`), and the
task's verdict at the end with the recorded one. An off-by-one tick, a latency with the wrong
sign, actions from the measured effector or a rate mix-up show as errors of centimetres.

The scene is rebuilt from its seed when that reproduces the recorded poses (else restored from
the poses alone), and physics runs from the scene's time to the first step's before any action.
What then bounds the error of good data: float32 storage of the actions (~1e-9 m per step) and the
contacts' sensitivity to it, and the command timing within a step, which the dataset does not
record (oracle collection commands at the tick, as `env.step`; a command even one substep, 4 ms,
later moves the blocks 2-5 mm elsewhere in the replay).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, LtdataError
from ..executor import LocalExecutor
from . import constants as C
from .env import EnvConfig, LanguageTableEnv
from .oracle_collect import layout_from_dict
from .tasks import Condition, bind_task

STATE_KEY = "observation.state"
TARGET_KEY = "observation.effector_target"
ACTION_KEY = "action"


@dataclass
class ReplayEpisode:
    """One dataset episode replayed; errors in metres (max over its steps); `skipped` says why not."""

    episode_index: int
    source: str
    steps: int = 0
    recorded_success: bool | None = None
    replayed_success: bool | None = None
    max_block_error_m: float | None = None
    max_effector_error_m: float | None = None
    max_target_error_m: float | None = None
    skipped: str | None = None
    reset: str = ""  # "seed" (the scene rebuilt exactly) or "layout" (poses restored)
    paths: dict[str, Any] = field(default_factory=dict, repr=False)  # recorded/replayed xy, for the figure

    @property
    def agrees(self) -> bool:
        return self.skipped is None and self.recorded_success == self.replayed_success

    def row(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "paths"}


@dataclass
class ReplayReport:
    dataset: Path
    fps: int
    episodes: list[ReplayEpisode]

    @property
    def replayed(self) -> list[ReplayEpisode]:
        return [e for e in self.episodes if e.skipped is None]

    def worst(self) -> ReplayEpisode | None:
        eps = self.replayed
        return max(eps, key=lambda e: (e.max_block_error_m or 0.0, e.max_effector_error_m or 0.0)) if eps else None

    def summary(self) -> dict[str, Any]:
        eps = self.replayed
        blocks = [e.max_block_error_m for e in eps if e.max_block_error_m is not None]
        eff = [e.max_effector_error_m for e in eps]
        return {
            "dataset": str(self.dataset), "fps": self.fps, "episodes": len(self.episodes), "replayed": len(eps),
            "skipped": len(self.episodes) - len(eps),
            "success_agreement": round(sum(e.agrees for e in eps) / len(eps), 4) if eps else None,
            "median_max_block_error_mm": round(1e3 * float(np.median(blocks)), 6) if blocks else None,
            "max_block_error_mm": round(1e3 * max(blocks), 6) if blocks else None,
            "median_max_effector_error_mm": round(1e3 * float(np.median(eff)), 6) if eff else None,
            "max_target_error_mm": round(1e3 * max(e.max_target_error_m for e in eps), 6) if eps else None,
        }


@dataclass(frozen=True)
class _Job:
    index: int
    source: str
    fps: int
    sim: dict[str, Any] | None
    first_tick_ns: int
    actions: np.ndarray
    effector: np.ndarray
    target: np.ndarray
    blocks: np.ndarray | None  # (T, k, 2) recorded, None when the dataset lacks the block columns


def _vectors(column) -> np.ndarray:
    return np.stack(column.to_numpy(zero_copy_only=False)).astype(np.float64)


def load_jobs(root: Path, episodes: int | None) -> tuple[int, list[_Job]]:
    """The dataset's fps and one replay job per episode (the first `episodes`, all when None)."""
    from ..formats import lerobot as lr

    root = Path(root)
    try:
        info = lr.read_info(root)
    except LtdataError as exc:
        raise InputError(str(exc)) from None
    fps = int(info["fps"])
    if float(fps) not in C.SUBSTEPS:
        raise InputError(f"{root}: the dataset runs at {fps} Hz; the simulator steps at {sorted(C.SUBSTEPS)} Hz only")
    side = lr.read_sidecar(root)
    if side is None:
        raise InputError(f"{root}: no ltdata sidecar ({lr.SIDECAR_DIR}/episodes.parquet): not published by ltdata, "
                         "so no simulated scene to replay from")
    for col in (ACTION_KEY, STATE_KEY, TARGET_KEY):
        if col not in info["features"]:
            raise InputError(f"{root}: meta/info.json has no feature {col!r}")
    data = lr.read_data(root).sort_by("index")
    ep_col = data.column("episode_index").to_numpy()
    rows = side.to_pylist()
    n = len(rows) if episodes is None else min(episodes, len(rows))
    jobs = []
    for i in range(n):
        sel = np.flatnonzero(ep_col == i)
        part = data.take(sel)
        raw_sim = rows[i].get("source_sim")
        sim = json.loads(raw_sim) if raw_sim else None
        blocks = None
        if sim is not None:
            cols = [c for pair in sim.get("block_columns", []) for c in pair]
            if cols and all(f"observation.{c}" in part.column_names for c in cols):
                flat = np.stack([part.column(f"observation.{c}").to_numpy(zero_copy_only=False) for c in cols], -1)
                blocks = flat.reshape(len(sel), -1, 2).astype(np.float64)
        jobs.append(_Job(i, rows[i]["source_episode_id"], fps, sim, int(rows[i]["time_ns"][0]),
                         _vectors(part.column(ACTION_KEY)), _vectors(part.column(STATE_KEY)),
                         _vectors(part.column(TARGET_KEY)), blocks))
    return fps, jobs


def replay_episode(job: _Job) -> ReplayEpisode:
    """Reset to the recorded scene, apply the actions, compare (see the module docstring)."""
    res = ReplayEpisode(job.index, job.source, steps=int(job.actions.shape[0]))
    sim = job.sim
    if sim is None:
        res.skipped = "no simulated scene in its provenance (not an oracle collection)"
        return res
    if sim.get("action_noise"):
        res.skipped = (f"collected with action noise ({sim['action_noise']:g} m): the arm executed noisy commands, "
                       "the dataset holds the oracle's, so it does not replay exactly by design")
        return res
    if not sim["scene_ns"] <= job.first_tick_ns < sim["first_command_ns"]:
        res.skipped = "does not start at the recorded scene (first step outside the still lead-in)"
        return res
    env = LanguageTableEnv(EnvConfig(sim["block_set"], float(job.fps), None, "none", mode=sim["mode"]))
    try:
        res.reset = _reset(env, sim)
        # Nothing was commanded between the scene and the first step: let physics run as long.
        for _ in range(int(round((job.first_tick_ns - sim["scene_ns"]) / (C.TIME_STEP * 1e9)))):
            env.substep()
        c = sim["condition"]
        task = bind_task(Condition(c["family"], c["block"], c.get("other"), c.get("where"), c.get("distance")),
                         env.state(), sim["instruction"], tuple(sim.get("avoid", ())))
        n = res.steps
        k = len(env.blocks)
        rep_blocks, rep_eff, rep_target = np.zeros((n + 1, k, 2)), np.zeros((n + 1, 2)), np.zeros((n + 1, 2))
        success = False
        for t in range(n + 1):
            s = env.state()
            rep_blocks[t], rep_eff[t], rep_target[t] = s.block_xy, s.effector_xy, s.target_xy
            if t:
                success = success or bool(task.success(s))
            if t < n:
                env.step(job.actions[t])
    finally:
        env.close()
    res.recorded_success, res.replayed_success = bool(sim["success"]), success
    res.max_effector_error_m = float(np.max(np.hypot(*(rep_eff[:n] - job.effector).T)))
    res.max_target_error_m = float(np.max(np.hypot(*(rep_target[:n] - job.target).T)))
    if job.blocks is not None:
        res.max_block_error_m = float(np.max(np.hypot(*(rep_blocks[:n] - job.blocks).transpose(2, 0, 1))))
    res.paths = {"blocks": list(sim["scene"]["blocks"]), "recorded_blocks": job.blocks, "replayed_blocks": rep_blocks,
                 "recorded_effector": job.effector, "replayed_effector": rep_eff, "pushed": c["block"]}
    return res


def _reset(env: LanguageTableEnv, sim: dict[str, Any]) -> str:
    """The recorded scene: rebuilt from its seed when that reproduces it (the exact world, contacts
    and all), else restored from its `Layout` (poses only: a block resting against another may
    then move differently)."""
    scene = layout_from_dict(sim["scene"])
    env.reset(seed=int(sim["seed"]), options={"family": sim["family"]})
    now = env.layout()
    if now.blocks == scene.blocks and np.allclose(now.block_pose, scene.block_pose, rtol=0, atol=1e-9) \
            and np.allclose(now.joints, scene.joints, rtol=0, atol=1e-9):
        return "seed"
    env.reset(options={"layout": scene})
    return "layout"


def replay_dataset(root: str | Path, episodes: int | None = None, workers: int = 1) -> ReplayReport:
    """Replay the first `episodes` episodes of a LeRobot dataset ltdata published from simulated
    collection (`ltdata collect --sim --policy oracle`); episodes without a scene are skipped."""
    fps, jobs = load_jobs(Path(root), episodes)
    results = list(LocalExecutor(workers).map_ordered(replay_episode, jobs))
    return ReplayReport(Path(root), fps, results)


def replay_png(ep: ReplayEpisode, path: str | Path) -> Path:
    """Recorded (solid) vs replayed (dashed) xy paths of the blocks and the effector of one episode."""
    from matplotlib.figure import Figure  # no pyplot: never touches the caller's backend

    paths = ep.paths
    fig = Figure(figsize=(6.4, 5.0), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    colours = {"red": "tab:red", "blue": "tab:blue", "green": "tab:green", "yellow": "goldenrod"}
    n = ep.steps
    for i, name in enumerate(paths["blocks"]):
        col = colours.get(name.split("_", 1)[0], "tab:gray")
        width = 2.2 if name == paths["pushed"] else 1.0
        rep = paths["replayed_blocks"][: n + 1, i]
        if paths["recorded_blocks"] is not None:
            rec = paths["recorded_blocks"][:, i]
            ax.plot(rec[:, 1], rec[:, 0], "-", color=col, lw=width, label=f"{name} recorded")
        ax.plot(rep[:, 1], rep[:, 0], "--", color=col, lw=width, alpha=0.8, label=f"{name} replayed")
    for key, style in (("recorded_effector", "-"), ("replayed_effector", ":")):
        ax.plot(paths[key][:, 1], paths[key][:, 0], style, color="k", lw=1, label=f"effector {key.split('_')[0]}")
    ax.invert_yaxis()  # image "up" is -x
    ax.set_xlabel("y (m)")
    ax.set_ylabel("x (m)")
    ax.set_aspect("equal")
    err = ep.max_block_error_m
    ax.set_title(f"episode {ep.episode_index} ({ep.source}): max block error "
                 f"{'-' if err is None else f'{1e3 * err:.2f} mm'}, success recorded {ep.recorded_success}, "
                 f"replayed {ep.replayed_success}", fontsize=8)
    ax.legend(fontsize=6, ncol=2, loc="best")
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    tmp.replace(path)
    return path
