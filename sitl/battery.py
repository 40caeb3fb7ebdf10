"""Li-Po battery: coulomb-counted state of charge and a Thevenin R_S + (R_T || C_T) circuit.

Seed 1, section 3:
- eq. 38, U_SOC = U_p - (1/C) integral I dt: here the SOC itself, 0..1, with C the capacity in A s;
- eq. 39, U_AB = E(SOC) - I R_S - U_RC, E the open-circuit voltage: cells in series times the
  per-cell table E_cell(SOC) (linear interpolation, held at the ends);
- eq. 40/41, dU_RC/dt = I / C_T - U_RC / (R_T C_T), integrated here for a time-varying current:
  over each sub-step h the current is held and the ODE solved exactly,
  U_RC(h) = I R_T + (U_RC(0) - I R_T) exp(-h / (R_T C_T)). From U_RC(0) = 0 under a constant
  current this is eq. 42, and eq. 43 follows (tests/test_battery.py checks it).
Pack values from cell values: R x n_series / n_parallel, C_T x n_parallel / n_series.
Over-discharge is not clamped: the SOC goes below 0 (reported as such), E is held at its table end.

``battery_params`` layout (B_*), ``battery_state`` layout (S_*), ``table``: row 0 SOC grid,
row 1 per-cell open-circuit voltage (V).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# battery_params
B_CAPACITY_AS, B_SERIES, B_RS, B_RT, B_TAU, B_SIZE = 0, 1, 2, 3, 4, 5
# battery_state: SOC, U_RC (V), consumed charge (A s), energy delivered at the terminals (J),
# last current (A) and last terminal voltage (V)
S_SOC, S_URC, S_CHARGE, S_ENERGY, S_CURRENT, S_VOLTAGE, STATE_SIZE = 0, 1, 2, 3, 4, 5, 6


def build_battery(section) -> tuple[np.ndarray, np.ndarray, float]:
    """(battery_params, table, initial SOC) from a validated [battery] section."""
    ns, npar = section["cells_in_series"], section["cells_in_parallel"]
    p = np.zeros(B_SIZE)
    p[B_CAPACITY_AS] = section["capacity_mah"] * 3.6
    p[B_SERIES] = ns
    p[B_RS] = section["cell_series_resistance_ohm"] * ns / npar
    p[B_RT] = section["cell_transient_resistance_ohm"] * ns / npar
    c_t = section["cell_transient_capacitance_f"] * npar / ns
    p[B_TAU] = p[B_RT] * c_t
    table = np.array([section["cell_ocv_soc"], section["cell_ocv_v"]], float)
    return p, table, float(section["initial_soc"])


def ideal_source(voltage_v: float) -> tuple[np.ndarray, np.ndarray, float]:
    """A stiff supply (bench power supply): constant E, no resistance, unlimited capacity."""
    if not (math.isfinite(voltage_v) and voltage_v > 0.0):
        raise ValueError(f"supply voltage must be a positive number of volts, got {voltage_v!r}")
    p = np.zeros(B_SIZE)
    p[B_CAPACITY_AS] = 1e30
    p[B_SERIES] = 1.0
    return p, np.array([[0.0, 1.0], [voltage_v, voltage_v]]), 1.0


def initial_state(initial_soc: float) -> np.ndarray:
    s = np.zeros(STATE_SIZE)
    s[S_SOC] = initial_soc
    return s


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def open_circuit_voltage(soc, params, table):
    """E(SOC) of the pack (seed 1 eq. 39): n_series times the per-cell table value."""
    grid = table[0]
    m = grid.shape[0]
    if soc <= grid[0]:
        e = table[1, 0]
    elif soc >= grid[m - 1]:
        e = table[1, m - 1]
    else:
        k = 0
        while grid[k + 1] < soc:
            k += 1
        t = (soc - grid[k]) / (grid[k + 1] - grid[k])
        e = table[1, k] + t * (table[1, k + 1] - table[1, k])
    return params[B_SERIES] * e


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def terminal_voltage(state, current, params, table):
    """U_AB = E(SOC) - I R_S - U_RC (seed 1 eq. 39), floored at 0 (the bus cannot reverse)."""
    v = open_circuit_voltage(state[S_SOC], params, table) - current * params[B_RS] - state[S_URC]
    if v < 0.0:
        v = 0.0
    return v


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def step(state, current, voltage, h, params):
    """Advance by h under a constant current I (A, > 0 discharging) at terminal voltage U_AB.

    eq. 38 (coulomb counting) and eq. 41 solved exactly over h; the energy delivered at the
    terminals is accumulated for the energy balance.
    """
    state[S_SOC] -= current * h / params[B_CAPACITY_AS]
    state[S_CHARGE] += current * h
    state[S_ENERGY] += voltage * current * h
    u_inf = current * params[B_RT]
    if params[B_TAU] > 0.0:
        state[S_URC] = u_inf + (state[S_URC] - u_inf) * math.exp(-h / params[B_TAU])
    else:
        state[S_URC] = u_inf
    state[S_CURRENT] = current
    state[S_VOLTAGE] = voltage


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def current_for_power(power, state, params, table):
    """Current that delivers an electrical power P at the terminals: U_AB I = P with eq. 39.

    R_S I^2 - (E - U_RC) I + P = 0, the smaller root; beyond the maximum power point the battery
    delivers its maximum, (E - U_RC) / (2 R_S).
    """
    e = open_circuit_voltage(state[S_SOC], params, table) - state[S_URC]
    rs = params[B_RS]
    if rs <= 0.0:
        return power / e if e > 0.0 else 0.0
    disc = e * e - 4.0 * rs * power
    if disc < 0.0:
        return e / (2.0 * rs)
    return (e - math.sqrt(disc)) / (2.0 * rs)
