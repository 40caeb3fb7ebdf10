"""Truth logs (a .tlog that pymavlink and mavlogdump read, a CSV of the state, run.json) and
`sitl plot`'s PNGs."""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.monitoring import Monitoring  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.readout import Readout  # noqa: E402
from sitl.truth_log import csv_columns, read_csv  # noqa: E402
from sitl.trim import find_hover  # noqa: E402
from sitl.types import ActuatorCommands  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def fly(tmp_path, name="tricopter", seconds=1.0, scenario=None, **kw):
    """Hover trim for a while, with a scenario; returns (log directory, truths by time)."""
    a = load_airframe(resolve_airframe_path(name))
    plant = Plant(a)
    trim = find_hover(a)
    plant.reset(trim.state)
    plant.drive_state[:, 0] = trim.rotor_speeds_rad_s
    cmd = ActuatorCommands(trim.throttles.copy(), trim.servo_angles_rad.copy())
    m = Monitoring(plant, port=0, log_dir=tmp_path / "logs", scenario=scenario, log=lambda s: None, **kw)
    truths = {}
    try:
        for _ in range(round(seconds / 0.004)):
            plant.step(cmd, 4000)
            t = plant.truth()
            truths[t.time_us] = t
            m(t)
    finally:
        m.close()
    return m.log_dir, truths, plant


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flight")
    scenario = tmp / "s.txt"
    scenario.write_text("0.2 SIM_WIND_SPD=4 SIM_WIND_DIR=90\n0.6 SIM_SRV1_JAM=2\n")
    return fly(tmp, scenario=scenario, params=["SIM_TURB_W20=5"])


def test_the_tlog_reads_back_with_pymavlink(run):
    log_dir, truths, _ = run
    tlog = mavutil.mavlink_connection(str(log_dir / "monitor.tlog"))
    kinds, stamps, atts = {}, [], []
    while (m := tlog.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
        stamps.append(m._timestamp)
        if m.get_type() == "ATTITUDE":
            atts.append(m)
    assert {"HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
            "BATTERY_STATUS", "SYS_STATUS", "NAMED_VALUE_FLOAT", "WIND_COV", "ESC_STATUS", "ESC_INFO"} <= set(kinds)
    assert "BAD_DATA" not in kinds
    assert kinds["ATTITUDE"] == pytest.approx(50, abs=1)
    assert np.all(np.diff(stamps) >= 0)
    # the record time is the run's start plus sim time
    t0 = atts[0]._timestamp - atts[0].time_boot_ms / 1000
    for m in atts:
        assert m._timestamp - t0 == pytest.approx(m.time_boot_ms / 1000, abs=1e-6)
        tr = truths[m.time_boot_ms * 1000]
        assert m.yawspeed == pytest.approx(tr.angular_velocity_frd_rad_s[2], abs=1e-6)


def test_mavlogdump_reads_the_tlog(run):
    log_dir, _, _ = run
    tool = shutil.which("mavlogdump.py")
    if tool is None:
        pytest.skip("mavlogdump.py (pymavlink's script) is not on PATH")
    out = subprocess.run([sys.executable, tool, "--types", "ATTITUDE,WIND_COV", str(log_dir / "monitor.tlog")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert sum("ATTITUDE {" in line for line in lines) == pytest.approx(50, abs=1)
    assert sum("WIND_COV {" in line for line in lines) == pytest.approx(5, abs=1)


def test_csv_holds_every_state_and_the_events(run):
    log_dir, truths, plant = run
    d = read_csv(log_dir / "truth.csv")
    assert list(d) == csv_columns(plant.airframe, plant.fidelity)
    assert {"rotor1_phase_a_a", "rotor3_dc_a", "servo1_deg", "battery_soc", "wind_e_m_s"} <= set(d)
    assert len(d["time_s"]) == pytest.approx(50, abs=1)          # 50 Hz of sim time
    for k in (0, 10, -1):
        tr = truths[round(d["time_s"][k] * 1e6)]
        assert [d["north_m"][k], d["east_m"][k], d["down_m"][k]] == pytest.approx(tr.position_ned_m, rel=1e-6, abs=1e-6)
        assert d["rotor2_rpm"][k] == pytest.approx(tr.rotor_speed_rad_s[1] * 60 / (2 * math.pi), rel=1e-6)
        assert d["battery_v"][k] == pytest.approx(tr.battery_voltage_v, rel=1e-6)
        assert d["servo1_deg"][k] == pytest.approx(math.degrees(tr.servo_angle_rad[0]), rel=1e-5, abs=1e-6)
    # switching fidelity: three phase currents that sum to zero (star point), and a wind that changed at 0.2 s
    k = -1
    assert abs(d["rotor1_phase_a_a"][k] + d["rotor1_phase_b_a"][k] + d["rotor1_phase_c_a"][k]) < 1e-6
    assert np.ptp(d["rotor1_phase_a_a"]) > 1.0
    assert np.all(np.abs(d["wind_e_m_s"][d["time_s"] < 0.19]) < 2.0)
    assert np.mean(d["wind_e_m_s"][d["time_s"] > 0.3]) == pytest.approx(-4.0, abs=1.5)
    run_info = json.loads((log_dir / "run.json").read_text())
    assert run_info["airframe"] == plant.airframe.name and run_info["fidelity"] == "switching"
    assert [(e["name"], e["value"]) for e in run_info["events"]] == [
        ("SIM_TURB_W20", 5.0), ("SIM_WIND_SPD", 4.0), ("SIM_WIND_DIR", 90.0), ("SIM_SRV1_JAM", 2.0)]
    assert run_info["events"][1]["time_s"] == pytest.approx(0.2, abs=0.005)


def _not_blank(path):
    import matplotlib.image as mpimg
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    image = mpimg.imread(path)
    assert image.shape[0] > 200 and image.shape[1] > 400
    rgb = image[..., :3]
    assert rgb.std() > 0.02                                     # not one colour
    assert (rgb.reshape(-1, 3).std(axis=1) > 0.05).mean() > 0.001   # some coloured (plotted) pixels


def test_sitl_plot_writes_png_figures(run, tmp_path):
    log_dir, _, _ = run
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "plot", str(log_dir), "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == ["attitude.png", "battery.png", "rotors.png", "tilt.png", "trajectory.png", "wind.png"]
    assert out.stdout.split() == [str(tmp_path / n) for n in
                                  ("trajectory.png", "attitude.png", "rotors.png", "battery.png", "tilt.png",
                                   "wind.png")]
    for name in names:
        _not_blank(tmp_path / name)


def test_sitl_plot_explains_a_missing_log(tmp_path):
    out = subprocess.run([sys.executable, "-m", "sitl.cli", "plot", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "no truth.csv there" in out.stderr


def test_a_quad_without_servos_has_no_tilt_figure(tmp_path):
    from sitl.plot import plot_log
    log_dir, _, _ = fly(tmp_path, "quad_x", seconds=0.2, log_rate_hz=0)
    assert len(read_csv(log_dir / "truth.csv")["time_s"]) == 50              # every step
    names = sorted(p.name for p in plot_log(log_dir))
    assert "tilt.png" not in names and "rotors.png" in names


def test_a_plant_reset_is_recorded(tmp_path):
    a = load_airframe(resolve_airframe_path("quad_x"))
    plant = Plant(a)
    m = Monitoring(plant, port=0, log_dir=tmp_path, log=lambda s: None)
    idle = ActuatorCommands.idle(4, 0)
    for _ in range(10):
        plant.step(idle, 4000)
        m(plant.truth())
    plant.reset()                               # what run_loop does when the autopilot restarts
    plant.step(idle, 4000)
    m(plant.truth())
    m.close()
    events = json.loads((m.log_dir / "run.json").read_text())["events"]
    assert events == [{"time_s": 0.004, "name": "PLANT_RESET", "value": 1.0,
                       "source": "the autopilot restarted; sim time starts again"}]


# --- size cap and a full disk (issue 13 item 7) -----------------------------------------------------
def test_the_log_stops_at_its_size_cap_with_one_warning_and_the_vehicle_flies_on(tmp_path):
    a = load_airframe(resolve_airframe_path("quad_x"))
    plant = Plant(a)
    said: list[str] = []
    m = Monitoring(plant, port=0, log_dir=tmp_path, log_rate_hz=0.0, log_max_mb=0.2, log=said.append)
    idle = ActuatorCommands.idle(4, 0)
    for _ in range(2000):                       # 8 s at every step: well over 200 kB
        plant.step(idle, 4000)
        m(plant.truth())
    m.close()
    warnings = [s for s in said if "logging stopped" in s]
    assert len(warnings) == 1 and "size cap of 0.2 MB" in warnings[0], said
    size = (m.log_dir / "truth.csv").stat().st_size + (m.log_dir / "monitor.tlog").stat().st_size
    assert 0.15e6 < size <= 0.2e6
    assert plant.truth().time_us == 2000 * 4000                   # flew on after the log stopped
    stopped = json.loads((m.log_dir / "run.json").read_text())["logging_stopped"]
    rows = read_csv(m.log_dir / "truth.csv")["time_s"]
    assert stopped["time_s"] < 8.0 and rows[-1] <= stopped["time_s"] + 1e-9 and len(rows) > 100


def test_a_full_disk_stops_the_log_with_one_warning_and_the_vehicle_flies_on(tmp_path):
    """/dev/full answers every write with ENOSPC, as a full disk does."""
    from sitl.truth_log import CSV_NAME, RUN_NAME, TLOG_NAME, TruthLog
    a = load_airframe(resolve_airframe_path("quad_x"))
    plant = Plant(a)
    log_dir = tmp_path / "full"
    log_dir.mkdir()
    for name in (TLOG_NAME, CSV_NAME, RUN_NAME):
        (log_dir / name).symlink_to("/dev/full")
    said: list[str] = []
    log = TruthLog(log_dir, plant, rate_hz=0.0, warn=said.append)
    readout = Readout(plant)
    idle = ActuatorCommands.idle(4, 0)
    for _ in range(500):
        plant.step(idle, 4000)
        t = plant.truth()
        log.write_frames([b"\xfd" + bytes(40)], t.time_us)
        log.record(t.time_us, readout.take())
    log.close()
    assert len(said) == 1 and "No space left on device" in said[0] and "the vehicle flies on" in said[0], said
    assert log.stopped and plant.truth().time_us == 500 * 4000


@pytest.mark.parametrize("name, fidelity", [("tricopter", "switching"), ("tricopter", "averaged"), ("quad_x", None)])
def test_each_csv_row_is_what_the_csv_module_writes_of_its_values(tmp_path, name, fidelity):
    """The row is written with one format string (truth_log.TruthLog.record): byte for byte what
    csv.writer writes of the values one by one, time to the microsecond, the rest to 7 significant
    digits, per rotor its rpm, thrust, DC current and (switching) phase or (averaged) line currents."""
    import csv
    import io

    from sitl import propulsion
    from sitl.truth_log import CSV_NAME, TruthLog
    from sitl.rotations import euler_from_quaternion
    a = load_airframe(resolve_airframe_path(name))
    plant = Plant(a, fidelity=fidelity)
    log = TruthLog(tmp_path, plant, rate_hz=0.0)
    readout = Readout(plant)
    expected = io.StringIO()
    reference = csv.writer(expected)
    reference.writerow(csv_columns(a, plant.fidelity))
    cmd = ActuatorCommands(np.linspace(0.4, 0.9, plant.n_rotors), np.full(plant.n_servos, 0.2))
    for _ in range(150):
        plant.step(cmd, 4000)
        t = plant.truth()
        log.record(t.time_us, readout.take())
        roll, pitch, yaw = euler_from_quaternion(t.quaternion_wxyz)
        values = [*t.position_ned_m, *t.velocity_ned_m_s, *t.quaternion_wxyz, *np.degrees([roll, pitch, yaw]),
                  *t.angular_velocity_frd_rad_s, *t.acceleration_ned_m_s2, *t.specific_force_frd_m_s2,
                  t.air_density_kg_m3, t.altitude_amsl_m, *t.wind_ned_m_s, int(t.on_ground), t.battery_voltage_v,
                  t.battery_current_a, t.battery_soc, t.battery_consumed_mah]
        for i in range(plant.n_rotors):
            values += [t.rotor_speed_rad_s[i] * 60 / (2 * math.pi), plant.thrusts_n[i], t.motor_current_a[i]]
            values += list(plant.drive_state[i, propulsion.IA:propulsion.IC + 1]) if plant.fidelity == "switching" \
                else [plant.drive_state[i, propulsion.IA]] if plant.fidelity == "averaged" else []
        values += list(np.degrees(t.servo_angle_rad))
        reference.writerow([f"{t.time_us * 1e-6:.6f}"] + [f"{float(v):.7g}" for v in values])
    log.close()
    written = (tmp_path / CSV_NAME).read_bytes().decode()
    assert written == expected.getvalue() and written.count("\r\n") == 151
