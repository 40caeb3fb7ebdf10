"""A ground-station client of a PX4 or ArduPilot autopilot, for scripted flight tests.

    ap = AutopilotClient("tcp:127.0.0.1:5760")          # ArduCopter SITL's SERIAL0
    ap = AutopilotClient("udpin:127.0.0.1:14550")       # PX4 SITL's GCS port
    ap.wait_ready(); ap.arm(); ap.takeoff(10); ap.goto_ned(20, 0, -10); ap.land()

It speaks plain MAVLink 2 (common dialect, pymavlink) and knows the few places where the two
stacks differ: mode numbers (ArduCopter custom modes; PX4 main/sub modes), what a take-off command's
altitude means (ArduPilot: relative, in GUIDED; PX4: AMSL), how to fly to a point (ArduPilot:
SET_POSITION_TARGET_LOCAL_NED in GUIDED; PX4: MAV_CMD_DO_REPOSITION) and the pre-arm signal
(SYS_STATUS MAV_SYS_STATUS_PREARM_CHECK healthy, px4-sitl-notes.md §4.11; ArduPilot also needs
"EKF3 IMU0 is using GPS", ardupilot-sitl-notes.md §6). Positions are NED metres from the home the
autopilot reports (HOME_POSITION), heights positive up where the name says ``altitude``.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

MAV = mavutil.mavlink
ARDUCOPTER_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
# PX4 custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h)
PX4_MODES = {"POSCTL": (3, 0), "OFFBOARD": (6, 0), "HOLD": (4, 3), "MISSION": (4, 4), "RTL": (4, 5),
             "LAND": (4, 6), "TAKEOFF": (4, 2)}
EARTH_RADIUS_M = 6371000.0
HEARTBEAT_INTERVAL_S = 0.2          # our GCS heartbeat (see _send_heartbeat_if_due)
CLIMB_WITHOUT_ACK_S = 15.0          # takeoff: how long a vehicle whose ACK was lost may take to start climbing
NO_ACK = -1                         # command(check=False) when no COMMAND_ACK came
PARAM_RESEND_S = 1.0                # set_param sends its PARAM_SET again after this long without an answer


class AutopilotError(RuntimeError):
    """The autopilot refused a command or did not get where it was asked in time."""


@dataclass
class Position:
    north_m: float
    east_m: float
    down_m: float
    time_s: float


def distance_to_path(point, path) -> float:
    """Shortest distance from a point to a polyline (metres, any Cartesian frame)."""
    best = math.inf
    for a, b in zip(path, path[1:]):
        ab = [bi - ai for ai, bi in zip(a, b)]
        ap = [pi - ai for ai, pi in zip(a, point)]
        length2 = sum(c * c for c in ab)
        t = 0.0 if length2 == 0 else max(0.0, min(1.0, sum(x * y for x, y in zip(ab, ap)) / length2))
        best = min(best, math.dist(point, [ai + t * c for ai, c in zip(a, ab)]))
    return best


class AutopilotClient:
    def __init__(self, url: str, source_system: int = 245, timeout_s: float = 60.0, log=print):
        self.log = log
        self.conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=190,
                                               autoreconnect=True)
        self._next_heartbeat = 0.0
        self._send_heartbeat_if_due()
        hb = self.conn.wait_heartbeat(timeout=timeout_s)
        if hb is None:
            raise AutopilotError(f"no HEARTBEAT from {url} within {timeout_s} s")
        self.system = self.conn.target_system
        self.component = self.conn.target_component or 1
        self.is_px4 = hb.autopilot == MAV.MAV_AUTOPILOT_PX4
        self.vehicle_type = hb.type
        self.home: tuple[float, float, float] | None = None     # lat deg, lon deg, alt m AMSL
        self.statustext: list[str] = []
        self.last: dict[str, object] = {}
        self.params: dict[str, float] = {}  # every PARAM_VALUE received: name -> value
        self.reached: list[int] = []        # MISSION_ITEM_REACHED seq, in order
        self.trace: list[Position] = []     # every position estimate received, for path errors
        for msg_id, rate_hz in ((MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10), (MAV.MAVLINK_MSG_ID_SYS_STATUS, 2),
                                (MAV.MAVLINK_MSG_ID_HOME_POSITION, 1), (MAV.MAVLINK_MSG_ID_BATTERY_STATUS, 2),
                                (MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2), (MAV.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2)):
            self.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz, check=False)

    # --- receiving -------------------------------------------------------------------------------
    def _send_heartbeat_if_due(self) -> None:
        """A ground station's HEARTBEAT: PX4 sends STATUSTEXT only to a link that heard one within
        2.5 s of *its* clock (telemetry_status HEARTBEAT_TIMEOUT_US; checked with PX4 v1.16), which
        in lockstep is sim time: every 0.2 s of wall time keeps that up to 12x real time."""
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_INTERVAL_S
            self.conn.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE)

    def _recv(self, timeout_s: float):
        """One message (or None), waiting no longer than until our next heartbeat."""
        self._send_heartbeat_if_due()
        return self.conn.recv_match(blocking=True, timeout=min(HEARTBEAT_INTERVAL_S, max(0.0, timeout_s)))

    def pump(self, timeout_s: float = 0.1):
        """Read everything waiting (at least one message or the timeout); keep the latest of each."""
        end = time.monotonic() + timeout_s
        while True:
            msg = self._recv(end - time.monotonic())
            if msg is None and time.monotonic() >= end:
                return
            if msg is not None:
                self._note(msg)
            if time.monotonic() >= end:
                return

    def _note(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if msg.get_srcSystem() != self.system:
            return
        if kind == "HEARTBEAT" and msg.autopilot == MAV.MAV_AUTOPILOT_INVALID:
            return                     # a gimbal, camera or other component: not the flight mode
        self.last[kind] = msg
        if kind == "STATUSTEXT":
            text = msg.text.rstrip()   # PX4 ends each text with a tab
            self.statustext.append(text)
            self.log(f"autopilot: {text}")
        elif kind == "HOME_POSITION":
            self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.append(msg.seq)
        elif kind == "PARAM_VALUE":
            self.params[msg.param_id] = msg.param_value
        elif kind == "GLOBAL_POSITION_INT" and self.home is not None:
            self.trace.append(self.position())

    def wait_for(self, what: str, predicate, timeout_s: float, poll_s: float = 0.2):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self.pump(poll_s)
            if predicate():
                return
        raise AutopilotError(f"timed out after {timeout_s:g} s waiting for {what}; "
                             f"last messages: {self.statustext[-5:]}")

    # --- commands --------------------------------------------------------------------------------
    def command(self, cmd: int, *params: float, check: bool = True, timeout_s: float = 5.0) -> int:
        """COMMAND_LONG; returns the ACK result (raises on refusal when check)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.system, self.component, cmd, 0, *p)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self._recv(0.2)
            if msg is None:
                continue
            self._note(msg)
            if msg.get_type() == "COMMAND_ACK" and msg.command == cmd:
                if check and msg.result not in (MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_IN_PROGRESS):
                    raise AutopilotError(f"command {cmd} refused with result {msg.result}; "
                                         f"last messages: {self.statustext[-5:]}")
                return msg.result
        if check:
            raise AutopilotError(f"no COMMAND_ACK for command {cmd}")
        return NO_ACK

    def set_param(self, name: str, value: float, timeout_s: float = 10.0) -> None:
        """PARAM_SET, sent again every PARAM_RESEND_S until a PARAM_VALUE of that parameter carries
        the value. At 20-100x real time the link can drop either message, and a PARAM_VALUE of
        another parameter can follow ours in the same read (self.params keeps each)."""
        def confirmed() -> bool:
            got = self.params.get(name)
            return got is not None and abs(got - value) < 1e-4 * max(1.0, abs(value))

        self.params.pop(name, None)
        end = time.monotonic() + timeout_s
        while not confirmed():
            now = time.monotonic()
            if now >= end:
                raise AutopilotError(f"timed out after {timeout_s:g} s waiting for PARAM_VALUE {name}; "
                                     f"last messages: {self.statustext[-5:]}")
            self.conn.param_set_send(name, value)
            resend = min(now + PARAM_RESEND_S, end)
            while not confirmed() and time.monotonic() < resend:
                self.pump(0.1)

    def _custom_mode(self, name: str) -> int:
        if self.is_px4:
            main, sub = PX4_MODES[name]
            return main << 16 | sub << 24
        return ARDUCOPTER_MODES[name]

    def in_mode(self, name: str) -> bool:
        hb = self.last.get("HEARTBEAT")
        return bool(hb) and hb.custom_mode == self._custom_mode(name)

    def set_mode(self, name: str, timeout_s: float = 10.0) -> None:
        """Ask for a mode until the heartbeat shows it (PX4 refuses MISSION for a moment after an
        upload while it checks the mission: "Switching to Mission is currently not available")."""
        end = time.monotonic() + timeout_s
        while not self.in_mode(name):
            if time.monotonic() > end:
                raise AutopilotError(f"mode {name} not entered; last messages: {self.statustext[-5:]}")
            if self.is_px4:
                main, sub = PX4_MODES[name]
                self.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, check=False)
            else:
                self.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_MODES[name],
                             check=False)
            self.pump(1.0)

    @property
    def armed(self) -> bool:
        hb = self.last.get("HEARTBEAT")
        return bool(hb and hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)

    def prearm_ok(self) -> bool:
        s = self.last.get("SYS_STATUS")
        bit = MAV.MAV_SYS_STATUS_PREARM_CHECK
        if not (s and s.onboard_control_sensors_health & bit and self.home is not None):
            return False
        if self.is_px4:
            return True
        # ArduPilot passes its pre-arm checks before its EKF has a position, and GUIDED then refuses
        # ("requires position"): wait for an absolute horizontal position estimate too
        ekf = self.last.get("EKF_STATUS_REPORT")
        return bool(ekf and ekf.flags & MAV.EKF_POS_HORIZ_ABS)

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        """Until the pre-arm checks pass, home is set and (ArduPilot) the EKF has a position."""
        if self.home is None:
            self.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HOME_POSITION, check=False)
        self.wait_for("pre-arm checks and home", self.prearm_ok, timeout_s)

    def arm(self, timeout_s: float = 60.0) -> None:
        """Arm, retrying while the autopilot still refuses (its estimator settling)."""
        end = time.monotonic() + timeout_s
        while True:
            result = self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, check=False)
            if result == MAV.MAV_RESULT_ACCEPTED:
                break
            if time.monotonic() > end:
                raise AutopilotError(f"arming refused (result {result}); last messages: {self.statustext[-5:]}")
            self.pump(2.0)
        self.wait_for("armed", lambda: self.armed, 10)

    # --- where it is -----------------------------------------------------------------------------
    def position(self) -> Position:
        """NED metres from home, from GLOBAL_POSITION_INT (the autopilot's estimate)."""
        g = self.last.get("GLOBAL_POSITION_INT")
        if g is None or self.home is None:
            raise AutopilotError("no position yet")
        lat0, lon0, alt0 = self.home
        north = math.radians(g.lat * 1e-7 - lat0) * EARTH_RADIUS_M
        east = math.radians(g.lon * 1e-7 - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        return Position(north, east, -(g.alt * 1e-3 - alt0), g.time_boot_ms * 1e-3)

    def ned_to_global(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self.home
        lat = lat0 + math.degrees(north / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return lat, lon, alt0 - down

    def wait_position(self, north: float, east: float, down: float, tolerance_m: float = 1.0,
                      timeout_s: float = 60.0) -> None:
        def there():
            try:
                p = self.position()
            except AutopilotError:
                return False
            return math.dist((p.north_m, p.east_m, p.down_m), (north, east, down)) < tolerance_m
        self.wait_for(f"position ({north:g}, {east:g}, {down:g}) within {tolerance_m:g} m", there, timeout_s)

    # --- flying ----------------------------------------------------------------------------------
    def takeoff(self, altitude_m: float, timeout_s: float = 60.0) -> None:
        """Arm first. ArduPilot: GUIDED + NAV_TAKEOFF (relative alt); PX4: NAV_TAKEOFF (AMSL). A
        refusal raises. An ACK that never came (at 20-100x real time PX4's ground-station link drops
        messages) does not, if the vehicle climbs within CLIMB_WITHOUT_ACK_S all the same: judged
        from the altitude before the command, as at 20x the climb is over before the ACK's wait."""
        start = self._altitude()
        if self.is_px4:
            result = self.command(MAV.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, math.nan, math.nan, math.nan,
                                  self.home[2] + altitude_m, check=False)
        else:
            self.set_mode("GUIDED")
            result = self.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m, check=False)
        if result == NO_ACK:
            self.wait_for("a climb after NAV_TAKEOFF, whose COMMAND_ACK never came",
                          lambda: self._altitude() > start + 0.3, CLIMB_WITHOUT_ACK_S)
        elif result not in (MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_IN_PROGRESS):
            raise AutopilotError(f"take-off refused with result {result}; last messages: {self.statustext[-5:]}")
        self.wait_for(f"take-off to {altitude_m:g} m", lambda: self._altitude() > altitude_m - 0.5, timeout_s)

    def _altitude(self) -> float:
        try:
            return -self.position().down_m
        except AutopilotError:
            return -math.inf

    def goto_ned(self, north: float, east: float, down: float, tolerance_m: float = 1.0,
                 timeout_s: float = 60.0) -> None:
        if self.is_px4:
            lat, lon, alt = self.ned_to_global(north, east, down)
            self.conn.mav.command_int_send(self.system, self.component, MAV.MAV_FRAME_GLOBAL,
                                           MAV.MAV_CMD_DO_REPOSITION, 0, 0, -1, MAV.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE,
                                           0, math.nan, int(lat * 1e7), int(lon * 1e7), alt)
        else:
            self.conn.mav.set_position_target_local_ned_send(
                0, self.system, self.component, MAV.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000,
                north, east, down, 0, 0, 0, 0, 0, 0, 0, 0)
        self.wait_position(north, east, down, tolerance_m, timeout_s)

    def upload_mission(self, waypoints_ned: list[tuple[float, float, float]]) -> None:
        """Mission of NAV_WAYPOINTs (global frame, relative altitude) with the mission protocol."""
        items = []
        for seq, (n, e, d) in enumerate([(0.0, 0.0, 0.0)] + list(waypoints_ned)):
            lat, lon, _ = self.ned_to_global(n, e, d)
            items.append(MAV.MAVLink_mission_item_int_message(
                self.system, self.component, seq, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV.MAV_CMD_NAV_WAYPOINT,
                0, 1, 0, 1.0, 0, math.nan, int(lat * 1e7), int(lon * 1e7), -d, MAV.MAV_MISSION_TYPE_MISSION))
        if self.is_px4:
            items = items[1:]        # PX4 has no home item at seq 0
            for i, it in enumerate(items):
                it.seq = i
        self.conn.mav.mission_count_send(self.system, self.component, len(items), MAV.MAV_MISSION_TYPE_MISSION)
        end = time.monotonic() + 30
        while time.monotonic() < end:
            self._send_heartbeat_if_due()
            msg = self.conn.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True,
                                       timeout=HEARTBEAT_INTERVAL_S)
            if msg is None:
                continue
            if msg.get_type() == "MISSION_ACK":
                if msg.type != MAV.MAV_MISSION_ACCEPTED:
                    raise AutopilotError(f"mission refused: MISSION_ACK type {msg.type}")
                return
            self.conn.mav.send(items[msg.seq])
        raise AutopilotError("mission upload timed out")

    def fly_mission(self, waypoints_ned, tolerance_m: float = 2.0, timeout_s: float = 300.0) -> float:
        """Upload, start (AUTO / MISSION), wait for MISSION_ITEM_REACHED of the last waypoint and for
        the vehicle to be there; returns the largest distance of the estimate from the commanded path
        (the polyline from where it started through every waypoint)."""
        start = self.position()
        self.upload_mission(waypoints_ned)
        last_seq = len(waypoints_ned) - 1 if self.is_px4 else len(waypoints_ned)
        self.reached.clear()
        first = len(self.trace)
        if self.is_px4:
            self.set_mode("MISSION")
        else:
            self.set_mode("AUTO")
            self.command(MAV.MAV_CMD_MISSION_START, 0, 0, check=False)
        self.wait_for(f"mission item {last_seq} reached", lambda: last_seq in self.reached, timeout_s)
        n, e, d = waypoints_ned[-1]
        self.wait_position(n, e, d, tolerance_m, 30)
        path = [(start.north_m, start.east_m, start.down_m)] + [tuple(w) for w in waypoints_ned]
        return max(distance_to_path((p.north_m, p.east_m, p.down_m), path) for p in self.trace[first:])

    def land(self, timeout_s: float = 120.0) -> None:
        """Land where it is and wait until it has disarmed on the ground."""
        if self.is_px4:
            self.command(MAV.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        else:
            self.set_mode("LAND")
        self.wait_for("landing and disarm", lambda: not self.armed, timeout_s)

    def return_to_launch(self, timeout_s: float = 180.0) -> None:
        if self.is_px4:
            self.command(MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        else:
            self.set_mode("RTL")
        self.wait_for("return and disarm", lambda: not self.armed, timeout_s)

    def battery(self) -> tuple[float, float]:
        """(voltage V, current A) as the autopilot sees them."""
        b = self.last.get("BATTERY_STATUS")
        if b is None:
            raise AutopilotError("no BATTERY_STATUS yet")
        cells = [v for v in b.voltages if v != 65535]
        return sum(cells) * 1e-3, b.current_battery * 1e-2

    def close(self) -> None:
        self.conn.close()
