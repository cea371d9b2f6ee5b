"""The rule every local web app of ltdata follows, so that no other web page can drive it.

A browser will send requests to 127.0.0.1 for any page the operator has open, and a DNS-rebinding
page can even read the answers. So, in one ASGI middleware in front of the app:

  Host     must be ``127.0.0.1:PORT`` or ``localhost:PORT`` (a rebinding page sends its own name)
  Origin   when sent, must be this server's own (``http://127.0.0.1:PORT`` or ``http://localhost:PORT``)
  token    a random per-session secret, printed in the terminal URL (``/?token=...``). Opening that
           URL sets a cookie (HttpOnly, SameSite=Strict, named per port: cookies ignore ports) and
           redirects to the bare URL; every other request needs the cookie or the ``X-Ltdata-Token``
           header. Another site's page never has it: SameSite keeps the cookie off its requests.
  POST     ``Content-Type: application/json`` only (a form or a ``text/plain`` fetch, the two a foreign
           page may send without a CORS preflight, are refused; preflights are never answered), the
           body bounded (``Content-Length`` checked before reading, the stream counted) and read
           within the request timeout, so a slow or lying client costs no thread and no memory.
Refusals: 403 (host, origin, token), 415 (content type), 413 (too large), 408 (too slow), 400 (bad
length or JSON). POST paths listed as ``bodyless`` (the e-stop) skip the content-type rule: their
body is never read, so whatever it says cannot stop them from acting.
"""

from __future__ import annotations

import hmac
import json
import secrets
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs

TOKEN_HEADER = "x-ltdata-token"
TOKEN_QUERY = "token"
MAX_BODY_BYTES = 64 * 1024
REQUEST_TIMEOUT_S = 5.0
SECURITY_HEADERS = [
    (b"cache-control", b"no-store"),
    (b"x-frame-options", b"DENY"),  # no clickjacking frame around the buttons
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),  # the token URL never leaks as a Referer
    (b"content-security-policy", b"default-src 'self'; script-src 'self' 'unsafe-inline'; "
                                 b"style-src 'self' 'unsafe-inline'; frame-ancestors 'none'; form-action 'self'"),
]

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]


class BadRequest(Exception):
    """A request the app cannot act on; `status` is the HTTP code to answer."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


def new_token() -> str:
    """A fresh per-session secret (256 bits, URL-safe)."""
    return secrets.token_urlsafe(32)


@dataclass(frozen=True)
class WebGuard:
    """What one server accepts: its port, its token and its request limits."""

    port: int
    token: str = field(default_factory=new_token, repr=False)
    max_body_bytes: int = MAX_BODY_BYTES
    request_timeout_s: float = REQUEST_TIMEOUT_S
    bodyless_posts: frozenset[str] = frozenset()

    @property
    def cookie(self) -> str:
        return f"ltdata_token_{self.port}"

    def url(self, path: str = "/") -> str:
        """The URL to open (printed in the terminal): it carries the token once."""
        return f"http://127.0.0.1:{self.port}{path}?{TOKEN_QUERY}={self.token}"

    def _hosts(self) -> tuple[str, ...]:
        return f"127.0.0.1:{self.port}", f"localhost:{self.port}"

    def token_ok(self, candidate: str | None) -> bool:
        return bool(candidate) and hmac.compare_digest(candidate.encode(), self.token.encode())

    def refusal(self, method: str, path: str, headers: dict[str, str]) -> BadRequest | None:
        """Why a request may not reach the app (None: it may); `headers` by lower-case name (the
        middleware hands a GET's ``?token=`` in as the token header)."""
        host = headers.get("host", "")
        if host not in self._hosts():
            return BadRequest(f"refused: Host {host!r:.80} is not this console's (127.0.0.1:{self.port})", 403)
        origin = headers.get("origin")
        if origin is not None and origin not in {f"http://{h}" for h in self._hosts()}:
            return BadRequest(f"refused: requests from {origin!r:.80} (another site) are not accepted", 403)
        token = headers.get(TOKEN_HEADER) or _cookie(headers.get("cookie", ""), self.cookie)
        if not self.token_ok(token):
            return BadRequest("refused: no valid session token; open the URL printed in the terminal "
                              "(it carries ?token=...)", 403)
        if method == "POST" and path not in self.bodyless_posts:
            ctype = headers.get("content-type", "").split(";")[0].strip().lower()
            if ctype != "application/json":
                return BadRequest(f"refused: Content-Type {ctype or 'none'!r}; send application/json", 415)
            length = headers.get("content-length")
            if length is not None:
                if not length.isdigit():
                    return BadRequest(f"bad Content-Length {length!r:.40}", 400)
                if int(length) > self.max_body_bytes:
                    return BadRequest(f"body of {length} bytes is over the {self.max_body_bytes}-byte limit", 413)
        return None


def _cookie(header: str, name: str) -> str | None:
    for part in header.split(";"):
        key, _, value = part.strip().partition("=")
        if key == name:
            return value
    return None


def json_object(body: bytes) -> dict[str, Any]:
    """A request body as a JSON object, or BadRequest saying why not."""
    try:
        value = json.loads(body or b"{}")
    except (ValueError, UnicodeDecodeError) as exc:
        raise BadRequest(f"body is not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise BadRequest(f"body must be a JSON object, got {type(value).__name__}")
    return value


async def _answer(send: Send, status: int, body: bytes, ctype: bytes,
                  extra: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    headers = [(b"content-type", ctype), (b"content-length", str(len(body)).encode()), *SECURITY_HEADERS, *extra]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def refuse(send: Send, problem: BadRequest) -> None:
    await _answer(send, problem.status, json.dumps({"error": str(problem)}).encode(), b"application/json")


class GuardMiddleware:
    """`WebGuard`'s rule in front of an ASGI app (see the module docstring)."""

    def __init__(self, app: Callable[[Scope, Receive, Send], Awaitable[None]], guard: WebGuard):
        self.app, self.guard = app, guard

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return  # no websockets, no lifespan
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        method, path = scope["method"], scope["path"]
        query = parse_qs(scope.get("query_string", b"").decode("latin-1")).get(TOKEN_QUERY)
        if method == "GET" and query:
            # Opening the printed URL: check host/origin, then trade the token for a cookie.
            problem = self.guard.refusal(method, path, {**headers, TOKEN_HEADER: query[0]})
            if problem is not None:
                await refuse(send, problem)
                return
            cookie = f"{self.guard.cookie}={self.guard.token}; Path=/; HttpOnly; SameSite=Strict"
            where = "/" + path.lstrip("/")  # never "//host": the redirect stays on this server
            await _answer(send, 303, b"", b"text/plain",
                          ((b"location", where.encode()), (b"set-cookie", cookie.encode())))
            return
        problem = self.guard.refusal(method, path, headers)
        if problem is not None:
            await refuse(send, problem)
            return
        if method == "POST" and path not in self.guard.bodyless_posts:
            try:
                body = await self._read_body(receive)
            except BadRequest as exc:
                await refuse(send, exc)
                return
            receive = _replay(body, receive)
        await self.app(scope, receive, _with_headers(send))

    async def _read_body(self, receive: Receive) -> bytes:
        import anyio

        chunks: list[bytes] = []
        size = 0
        try:
            with anyio.fail_after(self.guard.request_timeout_s):
                while True:
                    message = await receive()
                    if message["type"] == "http.disconnect":
                        raise BadRequest("client went away", 400)
                    size += len(message.get("body", b""))
                    if size > self.guard.max_body_bytes:
                        raise BadRequest(f"body over the {self.guard.max_body_bytes}-byte limit", 413)
                    chunks.append(message.get("body", b""))
                    if not message.get("more_body"):
                        return b"".join(chunks)
        except TimeoutError:
            raise BadRequest(f"body not received within {self.guard.request_timeout_s:g} s", 408) from None


def _replay(body: bytes, receive: Receive) -> Receive:
    """A `receive` that hands the app the body already read, then waits on the real one (disconnect)."""
    pending = [{"type": "http.request", "body": body, "more_body": False}]

    async def replay() -> Message:
        return pending.pop() if pending else await receive()

    return replay


def _with_headers(send: Send) -> Send:
    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            names = {k.lower() for k, _ in message.get("headers", [])}
            message = {**message, "headers": [*message.get("headers", []),
                                              *((k, v) for k, v in SECURITY_HEADERS if k not in names)]}
        await send(message)

    return wrapped
