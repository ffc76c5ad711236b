import numpy as np
import pytest

from common.bspline import UniformBSpline
from common.reference import build_reference
from common.scenario import load_scenario
from services.sim.config import SimConfig
from services.sim.controller import ControlMode
from services.sim.core import SimCore
from services.sim.referee import EventKind

FAST = SimConfig(fpv_width=160, fpv_height=120, depth_width=80, depth_height=60)


@pytest.fixture(scope="module")
def short():
    return load_scenario("short_course")


def test_hover_at_the_start_within_5_cm_for_10_s(short):
    core = SimCore(short, FAST, seed=0)
    worst = 0.0
    for _ in range(1000):
        core.step(0.01)
        worst = max(worst, float(np.linalg.norm(core.state().p - short.start_position)))
    assert core.t == pytest.approx(10.0)
    assert worst <= 0.05
    assert core.mode is ControlMode.HOLDING and core.events() == []


def test_flying_the_reference_passes_every_gate_and_finishes(short):
    core = SimCore(short, FAST, seed=0)
    core.set_trajectory(build_reference(short))
    depth_frames = 0
    while not core.done and core.t < 15.0:
        core.step(0.005)
        if core.depth_due():
            depth_frames += 1
            frame = core.depth_frame()
            assert frame.points.dtype == np.float32 and frame.range_max == FAST.depth_range
    events = core.events()
    assert [e.kind for e in events] == [EventKind.GATE_PASSED] * 3 + [EventKind.FINISHED]
    assert [e.gate for e in events[:3]] == [0, 1, 2]
    assert core.outcome.kind is EventKind.FINISHED and core.events() == []
    assert depth_frames == pytest.approx(core.t * FAST.depth_hz, abs=1.5)


def test_same_seed_same_run_and_the_seed_drives_depth_noise(short):
    config = SimConfig(depth_noise_std=0.05, depth_width=80, depth_height=60, fpv_width=64, fpv_height=48)
    ref = build_reference(short)

    def run(seed):
        core = SimCore(short, config, seed=seed)
        core.set_trajectory(ref)
        states, clouds = [], []
        for _ in range(300):
            core.step(0.005)
            if core.depth_due():
                clouds.append(core.depth_frame().points)
            states.append(core.state().p)
        return np.array(states), clouds

    s1, c1 = run(3)
    s2, c2 = run(3)
    s3, c3 = run(4)
    assert np.array_equal(s1, s2) and np.array_equal(s1, s3)     # dynamics do not depend on the seed
    assert all(np.array_equal(a, b) for a, b in zip(c1, c2))
    nonempty = [i for i, c in enumerate(c1) if len(c)]
    assert nonempty and any(not np.array_equal(c1[i], c3[i]) for i in nonempty)


def test_sensor_schedules_follow_their_rates(short):
    core = SimCore(short, FAST, seed=0)
    depth_t, fpv_t = [], []
    for _ in range(200):                 # 1 s at 200 Hz
        if core.depth_due():
            depth_t.append(core.depth_frame().t)
        if core.fpv_due():
            f = core.fpv_frame()
            fpv_t.append(f.t)
            assert f.rgb.shape == (120, 160, 3) and f.object_ids.shape == (120, 160)
        core.step(0.005)
    assert len(depth_t) == 20 and len(fpv_t) == 15
    assert np.allclose(np.diff(depth_t), 0.05, atol=0.005 + 1e-9)
    # a frame nobody takes is not rendered, and skipping moves the schedule on
    seq_before = core.fpv_frame().seq
    core.step(1.0)
    assert core.fpv_due()
    core.skip_fpv()
    assert not core.fpv_due() and core.fpv_frame().seq == seq_before + 1


def test_trajectory_applies_at_its_time(short):
    core = SimCore(short, FAST, seed=0)
    target = short.start_position + [1.0, 0.0, 0.0]
    hold = UniformBSpline(0.0, 5.0, np.tile(target, (6, 1)))
    core.set_trajectory(hold, t_apply=1.0)
    core.step(0.995)
    assert core.mode is ControlMode.HOLDING
    core.step(0.01)
    assert core.mode is ControlMode.TRACKING
    core.step(3.0)
    assert np.linalg.norm(core.state().p - target) < 0.05
    # None = brake and hold
    core.set_trajectory(None)
    core.step(0.01)
    assert core.mode is ControlMode.HOLDING


def test_a_newer_trajectory_supersedes_a_pending_later_one(short):
    core = SimCore(short, FAST, seed=0)
    a = UniformBSpline(0.0, 5.0, np.tile(short.start_position, (6, 1)))
    b = UniformBSpline(0.0, 5.0, np.tile(short.start_position + [0, 0, 0.5], (6, 1)))
    core.set_trajectory(a, t_apply=2.0)
    core.set_trajectory(b, t_apply=1.0)
    core.step(3.0)
    assert core.controller.trajectory is b and core.trajectories_applied == 1


def test_bad_inputs_are_rejected(short):
    core = SimCore(short, FAST, seed=0)
    with pytest.raises(ValueError, match="dt"):
        core.step(0.0)
    with pytest.raises(ValueError, match="dt"):
        core.step(float("nan"))
    with pytest.raises(ValueError, match="t0, t_end"):
        core.set_trajectory("not a trajectory")
    with pytest.raises(ValueError, match="t_apply"):
        core.set_trajectory(None, t_apply=float("inf"))
    with pytest.raises(ValueError, match="physics_hz"):
        SimConfig(physics_hz=100.0)
    with pytest.raises(ValueError, match="fpv_format"):
        SimConfig(fpv_format="gif")
    for tilt in (90.0, float("nan"), "15", True):
        with pytest.raises(ValueError, match="fpv_uptilt_deg"):
            SimConfig(fpv_uptilt_deg=tilt)


def test_the_fpv_camera_is_pitched_up_by_its_uptilt_and_the_depth_camera_stays_level(short):
    level, tilted = (SimCore(short, SimConfig(fpv_width=160, fpv_height=120, depth_width=80, depth_height=60,
                                              fpv_uptilt_deg=tilt), seed=0) for tilt in (0.0, 20.0))
    for core in (level, tilted):
        core.step(0.5)                                                   # hovering, level
    axis = [core.fpv_frame().pose.rotation @ [0.0, 0.0, 1.0] for core in (level, tilted)]
    assert axis[0][2] == pytest.approx(0.0, abs=0.01)
    assert axis[1][2] == pytest.approx(np.sin(np.radians(20.0)), abs=0.01)
    depth_axis = tilted.depth_frame().pose.rotation @ [0.0, 0.0, 1.0]
    assert depth_axis == pytest.approx(axis[0], abs=1e-9)
    # the first gate, ahead at about the camera's height, shows lower in the tilted view
    rows = [np.nonzero(core.fpv_frame().object_ids == 100)[0].mean() for core in (level, tilted)]
    assert rows[1] > rows[0] + 10


def test_timeout_defaults_from_the_mission_time(short):
    core = SimCore(short, SimConfig(timeout_s=0.5, fpv_width=32, fpv_height=24), seed=0)
    core.step(1.0)
    assert core.done and core.outcome.kind is EventKind.TIMEOUT
    assert SimCore(short, FAST).referee.timeout_s == pytest.approx(2 * short.total_time_s + 10.0)


def test_the_changed_course_makes_the_old_reference_fail():
    changed = load_scenario("short_course_changed")
    core = SimCore(changed, FAST, seed=0)
    core.set_trajectory(build_reference(changed))          # built from the prior map
    while not core.done and core.t < 20.0:
        core.step(0.05)
    kinds = [e.kind for e in core.events()]
    assert EventKind.COLLISION in kinds or EventKind.GATE_MISSED in kinds


def test_steady_wind_is_rejected_by_the_integral_and_gusts_are_seeded(short):
    core = SimCore(short, SimConfig(wind=(3.0, -2.0, 0.0), fpv_width=32, fpv_height=24), seed=0)
    devs = []
    for _ in range(1500):
        core.step(0.01)
        devs.append(np.linalg.norm(core.state().p - short.start_position))
    devs = np.array(devs)
    assert devs.max() > 0.02                      # the wind does push
    assert devs[-100:].max() < 0.3 * devs.max()   # and the integral action brings it back

    def gusty(seed):
        c = SimCore(short, SimConfig(gust_std=1.0, fpv_width=32, fpv_height=24), seed=seed)
        ps = []
        for _ in range(300):
            c.step(0.01)
            ps.append(c.state().p)
        return np.array(ps)

    a, b, c = gusty(1), gusty(1), gusty(2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.abs(a - short.start_position).max() > 0.005
    with pytest.raises(ValueError, match="wind"):
        SimConfig(wind=(1.0, 2.0))
