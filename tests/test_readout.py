"""sitl/readout.py: the monitoring's readout row holds, bit for bit, the values the truth log and the
monitoring stream computed from a Truth before (the expressions are written out here again), for
every shipped airframe at each of its fidelity levels, over a flight with random commands and winds."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.airframe import load_airframe, resolve_airframe_path, shipped_airframes
from sitl.battery import S_ENERGY
from sitl.bench import levels_of
from sitl import propulsion
from sitl.plant import Plant
from sitl.readout import (R_ACCEL, R_ALT, R_CURR, R_EULER_DEG, R_FORCE, R_GROUND, R_MAH, R_POS, R_QUAT, R_RATE,
                          R_RHO, R_ROTORS, R_SOC, R_VEL, R_VOLT, R_WIND, Readout)
from sitl.rotations import euler_from_quaternion
from sitl.truth_log import csv_columns
from sitl.types import ActuatorCommands

CASES = [(path.stem, level) for path in shipped_airframes()
         for level in levels_of(load_airframe(path)) if level != "mechanical"]


def expected_row(plant, truth) -> dict[int, float]:
    """Each value of the row from the Truth and the plant, with the expressions of truth_log and monitor."""
    lay = Readout(plant).layout
    roll, pitch, yaw = euler_from_quaternion(truth.quaternion_wxyz)
    v = {}
    for base, values in ((R_POS, truth.position_ned_m), (R_VEL, truth.velocity_ned_m_s),
                         (R_QUAT, truth.quaternion_wxyz), (R_EULER_DEG, [math.degrees(a) for a in (roll, pitch, yaw)]),
                         (R_RATE, truth.angular_velocity_frd_rad_s), (R_ACCEL, truth.acceleration_ned_m_s2),
                         (R_FORCE, truth.specific_force_frd_m_s2), (R_WIND, truth.wind_ned_m_s),
                         (lay.euler_rad, [roll, pitch, yaw]),
                         (lay.esc_rpm, truth.rotor_speed_rad_s * 60.0 / (2.0 * math.pi)),
                         (lay.servo_rad, truth.servo_angle_rad),
                         (R_ROTORS + plant.n_rotors * lay.per_rotor, np.degrees(truth.servo_angle_rad))):
        v.update({base + k: float(x) for k, x in enumerate(values)})
    v.update({R_RHO: truth.air_density_kg_m3, R_ALT: truth.altitude_amsl_m, R_GROUND: float(truth.on_ground),
              R_VOLT: truth.battery_voltage_v, R_CURR: truth.battery_current_a, R_SOC: truth.battery_soc,
              R_MAH: truth.battery_consumed_mah, lay.energy_j: float(plant.battery_state[S_ENERGY])})
    rpm = truth.rotor_speed_rad_s * (60.0 / (2.0 * math.pi))
    for i in range(plant.n_rotors):
        at = R_ROTORS + i * lay.per_rotor
        v.update({at: rpm[i], at + 1: plant.thrusts_n[i], at + 2: truth.motor_current_a[i]})
        for k in range(lay.per_rotor - 3):
            v[at + 3 + k] = plant.drive_state[i, propulsion.IA + k]
    return v


@pytest.mark.parametrize("name, fidelity", CASES)
def test_the_readout_holds_the_doubles_of_the_truth_expressions(name, fidelity):
    airframe = load_airframe(resolve_airframe_path(name))
    plant = Plant(airframe, fidelity, home_altitude_m=300.0)
    readout = Readout(plant)
    lay = readout.layout
    assert lay.n_csv == len(csv_columns(airframe, fidelity)) - 1 and lay.size == lay.energy_j + 1
    rng = np.random.default_rng(11)
    for step in range(300):
        row = readout.take()
        want = expected_row(plant, plant.truth())
        assert sorted(want) == list(range(lay.size)), "every value of the row is checked once"
        for k, value in want.items():
            assert row[k] == value or (math.isnan(value) and math.isnan(row[k])), (step, k, row[k], value)
        if step % 100 == 0:
            plant.set_wind(rng.normal(0.0, 3.0, 3))
        plant.step(ActuatorCommands(np.clip(0.8 + 0.1 * rng.normal(size=plant.n_rotors), 0, 1),
                                    0.2 * rng.normal(size=plant.n_servos)), 4000)
    assert row[R_GROUND] == 0.0 and row[R_POS + 2] < -0.3                 # it left the ground
