"""The labeling page in headless Chromium: click 3 corners, confirm, and the label file says so.

Debian's chromium (/usr/bin/chromium), driven by Playwright; no browser is downloaded. WebGL
runs on SwiftShader (no GPU). The page's screenshot is saved under the test's tmp_path and
copied to $ROBOCAL_TEST_ARTIFACTS (default /tmp/robocal-test-artifacts) for people to look at.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from robocal.labeler.serve import make_app, make_server
from robocal.model.dataset import PROPOSED, Dataset, Label, RobotLabel
from tests.test_label_helpers import SIZE, Truth, make_dataset

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--headless=new", "--disable-gpu", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--disable-dev-shm-usage"]
# Robot yaw, headset angle from the robot's front; which 3 corners face the headset.
# Frame 1 is seen from behind (its default front, the headset's side, needs a flip); frame 2
# carries a recorded proposal (Enter alone accepts it); frame 3 is HL1-sized (200k points).
FRAMES = [(0.6, 35.0), (2.2, 150.0), (-1.0, -60.0)]
VISIBLE = [(0, 1, 3), (1, 0, 2)]

pytestmark = pytest.mark.slow


def _playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    missing = [w for w, ok in (("chromium (apt-get install chromium)", CHROMIUM.exists()),
                               ("playwright (pip)", sync_playwright is not None)) if not ok]
    if missing:
        msg = f"browser test needs {' and '.join(missing)}"
        if os.environ.get("CI"):
            pytest.fail(msg)  # CI installs both: missing there is a broken set-up, not a skip
        pytest.skip(msg)
    return sync_playwright


@contextlib.contextmanager
def label_server(root: Path) -> Iterator[str]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = make_server(make_app(root), "127.0.0.1", port, log_level="warning")
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        yield url
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


def wait_state(page, predicate: str, timeout_ms: int = 30_000) -> dict:
    page.wait_for_function(f"() => {{ const s = window.robocal.state(); return {predicate}; }}",
                           timeout=timeout_ms)
    return page.evaluate("window.robocal.state()")


def click_world(page, p: np.ndarray) -> None:
    xy = page.evaluate("([x, y, z]) => window.robocal.projectToScreen(x, y, z)",
                       [float(v) for v in p])
    assert xy["visible"], f"{p} is off screen"
    page.mouse.click(xy["x"], xy["y"])


def assert_label_is_truth(root: Path, t: Truth, tol_m: float = 0.02) -> dict:
    lab = Dataset(root).label(t.fid)
    assert lab is not None and lab.status == "labelled" and lab.source == "tool"
    r = lab.robots[0]
    # Clicks land on the cloud point nearest the ray: within a pixel or so of the corner.
    assert np.linalg.norm(r.T_world_base[:3, 3] - t.T_world_base[:3, 3]) < tol_m
    assert np.dot(r.T_world_base[:3, 0], t.T_world_base[:3, 0]) > np.cos(np.radians(2))
    np.testing.assert_allclose(r.size, SIZE, atol=2 * tol_m)
    np.testing.assert_allclose(r.center, t.center, atol=2 * tol_m)
    return lab.extra


def test_label_page_in_headless_chromium(tmp_path: Path) -> None:
    sync_playwright = _playwright()
    root = tmp_path / "ds"
    truths = make_dataset(root, FRAMES)
    big = make_dataset(tmp_path / "big", [(0.3, 20.0)], n=82_000)[0]
    shutil.copy(tmp_path / "big" / "frames" / f"{big.fid}.npz", root / "frames" / "000003.npz")
    t2 = truths[2]
    Dataset(root).write_label(t2.fid, Label(PROPOSED, [RobotLabel(t2.T_world_base, SIZE,
                                                                  t2.center)],
                                            source="detector", extra={"score": 0.93}))
    errors: list[str] = []
    shot = tmp_path / "label-page.png"
    with label_server(root) as url, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            page.on("console", lambda m: errors.append(f"console: {m.text}")
                    if m.type == "error" else None)
            page.on("response", lambda r: errors.append(f"HTTP {r.status} {r.url}")
                    if r.status >= 400 else None)
            page.goto(url)
            s = wait_state(page, "s.ready && s.id === '000000' && !s.busy")
            assert s["counts"]["total"] == 4 and s["points"] > 10_000
            assert page.evaluate("!!document.createElement('canvas').getContext('webgl2')")

            # Frame 0: 3 clicks, the box appears; Enter writes it and moves on.
            for k in VISIBLE[0]:
                click_world(page, truths[0].corners[k])
            s = wait_state(page, "s.box && s.box.kind === 'clicks' && !s.busy")
            page.screenshot(path=str(shot))
            page.keyboard.press("Enter")
            s = wait_state(page, "s.id === '000001' && !s.busy")
            extra = assert_label_is_truth(root, truths[0])
            assert extra["accepted"] == "clicks" and len(extra["corners"]) == 3
            assert s["counts"]["labelled"] == 1

            # Frame 1, seen from behind: the box's front faces the headset; f flips it.
            for k in VISIBLE[1]:
                click_world(page, truths[1].corners[k])
            s = wait_state(page, "s.box && s.box.kind === 'clicks' && !s.busy")
            front = np.array(s["box"]["robot"]["front"])
            assert np.dot(front, truths[1].T_world_base[:3, 0]) < -0.99
            page.keyboard.press("f")
            wait_state(page, f"s.box && s.box.robot.front[0] * {front[0]} + s.box.robot.front[2]"
                             f" * {front[2]} < 0 && !s.busy")
            page.keyboard.press("Enter")
            wait_state(page, "s.id === '000002' && !s.busy && s.proposal !== null")
            assert_label_is_truth(root, truths[1])

            # Frame 2: the recording's proposal is shown; one key press accepts it.
            s = page.evaluate("window.robocal.state()")
            assert s["box"]["kind"] == "proposal"
            page.keyboard.press("Enter")
            s = wait_state(page, "s.id === '000003' && !s.busy")
            extra = assert_label_is_truth(root, t2, tol_m=1e-6)
            assert extra["accepted"] == "proposal" and extra["proposal"]["score"] == 0.93

            # Frame 3, 200k points: loading, drawing and picking stay quick.
            assert s["points"] >= 200_000
            timings = page.evaluate("""() => {
                const render = window.robocal.render();
                const c = document.getElementById('canvas').getBoundingClientRect();
                const t1 = performance.now();
                window.robocal.pickAt(c.left + c.width / 2, c.top + c.height / 2);
                return {render, pick: performance.now() - t1,
                        load: window.robocal.state().timings.loadMs};
            }""")
            print(f"200k-point frame: {timings}")
            page.screenshot(path=str(tmp_path / "label-page-200k.png"))
            # Generous bounds (software GL on 2 shared cores); typical: load ~0.3 s, pick
            # ~5 ms, render ~50 ms.
            assert timings["load"] < 5000 and timings["pick"] < 250
            assert timings["render"] < 1000
            page.keyboard.press("0")
            wait_state(page, "s.counts && s.counts.no_robot === 1 && !s.busy")
            page.keyboard.press("s")
            s = wait_state(page, "s.counts && s.counts.skipped === 1 && !s.busy")
            assert Dataset(root).label("000003").status == "skipped"

            # Back one frame: its label shows (green), and the counts add up.
            page.keyboard.press("p")
            s = wait_state(page, "s.id === '000002' && !s.busy && s.box !== null")
            assert s["box"]["kind"] == "label"
            assert {k: s["counts"][k] for k in ("labelled", "skipped", "done", "total")} == \
                {"labelled": 3, "skipped": 1, "done": 3, "total": 4}
            # ... and the API agrees with the page.
            counts = httpx.get(f"{url}/api/frames").json()["counts"]
            assert counts["labelled"] == 3 and counts["skipped"] == 1
        finally:
            browser.close()
    assert not errors, errors
    out = Path(os.environ.get("ROBOCAL_TEST_ARTIFACTS", "/tmp/robocal-test-artifacts"))
    out.mkdir(parents=True, exist_ok=True)
    for png in (shot, tmp_path / "label-page-200k.png"):
        shutil.copy(png, out / png.name)
        print(f"screenshot: {png} (copied to {out / png.name})")
    assert shot.stat().st_size > 10_000
