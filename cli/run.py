"""`ltdata run` (a policy drives robots under a language console) and the robot half of `collect`
(an operator teleoperates robots while every session is recorded as raw episodes)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ltdata.errors import UsageError
from ltdata.robot.safety import SafetyConfig

from .common import console, out, print_table, require_policy_extras, user_errors


def _say(text: str) -> None:
    console.print(text, highlight=False, soft_wrap=True)  # never wrapped: the console URL must stay whole


def _summary(result) -> None:
    import numpy as np

    table = Table(title=f"session {result.session_id}")
    for col in ("robot", "ticks", "actions", "p50 tick err ms", "p99 tick err ms", "slow", "skipped", "watchdog",
                "stale"):
        table.add_column(col)
    for name, st in result.stats.items():
        err = np.array(st.tick_error_ns, float) / 1e6
        p50, p99 = (np.percentile(err, [50, 99]) if err.size else (float("nan"), float("nan")))
        table.add_row(name, str(st.ticks), str(st.actions_sent), f"{p50:.1f}", f"{p99:.1f}", str(st.slow_steps),
                      str(st.skipped_ticks), str(st.watchdog_fires), str(st.stale_frames))
    print_table(table)
    for ep in result.episodes:
        out.print(f"recorded {ep}", highlight=False)


def _spec(robot, camera, policy, rate, instruction, dry_run, max_speed, latency, family, seed, z_mm, speed, device):
    from ltdata.robot.setup import RunSpec

    xarm = {k: v for k, v in (("z_mm", z_mm), ("speed_mm_s", speed)) if v is not None}
    return RunSpec(robots=robot, cameras=camera, policy=policy, rate_hz=rate, instruction=instruction,
                   safety=SafetyConfig(max_speed_m_s=max_speed, dry_run=dry_run), camera_latency_s=latency,
                   family=None if family == "none" else family, seed=seed, xarm=xarm, device=device)


ROBOT = typer.Option(..., "--robot", help="[NAME=]sim or [NAME=]xarm:IP; repeat for several robots.")
CAMERA = typer.Option(["sim"], "--camera",
                      help="sim, realsense[:SERIAL], realsense-bag:PATH or opencv:N; one per robot, in order.")
MAX_SPEED = typer.Option(SafetyConfig.max_speed_m_s, "--max-speed", "--max-step",
                         help="Fastest setpoint motion (m/s, > 0); one tick moves at most this / the control rate.")
PORT = typer.Option(8765, help="Web console port on 127.0.0.1 (0 = any free one); bound before any robot starts.")


@user_errors
def run_command(
    policy: str = typer.Option(..., "--policy", help="Checkpoint directory, or random / oracle (sim only)."),
    robot: list[str] = ROBOT,
    camera: list[str] = CAMERA,
    instruction: str = typer.Option("", help="First instruction (default: the sim task's, else none)."),
    record: Path | None = typer.Option(None, "--record", help="Record every robot as raw episodes here."),
    operator: str = typer.Option("", help="Operator name for recordings (default: the login name)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Compute and show actions, never move."),
    max_speed: float = MAX_SPEED,
    rate: float | None = typer.Option(None, help="Control rate (Hz); default: the policy's (built-ins: 5)."),
    camera_latency: float = typer.Option(0.08, help="Camera latency model (s), as in training."),
    web: bool = typer.Option(True, "--web/--no-web", help="Serve the web console on localhost."),
    port: int = PORT,
    terminal: bool = typer.Option(True, "--terminal/--no-terminal", help="Read commands from this terminal."),
    duration: float | None = typer.Option(None, help="Stop after this many seconds."),
    family: str = typer.Option("block2block", help="Sim task family drawn at reset, or 'none'."),
    seed: int | None = typer.Option(None),
    z_mm: float | None = typer.Option(None, help="xArm: plane height (mm)."),
    speed: float | None = typer.Option(None, help="xArm: planner speed limit (mm/s)."),
    device: str = typer.Option("cpu", help="Torch device for a checkpoint policy."),
) -> None:
    """Run a policy on robots in real time under a language console (terminal + web page)."""
    require_policy_extras("ltdata run", policy, robot)
    from ltdata.robot.setup import run_session

    spec = _spec(robot, camera, policy, rate, instruction, dry_run, max_speed, camera_latency, family, seed, z_mm,
                 speed, device)
    result = run_session(spec, record_dir=record, operator_name=operator, web_port=port if web else None,
                         terminal=terminal, duration_s=duration, say=_say)
    _summary(result)


@user_errors
def collect_robot_command(
    robot: list[str] = ROBOT,
    camera: list[str] = CAMERA,
    out_dir: Path = typer.Option(..., "--out", "-o", help="Raw episodes are written here."),
    teleop: str = typer.Option("web", help="web (arrow keys/WASD on the page) or keyboard (this terminal)."),
    operator: str = typer.Option("", help="Operator name (default: the login name)."),
    speed: float = typer.Option(0.1, help="Teleop speed (m/s)."),
    rate: float = typer.Option(10.0, help="Teleop command rate (Hz)."),
    max_speed: float = MAX_SPEED,
    camera_latency: float = typer.Option(0.08, help="Camera latency model (s)."),
    port: int = PORT,
    terminal: bool = typer.Option(True, "--terminal/--no-terminal",
                                  help="Read console commands from this terminal (web teleop); with --no-terminal "
                                  "the session ends on the page's quit, --duration or Ctrl-C."),
    duration: float | None = typer.Option(None, help="Stop after this many seconds (default: until /quit or q)."),
    seed: int | None = typer.Option(None),
) -> None:
    """Teleoperate robots and record raw collect episodes, guided by random long-horizon prompts."""
    from ltdata.robot.setup import run_session
    from ltdata.robot.teleop import TeleopInput, keyboard_loop

    if teleop not in ("web", "keyboard"):
        raise UsageError("--teleop must be web or keyboard")  # one unwrapped line, like every usage error
    if teleop == "keyboard" and not terminal:
        raise UsageError("--teleop keyboard reads its keys from this terminal: drop --no-terminal or use --teleop web")
    spec = _spec(robot, camera, "teleop", rate, "", False, max_speed, camera_latency, "none", seed, None, None, "cpu")
    spec.teleop_speed_m_s = speed
    source = TeleopInput()

    def keys(session, op, web) -> None:
        import threading

        def on_key(ch: str) -> bool:
            if ch == "!":
                console.print(session.emergency_stop("keyboard").message(), highlight=False)
            elif ch == "p":
                console.print(f"prompt: {op.new_prompt()}", highlight=False)
            elif ch == "q":
                op.quit.set()
                return False
            return True

        console.print("WASD/arrows drive, p = new prompt, ! = e-stop, q = quit", highlight=False)
        threading.Thread(target=keyboard_loop, args=(source, on_key), daemon=True).start()

    result = run_session(spec, record_dir=out_dir, operator_name=operator, web_port=port,
                         terminal=terminal and teleop == "web", duration_s=duration, teleop=source, prompts=True,
                         say=_say,
                         on_started=keys if teleop == "keyboard" else None)
    _summary(result)
