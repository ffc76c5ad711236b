"""End to end: a click in the browser console becomes ``operator/click`` and
``operator/guidance`` on Zenoh, and the planner's reply shows in the status panel.

The operator service runs as its own process (``htp operator --pilot console``); this test
plays the simulator (FPV frames and states on ``sim/fpv`` / ``sim/state``) and the planner
(the ``planner/replan`` queryable) on loopback, and drives the page with headless chromium.
"""
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common import messages as msgs
from common import transport as tr
from common.camera import PinholeCamera, camera_pose_from_body
from common.geometry import Pose, yaw_to_quat
from services.operator.console.testframes import render_test_frame
from services.operator.console.views import project_to_image

CHROMIUM = "/usr/bin/chromium"
pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(120),
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is not installed (deploy/setup.sh installs chromium)"),
]

NS = "console_e2e"
SCENARIO = Path(__file__).resolve().parents[3] / "services" / "sim" / "scenarios" / "soccer_field_changed.toml"
CAMERA = PinholeCamera.from_fov(640, 480, np.deg2rad(90.0))
BODY = Pose(np.array([5.0, 5.0, 1.5]), yaw_to_quat(0.4))
CAM_POSE = camera_pose_from_body(BODY)
VELOCITY = 4.0 * np.array([np.cos(0.4), np.sin(0.4), 0.0])  # m/s: guidance depth = 4 m * 1 s
REPLY_OPT_MS = 26.3


class FakeSim:
    """Publishes FPV frames (15 Hz) and states (50 Hz) of a drone hovering-forward at BODY."""

    def __init__(self, bus: tr.Bus):
        self.fpv = bus.publisher(msgs.FpvFrame)
        self.state = bus.publisher(msgs.State)
        self.frames_on = threading.Event()
        self.frames_on.set()
        self.stop = threading.Event()
        self.last_frame_seq = None
        self.t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        images = [render_test_frame(i) for i in range(16)]
        seq, tick = 0, 0
        while not self.stop.wait(0.02):
            t = time.monotonic() - self.t0
            self.state.send(msgs.State(t=t, p=BODY.p, v=VELOCITY, a=np.zeros(3), q=BODY.q, w=np.zeros(3), seq=tick))
            if tick % 3 == 0 and self.frames_on.is_set():
                self.fpv.send(msgs.FpvFrame(t=t, seq=seq, width=640, height=480, K=CAMERA.K,
                                            pose=msgs.PoseMsg.of(CAM_POSE), format="jpeg", image=images[seq % 16]))
                self.last_frame_seq = seq
                seq += 1
            tick += 1

    def pause_frames(self):
        self.frames_on.clear()
        time.sleep(0.2)
        return self.last_frame_seq

    def close(self):
        self.stop.set()
        self.thread.join()


@pytest.fixture
def system():
    endpoint = tr.loopback_endpoint()
    bus = tr.Bus.open(tr.TransportConfig(mode="peer", listen=(endpoint,), ns=NS), "test")
    clicks, guidance, requests = queue.Queue(), queue.Queue(), queue.Queue()
    bus.subscribe(msgs.Click, lambda m, k, r: clicks.put(m))
    bus.subscribe(msgs.Guidance, lambda m, k, r: guidance.put(m))
    commands = queue.Queue()
    bus.subscribe(msgs.Command, lambda m, k, r: commands.put(m))

    def planner(query):
        request = msgs.decode(msgs.ReplanRequest, query.payload.to_bytes())
        requests.put(request)
        reply = msgs.ReplanReply(seq=request.seq, status=msgs.ReplanStatus.OK, iterations=22, evaluations=40,
                                 opt_ms=REPLY_OPT_MS, costs={"hg": 0.1, "total": 1.0})
        query.reply(query.key_expr, msgs.encode(reply))

    bus.queryable(bus.keys.replan, planner)
    node = subprocess.Popen(
        [sys.executable, "-c", "from services.cli import main; raise SystemExit(main())", "operator",
         "--pilot", "console", "--console-port", "0", "--scenario", str(SCENARIO),
         "--connect", endpoint, "--zenoh-mode", "peer", "--ns", NS],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=str(Path(__file__).resolve().parents[3]))
    url, lines = None, []
    deadline = time.monotonic() + 30
    while url is None and time.monotonic() < deadline:
        line = node.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("htp operator console: "):
            url = line.split(": ", 1)[1].strip()
    if url is None:
        node.kill()
        pytest.fail("the operator did not print its console URL:\n" + "".join(lines))
    threading.Thread(target=lambda: [lines.append(x) for x in node.stdout], daemon=True).start()
    sim = FakeSim(bus)
    yield {"url": url, "sim": sim, "clicks": clicks, "guidance": guidance, "requests": requests, "log": lines,
           "node": node, "commands": commands}
    sim.close()
    node.terminate()
    try:
        node.wait(10)
    except subprocess.TimeoutExpired:
        node.kill()
    bus.close()


@pytest.fixture
def page(system):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                                           "--disable-component-update", "--no-first-run", "--disable-sync"])
        pg = browser.new_page(viewport={"width": 1280, "height": 800})
        pg.goto(system["url"])
        yield pg
        browser.close()


def test_a_browser_click_becomes_click_and_guidance_on_zenoh_and_the_reply_shows(system, page):
    page.wait_for_function("() => window.htpConsole && htpConsole.framesShown > 2", timeout=30000)
    last = system["sim"].pause_frames()
    page.wait_for_function(f"() => htpConsole.shownSeq === {last}", timeout=10000)
    u, v = 0.3, 0.6
    box = page.locator("#fpv").bounding_box()
    page.mouse.click(box["x"] + u * box["width"], box["y"] + v * box["height"])

    click = system["clicks"].get(timeout=10)
    # the browser reports whole CSS pixels: one pixel of the displayed image is the tolerance
    assert abs(click.u - u) <= 1.0 / box["width"] and abs(click.v - v) <= 1.0 / box["height"]
    assert click.source is msgs.ClickSource.CONSOLE
    assert click.frame_seq == last

    point = system["guidance"].get(timeout=10)
    assert point.click_seq == click.seq
    # the guidance point lies on the click's ray, at least speed * t_pred = 4 m ahead (the
    # operator may add the frame's age to t_pred) and within the guidance depth cap
    assert 4.0 - 1e-6 <= np.linalg.norm(point.p - CAM_POSE.p) <= 20.0 + 1e-6
    assert np.allclose(project_to_image(point.p[None], CAMERA, CAM_POSE.p, CAM_POSE.q)[0], [click.u, click.v], atol=1e-9)

    request = system["requests"].get(timeout=10)
    assert request.mode is msgs.ReplanMode.HTP and np.allclose(request.guidance, point.p)
    page.wait_for_function("() => document.getElementById('st-planner').textContent === 'ok'", timeout=10000)
    page.wait_for_function(f"() => document.getElementById('st-replan').textContent === '{REPLY_OPT_MS} ms'",
                           timeout=10000)
    assert page.locator("#st-speed").inner_text() == "4.00 m/s"
    assert page.locator("#st-gates").inner_text() == "0 / 10"

    # the operator draws the guidance point where it was clicked (same frame, same pose) ...
    page.wait_for_function("() => htpConsole.overlay && htpConsole.overlay.guidance", timeout=10000)
    drawn = page.evaluate("htpConsole.overlay.guidance")
    assert np.allclose(drawn, [click.u, click.v], atol=1e-6)
    # ... and the mini-map shows the scenario's gates, the vehicle and the guidance point
    page.wait_for_function("() => htpConsole.map && htpConsole.map.guidance", timeout=10000)
    top_down = page.evaluate("htpConsole.map")
    assert len(top_down["gates"]) == 10 and len(top_down["reference"]) > 50
    assert np.allclose(top_down["vehicle"][:2], BODY.p[:2]) and np.allclose(top_down["guidance"], point.p[:2], atol=1e-3)


def test_garbage_from_a_browser_does_not_hurt_the_operator_service(system, page):
    page.wait_for_function("() => window.htpConsole && htpConsole.framesShown > 0", timeout=30000)
    errors = page.evaluate("""async () => {
        const ws = new WebSocket(`ws://${location.host}/ws`);
        await new Promise((ok) => (ws.onopen = ok));
        const errors = [];
        ws.onmessage = (ev) => { if (typeof ev.data === 'string' && JSON.parse(ev.data).type === 'error') errors.push(JSON.parse(ev.data).reason); };
        for (const m of ['{', '{"type": "click", "u": -1, "v": 0, "frame_seq": 0}', '{"type": "command", "name": "land"}',
                         '{"type": "click", "u": 0.5, "v": 0.5, "frame_seq": "x"}', new Uint8Array(9000)]) ws.send(m);
        await new Promise((ok) => setTimeout(ok, 500));
        ws.close();
        return errors;
    }""")
    assert errors == ["malformed_json", "out_of_range", "out_of_range", "wrong_type", "binary"]
    assert system["node"].poll() is None  # still running
    assert system["clicks"].empty()  # nothing of that reached the bus
    last = system["sim"].pause_frames()
    page.wait_for_function(f"() => htpConsole.shownSeq === {last}", timeout=10000)
    box = page.locator("#fpv").bounding_box()
    page.mouse.click(box["x"] + 0.5 * box["width"], box["y"] + 0.5 * box["height"])
    click = system["clicks"].get(timeout=10)
    assert click.frame_seq == last and abs(click.u - 0.5) < 0.01


def test_the_pause_and_start_buttons_become_commands_on_zenoh(system, page):
    page.wait_for_function("() => window.htpConsole && htpConsole.framesShown > 0", timeout=30000)
    page.locator("#btn-pause").click()
    cmd = system["commands"].get(timeout=10)
    assert cmd.name is msgs.CommandName.PAUSE and cmd.seq == 0 and cmd.t > 0
    page.wait_for_function("() => document.getElementById('mission-state').textContent === 'mission: paused'",
                           timeout=10000)
    page.keyboard.press("s")
    cmd = system["commands"].get(timeout=10)
    assert cmd.name is msgs.CommandName.START and cmd.seq == 1
    # the fake sim's clock runs: the page shows the mission running again
    page.wait_for_function("() => document.getElementById('mission-state').textContent === 'mission: running'",
                           timeout=10000)
