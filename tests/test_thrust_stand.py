"""Virtual thrust stand against the measured RCbenchmark sweep a1_11.csv, and its command line."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.stand_csv import read_stand_csv
from sitl.thrust_stand import COLUMNS, parse_throttle_range, run_thrust_stand

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "thrust_stand" / "a1_11.csv"
pytestmark = pytest.mark.skipif(not DATA.exists(), reason="shared measured data not present")


@pytest.fixture(scope="module")
def measured():
    f = read_stand_csv(DATA)
    assert [r["esc_us"] for r, _ in f.dropped] == [1905, 2000]      # the supply's current limit
    return f.rows


@pytest.mark.parametrize("fidelity", ["averaged", "switching"])
def test_stand_reproduces_a1_11(measured, fidelity):
    a = load_airframe(resolve_airframe_path("quad_x_5inch"))
    for r in measured:
        sim = run_thrust_stand(a, [r["throttle"]], voltage_v=r["voltage_v"], fidelity=fidelity)[0]
        assert sim["rpm"] == pytest.approx(r["rpm"], rel=0.05)
        assert sim["current_a"] == pytest.approx(r["current_a"], rel=0.10)
        if r["thrust_n"] > 0.2:       # above the load cell's noise floor (about 20 gf)
            assert sim["thrust_n"] == pytest.approx(r["thrust_n"], rel=0.10)
        assert sim["voltage_v"] == pytest.approx(r["voltage_v"], rel=1e-6)


def test_stand_reproduces_a1_7():
    """The 2S sweep of the same motor and propeller (fitted with a1_11 by `sitl calibrate`; the
    held-out checks are the other propellers', tests/test_calibration.py): speed, current and thrust
    at every point the motor turned."""
    a = load_airframe(resolve_airframe_path("quad_x_5inch"))
    f = read_stand_csv(DATA.with_name("a1_7.csv"))
    assert len(f.rows) == 10
    for r in f.rows:
        sim = run_thrust_stand(a, [r["throttle"]], voltage_v=r["voltage_v"], fidelity="averaged")[0]
        assert sim["rpm"] == pytest.approx(r["rpm"], rel=0.05)
        assert sim["current_a"] == pytest.approx(r["current_a"], rel=0.10)
        if r["thrust_n"] > 0.2:       # above the load cell's noise floor
            assert sim["thrust_n"] == pytest.approx(r["thrust_n"], rel=0.10)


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
