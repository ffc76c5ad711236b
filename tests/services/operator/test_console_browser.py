"""The operator console in a real headless browser (Debian's chromium, driven by Playwright).

A fake publisher thread renders numbered test frames (the seq is also written into a strip
of black / white blocks, so the test can read back which frame the page shows).  Skipped
only when /usr/bin/chromium is missing (``deploy/setup.sh`` installs it).
"""
import json
import math
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.operator.console import ConsoleServer
from services.operator.console.testframes import render_test_frame

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[3] / "out" / "artifacts"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(120),
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is not installed (deploy/setup.sh installs chromium)"),
]

WIDTH, HEIGHT = 640, 480


class FramePublisher:
    """Publishes numbered test frames at ``fps`` from its own thread, like the node's
    Zenoh callback would."""

    def __init__(self, server: ConsoleServer, fps: float = 20.0, first_seq: int = 0):
        self.server, self.fps, self.seq = server, fps, first_seq
        self.last_published = None
        self._run = threading.Event()
        self._run.set()
        self._stop = threading.Event()
        self._frames = {}  # a small cache: encoding is not what is tested
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        period = 1.0 / self.fps
        next_at = time.monotonic()
        while not self._stop.is_set():
            if self._run.is_set():
                image = self._frames.get(self.seq % 120)
                if image is None or image[0] != self.seq:
                    image = (self.seq, render_test_frame(self.seq, WIDTH, HEIGHT))
                self.server.publish_frame(image[1], {"seq": self.seq, "t": self.seq * period,
                                                     "width": WIDTH, "height": HEIGHT, "format": "jpeg"})
                self.last_published = self.seq
                self.seq += 1
            next_at += period
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    def pause(self):
        self._run.clear()
        time.sleep(2.0 / self.fps)
        return self.last_published

    def resume(self):
        self._run.set()

    def close(self):
        self._stop.set()
        self._thread.join()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--no-first-run", "--disable-sync"],
        )
        yield b
        b.close()


@pytest.fixture
def console():
    clicks, commands = queue.Queue(), queue.Queue()
    server = ConsoleServer(port=0, on_click=lambda u, v, s: clicks.put((u, v, s)), on_command=commands.put)
    server.clicks, server.commands = clicks, commands
    server.start()
    publisher = FramePublisher(server)
    server.publisher = publisher
    yield server
    publisher.close()
    server.stop()


@pytest.fixture
def page(browser, console):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    pg.page_errors = []
    pg.on("pageerror", lambda exc: pg.page_errors.append(str(exc)))
    pg.goto(console.url)
    wait_for(pg, "htpConsole.framesShown > 0")
    yield pg
    assert pg.page_errors == [], pg.page_errors
    context.close()


def wait_for(pg, expression, timeout_s=15.0):
    pg.wait_for_function(f"() => window.htpConsole && ({expression})", timeout=timeout_s * 1000)


def shown(pg):
    """What the page shows now: the seq it reports and the seq read from the canvas pixels."""
    return pg.evaluate("""() => {
        const c = document.getElementById('fpv');
        const px = c.getContext('2d').getImageData(0, c.height - 8, 16 * 8, 8).data;
        let code = 0;
        for (let i = 0; i < 16; i++) {
            const o = 4 * (4 * 128 + i * 8 + 4);  // row 4 of the 128 x 8 strip, block centre
            code = code * 2 + ((px[o] + px[o + 1] + px[o + 2]) / 3 > 127 ? 1 : 0);
        }
        return {seq: htpConsole.shownSeq, code, frames: htpConsole.framesShown, w: c.width, h: c.height};
    }""")


def test_page_loads_and_frames_keep_updating(page, console):
    assert page.title() == "HTP operator console"
    first = shown(page)
    time.sleep(2.0)
    later = shown(page)
    # published at 20 fps for 2 s: ~40 frames; the bar is well below that so a busy
    # machine does not fail it, and well above "stuck".
    assert later["frames"] - first["frames"] >= 10, (first, later)
    assert later["seq"] > first["seq"]
    assert (later["w"], later["h"]) == (WIDTH, HEIGHT)
    # the image on the canvas is the frame whose seq the page would put on a click
    console.publisher.pause()
    time.sleep(0.3)
    now = shown(page)
    assert now["code"] == now["seq"] % 65536
    assert page.locator("#conn").inner_text() == "live"


@pytest.mark.parametrize("viewport, u, v", [((1280, 800), 0.25, 0.75), ((900, 700), 0.8, 0.2)])
def test_click_on_the_image_yields_normalized_uv_and_the_frame_seq(browser, console, viewport, u, v):
    context = browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
    pg = context.new_page()
    try:
        pg.goto(console.url)
        wait_for(pg, "htpConsole.framesShown > 0")
        last = console.publisher.pause()
        wait_for(pg, f"htpConsole.shownSeq === {last}")
        box = pg.locator("#fpv").bounding_box()
        assert abs(box["width"] / box["height"] - WIDTH / HEIGHT) < 0.01  # not stretched
        pg.mouse.click(box["x"] + u * box["width"], box["y"] + v * box["height"])
        cu, cv, seq = console.clicks.get(timeout=10)
        one_pixel = 1.0 / min(box["width"], box["height"])
        assert abs(cu - u) <= one_pixel and abs(cv - v) <= one_pixel
        assert seq == last
        wait_for(pg, "htpConsole.clicksAcked === 1")
        assert f"frame {last}" in pg.locator("#last-click").inner_text()
    finally:
        console.publisher.resume()
        context.close()


def test_crosshair_follows_the_mouse(page):
    box = page.locator("#fpv").bounding_box()
    for u, v in [(0.1, 0.1), (0.5, 0.5), (0.9, 0.6)]:
        page.mouse.move(box["x"] + u * box["width"], box["y"] + v * box["height"])
        mouse = page.evaluate("htpConsole.mouse")
        assert math.isclose(mouse["u"], u, abs_tol=0.01) and math.isclose(mouse["v"], v, abs_tol=0.01)
    page.mouse.move(box["x"] + box["width"] + 50, box["y"] - 20)
    assert page.evaluate("htpConsole.mouse") is None


def canvas_rgb(page, u, v):
    return page.evaluate(f"""() => {{
        const c = document.getElementById('fpv');
        return Array.from(c.getContext('2d').getImageData(Math.round({u} * c.width), Math.round({v} * c.height), 1, 1).data);
    }}""")[:3]


def test_guidance_overlay_is_drawn_where_the_node_projected_it_and_g_toggles_it(page, console):
    page.mouse.move(0, 0)  # keep the crosshair out of the way
    console.publisher.pause()
    console.publish_overlay({"guidance": [0.3, 0.6], "path": [[0.5, 1.0], [0.4, 0.8], [0.3, 0.6]], "frame_seq": 1})
    wait_for(page, "htpConsole.overlay !== null")
    page.wait_for_timeout(200)
    pink = np.array([0xFF, 0x3E, 0xA5])
    assert np.abs(np.array(canvas_rgb(page, 0.3, 0.6)) - pink).max() < 40
    page.keyboard.press("g")
    page.wait_for_timeout(200)
    assert page.evaluate("htpConsole.showOverlay") is False
    assert np.abs(np.array(canvas_rgb(page, 0.3, 0.6)) - pink).max() > 60
    console.publisher.resume()


def test_status_panel_shows_the_replan_result(page, console):
    console.publish_status({"speed": 4.3, "next_gate": 3, "gates_passed": 3, "gates_total": 10, "collisions": 1,
                            "planner_status": "infeasible", "last_replan_ms": 91.94, "mode": "non_hg", "t": 12.5,
                            "mission": "running"})
    wait_for(page, "document.getElementById('st-planner').textContent === 'infeasible'")
    console.publish_status({"speed": 4.3, "next_gate": 3, "gates_passed": 3, "gates_total": 10, "collisions": 1,
                            "planner_status": "ok", "last_replan_ms": 26.3, "mode": "htp", "t": 13.0,
                            "mission": "running"})
    wait_for(page, "document.getElementById('st-planner').textContent === 'ok'")
    text = {k: page.locator(f"#st-{k}").inner_text() for k in
            ("speed", "next-gate", "gates", "collisions", "planner", "replan", "mode", "t")}
    assert text == {"speed": "4.30 m/s", "next-gate": "gate 4", "gates": "3 / 10", "collisions": "1",
                    "planner": "ok", "replan": "26.3 ms", "mode": "htp", "t": "13.00 s"}
    assert "bad" in page.locator("#st-collisions").get_attribute("class")
    # a figure that was not measured shows as a dash, not "NaN" or "null"
    console.publish_status({"speed": float("nan"), "last_replan_ms": None, "planner_status": "ok"})
    wait_for(page, "document.getElementById('st-replan').textContent === '–'")
    assert page.locator("#st-speed").inner_text() == "–"


def test_start_pause_buttons_and_keyboard_shortcuts(page, console):
    page.locator("#btn-start").click()
    assert console.commands.get(timeout=5) == "start"
    page.locator("#btn-pause").click()
    assert console.commands.get(timeout=5) == "pause"
    console.publish_status({"mission": "running"})
    wait_for(page, "htpConsole.status && htpConsole.status.mission === 'running'")
    page.keyboard.press(" ")
    assert console.commands.get(timeout=5) == "pause"
    console.publish_status({"mission": "paused"})
    wait_for(page, "htpConsole.status.mission === 'paused'")
    page.keyboard.press(" ")
    assert console.commands.get(timeout=5) == "start"
    page.keyboard.press("s")
    page.keyboard.press("p")
    assert [console.commands.get(timeout=5), console.commands.get(timeout=5)] == ["start", "pause"]
    page.keyboard.press("m")
    assert page.locator("#map-card").is_hidden()
    page.keyboard.press("m")
    assert page.locator("#map-card").is_visible()
    assert "Space" in page.locator(".keys").inner_text()


def test_malformed_websocket_messages_are_rejected_and_the_page_keeps_working(page, console):
    sent = page.evaluate("""async () => {
        const ws = new WebSocket(`ws://${location.host}/ws`);
        await new Promise((ok) => (ws.onopen = ok));
        const bad = ['garbage', '{"type": "click", "u": 2, "v": 0.5, "frame_seq": 1}', '{"type": "click"}',
                     '{"type": "rm -rf"}', '[]', '{"type": "click", "u": "a", "v": 0.1, "frame_seq": 1}',
                     JSON.stringify({type: 'click', u: 0.5, v: 0.5, frame_seq: 1, pad: 'x'.repeat(6000)}),
                     new Uint8Array([1, 2, 3])];
        const errors = [];
        ws.onmessage = (ev) => { if (typeof ev.data === 'string' && JSON.parse(ev.data).type === 'error') errors.push(JSON.parse(ev.data).reason); };
        for (const m of bad) ws.send(m);
        await new Promise((ok) => setTimeout(ok, 500));
        ws.close();
        return errors;
    }""")
    assert sent == ["malformed_json", "out_of_range", "missing_field", "unknown_type", "not_an_object",
                    "wrong_type", "oversize", "binary"]
    assert console.stats()["rejected_total"] == 8
    before = shown(page)["frames"]
    wait_for(page, f"htpConsole.framesShown > {before + 5}")
    box = page.locator("#fpv").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    u, v, _ = console.clicks.get(timeout=10)
    assert abs(u - 0.5) < 0.01 and abs(v - 0.5) < 0.01


def test_page_reconnects_after_the_server_restarts(page, console):
    port = int(console.url.split(":")[2].split("/")[0])
    console.publisher.close()
    console.stop()
    wait_for(page, "htpConsole.connected === false")
    assert "offline" in page.locator("#conn").inner_text()
    clicks = queue.Queue()
    restarted = ConsoleServer(port=port, on_click=lambda u, v, s: clicks.put((u, v, s))).start()
    publisher = FramePublisher(restarted, first_seq=5000)
    try:
        wait_for(page, "htpConsole.connects === 2 && htpConsole.shownSeq >= 5000", timeout_s=30)
        assert page.locator("#conn").inner_text() == "live"
        last = publisher.pause()
        wait_for(page, f"htpConsole.shownSeq === {last}")
        box = page.locator("#fpv").bounding_box()
        page.mouse.click(box["x"] + 0.4 * box["width"], box["y"] + 0.3 * box["height"])
        u, v, seq = clicks.get(timeout=10)
        assert seq == last and abs(u - 0.4) < 0.01 and abs(v - 0.3) < 0.01
    finally:
        publisher.close()
        restarted.stop()
        console.publisher = FramePublisher(console)  # the fixture's teardown closes it


def _demo_map():
    """A plausible top-down picture: a loop of gates with a reference through them."""
    angles = np.linspace(0.3, 2 * np.pi - 0.2, 10)
    gates = np.c_[27.5 + 20 * np.cos(angles), 20 + 14 * np.sin(angles)]
    yaw = angles + np.pi / 2
    s = np.linspace(0.1, 2 * np.pi - 0.1, 200)
    reference = np.c_[27.5 + 20 * np.cos(s), 20 + 14 * np.sin(s)]
    trajectory = reference[40:75] + np.c_[np.zeros(35), 1.2 * np.sin(np.linspace(0, np.pi, 35))]
    obstacles = [[20.0 + 0.1 * i, 33.0] for i in range(12)] + [{"center": [41.0, 12.0], "size": [1.0, 1.0], "yaw": 0.4}]
    return {"world_size": [55, 40, 5], "gates": np.c_[gates, yaw], "reference": reference, "trajectory": trajectory,
            "obstacles": obstacles, "vehicle": [*reference[52], yaw[2] + 0.1], "guidance": reference[72] + [0.0, 1.0]}


def test_screenshot(page, console):
    """Save the page with every panel filled in: out/artifacts/console.png."""
    console.publish_map(_demo_map())
    console.publish_status({"speed": 4.31, "next_gate": 3, "gates_passed": 3, "gates_total": 10, "collisions": 0,
                            "planner_status": "ok", "last_replan_ms": 26.3, "mode": "htp", "t": 12.48,
                            "mission": "running"})
    console.publish_overlay({"guidance": [0.62, 0.41],
                             "path": [[0.5, 1.02], [0.52, 0.86], [0.56, 0.66], [0.6, 0.5], [0.62, 0.41]],
                             "reference": [[0.5, 1.02], [0.46, 0.8], [0.43, 0.62], [0.41, 0.5]]})
    box = page.locator("#fpv").bounding_box()
    page.mouse.click(box["x"] + 0.62 * box["width"], box["y"] + 0.41 * box["height"])
    page.mouse.move(box["x"] + 0.66 * box["width"], box["y"] + 0.45 * box["height"])
    wait_for(page, "htpConsole.map !== null && htpConsole.clicksAcked === 1")
    page.wait_for_timeout(400)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / "console.png"
    page.screenshot(path=str(path))
    assert path.stat().st_size > 10_000
