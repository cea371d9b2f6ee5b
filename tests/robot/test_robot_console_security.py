"""The web console against hostile requests, over real HTTP on loopback (uvicorn + the console app),
with two real `XArm` adapters on fakes of the SDK: nothing but the operator's own page, holding the
session token, may drive the robots, and its e-stop always stops every one of them."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time

import pytest

from ltdata.robot.console import Operator, WebConsole

from .robot_fakes import FakeXArmAPI, wait_for, xarm_session


@pytest.fixture
def console():
    fakes = [FakeXArmAPI("10.0.0.1"), FakeXArmAPI("10.0.0.2")]
    session = xarm_session(fakes)
    web = WebConsole(Operator(session), WebConsole.bind(0, request_timeout_s=0.5))
    web.start()
    try:
        yield web, session, fakes
    finally:
        web.close()
        session.close()


def call(web: WebConsole, method: str, path: str, body: bytes | None = None, *, token: bool = True,
         ctype: str | None = "application/json", origin: str | None = "same", host: str | None = None,
         headers: dict[str, str] | None = None) -> tuple[int, dict | bytes, http.client.HTTPMessage]:
    port = web.server.port
    h = {"Host": host or f"127.0.0.1:{port}"}
    if token:
        h["X-Ltdata-Token"] = web.server.guard.token
    if ctype:
        h["Content-Type"] = ctype
    if origin:
        h["Origin"] = f"http://127.0.0.1:{port}" if origin == "same" else origin
    h.update(headers or {})
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, body=body, headers=h)
        r = conn.getresponse()
        data = r.read()
    finally:
        conn.close()
    if r.headers.get("Content-Type", "").startswith("application/json"):
        data = json.loads(data)
    return r.status, data, r.headers


def raw(web: WebConsole, request: bytes, pause_s: float = 0.0, tail: bytes = b"") -> bytes:
    """Send bytes as they are (malformed HTTP on purpose); the reply, or b'' if the server closed."""
    with socket.create_connection(("127.0.0.1", web.server.port), timeout=10) as s:
        s.sendall(request)
        if pause_s:
            time.sleep(pause_s)
        if tail:
            try:
                s.sendall(tail)
            except OSError:
                pass
        chunks = []
        while True:
            try:
                chunk = s.recv(65536)
            except (TimeoutError, ConnectionResetError):
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)


def _status_line(reply: bytes) -> int:
    return int(reply.split(b" ", 2)[1])


def test_cross_origin_and_token_less_requests_are_refused(console):
    web, session, fakes = console
    session.emergency_stop("test")  # the attack of the issue: clear the e-stop and resume from another page
    evil = json.dumps({"robot": "x0", "confirm": True}).encode()
    for kw in ({"token": False, "origin": "http://evil.example", "ctype": "text/plain"},  # the curl
               {"token": False},  # same origin, no token
               {"origin": "http://evil.example"},  # token (leaked), foreign page
               {"origin": "null"},  # sandboxed frame / file: page
               {"host": f"evil.example:{web.server.port}"},  # DNS rebinding: the page's own name as Host
               {"token": False, "headers": {"X-Ltdata-Token": "guess"}},
               {"token": False, "headers": {"Cookie": f"ltdata_token_1={web.server.guard.token}"}}):  # other port's
        for verb in ("clear", "resume"):
            code, body, _ = call(web, "POST", f"/api/{verb}", evil, **kw)
            assert code == 403, (kw, code, body)
            assert "refused" in body["error"]
    assert all("clean_error" not in f.calls for f in fakes)
    assert all(r.halt.value == "e-stopped" for r in session.robots.values())
    for path in ("/", "/api/status", "/frame/x0.jpg"):
        assert call(web, "GET", path, token=False, origin=None)[0] == 403
        assert call(web, "GET", path, host="rebind.example:80")[0] == 403
    # the operator's page, with the token, same origin: works
    code, body, headers = call(web, "GET", "/api/status")
    assert code == 200 and [r["name"] for r in body["robots"]] == ["x0", "x1"]
    assert body["robots"][0]["halt"] == "e-stopped" and body["robots"][0]["reason"] == "e-stop (test)"
    assert headers["X-Frame-Options"] == "DENY" and "frame-ancestors 'none'" in headers["Content-Security-Policy"]
    code, body, _ = call(web, "POST", "/api/clear", evil)
    assert code == 200 and body["ok"] and "clean_error" in fakes[0].calls


def test_the_printed_url_trades_its_token_for_a_strict_cookie(console):
    web, _, _ = console
    path_and_query = web.url.split(str(web.server.port), 1)[1]
    assert path_and_query == f"/?token={web.server.guard.token}"
    code, _, headers = call(web, "GET", path_and_query, token=False, origin=None)
    assert code == 303 and headers["Location"] == "/"
    cookie = headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    jar = {"Cookie": cookie.split(";")[0]}
    code, page, _ = call(web, "GET", "/", token=False, origin=None, headers=jar)
    assert code == 200 and b"E-STOP" in page
    code, body, _ = call(web, "POST", "/api/instruct", json.dumps({"text": "push the red moon up"}).encode(),
                         token=False, headers=jar)
    assert code == 200 and body["ok"]
    assert [e.text for e in web.operator.session.timeline] == ["push the red moon up"]
    assert call(web, "GET", "/?token=wrong", token=False, origin=None)[0] == 403
    assert call(web, "GET", "//evil.example/?token=" + web.server.guard.token, token=False,
                origin=None)[2]["Location"] == "/evil.example/"  # never a redirect off this server


@pytest.mark.parametrize("ctype", ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data", None])
def test_only_json_bodies_are_accepted(console, ctype):
    web, session, _ = console
    code, body, _ = call(web, "POST", "/api/instruct", b'{"text": "go left"}', ctype=ctype)
    assert code == 415 and "application/json" in body["error"]
    assert session.timeline == []
    assert call(web, "POST", "/api/instruct", b'{"text": "go left"}', ctype="application/json; charset=utf-8")[0] == 200


def test_bad_lengths_and_slow_bodies_are_answered_never_hung(console):
    web, session, _ = console
    port, token = web.server.port, web.server.guard.token
    head = (f"POST /api/instruct HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-Ltdata-Token: {token}\r\n"
            "Content-Type: application/json\r\nConnection: close\r\n")
    assert _status_line(raw(web, (head + "Content-Length: -1\r\n\r\n").encode())) == 400
    assert _status_line(raw(web, (head + "Content-Length: 1000000000\r\n\r\n").encode())) == 413
    chunk = b"x" * 40_000
    chunked = (head + "Transfer-Encoding: chunked\r\n\r\n").encode() + b"".join(
        b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(3))  # 120 kB, no length announced
    assert _status_line(raw(web, chunked)) == 413
    # announces 100 bytes, sends 10, then stalls past the body timeout (0.5 s here)
    slow = raw(web, (head + "Content-Length: 100\r\n\r\n").encode() + b'{"text": "', pause_s=1.5)
    assert _status_line(slow) == 408
    assert _status_line(raw(web, (head + "Content-Length: 4\r\n\r\n[1,2]").encode())) == 400
    # a request head that never ends (slowloris): the connection is closed after the timeout, unanswered
    assert raw(web, head.encode(), pause_s=1.5) == b""
    assert session.timeline == []
    # nothing is stuck: the server answers at once, with JSON errors for bad JSON
    assert call(web, "POST", "/api/instruct", b"{not json")[0] == 400
    assert call(web, "POST", "/api/instruct", b"[]")[1]["error"].startswith("body must be a JSON object")
    assert call(web, "POST", "/api/instruct", json.dumps({"text": 3}).encode())[0] == 400
    assert call(web, "POST", "/api/teleop", b'{"vx": NaN}')[0] == 400
    assert call(web, "GET", "/api/status")[0] == 200


@pytest.mark.parametrize("body", [b"[]", b'{"robot": "nobody"}', b'{"robot": "x0"}', b"{not json", b"", b"x" * 200_000])
def test_estop_stops_every_robot_whatever_the_body(console, body):
    web, session, fakes = console
    before = [f.calls.count("emergency_stop") for f in fakes]
    ctype = "text/plain" if body == b"{not json" else "application/json"
    code, reply, _ = call(web, "POST", "/api/estop", body, ctype=ctype)
    assert code == 200 and reply["ok"] and reply["stopped"] == ["x0", "x1"]
    assert "every robot" in reply["reply"]
    assert [f.calls.count("emergency_stop") for f in fakes] == [b + 1 for b in before]
    assert all(f.state == 4 for f in fakes)
    assert all(r.halt.value == "e-stopped" for r in session.robots.values())
    sent = [r.stats.actions_sent for r in session.robots.values()]
    time.sleep(0.5)  # two more ticks: nothing is sent
    assert [r.stats.actions_sent for r in session.robots.values()] == sent


def test_estop_needs_the_token_too(console):
    web, _, fakes = console
    assert call(web, "POST", "/api/estop", b"{}", token=False)[0] == 403
    assert call(web, "POST", "/api/estop", b"{}", origin="http://evil.example")[0] == 403
    assert all("emergency_stop" not in f.calls for f in fakes)


class RaisingEStop(FakeXArmAPI):
    def emergency_stop(self):
        self.calls.append("emergency_stop")
        raise ConnectionResetError("socket closed by the controller")


class HangingEStop(FakeXArmAPI):
    def __init__(self, ip):
        super().__init__(ip)
        self.release = threading.Event()

    def emergency_stop(self):
        self.calls.append("emergency_stop")
        self.release.wait(10)


@pytest.mark.parametrize("broken", [RaisingEStop, HangingEStop])
def test_estop_with_a_failing_sdk_on_one_arm_still_stops_the_other(broken):
    fakes = [broken("10.0.0.1"), FakeXArmAPI("10.0.0.2")]  # the broken arm comes first
    session = xarm_session(fakes)
    web = WebConsole(Operator(session), WebConsole.bind(0))
    web.start()
    try:
        wait_for(lambda: all(r.stats.actions_sent >= 2 for r in session.robots.values()), what="both arms moving")
        code, reply, _ = call(web, "POST", "/api/estop", b"[]")
        assert code == 200 and not reply["ok"]
        assert reply["stopped"] == ["x1"] and list(reply["failed"]) == ["x0"]
        assert ("socket closed" if broken is RaisingEStop else "did not return") in reply["failed"]["x0"]
        assert "FAILED for x0" in reply["reply"] and "hardware e-stop" in reply["reply"]
        assert fakes[1].state == 4 and "emergency_stop" in fakes[1].calls  # the other arm stopped
        x0, x1 = session.robots["x0"], session.robots["x1"]
        assert x0.halt.value == x1.halt.value == "e-stopped"
        if broken is RaisingEStop:
            assert "FAILED" in x0.status()["reason"]
        failures = [e for e in session.events.of("fault", "x0") if "EMERGENCY STOP" in e.message]
        assert failures
        sent = x0.stats.actions_sent
        time.sleep(0.5)
        assert x0.stats.actions_sent == sent  # latched: no setpoint leaves the broken arm's executor either
    finally:
        if broken is HangingEStop:
            fakes[0].release.set()
        web.close()
        session.close()
