"""Drive faults of issue 6 (open phase, ESC desync) and the battery faults, against physics that could fail."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import propulsion as P
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.battery import B_RS, B_RT, B_TAU
from sitl.plant import Plant
from sitl.sim_params import ParamError, build_table
from sitl.trim import find_hover
from sitl.types import ActuatorCommands
from sitl.wind import Wind

LOAD = 1.5e-8          # N m s^2: about the T5040C's M_S / w^2 at 12000 rpm


@pytest.fixture(scope="module")
def five_inch():
    return load_airframe(resolve_airframe_path("quad_x_5inch"))


def _stand(airframe, fidelity, volts=11.0):
    model = P.with_supply(P.build_propulsion(airframe, fidelity), volts)
    return model, model.drive_params[:1].copy()


def _run(model, p, ds, bs, seconds, dt, throttle=0.5, load=LOAD):
    """Advance one rotor; per step its speed (rad/s) and the ESC's mean DC current (A)."""
    out = np.zeros(6)
    speed, current = [], []
    for _ in range(int(round(seconds / dt))):
        P.advance_propulsion(model.level, ds, bs, np.array([throttle]), np.array([load]), dt, p,
                             model.battery_params, model.table, out)
        speed.append(ds[0, P.W])
        current.append(out[5])
    return np.array(speed), np.array(current)


def _torque_at_speed(model, open_phase, rpm=8000.0, periods=4, per_period=60):
    """Electromagnetic torque of the switching level sampled over whole electrical periods at a held
    speed (a flywheel of 1 kg m^2, no load): M_e = I dw/dt + M_f + B w. Also phase a's current."""
    p = model.drive_params[:1].copy()
    p[0, P.INERTIA] = 1.0
    p[0, P.OPEN_PHASE] = open_phase
    ds, bs = P.initial_drive_state(model)[:1], P.initial_battery_state(model)
    w = rpm * math.pi / 30.0
    ds[0, P.W] = w
    dt = 2.0 * math.pi / (p[0, P.POLE_PAIRS] * w) / per_period
    out = np.zeros(6)
    torque, i_a = [], []
    for k in range((periods + 10) * per_period):
        P.advance_propulsion(model.level, ds, bs, np.array([0.5]), np.zeros(1), dt, p, model.battery_params,
                             model.table, out)
        if k >= 10 * per_period:        # the currents' periodic state reached
            torque.append(out[0] * 1.0 + p[0, P.FRICTION] + p[0, P.DAMPING] * ds[0, P.W])
            i_a.append(ds[0, P.IA])
    torque = np.array(torque)
    spectrum = np.abs(np.fft.rfft(torque - torque.mean())) * 2.0 / len(torque)
    harmonic = {k: spectrum[k * periods] for k in range(1, 7)}      # amplitude at k x f_electrical
    return torque, np.array(i_a), harmonic


def test_open_phase_no_current_less_torque_more_ripple(five_inch):
    model, _ = _stand(five_inch, "switching")
    healthy, i_healthy, h0 = _torque_at_speed(model, 0)
    faulty, i_open, h1 = _torque_at_speed(model, 1)
    assert np.max(np.abs(i_healthy)) > 10.0
    assert np.all(i_open == 0.0)                               # the winding is disconnected
    # two conduction intervals of six: a third of the torque-producing time, less after the
    # current's rise from zero in each (L/R against the sector time)
    assert faulty.mean() < 0.5 * healthy.mean()
    assert faulty.std() > 2.0 * healthy.std()
    # the six-step symmetry is broken: the torque now pulses twice per electrical period
    assert h0[6] > 10.0 * h0[2]
    assert h1[2] > 100.0 * h0[2] and h1[2] > h1[6]


def test_averaged_open_phase_equivalent_matches_the_switching_level(five_inch):
    """open_phase_average (two sectors of six, current from zero, diode decay) against the three
    resolved phases: the same steady speed and DC current on the propeller-like load."""
    res = {}
    for fid in ("averaged", "switching"):
        model, p = _stand(five_inch, fid)
        ds, bs = P.initial_drive_state(model)[:1], P.initial_battery_state(model)
        w_ok, i_ok = _run(model, p, ds, bs, 0.5, 0.002)
        p[0, P.OPEN_PHASE] = 2
        w_open, i_open = _run(model, p, ds, bs, 0.6, 0.002)
        res[fid] = (w_ok[-1], i_ok[-1], w_open[-1], np.mean(i_open[-25:]))
    a, s = res["averaged"], res["switching"]
    assert s[2] < 0.8 * s[0] and s[3] < s[1]                  # slower; a third of the conduction time
    assert a[2] == pytest.approx(s[2], rel=0.01)
    assert a[3] == pytest.approx(s[3], rel=0.03)


def test_quad_hovering_with_an_open_phase_loses_that_rotors_speed(five_inch):
    trim = find_hover(five_inch, fidelity="switching")
    plant = Plant(five_inch, fidelity="switching")
    plant.reset(trim.state)
    plant.drive_state[:, 0] = trim.rotor_speeds_rad_s
    table = build_table(plant, Wind())
    cmd = ActuatorCommands(trim.throttles.copy(), trim.servo_angles_rad.copy())
    for _ in range(25):
        plant.step(cmd, 4000)
    before = plant.truth().rotor_speed_rad_s
    assert before == pytest.approx(trim.rotor_speeds_rad_s, rel=0.01)
    table.set("SIM_MOT1_OPEN", 1)
    for _ in range(50):
        plant.step(cmd, 4000)
    after = plant.truth().rotor_speed_rad_s
    assert after[0] < 0.85 * before[0]
    assert np.all(after[1:] > 0.97 * before[1:])
    assert np.all(plant.drive_state[0, P.IA] == 0.0)


def test_desync_stalls_the_rotor_with_current_spikes_and_recovers_when_cleared(five_inch):
    model, p = _stand(five_inch, "switching")
    ds, bs = P.initial_drive_state(model)[:1], P.initial_battery_state(model)
    _run(model, p, ds, bs, 0.5, 0.002)
    w_ok, i_ok = _run(model, p, ds, bs, 0.02, 1e-4)
    p[0, P.DESYNC] = 1
    w_d, i_d = _run(model, p, ds, bs, 0.1, 1e-4)
    assert w_d[-1] < 0.5 * w_ok[-1]                             # the slipping field brakes the rotor
    assert np.max(i_d) > 2.5 * np.max(i_ok)                     # back-EMF adding to the supply
    p[0, P.DESYNC] = 0
    w_r, _ = _run(model, p, ds, bs, 0.5, 0.002)
    assert w_r[-1] == pytest.approx(w_ok[-1], rel=0.01)


@pytest.mark.parametrize("fidelity", ["first_order", "averaged"])
def test_desync_equivalents_spin_the_rotor_down(five_inch, fidelity):
    model = P.build_propulsion(five_inch, fidelity)
    p = model.drive_params[:1].copy()
    ds, bs = P.initial_drive_state(model)[:1], P.initial_battery_state(model)
    w_ok, _ = _run(model, p, ds, bs, 0.5, 0.002)
    p[0, P.DESYNC] = 1
    w_d, i_d = _run(model, p, ds, bs, 0.2, 0.002)
    assert w_d[-1] < 0.6 * w_ok[-1]
    if fidelity == "averaged":
        assert np.all(i_d > 0.0)             # the windings still take the duty's copper loss


def test_fault_parameters_range_checked_and_per_level(five_inch):
    plant = Plant(five_inch, fidelity="switching")
    table = build_table(plant, Wind())
    for name, bad in (("SIM_MOT1_OPEN", 4), ("SIM_MOT1_OPEN", 1.5), ("SIM_MOT1_OPEN", -1), ("SIM_MOT2_DESYNC", 2),
                      ("SIM_MOT4_DESYNC", 0.5)):
        with pytest.raises(ParamError, match=name):
            table.set(name, bad)
    assert "SIM_MOT5_OPEN" not in table
    table.set("SIM_MOT3_OPEN", 3)
    table.set("SIM_MOT4_DESYNC", 1)
    assert plant.propulsion.drive_params[2, P.OPEN_PHASE] == 3 and plant.propulsion.drive_params[3, P.DESYNC] == 1
    table.set("SIM_MOT3_OPEN", 0)
    assert plant.propulsion.drive_params[2, P.OPEN_PHASE] == 0
    # first_order has no windings: no open phase there, but a desync; mechanical has neither
    fo = build_table(Plant(five_inch, fidelity="first_order"), Wind())
    assert "SIM_MOT1_OPEN" not in fo and "SIM_MOT1_DESYNC" in fo
    mech = build_table(Plant(five_inch, fidelity="mechanical"), Wind())
    assert "SIM_MOT1_DESYNC" not in mech
    with pytest.raises(ValueError, match="averaged or switching"):
        Plant(five_inch, fidelity="first_order").set_drive_fault(0, open_phase=1)
    with pytest.raises(ValueError, match="rotor must be 0..3"):
        plant.set_drive_fault(4, desync=True)


def test_dead_cell_takes_its_resistance_with_it(five_inch):
    plant = Plant(five_inch, fidelity="averaged")
    bp = plant.propulsion.battery_params
    rs, rt, tau = bp[B_RS], bp[B_RT], bp[B_TAU]
    cells = five_inch.section("battery")["cells_in_series"]
    table = build_table(plant, Wind())
    table.set("SIM_BATT_DEAD", 1)
    assert bp[B_RS] == pytest.approx(rs * (cells - 1) / cells) and bp[B_RT] == pytest.approx(rt * (cells - 1) / cells)
    assert bp[B_TAU] == pytest.approx(tau)
    table.set("SIM_BATT_RES", 2.0)
    assert bp[B_RS] == pytest.approx(2 * rs * (cells - 1) / cells) and bp[B_TAU] == pytest.approx(2 * tau)


def test_open_phase_motor_starts_only_from_the_sectors_that_do_not_need_it(five_inch):
    """From rest the ESC drives the pair of the rotor's sector: with phase a open, only sectors 0 and 3
    (a undriven, Table 1) have a current path; from the four others the motor does not start."""
    model, _ = _stand(five_inch, "switching")
    for sector_index in range(6):
        p = model.drive_params[:1].copy()
        p[0, P.OPEN_PHASE] = 1
        ds, bs = P.initial_drive_state(model)[:1], P.initial_battery_state(model)
        ds[0, P.THETA] = math.radians(60.0 * sector_index + 30.0)
        w, i = _run(model, p, ds, bs, 0.3, 0.002, throttle=0.3)
        if sector_index in (0, 3):
            assert w[-1] * 30 / math.pi > 4000.0
        else:
            assert w[-1] == 0.0 and np.all(ds[0, P.IA:P.IC + 1] == 0.0)
            assert i[-1] == pytest.approx(p[0, P.QUIESCENT])        # only the ESC's own draw
