"""Propeller: thrust and shaft torque from the rotor speed, the axial inflow and the air density.

Two models, chosen by ``[propeller] model`` in the airframe file:

- ``table`` (seed 1, eq. 7-12): T = C_T rho n^2 D^4, M_S = C_M rho n^2 D^5 with C_M = C_P / (2 pi)
  (eq. 11), n = w / (2 pi) in rev/s, C_T and C_P interpolated (bilinearly) in the advance ratio
  J = V / (n D) (eq. 12) and in the rotor speed (the UIUC data show the Reynolds-number effect:
  static C_T of the APC 10x7 rises 14 % from 2300 to 6000 rpm). Outside the table the nearest
  value is held; a descending rotor (J < 0, towards the vortex-ring state, which is not modelled)
  uses the J = 0 column.
- ``lumped`` (seed 2, eq. 1.4-1.5): T = C_T w^2, M = C_M w^2, independent of inflow and density.

Seed 1 eq. 21 writes the yaw torque of an offset rotor as M_P = C_MP d rho n^2 D^4. Summing the
blade drag forces over a whole revolution (eq. 13-20 integrate over half of it) leaves only the
couple of the shaft torque, which does not depend on where the rotor sits; eq. 21 is therefore the
shaft torque M_S written with C_MP = C_M D / d, and that is how the frame uses it (see frame.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

TABLE, LUMPED = 0, 1
# layout of PropellerArrays.scalars
P_MODEL, P_DIAMETER, P_CT_LUMPED, P_CM_LUMPED, P_SIZE = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class PropellerArrays:
    """Flat arrays for the compiled kernel, built once from the airframe."""

    scalars: np.ndarray       # P_MODEL, P_DIAMETER, P_CT_LUMPED, P_CM_LUMPED
    speed_rpm: np.ndarray     # table rows
    advance_ratio: np.ndarray  # table columns
    ct: np.ndarray            # [rows, cols]
    cp: np.ndarray


def build_propeller(airframe) -> PropellerArrays:
    p = airframe.propeller
    scalars = np.zeros(P_SIZE)
    scalars[P_DIAMETER] = p["diameter_m"]
    if p["model"] == "table":
        scalars[P_MODEL] = TABLE
        return PropellerArrays(scalars, np.array(p["speed_rpm"], float), np.array(p["advance_ratio"], float),
                               np.array(p["thrust_coefficient"], float), np.array(p["power_coefficient"], float))
    scalars[P_MODEL] = LUMPED
    scalars[P_CT_LUMPED] = p["thrust_coefficient_n_s2"]
    scalars[P_CM_LUMPED] = p["torque_coefficient_n_m_s2"]
    empty = np.zeros(1)
    return PropellerArrays(scalars, empty, empty, np.zeros((1, 1)), np.zeros((1, 1)))


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _bracket(grid, x):
    """Index i and weight t with x ~ grid[i] (1 - t) + grid[i + 1] t, clamped to the grid."""
    n = grid.shape[0]
    if n == 1 or x <= grid[0]:
        return 0, 0.0
    if x >= grid[n - 1]:
        return n - 2, 1.0
    i = 0
    while grid[i + 1] < x:
        i += 1
    return i, (x - grid[i]) / (grid[i + 1] - grid[i])


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _bilinear(table, i, s, j, t):
    ni, nj = table.shape
    i1 = min(i + 1, ni - 1)
    j1 = min(j + 1, nj - 1)
    return ((1 - s) * ((1 - t) * table[i, j] + t * table[i, j1])
            + s * ((1 - t) * table[i1, j] + t * table[i1, j1]))


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def coefficients(rpm, advance_ratio, speed_rpm, adv_grid, ct, cp):
    """C_T and C_P at a rotor speed (rpm) and advance ratio (seed 1 Fig. 3)."""
    i, s = _bracket(speed_rpm, rpm)
    j, t = _bracket(adv_grid, advance_ratio)
    return _bilinear(ct, i, s, j, t), _bilinear(cp, i, s, j, t)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def thrust_torque(omega, v_axial, rho, scalars, speed_rpm, adv_grid, ct, cp):
    """Thrust T (N, along the thrust axis) and shaft torque M_S (N m, >= 0 opposing the spin).

    omega: rotor speed magnitude (rad/s); v_axial: air speed through the disc along the thrust
    axis, positive when the rotor moves the way it pushes (climb). Seed 1 eq. 7, 8, 11, 12 or
    seed 2 eq. 1.4, 1.5.
    """
    if scalars[P_MODEL] == LUMPED:
        w2 = omega * omega
        return scalars[P_CT_LUMPED] * w2, scalars[P_CM_LUMPED] * w2
    d = scalars[P_DIAMETER]
    n = omega / (2.0 * math.pi)
    if n <= 1e-6:
        return 0.0, 0.0
    adv = v_axial / (n * d)
    c_t, c_p = coefficients(n * 60.0, adv, speed_rpm, adv_grid, ct, cp)
    q = rho * n * n * d ** 4
    return c_t * q, c_p / (2.0 * math.pi) * q * d
