"""The operator's consoles: a terminal prompt and a web page on localhost, both over one `Session`.

Command language (terminal lines; the web page sends the same commands as JSON):
  some text               instruction for every robot
  @NAME some text         instruction for one robot
  /stop [NAME]            hold and stop following the policy    /resume [NAME]   follow it again
  /estop  or  !           emergency stop of EVERY robot (a name is ignored; then /clear NAME, confirmed,
                          and /resume)
  /clear NAME             clean_error + re-enable, after a y/N confirmation
  /status   /prompt (a new long-horizon prompt)   /quit
Ctrl-C in the terminal is the keyboard e-stop: every arm stops, then the session ends.
The web page (static/console.*): live camera and a coloured state per robot, a recording indicator, the
key hints, instruction box (all or one robot), stop and e-stop buttons; Escape = e-stop from anywhere,
arrow keys / WASD drive the arm when teleoperation is on (never while the text box has the focus, which
it only gets on `i` or a click, and gives back on Enter). It is served on 127.0.0.1
behind ltdata/web (session token, Host/Origin checks, JSON only, bounded bodies); its e-stop reads no
body, so nothing a request carries can keep it from stopping every robot.
"""

from __future__ import annotations

import json
import math
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from ..errors import LtdataError
from ..web.security import BadRequest, json_object
from ..web.server import LocalServer
from .events import Event
from .session import Session
from .timebase import now_ns


@dataclass(frozen=True)
class Command:
    verb: str  # instruct | stop | resume | estop | clear | status | prompt | quit
    robot: str | None = None
    text: str = ""


VERBS = ("stop", "resume", "estop", "clear", "status", "prompt", "quit")


def parse_command(line: str) -> Command | None:
    """One console line as a command (None for a blank line)."""
    line = line.strip()
    if not line:
        return None
    if line == "!":
        return Command("estop")
    if line.startswith("/"):
        verb, _, rest = line[1:].partition(" ")
        if verb not in VERBS:
            raise LtdataError(f"unknown command /{verb}; commands: {', '.join('/' + v for v in VERBS)}")
        robot = rest.strip() or None
        if verb == "clear" and robot is None:
            raise LtdataError("/clear needs a robot name")
        return Command(verb, robot)
    if line.startswith("@"):
        robot, _, text = line[1:].partition(" ")
        if not text.strip():
            raise LtdataError(f"no instruction after @{robot}")
        return Command("instruct", robot, text)
    return Command("instruct", None, line)


class Operator:
    """Runs commands on a session; shared by both consoles. `prompt` draws long-horizon prompts."""

    def __init__(self, session: Session, draw_prompt: Callable[[], str] | None = None,
                 teleop: Any = None, policy: str = ""):
        self.session = session
        self.draw_prompt = draw_prompt
        self.teleop = teleop  # a teleop.TeleopInput when `collect` drives arms by hand
        self.policy = policy  # what the page's title names
        self.prompts: list[str] = []
        self.recorders: list[Any] = []  # recorder.Recorder per robot while the session records
        self.recording_since_ns = 0
        self.quit = threading.Event()

    def record(self, recorders: list[Any]) -> None:
        """The recorders the consoles report on (frames written, dropped) from now on."""
        self.recorders, self.recording_since_ns = list(recorders), now_ns()

    def recording(self) -> dict[str, Any]:
        robots = {r.runner.name: {"episode": r.episode_id, "frames": r.frames_written, "dropped": r.dropped_frames}
                  for r in self.recorders}
        elapsed = (now_ns() - self.recording_since_ns) / 1e9 if robots else 0.0
        return {"on": bool(robots), "elapsed_s": round(elapsed, 1), "robots": robots}

    def new_prompt(self) -> str:
        if self.draw_prompt is None:
            return ""
        text = self.draw_prompt()
        self.prompts.append(text)
        self.session.events.add("", "prompt", text)
        return text

    def execute(self, cmd: Command, source: str, confirmed: bool = False) -> str:
        s = self.session
        if cmd.verb == "instruct":
            s.instruct(cmd.text, cmd.robot, source=source)
            return ""
        if cmd.verb == "stop":
            s.stop(cmd.robot)
        elif cmd.verb == "resume":
            return "; ".join(s.resume(cmd.robot))
        elif cmd.verb == "estop":
            return s.emergency_stop(source).message()
        elif cmd.verb == "clear":
            return s.clear(cmd.robot, confirmed)
        elif cmd.verb == "status":
            return json.dumps(s.status()["robots"], indent=1)
        elif cmd.verb == "prompt":
            return self.new_prompt() or "no prompt generator in this session"
        elif cmd.verb == "quit":
            self.quit.set()
        return ""


class TerminalConsole:
    """Reads commands from a text stream (stdin) on a thread and prints session events."""

    def __init__(self, operator: Operator, stdin: TextIO = sys.stdin, stdout: TextIO = sys.stdout):
        self.operator = operator
        self.stdin, self.stdout = stdin, stdout
        self._lock = threading.Lock()
        operator.session.events.listen(self._show)
        self._thread = threading.Thread(target=self._loop, name="console", daemon=True)

    def _say(self, text: str) -> None:
        with self._lock:
            self.stdout.write(text + "\n")
            self.stdout.flush()

    def _show(self, e: Event) -> None:
        who = f"[{e.robot}] " if e.robot else ""
        self._say(f"{who}{e.kind}: {e.message}")

    def start(self) -> None:
        self._say("type an instruction (all robots), @NAME text (one robot), /stop, /estop or !, /clear NAME, "
                  "/resume, /status, /prompt, /quit; Ctrl-C = e-stop")
        self._thread.start()

    def _loop(self) -> None:
        for line in self.stdin:
            try:
                cmd = parse_command(line)
                if cmd is None:
                    continue
                confirmed = False
                if cmd.verb == "clear":
                    self._say(f"clean_error and re-enable {cmd.robot}? the arm may move on resume [y/N]")
                    confirmed = self.stdin.readline().strip().lower() in ("y", "yes")
                reply = self.operator.execute(cmd, "terminal", confirmed)
                if reply:
                    self._say(reply)
            except LtdataError as exc:
                self._say(f"error: {exc}")
            if self.operator.quit.is_set():
                return
        self.operator.quit.set()  # end of input ends the session


def encode_jpeg(rgb: np.ndarray) -> bytes:
    """One RGB frame as JPEG bytes (PyAV's MJPEG encoder: no extra dependency)."""
    import av

    codec = av.CodecContext.create("mjpeg", "w")
    codec.width, codec.height = rgb.shape[1], rgb.shape[0]
    codec.pix_fmt = "yuvj420p"
    codec.time_base = Fraction(1, 30)
    frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24").reformat(format="yuvj420p")
    return b"".join(bytes(p) for p in codec.encode(frame)) + b"".join(bytes(p) for p in codec.encode(None))


STATIC_DIR = Path(__file__).with_name("static")  # the page: console.html, .css, .js

ESTOP_PATH = "/api/estop"
RECENT_EVENTS = 50  # the page's event log


class WebConsole:
    """The console as a local web page on `server` (bound already: see ltdata/web/server.py)."""

    def __init__(self, operator: Operator, server: LocalServer):
        self.operator = operator
        self.server = server
        self._recent: list[Event] = operator.session.events.recent(RECENT_EVENTS)  # what came before the page
        self._started_ns = self._recent[0].time_ns if self._recent else now_ns()  # the page's times count from here
        operator.session.events.listen(self._keep)

    @property
    def url(self) -> str:
        return self.server.url

    @staticmethod
    def bind(port: int, **limits: Any) -> LocalServer:
        """Bind the console's port (call before any robot starts); `limits`: LocalServer's body limits."""
        return LocalServer(port, bodyless_posts=frozenset({ESTOP_PATH}), **limits)

    def _keep(self, e: Event) -> None:
        self._recent = (self._recent + [e])[-RECENT_EVENTS:]

    def _event(self, e: Event) -> dict[str, str]:
        """One event for the page, its time as minutes:seconds since the session's first event."""
        m, s = divmod(max(0, round((e.time_ns - self._started_ns) / 1e9)), 60)
        return {"age": f"+{m}:{s:02d}", "robot": e.robot, "kind": e.kind, "message": e.message}

    def status(self) -> dict[str, Any]:
        op = self.operator
        st = op.session.status()
        st["events"] = [self._event(e) for e in self._recent]
        st["teleop"] = op.teleop is not None
        st["mode"] = "collect" if op.teleop is not None else "run"
        st["policy"] = op.policy
        st["prompts"] = op.draw_prompt is not None
        st["prompt"] = op.prompts[-1] if op.prompts else ""
        st["recording"] = op.recording()
        return st

    def estop(self) -> dict[str, Any]:
        """Every robot, whatever the request said (its body is never read)."""
        report = self.operator.session.emergency_stop("web")
        return {"ok": not report.failed, "reply": report.message(), "stopped": list(report.stopped),
                "failed": report.failed}

    def post(self, verb: str, body: dict[str, Any]) -> dict[str, Any]:
        robot = body.get("robot") or None
        if robot is not None and not isinstance(robot, str):
            raise LtdataError(f"robot must be a name, got {type(robot).__name__}")
        if verb == "teleop":
            if self.operator.teleop is None:
                raise LtdataError("teleoperation is off in this session")
            vx, vy = (body.get(k, 0) for k in ("vx", "vy"))
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (vx, vy)):
                raise LtdataError("teleop: vx and vy must be finite numbers")
            self.operator.session.targets(robot)  # an unknown name is an error, not a silent no-op
            self.operator.teleop.set_velocity(robot, float(vx), float(vy))
            return {"ok": True}
        if verb == "instruct":
            text = body.get("text", "")
            if not isinstance(text, str):
                raise LtdataError(f"instruction text must be a string, got {type(text).__name__}")
            cmd = Command("instruct", robot, text)
        elif verb in VERBS and verb != "estop":
            if verb == "clear" and robot is None:
                raise LtdataError("clear needs a robot name")
            cmd = Command(verb, robot)
        else:
            raise LtdataError(f"unknown command {verb!r}")
        reply = self.operator.execute(cmd, "web", confirmed=body.get("confirm") is True)
        return {"ok": not reply or verb in ("status", "prompt"), "reply": reply}

    def app(self) -> Any:
        """The Starlette app: the page, status, camera frames, the e-stop and the other commands."""
        from starlette.applications import Starlette
        from starlette.concurrency import run_in_threadpool
        from starlette.requests import Request
        from starlette.responses import FileResponse, JSONResponse, Response
        from starlette.routing import Mount, Route
        from starlette.staticfiles import StaticFiles

        def page(request: Request) -> Response:
            return FileResponse(STATIC_DIR / "console.html", media_type="text/html")

        def status(request: Request) -> Response:
            return JSONResponse(self.status())

        def frame(request: Request) -> Response:
            robot = self.operator.session.robots.get(request.path_params["robot"])
            latest = robot.camera.latest() if robot else None
            if latest is None:
                return JSONResponse({"error": "no such robot or no frame yet"}, 404)
            return Response(encode_jpeg(latest.rgb), media_type="image/jpeg")

        def estop(request: Request) -> Response:
            return JSONResponse(self.estop())

        async def command(request: Request) -> Response:
            try:
                body = json_object(await request.body())
                return JSONResponse(await run_in_threadpool(self.post, request.path_params["verb"], body))
            except BadRequest as exc:
                return JSONResponse({"error": str(exc)}, exc.status)
            except LtdataError as exc:
                return JSONResponse({"error": str(exc)}, 400)

        return Starlette(routes=[Route("/", page), Route("/api/status", status), Route("/frame/{robot}.jpg", frame),
                                 Mount("/static", StaticFiles(directory=STATIC_DIR)),
                                 Route(ESTOP_PATH, estop, methods=["POST"]),
                                 Route("/api/{verb}", command, methods=["POST"])])

    def start(self) -> None:
        self.server.start(self.app())

    def close(self) -> None:
        self.server.close()
