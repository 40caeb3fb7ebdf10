"""Sim parameters: names, ranges, what each one does to the plant, scenario files."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.plant import Plant
from sitl.servo import S_RATE
from sitl.scenario import ScenarioError, ScenarioPlayer, load_scenario, parse_scenario
from sitl.sim_params import Param, ParamError, ParamTable, SimContext, build_table, parse_assignment, register_provider
from sitl.sim_params import PROVIDERS
from sitl.wind import Wind


@pytest.fixture(scope="module")
def tricopter():
    return Plant(load_airframe(resolve_airframe_path("tricopter")))


@pytest.fixture(scope="module")
def hexa():
    return Plant(load_airframe(resolve_airframe_path("hexa_x")))


def fresh(plant):
    plant.faults.motor_failed[:] = False
    plant.faults.motor_efficiency[:] = 1.0
    plant.faults.propeller_thrust_scale[:] = 1.0
    plant.faults.servo_jam_rad[:] = np.nan
    plant.faults.servo_rate_scale[:] = 1.0
    plant.update_faults()
    wind = Wind()
    return build_table(plant, wind), wind


def test_every_name_is_a_mavlink_param_id_and_every_motor_and_servo_has_its_faults(tricopter, hexa):
    for plant, n_servo in ((tricopter, 1), (hexa, 0)):
        table, _ = fresh(plant)
        assert all(len(n) <= 16 for n in table.names)
        assert len(set(table.names)) == len(table.names)
        for i in range(1, plant.n_rotors + 1):
            assert {f"SIM_MOT{i}_FAIL", f"SIM_MOT{i}_EFF", f"SIM_PROP{i}_CT"} <= set(table.names)
        assert sum(n.startswith("SIM_SRV") and n.endswith("_JAM") for n in table.names) == n_servo
        for name in table.names:             # defaults are the unfaulted plant, calm air
            assert table.value(name) == table.param(name).default


def test_fault_parameters_act_on_the_plant(tricopter):
    table, _ = fresh(tricopter)
    table.set("SIM_MOT2_FAIL", 1)
    table.set("SIM_MOT3_EFF", 0.8)
    table.set("SIM_PROP1_CT", 0.6)
    table.set("SIM_SRV1_RATE", 0.25)
    f = tricopter.faults
    assert f.motor_failed.tolist() == [False, True, False]
    assert f.motor_efficiency[2] == pytest.approx(0.8)
    assert f.propeller_thrust_scale[0] == pytest.approx(0.6)
    assert f.servo_rate_scale[0] == pytest.approx(0.25)
    # the kernel parameters follow (update_faults ran): the servo's rate limit is scaled
    assert tricopter.params.servos[0, S_RATE] == pytest.approx(0.25 * tricopter.airframe.servos[0].rate_limit_rad_s)
    table.set("SIM_SRV1_JAM_DEG", 10.0)
    assert math.isnan(f.servo_jam_rad[0])            # not jammed until SIM_SRV1_JAM says so
    table.set("SIM_SRV1_JAM", 1)
    assert f.servo_jam_rad[0] == pytest.approx(math.radians(10.0))
    table.set("SIM_SRV1_JAM_DEG", -5.0)
    assert f.servo_jam_rad[0] == pytest.approx(math.radians(-5.0))
    table.set("SIM_SRV1_JAM", 2)                     # where it is now
    assert f.servo_jam_rad[0] == pytest.approx(tricopter.truth().servo_angle_rad[0])
    table.set("SIM_SRV1_JAM", 0)
    assert math.isnan(f.servo_jam_rad[0])
    table.set("SIM_MOT2_FAIL", 0)
    assert not f.motor_failed.any()


def test_wind_parameters_set_the_wind(tricopter):
    table, wind = fresh(tricopter)
    table.set("SIM_WIND_SPD", 6.0)
    table.set("SIM_WIND_DIR", 180.0)                 # from the south: blows north
    table.set("SIM_WIND_D", -1.0)
    assert wind.step(0, 0.004, 5.0, np.zeros(3)) == pytest.approx([6.0, 0.0, -1.0], abs=1e-12)
    table.set("SIM_TURB_W20", 7.7)
    a = wind.step(4000, 0.004, 5.0, np.zeros(3))
    assert not np.allclose(a, [6.0, 0.0, -1.0])
    table.set("SIM_WIND_SEED", 5)
    first = wind.step(8000, 0.004, 5.0, np.zeros(3))
    table.set("SIM_WIND_SEED", 5)                    # same seed: the same turbulence again
    assert wind.step(8000, 0.004, 5.0, np.zeros(3)) == pytest.approx(first)


@pytest.mark.parametrize("name, value, match", [
    ("SIM_WIND_SPD", 51.0, r"SIM_WIND_SPD: 51 outside \[0, 50\]"),
    ("SIM_MOT1_EFF", -0.1, "outside"),
    ("SIM_MOT1_FAIL", 0.5, "not a whole number"),
    ("SIM_SRV1_JAM_DEG", 90.0, "outside"),
    ("SIM_WIND_DIR", math.nan, "not a finite number"),
    ("SIM_WIND_DIR", "north", "not a number"),
    ("SIM_MOT9_FAIL", 1.0, "unknown parameter 'SIM_MOT9_FAIL'; similar: .*SIM_MOT1_FAIL"),
])
def test_bad_values_are_refused_and_nothing_changes(tricopter, name, value, match):
    table, _ = fresh(tricopter)
    before = {n: table.value(n) for n in table.names}
    with pytest.raises(ParamError, match=match):
        table.set(name, value)
    with pytest.raises(ParamError, match=match):
        table.request(name, value)
    assert {n: table.value(n) for n in table.names} == before
    assert not tricopter.faults.motor_failed.any()


def test_requests_are_applied_in_order_between_steps(tricopter):
    table, _ = fresh(tricopter)
    table.request("SIM_MOT1_FAIL", 1)
    table.request("SIM_MOT1_FAIL", 0)
    table.request("SIM_MOT2_FAIL", 1)
    assert table.value("SIM_MOT2_FAIL") == 1.0 and not tricopter.faults.motor_failed.any()   # stored, not applied
    applied, problems = table.apply_pending()
    assert applied == [("SIM_MOT1_FAIL", 1.0), ("SIM_MOT1_FAIL", 0.0), ("SIM_MOT2_FAIL", 1.0)] and not problems
    assert tricopter.faults.motor_failed.tolist() == [False, True, False]
    assert table.apply_pending() == ([], [])


def test_a_callback_that_refuses_keeps_the_old_value():
    def apply(v):
        if v > 2:
            raise ValueError("too much for the model")
    table = ParamTable([Param("SIM_X", 0.0, 0.0, 5.0, "test", apply)])
    table.request("SIM_X", 3.0)
    applied, problems = table.apply_pending()
    assert applied == [] and problems == ["SIM_X: too much for the model"]
    assert table.value("SIM_X") == 0.0
    with pytest.raises(ValueError, match="too much"):
        table.set("SIM_X", 4.0)
    assert table.value("SIM_X") == 0.0


def test_table_refuses_bad_definitions():
    with pytest.raises(ParamError, match="1-16 characters"):
        ParamTable([Param("SIM_A_NAME_TOO_LONG", 0, 0, 1, "", print)])
    with pytest.raises(ParamError, match="outside its range"):
        ParamTable([Param("SIM_A", 2, 0, 1, "", print)])
    with pytest.raises(ParamError, match="twice"):
        ParamTable([Param("SIM_A", 0, 0, 1, "", print), Param("SIM_A", 0, 0, 1, "", print)])


def test_registered_providers_add_their_parameters(tricopter):
    seen = []

    def sensor_faults(ctx: SimContext):
        seen.append(ctx.plant)
        return [Param("SIM_EXTRA_FAULT", 0.0, 0.0, 1.0, "a helper's fault", lambda v: None)]

    register_provider(sensor_faults)
    try:
        table, _ = fresh(tricopter)
        assert "SIM_EXTRA_FAULT" in table and seen == [tricopter]
    finally:
        PROVIDERS.remove(sensor_faults)


def test_command_line_assignments():
    assert parse_assignment("SIM_WIND_SPD=5") == ("SIM_WIND_SPD", 5.0)
    assert parse_assignment(" SIM_MOT1_FAIL = 1 ") == ("SIM_MOT1_FAIL", 1.0)
    for bad in ("SIM_WIND_SPD", "=5", "SIM_WIND_SPD=", "SIM_WIND_SPD=fast"):
        with pytest.raises(ParamError):
            parse_assignment(bad)


# --- scenario files ------------------------------------------------------------------------------
def test_scenario_file_fires_its_events_in_time_order(tricopter, tmp_path):
    table, wind = fresh(tricopter)
    path = tmp_path / "motor_out.txt"
    path.write_text("# wind first, then a motor\n"
                    "10   SIM_MOT1_FAIL=1   # the front motor\n"
                    "0    SIM_WIND_SPD=4 SIM_WIND_DIR=270\n"
                    "\n"
                    "12.5 SIM_MOT1_FAIL=0\n")
    events = load_scenario(path, table)
    assert [(e.time_us, e.name, e.value) for e in events] == [
        (0, "SIM_WIND_SPD", 4.0), (0, "SIM_WIND_DIR", 270.0), (10_000_000, "SIM_MOT1_FAIL", 1.0),
        (12_500_000, "SIM_MOT1_FAIL", 0.0)]
    assert events[2].where == f"{path}:2"
    player = ScenarioPlayer(events, table)
    assert [e.name for e in player.due(4000)] == ["SIM_WIND_SPD", "SIM_WIND_DIR"]
    assert wind.settings.speed_m_s == 4.0 and not tricopter.faults.motor_failed[0]
    assert player.due(9_996_000) == []
    assert [e.name for e in player.due(10_000_000)] == ["SIM_MOT1_FAIL"]
    assert tricopter.faults.motor_failed[0]
    player.due(20_000_000)
    assert not tricopter.faults.motor_failed[0]
    assert player.due(30_000_000) == []


def test_scenario_errors_name_file_line_and_parameter(tricopter):
    table, _ = fresh(tricopter)
    text = ("5 SIM_WIND_SPD=80\n"
            "soon SIM_MOT1_FAIL=1\n"
            "7 SIM_MOTOR1_FAIL=1\n"
            "8\n"
            "-1 SIM_MOT1_FAIL=1\n"
            "9 SIM_MOT1_FAIL\n")
    with pytest.raises(ScenarioError) as e:
        parse_scenario(text, "flight.txt", table)
    lines = str(e.value).splitlines()
    assert lines[0].startswith("flight.txt:1: SIM_WIND_SPD: 80 outside [0, 50]")
    assert lines[1].startswith("flight.txt:2: 'soon': expected a time in seconds")
    assert lines[2].startswith("flight.txt:3: unknown parameter 'SIM_MOTOR1_FAIL'")
    assert lines[3].startswith("flight.txt:4: time 8 with nothing to set")
    assert lines[4].startswith("flight.txt:5: time -1: expected seconds")
    assert lines[5].startswith("flight.txt:6: 'SIM_MOT1_FAIL': expected NAME=VALUE")
    assert len(lines) == 6
    assert table.value("SIM_WIND_SPD") == 0.0       # nothing applied


def test_unreadable_scenario_file(tricopter, tmp_path):
    table, _ = fresh(tricopter)
    with pytest.raises(ScenarioError, match="cannot read the scenario file"):
        load_scenario(tmp_path / "missing.txt", table)


def test_battery_faults_change_capacity_sag_and_voltage():
    from sitl.trim import find_hover
    from sitl.types import ActuatorCommands

    def hover(**faults):
        a = load_airframe(resolve_airframe_path("quad_x"))
        plant = Plant(a)
        table = build_table(plant, Wind())
        for name, value in faults.items():
            table.set(name, value)
        trim = find_hover(a)
        plant.reset(trim.state)
        open_circuit = plant.truth().battery_voltage_v          # after reset: no current, no sag
        plant.drive_state[:, 0] = trim.rotor_speeds_rad_s
        cmd = ActuatorCommands(trim.throttles.copy(), trim.servo_angles_rad.copy())
        for _ in range(250):
            plant.step(cmd, 4000)
        t = plant.truth()
        return open_circuit, t.battery_voltage_v, t.battery_current_a, 1.0 - t.battery_soc

    e0, v0, i0, used0 = hover()
    assert used0 > 0 and i0 > 1.0
    e, v, i, used = hover(SIM_BATT_CAP=0.5)
    assert used == pytest.approx(2 * used0, rel=0.02)          # the same charge is twice the fraction
    e, v, i, used = hover(SIM_BATT_RES=4.0)
    assert e == pytest.approx(e0) and (e - v) > 3.0 * (e0 - v0)  # four times the resistance sags more
    cells = Plant(load_airframe(resolve_airframe_path("quad_x"))).airframe.section("battery")["cells_in_series"]
    e, v, i, used = hover(SIM_BATT_DEAD=1)
    assert e == pytest.approx(e0 * (cells - 1) / cells, rel=1e-9)
    assert i > i0                                              # less voltage: more current for the same thrust


@pytest.mark.parametrize("extra, message", [
    (["--param", "SIM_WIND_SPD=99"], "SIM_WIND_SPD: 99 outside [0, 50]"),
    (["--param", "SIM_WIND_SPD"], "expected NAME=VALUE"),
    (["--scenario", "BAD"], "BAD:2: unknown parameter 'SIM_MOT5_FAIL'; similar: SIM_MOT4_FAIL"),
])
def test_sitl_run_refuses_bad_parameters_and_scenarios_before_flying(tmp_path, extra, message, sitl_instances):
    import subprocess
    import sys

    bad = tmp_path / "bad.txt"
    bad.write_text("1 SIM_MOT1_FAIL=1\n2 SIM_MOT5_FAIL=1\n")
    args = [str(bad) if a == "BAD" else a for a in extra]
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--autopilot", "ardupilot",
                          "--instance", str(sitl_instances.free("ardupilot")), "--log-dir", str(tmp_path / "runs"), *args],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert message.replace("BAD", str(bad)) in out.stderr
    assert not (tmp_path / "runs").exists()                  # nothing written


def test_sitl_params_lists_the_table_as_json():
    import json
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "params", "--airframe", "hexa_x", "--json"],
                         capture_output=True, text=True, timeout=120)
    rows = json.loads(out.stdout)
    names = [r["name"] for r in rows]
    assert "SIM_MOT6_FAIL" in names and "SIM_SRV1_JAM" not in names and "SIM_BATT_DEAD" in names
    assert all(r["min"] <= r["default"] <= r["max"] for r in rows)
