"""Uniform B-splines in the matrix form of the paper (section IV, eq. 2-4).

A trajectory is a uniform B-spline of degree ``k`` (5 in this project: quintic, C4)
with control points ``ctrl`` (N, 3) in metres, world frame, and knot spacing ``dt`` s.
It is valid on ``[t0, t0 + (N - k) * dt]``; segment ``s`` (0-based) covers
``[t0 + s*dt, t0 + (s+1)*dt]`` and is shaped by the k+1 control points
``ctrl[s : s + k + 1]`` (local control).  Inside a segment, with ``u = (t - t_s)/dt``,

    f(u) = [1, u, ..., u^k] @ M @ ctrl[s : s + k + 1]            (eq. 2)

where ``M`` = :func:`basis_matrix` is a constant (k+1, k+1) matrix.  Derivatives follow
by differentiating the power row and dividing by ``dt^nu``.

Why hand-written rather than ``scipy.interpolate.BSpline``: the optimizer needs the
per-sample basis rows (which control point weighs how much at a given time) as
constant matrices it can precompute once per replan, and closed-form smoothness
Hessians; scipy evaluates curves but exposes neither.  scipy is the reference
implementation in the tests.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.integrate import cumulative_trapezoid

MAX_DERIVATIVE = 4  # highest time derivative evaluated (snap)


@lru_cache(maxsize=None)
def _basis_matrix_cached(degree: int) -> np.ndarray:
    k = degree
    m = np.zeros((k + 1, k + 1))
    # Closed form for the uniform B-spline basis in power form (Qin, "General matrix
    # representations for B-splines", 2000): row i = power of u, column j = control point.
    for i in range(k + 1):
        for j in range(k + 1):
            acc = 0.0
            for s in range(j, k + 1):
                acc += (-1.0) ** (s - j) * math.comb(k + 1, s - j) * float(k - s) ** (k - i)
            m[i, j] = math.comb(k, i) * acc / math.factorial(k)
    m.setflags(write=False)
    return m


def basis_matrix(degree: int = 5) -> np.ndarray:
    """The constant matrix ``M`` of eq. (2), shape (k+1, k+1), read-only.

    ``[1, u, ..., u^k] @ M`` gives the weights of the k+1 control points of one segment
    at normalised time ``u`` in [0, 1]."""
    _check_degree(degree)
    return _basis_matrix_cached(int(degree))


def _check_degree(degree: int) -> None:
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
        raise ValueError(f"B-spline degree must be an integer >= 1, got {degree!r}")


def power_rows(u: np.ndarray, degree: int, nu: int = 0) -> np.ndarray:
    """The nu-th u-derivative of the power row ``[1, u, ..., u^k]``, shape u.shape + (k+1,)."""
    u = np.asarray(u, dtype=float)
    return (u[..., None] ** np.arange(degree + 1)) @ _derivative_shift(degree, nu)


@lru_cache(maxsize=None)
def _derivative_shift(degree: int, nu: int) -> np.ndarray:
    """D (k+1, k+1) with ``[1, u, ..., u^k] @ D`` = the nu-th u-derivative of that row."""
    d = np.zeros((degree + 1, degree + 1))
    for p in range(nu, degree + 1):
        d[p - nu, p] = math.perm(p, nu)
    d.setflags(write=False)
    return d


@lru_cache(maxsize=None)
def _weight_matrix(degree: int, nu: int) -> np.ndarray:
    """``D_nu @ M``: maps the plain power row [1, u, ..., u^k] to the segment's control
    point weights of the nu-th u-derivative (cached; evaluation is one small product)."""
    w = _derivative_shift(degree, nu) @ basis_matrix(degree)
    w.setflags(write=False)
    return w


def segment_weights(u: np.ndarray, degree: int, dt: float, nu: int = 0) -> np.ndarray:
    """Weights of a segment's k+1 control points for the nu-th *time* derivative at
    normalised times ``u`` (...,) in [0, 1]; shape u.shape + (k+1,), units 1/s^nu."""
    u = np.asarray(u, dtype=float)
    return (u[..., None] ** _POWERS[degree] if degree < len(_POWERS) else u[..., None] ** np.arange(degree + 1)) \
        @ _weight_matrix(degree, nu) * (1.0 / dt ** nu)


_POWERS = tuple(np.arange(k + 1) for k in range(12))


def power_hessian(r: int, degree: int, dt: float) -> np.ndarray:
    """``H`` of eq. (4) in the power basis: ``integral over one segment of (d^r f/dt^r)^2 dt
    = c^T H c`` for power coefficients ``c`` of ``f`` in ``u``.  Shape (k+1, k+1), 1/s^(2r-1)."""
    _check_degree(degree)
    if not (isinstance(r, (int, np.integer)) and 0 <= r <= degree):
        raise ValueError(f"derivative order r must be an integer in 0..{degree}, got {r!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"knot spacing dt must be a positive number, got {dt!r}")
    k = degree
    h = np.zeros((k + 1, k + 1))
    for a in range(r, k + 1):
        for b in range(r, k + 1):
            ca = math.perm(a, r)
            cb = math.perm(b, r)
            h[a, b] = ca * cb / (a + b - 2 * r + 1)
    return h / dt ** (2 * r - 1)


def hessian(r: int, degree: int, dt: float) -> np.ndarray:
    """Closed-form integral of the squared r-th time derivative over one segment, in
    control points (eq. 3): ``integral (f^(r)(t))^2 dt = Q^T H Q`` per coordinate, with Q the
    segment's k+1 control points.  ``H = M^T H_power M``, shape (k+1, k+1), symmetric PSD.
    (The Hessian of the quadratic form in the optimizer's sense is ``2 H``.)"""
    m = basis_matrix(degree)
    return m.T @ power_hessian(r, degree, dt) @ m


def smoothness_matrix(r: int, n_ctrl: int, degree: int, dt: float,
                      first_segment: int = 0, last_segment: int | None = None) -> np.ndarray:
    """Quadratic form (n_ctrl, n_ctrl) of the integral of the squared r-th derivative over
    segments ``first_segment..last_segment`` (inclusive; default: all) of a spline with
    ``n_ctrl`` control points: ``integral = sum_xyz ctrl[:, c] @ A @ ctrl[:, c]``."""
    n_seg = n_ctrl - degree
    if n_seg < 1:
        raise ValueError(f"need at least degree+1 = {degree + 1} control points, got {n_ctrl}")
    last = n_seg - 1 if last_segment is None else last_segment
    if not (0 <= first_segment <= last < n_seg):
        raise ValueError(f"segment range {first_segment}..{last} outside 0..{n_seg - 1}")
    h = hessian(r, degree, dt)
    a = np.zeros((n_ctrl, n_ctrl))
    for s in range(first_segment, last + 1):
        a[s:s + degree + 1, s:s + degree + 1] += h
    return a


@dataclass(frozen=True, eq=False)
class UniformBSpline:
    """A uniform B-spline trajectory.

    ``t0`` s: start of the valid domain; ``dt`` s: knot spacing; ``ctrl`` (N, 3) m, world
    frame (any column count D >= 1 is accepted; the project uses 3); ``degree`` k.
    Valid on ``[t0, t_end]``, ``t_end = t0 + (N - k) * dt``.  ``ctrl`` is stored as a
    read-only float64 copy.
    """

    t0: float
    dt: float
    ctrl: np.ndarray
    degree: int = 5

    def __post_init__(self):
        _check_degree(self.degree)
        if not (isinstance(self.t0, (int, float, np.floating, np.integer)) and math.isfinite(self.t0)):
            raise ValueError(f"t0 must be a finite number, got {self.t0!r}")
        if not (isinstance(self.dt, (int, float, np.floating, np.integer)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"knot spacing dt must be a positive finite number, got {self.dt!r}")
        ctrl = np.array(self.ctrl, dtype=float, copy=True)
        if ctrl.ndim != 2 or ctrl.shape[1] < 1:
            raise ValueError(f"ctrl must have shape (N, D), got {ctrl.shape}")
        if ctrl.shape[0] < self.degree + 1:
            raise ValueError(f"a degree-{self.degree} B-spline needs at least {self.degree + 1} "
                             f"control points, got {ctrl.shape[0]}")
        if not np.all(np.isfinite(ctrl)):
            raise ValueError("ctrl contains NaN or inf")
        ctrl.setflags(write=False)
        object.__setattr__(self, "ctrl", ctrl)
        object.__setattr__(self, "t0", float(self.t0))
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "degree", int(self.degree))

    # -- shape of the domain ------------------------------------------------------------
    @property
    def n_ctrl(self) -> int:
        return self.ctrl.shape[0]

    @property
    def n_segments(self) -> int:
        return self.n_ctrl - self.degree

    @property
    def t_end(self) -> float:
        return self.t0 + self.n_segments * self.dt

    @property
    def duration(self) -> float:
        return self.n_segments * self.dt

    def contains(self, t) -> np.ndarray:
        """Whether times t (...) s lie in the valid domain (with 1e-9 s slack)."""
        t = np.asarray(t, dtype=float)
        return (t >= self.t0 - 1e-9) & (t <= self.t_end + 1e-9)

    def segment_of(self, t):
        """Segment index (int array like t) of times t; the end time belongs to the last
        segment.  Raises ValueError for t outside [t0, t_end]."""
        s, _ = self.locate(t)
        return s if np.ndim(s) else int(s)

    def _check_times(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if t.size:
            lo, hi = float(t.min()), float(t.max())
            # NaN fails both comparisons; one min/max pass checks finiteness and domain
            if not (lo >= self.t0 - 1e-9 and hi <= self.t_end + 1e-9):
                if not np.all(np.isfinite(t)):
                    raise ValueError("times must be finite")
                bad = lo if lo < self.t0 - 1e-9 else hi
                raise ValueError(f"time {bad:.6g} s outside the trajectory's domain "
                                 f"[{self.t0:.6g}, {self.t_end:.6g}] s")
        return t

    def locate(self, t):
        """(segment index (...,) int, normalised time u (...,) in [0, 1]) for times t."""
        t = self._check_times(t)
        x = (t - self.t0) * (1.0 / self.dt)
        # (np.clip is ~10x slower than two ufuncs on small arrays)
        s = np.minimum(np.maximum(np.floor(x), 0.0), float(self.ctrl.shape[0] - self.degree - 1)).astype(np.intp)
        return s, x - s

    # -- evaluation ---------------------------------------------------------------------
    def __call__(self, t, nu: int = 0) -> np.ndarray:
        """Position (nu=0, m) or nu-th time derivative (m/s^nu), nu in 0..4, at times t of
        any shape; returns t.shape + (D,)."""
        if not (isinstance(nu, (int, np.integer)) and 0 <= nu <= min(MAX_DERIVATIVE, self.degree)):
            raise ValueError(f"derivative order nu must be an integer in 0..{min(MAX_DERIVATIVE, self.degree)}, got {nu!r}")
        if isinstance(t, (float, int, np.floating)):
            return self._at(float(t), nu)
        s, u = self.locate(t)
        w = segment_weights(u, self.degree, self.dt, nu)             # (..., k+1)
        idx = s[..., None] + np.arange(self.degree + 1)              # (..., k+1)
        return np.einsum("...j,...jd->...d", w, self.ctrl[idx])

    def _at(self, t: float, nu: int) -> np.ndarray:
        """``self(t, nu)`` for one time, (D,): the same numbers in plain floats and one small
        product (the array path costs ~50 us per call in numpy overhead; a replan makes ~10)."""
        if not (self.t0 - 1e-9 <= t <= self.t_end + 1e-9):
            self._check_times(np.array([t]))     # raises the array path's error
        k = self.degree
        x = (t - self.t0) * (1.0 / self.dt)    # as locate() computes it: knots fall alike
        s = min(max(math.floor(x), 0), self.ctrl.shape[0] - k - 1)
        u = x - s
        powers = np.array([u ** p for p in range(k + 1)])
        w = (powers @ _weight_matrix(k, nu)) * (1.0 / self.dt ** nu)
        return w @ self.ctrl[s:s + k + 1]

    def basis_rows(self, t, nu: int = 0) -> np.ndarray:
        """Dense collocation matrix B (M, N): ``B @ ctrl`` = nu-th derivative at the M times
        t (flattened).  Constant for fixed sample times: the optimizer precomputes it."""
        return collocation_matrix(np.ravel(np.asarray(t, dtype=float)), self.t0, self.dt, self.n_ctrl,
                                  self.degree, nu)

    # -- local control ------------------------------------------------------------------
    def active_ctrl(self, t: float) -> slice:
        """The control points that shape the curve at time t: ``slice(s, s + k + 1)``."""
        s = self.segment_of(float(t))
        return slice(s, s + self.degree + 1)

    def affected_span(self, i_first: int, i_last: int) -> tuple[float, float]:
        """Time span (t_a, t_b) s on which changing control points i_first..i_last
        (inclusive) changes the curve, clipped to the valid domain."""
        if not (0 <= i_first <= i_last < self.n_ctrl):
            raise ValueError(f"control point range {i_first}..{i_last} outside 0..{self.n_ctrl - 1}")
        s_first = max(i_first - self.degree, 0)
        s_last = min(i_last, self.n_segments - 1)
        return self.t0 + s_first * self.dt, self.t0 + (s_last + 1) * self.dt

    def greville(self) -> np.ndarray:
        """Greville abscissae (N,) s: the time each control point is 'centred' at
        (mean of its k interior knots).  Handy for plots and for picking control points."""
        i = np.arange(self.n_ctrl)
        return self.t0 + (i - (self.degree - 1) / 2.0) * self.dt

    # -- derived splines ----------------------------------------------------------------
    def with_ctrl(self, ctrl: np.ndarray) -> "UniformBSpline":
        """Same knots, new control points (same count)."""
        ctrl = np.asarray(ctrl, dtype=float)
        if ctrl.shape != self.ctrl.shape:
            raise ValueError(f"ctrl shape {ctrl.shape} differs from {self.ctrl.shape}")
        return UniformBSpline(self.t0, self.dt, ctrl, self.degree)

    def replace_ctrl(self, i_first: int, new_ctrl: np.ndarray) -> "UniformBSpline":
        """A copy with ``ctrl[i_first : i_first + len(new_ctrl)]`` replaced."""
        new_ctrl = np.asarray(new_ctrl, dtype=float)
        if new_ctrl.ndim != 2 or new_ctrl.shape[1] != self.ctrl.shape[1] or not (
                0 <= i_first and i_first + new_ctrl.shape[0] <= self.n_ctrl):
            raise ValueError(f"cannot place {new_ctrl.shape} control points at index {i_first} "
                             f"of {self.ctrl.shape}")
        ctrl = self.ctrl.copy()
        ctrl[i_first:i_first + new_ctrl.shape[0]] = new_ctrl
        return UniformBSpline(self.t0, self.dt, ctrl, self.degree)

    def refine(self, factor: int) -> "UniformBSpline":
        """The same curve on a knot grid ``factor`` times finer (dt / factor, same domain).

        Exact: a uniform B-spline on grid dt is also one on any grid dt / m, so the least
        squares fit of the refined control points to samples of this curve reproduces it
        (to rounding).  The planner replans on a refined grid because the onset of a
        change after the fixed start state is about 2-3 knot spacings."""
        if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
            raise ValueError(f"refinement factor must be an integer >= 1, got {factor!r}")
        if factor == 1:
            return self
        n_seg = self.n_segments * int(factor)
        dt = self.dt / factor
        times = np.linspace(self.t0, self.t_end, n_seg * (self.degree + 1) + 1)
        return fit_uniform(times, self(times), self.t0, dt, n_seg + self.degree, self.degree)

    def sample(self, n: int, nu: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` evenly spaced times over the domain and the nu-th derivative there."""
        t = np.linspace(self.t0, self.t_end, int(n))
        return t, self(t, nu)

    def length(self, samples_per_segment: int = 32) -> float:
        """Arc length, m (trapezoid on the speed)."""
        t = np.linspace(self.t0, self.t_end, self.n_segments * samples_per_segment + 1)
        return float(self.path_length(t)[-1])

    def path_length(self, t) -> np.ndarray:
        """Path length (m) from ``t[0]`` to each of the ascending times ``t`` (N,) s in the
        domain, (N,): the trapezoid rule on the speed at those samples."""
        t = np.asarray(t, dtype=float)
        return cumulative_trapezoid(np.linalg.norm(self(t, 1), axis=-1), t, initial=0.0)


def smoothstep(u) -> np.ndarray:
    """Quintic smoothstep S(u) = u^3 (10 - 15 u + 6 u^2) on [0, 1], clamped outside: 0 -> 1 with
    S' = S'' = 0 at both ends (a shift faded in or out with it keeps a quintic spline's
    acceleration continuous)."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u ** 2)


def collocation_matrix(times: np.ndarray, t0: float, dt: float, n_ctrl: int, degree: int = 5,
                       nu: int = 0) -> np.ndarray:
    """Dense (M, n_ctrl) matrix B with ``B @ ctrl`` = nu-th time derivative at ``times`` (M,) s
    of the uniform B-spline (t0, dt, ctrl (n_ctrl, D), degree).  Times must lie in the domain."""
    times = np.asarray(times, dtype=float).ravel()
    n_seg = n_ctrl - degree
    if n_seg < 1:
        raise ValueError(f"need at least degree+1 = {degree + 1} control points, got {n_ctrl}")
    t_end = t0 + n_seg * dt
    if not np.all(np.isfinite(times)) or np.any(times < t0 - 1e-9) or np.any(times > t_end + 1e-9):
        raise ValueError(f"times must lie in the domain [{t0:.6g}, {t_end:.6g}] s")
    x = (times - t0) / dt
    s = np.minimum(np.maximum(np.floor(x), 0.0), float(n_seg - 1)).astype(np.intp)
    w = segment_weights(x - s, degree, dt, nu)
    b = np.zeros((times.size, n_ctrl))
    rows = np.repeat(np.arange(times.size), degree + 1)
    cols = (s[:, None] + np.arange(degree + 1)).ravel()
    b[rows, cols] = w.ravel()
    return b


def fit_uniform(times: np.ndarray, points: np.ndarray, t0: float, dt: float, n_ctrl: int,
                degree: int = 5, regularization: float = 0.0) -> UniformBSpline:
    """Least-squares fit of a uniform B-spline (t0, dt, n_ctrl control points) to samples
    ``points`` (M, D) m at ``times`` (M,) s.  ``regularization`` >= 0 adds that weight times
    the integrated squared jerk (a tie-breaker where samples are sparse)."""
    times = np.asarray(times, dtype=float).ravel()
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[0] != times.size:
        raise ValueError(f"points must have shape (M, D) with M = len(times) = {times.size}, got {points.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(times))):
        raise ValueError("times and points must be finite")
    if n_ctrl < degree + 1:
        raise ValueError(f"need at least degree+1 = {degree + 1} control points, got {n_ctrl}")
    if times.size < n_ctrl and regularization <= 0:
        raise ValueError(f"{times.size} samples cannot determine {n_ctrl} control points; "
                         "sample more densely or pass regularization > 0")
    b = collocation_matrix(times, t0, dt, n_ctrl, degree)
    lhs = b.T @ b
    if regularization > 0:
        lhs = lhs + regularization * smoothness_matrix(min(3, degree), n_ctrl, degree, dt)
    ctrl = np.linalg.solve(lhs, b.T @ points)
    return UniformBSpline(t0, dt, ctrl, degree)
