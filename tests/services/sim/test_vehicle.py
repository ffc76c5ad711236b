import math

import numpy as np
import pytest

from common.geometry import quat_rotate, quat_to_rot
from services.sim.vehicle import GRAVITY, Quadrotor, VehicleCommand, VehicleParams


def run(vehicle, cmd, seconds, h=1 / 200):
    for _ in range(int(round(seconds / h))):
        vehicle.step(cmd, h)


def test_hover_thrust_keeps_the_vehicle_still():
    prm = VehicleParams()
    quad = Quadrotor(prm, [1.0, 2.0, 1.5], yaw0=0.7)
    run(quad, VehicleCommand(prm.hover_thrust), 5.0)
    assert np.allclose(quad.p, [1.0, 2.0, 1.5], atol=1e-9)
    assert np.allclose(quad.v, 0, atol=1e-9)


def test_idle_thrust_falls_with_gravity_and_drag():
    prm = VehicleParams(drag=1e-9)
    quad = Quadrotor(prm, [0.0, 0.0, 100.0])
    run(quad, VehicleCommand(0.0), 0.5)  # clipped to min_thrust; the lag decays the hover thrust
    run(quad, VehicleCommand(0.0), 1.0)
    assert quad.a[2] == pytest.approx(prm.min_thrust / prm.mass - GRAVITY, abs=1e-3)


def test_thrust_follows_its_command_with_a_first_order_lag():
    prm = VehicleParams()
    quad = Quadrotor(prm, [0.0, 0.0, 10.0])
    target = 2 * prm.hover_thrust
    run(quad, VehicleCommand(target), prm.thrust_tau, h=prm.thrust_tau / 100)
    expected = target + (prm.hover_thrust - target) * math.exp(-1)
    assert quad.thrust == pytest.approx(expected, rel=1e-9)
    run(quad, VehicleCommand(1e6), 1.0)
    assert quad.thrust == pytest.approx(prm.max_thrust)


def test_body_rates_follow_the_command_and_are_limited():
    prm = VehicleParams()
    quad = Quadrotor(prm, [0.0, 0.0, 10.0])
    run(quad, VehicleCommand(prm.hover_thrust, np.array([1.0, -0.5, 0.3])), 0.5, h=1 / 1000)
    assert np.allclose(quad.w, [1.0, -0.5, 0.3], atol=1e-3)
    run(quad, VehicleCommand(prm.hover_thrust, np.array([100.0, 0.0, -100.0])), 1.0, h=1 / 1000)
    assert quad.w[0] == pytest.approx(prm.max_body_rate, rel=1e-3)
    assert quad.w[2] == pytest.approx(-prm.max_yaw_rate, rel=1e-3)


def test_attitude_integrates_body_rates():
    prm = VehicleParams()
    quad = Quadrotor(prm, [0.0, 0.0, 10.0])
    quad.w = np.array([0.0, 0.0, 1.0])
    run(quad, VehicleCommand(prm.hover_thrust, np.array([0.0, 0.0, 1.0])), 1.0, h=1 / 1000)
    heading = quat_rotate(quad.q, [1.0, 0.0, 0.0])
    assert np.allclose(heading, [math.cos(1.0), math.sin(1.0), 0.0], atol=1e-3)
    R = quat_to_rot(quad.q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_torque_limit_makes_inertia_matter():
    light = Quadrotor(VehicleParams(inertia=(0.005, 0.005, 0.009)), [0, 0, 10])
    heavy = Quadrotor(VehicleParams(inertia=(0.05, 0.05, 0.09)), [0, 0, 10])
    cmd = VehicleCommand(VehicleParams().hover_thrust, np.array([5.0, 0.0, 0.0]))
    for quad in (light, heavy):
        run(quad, cmd, 0.05, h=1 / 1000)
    assert light.w[0] > heavy.w[0] > 0


def test_linear_drag_sets_terminal_speed():
    prm = VehicleParams(drag=0.5)
    quad = Quadrotor(prm, [0.0, 0.0, 1000.0])
    run(quad, VehicleCommand(prm.min_thrust), 30.0)
    terminal = (prm.mass * GRAVITY - prm.min_thrust) / prm.drag
    assert -quad.v[2] == pytest.approx(terminal, rel=1e-3)


def test_overrides_from_the_scenario_table():
    prm = VehicleParams.from_overrides({"mass": 1.5, "max_body_rate": 4.0, "radius": 0.3})
    assert (prm.mass, prm.max_body_rate, prm.radius) == (1.5, 4.0, 0.3)
    with pytest.raises(ValueError, match="unknown vehicle parameter"):
        VehicleParams.from_overrides({"wings": 2})
    with pytest.raises(ValueError, match="mass"):
        VehicleParams(mass=-1.0)
    with pytest.raises(ValueError, match="cannot lift"):
        VehicleParams(mass=5.0, max_thrust=20.0)
