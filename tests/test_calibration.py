"""`sitl calibrate` (sitl/calibrate.py, sitl/stand_csv.py): the stand-file reader on the exports'
real headers, a round trip through the virtual thrust stand, the measured motor-a sweeps
(../shared/data/thrust_stand/) predicted across voltages and propellers, and the command."""
import json
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sitl import calibrate as cal
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.stand_csv import StandCsvError, bin_by_throttle, read_stand_csv
from sitl.thrust_stand import run_thrust_stand

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "thrust_stand"
needs_data = pytest.mark.skipif(not (DATA / "a1_11.csv").exists(), reason="shared measured data not present")
G = 9.80665
RIG_A = dict(kv_rpm_v=2600.0, poles=14, diameter_m=0.127, blades=3)     # data README: motor a, 5-inch props

# Headers as the stands write them (Tyto Robotics / RCbenchmark exports; found in public analysis code
# of such exports): series 1585 with thrust in N, 1580 in kgf, 1520 in gf without a torque cell.
HEADER_1585 = ("Time (s),ESC signal (µs),Servo 1 (µs),Servo 2 (µs),Servo 3 (µs),AccX (g),AccY (g),AccZ (g),"
               "Torque (N·m),Thrust (N),Voltage (V),Current (A),Motor Electrical Speed (RPM),"
               "Motor Optical Speed (RPM),Electrical Power (W),Mechanical Power (W),Motor Efficiency (%),"
               "Propeller Mech. Efficiency (N/W),Overall Efficiency (N/W),Vibration (g),App message,"
               "90% settling time (s),Max acceleration (RPM/s),")
HEADER_1580 = ("Time (s),ESC signal (µs),Servo 1 (µs),Servo 2 (µs),Servo 3 (µs),AccX (g),AccY (g),AccZ (g),"
               "Torque (N·m),Thrust (kgf),Voltage (V),Current (A),Motor Electrical Speed (RPM),"
               "Motor Optical Speed (RPM),Electrical Power (W),Mechanical Power (W),Motor Efficiency (%),"
               "Propeller Mech. Efficiency (kgf/W),Overall Efficiency (kgf/W),Vibration (g),App message,")
HEADER_1520 = ("Time (s),ESC signal (µs),Servo 1 (µs),Servo 2 (µs),Servo 3 (µs),Thrust (gf),Voltage (V),Current (A),"
               "Motor Electrical Speed (RPM),Motor Optical Speed (RPM),Electrical Power (W),"
               "Overall Efficiency (gf/W),App message,")


def write_export(path: Path, header: str, rows: list[dict], optical: bool = False, bom: bool = True) -> Path:
    """A stand export of rows (SI dicts with time_s, esc_us, thrust_n, torque_nm, voltage_v, current_a,
    rpm), in the header's own units; rpm in the optical column (electrical 0) if optical."""
    names = header.rstrip(",").split(",")
    lines = [header]
    for r in rows:
        val = {"Time (s)": r["time_s"], "ESC signal (µs)": r["esc_us"], "Thrust (N)": r["thrust_n"],
               "Thrust (kgf)": r["thrust_n"] / G, "Thrust (gf)": r["thrust_n"] / G * 1000,
               "Torque (N·m)": -r.get("torque_nm", 0.0),      # the 1580/1585 sign: a motor spinning the other way
               "Voltage (V)": r["voltage_v"], "Current (A)": r["current_a"],
               "Motor Electrical Speed (RPM)": 0 if optical else r["rpm"],
               "Motor Optical Speed (RPM)": r["rpm"] if optical else 0}
        lines.append(",".join(repr(float(val[n])) if n in val else "" for n in names) + ",")
    path.write_text(("\ufeff" if bom else "") + "\n".join(lines) + "\n", encoding="utf-8")
    return path


# --- reader -------------------------------------------------------------------------------------------
def test_reader_converts_each_export_to_si(tmp_path):
    row = {"time_s": 3.0, "esc_us": 1500.0, "thrust_n": 2.0, "torque_nm": 0.03, "voltage_v": 11.1,
           "current_a": 4.2, "rpm": 12000.0}
    for header, torque, optical in ((HEADER_1585, True, True), (HEADER_1580, True, False), (HEADER_1520, False, False)):
        f = read_stand_csv(write_export(tmp_path / "x.csv", header, [row], optical=optical))
        assert f.format == "rcbenchmark" and not f.dropped
        r = f.rows[0]
        assert r["thrust_n"] == pytest.approx(2.0, rel=1e-12) and r["rpm"] == 12000.0
        assert r["throttle"] == pytest.approx(0.5) and r["voltage_v"] == 11.1 and r["current_a"] == 4.2
        assert f.has_torque == torque and (not torque or r["torque_nm"] == pytest.approx(0.03))
    # the Greek mu instead of the micro sign, no BOM, and the ESC's own calibrated range
    mu = write_export(tmp_path / "mu.csv", HEADER_1520, [row], bom=False)
    mu.write_text(mu.read_text(encoding="utf-8").replace("µ", "\u03bc"), encoding="utf-8")
    f = read_stand_csv(mu, esc_range_us=(1100.0, 1900.0))
    assert f.rows[0]["throttle"] == pytest.approx(0.5)
    # the plain CSV of documented columns
    plain = tmp_path / "plain.csv"
    plain.write_text("throttle,thrust_n,voltage_v,current_a,rpm,torque_nm\n0.5,2.0,11.1,4.2,12000,0.03\n")
    f = read_stand_csv(plain)
    assert f.format == "plain" and f.has_torque and f.rows[0]["esc_us"] == 1500.0


def test_reader_names_what_is_missing(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("Time (s),ESC signal (µs),Thrust (gf),Voltage (V)\n0,1500,100,11\n", encoding="utf-8")
    with pytest.raises(StandCsvError, match=r"bad.csv: not a thrust-stand CSV: no column for Current \(A\), Motor"):
        read_stand_csv(bad)
    odd = tmp_path / "odd.csv"
    odd.write_text(HEADER_1520.replace("Thrust (gf)", "Thrust (stone)") + "\n", encoding="utf-8")
    with pytest.raises(StandCsvError, match="unknown unit 'stone'"):
        read_stand_csv(odd)


def test_ramp_rows_that_lag_and_a_current_limit_are_dropped(tmp_path):
    """A continuously logged ramp: the rows while the speed still climbs fast are dropped as unsteady;
    a supply that current-limits (voltage sagging at the largest current) drops its rows too."""
    t = np.arange(0.0, 20.0, 0.1)
    us = np.clip(1000 + 60 * t, 1100, 2000)
    rpm = np.where(t < 1.7, 300 + 3000 * t, 3000 + 8.0 * (us - 1100))       # fast spin-up, then a slow ramp
    volts = np.where(us < 1900, 11.0, 8.0)
    amps = np.minimum(0.5 + 1e-5 * (us - 1100) ** 2, 10.0)
    amps[us >= 1900] = 10.0
    rows = [{"time_s": a, "esc_us": b, "thrust_n": 1.0, "voltage_v": v, "current_a": i, "rpm": r}
            for a, b, v, i, r in zip(t, us, volts, amps, rpm)]
    f = read_stand_csv(write_export(tmp_path / "ramp.csv", HEADER_1520, rows))
    why = [w for _, w in f.dropped]
    assert any(w.startswith("unsteady") for w in why) and any(w.startswith("supply current limit") for w in why)
    assert all(r["time_s"] >= 1.0 for r in f.rows) and all(r["esc_us"] < 1900 for r in f.rows)
    assert len(bin_by_throttle(f.rows, 30)) <= 30


@needs_data
def test_measured_files_drop_the_current_limit_and_the_unstarted_motor():
    f11, f7 = read_stand_csv(DATA / "a1_11.csv"), read_stand_csv(DATA / "a1_7.csv")
    assert [(r["esc_us"], w.split(":")[0]) for r, w in f11.dropped] == [
        (1905, "supply current limit"), (2000, "supply current limit")]
    assert [r["esc_us"] for r, _ in f7.dropped] == [1050] and "not turning" in f7.dropped[0][1]
    assert len(f11.rows) == 9 and len(f7.rows) == 10


# --- round trip through the virtual thrust stand --------------------------------------------------------
@pytest.fixture(scope="module")
def truth():
    """The shipped 5-inch airframe run on the virtual stand at 11.1 V and 7.4 V (averaged level)."""
    a = load_airframe(resolve_airframe_path("quad_x_5inch"))
    throttles = [0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 1.0]
    return a, {v: run_thrust_stand(a, throttles, voltage_v=v, fidelity="averaged") for v in (11.1, 7.4)}


def _noisy(rows, seed):
    rng = np.random.default_rng(seed)
    out = []
    for k, r in enumerate(rows):
        out.append({"time_s": 2.0 * k, "esc_us": 1000 + 1000 * r["throttle"], "voltage_v": r["voltage_v"],
                    "rpm": r["rpm"] * (1 + 0.002 * rng.standard_normal()),
                    "current_a": r["current_a"] * (1 + 0.003 * rng.standard_normal()),
                    "thrust_n": r["thrust_n"] * (1 + 0.003 * rng.standard_normal()),
                    "torque_nm": r["torque_nm"] * (1 + 0.003 * rng.standard_normal())})
    return out


def _truth_vector(a) -> np.ndarray:
    m, e = a.section("motor"), a.section("esc")
    curve = np.array(e["duty_curve"])
    knots = np.interp(cal.DUTY_KNOTS, np.linspace(0, 1, len(curve)), curve)
    return np.r_[m["phase_to_phase_resistance_ohm"], m["friction_torque_n_m"], m["viscous_damping_n_m_s_rad"],
                 e["quiescent_current_a"], m["pwm_ripple_resistance_ohm"], knots]


@pytest.mark.parametrize("with_torque", [True, False])
def test_round_trip_two_voltages(truth, tmp_path, with_torque):
    """Stand data of a known airframe at two voltages with noise, calibrated back: every fitted
    parameter within three standard errors of the truth, predictions of the noise-free data and of a
    third voltage within 1 % (thrust: rows well above the load cell's assumed noise floor; the lowest,
    0.23 N of 5.5 N, is within 1.2 %). With the torque cell (1585/1580 exports) C_P comes from the torque."""
    a, data = truth
    if with_torque:
        files = [write_export(tmp_path / "hi.csv", HEADER_1585, _noisy(data[11.1], 1), optical=True),
                 write_export(tmp_path / "lo.csv", HEADER_1580, _noisy(data[7.4], 2))]
    else:
        files = [write_export(tmp_path / "hi.csv", HEADER_1520, _noisy(data[11.1], 1)),
                 write_export(tmp_path / "lo.csv", HEADER_1520, _noisy(data[7.4], 2))]
    stand = [read_stand_csv(f) for f in files]
    res = cal.calibrate(stand, cal.Rig(**RIG_A, pwm_frequency_hz=a.section("esc")["pwm_frequency_hz"],
                                       inductance_h=a.section("motor")["phase_to_phase_inductance_h"]))
    law = res.laws["propeller"]
    assert law.cp_from_torque == with_torque
    true = _truth_vector(a)
    for k, v, s, t in zip(cal.MOTOR_NAMES, res.theta, res.std, true):
        if res.status[k] == "fitted":
            assert abs(v - t) <= 3 * s + 1e-9, (k, v, s, t)
    assert res.status["phase_to_phase_resistance_ohm"] == "fitted"      # two voltages identify R
    for v in (11.1, 7.4):
        rows = [{**r, "esc_us": 1000 + 1000 * r["throttle"], "line": 0, "file": "x"} for r in data[v]]
        pred = cal.predict_rows(res.theta, law, rows, res.rig)
        meas = np.array([(r["rpm"], r["current_a"], r["thrust_n"]) for r in rows])
        assert np.all(np.abs(pred[:, :2] / meas[:, :2] - 1) < 0.01), (v, pred[:, :2] / meas[:, :2] - 1)
        # thrust: rows above a tenth of the largest (the assumed noise floor is 1 % of the largest reading)
        strong = meas[:, 2] > 0.1 * meas[:, 2].max()
        assert np.all(np.abs(pred[strong, 2] / meas[strong, 2] - 1) < 0.01), (v, pred[:, 2] / meas[:, 2] - 1)
    third = run_thrust_stand(a, [0.3, 0.6, 0.9], voltage_v=9.25, fidelity="averaged")
    pred = cal.predict_rows(res.theta, law, [{**r, "esc_us": 0.0} for r in third], res.rig)
    meas = np.array([(r["rpm"], r["current_a"], r["thrust_n"]) for r in third])
    assert np.all(np.abs(pred[:, :3] / meas - 1) < 0.01)


# --- measured data: across voltages and propellers ---------------------------------------------------------
@needs_data
def test_a1_11_alone_predicts_the_2s_sweep():
    """One stand file at one pack voltage (3S) predicts the other pack (2S, a1_7.csv) at every row
    within 8 % rpm, 15 % current, 15 % thrust: R held (one voltage cannot identify it), the
    voltage-dependent ripple loss from the shape of its loss over the sweep, the static C_T held at
    the lowest fitted rpm (the 14.6 gf row at 1145 us was 19.6 % high with the extrapolated C_T)."""
    res = cal.calibrate([read_stand_csv(DATA / "a1_11.csv")], cal.Rig(**RIG_A))
    assert "one supply voltage" in res.status["phase_to_phase_resistance_ohm"]
    pts = cal.row_table(res, read_stand_csv(DATA / "a1_7.csv").rows, res.laws["propeller"])
    w = cal.worst(pts)
    assert w["rpm"] < 8.0 and w["current"] < 15.0 and w["thrust"] < 15.0, w
    assert abs(pts[0]["thrust_error_pct"]) < 10.0 and pts[0]["esc_us"] == 1145


@pytest.fixture(scope="module")
def motor_a():
    return cal.calibrate([read_stand_csv(DATA / "a1_11.csv"), read_stand_csv(DATA / "a1_7.csv")], cal.Rig(**RIG_A))


@needs_data
@pytest.mark.parametrize("prop", [2, 3, 4, 5, 6, 7, 8])
def test_other_propellers_on_the_calibrated_motor(motor_a, prop):
    """The motor from both a1 sweeps, another propeller refitted on its 3S sweep (motor and ESC held),
    its 2S sweep (in no fit) predicted: rpm within 6 %, current within 12 %, thrust within 12 % at
    every row above a tenth of the largest thrust (the 2S files read 6 gf with the rotor at rest)."""
    other, fit_pts, (check,) = cal.validate_other_propeller(
        motor_a, read_stand_csv(DATA / f"a{prop}_11.csv"), [read_stand_csv(DATA / f"a{prop}_7.csv")])
    assert np.array_equal(other.theta, motor_a.theta)
    assert cal.worst(fit_pts)["rpm"] < 6.0
    top = max(p["thrust_measured_n"] for p in check)
    for p in check:
        assert abs(p["rpm_error_pct"]) < 6.0 and abs(p["current_error_pct"]) < 12.0, p
        if p["thrust_measured_n"] > 0.1 * top:
            assert abs(p["thrust_error_pct"]) < 12.0, p


@needs_data
def test_joint_fit_is_physical(motor_a):
    """Both a1 voltages: R and the ripple loss identified, within their physical ranges; the ESC map
    monotone and at most full duty; the propeller's static figure of merit C_T^1.5/(sqrt 2 C_P) that
    of a real propeller (0.4-0.8)."""
    p = motor_a.params
    assert motor_a.status["phase_to_phase_resistance_ohm"] == "fitted"
    assert motor_a.status["pwm_ripple_resistance_ohm"] == "fitted"
    lo, hi = motor_a.assumed["r_range_ohm"]
    assert lo < p["phase_to_phase_resistance_ohm"] < hi
    assert p["pwm_ripple_resistance_ohm"] > p["phase_to_phase_resistance_ohm"]
    curve = motor_a.duty_curve()
    assert np.all(np.diff(curve) >= 0) and curve[-1] <= 1.0 and curve[0] > 0
    law = motor_a.laws["propeller"]
    ct, cp = law.thrust_coefficient(12000.0), law.power_coefficient(12000.0)
    assert 0.4 < ct ** 1.5 / (np.sqrt(2) * cp) < 0.8
    assert law.ct[1] >= 0.0     # C_T rises with the Reynolds number


# --- shipped airframes and the command ------------------------------------------------------------------
def _header_command(path: Path) -> list[str]:
    lines = path.read_text().splitlines()
    i = lines.index(next(s for s in lines if s.startswith(cal.MARK_BEGIN)))
    return shlex.split(lines[i + 1].lstrip("# "))


@needs_data
@pytest.mark.parametrize("name", ["quad_x_5inch", "tricopter_5inch"])
def test_shipped_5inch_airframes_are_what_their_command_writes(name, motor_a):
    """The command in the header, refitted: the file's motor, ESC and propeller sections are its output."""
    import argparse
    path = resolve_airframe_path(name)
    argv = _header_command(path)
    assert argv[:2] == ["sitl", "calibrate"]
    ap = argparse.ArgumentParser()
    cal.add_arguments(ap)
    args = ap.parse_args(argv[2:])
    assert [Path(c).name for c in args.csv] == ["a1_11.csv", "a1_7.csv"] and args.kv == 2600 and args.poles == 14
    shipped = tomllib.loads(path.read_text())
    fresh = tomllib.loads("\n".join(cal.sections(motor_a, load_airframe(path)).values()))
    for sec in ("motor", "esc", "propeller"):
        for k, v in fresh[sec].items():
            if isinstance(v, str):
                assert shipped[sec][k] == v, (sec, k)
            else:
                assert np.allclose(shipped[sec][k], v, rtol=2e-3, atol=1e-6), (sec, k)


@needs_data
def test_cli_writes_an_airframe_the_other_commands_accept(tmp_path):
    out, png = tmp_path / "my_quad.toml", tmp_path / "fit.png"
    cmd = [sys.executable, "-m", "sitl.cli", "calibrate", str(DATA / "a1_11.csv"), "--kv", "2600", "--poles", "14",
           "--diameter-m", "0.127", "--blades", "3", "--out", str(out), "--json", "--plot", str(png),
           "--validate", str(DATA / "a1_7.csv")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert [d["esc_us"] for d in doc["files"][0]["dropped"]] == [1905, 2000]
    assert "current limit" in doc["files"][0]["dropped"][0]["reason"]
    assert any("PWM frequency" in s for s in doc["assumptions"]) and any("R range" in s for s in doc["assumptions"])
    assert set(doc["parameters"]["pwm_ripple_resistance_ohm"]) == {"value", "std_error", "status"}
    assert len(doc["validation"][0]["points"]) == 10 and png.stat().st_size > 10000
    text = out.read_text()
    assert text.startswith(cal.MARK_BEGIN) and 'name = "my_quad"' in text
    check = subprocess.run([sys.executable, "-m", "sitl.cli", "airframe", "check", str(out)], capture_output=True,
                           text=True, timeout=600)
    assert check.returncode == 0 and "ok: my_quad" in check.stdout, check.stderr
    a = load_airframe(out)
    assert a.section("motor")["pole_count"] == 14 and a.propeller["diameter_m"] == 0.127
    stand = run_thrust_stand(a, [0.5], voltage_v=11.0)[0]
    assert stand["rpm"] == pytest.approx(12400, rel=0.05)          # a1_11.csv: 12380 rpm at 1525 us, 10.99 V
    bad = subprocess.run(cmd[:4] + [str(tmp_path / "none.csv")] + cmd[5:], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "none.csv" in bad.stderr
