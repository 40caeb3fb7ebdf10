"""ArduPilot SITL JSON link (``--model JSON``): binary servo packets in, one JSON line out per packet.

Contract: ../shared/reference/autopilot-protocols.md (beside the checkout) section 2 (AP source
``libraries/SITL/SIM_JSON.*``) and ardupilot-sitl-notes.md sections 3-4 (what ArduCopter does at run time).

- ArduPilot sends each servo packet from an unbound ephemeral port to us (UDP 9002 + 10 * instance);
  we answer the packet's source address (notes section 3).
- Servo packet, little endian, no padding: magic 18458 + 16 PWM (40 B, ``<HHI16H``) or magic 29569 +
  32 PWM (72 B, ``<HHI32H``, SERVO_32_ENABLE = 1) (protocols 2.2). Anything else is counted, warned
  about (rate-limited) and dropped.
- Lockstep by frame_count (protocols 2.4): ArduPilot increments it only after a valid reply, so the
  same value again means our reply was lost or rejected: resend the cached reply, do not step. A
  lower value of at most RESTART_MAX_FRAME_COUNT means ArduPilot restarted: reset the plant; a lower
  one above that (``stale_frame``) or a jump of more than MAX_FRAME_JUMP (``frame_jump``) is refused,
  counted in ``stats.refused`` and not answered. Each new frame advances 1/frame_rate.
  ArduPilot paces itself (``--speedup``); this link never sleeps.
- Reply: ``"\\n" + json + "\\n"`` because the parser reads only the text between the last two
  newlines (else the first datagram is lost); compact separators because each value is read at
  ``strlen(key) + 2`` after the key (no blank after ':'); ``velocity`` before ``velocity_wind``
  because keys are found with ``strstr`` at their first occurrence (protocols 2.3).
"""
from __future__ import annotations

import json
import logging
import math
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from sitl.airframe import Airframe
from sitl.ardupilot_params import ArduPilotOutputs, ardupilot_outputs
from sitl.sensors import SensorRanges
from sitl.types import ActuatorCommands, Truth

from . import ardupilot_wire
from .link import StepRequest
from .link import RateLimitedWarning as _RateLimitedWarning

_logger = logging.getLogger(__name__)

BASE_PORT = 9002                 # SIM_OUT_PORT; -I N adds 10 N (SITL_cmdline.cpp case 'I')
MAGIC_16, MAGIC_32 = 18458, 29569
PACKET_FORMATS = {MAGIC_16: struct.Struct("<HHI16H"), MAGIC_32: struct.Struct("<HHI32H")}
PACKET_SIZES = {fmt.size: magic for magic, fmt in PACKET_FORMATS.items()}     # 40 -> 18458, 72 -> 29569
RPM_CHANNELS = ardupilot_wire.RPM_CHANNELS   # rpm.rpm_1..rpm_4, ESC (= SERVOn) order, where ArduPilot accepts it
RAD_S_TO_RPM = 60.0 / (2.0 * math.pi)
POLL_S = 0.2                     # how often a blocked next_step looks at close()
# ArduPilot numbers its frames from 0 and counts on only after our reply (protocols 2.4): a restarted one
# sends 0 (at most a few, for slack) until answered, and a running one never skips more than a frame or
# two. Anything else cannot come from ArduPilot and is refused, so that it never resets the plant or
# makes the next real frame look stale.
RESTART_MAX_FRAME_COUNT = 10
MAX_FRAME_JUMP = 100


def ardupilot_port(instance: int) -> int:
    """UDP port ArduPilot ``-I instance`` sends its servo packets to."""
    if instance < 0:
        raise ValueError(f"instance must be >= 0, got {instance}")
    return BASE_PORT + 10 * instance


class MalformedPacket(ValueError):
    """A datagram that is not a servo packet; ``reason`` is a short key for the counters."""

    def __init__(self, reason: str, detail: str):
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


@dataclass(frozen=True)
class ServoPacket:
    magic: int
    frame_rate_hz: int
    frame_count: int
    pwm_us: tuple[int, ...]      # pwm_us[0] = SERVO1


def decode_servo_packet(data: bytes) -> ServoPacket:
    """Parse one datagram; raises MalformedPacket (wrong size, magic or frame rate)."""
    magic_for_size = PACKET_SIZES.get(len(data))
    if magic_for_size is None:
        raise MalformedPacket("size", f"{len(data)} bytes, expected 40 (16 channels) or 72 (32 channels)")
    magic, rate, count, *pwm = PACKET_FORMATS[magic_for_size].unpack(data)
    if magic != magic_for_size:
        raise MalformedPacket("magic", f"magic {magic} in a {len(data)}-byte packet, expected {magic_for_size}")
    if rate == 0:
        raise MalformedPacket("frame_rate", "frame_rate 0 Hz")
    return ServoPacket(magic, rate, count, tuple(pwm))


def encode_servo_packet(frame_rate_hz: int, frame_count: int, pwm_us) -> bytes:
    """What ArduPilot's ``JSON::output_servos`` sends: 16 channels -> 40 B, 32 channels -> 72 B."""
    pwm = [int(v) for v in pwm_us]
    magic = {16: MAGIC_16, 32: MAGIC_32}.get(len(pwm))
    if magic is None:
        raise ValueError(f"a servo packet carries 16 or 32 PWM values, got {len(pwm)}")
    return PACKET_FORMATS[magic].pack(magic, frame_rate_hz, frame_count, *pwm)


def _vector(name: str, values) -> list[float]:
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        # ArduPilot's sscanf would accept nan/inf and then break its EKF (notes section 3)
        raise ValueError(f"refusing to send non-finite {name} {out} to ArduPilot")
    return out


def encode_reply(truth: Truth, rpm: list[float] | None = None, ranges: SensorRanges = SensorRanges()) -> bytes:
    """The JSON sensor line for ArduPilot, framed ``\\n{...}\\n``, keys in the order of protocols 2.3/6.5.

    accel_body is the specific force (level at rest about [0, 0, -9.81]); the quaternion is body->NED
    [w, x, y, z]; position is NED from home. ``velocity_wind`` and ``battery`` (left out when the plant's
fidelity has no battery: voltage NaN) are read by 4.5/4.6-era
    SIM_JSON; ``rpm`` (rev/min, by SERVO channel) by the RPM patch (ArduPilot PR #32718); other
    versions skip keys they do not know. The IMU saturates at ``ranges`` (sitl/sensors.py), as a real
    one does: a tumbling vehicle sends no rate or force a flight IMU cannot report.
    """
    accel, gyro = ranges.clip_imu(truth.specific_force_frd_m_s2, truth.angular_velocity_frd_rad_s)
    msg = {
        "timestamp": truth.time_us * 1e-6,
        "imu": {"gyro": _vector("gyro", gyro), "accel_body": _vector("accel_body", accel)},
        "position": _vector("position", truth.position_ned_m),
        "quaternion": _vector("quaternion", truth.quaternion_wxyz),
        "velocity": _vector("velocity", truth.velocity_ned_m_s),
        "velocity_wind": _vector("velocity_wind", truth.wind_ned_m_s),
    }
    if not math.isnan(truth.battery_voltage_v):
        # NaN: this fidelity has no battery (first_order, mechanical); SITL then models its own
        msg["battery"] = dict(zip(("voltage", "current"),
                                  _vector("battery", (truth.battery_voltage_v, truth.battery_current_a))))
    if rpm is not None:
        msg["rpm"] = {f"rpm_{i + 1}": v for i, v in enumerate(_vector("rpm", rpm))}
    return ("\n" + json.dumps(msg, separators=(",", ":")) + "\n").encode("ascii")


class OutputDecoder:
    """PWM of ArduPilot's outputs -> ActuatorCommands for the plant (notes section 4), compiled
    (``ardupilot_wire.decode_servo_packet``) into arrays of its own.

    Motors: throttle = (pwm - MOT_PWM_MIN) / (MOT_PWM_MAX - MOT_PWM_MIN), clipped to [0, 1]; a PWM of
    0 means the output is disabled: throttle 0. Tail servo (tricopter): ArduPilot's pivot angle is
    (pwm - TRIM) / (MAX - TRIM) * MOT_YAW_SV_ANGLE above trim, (pwm - TRIM) / (TRIM - MIN) * ... below
    (SRV_Channel angle output, reversed by SERVOn_REVERSED), turned into our servo angle by the
    geometric sign of ``ArduPilotOutputs.servo_sign``. A disabled servo (0) holds its last command.
    """

    def __init__(self, outputs: ArduPilotOutputs):
        self.outputs = o = outputs
        self.decoding = ardupilot_wire.ServoDecoding(
            np.array(o.motor_channels, np.int64) - 1, float(o.motor_pwm_min_us), float(o.motor_pwm_max_us),
            np.array(o.servo_channels, np.int64) - 1, np.array(o.servo_pwm_min_us, float),
            np.array(o.servo_pwm_trim_us, float), np.array(o.servo_pwm_max_us, float),
            np.array([sign * (-1.0 if rev else 1.0) * o.yaw_servo_angle_rad
                      for sign, rev in zip(o.servo_sign, o.servo_reversed)], float))
        self.header = np.zeros(4, np.int64)          # ardupilot_wire.H_*: magic, rate, frame_count, channels
        self.throttle = np.zeros(len(o.motor_channels))
        self.servo_angle = np.zeros(len(o.servo_channels))
        self.highest_channel = max((*o.motor_channels, *o.servo_channels))

    def reset(self) -> None:
        self.servo_angle[:] = 0.0

    def decode_packet(self, buf: np.ndarray, n: int) -> int:
        """Decode the datagram buf[:n] into self.header, self.throttle and self.servo_angle; returns
        ardupilot_wire.OK or a BAD_* code (nothing written then)."""
        return ardupilot_wire.decode_servo_packet(buf, n, self.header, *self.decoding, self.throttle, self.servo_angle)

    def decode(self, pwm_us: tuple[int, ...]) -> ActuatorCommands:
        """The commands of one set of 16 or 32 PWM values, in arrays of their own."""
        if len(pwm_us) < self.highest_channel:
            raise ValueError(f"packet has {len(pwm_us)} channels, the airframe uses SERVO{self.highest_channel}")
        packet = np.frombuffer(bytearray(encode_servo_packet(1, 0, pwm_us)), np.uint8)   # writable, as the link's
        status = self.decode_packet(packet, packet.size)
        if status != ardupilot_wire.OK:
            raise ValueError(f"cannot decode {len(pwm_us)} PWM values: {_REASONS[status]}")
        return ActuatorCommands(self.throttle.copy(), self.servo_angle.copy())


_REASONS = {ardupilot_wire.BAD_SIZE: "size", ardupilot_wire.BAD_MAGIC: "magic",
            ardupilot_wire.BAD_RATE: "frame_rate", ardupilot_wire.BAD_CHANNELS: "channels"}
_RECORD_FIELDS = (("gyro", ardupilot_wire.R_GYRO), ("accel_body", ardupilot_wire.R_ACCEL),
                  ("position", ardupilot_wire.R_POS), ("quaternion", ardupilot_wire.R_QUAT),
                  ("velocity", ardupilot_wire.R_VEL), ("velocity_wind", ardupilot_wire.R_WIND),
                  ("battery", ardupilot_wire.R_VOLT), ("rpm", ardupilot_wire.R_RPM))


def _field_at(index: int) -> str:
    """The reply field that holds record index ``index`` (for the error message)."""
    return [name for name, start in _RECORD_FIELDS if start <= index][-1]


@dataclass
class LinkStats:
    """Counters of one link; ``malformed`` by reason."""

    packets: int = 0
    channels: int = 0            # of the last valid packet: 16 or 32 (SERVO_32_ENABLE)
    steps: int = 0
    resends: int = 0
    resets: int = 0
    skipped_frames: int = 0
    malformed: dict[str, int] = field(default_factory=dict)
    refused: dict[str, int] = field(default_factory=dict)      # well-formed, but not a frame ArduPilot sends

    @property
    def malformed_total(self) -> int:
        return sum(self.malformed.values())


class ArduPilotJsonLink:
    """AutopilotLink (mavlink_bridge.link) for ArduPilot SITL's JSON backend.

    ``next_step`` blocks on the socket until a new servo frame arrives and returns how far to step
    (resent frames are answered inside it without stepping); ``publish`` sends the reply to the
    sender of that frame. ``idle_timeout_s``: return None (shut down) after that long without a
    packet (None = wait for ever, ArduPilot may start later).

    Per step, Python only receives into a buffer and sends: the packet is decoded and the reply
    written by compiled code (``ardupilot_wire``), compiled here before the port opens.
    ``publish_plant`` writes the reply straight from the plant's arrays (no Truth object); ``publish``
    from a Truth. The StepRequest, and the arrays of its commands, are reused: they hold until the next
    call of ``next_step``.

    Built with ``plant`` (the daemon's plant), the link also serves ``exchange(plant, max_steps,
    until_us)`` (mavlink_bridge.link): ``ardupilot_wire.serve_<level>`` receives, decodes, steps the
    plant, writes and sends in compiled code for every ordinary frame (the next frame_count at the
    same rate, no plant faults), until the sim time until_us; the first frame, a resend, a restart, a
    rate change, a skipped or refused frame and a malformed datagram go to the ``next_step`` path,
    which keeps the same bookkeeping (``ardupilot_wire.LS_*``). It is compiled with the codec, before
    the port opens.
    """

    paces_itself = True

    def __init__(self, airframe: Airframe, host: str = "127.0.0.1", port: int = BASE_PORT, *,
                 send_rpm: bool = True, idle_timeout_s: float | None = None, log=None, plant=None):
        self.airframe = airframe
        self.decoder = OutputDecoder(ardupilot_outputs(airframe))
        self.sensor_ranges = SensorRanges.from_airframe(airframe)
        self.send_rpm = send_rpm
        self.idle_timeout_s = idle_timeout_s
        self.stats = LinkStats()
        self._say = log or _logger.info
        self._warn = _RateLimitedWarning(log or _logger.warning)
        self._rx = bytearray(4096)
        self._rx_array = np.frombuffer(self._rx, np.uint8)
        self._out = np.zeros(ardupilot_wire.REPLY_BUFFER, np.uint8)
        self._out_view = memoryview(self._out)
        self._record = np.zeros(ardupilot_wire.RECORD_SIZE)
        self._rpm_slot = np.array([ch - 1 if ch <= RPM_CHANNELS else -1                 # rpm_n of each rotor
                                   for ch in self.decoder.outputs.motor_channels], np.int64)
        self._request = StepRequest(ActuatorCommands(self.decoder.throttle, self.decoder.servo_angle), 0)
        self._lockstep = np.zeros(ardupilot_wire.LS_SIZE, np.int64)
        self._forget_frames()
        self.exchange_plant = plant
        self.exchange_compiled_s = 0.0
        self._pending: StepRequest | None = None   # for a frame a serving run stopped at, after its steps
        self._warm_up_codec()
        if plant is not None:
            self._prepare_exchange(plant)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            raise OSError(e.errno, f"cannot bind UDP {host}:{port} for ArduPilot's servo packets: {e.strerror} "
                                   "(another simulator on this instance? use another --instance)") from None
        # one blocking receive per packet (no select before it), back every POLL_S to look at close()
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                              struct.pack("@ll", int(POLL_S), int(POLL_S % 1 * 1e6)))
        self.address = self._sock.getsockname()
        if plant is not None:
            self._socket = (self._sock.fileno(), *self._socket[1:])
        self.endpoint = f"udp:{self.address[0]}:{self.address[1]}"
        self._closed = False
        self._peer: tuple | None = None          # sender of the frame being answered
        self._reply_len = 0                      # the reply to that frame is self._out[:_reply_len]
        self._reply_pending = False

    def _forget_frames(self) -> None:
        """No frame seen yet: the frame bookkeeping (frame_count of the last frame stepped, its rate,
        the steps at that rate for an exact dt) of both paths, in ardupilot_wire.LS_* layout."""
        w = ardupilot_wire
        self._lockstep[:] = 0
        self._lockstep[w.LS_LAST_FRAME] = w.NO_FRAME

    def _prepare_exchange(self, plant) -> None:
        """The records of the compiled serving run for this plant (ardupilot_wire.serve_<level>), as
        plain tuples of their fields (numba types a named tuple in Python, about a microsecond a call
        each: sitl/kernel.py), and its compile before the port opens: on a throw-away non-blocking
        socket the run returns at once (its receive finds nothing)."""
        w = ardupilot_wire
        if plant.fidelity not in w.SERVES:
            raise ValueError(f"fidelity {plant.fidelity!r} needs rotor speeds, which ArduPilot's servo packet "
                             f"does not carry; use one of {sorted(w.SERVES)}")
        self._serve = w.SERVES[plant.fidelity]
        d = self.decoder
        self._decoding = tuple(d.decoding)
        self._plant_operands = plant.kernel_operands(d.servo_angle)
        self._reply_format = tuple(w.ReplyFormat(self._rpm_slot, RAD_S_TO_RPM, self.send_rpm,
                                                 self.sensor_ranges.accel_m_s2, self.sensor_ranges.gyro_rad_s,
                                                 plant.outputs.gravity, plant.n_rotors))
        self._exchange_state = tuple(w.ExchangeState(d.header, d.throttle, d.servo_angle, self._lockstep, self._out,
                                                     self._record))
        self._peer_sockaddr = np.zeros(w.SOCKADDR_IN_SIZE, np.uint8)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as idle:
            idle.setblocking(False)
            self._socket = tuple(w.Socket(idle.fileno(), self._rx_array, self._peer_sockaddr, np.zeros(1, np.uint32),
                                          np.zeros(2, np.int64)))
            self._serve_run(1, 0)
        self._lockstep[w.LS_COMPUTE_NS] = 0

    def _serve_run(self, max_steps: int, until_us: int) -> int:
        return self._serve(max_steps, until_us, self._decoding, self._plant_operands, self._reply_format,
                           self._exchange_state, self._socket)

    def _warm_up_codec(self) -> None:
        """Compile (or load from numba's cache) the decoder and both reply writers before the port
        opens: no exchange with ArduPilot may wait for a compile."""
        packet = encode_servo_packet(1200, 0, [0] * 16)
        self._rx[:len(packet)] = packet              # the very buffer (and so the array type) of the run
        self.decoder.decode_packet(self._rx_array, len(packet))
        self.decoder.reset()
        ardupilot_wire.write_reply(self._out, 0, self._record, True, True)
        x = np.zeros(13)
        x[6] = 1.0
        rotors = self._rpm_slot.size
        drive_state = np.zeros((rotors, 2))          # rotor speeds are a strided column of it, as in the plant
        ardupilot_wire.write_reply_from_plant(self._out, self._record, 0, x, np.zeros(3), 9.8, np.zeros(2 * rotors + 4),
                                              rotors, drive_state[:, 0], np.zeros(3), self._rpm_slot, RAD_S_TO_RPM,
                                              True, 1.0, 1.0)
        ardupilot_wire.saturate_imu(self._record, 1.0, 1.0)

    # -- AutopilotLink -------------------------------------------------------------------------
    def publish(self, truth: Truth) -> None:
        """Reply to the frame just stepped, from a Truth. The state at t = 0 (before any packet) has
        no receiver and is dropped: ArduPilot always speaks first."""
        if not self._reply_pending:
            return
        rec = self._record
        w = ardupilot_wire
        rec[w.R_GYRO:w.R_GYRO + 3] = truth.angular_velocity_frd_rad_s
        rec[w.R_ACCEL:w.R_ACCEL + 3] = truth.specific_force_frd_m_s2
        rec[w.R_POS:w.R_POS + 3] = truth.position_ned_m
        rec[w.R_QUAT:w.R_QUAT + 4] = truth.quaternion_wxyz
        rec[w.R_VEL:w.R_VEL + 3] = truth.velocity_ned_m_s
        rec[w.R_WIND:w.R_WIND + 3] = truth.wind_ned_m_s
        rec[w.R_VOLT], rec[w.R_CURR] = truth.battery_voltage_v, truth.battery_current_a
        rec[w.R_RPM:w.R_RPM + RPM_CHANNELS] = 0.0
        for speed, slot in zip(truth.rotor_speed_rad_s, self._rpm_slot):
            if slot >= 0:
                rec[w.R_RPM + slot] = speed * RAD_S_TO_RPM
        ranges = self.sensor_ranges
        w.saturate_imu(rec, ranges.accel_m_s2, ranges.gyro_rad_s)
        self._send_reply(w.write_reply(self._out, truth.time_us, rec, not math.isnan(truth.battery_voltage_v),
                                       self.send_rpm))

    def publish_plant(self, plant) -> None:
        """Reply to the frame just stepped, straight from the plant's arrays (what Plant.truth()
        would give, without building it; the daemon loop's path), read through Plant.outputs."""
        if not self._reply_pending:
            return
        ranges = self.sensor_ranges
        o = plant.outputs
        self._send_reply(ardupilot_wire.write_reply_from_plant(
            self._out, self._record, plant.time_us, o.x, o.accel_ned, o.gravity, o.prop, plant.n_rotors, o.rotor_speed,
            o.wind_ned, self._rpm_slot, RAD_S_TO_RPM, self.send_rpm, ranges.accel_m_s2, ranges.gyro_rad_s))

    def _send_reply(self, length: int) -> None:
        if length < 0:
            # ArduPilot's sscanf would accept nan/inf and then break its EKF (notes section 3)
            name = _field_at(-length - 1)
            raise ValueError(f"refusing to send non-finite (or absurdly large) {name} "
                             f"{self._record[-length - 1]!r} to ArduPilot")
        self._reply_len = length
        self._reply_pending = False
        self._send()

    @property
    def last_reply(self) -> bytes:
        """The last JSON reply sent (what a resend repeats)."""
        return self._out[:self._reply_len].tobytes()

    def next_step(self) -> StepRequest | None:
        while (got := self._receive()) is not None:
            request = self._handle(*got)
            if request is not None:
                return request
        return None

    def exchange(self, plant, max_steps: int, until_us: int) -> int | StepRequest | None:
        """Serve ArduPilot (mavlink_bridge.link): the number of ordinary frames stepped and answered in
        compiled code, at most max_steps and stopping once the plant's time reaches until_us; or, for
        a frame that is not ordinary, what next_step returns for it. The counters (``stats``) and the
        plant's time include a serving run's steps once it has returned: its last reply is sent
        before that."""
        w = ardupilot_wire
        if self._pending is not None:       # the frame the last serving run stopped at
            request, self._pending = self._pending, None
            return request
        if plant.faults_active:             # they act on the commands in Python: Plant.step's path
            return self.next_step()
        lockstep = self._lockstep
        while not self._closed:
            lockstep[w.LS_TIME_US] = plant.time_us
            try:
                why = self._serve_run(max_steps, until_us)
            except ValueError as e:         # the propulsion refused a sub-step (Plant.step's case)
                self._account(plant)
                plant.refuse_half_step(e, self.decoder.throttle, self.decoder.servo_angle)
            steps = self._account(plant)
            if why == w.SERVED:
                return steps
            if why == w.STEP_REFUSED:
                plant.finish_step(int(lockstep[w.LS_PLANT_STATUS]), 0, self.decoder.throttle,
                                  self.decoder.servo_angle)
            if why == w.REPLY_REFUSED:
                self._send_reply(int(lockstep[w.LS_REPLY]))
            if why == w.SEND_FAILED:        # say why, as the Python path does
                self._peer = self._peer_address()
                self._send()
                return steps
            if why == w.NOT_ORDINARY_DATAGRAM:  # handled (counted, answered if a resend) now, stepped next
                request = self._handle(int(lockstep[w.LS_LENGTH]), self._peer_address())
                if steps:
                    self._pending = request
                    return steps
                if request is not None:
                    return request
                continue
            if steps:                       # NO_DATAGRAM after some steps
                return steps
            got = self._receive()           # the receive's errors, the idle time-out and close()
            if got is None:
                return None
            request = self._handle(*got)
            if request is not None:
                return request
        return None

    def _account(self, plant) -> int:
        """After a serving run: the plant's time, the counters, the reply a resend repeats; returns
        the steps it made."""
        w = ardupilot_wire
        lockstep = self._lockstep
        steps = int(lockstep[w.LS_STEPS])
        lockstep[w.LS_STEPS] = 0
        if steps:
            plant.time_us = int(lockstep[w.LS_TIME_US])
            self.stats.packets += steps
            self.stats.steps += steps
            self.stats.channels = int(self.decoder.header[w.H_CHANNELS])
            self._reply_len = max(int(lockstep[w.LS_REPLY]), 0)
            self._reply_pending = False
        self.exchange_compiled_s += lockstep[w.LS_COMPUTE_NS] * 1e-9
        lockstep[w.LS_COMPUTE_NS] = 0
        return steps

    def _peer_address(self) -> tuple[str, int]:
        """The sender of the serving run's last datagram (struct sockaddr_in) as Python's (host, port)."""
        a = self._peer_sockaddr
        return socket.inet_ntoa(a[4:8].tobytes()), int(a[2]) << 8 | int(a[3])

    def _receive(self) -> tuple[int, tuple] | None:
        """Block until a datagram is in self._rx: (its length, its sender); None when closed or idle
        for idle_timeout_s."""
        last_rx = time.monotonic()
        while not self._closed:
            try:
                n, addr = self._sock.recvfrom_into(self._rx)
            except BlockingIOError:         # SO_RCVTIMEO: POLL_S without a packet
                n, addr = -1, None
            except ConnectionRefusedError:  # ICMP port unreachable after a reply to a vanished ArduPilot
                self._warn("unreachable", "the last ArduPilot to send a servo packet is gone (port unreachable)")
                continue
            except (OSError, ValueError):
                if self._closed:            # closed from another thread (signal handler, test)
                    return None
                raise
            if n >= 0:
                return n, addr
            if self.idle_timeout_s is not None and time.monotonic() - last_rx > self.idle_timeout_s:
                self._say(f"no servo packet for {self.idle_timeout_s:g} s: shutting down the ArduPilot link")
                return None
        return None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sock.close()

    def refusals(self) -> dict[str, int]:
        """Datagrams dropped, by reason (malformed or refused; mavlink_bridge.link)."""
        return {**self.stats.malformed, **self.stats.refused}

    # -- protocol ------------------------------------------------------------------------------
    def _handle(self, n: int, addr) -> StepRequest | None:
        """The datagram self._rx[:n] -> a StepRequest, or None when it was dropped or answered by a resend."""
        decoder = self.decoder
        status = decoder.decode_packet(self._rx_array, n)
        if status != ardupilot_wire.OK:
            self._malformed(status, n, addr)
            return None
        _, rate, frame_count, channels = decoder.header.tolist()
        self.stats.packets += 1
        self.stats.channels = channels
        reset = False
        w = ardupilot_wire
        lockstep = self._lockstep
        last_frame = int(lockstep[w.LS_LAST_FRAME])
        if last_frame != w.NO_FRAME:
            refused = ("stale_frame" if last_frame > frame_count > RESTART_MAX_FRAME_COUNT else
                       "frame_jump" if frame_count > last_frame + MAX_FRAME_JUMP else None)
            if refused:
                self.stats.refused[refused] = self.stats.refused.get(refused, 0) + 1
                self._warn(refused, f"refused a servo packet from {addr[0]}:{addr[1]}: frame_count "
                                    f"{frame_count} after {last_frame} ({refused})")
                return None
            if frame_count == last_frame:
                # our reply was lost or rejected: answer again, same state (protocols 2.4)
                self.stats.resends += 1
                self._peer = addr
                if self._reply_len:
                    self._send()
                return None
            if frame_count < last_frame:
                reset = True
                self.stats.resets += 1
                # rate-limited: two ArduPilots sharing one port would otherwise log on every packet
                self._warn("restart", f"ArduPilot restarted (frame_count {frame_count} after {last_frame}, "
                                      f"from {addr[0]}:{addr[1]}): resetting the plant to rest on the ground")
                decoder.reset()
                decoder.decode_packet(self._rx_array, n)
                lockstep[w.LS_STEPS_AT_RATE] = 0
            elif frame_count > last_frame + 1:
                self.stats.skipped_frames += frame_count - last_frame - 1
        if rate != lockstep[w.LS_RATE_HZ]:
            if lockstep[w.LS_RATE_HZ]:
                self._say(f"ArduPilot frame rate {lockstep[w.LS_RATE_HZ]} Hz -> {rate} Hz")
            lockstep[w.LS_RATE_HZ] = rate
            lockstep[w.LS_STEPS_AT_RATE] = 0
        lockstep[w.LS_LAST_FRAME] = frame_count
        self._peer = addr
        self._reply_pending = True
        self.stats.steps += 1
        request = self._request
        request.dt_us = self._next_dt_us()
        request.reset = reset
        return request

    def _malformed(self, status: int, n: int, addr) -> None:
        """Count and warn about a datagram that is not a servo packet for this airframe."""
        reason = _REASONS[status]
        if reason == "channels":
            detail = f"packet has {self.decoder.header[ardupilot_wire.H_CHANNELS]} channels, the airframe uses " \
                     f"SERVO{self.decoder.highest_channel}"
        else:
            try:
                decode_servo_packet(bytes(self._rx[:n]))
                detail = reason
            except MalformedPacket as e:
                detail = str(e)
        self.stats.malformed[reason] = self.stats.malformed.get(reason, 0) + 1
        self._warn(reason, f"dropped a bad servo packet from {addr[0]}:{addr[1]}: {detail}")

    def _next_dt_us(self) -> int:
        """1/frame_rate in whole microseconds whose running sum stays exact (1200 Hz: 833, 833, 834...),
        as the compiled exchange computes it."""
        w = ardupilot_wire
        n, r = int(self._lockstep[w.LS_STEPS_AT_RATE]), int(self._lockstep[w.LS_RATE_HZ])
        self._lockstep[w.LS_STEPS_AT_RATE] = n + 1
        return (n + 1) * 1_000_000 // r - n * 1_000_000 // r

    def _send(self) -> None:
        if self._peer is None or self._closed:
            return
        try:
            self._sock.sendto(self._out_view[:self._reply_len], self._peer)
        except OSError as e:      # e.g. ICMP port unreachable from a vanished ArduPilot
            self._warn("send", f"could not send the JSON reply to {self._peer[0]}:{self._peer[1]}: {e}")


def make_link(airframe: Airframe, *, instance: int = 0, host: str = "127.0.0.1", port: int | None = None,
              log=None, **kw) -> ArduPilotJsonLink:
    """The link ``sitl run --autopilot ardupilot --instance N`` uses: UDP host:9002 + 10 N (with the
    daemon's ``plant=``: its compiled exchange too)."""
    return ArduPilotJsonLink(airframe, host, ardupilot_port(instance) if port is None else port, log=log, **kw)
