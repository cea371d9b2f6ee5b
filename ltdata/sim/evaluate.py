"""The simulated benchmark: success rate (Wilson 95 % interval) and SPL (bootstrap interval) per family.

Every episode's seed is derived from (seed, family, episode index) and each reset builds a fresh
world, so the same seed gives the same episodes and numbers whatever the number of workers. The
env runs in parity mode by default: the public benchmark's tasks, resets, looks and instructions,
201 steps at most (its eval loop's allowance). SPL (Anderson et al. 2018) = mean_i S_i * l_i / max(p_i, l_i)
with p_i the commanded effector path and l_i `Task.shortest_path` at reset (docs/sim.md, SPL).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import LtdataError
from ..executor import Executor, LocalExecutor, task_cpus, task_resources
from ..policy.baselines import RandomPolicy
from ..policy.protocol import Policy, check_rate
from ..schema import SIM_RGB
from . import constants as C
from .env import EnvConfig, LanguageTableEnv
from .oracle import OraclePolicy
from .tasks import ALL_FAMILIES, check_families

BUILTIN_POLICIES = ("random", "oracle")
BOOTSTRAP_SAMPLES = 1000
# Builds an episode's policy from the worker's env and the episode seed (picklable for workers).
PolicyFactory = Callable[[LanguageTableEnv, int], Policy]


@dataclass(frozen=True)
class EvalConfig:
    policy: str = "oracle"  # "random", "oracle" or a checkpoint path
    families: tuple[str, ...] = C.BENCHMARK_FAMILIES
    episodes: int = C.DEFAULT_EPISODES
    max_steps: int = C.DEFAULT_MAX_STEPS
    seed: int = 0
    workers: int = 1
    block_set: str = "BLOCK_8"
    control_rate_hz: float = C.DEFAULT_CONTROL_RATE_HZ
    mode: str = "parity"  # the env's mode: "parity" (as the public benchmark) or "ltdata"
    video_dir: str | None = None  # MP4s of the first `videos` episodes per family go here
    videos: int = 1
    device: str = "cpu"
    start_delay_substeps: int = 0  # physics substeps more before the first action: a um-scale start perturbation


@dataclass(frozen=True)
class EpisodeJob:
    config: EvalConfig
    family: str
    index: int
    factory: PolicyFactory | None = None

    @property
    def seed(self) -> int:
        return episode_seed(self.config.seed, self.family, self.index)


def episode_seed(seed: int, family: str, index: int) -> int:
    """The reset seed of evaluation episode `index` of `family` (oracle collection uses it too, so a
    policy can be evaluated on the very scenes and instructions it was trained on)."""
    return int(np.random.SeedSequence([seed, ALL_FAMILIES.index(family), index]).generate_state(1)[0])


@dataclass(frozen=True)
class EvalEpisode:
    family: str
    index: int
    seed: int
    condition: str
    instruction: str
    success: bool
    steps: int
    path_length: float  # p_i: commanded effector path, metres
    shortest_path: float  # l_i, metres
    video: str | None = None

    @property
    def spl(self) -> float:
        if not self.success:
            return 0.0
        return self.shortest_path / max(self.path_length, self.shortest_path, 1e-12)


@dataclass(frozen=True)
class FamilyReport:
    family: str
    episodes: int
    successes: int
    success_rate: float
    success_ci: tuple[float, float]
    spl: float
    spl_ci: tuple[float, float]
    mean_steps: float


@dataclass
class EvalReport:
    config: EvalConfig
    families: list[FamilyReport]
    episodes: list[EvalEpisode] = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": asdict(self.config),
            "families": [asdict(f) for f in self.families],
            "episodes": [{**asdict(e), "spl": e.spl} for e in self.episodes],
        }


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    phat = successes / n
    denom = 1 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_interval(values: np.ndarray, seed: int, samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float]:
    """Percentile 95 % interval of the mean (seeded, so reruns give the same interval)."""
    if len(values) == 0:
        return (0.0, 0.0)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (samples, len(values)))].mean(axis=1)
    return (float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5)))


def make_policy(spec: str, env: LanguageTableEnv | None, seed: int, device: str = "cpu") -> Policy:
    """A built-in policy ("random", "oracle": both need `env`) or a trained checkpoint."""
    if spec == "random":
        return RandomPolicy(env.control_rate_hz, C.ACTION_LIMIT, (C.IMAGE_HEIGHT, C.IMAGE_WIDTH), seed=seed)
    if spec == "oracle":
        return OraclePolicy(env)
    path = Path(spec)
    if not path.exists():
        raise LtdataError(f"policy {spec!r} is neither {' nor '.join(BUILTIN_POLICIES)} "
                          "nor an existing checkpoint path")
    from ..policy.checkpoint import load_policy

    return load_policy(path, device=device)


def check_policy(policy: Policy, env: LanguageTableEnv) -> None:
    """Refuse a policy the environment cannot serve: other rate, unknown observation names, no image size.

    A policy trained at another image size gets the same camera rendered natively at its size."""
    check_rate(policy, env.control_rate_hz)
    known = set(env.observation_space.spaces)
    missing = [k for k in policy.observation_keys if k not in known]
    if missing:
        raise LtdataError(f"policy reads observation(s) {', '.join(missing)}; "
                          f"the simulator has {', '.join(sorted(known))}")
    size = tuple(policy.image_size)
    if SIM_RGB in policy.observation_keys and (len(size) != 2 or min(size) < 8):
        raise LtdataError(f"policy declares an image size of {size}; expected (height, width)")


# One environment (and checkpoint policy) per worker process, reused across its episodes.
_WORKER: dict[tuple, Any] = {}


def _worker_env(cfg: EvalConfig) -> LanguageTableEnv:
    key = ("env", cfg.block_set, cfg.control_rate_hz, cfg.mode)
    if key not in _WORKER:
        _WORKER[key] = LanguageTableEnv(EnvConfig(cfg.block_set, cfg.control_rate_hz, None, "none", mode=cfg.mode))
    return _WORKER[key]


def _worker_setup(cfg: EvalConfig, seed: int, factory: PolicyFactory | None) -> tuple[LanguageTableEnv, Policy]:
    """The worker's env (rendering only for a policy that reads `rgb`) and the episode's policy."""
    env = _worker_env(cfg)
    if factory is not None:
        policy = factory(env, seed)
    elif cfg.policy in BUILTIN_POLICIES:
        policy = make_policy(cfg.policy, env, seed, cfg.device)
    else:
        key = ("policy", cfg.policy, cfg.device)
        if key not in _WORKER:
            cpus = task_cpus()  # None in the caller's own process: its threads are the caller's business
            if cpus is not None:
                _share_cpu_threads(cpus)
            _WORKER[key] = make_policy(cfg.policy, None, seed, cfg.device)
        policy = _WORKER[key]
    env.rgb_observations = SIM_RGB in policy.observation_keys
    return env, policy


def _share_cpu_threads(cpus: float) -> None:
    """Give a worker's torch the cores its executor gave the task: batch-1 inference in several
    processes that each spin up every core's worth of threads is many times slower than one thread each."""
    import torch

    torch.set_num_threads(max(1, int(cpus)))


def start_episode(env: LanguageTableEnv, seed: int, family: str, delay_substeps: int = 0) -> dict[str, np.ndarray]:
    """Reset to the seeded episode and let the world run the lead-in an oracle demonstration of that seed
    records before its first command (`C.lead_in_substeps`), `delay_substeps` more (a robustness check's
    perturbation); the observation the policy starts from."""
    lead_in = C.lead_in_substeps(env.control_rate_hz) + delay_substeps
    return env.reset(seed=seed, options={"family": family, "lead_in_substeps": lead_in})[0]


@task_resources(num_cpus=1, memory_mb=1024)  # one env and one policy, batch-1 inference (docs/scale.md)
def run_episode(job: EpisodeJob) -> EvalEpisode:
    """One seeded episode: reset, act until success or max_steps."""
    cfg = job.config
    env, policy = _worker_setup(cfg, job.seed, job.factory)
    check_policy(policy, env)
    obs = start_episode(env, job.seed, job.family, cfg.start_delay_substeps)
    start = env.state()
    shortest = env.task.shortest_path(start)
    policy.reset(env.instruction)
    record = cfg.video_dir is not None and job.index < cfg.videos
    frames = [env.render()] if record else []
    path, success, steps = 0.0, False, 0
    target = start.target_xy
    native = tuple(policy.image_size) == (C.IMAGE_HEIGHT, C.IMAGE_WIDTH)
    for steps in range(1, cfg.max_steps + 1):  # noqa: B007 (the count is the result)
        view = {k: obs[k] for k in policy.observation_keys}
        if SIM_RGB in view and not native:
            view[SIM_RGB] = env.render_rgb(tuple(policy.image_size))
        obs, _, success, _, _ = env.step(policy.act(view))
        new_target = env.state().target_xy
        path += float(np.hypot(*(new_target - target)))
        target = new_target
        if record:
            frames.append(env.render())
        if success:
            break
    video = _write_video(Path(cfg.video_dir), job, frames, env.control_rate_hz) if record else None
    return EvalEpisode(job.family, job.index, job.seed, env.task.condition.label(), env.instruction, bool(success),
                         steps, path, shortest, video)


def _write_video(folder: Path, job: EpisodeJob, frames: list[np.ndarray], fps: float) -> str:
    from ..video import write_rgb_video

    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"{job.family}_{job.index:03d}.mp4"
    tmp = folder / f".{final.name}.{os.getpid()}.tmp.mp4"
    write_rgb_video(tmp, frames, int(round(fps)))
    os.replace(tmp, final)
    return str(final)


def evaluate(cfg: EvalConfig, progress: Callable[[EvalEpisode], None] | None = None,
             policy_factory: PolicyFactory | None = None, *, executor: Executor | None = None) -> EvalReport:
    """Run every (family, episode) job on `executor` (default: `cfg.workers` local processes);
    `policy_factory` overrides cfg.policy."""
    families = check_families(cfg.families)
    if cfg.episodes < 1 or cfg.max_steps < 1:
        raise LtdataError("--episodes and --max-steps must be at least 1")
    if cfg.start_delay_substeps < 0:
        raise LtdataError(f"start_delay_substeps must be >= 0, not {cfg.start_delay_substeps}")
    if policy_factory is None and cfg.policy not in BUILTIN_POLICIES:
        # Fail early and clearly (rate, keys, image size) before any worker starts.
        env, policy = _worker_setup(cfg, 0, None)
        check_policy(policy, env)
    executor = executor or LocalExecutor(cfg.workers)
    _check_paths(executor, cfg, policy_factory is None)
    jobs = [EpisodeJob(cfg, fam, i, policy_factory) for fam in families for i in range(cfg.episodes)]
    results = []
    for r in executor.map_unordered(run_episode, jobs):
        results.append(r)
        if progress is not None:
            progress(r)
    results.sort(key=lambda r: (families.index(r.family), r.index))
    return EvalReport(cfg, [_summarise(cfg, fam, [r for r in results if r.family == fam]) for fam in families], results)


def _check_paths(executor: Executor, cfg: EvalConfig, checkpoint: bool) -> None:
    """What the workers open: a checkpoint policy (read), the video folder (written)."""
    readable = [Path(cfg.policy)] if checkpoint and cfg.policy not in BUILTIN_POLICIES else []
    writable = [Path(cfg.video_dir)] if cfg.video_dir is not None else []
    executor.check_paths(readable, writable)


def _summarise(cfg: EvalConfig, family: str, results: list[EvalEpisode]) -> FamilyReport:
    n = len(results)
    wins = sum(r.success for r in results)
    spl = np.array([r.spl for r in results], float)
    seed = int(np.random.SeedSequence([cfg.seed, ALL_FAMILIES.index(family), 1 << 20]).generate_state(1)[0])
    return FamilyReport(family, n, wins, wins / n, wilson_interval(wins, n), float(spl.mean()),
                        bootstrap_interval(spl, seed), float(np.mean([r.steps for r in results])))
