"""`ltdata eval`: the simulated Language-Table benchmark."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from ltdata.files import atomic_write_json
from ltdata.sim import constants as C

from .common import (
    build_executor,
    console,
    executor_option,
    out,
    parse_list,
    print_table,
    progress_bar,
    ray_address_option,
    require_policy_extras,
    user_errors,
    workers_option,
)


def _print_conditions(block_set: str, families: tuple[str, ...]) -> None:
    """`--list-conditions`: the paper's task conditions of the families, one a line."""
    from ltdata.sim.env import block_pool
    from ltdata.sim.tasks import conditions

    conds = conditions(block_pool(block_set)[0], families)
    for c in conds:
        out.print(c.label(), highlight=False, soft_wrap=True)
    console.print(f"{len(conds)} task conditions", highlight=False)


@user_errors
def eval_command(
    policy: str = typer.Option("oracle", "--policy", help="random | oracle | path to a trained checkpoint."),
    families: str = typer.Option(",".join(C.BENCHMARK_FAMILIES),
                                 help="Comma-separated task families (point2block too)."),
    episodes: int = typer.Option(C.DEFAULT_EPISODES, help="Episodes per family."),
    max_steps: int = typer.Option(C.DEFAULT_MAX_STEPS, help="Control steps before an episode counts as failed."),
    seed: int = typer.Option(0, help="Same seed -> same episodes and numbers, whatever --workers."),
    workers: int | None = workers_option("Episodes run in parallel processes."),
    executor: str | None = executor_option(),
    ray_address: str | None = ray_address_option(),
    block_set: str = typer.Option("BLOCK_8", help="BLOCK_4 | BLOCK_8 | REAL_8 | RANDOM_<k>."),
    control_rate: float = typer.Option(C.DEFAULT_CONTROL_RATE_HZ, help="Environment control rate (10 or 5 Hz)."),
    video_dir: Path | None = typer.Option(None, help="Write MP4s (instruction overlaid) of the first --videos "
                                          "episodes per family here."),
    videos: int = typer.Option(1, help="Episodes per family recorded when --video-dir is set."),
    device: str = typer.Option("cpu", help="Device for checkpoint policies."),
    out_path: Path | None = typer.Option(None, "--out", "-o", help="Write the full report (every episode) as JSON."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    list_conditions: bool = typer.Option(False, "--list-conditions",
                                         help="Print the paper's task conditions and exit."),
) -> None:
    """Evaluate a policy in the simulator: success rate (Wilson 95 % CI) and SPL (bootstrap CI) per family."""
    require_policy_extras("ltdata eval", policy, ["sim"])
    from ltdata.sim.evaluate import EvalConfig, evaluate

    fams = tuple(parse_list(families))
    if list_conditions:
        _print_conditions(block_set, fams)
        return
    ex = build_executor(executor, ray_address, workers)
    cfg = EvalConfig(policy=policy, families=fams, episodes=episodes, max_steps=max_steps, seed=seed,
                     workers=workers or 1, block_set=block_set, control_rate_hz=control_rate,
                     video_dir=str(video_dir) if video_dir else None, videos=videos, device=device)
    with progress_bar() as bar:
        task = bar.add_task("episodes", total=len(fams) * episodes, extra="")
        wins = [0]

        def on_result(r) -> None:
            wins[0] += r.success
            bar.update(task, advance=1, extra=f"{wins[0]} successes")

        report = evaluate(cfg, progress=on_result, executor=ex)
    data = report.to_dict()
    if out_path is not None:
        atomic_write_json(out_path, data)
    if as_json:
        out.print_json(json.dumps({"config": data["config"], "families": data["families"]}))
        return
    table = Table(title=f"policy {policy} on {block_set}, {episodes} episodes/family, <= {max_steps} steps, "
                        f"seed {seed}")
    for col in ("family", "success", "95% CI", "SPL", "95% CI", "mean steps"):
        table.add_column(col)
    for f in report.families:
        table.add_row(f.family, f"{f.success_rate:.1%}", f"{f.success_ci[0]:.1%}-{f.success_ci[1]:.1%}",
                      f"{f.spl:.3f}", f"{f.spl_ci[0]:.3f}-{f.spl_ci[1]:.3f}", f"{f.mean_steps:.1f}")
    print_table(table)
