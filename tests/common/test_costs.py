"""Cost terms: values behave as eq. 6-13 say, analytic gradients match finite differences."""
import numpy as np
import pytest
from scipy.integrate import quad

from common.bspline import UniformBSpline, collocation_matrix, smoothness_matrix
from common.costs import (AffineSamples, CostWeights, collision_cost, collision_penalty, feasibility_cost,
                          guidance_cost, reference_cost, smoothness_cost, split_quadratic)


class SphereField:
    """Distance to a ball of radius r at c (0 inside), exact gradient: a smooth duck-typed EDF."""

    d_max = 5.0

    def __init__(self, center, radius):
        self.c, self.r = np.asarray(center, float), float(radius)

    def query(self, points):
        rel = np.asarray(points, float) - self.c
        norm = np.linalg.norm(rel, axis=1)
        d = np.clip(norm - self.r, 0.0, self.d_max)
        grad = np.where(((norm > self.r) & (norm - self.r < self.d_max))[:, None], rel / norm[:, None], 0.0)
        return d, grad


def fd_gradient(f, x, h=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (f(xp) - f(xm)) / (2 * h)
    return g


@pytest.fixture
def setup():
    """A spline of 12 control points, the middle 4 free, samples over its segments."""
    rng = np.random.default_rng(7)
    ctrl = np.c_[np.linspace(0, 11, 12), 0.3 * rng.normal(size=12), 1.5 + 0.1 * rng.normal(size=12)]
    spline = UniformBSpline(0.0, 0.5, ctrl)
    free = np.zeros(12, bool)
    free[4:8] = True
    t = np.linspace(0.01, spline.t_end - 0.01, 80)

    def affine(times, nu):
        rows = collocation_matrix(np.atleast_1d(times), spline.t0, spline.dt, 12, 5, nu)
        return AffineSamples(rows[:, free], rows[:, ~free] @ ctrl[~free])

    return spline, free, t, affine, ctrl[free].copy()


def test_collision_penalty_shape():
    eps = 0.25
    d = np.array([0.0, 0.1, 0.25, 0.4])
    g, dg = collision_penalty(d, eps)
    np.testing.assert_allclose(g, [eps / 2, 0.15 ** 2 / 0.5, 0.0, 0.0])
    assert np.all(dg[:2] < 0) and np.all(dg[2:] == 0)


def test_guidance_gradient_and_minimum(setup):
    spline, free, t, affine, x0 = setup
    end = affine(2.1, 0)
    p_hg = np.array([5.0, 1.0, 2.0])
    f = lambda x: guidance_cost(x, end, p_hg, 3.0)[0]
    np.testing.assert_allclose(guidance_cost(x0, end, p_hg, 3.0)[1], fd_gradient(f, x0), rtol=1e-5, atol=1e-6)
    # at a point reaching the guidance exactly, the cost is zero
    x = x0.copy()
    x += (p_hg - end(x0)[0]) / end.basis[0].sum()
    assert guidance_cost(x, end, p_hg, 3.0)[0] == pytest.approx(0.0, abs=1e-9)


def test_reference_gradient(setup):
    spline, free, t, affine, x0 = setup
    p_exp, v_exp = np.array([6.0, 0.5, 1.4]), np.array([2.0, 0.1, 0.0])
    f = lambda x: reference_cost(x, affine(2.6, 0), affine(2.6, 1), p_exp, v_exp, 2.0, 0.5)[0]
    g = reference_cost(x0, affine(2.6, 0), affine(2.6, 1), p_exp, v_exp, 2.0, 0.5)[1]
    np.testing.assert_allclose(g, fd_gradient(f, x0), rtol=1e-5, atol=1e-6)


def test_collision_gradient_and_value(setup):
    spline, free, t, affine, x0 = setup
    field = SphereField([5.5, 0.1, 1.5], 0.3)
    pos, vel = affine(t, 0), affine(t, 1)
    eps, dt_s = 0.6, t[1] - t[0]
    value, grad = collision_cost(x0, pos, vel, field, eps, 10.0, dt_s)
    assert value > 0
    f = lambda x: collision_cost(x, pos, vel, field, eps, 10.0, dt_s)[0]
    np.testing.assert_allclose(grad, fd_gradient(f, x0), rtol=1e-4, atol=1e-6)
    far = SphereField([50.0, 50.0, 50.0], 0.3)
    v_far, g_far = collision_cost(x0, pos, vel, far, eps, 10.0, dt_s)
    assert v_far == 0 and np.all(g_far == 0)


def test_collision_uses_arc_length_not_time(setup):
    """Eq. 7: the same path flown twice as fast has the same collision cost (ds, not dt)."""
    spline, free, t, affine, x0 = setup
    field = SphereField([5.5, 0.1, 1.5], 0.3)
    pos, vel = affine(t, 0), affine(t, 1)
    slow = collision_cost(x0, pos, vel, field, 0.6, 1.0, t[1] - t[0])[0]
    fast_vel = AffineSamples(vel.basis * 2, vel.offset * 2)
    fast = collision_cost(x0, pos, fast_vel, field, 0.6, 1.0, (t[1] - t[0]) / 2)[0]
    assert fast == pytest.approx(slow, rel=1e-12)


def test_feasibility_gradient_and_zero_within_limits(setup):
    spline, free, t, affine, x0 = setup
    vel, acc = affine(t, 1), affine(t, 2)
    speed = np.linalg.norm(vel(x0), axis=1).max()
    value, grad = feasibility_cost(x0, vel, acc, 0.8 * speed, 2.0, 1.0, t[1] - t[0])
    assert value > 0
    f = lambda x: feasibility_cost(x, vel, acc, 0.8 * speed, 2.0, 1.0, t[1] - t[0])[0]
    np.testing.assert_allclose(grad, fd_gradient(f, x0), rtol=1e-4, atol=1e-6)
    big = 1e3
    v0, g0 = feasibility_cost(x0, vel, acc, big, big, 1.0, t[1] - t[0])
    assert v0 == 0 and np.all(g0 == 0)


def test_smoothness_split_equals_full_form_and_quadrature(setup):
    spline, free, t, affine, x0 = setup
    w = CostWeights()
    a_full = w.acc * smoothness_matrix(2, 12, 5, spline.dt) + w.jerk * smoothness_matrix(3, 12, 5, spline.dt)
    form = split_quadratic(a_full, free, spline.ctrl)
    value, grad = smoothness_cost(x0, form)
    integrand = lambda tt: w.acc * np.sum(spline(tt, 2) ** 2) + w.jerk * np.sum(spline(tt, 3) ** 2)
    knots = spline.t0 + np.arange(1, spline.n_segments) * spline.dt
    numeric, _ = quad(integrand, spline.t0, spline.t_end, points=knots, limit=200, epsabs=1e-10, epsrel=1e-10)
    assert value == pytest.approx(numeric, rel=1e-7)
    f = lambda x: smoothness_cost(x, form)[0]
    np.testing.assert_allclose(grad, fd_gradient(f, x0, h=1e-5), rtol=1e-5, atol=1e-5)


def test_weights_validation():
    with pytest.raises(ValueError, match="hg"):
        CostWeights(hg=-1.0)
    with pytest.raises(ValueError, match="col"):
        CostWeights(col=float("nan"))
