"""The standalone console demo: the simulator's frames reach the console, a click becomes a
guidance point drawn where it was clicked, start / pause hold the sim clock."""
import time

import numpy as np
import pytest

from services.operator.console.demo import DEFAULT_SCENARIO, Demo

pytestmark = pytest.mark.timeout(60)


def wait(pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def test_demo_streams_frames_turns_clicks_into_guidance_and_pauses():
    demo = Demo(DEFAULT_SCENARIO, port=0, fps=10.0, start_time=1.0, rtf=1.0)
    overlays = []
    publish_overlay = demo.console.publish_overlay
    demo.console.publish_overlay = lambda o: (overlays.append(o), publish_overlay(o))
    demo.start()
    try:
        assert wait(lambda: demo.console.stats()["frames_published"] >= 3)
        demo._on_command("pause")
        time.sleep(0.3)
        t_paused = demo.sim.t
        seq = demo.core.frame(None).seq  # the frame on screen while paused
        demo._on_click(0.5, 0.4, seq)
        assert overlays[-1]["frame_seq"] == seq
        assert np.allclose(overlays[-1]["guidance"], [0.5, 0.4], atol=1e-6)  # drawn where clicked
        time.sleep(0.5)
        assert demo.sim.t == t_paused
        assert demo.feed.status()["mission"] == "paused"
        demo._on_command("start")
        assert wait(lambda: demo.sim.t > t_paused)
        assert demo.feed.status()["mission"] == "running"
    finally:
        demo.stop()
