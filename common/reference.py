"""The reference path: minimum-snap through the start and the prior map's gates.

Paper section III: the globally optimised reference is computed with polynomial
trajectory optimisation (its ref. [10], Richter et al.), then represented as the quintic
uniform B-spline the local replanner works on (about 60 segments of about 2.5 m on the
150 m course, section VI-D).

Steps (all world frame, m, s):
1. Waypoints: the start, then for every gate an approach point ``gate_approach`` m before
   the centre along the gate normal, the centre, and an exit point as far after it; finally
   a stop point ``end_extension`` m after the last gate.  Three collinear waypoints make
   the path cross each opening along the gate's yaw instead of grazing it.
2. Time allocation proportional to the straight distance between waypoints, summing to
   the total mission time T (paper VI-A: "the time assigned to each sector ... is based on
   their distance"); the first and last pieces count ``ramp_factor`` times their length,
   since the vehicle starts from and ends at rest there.
3. Minimum snap: piecewise degree-7 polynomials, positions fixed at the waypoints,
   derivatives 1..4 continuous at interior waypoints (so the path is continuous up to
   snap), start and end at rest; the equality-constrained QP is solved through its KKT
   system (closed form, no iteration).  The optimum is in fact C6 (2r-2 for r = 4).
4. Least-squares fit of a quintic uniform B-spline with ``round(length / segment_length)``
   segments to dense samples of the polynomial.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.bspline import UniformBSpline, fit_uniform, power_hessian
from common.scenario import Gate, Scenario

POLY_DEGREE = 7          # minimum snap: 2 * 4 - 1
SNAP = 4                 # derivative order minimised
CONTINUITY = 4           # derivatives 1..CONTINUITY continuous at interior waypoints


@dataclass(frozen=True)
class ReferenceConfig:
    """How the reference is built.  Defaults follow the paper where it says something."""

    gate_approach: float = 1.0        # m, approach/exit waypoints before/after each gate centre
    end_extension: float = 5.0        # m past the last gate centre where the path stops (at rest);
    #                                   shorter stops make min-snap overshoot badly after the last gate
    ramp_factor: float = 2.0          # time weight of the first and last piece (start from / stop at
    #                                   rest: mean speed there is about half the cruise speed)
    segment_length: float = 2.5       # m, target B-spline segment length (paper: ~2.5 m, ~60 segments)
    min_segments: int = 6             # B-spline segments at least (short courses)
    fit_samples_per_segment: int = 20  # samples of the polynomial per B-spline segment for the fit
    degree: int = 5                   # B-spline degree (quintic: C4)

    def __post_init__(self):
        for name in ("gate_approach", "end_extension", "segment_length"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ReferenceConfig.{name} must be a positive number, got {v!r}")
        if self.min_segments < 1 or self.fit_samples_per_segment < 2:
            raise ValueError("ReferenceConfig: min_segments >= 1 and fit_samples_per_segment >= 2 required")


def gate_waypoints(start: np.ndarray, gates: tuple[Gate, ...] | list[Gate],
                   config: ReferenceConfig = ReferenceConfig()) -> np.ndarray:
    """Waypoints (M, 3) m: start, (approach, centre, exit) per gate, stop point after the last."""
    pts = [np.asarray(start, dtype=float)]
    for g in gates:
        pts += [g.center - config.gate_approach * g.normal, g.center, g.center + config.gate_approach * g.normal]
    last = gates[-1]
    pts.append(last.center + config.end_extension * last.normal)
    w = np.array(pts)
    if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) < 1e-6):
        raise ValueError("two consecutive waypoints coincide (a gate at the start, or two gates on top of each other)")
    return w


def allocate_times(waypoints: np.ndarray, total_time_s: float, ramp_factor: float = 1.0) -> np.ndarray:
    """Piece durations (M-1,) s proportional to the straight distances between waypoints,
    the first and last piece weighted by ``ramp_factor`` (accelerating from / stopping at
    rest), summing to ``total_time_s``."""
    if not (math.isfinite(total_time_s) and total_time_s > 0):
        raise ValueError(f"total time must be a positive number, got {total_time_s!r}")
    if not (math.isfinite(ramp_factor) and ramp_factor > 0):
        raise ValueError(f"ramp factor must be a positive number, got {ramp_factor!r}")
    d = np.linalg.norm(np.diff(np.asarray(waypoints, dtype=float), axis=0), axis=1)
    d[0] *= ramp_factor
    d[-1] *= ramp_factor
    return total_time_s * d / d.sum()


@dataclass(frozen=True, eq=False)
class PiecewisePolynomial:
    """Piecewise polynomial trajectory.  Piece i spans ``[breaks[i], breaks[i+1]]`` s and is
    ``sum_j coef[i, j] * tau^j`` with ``tau = (t - breaks[i]) / durations[i]`` in [0, 1];
    ``coef`` (P, degree+1, D) m."""

    breaks: np.ndarray
    coef: np.ndarray

    @property
    def durations(self) -> np.ndarray:
        return np.diff(self.breaks)

    @property
    def t_end(self) -> float:
        return float(self.breaks[-1])

    def __call__(self, t, nu: int = 0) -> np.ndarray:
        """nu-th time derivative at times t (...) in [breaks[0], breaks[-1]] -> t.shape + (D,)."""
        t = np.asarray(t, dtype=float)
        if np.any(t < self.breaks[0] - 1e-9) or np.any(t > self.breaks[-1] + 1e-9):
            raise ValueError(f"time outside [{self.breaks[0]:.6g}, {self.breaks[-1]:.6g}] s")
        i = np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0, len(self.breaks) - 2)
        h = self.durations[i]
        tau = (t - self.breaks[i]) / h
        n = self.coef.shape[1]
        p = np.arange(n)
        c = np.array([math.perm(j, nu) if j >= nu else 0 for j in p], dtype=float)
        rows = c * tau[..., None] ** np.maximum(p - nu, 0) / h[..., None] ** nu
        return np.einsum("...j,...jd->...d", rows, self.coef[i])


def _deriv_row(tau: float, r: int, n: int, h: float) -> np.ndarray:
    """Row mapping a piece's power coefficients to its r-th time derivative at tau."""
    p = np.arange(n)
    c = np.array([math.perm(j, r) if j >= r else 0 for j in p], dtype=float)
    return c * (tau ** np.maximum(p - r, 0) if tau != 0 else (p == r).astype(float)) / h ** r


def minimum_snap(waypoints: np.ndarray, durations: np.ndarray, start_derivatives: np.ndarray | None = None,
                 end_derivatives: np.ndarray | None = None) -> PiecewisePolynomial:
    """Minimum-snap piecewise polynomial through ``waypoints`` (M, D) with piece ``durations``
    (M-1,) s.  ``start_derivatives`` / ``end_derivatives`` (3, D): velocity, acceleration and
    jerk at the ends (default: at rest).  Derivatives 1..4 are continuous at interior
    waypoints.  Solved as one KKT system shared by all coordinates."""
    w = np.asarray(waypoints, dtype=float)
    h = np.asarray(durations, dtype=float)
    if w.ndim != 2 or w.shape[0] < 2 or h.shape != (w.shape[0] - 1,):
        raise ValueError(f"need waypoints (M>=2, D) and durations (M-1,), got {w.shape} and {h.shape}")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(h)) and np.all(h > 0)):
        raise ValueError("waypoints must be finite and durations positive")
    dim = w.shape[1]
    sd = np.zeros((3, dim)) if start_derivatives is None else np.asarray(start_derivatives, dtype=float)
    ed = np.zeros((3, dim)) if end_derivatives is None else np.asarray(end_derivatives, dtype=float)
    n = POLY_DEGREE + 1
    pieces = h.size
    nv = pieces * n
    q = np.zeros((nv, nv))
    for i in range(pieces):
        q[i * n:(i + 1) * n, i * n:(i + 1) * n] = power_hessian(SNAP, POLY_DEGREE, h[i])
    rows, rhs = [], []

    def add(entries, value):
        row = np.zeros(nv)
        for piece, vec in entries:
            row[piece * n:(piece + 1) * n] += vec
        rows.append(row)
        rhs.append(value)

    for i in range(pieces):
        add([(i, _deriv_row(0.0, 0, n, h[i]))], w[i])
        add([(i, _deriv_row(1.0, 0, n, h[i]))], w[i + 1])
    for i in range(pieces - 1):
        for r in range(1, CONTINUITY + 1):
            add([(i, _deriv_row(1.0, r, n, h[i])), (i + 1, -_deriv_row(0.0, r, n, h[i + 1]))], np.zeros(dim))
    for r in range(1, 4):
        add([(0, _deriv_row(0.0, r, n, h[0]))], sd[r - 1])
        add([(pieces - 1, _deriv_row(1.0, r, n, h[-1]))], ed[r - 1])
    a = np.array(rows)
    b = np.array(rhs)
    m = a.shape[0]
    # Scale the objective so its entries are comparable to the constraint rows (durations
    # of ~0.3 s give snap Hessians of ~1e4): keeps the KKT solve well conditioned.
    qs = q / max(np.abs(q).max(), 1e-12)
    kkt = np.block([[2 * qs, a.T], [a, np.zeros((m, m))]])
    sol = np.linalg.solve(kkt, np.vstack([np.zeros((nv, dim)), b]))
    coef = sol[:nv].reshape(pieces, n, dim)
    breaks = np.concatenate([[0.0], np.cumsum(h)])
    return PiecewisePolynomial(breaks, coef)


def minimum_snap_through_gates(scenario: Scenario, total_time_s: float | None = None,
                               config: ReferenceConfig = ReferenceConfig()) -> PiecewisePolynomial:
    """Minimum-snap polynomial through ``scenario``'s start and gates (this scenario's gates:
    pass ``scenario.prior()`` for the reference)."""
    t_total = scenario.total_time_s if total_time_s is None else float(total_time_s)
    w = gate_waypoints(scenario.start_position, scenario.gates, config)
    return minimum_snap(w, allocate_times(w, t_total, config.ramp_factor))


def build_reference(scenario: Scenario, total_time_s: float | None = None,
                    config: ReferenceConfig = ReferenceConfig(), use_prior: bool = True) -> UniformBSpline:
    """The reference trajectory as a quintic uniform B-spline on [0, T].

    Built from ``scenario.prior()`` (the known map before it changed) unless
    ``use_prior=False``; ``total_time_s`` defaults to the scenario's mission time.
    Segment count: ``max(min_segments, round(length / segment_length))``."""
    source = scenario.prior() if use_prior else scenario
    t_total = scenario.total_time_s if total_time_s is None else float(total_time_s)
    poly = minimum_snap_through_gates(source, t_total, config)
    t_dense = np.linspace(0.0, t_total, 4000)
    speed = np.linalg.norm(poly(t_dense, 1), axis=1)
    length = float(np.sum((speed[1:] + speed[:-1]) * 0.5 * np.diff(t_dense)))
    n_seg = max(config.min_segments, int(round(length / config.segment_length)))
    dt = t_total / n_seg
    t_fit = np.linspace(0.0, t_total, n_seg * config.fit_samples_per_segment + 1)
    return fit_uniform(t_fit, poly(t_fit), 0.0, dt, n_seg + config.degree, config.degree)


@dataclass(frozen=True)
class GateCrossing:
    """Where a trajectory crosses a gate's plane.  ``time`` s (None when it never does
    within the gate's neighbourhood), ``point`` (3,) m, ``offset`` (lateral, vertical) m
    from the opening's centre, ``angle`` rad between the velocity and the gate normal."""

    gate: str
    time: float | None
    point: np.ndarray | None
    offset: tuple[float, float] | None
    angle: float | None

    def passes(self, margin: float, gate: Gate, max_angle: float = math.radians(30.0)) -> bool:
        """Crossed inside the opening shrunk by ``margin`` m, at most ``max_angle`` off the normal."""
        if self.time is None:
            return False
        return (abs(self.offset[0]) <= gate.inner[0] / 2 - margin and abs(self.offset[1]) <= gate.inner[1] / 2 - margin
                and self.angle <= max_angle)


def gate_crossings(traj, gates, samples_per_second: float = 200.0, near: float = 3.0) -> list[GateCrossing]:
    """For each gate, the first forward crossing of its plane (negative -> positive along
    the normal) by ``traj`` (callable ``traj(t, nu)`` with ``t0``/``t_end``) within ``near`` m
    of its centre.  Linear interpolation between dense samples."""
    t = np.linspace(traj.t0, traj.t_end, max(2, int((traj.t_end - traj.t0) * samples_per_second)))
    p = traj(t)
    out = []
    for g in gates:
        s = (p - g.center) @ g.normal
        close = np.linalg.norm(p - g.center, axis=1) < near
        idx = np.nonzero((s[:-1] < 0) & (s[1:] >= 0) & close[:-1])[0]
        if idx.size == 0:
            out.append(GateCrossing(g.name, None, None, None, None))
            continue
        i = idx[0]
        a = s[i] / (s[i] - s[i + 1])
        tc = t[i] + a * (t[i + 1] - t[i])
        pc = traj(tc)
        v = traj(tc, 1)
        rel = g.to_gate_frame(pc)
        angle = math.acos(float(np.clip(v @ g.normal / max(np.linalg.norm(v), 1e-12), -1, 1)))
        out.append(GateCrossing(g.name, float(tc), pc, (float(rel[1]), float(rel[2])), angle))
    return out
