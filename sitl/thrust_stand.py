"""Virtual thrust stand: one rotor of an airframe run to steady state at a series of throttles.

The rotor is driven by the airframe's own drive chain (propulsion.py, at its fidelity or another)
and loaded by its propeller (propeller.py) in still air (v_axial = 0) at the ISA density of the
stand's altitude. The supply is either a stiff bench supply (``voltage_v``) or the airframe's
battery, at its initial state for each point (``use_battery``).

Each point integrates the drive chain in steps of ``STEP_S`` until the rotor speed settles
(relative change below ``SETTLE`` over ``SETTLE_WINDOW_S``) and reports the means over that last
window. Powers: electrical = bus voltage x DC current; shaft = M_S w; efficiency = shaft /
electrical. Also here: steady_motor, the averaged level's steady state at a fixed duty, which
`sitl calibrate` (calibrate.py) fits to measured stand files (read by stand_csv.py).
"""
from __future__ import annotations

import math

import numpy as np

from . import propulsion
from .atmosphere import STANDARD_GRAVITY_M_S2, isa
from .bldc_motor import pwm_ripple_loss
from .propeller import build_propeller, thrust_torque

STEP_S = 0.002
SETTLE = 2e-5
SETTLE_WINDOW_S = 0.1
MAX_TIME_S = 10.0
COLUMNS = ("throttle", "rpm", "thrust_n", "thrust_gf", "torque_nm", "current_a", "voltage_v", "electrical_power_w",
           "shaft_power_w", "efficiency")


def parse_throttle_range(text: str) -> np.ndarray:
    """'START:STOP:STEP' (inclusive of STOP) or a single value, each in [0, 1]."""
    try:
        parts = [float(x) for x in text.split(":")]
    except ValueError:
        raise ValueError(f"throttle range must be START:STOP:STEP or one number, got {text!r}") from None
    if len(parts) == 1:
        values = np.array(parts)
    elif len(parts) == 3 and parts[2] > 0 and parts[1] >= parts[0]:
        start, stop, step = parts
        values = start + step * np.arange(int(math.floor((stop - start) / step + 1e-9)) + 1)
    else:
        raise ValueError(f"throttle range must be START:STOP:STEP with STEP > 0 and STOP >= START, got {text!r}")
    if np.any(values < 0.0) or np.any(values > 1.0) or not np.all(np.isfinite(values)):
        raise ValueError(f"throttles must lie in [0, 1], got {text!r}")
    return np.round(values, 9)


def run_thrust_stand(airframe, throttles, rotor: int = 0, voltage_v: float | None = None,
                     use_battery: bool = False, fidelity: str | None = None, altitude_m: float = 0.0) -> list[dict]:
    """One dict per throttle with the keys of COLUMNS (SI units, thrust also in gram-force)."""
    n = len(airframe.rotors)
    if not 0 <= rotor < n:
        raise ValueError(f"rotor must be 0..{n - 1} for {airframe.name}, got {rotor}")
    if (voltage_v is None) == (not use_battery):
        raise ValueError("give either a supply voltage or use_battery")
    model = propulsion.build_propulsion(airframe, fidelity)
    if model.level == propulsion.MECHANICAL:
        raise ValueError("the thrust stand needs a driven fidelity (first_order, averaged, switching)")
    if voltage_v is not None:
        model = propulsion.with_supply(model, float(voltage_v))
    prop = build_propeller(airframe)
    rho = isa(altitude_m)[2]
    return [_steady_point(model, prop, rotor, float(t), rho) for t in throttles]


def _load(prop, w, rho):
    return thrust_torque(w, 0.0, rho, prop.scalars, prop.speed_rpm, prop.advance_ratio, prop.ct, prop.cp)


def _steady_point(model, prop, rotor: int, throttle: float, rho: float) -> dict:
    params = model.drive_params[rotor:rotor + 1].copy()
    ds = propulsion.initial_drive_state(model)[:1]
    bs = propulsion.initial_battery_state(model)
    cmd = np.array([throttle])
    load = np.zeros(1)
    out = np.zeros(6)
    window = int(round(SETTLE_WINDOW_S / STEP_S))
    history = []
    for k in range(int(MAX_TIME_S / STEP_S)):
        w = max(ds[0, propulsion.W], 1.0)
        load[0] = _load(prop, w, rho)[1] / (w * w)
        e0 = ds[0, propulsion.E_DC]
        propulsion.advance_propulsion(model.level, ds, bs, cmd, load, STEP_S, params, model.battery_params,
                                      model.table, out)
        history.append((ds[0, propulsion.W], out[5], ds[0, propulsion.E_DC] - e0))   # out[n + 4]: ESC current
        if len(history) > window:
            history.pop(0)
            w_old, w_new = history[0][0], history[-1][0]
            if abs(w_new - w_old) <= SETTLE * max(w_new, 1.0):
                break
    speeds = np.array([h[0] for h in history])
    current = float(np.mean([h[1] for h in history]))
    energy = float(np.sum([h[2] for h in history]))
    w = float(np.mean(speeds))
    thrust, torque = _load(prop, w, rho) if w > 1.0 else (0.0, 0.0)
    p_el = energy / (len(history) * STEP_S)
    voltage = p_el / current if current > 1e-9 else float(out[1])
    p_shaft = torque * w
    return {"throttle": throttle, "rpm": w * 30.0 / math.pi, "thrust_n": thrust,
            "thrust_gf": thrust / STANDARD_GRAVITY_M_S2 * 1000.0, "torque_nm": torque, "current_a": current,
            "voltage_v": voltage, "electrical_power_w": p_el, "shaft_power_w": p_shaft,
            "efficiency": p_shaft / p_el if p_el > 1e-9 else 0.0}


def steady_motor(params_row, duty: float, voltage_v: float, load_torque) -> tuple[float, float, float]:
    """Steady state of one motor (the averaged level's sector model, periodic state converged)
    at a fixed duty and bus voltage: (w rad/s, DC current A including the ESC's quiescent
    draw, copper loss W including the PWM ripple loss).

    load_torque(w) is the shaft load besides the motor's own friction (the propeller's M_S).
    Solves 2 k_e i_T(w) = M_f + B w + load_torque(w) for w by bracketing; 0 if it cannot start.
    """
    from scipy.optimize import brentq

    p = params_row
    k2 = 2.0 * p[propulsion.KE]

    def excess(w):
        i_t = _sector_current(p, duty, voltage_v, w)[0]
        return k2 * i_t - (p[propulsion.FRICTION] + p[propulsion.DAMPING] * w + load_torque(w))

    w_hi = duty * voltage_v / k2          # no-load speed of the DC equivalent
    if excess(1e-6 * w_hi) <= 0.0:
        return 0.0, p[propulsion.QUIESCENT], 0.0
    w = brentq(excess, 1e-6 * w_hi, w_hi, xtol=1e-10, rtol=1e-12)
    i_t, sq = _sector_current(p, duty, voltage_v, w)
    e = p[propulsion.KE] * w
    copper = p[propulsion.R_PH] * sq + pwm_ripple_loss(min(duty, 1.0), voltage_v, p[propulsion.RIPPLE])
    return w, (copper + 2.0 * e * i_t) / voltage_v + p[propulsion.QUIESCENT], copper


def _sector_current(p, duty, voltage_v, w):
    e = p[propulsion.KE] * w
    t_s = math.pi / (3.0 * p[propulsion.POLE_PAIRS] * w)
    return propulsion.sector_average(duty, voltage_v, e, p[propulsion.R_PH], p[propulsion.L_PH], t_s, 0.0, 0.0,
                                     200)[:2]
