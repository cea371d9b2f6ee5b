"""`ltdata collect`: record collect episodes, simulated (`--sim`) or on real robots (`--robot`)."""

from __future__ import annotations

import json
from pathlib import Path

import click
import typer
from typer.core import TyperCommand

from ltdata.errors import LtdataError
from ltdata.extras import require_extra

from .common import (
    build_executor,
    console,
    counts_text,
    executor_option,
    out,
    parse_list,
    parse_size,
    progress_bar,
    ray_address_option,
    user_errors,
    workers_option,
)

SIM_ONLY = ("minutes", "episode_minutes", "size", "latency", "jitter", "drop_rate", "labels", "noisy_share",
            "block_set", "workers", "executor", "ray_address", "as_json", "policy", "families", "episodes", "max_steps",
            "keep_failures", "action_noise", "rollouts")
ORACLE_ONLY = ("families", "episodes", "max_steps", "keep_failures", "action_noise", "rollouts")
PLAY_ONLY = ("minutes", "episode_minutes", "labels", "noisy_share")


def collect_sim(out_dir: Path, cfg, executor, as_json: bool) -> dict:
    """Run the simulated collection on `executor` with a progress bar; print and return its summary."""
    from ltdata.sim.collect import LABELS_DIR, RAW_DIR, CollectTruth, collect, success_agreement

    plan = cfg.validate().episode_plan()
    executor.check_paths([], [out_dir])  # workers write the episodes and labels
    with progress_bar() as bar:
        task = bar.add_task("collecting simulated play", total=len(plan), extra="")
        done = [0.0]

        def on_episode(result) -> None:
            done[0] += result.sim_s / 60
            bar.update(task, advance=1, extra=f"{done[0]:.2f} sim min")

        report = collect(out_dir, cfg, executor=executor, progress=on_episode)
    summary = report.summary()
    agree = total = 0
    for ep in report.episodes:
        a, n = success_agreement(CollectTruth.load(report.out / RAW_DIR / ep.episode_id))
        agree, total = agree + a, total + n
    summary["success_flag_agreement"] = round(agree / total, 4) if total else None
    if as_json:
        out.print_json(json.dumps(summary))
        return summary
    wall = sum(e.wall_s for e in report.episodes if not e.resumed)
    console.print(
        f"[green]collected[/] {summary['episodes']} episode(s), {summary['sim_minutes']:g} sim min "
        f"(resumed {summary['resumed']}, {wall:.1f} s wall, {100 * summary['render_share']:.0f} % rendering): "
        f"{summary['behaviours']} behaviours ({counts_text(summary['outcomes'])}), {summary['labels']} labels "
        f"-> {report.out}",
        highlight=False)
    if total:
        console.print(f"success flags agree with the family rules on the stored states: {agree}/{total}",
                      highlight=False)
    console.print(f"next: ltdata ingest {report.out / RAW_DIR} --out STORE --pipeline language_table_sim "
                  "--camera-latency auto\n"
                  f"      ltdata relabel-join STORE {report.out / LABELS_DIR}/*.csv", highlight=False)
    return summary


def collect_oracle_sim(out_dir: Path, cfg, executor, as_json: bool) -> dict:
    """Record oracle demonstrations on `executor` with a progress bar; print and return the summary."""
    from ltdata.sim.collect import LABELS_DIR, RAW_DIR
    from ltdata.sim.oracle_collect import collect_oracle

    plan = cfg.validate().plan()
    executor.check_paths([], [out_dir])  # workers write the episodes and labels
    with progress_bar() as bar:
        task = bar.add_task("oracle demonstrations", total=len(plan), extra="")
        wins = [0]

        def on_episode(result) -> None:
            wins[0] += result.success
            bar.update(task, advance=1, extra=f"{wins[0]} successes")

        report = collect_oracle(out_dir, cfg, executor=executor, progress=on_episode)
    summary = report.summary()
    if as_json:
        out.print_json(json.dumps(summary))
        return summary
    per = ", ".join(f"{f} {v['successes']}/{v['episodes']}" for f, v in summary["families"].items())
    console.print(f"[green]collected[/] {summary['episodes']} oracle episode(s) (resumed {summary['resumed']}): "
                  f"successes {per}; {summary['labels']} labelled"
                  + ("" if cfg.keep_failures else " (failures kept out of the labels)") + f" -> {report.out}",
                  highlight=False)
    console.print(f"next: ltdata ingest {report.out / RAW_DIR} --out STORE --pipeline language_table_sim "
                  "--camera-latency auto\n"
                  f"      ltdata relabel-join STORE {report.out / LABELS_DIR}/*.csv\n"
                  "      ltdata publish STORE --out DATASET && ltdata replay DATASET", highlight=False)
    return summary


ROBOT_PROG = "ltdata collect --robot"


def _robot_recorder() -> click.Command:
    """The robot recorder (cli/run.py) as its own command, with the plain help of the main app."""
    from typer.main import get_command

    from .run import collect_robot_command

    sub = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
    sub.command()(collect_robot_command)
    return get_command(sub)


class CollectCommand(TyperCommand):
    """`collect`, whose `--help` is the robot recorder's when `--robot` is on the line (its flags are the
    recorder's, not the simulator's)."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        line = args[:args.index("--")] if "--" in args else args
        wants_help = any(a in ctx.help_option_names for a in line)
        if wants_help and any(a == "--robot" or a.startswith("--robot=") for a in line):
            _robot_recorder().main(args=["--help"], prog_name=ROBOT_PROG, standalone_mode=False)
            ctx.exit(0)
        return super().parse_args(ctx, args)


def _collect_robot(ctx: typer.Context, robot: list[str], out_dir: Path) -> None:
    """Hand over to the robot recorder with the flags it owns."""
    defaults = {p.name: p.default for p in ctx.command.params}
    given = [f"--{name.replace('_', '-')}" for name in SIM_ONLY if ctx.params[name] != defaults[name]]
    if given:
        raise LtdataError(f"{', '.join(given)} only apply to --sim collections")
    args = [a for r in robot for a in ("--robot", r)] + ["--out", str(out_dir), *ctx.args]
    if ctx.params["seed"] != defaults["seed"]:
        args += ["--seed", str(ctx.params["seed"])]
    _robot_recorder().main(args=args, prog_name=ROBOT_PROG)


@user_errors
def collect_command(
    ctx: typer.Context,
    sim: bool = typer.Option(False, "--sim", help="Collect simulated play (scripted operator, ground truth kept)."),
    robot: list[str] = typer.Option([], "--robot", help="Record on real robots instead: [NAME=]xarm:IP (repeat); "
                                    "the recorder's own flags (--camera, --teleop, --no-terminal, ...) "
                                    "follow; `ltdata collect --robot --help` lists them."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Output folder: raw/ episodes and labels/ (sim)."),
    minutes: float = typer.Option(1.0, help="Simulated minutes in total."),
    episode_minutes: float = typer.Option(10.0, help="Longest episode (minutes); the total is split evenly."),
    size: str = typer.Option("320x180", help="Camera size WIDTHxHEIGHT (640x360 is the real camera's)."),
    latency: float = typer.Option(0.08, help="Camera latency (s) added to capture times."),
    jitter: float = typer.Option(0.005, help="Std of the zero-mean receive-time jitter (s)."),
    drop_rate: float = typer.Option(0.02, help="Share of camera frames never received."),
    labels: int = typer.Option(24, help="Hindsight labels per episode (half short, half medium horizon)."),
    noisy_share: float = typer.Option(0.1, help="Share of labels with a typo or stray punctuation."),
    block_set: str = typer.Option("BLOCK_8", help="BLOCK_4 | BLOCK_8 | REAL_8 | RANDOM_<k>."),
    policy: str = typer.Option("play", help="play (scripted play, hindsight labels) | oracle (task-conditioned "
                               "demonstrations, one label each; the evaluator's seeds)."),
    families: str = typer.Option("block2block", help="Oracle: comma-separated task families."),
    episodes: int = typer.Option(10, help="Oracle: episodes per family."),
    max_steps: int = typer.Option(200, help="Oracle: control steps before an episode counts as failed."),
    keep_failures: bool = typer.Option(False, "--keep-failures", help="Oracle: label failed episodes too."),
    action_noise: float = typer.Option(0.0, help="Oracle: std (m) of noise on each executed command (DART); 0: off."),
    rollouts: int = typer.Option(1, help="Oracle: recordings of each episode's seed (needs --action-noise)."),
    seed: int = typer.Option(0, help="Everything (layouts, play, camera noise, labels) follows from it."),
    workers: int | None = workers_option("Episodes simulated in parallel."),
    executor: str | None = executor_option(),
    ray_address: str | None = ray_address_option(),
    as_json: bool | None = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Record raw collect episodes: simulated play with hindsight labels (--sim) or teleoperation (--robot)."""
    if sim == bool(robot):
        raise LtdataError("choose one of --sim or --robot")
    if robot:
        _collect_robot(ctx, robot, out_dir)
        return
    if ctx.args:
        raise LtdataError(f"unknown option(s) for --sim: {' '.join(ctx.args)}")
    require_extra("pybullet", "sim", "ltdata collect --sim")
    from ltdata.sim.collect import CollectConfig
    from ltdata.sim.oracle_collect import OracleCollectConfig

    if policy not in ("play", "oracle"):
        raise LtdataError(f"--policy {policy!r}: choose play or oracle")
    defaults = {p.name: p.default for p in ctx.command.params}
    wrong = ORACLE_ONLY if policy == "play" else PLAY_ONLY
    given = [f"--{name.replace('_', '-')}" for name in wrong if ctx.params[name] != defaults[name]]
    if given:
        raise LtdataError(f"{', '.join(given)} do not apply to --policy {policy}")
    w, h = parse_size(size, "--size")
    cfg = CollectConfig(minutes=minutes, episode_minutes=episode_minutes, width=w, height=h, latency_s=latency,
                        jitter_s=jitter, drop_rate=drop_rate, labels_per_episode=labels, noisy_share=noisy_share,
                        block_set=block_set, seed=seed)
    ex = build_executor(executor, ray_address, workers)
    if policy == "oracle":
        oracle = OracleCollectConfig(tuple(parse_list(families)), episodes, max_steps, keep_failures, recorder=cfg,
                                     action_noise=action_noise, rollouts=rollouts)
        collect_oracle_sim(out_dir, oracle, ex, bool(as_json))
    else:
        collect_sim(out_dir, cfg, ex, bool(as_json))


# Unknown flags are the robot recorder's: collect them for it.
COLLECT_CONTEXT = {"allow_extra_args": True, "ignore_unknown_options": True}
