"""Compiled MAVLink 2 wire format of the messages that cross the PX4 lockstep link every step.

HIL_SENSOR and HIL_STATE_QUATERNION are packed, and HIL_ACTUATOR_CONTROLS frames unpacked, by numba
functions working on preallocated byte buffers: the interpreter's share of a lockstep round trip was
most of the daemon's own time per step (issue 4's budget is 50 us), and a compiled path touches far
less memory between two blocking waits. Everything else (HIL_GPS at 10 Hz, HEARTBEAT, COMMAND_LONG)
keeps the struct/pymavlink path of ``mavlink_bridge.px4``.

Layouts from common.xml in MAVLink 2 wire order (fields by size, so every field is naturally aligned
in the payload; extensions last; trailing zero bytes dropped, at least one kept), framed with magic
0xFD, no flags, and the CRC-16/MCRF4XX over header and payload plus crc_extra (autopilot-protocols.md
§1.2). The tests compare every byte with what pymavlink packs.
"""
from __future__ import annotations

import os

import numpy as np
from numba import njit

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sitl.sensors import HAS_ACCEL, HAS_BARO, HAS_GYRO, HAS_MAG  # noqa: E402  (SensorSample.has)

HEADER_LEN = 10
MAX_FRAME_LEN = HEADER_LEN + 255 + 2
SENSOR_ID, SENSOR_CRC = 107, mavlink.MAVLink_hil_sensor_message.crc_extra
STATE_ID, STATE_CRC = 115, mavlink.MAVLink_hil_state_quaternion_message.crc_extra
CONTROLS_ID, CONTROLS_CRC = 93, mavlink.MAVLink_hil_actuator_controls_message.crc_extra
CONTROLS_LEN = 81                                 # time_usec Q, flags Q, controls 16f, mode B
EARTH_RADIUS_M = 6371000.0                        # PX4 lib/geo CONSTANTS_RADIUS_OF_EARTH

# HIL_SENSOR fields_updated groups (PX4 SensorSource); a group counts only with all its bits
FIELDS_ACCEL, FIELDS_GYRO, FIELDS_MAG = 0x0007, 0x0038, 0x01C0
FIELDS_BARO = 0x1A00                              # ABS_PRESSURE | PRESSURE_ALT | TEMPERATURE


def payload_buffer() -> np.ndarray:
    """A 256-byte scratch payload, 8-byte aligned so that it can be viewed as any field type."""
    return np.zeros(32, np.uint64).view(np.uint8)


def frame_buffer(frames: int) -> np.ndarray:
    return np.zeros(frames * MAX_FRAME_LEN, np.uint8)


@njit(cache=True)
def crc16(buf, start, end, crc):
    """CRC-16/MCRF4XX (MAVLink's x25) of buf[start:end], continuing from crc."""
    for i in range(start, end):
        tmp = (buf[i] ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True)
def _crc_extra(crc, extra):
    tmp = (extra ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


@njit(cache=True)
def write_frame(out, pos, payload, length, seq, sysid, compid, msgid, crc_extra):
    """Frame payload[:length] (trailing zeros dropped) at out[pos:]; returns the end position."""
    while length > 1 and payload[length - 1] == 0:
        length -= 1
    out[pos] = 0xFD
    out[pos + 1] = length
    out[pos + 2] = 0
    out[pos + 3] = 0
    out[pos + 4] = seq & 0xFF
    out[pos + 5] = sysid
    out[pos + 6] = compid
    out[pos + 7] = msgid & 0xFF
    out[pos + 8] = (msgid >> 8) & 0xFF
    out[pos + 9] = (msgid >> 16) & 0xFF
    for i in range(length):
        out[pos + HEADER_LEN + i] = payload[i]
    end = pos + HEADER_LEN + length
    crc = _crc_extra(crc16(out, pos + 1, end, 0xFFFF), crc_extra)
    out[end] = crc & 0xFF
    out[end + 1] = crc >> 8
    return end + 2


@njit(cache=True)
def _clamp_round(value, lo, hi):
    r = np.rint(value)                            # half to even, as Python's round()
    if not r >= lo:                               # also NaN -> lo (never a wrapped integer)
        return lo
    return hi if r > hi else int(r)


@njit(cache=True)
def encode_hil_sensor(out, pos, payload, seq, sysid, compid, time_usec, values, has):
    """HIL_SENSOR (107) in PX4's units (m/s^2, rad/s, gauss, hPa, degC) from SensorSample.values
    (accel 3, gyro 3, mag 3, pressure Pa, temperature degC, pressure altitude m); a group whose
    ``has`` bit is clear is left out of fields_updated and sent as zeros. id 0 (drives PX4's clock)."""
    p64 = payload.view(np.uint64)
    pf = payload.view(np.float32)
    pu = payload.view(np.uint32)
    p64[0] = time_usec
    fields = 0
    for i in range(13):
        pf[2 + i] = 0.0
    if has & HAS_ACCEL:
        fields |= FIELDS_ACCEL
        pf[2], pf[3], pf[4] = values[0], values[1], values[2]
    if has & HAS_GYRO:
        fields |= FIELDS_GYRO
        pf[5], pf[6], pf[7] = values[3], values[4], values[5]
    if has & HAS_MAG:
        fields |= FIELDS_MAG
        pf[8], pf[9], pf[10] = values[6], values[7], values[8]
    if has & HAS_BARO:
        fields |= FIELDS_BARO
        pf[11] = values[9] / 100.0                # abs_pressure hPa; pf[12] diff_pressure stays 0
        pf[13] = values[11]                       # pressure_alt
        pf[14] = values[10]                       # temperature
    pu[15] = fields
    payload[64] = 0
    return write_frame(out, pos, payload, 65, seq, sysid, compid, SENSOR_ID, SENSOR_CRC)


@njit(cache=True)
def reproject(lat0_rad, lon0_rad, north_m, east_m):
    """(lat, lon) in degrees of a local point: PX4's MapProjection::reproject (azimuthal equidistant)."""
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = np.hypot(x, y)
    if c == 0.0:
        return np.degrees(lat0_rad), np.degrees(lon0_rad)
    sin_c, cos_c = np.sin(c), np.cos(c)
    sin_lat0, cos_lat0 = np.sin(lat0_rad), np.cos(lat0_rad)
    lat = np.arcsin(cos_c * sin_lat0 + x * sin_c * cos_lat0 / c)
    lon = lon0_rad + np.arctan2(y * sin_c, c * cos_lat0 * cos_c - x * sin_lat0 * sin_c)
    return np.degrees(lat), np.degrees(lon)


@njit(cache=True)
def encode_hil_state_quaternion(out, pos, payload, seq, sysid, compid, time_usec, position_ned, velocity_ned,
                                quaternion, rates, acceleration_ned, wind_ned, air_density, origin):
    """HIL_STATE_QUATERNION (115), ground truth: quaternion body->NED, rad/s, lat/lon degE7 by PX4's
    MapProjection about origin = (lat0 rad, lon0 rad, home altitude m), alt mm AMSL, cm/s NED,
    air-relative true and indicated airspeed cm/s, accelerations mm/s^2 (PX4 divides by 1000)."""
    p64 = payload.view(np.uint64)
    pf = payload.view(np.float32)
    pi = payload.view(np.int32)
    ph = payload.view(np.int16)
    pH = payload.view(np.uint16)
    p64[0] = time_usec
    for i in range(4):
        pf[2 + i] = quaternion[i]
    for i in range(3):
        pf[6 + i] = rates[i]
    lat, lon = reproject(origin[0], origin[1], position_ned[0], position_ned[1])
    pi[9] = _clamp_round(lat * 1e7, -900000000, 900000000)
    pi[10] = _clamp_round(lon * 1e7, -1800000000, 1800000000)
    pi[11] = _clamp_round((origin[2] - position_ned[2]) * 1000.0, -2147483648, 2147483647)
    for i in range(3):
        ph[24 + i] = _clamp_round(velocity_ned[i] * 100.0, -32768, 32767)
    tas = np.sqrt((velocity_ned[0] - wind_ned[0]) ** 2 + (velocity_ned[1] - wind_ned[1]) ** 2
                  + (velocity_ned[2] - wind_ned[2]) ** 2)
    ias = tas * np.sqrt(max(air_density, 0.0) / 1.225)
    pH[27] = _clamp_round(ias * 100.0, 0, 65535)
    pH[28] = _clamp_round(tas * 100.0, 0, 65535)
    for i in range(3):
        ph[29 + i] = _clamp_round(acceleration_ned[i] * 1000.0, -32768, 32767)
    return write_frame(out, pos, payload, 64, seq, sysid, compid, STATE_ID, STATE_CRC)


@njit(cache=True)
def decode_actuator_controls(buf, start, end, payload, controls):
    """Unpack one whole, valid, unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS frame at buf[start:end]
    (after start-up PX4 sends nothing else) into ``controls`` (16 floats). Anything else (another
    message, a partial or corrupt frame) is left to pymavlink's parser: then the position stays at
    start. Returns (position after the frame, time_usec, mode, flags)."""
    if end - start < 12 or buf[start] != 0xFD or buf[start + 2] != 0:
        return start, 0, 0, 0
    length = buf[start + 1]
    stop = start + 12 + length
    if stop > end or length > CONTROLS_LEN or \
            (buf[start + 7] | (buf[start + 8] << 8) | (buf[start + 9] << 16)) != CONTROLS_ID:
        return start, 0, 0, 0
    if _crc_extra(crc16(buf, start + 1, stop - 2, 0xFFFF), CONTROLS_CRC) != (buf[stop - 2] | (buf[stop - 1] << 8)):
        return start, 0, 0, 0
    for i in range(length):
        payload[i] = buf[start + HEADER_LEN + i]
    for i in range(length, CONTROLS_LEN):
        payload[i] = 0                            # MAVLink 2 dropped the trailing zeros
    p64 = payload.view(np.uint64)
    pf = payload.view(np.float32)
    for i in range(16):
        controls[i] = pf[4 + i]
    return stop, np.int64(p64[0]), np.int64(payload[80]), np.int64(p64[1])   # not uint64: numba would unify to float


@njit(cache=True)
def map_actuators(controls, armed, motor_channels, servo_channels, servo_min, servo_max, throttle, servo):
    """HIL_ACTUATOR_CONTROLS channels -> rotor throttles clamped to [0, 1] and servo angles,
    [-1, 1] -> [min, max]; disarmed: motors stopped, servos centred. Non-finite controls count as 0;
    returns how many there were."""
    bad = 0
    for i in range(controls.size):
        if not np.isfinite(controls[i]):
            controls[i] = 0.0
            bad += 1
    for k in range(motor_channels.size):
        throttle[k] = min(1.0, max(0.0, controls[motor_channels[k]])) if armed else 0.0
    for k in range(servo_channels.size):
        u = min(1.0, max(-1.0, controls[servo_channels[k]])) if armed else 0.0
        servo[k] = servo_min[k] + 0.5 * (u + 1.0) * (servo_max[k] - servo_min[k])
    return bad
