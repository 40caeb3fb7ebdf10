"""Compiled wire format of ArduPilot's JSON link: the servo packet in, the JSON sensor line out.

ArduCopter exchanges one servo packet and one JSON reply per physics step (SIM_RATE_HZ, 1200 by
default): decoding the packet and writing the text in Python cost most of the daemon's time per
step (issue 10). These numba functions work on preallocated buffers; ``mavlink_bridge.ardupilot_json``
only receives into a buffer and sends.

Number format (what ArduPilot's ``atof``/``strtod``/``sscanf("%f")`` read exactly, protocols 2.3):
- ``timestamp``: the sim time in whole microseconds written as an exact decimal of seconds,
  ``S.ffffff`` with trailing zeros dropped down to one (1234567 us -> ``1.234567``, 2 s -> ``2.0``).
- every other value: plain fixed point, the double rounded to 9 decimals half to even, exactly
  Python's ``format(v, ".9f")``, trailing zeros dropped down to one (``-9.80665``, ``0.0``); never an
  exponent, never ``nan``/``inf``; a value that rounds to zero is written ``0.0`` (no ``-0.0``).
  9 decimals resolve 1 nm, 1 nrad/s and 1 nm/s^2, finer than the float32 ArduPilot keeps (gyro,
  accel, quaternion) and below a double's own precision for a position of 10 km (Vector3d).
  |v| must be below 1e15 (MAX_ABS); a non-finite or larger value is refused: the writer returns
  the negative of the record index + 1 and the link raises.
``serve_<level>`` serves ArduPilot from the link's socket (``ArduPilotJsonLink.exchange``): it receives
each servo packet, decodes it, steps the plant through its level's kernel on its buffer, writes the
reply and sends it, until the sim time the daemon's monitoring is due next or a frame that is not
the next one (which it leaves to the link's Python path). Python is not on the per-step path at all.
Text, keys and key order are those of ``ardupilot_json.encode_reply`` (the Python/json reference):
``"\\n{...}\\n"``, compact separators, ``velocity`` before ``velocity_wind``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from mavlink_bridge import libc
from sitl.kernel import STEP_OK, step_averaged, step_first_order, step_switching, substep_count, unpack
from sitl.rotations import specific_force_frd, unit_quaternion

# one flat record of what the reply carries (filled from a Truth or straight from the plant's arrays)
R_GYRO, R_ACCEL, R_POS, R_QUAT, R_VEL, R_WIND, R_VOLT, R_CURR, R_RPM = 0, 3, 6, 9, 13, 16, 19, 20, 21
RPM_CHANNELS = 4
RECORD_SIZE = R_RPM + RPM_CHANNELS
REPLY_BUFFER = 1024                    # the longest reply is about 480 bytes
MAX_ABS = 1e15
GRAVITY_INDEX = 2                      # NED down

MAGIC_16, MAGIC_32 = 18458, 29569
# decode_servo_packet status codes -> MalformedPacket reasons
OK, BAD_SIZE, BAD_MAGIC, BAD_RATE, BAD_CHANNELS = 0, 1, 2, 3, 4
H_MAGIC, H_RATE, H_COUNT, H_CHANNELS = 0, 1, 2, 3


def _ascii(text: str) -> np.ndarray:
    return np.frombuffer(text.encode("ascii"), np.uint8).copy()


_OPEN = _ascii('\n{"timestamp":')
_GYRO = _ascii(',"imu":{"gyro":[')
_ACCEL = _ascii('],"accel_body":[')
_POS = _ascii(']},"position":[')
_QUAT = _ascii('],"quaternion":[')
_VEL = _ascii('],"velocity":[')
_WIND = _ascii('],"velocity_wind":[')
_BATTERY = _ascii('],"battery":{"voltage":')
_CURRENT = _ascii(',"current":')
_RPM_1 = _ascii(',"rpm":{"rpm_1":')
_RPM_2 = _ascii(',"rpm_2":')
_RPM_3 = _ascii(',"rpm_3":')
_RPM_4 = _ascii(',"rpm_4":')
_CLOSE = _ascii('}\n')
_CLOSE_VECTOR = _ascii(']')


@njit(cache=True, inline="always")
def _put(out, pos, text):
    for i in range(text.size):
        out[pos + i] = text[i]
    return pos + text.size


@njit(cache=True)
def _put_uint(out, pos, value):
    """Decimal digits of a non-negative int64."""
    n = 1
    v = value
    while v >= 10:
        v //= 10
        n += 1
    for i in range(n - 1, -1, -1):
        out[pos + i] = 48 + value % 10
        value //= 10
    return pos + n


@njit(cache=True, inline="always")
def _put_fraction(out, pos, frac, digits):
    """'.' and frac as ``digits`` digits, trailing zeros dropped down to one digit."""
    out[pos] = 46
    while digits > 1 and frac % 10 == 0:
        frac //= 10
        digits -= 1
    for i in range(digits, 0, -1):
        out[pos + i] = 48 + frac % 10
        frac //= 10
    return pos + 1 + digits


@njit(cache=True)
def _split(a):
    """Dekker's split of a double into two halves of 26 bits (exact products below)."""
    c = 134217729.0 * a
    hi = c - (c - a)
    return hi, a - hi


@njit(cache=True)
def _nano_round(f):
    """round(f * 1e9) half to even for 0 <= f < 1, exactly: the product's rounding error (Dekker's
    two-product) decides a tie of the rounded product, the only case where it can change the result."""
    p = f * 1e9
    r = np.rint(p)
    d = p - r                                      # exact: p and r are within 0.5 of each other
    if d == 0.5 or d == -0.5:
        fh, fl = _split(f)
        bh, bl = _split(1e9)
        err = ((fh * bh - p) + fh * bl + fl * bh) + fl * bl
        if err > 0.0:
            r = p + 0.5 if d > 0 else r
        elif err < 0.0:
            r = r if d > 0 else p - 0.5
    return np.int64(r)


@njit(cache=True)
def put_fixed9(out, pos, v):
    """One value in the module's fixed-point format at out[pos:]; the end, or -1 if not finite or
    not below MAX_ABS."""
    if not abs(v) < MAX_ABS:
        return -1
    a = abs(v)
    whole = math.floor(a)
    frac = _nano_round(a - whole)                  # a - floor(a) is exact
    units = np.int64(whole)
    if frac >= 1000000000:
        frac -= 1000000000
        units += 1
    if v < 0.0 and (units != 0 or frac != 0):
        out[pos] = 45
        pos += 1
    pos = _put_uint(out, pos, units)
    return _put_fraction(out, pos, frac, 9)


@njit(cache=True, inline="always")
def _put_vector(out, pos, rec, start, n):
    for i in range(n):
        if i:
            out[pos] = 44
            pos += 1
        pos = put_fixed9(out, pos, rec[start + i])
        if pos < 0:
            return -(start + i) - 1
    return pos


@njit(cache=True)
def write_reply(out, time_us, rec, with_battery, with_rpm):
    """The JSON line of one record (R_* layout) into out; returns its length, or -(index + 1) of
    the first value that cannot be sent (non-finite or too large)."""
    pos = _put(out, 0, _OPEN)
    pos = _put_uint(out, pos, time_us // 1000000)
    pos = _put_fraction(out, pos, time_us % 1000000, 6)
    for text, start, n in ((_GYRO, R_GYRO, 3), (_ACCEL, R_ACCEL, 3), (_POS, R_POS, 3), (_QUAT, R_QUAT, 4),
                           (_VEL, R_VEL, 3), (_WIND, R_WIND, 3)):
        pos = _put(out, pos, text)
        pos = _put_vector(out, pos, rec, start, n)
        if pos < 0:
            return pos
    if with_battery:
        pos = _put(out, pos, _BATTERY)
        pos = _put_vector(out, pos, rec, R_VOLT, 1)
        if pos < 0:
            return pos
        pos = _put(out, pos, _CURRENT)
        pos = _put_vector(out, pos, rec, R_CURR, 1)
        if pos < 0:
            return pos
        out[pos] = 125                             # '}'
        pos += 1
    else:
        pos = _put(out, pos, _CLOSE_VECTOR)
    if with_rpm:
        for k, text in enumerate((_RPM_1, _RPM_2, _RPM_3, _RPM_4)):
            pos = _put(out, pos, text)
            pos = _put_vector(out, pos, rec, R_RPM + k, 1)
            if pos < 0:
                return pos
        out[pos] = 125
        pos += 1
    return _put(out, pos, _CLOSE)


@njit(cache=True)
def gather_plant(rec, x, accel_ned, gravity, prop_out, n_rotors, rotor_speed, wind, rpm_slot, rpm_per_rad_s):
    """Fill the record from the plant's own arrays, as Plant.truth() computes them: the quaternion
    x[6:10] normalised, the specific force R^T (a - g) with R from the unnormalised quaternion (the
    plant's DCM), battery voltage and current prop_out[n], prop_out[n + 1], rpm by SERVO slot
    (rpm_slot[k] = slot of rotor k, or -1). Rigid state layout: sitl.rigid_body (POS 0, VEL 3,
    QUAT 6, RATE 10)."""
    unit_quaternion(x, rec, R_QUAT)
    for i in range(3):
        rec[R_POS + i] = x[i]
        rec[R_VEL + i] = x[3 + i]
        rec[R_GYRO + i] = x[10 + i]
        rec[R_WIND + i] = wind[i]
    specific_force_frd(x, accel_ned, gravity, rec, R_ACCEL)
    rec[R_VOLT] = prop_out[n_rotors]
    rec[R_CURR] = prop_out[n_rotors + 1]
    for k in range(RPM_CHANNELS):
        rec[R_RPM + k] = 0.0
    for k in range(rotor_speed.size):
        if rpm_slot[k] >= 0:
            rec[R_RPM + rpm_slot[k]] = rotor_speed[k] * rpm_per_rad_s


@njit(cache=True)
def saturate_imu(rec, accel_full_scale, gyro_full_scale):
    """The record's gyro and accel_body clipped per axis at the IMU's full scale (SensorRanges in
    sitl/sensors.py): a tumbling vehicle sends no rate or force a flight IMU cannot report. NaN
    stays NaN, so write_reply still refuses it."""
    for i in range(3):
        rec[R_GYRO + i] = min(max(rec[R_GYRO + i], -gyro_full_scale), gyro_full_scale) \
            if not math.isnan(rec[R_GYRO + i]) else rec[R_GYRO + i]
        rec[R_ACCEL + i] = min(max(rec[R_ACCEL + i], -accel_full_scale), accel_full_scale) \
            if not math.isnan(rec[R_ACCEL + i]) else rec[R_ACCEL + i]


@njit(cache=True)
def write_reply_from_plant(out, rec, time_us, x, accel_ned, gravity, prop_out, n_rotors, rotor_speed, wind, rpm_slot,
                           rpm_per_rad_s, with_rpm, accel_full_scale, gyro_full_scale):
    """gather_plant, saturate_imu, then write_reply, in one call; the battery is left out when its
    voltage is NaN (a fidelity without a battery)."""
    gather_plant(rec, x, accel_ned, gravity, prop_out, n_rotors, rotor_speed, wind, rpm_slot, rpm_per_rad_s)
    saturate_imu(rec, accel_full_scale, gyro_full_scale)
    return write_reply(out, time_us, rec, not math.isnan(rec[R_VOLT]), with_rpm)


@njit(cache=True)
def decode_servo_packet(buf, n, header, motor_slot, motor_pwm_min, motor_pwm_max, servo_slot, servo_lo, servo_trim,
                        servo_hi, servo_gain, throttle, servo_angle):
    """One datagram buf[:n]: header = (magic, frame_rate, frame_count, channels); rotor throttles
    (pwm - min) / (max - min) clipped to [0, 1], 0 for a disabled output (pwm 0); servo angles
    servo_gain * (pwm - trim) / (hi - trim) above trim, / (trim - lo) below, pwm clamped to [lo, hi]
    (servo_gain = geometric sign * MOT_YAW_SV_ANGLE, negated when reversed), a disabled servo holds
    its angle. Returns OK or the BAD_* reason (then nothing is written to throttle or servo_angle)."""
    if n == 40:
        magic, channels = MAGIC_16, 16
    elif n == 72:
        magic, channels = MAGIC_32, 32
    else:
        return BAD_SIZE
    header[H_MAGIC] = buf[0] | (buf[1] << 8)
    header[H_RATE] = buf[2] | (buf[3] << 8)
    header[H_COUNT] = buf[4] | (buf[5] << 8) | (buf[6] << 16) | (np.int64(buf[7]) << 24)
    header[H_CHANNELS] = channels
    if header[H_MAGIC] != magic:
        return BAD_MAGIC
    if header[H_RATE] == 0:
        return BAD_RATE
    for k in range(motor_slot.size):
        if motor_slot[k] >= channels:
            return BAD_CHANNELS
    for k in range(servo_slot.size):
        if servo_slot[k] >= channels:
            return BAD_CHANNELS
    for k in range(motor_slot.size):
        at = 8 + 2 * motor_slot[k]
        pwm = float(buf[at] | (buf[at + 1] << 8))
        t = (pwm - motor_pwm_min) / (motor_pwm_max - motor_pwm_min)
        throttle[k] = 0.0 if pwm == 0.0 else min(1.0, max(0.0, t))
    for k in range(servo_slot.size):
        at = 8 + 2 * servo_slot[k]
        pwm = float(buf[at] | (buf[at + 1] << 8))
        if pwm == 0.0:
            continue
        lo, trim, hi = servo_lo[k], servo_trim[k], servo_hi[k]
        pwm = min(max(pwm, lo), hi)
        frac = (pwm - trim) / (hi - trim) if pwm >= trim else (pwm - trim) / (trim - lo)
        servo_angle[k] = servo_gain[k] * frac
    return OK


# ExchangeState.lockstep layout: the frame bookkeeping of protocols 2.4 that both paths keep, and what
# a compiled serving run reports back
LS_LAST_FRAME, LS_RATE_HZ, LS_STEPS_AT_RATE, LS_DT_US, LS_PLANT_STATUS = 0, 1, 2, 3, 4
LS_TIME_US, LS_STEPS, LS_LENGTH, LS_REPLY, LS_COMPUTE_NS, LS_SIZE = 5, 6, 7, 8, 9, 10
NO_FRAME = -1                          # LS_LAST_FRAME before the first frame (and LS_RATE_HZ 0)
# what _exchange returns besides a reply's length (> 0) or write_reply's -(index + 1)
NOT_ORDINARY = 0                       # not the next frame at the same rate: the link's Python path takes it
PLANT_REFUSED = -1000                  # the kernel refused the step: its status is in LS_PLANT_STATUS
# why a serving run (serve_<level>) returned
SERVED = 1                             # max_steps done or until_us reached, every step answered
NOT_ORDINARY_DATAGRAM = 2              # rx[:LS_LENGTH], from peer, is for the Python path
NO_DATAGRAM = 3                        # recvfrom failed (SO_RCVTIMEO, a signal, an ICMP error)
SEND_FAILED = 4                        # the last step's reply out[:LS_REPLY] was not sent
STEP_REFUSED = 5                       # the kernel refused the last step (LS_PLANT_STATUS)
REPLY_REFUSED = 6                      # the last step's reply could not be written (LS_REPLY < 0)
CPU_SAMPLE_EVERY = 8                   # steps: reading a CPU clock is a system call (1.5 us on a VM)
SOCKADDR_IN_SIZE = libc.SOCKADDR_IN_SIZE


class ServoDecoding(NamedTuple):
    """How the servo packet's PWM become the plant's commands (OutputDecoder's; read only)."""

    motor_slot: np.ndarray       # int64, SERVOn - 1 of each rotor
    motor_pwm_min_us: float
    motor_pwm_max_us: float
    servo_slot: np.ndarray       # int64, SERVOn - 1 of each tilt servo
    servo_lo_us: np.ndarray
    servo_trim_us: np.ndarray
    servo_hi_us: np.ndarray
    servo_gain: np.ndarray       # rad at full deflection, signed


class ReplyFormat(NamedTuple):
    """What the reply needs besides the plant's state (read only)."""

    rpm_slot: np.ndarray         # int64, rpm_n - 1 of each rotor, or -1
    rpm_per_rad_s: float
    with_rpm: bool
    accel_full_scale: float      # m/s^2 (SensorRanges)
    gyro_full_scale: float       # rad/s
    gravity: float               # m/s^2, the plant's
    n_rotors: int


class ExchangeState(NamedTuple):
    """What an exchange writes: the decoded packet, the frame bookkeeping and the reply."""

    header: np.ndarray           # int64, H_* (decode_servo_packet)
    throttle: np.ndarray         # the rotor commands the plant steps on
    servo_angle: np.ndarray      # rad, the servo commands (the plant's servo command array)
    lockstep: np.ndarray         # int64, LS_*
    out: np.ndarray              # uint8, the reply
    record: np.ndarray           # R_* layout


class Socket(NamedTuple):
    """The link's socket as the serving run uses it."""

    fd: int
    rx: np.ndarray               # uint8, the datagram received
    peer: np.ndarray             # uint8[SOCKADDR_IN_SIZE], its sender (struct sockaddr_in)
    peer_len: np.ndarray         # uint32[1], socklen_t
    clock: np.ndarray            # int64[2], struct timespec


@njit(cache=True, inline="always")
def _exchange(step, rx, n, time_us, decoding, plant, reply, ex):
    """The datagram rx[:n]: when it is the next frame at the same rate (the ordinary case), step the
    plant (``plant`` = Plant.kernel_operands: buffer, layout, servo command, wind, home altitude) over
    1/frame_rate and write the reply for time_us + dt; returns the reply's length, or write_reply's
    refusal, or PLANT_REFUSED. Anything else returns NOT_ORDINARY with the packet decoded into ex and
    the bookkeeping untouched."""
    header, throttle, servo_angle, lockstep, out, rec = ex
    motor_slot, pwm_min, pwm_max, servo_slot, servo_lo, servo_trim, servo_hi, servo_gain = decoding
    if decode_servo_packet(rx, n, header, motor_slot, pwm_min, pwm_max, servo_slot, servo_lo, servo_trim, servo_hi,
                           servo_gain, throttle, servo_angle) != OK:
        return NOT_ORDINARY
    frame, rate = header[H_COUNT], header[H_RATE]
    last = lockstep[LS_LAST_FRAME]
    if last == NO_FRAME or frame != last + 1 or rate != lockstep[LS_RATE_HZ]:
        return NOT_ORDINARY
    s = lockstep[LS_STEPS_AT_RATE]
    dt_us = (s + 1) * 1000000 // rate - s * 1000000 // rate      # a running sum that stays exact
    lockstep[LS_STEPS_AT_RATE] = s + 1
    lockstep[LS_LAST_FRAME] = frame
    lockstep[LS_DT_US] = dt_us
    buffer, layout, servo_cmd, wind, home_alt = plant
    dt = dt_us * 1e-6
    status = step(buffer, layout, throttle, servo_cmd, wind, dt, substep_count(dt), home_alt)
    lockstep[LS_PLANT_STATUS] = status
    if status != STEP_OK:
        return PLANT_REFUSED
    state, outputs, _, _, _ = unpack(buffer, layout)
    rpm_slot, rpm_per_rad_s, with_rpm, accel_fs, gyro_fs, gravity, n_rotors = reply
    return write_reply_from_plant(out, rec, time_us + dt_us, state.x, outputs.accel_ned, gravity, outputs.prop,
                                  n_rotors, state.drive[:, 0], wind, rpm_slot, rpm_per_rad_s, with_rpm, accel_fs,
                                  gyro_fs)


@njit(cache=True, inline="always")
def _serve(step, max_steps, until_us, decoding, plant, reply, ex, sock):
    """Serve ArduPilot from the socket until the plant's time (LS_TIME_US) reaches until_us, or after
    max_steps: receive a datagram, _exchange it, send the reply to its sender, again. Returns SERVED or
    the reason it stopped early (the other exit codes); LS_STEPS counts the steps made, LS_COMPUTE_NS
    the thread's CPU time between receiving and sending (the plant's share, with the decode and the
    reply), measured on every CPU_SAMPLE_EVERY-th step and scaled."""
    lockstep, out = ex[3], ex[4]
    fd, rx, peer, peer_len, clock = sock
    lockstep[LS_STEPS] = 0
    while True:
        peer_len[0] = SOCKADDR_IN_SIZE
        n = libc.recvfrom(fd, rx.ctypes.data, rx.size, 0, peer.ctypes.data, peer_len.ctypes.data)
        if n < 0:
            return NO_DATAGRAM
        lockstep[LS_LENGTH] = n
        sampled = lockstep[LS_STEPS_AT_RATE] % CPU_SAMPLE_EVERY == 0
        t0 = libc.thread_cpu_mark(clock) if sampled else 0
        result = _exchange(step, rx, n, lockstep[LS_TIME_US], decoding, plant, reply, ex)
        if sampled:
            lockstep[LS_COMPUTE_NS] += (libc.thread_cpu_ns(clock) - t0) * CPU_SAMPLE_EVERY
        if result == NOT_ORDINARY:
            return NOT_ORDINARY_DATAGRAM
        lockstep[LS_STEPS] += 1
        if result == PLANT_REFUSED:
            return STEP_REFUSED
        lockstep[LS_TIME_US] += lockstep[LS_DT_US]
        lockstep[LS_REPLY] = result
        if result < 0:
            return REPLY_REFUSED
        if libc.sendto(fd, out.ctypes.data, result, 0, peer.ctypes.data, peer_len[0]) < 0:
            return SEND_FAILED
        if lockstep[LS_STEPS] >= max_steps or lockstep[LS_TIME_US] >= until_us:
            return SERVED


# one entry per fidelity level that ArduPilot's throttles can drive (propulsion.LEVELS; mechanical
# takes rotor speeds): each compiles only its own level's kernel (numba caches neither a function
# that takes a dispatcher nor a closure). nogil: the blocking receive lets other threads run.
@njit(cache=True, nogil=True)
def serve_first_order(max_steps, until_us, decoding, plant, reply, ex, sock):
    return _serve(step_first_order, max_steps, until_us, decoding, plant, reply, ex, sock)


@njit(cache=True, nogil=True)
def serve_averaged(max_steps, until_us, decoding, plant, reply, ex, sock):
    return _serve(step_averaged, max_steps, until_us, decoding, plant, reply, ex, sock)


@njit(cache=True, nogil=True)
def serve_switching(max_steps, until_us, decoding, plant, reply, ex, sock):
    return _serve(step_switching, max_steps, until_us, decoding, plant, reply, ex, sock)


SERVES = {"first_order": serve_first_order, "averaged": serve_averaged, "switching": serve_switching}
