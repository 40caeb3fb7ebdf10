"""ESC: throttle command to PWM duty, and commutation from the rotor angle.

Throttle map (a calibrated ESC, as BLHeli/AM32 after throttle-range calibration):
- throttle <= dead_band: the ESC is off, all six switches open (the rotor coasts, no brake);
- above it the duty rises linearly from min_duty (just above the dead band) to max_duty (at 1):
  d = min_duty + (max_duty - min_duty) (throttle - dead_band) / (1 - dead_band).
  min_duty > 0 is the start-up/idle duty real ESCs hold; max_duty < 1 their duty limit.
- optional ramp: the duty moves towards that target at most duty_slew_per_s (0 = no ramp).
Commutation uses the rotor's electrical angle (an ideal position sensor; a sensorless ESC's
zero-crossing detection is not modelled), advanced by timing_advance_rad.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def throttle_to_duty(throttle, dead_band, min_duty, max_duty):
    """Target duty (0 when off) and whether the ESC drives the motor."""
    if throttle <= dead_band:
        return 0.0, False
    t = min(throttle, 1.0)
    return min_duty + (max_duty - min_duty) * (t - dead_band) / (1.0 - dead_band), True


@njit(cache=True)
def ramp(duty, target, slew_per_s, h):
    """Duty after h under the slew-rate limit (slew_per_s <= 0: no ramp)."""
    if slew_per_s <= 0.0:
        return target
    step = slew_per_s * h
    if target > duty + step:
        return duty + step
    if target < duty - step:
        return duty - step
    return target


@njit(cache=True)
def sector(theta_e, advance_rad):
    """Electrical sector 0..5 of the commutation table and the angle to its end (rad)."""
    pos = (theta_e + advance_rad) % (2.0 * math.pi)
    k = min(int(pos / (math.pi / 3.0)), 5)
    rest = (k + 1) * (math.pi / 3.0) - pos
    if rest < 1e-9:
        # on a boundary (the sub-step ended there): the next sector has begun
        k = (k + 1) % 6
        rest += math.pi / 3.0
    return k, rest


def duty_to_throttle(duty, dead_band, min_duty, max_duty) -> np.ndarray:
    """Inverse of the throttle map (for trim); a duty below min_duty needs the lowest drive."""
    d = np.clip(np.asarray(duty, float), min_duty, max_duty)
    t = dead_band + (d - min_duty) / (max_duty - min_duty) * (1.0 - dead_band)
    return np.maximum(t, np.nextafter(dead_band, 1.0))
