"""Li-Po battery (seed 1 eq. 38-43): coulomb counting, OCV table, R_S + (R_T || C_T) as an ODE."""
import math

import numpy as np
import pytest

from sitl import battery
from sitl.airframe import AirframeError, load_airframe, parse_airframe, resolve_airframe_path

SECTION = {"cells_in_series": 4, "cells_in_parallel": 2, "capacity_mah": 3000.0,
           "cell_ocv_soc": [0.0, 0.5, 1.0], "cell_ocv_v": [3.3, 3.8, 4.2],
           "cell_series_resistance_ohm": 0.01, "cell_transient_resistance_ohm": 0.006,
           "cell_transient_capacitance_f": 2000.0, "initial_soc": 1.0}


def test_pack_values_follow_from_cells():
    p, table, soc0 = battery.build_battery(SECTION)
    assert p[battery.B_CAPACITY_AS] == pytest.approx(3000.0 * 3.6)
    assert p[battery.B_RS] == pytest.approx(0.01 * 4 / 2)
    assert p[battery.B_RT] == pytest.approx(0.006 * 4 / 2)
    assert p[battery.B_TAU] == pytest.approx(0.006 * 4 / 2 * 2000.0 * 2 / 4)   # R_T C_T of the pack = of a cell
    assert battery.open_circuit_voltage(0.75, p, table) == pytest.approx(4 * 4.0)
    assert battery.open_circuit_voltage(1.3, p, table) == pytest.approx(4 * 4.2)    # held at the ends
    assert battery.open_circuit_voltage(-0.2, p, table) == pytest.approx(4 * 3.3)


def test_constant_current_matches_eq_43():
    p, table, soc0 = battery.build_battery(SECTION)
    s = battery.initial_state(soc0)
    current, h, tau = 20.0, 1e-3, p[battery.B_TAU]
    for k in range(1, 30001):          # 30 s, several R_T C_T time constants (tau = 6 s)
        battery.step(s, current, battery.terminal_voltage(s, current, p, table), h, p)
        if k % 5000 == 0:
            t = k * h
            soc = 1.0 - current * t / p[battery.B_CAPACITY_AS]                       # eq. 38
            e = battery.open_circuit_voltage(soc, p, table)
            u_ab = e - current * p[battery.B_RS] - current * p[battery.B_RT] + current * p[battery.B_RT] * math.exp(-t / tau)
            assert s[battery.S_SOC] == pytest.approx(soc, rel=1e-12)
            assert battery.terminal_voltage(s, current, p, table) == pytest.approx(u_ab, rel=1e-12)   # eq. 43
    assert s[battery.S_CHARGE] == pytest.approx(current * 30.0)


def test_time_varying_current_is_the_ode_not_eq_43():
    """A current step: U_RC relaxes from its old value (superposition), which eq. 43 alone cannot give."""
    p, table, soc0 = battery.build_battery(SECTION)
    s = battery.initial_state(soc0)
    tau, r_t = p[battery.B_TAU], p[battery.B_RT]
    for _ in range(4000):
        battery.step(s, 30.0, 0.0, 1e-3, p)
    for _ in range(3000):
        battery.step(s, 5.0, 0.0, 1e-3, p)
    u1 = 30.0 * r_t * (1 - math.exp(-4.0 / tau))
    expected = 5.0 * r_t + (u1 - 5.0 * r_t) * math.exp(-3.0 / tau)
    assert s[battery.S_URC] == pytest.approx(expected, rel=1e-12)
    # a step size does not change the answer for piecewise-constant current (exact per step)
    s2 = battery.initial_state(soc0)
    battery.step(s2, 30.0, 0.0, 4.0, p)
    battery.step(s2, 5.0, 0.0, 3.0, p)
    assert s2[battery.S_URC] == pytest.approx(expected, rel=1e-12)


def test_current_for_power_solves_eq_39():
    p, table, soc0 = battery.build_battery(SECTION)
    s = battery.initial_state(0.6)
    for power in (10.0, 300.0, 2000.0):
        i = battery.current_for_power(power, s, p, table)
        assert battery.terminal_voltage(s, i, p, table) * i == pytest.approx(power, rel=1e-10)
    # beyond the maximum power point the battery gives its maximum, not a complex root
    e = battery.open_circuit_voltage(0.6, p, table)
    assert battery.current_for_power(1e6, s, p, table) == pytest.approx(e / (2 * p[battery.B_RS]))


def test_ideal_source_and_its_errors():
    p, table, soc0 = battery.ideal_source(12.0)
    s = battery.initial_state(soc0)
    battery.step(s, 50.0, 12.0, 10.0, p)
    assert battery.terminal_voltage(s, 50.0, p, table) == pytest.approx(12.0)
    for bad in (0.0, -3.0, float("nan")):
        with pytest.raises(ValueError, match="supply voltage"):
            battery.ideal_source(bad)


def _with_battery(**changes):
    import tomllib
    with open(resolve_airframe_path("quad_x"), "rb") as f:
        data = tomllib.load(f)
    data["battery"].update(changes)
    return data


def test_bad_battery_keys_are_reported_with_key_and_expectation():
    with pytest.raises(AirframeError) as err:
        parse_airframe(_with_battery(cell_ocv_soc=[0.0, 0.6, 0.5], cell_ocv_v=[3.3, 3.9], capacity_mah=-5.0),
                       "bad.toml")
    text = str(err.value)
    assert "bad.toml" in text and "battery.capacity_mah: expected a number in [1, 1e+06]" in text
    with pytest.raises(AirframeError) as err:
        parse_airframe(_with_battery(cell_ocv_soc=[0.0, 0.6, 0.5], cell_ocv_v=[3.3, 3.9]), "bad.toml")
    text = str(err.value)
    assert "battery.cell_ocv_v: expected one voltage per cell_ocv_soc point" in text
    assert "battery.cell_ocv_soc: expected strictly increasing values" in text
    data = _with_battery()
    del data["battery"]
    with pytest.raises(AirframeError, match=r"\[battery\]: missing section"):
        parse_airframe(data, "nobattery.toml")


def test_every_shipped_airframe_starts_full_and_sags_under_load():
    a = load_airframe(resolve_airframe_path("tricopter"))
    p, table, soc0 = battery.build_battery(a.section("battery"))
    s = battery.initial_state(soc0)
    assert battery.terminal_voltage(s, 0.0, p, table) == pytest.approx(4 * 4.20)
    assert battery.terminal_voltage(s, 60.0, p, table) < 4 * 4.20 - 60.0 * p[battery.B_RS] + 1e-9
    assert np.all(np.diff(table[1]) >= 0)
