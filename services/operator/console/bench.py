"""Console video benchmark: frames per second and publish-to-screen age in a real browser.

    htp bench console [--fps 15 30 0] [--seconds 8] [--size 640x480]
    (or .venv/bin/python -m services.operator.console.bench with the same options)

For each target rate (0 = as fast as the publisher can encode) it starts a ConsoleServer,
publishes synthetic JPEG frames from a thread (like the operator node's Zenoh callback),
opens the page in headless chromium (``/usr/bin/chromium``, driven by Playwright) and
prints a table: published and displayed frames per second, and the age of each displayed
frame from ``publish_frame`` to the canvas (median, p95).
"""
from __future__ import annotations

import argparse
import os
import threading
import time

import numpy as np

from services.operator.console.server import ConsoleServer
from services.operator.console.testframes import render_test_frame

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-sync"]


def _publisher(server: ConsoleServer, fps: float, width: int, height: int, stop: threading.Event, out: dict):
    frames = [render_test_frame(i, width, height) for i in range(30)]  # encoding is the node's cost, not ours
    seq, period = 0, (1.0 / fps if fps > 0 else 0.0)
    start = next_at = time.monotonic()
    while not stop.is_set():
        server.publish_frame(frames[seq % len(frames)], {"seq": seq, "t": seq * period, "width": width,
                                                         "height": height, "format": "jpeg"})
        seq += 1
        if period:
            next_at += period
            stop.wait(max(0.0, next_at - time.monotonic()))
        else:
            time.sleep(0.001)  # yield the GIL to the server thread
    out["published"] = seq
    out["elapsed"] = time.monotonic() - start


def measure(fps: float, seconds: float, width: int, height: int, browser) -> dict:
    server = ConsoleServer(port=0).start()
    stop, out = threading.Event(), {}
    thread = threading.Thread(target=_publisher, args=(server, fps, width, height, stop, out), daemon=True)
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        page = context.new_page()
        thread.start()
        page.goto(server.url)
        page.wait_for_function("() => window.htpConsole && htpConsole.framesShown > 2", timeout=20000)
        start_frames = page.evaluate("htpConsole.framesShown")
        page.evaluate("htpConsole.frameAges.length = 0")
        t0 = time.monotonic()
        time.sleep(seconds)
        shown = page.evaluate("htpConsole.framesShown") - start_frames
        elapsed = time.monotonic() - t0
        ages = np.array(page.evaluate("htpConsole.frameAges"), dtype=float)
    finally:
        stop.set()
        thread.join()
        context.close()
        stats = server.stats()
        server.stop()
    return {
        "target": fps,
        "published_fps": out["published"] / out["elapsed"],
        "shown_fps": shown / elapsed,
        "age_p50": float(np.median(ages)) if ages.size else float("nan"),
        "age_p95": float(np.percentile(ages, 95)) if ages.size else float("nan"),
        "skipped": stats["frames_skipped"],
        "sent": stats["frames_sent"],
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fps", type=float, nargs="+", default=[15.0, 30.0, 0.0],
                        help="publish rates to try (frames/s); 0 = as fast as possible")
    parser.add_argument("--seconds", type=float, default=8.0, help="measuring time per rate (s)")
    parser.add_argument("--size", default="640x480", help="frame size WIDTHxHEIGHT (pixels)")


def run(args) -> int:
    """``htp bench console``: the table for ``args.fps`` / ``args.seconds`` / ``args.size``."""
    try:
        width, height = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        print(f"--size must be WIDTHxHEIGHT, got {args.size!r}")
        return 2
    if not os.path.exists(CHROMIUM):
        print(f"{CHROMIUM} is missing: run deploy/setup.sh (it installs chromium)")
        return 2
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("playwright is missing: .venv/bin/pip install -e '.[dev]'")
        return 2

    rows = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            for fps in args.fps:
                rows.append(measure(fps, args.seconds, width, height, browser))
        finally:
            browser.close()
    print(f"console video, {width}x{height} JPEG, {args.seconds:g} s per row, headless chromium, {os.cpu_count()} CPUs")
    print(f"{'target fps':>10} {'published':>10} {'shown fps':>10} {'age p50 ms':>11} {'age p95 ms':>11} {'skipped':>8}")
    for r in rows:
        target = "max" if r["target"] <= 0 else f"{r['target']:g}"
        print(f"{target:>10} {r['published_fps']:10.1f} {r['shown_fps']:10.1f} {r['age_p50']:11.1f} "
              f"{r['age_p95']:11.1f} {r['skipped']:8d}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
