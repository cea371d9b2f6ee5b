"""The HTTP API and page of `ltdata annotate` / `ltdata view` (starlette; served by ``ltdata/web``).

Every request passes ``ltdata/web``'s guard first (per-session token, Host and Origin checks, JSON
POST bodies of bounded size). The API::

    GET  /api/session                           mode, annotator, quota and horizon thresholds
    GET  /api/episodes                          the list (annotate: progress per annotator and horizon)
    GET  /api/episodes/{id}                     frame count, frame times, size, how frames are served
    GET  /api/episodes/{id}/frames/{k}.jpg      frame k of the player
    GET  /api/episodes/{id}/labels              every annotator's labels (annotate)
    POST /api/episodes/{id}/labels              add, or edit one's own: {label_id?, start_frame, end_frame, instruction}
    POST /api/episodes/{id}/labels/delete       {label_id}, one's own
    POST /api/clean                             {text} -> the text as relabel-join will store it
    GET  /api/episodes/{id}/steps | segments | sync | sync_qa.png    (view)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from ..config import AnnotateConfig, LabelsConfig
from ..errors import InputError, LtdataError, RejectError
from ..extras import require_extra
from ..labels.text import clean_with_spec, cleaning_spec
from ..web.security import BadRequest, json_object
from .catalog import LeRobotCatalog, StoreCatalog
from .labellog import Label, LabelLog, LabelRefused

STATIC_DIR = Path(__file__).with_name("static")


def horizon(duration_s: float, cfg: AnnotateConfig) -> str:
    """Which quota a label of this length counts for: short, medium, or neither ("long")."""
    if duration_s <= cfg.short_max_s:
        return "short"
    return "medium" if duration_s <= cfg.medium_max_s else "long"


@dataclass
class Session:
    """What one server shows: a catalog, and for annotate the annotator, their label log and the rules."""

    catalog: StoreCatalog | LeRobotCatalog
    mode: str  # "annotate" | "view"
    annotator: str = ""
    labels: LabelLog | None = None
    quota: AnnotateConfig = dataclasses.field(default_factory=AnnotateConfig)
    labels_config: LabelsConfig = dataclasses.field(default_factory=LabelsConfig)
    text_spec: dict[str, Any] | None = None  # the cleaning relabel-join applies (recorded, else the pipeline's)

    def __post_init__(self) -> None:
        if self.text_spec is None:
            self.text_spec = cleaning_spec(self.labels_config.nfkc, self.labels_config.lowercase)

    # -- text

    def clean(self, texts: list[str]) -> list[str]:
        return clean_with_spec(pa.array(texts, pa.string()), self.text_spec).to_pylist() if texts else []

    def text_check(self, text: str) -> dict[str, Any]:
        cleaned = self.clean([text])[0]
        limit = self.labels_config.max_instruction_bytes
        problem = ("nothing is left after cleaning (relabel-join would reject it as empty_text)" if not cleaned else
                   f"{len(cleaned.encode())} bytes after cleaning; relabel-join accepts at most {limit}"
                   if len(cleaned.encode()) > limit else "")
        return {"text": text, "cleaned": cleaned, "problem": problem}

    # -- labels

    def _log(self) -> LabelLog:
        if self.labels is None:
            raise BadRequest("this server is read-only (ltdata view)", 403)
        return self.labels

    def label_view(self, labels: list[Label]) -> list[dict[str, Any]]:
        cleaned = self.clean([lb.instruction for lb in labels])
        return [{**lb.to_dict(), "cleaned": c, "horizon": horizon(lb.duration_s, self.quota),
                 "mine": lb.annotator == self.annotator}
                for lb, c in zip(labels, cleaned)]

    def episode_labels(self, episode_id: str) -> list[dict[str, Any]]:
        self.catalog.check(episode_id)
        return self.label_view(self._log().labels(episode_id))

    def progress(self, episode_id: str) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for lb in self._log().labels(episode_id):
            counts = out.setdefault(lb.annotator, {"short": 0, "medium": 0, "long": 0})
            counts[horizon(lb.duration_s, self.quota)] += 1
        return out

    def put_label(self, episode_id: str, body: dict[str, Any]) -> dict[str, Any]:
        log = self._log()
        ep = self.catalog.episode(episode_id)
        try:
            start, end = int(body["start_frame"]), int(body["end_frame"])
            text = body["instruction"]
        except (KeyError, TypeError, ValueError) as exc:
            raise BadRequest(f"a label needs integer start_frame, end_frame and an instruction: {exc}") from None
        if not isinstance(text, str):
            raise BadRequest("instruction must be a string")
        n = ep["n_frames"]
        if not 0 <= start < end < n:
            raise BadRequest(f"frames {start}..{end}: a label needs 0 <= start < end <= {n - 1}")
        check = self.text_check(text)
        if check["problem"]:
            raise BadRequest(f"instruction {text!r:.80}: {check['problem']}")
        label_id = body.get("label_id") or None
        if label_id is not None and not isinstance(label_id, str):
            raise BadRequest("label_id must be a string")
        duration = (ep["video_ms"][end] - ep["video_ms"][start]) / 1000.0
        log.put(episode_id, self.annotator, start, end, text, duration, label_id)
        return {"labels": self.episode_labels(episode_id)}

    def delete_label(self, episode_id: str, body: dict[str, Any]) -> dict[str, Any]:
        log = self._log()
        self.catalog.check(episode_id)
        label_id = body.get("label_id")
        if not isinstance(label_id, str) or not label_id:
            raise BadRequest("delete needs a label_id")
        log.delete(episode_id, self.annotator, label_id)
        return {"labels": self.episode_labels(episode_id)}

    # -- the list

    def episodes(self) -> list[dict[str, Any]]:
        rows = self.catalog.episodes()
        if self.mode == "annotate":
            for r in rows:
                r["progress"] = self.progress(r["id"])
        return rows

    def info(self) -> dict[str, Any]:
        return {"mode": self.mode, "annotator": self.annotator, "kind": self.catalog.kind, "name": self.catalog.name,
                "quota": dataclasses.asdict(self.quota), "text_cleaning": self.text_spec}


def _json(value: Any, status: int = 200):
    from starlette.responses import JSONResponse

    return JSONResponse(value, status_code=status)


def _guarded(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Run a handler in the thread pool; ltdata errors become JSON answers that say why."""
    from starlette.concurrency import run_in_threadpool

    async def endpoint(request):
        try:
            body = json_object(await request.body()) if request.method == "POST" else None
            args = [request.path_params[k] for k in ("eid", "k") if k in request.path_params]
            result = await run_in_threadpool(fn, *args, *([body] if body is not None else []))
        except BadRequest as exc:
            return _json({"error": str(exc)}, exc.status)
        except LabelRefused as exc:
            return _json({"error": str(exc)}, 409)
        except RejectError as exc:  # a frame that cannot be decoded, a record that is not there
            return _json({"error": str(exc)}, 422)
        except InputError as exc:
            return _json({"error": str(exc)}, 404)
        except LtdataError as exc:
            return _json({"error": str(exc)}, 400)
        if isinstance(result, bytes):
            from starlette.responses import Response

            media = "image/png" if result[:4] == b"\x89PNG" else "image/jpeg"
            return Response(result, media_type=media, headers={"cache-control": "private, max-age=3600"})
        return _json(result)

    return endpoint


def build_app(session: Session):
    """The ASGI app (without the guard: `ltdata.web.server.LocalServer` puts it in front)."""
    Starlette = require_extra("starlette.applications", "web", "ltdata annotate / view").Starlette
    from starlette.responses import FileResponse, Response
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    cat = session.catalog

    def qa_png(eid: str) -> bytes:
        if not isinstance(cat, StoreCatalog):
            raise InputError("only a store has sync QA pictures")
        cat.check(eid)
        path = cat.store.episode_files(eid).sync_qa
        if not path.exists():
            raise InputError(f"{path}: no QA picture (ingest ran with QA plots off)")
        return path.read_bytes()

    routes = [
        Route("/", lambda request: FileResponse(STATIC_DIR / "index.html")),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        Route("/api/session", _guarded(session.info)),
        Route("/api/episodes", _guarded(session.episodes)),
        Route("/api/episodes/{eid}", _guarded(cat.episode)),
        Route("/api/episodes/{eid}/frames/{k:int}.jpg", _guarded(cat.jpeg)),
        Route("/api/episodes/{eid}/steps", _guarded(cat.steps)),
        Route("/api/episodes/{eid}/segments", _guarded(cat.segments)),
        Route("/api/episodes/{eid}/sync", _guarded(cat.sync)),
        Route("/api/episodes/{eid}/sync_qa.png", _guarded(qa_png)),
        Route("/api/episodes/{eid}/labels", _guarded(session.episode_labels)),
        Route("/api/episodes/{eid}/labels", _guarded(session.put_label), methods=["POST"]),
        Route("/api/episodes/{eid}/labels/delete", _guarded(session.delete_label), methods=["POST"]),
        Route("/api/clean", _guarded(lambda body: session.text_check(str(body.get("text", "")))), methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC_DIR)),
    ]
    return Starlette(routes=routes)


def annotate_session(store_dir: str | Path, annotator: str, overrides: dict[str, Any] | None = None) -> Session:
    """The session of `ltdata annotate`: the store's pipeline (plus `--set` overrides) gives the quota,
    the horizon thresholds and the label cleaning; label files left stale by a crash are compacted."""
    from ..config import apply_overrides, parse_pipeline
    from ..ids import check_id
    from ..store import Store

    check_id(annotator, "--annotator")
    store = Store.open(store_dir)
    pipeline = apply_overrides(parse_pipeline(store.info().pipeline, where=str(store.info_path)), overrides or {})
    labels = LabelLog(store.root)
    labels.compact_all()
    return Session(StoreCatalog(store, build_proxies=True), "annotate", annotator, labels, pipeline.annotate,
                   pipeline.labels, store.text_cleaning())


def view_session(path: str | Path) -> Session:
    """The session of `ltdata view`: a store or a LeRobot v3.0 dataset, read-only."""
    from .catalog import open_catalog

    return Session(open_catalog(Path(path)), "view")


def serve(session: Session, port: int, say: Callable[[str], None]) -> None:
    """Serve until Ctrl-C. The port is bound before anything else, so a busy one is one clear error."""
    import time

    from ..web.server import LocalServer

    server = LocalServer(port)
    try:
        server.start(build_app(session))
        what = f"annotating {session.catalog.name} as {session.annotator}" if session.mode == "annotate" else \
            f"viewing {session.catalog.name}"
        say(f"{what}: open {server.url}  (Ctrl-C to stop)")
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        session.catalog.close()
        if session.labels is not None:
            files = session.labels.label_files()
            if files:
                say(f"labels: {len(files)} file(s); join them with: ltdata relabel-join {session.catalog.name} "
                    f"{session.labels.root}/*.labels.csv")
