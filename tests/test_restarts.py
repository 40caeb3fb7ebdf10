"""20 autopilot restarts in a row against a real ``sitl run`` subprocess (issue 13): a PX4 that
reconnects (the fake PX4, cut off in the air as soon as it reached its waypoint) and an ArduPilot whose
frame_count starts again from 0 (the fake ArduCopter, from a new source port, also cut off in the air). Each one must find the
plant back on the ground, at sim time 0, and fly again."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ProcessOutput
from mavlink_bridge.fake_ardupilot import FakeArduPilot
from mavlink_bridge.fake_px4 import FakePx4, hover_mission
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.ardupilot_params import parm_path, read_parm

ROOT = Path(__file__).resolve().parents[1]
RESTARTS = 20


class Daemon(ProcessOutput):
    """``sitl run`` as a subprocess on a free instance; ``port`` is where the autopilot talks to."""

    def __init__(self, *args: str):
        instance = 150 + os.getpid() % 50 if "ardupilot" in args else 90 + os.getpid() % 10
        super().__init__(subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--fast", "--instance", str(instance),
                                      "--monitor-port", "0", "--no-log", *args], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONPATH=str(ROOT))))
        found = self.read_until(rb"listening on (?:tcp|udp):/*127\.0\.0\.1:(\d+)", 180.0)
        assert found, self.out.decode()
        self.port = int(found[1])

    def stop(self) -> str:
        self.proc.send_signal(signal.SIGTERM)
        rest, _ = self.proc.communicate(timeout=30)
        text = (self.out + rest).decode()
        assert self.proc.returncode == 0, text
        return text


class _Reached:
    """A stop condition for FakePx4.run: the first waypoint was reached (then the "PX4" dies mid-air)."""

    fake: FakePx4 | None = None

    def is_set(self) -> bool:
        return bool(self.fake.flight.holds)


def test_px4_restarts_twenty_times_and_each_one_flies_again():
    daemon = Daemon("--airframe", "quad_x")
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    origins, t0 = [], time.monotonic()
    try:
        for k in range(RESTARTS):
            stop = _Reached()
            stop.fake = FakePx4(airframe, hover_mission(1.0, 0.1), port=daemon.port, arm_after_us=150_000,
                                stop=stop, waypoint_timeout_s=20.0)
            flight = stop.fake.run(timeout_s=60.0)
            assert flight.holds, f"restart {k}: did not reach 1 m"
            assert flight.first_sensor_time_us == 4000, f"restart {k}: PX4 time did not start again"
            assert 0.6 < flight.max_altitude_m < 1.5
            origins.append(stop.fake._alt0_m)
        wall = time.monotonic() - t0
    finally:
        text = daemon.stop()
    # every session started with the vehicle back on the ground (the same altitude each time)
    assert max(origins) - min(origins) < 0.02, origins
    assert text.count("PX4 connected") == RESTARTS and "refused: autopilot link 0;" in text
    print(f"{RESTARTS} PX4 restarts, each flown to 1 m, in {wall:.1f} s")


def test_ardupilot_restarts_twenty_times_and_each_one_flies_again():
    daemon = Daemon("--airframe", "tricopter", "--autopilot", "ardupilot")
    params = read_parm(parm_path(load_airframe(resolve_airframe_path("tricopter"))).read_text())
    ap = FakeArduPilot(params, ("127.0.0.1", daemon.port), frame_rate_hz=400)
    starts, t0 = [], time.monotonic()
    try:
        for k in range(RESTARTS):
            if k:
                ap.restart()                           # new source port, frame_count 0
            with pytest.raises(TimeoutError):              # cut off in the air after 2.5 s of sim time
                ap.fly(altitude_m=0.5, hold_s=5.0, climb_m_s=1.0, arm_at_s=0.05, timeout_s=2.5)
            record = ap.record
            z = [p[2] for p in record.position]
            assert record.time_s[0] == pytest.approx(1 / 400, abs=1e-6), f"restart {k}: sim time did not restart"
            assert z[0] - min(z) > 0.25, f"restart {k}: did not climb ({z[0] - min(z):.2f} m)"
            starts.append(z[0])
        wall = time.monotonic() - t0
    finally:
        ap.close()
        text = daemon.stop()
    assert max(starts) - min(starts) < 0.02, starts          # on the ground again each time
    assert "refused: autopilot link 0;" in text
    print(f"{RESTARTS} ArduPilot restarts, each climbing from the ground, in {wall:.1f} s")
