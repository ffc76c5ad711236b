"""The prior map's gates as the field sees them (services/planner/gates.py), and the resume
after a brake beside a turned or moved gate's frame (PlannerCore._gate_beside)."""
import math
from dataclasses import replace

import numpy as np
import pytest

from common.bspline import UniformBSpline
from common.edf import TiledEdf
from common.scenario import load_scenario
from deploy.explain import _trajectory_crossing
from services.planner.config import PlannerConfig
from services.planner.core import BrakeInfo, PlannerCore
from services.planner.gates import mapped_gate, mapped_gate_normal, shifted_course, time_before
from services.sim.world import World

GATE6 = 5   # soccer_field_changed's gate 6: turned 40 deg from the prior map's, centre kept
GATE9 = 8   # its gate 9: moved 2.5 m, not turned


@pytest.fixture(scope="module")
def soccer():
    return load_scenario("soccer_field_changed")


def world_field(world, centre, half=(3.0, 3.0, 1.4), resolution=0.05, keep=None) -> TiledEdf:
    """The world's true distance field in a box around ``centre`` (3,) m; ``keep(points) ->
    bool mask`` leaves only the surfaces near the points it keeps (the rest reads free)."""
    lo = np.asarray(centre, float) - half
    shape = np.ceil(2 * np.asarray(half) / resolution).astype(int)
    axes = [lo[i] + (np.arange(shape[i]) + 0.5) * resolution for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    d = np.clip(world.distance(points), 0.0, 1.0)
    if keep is not None:
        d[~keep(points)] = 1.0
    return TiledEdf.from_dense(d.reshape(shape).astype(np.float32), origin=lo, resolution=resolution, d_max=1.0)


@pytest.fixture(scope="module")
def gate6_field(soccer):
    return world_field(World(soccer, nthreads=1), soccer.gates[GATE6].center)


def yaw_deg(v) -> float:
    return math.degrees(math.atan2(v[1], v[0])) % 360.0


def test_a_turned_gate_s_plane_is_read_from_the_field(soccer, gate6_field):
    gate, prior = soccer.gates[GATE6], soccer.prior().gates[GATE6]
    assert abs(yaw_deg(gate.normal) - yaw_deg(prior.normal)) > 30        # turned
    n = mapped_gate_normal(gate6_field, prior.center, prior.normal)
    assert n is not None and n @ gate.normal > math.cos(math.radians(2.0))
    # the sign follows the prior map's flight direction, whichever way round it is given
    assert mapped_gate_normal(gate6_field, prior.center, -prior.normal) @ gate.normal < -0.99


def test_half_a_frame_is_enough_but_a_single_bar_or_nothing_is_not(soccer):
    gate = soccer.gates[GATE6]
    world = World(soccer, nthreads=1)
    # the near half (as seen from beside it, the depth camera's 2.5 m): one side bar, half the top and bottom
    near = world_field(world, gate.center, keep=lambda p: (p - gate.center) @ gate.lateral > 0.0)
    n = mapped_gate_normal(near, gate.center, gate.normal)
    assert n is not None and n @ gate.normal > math.cos(math.radians(3.0))
    # one side bar alone is a post, not a plane
    bar = world_field(world, gate.center, keep=lambda p: (p - gate.center) @ gate.lateral > 0.85)
    assert mapped_gate_normal(bar, gate.center, gate.normal) is None
    empty = world_field(world, gate.center + [0.0, 0.0, 30.0])
    assert mapped_gate_normal(empty, gate.center, gate.normal) is None


def test_time_before_counts_path_back_from_the_nearest_approach():
    # a straight line along x at 2 m/s from t = 0 to 10 s (x = 0 .. 20 m)
    ctrl = np.array([[2.0 * (i - 2.5) * 0.5, 0.0, 1.0] for i in range(26)])
    line = UniformBSpline(0.0, 0.5, ctrl, 5)
    t_near = 6.0
    point = line(t_near) + [0.0, 1.0, 0.0]
    assert time_before(line, point, 3.0) == pytest.approx(t_near - 1.5, abs=0.01)
    assert time_before(line, point, 50.0) == line.t0


@pytest.fixture(scope="module")
def core_beside(soccer, gate6_field):
    """A planner on the soccer course with gate 6's true field (the resume rule is on by default)."""
    core = PlannerCore(soccer)                   # the default: on, 2 m
    assert core.config.resume_gate_reach == 2.0
    core.warm_up()
    core.set_edf(gate6_field)
    return core


def in_gate(gate, along, lateral, up=0.0):
    return gate.center + along * gate.normal + lateral * gate.lateral + [0.0, 0.0, up]


def test_a_stop_beside_the_frame_short_of_its_plane_goes_back_before_the_gate(soccer, core_beside):
    gate = soccer.gates[GATE6]
    core = core_beside
    beside = core._gate_beside(in_gate(gate, -0.1, 1.45, -0.55))      # as a flight stopped (seed 66)
    assert beside is not None and beside.gate == GATE6
    assert beside.course is None and not beside.shift.any()      # the map shows it where the prior map has it
    ref = core.reference
    ts = np.linspace(ref.t0, ref.t_end, 20001)
    t_gate = ts[np.argmin(np.linalg.norm(ref(ts) - gate.center, axis=1))]
    back = ts[(ts >= beside.tau) & (ts <= t_gate)]
    length = np.sum(np.linalg.norm(np.diff(ref(back), axis=0), axis=1))
    assert length == pytest.approx(core.config.resume_gate_back_m, abs=0.05)
    for p in (in_gate(gate, -0.6, 0.2),          # in front of the opening: straight on through it
              in_gate(gate, 0.4, 1.45),          # past the plane
              in_gate(gate, -1.0, 2.5)):         # farther than resume_gate_reach from the centre
        assert core._gate_beside(p) is None, p
    off = PlannerCore(soccer, replace(PlannerConfig(), resume_gate_reach=0.0))
    off.set_edf(core.edf)
    assert off._gate_beside(in_gate(gate, -0.1, 1.45, -0.55)) is None


def _brake_and_resume(core, soccer, field, gi, along, lateral, up):
    """Brake the core's current trajectory to a stop at (``along``, ``lateral``, ``up``) m in
    gate ``gi``'s frame, as the flights did, with ``field`` mapped, and resume from there:
    (outcome, its time s, s until requests are taken again).  Flying a brake that stops exactly
    there takes a whole flight, so the brake's state is set directly."""
    gate, prior = soccer.gates[gi], soccer.prior().gates[gi]
    core.set_edf(field)
    traj = core.trajectory
    t_gate = time_before(traj, prior.center, 0.0)
    p_stop = in_gate(gate, along, lateral, up)
    core._braked_from = traj
    core._brake = BrakeInfo(t_switch=t_gate - 1.0, t_stop=t_gate - 0.3, p_stop=p_stop, sigma_stop=t_gate - 0.3,
                            v0=4.0, decel=9.0, peak_accel=9.0, stop_m=2.0, contact_m=2.5, clearance=0.4,
                            late=False, site_brakes=1)
    t = t_gate - 0.2
    core.set_state(t, p_stop, np.zeros(3))
    out = core.auto_replan(t)
    assert out is not None and out.trigger == "resume" and out.trajectory is not None, out
    return out, t, core._resume_until - t


@pytest.mark.parametrize("reach", [2.0, 0.0])
def test_the_resume_beside_the_turned_gate_goes_through_its_opening(soccer, gate6_field, reach):
    # The vehicle stopped beside gate 6's frame, short of its plane, after a brake on the course.
    # With the rule it ramps back onto the course before the gate and through the opening; without
    # it the resume went on beside the opening (the flights' misses of gate 6).
    gate = soccer.gates[GATE6]
    core = PlannerCore(soccer, replace(PlannerConfig(), resume_gate_reach=reach))
    core.warm_up()
    out, t, _ = _brake_and_resume(core, soccer, gate6_field, GATE6, -0.1, 1.45, -0.55)
    through = _trajectory_crossing(out.trajectory, gate, t, t + 6.0)   # as htp explain reads a miss
    inside = through is not None and abs(through.lateral) < 0.6 and abs(through.up) < 0.6
    if reach:
        assert "back onto the course 2 m before prior gate 6" in out.message
        assert inside, through
    else:
        assert "back onto the course" not in out.message
        assert not inside, through


@pytest.fixture(scope="module")
def gate9_field(soccer):
    return world_field(World(soccer, nthreads=1), soccer.gates[GATE9].center, half=(3.5, 3.5, 1.6))


def test_a_moved_gate_s_centre_is_read_from_the_field(soccer, gate9_field):
    gate, prior = soccer.gates[GATE9], soccer.prior().gates[GATE9]
    assert np.linalg.norm(gate.center - prior.center) > 2.0                 # moved
    stop = in_gate(gate, -0.75, 1.16, -0.24)                                # as a flight stopped (seed 36)
    seen = mapped_gate(gate9_field, stop, prior.normal, prior.inner, prior.frame)
    assert seen is not None and np.linalg.norm(seen.centre - gate.center) < 0.1, seen
    assert seen.normal @ gate.normal > math.cos(math.radians(2.0)) and seen.fit > 0.9
    # as the depth camera saw it from there: the far bar's inner face only
    world = World(soccer, nthreads=1)
    near = world_field(world, gate.center, half=(3.5, 3.5, 1.6),
                       keep=lambda p: (p - gate.center) @ gate.lateral > -0.85)
    seen = mapped_gate(near, stop, prior.normal, prior.inner, prior.frame)
    assert seen is not None and np.linalg.norm(seen.centre - gate.center) < 0.15, seen
    # one side bar could be either side of the opening; nothing is nothing
    bar = world_field(world, gate.center, half=(3.5, 3.5, 1.6), keep=lambda p: (p - gate.center) @ gate.lateral > 0.75)
    assert mapped_gate(bar, stop, prior.normal, prior.inner, prior.frame) is None
    assert mapped_gate(world_field(world, gate.center + [0.0, 0.0, 30.0]), stop, prior.normal) is None


def test_the_pole_in_front_of_gate_3_is_not_taken_for_its_frame(soccer):
    gate = soccer.gates[2]
    field = world_field(World(soccer, nthreads=1), gate.center - 1.2 * gate.normal, half=(3.5, 3.5, 1.6))
    stop = in_gate(gate, -0.8, 1.2)                      # the pole 1.6 m behind, inside the box searched
    assert np.linalg.norm((stop - soccer.obstacles[0].center)[:2]) < 2.5
    seen = mapped_gate(field, stop, gate.normal, gate.inner, gate.frame)
    assert seen is not None and np.linalg.norm(seen.centre - gate.center) < 0.1, seen


def test_the_shifted_course_moves_by_the_shift_at_the_gate_and_back_after_it(soccer):
    core = PlannerCore(soccer)
    ref = core.reference
    prior = soccer.prior().gates[GATE9]
    t_gate = time_before(ref, prior.center, 0.0)
    shift = np.array([2.0, -1.5, 0.0])
    course = shifted_course(ref, shift, t_gate, hold_s=0.25, fade_s=1.5)
    assert course.n_ctrl == ref.n_ctrl and course.t0 == ref.t0 and course.dt == ref.dt
    assert np.allclose(course(t_gate - 2.0) - ref(t_gate - 2.0), shift, atol=1e-9)
    assert np.allclose(course(t_gate) - ref(t_gate), shift, atol=0.02)        # the gate: whole, less the fade's start
    assert np.allclose(course(t_gate + 2.5), ref(t_gate + 2.5), atol=1e-9)    # back on the course
    assert np.linalg.norm(course(t_gate + 0.9) - ref(t_gate + 0.9)) < np.linalg.norm(shift)


@pytest.mark.parametrize("reach", [2.0, 0.0])
def test_the_resume_beside_the_moved_gate_goes_through_its_opening(soccer, gate9_field, reach):
    # Stopped beside gate 9's frame, 2.5 m from where the prior map has it (seed 36 at 4.3 m/s):
    # the resume ramps onto the course moved with the gate, through the opening.
    gate, prior = soccer.gates[GATE9], soccer.prior().gates[GATE9]
    core = PlannerCore(soccer, replace(PlannerConfig(), resume_gate_reach=reach))
    core.warm_up()
    if reach:
        core.set_edf(gate9_field)
        beside = core._gate_beside(in_gate(gate, -0.75, 1.16, -0.24))
        assert beside is not None and beside.gate == GATE9
        assert np.allclose(beside.shift, gate.center - prior.center, atol=0.1)
    out, t, _ = _brake_and_resume(core, soccer, gate9_field, GATE9, -0.75, 1.16, -0.24)
    through = _trajectory_crossing(out.trajectory, gate, t, t + 6.0)
    inside = through is not None and abs(through.lateral) < 0.6 and abs(through.up) < 0.6
    if reach:
        assert "back onto the course 2 m before prior gate 9, moved 2.5" in out.message, out.message
        assert inside, through
    else:
        assert "back onto the course" not in out.message
        assert not inside, through             # on along the braked path: 1.7 m beside (the flights' miss)


def test_a_second_resume_ramps_up_as_fast_as_the_first(soccer):
    # After a resume the reference is the ramp, whose past holds control points nobody flies; the
    # next resume took its top speed for the course's and stretched its ramp to 10 s of requests
    # answered busy (a process flight: the moved gate 9 passed on the prior course, 2.5 m beside).
    world = World(soccer, nthreads=1)
    core = PlannerCore(soccer)
    core.warm_up()
    _, _, first = _brake_and_resume(core, soccer, world_field(world, soccer.gates[GATE6].center, half=(3.5, 3.5, 1.6)),
                                    GATE6, -0.1, 1.45, -0.55)
    out, _, second = _brake_and_resume(core, soccer, world_field(world, soccer.gates[7].center, half=(3.5, 3.5, 1.6)),
                                       7, -0.39, 0.42, 0.08)                       # gate 8, moved 1.75 m
    assert "prior gate 8, moved 1.7" in out.message
    assert first < 2.5 and second < 2.5, (first, second)
