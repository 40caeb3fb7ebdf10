"""`sitl demo` beside another daemon (issue 13 items 9, 10): it checks its monitoring port before the
compile and takes a free one when the default 15600 is taken; a flight that fails ends in a summary
(exit 1), not a traceback."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mavlink_bridge.fake_px4 import Waypoint
from mavlink_bridge.monitor import default_port
from sitl.daemon import run_demo

# side by side (pytest -n 2 --dist loadgroup): the files that use the default ports run on one worker
pytestmark = pytest.mark.xdist_group("default_ports")

ROOT = Path(__file__).resolve().parent.parent


def _hold_udp(port: int) -> socket.socket | None:
    """Bind port on loopback if it is free (else someone else holds it already: as good)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return s
    except OSError:
        s.close()
        return None


def _demo(*args, env=None):
    return subprocess.run([sys.executable, "-m", "sitl.cli", "demo", "--airframe", "quad_x", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})


def test_the_demo_flies_beside_a_daemon_that_holds_the_default_monitoring_port():
    holder = _hold_udp(default_port(0))
    try:
        r = _demo("--fast", "--no-log")
    finally:
        if holder:
            holder.close()
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"monitoring port {default_port(0)} is taken" in r.stdout
    assert "demo quad_x: completed, " in r.stdout and "Traceback" not in r.stderr


def test_a_taken_monitoring_port_asked_for_fails_before_the_compile(tmp_path):
    """An empty numba cache: a compile would take a minute; the refusal comes first."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        r = _demo("--fast", "--no-log", "--monitor-port", str(port), env={"XDG_CACHE_HOME": str(tmp_path)})
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"monitoring port udp:127.0.0.1:{port} is taken" in r.stderr
    assert not any(tmp_path.rglob("*.nbi"))              # nothing was compiled


def test_a_waypoint_not_reached_ends_in_a_summary():
    underground = [Waypoint((0.0, 0.0, 5.0), 0.0, 1.0, "five metres underground")]
    summary = run_demo("quad_x", speed=None, mission=underground, log=lambda s: None,
                       fake_kw={"waypoint_timeout_s": 3.0})
    assert summary["completed"] is False and summary["waypoints_reached"] == 0
    assert "waypoint five metres underground not reached" in summary["failure"]
    assert summary["steps"] > 0 and summary["max_altitude_m"] < 0.5
