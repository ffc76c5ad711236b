"""Rigid-body quadrotor: collective thrust + body-rate commands -> motion.

State: position ``p`` (3,) m and velocity ``v`` (3,) m/s in the world frame (x east, y
north, z up), attitude ``q`` (4,) (w, x, y, z) body (FLU) -> world, body rates ``w`` (3,)
rad/s in the body frame, and the actual collective thrust ``thrust`` N along body +z.

Model: the onboard rate loop turns a body-rate command into torque
``tau = J K_rate (w_cmd - w) + w x J w`` clipped to ``max_torque`` (so the inertia matters
once the torque saturates); the collective thrust follows its command with a first-order
lag ``thrust_tau``; aerodynamic drag is linear in the airspeed (velocity minus wind).  Integrated by
fixed steps ``h`` (the sim runs it at >= 200 Hz): exact exponential update for the thrust
lag, semi-implicit Euler for rates and translation, the exponential map for attitude.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from common.geometry import GRAVITY, Pose, yaw_to_quat

__all__ = ["GRAVITY", "VehicleParams", "VehicleState", "VehicleCommand", "Quadrotor"]


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the quadrotor (a 1 kg racing-class vehicle by default)."""

    mass: float = 1.0                        # kg
    inertia: tuple = (0.01, 0.01, 0.018)     # kg m^2, principal moments about body x, y, z
    max_thrust: float = 30.0                 # N, collective (thrust-to-weight ~3)
    min_thrust: float = 0.2                  # N, idle
    max_body_rate: float = 6.0               # rad/s, roll and pitch command limit
    max_yaw_rate: float = 3.0                # rad/s, yaw command limit
    max_torque: tuple = (0.6, 0.6, 0.15)     # N m, about body x, y, z
    rate_gain: float = 40.0                  # 1/s, onboard rate loop K_rate (time constant 25 ms)
    drag: float = 0.15                       # N s/m, linear drag coefficient (on the airspeed)
    thrust_tau: float = 0.03                 # s, first-order thrust lag
    radius: float = 0.2                      # m, collision sphere
    max_speed: float = 10.0                  # m/s, planning limit (the planner's feasibility term)
    max_accel: float = 10.0                  # m/s^2, planning limit (horizontal + vertical, excl. gravity)

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if isinstance(value, tuple) and len(value) != 3:
                raise ValueError(f"VehicleParams.{f.name} must have 3 entries, got {value!r}")
            for x in values:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x <= 0:
                    raise ValueError(f"VehicleParams.{f.name} must be positive and finite, got {value!r}")
        if self.min_thrust >= self.max_thrust:
            raise ValueError(f"VehicleParams: min_thrust {self.min_thrust} must be below max_thrust {self.max_thrust}")
        if self.max_thrust <= self.mass * GRAVITY:
            raise ValueError(f"VehicleParams: max_thrust {self.max_thrust} N cannot lift {self.mass} kg "
                             f"(needs > {self.mass * GRAVITY:.2f} N)")

    @classmethod
    def from_overrides(cls, overrides: dict | None) -> "VehicleParams":
        """Defaults with the scenario's ``[vehicle]`` table applied (keys as in
        common.scenario.VEHICLE_OVERRIDE_KEYS; ``max_body_rate`` sets roll/pitch)."""
        overrides = dict(overrides or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown vehicle parameter(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return replace(cls(), **{k: float(v) for k, v in overrides.items()})

    @property
    def inertia_diag(self) -> np.ndarray:
        return np.asarray(self.inertia, dtype=float)

    @property
    def hover_thrust(self) -> float:
        return self.mass * GRAVITY


@dataclass(frozen=True)
class VehicleState:
    """Vehicle state at sim time ``t`` s: ``p`` m, ``v`` m/s, ``a`` m/s^2 (world frame),
    ``q`` (w, x, y, z) body -> world, ``w`` rad/s body rates (body frame)."""

    t: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    q: np.ndarray
    w: np.ndarray

    @property
    def pose(self) -> Pose:
        return Pose(self.p, self.q)


@dataclass(frozen=True)
class VehicleCommand:
    """Collective thrust ``thrust`` N along body +z and body-rate command ``body_rates``
    (3,) rad/s."""

    thrust: float
    body_rates: np.ndarray = field(default_factory=lambda: np.zeros(3))


class Quadrotor:
    """The rigid body and its onboard rate loop; ``step(cmd, h)`` advances by h seconds."""

    def __init__(self, params: VehicleParams, p0, yaw0: float = 0.0):
        self.params = params
        self.p = np.array(p0, dtype=float).reshape(3)
        self.v = np.zeros(3)
        self.a = np.zeros(3)
        self.q = yaw_to_quat(float(yaw0))
        self.w = np.zeros(3)
        self.thrust = params.hover_thrust
        self._J = params.inertia_diag
        self._tau_max = np.asarray(params.max_torque, dtype=float)
        self._rate_max = np.array([params.max_body_rate, params.max_body_rate, params.max_yaw_rate])
        self._Jf = tuple(float(x) for x in self._J)
        self._tau_max_f = tuple(float(x) for x in self._tau_max)
        self._rate_max_f = tuple(float(x) for x in self._rate_max)

    def state(self, t: float) -> VehicleState:
        return VehicleState(float(t), self.p.copy(), self.v.copy(), self.a.copy(), self.q.copy(), self.w.copy())

    def step(self, cmd: VehicleCommand, h: float, wind=None) -> None:
        """Advance the state by ``h`` s under command ``cmd`` (clipped to the limits), in
        ``wind`` (3,) m/s world frame (None: still air)."""
        # On Python floats: this runs 200+ times per simulated second and numpy's per-call
        # overhead on 3-vectors would cost more than the arithmetic.
        prm = self.params
        thrust_cmd = min(max(float(cmd.thrust), prm.min_thrust), prm.max_thrust)
        self.thrust += (1.0 - math.exp(-h / prm.thrust_tau)) * (thrust_cmd - self.thrust)

        J = self._Jf
        w = self.w.tolist()
        w_cmd = [min(max(float(c), -lim), lim) for c, lim in zip(cmd.body_rates, self._rate_max_f)]
        Jw = [J[0] * w[0], J[1] * w[1], J[2] * w[2]]
        gyro = [w[1] * Jw[2] - w[2] * Jw[1], w[2] * Jw[0] - w[0] * Jw[2], w[0] * Jw[1] - w[1] * Jw[0]]
        w_new = []
        for i in range(3):
            torque = J[i] * prm.rate_gain * (w_cmd[i] - w[i]) + gyro[i]
            torque = min(max(torque, -self._tau_max_f[i]), self._tau_max_f[i])
            w_new.append(w[i] + h * (torque - gyro[i]) / J[i])
        self.w = np.array(w_new)

        self.q = quat_step(self.q, w_new, h)
        qw, qx, qy, qz = self.q.tolist()
        body_z = (2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy))
        ta, dm = self.thrust / prm.mass, prm.drag / prm.mass
        v = self.v.tolist()
        wx, wy, wz = (0.0, 0.0, 0.0) if wind is None else (float(wind[0]), float(wind[1]), float(wind[2]))
        a = [body_z[0] * ta - dm * (v[0] - wx), body_z[1] * ta - dm * (v[1] - wy),
             body_z[2] * ta - dm * (v[2] - wz) - GRAVITY]
        v = [v[i] + h * a[i] for i in range(3)]
        p = self.p.tolist()
        self.a = np.array(a)
        self.v = np.array(v)
        self.p = np.array([p[i] + h * v[i] for i in range(3)])


# The single-vector helpers below run 200-400 times per simulated second; numpy's general
# (broadcasting) cross / quaternion functions cost ~20 us per call on 3-vectors because of
# their argument handling, so these are written on Python floats (~1 us).
def cross3(a, b) -> np.ndarray:
    """Cross product of two 3-vectors."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def rot_single(q) -> np.ndarray:
    """Rotation matrix (3, 3) of one unit quaternion (w, x, y, z)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def quat_step(q, w_body, h: float) -> np.ndarray:
    """Attitude after rotating at constant body rates ``w_body`` rad/s for ``h`` s:
    q * exp(w h / 2), renormalized."""
    rx, ry, rz = float(w_body[0]) * h, float(w_body[1]) * h, float(w_body[2]) * h
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-9:
        dw, k = 1.0, 0.5
    else:
        dw, k = math.cos(angle / 2), math.sin(angle / 2) / angle
    dx, dy, dz = rx * k, ry * k, rz * k
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    out = np.array([w * dw - x * dx - y * dy - z * dz,
                    w * dx + x * dw + y * dz - z * dy,
                    w * dy - x * dz + y * dw + z * dx,
                    w * dz + x * dy - y * dx + z * dw])
    return out / math.sqrt(float(out @ out))
