"""Fidelity levels of the drive chain: agreement, convergence, trim, ESC map, battery sag, errors."""
import math

import numpy as np
import pytest

from sitl import propulsion as P
from sitl.airframe import load_airframe, parse_airframe, resolve_airframe_path
from sitl.esc import duty_to_throttle, ramp, throttle_to_duty
from sitl.propeller import build_propeller, thrust_torque
from sitl.thrust_stand import run_thrust_stand

THROTTLES = [0.2, 0.4, 0.6, 0.8, 1.0]


@pytest.fixture(scope="module", params=["tricopter", "quad_x_5inch"])
def airframe(request):
    return load_airframe(resolve_airframe_path(request.param))


def test_switching_and_averaged_agree_in_steady_state(airframe):
    """Two derivations of the commutation: switching resolves each sub-step exactly (the back-EMF
    ramps included), averaged solves the periodic sector analytically (sector_average)."""
    v = 16.0 if airframe.name == "tricopter" else 14.8
    avg = run_thrust_stand(airframe, THROTTLES, voltage_v=v, fidelity="averaged")
    sw = run_thrust_stand(airframe, THROTTLES, voltage_v=v, fidelity="switching")
    for a, s in zip(avg, sw):
        assert a["rpm"] == pytest.approx(s["rpm"], rel=0.02)
        assert a["current_a"] == pytest.approx(s["current_a"], rel=0.05)
        # far inside those bounds: the speeds to 1e-4, the currents to 0.6 % (the averaged level takes
        # the commutation's copper loss with linear currents: its current is the less exact)
        assert a["rpm"] == pytest.approx(s["rpm"], rel=1e-4)
        assert a["current_a"] == pytest.approx(s["current_a"], rel=0.006)


@pytest.mark.parametrize("advance_deg", [0.0, 15.0])
def test_switching_is_exact_between_events_so_a_shorter_substep_changes_nothing(airframe, advance_deg):
    """Sub-steps end at commutations, diode turn-offs and (with timing advance) the back-EMF's
    corners, and the solution between them is exact for the speed held over a sub-step: capping
    them at 20 us (electrical_substep_s) only shortens that hold. With 15 deg of advance, sub-steps
    of 20 us over which the back-EMF was taken linear (no corner events) moved the full-throttle rpm
    by 0.35 % (quad_x_5inch), and halving them by another 0.1 %."""
    v = 16.0 if airframe.name == "tricopter" else 14.8
    rpm = {}
    for cap in (None, 2e-5):
        data = _raw(airframe)
        data.setdefault("esc", {})["timing_advance_deg"] = advance_deg
        if cap is not None:
            data["propulsion"]["electrical_substep_s"] = cap
        rpm[cap] = [r["rpm"] for r in run_thrust_stand(parse_airframe(data, airframe.path), [0.3, 1.0], voltage_v=v,
                                                       fidelity="switching")]
    # 2e-4: the thrust stand's own settling tolerance at the low throttle (SETTLE over its window)
    assert np.allclose(rpm[None], rpm[2e-5], rtol=2e-4)


def test_the_first_zero_of_a_diode_current_is_found_as_a_dense_scan_finds_it():
    """propulsion._first_zero against a scan of y(t) = p0 + q t + c exp(-t / tau) on 20001 points
    and brentq on the bracket, convex and concave, with zero, one or two zeros in [0, h]."""
    from scipy.optimize import brentq
    rng = np.random.default_rng(7)
    tau, h = 4e-4, 1e-4
    grid = np.linspace(0.0, h, 20001)
    found = {"none": 0, "zero": 0}
    for _ in range(400):
        i0 = rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 20.0)
        p0, q = rng.normal(0.0, 30.0), rng.normal(0.0, 3e5)
        c = i0 - p0

        def y(t):
            return p0 + q * t + c * np.exp(-t / tau)
        t0 = P._first_zero(i0, p0, q, c, tau, 1.0 / tau, h, math.exp(-h / tau))
        crossed = np.nonzero(np.sign(y(grid)) != np.sign(i0))[0]
        if crossed.size == 0:
            assert t0 > h
            found["none"] += 1
            continue
        k = crossed[0]
        root = brentq(y, grid[k - 1], grid[k], xtol=1e-18)
        assert t0 == pytest.approx(root, abs=1e-13)
        found["zero"] += 1
    assert min(found.values()) > 50


def test_ramp_square_integral_is_the_integral_of_the_square():
    from scipy.integrate import quad
    tau, h = 4e-4, 3e-4
    for p0, q, c in ((2.0, 0.0, -1.5), (-30.0, 2e5, 35.0), (5.0, -1e5, 0.0)):
        ex = math.exp(-h / tau)
        exact = quad(lambda t: (p0 + q * t + c * math.exp(-t / tau)) ** 2, 0.0, h, epsabs=0, epsrel=1e-13)[0]
        assert P._ramp_square_integral(p0, q, c, tau, h, ex) == pytest.approx(exact, rel=1e-10)


def _raw(airframe):
    import tomllib
    with open(airframe.path, "rb") as f:
        return tomllib.load(f)


@pytest.mark.parametrize("fidelity", ["averaged", "switching", "first_order"])
def test_steady_throttle_holds_the_speed(airframe, fidelity):
    model = P.build_propulsion(airframe, fidelity)
    prop = build_propeller(airframe)
    n = model.n_rotors
    w = np.full(n, 550.0 if airframe.name == "tricopter" else 1700.0)
    m_s = np.array([thrust_torque(x, 0.0, 1.225, prop.scalars, prop.speed_rpm, prop.advance_ratio, prop.ct,
                                  prop.cp)[1] for x in w])
    thr = P.steady_throttle(model, airframe, w, m_s)
    assert np.all((thr > 0) & (thr < 1))
    ds = P.initial_drive_state(model)
    ds[:, 0] = w
    bs = P.initial_battery_state(model)
    out = np.zeros(2 * n + 4)
    for _ in range(250):       # 0.5 s: the battery barely discharges
        P.advance_propulsion(model.level, ds, bs, thr, m_s / w ** 2, 0.002, model.drive_params, model.battery_params,
                             model.table, out)
    assert ds[:, 0] == pytest.approx(w, rel=3e-3)


def test_first_order_is_eq_1_17_integrated_exactly():
    a = load_airframe(resolve_airframe_path("quad_x"))
    model = P.build_propulsion(a)
    pro = a.section("propulsion")
    ds = P.initial_drive_state(model)
    bs = P.initial_battery_state(model)
    out = np.zeros(12)
    target = pro["throttle_to_speed_slope_rad_s"] * 0.6 + pro["throttle_to_speed_offset_rad_s"]
    for k in range(1, 51):
        P.advance_propulsion(model.level, ds, bs, np.full(4, 0.6), np.full(4, 1.779e-7), 0.002, model.drive_params,
                             model.battery_params, model.table, out)
        assert ds[0, 0] == pytest.approx(target * (1 - math.exp(-k * 0.002 / pro["time_constant_s"])), rel=1e-12)
    # the battery supplies the shaft power over the drive efficiency, shared by the four ESCs
    assert out[4] * out[5] > 0.0 and out[4 + 4] == pytest.approx(out[5] / 4, rel=1e-9)


def test_battery_sag_slows_the_motors():
    a = load_airframe(resolve_airframe_path("quad_x_5inch"))
    stiff = run_thrust_stand(a, [0.9], voltage_v=16.8, fidelity="averaged")[0]
    pack = run_thrust_stand(a, [0.9], use_battery=True, fidelity="averaged")[0]      # 16.8 V open circuit
    assert pack["voltage_v"] < 16.8 - 0.5
    assert pack["rpm"] < stiff["rpm"] * 0.99


def test_esc_map_dead_band_ramp_and_inverse():
    curve = np.linspace(0.05, 0.95, 11)
    assert throttle_to_duty(0.02, 0.03, curve) == (0.0, False)                  # off, switches open
    d, on = throttle_to_duty(1.0, 0.03, curve)
    assert on and d == pytest.approx(0.95)
    d, on = throttle_to_duty(0.03 + 0.97 * 0.5, 0.03, curve)
    assert d == pytest.approx(0.5)
    assert duty_to_throttle(np.array([0.5]), 0.03, curve)[0] == pytest.approx(0.03 + 0.97 * 0.5)
    assert duty_to_throttle(np.array([0.0]), 0.03, curve)[0] > 0.03           # lowest drive, still on
    assert duty_to_throttle(np.array([1.0]), 0.03, curve)[0] > 1.0            # out of reach
    assert ramp(0.1, 0.9, 100.0, 1e-3) == pytest.approx(0.2) and ramp(0.1, 0.9, 0.0, 1e-3) == 0.9


def test_duty_slew_limits_the_spin_up():
    a = load_airframe(resolve_airframe_path("tricopter"))
    data = _raw(a)
    data["esc"]["duty_slew_per_s"] = 2.0
    slow = parse_airframe(data, a.path)
    rpm = {}
    for af in (a, slow):
        model = P.with_supply(P.build_propulsion(af, "averaged"), 16.0)
        ds = P.initial_drive_state(model)
        bs = P.initial_battery_state(model)
        out = np.zeros(10)
        for _ in range(25):        # 0.1 s
            P.advance_propulsion(model.level, ds, bs, np.full(3, 0.8), np.full(3, 3e-7), 0.004, model.drive_params,
                                 model.battery_params, model.table, out)
        rpm[af is slow] = ds[0, 0]
        assert ds[0, P.DUTY] == pytest.approx(0.2 if af is slow else 0.8)
    assert rpm[True] < 0.5 * rpm[False]


def test_missing_data_for_a_level_is_a_clear_error():
    a = load_airframe(resolve_airframe_path("quad_x"))
    with pytest.raises(ValueError, match=r"fidelity 'switching' needs a \[motor\] section"):
        P.build_propulsion(a, "switching")
    with pytest.raises(ValueError, match="unknown fidelity"):
        P.build_propulsion(a, "exact")
    data = _raw(a)
    data["propulsion"]["fidelity"] = "averaged"
    with pytest.raises(ValueError, match=r"\[motor\]: missing section, required when propulsion.fidelity"):
        parse_airframe(data, "q.toml")
    model = P.build_propulsion(a, "mechanical")                   # ideal rotors need no motor
    assert P.steady_throttle(model, a, np.full(4, 300.0), np.zeros(4)) == pytest.approx(300.0)


def test_out_array_layout_and_esc_currents_add_up():
    a = load_airframe(resolve_airframe_path("tricopter"))
    for fidelity in ("switching", "averaged", "first_order"):
        model = P.build_propulsion(a, fidelity)
        ds = P.initial_drive_state(model)
        bs = P.initial_battery_state(model)
        out = np.zeros(10)
        for _ in range(100):
            P.advance_propulsion(model.level, ds, bs, np.array([0.4, 0.5, 0.6]), np.full(3, 3.4e-7), 0.004,
                                 model.drive_params, model.battery_params, model.table, out)
        assert out[7:10].sum() == pytest.approx(out[4], rel=0.05)      # ESC currents vs battery current
        assert 0.99 < out[5] < 1.0 and out[6] > 0.0                  # SOC, consumed mAh
        assert 14.0 < out[3] < 16.8                                   # terminal voltage of the 4S pack
        assert np.all(np.diff(ds[:, 0]) > 0)                          # higher throttle, faster rotor
