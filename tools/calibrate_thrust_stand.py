"""Calibrate the EMAX RS2205S 2600 KV motor, its ESC map and the T5040C propeller from a1_11.csv.

`python tools/calibrate_thrust_stand.py [CSV] [--json]` (default CSV: ../shared/data/thrust_stand/
a1_11.csv) fits, prints the residual of every point and the sensitivity, and prints the TOML
blocks that airframes/quad_x_5inch.toml and airframes/tricopter_5inch.toml carry.

Data (RCbenchmark 1520, StrawsonDesign/motor_propeller_testing, MIT): ESC signal, thrust, bus
voltage at the ESC, DC current, rpm from the electrical frequency. The last two rows (1905 and
2000 us) are the bench supply's current limit (voltage collapsing to 9.4 and 8.3 V at a constant
11 A), not the motor: they are dropped, and only they.

What is fitted, and why so (docs/electrical.md has the results):
- k_e from the nameplate KV, not fitted: with no torque and no duty measurement the data cannot
  separate k_e from the ESC's duty scale and R (k_e -> s k_e, duty -> s duty, R -> s^2 R leaves
  every measured quantity unchanged), so the physical anchor is the manufacturer's KV.
- fitted to rpm and DC current of the 9 points (each residual relative): R (phase to phase),
  Coulomb friction M_f, viscous damping B, the propeller's static C_P (one value), the ESC's
  quiescent current, and the ESC's throttle-to-duty map as a cubic (4 coefficients; a linear map
  leaves an S-shaped +-4 % rpm residual), with the averaged level's steady state
  (sector-averaged, commutation included; the switching level agrees within 0.1 %).
- static C_T at 3000, 6000, 12000, 18000 rpm (linear between, the Reynolds-number rise) by linear
  least squares on the relative thrust error; C_P = cp0 + cp1 rpm (same effect), held outside
  the measured range. The propeller's advance-ratio dependence is not in these static data: the
  5-inch airframes borrow the shape of the APC 10x7 table (docs/electrical.md).
- R is not identifiable either (free, it runs to a bound; correlation ~0.98 with C_P and the
  friction): 70 mOhm, the value of 2205 2300-2600 KV motors, is taken, and refits at 50 and
  100 mOhm show what it moves (little: the residuals do not change).
- L is not identifiable from steady data: a plausible 12 uH (L/R ~ 0.2 ms, typical of 22xx
  motors) is assumed and the fit is repeated at 6 and 24 uH to show what it moves.
- air density: ISA sea level (the stand's site is not recorded); C_T and C_P scale with 1/rho.

`--voltage-loss` instead studies the voltage-dependent loss against the held-out 2S sweep (A1_7):
the model-free power difference of the two sweeps at equal rpm, then each candidate physical loss
term (LOSS_FORMS) fitted with the motor on one sweep and checked on the other, both ways, per
point (docs/electrical.md section 6). The repository holds the a1 motor and propeller at 7.4 V
and 11.1 V only (Run_This.m: file = motor letter, propeller digit, _7 / _11), so there is no third
voltage to validate a fit on both; joint fits are printed as such, not as validation.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sitl import propulsion  # noqa: E402
from sitl.atmosphere import isa  # noqa: E402
from sitl.bldc_motor import ripple_coefficient  # noqa: E402
from sitl.thrust_stand import read_rcbenchmark_csv, steady_motor  # noqa: E402

DEFAULT_CSV = ROOT.parent / "shared" / "data" / "thrust_stand" / "a1_11.csv"
KV_RPM_V = 2600.0
POLES = 14
DIAMETER_M = 0.127           # Cyclone T5040C, 5.0 x 4.0 in, 3 blades
INDUCTANCE_H = 12e-6         # phase to phase, assumed (see the module docstring)
DROPPED_US = (1905.0, 2000.0)  # bench supply current limit
RHO = isa(0.0)[2]
K_E = 60.0 / (2.0 * math.pi * KV_RPM_V) / 2.0   # per phase, seed 1 eq. 26 (line = 2 k_e)
NAMES = ("phase_to_phase_resistance_ohm", "friction_torque_n_m", "viscous_damping_n_m_s_rad",
         "power_coefficient", "power_coefficient_per_krpm", "quiescent_current_a",
         "duty_0", "duty_1", "duty_2", "duty_3", "pwm_ripple_resistance_ohm")
# bounds: what a 2205-class motor and a 30 A ESC can physically be (R of 22xx 2300-2600 KV motors is
# 40-120 mOhm; no-load loss at most ~2 A x k_i; an ESC's own draw well under 0.5 A)
# R is not identifiable from these data (with it free the fit runs to a bound, its correlation with
# C_P and the friction is ~0.98): the value of this motor class is taken and its effect shown.
FIXED = {"phase_to_phase_resistance_ohm": 0.07}
START = np.array([0.07, 0.003, 1e-6, 0.07, 0.0, 0.1, 0.1, 0.8, 0.0, 0.0, 0.5])
LOWER = np.array([0.03, 0.0, 0.0, 0.01, -0.01, 0.0, 0.0, 0.0, -3.0, -3.0, 0.0])
UPPER = np.array([0.15, 0.02, 5e-6, 0.3, 0.01, 0.5, 0.5, 3.0, 3.0, 3.0, 100.0])
SCALE = np.array([0.01, 1e-3, 1e-6, 0.01, 1e-3, 0.1, 0.01, 0.1, 0.1, 0.1, 0.1])
PWM_FREQUENCY_HZ = 24000.0   # assumed (BLHeli_S / BLHeli_32 default); only R_r / (L f)^2 is identified


# Held-out 2S sweep of the same motor and propeller (a1) at about 7.3 V: StrawsonDesign/
# motor_propeller_testing, modifieddata/a1_7.csv (MIT licence; not in ../shared/data): ESC us,
# thrust gf, bus V, DC A, rpm. At 1050 us the ESC did not start the motor (0 rpm): left out.
A1_7 = [(1145, 14.635, 7.3779, 0.7086, 3853), (1240, 29.266, 7.3651, 1.1432, 5196),
        (1335, 47.112, 7.3485, 1.7398, 6490), (1430, 67.387, 7.3347, 2.3592, 7625),
        (1525, 91.812, 7.3228, 3.0982, 8860), (1620, 125.261, 7.3013, 4.0134, 10208),
        (1715, 165.960, 7.2622, 5.0736, 11674), (1810, 207.923, 7.2210, 6.1011, 12948),
        (1905, 250.308, 7.1813, 7.3516, 14097), (2000, 287.898, 7.1426, 8.7344, 15065)]


def a1_7_rows() -> list[dict]:
    return [{"esc_us": float(us), "throttle": (us - 1000.0) / 1000.0, "thrust_n": gf * 9.80665e-3, "voltage_v": v,
             "current_a": a, "rpm": float(rpm)} for us, gf, v, a, rpm in A1_7]


def used_rows(path: Path) -> list[dict]:
    return [r for r in read_rcbenchmark_csv(path) if r["esc_us"] not in DROPPED_US]


def motor_row(theta, inductance_h=INDUCTANCE_H) -> np.ndarray:
    p = np.zeros(propulsion.DRIVE_PARAM_SIZE)
    p[propulsion.R_PH] = 0.5 * theta[0]
    p[propulsion.L_PH] = 0.5 * inductance_h
    p[propulsion.KE] = K_E
    p[propulsion.POLE_PAIRS] = POLES // 2
    p[propulsion.FRICTION] = theta[1]
    p[propulsion.DAMPING] = theta[2]
    p[propulsion.QUIESCENT] = theta[5]
    p[propulsion.RIPPLE] = ripple_coefficient(theta[10], inductance_h, PWM_FREQUENCY_HZ)
    return p


def duty_of(theta, throttle):
    """The ESC map: a cubic in the throttle (smooth, 4 parameters), shipped sampled as duty_curve."""
    return theta[6] + throttle * (theta[7] + throttle * (theta[8] + throttle * theta[9]))


TABLE_RPM = [3000.0, 6000.0, 12000.0, 18000.0]   # rows of the shipped table (measured range, held beyond)


def power_coefficient(theta, rpm):
    """Static C_P = cp0 + cp1 rpm / 1000 (the Reynolds-number effect, like C_T's), held outside the
    measured range as the propeller table holds its end rows."""
    return theta[3] + theta[4] * min(max(rpm, TABLE_RPM[0]), TABLE_RPM[-1]) / 1000.0


def shaft_torque(theta, rho):
    """M_S(w) = C_P(rpm) / (2 pi) rho n^2 D^5 (seed 1 eq. 11)."""
    return lambda w: (power_coefficient(theta, w * 30.0 / math.pi) / (2.0 * math.pi) * rho
                      * (w / (2.0 * math.pi)) ** 2 * DIAMETER_M ** 5)


def predict(theta, rows, inductance_h=INDUCTANCE_H, rho=RHO):
    """(rpm, DC current) of the model at each row's throttle and measured bus voltage."""
    p = motor_row(theta, inductance_h)
    out = []
    for r in rows:
        w, i_dc, _ = steady_motor(p, duty_of(theta, r["throttle"]), r["voltage_v"], shaft_torque(theta, rho))
        out.append((w * 30.0 / math.pi, i_dc))
    return np.array(out)


def residuals(theta, rows, inductance_h=INDUCTANCE_H, rho=RHO):
    pred = predict(theta, rows, inductance_h, rho)
    meas = np.array([(r["rpm"], r["current_a"]) for r in rows])
    return ((pred - meas) / meas).ravel()


def fit_thrust(rows, rho=RHO):
    """Static C_T at the TABLE_RPM rows (linear between them, held beyond), by least squares on the
    relative thrust error of T = C_T rho n^2 D^4 (seed 1 eq. 7)."""
    rpm = np.array([r["rpm"] for r in rows])
    q = rho * (rpm / 60.0) ** 2 * DIAMETER_M ** 4
    basis = np.column_stack([np.interp(rpm, TABLE_RPM, np.eye(len(TABLE_RPM))[k]) for k in range(len(TABLE_RPM))])
    t = np.array([r["thrust_n"] for r in rows])
    coef, *_ = np.linalg.lstsq(basis * (q / t)[:, None], np.ones(len(rows)), rcond=None)
    return coef


def thrust_coefficient(coef, rpm):
    return float(np.interp(rpm, TABLE_RPM, coef))


def _point_table(theta, rows, ct, inductance_h, rho) -> list[dict]:
    points = []
    for r, (rpm, cur) in zip(rows, predict(theta, rows, inductance_h, rho)):
        thrust = thrust_coefficient(ct, rpm) * rho * (rpm / 60.0) ** 2 * DIAMETER_M ** 4
        points.append({"esc_us": r["esc_us"], "throttle": r["throttle"], "voltage_v": r["voltage_v"],
                       "rpm_measured": r["rpm"], "rpm_model": rpm, "rpm_error_pct": 100 * (rpm / r["rpm"] - 1),
                       "current_measured_a": r["current_a"], "current_model_a": cur,
                       "current_error_pct": 100 * (cur / r["current_a"] - 1),
                       "thrust_measured_n": r["thrust_n"], "thrust_model_n": thrust,
                       "thrust_error_pct": 100 * (thrust / r["thrust_n"] - 1)})
    return points


def calibrate(path: Path = DEFAULT_CSV, inductance_h: float = INDUCTANCE_H, rho: float = RHO,
              fixed: dict | None = None, with_2s: bool = True) -> dict:
    """Least-squares fit on the 11 V sweep and, with_2s, the 2S sweep A1_7 together (the PWM ripple
    resistance is identified only across voltages: within one sweep the duty is tied to the speed,
    so any loss g(d, V, w) at one V is a function of w, confounded with friction and damping;
    without 2S it is held at 0). C_T from the 11 V sweep. ``fixed``: parameters (by name) taken as
    given instead of fitted."""
    rows_11 = used_rows(path)
    rows = rows_11 + (a1_7_rows() if with_2s else [])
    fixed = dict(FIXED if fixed is None else fixed)
    if not with_2s:
        fixed.setdefault("pwm_ripple_resistance_ohm", 0.0)
    free = np.array([k not in fixed for k in NAMES])
    base = START.copy()
    for k, v in fixed.items():
        base[NAMES.index(k)] = v
    scale = SCALE

    def full(x):
        th = base.copy()
        th[free] = x
        return th

    sol = least_squares(lambda x: residuals(full(x), rows, inductance_h, rho), base[free],
                        bounds=(LOWER[free], UPPER[free]), x_scale=scale[free], xtol=1e-12, ftol=1e-12)
    theta = full(sol.x)
    ct = fit_thrust(rows_11, rho)
    points = _point_table(theta, rows_11, ct, inductance_h, rho)
    points_2s = _point_table(theta, a1_7_rows(), ct, inductance_h, rho)
    # sensitivity: standard errors from the Jacobian (residual scale from the fit) and correlations
    j = sol.jac
    dof = max(len(sol.fun) - len(theta), 1)
    s2 = float(sol.fun @ sol.fun) / dof
    cov = np.linalg.pinv(j.T @ j) * s2
    sd_free = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd_free, sd_free)
    sd = np.zeros(len(NAMES))
    sd[free] = sd_free
    return {"params": dict(zip(NAMES, theta.tolist())), "std_error": dict(zip(NAMES, sd.tolist())),
            "fixed": dict(fixed), "free": [k for k in NAMES if k not in fixed], "correlation": corr.round(3).tolist(), "thrust_coefficient": ct.tolist(), "points": points,
            "points_2s": points_2s, "with_2s": with_2s, "pwm_frequency_hz": PWM_FREQUENCY_HZ,
            "rms_residual_pct": 100 * math.sqrt(float(np.mean(sol.fun ** 2))), "inductance_h": inductance_h,
            "rho": rho, "dropped_esc_us": list(DROPPED_US), "k_e": K_E,
            # the ESC cannot exceed 100 % duty: the cubic is capped where it would
            "duty_curve": [min(duty_of(theta, t), 1.0) for t in np.linspace(0.0, 1.0, 11)]}


def other_voltages(result: dict, voltages=(7.4, 11.1, 14.8)) -> list[dict]:
    """Full-throttle and half-throttle predictions on 2S, 3S and 4S (stiff supply, same parameters)."""
    theta = np.array([result["params"][k] for k in NAMES])
    theta[6:10] = np.polyfit(np.linspace(0, 1, 11), result["duty_curve"], 3)[::-1]   # the shipped curve
    p = motor_row(theta, result["inductance_h"])
    rho = result["rho"]
    out = []
    for v in voltages:
        for t in (0.5, 1.0):
            w, i_dc, copper = steady_motor(p, duty_of(theta, t), v, shaft_torque(theta, rho))
            rpm = w * 30.0 / math.pi
            ct = thrust_coefficient(result["thrust_coefficient"], rpm)
            out.append({"voltage_v": v, "throttle": t, "rpm": rpm, "current_a": i_dc,
                        "thrust_gf": ct * rho * (rpm / 60) ** 2 * DIAMETER_M ** 4 / 9.80665 * 1000,
                        "copper_loss_w": copper, "electrical_power_w": v * i_dc})
    return out


def toml_blocks(result: dict) -> str:
    p = result["params"]
    rpm_rows = TABLE_RPM
    return "\n".join([
        "[motor]",
        f"phase_to_phase_resistance_ohm = {p['phase_to_phase_resistance_ohm']:.4g}",
        f"phase_to_phase_inductance_h = {result['inductance_h']:.3g}",
        f"back_emf_constant_v_s_rad = {result['k_e']:.5g}",
        f"pole_count = {POLES}",
        f"viscous_damping_n_m_s_rad = {p['viscous_damping_n_m_s_rad']:.4g}",
        f"friction_torque_n_m = {p['friction_torque_n_m']:.4g}",
        f"pwm_ripple_resistance_ohm = {p['pwm_ripple_resistance_ohm']:.4g}",
        "", "[esc]",
        "throttle_dead_band = 0.0",
        "duty_curve = [" + ", ".join(f"{d:.4f}" for d in result["duty_curve"]) + "]",
        f"quiescent_current_a = {p['quiescent_current_a']:.4f}",
        f"pwm_frequency_hz = {result['pwm_frequency_hz']:g}",
        "", "# static C_T, C_P at the rows speed_rpm (the J = 0 column of the propeller table)",
        f"speed_rpm = {rpm_rows}",
        "static_thrust_coefficient = [" + ", ".join(f"{c:.4f}" for c in result["thrust_coefficient"]) + "]",
        "static_power_coefficient = [" + ", ".join(
            f"{p['power_coefficient'] + p['power_coefficient_per_krpm'] * r / 1000:.4f}" for r in rpm_rows) + "]",
    ])


def propeller_block(result: dict) -> str:
    """[propeller] table of the T5040C: the fitted static C_T, C_P per rpm row, times the advance-ratio
    shape of the APC 10x7 SF (UIUC, its 6000 rpm row of airframes/tricopter.toml) with J scaled by
    the pitch ratios (0.70 for the 10x7, 0.80 for the 5x4), so that both lose thrust at the same
    fraction of their pitch speed. The static column is the measurement; the rest is that assumption."""
    from sitl.airframe import load_airframe, resolve_airframe_path

    apc = load_airframe(resolve_airframe_path("tricopter")).propeller
    j_apc = np.array(apc["advance_ratio"])
    ct_shape = np.array(apc["thrust_coefficient"][-1]) / apc["thrust_coefficient"][-1][0]
    cp_shape = np.array(apc["power_coefficient"][-1]) / apc["power_coefficient"][-1][0]
    grid = np.round(np.arange(0.0, 0.9001, 0.05), 3)
    j_equiv = grid * 0.70 / 0.80
    p = result["params"]
    ct_rows, cp_rows = [], []
    for rpm, ct0 in zip(TABLE_RPM, result["thrust_coefficient"]):
        cp0 = p["power_coefficient"] + p["power_coefficient_per_krpm"] * rpm / 1000.0
        ct_rows.append(ct0 * np.interp(j_equiv, j_apc, ct_shape))
        cp_rows.append(cp0 * np.interp(j_equiv, j_apc, cp_shape))

    def rows(tab):
        return "[\n" + "".join("    [" + ", ".join(f"{v:.4g}" for v in r) + "],\n" for r in tab) + "]"

    return "\n".join([
        "[propeller]", 'model = "table"', f"diameter_m = {DIAMETER_M}", "blade_count = 3",
        f"speed_rpm = {TABLE_RPM}", "advance_ratio = [" + ", ".join(f"{g:g}" for g in grid) + "]",
        "thrust_coefficient = " + rows(ct_rows), "power_coefficient = " + rows(cp_rows)])


def first_order_equivalent(airframe, throttles=np.linspace(0.2, 1.0, 9), hover_throttle: float = 0.5) -> dict:
    """Seed-2 eq. 1.17 coefficients that mimic an airframe's averaged level on its full battery:
    C_R, w_b by least squares on the steady speeds; T_m from the 63 % time of a throttle step
    around hover; the drive efficiency (shaft / battery power) at hover."""
    from sitl.propeller import build_propeller, thrust_torque
    from sitl.thrust_stand import run_thrust_stand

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
    trace = []
    for k in range(3000):
        thr = hover_throttle if k < 1500 else hover_throttle + 0.1
        wk = max(ds[0, 0], 1.0)
        load[0] = thrust_torque(wk, 0.0, RHO, prop.scalars, prop.speed_rpm, prop.advance_ratio, prop.ct,
                                prop.cp)[1] / wk ** 2
        propulsion.advance_propulsion(model.level, ds, bs, np.array([thr]), load, dt, model.drive_params[:1],
                                      model.battery_params, model.table, out)
        trace.append(ds[0, 0])
    w0, w1 = trace[1499], trace[-1]
    k63 = next(k for k in range(1500, 3000) if trace[k] >= w0 + 0.632 * (w1 - w0))
    return {"throttle_to_speed_slope_rad_s": slope, "throttle_to_speed_offset_rad_s": offset,
            "time_constant_s": (k63 - 1499) * dt, "drive_efficiency": hover["efficiency"]}


# The same motor (a) with two other propellers (2, 6) at both voltages, same repository (modifieddata/,
# MIT): never used by a fit except for their propeller's C_P on the 11 V sweep (cross_check). Rows:
# ESC us, thrust gf, bus V, DC A, rpm. Left out: 1050 us at 2S (motor not started) and, at 11 V, the
# supply's current limit (a2 from 1810 us: 10.2 V at 11 A; a6 1905 and 2000 us repeat 1810 us).
CROSS = {
    "a2": ([(1050, 17.137, 11.1002, 0.52541, 3350), (1145, 43.288, 11.0861, 1.06196, 5699),
            (1240, 78.604, 11.0645, 1.81595, 7571), (1335, 118.530, 11.0365, 2.72512, 9179),
            (1430, 160.517, 11.0095, 3.77424, 10612), (1525, 211.725, 10.9800, 5.14829, 12230),
            (1620, 280.438, 10.9350, 6.90499, 13917), (1715, 353.301, 10.8652, 8.89785, 15495)],
           [(1145, 19.821, 7.44608, 0.73542, 3869), (1240, 36.279, 7.43179, 1.20938, 5183),
            (1335, 56.667, 7.41229, 1.80686, 6405), (1430, 77.876, 7.39641, 2.48480, 7510),
            (1525, 106.229, 7.38154, 3.33569, 8719), (1620, 142.926, 7.35417, 4.39167, 10053),
            (1715, 183.341, 7.31262, 5.60387, 11404), (1810, 227.436, 7.26673, 6.91961, 12608),
            (1905, 278.915, 7.21464, 8.51613, 13823), (2000, 316.552, 7.16697, 10.10906, 14796)]),
    "a6": ([(1050, 15.573, 11.0978, 0.51670, 3315), (1145, 40.057, 11.0834, 1.03532, 5816),
            (1240, 75.867, 11.0627, 1.80593, 7842), (1335, 118.002, 11.0329, 2.70833, 9668),
            (1430, 162.640, 11.0057, 3.76523, 11269), (1525, 211.822, 10.9733, 5.00132, 12872),
            (1620, 275.140, 10.9307, 6.53799, 14662), (1715, 344.676, 10.8773, 8.38305, 16320),
            (1810, 425.550, 10.7997, 10.78336, 18132)],
           [(1145, 17.324, 7.42194, 0.71579, 3940), (1240, 33.242, 7.40886, 1.15127, 5276),
            (1335, 51.913, 7.39367, 1.68069, 6553), (1430, 72.589, 7.37583, 2.28761, 7696),
            (1525, 99.452, 7.35850, 2.97472, 8921), (1620, 133.410, 7.33262, 3.91542, 10308),
            (1715, 177.416, 7.29642, 5.05540, 11741), (1810, 215.873, 7.26186, 6.17663, 12954),
            (1905, 262.614, 7.22175, 7.60584, 14127), (2000, 298.640, 7.18214, 8.99051, 15095)]),
}


def _rows(table) -> list[dict]:
    return [{"esc_us": float(us), "throttle": (us - 1000.0) / 1000.0, "thrust_n": gf * 9.80665e-3, "voltage_v": v,
             "current_a": a, "rpm": float(rpm)} for us, gf, v, a, rpm in table]


def _cross_check_theta(theta, rmse, inductance_h=INDUCTANCE_H) -> dict:
    """For each CROSS propeller: its C_P (cp0, cp1) fitted on its 11 V sweep with the motor, ESC and
    loss of theta held; then its 2S sweep predicted. Residuals per point (%, model - measured)."""
    out = {}
    for name, (hi, lo) in CROSS.items():
        def fun(q, rows=_rows(hi)):
            th = theta.copy()
            th[3], th[4] = q
            return rmse(th, rows)
        sol = least_squares(fun, theta[3:5], x_scale=[0.01, 1e-3])
        th = theta.copy()
        th[3], th[4] = sol.x
        fit = rmse(th, _rows(hi)).reshape(-1, 2) * 100.0
        chk = rmse(th, _rows(lo)).reshape(-1, 2) * 100.0
        out[name] = {"cp": sol.x.tolist(), "fit_esc_us": [r[0] for r in hi], "fit_rpm_pct": fit[:, 0].tolist(),
                     "fit_current_pct": fit[:, 1].tolist(), "check_esc_us": [r[0] for r in lo],
                     "check_rpm_pct": chk[:, 0].tolist(), "check_current_pct": chk[:, 1].tolist(),
                     "check_max_rpm_pct": float(np.abs(chk[:, 0]).max()),
                     "check_max_current_pct": float(np.abs(chk[:, 1]).max()),
                     "check_rms_current_pct": float(np.sqrt(np.mean(chk[:, 1] ** 2)))}
    return out


def cross_check(result: dict) -> dict:
    """cross_check of a calibrate() result (its motor, ESC map and ripple resistance)."""
    theta = np.array([result["params"][k] for k in NAMES])
    return _cross_check_theta(theta, lambda th, rows: residuals(th, rows, result["inductance_h"], result["rho"]))


# Candidate voltage-dependent losses (W per unit coefficient c) of the PWM-averaged drive, from the duty d,
# bus voltage V, rotor speed w and line current i (= DC current / d), with what c means physically:
LOSS_FORMS = {
    "pwm_ripple": ("winding ripple R_r (V d (1-d) / (L f_pwm))^2 / 12: c = R_r / (12 (L f)^2), W/V^2",
                   lambda d, v, w, i: (v * d * (1.0 - d)) ** 2),
    "pwm_switching": ("hard switching at f_pwm, V i f t_sw: c = f_pwm t_sw (none at d = 1)",
                      lambda d, v, w, i: v * i * (d < 0.999)),
    "ripple_iron": ("iron loss of the ripple flux taken linear in its amplitude, V^2 d (1-d): c in W/V^2",
                    lambda d, v, w, i: v * v * d * (1.0 - d)),
    "commutation_switching": ("switching at each of the 6 f_e commutations, V i w: c in W/(V A krad/s)",
                              lambda d, v, w, i: v * i * w / 1000.0),
    "freewheel": ("freewheeling conduction in the off-time, V (1-d) i w: c in W/(V A krad/s)",
                  lambda d, v, w, i: v * (1.0 - d) * i * w / 1000.0),
}


def _predict_with_loss(theta, c, form, rows):
    """(rpm, DC current) with the extra electrical loss c form(...) drawn from the bus (no torque)."""
    p = motor_row(theta)
    out = []
    for r in rows:
        d = min(duty_of(theta, r["throttle"]), 1.0)
        w, i_dc, _ = steady_motor(p, d, r["voltage_v"], shaft_torque(theta, RHO))
        extra = c * form(d, r["voltage_v"], w, i_dc / max(d, 1e-3)) if w > 0.0 else 0.0
        out.append((w * 30.0 / math.pi, i_dc + extra / r["voltage_v"]))
    return np.array(out)


STUDY_FREE = np.array([k not in ("phase_to_phase_resistance_ohm", "pwm_ripple_resistance_ohm") for k in NAMES])


def _study_theta(x):
    theta = START.copy()
    theta[0] = FIXED["phase_to_phase_resistance_ohm"]
    theta[10] = 0.0           # the candidate term replaces the model's own ripple loss
    theta[STUDY_FREE] = x[:-1]
    return theta


def _loss_residuals(x, form, rows):
    theta = _study_theta(x)
    meas = np.array([(r["rpm"], r["current_a"]) for r in rows])
    return ((_predict_with_loss(theta, x[-1], form, rows) - meas) / meas).ravel()


def matched_power_difference(rows_hi, rows_lo) -> list[dict]:
    """Model-free: electrical power of the higher-voltage sweep minus that of the lower one at the same
    rpm (the lower interpolated in rpm), with the thrusts (equal thrust at equal rpm: equal shaft power)."""
    rpm_lo = np.array([r["rpm"] for r in rows_lo])
    p_lo = np.array([r["voltage_v"] * r["current_a"] for r in rows_lo])
    t_lo = np.array([r["thrust_n"] for r in rows_lo])
    out = []
    for r in rows_hi:
        if rpm_lo[0] <= r["rpm"] <= rpm_lo[-1]:
            p_hi = r["voltage_v"] * r["current_a"]
            lo = float(np.interp(r["rpm"], rpm_lo, p_lo))
            out.append({"rpm": r["rpm"], "thrust_hi_n": r["thrust_n"], "thrust_lo_n": float(np.interp(r["rpm"], rpm_lo, t_lo)),
                        "power_hi_w": p_hi, "power_lo_w": lo, "difference_w": p_hi - lo})
    return out


def voltage_loss_study() -> dict:
    """Each LOSS_FORMS term fitted (with the motor's free parameters, R fixed) on one sweep and checked
    on the other, both ways; per point residuals (%, model - measured) of rpm and current."""
    r11, r7 = used_rows(DEFAULT_CSV), a1_7_rows()
    free = STUDY_FREE
    lower = np.r_[LOWER[free], 0.0]
    upper = np.r_[UPPER[free], 1e3]
    scale = np.r_[SCALE[free], 0.01]
    x0 = np.r_[START[free], 0.0]
    study = {"matched_power_difference": matched_power_difference(r11, r7), "forms": {}}
    for name, (doc, form) in {"none": ("no extra loss", lambda d, v, w, i: 0.0), **LOSS_FORMS}.items():
        entry = {"doc": doc}
        for tag, fit_rows, check_rows in (("fit_11V_check_2S", r11, r7), ("fit_2S_check_11V", r7, r11),
                                          ("joint_a1", r11 + r7, [])):
            fixed_c = name == "none"
            fun = (lambda x, rows=fit_rows: _loss_residuals(np.r_[x, 0.0], form, rows)) if fixed_c else \
                (lambda x, rows=fit_rows: _loss_residuals(x, form, rows))
            sl = slice(0, -1) if fixed_c else slice(None)
            sol = least_squares(fun, x0[sl], bounds=(lower[sl], upper[sl]), x_scale=scale[sl])
            x = np.r_[sol.x, 0.0] if fixed_c else sol.x
            fit = _loss_residuals(x, form, fit_rows).reshape(-1, 2) * 100.0
            res = {"coefficient": float(x[-1]), "params": dict(zip([k for k, f in zip(NAMES, free) if f], x[:-1].tolist())),
                   "fit_max_rpm_pct": float(np.abs(fit[:, 0]).max()), "fit_max_current_pct": float(np.abs(fit[:, 1]).max())}
            if check_rows:
                chk = _loss_residuals(x, form, check_rows).reshape(-1, 2) * 100.0
                res.update({"check_esc_us": [r["esc_us"] for r in check_rows], "check_rpm_pct": chk[:, 0].tolist(),
                            "check_current_pct": chk[:, 1].tolist(), "fit_rpm_pct": fit[:, 0].tolist(),
                            "fit_current_pct": fit[:, 1].tolist(),
                            "check_max_rpm_pct": float(np.abs(chk[:, 0]).max()),
                            "check_max_current_pct": float(np.abs(chk[:, 1]).max()),
                            "check_rms_current_pct": float(np.sqrt(np.mean(chk[:, 1] ** 2)))})
            else:
                theta = _study_theta(x)
                c = x[-1]
                res["cross_check"] = _cross_check_theta(
                    theta, lambda th, rows, c=c, form=form: _loss_residuals(np.r_[th[STUDY_FREE], c], form, rows))
            entry[tag] = res
        study["forms"][name] = entry
    return study


def print_voltage_loss_study(study: dict) -> None:
    print("model-free: 11 V sweep minus 2S sweep at equal rpm (equal thrust: equal shaft power)")
    print("    rpm  T11(N)  T2S(N)  P11(W)  P2S(W)  dP(W)")
    for q in study["matched_power_difference"]:
        print(f"  {q['rpm']:6.0f}  {q['thrust_hi_n']:6.3f}  {q['thrust_lo_n']:6.3f}  {q['power_hi_w']:6.2f}  "
              f"{q['power_lo_w']:6.2f}  {q['difference_w']:5.2f}")
    for name, e in study["forms"].items():
        print(f"\n{name}: {e['doc']}")
        for tag in ("fit_11V_check_2S", "fit_2S_check_11V"):
            r = e[tag]
            print(f"  {tag}: c = {r['coefficient']:.4g}; fit max |rpm| {r['fit_max_rpm_pct']:.1f} % |I| "
                  f"{r['fit_max_current_pct']:.1f} %; check max |rpm| {r['check_max_rpm_pct']:.1f} % |I| "
                  f"{r['check_max_current_pct']:.1f} % (rms I {r['check_rms_current_pct']:.1f} %)")
            print("    check us   " + " ".join(f"{u:6.0f}" for u in r["check_esc_us"]))
            print("    check rpm% " + " ".join(f"{v:+6.1f}" for v in r["check_rpm_pct"]))
            print("    check I%   " + " ".join(f"{v:+6.1f}" for v in r["check_current_pct"]))
            print("    fit rpm%   " + " ".join(f"{v:+6.1f}" for v in r["fit_rpm_pct"]))
            print("    fit I%     " + " ".join(f"{v:+6.1f}" for v in r["fit_current_pct"]))
        j = e["joint_a1"]
        print(f"  joint (both a1 sweeps): c = {j['coefficient']:.4g}, max |rpm| {j['fit_max_rpm_pct']:.1f} % |I| "
              f"{j['fit_max_current_pct']:.1f} %; other propellers' 2S (C_P from their 11 V): " + "; ".join(
                  f"{k} max |rpm| {v['check_max_rpm_pct']:.1f} % |I| {v['check_max_current_pct']:.1f} % "
                  f"(rms {v['check_rms_current_pct']:.1f} %)" for k, v in j["cross_check"].items()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", nargs="?", default=str(DEFAULT_CSV))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--first-order", metavar="AIRFRAME",
                    help="instead: print the first_order keys that mimic AIRFRAME's averaged level")
    ap.add_argument("--voltage-loss", action="store_true",
                    help="instead: the voltage-dependent loss study against the held-out 2S sweep")
    a = ap.parse_args(argv)
    if a.voltage_loss:
        study = voltage_loss_study()
        if a.json:
            print(json.dumps(study, indent=1))
        else:
            print_voltage_loss_study(study)
        return 0
    if a.first_order:
        from sitl.airframe import load_airframe, resolve_airframe_path
        for k, v in first_order_equivalent(load_airframe(resolve_airframe_path(a.first_order))).items():
            print(f"{k} = {v:.4g}")
        return 0
    res = calibrate(Path(a.csv))
    sens = {f"{lh * 1e6:.0f}uH": calibrate(Path(a.csv), inductance_h=lh)["params"] for lh in (6e-6, 24e-6)}
    for r_ll in (0.05, 0.10):
        sens[f"R={r_ll:g}"] = calibrate(Path(a.csv), fixed={"phase_to_phase_resistance_ohm": r_ll})["params"]
    sens["rho-5%"] = calibrate(Path(a.csv), rho=RHO * 0.95)["params"]
    volts = other_voltages(res)
    cross = cross_check(res)
    if a.json:
        print(json.dumps({"calibration": res, "sensitivity": sens, "other_voltages": volts, "cross_check": cross},
                         indent=1))
        return 0
    print(f"EMAX RS2205S 2600 KV + T5040C, {len(res['points'])} + {len(res['points_2s'])} points (11 V: dropped ESC {DROPPED_US} us, "
          f"supply current limit); k_e = {K_E:.5g} V s/rad per phase (KV {KV_RPM_V:g}), L = {INDUCTANCE_H:g} H, "
          f"rho = {RHO:.4f} kg/m^3")
    print("\nfitted parameters (+- standard error):")
    for k in NAMES:
        print(f"  {k:32s} {res['params'][k]:.5g} +- {res['std_error'][k]:.2g}")
    print("  static C_T at " + ", ".join(f"{r:.0f}" for r in TABLE_RPM) + " rpm: "
          + ", ".join(f"{c:.4f}" for c in res["thrust_coefficient"]))
    print(f"\nresiduals per point (model - measured), rms of rpm and current over both sweeps: "
          f"{res['rms_residual_pct']:.2f} %")
    print("   us  thr     V    rpm meas  model   err%   I meas  model   err%   T(N) meas model  err%")
    for q in res["points"] + [None] + res["points_2s"]:
        if q is None:
            print("  2S (A1_7; C_T from the 11 V sweep):")
            continue
        print(f" {q['esc_us']:4.0f} {q['throttle']:.3f} {q['voltage_v']:5.2f} {q['rpm_measured']:9.0f} "
              f"{q['rpm_model']:6.0f} {q['rpm_error_pct']:+6.2f} {q['current_measured_a']:8.3f} "
              f"{q['current_model_a']:6.3f} {q['current_error_pct']:+6.2f} {q['thrust_measured_n']:9.3f} "
              f"{q['thrust_model_n']:5.3f} {q['thrust_error_pct']:+5.1f}")
    print("\nheld out: the same motor with other propellers, C_P fitted on their 11 V sweep, 2S predicted:")
    for name, c in cross.items():
        print(f"  {name}: max |rpm| {c['check_max_rpm_pct']:.1f} % |I| {c['check_max_current_pct']:.1f} % "
              f"(rms I {c['check_rms_current_pct']:.1f} %)")
        print("    us   " + " ".join(f"{u:6.0f}" for u in c["check_esc_us"]))
        print("    rpm% " + " ".join(f"{v:+6.1f}" for v in c["check_rpm_pct"]))
        print("    I%   " + " ".join(f"{v:+6.1f}" for v in c["check_current_pct"]))
    print("\ncorrelation of the fitted parameters:", ", ".join(res["free"]))
    for row in res["correlation"]:
        print("  " + " ".join(f"{v:+.2f}" for v in row))
    print("\nsensitivity (refit):")
    for tag, prm in sens.items():
        print(f"  {tag:7s} " + ", ".join(f"{k.split('_')[0]} {prm[k]:.4g}" for k in NAMES))
    print("\nsame motor, other packs (stiff supply):")
    for v in volts:
        print(f"  {v['voltage_v']:5.1f} V throttle {v['throttle']:.1f}: {v['rpm']:6.0f} rpm {v['current_a']:6.2f} A "
              f"{v['thrust_gf']:6.0f} gf, copper {v['copper_loss_w']:.1f} W of {v['electrical_power_w']:.0f} W")
    print("\nairframe data:\n" + toml_blocks(res) + "\n\n" + propeller_block(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
