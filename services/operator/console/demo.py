"""Try the console without the rest of the system: one process, the simulator flying the
reference trajectory in real time, its FPV frames and status in the browser.

    .venv/bin/python -m services.operator.console.demo [--scenario PATH] [--port 8080]
    .venv/bin/python -m services.operator.console.demo --screenshot docs/console.png

Clicks become guidance points (the operator's click -> guidance geometry) drawn over the
view and on the map; there is no planner here, so the drone keeps to its reference.
Start / pause hold the sim clock.  ``--screenshot PATH`` instead starts at ``--start-time``
in slow motion (``--rtf``), clicks once in headless chromium and saves the page (the
README's picture).
"""
from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path


from common import messages as msgs
from services.operator.config import OperatorConfig
from services.operator.console.feed import ConsoleFeed
from services.operator.console.server import ConsoleServer
from services.operator.core import OperatorCore

log = logging.getLogger("htp.operator.console.demo")

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "sim" / "scenarios" / "soccer_field_changed.toml"


@dataclass(frozen=True)
class _Reply:
    """What the status panel shows of a 'replan' in the demo: nothing was optimized."""

    status: str = "no planner"
    opt_ms: float = float("nan")
    iterations: int = 0
    latency_ms: float | None = None


class Demo:
    """SimCore on the reference, feeding a ConsoleServer through a ConsoleFeed."""

    def __init__(self, scenario_path: Path, port: int, fps: float = 10.0, start_time: float = 0.0, rtf: float = 1.0):
        from common.reference import build_reference
        from common.scenario import load_scenario
        from services.sim.core import SimCore

        self.scenario = load_scenario(scenario_path)
        self.reference = build_reference(self.scenario)
        self.sim = SimCore(self.scenario, seed=0)
        self.sim.set_trajectory(self.reference)
        self.fps = fps
        self.rtf = rtf  # sim seconds per wall second
        self.console = ConsoleServer(port=port, on_click=self._on_click, on_command=self._on_command)
        self.feed = ConsoleFeed(self.console, self.scenario, mode="htp", reference=self.reference)
        while self.sim.t < start_time and not self.sim.done:
            self.sim.step(0.05)
            self._observe_depth()
        # No planner: the drone flies the reference, drawn as such (there is no replanned path).
        for event in self.sim.events():
            self.feed.on_event(msgs.Event(t=event.t, kind=msgs.EventKind(event.kind.value), gate=event.gate,
                                          detail=event.detail))
        self.core = OperatorCore(OperatorConfig(mode="htp"), self.scenario.world_size)  # remembers the frames clicks refer to
        self._lock = threading.Lock()
        self._running = threading.Event()
        self._stop = threading.Event()
        self._click_seq = 0
        self._thread = threading.Thread(target=self._loop, name="demo-sim", daemon=True)

    def start(self, running: bool = True) -> "Demo":
        self.console.start()
        if running:
            self._running.set()
        self.feed.set_mission("running" if running else "paused")
        self._show_frame()
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.console.stop()

    def _on_command(self, name: str) -> None:
        if name == "start":
            self._running.set()
        else:
            self._running.clear()
        self.feed.set_mission("running" if name == "start" else "paused")

    def _on_click(self, u: float, v: float, frame_seq: int) -> None:
        # The operator's own core turns the click into guidance, as in the deployed system.
        with self._lock:
            t = self.sim.t
            outcome = self.core.click(msgs.Click(t=t, seq=self._click_seq, u=u, v=v, source=msgs.ClickSource.CONSOLE,
                                                 frame_seq=frame_seq))
        self._click_seq += 1
        if outcome.guidance is None:
            log.info("click not used: %s", outcome.message)
            return
        self.feed.on_guidance(outcome.guidance)
        self.feed.on_reply(_Reply())

    def _observe_depth(self) -> None:
        # No mapper here: the depth camera's points go straight onto the map.
        if self.sim.depth_due():
            self.feed.on_depth_points(self.sim.depth_frame().points)

    def _show_frame(self) -> None:
        from services.sim.node import to_fpv_msg

        with self._lock:
            frame = to_fpv_msg(self.sim.fpv_frame())
            state = self.sim.state()
            self.core.on_fpv(frame)
            self.core.on_state(state)
        self.feed.on_state(msgs.State(t=state.t, p=state.p, v=state.v, a=state.a, q=state.q, w=state.w))
        self.feed.on_fpv(frame)
        self.feed.tick()

    def _loop(self) -> None:
        period = 1.0 / self.fps
        next_at = time.monotonic()
        while not self._stop.is_set():
            next_at = max(next_at + period, time.monotonic())
            self._stop.wait(max(0.0, next_at - time.monotonic()))
            if not self._running.is_set() or self.sim.done:
                self.feed.tick()
                continue
            with self._lock:
                t_end = self.sim.t + period * self.rtf
                while self.sim.t < t_end - 1e-9 and not self.sim.done:
                    self.sim.step(min(0.05, t_end - self.sim.t))
                    self._observe_depth()
                events = self.sim.events()
            for e in events:
                self.feed.on_event(msgs.Event(t=e.t, kind=msgs.EventKind(e.kind.value), gate=e.gate, detail=e.detail))
            self._show_frame()


def screenshot(demo: Demo, path: Path, click_uv=(0.50, 0.48), mouse_uv=(0.60, 0.66)) -> None:
    """Headless chromium: open the page, click once, move the cross, save ``path``."""
    from playwright.sync_api import sync_playwright

    from services.operator.console.bench import CHROMIUM, CHROMIUM_ARGS

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(demo.console.url)
            page.wait_for_function("() => window.htpConsole && htpConsole.framesShown > 0 && htpConsole.map", timeout=20000)
            box = page.locator("#fpv").bounding_box()
            page.mouse.click(box["x"] + click_uv[0] * box["width"], box["y"] + click_uv[1] * box["height"])
            page.wait_for_function("() => htpConsole.overlay && htpConsole.overlay.guidance", timeout=10000)
            page.mouse.move(box["x"] + mouse_uv[0] * box["width"], box["y"] + mouse_uv[1] * box["height"])
            page.wait_for_timeout(600)
            path.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(path))
        finally:
            browser.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO, help="scenario TOML")
    parser.add_argument("--port", type=int, default=8080, help="console port (0 = any free)")
    parser.add_argument("--fps", type=float, default=10.0, help="sim frames per second (real time)")
    parser.add_argument("--start-time", type=float, default=None,
                        help="fly this far (sim s) before showing anything (default 0; 7.75 with --screenshot)")
    parser.add_argument("--rtf", type=float, default=None,
                        help="real-time factor, sim s per wall s (default 1; 0.02 with --screenshot)")
    parser.add_argument("--screenshot", type=Path, default=None, help="save a screenshot here and exit")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    shot = args.screenshot is not None
    start_time = args.start_time if args.start_time is not None else (7.75 if shot else 0.0)
    rtf = args.rtf if args.rtf is not None else (0.02 if shot else 1.0)
    if not rtf > 0:
        parser.error("--rtf must be > 0")
    demo = Demo(args.scenario, 0 if shot else args.port, args.fps, start_time, rtf)
    demo.start()
    try:
        if args.screenshot is not None:
            screenshot(demo, args.screenshot)
            print(f"screenshot saved to {args.screenshot}")
        else:
            print(f"HTP console demo: open {demo.console.url}  (Ctrl-C to stop)", flush=True)
            while True:
                time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        demo.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
