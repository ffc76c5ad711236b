"""The operator core: a click is cast from the frame it was made on, at the latest speed."""
import math
from dataclasses import dataclass

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.geometry import Pose, yaw_to_quat, quat_mul
from common.camera import Q_BODY_CAM
from common.messages import ReplanReply, ReplanStatus
from services.operator.config import GuidanceConfig, OperatorConfig
from services.operator.core import ClickStatus, OperatorCore
from services.operator.guidance import click_to_guidance
from services.operator.pilot import Click

CAM = PinholeCamera.from_fov(320, 240, math.radians(90))


@dataclass
class Frame:
    t: float
    seq: int
    camera: PinholeCamera
    pose: Pose


@dataclass
class State:
    t: float
    v: np.ndarray
    p: np.ndarray = None


def cam_pose(x, yaw):
    return Pose(np.array([x, 2.0, 1.5]), quat_mul(yaw_to_quat(yaw), Q_BODY_CAM))


def test_click_uses_the_pose_of_its_own_frame_and_the_latest_speed():
    core = OperatorCore()
    core.on_fpv(Frame(0.0, 0, CAM, cam_pose(0.0, 0.0)))
    core.on_fpv(Frame(0.1, 1, CAM, cam_pose(0.5, 0.3)))
    now = np.array([1.2, 2.1, 1.5])
    core.on_state(State(0.1, np.array([3.0, 4.0, 0.0]), now))
    out = core.click(Click(t=0.5, u=0.3, v=0.6, frame_seq=0, seq=0))
    assert out.status is ClickStatus.OK
    # cast from frame 0's pose, 5 m/s x 1 s from where the drone is now
    expected = click_to_guidance(0.3, 0.6, CAM, cam_pose(0.0, 0.0), 5.0, t_pred=1.0, min_depth=2.5, now_position=now)
    assert np.linalg.norm(expected - now) == pytest.approx(5.0)
    np.testing.assert_allclose(out.guidance.p, expected)
    np.testing.assert_allclose(out.request.guidance, expected)
    assert out.request.click_seq == 0 and out.guidance.click_seq == 0
    # the request names the ray's camera (frame 0's), and the point lies on the clicked ray from it
    origin = cam_pose(0.0, 0.0).p
    np.testing.assert_allclose(out.request.guidance_origin, origin)
    ray = cam_pose(0.0, 0.0).rotation @ CAM.click_ray(0.3, 0.6)
    np.testing.assert_allclose(np.cross(expected - origin, ray / np.linalg.norm(ray)), 0.0, atol=1e-9)
    # frame_seq None = the latest frame
    latest = core.click(Click(t=0.6, u=0.3, v=0.6, frame_seq=None, seq=1))
    np.testing.assert_allclose(latest.guidance.p, click_to_guidance(0.3, 0.6, CAM, cam_pose(0.5, 0.3), 5.0,
                                                                    now_position=now))
    assert latest.request.seq == out.request.seq + 1
    plain = OperatorCore(OperatorConfig(guidance=GuidanceConfig(from_current_position=False)))
    plain.on_fpv(Frame(0.0, 0, CAM, cam_pose(0.0, 0.0)))
    plain.on_state(State(0.1, np.array([3.0, 4.0, 0.0]), now))
    out = plain.click(Click(t=0.5, u=0.3, v=0.6, frame_seq=0, seq=0))
    assert np.linalg.norm(out.guidance.p - cam_pose(0.0, 0.0).p) == pytest.approx(5.0)


def test_forgotten_or_missing_frames_are_rejected_not_guessed():
    core = OperatorCore(OperatorConfig(frame_ring=3))
    assert core.click(Click(t=0.0, u=0.5, v=0.5, frame_seq=None, seq=0)).status is ClickStatus.NO_FRAME
    for k in range(5):
        core.on_fpv(Frame(0.1 * k, k, CAM, cam_pose(k, 0.0)))
    assert core.click(Click(t=0.5, u=0.5, v=0.5, frame_seq=1, seq=1)).status is ClickStatus.UNKNOWN_FRAME
    assert core.click(Click(t=0.5, u=0.5, v=0.5, frame_seq=2, seq=2)).status is ClickStatus.OK
    assert core.click(Click(t=0.5, u=1.5, v=0.5, frame_seq=2, seq=3)).status is ClickStatus.INVALID
    assert len(core.rejected) == 3 and len(core.requests) == 1


@pytest.mark.parametrize("u, v, edge_ray, sent", [
    (0.3, 0.6, 0.01, True), (0.005, 0.6, 0.01, False), (0.3, 0.996, 0.01, False),
    (0.3, 0.0, 0.0, True),                      # off: even a click on the border keeps its ray
])
def test_a_click_at_the_image_s_edge_goes_without_its_ray_s_origin(u, v, edge_ray, sent):
    core = OperatorCore(OperatorConfig(guidance=GuidanceConfig(edge_ray=edge_ray)))
    core.on_fpv(Frame(0.0, 0, CAM, cam_pose(0.0, 0.0)))
    core.on_state(State(0.1, np.array([3.0, 4.0, 0.0]), np.array([0.2, 2.0, 1.5])))
    out = core.click(Click(t=0.5, u=u, v=v, frame_seq=0, seq=0))
    assert out.status is ClickStatus.OK and out.request.guidance is not None    # the point is sent either way
    assert (out.request.guidance_origin is not None) is sent
    with pytest.raises(ValueError, match="edge_ray"):
        GuidanceConfig(edge_ray=0.5)


def test_non_hg_requests_carry_no_guidance():
    core = OperatorCore(OperatorConfig(mode="non_hg"))
    core.on_fpv(Frame(0.0, 0, CAM, cam_pose(0.0, 0.0)))
    out = core.click(Click(t=0.3, u=0.5, v=0.5, frame_seq=0, seq=0))
    assert out.status is ClickStatus.OK and out.request.guidance is None and out.guidance is not None
    assert out.request.guidance_origin is None


def test_replies_are_logged_with_click_latency():
    core = OperatorCore()
    core.on_fpv(Frame(0.0, 0, CAM, cam_pose(0.0, 0.0)))
    out = core.click(Click(t=0.3, u=0.5, v=0.5, frame_seq=0, seq=4), stamp_ns=1_000_000_000)
    assert core.pending == 1
    reply = ReplanReply(seq=out.request.seq, status=ReplanStatus.OK, iterations=12, evaluations=20, opt_ms=2.5)
    rec = core.on_reply(reply, received_ns=1_007_500_000, t=0.31)
    assert rec.latency_ms == pytest.approx(7.5) and rec.click_seq == 4 and rec.status == "ok"
    assert core.pending == 0
    session = core.session()
    assert session["clicks"][0]["seq"] == 4 and session["replies"][0]["iterations"] == 12
    unknown = core.on_reply(ReplanReply(seq=99, status=ReplanStatus.BUSY))
    assert unknown.latency_ms is None


def test_wire_frames_with_intrinsics_are_accepted():
    @dataclass
    class WireFrame:
        t: float
        seq: int
        width: int
        height: int
        K: tuple
        pose: dict

    core = OperatorCore()
    core.on_fpv(WireFrame(0.0, 3, 320, 240, CAM.K, cam_pose(0.0, 0.0).to_dict()))
    out = core.click(Click(t=0.3, u=0.5, v=0.5, frame_seq=3, seq=0))
    np.testing.assert_allclose(out.guidance.p, [2.5, 2.0, 1.5], atol=1e-9)


def test_a_core_that_knows_the_world_keeps_guidance_inside_it():
    size = np.array([55.0, 40.0, 5.0])
    core = OperatorCore(world_size=size)
    blind = OperatorCore()
    for c in (core, blind):
        c.on_fpv(Frame(0.0, 0, CAM, cam_pose(10.0, 0.0)))
        c.on_state(State(0.0, np.array([6.0, 0.0, 0.0]), np.array([10.0, 2.0, 1.5])))
    floor = Click(t=0.1, u=0.5, v=1.0, frame_seq=0, seq=0)      # the bottom edge: the floor ahead
    assert blind.click(floor).guidance.p[2] < 0.0
    out = core.click(floor)
    assert out.status is ClickStatus.OK
    inset = GuidanceConfig().world_inset
    assert out.guidance.p[2] == pytest.approx(inset) and np.all(out.request.guidance <= size - inset)
    with pytest.raises(ValueError):
        OperatorCore(world_size=[55.0, 40.0, 0.5])                # thinner than twice the inset
