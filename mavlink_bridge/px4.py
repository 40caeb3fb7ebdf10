"""PX4's simulator MAVLink API (``simulator_mavlink``), lockstep, as a :class:`~mavlink_bridge.link.AutopilotLink`.

Contract: autopilot-protocols.md §1 and px4-sitl-notes.md §2-3 (PX4 v1.16). In short:

- Transport. TCP by default: we listen on 127.0.0.1:4560+N and PX4 connects as the client, retrying
  (§1.1). UDP (``udp=True``, PX4 started with ``simulator_mavlink start -u 14560+N``): PX4 binds the
  port and answers the source of the first datagram, so we send first (px4-sitl-notes §1). MAVLink 2,
  common dialect, parsed incrementally from the stream; malformed frames are counted and dropped.
- Out, every step: HIL_SENSOR id 0 with ``time_usec`` = PX4 time (sim time since the session started,
  never 0, §1.8.1), accel + gyro bits 0x3F, mag bits 0x1C0 and all three baro bits 0x1A00 at their
  rates (a group is accepted only with all its bits, px4-sitl-notes §3; bit 31 RESET is ignored by
  PX4 and never sent). HIL_GPS at its rate with UNIX-epoch ``time_usec`` (PX4 copies it into
  ``time_utc_usec``, §1.5), eph/epv in cm. HIL_STATE_QUATERNION at the interval PX4 asks for with
  MAV_CMD_SET_MESSAGE_INTERVAL (default 5000 us, §1.6), accelerations in mm/s^2 (what PX4 decodes).
- In: HIL_ACTUATOR_CONTROLS; index i = PWM_MAIN_FUNC(i+1), mapped to rotors and servos by the
  airframe's ``[px4]`` channels; motors clamped to [0, 1], servos [-1, 1] -> [min_rad, max_rad].
  Disarmed (mode bit 128 clear) stops the motors and centres the servos (PX4 sends all zeros then,
  §1.7). Non-finite values are counted and treated as 0.
- Lockstep (§1.8, px4-sitl-notes §2): until PX4's first HIL_ACTUATOR_CONTROLS we stream sensors
  without waiting, at real time (``wants_real_time``: running flat out then pushed 16 s of sim time
  through PX4's start-up, px4-sitl-notes §2.5). After it, every HIL_SENSOR(t) is answered by one
  HIL_ACTUATOR_CONTROLS with time_usec >= t, which we wait for with a bounded wall-clock timeout
  (``lockstep_timeout_s``), then step on the previous controls and count a timeout. The bound is short
  (50 ms against PX4's own 1 s receive timeout), so the two-sided lockstep deadlock of Gazebo's old
  1 s wait cannot happen (§5.2, gazebo-classic #1091); unlike Gazebo we also wait while disarmed, or
  ``--fast`` would flood a disarmed PX4 with sensor data. Our own addition (§6.3): controls older
  than 0.2 s of sim time stop the motors.
- Refused, counted by reason (``stats.refused``, ``refusals()``) and logged (rate-limited), never
  adopted: a HIL_ACTUATOR_CONTROLS whose time_usec lies after the newest HIL_SENSOR we sent
  (``future_time``: PX4 answers with the time of one it got, px4-sitl-notes §3) or before the
  controls already adopted (``stale_time``). So one bad frame (t + 10 s, 2^62) can neither step the
  plant nor make the later, correct frames look stale. A SET_MESSAGE_INTERVAL that the command does
  not define (0.4 us, -0.5 us, NaN; ``link.message_interval_us``) is refused (``bad_interval``) and the
  stream keeps its interval; malformed frames are ``malformed_frame``; in UDP mode datagrams from
  another address than PX4's port are ``foreign_sender`` (a stray HEARTBEAT must not reset the plant).
- Sessions: a new TCP connection (or in UDP mode a second HEARTBEAT, i.e. a restarted PX4) starts a
  session: the step after it has ``reset=True`` so the daemon puts the plant back on the ground
  (EKF2 does not survive jumps, §5.13). A new TCP connection takes over from the current one once
  that has sent nothing for SILENT_CLIENT_S (a restarted PX4 reconnects while its old socket is
  silent; a client that connects and sends nothing never holds the only slot). TCP EOF or reset, or in UDP mode 1 s without any message
  once lockstep was engaged, ends it; in TCP mode ``next_step`` then blocks until the next PX4.
"""
from __future__ import annotations

import math
import os
import select
import socket
import struct
import time
from dataclasses import dataclass, field, replace

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

import numpy as np  # noqa: E402

from mavlink_bridge import px4_exchange, px4_wire  # noqa: E402
from mavlink_bridge.link import RateLimitedWarning, StepRequest, message_interval_us  # noqa: E402
from sitl.airframe import Airframe  # noqa: E402
from sitl.kernel import D_RHO, STEP_OK  # noqa: E402
from sitl.snapshots import PlantSnapshots  # noqa: E402
from sitl.sensors import (G_ALT, G_EPH, G_EPV, G_FIX_TYPE, G_LAT, G_LON, G_SATELLITES, G_SIZE, G_VEL,  # noqa: E402
                          HAS_ACCEL, HAS_BARO, HAS_FIX, HAS_GYRO, HAS_MAG, GpsFix, Home, MapProjection, SensorConfig,
                          SensorRanges, SensorSample, SensorSuite)
from sitl.types import ActuatorCommands, Truth  # noqa: E402

TCP_BASE_PORT = 4560
UDP_BASE_PORT = 14560
MAX_INSTANCE = 100
DEFAULT_STEP_US = 4000                       # 250 Hz, IMU_INTEG_RATE 250 (§1.4)
SIM_SYSID, SIM_COMPID = 1, 200               # what Gazebo packs with; PX4 does not check (§1.2)

from mavlink_bridge.px4_wire import FIELDS_ACCEL, FIELDS_BARO, FIELDS_GYRO, FIELDS_MAG  # noqa: E402,F401
MODE_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED          # 128
FLAG_LOCKSTEP = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP  # 1
DEFAULT_STATE_INTERVAL_US = 5000             # what PX4 asks for (request_hil_state_quaternion())
SNAPSHOT_RING_S = 0.5   # sim time a serving run goes past the monitoring's due times (docs/performance.md: 0.1/0.25/0.5 s)
STALE_CONTROLS_US = 200_000
UDP_PEER_TIMEOUT_S = 1.0
SILENT_CLIENT_S = 1.0                        # a new connection replaces a client silent this long
SEND_TIMEOUT_S = 5.0
MAX_DATAGRAM = 65536                         # a UDP payload is at most 65507 bytes
RX_BUFFER = 16 * MAX_DATAGRAM                # what one read of the link's socket takes at the most
_CHECKED = ("position_ned_m", "velocity_ned_m_s", "quaternion_wxyz", "angular_velocity_frd_rad_s",
            "specific_force_frd_m_s2", "acceleration_ned_m_s2", "wind_ned_m_s")


def _not_finite(truth: Truth) -> str:
    bad = [k for k in _CHECKED if not np.all(np.isfinite(getattr(truth, k)))]
    return f"plant truth or sensor readings not finite at t = {truth.time_us} us: {bad}"


def _i(value: float, lo: int, hi: int) -> int:
    """Round and clamp to an integer field's range (never raises on a large value)."""
    r = round(value)
    return lo if r < lo else hi if r > hi else r


class Encoder:
    """MAVLink 2 framing of what the link sends every step (``px4_wire``), packed by compiled code
    straight into ``out``; byte for byte what pymavlink packs (the tests compare), at a fraction of
    its cost. ``Px4Link.publish_plant`` packs a whole step in one call (px4_wire.frames_from_plant)."""

    def __init__(self, sysid: int = SIM_SYSID, compid: int = SIM_COMPID):
        self.sysid, self.compid = sysid, compid
        self.seq = 0
        self.out = px4_wire.frame_buffer(3)        # HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION of one step
        self._payload = px4_wire.payload_buffer()

    def _next_seq(self) -> int:
        seq, self.seq = self.seq, (self.seq + 1) & 0xFF
        return seq

    def hil_sensor_into(self, pos: int, time_usec: int, sample: SensorSample) -> int:
        return px4_wire.encode_hil_sensor(self.out, pos, self._payload, self._next_seq(), self.sysid, self.compid,
                                          time_usec, sample.values, sample.has)

    def hil_gps_into(self, pos: int, utc_usec: int, fix: np.ndarray) -> int:
        return px4_wire.encode_hil_gps(self.out, pos, self._payload, self._next_seq(), self.sysid, self.compid,
                                       utc_usec, fix)

    def hil_state_quaternion_into(self, pos: int, time_usec: int, truth: Truth, origin: np.ndarray) -> int:
        return px4_wire.encode_hil_state_quaternion(
            self.out, pos, self._payload, self._next_seq(), self.sysid, self.compid, time_usec,
            truth.position_ned_m, truth.velocity_ned_m_s, truth.quaternion_wxyz, truth.angular_velocity_frd_rad_s,
            truth.acceleration_ned_m_s2, truth.wind_ned_m_s, truth.air_density_kg_m3, origin)


def projection_origin(projection: MapProjection, home: Home) -> np.ndarray:
    """(lat0 rad, lon0 rad, home altitude m): what the compiled HIL_STATE_QUATERNION encoder projects about."""
    return np.array([projection.lat_rad, projection.lon_rad, home.alt_m])


def pack_hil_sensor(enc: Encoder, time_usec: int, s: SensorSample) -> bytes:
    """HIL_SENSOR (107) in PX4's units: m/s^2, rad/s, gauss, hPa, degC; fields_updated by group
    (a group without a new sample, or off, sitl/sensors.py SensorFault, is left out and sent as 0)."""
    return enc.out[:enc.hil_sensor_into(0, time_usec, s)].tobytes()


def gps_record(fix: GpsFix) -> np.ndarray:
    """A GpsFix as the compiled encoder's record (sitl.sensors G_* layout)."""
    record = np.zeros(G_SIZE)
    record[G_LAT], record[G_LON], record[G_ALT] = fix.lat_deg, fix.lon_deg, fix.alt_m
    record[G_VEL:G_VEL + 3] = fix.velocity_ned_m_s
    record[G_EPH], record[G_EPV], record[G_SATELLITES], record[G_FIX_TYPE] = fix.eph_m, fix.epv_m, fix.satellites, \
        fix.fix_type
    return record


def pack_hil_gps(enc: Encoder, utc_usec: int, fix: GpsFix) -> bytes:
    """HIL_GPS (113): degE7, mm, eph/epv in cm (as PX4 reads them, §1.5), cm/s NED, cog in cdeg."""
    return enc.out[:enc.hil_gps_into(0, utc_usec, gps_record(fix))].tobytes()


def pack_hil_state_quaternion(enc: Encoder, time_usec: int, truth: Truth, projection: MapProjection,
                              home: Home) -> bytes:
    """HIL_STATE_QUATERNION (115): ground truth; lat/lon by PX4's MapProjection, alt mm, cm/s, mm/s^2."""
    return enc.out[:enc.hil_state_quaternion_into(0, time_usec, truth, projection_origin(projection, home))].tobytes()


class ActuatorMap:
    """HIL_ACTUATOR_CONTROLS -> ActuatorCommands from the airframe's [px4] channels (§1.7)."""

    def __init__(self, airframe: Airframe):
        px4 = airframe.section("px4")
        self.motor_channels = np.array([int(c) for c in px4["motor_channels"]], np.int64)
        self.servo_channels = np.array([int(c) for c in px4["servo_channels"]], np.int64)
        self.servo_min = np.array([s.min_rad for s in airframe.servos], float)
        self.servo_max = np.array([s.max_rad for s in airframe.servos], float)
        self.non_finite = 0

    def idle(self) -> ActuatorCommands:
        """Motors stopped, servos centred (what an all-zero, disarmed message means)."""
        return ActuatorCommands(np.zeros(len(self.motor_channels)), 0.5 * (self.servo_min + self.servo_max))

    def decode(self, controls, mode: int) -> ActuatorCommands:
        """Motors clamped to [0, 1]; servos [-1, 1] -> [min_rad, max_rad]; non-finite values count as 0
        (``controls``, if an array of 16 floats, is overwritten with what was used)."""
        if not (isinstance(controls, np.ndarray) and controls.dtype == np.float64):
            controls = np.array(controls, float)
        throttle, servo = np.empty(self.motor_channels.size), np.empty(self.servo_channels.size)
        self.non_finite += px4_wire.map_actuators(controls, bool(mode & MODE_ARMED), self.motor_channels,
                                                  self.servo_channels, self.servo_min, self.servo_max, throttle, servo)
        return ActuatorCommands(throttle, servo)


class BatteryReporter:
    """BATTERY_STATUS from the plant's battery to PX4's normal MAVLink receiver (opt-in).

    PX4 ignores battery data on the simulator link; its MavlinkReceiver takes BATTERY_STATUS only with
    PX4's own sysid and a compid other than its own (autopilot-protocols.md §1.3), so we send as sysid
    1 + instance, compid 180 (MAV_COMP_ID_BATTERY), with PX4's battery simulator off (SIM_BAT_ENABLE 0).
    Cell voltages in mV (unused cells 65535), current in cA, consumed mAh, remaining %.
    Caution: a PX4 UDP MAVLink port takes the first local sender as its partner, so point this at a
    port no ground station or offboard API uses (docs/px4.md)."""

    INTERVAL_US = 100_000               # 10 Hz of sim time

    def __init__(self, port: int, sysid: int, cells: int, host: str = "127.0.0.1"):
        if not 1 <= cells <= 10:
            raise ValueError(f"battery cells {cells}: BATTERY_STATUS carries 1..10 cell voltages")
        self.peer = (host, port)
        self.cells = cells
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_BATTERY)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.next_us = 0
        self.sent = 0

    def pack(self, voltage_v: float, current_a: float, soc: float, consumed_mah: float) -> bytes:
        cell_mv = _i(voltage_v / self.cells * 1000.0, 0, 65534)
        voltages = [cell_mv] * self.cells + [65535] * (10 - self.cells)
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, voltages,
            _i(current_a * 100.0, -32768, 32767), _i(consumed_mah, 0, 2**31 - 1),
            -1, _i(soc * 100.0, 0, 100), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0], 0, 0).pack(self.mav)

    def publish(self, truth: Truth) -> None:
        self.publish_battery(truth.time_us, truth.battery_voltage_v, truth.battery_current_a, truth.battery_soc,
                             truth.battery_consumed_mah)

    def publish_battery(self, time_us: int, voltage_v: float, current_a: float, soc: float, consumed_mah: float) -> None:
        """At INTERVAL_US of sim time (what publish reads of a Truth; the link's per-step path)."""
        if time_us < self.next_us and time_us >= self.next_us - self.INTERVAL_US:
            return
        self.next_us = time_us + self.INTERVAL_US
        if not (math.isfinite(voltage_v) and math.isfinite(current_a)):
            return
        try:
            self.sock.sendto(self.pack(voltage_v, current_a, soc, consumed_mah), self.peer)
            self.sent += 1
        except OSError:
            pass                          # PX4 not (yet) listening

    def close(self) -> None:
        self.sock.close()


@dataclass
class LinkStats:
    """Counters a user or a test can read (``Px4Link.stats``)."""

    sessions: int = 0
    sensor_messages: int = 0
    gps_messages: int = 0
    state_messages: int = 0
    actuator_messages: int = 0       # every HIL_ACTUATOR_CONTROLS received; minus the refused ones: adopted
    malformed_frames: int = 0
    other_messages: int = 0
    lockstep_timeouts: int = 0
    stale_control_stops: int = 0
    non_finite_controls: int = 0
    heartbeats: int = 0
    replaced_connections: int = 0    # silent clients dropped for a new connection
    exchanged_steps: int = 0         # steps stepped and answered in compiled code (Px4Link.exchange)
    messages_by_type: dict = field(default_factory=dict)
    refused: dict = field(default_factory=dict)     # reason -> messages refused (module docstring)


class _Tcp:
    """We listen; PX4 connects as the client (§1.1)."""

    def __init__(self, host: str, port: int):
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.server.bind((host, port))
        except OSError as e:
            self.server.close()
            raise OSError(f"cannot listen on TCP {host}:{port} for PX4: {e.strerror} "
                          f"(another simulator on this instance? use --instance N)") from None
        self.server.listen(2)
        self.address = self.server.getsockname()
        self.conn: socket.socket | None = None
        self.blocked_s = 0.0             # wall time spent waiting for PX4's bytes
        self.watch_server = False        # recv also looks for a new connection (the link sets it)
        self.newcomer = False            # one is waiting to be accepted

    def describe(self) -> str:
        return f"tcp://{self.address[0]}:{self.address[1]} (PX4 connects: simulator_mavlink start -c {self.address[1]})"

    def accept(self, timeout_s: float) -> bool:
        r, _, _ = select.select([self.server], [], [], timeout_s)
        if not r:
            return False
        self.conn, _ = self.server.accept()
        self.conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conn.setblocking(False)
        return True

    def send(self, data: bytes) -> bool:
        try:
            self._send_nonblocking(data)
            return True
        except OSError:
            return False

    def _send_nonblocking(self, data: bytes) -> None:
        """All of data, or OSError when PX4 has not read anything for SEND_TIMEOUT_S."""
        view = memoryview(data)
        while view:
            try:
                n = self.conn.send(view)
                view = view[n:]
            except BlockingIOError:
                if not select.select([], [self.conn], [], SEND_TIMEOUT_S)[1]:
                    raise OSError(f"PX4 read nothing for {SEND_TIMEOUT_S:.0f} s") from None

    def recv_into(self, buf: memoryview, timeout_s: float) -> int | None:
        """Bytes into buf: how many (0 on timeout), or None when PX4 closed the connection."""
        if timeout_s > 0 or self.watch_server:
            t0 = time.perf_counter()
            r, _, _ = select.select([self.conn, self.server] if self.watch_server else [self.conn], [], [],
                                    max(timeout_s, 0.0))
            self.blocked_s += time.perf_counter() - t0
            self.newcomer = self.server in r
            if self.conn not in r:
                return 0
        try:
            n = self.conn.recv_into(buf)
        except BlockingIOError:
            return 0
        except OSError:
            return None
        return n if n else None

    def drop(self) -> None:
        self.watch_server = self.newcomer = False
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def close(self) -> None:
        """May run in another thread than the loop: close the sockets, keep the attributes."""
        if self.conn is not None:
            self.conn.close()
        self.server.close()


class _Udp:
    """PX4 binds UDP 14560+N and answers the source of our first datagram (px4-sitl-notes §1)."""

    def __init__(self, host: str, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.setblocking(False)
        self.peer = (host, port)
        self._peer_address = (socket.gethostbyname(host), port)
        self.conn = self.sock
        self.blocked_s = 0.0
        self.foreign = 0                 # datagrams from another address than PX4's port: dropped

    def describe(self) -> str:
        return (f"udp://{self.peer[0]}:{self.peer[1]} (we send first; PX4: simulator_mavlink start -u "
                f"{self.peer[1]})")

    def send(self, data: bytes) -> bool:
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            pass           # PX4 not bound yet: the datagram is lost, as with any UDP simulator
        return True

    def recv_into(self, buf: memoryview, timeout_s: float) -> int:
        """The datagrams waiting, one after the other into buf (those that may not fit are left for
        the next call): how many bytes."""
        if timeout_s > 0:
            t0 = time.perf_counter()
            r, _, _ = select.select([self.sock], [], [], timeout_s)
            self.blocked_s += time.perf_counter() - t0
            if not r:
                return 0
        n = 0
        while len(buf) - n >= MAX_DATAGRAM:
            try:
                size, source = self.sock.recvfrom_into(buf[n:])
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue    # ICMP port unreachable from an earlier datagram
            except OSError:
                if self.sock.fileno() < 0:
                    break   # closed (shutdown from another thread)
                raise
            if source != self._peer_address:
                self.foreign += 1       # not PX4 (it sends from the port it bound): no say in the session
                continue
            n += size
        return n

    def close(self) -> None:
        self.sock.close()


def compile_codec(airframe: Airframe, rx_payload=None, rx_controls=None, enc: Encoder | None = None,
                  origin=None) -> bytes:
    """Compile (or load from numba's cache) the frame decoder and encoders of the link (px4_wire) for
    the link's very argument types, on its buffers or on new ones: what a cold first run can compile
    in its main process while the second core compiles the sensors (sitl.compile_ahead). Returns a
    HIL_ACTUATOR_CONTROLS frame."""
    rx_payload = px4_wire.payload_buffer() if rx_payload is None else rx_payload
    rx_controls = np.zeros(16) if rx_controls is None else rx_controls
    enc = Encoder() if enc is None else enc
    origin = np.zeros(3) if origin is None else origin
    frame = mavlink.MAVLink_hil_actuator_controls_message(1, [0.0] * 16, 0, 1).pack(mavlink.MAVLink(None))
    # a writable buffer, as the serving run's receive buffer is: one signature of the decoder, not two
    px4_wire.decode_actuator_controls(np.frombuffer(bytearray(frame), np.uint8), 0, len(frame), rx_payload,
                                      rx_controls)
    ActuatorMap(airframe).decode(rx_controls, MODE_ARMED)
    enc.hil_sensor_into(0, 1, SensorSample(1, np.zeros(12), HAS_ACCEL | HAS_GYRO | HAS_MAG | HAS_BARO))
    v = np.zeros(3)
    px4_wire.encode_hil_state_quaternion(enc.out, 0, enc._payload, 0, 1, 1, 1, v, v, np.array([1.0, 0.0, 0.0, 0.0]),
                                         v, v, v, 1.2, origin)
    enc.hil_gps_into(0, 1, np.zeros(G_SIZE))
    return frame


class Px4Link:
    """The PX4 side of the daemon loop (see the module docstring for the protocol)."""

    paces_itself = False

    def __init__(self, airframe: Airframe, *, instance: int = 0, udp: bool = False, host: str = "127.0.0.1",
                 port: int | None = None, home: Home | None = None, sensor_config: SensorConfig = SensorConfig(),
                 step_us: int = DEFAULT_STEP_US, lockstep_timeout_s: float = 0.05,
                 utc_start_us: int | None = None, battery_port: int | None = None, plant=None, log=print):
        if not 0 <= instance <= MAX_INSTANCE:
            raise ValueError(f"instance {instance}: expected 0..{MAX_INSTANCE}")
        if step_us <= 0:
            raise ValueError(f"step_us {step_us}: expected a positive number of microseconds")
        if "px4" not in airframe.sections:
            raise ValueError(f"{airframe.path}: no [px4] section (motor_channels, servo_channels)")
        self.airframe = airframe
        self.home = home or Home.from_env()
        self.step_us = int(step_us)
        self.lockstep_timeout_s = float(lockstep_timeout_s)
        self.log = log
        self.udp = udp
        if sensor_config.ranges is None:                  # the airframe's [sensors] full-scale ranges
            sensor_config = replace(sensor_config, ranges=SensorRanges.from_airframe(airframe))
        self.sensors = SensorSuite(self.home, sensor_config, imu_interval_us=self.step_us)
        self._projection_origin = projection_origin(self.sensors.projection, self.home)
        self.actuators = ActuatorMap(airframe)
        self._enc = Encoder()
        self._rx_payload = px4_wire.payload_buffer()
        self._rx_controls = np.zeros(16)
        self._rx = np.zeros(RX_BUFFER, np.uint8)     # what PX4 sent, read into by the transport
        self._rx_view = memoryview(self._rx)
        self._build_exchange(plant)
        self._warm_up_codec()
        self.stats = LinkStats()
        self.utc_start_us = int(time.time() * 1e6) if utc_start_us is None else int(utc_start_us)
        base = UDP_BASE_PORT if udp else TCP_BASE_PORT
        port = base + instance if port is None else port
        self.transport = _Udp(host, port) if udp else _Tcp(host, port)
        self.endpoint = self.transport.describe()
        self.battery: BatteryReporter | None = None
        if battery_port is not None:
            if "battery" not in airframe.sections:
                self.transport.close()
                raise ValueError(f"{airframe.path}: no [battery] section to report to PX4")
            self.battery = BatteryReporter(battery_port, 1 + instance, airframe.section("battery")["cells_in_series"],
                                           host)
        self._closed = False
        self._connected = udp            # UDP: we talk first, from the start
        self._new_session()
        self._session_heartbeats = 0
        self._pending_reset = False
        self._warn = RateLimitedWarning(log)

    def _warm_up_codec(self) -> None:
        """Compile (or load from numba's cache) the per-step codec before PX4 can connect: a PX4 that
        hears nothing for a second prints "poll timeout" (the plant's kernel: Plant.warm_up)."""
        frame = compile_codec(self.airframe, self._rx_payload, self._rx_controls, self._enc, self._projection_origin)
        v = np.zeros(3)
        x = np.zeros(13 + 2 * len(self.airframe.servos))     # the plant's state: its array types
        x[6] = 1.0
        px4_wire.frames_from_plant(self._enc.out, self._enc._payload, 0, 1, 1, 4000, 4000, 0, True, x, v.copy(), 9.8,
                                   0.0, v.copy(), 1.2, self._projection_origin, self.sensors.inputs,
                                   *self.sensors.records())
        self.sensors.reset()
        self._enc.seq = 0
        if self.exchange_plant is not None:
            # a serving run on a socket pair: a frame after any HIL_SENSOR sent falls back, touching nothing
            ours, theirs = socket.socketpair()
            with ours, theirs:
                theirs.send(frame)
                why = self._serve_kernel(1, 0, self._exchange_records, self._socket_record(ours.fileno(), False))
            assert why == px4_exchange.RECEIVED_FOR_PYTHON and self._io[px4_exchange.X_RECEIVED] == len(frame)

    def _build_exchange(self, plant) -> None:
        """The compiled exchange for this plant's level (px4_exchange) and its records, built once;
        none without a plant or for the mechanical level (rotor speeds, which PX4 does not send)."""
        self.exchange_plant = None               # the plant ``exchange`` steps itself (mavlink_bridge.link)
        self.exchange_compiled_s = 0.0           # the thread's CPU time from PX4's bytes to the frames (sampled)
        self._serve_kernel = px4_exchange.SERVES.get(plant.fidelity) if plant is not None else None
        self._held = None                        # what a serving run left for the Python path (_serve_run)
        self.snapshots = None                    # the plant after each step of a serving run (keep_snapshots)
        if self._serve_kernel is None:
            return
        a = self.actuators
        if (plant.n_rotors, plant.n_servos) != (a.motor_channels.size, a.servo_channels.size):
            raise ValueError(f"{self.airframe.path}: the plant has {plant.n_rotors} rotors and {plant.n_servos} "
                             f"servos, the [px4] channels map {a.motor_channels.size} and {a.servo_channels.size}")
        self.exchange_plant = plant
        self._socket, self._socket_fd = None, -1
        self._throttle, self._servo = np.zeros(plant.n_rotors), np.zeros(plant.n_servos)
        self._exchanged_commands = ActuatorCommands(self._throttle, self._servo)
        self._io = np.zeros(px4_exchange.X_SIZE, np.int64)
        x = px4_exchange
        self.snapshots = PlantSnapshots(plant, max(1, round(SNAPSHOT_RING_S * 1e6 / self.step_us)), self.step_us,
                                        self._io[x.X_SNAPSHOTS:x.X_SNAPSHOTS + 1], self._io[x.X_WAKE:x.X_WAKE + 1])
        self._exchange_sensor_records = self.sensors.records()
        self._exchange_records = px4_exchange.ExchangeRecords(
            self._io,
            tuple(px4_exchange.Px4Wire(self._rx, self._rx_payload, self._rx_controls, self._enc.out,
                                       self._enc._payload, self._projection_origin, self.sensors.inputs)),
            tuple(px4_exchange.Actuators(a.motor_channels, a.servo_channels, a.servo_min, a.servo_max,
                                         self._throttle, self._servo)),
            tuple(px4_exchange.PlantOperands(*plant.kernel_operands(self._servo))),
            *self._exchange_sensor_records, self.snapshots.flat)
        px4_exchange.set_sensor_records(self._exchange_records, *self._exchange_sensor_records)   # compiled now
        self._io[[px4_exchange.X_DT_US, px4_exchange.X_SYSID, px4_exchange.X_COMPID]] = (
            self.step_us, self._enc.sysid, self._enc.compid)     # the link's constants

    # -- AutopilotLink -------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        """PX4's SAFETY_ARMED bit in its latest HIL_ACTUATOR_CONTROLS."""
        return self._armed

    @property
    def wants_real_time(self) -> bool:
        """Before lockstep engages, PX4's rcS runs on the wall clock: pace at real time (§2.5)."""
        return not self._lockstep

    def publish(self, truth: Truth) -> None:
        """One step's frames from a Truth (the reference path: SensorSuite.sample, the same sensor
        model as publish_plant's)."""
        if not self._connected:
            return
        if self.battery is not None:
            self.battery.publish(truth)
        t = self._px4_time(truth.time_us)
        sample = self.sensors.sample(truth)
        # The plant refuses a non-finite step (PlantDiverged); still, PX4 must never get a NaN:
        # one cheap test of what the step read and sends (the same as publish_plant's).
        if not self.sensors.last_finite():
            raise ValueError(_not_finite(truth))
        enc = self._enc
        end = enc.hil_sensor_into(0, t, sample)
        if sample.gps is not None:
            end = enc.hil_gps_into(end, self.utc_start_us + sample.gps.time_us - self._origin_us, gps_record(sample.gps))
        state_due = self._state_due(t)
        if state_due:
            end = enc.hil_state_quaternion_into(end, t, truth, self._projection_origin)
        self._sent(t, end, sample.gps is not None, state_due)

    def publish_plant(self, plant) -> None:
        """One step's frames straight from the plant's arrays (Plant.outputs) in one compiled call:
        sensors, HIL_SENSOR, HIL_GPS and HIL_STATE_QUATERNION when due (px4_wire.frames_from_plant);
        what publish(plant.truth()) sends, without a Truth (the daemon loop's path)."""
        if not self._connected:
            return
        o = plant.outputs
        self._publish_battery(plant)
        t = self._px4_time(plant.time_us)
        state_due = self._state_due(t)
        enc, sensors = self._enc, self.sensors
        params, state = sensors.records()
        r = px4_wire.frames_from_plant(enc.out, enc._payload, enc.seq, enc.sysid, enc.compid, plant.time_us, t,
                                       self.utc_start_us - self._origin_us, state_due, o.x, o.accel_ned, o.gravity,
                                       plant.home_altitude_m, o.wind_ned, o.diag[D_RHO], self._projection_origin,
                                       sensors.inputs, params, state)
        if r < 0:
            raise ValueError(_not_finite(plant.truth()))
        self._send_frames(t, r >> 16, r & 0xFFFF, state_due)

    def _publish_battery(self, plant) -> None:
        if self.battery is not None:
            n = plant.n_rotors
            self.battery.publish_battery(plant.time_us, *plant.outputs.prop[n:n + 4].tolist())

    def _send_frames(self, t: int, sensor_result: int, end: int, state_due: bool) -> None:
        """After frames_from_plant wrote a step's frames to enc.out[:end]: serve the sensor suite,
        number the frames, count and send them."""
        self.sensors.service(sensor_result)
        gps = bool(sensor_result & HAS_FIX)
        self._enc.seq = (self._enc.seq + 1 + gps + state_due) & 0xFF
        self._sent(t, end, gps, state_due)

    def _px4_time(self, plant_time_us: int) -> int:
        """PX4 time of a plant time: sim time since the session started, increasing (§1.8.1)."""
        if self._origin_us is None:
            self._origin_us = plant_time_us - self._first_px4_time_us
        t = plant_time_us - self._origin_us
        if t <= self._sent_time_us:
            raise ValueError(f"PX4 time must increase: {t} us after {self._sent_time_us} us")
        return t

    def _state_due(self, t: int) -> bool:
        return self._state_interval_us > 0 and t >= self._next_state_us

    def _sent(self, t: int, end: int, gps: bool, state: bool) -> None:
        """Count and send the step's frames enc.out[:end]."""
        stats = self.stats
        stats.sensor_messages += 1
        if gps:
            stats.gps_messages += 1
        if state:
            stats.state_messages += 1
            # on the sim clock's grid of the interval, so the states PX4 sees do not depend on the
            # (wall-clock) step at which its SET_MESSAGE_INTERVAL arrived: a stand-in is then bit-for-bit
            # reproducible (docs/campaign.md)
            self._next_state_us = (t // self._state_interval_us + 1) * self._state_interval_us
        self._sent_time_us = t
        if not self.transport.send(self._enc.out[:end]):
            self._end_session("PX4 closed the connection")

    def next_step(self) -> StepRequest | None:
        return self._step_or_exchange(None)

    def exchange(self, plant, max_steps: int = 1, until_us: int = 2 ** 62):
        """Lockstep exchanges (mavlink_bridge.link): in lockstep, a compiled serving run
        (px4_exchange.serve_<level>) waits for PX4's bytes, adopts its controls, steps ``plant`` (the
        one the link was built with), writes and sends the frames, and goes on for up to max_steps
        until the plant's time reaches until_us: the steps made. Anything it does not take (the
        first step, other messages, a split frame, a time-out, plant faults, PX4 gone) returns what
        next_step does, handled as next_step handles it. The daemon allows one step a call when it
        paces PX4 (sitl.daemon.run_loop). The thread's CPU time in the compiled step, read every
        CPU_SAMPLE_EVERY-th step and scaled, goes to ``exchange_compiled_s``."""
        if plant is not self.exchange_plant:
            return self._step_or_exchange(None, 1, until_us)
        return self._step_or_exchange(plant, 1 if self.battery is not None else max_steps, until_us)

    def keep_snapshots(self, keep: bool) -> None:
        """Whether serving runs copy the plant into ``self.snapshots`` after each step and go on past
        until_us's monitoring due times to a full ring (sitl.snapshots; the daemon loop sets it)."""
        self._io[px4_exchange.X_KEEP_SNAPSHOTS] = self.snapshots.capacity if keep else 0

    def _step_or_exchange(self, plant, max_steps: int = 1, until_us: int = 2 ** 62):
        try:
            return self._next_step(plant, max_steps, until_us)
        except (OSError, ValueError):
            if self._closed:          # closed from another thread while waiting (shutdown)
                return None
            raise

    def _next_step(self, plant=None, max_steps: int = 1, until_us: int = 2 ** 62):
        while not self._closed:
            if not self._connected:
                if not self.transport.accept(0.2):
                    continue
                self._connected = True
                self._new_session()
                self.stats.sessions += 1
                self.log(f"PX4 connected on {self.endpoint.split(' ')[0]}; plant reset on the ground")
                return StepRequest(self.actuators.idle(), self.step_us, reset=True)
            if plant is not None and self._held is None and self._prepare_exchange(plant):
                steps = self._serve_run(plant, max_steps, until_us)
                if steps:
                    return steps
            held, self._held = self._held or (0, 0.0), None
            received = self._receive_for_step(*held)
            if not received:
                continue
            reset, self._pending_reset = self._pending_reset, False
            return StepRequest(self._current_commands(), self.step_us, reset=reset)
        return None

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.transport.close()
            if self.battery is not None:
                self.battery.close()

    def refusals(self) -> dict[str, int]:
        """What was dropped, by reason (module docstring; mavlink_bridge.link)."""
        out = dict(self.stats.refused)
        if self.stats.malformed_frames:
            out["malformed_frame"] = self.stats.malformed_frames
        if getattr(self.transport, "foreign", 0):
            out["foreign_sender"] = self.transport.foreign
        return out

    def _refuse(self, reason: str, message: str) -> None:
        self.stats.refused[reason] = self.stats.refused.get(reason, 0) + 1
        self._warn(reason, f"refused {message} ({reason}; {sum(self.stats.refused.values())} refused so far)")

    # -- sessions ------------------------------------------------------------------------------
    def _new_session(self, keep_time: bool = False) -> None:
        """Fresh lockstep state; PX4 time restarts at one step unless a running PX4 already saw ours."""
        self._first_px4_time_us = self._sent_time_us + self.step_us if keep_time else self.step_us
        if not keep_time:
            self._sent_time_us = 0
        self._origin_us = None
        self._lockstep = False
        self._held = None
        self._controls = self.actuators.idle()
        self._controls_time_us = -1
        self._answered_time_us = -1
        self._armed = False
        self._state_interval_us = DEFAULT_STATE_INTERVAL_US
        self._next_state_us = 0
        self._last_rx_wall = time.monotonic()
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.sensors.reset()

    def _end_session(self, why: str) -> None:
        self._session_heartbeats = 0
        if self.udp:
            self.log(f"PX4 gone ({why}); plant reset, still sending to {self.endpoint.split(' ')[0]}")
            self._new_session()
            self._pending_reset = True
        else:
            self.log(f"PX4 gone ({why}); plant reset, waiting for the next PX4 on {self.endpoint.split(' ')[0]}")
            self.transport.drop()
            self._connected = False

    # -- receiving -----------------------------------------------------------------------------
    def _receive_for_step(self, received: int = 0, waited_s: float = 0.0) -> bool:
        """Read what PX4 sent; in lockstep wait (bounded) for the answer to our last HIL_SENSOR.
        False when the session ended. A serving run may have read the first bytes, self._rx[:received],
        or waited waited_s of the time-out already (_serve_run)."""
        must_wait = self._lockstep and self._sent_time_us > 0
        deadline = time.monotonic() + self.lockstep_timeout_s - waited_s if must_wait else 0.0
        while True:
            now = time.monotonic()
            remaining = deadline - now if must_wait else 0.0
            if not self.udp:
                self.transport.watch_server = now - self._last_rx_wall > SILENT_CLIENT_S
            if received:
                n, received = received, 0
            else:
                n = self.transport.recv_into(self._rx_view, max(remaining, 0.0) if must_wait else 0.0)
            if n is None:
                self._end_session("PX4 closed the connection")
                return False
            if n:
                self._last_rx_wall = time.monotonic()
                self._handle_bytes(self._rx[:n].tobytes())
                if not self._connected and not self.udp:
                    return False
            if not self.udp and self.transport.newcomer and not n:
                self.transport.newcomer = False
                self.stats.replaced_connections += 1
                self._end_session(f"silent for {time.monotonic() - self._last_rx_wall:.1f} s, "
                                  "a new connection takes over")
                return False
            if not must_wait or self._answered_time_us >= self._sent_time_us:
                break
            if remaining <= 0.0:
                self.stats.lockstep_timeouts += 1
                if self.stats.lockstep_timeouts in (1, 10, 100) or self.stats.lockstep_timeouts % 1000 == 0:
                    self.log(f"lockstep: no HIL_ACTUATOR_CONTROLS for t = {self._sent_time_us} us within "
                             f"{self.lockstep_timeout_s * 1e3:.0f} ms, stepping on the previous controls "
                             f"({self.stats.lockstep_timeouts} so far)")
                break
        if self.udp and self._lockstep and time.monotonic() - self._last_rx_wall > UDP_PEER_TIMEOUT_S:
            self._end_session(f"no message for {UDP_PEER_TIMEOUT_S:.0f} s")
            return True           # UDP keeps streaming; the reset is pending
        return True

    def _prepare_exchange(self, plant) -> bool:
        """Whether a serving run may take this step (lockstep engaged, no reset pending, no partial
        frame in pymavlink, no plant fault acting on the commands, PX4 time increasing), and then its
        scalars into self._io."""
        if not (self._lockstep and self._sent_time_us > 0 and self._origin_us is not None) or self._pending_reset \
                or self._parser.buf_len() or plant.faults_active:
            return False
        plant_us = plant.time_us + self.step_us
        t = plant_us - self._origin_us
        if t <= self._sent_time_us:
            return False                       # the Python path raises (_px4_time)
        x = px4_exchange
        self._io[:x.X_INPUTS] = (self._sent_time_us, self._answered_time_us, plant_us, t,
                                 self.utc_start_us - self._origin_us, self._state_due(t), self._enc.seq,
                                 self._next_state_us)
        self._io[x.X_STATE_INTERVAL_US] = self._state_interval_us
        fd = self.transport.conn.fileno()
        if fd != self._socket_fd:
            self._socket, self._socket_fd = self._socket_record(fd, self.udp), fd
        return True

    def _socket_record(self, fd: int, udp: bool) -> tuple:
        """px4_exchange.Px4Socket of a descriptor (UDP: with PX4's address as a struct sockaddr_in)."""
        if udp:
            host, port = self.transport._peer_address
            address = struct.pack("<H", socket.AF_INET) + struct.pack("!H", port) + socket.inet_aton(host)
        else:
            address = b""
        px4_address = np.zeros(px4_exchange.libc.SOCKADDR_IN_SIZE, np.uint8)
        px4_address[:len(address)] = np.frombuffer(address, np.uint8)
        wait_ms = max(1, min(px4_exchange.POLL_MS, math.ceil(self.lockstep_timeout_s * 1e3)))
        return tuple(px4_exchange.Px4Socket(fd, udp, wait_ms, np.zeros(2, np.int32), px4_address,
                                            np.zeros(px4_exchange.libc.SOCKADDR_IN_SIZE, np.uint8),
                                            np.zeros(1, np.uint32), np.zeros(2, np.int64)))

    def _serve_run(self, plant, max_steps: int, until_us: int) -> int:
        """One compiled serving run (px4_exchange.serve_<level>), then its steps and frames counted as
        the Python path counts them: the steps made. What stopped it early is taken care of (the rest
        of a frame sent, the sensor suite served) or held for the Python path: bytes it read, or the
        time it waited. On a refused step the controls are adopted and the plant raises as Plant.step
        does; on a non-finite reading, as publish_plant does."""
        x = px4_exchange
        sensor_records = self.sensors.records()
        if sensor_records is not self._exchange_sensor_records:      # the suite rebuilt them
            x.set_sensor_records(self._exchange_records, *sensor_records)
            self._exchange_sensor_records = sensor_records
        try:
            why = self._serve_kernel(max_steps, until_us, self._exchange_records, self._socket)
        except ValueError as e:                # the propulsion refused a sub-step: the state is half advanced
            io = self._io
            io[x.X_RUN_FRAMES] += io[x.X_FRAMES]
            io[x.X_RUN_NON_FINITE] += io[x.X_NON_FINITE]
            io[x.X_CONTROLS_US] = io[x.X_SENT_US]
            self._settle(io.tolist(), plant)
            plant.refuse_half_step(e, self._throttle, self._servo)     # raises PlantDiverged
        io = self._io.tolist()
        self._settle(io, plant)
        if why == x.SEND_INCOMPLETE:
            if not self.transport.send(self._enc.out[io[x.X_SENT_BYTES]:io[x.X_END]]):
                self._end_session("PX4 closed the connection")
        elif why == x.RECEIVED_FOR_PYTHON:
            self._held = (io[x.X_RECEIVED], 0.0)
        elif why in (x.NOTHING_RECEIVED, x.FOREIGN_DATAGRAM):
            if why == x.FOREIGN_DATAGRAM:
                self.transport.foreign += 1
            self._held = (0, io[x.X_WAITED_NS] * 1e-9)
        elif why == x.PLANT_REFUSED:
            plant.finish_step(io[x.X_STATUS], self.step_us, self._throttle, self._servo)    # raises
        elif why == x.NOT_FINITE:
            plant.finish_step(io[x.X_STATUS], self.step_us, self._throttle, self._servo)
            raise ValueError(_not_finite(plant.truth()))
        return io[x.X_RUN_STEPS]

    def _settle(self, io: list, plant) -> None:
        """What _handle_actuators, Plant.finish_step and _send_frames do, for a serving run's steps."""
        x, stats = px4_exchange, self.stats
        frames, steps = io[x.X_RUN_FRAMES], io[x.X_RUN_STEPS]
        self.transport.blocked_s += io[x.X_BLOCKED_NS] * 1e-9
        self.exchange_compiled_s += io[x.X_COMPUTE_NS] * 1e-9
        if frames:
            stats.actuator_messages += frames
            stats.messages_by_type["HIL_ACTUATOR_CONTROLS"] = \
                stats.messages_by_type.get("HIL_ACTUATOR_CONTROLS", 0) + frames
            if io[x.X_RUN_NON_FINITE]:
                self.actuators.non_finite += io[x.X_RUN_NON_FINITE]
                stats.non_finite_controls += io[x.X_RUN_NON_FINITE]
            self._controls = self._exchanged_commands
            self._armed = bool(io[x.X_MODE] & MODE_ARMED)
            self._answered_time_us = io[x.X_ANSWERED_US]
            self._controls_time_us = io[x.X_CONTROLS_US]
            self._last_rx_wall = time.monotonic()
        if not steps:
            return
        plant.finish_step(STEP_OK, steps * self.step_us, self._throttle, self._servo)
        stats.sensor_messages += steps
        stats.gps_messages += io[x.X_RUN_GPS]
        stats.state_messages += io[x.X_RUN_STATES]
        stats.exchanged_steps += steps
        self._sent_time_us, self._next_state_us, self._enc.seq = io[x.X_SENT_US], io[x.X_NEXT_STATE_US], io[x.X_SEQ]
        self.sensors.service(io[x.X_SENSOR_RESULT])
        self._publish_battery(plant)           # a link with a battery reporter serves one step a run

    def _fast_actuators(self, data: bytes) -> int:
        """Decode the whole, valid, unsigned MAVLink 2 HIL_ACTUATOR_CONTROLS frames at the start of
        data (after start-up PX4 sends nothing else) with the compiled decoder; return how many bytes
        they took. Anything else (other messages, a partial or corrupt frame) is left to pymavlink."""
        buf = np.frombuffer(bytearray(data), np.uint8)     # writable: the decoder's one signature (compile_codec)
        pos, n = 0, len(data)
        while pos < n:
            end, time_usec, mode, flags = px4_wire.decode_actuator_controls(buf, pos, n, self._rx_payload,
                                                                            self._rx_controls)
            if end == pos:
                break
            self.stats.messages_by_type["HIL_ACTUATOR_CONTROLS"] = \
                self.stats.messages_by_type.get("HIL_ACTUATOR_CONTROLS", 0) + 1
            self._handle_actuators(time_usec & 0xFFFF_FFFF_FFFF_FFFF, self._rx_controls, mode, flags)  # uint64
            pos = end
        return pos

    def _handle_bytes(self, data: bytes) -> None:
        if self._parser.buf_len() == 0:           # no partial frame pending in pymavlink
            data = data[self._fast_actuators(data):]
            if not data:
                return
        try:
            msgs = self._parser.parse_buffer(data) or []
        except mavlink.MAVError:
            self.stats.malformed_frames += 1
            msgs = []
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.stats.malformed_frames += 1
            elif kind == "HIL_ACTUATOR_CONTROLS":
                self._handle_actuators(m.time_usec, m.controls, m.mode, m.flags)
            elif kind == "HEARTBEAT":
                self.stats.heartbeats += 1
                self._session_heartbeats += 1
                if self.udp and self._session_heartbeats > 1:
                    # PX4 sends one HEARTBEAT when it starts (§1.7): a second one is a restarted PX4,
                    # which has already seen our time, so it must keep increasing.
                    self.log("PX4 restarted (new HEARTBEAT); plant reset")
                    self._new_session(keep_time=True)
                    self._session_heartbeats = 1
                    self._pending_reset = True
                    self.stats.sessions += 1
                elif self.udp:
                    self.stats.sessions += 1
                    self.log(f"PX4 answered on {self.endpoint.split(' ')[0]}")
            elif kind == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                if m.param1 == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                    interval = message_interval_us(m.param2, DEFAULT_STATE_INTERVAL_US)
                    if interval is None:
                        self._refuse("bad_interval", f"SET_MESSAGE_INTERVAL of HIL_STATE_QUATERNION to "
                                                     f"{m.param2!r} us, keeping {self._state_interval_us} us")
                    else:
                        self._state_interval_us = interval
                        self._next_state_us = 0
            else:
                self.stats.other_messages += 1
            self.stats.messages_by_type[kind] = self.stats.messages_by_type.get(kind, 0) + 1

    def _handle_actuators(self, time_usec: int, controls, mode: int, flags: int) -> None:
        self.stats.actuator_messages += 1
        if time_usec > self._sent_time_us:
            self._refuse("future_time", f"HIL_ACTUATOR_CONTROLS at t = {time_usec} us, after the newest "
                                        f"HIL_SENSOR we sent (t = {self._sent_time_us} us)")
            return
        if time_usec < self._answered_time_us:
            self._refuse("stale_time", f"HIL_ACTUATOR_CONTROLS at t = {time_usec} us, before the controls "
                                       f"already used (t = {self._answered_time_us} us)")
            return
        before = self.actuators.non_finite
        self._controls = self.actuators.decode(controls, mode)
        self.stats.non_finite_controls += self.actuators.non_finite - before
        self._armed = bool(mode & MODE_ARMED)
        self._answered_time_us = time_usec
        self._controls_time_us = self._sent_time_us
        if not self._lockstep:
            self._lockstep = True
            lock = "lockstep" if flags & FLAG_LOCKSTEP else "no lockstep flag (non-lockstep PX4 build)"
            self.log(f"PX4 sent its first HIL_ACTUATOR_CONTROLS at t = {time_usec} us ({lock})")

    def _current_commands(self) -> ActuatorCommands:
        if self._controls_time_us >= 0 and self._sent_time_us - self._controls_time_us > STALE_CONTROLS_US:
            self.stats.stale_control_stops += 1
            return self.actuators.idle()
        return self._controls
