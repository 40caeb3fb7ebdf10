"""Tilt servo: a position loop with rate and angle limits, second order so that the tilt angle's
rate and acceleration exist (needed by seed 1 eq. 58-60).

gamma_ddot = 2 zeta w_n (r_d - gamma_dot), r_d = clip(w_n / (2 zeta) (clip(gamma_c) - gamma), +-rate):
without the limits this is gamma_ddot = w_n^2 (gamma_c - gamma) - 2 zeta w_n gamma_dot.
"""
from __future__ import annotations

import numpy as np
from numba import njit

# layout of one row of the servo parameter array
S_AXIS, S_MIN, S_MAX, S_RATE, S_WN, S_ZETA, S_INERTIA, S_SIZE = 0, 3, 4, 5, 6, 7, 8, 9


def build_servo_params(airframe) -> np.ndarray:
    rows = np.zeros((max(len(airframe.servos), 1), S_SIZE))
    for i, s in enumerate(airframe.servos):
        rows[i, S_AXIS:S_AXIS + 3] = s.axis
        rows[i, S_MIN], rows[i, S_MAX] = s.min_rad, s.max_rad
        rows[i, S_RATE], rows[i, S_WN], rows[i, S_ZETA] = s.rate_limit_rad_s, s.natural_frequency_rad_s, s.damping_ratio
        rows[i, S_INERTIA] = s.mount_inertia_kg_m2
    return rows


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def servo_acceleration(angle, rate, command, row):
    """Angular acceleration of the servo output (rad/s^2) for a commanded angle (rad)."""
    target = min(max(command, row[S_MIN]), row[S_MAX])
    wn, zeta = row[S_WN], row[S_ZETA]
    desired_rate = wn / (2.0 * zeta) * (target - angle)
    limit = row[S_RATE]
    desired_rate = min(max(desired_rate, -limit), limit)
    return 2.0 * zeta * wn * (desired_rate - rate)
