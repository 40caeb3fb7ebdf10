"""Compiled MAVLink 2 wire format of the messages that cross the PX4 lockstep link every step.

HIL_SENSOR, HIL_GPS and HIL_STATE_QUATERNION are packed, and HIL_ACTUATOR_CONTROLS frames unpacked, by
numba functions working on preallocated byte buffers: the interpreter's share of a lockstep round trip
was most of the daemon's own time per step (issues 4 and 10: 50 us a step with a real PX4), and a
compiled path touches far less memory between two blocking waits. ``frames_from_plant`` is the whole
per-step output in one call: the plant's arrays (Plant.outputs) -> the sensor step (sitl.sensors,
the one sensor model) -> the step's frames. Everything else (HEARTBEAT, COMMAND_LONG) keeps the
pymavlink path of ``mavlink_bridge.px4``.

Layouts from common.xml in MAVLink 2 wire order (fields by size, so every field is naturally aligned
in the payload; extensions last; trailing zero bytes dropped, at least one kept), framed with magic
0xFD, no flags, and the CRC-16/MCRF4XX over header and payload plus crc_extra (autopilot-protocols.md
§1.2). The tests compare every byte with what pymavlink packs.
"""
from __future__ import annotations

import math
import os

import numpy as np
from numba import njit

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sitl.sensors import (C_FIX_TIME, G_ALT, G_EPH, G_EPV, G_FIX_TYPE, G_LAT, G_LON, G_SATELLITES, G_VEL,  # noqa: E402
                          HAS_ACCEL, HAS_BARO, HAS_FIX, HAS_GYRO, HAS_MAG, IN_QUAT, SensorState, gather_sensor_inputs,
                          readings_finite, reproject, sensor_step)

HEADER_LEN = 10
MAX_FRAME_LEN = HEADER_LEN + 255 + 2
SENSOR_ID, SENSOR_CRC = 107, mavlink.MAVLink_hil_sensor_message.crc_extra
STATE_ID, STATE_CRC = 115, mavlink.MAVLink_hil_state_quaternion_message.crc_extra
GPS_ID, GPS_CRC = 113, mavlink.MAVLink_hil_gps_message.crc_extra
CONTROLS_ID, CONTROLS_CRC = 93, mavlink.MAVLink_hil_actuator_controls_message.crc_extra
CONTROLS_LEN = 81                                 # time_usec Q, flags Q, controls 16f, mode B

# HIL_SENSOR fields_updated groups (PX4 SensorSource); a group counts only with all its bits
FIELDS_ACCEL, FIELDS_GYRO, FIELDS_MAG = 0x0007, 0x0038, 0x01C0
FIELDS_BARO = 0x1A00                              # ABS_PRESSURE | PRESSURE_ALT | TEMPERATURE


def payload_buffer() -> np.ndarray:
    """A 256-byte scratch payload, 8-byte aligned so that it can be viewed as any field type."""
    return np.zeros(32, np.uint64).view(np.uint8)


def frame_buffer(frames: int) -> np.ndarray:
    return np.zeros(frames * MAX_FRAME_LEN, np.uint8)


@njit(cache=True, inline="always")
def crc16(buf, start, end, crc):
    """CRC-16/MCRF4XX (MAVLink's x25) of buf[start:end], continuing from crc."""
    for i in range(start, end):
        tmp = (buf[i] ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True, inline="always")
def _crc_extra(crc, extra):
    tmp = (extra ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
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


@njit(cache=True)
def encode_hil_gps(out, pos, payload, seq, sysid, compid, utc_usec, fix):
    """HIL_GPS (113) of a fix (sitl.sensors G_* layout): UNIX-epoch time_usec, degE7, alt mm, eph/epv
    in cm (as PX4 reads them, autopilot-protocols.md §1.5), ground speed and NED velocity cm/s, course
    over ground cdeg (0..35999), fix type, satellites; id and yaw (extensions) 0."""
    p64 = payload.view(np.uint64)
    pi = payload.view(np.int32)
    pH = payload.view(np.uint16)
    ph = payload.view(np.int16)
    p64[0] = utc_usec
    pi[2] = _clamp_round(fix[G_LAT] * 1e7, -900000000, 900000000)
    pi[3] = _clamp_round(fix[G_LON] * 1e7, -1800000000, 1800000000)
    pi[4] = _clamp_round(fix[G_ALT] * 1000.0, -2147483648, 2147483647)
    vn, ve, vd = fix[G_VEL], fix[G_VEL + 1], fix[G_VEL + 2]
    pH[10] = _clamp_round(fix[G_EPH] * 100.0, 0, 65534)
    pH[11] = _clamp_round(fix[G_EPV] * 100.0, 0, 65534)
    pH[12] = _clamp_round(math.hypot(vn, ve) * 100.0, 0, 65534)
    ph[13] = _clamp_round(vn * 100.0, -32768, 32767)
    ph[14] = _clamp_round(ve * 100.0, -32768, 32767)
    ph[15] = _clamp_round(vd * 100.0, -32768, 32767)
    pH[16] = _clamp_round((math.degrees(math.atan2(ve, vn)) % 360.0) * 100.0, 0, 35999)
    payload[34] = np.uint8(fix[G_FIX_TYPE])
    payload[35] = np.uint8(fix[G_SATELLITES])
    payload[36] = 0                                # id
    payload[37] = 0                                # yaw (uint16, unaligned)
    payload[38] = 0
    return write_frame(out, pos, payload, 39, seq, sysid, compid, GPS_ID, GPS_CRC)


@njit(cache=True)
def frames_from_plant(out, payload, seq, sysid, compid, plant_time_us, time_usec, utc_offset_us, state_due, x,
                      accel_ned, gravity, home_alt, wind_ned, air_density, origin, inputs, sensor_params, sensor_state):
    """One lockstep step's frames from the plant's arrays (Plant.outputs), in one call: the sensor
    inputs as Plant.truth() computes them, the sensor step (sitl.sensors.sensor_step, advancing the
    suite's records), then at out[0:] HIL_SENSOR, HIL_GPS when there is a fix (time_usec of the fix
    plus utc_offset_us) and HIL_STATE_QUATERNION when ``state_due``, numbered seq, seq + 1, ...

    Returns end + (sensor_step's result << 16), or -1 without writing anything when an input, a
    reading or the fix is not finite (sitl.sensors.readings_finite): PX4 must never get a NaN."""
    gather_sensor_inputs(x, accel_ned, gravity, home_alt, inputs)
    result = sensor_step(plant_time_us, inputs, sensor_params, sensor_state)
    if not readings_finite(inputs, sensor_state, result):
        return -1
    state = SensorState(*sensor_state)
    # np.int64(0), not 0: a literal would compile encode_hil_sensor a second time, for Literal[int](0),
    # beside the int64 signature that compile_codec and the Python path compile
    end = encode_hil_sensor(out, np.int64(0), payload, seq & 0xFF, sysid, compid, time_usec, state.values,
                            result & 0xF)
    seq += 1
    if result & HAS_FIX:
        end = encode_hil_gps(out, end, payload, seq & 0xFF, sysid, compid,
                             utc_offset_us + state.clock[C_FIX_TIME], state.fix)
        seq += 1
    if state_due:
        end = encode_hil_state_quaternion(out, end, payload, seq & 0xFF, sysid, compid, time_usec, x[0:3], x[3:6],
                                          inputs[IN_QUAT:IN_QUAT + 4], x[10:13], accel_ned, wind_ned, air_density,
                                          origin)
    return end + (result << 16)
