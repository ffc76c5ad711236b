"""Cascaded PID tracking controller for the quadrotor.

Outer loop (position / velocity PID with acceleration feed-forward from the trajectory)
-> desired thrust vector -> desired attitude (thrust direction + yaw) -> inner attitude
P loop -> body-rate command, plus jerk feed-forward on the body rates.  The vehicle's
onboard rate loop (services/sim/vehicle.py) turns body rates into torques.

Yaw faces the direction of flight (the reference's horizontal velocity once it exceeds
``yaw_speed_min``), so the FPV camera, which looks along body +x, sees ahead; with
``yaw_lookahead_s`` it faces the reference's position that far ahead instead (the chord),
turning into a bend before the velocity does, as a racing pilot yaws.

Safe fallback: when no trajectory covers the current time (none yet, ended, or stale) the
controller brakes along a constant-deceleration profile and then holds the point where it
stopped.

Any object with ``t0``, ``t_end`` and ``__call__(t, nu) -> (3,)`` (nu = 0..3) is a
trajectory here; the project's is common.bspline.UniformBSpline.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from common.bspline import UniformBSpline, basis_matrix
from common.geometry import quat_to_yaw
from services.sim.vehicle import GRAVITY, VehicleCommand, VehicleParams, VehicleState, rot_single

__all__ = ["ControllerGains", "ControlMode", "TrackingController", "Reference", "heading_of"]


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the cascade (per world axis x, y, z where a triple)."""

    kp: tuple = (7.0, 7.0, 9.0)          # 1/s^2, position error -> acceleration
    kv: tuple = (5.0, 5.0, 6.0)          # 1/s, velocity error -> acceleration
    ki: tuple = (1.0, 1.0, 3.0)          # 1/s^3, integrated position error -> acceleration
    integral_limit: float = 2.0          # m/s^2, anti-windup bound of the integral term
    integral_zone: float = 0.2           # m, position errors beyond this are not integrated
    k_att: tuple = (14.0, 14.0, 5.0)     # 1/s, attitude error -> body rate (roll, pitch, yaw)
    max_tilt: float = math.radians(60)   # rad, tilt limit of the commanded thrust
    brake_fraction: float = 0.6          # fallback braking deceleration, fraction of max_accel
    yaw_speed_min: float = 1.0           # m/s, below this horizontal speed the yaw is held
    yaw_lookahead_s: float = 0.0         # s, 0 = yaw along the velocity; > 0: towards the reference's
    #                                      position this much later (its horizontal chord)

    def __post_init__(self):
        if not (math.isfinite(self.yaw_lookahead_s) and self.yaw_lookahead_s >= 0):
            raise ValueError(f"ControllerGains.yaw_lookahead_s must be >= 0 s, got {self.yaw_lookahead_s!r}")


class ControlMode(Enum):
    TRACKING = "tracking"   # following a trajectory that covers the current time
    HOLDING = "holding"     # braking / holding position: the safe fallback


@dataclass(frozen=True)
class Reference:
    """Reference at one instant: position m, velocity m/s, acceleration m/s^2, jerk m/s^3
    (world frame, (3,) each)."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray


class _Sampler:
    """Position, velocity, acceleration and jerk (4, 3) of a trajectory at one time.

    For a UniformBSpline the current segment's power-basis coefficients (M @ Q_i, eq. 2)
    are cached, so a sample is one small product instead of four general spline calls
    (the controller samples at every physics step); other trajectory objects are called."""

    N_DERIV = 4

    def __init__(self, trajectory):
        self.trajectory = trajectory
        self.fast = isinstance(trajectory, UniformBSpline)
        if self.fast:
            k = trajectory.degree
            self._M = basis_matrix(k)
            p = np.arange(k + 1)
            self._coef = np.array([[math.perm(int(q), nu) / trajectory.dt ** nu if q >= nu else 0.0 for q in p]
                                   for nu in range(self.N_DERIV)])
            self._expo = np.maximum(p[None, :] - np.arange(self.N_DERIV)[:, None], 0)
            self._seg = -1
            self._C = None

    def __call__(self, t: float) -> np.ndarray:
        tr = self.trajectory
        if not self.fast:
            return np.stack([np.asarray(tr(t, nu), dtype=float).reshape(3) for nu in range(self.N_DERIV)])
        x = (t - tr.t0) / tr.dt
        seg = min(max(int(math.floor(x)), 0), tr.n_segments - 1)
        if seg != self._seg:
            self._C = self._M @ tr.ctrl[seg:seg + tr.degree + 1]
            self._seg = seg
        u = x - seg
        return (self._coef * u ** self._expo) @ self._C


class TrackingController:
    """Tracks the latest trajectory; ``update(state)`` returns the next VehicleCommand."""

    def __init__(self, params: VehicleParams, gains: ControllerGains = ControllerGains(), yaw0: float = 0.0):
        self.params, self.gains = params, gains
        self._k_att = np.asarray(gains.k_att, dtype=float)
        self._kp_f, self._kv_f, self._ki_f = (tuple(float(x) for x in k) for k in (gains.kp, gains.kv, gains.ki))
        self._integral_f = [0.0, 0.0, 0.0]
        self._tan_tilt = math.tan(gains.max_tilt)
        self.trajectory = None
        self._sampler = None
        self._ahead = None
        self.mode = ControlMode.HOLDING
        self._hold = None            # (t_entry, p_entry, v_entry, brake decel vector, brake time)
        self._yaw_ref = float(yaw0)
        self._last_t = None
        self.last_reference: Reference | None = None

    def set_trajectory(self, trajectory) -> None:
        """Track ``trajectory`` from now on (None: brake and hold)."""
        if trajectory is not None and not all(hasattr(trajectory, a) for a in ("t0", "t_end", "__call__")):
            raise ValueError("a trajectory needs t0, t_end and __call__(t, nu)")
        self.trajectory = trajectory
        self._sampler = _Sampler(trajectory) if trajectory is not None else None
        self._ahead = _Sampler(trajectory) if trajectory is not None else None   # its own segment cache

    def covers(self, t: float) -> bool:
        tr = self.trajectory
        return tr is not None and tr.t0 <= t <= tr.t_end

    # -- references ---------------------------------------------------------------------
    def _trajectory_reference(self, t: float) -> Reference:
        pvaj = self._sampler(t)
        return Reference(pvaj[0], pvaj[1], pvaj[2], pvaj[3])

    def _hold_reference(self, t: float, state: VehicleState) -> Reference:
        """Constant-deceleration stop from the state at entry, then hold."""
        if self._hold is None:
            v0 = state.v.copy()
            speed = math.sqrt(float(v0 @ v0))
            decel = self.gains.brake_fraction * self.params.max_accel
            t_brake = speed / decel if speed > 1e-6 else 0.0
            a_vec = -v0 / speed * decel if speed > 1e-6 else np.zeros(3)
            self._hold = (t, state.p.copy(), v0, a_vec, t_brake)
        t_e, p0, v0, a_vec, t_brake = self._hold
        tau = min(max(t - t_e, 0.0), t_brake)
        zero = np.zeros(3)
        if t - t_e < t_brake:
            return Reference(p0 + v0 * tau + 0.5 * a_vec * tau * tau, v0 + a_vec * tau, a_vec, zero)
        return Reference(p0 + v0 * tau + 0.5 * a_vec * tau * tau, zero, zero, zero)

    # -- the cascade --------------------------------------------------------------------
    def update(self, state: VehicleState) -> VehicleCommand:
        t = state.t
        h = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        if self.covers(t):
            if self.mode is not ControlMode.TRACKING:
                self.mode = ControlMode.TRACKING
            self._hold = None
            ref = self._trajectory_reference(t)
            heading = self._heading_ahead(t, ref) if self.gains.yaw_lookahead_s > 0 else None
        else:
            if self.mode is not ControlMode.HOLDING:
                self.mode = ControlMode.HOLDING
                self._hold = None
            ref = self._hold_reference(t, state)
            heading = None
        self.last_reference = ref
        return self._cascade(state, ref, h, heading)

    def _heading_ahead(self, t: float, ref: Reference) -> tuple[float, float, float, float] | None:
        """The horizontal chord (cx, cy) m from the reference's position now to where it is
        ``yaw_lookahead_s`` later (the trajectory's end at most), and its rate (dcx, dcy) m/s;
        None when the chord is shorter than ``yaw_speed_min`` x the look-ahead (hovering)."""
        tau = self.gains.yaw_lookahead_s
        t_ahead = min(t + tau, self.trajectory.t_end)
        pvaj = self._ahead(t_ahead)
        cx, cy = float(pvaj[0][0] - ref.p[0]), float(pvaj[0][1] - ref.p[1])
        if math.hypot(cx, cy) < self.gains.yaw_speed_min * tau:
            return None
        moving = 1.0 if t + tau < self.trajectory.t_end else 0.0      # the end point stands still
        return cx, cy, float(moving * pvaj[1][0] - ref.v[0]), float(moving * pvaj[1][1] - ref.v[1])

    def _cascade(self, state: VehicleState, ref: Reference, h: float,
                 heading: tuple[float, float, float, float] | None = None) -> VehicleCommand:
        # Written on Python floats: it runs at every physics step, and numpy's per-call
        # overhead on 3-vectors (~1-5 us each) would dominate the ~40 operations here.
        prm, g = self.params, self.gains
        px, py, pz = state.p.tolist()
        vx, vy, vz = state.v.tolist()
        rpx, rpy, rpz = ref.p.tolist()
        rvx, rvy, rvz = ref.v.tolist()
        rax, ray, raz = ref.a.tolist()
        rjx, rjy, rjz = ref.j.tolist()
        kp, kv, ki = self._kp_f, self._kv_f, self._ki_f

        # position / velocity PID with acceleration feed-forward; conditional integration:
        # only small errors feed the integral, so a large step or a braking manoeuvre
        # cannot wind it up (overshoot)
        e_p = (rpx - px, rpy - py, rpz - pz)
        e_v = (rvx - vx, rvy - vy, rvz - vz)
        lim, zone = g.integral_limit, g.integral_zone
        integ = self._integral_f
        integ = [min(max(integ[i] + (ki[i] * e_p[i] * h if abs(e_p[i]) < zone else 0.0), -lim), lim)
                 for i in range(3)]
        self._integral_f = integ
        ax = rax + kp[0] * e_p[0] + kv[0] * e_v[0] + integ[0]
        ay = ray + kp[1] * e_p[1] + kv[1] * e_v[1] + integ[1]
        az = raz + kp[2] * e_p[2] + kv[2] * e_v[2] + integ[2]

        # desired thrust vector (N, world), drag compensated, tilt and thrust limited
        m = prm.mass
        fx, fy = m * ax + prm.drag * vx, m * ay + prm.drag * vy
        fz = min(max(m * (az + GRAVITY) + prm.drag * vz, prm.min_thrust), prm.max_thrust)
        horiz = math.hypot(fx, fy)
        horiz_max = min(fz * self._tan_tilt, math.sqrt(max(prm.max_thrust ** 2 - fz * fz, 0.0)))
        if horiz > horiz_max:
            fx, fy = fx * horiz_max / horiz, fy * horiz_max / horiz
        f_norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        zdx, zdy, zdz = fx / f_norm, fy / f_norm, fz / f_norm

        # yaw: face the reference's horizontal direction of flight (or the chord ahead)
        speed_h = math.hypot(rvx, rvy)
        yaw_rate_ff = 0.0
        if heading is not None:
            hx, hy, dhx, dhy = heading
            self._yaw_ref = math.atan2(hy, hx)
            yaw_rate_ff = (hx * dhy - hy * dhx) / (hx * hx + hy * hy)
        elif speed_h > g.yaw_speed_min:
            self._yaw_ref = math.atan2(rvy, rvx)
            yaw_rate_ff = (rvx * ray - rvy * rax) / (speed_h * speed_h)
        cx, cy = math.cos(self._yaw_ref), math.sin(self._yaw_ref)
        # y_d = z_d x x_c (normalized), x_d = y_d x z_d
        ydx, ydy, ydz = -zdz * cy, zdz * cx, zdx * cy - zdy * cx
        n = math.sqrt(ydx * ydx + ydy * ydy + ydz * ydz)
        ydx, ydy, ydz = ydx / n, ydy / n, ydz / n
        xdx, xdy, xdz = ydy * zdz - ydz * zdy, ydz * zdx - ydx * zdz, ydx * zdy - ydy * zdx
        R_d = np.array([[xdx, ydx, zdx], [xdy, ydy, zdy], [xdz, ydz, zdz]])

        # attitude error e_R = vee(R_d^T R - R^T R_d) / 2 -> body rates, plus the body-rate
        # feed-forward from the reference jerk (differential flatness)
        R = rot_single(state.q)
        E = R_d.T @ R
        e_R = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
        jz = rjx * zdx + rjy * zdy + rjz * zdz
        s_ = m / f_norm
        hwx, hwy, hwz = s_ * (rjx - jz * zdx), s_ * (rjy - jz * zdy), s_ * (rjz - jz * zdz)
        w_ff_des = np.array([-(hwx * ydx + hwy * ydy + hwz * ydz), hwx * xdx + hwy * xdy + hwz * xdz,
                             yaw_rate_ff * zdz])
        w_cmd = -self._k_att * e_R + E.T @ w_ff_des
        thrust = fx * R[0, 2] + fy * R[1, 2] + fz * R[2, 2]
        return VehicleCommand(thrust=float(thrust), body_rates=w_cmd)

    @property
    def yaw_reference(self) -> float:
        return self._yaw_ref


def heading_of(state: VehicleState) -> float:
    """Yaw (rad) of the vehicle's body x axis."""
    return float(quat_to_yaw(state.q))
