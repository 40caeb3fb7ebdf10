"""The PX4 link over real sockets on 127.0.0.1: flights, the lockstep contract, reconnect, UDP, bad input,
and the daemon as a subprocess (autopilot-protocols.md §1, px4-sitl-notes.md §2-3)."""
from __future__ import annotations

import contextlib
import os
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from conftest import ProcessOutput  # noqa: E402
from mavlink_bridge.fake_px4 import FakePx4, hover_mission  # noqa: E402
from mavlink_bridge.px4 import Px4Link  # noqa: E402
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.daemon import Pacer, run_loop  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.sensors import Home, SensorConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SENSORS = SensorConfig(magnetic_year=2026.9)


@contextlib.contextmanager
def daemon(name: str, speed=None, **link_kw):
    """The daemon loop in a thread against a Px4Link on an ephemeral port; yields (link, truths)."""
    airframe = load_airframe(resolve_airframe_path(name))
    home = Home()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    plant.warm_up()
    kw = dict(port=0, home=home, sensor_config=SENSORS, log=lambda s: None)
    kw.update(link_kw)
    link = Px4Link(airframe, **kw)
    truths: list = []
    errors: list = []

    def serve():
        try:
            run_loop(plant, link, Pacer(speed), on_step=truths.append)
        except Exception as e:        # surfaced by the test below
            errors.append(e)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield link, truths
    finally:
        link.close()
        thread.join(20.0)
    assert not errors, errors
    assert not thread.is_alive()


class RawPx4:
    """A bare MAVLink TCP client, to drive the protocol message by message."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.queue: list = []

    def messages(self, timeout_s: float) -> list:
        r, _, _ = select.select([self.sock], [], [], timeout_s)
        if r:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("closed")
            self.queue += self.parser.parse_buffer(data) or []
        out, self.queue = self.queue, []
        return out

    def next(self, kind: str, timeout_s: float = 60.0):          # the first step may compile the plant
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for i, m in enumerate(self.queue):
                if m.get_type() == kind:
                    del self.queue[: i + 1]
                    return m
            r, _, _ = select.select([self.sock], [], [], 0.1)
            if r:
                self.queue += self.parser.parse_buffer(self.sock.recv(65536)) or []
        raise TimeoutError(kind)

    def controls(self, time_usec: int, values, armed: bool = True) -> None:
        c = list(values) + [0.0] * (16 - len(values))
        mode = 1 | (128 if armed else 0)
        self.sock.sendall(mavlink.MAVLink_hil_actuator_controls_message(time_usec, c, mode, 1).pack(self.mav))

    def close(self) -> None:
        self.sock.close()


def rest_height(truths) -> float:
    return float(truths[0].position_ned_m[2])


@pytest.fixture(scope="module", params=["quad_x", "hexa_x"])
def flown(request):
    with daemon(request.param, lockstep_timeout_s=0.5) as (link, truths):   # strict on a loaded machine
        flight = FakePx4(link.airframe, hover_mission(5.0, 3.0), port=link.transport.address[1]).run(240.0)
    return request.param, link, truths, flight


def test_fake_px4_flies_to_5_m_holds_and_lands(flown):
    name, link, truths, flight = flown
    assert flight.completed and flight.landed
    z0 = rest_height(truths)
    up = np.array([z0 - t.position_ned_m[2] for t in truths])
    assert 4.8 < up.max() < 5.4
    # the hold, on the truth: within 0.4 m of the setpoint for its whole duration
    hold = flight.holds[0]
    t0 = flight.first_sensor_time_us + hold.reached_at_s * 1e6
    held = [t for t in truths if t0 <= t.time_us <= t0 + 3e6]
    assert len(held) > 700
    err = [np.linalg.norm(t.position_ned_m - np.array([0.0, 0.0, z0 - 5.0])) for t in held]
    assert max(err) < 0.4
    last = truths[-1]
    assert last.on_ground
    assert np.linalg.norm(last.position_ned_m[:2]) < 0.3
    assert np.linalg.norm(last.velocity_ned_m_s) < 0.05
    assert np.all(last.rotor_speed_rad_s < np.max([t.rotor_speed_rad_s for t in held]) * 0.2)


def test_flight_kept_lockstep_and_px4_accepted_every_sensor(flown):
    name, link, truths, flight = flown
    s = link.stats
    assert s.lockstep_timeouts == 0 and s.malformed_frames == 0 and s.non_finite_controls == 0
    # one actuator message per HIL_SENSOR once PX4's modules were up (80 ms = 20 steps)
    assert s.sensor_messages - s.actuator_messages == pytest.approx(20, abs=2)
    assert flight.stale == set()
    # (the last message or two may be sent while the fake PX4 is already closing)
    assert flight.groups_accepted["accel"] == flight.groups_accepted["gyro"] == flight.sensors_received
    assert s.sensor_messages - 2 <= flight.sensors_received <= s.sensor_messages
    assert flight.groups_accepted["mag"] == flight.groups_accepted["baro"] == pytest.approx(s.sensor_messages / 5, abs=1)
    assert flight.gps_received == pytest.approx(s.sensor_messages / 25, abs=2)
    # HIL_STATE_QUATERNION at the 5000 us PX4 asked for: 200 Hz against 250 Hz steps
    assert s.state_messages == pytest.approx(s.sensor_messages * 0.8, rel=0.01)


def test_lockstep_streams_first_then_one_sensor_per_answer():
    with daemon("quad_x", speed=1.0, lockstep_timeout_s=0.5) as (link, truths):
        px4 = RawPx4(link.transport.address[1])
        first = px4.next("HIL_SENSOR")
        assert first.time_usec == 4000 and first.id == 0
        assert first.fields_updated == 0x1BFF            # IMU + mag + baro on the first step
        streamed = [px4.next("HIL_SENSOR") for _ in range(10)]   # no answer yet: it keeps streaming
        times = [first.time_usec] + [m.time_usec for m in streamed]
        assert np.all(np.diff(times) == 4000)
        assert [m.fields_updated for m in streamed[:5]] == [0x3F, 0x3F, 0x3F, 0x3F, 0x1BFF]
        # engage lockstep: answer the newest sensor seen (an answer from the future would be refused)
        px4.messages(0.05)
        latest = max([streamed[-1].time_usec] + [m.time_usec for m in px4.messages(0.0)
                                                  if m.get_type() == "HIL_SENSOR"])
        px4.controls(latest, [0.0] * 4, armed=False)
        # what was in flight when it engaged arrives; the link then waits for the answer to the newest
        t = max([latest] + [m.time_usec for m in px4.messages(0.2) + px4.messages(0.1) if m.get_type() == "HIL_SENSOR"])
        px4.queue.clear()
        for _ in range(5):                                # exactly one new sensor per answer
            px4.controls(t, [0.0] * 4, armed=False)
            m = px4.next("HIL_SENSOR", 2.0)
            assert m.time_usec == t + 4000
            extra = [x for x in px4.messages(0.1) if x.get_type() == "HIL_SENSOR"]
            assert extra == []                            # nothing more until we answer
            t = m.time_usec
        assert link.stats.lockstep_timeouts == 0
        px4.close()


def test_bounded_wait_steps_on_when_px4_goes_silent_and_stale_controls_stop_motors():
    with daemon("quad_x", lockstep_timeout_s=0.01) as (link, truths):
        px4 = RawPx4(link.transport.address[1])
        m = px4.next("HIL_SENSOR")
        px4.controls(m.time_usec, [0.6] * 4)               # engage lockstep, armed, then silence
        deadline = time.monotonic() + 20.0
        while link.stats.stale_control_stops < 5 and time.monotonic() < deadline:
            px4.messages(0.05)
        assert link.stats.lockstep_timeouts > 50           # the daemon did not hang
        assert link.stats.stale_control_stops >= 5         # > 0.2 s sim without controls: motors stopped
        px4.close()


def test_reconnect_resets_the_plant_and_restarts_px4_time():
    with daemon("quad_x") as (link, truths):
        port = link.transport.address[1]
        px4 = RawPx4(port)
        m = px4.next("HIL_SENSOR")
        for _ in range(400):                               # 1.6 s at full throttle: airborne
            px4.controls(m.time_usec, [1.0] * 4)
            m = px4.next("HIL_SENSOR")
        assert truths[-1].position_ned_m[2] < -2.0
        px4.close()
        px4 = RawPx4(port)                                 # PX4 restarted
        first = px4.next("HIL_SENSOR")
        state = px4.next("HIL_STATE_QUATERNION")
        assert first.time_usec == 4000
        assert state.alt == pytest.approx((488.0 - rest_height(truths)) * 1000, abs=20)
        assert link.stats.sessions == 2
        px4.close()


def test_malformed_frames_and_non_finite_controls_are_counted_and_survived():
    with daemon("quad_x") as (link, truths):
        px4 = RawPx4(link.transport.address[1])
        m = px4.next("HIL_SENSOR")
        good = mavlink.MAVLink_hil_actuator_controls_message(m.time_usec, [0.5] * 16, 129, 1).pack(px4.mav)
        corrupt = bytearray(good)
        corrupt[20] ^= 0xFF                                # payload byte: bad CRC
        px4.sock.sendall(b"\x00garbage\xfd\x01" + bytes(corrupt))
        px4.controls(m.time_usec, [float("nan"), 0.5, float("inf"), 0.5])
        m = px4.next("HIL_SENSOR")
        for _ in range(5):
            px4.controls(m.time_usec, [0.5, 0.5, 0.5, 0.5])
            m = px4.next("HIL_SENSOR")
        assert link.stats.malformed_frames >= 1
        assert link.stats.non_finite_controls == 2
        assert all(np.all(np.isfinite(t.position_ned_m)) for t in truths)
        px4.close()


def test_udp_mode_px4_listens_and_we_send_first():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with daemon("quad_x", speed=None, udp=True, port=port, lockstep_timeout_s=0.5) as (link, truths):
        flight = FakePx4(link.airframe, hover_mission(2.0, 1.0), port=port, udp=True).run(240.0)
    assert flight.completed
    assert 1.8 < rest_height(truths) - min(t.position_ned_m[2] for t in truths) < 2.4
    # in UDP nothing says the fake PX4 has left: the wait for its answer after its last step may time out
    assert link.stats.sessions == 1 and link.stats.lockstep_timeouts <= 2


def test_sitl_run_as_a_subprocess_serves_a_px4_and_stops_on_sigterm(sitl_instances):
    instance = sitl_instances.free("px4")
    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--fast",
                             "--instance", str(instance), "--monitor-port", "0", "--no-log"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    output = ProcessOutput(proc)
    try:
        output.read_until(b"listening on", 120.0)
        assert f"listening on tcp://127.0.0.1:{4560 + instance}".encode() in output.out, output.out
        airframe = load_airframe(resolve_airframe_path("quad_x"))
        flight = FakePx4(airframe, hover_mission(2.0, 1.0), port=4560 + instance).run(240.0)
        assert flight.completed and flight.max_altitude_m == pytest.approx(2.0, abs=0.4)
        output.read_until(b"waiting for the next PX4", 20.0)          # it noticed the fake PX4 leave
    finally:
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=20)
    text = (output.out + rest).decode()
    assert proc.returncode == 0, text
    assert "PX4 connected" in text and "first HIL_ACTUATOR_CONTROLS" in text and "waiting for the next PX4" in text
    assert text.count("listening on") == 1
    # the stop line: every answer of the fake PX4 was a step, and the daemon's own CPU time per step
    stopped = re.search(r"stopped after (\d+) steps, .* CPU per step: link ([\d.]+) us .*, plant ([\d.]+) us", text)
    assert stopped, text
    assert int(stopped[1]) >= flight.controls_sent and float(stopped[2]) > 0 and float(stopped[3]) > 0


@pytest.mark.parametrize("pause_s", [0.0, 1.5])
def test_udp_mode_serves_a_restarted_px4(pause_s):
    """A new HEARTBEAT (PX4 restarted at once) or 1 s of silence (PX4 gone) ends the session: plant reset.
    PX4 time keeps increasing in the first case (the new PX4 may have seen our datagrams already) and
    starts again in the second (autopilot-protocols.md §1.8: time since boot)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with daemon("quad_x", speed=None, udp=True, port=port, lockstep_timeout_s=0.5) as (link, truths):
        fakes = [FakePx4(link.airframe, hover_mission(1.5, 0.5), port=port, udp=True) for _ in range(2)]
        first = fakes[0].run(240.0)
        time.sleep(pause_s)
        second = fakes[1].run(240.0)              # built beforehand: it binds within milliseconds
    assert first.completed and second.completed
    assert link.stats.sessions == 2
    times = np.array([t.time_us for t in truths])
    assert np.sum(np.diff(times) < 0) == 1                    # the plant was reset once
    if pause_s:
        assert second.first_sensor_time_us < first.first_sensor_time_us + 2_000_000
    else:
        assert second.first_sensor_time_us > first.first_sensor_time_us + 4_000_000
