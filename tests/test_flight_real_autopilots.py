"""The flight the users run: a real ArduCopter or PX4 SITL flies our plant (take off to 10 m, hold
20 s, a four-waypoint square, land), measured against the plant's truth.

Skipped unless SITL_ARDUCOPTER / SITL_PX4_BUILD name the autopilot builds (see sitl/pytest_plugin.py);
CI has neither, so these run on a developer's machine:
    SITL_ARDUCOPTER=$AP/build/sitl/bin/arducopter SITL_PX4_BUILD=$PX4/build/px4_sitl_default \\
        python3 -m pytest -q tests/test_flight_real_autopilots.py
"""
from __future__ import annotations

import pytest

from mavlink_bridge.autopilot_client import AutopilotClient
from sitl.flight_test import fly_standard_flight


def check(report):
    print({k: v for k, v in vars(report).items() if k != "statustext"})
    assert report.hold_error_m < 1.5
    assert report.mission_path_error_m < 4.0
    assert report.landing_error_m < 3.0


def fly(sim_daemon, start_autopilot, stack, airframe):
    with sim_daemon(airframe, autopilot=stack) as sim, start_autopilot(airframe) as autopilot:
        ap = AutopilotClient(autopilot.gcs_url)
        try:
            check(fly_standard_flight(ap, sim.monitor()))
        finally:
            ap.close()


@pytest.mark.parametrize("airframe", ["tricopter", "quad_x", "hexa_x"])
def test_arducopter_flies_the_standard_flight(sim_daemon, arducopter, airframe):
    fly(sim_daemon, arducopter, "ardupilot", airframe)


@pytest.mark.parametrize("airframe", ["quad_x", "hexa_x", "tricopter"])
def test_px4_flies_the_standard_flight(sim_daemon, px4, airframe):
    fly(sim_daemon, px4, "px4", airframe)
