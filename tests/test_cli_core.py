"""The machine-readable interface of `sitl trim --json` and `sitl bench --json` (a real subprocess)."""
from __future__ import annotations

import json
import subprocess
import sys

from mavlink_bridge.px4_bench import placements


def sitl(*args):
    r = subprocess.run([sys.executable, "-m", "sitl.cli", *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_trim_json_of_the_tricopter():
    d = sitl("trim", "--airframe", "tricopter", "--json")
    assert d["airframe"] == "tricopter"
    assert len(d["rotor_speeds_rad_s"]) == 3 and len(d["throttles"]) == 3
    assert all(0.0 < t < 1.0 for t in d["throttles"])
    assert 0.0 < d["tail_tilt_rad"] < 0.2
    assert all(len(e) == 2 for e in d["eigenvalues"]) and len(d["eigenvalues"]) == 14
    assert d["unstable_modes"] == sum(1 for re, _ in d["eigenvalues"] if re > 1e-6)
    assert d["max_state_derivative"] < 1e-9


def test_trim_json_of_a_quad_has_no_tilt():
    d = sitl("trim", "--airframe", "quad_x", "--json")
    assert "tail_tilt_rad" not in d and len(d["rotor_speeds_rad_s"]) == 4
    assert max(d["rotor_speeds_rad_s"]) - min(d["rotor_speeds_rad_s"]) < 1e-6


def test_bench_json_lists_each_fidelity_of_the_airframe():
    rows = sitl("bench", "--airframe", "quad_x", "--seconds", "0.02", "--lockstep-steps", "300", "--json")
    levels = {r["fidelity"] for r in rows if "link" not in r}
    assert {"mechanical", "first_order"} <= levels
    for r in rows:
        assert r["airframe"] == "quad_x" and r["steps_per_s"] > 0
        assert abs(r["real_time_factor"] - r["steps_per_s"] * r.get("step_us", 4000) * 1e-6) < 0.1
    lockstep = [r for r in rows if r.get("link") == "px4_lockstep"]
    # one row per CPU placement of the fake PX4 (same CPU, separate CPUs), each beside its socket floor
    assert [r["placement"] for r in lockstep] == [name for name, _, _ in placements()]
    for r in lockstep:
        assert r["daemon_us_per_step"] > 0 and r["socket_floor_us_per_step"] > 0 and r["lockstep_timeouts"] == 0
    ardupilot = [r for r in rows if r.get("link") == "ardupilot_lockstep"]
    assert [r["placement"] for r in ardupilot] == [name for name, _, _ in placements()]
    for r in ardupilot:                  # 1200 Hz exchanges with the lean ArduCopter stand-in
        assert r["step_us"] == 833 and r["daemon_us_per_step"] > 0 and r["plant_us_per_step"] > 0
