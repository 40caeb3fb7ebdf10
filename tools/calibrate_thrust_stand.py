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
         "duty_0", "duty_1", "duty_2", "duty_3")
# bounds: what a 2205-class motor and a 30 A ESC can physically be (R of 22xx 2300-2600 KV motors is
# 40-120 mOhm; no-load loss at most ~2 A x k_i; an ESC's own draw well under 0.5 A)
# R is not identifiable from these data (with it free the fit runs to a bound, its correlation with
# C_P and the friction is ~0.98): the value of this motor class is taken and its effect shown.
FIXED = {"phase_to_phase_resistance_ohm": 0.07}
START = np.array([0.07, 0.003, 1e-6, 0.07, 0.0, 0.1, 0.1, 0.8, 0.0, 0.0])
LOWER = np.array([0.03, 0.0, 0.0, 0.01, -0.01, 0.0, 0.0, 0.0, -3.0, -3.0])
UPPER = np.array([0.15, 0.02, 5e-6, 0.3, 0.01, 0.5, 0.5, 3.0, 3.0, 3.0])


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


def calibrate(path: Path = DEFAULT_CSV, inductance_h: float = INDUCTANCE_H, rho: float = RHO,
              fixed: dict | None = None) -> dict:
    """Least-squares fit; ``fixed`` holds parameters (by name) taken as given instead of fitted."""
    rows = used_rows(path)
    fixed = FIXED if fixed is None else fixed
    free = np.array([k not in fixed for k in NAMES])
    base = START.copy()
    for k, v in fixed.items():
        base[NAMES.index(k)] = v
    scale = np.array([0.01, 1e-3, 1e-6, 0.01, 1e-3, 0.1, 0.01, 0.1, 0.1, 0.1])

    def full(x):
        th = base.copy()
        th[free] = x
        return th

    sol = least_squares(lambda x: residuals(full(x), rows, inductance_h, rho), base[free],
                        bounds=(LOWER[free], UPPER[free]), x_scale=scale[free], xtol=1e-12, ftol=1e-12)
    theta = full(sol.x)
    ct = fit_thrust(rows, rho)
    pred = predict(theta, rows, inductance_h, rho)
    points = []
    for r, (rpm, cur) in zip(rows, pred):
        thrust = thrust_coefficient(ct, rpm) * rho * (rpm / 60.0) ** 2 * DIAMETER_M ** 4
        points.append({"esc_us": r["esc_us"], "throttle": r["throttle"], "voltage_v": r["voltage_v"],
                       "rpm_measured": r["rpm"], "rpm_model": rpm, "rpm_error_pct": 100 * (rpm / r["rpm"] - 1),
                       "current_measured_a": r["current_a"], "current_model_a": cur,
                       "current_error_pct": 100 * (cur / r["current_a"] - 1),
                       "thrust_measured_n": r["thrust_n"], "thrust_model_n": thrust,
                       "thrust_error_pct": 100 * (thrust / r["thrust_n"] - 1)})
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
            "rms_residual_pct": 100 * math.sqrt(float(np.mean(sol.fun ** 2))), "inductance_h": inductance_h,
            "rho": rho, "dropped_esc_us": list(DROPPED_US), "k_e": K_E,
            # the ESC cannot exceed 100 % duty: the cubic is capped where it would
            "duty_curve": [min(duty_of(theta, t), 1.0) for t in np.linspace(0.0, 1.0, 11)]}


def other_voltages(result: dict, voltages=(7.4, 11.1, 14.8)) -> list[dict]:
    """Full-throttle and half-throttle predictions on 2S, 3S and 4S (stiff supply, same parameters)."""
    theta = np.array([result["params"][k] for k in NAMES])
    theta[6:] = np.polyfit(np.linspace(0, 1, 11), result["duty_curve"], 3)[::-1]   # the shipped curve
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
        "", "[esc]",
        "throttle_dead_band = 0.0",
        "duty_curve = [" + ", ".join(f"{d:.4f}" for d in result["duty_curve"]) + "]",
        f"quiescent_current_a = {p['quiescent_current_a']:.4f}",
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv", nargs="?", default=str(DEFAULT_CSV))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--first-order", metavar="AIRFRAME",
                    help="instead: print the first_order keys that mimic AIRFRAME's averaged level")
    a = ap.parse_args(argv)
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
    if a.json:
        print(json.dumps({"calibration": res, "sensitivity": sens, "other_voltages": volts}, indent=1))
        return 0
    print(f"EMAX RS2205S 2600 KV + T5040C, {len(res['points'])} points (dropped: ESC {DROPPED_US} us, "
          f"supply current limit); k_e = {K_E:.5g} V s/rad per phase (KV {KV_RPM_V:g}), L = {INDUCTANCE_H:g} H, "
          f"rho = {RHO:.4f} kg/m^3")
    print("\nfitted parameters (+- standard error):")
    for k in NAMES:
        print(f"  {k:32s} {res['params'][k]:.5g} +- {res['std_error'][k]:.2g}")
    print("  static C_T at " + ", ".join(f"{r:.0f}" for r in TABLE_RPM) + " rpm: "
          + ", ".join(f"{c:.4f}" for c in res["thrust_coefficient"]))
    print(f"\nresiduals per point (model - measured), rms of rpm and current: {res['rms_residual_pct']:.2f} %")
    print("   us  thr     V    rpm meas  model   err%   I meas  model   err%   T(N) meas model  err%")
    for q in res["points"]:
        print(f" {q['esc_us']:4.0f} {q['throttle']:.3f} {q['voltage_v']:5.2f} {q['rpm_measured']:9.0f} "
              f"{q['rpm_model']:6.0f} {q['rpm_error_pct']:+6.2f} {q['current_measured_a']:8.3f} "
              f"{q['current_model_a']:6.3f} {q['current_error_pct']:+6.2f} {q['thrust_measured_n']:9.3f} "
              f"{q['thrust_model_n']:5.3f} {q['thrust_error_pct']:+5.1f}")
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
