"""ArduPilot SITL JSON link: packet layouts, reply framing, lockstep (resend/restart), bad packets.

Layouts and parser rules: ../shared/reference/autopilot-protocols.md (beside the checkout) section 2 and
ardupilot-sitl-notes.md section 3. Real UDP on 127.0.0.1 throughout.
"""
from __future__ import annotations

import json
import math
import socket
import struct
import threading

import numpy as np
import pytest

from mavlink_bridge.ardupilot_json import (ArduPilotJsonLink, MalformedPacket, OutputDecoder, ardupilot_port,
                                           decode_servo_packet, encode_reply, encode_servo_packet, make_link)
from mavlink_bridge.fake_ardupilot import KEYTABLE_46, KEYTABLE_MASTER, SimJsonParser
from mavlink_bridge.link import AutopilotLink
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.ardupilot_params import ardupilot_outputs
from sitl.types import Truth


@pytest.fixture(scope="module")
def tri():
    return load_airframe(resolve_airframe_path("tricopter"))


@pytest.fixture(scope="module")
def quad():
    return load_airframe(resolve_airframe_path("quad_x"))


def make_truth(time_us=1_234_567, nan_battery=False) -> Truth:
    return Truth(
        time_us=time_us, position_ned_m=np.array([1.5, -2.25, -10.0]), velocity_ned_m_s=np.array([0.5, 0.25, -1.0]),
        quaternion_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), angular_velocity_frd_rad_s=np.array([0.125, -0.5, 0.0625]),
        acceleration_ned_m_s2=np.zeros(3), specific_force_frd_m_s2=np.array([0.0, 0.0, -9.80665]),
        rotor_speed_rad_s=np.array([400.0, 410.0, 420.0]), servo_angle_rad=np.array([0.0]),
        air_density_kg_m3=1.225, altitude_amsl_m=10.0, wind_ned_m_s=np.array([3.0, -1.0, 0.0]), on_ground=False,
        battery_voltage_v=math.nan if nan_battery else 15.5, battery_current_a=12.25, battery_soc=0.9,
        battery_consumed_mah=100.0, motor_current_a=np.array([4.0, 4.0, 4.25]))


# --- servo packet layouts (SIM_JSON.h servo_packet_16 / servo_packet_32) -------------------------
def test_16_channel_packet_golden_bytes():
    pwm = [1000 + i for i in range(16)]
    raw = bytes.fromhex("1a48" "b004" "07000000") + b"".join(v.to_bytes(2, "little") for v in pwm)
    assert len(raw) == 40
    assert encode_servo_packet(1200, 7, pwm) == raw
    pkt = decode_servo_packet(raw)
    assert (pkt.magic, pkt.frame_rate_hz, pkt.frame_count, pkt.pwm_us) == (18458, 1200, 7, tuple(pwm))


def test_32_channel_packet_golden_bytes():
    pwm = [0] * 32
    pwm[0], pwm[31] = 1500, 2000
    raw = bytes.fromhex("8173" "9001" "ffffffff") + b"".join(v.to_bytes(2, "little") for v in pwm)
    assert len(raw) == 72
    assert encode_servo_packet(400, 0xFFFFFFFF, pwm) == raw
    pkt = decode_servo_packet(raw)
    assert (pkt.magic, pkt.frame_rate_hz, pkt.frame_count) == (29569, 400, 0xFFFFFFFF)
    assert pkt.pwm_us[0] == 1500 and pkt.pwm_us[31] == 2000 and len(pkt.pwm_us) == 32


@pytest.mark.parametrize("raw,reason", [
    (b"", "size"),
    (b"\x1a\x48" + bytes(37), "size"),                                  # 39 bytes
    (b"\x1a\x48" + bytes(39), "size"),                                  # 41 bytes
    (struct.pack("<HHI16H", 12345, 1200, 1, *[1500] * 16), "magic"),
    (struct.pack("<HHI16H", 29569, 1200, 1, *[1500] * 16), "magic"),    # 32-channel magic, 16 channels
    (struct.pack("<HHI32H", 18458, 1200, 1, *[1500] * 32), "magic"),    # 16-channel magic, 32 channels
    (struct.pack("<HHI16H", 18458, 0, 1, *[1500] * 16), "frame_rate"),
])
def test_malformed_packets_are_rejected_with_a_reason(raw, reason):
    with pytest.raises(MalformedPacket) as e:
        decode_servo_packet(raw)
    assert e.value.reason == reason


# --- reply framing and key order -----------------------------------------------------------------
def test_reply_golden_text():
    reply = encode_reply(make_truth(), rpm=[1.0, 2.0, 0.0, 3.0])
    assert reply == (
        b'\n{"timestamp":1.234567,"imu":{"gyro":[0.125,-0.5,0.0625],"accel_body":[0.0,0.0,-9.80665]},'
        b'"position":[1.5,-2.25,-10.0],"quaternion":[1.0,0.0,0.0,0.0],"velocity":[0.5,0.25,-1.0],'
        b'"velocity_wind":[3.0,-1.0,0.0],"battery":{"voltage":15.5,"current":12.25},'
        b'"rpm":{"rpm_1":1.0,"rpm_2":2.0,"rpm_3":0.0,"rpm_4":3.0}}\n')
    assert json.loads(reply)["imu"]["accel_body"] == [0.0, 0.0, -9.80665]


@pytest.mark.parametrize("keytable", [KEYTABLE_MASTER, KEYTABLE_46], ids=["master-2025", "4.6"])
def test_arducopter_string_scanner_reads_every_field(keytable):
    parser = SimJsonParser(keytable)
    fields = parser.feed(encode_reply(make_truth(), rpm=[1.0, 2.0, 0.0, 3.0]))
    assert fields is not None, parser.rejected
    assert fields["timestamp"] == pytest.approx(1.234567)
    assert fields["imu.gyro"] == [0.125, -0.5, 0.0625]
    assert fields["imu.accel_body"] == [0.0, 0.0, -9.80665]
    assert fields["position"] == [1.5, -2.25, -10.0]
    assert fields["quaternion"] == [1.0, 0.0, 0.0, 0.0]
    assert fields["velocity"] == [0.5, 0.25, -1.0]         # not velocity_wind's numbers (strstr order)
    assert "attitude" not in fields
    if keytable is KEYTABLE_46:
        assert fields["velocity_wind"] == [3.0, -1.0, 0.0]
        assert (fields["battery.voltage"], fields["battery.current"]) == (15.5, 12.25)
        assert [fields[f"rpm.rpm_{i}"] for i in range(1, 5)] == [1.0, 2.0, 0.0, 3.0]
        assert not any(k.startswith("rc.") for k in fields)


def test_scanner_rejects_what_the_reference_warns_about():
    """The pitfalls the link avoids: blanks after ':' and a missing leading newline."""
    msg = json.loads(encode_reply(make_truth()))
    spaced = ("\n" + json.dumps(msg) + "\n").encode()                 # default separators: '": ['
    parser = SimJsonParser(KEYTABLE_MASTER)
    assert parser.feed(spaced) is None
    first = SimJsonParser(KEYTABLE_MASTER)
    assert first.feed((json.dumps(msg, separators=(",", ":")) + "\n").encode()) is None   # first datagram lost


def test_battery_left_out_when_the_fidelity_has_none():
    reply = encode_reply(make_truth(nan_battery=True))
    assert b"battery" not in reply and b"nan" not in reply.lower()


def test_non_finite_state_is_never_sent():
    t = make_truth()
    bad = Truth(**{**t.__dict__, "velocity_ned_m_s": np.array([0.0, math.nan, 0.0])})
    with pytest.raises(ValueError, match="velocity"):
        encode_reply(bad)


# --- output mapping ------------------------------------------------------------------------------
def test_tricopter_pwm_to_commands(tri):
    d = OutputDecoder(ardupilot_outputs(tri))
    pwm = [0] * 16
    pwm[0], pwm[1], pwm[3], pwm[6] = 1000, 1500, 2000, 2000          # SERVO1, 2, 4 motors; SERVO7 tail
    c = d.decode(tuple(pwm))
    names = [r.name for r in tri.rotors]
    assert dict(zip(names, c.rotor_throttle)) == {"front_right": 0.0, "front_left": 0.5, "tail": 1.0}
    # SERVO7_MAX = +MOT_YAW_SV_ANGLE (30 deg) of pivot, which must yaw the nose right
    assert abs(c.servo_angle_rad[0]) == pytest.approx(math.radians(30.0))
    pwm[6] = 1250                                                       # half way down to SERVO7_MIN
    assert d.decode(tuple(pwm)).servo_angle_rad[0] == pytest.approx(-c.servo_angle_rad[0] / 2)
    pwm[6] = 0                                                          # output disabled: hold
    assert d.decode(tuple(pwm)).servo_angle_rad[0] == pytest.approx(-c.servo_angle_rad[0] / 2)
    pwm[0] = pwm[1] = pwm[3] = 0                                        # motors disabled: off
    assert np.all(d.decode(tuple(pwm)).rotor_throttle == 0.0)


def test_tail_tilt_above_trim_gives_nose_right_yaw(tri):
    """ardupilot-sitl-notes.md section 4: PWM7 > trim asks for positive yaw torque. Check on our
    geometry: the thrust of the tilted tail rotor, turned by the decoded angle, yaws the nose right."""
    d = OutputDecoder(ardupilot_outputs(tri))
    pwm = [1500] * 16
    pwm[6] = 1800
    angle = d.decode(tuple(pwm)).servo_angle_rad[0]
    tail = next(r for r in tri.rotors if r.tilt_servo == 0)
    e = tri.servos[0].axis
    a0 = tail.thrust_axis
    a = a0 * math.cos(angle) + np.cross(e, a0) * math.sin(angle) + e * np.dot(e, a0) * (1 - math.cos(angle))
    yaw_moment = np.cross(tail.position_m, 10.0 * a)[2]
    assert yaw_moment > 0.5


def test_quad_x_channels_follow_arducopter_motor_numbers(quad):
    """Each SERVOn drives the rotor at ArduPilot's motor-n position (AP_MotorsMatrix)."""
    from sitl.ardupilot_params import MOTOR_LAYOUTS
    o = ardupilot_outputs(quad)
    d = OutputDecoder(o)
    layout = MOTOR_LAYOUTS[(o.frame_class, o.frame_type)]
    for n, (angle, spin) in layout.items():
        pwm = [1000] * 16
        pwm[n - 1] = 2000
        k = int(np.argmax(d.decode(tuple(pwm)).rotor_throttle))
        r = quad.rotors[k]
        assert math.degrees(math.atan2(r.position_m[1], r.position_m[0])) == pytest.approx(angle, abs=1e-6)
        assert (r.spin_sign > 0) == (spin == "ccw")


# --- the link over UDP ---------------------------------------------------------------------------
class Steps:
    """Runs the daemon's loop contract in a thread with a stand-in plant that counts steps."""

    def __init__(self, link, n_rotors, n_servos):
        self.link = link
        self.time_us = 0
        self.steps, self.resets, self.commands = 0, 0, []
        self.n_rotors, self.n_servos = n_rotors, n_servos
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def truth(self):
        return make_truth(self.time_us)

    def run(self):
        self.link.publish(self.truth())
        while (req := self.link.next_step()) is not None:
            if req.reset:
                self.time_us, self.resets = 0, self.resets + 1
            self.time_us += req.dt_us
            self.steps += 1
            self.commands.append(req.commands)
            self.link.publish(self.truth())


@pytest.fixture
def link(tri):
    lk = ArduPilotJsonLink(tri, port=0, idle_timeout_s=5.0)
    yield lk
    lk.close()


def client():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(5.0)
    return s


def ask(sock, link, frame_count, pwm=None, rate=1200):
    sock.sendto(encode_servo_packet(rate, frame_count, pwm or [1000] * 16), link.address)
    return sock.recv(65000)


def test_link_is_an_autopilot_link_bound_to_loopback(link):
    assert isinstance(link, AutopilotLink) and link.paces_itself is True
    assert link.address[0] == "127.0.0.1"
    assert ardupilot_port(0) == 9002 and ardupilot_port(3) == 9032


def test_make_link_binds_9002_plus_10_n(tri, sitl_instances):
    n = sitl_instances.free("ardupilot")
    lk = make_link(tri, instance=n)
    try:
        assert lk.address == ("127.0.0.1", 9002 + 10 * n)
    finally:
        lk.close()


def test_each_frame_steps_once_by_one_over_frame_rate_and_replies_to_the_sender(link, tri):
    loop = Steps(link, 3, 1)
    a, b = client(), client()
    stamps = [json.loads(ask(a, link, fc))["timestamp"] for fc in range(3)]
    stamps.append(json.loads(ask(b, link, 3))["timestamp"])            # another source port: answered there
    assert loop.steps == 4
    # 1200 Hz: 833, 833, 834 us ... whose sum stays exact
    assert stamps == pytest.approx([0.000833, 0.001666, 0.0025, 0.003333], abs=1e-9)
    a.close(), b.close()


def test_repeated_frame_count_resends_the_same_reply_without_stepping(link):
    loop = Steps(link, 3, 1)
    s = client()
    first = ask(s, link, 0)
    again = ask(s, link, 0)
    assert again == first and loop.steps == 1 and link.stats.resends == 1
    nxt = ask(s, link, 1)
    assert json.loads(nxt)["timestamp"] > json.loads(first)["timestamp"] and loop.steps == 2
    s.close()


def test_lower_frame_count_means_restart_and_resets_the_plant(link):
    loop = Steps(link, 3, 1)
    s = client()
    for fc in range(100, 110):
        last = ask(s, link, fc)
    assert json.loads(last)["timestamp"] == pytest.approx(10 / 1200, abs=2e-6)
    restarted = client()                                               # new arducopter: new port, count 0
    reply = ask(restarted, link, 0)
    assert loop.resets == 1 and link.stats.resets == 1
    assert json.loads(reply)["timestamp"] == pytest.approx(1 / 1200, abs=2e-6)
    s.close(), restarted.close()


def test_malformed_packets_are_counted_dropped_and_the_link_keeps_working(link):
    loop = Steps(link, 3, 1)
    s = client()
    for junk in (b"", b"hello", bytes(40), struct.pack("<HHI16H", 18458, 0, 1, *[1500] * 16),
                 struct.pack("<HHI32H", 18458, 1200, 1, *[1500] * 32)):
        s.sendto(junk, link.address)
    reply = ask(s, link, 0)                                           # answered, nothing was stepped before
    assert loop.steps == 1 and json.loads(reply)["timestamp"] == pytest.approx(1 / 1200, abs=2e-6)
    assert link.stats.malformed_total == 5
    assert link.stats.malformed == {"size": 2, "magic": 2, "frame_rate": 1}
    s.close()


def test_32_channel_packets_drive_the_same_outputs(link):
    loop = Steps(link, 3, 1)
    s = client()
    pwm = [0] * 32
    pwm[0], pwm[1], pwm[3], pwm[6] = 1200, 1400, 1600, 1500
    s.sendto(encode_servo_packet(1200, 0, pwm), link.address)
    s.recv(65000)
    assert loop.commands[-1].rotor_throttle == pytest.approx([0.2, 0.4, 0.6])
    assert link.stats.channels == 32
    s.close()


def test_close_unblocks_next_step(tri):
    lk = ArduPilotJsonLink(tri, port=0)
    done = threading.Event()
    threading.Thread(target=lambda: (lk.next_step(), done.set()), daemon=True).start()
    lk.close()
    assert done.wait(5.0)


def test_a_vanished_arducopter_does_not_stop_the_link(link):
    loop = Steps(link, 3, 1)
    gone = client()
    gone.sendto(encode_servo_packet(1200, 0, [1000] * 16), link.address)
    gone.close()                          # our reply now meets a closed port (ICMP unreachable)
    s = client()
    for fc in range(1, 4):
        ask(s, link, fc)
    assert loop.steps == 4 and loop.thread.is_alive()
    s.close()
