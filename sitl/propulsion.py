"""Propulsion: ESC, motor and battery advanced over one mechanical step, at four fidelity levels.

The rigid body sees each rotor only through its speed. Over one mechanical step of length dt the
plant calls :func:`advance_propulsion`, which integrates the drive chain with its own sub-steps and
leaves the new rotor speeds in ``drive_state[:, 0]``; it returns the mean rotor acceleration over
the step (the rigid body takes the rotor speed linear in time within the step).

Levels (``LEVELS``), all sharing the propeller load and the battery (battery.py):
- ``mechanical``: ideal rotors, the command *is* the rotor speed (trim, linearisation, tests).
- ``first_order``: seed 2 eq. 1.17, w = (C_R sigma + w_b) / (T_m s + 1), integrated exactly; the
  battery supplies P = M_S w / eta (the shaft power over a constant drive efficiency eta), solved
  with eq. 39 for the current. The power that spins the rotor up is left out: eq. 1.17 imposes speed
  steps no real drive could power (a 0-to-1 throttle step of a 10-inch rotor with T_m = 20 ms asks
  several kW). The speed does not depend on the bus voltage: no sag at this level.
- ``averaged``: the motor averaged over a commutation interval (``sector_average``): the periodic
  state of the 120-degree drive over two sectors, each a commutation (outgoing current decaying
  through a diode, solved per phase with R and the outgoing back-EMF ramp) followed by the line
  2 L_ph di/dt = d V_dd - 2 k_e w - 2 R_ph i. Sector means give M_e = 2 k_e i_T, the copper loss and
  i_dc from the power balance. The windings' L/R is taken as settled within a sub-step; the bus
  voltage is set linearly implicitly (the sub-step may be longer than L/R). Agrees with
  ``switching`` within 1e-4 rpm, 0.3 % current in steady state; a plain DC equivalent that
  ignored the commutation would be 4-7 % fast at full throttle.
- ``switching``: three phase currents, the rotor's electrical angle, the commutation table and
  the diodes of the open leg resolved (bldc_motor.py, inverter.py, esc.py). Sub-steps end exactly
  at every commutation, diode turn-off and (timing advance, desync) back-EMF corner; between them
  the back-EMFs are linear in time and the exact exponential-plus-ramp solution runs to the next
  event (``electrical_substep_s`` only caps them). The bus voltage is held over ``BUS_INTERVAL_S``. PWM is averaged over its period; its ripple
  current enters as a loss drawn from the bus (bldc_motor.pwm_ripple_loss, also at ``averaged``).

Drive faults (set_drive_fault; columns OPEN_PHASE, DESYNC of drive_params): one open phase
(switching: the leg cut; averaged: open_phase_average) and ESC desync (switching: the ESC
commutates from a wrong angle estimate at a wrong rate; averaged: the slip-averaged equivalent in
_averaged_drive; first_order: no drive torque). Derivations and figures: docs/electrical.md section 8.

The aerodynamic load enters as ``load_coef``: shaft torque M_S = load_coef * w^2, frozen over dt.

Arrays shared with the kernel:
- drive_state[n_rotors, DRIVE_STATE_SIZE]: column W the rotor speed (rad/s, >= 0), then the phase
  currents (A; the averaged level keeps its mean torque current in IA and its periodic sector
  state, the line current before the high-side and before the low-side commutation, in IC and
  IB), electrical angle, ESC duty, and energy meters (J): copper loss (with the PWM ripple loss),
  friction, shaft (aerodynamic) work, energy drawn by the ESC, of which its own quiescent draw
  (E_ESC); then the ESC's sync state (SYNC_LOST 0/1, its angle estimate EST_THETA
  and commutation rate EST_RATE while desynchronised).
- battery_state[BATTERY_STATE_SIZE]: see battery.py.
- out[2 n_rotors + 4]: out[:n] mean rotor acceleration (rad/s^2); out[n] battery terminal voltage
  (V); out[n + 1] battery current (A); out[n + 2] SOC; out[n + 3] consumed charge (mAh);
  out[n + 4 : 2 n + 4] mean DC current drawn by each ESC over the step (A).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from . import battery
from .battery import S_CHARGE, S_CURRENT, S_SOC, S_URC, S_VOLTAGE
from .bldc_motor import (back_emf_shapes, exponential_current, mean_current, pwm_ripple_loss, ripple_coefficient,
                         shaft_speed_step, square_integral, torque)
from .esc import CURVE_POINTS, duty_curve, duty_to_throttle, ramp, sector, throttle_to_duty
from .inverter import ALL_KNOWN, NO_PATH, commutation, dc_current, leg_voltages

LEVELS = {"mechanical": 0, "first_order": 1, "averaged": 2, "switching": 3}
MECHANICAL, FIRST_ORDER, AVERAGED, SWITCHING = 0, 1, 2, 3

# drive_params columns (one row per rotor)
(FO_SLOPE, FO_OFFSET, FO_TAU, FO_EFF, R_PH, L_PH, KE, POLE_PAIRS, DAMPING, FRICTION, INERTIA, DEAD_BAND,
 SLEW, ADVANCE, H_SWITCH, H_AVG, QUIESCENT, OPEN_PHASE, DESYNC, RIPPLE, CURVE) = range(21)
DRIVE_PARAM_SIZE = CURVE + CURVE_POINTS   # CURVE ...: the ESC's duty curve (esc.py)
# drive_state columns
(W, IA, IB, IC, THETA, DUTY, E_COPPER, E_FRICTION, E_SHAFT, E_DC, E_ESC, SYNC_LOST, EST_THETA, EST_RATE,
 DRIVE_STATE_SIZE) = range(15)
BATTERY_STATE_SIZE = battery.STATE_SIZE
# switching: the bus voltage is held over intervals of at most this (s)
BUS_INTERVAL_S = 1.0e-3
# drive faults (columns OPEN_PHASE, DESYNC): what each level does is in docs/electrical.md section 8
OPEN_PHASE_LEVELS = (AVERAGED, SWITCHING)
DESYNC_LEVELS = (FIRST_ORDER, AVERAGED, SWITCHING)
# ESC desync: a false zero crossing seen half-way to the true one (a demagnetisation spike or noise
# on the floating phase). The ESC commutates half a sector (30 electrical degrees) early and
# measures half the sector time, so it commutates twice as fast from then on; finding no true zero
# crossing in its window it keeps that timing (here: until the fault is cleared). A synchronous
# motor cannot follow a field at twice its speed: the field slips past the rotor.
DESYNC_LEAD_RAD = math.pi / 6.0
DESYNC_RATE_FACTOR = 2.0
# averaged: sector_average carries its low-side sector over to a new start to first order while the
# shift is at most this fraction of the current (the error goes with its square); beyond, it recomputes
CARRY_OVER = 0.02


class DriveChain(NamedTuple):
    """What the compiled propulsion reads of a PropulsionModel (advance_<level>; kernel.py)."""

    drive_params: np.ndarray     # [n_rotors, DRIVE_PARAM_SIZE]
    battery_params: np.ndarray   # battery.py B_* layout
    table: np.ndarray            # battery open-circuit voltage table


@dataclass(frozen=True)
class PropulsionModel:
    """The drive chain of one airframe at one fidelity level, as arrays for the kernel."""

    level: int
    drive_params: np.ndarray
    battery_params: np.ndarray
    table: np.ndarray
    n_rotors: int
    initial_soc: float
    fidelity: str

    @property
    def chain(self) -> DriveChain:
        return DriveChain(self.drive_params, self.battery_params, self.table)


def _need(airframe, name: str, section: str, keys: tuple[str, ...] = ()) -> dict:
    sec = airframe.sections.get(section)
    if sec is None:
        raise ValueError(f"{airframe.path}: fidelity {name!r} needs a [{section}] section")
    missing = [k for k in keys if sec.get(k) is None]
    if missing:
        raise ValueError(f"{airframe.path}: fidelity {name!r} needs {', '.join(section + '.' + k for k in missing)}")
    return sec


def build_propulsion(airframe, fidelity: str | None = None) -> PropulsionModel:
    """Pack the airframe's propulsion data for a level (the airframe's own when fidelity is None).

    Raises ValueError naming what is missing when the airframe lacks the data of that level.
    """
    name = fidelity or airframe.fidelity
    if name not in LEVELS:
        raise ValueError(f"unknown fidelity {name!r}; expected one of {sorted(LEVELS)}")
    level = LEVELS[name]
    n = len(airframe.rotors)
    p = np.zeros((n, DRIVE_PARAM_SIZE))
    pro = airframe.section("propulsion")
    p[:, INERTIA] = airframe.propeller["rotor_inertia_kg_m2"]
    if level == FIRST_ORDER:
        _need(airframe, name, "propulsion", ("throttle_to_speed_slope_rad_s", "throttle_to_speed_offset_rad_s",
                                             "time_constant_s"))
        p[:, FO_SLOPE] = pro["throttle_to_speed_slope_rad_s"]
        p[:, FO_OFFSET] = pro["throttle_to_speed_offset_rad_s"]
        p[:, FO_TAU] = pro["time_constant_s"]
        p[:, FO_EFF] = pro["drive_efficiency"]
    if level in (AVERAGED, SWITCHING):
        mot = _need(airframe, name, "motor")
        esc = airframe.sections.get("esc") or {}
        p[:, R_PH] = 0.5 * mot["phase_to_phase_resistance_ohm"]
        p[:, L_PH] = 0.5 * mot["phase_to_phase_inductance_h"]
        p[:, KE] = mot["back_emf_constant_v_s_rad"]
        p[:, POLE_PAIRS] = mot["pole_count"] // 2
        p[:, DAMPING] = mot["viscous_damping_n_m_s_rad"]
        p[:, FRICTION] = mot["friction_torque_n_m"]
        p[:, DEAD_BAND] = esc.get("throttle_dead_band", 0.0)
        p[:, CURVE:CURVE + CURVE_POINTS] = duty_curve(esc)
        p[:, SLEW] = esc.get("duty_slew_per_s", 0.0)
        p[:, ADVANCE] = math.radians(esc.get("timing_advance_deg", 0.0))
        p[:, QUIESCENT] = esc.get("quiescent_current_a", 0.0)
        p[:, RIPPLE] = ripple_coefficient(mot.get("pwm_ripple_resistance_ohm", 0.0), mot["phase_to_phase_inductance_h"],
                                          esc.get("pwm_frequency_hz", 24000.0))
        p[:, H_SWITCH] = pro["electrical_substep_s"]
        p[:, H_AVG] = pro["averaged_substep_s"]
    bat = airframe.sections.get("battery")
    if bat is not None:
        bp, table, soc0 = battery.build_battery(bat)
    elif level == MECHANICAL:
        # ideal rotors need no battery; its outputs are then not defined
        bp, table, soc0 = np.zeros(battery.B_SIZE), np.full((2, 2), np.nan), math.nan
        bp[battery.B_CAPACITY_AS] = 1.0
    else:
        _need(airframe, name, "battery")
    return PropulsionModel(level, p, bp, table, n, soc0, name)


def with_supply(model: PropulsionModel, voltage_v: float) -> PropulsionModel:
    """The same drive chain fed by an ideal supply of voltage_v instead of the battery (thrust stand)."""
    bp, table, soc0 = battery.ideal_source(voltage_v)
    return PropulsionModel(model.level, model.drive_params, bp, table, model.n_rotors, soc0, model.fidelity)


def set_drive_fault(model: PropulsionModel, rotor: int, open_phase: int | None = None,
                    desync: bool | None = None) -> None:
    """Set a motor's drive faults in model.drive_params (read by the kernel at every step).

    open_phase: 0 none, 1/2/3 phase a/b/c disconnected (averaged and switching only: first_order
    has no windings, and how much an open phase costs depends on the windings' L / R against the
    sector time, which eq. 1.17 does not know). desync: the ESC loses the rotor's angle (first_order,
    averaged and switching). None leaves that fault as it is. ValueError names what is refused.
    """
    if not 0 <= rotor < model.n_rotors:
        raise ValueError(f"rotor must be 0..{model.n_rotors - 1}, got {rotor}")
    if open_phase is not None:
        if open_phase not in (0, 1, 2, 3):
            raise ValueError(f"open phase must be 0 (none), 1, 2 or 3 (a, b, c), got {open_phase!r}")
        if open_phase and model.level not in OPEN_PHASE_LEVELS:
            raise ValueError(f"an open phase needs fidelity averaged or switching (this plant: {model.fidelity})")
    if desync is not None:
        if desync not in (0, 1, False, True):
            raise ValueError(f"desync must be 0 or 1, got {desync!r}")
        if desync and model.level not in DESYNC_LEVELS:
            raise ValueError(f"an ESC desync needs fidelity first_order, averaged or switching "
                             f"(this plant: {model.fidelity})")
    if open_phase is not None:
        model.drive_params[rotor, OPEN_PHASE] = open_phase
    if desync is not None:
        model.drive_params[rotor, DESYNC] = 1.0 if desync else 0.0


def initial_drive_state(model: PropulsionModel) -> np.ndarray:
    """Rotors at rest, no current, ESC duty 0, meters at zero."""
    return np.zeros((model.n_rotors, DRIVE_STATE_SIZE))


def initial_battery_state(model: PropulsionModel) -> np.ndarray:
    """Battery at its initial SOC (battery.initial_soc, full charge by default), relaxed (U_RC = 0)."""
    return battery.initial_state(model.initial_soc)


def battery_readout(model: PropulsionModel, battery_state: np.ndarray) -> np.ndarray:
    """(terminal voltage V, current A, SOC, consumed mAh) of a battery state."""
    return np.array([battery.terminal_voltage(battery_state, battery_state[S_CURRENT], model.battery_params,
                                              model.table),
                     battery_state[S_CURRENT], battery_state[S_SOC], battery_state[S_CHARGE] / 3.6])


def steady_throttle(model: PropulsionModel, airframe, rotor_speed_rad_s, shaft_torque_nm) -> np.ndarray:
    """Throttle that holds each rotor at that speed under that shaft load, in steady state at the
    initial battery state (for mechanical: the speeds themselves; first_order: eq. 1.17 inverted).

    averaged/switching: the duty at which the sector-averaged motor (sector_average, which the
    switching level matches within 0.1 %) gives 2 k_e i_T = M_S + B w + M_f, with the bus voltage
    from eq. 39 under the total DC current of all rotors (fixed point), through the ESC's curve.
    A throttle above 1 means that speed is out of reach.
    """
    from scipy.optimize import brentq

    w = np.asarray(rotor_speed_rad_s, float)
    m_s = np.asarray(shaft_torque_nm, float)
    p = model.drive_params
    if model.level == MECHANICAL:
        return w.copy()
    if model.level == FIRST_ORDER:
        return (w - p[:, FO_OFFSET]) / p[:, FO_SLOPE]
    state = initial_battery_state(model)
    e_oc = battery.open_circuit_voltage(state[S_SOC], model.battery_params, model.table)
    rs = model.battery_params[battery.B_RS]
    n = len(w)
    duty = np.zeros(n)
    v = e_oc
    for _ in range(30):
        total = 0.0
        for r in range(n):
            need = m_s[r] + p[r, DAMPING] * w[r] + p[r, FRICTION]
            e = p[r, KE] * w[r]
            if w[r] <= 0.0:
                duty[r] = 0.0
                continue
            t_s = math.pi / (3.0 * p[r, POLE_PAIRS] * w[r])

            def excess(d, r=r, e=e, t_s=t_s, need=need):
                return 2.0 * p[r, KE] * sector_average(d, v, e, p[r, R_PH], p[r, L_PH], t_s, 0.0, 0.0, 200)[0] - need

            low = 2.0 * e / v * (1.0 + 1e-9)
            duty[r] = brentq(excess, low, max(3.0, 2.0 * low), xtol=1e-12)
            i_t, sq = sector_average(duty[r], v, e, p[r, R_PH], p[r, L_PH], t_s, 0.0, 0.0, 200)[:2]
            total += (p[r, R_PH] * sq + 2.0 * e * i_t + pwm_ripple_loss(min(duty[r], 1.0), v, p[r, RIPPLE])) / v \
                + p[r, QUIESCENT]
        v_new = e_oc - rs * total
        if v_new <= 0.0:
            raise ValueError(f"the battery cannot deliver {total:.0f} A (E = {e_oc:.2f} V, R_S = {rs:.4f} ohm)")
        if abs(v_new - v) < 1e-9 * e_oc:
            break
        v = v_new
    return np.array([duty_to_throttle(duty[r], p[r, DEAD_BAND], p[r, CURVE:CURVE + CURVE_POINTS])
                     for r in range(n)])


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _begin(drive_state, command, load_coef, dt, out):
    """Refuse a non-finite command or load, or a non-positive dt, before touching the state; then
    out[:n] holds the start speeds and out[n + 4:] the DC charge per ESC (zeroed) until _finish."""
    n = drive_state.shape[0]
    if not dt > 0.0:
        raise ValueError("advance_propulsion: dt must be positive")
    for r in range(n):
        if not (np.isfinite(command[r]) and np.isfinite(load_coef[r])):
            raise ValueError("advance_propulsion: non-finite command or load coefficient")
    for r in range(n):
        out[r] = drive_state[r, W]
        out[n + 4 + r] = 0.0


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _finish(drive_state, battery_state, dt, battery_params, table, out):
    """out from what _begin left there (module docstring); ValueError if the drive state is non-finite."""
    n = drive_state.shape[0]
    for r in range(n):
        out[r] = (drive_state[r, W] - out[r]) / dt
        out[n + 4 + r] = out[n + 4 + r] / dt
    out[n] = battery.terminal_voltage(battery_state, battery_state[S_CURRENT], battery_params, table)
    out[n + 1] = battery_state[S_CURRENT]
    out[n + 2] = battery_state[S_SOC]
    out[n + 3] = battery_state[S_CHARGE] / 3.6
    # the kernels run with numpy's error model (no division checks in the hot path): a non-finite
    # result is caught here, before the rigid body sees it
    for r in range(n):
        for c in range(IC + 1):
            if not np.isfinite(drive_state[r, c]):
                raise ValueError("advance_propulsion: the drive state became non-finite")


@njit(cache=True, _nrt=False, error_model="numpy")
def _first_order(drive_state, battery_state, command, load_coef, dt, p, battery_params, table, esc_charge):
    """Seed 2 eq. 1.17 per rotor, the battery current from the shaft power (module docstring)."""
    n = drive_state.shape[0]
    power = esc_charge          # each rotor's power, until it becomes its charge below
    total = 0.0
    for r in range(n):
        w0 = drive_state[r, W]
        # the steady speed cannot be negative (w_b < 0 at low throttle)
        target = max(p[r, FO_SLOPE] * command[r] + p[r, FO_OFFSET], 0.0)
        if p[r, DESYNC] != 0.0:
            target = 0.0     # a desynchronised ESC's drive gives no mean torque: the rotor spins down
        w1 = target + (w0 - target) * math.exp(-dt / p[r, FO_TAU])
        w_mid = 0.5 * (w0 + w1)
        shaft = load_coef[r] * w_mid * w_mid * w_mid
        power[r] = shaft / p[r, FO_EFF]
        total += power[r]
        drive_state[r, W] = w1
        drive_state[r, E_SHAFT] += shaft * dt
    current = battery.current_for_power(total, battery_state, battery_params, table)
    v = battery.terminal_voltage(battery_state, current, battery_params, table)
    for r in range(n):
        share = power[r] / v if v > 0.0 else 0.0
        drive_state[r, E_DC] += power[r] * dt
        esc_charge[r] = share * dt
    battery.step(battery_state, current, v, dt, battery_params)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _ramp_solution(y0, a0, a1, inv_r, tau):
    """(p0, q, c) of y(t) = p0 + q t + c exp(-t / tau), the solution of L dy/dt = a0 + a1 t - R y
    from y(0) = y0: q = a1 / R, p0 = (a0 - a1 tau) / R, c = y0 - p0 (inv_r = 1 / R, tau = L / R).
    Its slope is dy/dt = q - (c / tau) exp(-t / tau), the same as (a0 + a1 t - R y) / L."""
    q = a1 * inv_r
    p0 = (a0 - a1 * tau) * inv_r
    return p0, q, y0 - p0


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _ramp_response(p0, q, c, tau, t, ex):
    """y(t), its integral and the integral of t y(t) for the solution (p0, q, c) of _ramp_solution.

    ex = exp(-t / tau), computed once by the caller for the phases that share t.
    """
    y = p0 + q * t + c * ex
    integral = p0 * t + 0.5 * q * t * t + c * tau * (1.0 - ex)
    t_integral = 0.5 * p0 * t * t + q * t * t * t / 3.0 + c * tau * (tau - (t + tau) * ex)
    return y, integral, t_integral


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _outgoing(i0, rate_out, sector):
    """The outgoing current of a commutation from i0, L_ph dy/dt = -A / 3 + (2 beta / 3) t - R_ph y
    (A = rate_out, beta = 2 E / T_s the slope of its back-EMF ramp): its solution (p0, q, c)
    (_ramp_solution) and the linear estimate of its zero, L_ph i0 / (A / 3) (at most T_s).
    sector: sector_average's constants (inv_r, tau, inv_tau, inv_ts, beta, sector_decay, i_inf,
    l_ph, t_s)."""
    inv_r, tau, _inv_tau, _inv_ts, beta, _sector_decay, _i_inf, l_ph, t_s = sector
    p0, q, c = _ramp_solution(i0, -rate_out / 3.0, 2.0 * beta / 3.0, inv_r, tau)
    return p0, q, c, min(i0 * (3.0 * l_ph / rate_out), t_s)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _decay_to(t_new, t, ex, inv_tau):
    """exp(-t_new / tau) from ex = exp(-t / tau): for a step |x| = |t_new - t| / tau <= 0.01, ex
    exp(-x) by its Taylor series to x^4 (relative error below x^5 / 120 < 1e-12), else exp."""
    x = (t_new - t) * inv_tau
    if abs(x) <= 0.01:
        return ex * (1.0 - x * (1.0 - x * (0.5 - x * (1.0 / 6.0 - x * (1.0 / 24.0)))))
    return math.exp(-t_new * inv_tau)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _newton_step(t, ex, p0, q, c, inv_tau, t_max, settled):
    """One Newton step towards the zero of y(t) = p0 + q t + c exp(-t / tau) (_ramp_solution), kept
    within [0, t_max], ex = exp(-t / tau); settled: y no longer falls (t = t_max from then on; a
    flag rather than a break, so that the two commutations' steps interleave, sector_average).
    Returns (t, exp(-t / tau), settled) after the step."""
    y = p0 + q * t + c * ex
    dy = q - c * inv_tau * ex
    settled = settled or dy >= 0.0
    t_new = t_max if settled else min(max(t - y / dy, 0.0), t_max)
    return t_new, _decay_to(t_new, t, ex, inv_tau), settled


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _sector_end(i0, t_c, ex, rate_common, p_out, q_out, c_out, sector):
    """A sector from line current i0: its commutation, of duration t_c, and the recovery after it.

    Per phase L_ph di/dt = u - R_ph i, with (magnitudes, 3 u): outgoing -A + 2 beta t (its solution
    (p_out, q_out, c_out), _outgoing), common C + beta t (C = rate_common); ex = exp(-t_c / tau).
    Then the line recovers towards i_inf = u / R_line for T_s - t_c; its decay
    exp(-(T_s - t_c) / tau) is sector_decay = exp(-T_s / tau) over ex (one exp for both sectors,
    the same value to rounding). Returns (line current at the
    end of the sector, integral of the torque current (common - (t / T_s) outgoing, then the line
    current), integral of sum i^2) and their derivatives with respect to i0.

    The derivatives (for sector_average): with ex = exp(-t_c / tau), i0 enters both currents as
    (i0 - p) ex, so at fixed t d/d i0 of the currents is ex, of their integral tau (1 - ex), of the
    outgoing's integral of t y tau (tau - (t_c + tau) ex). The outgoing current's zero moves by
    dt_c/d i0 = -ex / (its slope) (0 where t_c is held at 0 or T_s), which adds the integrands at
    t_c (the common current i1; t y = 0) and moves the recovery, whose integrals lose their ends
    (the end current, its square) and whose decay a = exp(-(T_s - t_c) / tau) grows by a / tau.
    """
    inv_r, tau, inv_tau, inv_ts, beta, sector_decay, i_inf, _l_ph, t_s = sector
    t_out = _ramp_response(p_out, q_out, c_out, tau, t_c, ex)[2]
    p_common, q_common, c_common = _ramp_solution(i0, rate_common / 3.0, beta / 3.0, inv_r, tau)
    i1, common, _t = _ramp_response(p_common, q_common, c_common, tau, t_c, ex)
    dt_c = -ex / (q_out - c_out * inv_tau * ex) if 0.0 < t_c < t_s else 0.0
    di1 = ex + (q_common - c_common * inv_tau * ex) * dt_c if i1 > 0.0 else 0.0
    d_commutation = tau * (1.0 - ex) + i1 * dt_c - tau * (tau - (t_c + tau) * ex) * inv_ts
    i1 = max(i1, 0.0)
    # outgoing i0 -> 0, common i0 -> i1, incoming 0 -> i1, taken linear for the copper loss
    square_int = t_c * (i0 * i0 + (i0 * i0 + i0 * i1 + i1 * i1) + i1 * i1) / 3.0
    d_square = (dt_c * (2.0 * i0 * i0 + i0 * i1 + 2.0 * i1 * i1) + t_c * (4.0 * i0 + i1 + (i0 + 4.0 * i1) * di1)) / 3.0
    t_r = t_s - t_c
    a = sector_decay / ex
    i_end, line, line_sq = _recovery(i1, i_inf, tau, t_r, a)
    if t_r > 0.0:
        d = i1 - i_inf
        di_end = a * (di1 + d * inv_tau * dt_c)
        d_line = tau * (1.0 - a) * di1 - i_end * dt_c
        d_line_sq = (2.0 * i_inf * tau * (1.0 - a) + d * tau * (1.0 - a * a)) * di1 - i_end * i_end * dt_c
    else:
        di_end, d_line, d_line_sq = di1, 0.0, 0.0
    return (i_end, common - t_out * inv_ts + line, square_int + 2.0 * line_sq,
            di_end, d_commutation + d_line, d_square + 2.0 * d_line_sq)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _recovery(i1, i_inf, tau, t_r, a):
    """Line current after t_r from i1 towards i_inf = u / R_line, its integral and the integral of
    its square; a = exp(-t_r / tau). (bldc_motor's exponential_current, mean_current times t_r and
    square_integral, with u / R_line divided once by the caller for both sectors.)"""
    if t_r <= 0.0:
        return i1, 0.0, 0.0
    d = i1 - i_inf
    decayed = tau * (1.0 - a)
    return (i_inf + d * a, i_inf * t_r + d * decayed,
            i_inf * i_inf * t_r + 2.0 * i_inf * d * decayed + d * d * 0.5 * tau * (1.0 - a * a))


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _sector(i0, rate_out, rate_common, sector):
    """A sector from i0 on its own (_outgoing, two _newton_step, _sector_end); values only."""
    _inv_r, _tau, inv_tau, _inv_ts, _beta, _sector_decay, _i_inf, _l_ph, t_s = sector
    p0, q, c, t_c = _outgoing(i0, rate_out, sector)
    ex = math.exp(-t_c * inv_tau)
    settled = False
    for _ in range(2):
        t_c, ex, settled = _newton_step(t_c, ex, p0, q, c, inv_tau, t_s, settled)
    return _sector_end(i0, t_c, ex, rate_common, p0, q, c, sector)[:3]


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def sector_average(duty, v_dd, e, r_ph, l_ph, t_s, start_high, start_low, max_iter):
    """Periodic steady state of the 120-degree drive over two sectors (averaged level).

    e = k_e w the back-EMF plateau, t_s = pi / (3 w_e) the sector period. Each sector begins with
    a commutation: the outgoing phase's current decays through a diode while the incoming one
    builds up (solved per phase with R: the outgoing current's zero by Newton from the linear
    estimate, _outgoing and _newton_step; the currents, _sector_end);
    Kirchhoff on the star gives (derivation in docs/electrical.md), per unit 1 / (3 L_ph), at the
    start of the commutation (the outgoing back-EMF then leaves its plateau, slope 2 E / T_s):
      high-side commutation: outgoing decays at d V + 2 E, common phase changes at d V - 4 E;
      low-side commutation:  outgoing decays at (2 - d) V + 2 E, common changes at (2d - 1) V - 4 E.
    The rest of the sector is the DC-equivalent line, 2 L_ph di/dt = d V - 2 E - 2 R_ph i.
    The periodic state (the line current before the high-side commutation) is found by fixed-point
    iteration of the two-sector map from start_high (<= 0: from the DC equivalent), at most
    max_iter times; start_low is the line current before the low-side commutation that came with
    it (<= 0: the DC equivalent). Returns (mean torque current i_T, M_e = 2 k_e i_T; mean of sum
    i_x^2, the copper loss over R_ph; the periodic state before the high-side and the low-side
    commutation). Only for motoring (d V > 2 E); the caller handles the rest.

    The low-side sector starts where the high-side one ends. So that the two chains of dependent
    exp and divisions run side by side (the CPU overlaps them), it is computed from start_low (the
    last iteration's, or sub-step's, end of the high-side sector) and carried over to the new
    start to first order with its derivatives (_sector_end): the same map as the sectors in turn
    up to the square of the shift, which is held below CARRY_OVER of the current (beyond it, after
    a step of the duty, the low-side sector is computed again from the new start).
    """
    inv_r = 1.0 / r_ph
    inv_ts = 1.0 / t_s
    u = duty * v_dd - 2.0 * e
    i_inf = 0.5 * u * inv_r
    inv_tau = r_ph / l_ph
    sector = (inv_r, l_ph * inv_r, inv_tau, inv_ts, 2.0 * e * inv_ts, math.exp(-t_s * inv_tau), i_inf, l_ph, t_s)
    out_high, common_high = duty * v_dd + 2.0 * e, duty * v_dd - 4.0 * e
    out_low, common_low = (2.0 - duty) * v_dd + 2.0 * e, (2.0 * duty - 1.0) * v_dd - 4.0 * e
    high = start_high if start_high > 0.0 else i_inf
    low = start_low if start_low > 0.0 else i_inf
    torque_int = 0.0
    square_int = 0.0
    for _ in range(max_iter):
        p_high, q_high, c_high, t_high = _outgoing(high, out_high, sector)
        p_low, q_low, c_low, t_low = _outgoing(low, out_low, sector)
        ex_high = math.exp(-t_high * inv_tau)
        ex_low = math.exp(-t_low * inv_tau)
        settled_high = settled_low = False
        for _step in range(2):
            t_high, ex_high, settled_high = _newton_step(t_high, ex_high, p_high, q_high, c_high, inv_tau, t_s,
                                                         settled_high)
            t_low, ex_low, settled_low = _newton_step(t_low, ex_low, p_low, q_low, c_low, inv_tau, t_s, settled_low)
        end_high, torque_high, square_high = _sector_end(high, t_high, ex_high, common_high, p_high, q_high, c_high,
                                                         sector)[:3]
        shift = end_high - low
        if abs(shift) <= CARRY_OVER * low:
            end_low, torque_low, square_low, d_end, d_torque, d_square = _sector_end(low, t_low, ex_low, common_low,
                                                                                   p_low, q_low, c_low, sector)
            end_low += d_end * shift
            torque_low += d_torque * shift
            square_low += d_square * shift
        else:
            end_low, torque_low, square_low = _sector(end_high, out_low, common_low, sector)
        torque_int = torque_high + torque_low
        square_int = square_high + square_low
        start = high
        high, low = end_low, end_high
        if abs(high - start) <= 1e-7 * (abs(start) + 1e-9):
            break
    return torque_int * (0.5 * inv_ts), square_int * (0.5 * inv_ts), high, low


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=False)   # a fault's path: explicit, or it inherits it
def _decay(i0, a0, a1, r_ph, l_ph, t_max):
    """A line current i0 > 0 decaying through a diode, L_ph di/dt = a0 + a1 t - R_ph i (per phase),
    until it reaches zero (Newton from the linear estimate; at most t_max). Returns (duration,
    integral of i, integral of t i, integral of i^2 taken linear)."""
    tau = l_ph / r_ph
    p0, q, c = _ramp_solution(i0, a0, a1, 1.0 / r_ph, tau)
    rate = r_ph * i0 - a0
    t_d = min(l_ph * i0 / rate, t_max) if rate > 0.0 else t_max
    for _ in range(3):
        ex = math.exp(-t_d / tau)
        y = _ramp_response(p0, q, c, tau, t_d, ex)[0]
        dy = (a0 + a1 * t_d - r_ph * y) / l_ph
        if dy >= 0.0:
            t_d = t_max
            break
        t_d = min(max(t_d - y / dy, 0.0), t_max)
    _y, integral, t_integral = _ramp_response(p0, q, c, tau, t_d, math.exp(-t_d / tau))
    return t_d, integral, t_integral, t_d * i0 * i0 / 3.0


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=False)   # a fault's path: explicit, or it inherits it
def open_phase_average(duty, v_dd, e, r_ph, l_ph, t_s):
    """Mean torque current and mean sum i_x^2 over an electrical period with one phase open.

    Derived from the 120-degree drive (inverter.py, Table 1): each phase is driven in four of the
    six sectors, so with one open only the two sectors in which it is the undriven phase have a
    current path. Each of them starts from zero current (the two sectors before needed the open
    phase) on the line 2 L_ph di/dt = d V - 2 E - 2 R_ph i, torque current i; at its end the
    outgoing phase's current decays through its diode while its back-EMF ramps down (line
    back-EMF 2 E (1 - t / T_s), torque current (1 - t / T_s) i): after the high-side phase leaves,
    the line sees 0 V (L_ph di/dt = -E (1 - t / T_s) - R_ph i); after the low-side one,
    -(1 - d) V. The other four sectors give no torque. Motoring only (d V > 2 E).
    """
    tau = l_ph / r_ph
    half_u = 0.5 * (duty * v_dd - 2.0 * e)
    a = math.exp(-t_s / tau)
    i_end = exponential_current(0.0, half_u, r_ph, a)
    torque_int = 2.0 * mean_current(0.0, half_u, r_ph, a, tau, t_s) * t_s
    square_int = 4.0 * square_integral(0.0, half_u, r_ph, a, tau, t_s)
    for a0 in (-e, -0.5 * (1.0 - duty) * v_dd - e):
        _t, integral, t_integral, sq = _decay(i_end, a0, e / t_s, r_ph, l_ph, t_s)
        torque_int += integral - t_integral / t_s
        square_int += 2.0 * sq
    return torque_int / (6.0 * t_s), square_int / (6.0 * t_s)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _averaged_drive(on, duty, v_dd, w, p, start_high, start_low, est_rate):
    """Sector-mean (torque current, DC current, copper loss, periodic state high, low) of one motor;
    the periodic state (sector_average) is warm-started from (start_high, start_low).

    Faults (derivations in docs/electrical.md section 8): an open phase conducts in two sectors of
    six (open_phase_average). A desynchronised ESC (est_rate >= 0: it commutates at that
    electrical rate whatever the rotor does) makes its field slip past the rotor. By superposition
    (the conducting pattern taken as the applied one) the winding current is the response to the
    applied voltage plus that to the back-EMF; over a slip cycle they are uncorrelated, so
    - the applied part gives no mean torque, and draws from the bus its copper loss: the duty
      commutated at est_rate against no back-EMF (sector_average with E = 0);
    - the back-EMF part is the rotor driving its windings through the bridge, a brake: the back-EMF
      of the conducting pair, slipping past it, has the mean square (20/9) E^2 (eq. 32's line
      trapezoid over a slip cycle), at the rotor's electrical speed w_e, through R_l = 2 R_ph,
      L_l = 2 L_ph: P_b = (20/9) E^2 R_l / (R_l^2 + (w_e L_l)^2), from the shaft (M_e = -P_b / w).
    """
    r_ph = p[R_PH]
    e = p[KE] * w
    cut = p[OPEN_PHASE] != 0.0
    if est_rate >= 0.0:
        share = 1.0 / 3.0 if cut else 1.0
        r_line = 2.0 * r_ph
        x_line = 2.0 * p[L_PH] * p[POLE_PAIRS] * w
        brake = share * 20.0 / 9.0 * e * e * r_line / (r_line * r_line + x_line * x_line) if on else 0.0
        i_t = -brake / (2.0 * e) if e > 0.0 else 0.0
        if not on or duty <= 0.0:
            applied = 0.0
        elif est_rate > 0.0:
            applied = r_ph * sector_average(duty, v_dd, 0.0, r_ph, p[L_PH], math.pi / (3.0 * est_rate), 0.0, 0.0,
                                            50)[1]
        else:
            applied = r_ph * 2.0 * (duty * v_dd / (2.0 * r_ph)) ** 2   # commutation stopped: one sector held
        applied *= share
        return i_t, applied / v_dd if v_dd > 0.0 else 0.0, applied + brake, 0.0, 0.0
    if on:
        u = duty * v_dd - 2.0 * e
    elif 2.0 * e > v_dd:
        u = v_dd - 2.0 * e   # all switches open: the diodes rectify the back-EMF into the bus
    else:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    high = low = 0.0
    if cut and on and u > 0.0 and w > 0.0:
        i_t, sq = open_phase_average(duty, v_dd, e, r_ph, p[L_PH], math.pi / (3.0 * p[POLE_PAIRS] * w))
    elif cut:
        # regeneration, rectification or stall: the DC equivalent in the two sectors of six with a path
        i_t = u / (6.0 * r_ph)
        sq = 2.0 * i_t * i_t * 3.0
    elif on and u > 0.0 and w > 0.0:
        # warm-started: one map iteration per sub-step tracks the periodic state
        i_t, sq, high, low = sector_average(duty, v_dd, e, r_ph, p[L_PH], math.pi / (3.0 * p[POLE_PAIRS] * w),
                                            start_high, start_low, 1 if start_high > 0.0 else 4)
    else:
        # regeneration, rectification or stall: the plain DC equivalent (no commutation)
        i_t = u / (2.0 * r_ph)
        sq = 2.0 * i_t * i_t
    copper = r_ph * sq
    if on:
        # the ripple flows while the line conducts: with an open phase in two sectors of six
        copper += pwm_ripple_loss(duty, v_dd, p[RIPPLE]) * (1.0 / 3.0 if cut else 1.0)
    # the DC current from the power balance over a sector (the winding energy is periodic)
    i_dc = (copper + 2.0 * e * i_t) / v_dd if v_dd > 0.0 else 0.0
    return i_t, i_dc, copper, high, low


@njit(cache=True, _nrt=False, error_model="numpy")
def _averaged(drive_state, battery_state, command, load_coef, dt, p, battery_params, table, esc_charge):
    """Sector-averaged motors (sector_average) over sub-steps of at most averaged_substep_s.

    The windings' L / R (0.1-1 ms) is taken as settled within a sub-step: the currents are the
    periodic steady state of the sector at the present speed, duty and bus voltage (warm-started
    from the previous sub-step, kept in columns IC and IB). The bus voltage solves eq. 39 linearly
    implicitly: the total current is linearised about the last sub-step with the DC-equivalent
    conductance sum d^2 / R (an upper bound of the true one, so the coupling stays damped).
    """
    n = drive_state.shape[0]
    n_sub = max(1, int(math.ceil(dt / p[0, H_AVG] - 1e-9)))
    h = dt / n_sub
    rs = battery_params[battery.B_RS]
    for _ in range(n_sub):
        e_oc = battery.open_circuit_voltage(battery_state[S_SOC], battery_params, table) - battery_state[S_URC]
        v_last = battery_state[S_VOLTAGE] if battery_state[S_VOLTAGE] > 0.0 else e_oc
        slope = 0.0
        for r in range(n):
            target, on = throttle_to_duty(command[r], p[r, DEAD_BAND], p[r, CURVE:CURVE + CURVE_POINTS])
            d = ramp(drive_state[r, DUTY], target, p[r, SLEW], h) if on else 0.0
            drive_state[r, DUTY] = d
            slope += d * d / (2.0 * p[r, R_PH])
        v = max((e_oc - rs * (battery_state[S_CURRENT] - slope * v_last)) / (1.0 + rs * slope), 0.0)
        total = 0.0
        for r in range(n):
            w = drive_state[r, W]
            est_rate = drive_state[r, EST_RATE] if _track_sync(drive_state[r], p[r], p[r, POLE_PAIRS] * w) else -1.0
            on = throttle_to_duty(command[r], p[r, DEAD_BAND], p[r, CURVE:CURVE + CURVE_POINTS])[1]   # as above
            i_t, i_dc, copper, high, low = _averaged_drive(on, drive_state[r, DUTY], v, w, p[r], drive_state[r, IC],
                                                           drive_state[r, IB], est_rate)
            i_dc += p[r, QUIESCENT]
            drive_state[r, E_ESC] += v * p[r, QUIESCENT] * h
            total += i_dc
            esc_charge[r] += i_dc * h
            w1, m_fric, m_aero = shaft_speed_step(w, 2.0 * p[r, KE] * i_t, load_coef[r], p[r, DAMPING],
                                                  p[r, FRICTION], p[r, INERTIA], h)
            w_mid = 0.5 * (w + w1)
            drive_state[r, IA] = i_t
            drive_state[r, IB] = low
            drive_state[r, IC] = high
            drive_state[r, W] = w1
            drive_state[r, E_COPPER] += copper * h
            drive_state[r, E_FRICTION] += m_fric * w_mid * h
            drive_state[r, E_SHAFT] += m_aero * w_mid * h
            drive_state[r, E_DC] += v * i_dc * h
        battery.step(battery_state, total, v, h, battery_params)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _track_sync(ds, p, w_e):
    """Start or end an ESC desync (DESYNC column) for one rotor; True while the ESC has lost it.

    On losing sync the ESC's angle estimate (EST_THETA) is set DESYNC_LEAD_RAD ahead of the rotor
    and its rate (EST_RATE) to DESYNC_RATE_FACTOR times the present electrical speed (see
    DESYNC_LEAD_RAD)."""
    if p[DESYNC] != 0.0:
        if ds[SYNC_LOST] == 0.0:
            ds[SYNC_LOST] = 1.0
            ds[EST_RATE] = DESYNC_RATE_FACTOR * w_e
            est = ds[THETA] + DESYNC_LEAD_RAD
            ds[EST_THETA] = est - 2.0 * math.pi if est >= 2.0 * math.pi else est
        return True
    ds[SYNC_LOST] = 0.0
    return False


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _ramp_square_integral(p0, q, c, tau, h, ex):
    """Integral over [0, h] of y^2 for y(t) = p0 + q t + c exp(-t / tau) (_ramp_solution; ex =
    exp(-h / tau)): the copper loss of a phase whose driving voltage is linear in time."""
    return (p0 * p0 * h + p0 * q * h * h + q * q * h * h * h / 3.0
            + 2.0 * c * (p0 * tau * (1.0 - ex) + q * tau * (tau - (h + tau) * ex)) + c * c * 0.5 * tau * (1.0 - ex * ex))


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _first_zero(i0, p0, q, c, tau, inv_tau, h, ex_h):
    """The first time in (0, h] at which y(t) = p0 + q t + c exp(-t / tau), y(0) = i0 != 0, is zero
    (a diode's current ends), or h + 1 if it keeps its sign over [0, h]; ex_h = exp(-h / tau).

    y mirrored to start positive has y'' = c exp(-t / tau) / tau^2 of one sign. Convex (c >= 0):
    its least value on [0, h] is at h or at its minimum, t = tau ln(c / (q tau)); if that is not
    above zero, y falls through a single zero before it. Concave: y > 0 on [0, h] unless
    y(h) <= 0, and then it has a single zero in [0, h]. Either zero is found by Halley's method
    (Newton's where Halley's would turn back) kept within the bracket, from t = 0 (convex: Newton's
    iterates climb monotonically) or t = h (concave: they descend monotonically)."""
    s = 1.0 if i0 > 0.0 else -1.0
    p0, q, c = s * p0, s * q, s * c
    if c >= 0.0:
        t_low, y_low = h, p0 + q * h + c * ex_h
        if q > 0.0 and c * inv_tau > q:
            t_min = tau * math.log(c * inv_tau / q)
            if t_min < h:
                t_low, y_low = t_min, p0 + q * (t_min + tau)      # there exp(-t / tau) = q tau / c
        if y_low > 0.0:
            return h + 1.0
        t, t_max, ex = 0.0, t_low, 1.0
    else:
        if p0 + q * h + c * ex_h > 0.0:
            return h + 1.0
        t, t_max, ex = h, h, ex_h
    for _ in range(40):
        y = p0 + q * t + c * ex
        dy = q - c * inv_tau * ex
        if dy == 0.0:
            break
        # Halley's step (y'' = c exp(-t / tau) / tau^2 comes free, cubic convergence) where it keeps
        # Newton's direction, else Newton's
        d2y = c * inv_tau * inv_tau * ex
        den = dy * dy - 0.5 * y * d2y
        step = y * dy / den if den * dy * dy > 0.0 and den > 0.25 * dy * dy else y / dy
        t_new = min(max(t - step, 0.0), t_max)
        ex = _decay_to(t_new, t, ex, inv_tau)
        done = abs(t_new - t) <= 1e-15 + 1e-12 * t_new
        t = t_new
        if done:
            break
    return t


@njit(cache=True, _nrt=False, error_model="numpy")
def _switching_interval(ds, throttle, load_coef, span, v_dd, p, work):
    """One rotor over one bus interval of length span at bus voltage v_dd; returns its DC charge (A s).

    Sub-steps end at every commutation, at every diode turn-off and at every corner of the back-EMF
    trapezoid (multiples of pi/3 of the rotor's angle: the sector boundaries themselves unless timing
    advance or desync moves the commutations). Each phase's back-EMF is then linear in time over a
    sub-step (the speed is held over it), so the voltage driving each phase is linear
    in time too, and the exponential-plus-ramp solution (_ramp_solution) is exact up to the next
    event: a diode's turn-off is its current's first zero (_first_zero), and the torque is the
    back-EMFs' power k_e w sum f_x i_x integrated exactly. The open leg's terminal (v_n + e_o,
    linear in time) is checked against the rails over the sub-step. electrical_substep_s (H_SWITCH)
    caps the sub-steps, which shortens only the speed hold.

    Faults: an open phase (OPEN_PHASE = 1, 2, 3 for a, b, c) is a leg held open whose current is
    zero (inverter.leg_voltages with cut). ESC desync (DESYNC = 1): when it sets in, the ESC's
    estimate of the electrical angle jumps DESYNC_LEAD_RAD ahead of the rotor and from then on
    advances at DESYNC_RATE_FACTOR times the electrical speed at that moment, whatever the rotor
    does: the ESC commutates from its estimate, the back-EMF follows the rotor. Cleared, the ESC
    finds the rotor again (the ideal angle sensor).

    work: scratch [12, 3], rows f (back-EMF shape at the sub-step's start), its slope per second,
    e, de/dt, phase currents at the start and end, their integrals and the integrals of t i over
    the sub-step, the driving voltage and its slope, leg voltages, upper-device conduction.
    """
    f, f_slope, e, e_slope, i, i1, i_int, t_int, u0, u1, v, up = (work[0], work[1], work[2], work[3], work[4],
                                                                  work[5], work[6], work[7], work[8], work[9],
                                                                  work[10], work[11])
    r_ph = p[R_PH]
    tau = p[L_PH] / r_ph
    inv_tau = 1.0 / tau
    pp = p[POLE_PAIRS]
    h_cap = p[H_SWITCH]
    t = 0.0
    charge = 0.0
    half = 0.5 * v_dd
    target, on = throttle_to_duty(throttle, p[DEAD_BAND], p[CURVE:CURVE + CURVE_POINTS])
    cut = int(p[OPEN_PHASE]) - 1
    if cut >= 0 and ds[IA + cut] != 0.0:
        # the lead has just broken: its current stops (the arc's energy is not tracked)
        line = 0.5 * (ds[IA + (cut + 1) % 3] - ds[IA + (cut + 2) % 3])
        ds[IA + cut] = 0.0
        ds[IA + (cut + 1) % 3] = line
        ds[IA + (cut + 2) % 3] = -line
    lost = _track_sync(ds, p, pp * ds[W])
    # with timing advance or a desynchronised ESC the back-EMF's corners (multiples of pi/3 of the
    # rotor's angle) fall inside the commutation sectors: they end sub-steps too
    corners_apart = lost or p[ADVANCE] != 0.0
    while span - t > 1e-12:
        h = span - t
        w = ds[W]
        w_e = pp * w
        if lost:
            k, rest = sector(ds[EST_THETA], p[ADVANCE])
            rate = ds[EST_RATE]
        else:
            k, rest = sector(ds[THETA], p[ADVANCE])
            rate = w_e
        high, low = commutation(k)
        at_commutation = rate * h >= rest
        if at_commutation:
            h = rest / rate
        at_corner = False
        rest_emf = 0.0
        if corners_apart:
            rest_emf = sector(ds[THETA], 0.0)[1]
            if w_e * h >= rest_emf:
                h = rest_emf / w_e
                at_commutation = rate * h >= rest
                at_corner = True
        if h > h_cap:
            h = h_cap
            at_commutation = at_corner = False
        for j in range(3):
            i[j] = ds[IA + j]
        duty = ramp(ds[DUTY], target, p[SLEW], h) if on else 0.0
        ds[DUTY] = duty
        # the back-EMFs over the sub-step, linear in time: e = k_e w (f + f_slope t)
        back_emf_shapes(ds[THETA] + w_e * h, f_slope)
        back_emf_shapes(ds[THETA], f)
        ke_w = p[KE] * w
        inv_h = 1.0 / h
        for j in range(3):
            f_slope[j] = (f_slope[j] - f[j]) * inv_h
            e[j] = ke_w * f[j]
            e_slope[j] = ke_w * f_slope[j]
        mode = leg_voltages(on, high, low, duty, v_dd, i, e, v, up, cut)
        # the voltage driving each phase (ALL_KNOWN) or the line x-y (one leg open), u0 + u1 t
        r_eff = r_ph
        x, y, o = 0, 1, 2
        if mode == ALL_KNOWN:
            v_n = (v[0] + v[1] + v[2] - e[0] - e[1] - e[2]) / 3.0
            v_n_slope = -(e_slope[0] + e_slope[1] + e_slope[2]) / 3.0
            for j in range(3):
                u0[j] = v[j] - v_n - e[j]
                u1[j] = -v_n_slope - e_slope[j]
        elif mode != NO_PATH:
            o = mode
            x = (o + 1) % 3
            y = (o + 2) % 3
            r_eff = 2.0 * r_ph
            u0[x] = v[x] - v[y] - e[x] + e[y]
            u1[x] = e_slope[y] - e_slope[x]
            u0[y], u1[y], u0[o], u1[o] = -u0[x], -u1[x], 0.0, 0.0
            if o != cut:
                # the open terminal v_n + e_o: stop where it would reach a rail, its diode then conducts
                v_start = 0.5 * (v[x] + v[y] - e[x] - e[y]) + e[o]
                v_end = v_start + (e_slope[o] - 0.5 * (e_slope[x] + e_slope[y])) * h
                if abs(v_end) > half and v_end != v_start:
                    rail = half if v_end > half else -half
                    frac = (rail - v_start) / (v_end - v_start)
                    if 0.0 < frac < 1.0:
                        h = max(frac * h, 1e-9)
                        at_commutation = at_corner = False
        inv_r = 1.0 / r_eff
        # a diode stops conducting when its current reaches zero: end the sub-step there, so that its
        # turn-off does not leak into the other phases
        ends = -1
        a = math.exp(-h * inv_tau)
        if mode != NO_PATH:
            for j in range(3):
                driven = on and (j == high or j == low)
                if not driven and i[j] != 0.0 and (mode == ALL_KNOWN or j != o):
                    p0, q, c = _ramp_solution(i[j], u0[j], u1[j], inv_r, tau)
                    t_zero = _first_zero(i[j], p0, q, c, tau, inv_tau, h, a)
                    if t_zero < h:
                        h = t_zero
                        a = math.exp(-h * inv_tau)
                        ends = j
                        at_commutation = at_corner = False
        if ends >= 0 and h < 1e-12:
            # the diode's current is already (numerically) zero: it turns off now, no time passes
            s = ds[IA] + ds[IB] + ds[IC] - ds[IA + ends]
            ds[IA + ends] = 0.0
            for j in range(3):
                if j != ends:
                    ds[IA + j] = 0.0 if cut >= 0 else ds[IA + j] - 0.5 * s   # with a cut: no path left
            continue
        sq = 0.0
        if mode == NO_PATH:
            for j in range(3):
                i1[j] = 0.0
                i_int[j] = 0.0
                t_int[j] = 0.0
        elif mode == ALL_KNOWN:
            for j in range(3):
                p0, q, c = _ramp_solution(i[j], u0[j], u1[j], inv_r, tau)
                i1[j], i_int[j], t_int[j] = _ramp_response(p0, q, c, tau, h, a)
                sq += _ramp_square_integral(p0, q, c, tau, h, a)
        else:
            p0, q, c = _ramp_solution(i[x], u0[x], u1[x], inv_r, tau)
            i1[x], i_int[x], t_int[x] = _ramp_response(p0, q, c, tau, h, a)
            i1[y], i_int[y], t_int[y] = -i1[x], -i_int[x], -t_int[x]
            i1[o], i_int[o], t_int[o] = 0.0, 0.0, 0.0
            sq = 2.0 * _ramp_square_integral(p0, q, c, tau, h, a)
        if ends >= 0:
            # the phases share the residual of rounding so that the currents still sum to zero
            s = i1[0] + i1[1] + i1[2] - i1[ends]
            i1[ends] = 0.0
            for j in range(3):
                if j != ends:
                    i1[j] = 0.0 if cut >= 0 else i1[j] - 0.5 * s   # with a cut phase no path is left
        i_dc = dc_current(up, i_int) / h
        if on and mode != NO_PATH:
            ripple = pwm_ripple_loss(duty, v_dd, p[RIPPLE])
            i_dc += ripple / v_dd
            ds[E_COPPER] += ripple * h
        charge += i_dc * h
        # eq. 29 over the sub-step: the mean of k_e sum f_x i_x, f linear in time
        m_e = (torque(p[KE], f, i_int) + torque(p[KE], f_slope, t_int)) / h
        w1, m_fric, m_aero = shaft_speed_step(w, m_e, load_coef, p[DAMPING], p[FRICTION], p[INERTIA], h)
        w_mid = 0.5 * (w + w1)
        for j in range(3):
            ds[IA + j] = i1[j]
        ds[W] = w1
        # the angle advances with the speed used to place the commutation (lands on it exactly)
        if lost:
            theta = ds[THETA] + (rest_emf if at_corner else w_e * h)
            est = ds[EST_THETA] + (rest if at_commutation else rate * h)
            ds[EST_THETA] = est - 2.0 * math.pi if est >= 2.0 * math.pi else est
        else:
            # at most the next boundary (a commutation or a corner: the same angle when they coincide)
            theta = ds[THETA] + (rest if at_commutation else rest_emf if at_corner else w_e * h)
        ds[THETA] = theta - 2.0 * math.pi if theta >= 2.0 * math.pi else theta
        ds[E_COPPER] += r_ph * sq
        ds[E_FRICTION] += m_fric * w_mid * h
        ds[E_SHAFT] += m_aero * w_mid * h
        ds[E_DC] += v_dd * i_dc * h
        t += h
    return charge


@njit(cache=True, _nrt=True, error_model="numpy")   # allocates its scratch; explicit, or it would inherit _nrt=False
def _switching(drive_state, battery_state, command, load_coef, dt, p, battery_params, table, esc_charge):
    """Three-phase motors; the bus voltage is held over intervals of at most BUS_INTERVAL_S.

    It is set linearly implicitly from eq. 39: the total current is linearised about the last
    interval with the DC conductance sum d^2 / R (an upper bound), so the coupling stays damped
    even when the interval is longer than L / R.
    """
    n = drive_state.shape[0]
    n_int = max(1, int(math.ceil(dt / BUS_INTERVAL_S - 1e-9)))
    span = dt / n_int
    work = np.empty((12, 3))
    rs = battery_params[battery.B_RS]
    for _ in range(n_int):
        e_oc = battery.open_circuit_voltage(battery_state[S_SOC], battery_params, table) - battery_state[S_URC]
        v_last = battery_state[S_VOLTAGE] if battery_state[S_VOLTAGE] > 0.0 else e_oc
        slope = 0.0
        for r in range(n):
            d = throttle_to_duty(command[r], p[r, DEAD_BAND], p[r, CURVE:CURVE + CURVE_POINTS])[0]
            slope += d * d / (2.0 * p[r, R_PH])
        v_dd = max((e_oc - rs * (battery_state[S_CURRENT] - slope * v_last)) / (1.0 + rs * slope), 0.0)
        total = 0.0
        for r in range(n):
            q = _switching_interval(drive_state[r], command[r], load_coef[r], span, v_dd, p[r], work) \
                + p[r, QUIESCENT] * span
            drive_state[r, E_ESC] += v_dd * p[r, QUIESCENT] * span
            drive_state[r, E_DC] += v_dd * p[r, QUIESCENT] * span
            esc_charge[r] += q
            total += q / span
        battery.step(battery_state, total, v_dd, span, battery_params)


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def advance_mechanical(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table, out):
    """Ideal rotors: the command is the rotor speed (rad/s); no current is drawn."""
    _begin(drive_state, command, load_coef, dt, out)
    for r in range(drive_state.shape[0]):
        drive_state[r, W] = max(command[r], 0.0)
    battery.step(battery_state, 0.0, battery.terminal_voltage(battery_state, 0.0, battery_params, table), dt,
                 battery_params)
    _finish(drive_state, battery_state, dt, battery_params, table, out)
    for r in range(drive_state.shape[0]):
        out[r] = 0.0


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def advance_first_order(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table, out):
    """advance_propulsion at level first_order (eq. 1.17)."""
    n = drive_state.shape[0]
    _begin(drive_state, command, load_coef, dt, out)
    _first_order(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table,
                 out[n + 4:2 * n + 4])
    _finish(drive_state, battery_state, dt, battery_params, table, out)


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def advance_averaged(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table, out):
    """advance_propulsion at level averaged (sector-averaged motors)."""
    n = drive_state.shape[0]
    _begin(drive_state, command, load_coef, dt, out)
    _averaged(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table,
              out[n + 4:2 * n + 4])
    _finish(drive_state, battery_state, dt, battery_params, table, out)


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def advance_switching(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table, out):
    """advance_propulsion at level switching (three-phase motors, commutation resolved)."""
    n = drive_state.shape[0]
    _begin(drive_state, command, load_coef, dt, out)
    _switching(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table,
               out[n + 4:2 * n + 4])
    _finish(drive_state, battery_state, dt, battery_params, table, out)


@njit(cache=True, _nrt=False, error_model="numpy")
def advance_propulsion(level, drive_state, battery_state, command, load_coef, dt, drive_params, battery_params,
                       table, out):
    """Advance the drive chain by dt (s) at a fidelity level; see the module docstring for the layout.

    command: throttle 0..1 per rotor (mechanical: rotor speed, rad/s). Raises ValueError on a
    non-finite command or load, or a non-positive dt, before touching the state, and if the drive
    state comes out non-finite. Compiling it compiles every level: the plant calls the one of its
    level (advance_mechanical ... advance_switching, same arguments without the level), so a run
    compiles only that one.
    """
    if level == MECHANICAL:
        advance_mechanical(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table,
                           out)
    elif level == FIRST_ORDER:
        advance_first_order(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table,
                            out)
    elif level == AVERAGED:
        advance_averaged(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table,
                         out)
    else:
        advance_switching(drive_state, battery_state, command, load_coef, dt, drive_params, battery_params, table,
                          out)
