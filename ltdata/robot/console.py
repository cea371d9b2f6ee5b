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
The web page: live camera per robot, instruction box (all or one robot), stop and e-stop buttons,
Escape = e-stop, arrow keys / WASD drive the arm when teleoperation is on. It is served on 127.0.0.1
behind ltdata/web (session token, Host/Origin checks, JSON only, bounded bodies); its e-stop reads no
body, so nothing a request carries can keep it from stopping every robot.
"""

from __future__ import annotations

import json
import math
import sys
import threading
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable, TextIO

import numpy as np

from ..errors import LtdataError
from ..web.security import BadRequest, json_object
from ..web.server import LocalServer
from .runner import Event, Session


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
                 teleop: Any = None):
        self.session = session
        self.draw_prompt = draw_prompt
        self.teleop = teleop  # a teleop.TeleopInput when `collect` drives arms by hand
        self.prompts: list[str] = []
        self.quit = threading.Event()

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


PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>ltdata run</title>
<style>body{font-family:sans-serif;margin:1em}.robot{display:inline-block;margin:.5em;vertical-align:top}
img{width:480px;border:1px solid #888}#log{font-family:monospace;font-size:12px;white-space:pre;height:12em;overflow:auto}
button.stop{background:#c00;color:#fff;font-weight:bold}</style></head><body>
<h3>ltdata run</h3><div id="prompt"></div>
<form id="f"><select id="who"><option value="all">all robots</option></select>
<input id="text" size="60" placeholder="instruction" autofocus><button>send</button>
<button type="button" class="stop" onclick="cmd('estop',{})">E-STOP all (Esc)</button>
<button type="button" onclick="cmd('stop',{robot:who.value})">stop</button>
<button type="button" onclick="cmd('resume',{robot:who.value})">resume</button></form>
<div id="robots"></div><div id="log"></div>
<script>
const who=document.getElementById('who'), robots=document.getElementById('robots');
async function cmd(verb, body){const r=await fetch('/api/'+verb,{method:'POST',body:JSON.stringify(body),
  headers:{'Content-Type':'application/json'}});
 const j=await r.json(); if(j.error) alert(j.error);
 else if(j.reply && verb!=='teleop') console.log(j.reply); return j;}
document.getElementById('f').onsubmit=e=>{e.preventDefault();const t=document.getElementById('text');
 cmd('instruct',{robot:who.value,text:t.value}); t.value='';};
function clearErr(n){ if(confirm('clean_error and re-enable '+n+'? The arm may move on resume.')) cmd('clear',{robot:n,confirm:true}); }
const keys={ArrowUp:[-1,0],KeyW:[-1,0],ArrowDown:[1,0],KeyS:[1,0],ArrowLeft:[0,-1],KeyA:[0,-1],ArrowRight:[0,1],KeyD:[0,1]};
let held=new Set(), teleop=false;
function drive(){ if(!teleop) return; let v=[0,0]; held.forEach(k=>{v[0]+=keys[k][0];v[1]+=keys[k][1];});
 cmd('teleop',{robot:who.value,vx:v[0],vy:v[1]}); }
document.addEventListener('keydown',e=>{ if(e.key==='Escape'){cmd('estop',{});return;}
 if(teleop && keys[e.code] && document.activeElement.id!=='text'){held.add(e.code);e.preventDefault();} });
document.addEventListener('keyup',e=>{ held.delete(e.code); });
setInterval(drive,100);
function robotBox(name){ const d=document.createElement('div'); d.className='robot';
 const b=document.createElement('b'); b.textContent=name; const img=document.createElement('img');
 const st=document.createElement('div'); st.className='st'; const c=document.createElement('button');
 c.textContent='clear error'; c.onclick=()=>clearErr(name); d.append(b,document.createElement('br'),img,st,c);
 robots.appendChild(d); const o=document.createElement('option'); o.value=o.textContent=name; who.appendChild(o);
 return d; }
const boxes={};
async function tick(){ const r=await fetch('/api/status'); if(!r.ok){document.getElementById('log').textContent=
  'console refused: '+(await r.json()).error; return;} const s=await r.json(); teleop=s.teleop;
 document.getElementById('prompt').textContent = s.prompt ? 'prompt: '+s.prompt : '';
 for(const r of s.robots){ const d=boxes[r.name]||(boxes[r.name]=robotBox(r.name));
  d.querySelector('img').src='/frame/'+encodeURIComponent(r.name)+'.jpg?'+Date.now();
  d.querySelector('.st').textContent=(r.halt||'running')+(r.reason?' ('+r.reason+')':'')+(r.holding?' (holding)':'')+
   (r.dry_run?' DRY-RUN':'')+(r.fault?' FAULT '+r.fault:'')+' | '+r.instruction+' | target '+r.target+
   ' | delta '+r.last_delta; }
 document.getElementById('log').textContent=s.events.join('\\n'); }
setInterval(tick,200);
</script></body></html>"""

ESTOP_PATH = "/api/estop"


class WebConsole:
    """The console as a local web page on `server` (bound already: see ltdata/web/server.py)."""

    def __init__(self, operator: Operator, server: LocalServer):
        self.operator = operator
        self.server = server
        self._recent: list[str] = []
        operator.session.events.listen(self._keep)

    @property
    def url(self) -> str:
        return self.server.url

    @staticmethod
    def bind(port: int, **limits: Any) -> LocalServer:
        """Bind the console's port (call before any robot starts); `limits`: LocalServer's body limits."""
        return LocalServer(port, bodyless_posts=frozenset({ESTOP_PATH}), **limits)

    def _keep(self, e: Event) -> None:
        self._recent = (self._recent + [f"{'[' + e.robot + '] ' if e.robot else ''}{e.kind}: {e.message}"])[-50:]

    def status(self) -> dict[str, Any]:
        st = self.operator.session.status()
        st["events"] = self._recent
        st["teleop"] = self.operator.teleop is not None
        st["prompt"] = self.operator.prompts[-1] if self.operator.prompts else ""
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
        from starlette.responses import HTMLResponse, JSONResponse, Response
        from starlette.routing import Route

        def page(request: Request) -> Response:
            return HTMLResponse(PAGE)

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
                                 Route(ESTOP_PATH, estop, methods=["POST"]),
                                 Route("/api/{verb}", command, methods=["POST"])])

    def start(self) -> None:
        self.server.start(self.app())

    def close(self) -> None:
        self.server.close()
