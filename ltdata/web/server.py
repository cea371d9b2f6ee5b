"""One loopback HTTP server for a local web app, behind `GuardMiddleware`.

The port is bound when the server object is made, before the caller starts anything else (robots,
cameras): a busy port is then one clear error while nothing has moved. uvicorn (asyncio, h11) serves
it on a background thread: a slow or malformed request (``Content-Length: -1``) holds no thread and
is answered, and the app's blocking handlers run in a thread pool. A connection whose first request
head has not arrived within the request timeout is closed (uvicorn itself sets no such deadline);
the body's deadline is the middleware's, idle keep-alive connections close after 5 s.
"""

from __future__ import annotations

import asyncio
import errno
import socket
import threading
import time
from typing import Any

from ..errors import OutputError, UsageError
from ..extras import require_extra
from .security import GuardMiddleware, WebGuard

LOOPBACK = "127.0.0.1"
START_TIMEOUT_S = 10.0


def bind_loopback(port: int, option: str = "--port") -> socket.socket:
    """A listening socket on 127.0.0.1:`port` (0 = any free port), or one clear error."""
    if not 0 <= port <= 65535:
        raise UsageError(f"{option} {port}: a port is 0..65535 (0 = any free one)")
    # IPPROTO_TCP named, so asyncio sets TCP_NODELAY on each connection: with proto 0 it does not, and a
    # response's header and body writes wait out the client's delayed ACK (~40 ms per keep-alive request)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart right after a stop; never a live port
    try:
        sock.bind((LOOPBACK, port))
        sock.listen(128)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise UsageError(f"{option} {port}: {LOOPBACK}:{port} is already in use (another ltdata console?); "
                             f"choose another {option}, or {option} 0 for a free one") from None
        raise UsageError(f"{option} {port}: cannot listen on {LOOPBACK}:{port}: {exc.strerror}") from None
    return sock


def _head_deadline_protocol(timeout_s: float) -> type:
    """uvicorn's h11 protocol, closing a connection that sends no complete request head in time."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeadDeadlineH11(H11Protocol):
        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._head_timer = asyncio.get_running_loop().call_later(timeout_s, self._head_late)

        def _head_late(self) -> None:
            if self.cycle is None:  # no request head parsed yet on this connection
                self.transport.close()

        def connection_lost(self, exc: Exception | None) -> None:
            self._head_timer.cancel()
            super().connection_lost(exc)

    return HeadDeadlineH11


class LocalServer:
    """Bound at construction; `start(app)` serves the ASGI app; `url` carries the session token."""

    def __init__(self, port: int, *, bodyless_posts: frozenset[str] = frozenset(), option: str = "--port",
                 max_body_bytes: int | None = None, request_timeout_s: float | None = None):
        self.sock = bind_loopback(port, option)
        limits = {k: v for k, v in (("max_body_bytes", max_body_bytes), ("request_timeout_s", request_timeout_s))
                  if v is not None}
        self.guard = WebGuard(self.sock.getsockname()[1], bodyless_posts=bodyless_posts, **limits)
        self._server: Any = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self.guard.port

    @property
    def url(self) -> str:
        return self.guard.url()

    def start(self, app: Any) -> None:
        uvicorn = require_extra("uvicorn", "web", "the local web server (robot console, annotate, view)")
        protocol = _head_deadline_protocol(self.guard.request_timeout_s)
        config = uvicorn.Config(GuardMiddleware(app, self.guard), http=protocol, loop="asyncio", lifespan="off",
                                ws="none",
                                log_config=None, log_level="error", access_log=False, server_header=False,
                                timeout_keep_alive=5, timeout_graceful_shutdown=2,
                                h11_max_incomplete_event_size=16 * 1024)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self.sock]},
                                        name=f"web-{self.port}", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._server.started and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not self._server.started:
            self.close()
            raise OutputError(f"web server on {LOOPBACK}:{self.port} did not start within {START_TIMEOUT_S:g} s")

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.sock.close()
