"""Properties of the uniform B-spline (matrix form, closed-form Hessians, fit, local control)."""
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.interpolate import BSpline

from common.bspline import (UniformBSpline, basis_matrix, collocation_matrix, fit_uniform, hessian,
                            power_hessian, smoothness_matrix)


def random_spline(degree=5, n_ctrl=12, seed=0, t0=1.3, dt=0.4):
    rng = np.random.default_rng(seed)
    return UniformBSpline(t0, dt, rng.normal(size=(n_ctrl, 3)) * 3.0, degree)


def interior_times(spline, n=257, seed=1):
    """Random times strictly inside segments (away from knots by > 1e-3 of dt)."""
    rng = np.random.default_rng(seed)
    s = rng.integers(0, spline.n_segments, n)
    u = rng.uniform(1e-3, 1 - 1e-3, n)
    return spline.t0 + (s + u) * spline.dt


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5, 7])
def test_partition_of_unity(degree):
    u = np.linspace(0, 1, 51)
    weights = (u[:, None] ** np.arange(degree + 1)) @ basis_matrix(degree)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(weights >= -1e-12)  # B-spline basis is non-negative


@pytest.mark.parametrize("degree", [2, 3, 5])
def test_matches_scipy_reference(degree):
    sp = random_spline(degree)
    knots = sp.t0 + (np.arange(sp.n_ctrl + degree + 1) - degree) * sp.dt
    ref = BSpline(knots, sp.ctrl, degree)
    t = interior_times(sp)
    for nu in range(0, min(degree, 4) + 1):
        expected = ref.derivative(nu)(t) if nu else ref(t)
        np.testing.assert_allclose(sp(t, nu), expected, atol=1e-9 * (1 + np.abs(expected).max()))


def test_continuity_across_knots_up_to_degree_minus_one():
    sp = random_spline(5)
    knots = sp.t0 + np.arange(1, sp.n_segments) * sp.dt
    eps = 1e-7
    for nu in range(0, 5):
        left, right = sp(knots - eps, nu), sp(knots + eps, nu)
        scale = 1 + np.abs(sp(knots, nu)).max()
        # nu-th derivative is C^(k-1-nu) continuous, so the jump is O(eps)
        assert np.abs(left - right).max() < 1e-4 * scale


def test_derivatives_match_finite_differences():
    sp = random_spline(5)
    t = interior_times(sp, 64)
    h = 1e-5
    for nu in range(1, 5):
        fd = (sp(t + h, nu - 1) - sp(t - h, nu - 1)) / (2 * h)
        np.testing.assert_allclose(sp(t, nu), fd, rtol=1e-5, atol=1e-4 * (1 + np.abs(fd).max()))


def test_evaluation_keeps_input_shape():
    sp = random_spline()
    t = np.full((4, 2), sp.t0 + 0.1)
    assert sp(t).shape == (4, 2, 3)
    assert sp(sp.t0 + 0.2).shape == (3,)


@pytest.mark.parametrize("degree", [3, 5])
def test_one_time_evaluates_as_an_array_of_times(degree):
    """A float time takes a scalar fast path; it must give the array path's numbers."""
    sp = random_spline(degree=degree)
    t = np.concatenate([interior_times(sp, 50), sp.t0 + np.arange(sp.n_segments + 1) * sp.dt])
    for nu in range(min(5, degree + 1)):
        np.testing.assert_allclose(np.array([sp(float(x), nu) for x in t]), sp(t, nu), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(sp(int(sp.t0 + 1) if sp.t0 + 1 <= sp.t_end else sp.t0, nu),
                                   sp(np.array([float(int(sp.t0 + 1))]), nu)[0], rtol=1e-12, atol=1e-9)
    for bad, match in ((float("nan"), "finite"), (sp.t0 - 0.1, "outside"), (sp.t_end + 0.1, "outside")):
        with pytest.raises(ValueError, match=match):
            sp(bad)


@pytest.mark.parametrize("r", [2, 3, 4])
@pytest.mark.parametrize("dt", [0.3, 1.0])
def test_closed_form_hessian_matches_quadrature(r, dt):
    rng = np.random.default_rng(r)
    q = rng.normal(size=6)
    sp = UniformBSpline(0.0, dt, np.c_[q], 5)  # one segment, 1-D
    numeric, _ = quad(lambda t: float(sp(t, r)[0]) ** 2, 0.0, dt, epsabs=1e-12, epsrel=1e-12)
    assert q @ hessian(r, 5, dt) @ q == pytest.approx(numeric, rel=1e-8)


def test_jerk_power_hessian_is_eq4():
    dt = 0.5
    h = power_hessian(3, 5, dt) * dt ** 5
    np.testing.assert_allclose(h[3:, 3:], [[36, 72, 120], [72, 192, 360], [120, 360, 720]])
    assert np.all(h[:3] == 0) and np.all(h[:, :3] == 0)


def test_smoothness_matrix_integrates_over_segments():
    sp = random_spline(5, n_ctrl=9)
    a = smoothness_matrix(3, sp.n_ctrl, 5, sp.dt, 1, 2)
    numeric, _ = quad(lambda t: float(np.sum(sp(t, 3) ** 2)), sp.t0 + sp.dt, sp.t0 + 3 * sp.dt,
                      points=[sp.t0 + 2 * sp.dt], epsabs=1e-10, epsrel=1e-10)
    assert np.einsum("id,ij,jd->", sp.ctrl, a, sp.ctrl) == pytest.approx(numeric, rel=1e-8)


def test_collocation_matrix_agrees_with_evaluation():
    sp = random_spline()
    t = np.linspace(sp.t0, sp.t_end, 77)
    for nu in range(4):
        np.testing.assert_allclose(collocation_matrix(t, sp.t0, sp.dt, sp.n_ctrl, 5, nu) @ sp.ctrl, sp(t, nu),
                                   atol=1e-9)


def test_fit_recovers_a_spline_exactly():
    sp = random_spline(n_ctrl=15)
    t = np.linspace(sp.t0, sp.t_end, 200)
    fit = fit_uniform(t, sp(t), sp.t0, sp.dt, sp.n_ctrl)
    np.testing.assert_allclose(fit.ctrl, sp.ctrl, atol=1e-8)


def test_fit_approximates_a_smooth_curve():
    t = np.linspace(0, 6, 400)
    pts = np.c_[np.cos(t), np.sin(t), 0.1 * t]
    fit = fit_uniform(t, pts, 0.0, 6 / 20, 25)
    assert np.abs(fit(t) - pts).max() < 1e-4


def test_local_control_only_active_points_matter():
    sp = random_spline(n_ctrl=14)
    t = sp.t0 + 3.37 * sp.dt
    active = sp.active_ctrl(t)
    assert active.stop - active.start == 6
    ctrl = sp.ctrl.copy()
    mask = np.ones(sp.n_ctrl, bool)
    mask[active] = False
    ctrl[mask] += 100.0
    np.testing.assert_allclose(sp.with_ctrl(ctrl)(t), sp(t), atol=1e-9)
    ctrl2 = sp.ctrl.copy()
    ctrl2[active.start + 2] += 1.0
    assert np.linalg.norm(sp.with_ctrl(ctrl2)(t) - sp(t)) > 1e-3


def test_affected_span_bounds_the_change():
    sp = random_spline(n_ctrl=16)
    i0, i1 = 7, 9
    t_a, t_b = sp.affected_span(i0, i1)
    moved = sp.replace_ctrl(i0, sp.ctrl[i0:i1 + 1] + 1.0)
    t = np.linspace(sp.t0, sp.t_end, 1001)
    changed = np.linalg.norm(moved(t) - sp(t), axis=1) > 1e-12
    assert np.all((t[changed] > t_a - 1e-9) & (t[changed] < t_b + 1e-9))
    inside = (t > t_a + 1e-3) & (t < t_b - 1e-3)
    assert np.all(changed[inside])


def test_domain_and_length():
    sp = UniformBSpline(2.0, 0.5, np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)], 5)
    assert sp.n_segments == 5 and sp.t_end == pytest.approx(4.5)
    # a B-spline over collinear, evenly spaced points is a straight line at constant speed
    assert sp.length() == pytest.approx(2.5 * 1.0 / 0.5 * 1.0, rel=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    (dict(t0=0.0, dt=0.0, ctrl=np.zeros((6, 3))), "dt"),
    (dict(t0=0.0, dt=0.1, ctrl=np.zeros((5, 3))), "at least 6"),
    (dict(t0=float("nan"), dt=0.1, ctrl=np.zeros((6, 3))), "t0"),
    (dict(t0=0.0, dt=0.1, ctrl=np.full((6, 3), np.nan)), "NaN"),
    (dict(t0=0.0, dt=0.1, ctrl=np.zeros(6)), "shape"),
])
def test_bad_construction_is_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        UniformBSpline(**kwargs)


def test_times_outside_domain_are_rejected():
    sp = random_spline()
    with pytest.raises(ValueError, match="outside"):
        sp(sp.t_end + 0.1)
    with pytest.raises(ValueError, match="derivative order"):
        sp(sp.t0, nu=5)


def test_ctrl_is_read_only_copy():
    c = np.zeros((6, 3))
    sp = UniformBSpline(0.0, 1.0, c)
    c[0] = 5.0
    assert np.all(sp.ctrl == 0)
    with pytest.raises(ValueError):
        sp.ctrl[0, 0] = 1.0


@pytest.mark.parametrize("factor", [1, 2, 3])
def test_refine_is_exact(factor):
    sp = random_spline(n_ctrl=14)
    fine = sp.refine(factor)
    assert fine.dt == pytest.approx(sp.dt / factor)
    assert fine.t0 == sp.t0 and fine.t_end == pytest.approx(sp.t_end)
    t = np.linspace(sp.t0, sp.t_end, 999)
    for nu in range(4):
        np.testing.assert_allclose(fine(t, nu), sp(t, nu), atol=1e-7 * (1 + np.abs(sp(t, nu)).max()))
    with pytest.raises(ValueError, match="factor"):
        sp.refine(0)
