"""The ground-station port of the fake ArduCopter: enough of ArduCopter's MAVLink behaviour for the
scripted flight-test API (mavlink_bridge/autopilot_client.py) to fly it in CI.

What it does, as ArduCopter does (ardupilot-sitl-notes.md §5-6): sends to a ground station's UDP
port (``--serial0 udpclient:127.0.0.1:PORT``); HEARTBEAT (autopilot ARDUPILOTMEGA, the frame's
vehicle type, armed flag, custom mode = the copter mode number), SYS_STATUS with the pre-arm bit
once its "EKF" has settled, EKF_STATUS_REPORT, HOME_POSITION, GLOBAL_POSITION_INT, BATTERY_STATUS
(from the JSON reply's battery), STATUSTEXT; takes COMMAND_LONG (SET_MESSAGE_INTERVAL,
REQUEST_MESSAGE, DO_SET_MODE, COMPONENT_ARM_DISARM, NAV_TAKEOFF in GUIDED, MISSION_START),
SET_POSITION_TARGET_LOCAL_NED in GUIDED and the mission upload protocol, flies missions in AUTO
(MISSION_ITEM_REACHED per waypoint), lands in LAND and disarms on the ground. It steers the fake's
controller through ``target()``: the held horizontal point and height, or None when disarmed.
"""
from __future__ import annotations

import math
import os

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

MAV = mavutil.mavlink
MODES = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LAND": 9}
EARTH_RADIUS_M = 6371000.0
HOME = (-35.363261, 149.165230, 584.0)
READY_AFTER_S = 3.0              # sim seconds before the "EKF" has a position and pre-arm passes
WP_SPEED_M_S = 5.0               # WPNAV_SPEED 500 cm/s
WP_RADIUS_M = 1.0
TELEMETRY_HZ = 10.0


class FakeCopterGcs:
    def __init__(self, gcs_port: int, vehicle_type: int, host: str = "127.0.0.1"):
        self.conn = mavutil.mavlink_connection(f"udpout:{host}:{gcs_port}", source_system=1, source_component=1)
        self.vehicle_type = vehicle_type
        self.mode = MODES["STABILIZE"]
        self.armed = False
        self.goal = None                  # NED point the vehicle is flying to
        self.setpoint = None              # NED point the controller holds, moved towards goal at WP speed
        self.mission: list[tuple[float, float, float]] = []
        self.mission_pending = 0
        self.mission_seq = 0
        self.origin = np.zeros(3)         # take-off point (NED of the plant)
        self.next_telemetry_s = 0.0
        self.landed_s = 0.0

    # --- position <-> global ---------------------------------------------------------------------
    @staticmethod
    def to_global(p) -> tuple[int, int, int]:
        lat = HOME[0] + math.degrees(p[0] / EARTH_RADIUS_M)
        lon = HOME[1] + math.degrees(p[1] / (EARTH_RADIUS_M * math.cos(math.radians(HOME[0]))))
        return int(lat * 1e7), int(lon * 1e7), int((HOME[2] - p[2]) * 1e3)

    @staticmethod
    def to_ned(lat_e7: int, lon_e7: int, rel_alt_m: float) -> np.ndarray:
        north = math.radians(lat_e7 * 1e-7 - HOME[0]) * EARTH_RADIUS_M
        east = math.radians(lon_e7 * 1e-7 - HOME[1]) * EARTH_RADIUS_M * math.cos(math.radians(HOME[0]))
        return np.array([north, east, -rel_alt_m])

    # --- one loop ----------------------------------------------------------------------------------
    def update(self, fields: dict, t: float, dt: float):
        """Handle what arrived, move the setpoint, send telemetry; returns the controller target
        (horizontal point, height NED) or None while disarmed."""
        pos = np.asarray(fields["position"], float)
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            self._handle(msg, pos, t)
        if self.armed:
            self._fly(pos, fields, t, dt)
        if t >= self.next_telemetry_s:
            self.next_telemetry_s = t + 1.0 / TELEMETRY_HZ
            self._telemetry(pos, fields, t)
        if not self.armed or self.setpoint is None:
            return None
        return self.setpoint[:2].copy(), float(self.setpoint[2])

    def _ack(self, cmd: int, result: int = MAV.MAV_RESULT_ACCEPTED) -> None:
        self.conn.mav.command_ack_send(cmd, result)

    def _text(self, text: str) -> None:
        self.conn.mav.statustext_send(MAV.MAV_SEVERITY_INFO, text.encode())

    def _handle(self, msg, pos, t) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            c = msg.command
            if c == MAV.MAV_CMD_DO_SET_MODE:
                self.mode = int(msg.param2)
                if self.mode == MODES["AUTO"] and self.mission:
                    self.mission_seq = 1
                self._ack(c)
            elif c == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
                if msg.param1 == 1 and t < READY_AFTER_S:
                    self._text("Arm: Need Position Estimate")
                    self._ack(c, MAV.MAV_RESULT_FAILED)
                else:
                    self.armed = msg.param1 == 1
                    if self.armed:
                        self.origin = pos.copy()
                        self.setpoint = None
                        self._text("Arming motors")
                    self._ack(c)
            elif c == MAV.MAV_CMD_NAV_TAKEOFF:
                if self.armed and self.mode == MODES["GUIDED"]:
                    self.setpoint = pos.copy()
                    self.goal = np.array([pos[0], pos[1], self.origin[2] - msg.param7])
                    self._ack(c)
                else:
                    self._ack(c, MAV.MAV_RESULT_FAILED)
            elif c == MAV.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) == MAV.MAVLINK_MSG_ID_HOME_POSITION:
                self._home()
                self._ack(c)
            else:
                self._ack(c)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and self.mode == MODES["GUIDED"]:
            self.goal = np.array([msg.x, msg.y, msg.z])
        elif kind == "MISSION_COUNT":
            self.mission, self.mission_pending = [], msg.count
            self.conn.mav.mission_request_int_send(255, 0, 0, MAV.MAV_MISSION_TYPE_MISSION)
        elif kind == "MISSION_ITEM_INT":
            self.mission.append(tuple(self.to_ned(msg.x, msg.y, msg.z)))
            if len(self.mission) < self.mission_pending:
                self.conn.mav.mission_request_int_send(255, 0, len(self.mission), MAV.MAV_MISSION_TYPE_MISSION)
            else:
                self.conn.mav.mission_ack_send(255, 0, MAV.MAV_MISSION_ACCEPTED, MAV.MAV_MISSION_TYPE_MISSION)
                self._text("Flight plan received")

    def _fly(self, pos, fields, t, dt) -> None:
        if self.mode == MODES["AUTO"] and 0 < self.mission_seq < len(self.mission):
            self.goal = np.array(self.mission[self.mission_seq])
            if np.linalg.norm(pos - self.goal) < WP_RADIUS_M:
                self.conn.mav.mission_item_reached_send(self.mission_seq)
                self._text(f"Reached command #{self.mission_seq}")
                self.mission_seq += 1
        elif self.mode == MODES["LAND"]:
            self.goal = np.array([pos[0], pos[1], self.origin[2] + 1.0])     # below the ground: touch down
            landed = abs(fields["velocity"][2]) < 0.1 and pos[2] > self.origin[2] - 0.1
            self.landed_s = self.landed_s + dt if landed else 0.0
            if self.landed_s > 1.0:
                self.armed, self.setpoint = False, None
                self._text("Disarming motors")
                return
        if self.goal is None:
            return
        if self.setpoint is None:
            self.setpoint = pos.copy()
        step = self.goal - self.setpoint
        dist = np.linalg.norm(step)
        speed = 1.0 if self.mode == MODES["LAND"] else WP_SPEED_M_S
        self.setpoint = self.goal.copy() if dist <= speed * dt else self.setpoint + step / dist * speed * dt

    def _home(self) -> None:
        lat, lon, alt = self.to_global(self.origin)
        self.conn.mav.home_position_send(lat, lon, alt, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)

    def _telemetry(self, pos, fields, t) -> None:
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.conn.mav.heartbeat_send(self.vehicle_type, MAV.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
                                     MAV.MAV_STATE_ACTIVE if self.armed else MAV.MAV_STATE_STANDBY)
        ready = t >= READY_AFTER_S
        prearm = MAV.MAV_SYS_STATUS_PREARM_CHECK
        self.conn.mav.sys_status_send(prearm, prearm, prearm if ready else 0, 0, 0, -1, -1, 0, 0, 0, 0, 0, 0)
        self.conn.mav.ekf_status_report_send(MAV.EKF_POS_HORIZ_ABS if ready else 0, 0, 0, 0, 0, 0)
        if ready:
            self._home()
        lat, lon, alt = self.to_global(pos)
        vel = fields["velocity"]
        self.conn.mav.global_position_int_send(int(t * 1e3), lat, lon, alt, int((self.origin[2] - pos[2]) * 1e3),
                                               int(vel[0] * 100), int(vel[1] * 100), int(vel[2] * 100), 0)
        battery = fields.get("battery.voltage")
        if battery is not None:
            cells = [min(int(battery * 1e3), 65534)] + [65535] * 9
            self.conn.mav.battery_status_send(0, 0, 0, 32767, cells, int(fields.get("battery.current", 0) * 100),
                                              -1, -1, -1)

    def close(self) -> None:
        self.conn.close()
