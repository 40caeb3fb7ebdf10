"""BLDC motor (seed 1 eq. 22-33), six-switch inverter (eq. 35-37, Table 1) and their energy balance."""
import math

import numpy as np
import pytest

from sitl import propulsion as P
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.bldc_motor import back_emf_shapes, torque, trapezoid
from sitl.esc import sector
from sitl.inverter import ALL_KNOWN, HIGH_PHASE, LOW_PHASE, dc_current, leg_voltages


@pytest.fixture(scope="module")
def tricopter():
    return load_airframe(resolve_airframe_path("tricopter"))


def test_eq32_is_a_continuous_periodic_trapezoid():
    t = np.linspace(-4 * math.pi, 4 * math.pi, 20001)
    f = np.array([trapezoid(x) for x in t])
    assert trapezoid(0.0) == -1.0 and trapezoid(2 * math.pi - 1e-12) == pytest.approx(-1.0)
    assert np.max(np.abs(np.diff(f))) < 6 / math.pi * (t[1] - t[0]) * 1.0001      # no jump anywhere
    assert np.allclose(f, [trapezoid(x + 2 * math.pi) for x in t])
    assert trapezoid(math.radians(30)) == pytest.approx(0.0, abs=1e-12)
    assert trapezoid(math.radians(120)) == 1.0 and trapezoid(math.radians(300)) == -1.0


def test_table1_switches_the_plateau_phases_in_every_sector():
    f = np.empty(3)
    for k in range(6):
        for frac in (0.001, 0.25, 0.5, 0.75, 0.999):
            theta = (k + frac) * math.pi / 3
            assert sector(theta, 0.0)[0] == k
            back_emf_shapes(theta, f)
            assert f[HIGH_PHASE[k]] == pytest.approx(1.0) and f[LOW_PHASE[k]] == pytest.approx(-1.0)
    # each phase is driven high for 120 degrees and low for 120 degrees per electrical turn
    assert sorted(HIGH_PHASE) == [0, 0, 1, 1, 2, 2] and sorted(LOW_PHASE) == [0, 0, 1, 1, 2, 2]


def test_per_phase_form_is_the_corrected_eq33():
    """di/dt from the star (v_n eliminated) equals eq. 33 with L_ph = L/2 in its input matrix."""
    rng = np.random.default_rng(1)
    r_ll, l_ll = 0.1, 4e-5
    r, l = r_ll / 2, l_ll / 2
    for _ in range(20):
        v = rng.uniform(-8, 8, 3)
        e = rng.uniform(-4, 4, 3)
        ia, ib = rng.uniform(-10, 10, 2)
        i = np.array([ia, ib, -ia - ib])
        v_n = (v.sum() - e.sum()) / 3
        di = (v - v_n - e - r * i) / l
        vab, vbc = v[0] - v[1] - (e[0] - e[1]), v[1] - v[2] - (e[1] - e[2])
        a = np.array([[2, 1], [-1, 1]]) / (3 * l)          # printed 2/3L, 1/3L ... with L = L_ph
        di33 = -r / l * np.array([ia, ib]) + a @ np.array([vab, vbc])
        assert np.allclose(di[:2], di33)
        # with L phase-to-phase the same entries read 4/(3L), 2/(3L): the printed form needs L_ph
        assert np.allclose(a, np.array([[4, 2], [-2, 2]]) / (3 * l_ll))


def test_open_leg_follows_its_back_emf_and_diodes_clamp_it():
    v, up = np.empty(3), np.empty(3)
    e = np.array([1.5, -4.0, 4.0])                    # sector 0: c high, b low, a on its ramp
    mode = leg_voltages(True, 2, 1, 0.6, 16.0, np.array([0.0, -5.0, 5.0]), e, v, up)
    assert mode == 0
    assert v[0] == pytest.approx(0.5 * (v[1] + v[2] - e[1] - e[2]) + e[0])   # not clamped to zero
    assert v[0] != 0.0 and -8.0 < v[0] < 8.0
    assert v[2] == pytest.approx((2 * 0.6 - 1) * 8.0) and v[1] == -8.0
    # a current still flowing in the undriven leg goes through a diode: i > 0 lower, i < 0 upper
    assert leg_voltages(True, 2, 1, 0.6, 16.0, np.array([2.0, -7.0, 5.0]), e, v, up) == ALL_KNOWN
    assert v[0] == -8.0 and up[0] == 0.0
    assert leg_voltages(True, 2, 1, 0.6, 16.0, np.array([-2.0, -3.0, 5.0]), e, v, up) == ALL_KNOWN
    assert v[0] == 8.0 and up[0] == 1.0
    # DC link: duty x high-leg current plus what the upper diode returns
    assert dc_current(up, np.array([-2.0, -3.0, 5.0])) == pytest.approx(0.6 * 5.0 - 2.0)


def _run(model, params, throttle, load, seconds, dt=0.004):
    n = params.shape[0]
    ds = P.initial_drive_state(model)[:n]
    bs = P.initial_battery_state(model)
    out = np.zeros(2 * n + 4)
    for _ in range(int(round(seconds / dt))):
        P.advance_propulsion(model.level, ds, bs, np.full(n, throttle), np.full(n, load), dt, params,
                             model.battery_params, model.table, out)
    return ds, bs, out


@pytest.mark.parametrize("fidelity", ["averaged", "switching"])
def test_no_load_speed_is_kv_v_duty_minus_the_ri_drop(tricopter, fidelity):
    model = P.with_supply(P.build_propulsion(tricopter, fidelity), 14.0)
    p = model.drive_params[:1].copy()
    k_line = 2 * p[0, P.KE]
    kv = 60 / (2 * math.pi * k_line)
    duty = 0.7                                         # the tricopter's ESC map is the identity
    lossless = p.copy()
    lossless[0, P.FRICTION] = lossless[0, P.DAMPING] = 0.0
    ds, bs, out = _run(model, lossless, duty, 0.0, 2.0)
    assert ds[0, 0] * 30 / math.pi == pytest.approx(kv * 14.0 * duty, rel=1e-4)     # no current, no drop
    assert out[5] == pytest.approx(0.0, abs=1e-3)
    ds, bs, out = _run(model, p, duty, 0.0, 2.0)
    i = (p[0, P.FRICTION] + p[0, P.DAMPING] * ds[0, 0]) / k_line      # line current for the friction
    expected = (duty * 14.0 - 2 * p[0, P.R_PH] * i) / k_line
    # the R I drop, and below it by the commutation drop (0.7 % here: 0.5 A through L at 7000 rpm)
    assert ds[0, 0] == pytest.approx(expected, rel=1e-2) and ds[0, 0] < expected
    assert out[5] == pytest.approx(duty * i, rel=0.05)


def test_switched_off_currents_decay_through_the_diodes_into_the_supply(tricopter):
    model = P.with_supply(P.build_propulsion(tricopter, "switching"), 16.0)
    p = model.drive_params[:1].copy()
    ds, bs, out = _run(model, p, 0.8, 3.0e-7, 1.0)
    i_on = ds[0, P.IA:P.IC + 1].copy()
    assert np.max(np.abs(i_on)) > 5.0
    w_on = ds[0, 0]
    n = 1
    out = np.zeros(2 * n + 4)
    charge = 0.0
    currents = []
    for _ in range(200):                                # throttle 0: all six switches open
        P.advance_propulsion(model.level, ds, bs, np.zeros(1), np.full(1, 3.0e-7), 1e-5, p, model.battery_params,
                             model.table, out)
        charge += out[n + 4] * 1e-5
        currents.append(ds[0, P.IA:P.IC + 1].copy())
    currents = np.array(currents)
    assert np.all(currents[-1] == 0.0)                  # decayed, and no current path left
    assert charge < 0.0                                 # the winding energy went back to the supply
    for x in range(3):                                  # no phase current ever reverses through a diode
        nz = currents[:, x][currents[:, x] != 0.0]
        assert np.all(np.sign(nz) == np.sign(nz[0])) if nz.size else True
    assert 0.0 < ds[0, 0] < w_on                        # the rotor coasts down, no brake


@pytest.mark.parametrize("fidelity", ["switching", "averaged"])
def test_energy_from_battery_equals_losses_work_and_stored_energy(tricopter, fidelity):
    """10 s of a varying-throttle flight on the battery: 1 % budget of the issue, here met far tighter."""
    model = P.build_propulsion(tricopter, fidelity)
    p = model.drive_params
    n = model.n_rotors
    ds = P.initial_drive_state(model)
    bs = P.initial_battery_state(model)
    out = np.zeros(2 * n + 4)
    dt = 0.004
    for k in range(2500):
        t = k * dt
        thr = 0.45 + 0.3 * np.sin(2 * math.pi * 0.7 * t + np.arange(n)) * (t > 0.5)
        load = np.full(n, 3.4e-7) * (1 + 0.2 * np.cos(3 * t))
        P.advance_propulsion(model.level, ds, bs, thr, load, dt, p, model.battery_params, model.table, out)
    drawn = bs[1 + 2]                                            # battery.S_ENERGY: terminal energy, J
    kinetic = 0.5 * tricopter.propeller["rotor_inertia_kg_m2"] * np.sum(ds[:, 0] ** 2)
    magnetic = 0.5 * np.sum(p[:, P.L_PH] * np.sum(ds[:, P.IA:P.IC + 1] ** 2, axis=1)) if fidelity == "switching" else 0.0
    parts = ds[:, P.E_COPPER].sum() + ds[:, P.E_FRICTION].sum() + ds[:, P.E_SHAFT].sum() + kinetic + magnetic
    assert drawn > 500.0
    assert parts == pytest.approx(drawn, rel=1e-2)
    assert parts == pytest.approx(drawn, rel=2e-3)
    assert ds[:, P.E_DC].sum() == pytest.approx(drawn, rel=1e-9)       # ESC meters add up to the battery's


def test_torque_is_eq29_with_ki_equal_ke():
    f = np.empty(3)
    back_emf_shapes(math.radians(90), f)               # sector 1: a at +1, b at -1
    assert torque(0.005, f, np.array([8.0, -8.0, 0.0])) == pytest.approx(2 * 0.005 * 8.0)


def test_non_finite_command_is_refused_before_the_state_changes(tricopter):
    model = P.build_propulsion(tricopter, "switching")
    ds = P.initial_drive_state(model)
    bs = P.initial_battery_state(model)
    before = ds.copy(), bs.copy()
    out = np.zeros(10)
    with pytest.raises(ValueError, match="non-finite"):
        P.advance_propulsion(model.level, ds, bs, np.array([0.5, np.nan, 0.5]), np.full(3, 3e-7), 0.004,
                             model.drive_params, model.battery_params, model.table, out)
    assert np.array_equal(ds, before[0]) and np.array_equal(bs, before[1])
