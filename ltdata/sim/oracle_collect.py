"""`ltdata collect --sim --policy oracle`: task-conditioned oracle demonstrations as raw episodes.

Each episode is one evaluator episode (the same reset seed as `ltdata eval` episode i of the family,
so the same board and instruction): reset, then the scripted oracle drives at the control rate
until success or `max_steps`, and the recorder writes what play collection writes (robot log at
~100 Hz, the 30 Hz camera with latency, jitter and drops, a native label file) plus the ground truth.

Timing, chosen so that ingest's tick grid (anchored at whole multiples of the control period of
the host clock, docs/sync.md) lands on the controller's ticks: the episode's clock starts half a
period before a whole second; at each tick the controller reads the state (logged at the tick) and
commands, as `env.step` does, and the command is logged 1 us after the tick. So step k of the
dataset pairs the observation at tick k with the command issued at tick k, and nothing moves
between the reset (the recorded scene) and the first command. After success the oracle lets go
and the recorder runs `tail_s` longer; the label runs from the first frame to the first frame at
least half a period after the success tick.

Action noise (`action_noise`, DART-style, off by default): each command the arm executes is the
oracle's plus zero-mean Gaussian noise (std `action_noise` m per axis), so the demonstration visits
states slightly off the oracle's path, and what it teaches is the oracle's correction from each of
them. The robot log's target is the *commanded* target: the chain of the oracle's own commands
(so ingest's action k, the change of the commanded target, is the oracle's command given the
observation of tick k), while the arm follows the executed target, logged beside it as
`executed_target_x/_y` (a noisy actuator: the two drift apart by the summed noise). Such episodes
are not replay-exact by design (the replay applies the oracle's commands, not the noisy ones):
`ltdata replay` skips them. `rollouts` records each evaluator episode that many times (ids
`...-e0000-r00`, ...), each with its own noise and camera draws.

The robot log also carries every block's xy (`block<i>_x`, `block<i>_y`, i in the scene's block
order): what `ltdata replay` compares with. The manifest's `extra.sim` holds seed, scene (a
`Layout`), task and outcome; publish carries it into the dataset's sidecar (`source_sim`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LtdataError
from ..executor import Executor, task_resources
from ..files import atomic_write_bytes, atomic_write_json, fingerprint, remove_leftover_dirs
from ..sources.raw import MANIFEST, RawEpisodeWriter
from . import constants as C
from .collect import LABELS_DIR, RAW_DIR, TRUTH_JSON, CollectConfig, run_episodes
from .env import EnvConfig, LanguageTableEnv
from .evaluate import episode_seed
from .oracle import next_target
from .recorder import Recording, csv_bytes, host_times, joint_columns, label_table, rate_mask
from .state import Layout
from .tasks import Task, check_families

ORACLE_VERSION = 1
ANNOTATOR = "sim-oracle"
COMMAND_LOG_NS = 1000  # a command is logged this long after the tick whose state it answers
EXECUTED_COLUMNS = ("executed_target_x", "executed_target_y")  # with action noise: the target the arm follows


@dataclass(frozen=True)
class OracleCollectConfig:
    """Which demonstrations (families x episodes, the evaluator's seeds) and how they are recorded
    (`recorder`: camera, robot log, block set and seed; its play and label fields are unused)."""

    families: tuple[str, ...] = ("block2block",)
    episodes: int = 10  # per family
    max_steps: int = C.DEFAULT_MAX_STEPS - 1
    keep_failures: bool = False  # label failed episodes too (their label ends at the last frame)
    control_rate_hz: float = C.DEFAULT_CONTROL_RATE_HZ
    tail_s: float = 0.5  # recorded after the episode ends, the oracle holding still
    recorder: CollectConfig = CollectConfig()
    action_noise: float = 0.0  # std (m, per axis) of the noise added to every executed command; 0: off
    rollouts: int = 1  # recordings of each evaluator episode (with action noise: each its own noise)

    def validate(self) -> OracleCollectConfig:
        check_families(self.families)
        if self.episodes < 1 or self.max_steps < 1:
            raise LtdataError("--episodes and --max-steps must be at least 1")
        if self.control_rate_hz not in C.SUBSTEPS:
            raise LtdataError(f"control rate {self.control_rate_hz:g} Hz unsupported; choose {sorted(C.SUBSTEPS)}")
        if self.tail_s < 1.0 / self.control_rate_hz:
            raise LtdataError(f"tail_s ({self.tail_s:g}) must be at least one control period")
        if not 0.0 <= self.action_noise <= C.ACTION_LIMIT:
            raise LtdataError(f"--action-noise {self.action_noise:g}: a std in metres from 0 (off) to the action "
                              f"limit {C.ACTION_LIMIT:g}")
        if self.rollouts < 1 or (self.rollouts > 1 and self.action_noise == 0):
            raise LtdataError(f"--rollouts {self.rollouts}: at least 1, and more than 1 only with --action-noise "
                              "(noise-free rollouts of a seed are the same demonstration)")
        self.recorder.validate()
        return self

    def plan(self) -> list[tuple[str, str, int]]:
        """(episode id, family, index) of every episode."""
        s, n = self.recorder.seed, self.rollouts
        return [(f"oracle-s{s}-{fam}-e{i:04d}" + (f"-r{r:02d}" if n > 1 else ""), fam, i)
                for fam in self.families for i in range(self.episodes) for r in range(n)]


@dataclass(frozen=True)
class OracleTask:
    out: Path
    config: OracleCollectConfig
    episode_id: str
    family: str
    index: int
    position: int  # in the plan (the episode's host clock)


@dataclass
class OracleEpisode:
    episode_id: str
    family: str
    success: bool
    steps: int  # oracle commands
    labelled: bool
    frames: int
    sim_s: float
    wall_s: float = 0.0
    resumed: bool = False


@dataclass
class OracleReport:
    out: Path
    episodes: list[OracleEpisode] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        eps = self.episodes
        fams: dict[str, dict[str, int]] = {}
        for e in eps:
            f = fams.setdefault(e.family, {"episodes": 0, "successes": 0})
            f["episodes"] += 1
            f["successes"] += e.success
        return {"out": str(self.out), "episodes": len(eps), "resumed": sum(e.resumed for e in eps),
                "successes": sum(e.success for e in eps), "labels": sum(e.labelled for e in eps),
                "sim_minutes": round(sum(e.sim_s for e in eps) / 60, 3), "families": fams}


def layout_to_dict(layout: Layout) -> dict[str, Any]:
    return {"blocks": list(layout.blocks), "block_pose": np.asarray(layout.block_pose).tolist(),
            "target_xy": np.asarray(layout.target_xy).tolist(), "joints": np.asarray(layout.joints).tolist(),
            "effector_pose": None if layout.effector_pose is None else np.asarray(layout.effector_pose).tolist()}


def layout_from_dict(d: dict[str, Any]) -> Layout:
    eff = d.get("effector_pose")
    return Layout(tuple(d["blocks"]), np.asarray(d["block_pose"], float), np.asarray(d["target_xy"], float),
                  np.asarray(d["joints"], float), None if eff is None else np.asarray(eff, float))


def block_columns(i: int) -> tuple[str, str]:
    """Robot-log columns of the i-th block of the scene (published as `observation.block<i>_x`, ...)."""
    return f"block{i}_x", f"block{i}_y"


def _fingerprint(task: OracleTask) -> str:
    cfg = asdict(task.config)
    for key, off in (("action_noise", 0.0), ("rollouts", 1)):  # unchanged fingerprints of earlier collections
        if cfg[key] == off:
            del cfg[key]
    return fingerprint({"oracle": cfg, "family": task.family, "index": task.index, "position": task.position,
                        "version": ORACLE_VERSION})


def _done(task: OracleTask, fp: str) -> OracleEpisode | None:
    manifest = task.out / RAW_DIR / task.episode_id / MANIFEST
    if not manifest.exists():
        return None
    extra = json.loads(manifest.read_text()).get("extra", {})
    if extra.get("fingerprint") != fp:
        return None
    return OracleEpisode(**extra["result"], resumed=True)


@dataclass(frozen=True)
class _Clock:
    """An episode's substeps: ticks (a command each) at `first_tick + j * per_step`, which sit on whole
    multiples of the control period of the host clock; at most `limit` substeps with the tail."""

    first_tick: int
    per_step: int
    tail: int
    limit: int
    epoch_ns: int

    @classmethod
    def of(cls, task: OracleTask, cam_rng: np.random.Generator) -> _Clock:
        cfg, rec = task.config, task.config.recorder
        per_step = C.SUBSTEPS[cfg.control_rate_hz]
        first_tick = C.lead_in_substeps(cfg.control_rate_hz)
        epoch = (rec.epoch_ns + task.position * 10**12 + int(cam_rng.integers(0, 1000)) * 10**9
                 - int(round(first_tick * C.TIME_STEP * 1e9)))
        tail = int(round(cfg.tail_s / C.TIME_STEP))
        return cls(first_tick, per_step, tail, first_tick + cfg.max_steps * per_step + tail + 1, epoch)

    def sample(self, robot_hz: float) -> np.ndarray:
        """The robot log's substeps: ~`robot_hz` and every tick (the state each command answers)."""
        sample = rate_mask(self.limit, robot_hz)
        sample[self.first_tick::self.per_step] = True
        return sample


@dataclass
class _Drive:
    """How the oracle's drive went: its actions, the tick that ended it, the substeps recorded."""

    actions: list[list[float]] = field(default_factory=list)
    executed: list[list[float]] = field(default_factory=list)  # with action noise: the commands executed
    success: bool = False
    end_tick: int = -1
    substeps: int = 0


@task_resources(num_cpus=1, memory_mb=1024)
def record_oracle_episode(task: OracleTask) -> OracleEpisode:
    """Reset with the evaluator's seed, let the oracle drive, record and label (resumed when unchanged)."""
    cfg, rec = task.config, task.config.recorder
    fp = _fingerprint(task)
    done = _done(task, fp)
    if done is not None:
        return done
    t_wall = time.perf_counter()
    seed = episode_seed(rec.seed, task.family, task.index)
    cam_rng = np.random.default_rng(np.random.SeedSequence([rec.seed, 1 << 16, task.position]))
    env = LanguageTableEnv(EnvConfig(rec.block_set, cfg.control_rate_hz, None, "none", mode="parity"))
    try:
        env.reset(seed=seed, options={"family": task.family})
        scene, bound, instruction = env.layout(), env.task, env.instruction
        clock = _Clock.of(task, cam_rng)
        with RawEpisodeWriter(task.out / RAW_DIR, task.episode_id, robot_id=rec.robot_id, operator="scripted-oracle",
                              prompts=[instruction], time_unit="ns") as writer:
            recording = Recording(writer, rec, host_times(clock.epoch_ns, clock.limit), clock.sample(rec.robot_hz),
                                  len(env.blocks), cam_rng)
            drive = _drive(env, bound, recording, clock, cfg, _noise_rng(task))
            sim = _sim_metadata(task, seed, env, scene, recording, clock, drive)
            result = _write_oracle_episode(task, fp, env, recording, clock, drive, sim)
    finally:
        env.close()
    return OracleEpisode(**result, wall_s=time.perf_counter() - t_wall)


def _noise_rng(task: OracleTask) -> np.random.Generator | None:
    """The episode's action-noise draws (None when off): its own stream, apart from the camera's."""
    if task.config.action_noise == 0:
        return None
    return np.random.default_rng(np.random.SeedSequence([task.config.recorder.seed, 2 << 16, task.position]))


def _executed_columns(state) -> dict[str, float]:
    return dict(zip(EXECUTED_COLUMNS, (float(v) for v in state.target_xy)))


def _drive(env: LanguageTableEnv, bound: Task, rec: Recording, clock: _Clock, cfg: OracleCollectConfig,
           noise: np.random.Generator | None) -> _Drive:
    """Step the world substep by substep, the oracle commanding at each tick until success or
    `max_steps`, then `tail` substeps more with the oracle holding still. With `noise`, the arm
    executes the oracle's command plus noise and the log's target is the oracle's command chain."""
    drive = _Drive()
    commanded = None if noise is None else np.array(env.state().target_xy, float)
    stop_at = clock.limit - 1
    s = 0
    while True:
        if s:
            env.substep()
        state = env.state()
        tick, rem = divmod(s - clock.first_tick, clock.per_step)
        cols = {c: float(v) for i in range(len(env.blocks)) for c, v in zip(block_columns(i), state.block_xy[i])}
        cols.update(joint_columns(env))
        if noise is not None:
            cols.update(_executed_columns(state))
        if rec.sample[s]:  # ticks are samples too (whole multiples of 10 ms)
            rec.log(s, state, cols, target=commanded)
        if drive.end_tick < 0 and s >= clock.first_tick and rem == 0:
            drive.success = bool(bound.success(state))
            if drive.success or tick >= cfg.max_steps:
                drive.end_tick = tick
                stop_at = s + clock.tail
            else:  # the oracle's command from the state the arm is in: the demonstration's action
                nxt = next_target(bound, state, cfg.control_rate_hz)
                action = np.clip(nxt - state.target_xy, -C.ACTION_LIMIT, C.ACTION_LIMIT)
                drive.actions.append(action.tolist())
                if noise is None:
                    env.command(action)
                else:
                    executed = action + noise.normal(0.0, cfg.action_noise, 2)
                    drive.executed.append(executed.tolist())
                    commanded = commanded + action
                    env.command(executed)
                    cols.update(_executed_columns(env.state()))
                state = env.state()
                rec.log(s, state, cols, after_ns=COMMAND_LOG_NS, target=commanded)
        rec.end_substep(env, s, state)
        if s >= stop_at:
            drive.substeps = s + 1
            return drive
        s += 1


def _sim_metadata(task: OracleTask, seed: int, env: LanguageTableEnv, scene: Layout, rec: Recording, clock: _Clock,
                  drive: _Drive) -> dict[str, Any]:
    """The manifest's `extra.sim` (and truth.json's): what replays and publishes the demonstration."""
    bound, substep_ns = env.task, rec.substep_ns
    return {
        "generator": "ltdata.sim.oracle_collect", "seed": seed, "collection_seed": task.config.recorder.seed,
        "index": task.index, "family": task.family, "condition": asdict(bound.condition), "avoid": list(bound.avoid),
        "instruction": env.instruction, "block_set": task.config.recorder.block_set, "mode": "parity",
        "control_rate_hz": task.config.control_rate_hz, "scene": layout_to_dict(scene),
        "scene_ns": int(substep_ns[0]), "first_command_ns": int(substep_ns[clock.first_tick]) + COMMAND_LOG_NS,
        "block_columns": [list(block_columns(i)) for i in range(len(env.blocks))],
        "success": drive.success, "end_ns": int(substep_ns[clock.first_tick + drive.end_tick * clock.per_step]),
        "steps": len(drive.actions),
        **({"action_noise": task.config.action_noise} if task.config.action_noise else {}),
    }


def _write_oracle_episode(task: OracleTask, fp: str, env: LanguageTableEnv, rec: Recording, clock: _Clock,
                          drive: _Drive, sim: dict[str, Any]) -> dict[str, Any]:
    """Write the driven episode's ground truth, its label (or remove a stale one) and metadata; its result."""
    cfg = task.config
    success_substep = clock.first_tick + drive.end_tick * clock.per_step
    capture_substep = rec.save_truth(cfg.recorder.latency_s, drive.substeps)["capture_substep"]
    # The label ends on the first frame at least half a period after the tick that ended the episode,
    # so ingest's full steps reach that tick whatever the latency estimate's error (< half a period).
    end_frame = int(np.searchsorted(capture_substep, success_substep + clock.per_step // 2, side="left"))
    end_frame = min(end_frame, capture_substep.size - 1)
    labelled = drive.success or cfg.keep_failures
    label_id, instruction = f"{task.episode_id}-L000", env.instruction
    label_truth = [{
        "label_id": label_id, "horizon": "episode", "conditions": [asdict(env.task.condition)],
        "start_frame": 0, "end_frame": end_frame, "start_substep": 0, "end_substep": int(success_substep),
        "instruction": instruction, "clean_instruction": instruction, "noisy": False, "success": drive.success,
        "each_success": [drive.success],
    }] if labelled else []
    atomic_write_json(rec.writer.tmp_dir / TRUTH_JSON, {
        "episode_id": task.episode_id, "blocks": list(env.blocks), "latency_s": cfg.recorder.latency_s,
        "jitter_s": cfg.recorder.jitter_s, "drop_rate": cfg.recorder.drop_rate, "time_step_s": C.TIME_STEP,
        "epoch_ns": clock.epoch_ns, "first_tick_substep": clock.first_tick, "substeps_per_step": clock.per_step,
        "oracle_actions": drive.actions, **({"executed_actions": drive.executed} if cfg.action_noise else {}),
        "sim": sim, "prompts": [], "behaviours": [], "labels": label_truth,
    })
    label_file = task.out / LABELS_DIR / f"{task.episode_id}.csv"
    if labelled:
        atomic_write_bytes(label_file, csv_bytes(label_table([(task.episode_id, 0, end_frame, instruction,
                                                                ANNOTATOR, label_id)])))
    else:  # a failure kept out of the labels: no stale label file of an earlier run either
        label_file.unlink(missing_ok=True)
    result = {"episode_id": task.episode_id, "family": task.family, "success": drive.success,
              "steps": len(drive.actions), "labelled": labelled, "frames": int(capture_substep.size),
              "sim_s": (drive.substeps - 1) * C.TIME_STEP}
    rec.writer.set_metadata(extra={"generator": "ltdata.sim.oracle_collect", "seed": cfg.recorder.seed,
                                   "fingerprint": fp, "block_set": cfg.recorder.block_set, "blocks": list(env.blocks),
                                   "physics_hz": 1 / C.TIME_STEP, "result": result, "sim": sim})
    return result


def collect_oracle(out: str | Path, cfg: OracleCollectConfig, *, executor: Executor | None = None,
                   progress: Callable[[OracleEpisode], None] | None = None) -> OracleReport:
    """Record every planned oracle episode under `out` (raw/ and labels/); finished ones are kept."""
    cfg.validate()
    out = Path(out).resolve()
    remove_leftover_dirs(out / RAW_DIR)
    tasks = [OracleTask(out, cfg, eid, fam, i, pos) for pos, (eid, fam, i) in enumerate(cfg.plan())]
    return OracleReport(out, run_episodes(record_oracle_episode, tasks, executor, progress))
