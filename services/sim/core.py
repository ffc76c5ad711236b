"""SimCore: the simulator without transport, stepped in lockstep.

One object owns the sim clock, the world, the vehicle and its tracking controller, the
two cameras and the referee.  The node (services/sim/node.py) drives it from a wall
clock scaled by ``rtf``; in-process runs (deploy/lockstep.py, tests) call ``step``
directly.  Deterministic given (scenario, config, seed): the only randomness is the
depth noise and the wind gusts, each drawn from its own generator seeded by ``seed`` (so
turning gusts on does not change the depth noise).

Time: physics runs in fixed steps of ``1 / config.physics_hz`` s; the sim time is the
step count times the step (no drift).  ``step(dt)`` advances by the whole steps that fit
into the accumulated requested time.  Sensors are due on their own grids (multiples of
their periods); ``depth_frame()`` / ``fpv_frame()`` render at the current state when
called, so an FPV frame nobody asks for costs nothing.
"""
from __future__ import annotations

import math

import numpy as np

from common.camera import PinholeCamera, camera_pose_from_body
from common.geometry import Pose
from common.scenario import Scenario
from services.sim.config import SimConfig
from services.sim.controller import ControllerGains, ControlMode, TrackingController
from services.sim.referee import TERMINAL, EventKind, Referee, RefereeEvent
from services.sim.sensors import DepthCamera, DepthFrame, FpvCamera, FpvFrame
from services.sim.vehicle import Quadrotor, VehicleParams, VehicleState
from services.sim.world import World

__all__ = ["SimCore", "VehicleState", "DepthFrame", "FpvFrame", "RefereeEvent", "EventKind"]


class _Schedule:
    """A periodic due time on the grid k / hz."""

    def __init__(self, hz: float):
        self.period = 1.0 / hz
        self.k = 0

    def due(self, t: float) -> bool:
        return t >= self.k * self.period - 1e-9

    def taken(self, t: float) -> None:
        """A frame was produced at t: the next is due at the first grid time after t."""
        self.k = max(self.k + 1, int(math.floor(t / self.period + 1e-9)) + 1)

    @property
    def next_time(self) -> float:
        return self.k * self.period


class SimCore:
    """Lockstep simulator core.  See the module docstring for the clock.

    ``scenario``: the world flown in; ``config``: SimConfig; ``seed``: depth noise seed;
    ``vehicle``: VehicleParams (default: defaults + the scenario's [vehicle] overrides);
    ``gains``: ControllerGains (default: the defaults with ``config.yaw_lookahead_s``)."""

    def __init__(self, scenario: Scenario, config: SimConfig | None = None, seed: int = 0,
                 vehicle: VehicleParams | None = None, gains: ControllerGains | None = None):
        self.scenario = scenario
        self.config = config = config or SimConfig()
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)                     # depth noise
        self._gust_rng = np.random.default_rng([self.seed, 1])            # wind gusts
        self._wind_steady = np.asarray(config.wind, dtype=float)
        self._gust = np.zeros(3)
        self.params = vehicle or VehicleParams.from_overrides(scenario.vehicle)
        self.world = World(scenario, nthreads=config.nthreads)
        self.vehicle = Quadrotor(self.params, scenario.start_position, scenario.start_yaw)
        gains = gains or ControllerGains(yaw_lookahead_s=config.yaw_lookahead_s)
        self.controller = TrackingController(self.params, gains, yaw0=scenario.start_yaw)
        timeout = config.timeout_s if config.timeout_s is not None else 2 * scenario.total_time_s + 10.0
        self.referee = Referee(scenario, self.world, self.params.radius, timeout,
                               miss_radius=config.gate_miss_radius, bounds_margin=config.bounds_margin)
        self.depth_camera = DepthCamera(
            PinholeCamera.from_fov(config.depth_width, config.depth_height, math.radians(config.depth_hfov_deg)),
            range_max=config.depth_range, noise_std=config.depth_noise_std)
        self.fpv_camera = FpvCamera(
            PinholeCamera.from_fov(config.fpv_width, config.fpv_height, math.radians(config.fpv_hfov_deg)),
            range_max=config.fpv_range)
        self.h = 1.0 / config.physics_hz
        self._k = 0                        # physics steps taken
        self._t_requested = 0.0            # sum of the dt passed to step()
        self._pending: list[tuple[float, object]] = []   # (t_apply, trajectory), sorted
        self._events: list[RefereeEvent] = []
        self._terminal: RefereeEvent | None = None
        self._depth = _Schedule(config.depth_hz)
        self._fpv = _Schedule(config.fpv_hz)
        self._depth_seq = 0
        self._fpv_seq = 0
        self.trajectories_applied = 0

    # -- clock --------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Sim time, s."""
        return self._k * self.h

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` s (> 0) of sim time in physics steps."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"step dt must be a positive finite number of seconds, got {dt!r}")
        self._t_requested += float(dt)
        n = int(math.floor(self._t_requested / self.h + 1e-6)) - self._k
        for _ in range(n):
            self._physics_step()

    @property
    def wind(self) -> np.ndarray | None:
        """The wind (3,) m/s now (None: still air, the default)."""
        if self.config.gust_std > 0:
            return self._wind_steady + self._gust
        return self._wind_steady if np.any(self._wind_steady) else None

    def _physics_step(self) -> None:
        t = self.t
        if self.config.gust_std > 0:
            # Ornstein-Uhlenbeck gusts, exact discretization: stationary std gust_std
            a = np.exp(-self.h / self.config.gust_tau)
            self._gust = a * self._gust + self.config.gust_std * np.sqrt(1 - a * a) * self._gust_rng.normal(size=3)
        while self._pending and self._pending[0][0] <= t + 1e-9:
            self.controller.set_trajectory(self._pending.pop(0)[1])
            self.trajectories_applied += 1
        cmd = self.controller.update(self.vehicle.state(t))
        p_prev = self.vehicle.p
        self.vehicle.step(cmd, self.h, self.wind)
        self._k += 1
        for ev in self.referee.update(self.t, p_prev, self.vehicle.p):
            self._events.append(ev)
            if ev.kind in TERMINAL and self._terminal is None:
                self._terminal = ev

    # -- inputs -------------------------------------------------------------------------
    def set_trajectory(self, trajectory, t_apply: float | None = None) -> None:
        """Track ``trajectory`` (UniformBSpline or anything with t0, t_end and
        __call__(t, nu)) from sim time ``t_apply`` s (None or past: from the next step).
        A later call for the same or an earlier t_apply supersedes the pending one."""
        if trajectory is not None:
            if not all(hasattr(trajectory, a) for a in ("t0", "t_end")) or not callable(trajectory):
                raise ValueError("trajectory must have t0, t_end and be callable as traj(t, nu)")
            t0, t1 = float(trajectory.t0), float(trajectory.t_end)
            if not (math.isfinite(t0) and math.isfinite(t1) and t1 > t0):
                raise ValueError(f"trajectory time span [{t0}, {t1}] must be finite and non-empty")
        if t_apply is not None and not math.isfinite(float(t_apply)):
            raise ValueError(f"t_apply must be finite or None, got {t_apply!r}")
        t_apply = self.t if t_apply is None else max(float(t_apply), self.t)
        self._pending = [(ta, tr) for ta, tr in self._pending if ta < t_apply]
        self._pending.append((t_apply, trajectory))

    # -- outputs ------------------------------------------------------------------------
    def state(self) -> VehicleState:
        return self.vehicle.state(self.t)

    def body_pose(self) -> Pose:
        return Pose(self.vehicle.p, self.vehicle.q)

    def camera_pose(self) -> Pose:
        """World pose of the depth camera (level on the cameras' mount)."""
        return camera_pose_from_body(self.body_pose(), self.config.camera_offset)

    def fpv_pose(self) -> Pose:
        """World pose of the FPV camera: on the same mount, pitched up by ``fpv_uptilt_deg``."""
        return camera_pose_from_body(self.body_pose(), self.config.camera_offset,
                                     math.radians(self.config.fpv_uptilt_deg))

    def depth_due(self) -> bool:
        return self._depth.due(self.t)

    def depth_frame(self) -> DepthFrame:
        """Render the depth camera now (the next one falls due one period later)."""
        frame = self.depth_camera.render(self.world, self.camera_pose(), self.t, self._depth_seq, rng=self.rng)
        self._depth_seq += 1
        self._depth.taken(self.t)
        return frame

    def fpv_due(self) -> bool:
        return self._fpv.due(self.t)

    def fpv_frame(self) -> FpvFrame:
        """Render the FPV camera now (the next one falls due one period later)."""
        frame = self.fpv_camera.render(self.world, self.fpv_pose(), self.t, self._fpv_seq)
        self._fpv_seq += 1
        self._fpv.taken(self.t)
        return frame

    def skip_fpv(self) -> None:
        """Mark the due FPV frame as taken without rendering it (nobody is watching)."""
        self._fpv.taken(self.t)

    def events(self) -> list[RefereeEvent]:
        """The referee events since the last call, oldest first."""
        out, self._events = self._events, []
        return out

    @property
    def done(self) -> bool:
        """Finished, timed out or out of bounds."""
        return self._terminal is not None

    @property
    def outcome(self) -> RefereeEvent | None:
        return self._terminal

    @property
    def mode(self) -> ControlMode:
        return self.controller.mode

    @property
    def next_sensor_time(self) -> float:
        """The earliest sim time a camera frame falls due."""
        return min(self._depth.next_time, self._fpv.next_time)
