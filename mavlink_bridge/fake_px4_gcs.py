"""The ground-station port of the fake PX4: enough of PX4 v1.16's MAVLink behaviour towards a ground
station for the scripted flight-test API (mavlink_bridge/autopilot_client.py, its PX4 path) to fly
the fake PX4 (mavlink_bridge/fake_px4.py) in CI. The PX4 counterpart of fake_copter_gcs.py.

What it does, as PX4 v1.16 does: read in its source (mavlink module, commander, navigator) and
compared with what a PX4 v1.16.0 SITL build sent to the same client flying `sitl run` (take-off,
hold, a four-waypoint mission, landing):

- The link (px4-rc.mavlink: ``mavlink start -x -u 18570+N``, remote 14550; px4-sitl-notes.md §1):
  a UDP socket bound to 127.0.0.1:<local port> that sends to 127.0.0.1:<gcs port> until a datagram
  arrives, and from then on to that datagram's source (MavlinkReceiver takes a localhost sender as
  its partner at once). No GCS heartbeat is needed to fly (NAV_DLL_ACT 0), but STATUSTEXT is only
  sent while one is fresh (2.5 s, Mavlink::is_gcs_connected): PX4 then sends the texts logged in
  the last 5 s, each ending in a tab (the event's part follows it) and cut in 50-character chunks.
- Streams on sim time: HEARTBEAT 1 Hz (type MAV_TYPE, autopilot PX4, base mode CUSTOM_MODE_ENABLED
  | SAFETY_ARMED | AUTO | GUIDED | STABILIZE in the auto modes = 29 / 157, custom mode main_mode <<
  16 | sub_mode << 24, system status UNINIT, STANDBY once the pre-flight checks pass, ACTIVE armed),
  SYS_STATUS 1 Hz (MAV_SYS_STATUS_PREARM_CHECK in the health field only, while arming is possible
  in the current mode), EXTENDED_SYS_STATE 1 Hz (ON_GROUND, TAKEOFF, IN_AIR, LANDING),
  GLOBAL_POSITION_INT 50 Hz (px4-rc.mavlink's rate on the SITL GCS link), HOME_POSITION 0.5 Hz once
  home is set; MISSION_CURRENT 1 Hz and on change (total UINT16_MAX without a mission, mission_state
  0); MISSION_ITEM_REACHED on change and ten more times at 1 Hz. MAV_CMD_SET_MESSAGE_INTERVAL sets
  those streams (-1 stops, 0 default) and is FAILED for ids PX4 has no stream for (ArduPilot's
  EKF_STATUS_REPORT) and for HEARTBEAT; ids of PX4 streams this fake lacks (BATTERY_STATUS,
  ATTITUDE, ...) are ACCEPTED as PX4 does, and nothing comes. MAV_CMD_REQUEST_MESSAGE sends one now.
- Commands (COMMAND_LONG and COMMAND_INT to our sysid, component 1 or 0; others are ignored without an
  ACK, MavlinkReceiver::evaluate_target_ok): COMPONENT_ARM_DISARM (TEMPORARILY_REJECTED and "Arming
  denied: Resolve system health failures first" until ready; "Armed by external command", home set
  at arming; disarming in the air needs 21196), DO_SET_MODE (acknowledged twice, as PX4 does:
  ACCEPTED by MavlinkReceiver at once, then commander's result; base mode 1, main, sub mode; any mode
  while disarmed, armed only what can run: Mission needs a valid mission, the manual modes and
  Offboard cannot without their inputs: "Switching to Mission is currently not available"),
  NAV_TAKEOFF (param 7 AMSL, NaN: MIS_TAKEOFF_ALT 2.5 m above where it is; Takeoff mode, Hold once
  there), DO_REPOSITION (flag bit 0 required: Hold at the point, param 7 AMSL, param 4 yaw in
  radians), NAV_LAND ("Landing at current position"), NAV_RETURN_TO_LAUNCH, MISSION_START; anything
  else UNSUPPORTED.
- The mission upload (MavlinkMissionManager): MISSION_COUNT -> MISSION_REQUEST for item 0 (PX4
  starts in float mode) -> after a MISSION_ITEM_INT, MISSION_REQUEST_INT for the rest -> MISSION_ACK
  ACCEPTED; requests repeated after 250 ms. NAV_WAYPOINTs in a global frame (relative altitude or
  AMSL), param 1 hold time, param 2 acceptance radius (NAV_ACC_RAD 2 m if 0), NAV_MC_ALT_RAD 0.8 m.
  Mission mode is refused for 0.1 s after the upload while "navigator" checks it (PX4 refused it
  to a DO_SET_MODE sent right after the ACK). Flown from the current item; Hold at the last one
  when finished ("Mission finished, loitering").
- Landing: descends at MPC_LAND_SPEED 0.7 m/s, "Landing detected" after 1 s still on the ground,
  "Disarmed by landing" COM_DISARM_LAND 2 s later, back to Hold; armed on the ground without a
  take-off it disarms after COM_DISARM_PRFLT 10 s ("Disarmed by auto preflight disarming").

Simplifications (a fake, not a PX4): positions and velocities are the ground truth the fake PX4 flies
on (HIL_STATE_QUATERNION), not an EKF; home is set when the pre-flight checks pass (PX4: as soon as
it has a global position) and at arming; the setpoint moves at 2 m/s horizontally (PX4's
MPC_XY_CRUISE is 5 m/s, more than the reference controller's 2.5 m/s limit), 1.5 m/s up
(MPC_TKO_SPEED), 0.7 m/s down; the heading is held (PX4 turns towards each waypoint); RTL returns at
the current altitude (PX4 climbs to RTL_RETURN_ALT 60 m first); no battery, no parameters, no EVENT
messages, no mission download, only NAV_WAYPOINT items. The fake PX4 steers its controller through
``update()``.
"""
from __future__ import annotations

import math
import os
import socket

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

# custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h); PX4's names (lib/modes/ui.hpp)
MODES = {"MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "TAKEOFF": (4, 2), "HOLD": (4, 3),
         "MISSION": (4, 4), "RTL": (4, 5), "LAND": (4, 6), "ACRO": (5, 0), "OFFBOARD": (6, 0),
         "STABILIZED": (7, 0)}
MODE_TITLES = {"MANUAL": "Manual", "ALTCTL": "Altitude", "POSCTL": "Position", "TAKEOFF": "Takeoff",
               "HOLD": "Hold", "MISSION": "Mission", "RTL": "Return", "LAND": "Land", "ACRO": "Acro",
               "OFFBOARD": "Offboard", "STABILIZED": "Stabilized"}
AUTO_MODES = {"TAKEOFF", "HOLD", "MISSION", "RTL", "LAND"}
NEEDS_INPUT = {"MANUAL", "ALTCTL", "POSCTL", "ACRO", "OFFBOARD", "STABILIZED"}   # no RC, no offboard here
PREVENTS_ARMING = {"LAND", "RTL"}                                                # mode_requirements.cpp
SUB_MODES = {sub: name for name, (main, sub) in MODES.items() if main == 4}

# message id -> default interval (s): PX4's MAVLINK_MODE_NORMAL (mavlink_main.cpp), GLOBAL_POSITION_INT
# at the 50 Hz that SITL's px4-rc.mavlink sets on the GCS link
STREAMS = {mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
           mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.02, mavlink.MAVLINK_MSG_ID_HOME_POSITION: 2.0}
# streams PX4 has but this fake does not send: SET_MESSAGE_INTERVAL is ACCEPTED as by PX4, nothing comes
OTHER_PX4_STREAMS = {24, 29, 30, 31, 32, 36, 65, 74, 83, 85, 87, 105, 141, 147, 230, 231, 241, 290, 291, 331}
HEARTBEAT_S = 1.0
GCS_TIMEOUT_S = 2.5              # telemetry_status HEARTBEAT_TIMEOUT_US: STATUSTEXT only to a live GCS
TEXT_STALE_S = 5.0               # the STATUSTEXT stream drops log messages older than this
TEXT_QUEUE = 8
MISSION_STATUS_S = 1.0           # MavlinkMissionManager's slow rate (MISSION_CURRENT, reached repeats)
REACHED_REPEATS = 10
MISSION_RETRY_S = 0.25           # MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
MISSION_CHECK_S = 0.1            # Mission mode refused this long after an upload (feasibility check)

MIS_TAKEOFF_ALT_M = 2.5
NAV_ACC_RAD_M = 2.0              # rc.mc_defaults
NAV_MC_ALT_RAD_M = 0.8
XY_SPEED_M_S = 2.0
CLIMB_M_S = 1.5                  # MPC_TKO_SPEED
DESCENT_M_S = 0.7                # MPC_LAND_SPEED
LAND_BELOW_M = 0.5               # the landing setpoint stops this far below the ground
TAKEOFF_DETECT_M = 0.2
LAND_DETECT_S = 1.0              # LNDMC_TRIG_TIME
COM_DISARM_LAND_S = 2.0
COM_DISARM_PRFLT_S = 10.0
FORCE_MAGIC = 21196

ACCEPTED, TEMPORARILY_REJECTED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED, UNSUPPORTED, FAILED = mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_UNSUPPORTED, mavlink.MAV_RESULT_FAILED
INFO, CRITICAL = mavlink.MAV_SEVERITY_INFO, mavlink.MAV_SEVERITY_CRITICAL
GLOBAL_FRAMES = {mavlink.MAV_FRAME_GLOBAL: False, mavlink.MAV_FRAME_GLOBAL_INT: False,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: True, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: True}


def custom_mode(name: str) -> int:
    main, sub = MODES[name]
    return main << 16 | sub << 24


def _yaw_of(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class FakePx4Gcs:
    """PX4's ground-station link and the commander/navigator behind it, for one fake PX4."""

    def __init__(self, gcs_port: int, vehicle_type: int, *, host: str = "127.0.0.1", local_port: int = 0,
                 sysid: int = 1, notify=None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, local_port))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.partner = (host, gcs_port)
        self.partner_known = False
        self.vehicle_type = vehicle_type
        self.sysid = sysid
        self.notify = notify
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.intervals = dict(STREAMS)
        self.next_send: dict[int, float] = {}
        self.next_heartbeat = 0.0
        self.statustext: list[str] = []  # everything "mavlink_log"ged, sent or not
        self.texts: list[tuple] = []     # (time, severity, text) not sent yet
        self.text_id = 0
        self.gcs_heartbeat_at = -math.inf
        # the origin of the fake's NED frame (MapProjection, AMSL of NED z = 0): set_origin()
        self.projection = None
        self.alt0_m = 0.0
        # vehicle state as commander and navigator see it
        self.t = 0.0
        self.state = None
        self.ready = False
        self.mode = "HOLD"               # PX4 boots in Hold (UserModeIntention)
        self.mode_after_disarm = "HOLD"
        self.armed = False
        self.armed_at = 0.0
        self.landed = True
        self.have_taken_off = False
        self.still_s = 0.0
        self.landed_at = 0.0
        self.ground_z = None
        self.home: tuple | None = None   # (NED position, lat, lon, alt AMSL)
        self.yaw_sp = 0.0
        self.setpoint: np.ndarray | None = None
        self.goal: np.ndarray | None = None
        self.takeoff_request: tuple | None = None   # (lat, lon, alt AMSL) of the last NAV_TAKEOFF
        self.rtl_landing = False
        # mission
        self.mission: list[dict] = []
        self.mission_valid_at = math.inf
        self.mission_seq = 0
        self.mission_finished = False
        self.hold_until: float | None = None
        self.reached = -1
        self.reached_repeats = 0
        self.next_mission_status = 0.0
        self.upload: dict | None = None  # transfer in progress
        self.int_mode = False

    # --- frames ------------------------------------------------------------------------------------
    def set_origin(self, projection, alt0_m: float) -> None:
        self.projection, self.alt0_m = projection, alt0_m

    def to_global(self, p) -> tuple[float, float, float]:
        lat, lon = self.projection.reproject(float(p[0]), float(p[1]))
        return lat, lon, self.alt0_m - float(p[2])

    def to_ned(self, lat: float, lon: float, alt_amsl: float) -> np.ndarray:
        n, e = self.projection.project(lat, lon)
        return np.array([n, e, self.alt0_m - alt_amsl])

    # --- one step ----------------------------------------------------------------------------------
    def update(self, state, t: float, dt: float, ready: bool):
        """Handle what arrived, run the flight logic, send what is due. ``state``: the fake's
        VehicleState (None before the first one); ``ready``: its pre-flight checks pass. Returns
        (position setpoint NED, yaw setpoint, integrate) for the controller, or None for motors off."""
        self.t = t
        if state is not None and self.projection is not None:
            self.state = state
            if self.ground_z is None:
                self.ground_z = float(state.position_ned_m[2])
            self.ready = bool(ready)                 # e.g. a sensor gone stale: no pre-arm bit
            if ready and self.home is None:
                self._set_home()
        self._receive()
        target = None
        if self.state is not None:
            if self.armed:
                self._land_detector(dt)
                self._auto_disarm()
            if self.armed:
                target = self._fly(dt)
        self._send_due()
        return target

    # --- link ----------------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.partner)
        except OSError:                 # nobody listening yet (ICMP port unreachable): PX4 keeps sending
            pass

    def _receive(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return
            except OSError:
                continue
            if not self.partner_known:
                self.partner, self.partner_known = addr, True
            for msg in self.parser.parse_buffer(data) or []:
                self._handle(msg)

    def _text(self, text: str, severity: int = INFO) -> None:
        """mavlink_log_info / _critical. PX4's texts end in a tab (what follows is the event's: none
        here), which STATUSTEXT carries; the STATUSTEXT stream sends only while a GCS heartbeat is
        fresh (Mavlink::is_gcs_connected), in 50-character chunks of one id."""
        self.statustext.append(text)
        self.texts = (self.texts + [(self.t, severity, text + "\t")])[-TEXT_QUEUE:]
        if self.notify is not None:
            self.notify(f"{self.t:7.2f} s  gcs: {text}")

    def _send_texts(self) -> None:
        if self.t > self.gcs_heartbeat_at + GCS_TIMEOUT_S:
            self.texts = [m for m in self.texts if self.t - m[0] < TEXT_STALE_S]
            return
        for t, severity, text in self.texts:
            if self.t - t >= TEXT_STALE_S:
                continue
            data = text.encode()
            for chunk, k in enumerate(range(0, len(data), 50)):
                self._send(mavlink.MAVLink_statustext_message(severity, data[k:k + 50], self.text_id & 0xFFFF, chunk))
            self.text_id += 1
        self.texts = []

    def _ack(self, msg, result: int) -> None:
        self._send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                       msg.get_srcComponent()))

    # --- telemetry -----------------------------------------------------------------------------------
    def _send_due(self) -> None:
        t = self.t
        if t >= self.next_heartbeat:
            self.next_heartbeat = t + HEARTBEAT_S
            self._heartbeat()
        if self.texts:
            self._send_texts()
        for msg_id, interval in self.intervals.items():
            if interval > 0 and t >= self.next_send.get(msg_id, 0.0):
                self.next_send[msg_id] = t + interval
                self._stream(msg_id)
        if t >= self.next_mission_status:
            self.next_mission_status = t + MISSION_STATUS_S
            self._mission_current()
            if self.mission:
                if self.reached >= 0 and self.reached_repeats < REACHED_REPEATS:
                    self.reached_repeats += 1
                    self._send(mavlink.MAVLink_mission_item_reached_message(self.reached))
        if self.upload is not None and t >= self.upload["retry_at"]:
            self._request_item()

    def _heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in AUTO_MODES:
            base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                     | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        elif self.mode != "OFFBOARD":
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if self.mode != "MANUAL":
                base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = (mavlink.MAV_STATE_ACTIVE if self.armed else
                  mavlink.MAV_STATE_STANDBY if self.ready else mavlink.MAV_STATE_UNINIT)
        self._send(mavlink.MAVLink_heartbeat_message(self.vehicle_type, mavlink.MAV_AUTOPILOT_PX4, base,
                                                     custom_mode(self.mode), status, 3))

    def _stream(self, msg_id: int) -> bool:
        """Send one message of a stream; False if there is nothing to send (no position, no home)."""
        st = self.state
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            health = mavlink.MAV_SYS_STATUS_PREARM_CHECK if self._can_arm() else 0
            self._send(mavlink.MAVLink_sys_status_message(0, 0, health, 0, 65535, -1, -1, 0, 0, 0, 0, 0, 0))
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                                  self._landed_state()))
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            if st is None or not self.ready:
                return False
            p, v = st.position_ned_m, st.velocity_ned_m_s
            lat, lon, alt = self.to_global(p)
            rel = alt - self.home[3] if self.home else 0.0
            hdg = int(round(math.degrees(_yaw_of(st.quaternion_wxyz)) * 100)) % 36000
            self._send(mavlink.MAVLink_global_position_int_message(
                int(self.t * 1e3) & 0xFFFFFFFF, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)),
                int(round(rel * 1e3)), int(round(v[0] * 100)), int(round(v[1] * 100)), int(round(v[2] * 100)), hdg))
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            if self.home is None:
                return False
            ned, lat, lon, alt = self.home
            q = [math.cos(self.yaw_sp / 2), 0.0, 0.0, math.sin(self.yaw_sp / 2)]
            self._send(mavlink.MAVLink_home_position_message(
                int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)), float(ned[0]), float(ned[1]),
                float(ned[2]), q, 0.0, 0.0, 0.0, int(self.t * 1e6)))
        else:
            return False
        return True

    def _landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "TAKEOFF":
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode == "LAND" or (self.mode == "RTL" and self.rtl_landing):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _mission_current(self) -> None:
        """PX4 v1.16 leaves mission_state and mission_mode 0; total UINT16_MAX without a mission."""
        self._send(mavlink.MAVLink_mission_current_message(self.mission_seq, len(self.mission) or 0xFFFF, 0, 0))

    # --- commands ------------------------------------------------------------------------------------
    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.get_srcSystem() == self.sysid:
                self.gcs_heartbeat_at = self.t
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system != self.sysid or msg.target_component not in (1, 0):
                return                      # "Ignore command": no ACK
            self._command(msg, kind == "COMMAND_INT")
        elif kind == "MISSION_COUNT":
            self._mission_count(msg)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._mission_item(msg, kind == "MISSION_ITEM_INT")
        elif kind == "MISSION_CLEAR_ALL" and msg.target_system == self.sysid:
            self._set_mission([])
            self._send(mavlink.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                           mavlink.MAV_MISSION_ACCEPTED, msg.mission_type))

    def _command(self, msg, is_int: bool) -> None:
        c = msg.command
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if is_int:                                   # MavlinkReceiver: x, y in 1e-7 degrees, z as is
            lat, lon = (math.nan, math.nan) if msg.x == msg.y == 0x7FFFFFFF else (msg.x * 1e-7, msg.y * 1e-7)
            p += [lat, lon, msg.z]
        else:
            p += [msg.param5, msg.param6, msg.param7]
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0] + 0.5)
            if msg_id in OTHER_PX4_STREAMS:
                self._ack(msg, ACCEPTED)
                return
            if msg_id not in self.intervals:
                self._ack(msg, FAILED)
                return
            us = p[1]
            self.intervals[msg_id] = 0.0 if us < 0 else STREAMS[msg_id] if us == 0 else us * 1e-6
            self.next_send[msg_id] = self.t
            self._ack(msg, ACCEPTED)
        elif c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(round(p[0]))
            self._ack(msg, ACCEPTED if msg_id in STREAMS and self._stream(msg_id) else DENIED)
        elif c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(msg, self._arm_command(p))
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            self._ack(msg, ACCEPTED)                 # MavlinkReceiver acknowledges it at once,
            self._ack(msg, self._set_mode_command(p))    # then commander with its own result
        elif c == mavlink.MAV_CMD_NAV_TAKEOFF:
            again = self.armed and self.mode == "TAKEOFF"
            self.takeoff_request = (p[4], p[5], p[6])     # navigator's takeoff triplet, read on activation
            if self._change_mode("TAKEOFF"):
                if again:
                    self._start_takeoff()
                self._ack(msg, ACCEPTED)
            else:
                self.takeoff_request = None
                self._reject_mode("TAKEOFF")
                self._ack(msg, TEMPORARILY_REJECTED)
        elif c == mavlink.MAV_CMD_DO_REPOSITION:
            flags = int(p[1]) if math.isfinite(p[1]) else 0
            if not flags & 1 or flags & ~1:
                self._ack(msg, UNSUPPORTED)
            elif self._change_mode("HOLD"):
                if self.armed:
                    self._reposition(p)
                self._ack(msg, ACCEPTED)
            else:
                self._ack(msg, TEMPORARILY_REJECTED)
        elif c == mavlink.MAV_CMD_NAV_LAND:
            if self._change_mode("LAND"):
                self._text("Landing at current position")
                self._ack(msg, ACCEPTED)
            else:
                self._ack(msg, TEMPORARILY_REJECTED)
        elif c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if self.home is not None and self._change_mode("RTL"):
                self._text("Returning to launch")
                self._ack(msg, ACCEPTED)
            else:
                self._reject_mode("RTL")
                self._ack(msg, TEMPORARILY_REJECTED)
        elif c == mavlink.MAV_CMD_MISSION_START:
            if not self._mission_valid():
                self._text("Mission start denied! No valid mission", CRITICAL)
                self._ack(msg, DENIED)
            elif self._change_mode("MISSION") and (self.armed or self._arm()):
                self._ack(msg, ACCEPTED)
            else:
                self._ack(msg, TEMPORARILY_REJECTED)
        else:
            self._ack(msg, UNSUPPORTED)

    def _arm_command(self, p) -> int:
        action = int(round(p[0])) if math.isfinite(p[0]) else -1
        forced = math.isfinite(p[1]) and int(round(p[1])) == FORCE_MAGIC
        if action == 1:
            return ACCEPTED if self.armed or self._arm() else TEMPORARILY_REJECTED
        if action == 0:
            if not self.armed:
                return ACCEPTED
            if not (self.landed or forced):
                self._text("Disarming denied: not landed", CRITICAL)
                return TEMPORARILY_REJECTED
            self._disarm("external command")
            return ACCEPTED
        self._text(f"Unsupported ARM_DISARM param: {p[0]:.3f}", CRITICAL)
        return UNSUPPORTED

    def _set_mode_command(self, p) -> int:
        base = int(p[0]) if math.isfinite(p[0]) else 0
        main = int(p[1]) if math.isfinite(p[1]) else 0
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return TEMPORARILY_REJECTED
        if main == 4:
            name = SUB_MODES.get(sub) if sub > 0 else "MISSION"
            if name is None:
                self._text("Unsupported auto mode", CRITICAL)
                return TEMPORARILY_REJECTED
        else:
            name = next((n for n, (m, _) in MODES.items() if m == main and m != 4), None)
            if name is None:
                return ACCEPTED                      # commander: no desired mode, nothing changed
        if name == "TAKEOFF" and name != self.mode:
            self.takeoff_request = None
        if not self._change_mode(name):
            self._reject_mode(name)
            return TEMPORARILY_REJECTED
        return ACCEPTED

    # --- commander -----------------------------------------------------------------------------------
    def _can_run(self, mode: str) -> bool:
        if mode in NEEDS_INPUT:
            return False
        if mode == "MISSION":
            return self._mission_valid()
        if mode == "RTL":
            return self.home is not None
        return self.ready

    def _can_arm(self) -> bool:
        return self.ready and self.mode not in PREVENTS_ARMING and self._can_run(self.mode)

    def _change_mode(self, mode: str) -> bool:
        """UserModeIntention::change: always while disarmed, armed only to a mode that can run."""
        if self.armed and not self._can_run(mode):
            return False
        if self.armed and mode != self.mode:
            self._enter(mode)
        self.mode = mode
        if mode not in PREVENTS_ARMING:
            self.mode_after_disarm = mode
        return True

    def _reject_mode(self, mode: str) -> None:
        self._text(f"Switching to {MODE_TITLES[mode]} is currently not available", CRITICAL)

    def _arm(self) -> bool:
        if not self._can_arm():
            self._text("Arming denied: Resolve system health failures first", CRITICAL)
            return False
        self.armed, self.armed_at = True, self.t
        self.have_taken_off = False
        st = self.state
        self.ground_z = float(st.position_ned_m[2])
        self.yaw_sp = _yaw_of(st.quaternion_wxyz)
        self.setpoint = None
        self._text("Armed by external command")
        self._set_home()
        self._enter(self.mode)
        return True

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.setpoint = self.goal = None
        self.rtl_landing = False
        self.mode = self.mode_after_disarm
        self._text(f"Disarmed by {reason}")

    def _set_home(self) -> None:
        p = self.state.position_ned_m.copy()
        self.home = (p,) + self.to_global(p)
        self.next_send[mavlink.MAVLINK_MSG_ID_HOME_POSITION] = self.t

    def _land_detector(self, dt: float) -> None:
        st = self.state
        height = self.ground_z - float(st.position_ned_m[2])
        if self.landed:
            if height > TAKEOFF_DETECT_M:
                self.landed, self.have_taken_off, self.still_s = False, True, 0.0
                self._text("Takeoff detected")
            return
        v = st.velocity_ned_m_s
        still = abs(v[2]) < 0.1 and math.hypot(v[0], v[1]) < 0.3 and height < 0.15
        self.still_s = self.still_s + dt if still else 0.0
        if self.still_s > LAND_DETECT_S:
            self.landed, self.landed_at = True, self.t
            self._text("Landing detected")

    def _auto_disarm(self) -> None:
        if self.have_taken_off:
            amid_mission = self.mode == "MISSION" and not self.mission_finished
            if self.landed and not amid_mission and self.t - self.landed_at >= COM_DISARM_LAND_S:
                self._disarm("landing")
        elif self.t - self.armed_at >= COM_DISARM_PRFLT_S:
            self._disarm("auto preflight disarming")

    # --- navigator -----------------------------------------------------------------------------------
    def _position(self) -> np.ndarray:
        return self.state.position_ned_m.astype(float).copy()

    def _enter(self, mode: str) -> None:
        """What the navigator does on activating a mode (armed)."""
        here = self.setpoint if self.setpoint is not None else self._position()
        if mode == "TAKEOFF":
            self._start_takeoff()
        elif mode == "HOLD":
            self.goal = None if self.landed else here.copy()
        elif mode == "LAND":
            self.goal = np.array([here[0], here[1], self.ground_z + LAND_BELOW_M])
        elif mode == "RTL":
            self.rtl_landing = False
        elif mode == "MISSION":
            if self.mission_finished:              # flown to the end before: start again
                self.mission_seq, self.mission_finished = 0, False
            self.hold_until = None
            self._text("Executing Mission")

    def _start_takeoff(self) -> None:
        """Takeoff::set_takeoff_position: param 7 AMSL, else MIS_TAKEOFF_ALT above where it is."""
        p = self._position()
        alt_now = self.alt0_m - p[2]
        lat, lon, alt = self.takeoff_request or (math.nan, math.nan, math.nan)
        if not math.isfinite(alt):
            alt = alt_now + MIS_TAKEOFF_ALT_M
            self._text(f"Using default takeoff altitude: {MIS_TAKEOFF_ALT_M:.1f} m")
        if alt < alt_now:
            alt = alt_now
            self._text("Already higher than takeoff altitude", CRITICAL)
        xy = self.to_ned(lat, lon, alt)[:2] if math.isfinite(lat) and math.isfinite(lon) else p[:2]
        self.goal = np.array([xy[0], xy[1], self.alt0_m - alt])
        self.takeoff_request = None

    def _reposition(self, p) -> None:
        here = self._position()
        lat, lon, alt = p[4], p[5], p[6]
        goal = self.setpoint.copy() if self.setpoint is not None else here
        if math.isfinite(lat) and math.isfinite(lon):
            goal = self.to_ned(lat, lon, self.alt0_m - here[2])
        if math.isfinite(alt):
            goal[2] = self.alt0_m - alt
        if math.isfinite(p[3]):
            self.yaw_sp = float(p[3])
        self.goal = goal

    def _fly(self, dt: float):
        st = self.state
        pos = st.position_ned_m
        if self.mode == "TAKEOFF" and self.goal is not None:
            acc = NAV_MC_ALT_RAD_M
            climb = self.ground_z - self.goal[2]
            if 0 < climb < acc:
                acc = climb / 2
            if pos[2] <= self.goal[2] + acc:         # mission_block: takeoff reached -> Hold (commander)
                self.mode = self.mode_after_disarm = "HOLD"
        elif self.mode == "MISSION":
            self._fly_mission(pos)
        elif self.mode == "RTL":
            self._fly_rtl(pos)
        if self.landed and (self.mode in ("HOLD", "LAND") or (self.mode == "RTL" and self.rtl_landing)
                            or self.goal is None):
            self.setpoint = None                     # idle on the ground
            return None
        if self.goal is None:
            self.goal = self._position()
        if self.setpoint is None:
            self.setpoint = self._position()
        step = self.goal - self.setpoint
        h = math.hypot(step[0], step[1])
        if h > XY_SPEED_M_S * dt:
            step[:2] *= XY_SPEED_M_S * dt / h
        step[2] = min(max(step[2], -CLIMB_M_S * dt), DESCENT_M_S * dt)
        self.setpoint = self.setpoint + step
        return self.setpoint.copy(), self.yaw_sp, self.ground_z - float(pos[2]) > 0.3

    def _fly_mission(self, pos) -> None:
        if not self.mission or self.mission_finished:
            return
        item = self.mission[self.mission_seq]
        self.goal = item["ned"].copy()
        if self.hold_until is None:
            d = self.goal - pos
            if math.hypot(d[0], d[1]) <= item["radius"] and abs(d[2]) <= NAV_MC_ALT_RAD_M:
                self.hold_until = self.t + item["hold_s"]
            return
        if self.t < self.hold_until:
            return
        self.hold_until = None
        self.reached, self.reached_repeats = self.mission_seq, 0
        self._send(mavlink.MAVLink_mission_item_reached_message(self.mission_seq))
        if self.mission_seq + 1 < len(self.mission):
            self.mission_seq += 1
        else:
            self.mission_finished = True
            self._text("Mission finished, loitering")
            self.mode = self.mode_after_disarm = "HOLD"
        self._mission_current()

    def _fly_rtl(self, pos) -> None:
        home = self.home[0]
        if not self.rtl_landing:
            alt_z = self.goal[2] if self.goal is not None else pos[2]
            self.goal = np.array([home[0], home[1], alt_z])
            if math.hypot(pos[0] - home[0], pos[1] - home[1]) < NAV_ACC_RAD_M / 2:
                self.rtl_landing = True
        if self.rtl_landing:
            self.goal = np.array([home[0], home[1], self.ground_z + LAND_BELOW_M])

    # --- mission upload ------------------------------------------------------------------------------
    def _mission_valid(self) -> bool:
        return bool(self.mission) and self.t >= self.mission_valid_at

    def _set_mission(self, items: list[dict]) -> None:
        self.mission = items
        self.mission_seq, self.mission_finished, self.hold_until = 0, False, None
        self.reached, self.reached_repeats = -1, REACHED_REPEATS
        self.mission_valid_at = self.t + MISSION_CHECK_S

    def _mission_count(self, msg) -> None:
        if msg.target_system != self.sysid or msg.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            if msg.target_system == self.sysid:
                self._send(mavlink.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                               mavlink.MAV_MISSION_UNSUPPORTED, msg.mission_type))
            return
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.count == 0:
            self._set_mission([])
            self._send(mavlink.MAVLink_mission_ack_message(*partner, mavlink.MAV_MISSION_ACCEPTED, msg.mission_type))
            return
        self.upload = {"partner": partner, "count": msg.count, "items": [], "retry_at": self.t}
        self._request_item()

    def _request_item(self) -> None:
        up = self.upload
        seq = len(up["items"])
        cls = mavlink.MAVLink_mission_request_int_message if self.int_mode else mavlink.MAVLink_mission_request_message
        self._send(cls(*up["partner"], seq, mavlink.MAV_MISSION_TYPE_MISSION))
        up["retry_at"] = self.t + MISSION_RETRY_S

    def _mission_item(self, msg, is_int: bool) -> None:
        up = self.upload
        self.int_mode = is_int
        if up is None or msg.target_system != self.sysid or msg.seq != len(up["items"]):
            return                                   # no transfer, or not the item asked for: ignored
        ack = None
        if msg.command != mavlink.MAV_CMD_NAV_WAYPOINT:
            ack = mavlink.MAV_MISSION_UNSUPPORTED
        elif msg.frame not in GLOBAL_FRAMES:
            ack = mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if ack is not None:
            self.upload = None
            self._send(mavlink.MAVLink_mission_ack_message(*up["partner"], ack, mavlink.MAV_MISSION_TYPE_MISSION))
            return
        lat, lon = (msg.x * 1e-7, msg.y * 1e-7) if is_int else (msg.x, msg.y)
        home_alt = self.home[3] if self.home else self.alt0_m
        alt = msg.z + home_alt if GLOBAL_FRAMES[msg.frame] else msg.z
        radius = msg.param2 if math.isfinite(msg.param2) and msg.param2 > 0 else NAV_ACC_RAD_M
        hold = msg.param1 if math.isfinite(msg.param1) and msg.param1 > 0 else 0.0
        up["items"].append({"ned": self.to_ned(lat, lon, alt), "radius": radius, "hold_s": hold})
        if len(up["items"]) < up["count"]:
            self._request_item()
            return
        self.upload = None
        self._set_mission(up["items"])
        self._send(mavlink.MAVLink_mission_ack_message(*up["partner"], mavlink.MAV_MISSION_ACCEPTED,
                                                       mavlink.MAV_MISSION_TYPE_MISSION))

    def close(self) -> None:
        self.sock.close()
