"""The ground-station client (mavlink_bridge/autopilot_client.py) against autopilot stand-ins on a
real UDP socket on 127.0.0.1, with pymavlink's encoding: at 20-100x real time the autopilot's link
drops messages (a PARAM_SET, a COMMAND_ACK), and a PARAM_VALUE of another parameter can come right
after ours."""
from __future__ import annotations

import os
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
import pytest  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.autopilot_client import AutopilotClient  # noqa: E402


class LossyAutopilot(threading.Thread):
    """Sends HEARTBEATs to the client's port; ignores the first PARAM_SET (lost), answers the next
    with the parameter's PARAM_VALUE followed at once by another parameter's."""

    def __init__(self, client_port: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.client = ("127.0.0.1", client_port)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.param_sets: list[tuple[str, float]] = []
        self.done = threading.Event()

    def run(self) -> None:
        parser = mavlink.MAVLink(None)
        while not self.done.is_set():
            self.sock.sendto(self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                       mavlink.MAV_STATE_STANDBY).pack(self.mav), self.client)
            try:
                data = self.sock.recv(2048)
            except socket.timeout:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_LONG":           # the client's SET_MESSAGE_INTERVALs
                    self.sock.sendto(self.mav.command_ack_encode(m.command, mavlink.MAV_RESULT_ACCEPTED).pack(self.mav),
                                     self.client)
                if m.get_type() != "PARAM_SET":
                    continue
                self.param_sets.append((m.param_id, m.param_value))
                if len(self.param_sets) == 1:
                    continue                                  # lost on the way
                for name, value in ((m.param_id, m.param_value), ("MPC_XY_VEL_MAX", 12.0)):
                    self.sock.sendto(self.mav.param_value_encode(name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32,
                                                                 1000, 1).pack(self.mav), self.client)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_set_param_sends_again_until_its_own_param_value_comes_back():
    port = free_udp_port()
    autopilot = LossyAutopilot(port)
    autopilot.start()
    client = AutopilotClient(f"udpin:127.0.0.1:{port}", timeout_s=10, log=lambda s: None)
    try:
        client.set_param("COM_DISARM_PRFLT", -1.0, timeout_s=10.0)
        assert client.params["COM_DISARM_PRFLT"] == -1.0
        assert client.last["PARAM_VALUE"].param_id == "MPC_XY_VEL_MAX"   # the one the old check read
        assert autopilot.param_sets[:2] == [("COM_DISARM_PRFLT", -1.0)] * 2
    finally:
        autopilot.done.set()
        client.close()
        autopilot.join(5)


class FastClimber(threading.Thread):
    """A PX4 at 20x real time whose COMMAND_ACK of NAV_TAKEOFF is lost: on NAV_TAKEOFF it climbs
    at 20 m/s of wall time to 5 m and holds, streaming HOME_POSITION and GLOBAL_POSITION_INT."""
    HOME = (473977420, 85455940, 488000)

    def __init__(self, client_port: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.client = ("127.0.0.1", client_port)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.takeoff_at: float | None = None
        self.done = threading.Event()

    def altitude_m(self) -> float:
        return 0.0 if self.takeoff_at is None else min(5.0, 20.0 * (time.monotonic() - self.takeoff_at))

    def run(self) -> None:
        parser = mavlink.MAVLink(None)
        lat, lon, alt = self.HOME
        while not self.done.is_set():
            for m in (self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                                mavlink.MAV_STATE_ACTIVE),
                      self.mav.home_position_encode(lat, lon, alt, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
                      self.mav.global_position_int_encode(0, lat, lon, alt + int(self.altitude_m() * 1000),
                                                          int(self.altitude_m() * 1000), 0, 0, 0, 0)):
                self.sock.sendto(m.pack(self.mav), self.client)
            try:
                data = self.sock.recv(2048)
            except socket.timeout:
                continue
            for m in parser.parse_buffer(data) or []:
                if m.get_type() != "COMMAND_LONG":
                    continue
                if m.command == mavlink.MAV_CMD_NAV_TAKEOFF:
                    self.takeoff_at = self.takeoff_at or time.monotonic()     # its ACK is lost
                else:
                    self.sock.sendto(self.mav.command_ack_encode(m.command, mavlink.MAV_RESULT_ACCEPTED).pack(self.mav),
                                     self.client)


def test_takeoff_whose_ack_is_lost_counts_the_climb_from_before_the_command():
    """The climb is judged from the altitude before NAV_TAKEOFF: at 20x the vehicle is at its
    take-off altitude long before the client stops waiting for the ACK."""
    port = free_udp_port()
    autopilot = FastClimber(port)
    autopilot.start()
    client = AutopilotClient(f"udpin:127.0.0.1:{port}", timeout_s=10, log=lambda s: None)
    try:
        client.wait_for("home", lambda: client.home is not None, 10.0)
        client.takeoff(5.0, timeout_s=10.0)
        assert autopilot.takeoff_at is not None
        assert client.position().down_m == pytest.approx(-5.0, abs=0.01)
    finally:
        autopilot.done.set()
        client.close()
        autopilot.join(5)
