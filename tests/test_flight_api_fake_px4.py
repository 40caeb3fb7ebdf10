"""The flight-test API's PX4 path in CI: `sitl run` as a subprocess, the fake PX4 as a subprocess with
PX4 v1.16's ground-station behaviour (mavlink_bridge/fake_px4_gcs.py), AutopilotClient over real
UDP, the truth from the daemon's monitoring link. The flight of tests/test_flight_real_autopilots.py,
smaller and at 4x real time; then the ground-station protocol details the client meets, message by
message."""
from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mavlink_bridge.autopilot_client import AutopilotClient  # noqa: E402
from mavlink_bridge.fake_px4_gcs import FakePx4Gcs, custom_mode  # noqa: E402
from sitl.flight_test import fly_standard_flight  # noqa: E402
from sitl.reference_controller import VehicleState  # noqa: E402
from sitl.sensors import Home, MapProjection  # noqa: E402

MAV = mavutil.mavlink
ALTITUDE_M, SIDE_M = 5.0, 6.0


def test_the_standard_flight_through_the_client_api_against_the_fake_px4(sim_daemon, fake_px4):
    """On an instance the fixtures reserve (TCP 4560+N, sysid 1+N, GCS link from 18570+N to 14540+N,
    monitoring 15600+N), so it runs beside other tests (CI also runs it with -n 2)."""
    with sim_daemon("quad_x", autopilot="px4", extra_args=["--speed", "4"]) as sim, fake_px4("quad_x") as px4:
        monitor = sim.monitor()
        ap = AutopilotClient(px4.gcs_url, timeout_s=30, log=lambda s: None)
        try:
            assert sim.instance == px4.instance
            assert ap.is_px4 and ap.system == 1 + px4.instance and ap.vehicle_type == MAV.MAV_TYPE_QUADROTOR
            rest = np.array(monitor.position())
            report = fly_standard_flight(ap, monitor, altitude_m=ALTITUDE_M, hold_s=2.0, side_m=SIDE_M,
                                         log=lambda s: None)
            time.sleep(0.5)
            samples = list(monitor.samples)
            in_hold = ap.in_mode("HOLD")
        finally:
            ap.close()
    log = "\n".join(px4.output)
    # the client's numbers, from the plant's truth (hold and path include the 0.15 m of the centre of
    # gravity above the ground at rest: the truth's origin is on the ground)
    assert report.hold_error_m < 0.5
    assert report.mission_path_error_m < 1.0
    assert report.estimate_path_error_m < 1.0
    assert report.landing_error_m < 0.5
    # MISSION_ITEM_REACHED for each waypoint, in order (PX4 repeats each for a while)
    assert list(dict.fromkeys(ap.reached)) == [0, 1, 2, 3]
    # the truth again, against where it rested: up to the take-off altitude, through every corner,
    # down on the ground again and still; PX4's texts in the fake's log
    pos = np.array([s.position_ned_m for s in samples]) - rest
    assert ALTITUDE_M - 0.2 < -pos[:, 2].min() < ALTITUDE_M + 0.5
    aloft = pos[-pos[:, 2] > ALTITUDE_M - 0.5]
    for corner in [(SIDE_M, 0.0), (SIDE_M, SIDE_M), (0.0, SIDE_M), (0.0, 0.0)]:
        assert np.min(np.linalg.norm(aloft - [*corner, -ALTITUDE_M], axis=1)) < 1.2, corner
    assert abs(pos[-1, 2]) < 0.05 and np.linalg.norm(samples[-1].velocity_ned_m_s) < 0.05
    assert not ap.armed and in_hold                 # PX4 goes back to Hold once it has disarmed
    for text in ("Armed by external command", "Takeoff detected", "Mission finished, loitering",
                 "Landing detected", "Disarmed by landing"):
        assert f"gcs: {text}" in log, log
        # and through the client, which PX4 only talks to because it sends a GCS heartbeat; tab stripped
        assert text in ap.statustext, ap.statustext


class _Link:
    """A FakePx4Gcs stepped by hand at 250 Hz with a vehicle at rest, and a raw ground station."""

    def __init__(self):
        self.gcs_conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        port = self.gcs_conn.port.getsockname()[1]
        self.gcs = FakePx4Gcs(port, MAV.MAV_TYPE_QUADROTOR, local_port=0, sysid=1)
        home = Home()
        self.gcs.set_origin(MapProjection(home.lat_deg, home.lon_deg), home.alt_m)
        self.state = VehicleState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
        self.t = 0.0
        self.ready = False
        self.received: list = []

    def run(self, seconds: float) -> list:
        """Step for this much sim time; return what the ground station received meanwhile."""
        out = []
        for _ in range(int(round(seconds / 0.004))):
            self.t += 0.004
            self.gcs.update(self.state, self.t, 0.004, self.ready)
            while (m := self.gcs_conn.recv_match(blocking=False)) is not None:
                out.append(m)
        time.sleep(0.02)
        while (m := self.gcs_conn.recv_match(blocking=False)) is not None:
            out.append(m)
        self.received += out
        return out

    def command(self, cmd: int, *params: float) -> list:
        p = list(params) + [0.0] * (7 - len(params))
        self.gcs_conn.mav.command_long_send(1, 1, cmd, 0, *p)
        time.sleep(0.02)
        return [m for m in self.run(0.02) if m.get_type() == "COMMAND_ACK" and m.command == cmd]

    def close(self):
        self.gcs.close()
        self.gcs_conn.close()


@pytest.fixture
def link():
    lk = _Link()
    try:
        yield lk
    finally:
        lk.close()


def _of(messages, kind):
    return [m for m in messages if m.get_type() == kind]


def test_the_fake_px4s_ground_station_protocol(link):
    """What PX4 v1.16 sent to AutopilotClient (compared with a PX4 v1.16.0 SITL build): heartbeat,
    refused arming, STATUSTEXT only to a GCS that sends heartbeats, the two ACKs of DO_SET_MODE,
    the ACKs of SET_MESSAGE_INTERVAL, the mission upload's MISSION_REQUEST then MISSION_REQUEST_INT."""
    first = link.run(1.1)
    hb = _of(first, "HEARTBEAT")[0]
    assert (hb.autopilot, hb.type, hb.get_srcSystem(), hb.get_srcComponent()) == (MAV.MAV_AUTOPILOT_PX4, 2, 1, 1)
    assert hb.base_mode == 1 | 4 | 8 | 16 and hb.custom_mode == custom_mode("HOLD") == 4 << 16 | 3 << 24
    assert hb.system_status == MAV.MAV_STATE_UNINIT
    assert not _of(first, "SYS_STATUS")[-1].onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK
    # arming before the pre-flight checks pass: refused; the text waits for a GCS heartbeat
    refused = link.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert [a.result for a in refused] == [MAV.MAV_RESULT_TEMPORARILY_REJECTED]
    assert not _of(link.run(1.0), "STATUSTEXT")
    link.gcs_conn.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    time.sleep(0.02)
    texts = _of(link.run(0.1), "STATUSTEXT")
    assert [(t.text, t.chunk_seq, t.severity) for t in texts] == [
        ("Arming denied: Resolve system health failures firs", 0, MAV.MAV_SEVERITY_CRITICAL),
        ("t\t", 1, MAV.MAV_SEVERITY_CRITICAL)]
    # SET_MESSAGE_INTERVAL: a stream of ours, one PX4 has but we do not send, one PX4 does not have
    assert [a.result for a in link.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 1e5)] == [MAV.MAV_RESULT_ACCEPTED]
    assert [a.result for a in link.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 147, 5e5)] == [MAV.MAV_RESULT_ACCEPTED]
    assert [a.result for a in link.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 193, 5e5)] == [MAV.MAV_RESULT_FAILED]
    # ready: STANDBY, the pre-arm bit (health only), home
    link.ready = True
    after = link.run(2.1)
    assert _of(after, "HEARTBEAT")[-1].system_status == MAV.MAV_STATE_STANDBY
    status = _of(after, "SYS_STATUS")[-1]
    assert status.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK
    assert not status.onboard_control_sensors_present & MAV.MAV_SYS_STATUS_PREARM_CHECK
    home = _of(after, "HOME_POSITION")[-1]
    assert (home.latitude, home.longitude, home.altitude) == (473977420, 85455940, 488000)
    position = _of(after, "GLOBAL_POSITION_INT")                  # at the 10 Hz asked for above
    assert 19 <= len(position) <= 23 and (position[-1].alt, position[-1].relative_alt) == (488000, 0)
    # DO_SET_MODE: ACCEPTED by the MAVLink receiver at once, then commander's answer
    acks = link.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4)
    assert [a.result for a in acks] == [MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_ACCEPTED]   # disarmed: any mode
    acks = link.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
    assert [a.result for a in acks] == [MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_ACCEPTED]
    # a command for another system: no answer at all
    link.gcs_conn.mav.command_long_send(2, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    time.sleep(0.02)
    assert not _of(link.run(0.1), "COMMAND_ACK")
    # mission upload: float mode first, int mode once the ground station answers with MISSION_ITEM_INT
    link.gcs_conn.mav.mission_count_send(1, 1, 2, MAV.MAV_MISSION_TYPE_MISSION)
    requests = []
    for _ in range(10):
        time.sleep(0.01)
        for m in link.run(0.01):
            kind = m.get_type()
            if kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
                requests.append((kind, m.seq))
                link.gcs_conn.mav.mission_item_int_send(
                    1, 1, m.seq, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 1.0, 0,
                    math.nan, 473977420 + 500 * m.seq, 85455940, 5.0, MAV.MAV_MISSION_TYPE_MISSION)
            elif kind == "MISSION_ACK":
                requests.append((kind, m.type))
        if requests and requests[-1][0] == "MISSION_ACK":
            break
    assert requests == [("MISSION_REQUEST", 0), ("MISSION_REQUEST_INT", 1), ("MISSION_ACK", MAV.MAV_MISSION_ACCEPTED)]
    current = _of(link.run(1.1), "MISSION_CURRENT")[-1]
    assert (current.seq, current.total) == (0, 2)
