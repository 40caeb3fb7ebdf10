"""The compiled ArduPilot JSON writer and servo decoder (mavlink_bridge/ardupilot_wire.py) byte for
byte against the Python/json reference (ardupilot_json.encode_reply), Python's own decimal
formatting, and ArduPilot's parser rules (the fake ArduPilot's strstr scanner, protocols 2.3)."""
from __future__ import annotations

import json
import math
import re
import struct

import numpy as np
import pytest

from mavlink_bridge import ardupilot_wire as wire
from mavlink_bridge.ardupilot_json import ArduPilotJsonLink, OutputDecoder, encode_reply, encode_servo_packet
from mavlink_bridge.fake_ardupilot import KEYTABLE_46, KEYTABLE_MASTER, SimJsonParser
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.ardupilot_params import ardupilot_outputs
from sitl.plant import Plant
from sitl.trim import find_hover
from sitl.types import ActuatorCommands, Truth

NUMBER = re.compile(rb"-?\d+\.\d+")


def python_fixed9(v: float) -> str:
    """The documented format from Python's correctly rounded formatting."""
    s = format(v, ".9f").rstrip("0")
    s = s + "0" if s.endswith(".") else s
    return "0.0" if s == "-0.0" else s


def fixed9(v: float) -> str:
    out = np.zeros(64, np.uint8)
    end = wire.put_fixed9(out, 0, v)
    assert end > 0, v
    return out[:end].tobytes().decode("ascii")


@pytest.fixture(scope="module")
def tri():
    return load_airframe(resolve_airframe_path("tricopter"))


@pytest.fixture(scope="module")
def link(tri):
    lk = ArduPilotJsonLink(tri, port=0)
    yield lk
    lk.close()


def reply_of(link, truth) -> bytes:
    link._reply_pending = True            # as after a servo packet; no peer, so nothing is sent
    link.publish(truth)
    return link.last_reply


def a_truth(time_us=1_234_567, **over) -> Truth:
    values = dict(
        time_us=time_us, position_ned_m=np.array([1.5, -2.25, -10.0]), velocity_ned_m_s=np.array([0.5, 0.25, -1.0]),
        quaternion_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), angular_velocity_frd_rad_s=np.array([0.125, -0.5, 0.0625]),
        acceleration_ned_m_s2=np.zeros(3), specific_force_frd_m_s2=np.array([0.0, 0.0, -9.80665]),
        rotor_speed_rad_s=np.array([400.0, 410.0, 420.0]), servo_angle_rad=np.array([0.0]), air_density_kg_m3=1.225,
        altitude_amsl_m=10.0, wind_ned_m_s=np.array([3.0, -1.0, 0.0]), on_ground=False, battery_voltage_v=15.5,
        battery_current_a=12.25, battery_soc=0.9, battery_consumed_mah=100.0, motor_current_a=np.zeros(3))
    values.update(over)
    return Truth(**values)


def random_truth(rng, time_us) -> Truth:
    q = rng.normal(size=4)
    return a_truth(time_us, position_ned_m=rng.normal(0, 300, 3), velocity_ned_m_s=rng.normal(0, 5, 3),
                   quaternion_wxyz=q / np.linalg.norm(q), angular_velocity_frd_rad_s=rng.normal(0, 1, 3) * 1e-3,
                   specific_force_frd_m_s2=rng.normal(0, 3, 3), rotor_speed_rad_s=rng.uniform(0, 2000, 3),
                   wind_ned_m_s=rng.normal(0, 2, 3), battery_voltage_v=float(rng.uniform(10, 17)),
                   battery_current_a=float(rng.uniform(0, 60)))


# --- the number format -----------------------------------------------------------------------------
def test_fixed_point_is_pythons_correctly_rounded_format_for_every_value():
    rng = np.random.default_rng(7)
    values = [*rng.normal(0, 1, 20000), *rng.normal(0, 1e5, 5000), *rng.uniform(-2e-9, 2e-9, 2000),
              *(k / 1024 for k in range(-4096, 4096)),          # exact binary ties at the 9th decimal
              *((2 * k + 1) * 5e-10 for k in range(2000)),      # decimal ties, not exact in binary
              0.0, -0.0, 1e-10, -1e-10, 0.9999999995, 0.99999999949999, 999999999.9999999, 9.80665,
              123456789012345.6, -(wire.MAX_ABS - 1.0)]
    bad = [(v, fixed9(v), python_fixed9(v)) for v in values if fixed9(v) != python_fixed9(v)]
    assert bad == []


def test_fixed_point_never_writes_an_exponent_nan_or_a_negative_zero():
    for v in (1e-5, -1e-12, 1e14, 5e-324):
        text = fixed9(v)
        assert re.fullmatch(r"-?\d+\.\d+", text) and text != "-0.0"
    out = np.zeros(64, np.uint8)
    for v in (math.nan, math.inf, -math.inf, wire.MAX_ABS, -1e300):
        assert wire.put_fixed9(out, 0, v) == -1


@pytest.mark.parametrize("time_us", [0, 1, 833, 1_000_000, 1_234_567, 86_400_000_001, 2 ** 53])
def test_timestamp_is_the_exact_decimal_of_the_microseconds(link, time_us):
    text = json.loads(reply_of(link, a_truth(time_us)))
    raw = re.search(rb'"timestamp":([\d.]+),', reply_of(link, a_truth(time_us))).group(1).decode()
    whole, frac = raw.split(".")
    assert int(whole) * 1_000_000 + int(frac.ljust(6, "0")) == time_us and (frac == "0" or frac[-1] != "0")
    assert text["timestamp"] == time_us / 1e6


# --- the reply against the Python/json reference ---------------------------------------------------
def test_reply_is_the_reference_text_byte_for_byte_when_every_value_has_nine_decimals(tri):
    lk = ArduPilotJsonLink(tri, port=0, send_rpm=False)
    try:
        assert reply_of(lk, a_truth()) == encode_reply(a_truth())
        no_battery = a_truth(battery_voltage_v=math.nan)
        assert reply_of(lk, no_battery) == encode_reply(no_battery)
    finally:
        lk.close()


def test_reply_has_the_reference_keys_and_values_for_any_state(link):
    rng = np.random.default_rng(3)
    slots = ardupilot_outputs(link.airframe).motor_channels
    for k in range(200):
        truth = random_truth(rng, int(rng.integers(0, 10 ** 10)))
        rpm = [0.0] * 4
        for speed, ch in zip(truth.rotor_speed_rad_s, slots):
            if ch <= 4:
                rpm[ch - 1] = speed * 60.0 / (2.0 * math.pi)
        ours, ref = reply_of(link, truth), encode_reply(truth, rpm)
        # the same text around the numbers, byte for byte (ref may use exponents: normalise them first)
        ref_numbers = re.compile(rb"(?<=[:\[,])-?\d+(\.\d+)?(e[-+]?\d+)?")
        assert NUMBER.sub(b"#", ours) == ref_numbers.sub(b"#", ref)
        a = [float(m) for m in NUMBER.findall(ours)]
        b = [float(m.group(0)) for m in ref_numbers.finditer(ref)]
        assert len(a) == len(b) and all(abs(x - y) <= 5e-10 * max(1.0, abs(y) * 1e-6) for x, y in zip(a, b))
        assert all(fixed9(y) == m.decode() for y, m in zip(b[1:], NUMBER.findall(ours)[1:]))


@pytest.mark.parametrize("keytable", [KEYTABLE_MASTER, KEYTABLE_46], ids=["master-2025", "4.6"])
def test_arducopter_scanner_reads_every_field_of_the_compiled_reply(link, keytable):
    truth = random_truth(np.random.default_rng(11), 98_765_432)
    parser = SimJsonParser(keytable)
    fields = parser.feed(reply_of(link, truth))
    assert fields is not None, parser.rejected
    assert fields["timestamp"] == 98.765432
    for key, value in (("imu.gyro", truth.angular_velocity_frd_rad_s),
                       ("imu.accel_body", truth.specific_force_frd_m_s2), ("position", truth.position_ned_m), ("quaternion", truth.quaternion_wxyz),
                       ("velocity", truth.velocity_ned_m_s)):
        assert fields[key] == pytest.approx(list(value), abs=5e-10)
    if keytable is KEYTABLE_46:
        assert fields["velocity_wind"] == pytest.approx(list(truth.wind_ned_m_s), abs=5e-10)
        assert fields["battery.voltage"] == pytest.approx(truth.battery_voltage_v, abs=5e-10)


def test_the_longest_possible_reply_fits_the_buffer(link):
    big = -(wire.MAX_ABS - 1.0)
    v = np.full(3, big)
    truth = a_truth(2 ** 62, position_ned_m=v, velocity_ned_m_s=v, quaternion_wxyz=np.full(4, big),
                    angular_velocity_frd_rad_s=v, specific_force_frd_m_s2=v, wind_ned_m_s=v,
                    rotor_speed_rad_s=np.full(3, big / 9.55), battery_voltage_v=big, battery_current_a=big)
    text = reply_of(link, truth)
    assert len(text) < wire.REPLY_BUFFER and text.endswith(b"}\n") and json.loads(text)


def test_a_non_finite_value_is_refused_with_its_field_name(link):
    with pytest.raises(ValueError, match="velocity"):
        reply_of(link, a_truth(velocity_ned_m_s=np.array([0.0, math.nan, 0.0])))
    with pytest.raises(ValueError, match="quaternion"):
        reply_of(link, a_truth(quaternion_wxyz=np.array([1.0, 0.0, math.inf, 0.0])))


# --- straight from the plant ------------------------------------------------------------------------
def test_reply_from_the_plant_arrays_is_the_reply_from_its_truth(tri):
    trim = find_hover(tri, "first_order")
    plant = Plant(tri, "first_order")
    plant.warm_up()
    plant.reset(trim.state)
    plant.set_wind([1.0, -2.0, 0.5])
    cmd = ActuatorCommands(np.clip(trim.throttles, 0, 1) * 1.05, trim.servo_angles_rad + 0.05)
    lk = ArduPilotJsonLink(tri, port=0)
    try:
        for _ in range(50):
            plant.step(cmd, 833)
            lk._reply_pending = True
            lk.publish_plant(plant)
            from_arrays = lk.last_reply
            from_truth = reply_of(lk, plant.truth())
            a = [float(m) for m in NUMBER.findall(from_arrays)]
            b = [float(m) for m in NUMBER.findall(from_truth)]
            assert NUMBER.sub(b"#", from_arrays) == NUMBER.sub(b"#", from_truth)
            assert a == pytest.approx(b, abs=2e-9, rel=1e-12)
        plant.x[4] = math.nan
        lk._reply_pending = True
        with pytest.raises(ValueError, match="velocity"):
            lk.publish_plant(plant)
    finally:
        lk.close()


# --- the servo packet decoder ----------------------------------------------------------------------
def test_compiled_decoder_follows_the_documented_pwm_mapping(tri):
    o = ardupilot_outputs(tri)
    d = OutputDecoder(o)
    rng = np.random.default_rng(5)
    held = 0.0
    for _ in range(500):
        pwm = [int(v) for v in rng.choice([0, 900, 1000, 1360, 1500, 2000, 2100, *rng.integers(800, 2200, 4)], 16)]
        c = d.decode(tuple(pwm))
        for k, ch in enumerate(o.motor_channels):
            p = pwm[ch - 1]
            span = o.motor_pwm_max_us - o.motor_pwm_min_us
            expect = 0.0 if p == 0 else min(1.0, max(0.0, (p - o.motor_pwm_min_us) / span))
            assert c.rotor_throttle[k] == expect
        p = pwm[o.servo_channels[0] - 1]
        if p:
            lo, trim, hi = o.servo_pwm_min_us[0], o.servo_pwm_trim_us[0], o.servo_pwm_max_us[0]
            q = min(max(p, lo), hi)
            frac = (q - trim) / (hi - trim) if q >= trim else (q - trim) / (trim - lo)
            held = o.servo_sign[0] * (-frac if o.servo_reversed[0] else frac) * o.yaw_servo_angle_rad
        assert c.servo_angle_rad[0] == pytest.approx(held, abs=1e-15)


def test_compiled_decoder_reads_the_header_of_both_layouts(tri):
    d = OutputDecoder(ardupilot_outputs(tri))
    for pwm, magic in (([1500] * 16, 18458), ([1500] * 32, 29569)):
        raw = np.frombuffer(encode_servo_packet(400, 0xFFFFFFFE, pwm), np.uint8)
        assert d.decode_packet(raw, raw.size) == wire.OK
        assert d.header.tolist() == [magic, 400, 0xFFFFFFFE, len(pwm)]
    raw = np.frombuffer(struct.pack("<HHI16H", 18458, 0, 1, *[1500] * 16), np.uint8)
    assert d.decode_packet(raw, raw.size) == wire.BAD_RATE
