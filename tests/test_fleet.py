"""`sitl run --count K` starts K vehicles whose ports and sysids do not clash (real subprocesses)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from sitl.fleet import child_argv
from sitl.flight_test import PROJECT


def test_child_arguments_replace_count_and_instance():
    argv = ["--airframe", "quad_x", "--count", "3", "--instance=4", "--fast"]
    assert child_argv(argv, 6) == ["--airframe", "quad_x", "--fast", "--instance", "6"]


def test_two_vehicles_from_one_command_listen_on_their_own_ports(tmp_path, sitl_instances):
    n = sitl_instances.free("ardupilot", count=2)
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(PROJECT))
    p = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--autopilot", "ardupilot",
                          "--instance", str(n), "--count", "2", "--no-log"], cwd=tmp_path, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end and sum("monitoring:" in line for line in lines) < 2:
            line = p.stdout.readline()
            if not line:
                break
            lines.append(line)
        listening = [line for line in lines if "listening on" in line]
        assert len(listening) == 2, "".join(lines)
        from mavlink_bridge.monitor import default_sysid
        for k in (n, n + 1):
            assert any(f"udp:127.0.0.1:{9002 + 10 * k}" in line for line in listening), "".join(lines)
        monitors = [line for line in lines if "monitoring:" in line]
        for k in (n, n + 1):
            assert any(f"sysid {default_sysid(k)} on udp:127.0.0.1:{15600 + k}" in m for m in monitors), "".join(lines)
    finally:
        p.send_signal(signal.SIGTERM)            # the fleet passes it on to each vehicle once
        try:
            assert p.wait(60) == 0
        finally:
            if p.poll() is None:
                p.kill()
