"""The daemon's own MAVLink system: the plant's truth for ground stations, and the sim parameters.

Endpoint: a UDP socket bound to 127.0.0.1:(15600 + instance) by default. A ground station or script
connects to it (QGroundControl: a UDP link with server 127.0.0.1:15600; MAVProxy:
``--master udpout:127.0.0.1:15600``; pymavlink: ``mavutil.mavlink_connection("udpout:127.0.0.1:15600")``
and send any message first, e.g. a HEARTBEAT). Every address that sends us a datagram receives the
stream from then on (up to MAX_PEERS, newest kept; junk does not make a peer); ``targets`` adds fixed destinations, e.g.
127.0.0.1:14550 where QGroundControl listens by default.
Port choice: 15600 + N, N = 0..255, clashes with none of PX4's ports (TCP 4560+N, UDP 14540-14549,
14550, 14560+N, 14580+N, 18570+N) nor ArduPilot's (TCP 5760/5762/5763 + 10N, UDP 5501 + 10N,
9002/9003/9005 + 10N) nor MAVProxy's 14550/14551.

Identity: sysid 200 + N by default (modulo 55, to stay below 255; PX4 instances are 1 + N, ArduPilot 1 or 1 + N with
--auto-sysid, ground stations 255 and MAVProxy/companions 254 down to 240), component 1
(MAV_COMP_ID_AUTOPILOT1), HEARTBEAT type from the rotor count (tricopter, quadrotor, hexarotor,
octorotor) with autopilot MAV_AUTOPILOT_GENERIC: QGroundControl ignores MAV_AUTOPILOT_INVALID
heartbeats when it creates vehicles, so it shows the plant as a second vehicle beside the
autopilot. MAVLink 2, common dialect (plus ESC_INFO/ESC_STATUS, esc_messages.py); the streams are packed
by frame_writer.py (pymavlink's bytes without its message objects), the replies by pymavlink.

Stream (rates in Hz of *sim* time, configurable, changed live by MAV_CMD_SET_MESSAGE_INTERVAL):
HEARTBEAT, SYS_STATUS, ATTITUDE, ATTITUDE_QUATERNION (body->NED, w x y z), LOCAL_POSITION_NED,
GLOBAL_POSITION_INT (lat/lon by PX4's MapProjection of sitl/sensors.py, the one PX4 uses for its
ground truth), BATTERY_STATUS (pack voltage in cell 0 with the others UINT16_MAX, as common.xml asks
when cell voltages are not measured; current, consumed mAh and energy, remaining %), ESC_STATUS
(rpm, bus voltage, DC current per motor, four per message) and ESC_INFO (online/failed), the servo
angles (tail tilt) as NAMED_VALUE_FLOAT "SRV<n>_DEG" in degrees, and WIND_COV (truth wind, NED).
Servo angles are sent as NAMED_VALUE_FLOAT because the standard servo messages (SERVO_OUTPUT_RAW,
ACTUATOR_OUTPUT_STATUS) carry what an autopilot *commands*, not the angle the servo reached;
QGroundControl's MAVLink Inspector and MAVProxy's ``graph NAMED_VALUE_FLOAT[SRV1_DEG].value``
plot it.

Commands (COMMAND_LONG or COMMAND_INT, each answered with COMMAND_ACK): SET_MESSAGE_INTERVAL
(param2 -1 stops, 0 restores the default, 1 us .. 60 s the interval; anything else, e.g. 0.4 or -0.5,
is DENIED, counted as ``stats.refused["bad_interval"]``, and the stream keeps its interval:
link.message_interval_us), GET_MESSAGE_INTERVAL (answered
with MESSAGE_INTERVAL), REQUEST_MESSAGE (sent at the next step); anything else UNSUPPORTED.
Parameters (sitl/sim_params.py): PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by index or name) and
PARAM_SET, each answered with PARAM_VALUE (type REAL32 for every parameter). A PARAM_SET that is
out of range or not a whole number where one is needed is refused: the PARAM_VALUE carries the old
value, and a STATUSTEXT says why. MISSION_REQUEST_LIST is answered with MISSION_COUNT 0 so that
ground stations stop asking.
Messages addressed to another system are ignored; datagrams that do not parse as MAVLink are
counted (``stats.malformed``) and dropped.

Signing (MAVLink 2 message signing, ``key``: 32 bytes, e.g. :func:`signing_key` of a passphrase, as
MAVProxy's ``signing setup``): everything we send is signed; PARAM_SET, COMMAND_LONG, COMMAND_INT
and SETUP_SIGNING (STATE_CHANGING) are acted on only when signed with the key, with a timestamp
newer than the last one of that (link id, system, component) stream and not more than a minute
older than ours for a new stream. Refusals are counted by reason in ``stats.refused`` (``unsigned``,
``bad_signature``, ``old_timestamp``), reported to the sender in a STATUSTEXT (at most one a second)
and in SYS_STATUS errors_count2. Reading (HEARTBEAT, PARAM_REQUEST_*, MISSION_REQUEST_LIST) needs
no signature: the stream is public to every peer anyway.

Health (``link_refusals``, the autopilot link's refusals by reason, mavlink_bridge.link): SYS_STATUS
errors_count1 carries their total and a STATUSTEXT (WARNING) names them when they start or grow (at
most one every WARN_INTERVAL_S); SYS_STATUS errors_comm counts the malformed datagrams here.

Threads: ``publish`` runs on the daemon thread; a receiver thread answers requests at once (so
parameters can be read and set while the autopilot is not stepping) and sends a HEARTBEAT every
wall-clock second while sim time stands still.
"""
from __future__ import annotations

import hashlib
import math
import os
import select
import socket
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.link import (WARN_INTERVAL_S, RateLimitedWarning, format_refusals,  # noqa: E402
                                 message_interval_us)
from mavlink_bridge.esc_messages import (ESC_CONNECTION_TYPE_PPM, ESC_FAILURE_GENERIC, ESC_INFO,  # noqa: E402
                                         ESC_INFO_ID, ESC_STATUS, ESC_STATUS_ID, INT16_MAX)
from mavlink_bridge.frame_writer import FrameWriter  # noqa: E402
from sitl.sensors import Home, MapProjection  # noqa: E402
from sitl.sim_params import ParamError, ParamTable  # noqa: E402
from sitl.readout import (R_ALT, R_CURR, R_GROUND, R_MAH, R_POS, R_QUAT, R_RATE, R_ROTORS, R_SOC,  # noqa: E402
                          R_VOLT, R_WIND, ReadoutLayout, readout_layout)

MONITOR_BASE_PORT = 15600
SYSID_BASE = 200
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
MAX_PEERS = 8
NEVER_US = 2 ** 62                           # sim time of a stream that is off
UINT16_MAX = 65535
MAV_TYPES = {3: mavlink.MAV_TYPE_TRICOPTER, 4: mavlink.MAV_TYPE_QUADROTOR, 6: mavlink.MAV_TYPE_HEXAROTOR,
             8: mavlink.MAV_TYPE_OCTOROTOR}

DEFAULT_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 2.0, "ATTITUDE": 50.0, "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 25.0, "GLOBAL_POSITION_INT": 10.0, "BATTERY_STATUS": 5.0, "ESC_STATUS": 10.0,
    "ESC_INFO": 1.0, "NAMED_VALUE_FLOAT": 10.0, "WIND_COV": 5.0,
}
MESSAGE_IDS = {"HEARTBEAT": 0, "SYS_STATUS": 1, "ATTITUDE": 30, "ATTITUDE_QUATERNION": 31, "LOCAL_POSITION_NED": 32,
               "GLOBAL_POSITION_INT": 33, "BATTERY_STATUS": 147, "ESC_STATUS": ESC_STATUS_ID,
               "ESC_INFO": ESC_INFO_ID, "NAMED_VALUE_FLOAT": 251, "WIND_COV": 231}
NAMES_BY_ID = {v: k for k, v in MESSAGE_IDS.items()}
STATE_CHANGING = frozenset({mavlink.MAVLINK_MSG_ID_PARAM_SET, mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
                            mavlink.MAVLINK_MSG_ID_COMMAND_INT, mavlink.MAVLINK_MSG_ID_SETUP_SIGNING})
SIGNING_EPOCH_UNIX_S = 1420070400            # MAVLink 2 signing timestamps: 10 us units since 2015-01-01
NEW_STREAM_SLACK = 6_000_000                 # a new stream may start up to a minute behind us (pymavlink)
_HEARTBEAT = FrameWriter.layout(mavlink.MAVLink_heartbeat_message)
_SYS_STATUS = FrameWriter.layout(mavlink.MAVLink_sys_status_message)
_ATTITUDE = FrameWriter.layout(mavlink.MAVLink_attitude_message)
_ATTITUDE_QUATERNION = FrameWriter.layout(mavlink.MAVLink_attitude_quaternion_message)
_LOCAL_POSITION_NED = FrameWriter.layout(mavlink.MAVLink_local_position_ned_message)
_GLOBAL_POSITION_INT = FrameWriter.layout(mavlink.MAVLink_global_position_int_message)
_BATTERY_STATUS = FrameWriter.layout(mavlink.MAVLink_battery_status_message)
_ESC_STATUS = FrameWriter.layout(ESC_STATUS)
_ESC_INFO = FrameWriter.layout(ESC_INFO)
_NAMED_VALUE_FLOAT = FrameWriter.layout(mavlink.MAVLink_named_value_float_message)
_WIND_COV = FrameWriter.layout(mavlink.MAVLink_wind_cov_message)


def signing_key(passphrase: str) -> bytes:
    """The 32-byte signing key of a passphrase: SHA-256 of it, as MAVProxy's ``signing setup``."""
    if not passphrase:
        raise ValueError("empty signing passphrase")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def signing_timestamp(now_s: float | None = None) -> int:
    """Now in MAVLink 2 signing units (10 us since 2015-01-01 00:00 UTC)."""
    return int(((time.time() if now_s is None else now_s) - SIGNING_EPOCH_UNIX_S) * 1e5)


class _SigningParser(mavlink.MAVLink):
    """pymavlink's parser with its signature check in the safe order: the signature first, then the
    timestamp. pymavlink's own check stores a frame's timestamp before comparing its signature, so one
    forged frame with a far-future timestamp would lock the real client out; this one only remembers
    timestamps of frames signed with the key. ``refusal`` says why the last check failed."""

    refusal = ""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        sig = self.signing
        if hashlib.sha256(sig.secret_key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            self.refusal = "bad_signature"
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = sig.stream_timestamps.get(stream)
        if (timestamp <= last) if last is not None else (timestamp + NEW_STREAM_SLACK < sig.timestamp):
            self.refusal = "old_timestamp"
            return False
        sig.stream_timestamps[stream] = timestamp
        sig.timestamp = max(sig.timestamp, timestamp)
        return True


def default_port(instance: int) -> int:
    return MONITOR_BASE_PORT + instance


def default_sysid(instance: int) -> int:
    """200 + N, wrapping every 55 instances to stay below 255 (the ground stations' sysid); instances
    that share a sysid this way still have their own ports."""
    return SYSID_BASE + instance % (255 - SYSID_BASE)


def check_identity(sysid: int, port: int) -> None:
    if not (1 <= sysid <= 254):
        raise ValueError(f"monitor sysid {sysid}: expected 1..254 (255 is the ground stations')")
    if not (0 <= port <= 65535):
        raise ValueError(f"monitor port {port}: expected 0..65535 (0: any free port)")


def parse_rates(items) -> dict[str, float]:
    """``["ATTITUDE=100", ...]`` (command line) -> {name: Hz}; 0 switches a stream off."""
    rates = {}
    for item in items or ():
        name, sep, raw = item.partition("=")
        name = name.strip().upper()
        if not sep or name not in DEFAULT_RATES_HZ:
            raise ValueError(f"--monitor-rate {item!r}: expected MESSAGE=HZ with MESSAGE one of "
                             f"{', '.join(DEFAULT_RATES_HZ)}")
        try:
            hz = float(raw)
        except ValueError:
            raise ValueError(f"--monitor-rate {item!r}: {raw!r} is not a number of Hz") from None
        if not (math.isfinite(hz) and 0.0 <= hz <= 1000.0):
            raise ValueError(f"--monitor-rate {item!r}: expected 0..1000 Hz")
        rates[name] = hz
    return rates


def _scaled_int(value: float, scale: float, lo: int, hi: int, unknown: int) -> int:
    """round(value * scale) clamped to the field's range; ``unknown`` for NaN (NaN never reaches int())."""
    if not math.isfinite(value):
        return unknown
    return int(min(max(round(value * scale), lo), hi))


@dataclass
class MonitorStats:
    received: int = 0           # MAVLink messages parsed
    malformed: int = 0          # datagrams (or parts) that were not MAVLink
    sent: int = 0
    param_sets: int = 0
    param_refused: int = 0
    refused: dict = field(default_factory=dict)      # commands refused, by reason (signing, bad_interval)


@dataclass
class _Stream:
    default_us: int             # 0: off by default
    interval_us: int
    next_us: int = 0


class MonitorLink:
    """One vehicle's monitoring endpoint (module docstring)."""

    def __init__(self, airframe, *, home: Home | None = None, params: ParamTable | None = None, port: int = 0,
                 host: str = "127.0.0.1", sysid: int = SYSID_BASE, rates: dict[str, float] | None = None,
                 targets=(), faults=None, readout: ReadoutLayout | None = None, tlog=None, key: bytes | None = None,
                 link_refusals=None, log=None):
        check_identity(sysid, port)
        if key is not None and len(key) != 32:
            raise ValueError(f"monitor signing key: {len(key)} bytes, expected 32")
        self.airframe = airframe
        self.n_rotors = len(airframe.rotors)
        self.home = home or Home()
        self.projection = MapProjection(self.home.lat_deg, self.home.lon_deg)
        self.params = params or ParamTable()
        self.sysid = sysid
        self.faults = faults                  # plant.faults (motor_failed -> ESC_INFO), optional
        # where publish finds each value in the plant's readout (sitl.readout)
        self.readout = readout or readout_layout(self.n_rotors, len(airframe.servos), airframe.fidelity)
        self.tlog = tlog                      # callable(frames, sim time us), optional
        self.on_request = None                # callable, after each PARAM_SET or command received (receiver thread)
        self.stats = MonitorStats()
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT_ID)
        self.key = key
        self._signing = mavlink.MAVLinkSigning()      # receive side, shared by the per-datagram parsers
        if key is not None:
            self.mav.signing.secret_key = self._signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = self._signing.timestamp = signing_timestamp()
            self._signing.allow_unsigned_callback = self._allow_unsigned
        self.link_refusals = link_refusals            # callable: the autopilot link's refusals by reason
        self._reported_refusals = 0
        self._last_refusal_text = -math.inf
        self._last_refusal_reply = -math.inf
        self._warn = RateLimitedWarning(log) if log is not None else None
        self.mav_type = MAV_TYPES.get(self.n_rotors, mavlink.MAV_TYPE_GENERIC)
        self.streams: dict[str, _Stream] = {}
        all_rates = dict(DEFAULT_RATES_HZ, **(rates or {}))
        for name, hz in all_rates.items():
            us = round(1e6 / hz) if hz > 0 else 0
            self.streams[name] = _Stream(us, us)
        self._once: set[str] = set()
        self._frame = FrameWriter(self.mav).frame
        self._stream_frames = {name: getattr(self, "_frames_" + name.lower()) for name in DEFAULT_RATES_HZ}
        self._esc_counter = 0
        self._last: tuple = (0, None)          # the last published (sim time us, readout)
        self._last_sim_us = -1
        self.next_stream_us = 0                # the earliest sim time a stream is due (publish)
        self._last_heartbeat_wall = 0.0
        self._send_lock = threading.RLock()      # reentrant: SYS_STATUS may send a STATUSTEXT while packed
        self.peers: list[tuple[str, int]] = []
        self.targets = [tuple(t) for t in targets]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as e:
            self.sock.close()
            raise OSError(e.errno, f"monitor: cannot bind UDP {host}:{port}: {e.strerror} (another daemon there? "
                                   "give it --instance N, or --monitor-port 0 for any free port)") from None
        self.endpoint = self.sock.getsockname()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._receive_loop, name=f"monitor-{sysid}", daemon=True)
        self._thread.start()

    # -- sending ---------------------------------------------------------------------------------
    def _sim_us(self) -> int:
        return self._last[0]

    def _send(self, msg, to=None) -> None:
        """A pymavlink message (the replies, STATUSTEXT) to ``to``, or to every peer and target."""
        with self._send_lock:
            frame = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
            self._emit((frame,), to)

    def _emit(self, frames, to=None, sim_us: int | None = None) -> None:
        """Frames into the .tlog (stamped with sim_us, default the latest step's) and out (under
        _send_lock: the sequence numbers are the receiver thread's too)."""
        if self.tlog is not None:
            self.tlog(frames, self._sim_us() if sim_us is None else sim_us)
        for addr in ([to] if to is not None else self.peers + self.targets):
            for frame in frames:
                try:
                    self.sock.sendto(frame, addr)
                except OSError:
                    pass                      # a peer that went away: UDP, nothing to do
        self.stats.sent += len(frames)

    def _statustext(self, severity: int, text: str, to=None) -> None:
        self._send(self.mav.statustext_encode(severity, text[:50].encode()), to)

    def publish(self, time_us: int, values) -> None:
        """The state after a step (the plant's readout, sitl.readout; daemon thread): send every
        stream that is due in sim time, packed and written to the .tlog together. ``next_stream_us``
        is then the earliest sim time a stream is due again."""
        due_names = self.due_streams(time_us, values)
        if due_names:
            self.send_streams(due_names, time_us, values)

    def due_streams(self, time_us: int, values) -> list[str]:
        """publish's schedule without the sending: the streams due at this sim time (their next
        times and ``next_stream_us`` moved on), for ``send_streams`` now or on another thread."""
        t = time_us
        if t < self._last_sim_us:             # the plant was reset: streams start over
            for s in self.streams.values():
                s.next_us = 0
            self.next_stream_us = 0
        self._last = (t, values)
        self._last_sim_us = t
        if t < self.next_stream_us and not self._once:
            return []
        due_names = []
        earliest = NEVER_US
        for name, s in self.streams.items():
            due = s.interval_us > 0 and t >= s.next_us
            if due or self._once and name in self._once:
                self._once.discard(name)
                due_names.append(name)
                if due:
                    s.next_us = s.next_us + s.interval_us if s.next_us + s.interval_us > t else t + s.interval_us
            if s.interval_us > 0 and s.next_us < earliest:
                earliest = s.next_us
        self.next_stream_us = earliest
        return due_names

    def send_streams(self, names, t: int, v) -> None:
        """The frames of the streams ``names`` at sim time t from the readout v: sent, and into the
        .tlog stamped with t."""
        if self.tlog is None and not self.peers and not self.targets:
            return                             # nobody to tell: skip the packing
        with self._send_lock:
            frames = []
            for name in names:
                frames += self._stream_frames[name](t, v)
            self._emit(frames, sim_us=t)
        if "HEARTBEAT" in names:
            self._last_heartbeat_wall = time.monotonic()

    # One method a stream: its frames from the sim time t (us) and the readout v (the R_* offsets of
    # sitl.readout and self.readout), packed by FrameWriter from the values in wire order (the field
    # order of the message's unpacker: by type size, extensions last; frame_writer.py).
    def _frames_heartbeat(self, t: int, v):
        state = mavlink.MAV_STATE_STANDBY if v is None or v[R_GROUND] > 0.0 else mavlink.MAV_STATE_ACTIVE
        # custom_mode, type, autopilot, base_mode, system_status, mavlink_version
        return (self._frame(_HEARTBEAT, 0, self.mav_type, mavlink.MAV_AUTOPILOT_GENERIC, 0, state, 3),)

    def _frames_sys_status(self, t: int, v):
        # sensors present, enabled, health, load, voltage, current, drop rate, errors_comm, errors 1-4,
        # battery remaining (then the extended sensor fields, zero)
        return (self._frame(
            _SYS_STATUS, 0, 0, 0, 0, _scaled_int(v[R_VOLT], 1000, 0, UINT16_MAX - 1, UINT16_MAX),
            _scaled_int(v[R_CURR], 100, -32768, 32767, -1), 0, min(self.stats.malformed, UINT16_MAX),
            min(sum(self._report_link_refusals().values()), UINT16_MAX),
            min(sum(self.stats.refused.values()), UINT16_MAX), 0, 0, _scaled_int(v[R_SOC], 100, 0, 100, -1),
            0, 0, 0),)

    def _report_link_refusals(self) -> dict:
        """The autopilot link's refusals; a STATUSTEXT when they started or grew (rate-limited)."""
        refusals = self.link_refusals() if self.link_refusals is not None else {}
        total = sum(refusals.values())
        now = time.monotonic()
        if total > self._reported_refusals and now - self._last_refusal_text >= WARN_INTERVAL_S:
            self._reported_refusals, self._last_refusal_text = total, now
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"link refused {format_refusals(refusals)}")
        return refusals

    def _frames_attitude(self, t: int, v):
        e = self.readout.euler_rad
        return (self._frame(_ATTITUDE, t // 1000 & 0xFFFFFFFF, v[e], v[e + 1], v[e + 2], *v[R_RATE:R_RATE + 3]),)

    def _frames_attitude_quaternion(self, t: int, v):
        # time, q1..q4, rates, repr_offset_q (zero: none)
        return (self._frame(_ATTITUDE_QUATERNION, t // 1000 & 0xFFFFFFFF, *v[R_QUAT:R_QUAT + 4],
                            *v[R_RATE:R_RATE + 3], 0.0, 0.0, 0.0, 0.0),)

    def _frames_local_position_ned(self, t: int, v):
        return (self._frame(_LOCAL_POSITION_NED, t // 1000 & 0xFFFFFFFF, *v[R_POS:R_POS + 6]),)

    def _frames_global_position_int(self, t: int, v):
        north, east, down, vn, ve, vd = v[R_POS:R_POS + 6]
        lat, lon = self.projection.reproject(north, east)
        yaw = v[self.readout.euler_rad + 2]
        return (self._frame(
            _GLOBAL_POSITION_INT, t // 1000 & 0xFFFFFFFF, round(lat * 1e7), round(lon * 1e7),
            _scaled_int(v[R_ALT], 1000, -2 ** 31, 2 ** 31 - 1, 0),
            _scaled_int(-down, 1000, -2 ** 31, 2 ** 31 - 1, 0), _scaled_int(vn, 100, -32768, 32767, 0),
            _scaled_int(ve, 100, -32768, 32767, 0), _scaled_int(vd, 100, -32768, 32767, 0),
            round(math.degrees(yaw) * 100) % 36000),)

    def _frames_battery_status(self, t: int, v):
        mv = _scaled_int(v[R_VOLT], 1000, 0, 2 * (UINT16_MAX - 1), UINT16_MAX)
        cells = [UINT16_MAX] * 10
        if mv == UINT16_MAX:
            pass
        elif mv > UINT16_MAX - 1:             # common.xml: cell 0 at UINT16_MAX - 1, the rest in cell 1
            cells[0], cells[1] = UINT16_MAX - 1, mv - (UINT16_MAX - 1)
        else:
            cells[0] = mv
        soc = v[R_SOC]
        state = (mavlink.MAV_BATTERY_CHARGE_STATE_UNDEFINED if not math.isfinite(soc) else
                 mavlink.MAV_BATTERY_CHARGE_STATE_OK if soc > 0.2 else mavlink.MAV_BATTERY_CHARGE_STATE_LOW
                 if soc > 0.1 else mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL if soc > 0.05
                 else mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY)
        # consumed mAh, consumed energy (hJ), temperature, cells, current, id, function, type, remaining %,
        # time remaining, charge state, (extension) cells 11-14, mode, faults
        return (self._frame(
            _BATTERY_STATUS, _scaled_int(v[R_MAH], 1, -2 ** 31, 2 ** 31 - 1, -1),
            _scaled_int(v[self.readout.energy_j], 0.01, -2 ** 31, 2 ** 31 - 1, -1), INT16_MAX, *cells,
            _scaled_int(v[R_CURR], 100, -32768, 32767, -1), 0, mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO, _scaled_int(soc, 100, 0, 100, -1), 0, state, 0, 0, 0, 0, 0, 0),)

    def _frames_esc_status(self, t: int, v):
        lay = self.readout
        volt = v[R_VOLT] if math.isfinite(v[R_VOLT]) else 0.0
        frames = []
        for first in range(0, self.n_rotors, 4):          # four ESCs a message, the last one padded
            idx = range(first, min(first + 4, self.n_rotors))
            pad = [0] * (4 - len(idx))
            current = [v[R_ROTORS + i * lay.per_rotor + 2] for i in idx]
            # time, rpm[4], voltage[4], current[4], index
            frames.append(self._frame(_ESC_STATUS, t, *[round(v[lay.esc_rpm + i]) for i in idx], *pad,
                                      *[volt] * len(idx), *pad, *[c if math.isfinite(c) else 0.0 for c in current],
                                      *pad, first))
        return frames

    def _frames_esc_info(self, t: int, v):
        failed = self.faults.motor_failed.tolist() if self.faults is not None else [False] * self.n_rotors
        frames = []
        for first in range(0, self.n_rotors, 4):
            idx = range(first, min(first + 4, self.n_rotors))
            pad = [0] * (4 - len(idx))
            online = sum(1 << k for k, i in enumerate(idx) if not failed[i])
            self._esc_counter = (self._esc_counter + 1) % (UINT16_MAX + 1)
            # time, error counts[4], counter, failure flags[4], temperatures[4], index, count, connection, online
            frames.append(self._frame(_ESC_INFO, t, 0, 0, 0, 0, self._esc_counter,
                                      *[ESC_FAILURE_GENERIC if failed[i] else 0 for i in idx], *pad,
                                      *[INT16_MAX] * 4, first, self.n_rotors, ESC_CONNECTION_TYPE_PPM, online))
        return frames

    def _frames_named_value_float(self, t: int, v):
        at = self.readout.servo_rad
        # time, value, name
        return [self._frame(_NAMED_VALUE_FLOAT, t // 1000 & 0xFFFFFFFF, math.degrees(v[at + k]),
                            f"SRV{k + 1}_DEG".encode()) for k in range(self.readout.n_servos)]

    def _frames_wind_cov(self, t: int, v):
        wn, we, wd = v[R_WIND:R_WIND + 3]
        # time, wind NED, variances (0: unknown), altitude, accuracies (0: unknown)
        return (self._frame(_WIND_COV, t, wn, we, wd, 0.0, 0.0, v[R_ALT], 0.0, 0.0),)

    # -- receiving -------------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        while not self._closed.is_set():
            try:
                ready, _, _ = select.select([self.sock], [], [], 0.2)
            except (OSError, ValueError):
                return                         # socket closed
            if ready:
                try:
                    data, addr = self.sock.recvfrom(65536)
                except OSError:
                    if self._closed.is_set():
                        return
                    continue
                self._datagram(data, addr)
            if time.monotonic() - self._last_heartbeat_wall > 1.0:
                self.send_streams(("HEARTBEAT",), *self._last)

    def _datagram(self, data: bytes, addr) -> None:
        parser = _SigningParser(None)
        parser.robust_parsing = True
        parser.signing = self._signing
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:                      # pymavlink raises on some corrupt frames despite robust parsing
            self.stats.malformed += 1
            return
        if not msgs:                           # garbage, or a truncated frame
            self.stats.malformed += 1
        for m in msgs:
            if m.get_type() == "BAD_DATA" and getattr(m, "reason", "") == "Invalid signature":
                self._refuse_unsigned(m, parser.refusal or "unsigned", addr)
                parser.refusal = ""
                continue
            if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN"):
                self.stats.malformed += 1
                continue
            self.stats.received += 1
            if addr not in self.peers:         # a MAVLink speaker: stream to it from now on
                self.peers.append(addr)
                del self.peers[:-MAX_PEERS]
            if self.tlog is not None:
                with self._send_lock:
                    self.tlog((m.get_msgbuf(),), self._sim_us())
            try:
                self._handle(m, addr)
            except Exception:                  # a message we cannot act on must not end the receiver
                self.stats.malformed += 1
            on_request = self.on_request       # once: the daemon thread may clear it
            if on_request is not None and m.get_type() in ("PARAM_SET", "COMMAND_LONG", "COMMAND_INT"):
                on_request()                   # the daemon acts on it at the next step (sitl.snapshots)

    @staticmethod
    def _allow_unsigned(parser, msg_id: int) -> bool:
        """pymavlink asks this for a frame without a valid signature: only what changes nothing passes."""
        if msg_id in STATE_CHANGING:
            return False
        parser.refusal = ""
        return True

    def _refuse_unsigned(self, bad, reason: str, addr) -> None:
        """A state-changing message without a valid signature: counted, logged and the sender told (1/s)."""
        self.stats.refused[reason] = self.stats.refused.get(reason, 0) + 1
        msg_id = int.from_bytes(bytes(bad.data[7:10]), "little") if len(bad.data) >= 10 else -1
        if self._warn is not None:
            self._warn(reason, f"monitoring: refused message {msg_id} from {addr[0]}:{addr[1]}: {reason} "
                               f"(signing is on; {format_refusals(self.stats.refused)} refused so far)")
        now = time.monotonic()
        if now - self._last_refusal_reply >= 1.0:
            self._last_refusal_reply = now
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"refused msg {msg_id}: {reason} (signing on)", addr)

    def _for_us(self, m) -> bool:
        return getattr(m, "target_system", 0) in (0, self.sysid)

    def _handle(self, m, addr) -> None:
        kind = m.get_type()
        if kind == "PARAM_REQUEST_LIST" and self._for_us(m):
            for i, name in enumerate(self.params.names):
                self._param_value(name, i, addr)
        elif kind == "PARAM_REQUEST_READ" and self._for_us(m):
            self._param_read(m, addr)
        elif kind == "PARAM_SET" and self._for_us(m):
            self._param_set(m, addr)
        elif kind in ("COMMAND_LONG", "COMMAND_INT") and self._for_us(m):
            self._command(m, addr)
        elif kind == "MISSION_REQUEST_LIST" and self._for_us(m):
            self._send(self.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(), 0,
                                                     getattr(m, "mission_type", 0)), addr)

    @staticmethod
    def _param_name(raw) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii")
        return raw.split("\x00", 1)[0]

    def _param_value(self, name: str, index: int, to) -> None:
        self._send(self.mav.param_value_encode(name.encode(), self.params.value(name), mavlink.MAV_PARAM_TYPE_REAL32,
                                               len(self.params), index), to)

    def _param_read(self, m, addr) -> None:
        names = self.params.names
        if 0 <= m.param_index < len(names):
            self._param_value(names[m.param_index], m.param_index, addr)
            return
        name = self._param_name(m.param_id)
        if name in self.params:
            self._param_value(name, self.params.index(name), addr)
        else:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"no parameter {name!r}", addr)

    def _param_set(self, m, addr) -> None:
        name = self._param_name(m.param_id)
        if name not in self.params:
            self.stats.param_refused += 1
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"no parameter {name!r}", addr)
            return
        try:
            self.params.request(name, m.param_value)
            refused = None
            self.stats.param_sets += 1
        except ParamError as e:
            refused = str(e)
            self.stats.param_refused += 1
        self._param_value(name, self.params.index(name), None)      # new or old value, to every peer
        if refused:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, refused, addr)

    def _command(self, m, addr) -> None:
        cmd = m.command
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if cmd in (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                   mavlink.MAV_CMD_REQUEST_MESSAGE):
            name = NAMES_BY_ID.get(int(m.param1)) if math.isfinite(m.param1) else None
            if name is None:
                result = mavlink.MAV_RESULT_DENIED
            elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self._set_interval(name, m.param2)
            elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
                s = self.streams[name]
                self._send(self.mav.message_interval_encode(MESSAGE_IDS[name], s.interval_us or -1), addr)
                result = mavlink.MAV_RESULT_ACCEPTED
            else:
                self._once.add(name)
                result = mavlink.MAV_RESULT_ACCEPTED
        self._send(self.mav.command_ack_encode(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()), addr)

    def _set_interval(self, name: str, param2: float) -> int:
        s = self.streams[name]
        interval_us = message_interval_us(param2, s.default_us)
        if interval_us is None:
            self.stats.refused["bad_interval"] = self.stats.refused.get("bad_interval", 0) + 1
            return mavlink.MAV_RESULT_DENIED
        s.interval_us = interval_us
        s.next_us = 0
        self.next_stream_us = 0
        return mavlink.MAV_RESULT_ACCEPTED

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._thread.join(2.0)
        self.sock.close()
