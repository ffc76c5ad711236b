"""The minimum-snap reference through the prior map's gates."""
import math

import numpy as np
import pytest

from common.reference import (ReferenceConfig, allocate_times, build_reference, gate_crossings, gate_waypoints,
                              minimum_snap, minimum_snap_through_gates)
from common.scenario import load_scenario


@pytest.fixture(scope="module", params=["soccer_field", "short_course"])
def course(request):
    sc = load_scenario(request.param)
    return sc, build_reference(sc)


def test_minimum_snap_interpolates_and_is_smooth():
    rng = np.random.default_rng(3)
    w = np.cumsum(rng.normal(size=(7, 3)) * 3, axis=0)
    h = rng.uniform(0.5, 2.0, 6)
    poly = minimum_snap(w, h)
    np.testing.assert_allclose(poly(poly.breaks), w, atol=1e-8)
    inner = poly.breaks[1:-1]
    for r in range(1, 7):
        # derivatives 1..4 are constrained continuous; 5 and 6 come out continuous only at
        # the optimum (Euler-Lagrange of min snap: the solution is C^(2*4-2))
        jump = np.abs(poly(inner - 1e-9, r) - poly(inner + 1e-9, r)).max()
        scale = 1 + np.abs(poly(inner, r)).max()
        assert jump < 1e-4 * scale, r
    for r in range(1, 4):
        np.testing.assert_allclose(poly(np.array([0.0, poly.t_end]), r), 0.0, atol=1e-8)


def test_time_allocation_is_proportional_to_distance():
    w = np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0], [6, 0, 0]], float)
    h = allocate_times(w, 12.0, ramp_factor=1.0)
    assert h.sum() == pytest.approx(12.0)
    np.testing.assert_allclose(h / h.sum(), [1 / 6, 2 / 6, 3 / 6])
    h2 = allocate_times(w, 12.0, ramp_factor=2.0)
    assert h2[0] / h2[1] == pytest.approx(2 * 1 / 2)


def test_reference_passes_every_gate_along_its_direction(course):
    sc, ref = course
    for gate, crossing in zip(sc.prior().gates, gate_crossings(ref, sc.prior().gates)):
        assert crossing.time is not None, gate.name
        # through the opening with a margin larger than epsilon + frame clearance, and straight
        assert crossing.passes(margin=0.5, gate=gate, max_angle=math.radians(5.0)), (gate.name, crossing)


def test_reference_starts_at_rest_at_the_start(course):
    sc, ref = course
    np.testing.assert_allclose(ref(ref.t0), sc.start_position, atol=0.05)
    assert np.linalg.norm(ref(ref.t0, 1)) < 0.2


def test_reference_is_a_b_spline_of_about_2_5_m_segments(course):
    sc, ref = course
    assert ref.degree == 5
    assert ref.t0 == 0.0 and ref.t_end == pytest.approx(sc.total_time_s)
    assert ref.length() / ref.n_segments == pytest.approx(2.5, rel=0.05)


def test_fit_follows_the_polynomial(course):
    sc, ref = course
    poly = minimum_snap_through_gates(sc.prior(), sc.total_time_s)
    t = np.linspace(0, sc.total_time_s, 3001)
    assert np.abs(ref(t) - poly(t)).max() < 0.05


def test_soccer_field_course_is_about_150_m():
    ref = build_reference(load_scenario("soccer_field"))
    assert 140.0 <= ref.length() <= 160.0
    assert 55 <= ref.n_segments <= 65


@pytest.mark.parametrize("total_time", [40.0, 25.0])
def test_path_geometry_does_not_depend_on_total_time(total_time):
    sc = load_scenario("short_course")
    a, b = build_reference(sc, total_time), build_reference(sc, 10.0)
    s = np.linspace(0, 1, 200)
    np.testing.assert_allclose(a(s * a.t_end), b(s * b.t_end), atol=1e-6)


def test_reference_respects_vehicle_limits_at_paper_speeds():
    sc = load_scenario("soccer_field")
    ref = build_reference(sc, 25.0)  # fastest paper setting, 6 m/s mean
    t = np.linspace(0, 25.0, 5001)
    assert np.linalg.norm(ref(t, 1), axis=1).max() <= sc.vehicle["max_speed"]
    assert np.linalg.norm(ref(t, 2), axis=1).max() <= 1.1 * sc.vehicle["max_accel"]


@pytest.mark.parametrize("name", ["soccer_field_changed", "short_course_changed"])
def test_changed_scenarios_put_obstacles_on_the_prior_reference(name):
    sc = load_scenario(name)
    ref = build_reference(sc)
    t = np.linspace(ref.t0, ref.t_end, 20001)
    p = ref(t)
    for obs in sc.obstacles:
        horizontal = np.linalg.norm(p[:, :2] - obs.center[:2], axis=1).min()
        half = obs.radius if obs.kind == "cylinder" else min(obs.size[:2]) / 2
        assert horizontal < half, (obs, horizontal)


def test_reference_uses_the_prior_gates():
    changed = load_scenario("soccer_field_changed")
    np.testing.assert_allclose(build_reference(changed).ctrl, build_reference(changed.prior()).ctrl)


def test_bad_inputs():
    sc = load_scenario("short_course")
    with pytest.raises(ValueError, match="total time"):
        allocate_times(np.zeros((3, 3)) + np.arange(3)[:, None], -1.0)
    with pytest.raises(ValueError, match="coincide"):
        gate_waypoints(sc.gates[0].center - sc.gates[0].normal, sc.gates)
    with pytest.raises(ValueError):
        ReferenceConfig(segment_length=0.0)
    with pytest.raises(ValueError, match="durations"):
        minimum_snap(np.zeros((3, 3)), np.ones(3))
