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
import select
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from sitl.airframe import Airframe
from sitl.ardupilot_params import ArduPilotOutputs, ardupilot_outputs
from sitl.sensors import SensorRanges
from sitl.types import ActuatorCommands, Truth

from .link import RateLimitedWarning as _RateLimitedWarning
from .link import StepRequest

_logger = logging.getLogger(__name__)

BASE_PORT = 9002                 # SIM_OUT_PORT; -I N adds 10 N (SITL_cmdline.cpp case 'I')
MAGIC_16, MAGIC_32 = 18458, 29569
PACKET_FORMATS = {MAGIC_16: struct.Struct("<HHI16H"), MAGIC_32: struct.Struct("<HHI32H")}
PACKET_SIZES = {fmt.size: magic for magic, fmt in PACKET_FORMATS.items()}     # 40 -> 18458, 72 -> 29569
RPM_CHANNELS = 4                 # rpm.rpm_1..rpm_4, ESC (= SERVOn) order, where ArduPilot accepts it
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
    """PWM of ArduPilot's outputs -> ActuatorCommands for the plant (notes section 4).

    Motors: throttle = (pwm - MOT_PWM_MIN) / (MOT_PWM_MAX - MOT_PWM_MIN), clipped to [0, 1]; a PWM of
    0 means the output is disabled: throttle 0. Tail servo (tricopter): ArduPilot's pivot angle is
    (pwm - TRIM) / (MAX - TRIM) * MOT_YAW_SV_ANGLE above trim, (pwm - TRIM) / (TRIM - MIN) * ... below
    (SRV_Channel angle output, reversed by SERVOn_REVERSED), turned into our servo angle by the
    geometric sign of ``ArduPilotOutputs.servo_sign``. A disabled servo (0) holds its last command.
    """

    def __init__(self, outputs: ArduPilotOutputs):
        self.outputs = outputs
        o = outputs
        self._motor_index = np.array(o.motor_channels, int) - 1
        self._servo_index = np.array(o.servo_channels, int) - 1
        self._servo_angle = np.zeros(len(o.servo_channels))
        self.highest_channel = max((*o.motor_channels, *o.servo_channels))

    def reset(self) -> None:
        self._servo_angle[:] = 0.0

    def pivot_angle_rad(self, j: int, pwm: int) -> float:
        """ArduPilot's pivot angle commanded by PWM on servo j (positive = nose-right yaw wanted)."""
        o = self.outputs
        lo, trim, hi = o.servo_pwm_min_us[j], o.servo_pwm_trim_us[j], o.servo_pwm_max_us[j]
        pwm = min(max(pwm, lo), hi)
        frac = (pwm - trim) / (hi - trim) if pwm >= trim else (pwm - trim) / (trim - lo)
        if o.servo_reversed[j]:
            frac = -frac
        return frac * o.yaw_servo_angle_rad

    def decode(self, pwm_us: tuple[int, ...]) -> ActuatorCommands:
        o = self.outputs
        if len(pwm_us) < self.highest_channel:
            raise ValueError(f"packet has {len(pwm_us)} channels, the airframe uses SERVO{self.highest_channel}")
        pwm = np.asarray(pwm_us, float)
        motor_pwm = pwm[self._motor_index]
        throttle = (motor_pwm - o.motor_pwm_min_us) / (o.motor_pwm_max_us - o.motor_pwm_min_us)
        throttle = np.where(motor_pwm == 0, 0.0, np.clip(throttle, 0.0, 1.0))
        for j, ch in enumerate(self._servo_index):
            if pwm_us[ch] != 0:
                self._servo_angle[j] = o.servo_sign[j] * self.pivot_angle_rad(j, pwm_us[ch])
        return ActuatorCommands(throttle, self._servo_angle.copy())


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
    """

    paces_itself = True

    def __init__(self, airframe: Airframe, host: str = "127.0.0.1", port: int = BASE_PORT, *,
                 send_rpm: bool = True, idle_timeout_s: float | None = None, log=None):
        self.airframe = airframe
        self.decoder = OutputDecoder(ardupilot_outputs(airframe))
        self.sensor_ranges = SensorRanges.from_airframe(airframe)
        self.send_rpm = send_rpm
        self.idle_timeout_s = idle_timeout_s
        self.stats = LinkStats()
        self._say = log or _logger.info
        self._warn = _RateLimitedWarning(log or _logger.warning)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            raise OSError(e.errno, f"cannot bind UDP {host}:{port} for ArduPilot's servo packets: {e.strerror} "
                                   "(another simulator on this instance? use another --instance)") from None
        self.address = self._sock.getsockname()
        self.endpoint = f"udp:{self.address[0]}:{self.address[1]}"
        self._closed = False
        self._peer: tuple | None = None          # sender of the frame being answered
        self._last_frame: int | None = None      # frame_count of the last frame stepped
        self._last_reply: bytes | None = None    # reply to that frame, for resends
        self._rate_hz: int | None = None
        self._steps_at_rate = 0                  # steps since the last rate change / reset, for exact dt
        self._reply_pending = False

    # -- AutopilotLink -------------------------------------------------------------------------
    def publish(self, truth: Truth) -> None:
        """Reply to the frame just stepped. The state at t = 0 (before any packet) has no receiver
        and is dropped: ArduPilot always speaks first."""
        if not self._reply_pending:
            return
        rpm = self._rpm_by_channel(truth) if self.send_rpm else None
        self._last_reply = encode_reply(truth, rpm, self.sensor_ranges)
        self._reply_pending = False
        self._send(self._last_reply)

    def next_step(self) -> StepRequest | None:
        last_rx = time.monotonic()
        while not self._closed:
            try:
                ready, _, _ = select.select([self._sock], [], [], POLL_S)
                data, addr = self._sock.recvfrom(4096) if ready else (None, None)
            except ConnectionRefusedError:  # ICMP port unreachable after a reply to a vanished ArduPilot
                self._warn("unreachable", "the last ArduPilot to send a servo packet is gone (port unreachable)")
                continue
            except (OSError, ValueError):
                if self._closed:            # closed from another thread (signal handler, test)
                    return None
                raise
            if data is None:
                if self.idle_timeout_s is not None and time.monotonic() - last_rx > self.idle_timeout_s:
                    self._say(f"no servo packet for {self.idle_timeout_s:g} s: shutting down the ArduPilot link")
                    return None
                continue
            last_rx = time.monotonic()
            request = self._handle(data, addr)
            if request is not None:
                return request
        return None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sock.close()

    def refusals(self) -> dict[str, int]:
        """Datagrams dropped, by reason (malformed or refused; mavlink_bridge.link)."""
        return {**self.stats.malformed, **self.stats.refused}

    # -- protocol ------------------------------------------------------------------------------
    def _handle(self, data: bytes, addr) -> StepRequest | None:
        """One datagram -> a StepRequest, or None when it was dropped or answered by a resend."""
        try:
            pkt = decode_servo_packet(data)
            commands = self.decoder.decode(pkt.pwm_us)
        except (MalformedPacket, ValueError) as e:
            reason = e.reason if isinstance(e, MalformedPacket) else "channels"
            self.stats.malformed[reason] = self.stats.malformed.get(reason, 0) + 1
            self._warn(reason, f"dropped a bad servo packet from {addr[0]}:{addr[1]}: {e}")
            return None
        self.stats.packets += 1
        self.stats.channels = len(pkt.pwm_us)
        reset = False
        if self._last_frame is not None:
            refused = ("stale_frame" if self._last_frame > pkt.frame_count > RESTART_MAX_FRAME_COUNT else
                       "frame_jump" if pkt.frame_count > self._last_frame + MAX_FRAME_JUMP else None)
            if refused:
                self.stats.refused[refused] = self.stats.refused.get(refused, 0) + 1
                self._warn(refused, f"refused a servo packet from {addr[0]}:{addr[1]}: frame_count "
                                    f"{pkt.frame_count} after {self._last_frame} ({refused})")
                return None
            if pkt.frame_count == self._last_frame:
                # our reply was lost or rejected: answer again, same state (protocols 2.4)
                self.stats.resends += 1
                self._peer = addr
                if self._last_reply is not None:
                    self._send(self._last_reply)
                return None
            if pkt.frame_count < self._last_frame:
                reset = True
                self.stats.resets += 1
                # rate-limited: two ArduPilots sharing one port would otherwise log on every packet
                self._warn("restart", f"ArduPilot restarted (frame_count {pkt.frame_count} after {self._last_frame}, "
                                      f"from {addr[0]}:{addr[1]}): resetting the plant to rest on the ground")
                self.decoder.reset()
                commands = self.decoder.decode(pkt.pwm_us)
                self._steps_at_rate = 0
            elif pkt.frame_count > self._last_frame + 1:
                self.stats.skipped_frames += pkt.frame_count - self._last_frame - 1
        if pkt.frame_rate_hz != self._rate_hz:
            if self._rate_hz is not None:
                self._say(f"ArduPilot frame rate {self._rate_hz} Hz -> {pkt.frame_rate_hz} Hz")
            self._rate_hz = pkt.frame_rate_hz
            self._steps_at_rate = 0
        self._last_frame = pkt.frame_count
        self._peer = addr
        self._reply_pending = True
        self.stats.steps += 1
        return StepRequest(commands, self._next_dt_us(), reset=reset)

    def _next_dt_us(self) -> int:
        """1/frame_rate in whole microseconds whose running sum stays exact (1200 Hz: 833, 833, 834...)."""
        n, r = self._steps_at_rate, self._rate_hz
        self._steps_at_rate += 1
        return (n + 1) * 1_000_000 // r - n * 1_000_000 // r

    def _rpm_by_channel(self, truth: Truth) -> list[float]:
        rpm = [0.0] * RPM_CHANNELS
        for speed, ch in zip(truth.rotor_speed_rad_s, self.decoder.outputs.motor_channels):
            if ch <= RPM_CHANNELS:
                rpm[ch - 1] = float(speed) * RAD_S_TO_RPM
        return rpm

    def _send(self, payload: bytes) -> None:
        if self._peer is None or self._closed:
            return
        try:
            self._sock.sendto(payload, self._peer)
        except OSError as e:      # e.g. ICMP port unreachable from a vanished ArduPilot
            self._warn("send", f"could not send the JSON reply to {self._peer[0]}:{self._peer[1]}: {e}")


def make_link(airframe: Airframe, *, instance: int = 0, host: str = "127.0.0.1", port: int | None = None,
              log=None, **kw) -> ArduPilotJsonLink:
    """The link ``sitl run --autopilot ardupilot --instance N`` uses: UDP host:9002 + 10 N."""
    return ArduPilotJsonLink(airframe, host, ardupilot_port(instance) if port is None else port, log=log, **kw)
