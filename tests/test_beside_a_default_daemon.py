"""The port-sensitive paths beside a real `sitl run` on the default ports (issue 13 item 10): PX4 TCP
4560 and monitoring UDP 15600 held by a daemon (started here if they are free, else someone else
holds them already), a second daemon on the defaults refuses with a message, `sitl demo` flies on
a free port, and the instances tests draw (sitl/instances.py) are never the defaults."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ProcessOutput
from sitl.instances import port_is_free, reserve

# side by side (pytest -n 2 --dist loadgroup): the files that use the default ports run on one worker
pytestmark = pytest.mark.xdist_group("default_ports")

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _start_default_daemon():
    if not (port_is_free("tcp", 4560) and port_is_free("udp", 15600)):
        return None                                           # held already: the situation under test
    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--no-log"], cwd=ROOT,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    output = ProcessOutput(proc)
    output.read_until(b"monitoring:", 300.0)
    assert b"listening on tcp://127.0.0.1:4560" in output.out and b"udp:127.0.0.1:15600" in output.out, output.out
    return proc


def test_the_port_sensitive_paths_beside_a_daemon_on_the_default_ports():
    daemon = _start_default_daemon()
    try:
        assert not port_is_free("tcp", 4560) and not port_is_free("udp", 15600)
        with reserve("px4") as drawn:
            assert drawn.instance != 0 and ("tcp", 4560) not in drawn.ports and ("udp", 15600) not in drawn.ports
            assert all(port_is_free(proto, port) for proto, port in drawn.ports)
        second = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--no-log"], cwd=ROOT,
                                env=ENV, capture_output=True, text=True, timeout=300)
        assert second.returncode == 2 and "Traceback" not in second.stderr, second.stderr
        assert "another simulator" in second.stderr or "another daemon" in second.stderr, second.stderr
        demo = subprocess.run([sys.executable, "-m", "sitl.cli", "demo", "--airframe", "quad_x", "--fast", "--no-log"],
                              cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=600)
        assert demo.returncode == 0 and "monitoring port 15600 is taken" in demo.stdout, demo.stdout + demo.stderr
    finally:
        if daemon is not None:
            daemon.send_signal(signal.SIGTERM)
            daemon.communicate(timeout=30)
    if daemon is not None:
        assert daemon.returncode == 0
