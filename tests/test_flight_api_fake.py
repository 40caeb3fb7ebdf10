"""The scripted flight-test API in CI: the daemon as a subprocess, the fake ArduCopter flying what the
ground-station client commands over real UDP, the truth read from the monitoring link, a wind set in
flight through it. The same flight as tests/test_flight_real_autopilots.py, smaller."""
from __future__ import annotations

import threading

import pytest

from mavlink_bridge.autopilot_client import AutopilotClient
from mavlink_bridge.fake_ardupilot import FakeArduPilot
from mavlink_bridge.fake_copter_gcs import FakeCopterGcs
from sitl.ardupilot_params import read_parm
from sitl.flight_test import PROJECT, SimDaemon, fly_standard_flight, free_instance



@pytest.fixture
def flying_quad(tmp_path):
    """Daemon (quad_x, ArduPilot link), fake ArduCopter serving GCS commands, and the client."""
    params = read_parm((PROJECT / "ardupilot_params" / "quad_x.parm").read_text())
    INSTANCE = free_instance("ardupilot")
    GCS_PORT = 14550 + 10 * INSTANCE
    with SimDaemon("quad_x", autopilot="ardupilot", instance=INSTANCE, log_dir=tmp_path) as sim:
        gcs = FakeCopterGcs(GCS_PORT, vehicle_type=2)
        copter = FakeArduPilot(params, ("127.0.0.1", 9002 + 10 * INSTANCE), frame_rate_hz=400)
        stop = threading.Event()
        server = threading.Thread(target=copter.serve, args=(gcs,), kwargs={"stop": stop}, daemon=True)
        server.start()
        ap = AutopilotClient(f"udpin:127.0.0.1:{GCS_PORT}", timeout_s=30, log=lambda s: None)
        try:
            yield sim, ap
        finally:
            stop.set()
            server.join(10)
            ap.close()
            gcs.close()
            copter.close()


def test_the_standard_flight_through_the_client_api(flying_quad):
    sim, ap = flying_quad
    report = fly_standard_flight(ap, sim.monitor(), altitude_m=5.0, hold_s=4.0, side_m=6.0, log=lambda s: None)
    assert report.hold_error_m < 0.5
    assert report.mission_path_error_m < 2.0
    assert report.landing_error_m < 1.0
    assert "Disarming motors" in report.statustext
    assert 10.0 < report.battery_v_plant < 16.9 and report.battery_mah_plant > 0


def test_wind_set_in_flight_pushes_the_hovering_quad_downwind(flying_quad):
    sim, ap = flying_quad
    monitor = sim.monitor()
    ap.wait_ready(60)
    ap.arm()
    ap.takeoff(5.0)
    ap.pump(2.0)
    calm = monitor.position()
    assert monitor.set_param("SIM_WIND_DIR", 0.0) == 0.0          # from the north
    assert monitor.set_param("SIM_WIND_SPD", 6.0) == 6.0
    assert monitor.set_param("SIM_WIND_SPD", 99.0) == 6.0         # out of range: refused, old value back
    ap.pump(3.0)
    windy = monitor.position()
    assert windy[0] < calm[0] - 0.05                                # blown south
    ap.land()
