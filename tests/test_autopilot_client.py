"""The ground-station client's PARAM_SET (mavlink_bridge/autopilot_client.py) against an autopilot
stand-in on a real UDP socket on 127.0.0.1, with pymavlink's encoding: at 20-100x real time the
autopilot's link drops messages, and a PARAM_VALUE of another parameter can come right after ours."""
from __future__ import annotations

import os
import socket
import threading

os.environ.setdefault("MAVLINK20", "1")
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
