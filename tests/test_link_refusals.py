"""Frames the links must refuse (issue 13 items 1, 6, 9), over real sockets on 127.0.0.1: a
HIL_ACTUATOR_CONTROLS from the future or the past, a nonsense SET_MESSAGE_INTERVAL, servo packets
whose frame_count ArduPilot cannot send, a silent PX4 client holding the only slot; and how the
refusals show on the daemon's stop line and on the monitoring link."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.ardupilot_json import ArduPilotJsonLink, encode_servo_packet  # noqa: E402
from mavlink_bridge.link import message_interval_us  # noqa: E402
from conftest import ProcessOutput  # noqa: E402
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from test_ardupilot_json import Steps  # noqa: E402
from test_px4_link import RawPx4, daemon, rest_height  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def climb(px4: RawPx4, m, steps: int, throttle: float = 1.0):
    """Answer `steps` HIL_SENSORs in lockstep with this throttle; returns the last sensor."""
    for _ in range(steps):
        px4.controls(m.time_usec, [throttle] * 4)
        m = px4.next("HIL_SENSOR")
    return m


@pytest.mark.parametrize("bad_time", [lambda t: t + 10_000_000, lambda t: 2 ** 62, lambda t: 2 ** 64 - 1])
def test_a_control_from_the_future_is_refused_and_later_frames_still_fly(bad_time):
    with daemon("quad_x", lockstep_timeout_s=2.0) as (link, truths):
        px4 = RawPx4(link.transport.address[1])
        m = climb(px4, px4.next("HIL_SENSOR"), 5, 0.0)
        # the bad frame, with full throttle, before the real answer (idle): it must not be the answer
        px4.controls(bad_time(m.time_usec), [1.0] * 4)
        px4.controls(m.time_usec, [0.0] * 4)
        nxt = px4.next("HIL_SENSOR")
        assert nxt.time_usec == m.time_usec + 4000                   # one step, on the real answer
        assert [x for x in px4.messages(0.2) if x.get_type() == "HIL_SENSOR"] == []   # waits for our answer
        assert link.stats.refused == {"future_time": 1} and link.refusals() == {"future_time": 1}
        assert link._controls.rotor_throttle.tolist() == [0.0] * 4   # the idle answer is what is flown
        # every later, correct frame is adopted: 1.6 s at full throttle leaves the ground
        m = climb(px4, nxt, 400)
        assert rest_height(truths) - truths[-1].position_ned_m[2] > 2.0
        assert link.stats.refused == {"future_time": 1} and link.stats.lockstep_timeouts == 0
        px4.close()


def test_a_stale_control_is_refused_and_counted():
    with daemon("quad_x", lockstep_timeout_s=2.0) as (link, truths):
        px4 = RawPx4(link.transport.address[1])
        m = climb(px4, px4.next("HIL_SENSOR"), 10, 0.5)
        px4.controls(m.time_usec - 8000, [1.0] * 4)                  # older than what was adopted
        px4.controls(m.time_usec, [0.5] * 4)
        nxt = px4.next("HIL_SENSOR")
        assert nxt.time_usec == m.time_usec + 4000
        assert link.refusals() == {"stale_time": 1}
        assert link._controls.rotor_throttle.tolist() == [0.5] * 4
        px4.close()


def test_set_message_interval_nonsense_is_refused_and_the_stream_keeps_its_rate():
    assert [message_interval_us(v, 5000) for v in (-1, 0, 1, 2500.4, 60e6)] == [0, 5000, 1, 2500, 60_000_000]
    assert [message_interval_us(v, 5000) for v in (0.4, -0.5, -2, 0.999, 60e6 + 1, float("nan"),
                                                    float("inf"), -float("inf"))] == [None] * 8
    with daemon("quad_x", lockstep_timeout_s=2.0) as (link, truths):
        px4 = RawPx4(link.transport.address[1])
        m = px4.next("HIL_SENSOR")
        for p2 in (0.4, -0.5, float("nan")):
            px4.sock.sendall(mavlink.MAVLink_command_long_message(
                0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, p2,
                0, 0, 0, 0, 0).pack(px4.mav))
        m = climb(px4, m, 50, 0.0)
        before = link.stats.state_messages
        climb(px4, m, 100, 0.0)
        assert link.stats.refused == {"bad_interval": 3}
        assert link.stats.state_messages - before == pytest.approx(80, abs=2)   # still 5000 us: 200 Hz of 250 Hz
        px4.close()


def test_a_silent_client_gives_way_to_a_new_connection_and_an_active_one_does_not():
    with daemon("quad_x", lockstep_timeout_s=2.0) as (link, truths):
        port = link.transport.address[1]
        silent = socket.create_connection(("127.0.0.1", port), timeout=5.0)   # connects, says nothing
        time.sleep(0.3)
        px4 = RawPx4(port)                       # a restarted PX4: served once the first was silent 1 s
        t0 = time.monotonic()
        first = px4.next("HIL_SENSOR", 20.0)
        assert first.time_usec == 4000 and 0.3 < time.monotonic() - t0 < 10.0
        silent.settimeout(5.0)
        drained = b""
        while chunk := silent.recv(65536):       # the old socket was closed by the daemon
            drained += chunk
        silent.close()
        assert link.stats.replaced_connections == 1 and link.stats.sessions == 2
        # an active PX4 keeps its slot: a newcomer waits until it leaves
        m = climb(px4, first, 5, 0.0)
        late = RawPx4(port)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:        # longer than SILENT_CLIENT_S, answering all along
            m = climb(px4, m, 1, 0.0)
        assert late.messages(0.2) == [] and link.stats.sessions == 2
        px4.close()
        assert late.next("HIL_SENSOR", 20.0).time_usec == 4000
        assert link.stats.sessions == 3 and link.stats.replaced_connections == 1
        late.close()


@pytest.fixture
def ap_link():
    lk = ArduPilotJsonLink(load_airframe(resolve_airframe_path("tricopter")), port=0, idle_timeout_s=5.0)
    yield lk
    lk.close()


def test_ardupilot_frame_counts_it_cannot_send_are_refused_not_a_reset(ap_link):
    loop = Steps(ap_link, 3, 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(5.0)

    def ask(fc):
        s.sendto(encode_servo_packet(1200, fc, [1000] * 16), ap_link.address)
        return json.loads(s.recv(65000))["timestamp"]

    stamps = [ask(fc) for fc in range(1000, 1005)]
    for bad in (1004 + 101, 2 ** 32 - 1, 500, 11):           # a jump, the largest count, two stale ones
        s.sendto(encode_servo_packet(1200, bad, [2000] * 16), ap_link.address)
    stamps.append(ask(1005))                                  # the next real frame: one step on
    s.settimeout(0.3)
    with pytest.raises(socket.timeout):
        s.recv(65000)                                         # refused frames get no reply
    assert np.diff(stamps) == pytest.approx([1 / 1200] * 5, abs=2e-6)
    assert ap_link.stats.refused == {"frame_jump": 2, "stale_frame": 2} and loop.resets == 0 and loop.steps == 6
    assert ap_link.refusals() == {"frame_jump": 2, "stale_frame": 2}
    s.settimeout(5.0)
    assert ask(0) == pytest.approx(1 / 1200, abs=2e-6) and loop.resets == 1    # a restart (count 0) still resets
    s.close()


def test_sitl_run_reports_refusals_on_the_stop_line_and_the_monitoring_link():
    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--fast",
                             "--instance", str(60 + os.getpid() % 30), "--monitor-port", "0", "--no-log"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    output = ProcessOutput(proc)
    try:
        listen = output.read_until(rb"listening on tcp://127.0.0.1:(\d+)", 120.0)
        mon = output.read_until(rb"on udp:127.0.0.1:(\d+)", 10.0)
        assert listen and mon, output.out
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{int(mon[1])}", source_system=255)
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        px4 = RawPx4(int(listen[1]))
        m = climb(px4, px4.next("HIL_SENSOR"), 5, 0.0)
        px4.controls(m.time_usec + 10_000_000, [1.0] * 4)
        m = climb(px4, m, 300, 0.0)                               # 1.2 s of sim time: SYS_STATUS at 2 Hz
        text = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=10.0)
        assert text is not None and text.text == "link refused 1 (future_time 1)"
        deadline = time.monotonic() + 10.0
        while (s := gcs.recv_match(type="SYS_STATUS", blocking=True, timeout=5.0)) is not None \
                and s.errors_count1 == 0 and time.monotonic() < deadline:
            m = climb(px4, m, 20, 0.0)
        assert s is not None and s.errors_count1 == 1 and s.errors_count2 == 0
        px4.close()
        gcs.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
    text = (output.out + rest).decode()
    assert proc.returncode == 0, text
    assert "refused HIL_ACTUATOR_CONTROLS at t = " in text                     # logged when it happened
    assert "refused: autopilot link 1 (future_time 1); monitoring 0, malformed datagrams 0" in text


def test_udp_mode_drops_datagrams_that_do_not_come_from_px4s_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as px4:
        px4.bind(("127.0.0.1", 0))
        px4.settimeout(10.0)
        with daemon("quad_x", udp=True, port=px4.getsockname()[1], lockstep_timeout_s=2.0) as (link, truths):
            _, ours = px4.recvfrom(65536)                       # the link sends first, from its own port
            mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            heartbeat = mavlink.MAVLink_heartbeat_message(0, 12, 0, 0, 0, 3).pack(mav)
            px4.sendto(heartbeat, ours)                          # PX4 answers: one session
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stray:
                for _ in range(2):                               # two more HEARTBEATs would mean "PX4 restarted"
                    stray.sendto(heartbeat, ours)
            deadline = time.monotonic() + 10.0
            while link.refusals().get("foreign_sender", 0) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert link.refusals() == {"foreign_sender": 2}
            assert link.stats.sessions == 1 and link.stats.heartbeats == 1
