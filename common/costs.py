"""Cost terms of the local replanning problem (paper, section V, eq. 5-13).

Every term is a pure vectorized function returning ``(value, gradient)``.  Two layers:

* **sample kernels** (``*_samples``) take trajectory samples -- positions (M, 3) m,
  velocities (M, 3) m/s, accelerations (M, 3) m/s^2 -- and return the value and the
  gradient with respect to those samples.  The optimizer evaluates all samples with one
  stacked matrix product and calls the kernels on slices of it (fused, fast).
* **control-point terms** (``*_cost``) compose a kernel with the affine maps
  ``samples = B @ X + c`` (:class:`AffineSamples`) from the free control points
  ``X`` (F, 3) m and return the gradient with respect to ``X`` (F, 3).  They are the
  reference the fused objective is tested against.

The trajectory is linear in its control points, so ``B`` is a constant block of the
B-spline collocation matrix (common.bspline.collocation_matrix) restricted to the free
control points, and ``c`` collects the fixed control points' contribution.

Terms (weights in :class:`CostWeights`):
  L_hg     = w_hg * |f(t_hg) - p_hg|^2                                    (eq. 6)
  L_col    = w_col * sum_k g(d(f(t_k))) |f'(t_k)| dt_k                     (eq. 7, 12, 13)
             g(d) = (d - eps)^2 / (2 eps) for d <= eps, else 0           (eq. 8)
  L_ref    = w_p |f(t_e) - p_e|^2 + w_v |f'(t_e) - v_e|^2                  (eq. 9)
  L_smooth = w_a int |f''|^2 dt + w_j int |f'''|^2 dt  (closed form)     (eq. 10)
  L_fea    = w_fea sum_{i=1,2} sum_k max(0, |f^(i)(t_k)|^2 - m_i^2)^3 dt_k  (eq. 11)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SPEED_FLOOR = 1e-6  # m/s, |v| below this counts as this in the arc-length factor (no 0/0)


@dataclass(frozen=True)
class CostWeights:
    """Weights of the cost terms.  Units make every term's value comparable (cost units):

    The scale is set by the smoothness term of a typical 2.5 m segment flown at 4-6 m/s
    (integrated squared jerk of order 10-100 m^2/s^5).  Following the paper (V-A: "higher
    weights to the human preference and collision avoidance"), guidance and collision
    dominate, the reference term is an order of magnitude weaker than guidance so a click
    can pull the trajectory off the reference, and feasibility is a stiff soft constraint.
    """

    hg: float = 2000.0       # 1/m^2: guidance (eq. 6) -- 100x the reference: strong pull (paper VI-E)
    col: float = 2000.0      # 1/m^2 (g in m, times arc length m): collision (eq. 7)
    ref_p: float = 20.0      # 1/m^2: end-point position on the reference (eq. 9)
    ref_v: float = 2.0       # s^2/m^2: end-point velocity on the reference (eq. 9)
    acc: float = 0.1         # s^3/m^2: integrated squared acceleration (eq. 10)
    jerk: float = 0.02       # s^5/m^2: integrated squared jerk (eq. 10)
    fea: float = 1.0         # s^11/m^6 (cubic hinge on squared speed / acceleration, eq. 11)

    def __post_init__(self):
        for name in ("hg", "col", "ref_p", "ref_v", "acc", "jerk", "fea"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"CostWeights.{name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True, eq=False)
class AffineSamples:
    """Trajectory samples as an affine function of the free control points:
    ``samples = basis @ X + offset``, ``basis`` (M, F), ``offset`` (M, 3), ``X`` (F, 3)."""

    basis: np.ndarray
    offset: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.basis @ x + self.offset

    def pullback(self, grad_samples: np.ndarray) -> np.ndarray:
        """Gradient (M, 3) w.r.t. samples -> gradient (F, 3) w.r.t. free control points."""
        return self.basis.T @ grad_samples


@dataclass(frozen=True, eq=False)
class QuadraticForm:
    """``value = sum_xyz (X^T A X + 2 X^T b) + c`` over free control points X (F, 3):
    ``A`` (F, F) symmetric, ``b`` (F, 3), ``c`` scalar (the fixed points' own part)."""

    a: np.ndarray
    b: np.ndarray
    c: float = 0.0

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        ax = self.a @ x
        value = float(np.sum(x * ax) + 2.0 * np.sum(x * self.b) + self.c)
        return value, 2.0 * (ax + self.b)


# --------------------------------------------------------------------------- kernels
def guidance_samples(p_end: np.ndarray, p_hg: np.ndarray, weight: float) -> tuple[float, np.ndarray]:
    """Eq. 6 on the end-point position ``p_end`` (3,) m and guidance ``p_hg`` (3,) m.
    Returns (value, d value / d p_end (3,))."""
    r = p_end - p_hg
    return float(weight * (r @ r)), 2.0 * weight * r


def reference_samples(p_end: np.ndarray, v_end: np.ndarray, p_exp: np.ndarray, v_exp: np.ndarray,
                      w_p: float, w_v: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Eq. 9: end-point position (3,) m and velocity (3,) m/s against the reference's.
    Returns (value, d/d p_end (3,), d/d v_end (3,))."""
    rp = p_end - p_exp
    rv = v_end - v_exp
    return float(w_p * (rp @ rp) + w_v * (rv @ rv)), 2.0 * w_p * rp, 2.0 * w_v * rv


def collision_penalty(d: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 8: g(d) = (d - eps)^2 / (2 eps) for d <= eps, else 0, and g'(d); d (M,) m."""
    short = np.minimum(d - eps, 0.0)
    return short * short / (2.0 * eps), short / eps


def collision_samples(pos: np.ndarray, vel: np.ndarray, edf, eps: float, weight: float,
                      dt_sample: float | np.ndarray, query=None) -> tuple[float, np.ndarray, np.ndarray]:
    """Eq. 12-13: ``weight * sum_k g(d(p_k)) |v_k| dt_k``.

    ``pos`` (M, 3) m, ``vel`` (M, 3) m/s, ``edf``: any field with ``.query(points) ->
    (dist (M,), grad (M, 3))``; ``dt_sample`` s (scalar or (M,)); ``query`` optional
    precomputed ``(dist, grad)`` at ``pos``.  Returns (value, d/d pos (M, 3), d/d vel (M, 3))."""
    dist, grad = edf.query(pos) if query is None else query
    g, dg = collision_penalty(dist, eps)
    speed = np.sqrt(np.einsum("ij,ij->i", vel, vel))
    speed_safe = np.maximum(speed, SPEED_FLOOR)
    w = weight * dt_sample
    value = float(np.sum(w * g * speed))
    g_pos = (w * dg * speed)[:, None] * grad
    g_vel = (w * g / speed_safe)[:, None] * vel
    return value, g_pos, g_vel


def hinge_cubed_samples(x: np.ndarray, limit: float, weight: float,
                        dt_sample: float | np.ndarray) -> tuple[float, np.ndarray]:
    """One part of eq. 11: ``weight * sum_k max(0, |x_k|^2 - limit^2)^3 dt_k`` for x (M, 3)
    (velocities or accelerations).  Returns (value, d/d x (M, 3))."""
    excess = np.maximum(np.einsum("ij,ij->i", x, x) - limit * limit, 0.0)
    w = weight * dt_sample
    value = float(np.sum(w * excess ** 3))
    return value, (6.0 * w * excess * excess)[:, None] * x


def feasibility_samples(vel: np.ndarray, acc: np.ndarray, v_max: float, a_max: float, weight: float,
                        dt_sample: float | np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Eq. 11 with the limits already scaled (the planner passes 90 % of the vehicle's).
    Returns (value, d/d vel (M, 3), d/d acc (M, 3))."""
    fv, gv = hinge_cubed_samples(vel, v_max, weight, dt_sample)
    fa, ga = hinge_cubed_samples(acc, a_max, weight, dt_sample)
    return fv + fa, gv, ga


# --------------------------------------------------------------------------- control-point terms
def guidance_cost(x: np.ndarray, end: AffineSamples, p_hg: np.ndarray, weight: float) -> tuple[float, np.ndarray]:
    """L_hg (eq. 6) w.r.t. free control points x (F, 3); ``end`` maps x to f(t_hg) (1, 3)."""
    value, g = guidance_samples(end(x)[0], p_hg, weight)
    return value, end.pullback(g[None, :])


def reference_cost(x: np.ndarray, end_pos: AffineSamples, end_vel: AffineSamples, p_exp: np.ndarray,
                   v_exp: np.ndarray, w_p: float, w_v: float) -> tuple[float, np.ndarray]:
    """L_ref (eq. 9) w.r.t. x (F, 3); ``end_pos``/``end_vel`` map x to f(t_e), f'(t_e) (1, 3)."""
    value, gp, gv = reference_samples(end_pos(x)[0], end_vel(x)[0], p_exp, v_exp, w_p, w_v)
    return value, end_pos.pullback(gp[None, :]) + end_vel.pullback(gv[None, :])


def collision_cost(x: np.ndarray, pos: AffineSamples, vel: AffineSamples, edf, eps: float, weight: float,
                   dt_sample: float) -> tuple[float, np.ndarray]:
    """L_col (eq. 12-13) w.r.t. x (F, 3)."""
    value, gp, gv = collision_samples(pos(x), vel(x), edf, eps, weight, dt_sample)
    return value, pos.pullback(gp) + vel.pullback(gv)


def smoothness_cost(x: np.ndarray, form: QuadraticForm) -> tuple[float, np.ndarray]:
    """L_smooth (eq. 10) w.r.t. x (F, 3): ``form`` is ``w_a A_2 + w_j A_3`` (closed-form
    Hessians of common.bspline.smoothness_matrix) split into free and fixed parts."""
    return form(x)


def feasibility_cost(x: np.ndarray, vel: AffineSamples, acc: AffineSamples, v_max: float, a_max: float,
                     weight: float, dt_sample: float) -> tuple[float, np.ndarray]:
    """L_fea (eq. 11) w.r.t. x (F, 3)."""
    value, gv, ga = feasibility_samples(vel(x), acc(x), v_max, a_max, weight, dt_sample)
    return value, vel.pullback(gv) + acc.pullback(ga)


def split_quadratic(a_full: np.ndarray, free: np.ndarray, ctrl: np.ndarray) -> QuadraticForm:
    """Restrict ``sum_xyz C^T A C`` (A (L, L) over a window of control points ``ctrl`` (L, 3))
    to the free rows: boolean mask ``free`` (L,).  Returns the :class:`QuadraticForm` in the
    free points whose value equals the full form when X = ctrl[free]."""
    fixed = ~free
    a_ff = a_full[np.ix_(free, free)]
    b = a_full[np.ix_(free, fixed)] @ ctrl[fixed]
    c = float(np.sum(ctrl[fixed] * (a_full[np.ix_(fixed, fixed)] @ ctrl[fixed])))
    return QuadraticForm(a_ff, b, c)
