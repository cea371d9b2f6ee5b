"""End to end in a real browser (Debian's chromium, driven by Playwright): annotate, join, publish, view.

Set LTDATA_SCREENSHOT_DIR to also keep the screenshots there (docs/img/ is made that way).
"""

from __future__ import annotations

import json
import os
import shutil
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from ltdata.annotate.app import annotate_session, build_app, view_session
from ltdata.annotate.labellog import LabelLog
from ltdata.config import parse_pipeline
from ltdata.formats import lerobot as lerobot_fmt
from ltdata.sources.synthetic import SyntheticSpec, write_synthetic_episode
from ltdata.stages.ingest import ingest
from ltdata.stages.publish import publish
from ltdata.stages.relabel_join import relabel_join
from ltdata.store import Store
from ltdata.web.server import LocalServer
from tests.support.browser import debian_chromium
from tests.support.pipelines import small_pipeline

VIEWPORT = {"width": 1400, "height": 820}


def _store(root: Path, seconds: tuple[float, ...]) -> Store:
    """Episodes ep0000.. of these lengths, without drops (one run each), ingested."""
    for i, duration in enumerate(seconds):
        write_synthetic_episode(root / "raw", SyntheticSpec(episode_id=f"ep{i:04d}", duration_s=duration, drop_rate=0.0,
                                                            jitter_s=0.002, seed=40 + i))
    ingest(root / "raw", root / "store", small_pipeline())
    return Store.open(root / "store")


@pytest.fixture(scope="module")
def browser():
    with debian_chromium() as b:
        yield b


class _Served:
    def __init__(self, session):
        self.session = session
        self.server = LocalServer(0)
        self.server.start(build_app(session))
        self.url, self.port = self.server.url, self.server.port

    def close(self) -> None:
        self.server.close()
        self.session.catalog.close()


def _page(browser, served: _Served):
    page = browser.new_context(viewport=VIEWPORT).new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(served.url)  # carries the token once; the server trades it for a cookie
    page.wait_for_selector("#episodes tbody tr")
    return page, errors


def _screenshot(page, path: Path) -> None:
    page.screenshot(path=str(path))
    keep = os.environ.get("LTDATA_SCREENSHOT_DIR")
    if keep:
        shutil.copy(path, Path(keep) / path.name)


def _expect_frame(page, k: int) -> None:
    from playwright.sync_api import expect

    expect(page.locator("#frame")).to_have_attribute("data-frame", str(k))


def _seek(page, frame: int) -> None:
    """From the frame on screen: whole seconds with Shift+arrows, single frames with arrows (30 fps video)."""
    at = int(page.locator("#pos").inner_text().split()[1])  # the player's position ("frame N / M ..."): the
    delta = frame - at  # image on screen may still be the one before it
    ahead = "ArrowRight" if delta > 0 else "ArrowLeft"
    seconds, frames = divmod(abs(delta), 30)
    if frames > 15:
        seconds, frames = seconds + 1, frames - 30
    for _ in range(seconds):
        page.keyboard.press("Shift+" + ahead)
    for _ in range(abs(frames)):
        page.keyboard.press(ahead if frames > 0 else ("ArrowLeft" if ahead == "ArrowRight" else "ArrowRight"))
    _expect_frame(page, frame)


def _mark(page, start: int, end: int, text: str) -> None:
    from playwright.sync_api import expect

    _seek(page, start)
    page.keyboard.press("[")
    _seek(page, end)
    page.keyboard.press("]")  # the command box takes the focus
    page.keyboard.type(text)
    page.keyboard.press("Enter")
    expect(page.locator("#command")).not_to_be_focused()  # saved: the keys drive the player again


def _expected_steps(store: Store, episode_id: str, start: int, end: int) -> int:
    """relabel-join's rule, computed here from the tables: full steps inside [capture(start), capture(end)]."""
    cap = store.frames(episode_id, "main").column("capture_ns").to_numpy()
    t = store.steps(episode_id).column("time_ns").to_numpy()
    period = round(1e9 / store.control_rate_hz)
    return int(((t >= cap[start]) & (t + period <= cap[end])).sum())


def test_annotate_in_the_browser_then_join_and_publish(browser, tmp_path):
    from playwright.sync_api import expect

    store = _store(tmp_path, (3.0, 8.0))
    alice, bob = _Served(annotate_session(store.root, "alice")), _Served(annotate_session(store.root, "bob"))
    try:
        page, errors = _page(browser, alice)
        expect(page.locator("#episodes tbody tr")).to_have_count(2)
        page.click("#episodes tbody tr[data-id='ep0001']")
        page.wait_for_selector("#player[data-ready='ep0001']")
        _expect_frame(page, 0)
        page.keyboard.press("End")
        _expect_frame(page, store.episode_meta("ep0001")["cameras"]["main"]["n_frames"] - 1)
        _seek(page, 75)  # seeks back and forth before marking
        page.keyboard.press("Shift+ArrowLeft")
        _expect_frame(page, 45)

        wanted = [(30, 120, "Push the red star, left!"), (90, 215, "slide the block UP"),
                  (100, 140, 'don\'t stop "now"')]
        _mark(page, *wanted[0])
        expect(page.locator("#labels tbody tr")).to_have_count(1)

        other, _ = _page(browser, bob)  # a second annotator, on the same store at the same time
        other.click("#episodes tbody tr[data-id='ep0001']")
        other.wait_for_selector("#player[data-ready='ep0001']")
        _expect_frame(other, 0)
        _mark(other, 20, 60, "bob pushes the moon")
        expect(other.locator("#labels tbody tr")).to_have_count(2)

        for w in wanted[1:]:
            _mark(page, *w)
        _mark(page, 150, 200, "a label to delete")
        expect(page.locator("#labels tbody tr")).to_have_count(5)
        page.click("#labels tbody tr.mine:has-text('a label to delete')")
        page.keyboard.press("Delete")
        expect(page.locator("#labels tbody tr")).to_have_count(4)
        page.keyboard.press("{")  # jump to the start mark (cleared after the delete: stays put)
        _seek(page, 100)
        page.keyboard.press("[")
        page.keyboard.press("}")  # no end mark yet: stays
        _expect_frame(page, 100)
        page.keyboard.press("Escape")

        page.reload()  # everything was saved as it happened
        expect(page.locator("#labels tbody tr")).to_have_count(4)
        expect(page.locator("#labels tbody tr.mine")).to_have_count(3)
        expect(page.locator("#labels tbody tr:not(.mine)")).to_contain_text("bob")
        expect(page.locator("#labels")).to_contain_text("Push the red star left")  # as relabel-join will store it
        expect(page.locator("#quota")).to_contain_text("short horizon: 2")
        expect(page.locator("#quota")).to_contain_text("medium horizon: 1")
        page.click("#labels tbody tr.mine:has-text('stop')")  # edit one's own label: its end, then its text
        _expect_frame(page, 100)  # selecting a label shows its start (seek from there, not the frame before)
        _seek(page, 150)
        page.keyboard.press("]")
        expect(page.locator("#labels tbody tr.selected")).to_contain_text("100\u2013150")
        page.keyboard.press("Enter")
        page.keyboard.press("Control+a")
        page.keyboard.type('don\'t stop "now", please')
        page.keyboard.press("Enter")
        expect(page.locator("#labels")).to_contain_text("dont stop now please")
        page.click("#labels tbody tr.mine:has-text('slide the block UP')")
        page.keyboard.press("{")
        _expect_frame(page, 90)
        page.keyboard.press("}")
        _expect_frame(page, 215)
        page.keyboard.press("Escape")
        page.keyboard.press("Home")
        _expect_frame(page, 0)
        _screenshot(page, tmp_path / "annotate.png")
        assert not errors
    finally:
        alice.close()
        bob.close()

    files = LabelLog(store.root).label_files()
    assert [f.name for f in files] == ["ep0001.labels.csv"]
    pipe = parse_pipeline(store.info().pipeline)
    report = relabel_join(store.root, files, pipe)
    assert report.rejects == [] and report.segments == 4
    out = publish(store.root, tmp_path / "ds", small_pipeline())
    assert out.episodes == 4
    eps = lerobot_fmt.read_episodes(tmp_path / "ds").to_pylist()
    got = sorted((e["tasks"][0], e["length"]) for e in eps)
    want = sorted([("Push the red star left", _expected_steps(store, "ep0001", 30, 120)),
                   ("slide the block UP", _expected_steps(store, "ep0001", 90, 215)),
                   ("dont stop now please", _expected_steps(store, "ep0001", 100, 150)),
                   ("bob pushes the moon", _expected_steps(store, "ep0001", 20, 60))])
    assert got == want
    side = pq.read_table(tmp_path / "ds" / lerobot_fmt.SIDECAR_DIR / "episodes.parquet").to_pylist()
    assert sorted(r.get("annotator") for r in side if "annotator" in r) in ([], ["alice", "alice", "alice", "bob"])


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    """A store with labels (written through the label log) joined and published as LeRobot."""
    root = tmp_path_factory.mktemp("view")
    store = _store(root, (8.0, 8.0))
    log = LabelLog(store.root)
    for eid in ("ep0000", "ep0001"):
        log.put(eid, "carol", 15, 120, f"move the marker ({eid})", 3.5)
        log.put(eid, "carol", 60, 200, "push it to the right", 4.7)
    relabel_join(store.root, log.label_files(), parse_pipeline(store.info().pipeline))
    publish(store.root, root / "ds", small_pipeline())
    return store, root / "ds"


def _yellow_pixels(page) -> int:
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(page.locator("#overlay").screenshot())).convert("RGB")).astype(int)
    return int(((img[..., 0] > 220) & (img[..., 1] > 190) & (img[..., 2] < 60)).sum())


def test_view_a_store_and_the_dataset_published_from_it(browser, published, tmp_path):
    from playwright.sync_api import expect

    store, ds = published
    action = np.stack(store.steps("ep0000").column("action").to_numpy(zero_copy_only=False))
    busy = int(np.argmax(np.hypot(action[:, 0], action[:, 1])))
    served = _Served(view_session(store.root))
    try:
        page, errors = _page(browser, served)
        expect(page.locator("#episodes tbody tr")).to_have_count(2)
        page.goto(f"http://127.0.0.1:{served.port}/#episode=ep0000&pos={busy}")
        expect(page.locator("#pos")).to_contain_text(f"step {busy} /")
        frame = store.steps("ep0000").column("main.frame_index")[busy].as_py()
        _expect_frame(page, frame)
        sync = page.locator("#sync")
        expect(sync).to_contain_text("80.0 ms")  # the configured latency, and where it came from
        expect(sync).to_contain_text("configured")
        expect(sync).to_contain_text("margin min")
        expect(sync).to_contain_text("0 dropped tick(s)")
        expect(page.locator("#annotate-panel")).to_be_hidden()
        expect(page.locator("#step-info")).to_contain_text(f"{action[busy, 0]:.4f}")
        assert _yellow_pixels(page) > 200  # the step's action arrow (a still step shows a dot of ~50)
        page.keyboard.press("ArrowRight")
        expect(page.locator("#pos")).to_contain_text(f"step {busy + 1} /")
        _screenshot(page, tmp_path / "view_store.png")

        req = urllib.request.Request(f"http://127.0.0.1:{served.port}/api/episodes/ep0000/labels", method="POST",
                                     data=b"{}", headers={"Content-Type": "application/json",
                                                          "X-Ltdata-Token": served.server.guard.token})
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(req)
        assert refused.value.code == 403 and "read-only" in json.loads(refused.value.read())["error"]
        assert not errors
    finally:
        served.close()

    served = _Served(view_session(ds))
    try:
        page, errors = _page(browser, served)
        expect(page.locator("#episodes tbody tr")).to_have_count(4)
        expect(page.locator("#episodes")).to_contain_text("push it to the right")
        length = lerobot_fmt.read_episodes(ds).column("length")[1].as_py()
        page.click("#episodes tbody tr >> nth=1")
        page.wait_for_selector("#player[data-ready='1']")
        _expect_frame(page, 0)
        page.keyboard.press("End")
        _expect_frame(page, length - 1)
        data = lerobot_fmt.read_data(ds)
        data = data.filter(pc.equal(data.column("episode_index"), 1))
        busy = int(np.argmax(np.linalg.norm(np.stack(data.column("action").to_numpy(zero_copy_only=False)), axis=1)))
        page.goto(f"http://127.0.0.1:{served.port}/#episode=1&pos={busy}")
        _expect_frame(page, busy)
        assert _yellow_pixels(page) > 200
        expect(page.locator("#sync")).to_contain_text("no sync decisions")
        _screenshot(page, tmp_path / "view_lerobot.png")
        assert not errors
    finally:
        served.close()


def test_the_api_refuses_what_the_guard_and_the_rules_refuse(published):
    store, _ = published
    served = _Served(annotate_session(store.root, "dave"))
    base, token = f"http://127.0.0.1:{served.port}", served.server.guard.token

    def call(path, body=None, ctype="application/json", with_token=True, origin=None):
        headers = {"Content-Type": ctype} if body is not None else {}
        if origin:
            headers["Origin"] = origin
        if with_token:
            headers["X-Ltdata-Token"] = token
        req = urllib.request.Request(base + path, data=body, headers=headers,
                                     method="POST" if body is not None else "GET")
        try:
            with urllib.request.urlopen(req) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read()

    try:
        assert call("/api/episodes", with_token=False)[0] == 403
        assert call("/api/episodes/ep0000/frames/3.jpg", with_token=False)[0] == 403
        assert call("/api/episodes/ep0000/labels/delete", b"{}", origin="http://evil.example")[0] == 403
        status, body = call("/api/episodes/ep0000/frames/3.jpg")
        assert status == 200 and body[:2] == b"\xff\xd8"
        assert call("/api/episodes/ep0000/labels", b'{"start_frame": 1}', ctype="text/plain")[0] == 415
        assert call("/api/episodes/nope/labels")[0] == 404
        assert call("/api/episodes/ep0000/frames/99999.jpg")[0] == 404
        label = {"start_frame": 5, "end_frame": 9, "instruction": "?!"}
        status, body = call("/api/episodes/ep0000/labels", json.dumps(label).encode())
        assert status == 400 and "empty_text" in json.loads(body)["error"]
        label = {"start_frame": 9, "end_frame": 5, "instruction": "x"}
        status, body = call("/api/episodes/ep0000/labels", json.dumps(label).encode())
        assert status == 400
        carol = next(lb for lb in LabelLog(store.root).labels("ep0000") if lb.annotator == "carol")
        status, body = call("/api/episodes/ep0000/labels/delete", json.dumps({"label_id": carol.label_id}).encode())
        assert status == 409 and "belongs to 'carol'" in json.loads(body)["error"]
        status, body = call("/api/clean", json.dumps({"text": "Don't  push—the ‘red’ star!"}).encode())
        assert json.loads(body)["cleaned"] == "Dont push the red star"
        episodes = json.loads(call("/api/episodes")[1])
        assert episodes[0]["progress"] == {"carol": {"short": 1, "medium": 1, "long": 0}}
    finally:
        served.close()
