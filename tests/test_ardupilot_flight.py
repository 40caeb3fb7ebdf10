"""Closed loop: the fake ArduCopter (mavlink_bridge/fake_ardupilot.py) flies our plant over the JSON link.

It sends real servo packets over UDP on 127.0.0.1, configured only from the shipped ArduPilot
parameter file (ardupilot_params/<airframe>.parm), so the channel map, the PWM ranges and the tail-tilt
sign are all exercised: a wrong one crashes the vehicle. Assertions are on the plant's truth.
"""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from conftest import ProcessOutput
from mavlink_bridge.ardupilot_json import ArduPilotJsonLink, ardupilot_port
from mavlink_bridge.fake_ardupilot import FakeArduPilot
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.ardupilot_params import parm_path, read_parm
from sitl.daemon import Pacer, run_loop
from sitl.plant import Plant

ROOT = Path(__file__).resolve().parent.parent
MOVE_NE, TURN_DEG, ALT = (1.0, 0.5), 45.0, 5.0


def yaw_deg(q) -> float:
    w, x, y, z = q
    return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def tilt_deg(q) -> float:
    w, x, y, z = q
    return math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y)))))


def fly_in_process(name: str, frame_rate_hz: int):
    airframe = load_airframe(resolve_airframe_path(name))
    plant = Plant(airframe)
    plant.warm_up()
    link = ArduPilotJsonLink(airframe, port=0, idle_timeout_s=5.0)
    log, failure = [], []

    def serve():
        try:
            run_loop(plant, link, Pacer(None), on_step=log.append)
        except Exception as e:          # the plant refused a step: report it, not the fake's time-out
            failure.append(e)

    loop = threading.Thread(target=serve, daemon=True)
    loop.start()
    ap = FakeArduPilot(read_parm(parm_path(airframe).read_text()), link.address, frame_rate_hz=frame_rate_hz)
    try:
        record = ap.fly(altitude_m=ALT, hold_s=4.0, descent_m_s=1.0, hold_move_ne_m=MOVE_NE, hold_turn_deg=TURN_DEG,
                        timeout_s=40.0)
    except TimeoutError:
        if failure:
            t = log[-1].time_us * 1e-6 if log else 0.0
            raise AssertionError(f"the daemon loop stopped at t = {t:.3f} s: {failure[0]!r}") from failure[0]
        raise
    finally:
        ap.close()
        loop.join(10.0)
        link.close()
    return log, record, link.stats


@pytest.mark.parametrize("name,rate", [("tricopter", 1200), ("quad_x", 400)])
def test_fake_arducopter_takes_off_holds_moves_turns_and_lands(name, rate):
    log, record, stats = fly_in_process(name, rate)
    t = np.array([s.time_us for s in log]) * 1e-6
    pos = np.array([s.position_ned_m for s in log])
    ground = np.array([s.on_ground for s in log])
    start = pos[0]
    # lockstep: one step per frame, nothing rejected; a frame resent while the kernel compiled (> 1 s)
    # was answered again without stepping
    assert stats.steps == record.replies == len(log) and stats.malformed_total == 0
    assert stats.resends == record.resends
    assert np.diff(t).min() > 0 and np.diff(t).max() < 1.01 / rate
    # disarmed (first 2 s): it sits still on its gear
    pre = t < 2.0
    assert ground[pre].all() and np.abs(pos[pre] - start).max() < 1e-3
    # climb to 5 m and hold it
    alt = start[2] - pos[:, 2]
    assert 4.8 < alt.max() < 5.4
    hold = (t > 11.0) & (t < 11.9)                      # the last second of the hold (8 s to 12 s)
    assert np.abs(alt[hold] - ALT).max() < 0.25
    target = start[:2] + np.array(MOVE_NE)
    assert np.linalg.norm(pos[hold, :2] - target, axis=1).max() < 0.2
    yaw_hold = np.array([yaw_deg(log[i].quaternion_wxyz) for i in np.flatnonzero(hold)])
    assert np.abs(yaw_hold - (yaw_deg(log[0].quaternion_wxyz) + TURN_DEG)).max() < 8.0
    assert max(tilt_deg(log[i].quaternion_wxyz) for i in np.flatnonzero(hold)) < 5.0
    # landed where it held, at rest, disarmed with the rotors winding down
    end = log[-1]
    assert end.on_ground and np.linalg.norm(end.velocity_ned_m_s) < 0.05
    assert np.linalg.norm(end.position_ned_m[:2] - target) < 0.3
    assert abs(end.position_ned_m[2] - start[2]) < 0.02
    assert record.pwm[-1][ap_channel_of_first_motor(name) - 1] == 1000
    # the JSON battery is the plant's: it sagged under load
    volts = np.array([s.battery_voltage_v for s in log])
    if not np.isnan(volts).all():
        assert np.median(volts[(t > 3) & (t < 12)]) < volts[0] - 0.05


def ap_channel_of_first_motor(name: str) -> int:
    return load_airframe(resolve_airframe_path(name)).section("ardupilot")["motor_channels"][0]


def test_daemon_subprocess_flies_and_resets_when_arducopter_restarts(sitl_instances):
    """`python -m sitl.daemon --autopilot ardupilot` as a real process: take-off and landing, then a
    restarted ArduCopter (new port, frame_count 0) gets a plant back at rest on the ground."""
    n = sitl_instances.free("ardupilot")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "sitl.daemon", "--airframe", "quad_x", "--autopilot", "ardupilot",
                             "--instance", str(n), "--no-log"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        params = read_parm(parm_path(load_airframe(resolve_airframe_path("quad_x"))).read_text())
        ap = FakeArduPilot(params, ("127.0.0.1", ardupilot_port(n)), frame_rate_hz=400)
        record = ap.fly(altitude_m=2.0, hold_s=1.0, climb_m_s=1.0, descent_m_s=1.0, timeout_s=30.0)
        alt = -(np.array(record.position)[:, 2] - record.position[0][2])
        assert 1.8 < alt.max() < 2.4 and abs(alt[-1]) < 0.02
        ap.restart()
        fields = ap.exchange([1000] * 16)
        assert fields["timestamp"] == pytest.approx(1 / 400, abs=1e-5)
        assert fields["position"] == pytest.approx(record.position[0], abs=1e-6)
        assert fields["velocity"] == pytest.approx([0, 0, 0], abs=1e-6)
        ap.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert "ArduPilot restarted" in out


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="CPU affinity is Linux's")
def test_sitl_run_cpu_serves_from_that_cpu_alone_and_flies(sitl_instances):
    """`sitl run --cpu N` (to share ArduCopter's CPU): once listening, every thread of the daemon may
    run on CPU N only, and a flight against it goes as without."""
    cpu = max(os.sched_getaffinity(0))
    n = sitl_instances.free("ardupilot")
    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--autopilot", "ardupilot",
                             "--instance", str(n), "--monitor-port", "0", "--no-log", "--cpu", str(cpu)], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    output = ProcessOutput(proc)
    try:
        assert output.read_until(rb"monitoring: ", 120.0), output.out
        threads = list(Path(f"/proc/{proc.pid}/task").iterdir())
        allowed = {t.name: re.search(r"Cpus_allowed_list:\s*(\S+)", (t / "status").read_text())[1] for t in threads}
        assert len(allowed) >= 2 and set(allowed.values()) == {str(cpu)}, allowed   # the monitoring's receiver too
        params = read_parm(parm_path(load_airframe(resolve_airframe_path("quad_x"))).read_text())
        ap = FakeArduPilot(params, ("127.0.0.1", ardupilot_port(n)), frame_rate_hz=400)
        record = ap.fly(altitude_m=2.0, hold_s=1.0, climb_m_s=1.0, descent_m_s=1.0, timeout_s=30.0)
        ap.close()
        alt = -(np.array(record.position)[:, 2] - record.position[0][2])
        assert 1.8 < alt.max() < 2.4 and abs(alt[-1]) < 0.02
    finally:
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, (output.out + rest).decode()
