"""`sitl run` as a real subprocess stops on SIGTERM / SIGINT in every state (issue 13 item 2): during
start-up (imports, compile, bind), waiting for PX4 to connect, in the lockstep wait for a silent PX4,
and in the pacing sleep of the slowest speed (--speed 0.01: 0.4 s of wall clock per 4 ms step).
Each stop prints its latency (signal to exit); the bound asserted is loose (a loaded 2-core CI
machine), the figures are in the output (`pytest -s`)."""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import ProcessOutput
from mavlink_bridge.fake_px4 import FakePx4, hover_mission
from sitl.airframe import load_airframe, resolve_airframe_path

ROOT = Path(__file__).resolve().parent.parent
STOP_BOUND_S = 5.0           # the requirement is 1 s; a loaded CI machine adds interpreter teardown


class Daemon(ProcessOutput):
    def __init__(self, instance: int, *extra: str, env=None, airframe="quad_x"):
        self.instance = instance
        self.port = 4560 + self.instance
        super().__init__(subprocess.Popen(
            [sys.executable, "-m", "sitl.cli", "run", "--airframe", airframe, "--instance", str(self.instance),
             "--monitor-port", "0", "--no-log", *extra], cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT))

    def read_until(self, marker: bytes, quiet_s: float = 300.0) -> None:
        assert super().read_until(re.escape(marker), quiet_s), (self.proc.poll(), self.out.decode(errors="replace"))

    def stop(self, sig: int, state: str, codes=(0,)) -> float:
        sent = time.monotonic()
        self.proc.send_signal(sig)
        try:
            rest, _ = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGUSR1)       # every thread's stack (sitl.daemon.run_command)
            time.sleep(2.0)
            self.proc.kill()
            rest, _ = self.proc.communicate()
            pytest.fail(f"{state}: still running 30 s after {signal.Signals(sig).name}; its output and "
                        f"stacks:\n{(self.out + rest).decode(errors='replace')}")
        latency = time.monotonic() - sent
        self.out += rest
        text = self.out.decode(errors="replace")
        print(f"stop latency, {state}, {signal.Signals(sig).name}: {latency * 1e3:.0f} ms")
        assert self.proc.returncode in codes, (self.proc.returncode, text)
        assert "Traceback" not in text, text
        assert latency < STOP_BOUND_S, (state, latency)
        return latency


@pytest.fixture
def start_daemon(sitl_instances):
    """Factory of Daemons on instances this test holds; whatever a failed test leaves running is
    killed at teardown."""
    started: list[Daemon] = []

    def start(*extra: str, env=None, airframe="quad_x") -> Daemon:
        started.append(Daemon(sitl_instances.free("px4"), *extra, env=env, airframe=airframe))
        return started[-1]

    yield start
    for d in started:
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.communicate()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_during_start_up_exits_cleanly(sig, start_daemon):
    d = start_daemon("--fast")
    time.sleep(1.0)                       # importing numpy/numba, loading or compiling the kernel
    assert d.proc.poll() is None
    d.stop(sig, "start-up", codes=(0, 128 + sig))      # 128 + sig: still importing, before main()


def test_a_stop_during_a_cold_compile_exits_cleanly(tmp_path, start_daemon):
    """An empty numba cache: the tricopter's switching kernel compiles for tens of seconds before any
    port opens."""
    # NUMBA_CACHE_DIR too: sitl set it in this process's environment, which the daemon inherits
    d = start_daemon("--fast", env={"XDG_CACHE_HOME": str(tmp_path), "NUMBA_CACHE_DIR": str(tmp_path / "numba")},
               airframe="tricopter")
    d.read_until(b"compiling plant")            # sitl/compile_notice.py: the plant's step is compiling now
    d.stop(signal.SIGTERM, "cold numba compile")
    assert b"listening on" not in d.out, d.out
    assert b"stopped by SIGTERM during start-up" in d.out, d.out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_while_waiting_for_px4_to_connect(sig, start_daemon):
    d = start_daemon("--fast")
    d.read_until(b"listening on")
    d.stop(sig, "waiting for a connection")


def test_a_stop_in_the_lockstep_wait_for_a_silent_px4(start_daemon):
    d = start_daemon("--fast")
    d.read_until(b"listening on")
    with socket.create_connection(("127.0.0.1", d.port)):     # connects, never answers a sensor frame
        time.sleep(1.0)
        d.stop(signal.SIGTERM, "lockstep wait")


def test_sigusr1_prints_every_threads_stack_and_the_daemon_serves_on(start_daemon):
    d = start_daemon("--fast")
    d.read_until(b"listening on")
    d.proc.send_signal(signal.SIGUSR1)
    d.read_until(b"in run_command")          # faulthandler's dump: the main thread serves (sitl.daemon)
    assert d.proc.poll() is None
    d.stop(signal.SIGTERM, "after a stack dump")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_in_the_pacing_sleep_of_the_slowest_speed(sig, start_daemon):
    d = start_daemon("--speed", "0.01")
    d.read_until(b"at 0.01x real time")
    fake = FakePx4(load_airframe(resolve_airframe_path("quad_x")), hover_mission(1.0, 1.0), port=d.port)
    flying = threading.Thread(target=lambda: _ignore_errors(fake.run, 60.0), daemon=True)
    flying.start()
    time.sleep(4.0)                       # PX4 in lockstep: each step now sleeps 0.4 s of wall clock
    d.stop(sig, "pacing sleep at --speed 0.01")
    flying.join(30.0)


def _ignore_errors(fn, *args):
    try:
        fn(*args)
    except Exception:                     # the fake PX4 loses its simulator: expected here
        pass


@pytest.mark.parametrize("value", ["1e-9", "1e-300", "0", "-1", "nan", "inf", "1e5"])
def test_the_speed_factor_is_bounded_on_the_command_line_and_in_the_environment(value, capsys):
    from sitl.cli import main
    with pytest.raises(SystemExit) as e:
        main(["run", "--airframe", "quad_x", "--speed", value])
    assert e.value.code == 2 and "expected a speed factor in [0.01, 1000]" in capsys.readouterr().err
    from sitl.daemon import speed_from_env
    with pytest.raises(ValueError, match=r"PX4_SIM_SPEED_FACTOR .*expected a speed factor in \[0.01, 1000\]"):
        speed_from_env({"PX4_SIM_SPEED_FACTOR": value})
