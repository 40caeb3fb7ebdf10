"""A fake PX4 that speaks ``simulator_mavlink`` as PX4 v1.16 does, over a real socket.

Used by ``sitl demo`` and the tests in place of a PX4 build. What it does, in PX4's order
(autopilot-protocols.md §1.7-1.8, px4-sitl-notes.md §2):

- TCP: connects to the simulator as the client, retrying until it accepts, with TCP_NODELAY. UDP:
  binds the port, waits for the simulator's first datagram and from then on answers its source.
- Sends one HEARTBEAT (autopilot 12, type 0) and one COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL
  (HIL_STATE_QUATERNION, 5000 us), then nothing until its modules are "up": ``startup_us`` of sim
  time after the first HIL_SENSOR (55-95 ms in PX4).
- Then answers every HIL_SENSOR id 0 with one HIL_ACTUATOR_CONTROLS: time_usec = that sensor time,
  flags = 1 (lockstep), mode = 1 | 128 when armed; when disarmed the whole message is zero except
  mode = 1, as PX4 memsets it.
- Checks the sensor data as PX4 would: a group counts only with all its fields_updated bits; a sensor
  repeating the same value more than 100 times is STALE (px4-sitl-notes.md §3); it "arms" only after
  ``arm_after_us`` with accel, gyro, mag, baro and a 3D GPS fix seen (the pre-arm check, §4.11).
- Flies a mission with :class:`sitl.reference_controller.ReferenceController` on the ground truth it
  receives (HIL_STATE_QUATERNION, positions by PX4's MapProjection from the first lat/lon it saw,
  as PX4 builds its ground-truth local position, §1.6), lands, disarms, and disconnects.
- Or, with a ground-station port (``gcs``, ``--gcs-port``: mavlink_bridge/fake_px4_gcs.py), flies
  what a ground station commands there as PX4 v1.16 would (arm, take-off, Hold, reposition,
  missions, land), for the flight-test API in CI, until it is stopped or the simulator goes away.
"""
from __future__ import annotations

import argparse
import math
import os
import select
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

import numpy as np  # noqa: E402

from sitl.airframe import Airframe, load_airframe, resolve_airframe_path  # noqa: E402
from sitl.reference_controller import N_OUTPUTS, ReferenceController, VehicleState  # noqa: E402
from sitl.sensors import MapProjection  # noqa: E402

GROUPS = {"accel": 0x7, "gyro": 0x38, "mag": 0x1C0, "baro": 0x1A00}
STALE_REPEATS = 100


@dataclass(frozen=True)
class Waypoint:
    position_ned_m: tuple[float, float, float]     # relative to the take-off point
    yaw_rad: float
    hold_s: float
    label: str = ""


def hover_mission(altitude_m: float = 5.0, hold_s: float = 5.0) -> list[Waypoint]:
    return [Waypoint((0.0, 0.0, -altitude_m), 0.0, hold_s, "hover")]


def demo_mission(altitude_m: float = 5.0, side_m: float = 5.0) -> list[Waypoint]:
    """Take off, hover, yaw 90 degrees, fly a square (facing east), come back; landing follows."""
    a, s, east = -altitude_m, side_m, math.pi / 2
    return [Waypoint((0, 0, a), 0.0, 3.0, "hover"),
            Waypoint((0, 0, a), east, 3.0, "yaw 90 deg"),
            Waypoint((s, 0, a), east, 1.0, "square 1"),
            Waypoint((s, s, a), east, 1.0, "square 2"),
            Waypoint((0, s, a), east, 1.0, "square 3"),
            Waypoint((0, 0, a), east, 1.0, "square 4"),
            Waypoint((0, 0, a), 0.0, 2.0, "yaw back")]


def standard_mission(altitude_m: float = 10.0, hold_s: float = 20.0, side_m: float = 20.0) -> list[Waypoint]:
    """The standard flight of sitl/flight_test.py on sim time: take off, hold, a four-waypoint square
    (corners held for no time), back over the take-off point; landing follows."""
    a, s = -altitude_m, side_m
    return [Waypoint((0, 0, a), 0.0, hold_s, "hold"), Waypoint((s, 0, a), 0.0, 0.0, "square 1"),
            Waypoint((s, s, a), 0.0, 0.0, "square 2"), Waypoint((0, s, a), 0.0, 0.0, "square 3"),
            Waypoint((0, 0, a), 0.0, 0.0, "square 4")]


@dataclass
class HoldRecord:
    label: str
    setpoint_ned_m: tuple
    max_error_m: float = 0.0
    max_yaw_error_rad: float = 0.0
    reached_at_s: float = float("nan")


@dataclass
class FakeFlight:
    """What the fake PX4 saw and did."""

    sensors_received: int = 0
    groups_accepted: dict = field(default_factory=lambda: {k: 0 for k in GROUPS})
    stale: set = field(default_factory=set)
    gps_received: int = 0
    states_received: int = 0
    controls_sent: int = 0
    first_sensor_time_us: int = -1
    armed_at_s: float = float("nan")
    disarmed_at_s: float = float("nan")
    max_altitude_m: float = 0.0
    holds: list = field(default_factory=list)
    completed: bool = False
    landed: bool = False
    end_time_s: float = 0.0
    log: list = field(default_factory=list)


def _yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class FakePx4:
    """One PX4 "boot": connect, fly ``mission``, land, disarm, disconnect (``run``)."""

    def __init__(self, airframe: Airframe, mission: list[Waypoint], *, host: str = "127.0.0.1", port: int = 4560,
                 udp: bool = False, startup_us: int = 80_000, arm_after_us: int = 1_000_000,
                 reach_radius_m: float = 0.4, waypoint_timeout_s: float = 40.0, sysid: int = 1,
                 controller: ReferenceController | None = None, notify=None, gcs=None, stop=None):
        self.airframe = airframe
        self.mission = list(mission)
        self.host, self.port, self.udp = host, port, udp
        self.startup_us, self.arm_after_us = startup_us, arm_after_us
        self.reach_radius_m, self.waypoint_timeout_s = reach_radius_m, waypoint_timeout_s
        self.controller = controller or ReferenceController(airframe)
        self.notify = notify                 # called with each log line as it happens
        self.gcs = gcs                       # a FakePx4Gcs: fly what it commands instead of the mission
        self.stop = stop                     # a threading.Event (or anything with is_set) ending run()
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.flight = FakeFlight()
        self._last_values: dict[str, tuple] = {}
        self._repeats: dict[str, int] = {}
        self._projection: MapProjection | None = None
        self._alt0_m = 0.0
        self._state: VehicleState | None = None
        self._armed = False
        self._phase = "boot"
        self._wp = 0
        self._wp_started_s = 0.0
        self._hold_started_s: float | None = None
        self._landed_since_s: float | None = None
        self._last_time_us: int | None = None
        self._land_sp = np.zeros(3)
        self._done_at_s: float | None = None
        self.sock: socket.socket | None = None
        self._peer = None

    # -- transport -----------------------------------------------------------------------------
    def _connect(self, deadline: float) -> None:
        if self.udp:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((self.host, self.port))
            return
        while True:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                s.connect((self.host, self.port))
                self.sock = s
                return
            except OSError:
                s.close()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"fake PX4: nothing accepted on {self.host}:{self.port}")
                time.sleep(0.01)

    def _send(self, data: bytes) -> None:
        if self.udp:
            self.sock.sendto(data, self._peer)
        else:
            self.sock.sendall(data)

    def _greet(self) -> None:
        hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
        cmd = mavlink.MAVLink_command_long_message(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                   mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 5000, 0, 0, 0, 0, 0)
        self._send(hb.pack(self.mav) + cmd.pack(self.mav))

    def run(self, timeout_s: float = 120.0) -> FakeFlight:
        deadline = time.monotonic() + timeout_s
        self._connect(deadline)
        greeted = False
        try:
            if not self.udp:
                self._greet()
                greeted = True
            while self._done_at_s is None or self._sim_s() < self._done_at_s + 0.5:
                if self.stop is not None and self.stop.is_set():
                    break
                if time.monotonic() > deadline:
                    if self.gcs is not None:
                        break                  # served for as long as asked
                    raise TimeoutError(f"fake PX4: mission not finished in {timeout_s} s (phase {self._phase})")
                r, _, _ = select.select([self.sock], [], [], 0.5)
                if not r:
                    if self._done_at_s is not None:
                        break              # landed and the simulator went quiet
                    continue
                if self.udp:
                    data, self._peer = self.sock.recvfrom(65536)
                    if not greeted:
                        self._greet()
                        greeted = True
                else:
                    data = self.sock.recv(65536)
                    if not data:
                        raise ConnectionError("fake PX4: the simulator closed the connection")
                out = []
                for m in self.parser.parse_buffer(data) or []:
                    reply = self._handle(m)
                    if reply is not None:
                        out.append(reply)
                if out:
                    self._send(b"".join(out))
        finally:
            self.sock.close()
        self.flight.end_time_s = self._sim_s()
        return self.flight

    # -- PX4 behaviour -------------------------------------------------------------------------
    def _sim_s(self) -> float:
        if self._last_time_us is None:
            return 0.0
        return (self._last_time_us - self.flight.first_sensor_time_us) * 1e-6

    def _handle(self, m) -> bytes | None:
        kind = m.get_type()
        if kind == "HIL_STATE_QUATERNION":
            self._on_state(m)
        elif kind == "HIL_GPS":
            if m.fix_type >= 3 and m.eph < 300 and m.epv < 500 and m.satellites_visible >= 6:
                self.flight.gps_received += 1
        elif kind == "HIL_SENSOR" and m.id == 0:
            return self._on_sensor(m)
        return None

    def _check_group(self, name: str, values: tuple) -> None:
        self.flight.groups_accepted[name] += 1
        if self._last_values.get(name) == values:
            self._repeats[name] = self._repeats.get(name, 0) + 1
            if self._repeats[name] > STALE_REPEATS:
                self.flight.stale.add(name)
        else:
            self._repeats[name] = 0
        self._last_values[name] = values

    def _on_state(self, m) -> None:
        self.flight.states_received += 1
        if self._projection is None:
            self._projection = MapProjection(m.lat * 1e-7, m.lon * 1e-7)
            self._alt0_m = m.alt * 1e-3
            if self.gcs is not None:
                self.gcs.set_origin(self._projection, self._alt0_m)
        n, e = self._projection.project(m.lat * 1e-7, m.lon * 1e-7)
        d = -(m.alt * 1e-3 - self._alt0_m)
        self._state = VehicleState(np.array([n, e, d]), np.array([m.vx, m.vy, m.vz]) * 0.01,
                                   np.array(m.attitude_quaternion, float),
                                   np.array([m.rollspeed, m.pitchspeed, m.yawspeed]))
        self.flight.max_altitude_m = max(self.flight.max_altitude_m, -d)

    def _on_sensor(self, m) -> bytes | None:
        f = self.flight
        f.sensors_received += 1
        if f.first_sensor_time_us < 0:
            f.first_sensor_time_us = m.time_usec
        dt_s = 0.004 if self._last_time_us is None else max(m.time_usec - self._last_time_us, 1) * 1e-6
        self._last_time_us = m.time_usec
        fields = m.fields_updated
        for name, mask in GROUPS.items():
            if fields & mask == mask:
                vals = {"accel": (m.xacc, m.yacc, m.zacc), "gyro": (m.xgyro, m.ygyro, m.zgyro),
                        "mag": (m.xmag, m.ymag, m.zmag), "baro": (m.abs_pressure,)}[name]
                self._check_group(name, tuple(round(v, 6) for v in vals))
        if m.time_usec - f.first_sensor_time_us < self.startup_us:
            return None                             # modules not up yet: no actuator message
        controls = self._step(dt_s)
        f.controls_sent += 1
        if self._armed:
            return mavlink.MAVLink_hil_actuator_controls_message(
                m.time_usec, [float(c) for c in controls], mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED |
                mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1).pack(self.mav)
        return mavlink.MAVLink_hil_actuator_controls_message(
            m.time_usec, [0.0] * N_OUTPUTS, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 1).pack(self.mav)

    def _prearm_ok(self) -> bool:
        f = self.flight
        return (self._sim_s() * 1e6 >= self.arm_after_us and f.gps_received > 0 and self._state is not None
                and all(f.groups_accepted[k] > 0 for k in GROUPS) and not f.stale)

    def _note(self, text: str) -> None:
        line = f"{self._sim_s():7.2f} s  {text}"
        self.flight.log.append(line)
        if self.notify is not None:
            self.notify(line)

    def _step(self, dt_s: float) -> np.ndarray:
        if self.gcs is not None:
            return self._step_gcs(dt_s)
        f, t, st = self.flight, self._sim_s(), self._state
        if self._phase == "boot":
            if self._prearm_ok():
                self._armed, self._phase, f.armed_at_s = True, "mission", t
                self._wp_started_s = t
                self.controller.reset()
                self._note("armed")
            return np.zeros(N_OUTPUTS)
        if self._phase == "done":
            return np.zeros(N_OUTPUTS)
        if self._phase == "mission":
            wp = self.mission[self._wp]
            sp = np.array(wp.position_ned_m, float)
            err = float(np.linalg.norm(st.position_ned_m - sp))
            yaw_err = abs(_wrap(_yaw_of(st.quaternion_wxyz) - wp.yaw_rad))
            if self._hold_started_s is None:
                if err < self.reach_radius_m and yaw_err < math.radians(8) and np.linalg.norm(st.velocity_ned_m_s) < 0.5:
                    self._hold_started_s = t
                    f.holds.append(HoldRecord(wp.label, wp.position_ned_m, reached_at_s=t))
                    self._note(f"reached {wp.label} {wp.position_ned_m}")
                elif t - self._wp_started_s > self.waypoint_timeout_s:
                    raise TimeoutError(f"fake PX4: waypoint {wp.label} not reached in {self.waypoint_timeout_s} s "
                                       f"(position {st.position_ned_m}, error {err:.2f} m)")
            else:
                h = f.holds[-1]
                h.max_error_m = max(h.max_error_m, err)
                h.max_yaw_error_rad = max(h.max_yaw_error_rad, yaw_err)
                if t - self._hold_started_s >= wp.hold_s:
                    self._wp += 1
                    self._hold_started_s = None
                    self._wp_started_s = t
                    if self._wp == len(self.mission):
                        self._phase = "land"
                        self._land_sp = np.array([wp.position_ned_m[0], wp.position_ned_m[1], 0.0])
                        self._land_yaw = wp.yaw_rad
                        self._note("landing")
            return self.controller.update(st, sp, wp.yaw_rad, dt_s, integrate=-st.position_ned_m[2] > 0.3)
        # landing: descend at the controller's descent limit to 0.5 m below the take-off point
        sp = self._land_sp + np.array([0.0, 0.0, 0.5])
        still = abs(st.velocity_ned_m_s[2]) < 0.1 and -st.position_ned_m[2] < 0.15
        if still:
            self._landed_since_s = self._landed_since_s if self._landed_since_s is not None else t
            if t - self._landed_since_s > 1.0:
                self._armed, self._phase, f.disarmed_at_s = False, "done", t
                f.completed = True
                f.landed = True
                self._done_at_s = t
                self._note("landed, disarmed")
                return np.zeros(N_OUTPUTS)
        else:
            self._landed_since_s = None
        return self.controller.update(st, sp, self._land_yaw, dt_s, integrate=False)

    def _step_gcs(self, dt_s: float) -> np.ndarray:
        """One step of what the ground station commands: the GCS side decides, the controller flies."""
        f, t = self.flight, self._sim_s()
        target = self.gcs.update(self._state, t, dt_s, self._prearm_ok())
        if self.gcs.armed != self._armed:
            self._armed = self.gcs.armed
            if self._armed:
                f.armed_at_s = t
                self._note("armed")
            else:
                f.disarmed_at_s = t
                f.completed = f.landed = f.max_altitude_m > 0.5
                self._note("disarmed")
        if target is None:
            self.controller.reset()
            return np.zeros(N_OUTPUTS)
        setpoint, yaw, integrate = target
        return self.controller.update(self._state, setpoint, yaw, dt_s, integrate=integrate)


def echo_px4(port: int, throttle: float, host: str = "127.0.0.1") -> int:
    """The cheapest lockstep partner (for ``sitl bench``): answers every HIL_SENSOR (id 0) at once with
    the same armed controls and its time_usec, until the simulator closes the connection. It splits
    the stream into MAVLink 2 frames by their length bytes and packs its answer with ``struct``, so
    that its own work (and what it evicts from a shared CPU's caches) stays small beside the daemon's;
    whether our frames are valid MAVLink is the business of the tests, not of this partner.
    Returns the answers sent."""
    sock = socket.create_connection((host, port), timeout=30.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    cls = mavlink.MAVLink_hil_actuator_controls_message
    body = struct.Struct("<QQ16fB")
    controls = [float(throttle)] * N_OUTPUTS
    mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    extra = bytes((cls.crc_extra,))
    sent = seq = 0
    pending = b""
    with sock:
        while True:
            try:
                data = sock.recv(65536)
            except OSError:
                break
            if not data:
                break
            buf, pos, out = pending + data, 0, []
            while len(buf) - pos >= 12 and buf[pos] == 0xFD:
                end = pos + 12 + buf[pos + 1] + (13 if buf[pos + 2] & 1 else 0)
                if end > len(buf):
                    break
                if buf[pos + 7:pos + 10] == b"\x6b\0\0" and (buf[pos + 1] < 65 or buf[pos + 74] == 0):  # 107, id 0
                    payload = body.pack(int.from_bytes(buf[pos + 10:pos + 18], "little"), 1, *controls, mode)
                    payload = payload.rstrip(b"\0") or b"\0"
                    head = bytes((0xFD, len(payload), 0, 0, seq, 1, 1, cls.id, 0, 0))
                    out.append(head + payload + mavlink.x25crc(head[1:] + payload + extra).crc.to_bytes(2, "little"))
                    seq = (seq + 1) & 0xFF
                pos = end
            pending = buf[pos:] if len(buf) - pos < 65536 else b""
            if out:
                sent += len(out)
                try:
                    sock.sendall(b"".join(out))
                except OSError:
                    break
    return sent


def bare_echo(port: int, host: str = "127.0.0.1") -> int:
    """The socket floor's partner (``sitl bench``): answers every chunk it receives with one fixed,
    pre-packed HIL_ACTUATOR_CONTROLS frame, parsing nothing, until the connection closes."""
    sock = socket.create_connection((host, port), timeout=30.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    reply = mavlink.MAVLink_hil_actuator_controls_message(
        1, [0.5] * N_OUTPUTS, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1).pack(mavlink.MAVLink(None, 1, 1))
    sent = 0
    with sock:
        while True:
            try:
                if not sock.recv(65536):
                    break
                sock.sendall(reply)
            except OSError:
                break
            sent += 1
    return sent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mavlink_bridge.fake_px4",
                                description="a fake PX4 that flies a mission against the simulator")
    p.add_argument("--airframe", default="quad_x")
    p.add_argument("--instance", type=int, default=0,
                   help="PX4 instance N (px4 -i N): simulator port 4560+N (UDP 14560+N), sysid 1+N, GCS link "
                        "bound to 18570+N")
    p.add_argument("--port", type=int, default=None, help="simulator port (default from --instance)")
    p.add_argument("--udp", action="store_true")
    p.add_argument("--mission", choices=("hover", "demo", "standard"), default="hover")
    p.add_argument("--flight", default="10,20,20", metavar="ALT,HOLD,SIDE",
                   help="--mission standard: altitude m, hold s, side of the square m (default 10,20,20)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds of wall clock: for the mission (default 300), or to serve a GCS (default: no limit)")
    p.add_argument("--gcs-port", type=int, default=None, metavar="PORT",
                   help="be a ground-station link as PX4's: send to UDP 127.0.0.1:PORT (PX4: 14550), answer "
                        "whoever talks to it, and fly what it commands instead of --mission")
    p.add_argument("--gcs-local-port", type=int, default=None, metavar="PORT",
                   help="port the GCS link binds (default 18570+N as PX4; 0: any free port)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id of the GCS link (default 1+N as PX4)")
    p.add_argument("--echo", type=float, default=None, metavar="THROTTLE",
                   help="no mission: answer every HIL_SENSOR with this throttle on all outputs (benchmarks)")
    p.add_argument("--bare", action="store_true", help="no mission: answer every chunk with one fixed frame "
                   "(the socket floor of sitl bench)")
    a = p.parse_args(argv)
    port = a.port if a.port is not None else (14560 if a.udp else 4560) + a.instance
    if a.bare:
        print(f"answered {bare_echo(port)} chunks")
        return 0
    if a.echo is not None:
        print(f"answered {echo_px4(port, a.echo)} HIL_SENSOR messages")
        return 0
    airframe = load_airframe(resolve_airframe_path(a.airframe))
    if a.gcs_port is None:
        mission = {"hover": hover_mission, "demo": demo_mission,
                   "standard": lambda: standard_mission(*(float(v) for v in a.flight.split(",")))}[a.mission]()
        print(f"fake PX4 {airframe.name}: simulator on {'udp' if a.udp else 'tcp'}:127.0.0.1:{port}, "
              f"flying the {a.mission} mission", flush=True)
        try:
            flight = FakePx4(airframe, mission, port=port, udp=a.udp, sysid=1 + a.instance).run(
                300.0 if a.timeout is None else a.timeout)
        except (TimeoutError, ConnectionError) as e:
            print(f"fake PX4: {e}", flush=True)
            return 1
        for line in flight.log:
            print(line)
        print(f"completed={flight.completed} max_altitude_m={flight.max_altitude_m:.2f} "
              f"controls_sent={flight.controls_sent}")
        return 0 if flight.completed else 1
    return serve_gcs(airframe, a, port)


def serve_gcs(airframe: Airframe, a: argparse.Namespace, port: int) -> int:
    """``--gcs-port``: fly what a ground station commands until SIGTERM / SIGINT, the timeout, or the
    simulator closing the connection (exit code 0 for the first two)."""
    import threading

    from mavlink_bridge.fake_px4_gcs import FakePx4Gcs
    from sitl.px4_airframe import MAV_TYPES

    sysid = 1 + a.instance if a.sysid is None else a.sysid
    local = 18570 + a.instance if a.gcs_local_port is None else a.gcs_local_port

    def say(line: str) -> None:
        print(line, flush=True)

    gcs = FakePx4Gcs(a.gcs_port, MAV_TYPES.get(len(airframe.rotors), (2, ""))[0], local_port=local, sysid=sysid,
                     notify=say)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    fake = FakePx4(airframe, [], port=port, udp=a.udp, arm_after_us=2_000_000, sysid=sysid, notify=say, gcs=gcs,
                   stop=stop)
    host, bound = gcs.address
    say(f"fake PX4 {airframe.name}: simulator on {'udp' if a.udp else 'tcp'}:127.0.0.1:{port}, ground station "
        f"udp:{host}:{bound} -> 127.0.0.1:{a.gcs_port}, sysid {sysid}")
    try:
        flight = fake.run(1e9 if a.timeout is None else a.timeout)
    finally:
        gcs.close()
    say(f"served: flights completed={flight.completed} max_altitude_m={flight.max_altitude_m:.2f} "
        f"controls_sent={flight.controls_sent} sim_time_s={flight.end_time_s:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
