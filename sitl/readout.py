"""The monitoring's readout of the plant after a step: one compiled call fills one flat row with what
the truth log and the monitoring stream read, the truth.csv values first, in its column order.

    readout = Readout(plant)
    values = readout.take()          # a list of floats: readout.layout says where each value is
    truth_log.record(plant.time_us, values); monitor.publish(plant.time_us, values)

A monitoring call built a Truth (Plant.truth) and then took it apart again value by value with
numpy; on the daemon's critical path beside a busy autopilot each of those numpy calls ran from cold
caches, and the Python of a monitoring call cost about three times what it costs in a loop
(docs/performance.md). Every value is the double that the expressions it replaces gave: the Truth's
own (plant.fill_truth), the Euler angles of rotations.euler_from_quaternion, the degrees of
math.degrees / np.degrees, the rpm of truth.csv (w * (60 / 2 pi)) and that of ESC_STATUS
(w * 60 / (2 pi)) each as before (tests/test_readout.py).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from . import propulsion
from .battery import S_ENERGY
from .kernel import unpack
from .plant import (T_ACCEL, T_ALT, T_CURR, T_FORCE, T_GROUND, T_MAH, T_RHO, T_ROTORS, T_SOC, T_VOLT, T_WIND,
                    fill_truth)
from .rigid_body import POS, QUAT, RATE, RIGID_STATE_SIZE, VEL

# the row's head: the truth.csv columns after time_s (truth_log.csv_columns), in their order
R_POS, R_VEL, R_QUAT, R_EULER_DEG, R_RATE, R_ACCEL, R_FORCE = 0, 3, 6, 10, 13, 16, 19
R_RHO, R_ALT, R_WIND, R_GROUND, R_VOLT, R_CURR, R_SOC, R_MAH, R_ROTORS = 22, 23, 24, 27, 28, 29, 30, 31, 32
CURRENT_COLUMNS = {"switching": 3, "averaged": 1}     # per rotor after rpm, thrust, DC current (else 0)


class ReadoutLayout(NamedTuple):
    """Where the values are in a row (the R_* offsets above hold for the head)."""

    n_rotors: int
    n_servos: int
    per_rotor: int          # columns per rotor in the head: rpm, thrust, DC current, phase or line currents
    n_csv: int              # row[:n_csv]: the truth.csv values after time_s
    euler_rad: int          # roll, pitch, yaw in rad
    esc_rpm: int            # per rotor: speed * 60 / (2 pi), as ESC_STATUS rounds it
    servo_rad: int          # per servo: its angle in rad
    energy_j: int           # energy drawn from the battery
    size: int               # the values; then the Truth array fill_truth writes (scratch)


def readout_layout(n_rotors: int, n_servos: int, fidelity: str) -> ReadoutLayout:
    per_rotor = 3 + CURRENT_COLUMNS.get(fidelity, 0)
    n_csv = R_ROTORS + n_rotors * per_rotor + n_servos
    return ReadoutLayout(n_rotors, n_servos, per_rotor, n_csv, n_csv, n_csv + 3, n_csv + 3 + n_rotors,
                         n_csv + 3 + n_rotors + n_servos, n_csv + 4 + n_rotors + n_servos)


@njit(cache=True, _nrt=False, error_model="numpy")
def fill_readout(buffer, layout, wind_ned, home_alt, at_start, per_rotor, row):
    """The row (module docstring; readout_layout's offsets, from per_rotor and the plant's rotor and
    servo counts) from the plant's buffer after a step; what follows the values is the scratch that
    fill_truth writes the Truth's array into."""
    state, out = unpack(buffer, layout)[:2]
    n, m = state.drive.shape[0], (state.x.shape[0] - RIGID_STATE_SIZE) // 2
    n_csv = R_ROTORS + n * per_rotor + m
    euler_rad, esc_rpm, servo_rad, energy = n_csv, n_csv + 3, n_csv + 3 + n, n_csv + 3 + n + m
    t = row[energy + 1:]
    fill_truth(buffer, layout, wind_ned, home_alt, at_start, t)
    for i in range(3):
        row[R_POS + i] = t[POS + i]
        row[R_VEL + i] = t[VEL + i]
        row[R_RATE + i] = t[RATE + i]
        row[R_ACCEL + i] = t[T_ACCEL + i]
        row[R_FORCE + i] = t[T_FORCE + i]
        row[R_WIND + i] = t[T_WIND + i]
    for i in range(4):
        row[R_QUAT + i] = t[QUAT + i]
    w, x, y, z = t[QUAT], t[QUAT + 1], t[QUAT + 2], t[QUAT + 3]      # rotations.euler_from_quaternion
    roll = math.atan2(2 * (y * z + w * x), w * w - x * x - y * y + z * z)
    pitch = math.asin(max(-1.0, min(1.0, -2 * (x * z - w * y))))
    yaw = math.atan2(2 * (x * y + w * z), w * w + x * x - y * y - z * z)
    row[euler_rad], row[euler_rad + 1], row[euler_rad + 2] = roll, pitch, yaw
    row[R_EULER_DEG] = math.degrees(roll)
    row[R_EULER_DEG + 1] = math.degrees(pitch)
    row[R_EULER_DEG + 2] = math.degrees(yaw)
    row[R_RHO], row[R_ALT], row[R_GROUND] = t[T_RHO], t[T_ALT], t[T_GROUND]
    row[R_VOLT], row[R_CURR], row[R_SOC], row[R_MAH] = t[T_VOLT], t[T_CURR], t[T_SOC], t[T_MAH]
    for i in range(n):
        speed = t[T_ROTORS + i]
        at = R_ROTORS + i * per_rotor
        row[at] = speed * (60.0 / (2.0 * math.pi))
        row[at + 1] = out.thrusts[i]
        row[at + 2] = t[T_ROTORS + n + i]
        for k in range(per_rotor - 3):
            row[at + 3 + k] = state.drive[i, propulsion.IA + k]
        row[esc_rpm + i] = speed * 60.0 / (2.0 * math.pi)
    for k in range(m):
        angle = t[T_ROTORS + 2 * n + k]
        row[R_ROTORS + n * per_rotor + k] = math.degrees(angle)
        row[servo_rad + k] = angle
    row[energy] = state.battery[S_ENERGY]


class Readout:
    """One plant's readout row, preallocated (module docstring)."""

    def __init__(self, plant):
        self.plant = plant
        self.layout = readout_layout(plant.n_rotors, plant.n_servos, plant.fidelity)
        self._row = np.zeros(self.layout.size + T_ROTORS + 2 * plant.n_rotors + plant.n_servos)

    def take(self) -> list[float]:
        """The row of the plant's state now, as Python floats."""
        return self.take_snapshot(self.plant._buffer, self.plant.time_us)

    def take_snapshot(self, buffer, time_us: int) -> list[float]:
        """The row of a copy of the plant's buffer after the step that ended at time_us (sitl.snapshots;
        the wind is the plant's now, which a snapshot ring holds steady)."""
        p, lay = self.plant, self.layout
        fill_readout(buffer, p._layout, p.wind_ned, p.home_altitude_m, time_us == 0, lay.per_rotor, self._row)
        return self._row[:lay.size].tolist()
