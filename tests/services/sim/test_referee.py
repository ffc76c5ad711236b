import textwrap

import numpy as np
import pytest

from common.scenario import load_scenario
from services.sim.referee import EventKind, Referee
from services.sim.world import World

COURSE = """
name = "ref"
[world]
size = [40.0, 20.0, 5.0]
[start]
position = [2.0, 10.0, 2.0]
[mission]
total_time_s = 10.0
[[gates]]
center = [10.0, 10.0, 2.0]
yaw_deg = 0.0
[[gates]]
center = [20.0, 10.0, 2.0]
yaw_deg = 0.0
[[gates]]
center = [30.0, 10.0, 2.0]
yaw_deg = 0.0
[[obstacles]]
kind = "box"
center = [15.0, 15.0, 2.5]
size = [1.0, 1.0, 5.0]
"""


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.toml"
    path.write_text(textwrap.dedent(COURSE))
    return load_scenario(path)


@pytest.fixture(scope="module")
def world(scenario):
    return World(scenario, nthreads=1)


def referee(scenario, world, timeout=100.0):
    return Referee(scenario, world, radius=0.2, timeout_s=timeout, miss_radius=4.0, bounds_margin=0.5)


def fly(ref, points, dt=0.01, t0=0.0):
    """Feed a polyline (sampled finely) to the referee; returns all events."""
    events, t = [], t0
    pts = np.asarray(points, float)
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(int(np.linalg.norm(b - a) / 0.05), 1)
        for s in np.linspace(0, 1, n + 1)[1:]:
            t += dt
            events += ref.update(t, a + (b - a) * (s - 1 / n), a + (b - a) * s)
    return events


def kinds(events):
    return [(e.kind, e.gate) for e in events]


def test_straight_through_all_gates_passes_them_in_order_and_finishes(scenario, world):
    ref = referee(scenario, world)
    events = fly(ref, [[2, 10, 2], [35, 10, 2]])
    assert kinds(events) == [(EventKind.GATE_PASSED, 0), (EventKind.GATE_PASSED, 1),
                             (EventKind.GATE_PASSED, 2), (EventKind.FINISHED, None)]
    assert ref.done and ref.gates_passed == [0, 1, 2] and ref.collisions == 0
    assert "3 of 3" in events[-1].detail
    assert fly(ref, [[35, 10, 2], [2, 10, 2]]) == []       # nothing is judged after the finish


def test_crossing_the_plane_beside_the_opening_is_a_miss(scenario, world):
    ref = referee(scenario, world)
    events = fly(ref, [[2, 12, 2], [12, 12, 2]])            # 2 m to the left of gate 1's centre
    assert kinds(events) == [(EventKind.GATE_MISSED, 0)]
    assert "outside the opening" in events[0].detail
    assert ref.next_gate == 1


def test_crossing_the_plane_far_from_the_gate_is_no_attempt(scenario, world):
    ref = referee(scenario, world)
    assert fly(ref, [[2, 18, 2], [12, 18, 2]]) == []         # 8 m away
    assert ref.next_gate == 0


def test_passing_a_later_gate_skips_the_earlier_ones(scenario, world):
    ref = referee(scenario, world)
    # around gate 1 (far off to the side), then through gate 2
    events = fly(ref, [[2, 10, 2], [5, 19, 2], [12, 19, 2], [12, 10, 2], [25, 10, 2]])
    assert kinds(events) == [(EventKind.GATE_MISSED, 0), (EventKind.GATE_PASSED, 1)]
    assert "skipped" in events[0].detail


def test_going_backwards_through_a_gate_does_not_count(scenario, world):
    ref = referee(scenario, world)
    assert fly(ref, [[12, 10, 2], [8, 10, 2]]) == []
    assert ref.next_gate == 0


def test_collision_with_a_gate_bar_is_one_event_per_contact(scenario, world):
    ref = referee(scenario, world)
    bar = [10.0, 10.0 + 0.8 + 0.1, 2.0]                      # left bar of gate 1
    events = fly(ref, [[8, bar[1], 2], [9.7, bar[1], 2], [9.75, bar[1], 2], [9.7, bar[1], 2]])
    assert kinds(events) == [(EventKind.COLLISION, 0)]
    assert "gate1" in events[0].detail and ref.in_contact
    events = fly(ref, [[9.7, bar[1], 2], [8.0, bar[1], 2], [9.75, bar[1], 2]])
    assert kinds(events) == [(EventKind.COLLISION, 0)] and ref.collisions == 2


def test_collision_with_an_obstacle_and_the_floor(scenario, world):
    ref = referee(scenario, world)
    events = fly(ref, [[13, 15, 2], [14.4, 15, 2]])          # box face at x = 14.5
    assert kinds(events) == [(EventKind.COLLISION, None)] and "obstacle0" in events[0].detail
    ref = referee(scenario, world)
    events = fly(ref, [[5, 5, 1], [5, 5, 0.1]])
    assert kinds(events) == [(EventKind.COLLISION, None)] and "floor" in events[0].detail


def test_flying_through_a_box_is_one_contact_that_ends_outside_it(scenario, world):
    # the box spans x 14.5-15.5; in its middle the (unsigned) distance to a face is 0.5 m,
    # more than radius + hysteresis: the contact must not end there, nor restart at the far face
    ref = referee(scenario, world)
    events = fly(ref, [[13, 15, 2], [15.0, 15, 2]])
    assert kinds(events) == [(EventKind.COLLISION, None)] and "clearance" in events[0].detail
    assert ref.in_contact and world.inside(np.array([[15.0, 15, 2]]))[0]
    events = fly(ref, [[15.0, 15, 2], [15.7, 15, 2]])
    assert events == [] and ref.in_contact                  # 0.2 m past the far face: still touching
    events = fly(ref, [[15.7, 15, 2], [17.0, 15, 2]])
    assert events == [] and not ref.in_contact and ref.collisions == 1


def test_a_contact_that_starts_inside_a_solid_says_so(scenario, world):
    ref = referee(scenario, world)
    [event] = ref.update(0.01, [15.0, 15.0, 2.4], [15.0, 15.0, 2.5])   # at the box's centre
    assert event.kind is EventKind.COLLISION and "inside it" in event.detail


def test_fast_moves_still_detect_contact(scenario, world):
    # large steps (as at high speed) must not jump over the clearance bookkeeping
    ref = referee(scenario, world)
    events = []
    t = 0.0
    for x in np.arange(5.0, 14.45, 0.05):
        t += 0.005
        events += ref.update(t, [x - 0.05, 15, 2], [x, 15, 2])
    assert kinds(events) == [(EventKind.COLLISION, None)]


def test_timeout_and_out_of_bounds_end_the_mission(scenario, world):
    ref = referee(scenario, world, timeout=1.0)
    events = fly(ref, [[2, 10, 2], [2, 10, 2.5]], dt=0.1)
    assert kinds(events) == [(EventKind.TIMEOUT, None)] and ref.done
    ref = referee(scenario, world)
    events = fly(ref, [[2, 10, 2], [2, 10, 6.0]])
    assert kinds(events) == [(EventKind.OUT_OF_BOUNDS, None)] and ref.done
    assert events[0].to_dict()["kind"] == "out_of_bounds"


def test_event_kind_values_are_the_contract_strings():
    assert {k.value for k in EventKind} == {"gate_passed", "gate_missed", "collision", "finished",
                                            "timeout", "out_of_bounds"}
