"""Plant-side faults change the physics the way the broken part would."""
from __future__ import annotations

import numpy as np
import pytest

from sitl.plant import Plant
from sitl.rotations import euler_from_quaternion
from sitl.trim import find_hover
from sitl.types import ActuatorCommands

from conftest import airframe_variant


def hovering(name):
    a = airframe_variant(name)
    trim = find_hover(a)
    plant = Plant(a)
    plant.reset(trim.state)
    plant.drive_state[:, 0] = trim.rotor_speeds_rad_s
    return plant, ActuatorCommands(trim.throttles.copy(), trim.servo_angles_rad.copy())


def run(plant, cmd, seconds):
    for _ in range(int(seconds / 0.004)):
        plant.step(cmd, 4000)
    return plant.truth()


def test_failed_motor_spins_down_and_the_quad_rolls_away():
    plant, cmd = hovering("quad_x")
    plant.faults.motor_failed[0] = True        # front-left
    plant.update_faults()
    t = run(plant, cmd, 0.2)
    assert t.rotor_speed_rad_s[0] < 0.01 * t.rotor_speed_rad_s[1]
    roll, pitch, _ = euler_from_quaternion(t.quaternion_wxyz)
    assert roll < -0.1 and pitch < -0.05       # the front-left corner drops: left wing down, nose down


def test_damaged_propeller_loses_its_share_of_thrust():
    plant, cmd = hovering("hexa_x")
    base = run(plant, cmd, 0.02).rotor_speed_rad_s
    plant.faults.propeller_thrust_scale[2] = 0.7
    plant.update_faults()
    plant.step(cmd, 4000)
    assert plant.thrusts_n[2] == pytest.approx(0.7 * plant.thrusts_n[1], rel=1e-3)
    assert np.allclose(plant.truth().rotor_speed_rad_s, base, rtol=1e-3)


def test_motor_efficiency_scales_the_command():
    plant, cmd = hovering("quad_x")
    plant.faults.motor_efficiency[:] = 0.5
    plant.update_faults()
    t = run(plant, cmd, 1.0)
    pro = plant.airframe.section("propulsion")
    expected = pro["throttle_to_speed_slope_rad_s"] * 0.5 * cmd.rotor_throttle[0] + pro["throttle_to_speed_offset_rad_s"]
    assert t.rotor_speed_rad_s[0] == pytest.approx(expected, rel=1e-3)
    assert t.velocity_ned_m_s[2] > 1.0          # falling


def test_jammed_tail_servo_holds_its_angle():
    plant, cmd = hovering("tricopter")
    plant.faults.servo_jam_rad[0] = 0.3
    plant.update_faults()
    cmd.servo_angle_rad[:] = -0.5
    t = run(plant, cmd, 0.5)
    assert t.servo_angle_rad[0] == pytest.approx(0.3, abs=1e-3)


def test_slowed_servo_moves_at_the_scaled_rate():
    plant, cmd = hovering("tricopter")
    plant.faults.servo_rate_scale[0] = 0.1
    plant.update_faults()
    start = plant.truth().servo_angle_rad[0]
    cmd.servo_angle_rad[:] = 0.5
    t = run(plant, cmd, 0.2)
    rate = plant.airframe.servos[0].rate_limit_rad_s * 0.1
    assert t.servo_angle_rad[0] - start == pytest.approx(rate * 0.2, rel=0.1)


def test_fault_values_are_range_checked():
    plant, _ = hovering("quad_x")
    plant.faults.propeller_thrust_scale[0] = 1.5
    with pytest.raises(ValueError, match="propeller_thrust_scale"):
        plant.update_faults()
