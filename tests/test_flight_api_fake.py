"""The scripted flight-test API in CI: the daemon as a subprocess, the fake ArduCopter flying what the
ground-station client commands over real UDP, the truth read from the monitoring link, a wind set in
flight through it. The same flight as tests/test_flight_real_autopilots.py, smaller. The daemon and
the fake are processes of their own on an instance the fixtures reserve (CI also runs these with -n 2)."""
from __future__ import annotations

import pytest

from mavlink_bridge.autopilot_client import AutopilotClient
from sitl.flight_test import fly_standard_flight


@pytest.fixture
def flying_quad(sim_daemon, fake_arducopter):
    """Daemon (quad_x, ArduPilot link), the fake ArduCopter process serving GCS commands, and the
    client; on an instance of their own (sitl/instances.py), so they run beside other tests."""
    with sim_daemon("quad_x", autopilot="ardupilot") as sim, fake_arducopter("quad_x") as copter:
        ap = AutopilotClient(copter.gcs_url, timeout_s=30, log=lambda s: None)
        try:
            yield sim, ap
        finally:
            ap.close()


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
