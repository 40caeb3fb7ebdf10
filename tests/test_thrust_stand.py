"""Virtual thrust stand against the measured RCbenchmark sweep a1_11.csv, and its command line."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.thrust_stand import COLUMNS, parse_throttle_range, read_rcbenchmark_csv, run_thrust_stand

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "thrust_stand" / "a1_11.csv"
pytestmark = pytest.mark.skipif(not DATA.exists(), reason="shared measured data not present")


@pytest.fixture(scope="module")
def measured():
    rows = read_rcbenchmark_csv(DATA)
    assert len(rows) == 11 and rows[0]["esc_us"] == 1050 and rows[-1]["esc_us"] == 2000
    return [r for r in rows if r["esc_us"] not in (1905, 2000)]     # the supply's current limit


@pytest.mark.parametrize("fidelity", ["averaged", "switching"])
def test_stand_reproduces_a1_11(measured, fidelity):
    a = load_airframe(resolve_airframe_path("quad_x_5inch"))
    for r in measured:
        sim = run_thrust_stand(a, [r["throttle"]], voltage_v=r["voltage_v"], fidelity=fidelity)[0]
        assert sim["rpm"] == pytest.approx(r["rpm"], rel=0.05)
        assert sim["current_a"] == pytest.approx(r["current_a"], rel=0.10)
        assert sim["thrust_n"] == pytest.approx(r["thrust_n"], rel=0.10)
        assert sim["voltage_v"] == pytest.approx(r["voltage_v"], rel=1e-6)


# The same motor and propeller at about 7.3 V (2S), embedded in the calibration tool (A1_7:
# StrawsonDesign/motor_propeller_testing, modifieddata/a1_7.csv, MIT licence; not in ../shared/data).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from calibrate_thrust_stand import A1_7  # noqa: E402


def test_stand_reproduces_a1_7():
    """The 2S sweep of the same motor and propeller (fitted with a1_11: the voltage-dependent PWM
    ripple loss is identified only across voltages; the held-out checks are other propellers',
    tests/test_calibration.py): speed, current and thrust at every point."""
    a = load_airframe(resolve_airframe_path("quad_x_5inch"))
    for us, gf, volts, amps, rpm in A1_7:
        sim = run_thrust_stand(a, [(us - 1000) / 1000], voltage_v=volts, fidelity="averaged")[0]
        assert sim["rpm"] == pytest.approx(rpm, rel=0.05)
        assert sim["current_a"] == pytest.approx(amps, rel=0.10)
        if gf > 20.0:       # above the load cell's noise floor
            assert sim["thrust_gf"] == pytest.approx(gf, rel=0.10)


def test_stand_outputs_are_consistent():
    a = load_airframe(resolve_airframe_path("tricopter"))
    rows = run_thrust_stand(a, [0.3, 0.6], voltage_v=16.0)
    for r in rows:
        assert set(r) == set(COLUMNS)
        assert r["thrust_gf"] == pytest.approx(r["thrust_n"] / 9.80665 * 1000)
        assert r["shaft_power_w"] == pytest.approx(r["torque_nm"] * r["rpm"] * math.pi / 30)
        assert r["electrical_power_w"] == pytest.approx(r["voltage_v"] * r["current_a"], rel=1e-6)
        assert 0.5 < r["efficiency"] < 0.95
    assert rows[1]["rpm"] > rows[0]["rpm"]


def test_throttle_range_parsing():
    assert np.allclose(parse_throttle_range("0.1:0.5:0.2"), [0.1, 0.3, 0.5])
    assert np.allclose(parse_throttle_range("0.7"), [0.7])
    for bad in ("a:b", "0.5:0.1:0.1", "0:1:0", "1.5", "0:1:0.5:2"):
        with pytest.raises(ValueError):
            parse_throttle_range(bad)


def test_cli_json_and_errors():
    cmd = [sys.executable, "-m", "sitl.cli", "thrust-stand", "--airframe", "quad_x_5inch", "--voltage", "11.1",
           "--throttle", "0.2:0.6:0.4", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)
    assert [r["throttle"] for r in rows] == [0.2, 0.6]
    assert set(rows[0]) == {"throttle", "rpm", "thrust_n", "thrust_gf", "torque_nm", "current_a", "voltage_v",
                            "electrical_power_w", "shaft_power_w", "efficiency"}
    bad = subprocess.run(cmd[:6] + ["--rotor", "7"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "rotor must be 0..3" in bad.stderr
