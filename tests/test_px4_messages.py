"""Byte-level checks of every message the PX4 link sends, against the common.xml layout (MAVLink 2 wire
order: fields by size, extensions last, trailing zero bytes truncated) and PX4's units and bitmasks
(autopilot-protocols.md §1.4-1.7), and of the actuator decoding."""
from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.px4 import (ActuatorMap, Encoder, Px4Link, pack_hil_gps, pack_hil_sensor,  # noqa: E402
                                pack_hil_state_quaternion)
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.sensors import HAS_ACCEL, HAS_BARO, HAS_GYRO, HAS_MAG, GpsFix, Home, MapProjection, SensorSample  # noqa: E402
from sitl.types import Truth  # noqa: E402

CRC_EXTRA = {107: 108, 113: 124, 115: 4}


def frame(data: bytes) -> tuple[int, bytes]:
    """Check a MAVLink 2 frame (magic, length, CRC with crc_extra) and return (msgid, payload)."""
    assert data[0] == 0xFD
    n = data[1]
    assert len(data) == 10 + n + 2
    msgid = data[7] | data[8] << 8 | data[9] << 16
    crc = mavutil.x25crc(data[1:10 + n])
    crc.accumulate(bytes([CRC_EXTRA[msgid]]))
    assert struct.unpack("<H", data[10 + n:12 + n])[0] == crc.crc
    return msgid, data[10:10 + n]


def padded(payload: bytes, size: int) -> bytes:
    return payload + bytes(size - len(payload))     # MAVLink 2 drops trailing zeros


def mav():
    return Encoder()


def pymavlink_bytes(msg) -> bytes:
    return msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=200))


def sample(mag=True, baro=True) -> SensorSample:
    """Accel and gyro always; mag and baro when asked (the slots of an absent group hold junk)."""
    values = np.array([0.1, -0.2, -9.81, 0.01, 0.02, -0.03, 0.21, 0.01, 0.43, 95480.5, 11.98, 488.2])
    return SensorSample(time_us=123456, values=values,
                        has=HAS_ACCEL | HAS_GYRO | (HAS_MAG if mag else 0) | (HAS_BARO if baro else 0))


@pytest.mark.parametrize("mag, baro, bits", [(False, False, 0x003F), (True, False, 0x01FF),
                                              (False, True, 0x1A3F), (True, True, 0x1BFF)])
def test_hil_sensor_layout_units_and_bitmask(mag, baro, bits):
    msgid, p = frame(pack_hil_sensor(mav(), 987654321, sample(mag, baro)))
    assert msgid == 107
    f = struct.unpack("<Q13fIB", padded(p, 65))
    assert f[0] == 987654321
    assert f[1:4] == pytest.approx([0.1, -0.2, -9.81], abs=1e-6)            # m/s^2, specific force, FRD
    assert f[4:7] == pytest.approx([0.01, 0.02, -0.03], abs=1e-7)            # rad/s
    assert f[7:10] == pytest.approx([0.21, 0.01, 0.43] if mag else [0, 0, 0], abs=1e-7)   # gauss
    assert f[10] == pytest.approx(954.805 if baro else 0.0, abs=1e-3)        # hPa
    assert f[11] == 0.0                                                      # no airspeed sensor
    assert f[12] == pytest.approx(488.2 if baro else 0.0, abs=1e-3)
    assert f[13] == pytest.approx(11.98 if baro else 0.0, abs=1e-5)          # degC, with baro only
    assert f[14] == bits
    assert f[15] == 0                                                        # id 0: drives PX4's clock
    # a group counts only with all its bits (PX4 SensorSource): BARO = 6656, never bit 31 RESET
    assert (f[14] & 6656 == 6656) == baro and (f[14] & 448 == 448) == mag and not f[14] & (1 << 31)
    # byte for byte what pymavlink packs
    assert pack_hil_sensor(mav(), 987654321, sample(mag, baro)) == pymavlink_bytes(
        mavlink.MAVLink_hil_sensor_message(*f[:16]))


def test_hil_gps_units():
    fix = GpsFix(time_us=5_000_000, lat_deg=47.3977421, lon_deg=8.5455938, alt_m=493.25,
                 velocity_ned_m_s=np.array([3.0, -4.0, 0.5]), eph_m=0.3, epv_m=0.4, satellites=12)
    msgid, p = frame(pack_hil_gps(mav(), 1_765_000_000_000_000, fix))
    assert msgid == 113
    f = struct.unpack("<QiiiHHHhhhHBBBH", padded(p, 39))     # id and yaw are MAVLink 2 extensions
    utc, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix_type, sats, gps_id, yaw = f
    assert utc == 1_765_000_000_000_000                 # UNIX epoch us (PX4: time_utc_usec)
    assert (lat, lon) == (473977421, 85455938)          # degE7
    assert alt == 493250                                # mm AMSL
    assert (eph, epv) == (30, 40)                       # cm, as PX4 reads them (x 0.01 -> m)
    assert (vn, ve, vd) == (300, -400, 50) and vel == 500   # cm/s NED, ground speed
    assert cog == round((math.degrees(math.atan2(-4, 3)) % 360) * 100)    # cdeg
    assert fix_type == 3 and sats == 12 and gps_id == 0 and yaw == 0
    assert pack_hil_gps(mav(), 1_765_000_000_000_000, fix) == pymavlink_bytes(mavlink.MAVLink_hil_gps_message(
        utc, fix_type, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, sats, gps_id, yaw))


def test_hil_state_quaternion_units():
    q = np.array([math.cos(0.3), 0.0, 0.0, math.sin(0.3)])
    truth = Truth(time_us=0, position_ned_m=np.array([10.0, -20.0, -5.0]), velocity_ned_m_s=np.array([1.0, 2.0, -0.5]),
                  quaternion_wxyz=q, angular_velocity_frd_rad_s=np.array([0.1, 0.2, 0.3]),
                  acceleration_ned_m_s2=np.array([0.5, -0.25, 1.0]), specific_force_frd_m_s2=np.zeros(3),
                  rotor_speed_rad_s=np.zeros(4), servo_angle_rad=np.zeros(0), air_density_kg_m3=1.225,
                  altitude_amsl_m=493.0, wind_ned_m_s=np.array([1.0, 0.0, 0.0]), on_ground=False,
                  battery_voltage_v=16.0, battery_current_a=1.0, battery_soc=1.0, battery_consumed_mah=0.0,
                  motor_current_a=np.zeros(4))
    home = Home()
    proj = MapProjection(home.lat_deg, home.lon_deg)
    msgid, p = frame(pack_hil_state_quaternion(mav(), 777000, truth, proj, home))
    assert msgid == 115
    f = struct.unpack("<Q4f3fiii3h2H3h", padded(p, 64))
    assert f[0] == 777000
    assert f[1:5] == pytest.approx(q, abs=1e-7)                       # body -> NED, w x y z
    assert f[5:8] == pytest.approx([0.1, 0.2, 0.3], abs=1e-7)
    lat, lon = proj.reproject(10.0, -20.0)
    assert (f[8], f[9]) == (round(lat * 1e7), round(lon * 1e7))       # PX4 MapProjection, R = 6371 km
    assert f[10] == 493000                                            # mm
    assert f[11:14] == (100, 200, -50)                                # cm/s NED
    assert f[15] == round(math.sqrt(0.0 + 4 + 0.25) * 100)           # true airspeed cm/s (air = v - wind)
    assert f[14] == f[15]                                            # at sea-level density
    assert f[16:19] == (500, -250, 1000)                              # mm/s^2, what PX4 decodes
    assert pack_hil_state_quaternion(mav(), 777000, truth, proj, home) == pymavlink_bytes(
        mavlink.MAVLink_hil_state_quaternion_message(f[0], list(f[1:5]), *f[5:]))


def test_encoder_numbers_its_frames():
    enc = Encoder()
    seqs = [pack_hil_sensor(enc, t, sample())[4] for t in range(300)]
    assert seqs[:3] == [0, 1, 2] and seqs[256] == 0


def test_actuator_stream_split_anywhere_and_mixed_with_other_messages_is_decoded_exactly():
    """The link's fast path for HIL_ACTUATOR_CONTROLS and pymavlink's parser share one stream."""
    link = Px4Link(load_airframe(resolve_airframe_path("quad_x")), port=0, log=lambda s: None)
    try:
        px4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        stream = mavlink.MAVLink_heartbeat_message(0, 12, 0, 0, 0, 3).pack(px4)
        for k in range(40):
            stream += mavlink.MAVLink_hil_actuator_controls_message(
                4000 * (k + 1), [0.01 * k] * 4 + [0.0] * 12, 129, 1).pack(px4)
        stream += mavlink.MAVLink_command_long_message(0, 0, 511, 0, 115, 5000, 0, 0, 0, 0, 0).pack(px4)
        stream += mavlink.MAVLink_hil_actuator_controls_message(999999, [0.5] * 16, 129, 1).pack(px4)
        link._sent_time_us = 10 ** 7                  # the HIL_SENSORs these controls answer were sent
        rng = np.random.default_rng(3)
        cuts = np.sort(rng.choice(len(stream), 60, replace=False))
        for chunk in np.split(np.frombuffer(stream, np.uint8), cuts):
            link._handle_bytes(chunk.tobytes())
        assert link.stats.actuator_messages == 41 and link.stats.malformed_frames == 0
        assert link.stats.heartbeats == 1 and link._answered_time_us == 999999
        assert link._controls.rotor_throttle == pytest.approx([0.5] * 4)
        # a whole frame takes the fast path (the rest of the stream went through pymavlink)
        one = mavlink.MAVLink_hil_actuator_controls_message(10 ** 7, [0.25] * 16, 129, 1).pack(px4)
        assert link._fast_actuators(one) == len(one)
        assert link._controls.rotor_throttle == pytest.approx([0.25] * 4) and link._answered_time_us == 10 ** 7
        assert link._fast_actuators(one[:-1]) == 0 and link._fast_actuators(one[:-2] + b"\0\0") == 0
    finally:
        link.close()


def test_actuator_map_motors_servos_disarmed_and_non_finite():
    tri = load_airframe(resolve_airframe_path("tricopter"))
    amap = ActuatorMap(tri)
    s = tri.servos[0]
    c = [0.2, 1.7, -0.3, 1.0] + [0.0] * 12
    cmd = amap.decode(c, 129)
    assert cmd.rotor_throttle == pytest.approx([0.2, 1.0, 0.0])        # motors clamped to [0, 1]
    assert cmd.servo_angle_rad == pytest.approx([s.max_rad])           # +1 -> max_rad
    assert amap.decode([0, 0, 0, -1.0] + [0.0] * 12, 129).servo_angle_rad == pytest.approx([s.min_rad])
    assert amap.decode([0, 0, 0, 0.5] + [0.0] * 12, 129).servo_angle_rad == \
        pytest.approx([s.min_rad + 0.75 * (s.max_rad - s.min_rad)])
    idle = amap.decode([0.9, 0.9, 0.9, 0.9] + [0.0] * 12, 1)           # mode without SAFETY_ARMED
    assert idle.rotor_throttle == pytest.approx([0, 0, 0])
    assert idle.servo_angle_rad == pytest.approx([0.5 * (s.min_rad + s.max_rad)])
    bad = amap.decode([float("nan"), 0.5, float("-inf"), float("nan")] + [0.0] * 12, 129)
    assert amap.non_finite == 3
    assert bad.rotor_throttle == pytest.approx([0.0, 0.5, 0.0])
    assert np.all(np.isfinite(bad.servo_angle_rad))


def test_actuator_map_follows_the_px4_channels_of_the_airframe():
    hexa = load_airframe(resolve_airframe_path("hexa_x"))
    amap = ActuatorMap(hexa)
    c = np.zeros(16)
    c[list(hexa.section("px4")["motor_channels"])] = np.linspace(0.1, 0.6, 6)
    assert amap.decode(c, 129).rotor_throttle == pytest.approx(np.linspace(0.1, 0.6, 6))


def test_battery_status_reaches_a_mavlink_port_as_px4s_receiver_wants_it():
    """sysid = PX4's (1 + instance), compid not PX4's (1), cell voltages in mV, cA, mAh, %, 10 Hz."""
    import dataclasses
    import socket

    from tests.test_sensors import truth_at
    from mavlink_bridge.px4 import BatteryReporter

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as px4_port:
        px4_port.bind(("127.0.0.1", 0))
        px4_port.settimeout(5.0)
        rep = BatteryReporter(px4_port.getsockname()[1], sysid=3, cells=4)
        try:
            for k in range(50):                     # 0.2 s of sim time at 250 Hz: 2 reports (t = 4 ms, 104 ms)
                rep.publish(dataclasses.replace(truth_at(4000 * (k + 1)), battery_voltage_v=15.2,
                                                battery_current_a=12.34, battery_soc=0.8, battery_consumed_mah=321.6))
            parser = mavlink.MAVLink(None)
            msgs = [parser.parse_buffer(px4_port.recv(512))[0] for _ in range(rep.sent)]
        finally:
            rep.close()
    assert rep.sent == 2
    m = msgs[0]
    assert m.get_type() == "BATTERY_STATUS"
    assert (m.get_srcSystem(), m.get_srcComponent()) == (3, 180)
    assert list(m.voltages) == [3800] * 4 + [65535] * 6
    assert m.current_battery == 1234 and m.current_consumed == 322 and m.battery_remaining == 80
