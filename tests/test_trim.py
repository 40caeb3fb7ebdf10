"""Hover trim: an equilibrium to 1e-9 that the open-loop plant holds for 1 s (seed 1's stability use)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.airframe import load_airframe, shipped_airframes
from sitl.plant import KernelParams, Plant, evaluate_derivatives
from sitl.rotations import euler_from_quaternion
from sitl.trim import find_hover
from sitl.types import ActuatorCommands

AIRFRAMES = [p.stem for p in shipped_airframes()]


@pytest.fixture(scope="module", params=AIRFRAMES)
def trimmed(request):
    a = load_airframe(next(p for p in shipped_airframes() if p.stem == request.param))
    return a, find_hover(a)


def test_every_state_derivative_vanishes_at_the_trim_point(trimmed):
    a, trim = trimmed
    dx, _, _ = evaluate_derivatives(KernelParams.from_airframe(a), trim.state, trim.rotor_speeds_rad_s,
                                    trim.servo_angles_rad)
    assert np.max(np.abs(dx)) < 1e-9


def test_the_vehicle_stays_at_the_trim_point_for_one_second(trimmed):
    a, trim = trimmed
    plant = Plant(a, "mechanical")
    plant.reset(trim.state)
    cmd = ActuatorCommands(trim.throttles, trim.servo_angles_rad.copy(), trim.rotor_speeds_rad_s.copy())
    start = plant.truth()
    for _ in range(250):
        plant.step(cmd, 4000)
    end = plant.truth()
    assert np.linalg.norm(end.position_ned_m - start.position_ned_m) < 1e-3
    drift = np.subtract(euler_from_quaternion(end.quaternion_wxyz), euler_from_quaternion(start.quaternion_wxyz))
    assert np.max(np.abs(np.degrees(drift))) < 0.01


def test_untilted_rotors_carry_the_weight(trimmed):
    a, trim = trimmed
    if a.servos:
        pytest.skip("a tilted rotor's thrust is not vertical; the derivatives test covers it")
    vertical = trim.thrusts_n.sum() * math.cos(trim.roll_rad) * math.cos(trim.pitch_rad)
    assert vertical == pytest.approx(a.mass_kg * 9.80665, rel=1e-9)


def test_tricopter_trim_tilt_cancels_the_net_rotor_torque():
    a = load_airframe(next(p for p in shipped_airframes() if p.stem == "tricopter"))
    trim = find_hover(a)
    gamma = trim.servo_angles_rad[0]
    q = trim.shaft_torques_nm
    net_reaction = q[1] - q[0] - q[2] * math.cos(gamma)      # rotors 1, 3 cw; 2 ccw
    tilt_moment = trim.thrusts_n[2] * 0.30 * math.sin(gamma)    # eq. 54, z
    assert abs(gamma) > math.radians(1.0)
    assert np.sign(tilt_moment) == -np.sign(net_reaction)
    assert tilt_moment + net_reaction == pytest.approx(0.0, abs=1e-9)
    # the sideways tail thrust (eq. 53) is held by a bank towards it
    assert trim.roll_rad * gamma > 0
    assert trim.unstable_modes >= 0 and len(trim.eigenvalues) == 12 + 2
