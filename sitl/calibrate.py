"""`sitl calibrate`: motor, ESC and propeller of an airframe fitted to thrust-stand files.

Model (the averaged level's steady state, thrust_stand.steady_motor; seed 1 eq. 7, 11, 25, 26):
- k_e from the nameplate KV (per phase, k_e = 60 / (2 pi KV) / 2; line = 2 k_e), not fitted:
  without a duty measurement the data cannot separate k_e from the ESC's duty scale and R
  (k_e -> s k_e, duty -> s duty, R -> s^2 R leaves every measured quantity unchanged).
- fitted to the relative rpm and DC-current residuals of every steady row of every file together
  (MOTOR_NAMES): R (phase to phase), Coulomb friction M_f, viscous damping B, the ESC's quiescent
  draw, the PWM ripple resistance R_r (bldc_motor.pwm_ripple_loss, the voltage-dependent loss), and
  the ESC's throttle-to-duty map, piecewise linear and monotone through DUTY_KNOTS, at most full
  duty (written as the airframe's 11-point duty_curve, which interpolates the same way).
- one supply voltage: R is held (ASSUMED copper_loss_if_unidentified): with the ESC map free, the
  drop R i (a function of the throttle at one voltage) is absorbed in the map; files at supply
  voltages apart identify it (equal throttle, equal duty). R_r is then identified only by the
  shape of its loss over one sweep, V^2 (d (1 - d))^2, vanishing at full duty, against the
  speed-dependent losses: its standard error says how well. Data ending below full throttle: duty 1
  at throttle 1 (ASSUMED full_duty_below_throttle).
- propeller (per propeller): static C_T and C_P as Reynolds-number laws C = C_ref (rpm / rpm_ref)^k
  (k >= 0 for C_T). C_T by least squares on the measured thrust at the measured rpm (independent of
  the motor); C_P from the stand's torque when the file has it, else with the motor fit. Written as
  table rows from the lowest fitted rpm to RPM_ROW_TOP x the highest, held constant outside them
  (propeller.py holds end rows): below the lowest fitted rpm nothing is extrapolated.
- weights: thrust and torque residuals with a noise floor of LOAD_CELL_FLOOR of the file's largest
  reading (load cells are specified in % of full scale), so that the lowest rows, a few gram-force,
  do not set the law.

Every assumed value (ASSUMED, and k_e, inductance, PWM frequency, R range, air density) is in the
output. Uncertainties: standard errors from the Jacobian at the solution, scaled by the residual
variance. A parameter is reported not identifiable when it sits on a bound or its standard error
exceeds its value.
"""
from __future__ import annotations

import math
import re
import shlex
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np

from .airframe import parse_airframe, read_text_file

# scipy.optimize and the compiled models (numba) are imported where they are used: the command
# line's parser imports this module for its arguments, and a cold run's second core starts only
# once the parser is built (sitl/compile_ahead.py)
if TYPE_CHECKING:
    from .stand_csv import StandFile

DUTY_KNOTS = np.array([0.0, 0.2, 0.5, 0.8, 1.0])   # points of the 11-point duty_curve: it holds the map exactly
MOTOR_NAMES = ("phase_to_phase_resistance_ohm", "friction_torque_n_m", "viscous_damping_n_m_s_rad",
               "quiescent_current_a", "pwm_ripple_resistance_ohm") + tuple(f"duty_at_{t:g}" for t in DUTY_KNOTS)
ASSUMED = {
    "pwm_frequency_hz": 24000.0,            # BLHeli_S / BLHeli_32 / AM32 default; only R_r / (L f)^2 is identified
    "electrical_time_constant_s": 2.0e-4,   # L = tau_e R (outrunners 0.1-0.5 ms); not identifiable from steady data
    "copper_loss_range": (0.005, 0.30),     # R range: copper loss at the highest-current row, fraction of its power
    "copper_loss_if_unidentified": 0.05,    # R held there when the data cannot identify it (a drive near 85 %
                                            # efficiency at full load, about a third of its loss copper)
    "full_duty_below_throttle": 0.95,       # data ending below this throttle: duty 1 at throttle 1 (a calibrated ESC)
    "loss_power_limit": 0.30,               # M_f w and B w^2 at the fastest row below this fraction of its power
    "load_cell_floor": 0.01,                # thrust/torque noise floor, fraction of the file's largest reading
    "relative_sigma": 0.01,                 # rpm, current, thrust, torque: relative measurement error
    "voltage_spread_for_r": 0.10,           # files' voltages this far apart identify R (with the ESC map free)
    "ramp_bins": 30,                        # a long ramp is averaged into this many throttle bins
}
RPM_ROW_TOP = 1.3
RPM_ROWS = 6
CT_EXPONENT_BOUNDS = (0.0, 0.5)
CP_EXPONENT_BOUNDS = (-0.25, 0.25)


def _sea_level_density() -> float:
    from .atmosphere import isa
    return float(isa(0.0)[2])


@dataclass
class Rig:
    """What the user states about the motor and propeller, and the assumed values."""
    kv_rpm_v: float
    poles: int
    diameter_m: float
    blades: int = 2
    rho: float = field(default_factory=_sea_level_density)
    inductance_h: float | None = None       # None: tau_e R
    pwm_frequency_hz: float = ASSUMED["pwm_frequency_hz"]

    @property
    def k_e(self) -> float:
        return 60.0 / (2.0 * math.pi * self.kv_rpm_v) / 2.0

    def inductance(self, r_ll: float) -> float:
        return self.inductance_h if self.inductance_h else ASSUMED["electrical_time_constant_s"] * r_ll


@dataclass
class PropellerLaw:
    """Static C_T, C_P = ref (rpm / rpm_ref)^exp between rpm_lo and rpm_hi, held outside."""
    rpm_ref: float
    rpm_lo: float
    rpm_hi: float
    ct: tuple = (0.1, 0.0)
    cp: tuple = (0.05, 0.0)
    ct_std: tuple = (0.0, 0.0)
    cp_std: tuple = (0.0, 0.0)
    cp_from_torque: bool = False

    def rows_rpm(self) -> np.ndarray:
        return np.geomspace(self.rpm_lo, self.rpm_hi * RPM_ROW_TOP, RPM_ROWS)

    def table(self, coef) -> np.ndarray:
        """The law at rows_rpm (what the airframe's propeller table holds)."""
        return coef[0] * (self.rows_rpm() / self.rpm_ref) ** coef[1]

    def thrust_coefficient(self, rpm) -> np.ndarray:
        return np.interp(rpm, self.rows_rpm(), self.table(self.ct))

    def power_coefficient(self, rpm, cp=None) -> np.ndarray:
        return np.interp(rpm, self.rows_rpm(), self.table(self.cp if cp is None else cp))


def _q(rho, rpm, d):
    return rho * (np.asarray(rpm) / 60.0) ** 2 * d ** 4


def _floor_sigma(values: np.ndarray) -> np.ndarray:
    return np.hypot(ASSUMED["relative_sigma"] * values, ASSUMED["load_cell_floor"] * values.max())


def _law_fit(rpm, measured, scale, law: PropellerLaw, exponent_bounds):
    """(ref, exp), their standard errors: least squares on measured = law(rpm) scale / sigma."""
    sigma = _floor_sigma(measured)
    rows = law.rows_rpm()

    def res(x):
        return (np.interp(rpm, rows, x[0] * (rows / law.rpm_ref) ** x[1]) * scale - measured) / sigma

    from scipy.optimize import least_squares

    x0 = [float(np.median(measured / scale)), 0.5 * sum(exponent_bounds)]
    sol = least_squares(res, x0, bounds=([1e-4, exponent_bounds[0]], [2.0, exponent_bounds[1]]))
    return tuple(sol.x.tolist()), tuple(_std_errors(sol).tolist())


def _std_errors(sol) -> np.ndarray:
    dof = max(len(sol.fun) - len(sol.x), 1)
    s2 = float(sol.fun @ sol.fun) / dof
    cov = np.linalg.pinv(sol.jac.T @ sol.jac) * max(s2, 1e-30)
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def fit_propeller(rows: list[dict], rig: Rig) -> PropellerLaw:
    """Static C_T (and C_P when every row has a torque) of one propeller from its rows."""
    rpm = np.array([r["rpm"] for r in rows])
    law = PropellerLaw(rpm_ref=float(np.exp(np.mean(np.log(rpm)))), rpm_lo=float(rpm.min()),
                       rpm_hi=float(rpm.max()))
    q = _q(rig.rho, rpm, rig.diameter_m)
    law.ct, law.ct_std = _law_fit(rpm, np.array([r["thrust_n"] for r in rows]), q, law, CT_EXPONENT_BOUNDS)
    if all(r["torque_nm"] is not None for r in rows):
        law.cp, law.cp_std = _law_fit(rpm, np.array([r["torque_nm"] for r in rows]),
                                      q * rig.diameter_m / (2.0 * math.pi), law, CP_EXPONENT_BOUNDS)
        law.cp_from_torque = True
    return law


def duty_of(knots, throttle) -> float:
    """The ESC map: duty linear between DUTY_KNOTS (as esc.throttle_to_duty between curve points)."""
    return float(min(np.interp(throttle, DUTY_KNOTS, knots), 1.0))


def motor_row(theta, rig: Rig) -> np.ndarray:
    """A drive_params row (propulsion.py columns) of the motor parameters theta (MOTOR_NAMES)."""
    from . import propulsion
    from .bldc_motor import ripple_coefficient

    p = np.zeros(propulsion.DRIVE_PARAM_SIZE)
    r_ll = theta[0]
    p[propulsion.R_PH] = 0.5 * r_ll
    p[propulsion.L_PH] = 0.5 * rig.inductance(r_ll)
    p[propulsion.KE] = rig.k_e
    p[propulsion.POLE_PAIRS] = rig.poles // 2
    p[propulsion.FRICTION] = theta[1]
    p[propulsion.DAMPING] = theta[2]
    p[propulsion.QUIESCENT] = theta[3]
    p[propulsion.RIPPLE] = ripple_coefficient(theta[4], rig.inductance(r_ll), rig.pwm_frequency_hz)
    return p


def predict_rows(theta, law: PropellerLaw, rows, rig: Rig, cp=None) -> np.ndarray:
    """[rpm, DC current, thrust N, shaft torque N m] of the model at each row's throttle and
    measured bus voltage."""
    from .thrust_stand import steady_motor

    p = motor_row(theta, rig)
    knots = theta[5:5 + len(DUTY_KNOTS)]
    d = rig.diameter_m
    rows_rpm = law.rows_rpm()
    cp_rows = law.table(law.cp if cp is None else cp) / (2.0 * math.pi) * rig.rho * d ** 5 / 3600.0

    def shaft(w):
        rpm = w * 30.0 / math.pi
        return float(np.interp(rpm, rows_rpm, cp_rows)) * rpm * rpm

    out = []
    for r in rows:
        w, i_dc, _ = steady_motor(p, duty_of(knots, r["throttle"]), r["voltage_v"], shaft)
        rpm = w * 30.0 / math.pi
        out.append((rpm, i_dc, float(law.thrust_coefficient(rpm) * _q(rig.rho, rpm, d)), float(shaft(w))))
    return np.array(out)


@dataclass
class Calibration:
    rig: Rig
    theta: np.ndarray
    std: np.ndarray
    status: dict                 # name -> "fitted" or why it is not identifiable / held
    laws: dict                   # propeller key -> PropellerLaw
    files: list                  # [(StandFile, propeller key)]
    rms_residual_pct: float
    assumed: dict = field(default_factory=dict)

    @property
    def params(self) -> dict:
        return dict(zip(MOTOR_NAMES, self.theta.tolist()))

    def duty_curve(self) -> list[float]:
        from .esc import CURVE_POINTS
        knots = self.theta[5:5 + len(DUTY_KNOTS)]
        return [duty_of(knots, t) for t in np.linspace(0.0, 1.0, CURVE_POINTS)]


def _r_range(rows) -> tuple[float, float, float]:
    top = max(rows, key=lambda r: r["current_a"])
    r_of = top["voltage_v"] / top["current_a"]          # copper loss fraction f: R = f V / I at the top row
    lo, hi = ASSUMED["copper_loss_range"]
    return lo * r_of, hi * r_of, ASSUMED["copper_loss_if_unidentified"] * r_of


def _initial_knots(rows, rig: Rig, r_ll: float) -> np.ndarray:
    duty = [min((2.0 * rig.k_e * r["rpm"] * math.pi / 30.0 + r_ll * r["current_a"]) / r["voltage_v"], 1.0)
            for r in rows]
    thr = np.array([r["throttle"] for r in rows])
    basis = np.column_stack([np.interp(thr, DUTY_KNOTS, np.eye(len(DUTY_KNOTS))[k]) for k in range(len(DUTY_KNOTS))])
    knots = np.linalg.lstsq(basis, np.array(duty), rcond=None)[0]
    return np.clip(np.maximum.accumulate(knots), 0.0, 1.0)


def calibrate(files: list[StandFile], rig: Rig, propeller_of: list[str] | None = None,
              fixed_motor: np.ndarray | None = None) -> Calibration:
    """Fit the motor (shared by every file) and each propeller (files with the same key in
    propeller_of share one; default: all one propeller). fixed_motor: hold the motor and ESC at
    these MOTOR_NAMES values and fit the propellers only (another propeller on a known motor).
    R is held at ASSUMED copper_loss_if_unidentified when the data cannot identify it."""
    propeller_of = propeller_of or ["propeller"] * len(files)
    if fixed_motor is not None:
        return _fit(files, rig, propeller_of, dict(enumerate(np.asarray(fixed_motor, float))),
                    "held (the calibrated motor)")
    volts = [f.voltage_v for f in files]
    hold, why = {}, {}
    r_held = _r_range([r for f in files for r in _fit_rows(f)])[2]
    held_r = (f"held at {r_held:.4g} Ohm (assumed: copper loss {100 * ASSUMED['copper_loss_if_unidentified']:.0f} % "
              f"of the power at the highest-current row)")
    if max(volts) <= (1.0 + ASSUMED["voltage_spread_for_r"]) * min(volts):
        hold[0], why[0] = r_held, ("not identifiable: every file at one supply voltage (the ESC map absorbs "
                                   "R i, a function of the throttle); " + held_r)
    if max(r["throttle"] for f in files for r in f.rows) < ASSUMED["full_duty_below_throttle"]:
        hold[len(MOTOR_NAMES) - 1] = 1.0     # the fraction of the rest the last knot adds: duty 1 at throttle 1
        why[len(MOTOR_NAMES) - 1] = ("held at 1 (assumed: a calibrated ESC gives full duty at full throttle; the "
                                     "data end below it)")
    cal = _fit(files, rig, propeller_of, hold, why)
    if 0 not in hold and cal.status[MOTOR_NAMES[0]] != "fitted":
        why[0] = f"{cal.status[MOTOR_NAMES[0]]} in the free fit; {held_r}"
        cal = _fit(files, rig, propeller_of, {**hold, 0: r_held}, why)
    return cal


def _cp_guess(p_el, n, rig):
    return float(np.median(0.6 * p_el / (rig.rho * n ** 3 * rig.diameter_m ** 5)))


def _fit(files, rig: Rig, propeller_of: list[str], hold: dict, why) -> Calibration:
    """One least-squares fit with the motor parameters of ``hold`` (index -> value) held; ``why``:
    index -> the reason shown (or one reason for all)."""
    keys = list(dict.fromkeys(propeller_of))
    groups = {k: [r for f, p in zip(files, propeller_of) if p == k for r in _fit_rows(f)] for k in keys}
    all_rows = [r for k in keys for r in groups[k]]
    laws = {k: fit_propeller(groups[k], rig) for k in keys}
    r_lo, r_hi, r_held = _r_range(all_rows)
    fastest = max(all_rows, key=lambda r: r["rpm"])
    w_top = fastest["rpm"] * math.pi / 30.0
    p_top = fastest["voltage_v"] * fastest["current_a"] * ASSUMED["loss_power_limit"]
    i_min = min(r["current_a"] for r in all_rows)
    nk = len(DUTY_KNOTS)
    lower = np.r_[r_lo, 0.0, 0.0, 0.0, 0.0, np.zeros(nk)]
    upper = np.r_[r_hi, p_top / w_top, p_top / w_top ** 2, i_min, 100.0 * r_hi, np.ones(nk)]
    theta0 = np.r_[r_held, 0.1 * upper[1], 0.1 * upper[2], 0.2 * i_min, 0.0, _initial_knots(all_rows, rig, r_held)]
    for i, v in hold.items():
        theta0[i] = v
    free = np.array([i not in hold for i in range(len(MOTOR_NAMES))])
    status = {k: "fitted" for k in MOTOR_NAMES}
    for i in hold:
        status[MOTOR_NAMES[i]] = why if isinstance(why, str) else why.get(i, "held")
    # the duty knots are fitted as the first duty and the fraction of the remaining range each next
    # knot adds (all in [0, 1]): a monotone map that never exceeds full duty
    lo_u, hi_u = lower.copy(), upper.copy()
    cp_free = [k for k in keys if not laws[k].cp_from_torque]
    n_m = int(free.sum())
    u0 = _to_fractions(theta0)

    def unpack(x):
        u = u0.copy()
        u[free] = x[:n_m]
        return _from_fractions(u), {k: (x[n_m + 2 * i], x[n_m + 2 * i + 1]) for i, k in enumerate(cp_free)}

    meas = {k: np.array([(r["rpm"], r["current_a"]) for r in groups[k]]) for k in keys}

    def residuals(x):
        th, cps = unpack(x)
        return np.concatenate([((predict_rows(th, laws[k], groups[k], rig, cps.get(k))[:, :2] - meas[k]) / meas[k]).ravel()
                               for k in keys]) / ASSUMED["relative_sigma"]

    cp0 = []
    for k in cp_free:
        n = np.array([r["rpm"] for r in groups[k]]) / 60.0
        p_el = np.array([r["voltage_v"] * r["current_a"] for r in groups[k]])
        cp0 += [_cp_guess(p_el, n, rig), 0.0]
    lo_x = np.r_[lo_u[free], [1e-3, CP_EXPONENT_BOUNDS[0]] * len(cp_free)]
    hi_x = np.r_[hi_u[free], [1.0, CP_EXPONENT_BOUNDS[1]] * len(cp_free)]
    x0 = np.clip(np.r_[u0[free], cp0], lo_x, hi_x)
    x_scale = np.r_[np.maximum((hi_x - lo_x)[:n_m] * 0.05, 1e-9), [0.01, 0.05] * len(cp_free)]
    cov = np.zeros((len(x0), len(x0)))
    if len(x0):
        from scipy.optimize import least_squares
        sol = least_squares(residuals, x0, bounds=(lo_x, hi_x), x_scale=x_scale, xtol=1e-8, ftol=1e-8)
        x, fun = sol.x, sol.fun
        dof = max(len(fun) - len(x), 1)
        cov = np.linalg.pinv(sol.jac.T @ sol.jac) * max(float(fun @ fun) / dof, 1e-30)
    else:
        x, fun = x0, residuals(x0)
    theta, cps = unpack(x)
    theta[np.abs(theta) < 1e-9 * np.maximum(upper, 1e-300)] = 0.0     # a bound, not round-off
    u = _to_fractions(theta)
    # standard errors of the motor parameters through the fraction transform (numerical Jacobian)
    full = np.zeros((len(MOTOR_NAMES), len(MOTOR_NAMES)))
    idx = np.flatnonzero(free)
    full[np.ix_(idx, idx)] = cov[:n_m, :n_m]
    jac_t = np.column_stack([(_from_fractions(u + h * e) - _from_fractions(u - h * e)) / (2 * h)
                             for e, h in zip(np.eye(len(u)), 1e-7 * np.maximum(np.abs(u), 1e-3))])
    std = np.sqrt(np.maximum(np.diag(jac_t @ full @ jac_t.T), 0.0))
    for i in idx:
        span = max(hi_u[i] - lo_u[i], 1e-12)
        if min(u[i] - lo_u[i], hi_u[i] - u[i]) <= 1e-4 * span and not (i > 5 and u[i] >= hi_u[i] - 1e-4 * span):
            side = "lower" if u[i] - lo_u[i] < hi_u[i] - u[i] else "upper"
            status[MOTOR_NAMES[i]] = f"not identifiable: at its {side} bound"
        elif std[i] > abs(theta[i]):
            status[MOTOR_NAMES[i]] = "not identifiable: its standard error exceeds its value"
    sd_x = np.sqrt(np.maximum(np.diag(cov), 0.0))
    for i, k in enumerate(cp_free):
        laws[k].cp = tuple(float(v) for v in cps[k])
        laws[k].cp_std = tuple(float(v) for v in sd_x[n_m + 2 * i:n_m + 2 * i + 2])
    return Calibration(rig, theta, std, status, laws, list(zip(files, propeller_of)),
                       float(np.sqrt(np.mean(fun ** 2))) * ASSUMED["relative_sigma"] * 100.0,
                       {**ASSUMED, "r_range_ohm": (r_lo, r_hi), "r_if_unidentified_ohm": r_held})


def _to_fractions(theta) -> np.ndarray:
    """Motor vector with the duty knots as (first duty, fraction of the rest each next knot adds)."""
    u = np.array(theta, float)
    k = u[5:5 + len(DUTY_KNOTS)].copy()
    for i in range(1, len(k)):
        u[5 + i] = (k[i] - k[i - 1]) / (1.0 - k[i - 1]) if k[i - 1] < 1.0 else 0.0
    return u


def _from_fractions(u) -> np.ndarray:
    theta = np.array(u, float)
    for i in range(1, len(DUTY_KNOTS)):
        theta[5 + i] = theta[4 + i] + u[5 + i] * (1.0 - theta[4 + i])
    return theta


def _fit_rows(f: StandFile) -> list[dict]:
    from .stand_csv import bin_by_throttle
    return bin_by_throttle(f.rows, ASSUMED["ramp_bins"])


# --- per-row comparison, validation ------------------------------------------------------------
def row_table(cal: Calibration, rows: list[dict], law: PropellerLaw) -> list[dict]:
    """Measured against modelled rpm, DC current, thrust (and torque when measured) at each row."""
    pred = predict_rows(cal.theta, law, rows, cal.rig)
    out = []
    for r, (rpm, cur, thrust, torque) in zip(rows, pred):
        q = {"file": r["file"], "line": r["line"], "esc_us": r["esc_us"], "throttle": r["throttle"],
             "voltage_v": r["voltage_v"], "rpm_measured": r["rpm"], "rpm_model": rpm,
             "current_measured_a": r["current_a"], "current_model_a": cur, "thrust_measured_n": r["thrust_n"],
             "thrust_model_n": thrust}
        if r["torque_nm"] is not None:
            q.update(torque_measured_nm=r["torque_nm"], torque_model_nm=torque)
        for k in ("rpm", "current", "thrust", "torque"):
            m = q.get(f"{k}_measured" + {"rpm": "", "current": "_a", "thrust": "_n", "torque": "_nm"}[k])
            if m is not None:
                mod = q[f"{k}_model" + {"rpm": "", "current": "_a", "thrust": "_n", "torque": "_nm"}[k]]
                q[f"{k}_error_pct"] = 100.0 * (mod / m - 1.0) if m else float("nan")
        out.append(q)
    return out


def worst(points: list[dict]) -> dict:
    """Largest |error| (%) of rpm, current and thrust over the rows."""
    return {k: max(abs(p[f"{k}_error_pct"]) for p in points) for k in ("rpm", "current", "thrust")}


def validate_other_propeller(cal: Calibration, fit_file: StandFile, check_files: list[StandFile]):
    """Another propeller on the calibrated motor: its C_T, C_P refitted on fit_file with the motor and
    ESC held, then check_files predicted. Returns (refit Calibration, fit rows, [check rows])."""
    other = calibrate([fit_file], cal.rig, fixed_motor=cal.theta)
    law = other.laws["propeller"]
    return other, row_table(other, fit_file.rows, law), [row_table(other, f.rows, law) for f in check_files]


# --- first-order equivalent (seed 2 eq. 1.17) ---------------------------------------------------
def first_order_equivalent(airframe, throttles=np.linspace(0.2, 1.0, 9), hover_throttle: float = 0.5) -> dict:
    """Seed-2 eq. 1.17 coefficients that mimic an airframe's averaged level on its full battery:
    C_R, w_b by least squares on the steady speeds; T_m from the 63 % time of a throttle step
    around hover; the drive efficiency (shaft / battery power) at hover."""
    from . import propulsion
    from .atmosphere import isa
    from .propeller import build_propeller, thrust_torque
    from .thrust_stand import run_thrust_stand

    rows = run_thrust_stand(airframe, throttles, use_battery=True, fidelity="averaged")
    w = np.array([r["rpm"] for r in rows]) * math.pi / 30.0
    slope, offset = np.polyfit(throttles, w, 1)
    hover = run_thrust_stand(airframe, [hover_throttle], use_battery=True, fidelity="averaged")[0]
    model = propulsion.build_propulsion(airframe, "averaged")
    prop = build_propeller(airframe)
    ds = propulsion.initial_drive_state(model)[:1]
    bs = propulsion.initial_battery_state(model)
    out = np.zeros(6)
    load = np.zeros(1)
    dt = 1e-3
    rho = float(isa(0.0)[2])
    trace = []
    for k in range(3000):
        thr = hover_throttle if k < 1500 else hover_throttle + 0.1
        wk = max(ds[0, 0], 1.0)
        load[0] = thrust_torque(wk, 0.0, rho, prop.scalars, prop.speed_rpm, prop.advance_ratio, prop.ct,
                                prop.cp)[1] / wk ** 2
        propulsion.advance_propulsion(model.level, ds, bs, np.array([thr]), load, dt, model.drive_params[:1],
                                      model.battery_params, model.table, out)
        trace.append(ds[0, 0])
    w0, w1 = trace[1499], trace[-1]
    k63 = next(k for k in range(1500, 3000) if trace[k] >= w0 + 0.632 * (w1 - w0))
    return {"throttle_to_speed_slope_rad_s": slope, "throttle_to_speed_offset_rad_s": offset,
            "time_constant_s": (k63 - 1499) * dt, "drive_efficiency": hover["efficiency"]}


# --- the airframe file ---------------------------------------------------------------------------
MARK_BEGIN = "# >>> sitl calibrate"
MARK_END = "# <<< sitl calibrate"
REPLACED = ("propeller", "motor", "esc")


def default_base(diameter_m: float) -> Path:
    """The shipped airframe with a motor section whose propeller is nearest in diameter."""
    from .airframe import load_airframe, shipped_airframes
    best = None
    for path in shipped_airframes():
        a = load_airframe(path)
        if "motor" in a.sections and a.propeller["model"] == "table":
            gap = abs(math.log(a.propeller["diameter_m"] / diameter_m))
            if best is None or gap < best[0]:
                best = (gap, path)
    return best[1]


def _rows_text(tab) -> str:
    return "[\n" + "".join("    [" + ", ".join(f"{v:.4g}" for v in r) + "],\n" for r in tab) + "]"


def sections(cal: Calibration, base) -> dict:
    """The [motor], [esc] and [propeller] sections (TOML text) of the calibration. The propeller's
    advance-ratio dependence, which static data do not hold, is the base's: its table's columns
    relative to its J = 0 column (its middle row)."""
    p = cal.params
    rig = cal.rig
    law = cal.laws[next(iter(cal.laws))]
    bp = base.propeller
    if bp["model"] == "table":
        mid = len(bp["speed_rpm"]) // 2
        adv = list(bp["advance_ratio"])
        ct_shape = np.array(bp["thrust_coefficient"][mid]) / bp["thrust_coefficient"][mid][0]
        cp_shape = np.array(bp["power_coefficient"][mid]) / bp["power_coefficient"][mid][0]
    else:
        adv, ct_shape, cp_shape = [0.0], np.ones(1), np.ones(1)
    rows = law.rows_rpm()
    ct = [c * ct_shape for c in law.table(law.ct)]
    cp = [c * cp_shape for c in law.table(law.cp)]
    inertia = bp.get("rotor_inertia_kg_m2")
    motor = ["[motor]", f"phase_to_phase_resistance_ohm = {p['phase_to_phase_resistance_ohm']:.4g}",
             f"phase_to_phase_inductance_h = {rig.inductance(p['phase_to_phase_resistance_ohm']):.3g}",
             f"back_emf_constant_v_s_rad = {rig.k_e:.6g}   # nameplate {rig.kv_rpm_v:g} KV",
             f"pole_count = {rig.poles}",
             f"viscous_damping_n_m_s_rad = {p['viscous_damping_n_m_s_rad']:.4g}",
             f"friction_torque_n_m = {p['friction_torque_n_m']:.4g}",
             f"pwm_ripple_resistance_ohm = {p['pwm_ripple_resistance_ohm']:.4g}"]
    esc = ["[esc]", "throttle_dead_band = 0.0",
           "duty_curve = [" + ", ".join(f"{d:.4f}" for d in cal.duty_curve()) + "]",
           f"quiescent_current_a = {p['quiescent_current_a']:.4f}", f"pwm_frequency_hz = {rig.pwm_frequency_hz:g}"]
    prop = ["[propeller]", 'model = "table"', f"diameter_m = {rig.diameter_m:g}", f"blade_count = {rig.blades}",
            "speed_rpm = [" + ", ".join(f"{r:.1f}" for r in rows) + "]",
            "advance_ratio = [" + ", ".join(f"{a:g}" for a in adv) + "]",
            "thrust_coefficient = " + _rows_text(ct), "power_coefficient = " + _rows_text(cp)]
    if inertia is not None:
        prop.append(f"rotor_inertia_kg_m2 = {inertia:g}   # the base airframe's")
    return {"motor": "\n".join(motor), "esc": "\n".join(esc), "propeller": "\n".join(prop)}


def _split_sections(text: str) -> list[tuple[str | None, str]]:
    """(section name or None for the preamble, its text) in file order ([[x]] blocks by name x)."""
    out, name, buf = [], None, []
    for line in text.splitlines(keepends=True):
        m = re.match(r"^\s*\[\[?\s*([A-Za-z0-9_.]+)\s*\]\]?\s*(#.*)?$", line)
        if m:
            out.append((name, "".join(buf)))
            name, buf = m.group(1), []
        buf.append(line)
    out.append((name, "".join(buf)))
    return out


def _set_key(block: str, key: str, value: str) -> str:
    line = f"{key} = {value}"
    pat = re.compile(rf"^{re.escape(key)}\s*=.*$", re.M)
    if pat.search(block):
        return pat.sub(lambda _: line, block, count=1)
    head, _, rest = block.partition("\n")
    return f"{head}\n{line}\n{rest}"


def airframe_text(cal: Calibration, base_path: Path, name: str, command: str, summary: list[str]) -> str:
    """The base airframe with its [propeller], [motor], [esc] replaced, [airframe] renamed and a
    marked header block (the command and its summary) at the top."""
    base_text = read_text_file(base_path)


    base = parse_airframe(tomllib.loads(base_text), base_path)
    new = sections(cal, base)
    parts, seen = [], set()
    for sec, block in _split_sections(base_text):
        if sec is None:
            lines = block.splitlines(keepends=True)
            if MARK_BEGIN in block:
                i = next(k for k, s in enumerate(lines) if s.startswith(MARK_BEGIN))
                j = next(k for k, s in enumerate(lines) if s.startswith(MARK_END))
                lines = lines[:i] + lines[j + 1:]
            header = [MARK_BEGIN + " (written by the command below; rerun it rather than edit these sections)\n",
                      *(f"# {s}\n" if s else "#\n" for s in [command, *summary]), MARK_END + "\n"]
            block = "".join(header + lines)
        elif sec in REPLACED:
            seen.add(sec)
            trail = "\n" if block.endswith("\n\n") else ""
            block = new[sec] + "\n" + trail
        elif sec == "airframe":
            block = _set_key(block, "name", f'"{name}"')
            block = _set_key(block, "source", '"motor/ESC/propeller: sitl calibrate (see the header)"')
        parts.append(block)
    text = "".join(parts)
    for sec in REPLACED:
        if sec not in seen:
            text = text.rstrip("\n") + "\n\n" + new[sec] + "\n"
    return text


def with_first_order(text: str, path: Path) -> str:
    """The text with its [propulsion] first-order keys refitted to its own averaged level (if the
    base carried them)."""


    keys = first_order_equivalent(parse_airframe(tomllib.loads(text), path))
    parts = []
    for sec, block in _split_sections(text):
        if sec == "propulsion":
            for k, v in keys.items():
                if re.search(rf"^{k}\s*=", block, re.M):
                    block = _set_key(block, k, f"{v:.4g}")
        parts.append(block)
    return "".join(parts)


# --- output ----------------------------------------------------------------------------------------
def assumptions(cal: Calibration) -> list[str]:
    rig, a = cal.rig, cal.assumed
    r_lo, r_hi = a["r_range_ohm"]
    ind = (f"L = {rig.inductance_h:g} H (given)" if rig.inductance_h else
           f"L = tau_e R, tau_e = {a['electrical_time_constant_s'] * 1e3:g} ms (assumed; not identifiable from "
           f"steady data): {rig.inductance(cal.params['phase_to_phase_resistance_ohm']):.3g} H")
    return [f"k_e = {rig.k_e:.6g} V s/rad per phase from the nameplate {rig.kv_rpm_v:g} KV (not fitted); "
            f"{rig.poles} poles",
            f"PWM frequency {rig.pwm_frequency_hz:g} Hz (assumed; only R_r / (L f)^2 is identified)", ind,
            f"R range {r_lo:.4g}-{r_hi:.4g} Ohm (copper loss {100 * a['copper_loss_range'][0]:g}-"
            f"{100 * a['copper_loss_range'][1]:g} % of the power at the highest-current row)",
            f"M_f w and B w^2 at the fastest row at most {100 * a['loss_power_limit']:g} % of its power; "
            "quiescent draw at most the smallest current",
            f"air density {rig.rho:.4f} kg/m^3 (ISA sea level; the stand's site is not in the files)",
            f"measurement errors {100 * a['relative_sigma']:g} % (relative); thrust and torque noise floor "
            f"{100 * a['load_cell_floor']:g} % of the file's largest reading",
            "ESC map piecewise linear through throttles " + ", ".join(f"{t:g}" for t in DUTY_KNOTS) +
            ", monotone, at most full duty; ramps averaged into "
            f"{a['ramp_bins']} throttle bins",
            f"static C_T, C_P = C_ref (rpm/rpm_ref)^k (Reynolds-number law; C_T k in {CT_EXPONENT_BOUNDS}, C_P k in "
            f"{CP_EXPONENT_BOUNDS}), held constant outside the table rows (lowest fitted rpm to "
            f"{RPM_ROW_TOP:g} x the highest)",
            "propeller's advance-ratio dependence and rotor inertia: the base airframe's (static data hold neither)"]


def summary_lines(cal: Calibration) -> list[str]:
    """Short lines for the airframe's header: data, parameters, worst residuals."""
    out = ["data: " + ", ".join(f"{f.path.name} ({f.voltage_v:.2f} V, {len(f.rows)} rows, {len(f.dropped)} dropped)"
                                for f, _ in cal.files)]
    out.append("fitted: " + ", ".join(f"{k} {v:.4g} +- {s:.2g}" for k, v, s in zip(MOTOR_NAMES[:5], cal.theta, cal.std)
                                      if cal.status[k] == "fitted"))
    out.append("not identifiable / held: " + "; ".join(f"{k} {v:.4g}" for k, v in cal.params.items()
                                                        if cal.status[k] != "fitted"))
    pts = [p for f, key in cal.files for p in row_table(cal, f.rows, cal.laws[key])]
    w = worst(pts)
    out.append(f"worst residuals: rpm {w['rpm']:.1f} %, current {w['current']:.1f} %, thrust {w['thrust']:.1f} %")
    out += ["assumed: " + s for s in assumptions(cal)]
    return out


def result_dict(cal: Calibration, validation: list[dict]) -> dict:
    return {"assumptions": assumptions(cal),
            "files": [{"file": str(f.path), "format": f.format, "columns": f.columns, "voltage_v": f.voltage_v,
                       "propeller": key, "rows_used": len(f.rows),
                       "dropped": [{"line": r["line"], "esc_us": r["esc_us"], "reason": why} for r, why in f.dropped]}
                      for f, key in cal.files],
            "parameters": {k: {"value": v, "std_error": s, "status": cal.status[k]}
                           for k, v, s in zip(MOTOR_NAMES, cal.theta.tolist(), cal.std.tolist())},
            "k_e_v_s_rad": cal.rig.k_e, "duty_curve": cal.duty_curve(),
            "propellers": {k: {"thrust_coefficient_law": {"c_ref": l.ct[0], "exponent": l.ct[1], "std_error": l.ct_std},
                               "power_coefficient_law": {"c_ref": l.cp[0], "exponent": l.cp[1], "std_error": l.cp_std,
                                                         "from_torque": l.cp_from_torque},
                               "rpm_ref": l.rpm_ref, "table_rpm": l.rows_rpm().tolist(),
                               "static_thrust_coefficient": l.table(l.ct).tolist(),
                               "static_power_coefficient": l.table(l.cp).tolist()} for k, l in cal.laws.items()},
            "rms_residual_pct": cal.rms_residual_pct,
            "points": [p for f, key in cal.files for p in row_table(cal, f.rows, cal.laws[key])],
            "validation": validation}


def _print_rows(points: list[dict], out) -> None:
    print("  file        us  thr     V   rpm meas  model  err%   I meas  model  err%   T(N) meas  model  err%", file=out)
    for q in points:
        print(f"  {q['file'][:10]:10s} {q['esc_us']:4.0f} {q['throttle']:.3f} {q['voltage_v']:5.2f} "
              f"{q['rpm_measured']:9.0f} {q['rpm_model']:6.0f} {q['rpm_error_pct']:+5.1f} {q['current_measured_a']:8.3f} "
              f"{q['current_model_a']:6.3f} {q['current_error_pct']:+5.1f} {q['thrust_measured_n']:10.3f} "
              f"{q['thrust_model_n']:6.3f} {q['thrust_error_pct']:+5.1f}"
              + (f"  Q {q['torque_error_pct']:+5.1f}" if "torque_error_pct" in q else ""), file=out)


def print_report(cal: Calibration, validation: list[dict], out=sys.stdout) -> None:
    print("files:", file=out)
    for f, key in cal.files:
        print(f"  {f.path} ({f.format}, propeller {key}): {len(f.rows)} steady rows at {f.voltage_v:.2f} V"
              + ("; torque measured" if f.has_torque else "; no torque column"), file=out)
        for r, why in f.dropped:
            print(f"    dropped line {r['line']} ({r['esc_us']:.0f} us): {why}", file=out)
    print("assumed:", file=out)
    for s in assumptions(cal):
        print(f"  {s}", file=out)
    print("parameters (+- standard error):", file=out)
    for k, v, s in zip(MOTOR_NAMES, cal.theta, cal.std):
        print(f"  {k:32s} {v:11.5g} +- {s:9.2g}  {cal.status[k]}", file=out)
    for key, law in cal.laws.items():
        print(f"  propeller {key}: static C_T = {law.ct[0]:.4f} (+- {law.ct_std[0]:.2g}) (rpm/{law.rpm_ref:.0f})^"
              f"{law.ct[1]:.3f} (+- {law.ct_std[1]:.2g}); C_P = {law.cp[0]:.4f} (+- {law.cp_std[0]:.2g}) "
              f"(rpm/{law.rpm_ref:.0f})^{law.cp[1]:.3f} (+- {law.cp_std[1]:.2g})"
              + (" from the torque" if law.cp_from_torque else " from the power balance (no torque measured)"),
              file=out)
    not_id = [k for k in MOTOR_NAMES if cal.status[k] != "fitted"]
    print("not identified by these data: " + (", ".join(not_id) if not_id else "none"), file=out)
    print(f"residuals per row (model - measured), rms of rpm and current {cal.rms_residual_pct:.2f} %:", file=out)
    pts = [p for f, key in cal.files for p in row_table(cal, f.rows, cal.laws[key])]
    _print_rows(pts, out)
    w = worst(pts)
    print(f"  worst: rpm {w['rpm']:.1f} %, current {w['current']:.1f} %, thrust {w['thrust']:.1f} %", file=out)
    for v in validation:
        print(f"validation: {v['title']}", file=out)
        _print_rows(v["points"], out)
        w = worst(v["points"])
        print(f"  worst: rpm {w['rpm']:.1f} %, current {w['current']:.1f} %, thrust {w['thrust']:.1f} %", file=out)


def plot(cal: Calibration, validation: list[dict], path: Path) -> None:
    """Measured (markers) against modelled (lines) rpm, DC current and thrust over the throttle."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    sets = [(f.path.name, row_table(cal, f.rows, cal.laws[key])) for f, key in cal.files]
    sets += [(v["label"], v["points"]) for v in validation]
    for (label, pts), color in zip(sets, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 4):
        thr = [p["throttle"] for p in pts]
        for ax, (k, unit) in zip(axes, (("rpm", ""), ("current", "_a"), ("thrust", "_n"))):
            ax.plot(thr, [p[f"{k}_measured{unit}"] for p in pts], "o", color=color, label=f"{label} measured")
            ax.plot(thr, [p[f"{k}_model{unit}"] for p in pts], "-", color=color, label=f"{label} model")
    for ax, label in zip(axes, ("rotor speed (rpm)", "DC current (A)", "thrust (N)")):
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("throttle")
    fig.suptitle("sitl calibrate: measured against modelled")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- the command ---------------------------------------------------------------------------------
def add_arguments(p) -> None:
    from . import options
    p.add_argument("csv", nargs="+", help="thrust-stand CSV files (RCbenchmark/Tyto exports or plain CSV), fitted together")
    p.add_argument("--kv", type=options.ranged_float(1.0, 1e5, "a KV (rpm/V)"), required=True, help="the motor's nameplate KV (rpm/V)")
    p.add_argument("--poles", type=options.ranged_int(2, 100, "a pole count"), required=True, help="magnet poles (e.g. 14 for a 12N14P motor)")
    p.add_argument("--diameter-m", type=options.ranged_float(0.01, 5.0, "a diameter (m)"), required=True, help="propeller diameter (m)")
    p.add_argument("--blades", type=options.ranged_int(2, 8, "a blade count"), default=2, help="propeller blade count (default 2)")
    p.add_argument("--base", type=options.nonempty, default=None,
                   help="airframe whose motor/ESC/propeller sections are replaced (default: the shipped one with the "
                        "nearest propeller diameter)")
    p.add_argument("--out", type=options.nonempty, required=True, help="the airframe file to write")
    p.add_argument("--validate", nargs="+", default=[], metavar="CSV",
                   help="files of the same motor and propeller to predict (not fitted)")
    p.add_argument("--validate-propeller", nargs="+", action="append", default=[], metavar="CSV",
                   help="another propeller on this motor: its propeller refitted on the first file (motor and ESC "
                        "kept), the others predicted (repeatable)")
    p.add_argument("--esc-range-us", type=options.ranged_float(500.0, 2500.0, "a pulse width (us)"), nargs=2, default=(1000.0, 2000.0), metavar=("LO", "HI"),
                   help="the ESC's calibrated throttle range (default 1000 2000)")
    p.add_argument("--pwm-frequency-hz", type=options.ranged_float(1000.0, 200000.0, "a PWM frequency (Hz)"), default=ASSUMED["pwm_frequency_hz"],
                   help=f"the ESC's PWM frequency (default {ASSUMED['pwm_frequency_hz']:g}, assumed)")
    p.add_argument("--inductance-h", type=options.ranged_float(1e-7, 1.0, "an inductance (H)"), default=None,
                   help="phase-to-phase inductance if known (default: tau_e R, assumed)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--plot", default=None, metavar="PNG", help="measured against modelled rpm, current, thrust")


def run_command(args) -> int:
    import json
    from .airframe import AirframeError, load_airframe, resolve_airframe_path
    from .stand_csv import StandCsvError, read_stand_csv

    rig = Rig(args.kv, args.poles, args.diameter_m, args.blades, pwm_frequency_hz=args.pwm_frequency_hz,
              inductance_h=args.inductance_h)
    try:
        if args.kv <= 0 or args.poles < 2 or args.poles % 2 or args.diameter_m <= 0 or args.blades < 1:
            raise ValueError("--kv and --diameter-m must be positive, --poles an even number >= 2, --blades >= 1")
        rng = tuple(args.esc_range_us)
        files = [read_stand_csv(p, rng) for p in args.csv]
        same = [read_stand_csv(p, rng) for p in args.validate]
        others = [[read_stand_csv(p, rng) for p in group] for group in args.validate_propeller]
        base_path = resolve_airframe_path(args.base) if args.base else default_base(args.diameter_m)
        load_airframe(base_path)
    except (StandCsvError, ValueError, OSError, AirframeError) as e:
        print(f"sitl calibrate: {e}", file=sys.stderr)
        return 2
    cal = calibrate(files, rig)
    law = cal.laws["propeller"]
    validation = [{"title": f"{f.path.name} predicted (same motor and propeller, not fitted)", "file": str(f.path),
                   "label": f"{f.path.name} (predicted)", "points": row_table(cal, f.rows, law)} for f in same]
    for group in others:
        other, fit_pts, checks = validate_other_propeller(cal, group[0], group[1:])
        ol = other.laws["propeller"]
        validation.append({"title": f"{group[0].path.name}: other propeller refitted on it (C_T {ol.ct[0]:.4f}, C_P "
                                    f"{ol.cp[0]:.4f}), motor and ESC kept", "file": str(group[0].path),
                           "label": f"{group[0].path.name} (propeller refitted)", "points": fit_pts, "refit": True})
        validation += [{"title": f"{f.path.name} predicted (that propeller, this motor)", "file": str(f.path),
                        "label": f"{f.path.name} (predicted)", "points": pts} for f, pts in zip(group[1:], checks)]
    out = Path(args.out)
    command = "sitl calibrate " + " ".join(shlex.quote(a) for a in sys.argv[sys.argv.index("calibrate") + 1:]) \
        if "calibrate" in sys.argv else "sitl calibrate (called from Python)"
    text = airframe_text(cal, base_path, out.stem, command, summary_lines(cal))
    text = with_first_order(text, out)
    out.write_text(text)
    load_airframe(out)
    if args.plot:
        plot(cal, validation, Path(args.plot))
    if args.json:
        res = result_dict(cal, validation)
        res.update(airframe=str(out), base=str(base_path))
        print(json.dumps(res))
    else:
        print_report(cal, validation)
        print(f"wrote {out} (base {base_path}: its motor, ESC and propeller sections replaced)")
    return 0
