"""Propulsion: ESC, motor and battery advanced over one mechanical step (fidelity levels).

The rigid body sees each rotor only through its speed. Over one mechanical step of length dt the
plant first calls :func:`advance_propulsion`, which integrates the drive chain with its own
sub-steps and leaves the new rotor speeds in ``drive_state[:, 0]``; it returns the mean rotor
acceleration over the step, which the rigid-body integrator uses (rotor speed linear in time
within the step) for the momentum-change torque.

Levels (``LEVELS``):
- ``mechanical``: ideal rotors, the command *is* the rotor speed (trim, linearisation, tests).
- ``first_order``: seed 2 eq. 1.17, w = (C_R sigma + w_b) / (T_m s + 1), integrated exactly.

The aerodynamic load enters as ``load_coef``: shaft torque M_S = load_coef * w^2, with the
advance ratio and air density frozen over the step.

Arrays shared with the kernel:
- drive_state[n_rotors, DRIVE_STATE_SIZE]: column 0 is the rotor speed (rad/s, >= 0).
- battery_state[BATTERY_STATE_SIZE]
- out[2 n_rotors + 4]: out[:n] mean rotor acceleration (rad/s^2); out[n] battery terminal voltage
  (V); out[n + 1] battery current (A); out[n + 2] SOC; out[n + 3] consumed charge (mAh);
  out[n + 4 : 2 n + 4] DC current drawn by each ESC (A).

The battery and the electrical levels (averaged, switching) are added by the electrical plant; until
then the battery outputs are NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

LEVELS = {"mechanical": 0, "first_order": 1, "averaged": 2, "switching": 3}
MECHANICAL, FIRST_ORDER = 0, 1
DRIVE_STATE_SIZE = 1
BATTERY_STATE_SIZE = 1
FO_SLOPE, FO_OFFSET, FO_TAU, DRIVE_PARAM_SIZE = 0, 1, 2, 3


@dataclass(frozen=True)
class PropulsionModel:
    """The drive chain of one airframe at one fidelity level, as arrays for the kernel."""

    level: int
    drive_params: np.ndarray
    battery_params: np.ndarray
    table: np.ndarray
    n_rotors: int


def build_propulsion(airframe, fidelity: str | None = None) -> PropulsionModel:
    """Pack the airframe's propulsion data for a level (the airframe's own when fidelity is None)."""
    name = fidelity or airframe.fidelity
    if name not in LEVELS:
        raise ValueError(f"unknown fidelity {name!r}; expected one of {sorted(LEVELS)}")
    pro = airframe.section("propulsion")
    n = len(airframe.rotors)
    params = np.zeros((n, DRIVE_PARAM_SIZE))
    if name == "first_order":
        missing = [k for k in ("throttle_to_speed_slope_rad_s", "throttle_to_speed_offset_rad_s", "time_constant_s")
                   if pro.get(k) is None]
        if missing:
            raise ValueError(f"{airframe.path}: fidelity 'first_order' needs propulsion.{', propulsion.'.join(missing)}")
        params[:, FO_SLOPE] = pro["throttle_to_speed_slope_rad_s"]
        params[:, FO_OFFSET] = pro["throttle_to_speed_offset_rad_s"]
        params[:, FO_TAU] = pro["time_constant_s"]
    return PropulsionModel(LEVELS[name], params, np.zeros(1), np.zeros((1, 1)), n)


def initial_drive_state(model: PropulsionModel) -> np.ndarray:
    return np.zeros((model.n_rotors, DRIVE_STATE_SIZE))


def initial_battery_state(model: PropulsionModel) -> np.ndarray:
    return np.zeros(BATTERY_STATE_SIZE)


def battery_readout(model: PropulsionModel, battery_state: np.ndarray) -> np.ndarray:
    """(terminal voltage V, current A, SOC, consumed mAh) at rest, before the first step."""
    return np.array([np.nan, 0.0, np.nan, 0.0])


def steady_throttle(model: PropulsionModel, airframe, rotor_speed_rad_s, shaft_torque_nm) -> np.ndarray:
    """Throttle that holds each rotor at the given speed in steady state (inverse of eq. 1.17)."""
    w = np.asarray(rotor_speed_rad_s, float)
    if model.level == MECHANICAL:
        return w.copy()
    return (w - model.drive_params[:, FO_OFFSET]) / model.drive_params[:, FO_SLOPE]


@njit(cache=True)
def advance_propulsion(level, drive_state, battery_state, command, load_coef, dt, drive_params, battery_params,
                       table, out):
    """Advance the drive chain by dt; see the module docstring for the array layout."""
    n = drive_state.shape[0]
    for i in range(n):
        w0 = drive_state[i, 0]
        if level == MECHANICAL:
            w1 = command[i]
            out[i] = 0.0
        else:
            # seed 2 eq. 1.17; the steady speed cannot be negative (w_b < 0 at low throttle)
            target = drive_params[i, FO_SLOPE] * command[i] + drive_params[i, FO_OFFSET]
            if target < 0.0:
                target = 0.0
            w1 = target + (w0 - target) * np.exp(-dt / drive_params[i, FO_TAU])
            out[i] = (w1 - w0) / dt
        drive_state[i, 0] = w1
