"""ESC: throttle command to PWM duty, and commutation from the rotor angle.

Throttle map (a calibrated ESC, as BLHeli/AM32 after throttle-range calibration):
- throttle <= dead_band: the ESC is off, all six switches open (the rotor coasts, no brake);
- above it the duty follows a curve of CURVE_POINTS values at evenly spaced throttles from the
  dead band (curve[0], the start-up/idle duty real ESCs hold) to 1 (curve[-1], their duty limit),
  linearly interpolated. A linear map is the curve from min_duty to max_duty; a measured ESC
  gives its own (`sitl calibrate`, calibrate.py).
- optional ramp: the duty moves towards that target at most duty_slew_per_s (0 = no ramp).
Commutation uses the rotor's electrical angle (an ideal position sensor; a sensorless ESC's
zero-crossing detection is not modelled), advanced by timing_advance_rad.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

CURVE_POINTS = 11


def duty_curve(section) -> np.ndarray:
    """The CURVE_POINTS duties of a validated [esc] section (duty_curve, or min_duty..max_duty)."""
    curve = section.get("duty_curve")
    if curve:
        return np.array(curve, float)
    return np.linspace(section.get("min_duty", 0.0), section.get("max_duty", 1.0), CURVE_POINTS)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def throttle_to_duty(throttle, dead_band, curve):
    """Target duty (0 when off) and whether the ESC drives the motor."""
    if throttle <= dead_band:
        return 0.0, False
    x = (min(throttle, 1.0) - dead_band) / (1.0 - dead_band) * (curve.shape[0] - 1)
    k = min(int(x), curve.shape[0] - 2)
    return curve[k] + (x - k) * (curve[k + 1] - curve[k]), True


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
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


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def sector(theta_e, advance_rad):
    """Electrical sector 0..5 of the commutation table and the angle to its end (rad)."""
    pos = theta_e + advance_rad          # theta_e in [0, 2 pi), advance below 2 pi
    if pos >= 2.0 * math.pi:
        pos -= 2.0 * math.pi
    k = min(int(pos / (math.pi / 3.0)), 5)
    rest = (k + 1) * (math.pi / 3.0) - pos
    if rest < 1e-9:
        # on a boundary (the sub-step ended there): the next sector has begun
        k = (k + 1) % 6
        rest += math.pi / 3.0
    return k, rest


def duty_to_throttle(duty, dead_band, curve) -> np.ndarray:
    """Inverse of the throttle map (for trim). A duty below the curve's first value needs the lowest
    drive, just above the dead band; above its last value the map is extrapolated (throttle > 1:
    out of reach)."""
    d = np.asarray(duty, float)
    grid = np.linspace(0.0, 1.0, len(curve))
    frac = np.interp(d, curve, grid)
    top = d > curve[-1]
    if np.any(top):
        slope = (curve[-1] - curve[-2]) / (grid[-1] - grid[-2])
        frac = np.where(top, 1.0 + (d - curve[-1]) / slope, frac)
    t = dead_band + frac * (1.0 - dead_band)
    return np.maximum(t, np.nextafter(dead_band, 1.0))
