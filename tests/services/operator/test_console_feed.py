"""ConsoleFeed: the operator's inputs become the right console payloads at the right rates."""
import io
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from common import messages as msgs
from common.bspline import UniformBSpline
from common.camera import PinholeCamera, camera_pose_from_body
from common.geometry import Pose, yaw_to_quat
from common.scenario import load_scenario
from services.operator.console.feed import ConsoleFeed, FeedConfig
from services.operator.console.views import project_to_image

SCENARIO = Path(__file__).resolve().parents[3] / "services" / "sim" / "scenarios" / "soccer_field_changed.toml"
CAMERA = PinholeCamera.from_fov(64, 48, np.deg2rad(90.0))
CAM_POSE = camera_pose_from_body(Pose(np.array([5.0, 5.0, 1.5]), yaw_to_quat(0.3)))


class RecordingConsole:
    """Stands in for ConsoleServer: records what would be published."""

    def __init__(self):
        self.frames, self.status, self.overlays, self.maps = [], [], [], []

    def publish_frame(self, image, meta):
        self.frames.append((image, meta))

    def publish_status(self, status):
        self.status.append(status)

    def publish_overlay(self, overlay):
        self.overlays.append(overlay)

    def publish_map(self, top_down):
        self.maps.append(top_down)


def fpv(seq, image=None, fmt="jpeg", t=1.0):
    if image is None:
        out = io.BytesIO()
        Image.new("RGB", (64, 48), (10, 20, 30)).save(out, format="JPEG")
        image = out.getvalue()
    return msgs.FpvFrame(t=t, seq=seq, width=64, height=48, K=CAMERA.K, pose=msgs.PoseMsg.of(CAM_POSE),
                         format=fmt, image=image)


def state(t=1.0, v=(3.0, 4.0, 0.0)):
    return msgs.State(t=t, p=CAM_POSE.p, v=np.array(v), a=np.zeros(3), q=yaw_to_quat(0.3), w=np.zeros(3))


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO)


def test_raw_frames_are_encoded_and_encoded_frames_pass_through():
    console = RecordingConsole()
    feed = ConsoleFeed(console)
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    feed.on_fpv(fpv(1, rgb.tobytes(), "rgb8"))
    image, meta = console.frames[-1]
    assert meta["format"] == "jpeg" and meta["seq"] == 1
    assert Image.open(io.BytesIO(image)).size == (64, 48)
    original = fpv(2)
    feed.on_fpv(original)
    assert console.frames[-1][0] == original.image and console.frames[-1][1]["format"] == "jpeg"


def test_each_frame_gets_an_overlay_projected_with_its_own_pose():
    console = RecordingConsole()
    feed = ConsoleFeed(console)
    feed.on_state(state())
    point = CAM_POSE.p + 4.0 * CAM_POSE.rotation @ np.array([0.2, -0.1, 1.0])
    feed.on_guidance(msgs.Guidance(t=1.0, seq=0, p=point, click_seq=0))
    assert console.overlays == []  # no frame yet: nothing to project into
    spline = UniformBSpline(0.0, 0.5, CAM_POSE.p + np.outer(np.arange(12) * 0.5, [np.cos(0.3), np.sin(0.3), 0.0]))
    feed.on_trajectory(spline)
    feed.on_fpv(fpv(7))
    overlay = console.overlays[-1]
    assert overlay["frame_seq"] == 7
    assert np.allclose(overlay["guidance"], project_to_image(point[None], CAMERA, CAM_POSE.p, CAM_POSE.q)[0])
    drawn = [p for p in overlay["path"] if p is not None]
    assert len(drawn) > 10
    # the path ahead runs along the flight direction, which the camera looks along: the image centre
    assert np.allclose(drawn[-1], [0.5, 0.5], atol=1e-6)


def test_guidance_is_dropped_after_its_hold_time():
    console = RecordingConsole()
    feed = ConsoleFeed(console, config=FeedConfig(guidance_hold_s=2.0))
    feed.on_state(state(t=1.0))
    feed.on_guidance(msgs.Guidance(t=1.0, seq=0, p=CAM_POSE.p + CAM_POSE.rotation @ [0, 0, 4.0], click_seq=0))
    feed.on_fpv(fpv(1))
    assert console.overlays[-1]["guidance"] is not None
    feed.on_state(state(t=3.5))
    feed.on_fpv(fpv(2, t=3.5))
    assert console.overlays[-1]["guidance"] is None


def test_status_counts_gates_collisions_and_shows_the_reply(scenario):
    console = RecordingConsole()
    feed = ConsoleFeed(console, scenario, mode="non_hg")
    feed.on_state(state(v=(3.0, 4.0, 0.0)))
    for kind, gate in [("gate_passed", 0), ("gate_passed", 1), ("gate_missed", 2), ("collision", None)]:
        feed.on_event(msgs.Event(t=2.0, kind=msgs.EventKind(kind), gate=gate, detail=""))

    class Record:
        status, opt_ms, iterations, latency_ms = "ok", 26.3, 22, 41.0

    feed.on_reply(Record())
    status = feed.status()
    assert status["speed"] == pytest.approx(5.0)
    assert (status["gates_passed"], status["next_gate"], status["gates_total"]) == (2, 3, len(scenario.gates))
    assert status["collisions"] == 1
    assert (status["planner_status"], status["last_replan_ms"], status["click_to_reply_ms"]) == ("ok", 26.3, 41.0)
    assert status["mode"] == "non_hg" and status["replans"] == 1
    feed.on_event(msgs.Event(t=9.0, kind=msgs.EventKind.FINISHED, gate=None, detail=""))
    assert feed.status()["mission"] == "finished"


def test_status_and_map_are_published_at_their_rates(scenario):
    console = RecordingConsole()
    feed = ConsoleFeed(console, scenario, config=FeedConfig(status_period_s=0.2, map_period_s=0.5))
    feed.on_state(state())
    for now in np.arange(0.0, 1.0001, 0.05):
        feed.tick(now)
        feed.on_state(state())  # the map stays dirty
    assert len(console.status) == 6  # t = 0, 0.2, ..., 1.0
    assert len(console.maps) == 3  # t = 0, 0.5, 1.0
    top_down = console.maps[-1]
    assert top_down["vehicle"] == pytest.approx([5.0, 5.0, 0.3])
    assert len(top_down["gates"]) == len(scenario.gates)
    assert len(top_down["reference"]) > 50  # rebuilt from the prior map


def test_edf_tiles_become_map_obstacles(scenario):
    console = RecordingConsole()
    feed = ConsoleFeed(console, scenario)
    codes = np.full((8, 8, 8), 65535, dtype=np.uint16)
    codes[2, 3, 4] = 0
    feed.on_edf_tile(msgs.EdfTile(t=0.0, index=(10, 10, 0), version=1, resolution=0.1, tile_size=8,
                                  origin=(0.0, 0.0, 0.0), d_max=1.0, codes=codes))
    obstacles = feed.map()["obstacles"]
    assert len(obstacles) == 1
    voxel_centre = np.array([10 * 8 + 2 + 0.5, 10 * 8 + 3 + 0.5]) * 0.1  # m: tile corner + voxel
    assert np.all(np.abs(np.array(obstacles[0]) - voxel_centre) <= 0.25 / 2)  # within half a map cell


def test_mission_state_is_inferred_from_the_sim_clock_unless_set():
    feed = ConsoleFeed(RecordingConsole(), config=FeedConfig(stall_s=0.05))
    assert feed.status()["mission"] == "waiting"
    feed.on_state(state(t=1.0))
    assert feed.status()["mission"] == "running"
    time.sleep(0.1)
    assert feed.status()["mission"] == "stopped"
    feed.on_state(state(t=1.1))
    assert feed.status()["mission"] == "running"
    feed.set_mission("paused")
    assert feed.status()["mission"] == "paused"


def test_a_clock_held_at_zero_is_ready_to_start():
    feed = ConsoleFeed(RecordingConsole(), config=FeedConfig(stall_s=0.05))
    feed.on_state(state(t=0.0))
    time.sleep(0.1)
    feed.on_state(state(t=0.0))
    assert feed.status()["mission"] == "ready"
    feed.on_state(state(t=0.01))
    assert feed.status()["mission"] == "running"


def test_the_initial_trajectory_is_the_reference_when_no_scenario_gives_one():
    feed = ConsoleFeed(RecordingConsole())
    spline = UniformBSpline(0.0, 0.5, np.random.default_rng(2).normal(size=(10, 3)))
    feed.on_trajectory(msgs.TrajectoryMsg(t=0.0, seq=0, trajectory=spline, reason=msgs.TrajectoryReason.GUIDANCE))
    assert feed.reference is None
    feed.on_trajectory(msgs.TrajectoryMsg(t=0.0, seq=1, trajectory=spline, reason=msgs.TrajectoryReason.INITIAL))
    assert feed.reference is spline
