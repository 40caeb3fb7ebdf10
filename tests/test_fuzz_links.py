"""Bounded byte-level fuzz of the daemon's three ports over real sockets on 127.0.0.1 (sitl/link_fuzz.py):
about 100,000 hostile packets in all, with a well-behaved autopilot flying between them. Every packet is
accounted for (sent = accepted + refused by reason), nothing crashes, no step follows from a hostile
packet, and the vehicle still climbs at full throttle afterwards. ``tools/fuzz_links.py`` runs 10^6 a port."""
from __future__ import annotations

import pytest

from sitl.link_fuzz import Daemon, fuzz_ardupilot, fuzz_monitor, fuzz_px4

PX4_PACKETS, MONITOR_PACKETS, ARDUPILOT_PACKETS = 25_000, 50_000, 25_000


def check(report, min_climb_m=None):
    print(report.line())
    assert report.crashes == 0 and report.wrong_states == 0, report.line()
    assert report.refused == report.expected_refused, (report.refused, report.expected_refused)
    assert report.adds_up, report.line()
    if min_climb_m is not None:
        assert report.climbed_m > min_climb_m, report.line()


@pytest.fixture(scope="module")
def px4_daemon():
    d = Daemon("px4", "quad_x")
    yield d
    d.close()


def test_px4_port_fuzz(px4_daemon):
    report = fuzz_px4(px4_daemon, PX4_PACKETS, seed=11)
    check(report, min_climb_m=2.0)
    assert report.total_sent >= PX4_PACKETS


def test_monitoring_port_fuzz_while_px4_is_connected(px4_daemon):
    report = fuzz_monitor(px4_daemon, MONITOR_PACKETS, seed=12)
    check(report)
    assert px4_daemon.monitoring.monitor._thread.is_alive()


def test_ardupilot_port_fuzz():
    d = Daemon("ardupilot", "tricopter")
    try:
        report = fuzz_ardupilot(d, ARDUPILOT_PACKETS, seed=13)
    finally:
        d.close()
    check(report, min_climb_m=2.0)
