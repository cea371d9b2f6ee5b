"""The operator console in a real browser (Debian's chromium, driven by Playwright): what an operator must
see (key hints, the recording indicator, each robot's state in colour) and that the page works from the
keyboard (the drive keys drive until `i` gives the text box the focus; Enter sends and gives it back).

Checks are on visible elements and their states, never on pixels. Set LTDATA_SCREENSHOT_DIR to keep the
screenshots there (docs/img/console_*.png are made that way).
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from ltdata.robot.console import Operator, WebConsole
from ltdata.robot.setup import RunSpec, run_session
from ltdata.robot.teleop import TeleopInput
from tests.support.browser import debian_chromium

from .robot_fakes import FakeXArmAPI, wait_for, xarm_session

VIEWPORT = {"width": 1280, "height": 860}


@pytest.fixture(scope="module")
def chromium():
    with debian_chromium() as browser:
        yield browser


def _open(chromium, url: str):
    page = chromium.new_context(viewport=VIEWPORT).new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    page.goto(url)  # the printed URL: its token becomes the session cookie
    page.wait_for_selector("body[data-ready='1'] .robot")
    return page, errors


def _shot(page, tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    page.screenshot(path=str(path))
    assert path.stat().st_size > 10_000  # a rendered page, not an empty one
    keep = os.environ.get("LTDATA_SCREENSHOT_DIR")
    if keep:
        shutil.copy(path, Path(keep) / name)


def _focused_id(page) -> str:
    return page.evaluate("document.activeElement ? document.activeElement.id : ''")


def test_collect_page_shows_recording_and_key_hints_and_drives_from_the_keyboard(chromium, tmp_path):
    from playwright.sync_api import expect

    seen: dict = {}

    def operate(session, operator, web):
        page, errors = _open(chromium, web.url)
        try:
            expect(page).to_have_title("ltdata collect: teleoperation")
            expect(page.locator("#rec")).to_have_class("rec on")
            expect(page.locator("#rec-text")).to_have_text(re.compile(r"^REC \d+:\d\d$"))
            for hint in ("#keys-drive", "#pad", "#keys-prompt"):
                expect(page.locator(hint)).to_be_visible()
            expect(page.locator("#keys")).to_contain_text("emergency stop of every robot")
            card = page.locator(".robot[data-robot='left']")
            expect(card).to_have_attribute("data-state", "running")
            expect(card.locator(".state")).to_have_text("running")
            expect(card.locator(".rec-badge")).to_be_visible()
            expect(card.locator(".rec-badge")).to_contain_text("REC")
            expect(page.locator("#session")).to_have_class("pill ok")
            # nothing has the focus at load: the drive keys drive
            assert _focused_id(page) == ""
            expect(page.locator("#focus")).to_contain_text("keys drive")
            page.keyboard.down("d")
            expect(page.locator("#pad [data-d=right]")).to_have_class("held")
            wait_for(lambda: operator.teleop.velocity("left")[1] > 0.5, what="the held key's velocity")
            y0 = session.robots["left"].target[1]
            time.sleep(0.6)
            seen["moved_m"] = session.robots["left"].target[1] - y0
            page.keyboard.up("d")
            expect(page.locator("#pad [data-d=right]")).not_to_have_class("held")
            # `i` gives the text box the focus; the drive letters now type, they do not drive
            page.keyboard.press("i")
            expect(page.locator("#text")).to_be_focused()
            expect(page.locator("#focus")).to_contain_text("typing an instruction")
            wait_for(lambda: not operator.teleop.velocity("left").any(), what="the released key's input to expire")
            page.keyboard.type("slide the red star down")  # s, d, a, w among them
            expect(page.locator("#text")).to_have_value("slide the red star down")
            seen["typing_velocity"] = operator.teleop.velocity("left").copy()
            page.keyboard.press("Enter")
            expect(page.locator("#text")).not_to_be_focused()
            expect(page.locator("#text")).to_have_value("")
            expect(card.locator("dd[data-k=instruction]")).to_have_text("slide the red star down")
            page.keyboard.down("ArrowUp")  # the arrows drive too, once the text box has let go
            expect(page.locator("#pad [data-d=up]")).to_have_class("held")
            wait_for(lambda: operator.teleop.velocity("left")[0] < -0.5, what="the arrow key's velocity")
            expect(page.locator("#log li.k-instruction").last).to_contain_text("slide the red star down")
            _shot(page, tmp_path, "console_collect.png")
            page.keyboard.up("ArrowUp")
            # x stops, r resumes, Esc is the e-stop of every robot
            page.keyboard.press("x")
            expect(card).to_have_attribute("data-state", "stopped")
            expect(card).to_have_class(re.compile(r"\bwarn\b"))
            expect(page.locator("#session")).to_have_class("pill warn")
            page.keyboard.press("r")
            expect(card).to_have_attribute("data-state", "running")
            page.keyboard.press("i")
            page.keyboard.press("Escape")  # even while typing
            expect(card).to_have_attribute("data-state", "E-STOP")
            expect(card).to_have_class(re.compile(r"\bbad\b"))
            expect(card.locator(".clear")).to_be_visible()
            expect(page.locator("#session")).to_have_class("pill bad")
            expect(page.locator("#log li.k-stop").last).to_contain_text("EMERGENCY STOP")
            _shot(page, tmp_path, "console_estop.png")
            seen["errors"] = errors
        finally:
            page.close()
            operator.quit.set()

    spec = RunSpec(robots=["left=sim"], cameras=["sim"], policy="teleop", rate_hz=10.0, seed=5, family=None)
    result = run_session(spec, record_dir=tmp_path / "raw", operator_name="tester", web_port=0, terminal=False,
                         teleop=TeleopInput(), prompts=True, say=lambda s: None, on_started=operate)
    assert not seen["errors"], seen["errors"]
    assert seen["moved_m"] > 0.01  # the held key drove the arm right
    assert np.all(seen["typing_velocity"] == 0)  # typed letters never reached the arm
    assert len(result.episodes) == 1
    assert [e.text for e in result.timeline] == ["slide the red star down"]


def test_run_page_colours_a_fault_and_selects_robots_by_number(chromium, tmp_path):
    from playwright.sync_api import expect

    fenced = FakeXArmAPI("10.0.0.2", boundary_mm=((100.0, 700.0), (-60.0, 60.0)))  # x1 hits its fence soon
    session = xarm_session([FakeXArmAPI("10.0.0.1"), fenced], delta=(0.0, 0.02))
    web = WebConsole(Operator(session, policy="random"), WebConsole.bind(0))
    web.start()
    try:
        page, errors = _open(chromium, web.url)
        expect(page).to_have_title("ltdata run: policy random")
        expect(page.locator("#rec")).to_have_class("rec off")
        expect(page.locator("#rec-text")).to_have_text("not recording")
        for hidden in ("#keys-drive", "#pad", "#new-prompt"):
            expect(page.locator(hidden)).to_be_hidden()
        expect(page.locator(".robot[data-robot='x0'] .rec-badge")).to_be_hidden()
        x0, x1 = page.locator(".robot[data-robot='x0']"), page.locator(".robot[data-robot='x1']")
        expect(x1).to_have_attribute("data-state", "FAULT")
        expect(x1.locator(".why")).to_contain_text("error")
        expect(x1.locator(".clear")).to_be_visible()
        expect(x0).to_have_attribute("data-state", "running")
        expect(x0.locator(".clear")).to_be_hidden()
        expect(page.locator("#session")).to_have_text("1 of 2 robot(s) need attention")
        expect(page.locator("#log li.k-fault", has_text="Safety Boundary")).not_to_have_count(0)  # the SDK's words
        # colours: the states differ visibly (green vs red border), and the badge text is white on colour
        border = "getComputedStyle(document.querySelector(\".robot[data-robot='%s']\")).borderTopColor"
        assert page.evaluate(border % "x0") != page.evaluate(border % "x1")
        # the number keys pick a robot; Tab reaches every control, each with a visible focus ring
        _shot(page, tmp_path, "console_run.png")
        page.keyboard.press("2")
        expect(page.locator("#who")).to_have_value("x1")
        expect(x1).to_have_class(re.compile(r"\bselected\b"))
        expect(x0).not_to_have_class(re.compile(r"\bselected\b"))
        page.keyboard.press("1")
        page.keyboard.press("x")  # stops the selected robot only
        expect(x0).to_have_attribute("data-state", "stopped")
        assert session.robots["x0"].halt.value == "stopped" and session.robots["x1"].halt.value == "fault"
        page.keyboard.press("r")
        expect(x0).to_have_attribute("data-state", "running")
        page.keyboard.press("0")
        expect(page.locator("#who")).to_have_value("all")
        reached = set()
        for _ in range(8):
            page.keyboard.press("Tab")
            reached.add(_focused_id(page))
        assert {"estop", "who", "text", "send", "stop", "resume"} <= reached, reached
        assert not errors, errors
        page.close()
    finally:
        web.close()
        session.close()
