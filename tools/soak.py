"""Soak test: ``sitl run --fast`` as a subprocess against the fake PX4, for N minutes.

`python tools/soak.py [--minutes 60] [--airframe quad_x] [--instance 70]` starts the daemon (truth log
on, in a temporary folder), then flies the fake PX4 (mavlink_bridge/fake_px4.py) one mission after
another (take-off to 5 m, 20 s hold, land; each mission is one PX4 "boot": connect, fly, disconnect,
so the soak also reconnects about once a minute of sim time). Every wall-clock minute it prints the
daemon's resident memory, open file descriptors and threads (from /proc), the steps and sim time so
far, and the percentiles of the wall time per lockstep step as the fake PX4 sees it (one HIL_SENSOR
to the next). At the end: the daemon's stop line, and exit 1 if it died, a mission failed, or memory,
descriptors or threads grew (figures in docs/reliability.md).
"""
from __future__ import annotations

import argparse
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavlink_bridge.fake_px4 import FakePx4, hover_mission  # noqa: E402
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402


def proc_figures(pid: int) -> dict:
    """RSS (MB), open fds and threads of a process, from /proc."""
    status = Path(f"/proc/{pid}/status").read_text()
    rss_kb = int(re.search(r"VmRSS:\s+(\d+)", status)[1])
    threads = int(re.search(r"Threads:\s+(\d+)", status)[1])
    return {"rss_mb": rss_kb / 1024.0, "fds": len(os.listdir(f"/proc/{pid}/fd")), "threads": threads}


class TimedFakePx4(FakePx4):
    """The fake PX4, noting the wall time between two HIL_SENSORs (one lockstep step)."""

    def __init__(self, *a, step_times: list, **kw):
        super().__init__(*a, **kw)
        self.step_times = step_times
        self._last_wall: float | None = None

    def _on_sensor(self, m):
        now = time.perf_counter()
        if self._last_wall is not None:
            self.step_times.append(now - self._last_wall)
        self._last_wall = now
        return super()._on_sensor(m)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0)
    p.add_argument("--airframe", default="quad_x")
    p.add_argument("--instance", type=int, default=70, help="daemon instance (PX4 port 4560 + N)")
    a = p.parse_args(argv)
    logs = tempfile.mkdtemp(prefix="sitl-soak-")
    proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", "--airframe", a.airframe, "--fast",
                             "--instance", str(a.instance), "--monitor-port", "0", "--log-dir", logs],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    out = b""
    deadline = time.monotonic() + 300
    while b"listening on" not in out and proc.poll() is None and time.monotonic() < deadline:
        if select.select([proc.stdout], [], [], 1.0)[0]:
            out += os.read(proc.stdout.fileno(), 65536)
    if b"listening on" not in out:
        print(out.decode(), file=sys.stderr)
        return 1
    airframe = load_airframe(resolve_airframe_path(a.airframe))
    step_times: list = []
    stop = threading.Event()
    missions = {"flown": 0, "failed": 0, "sim_s": 0.0}

    def fly():
        while not stop.is_set():
            fake = TimedFakePx4(airframe, hover_mission(5.0, 20.0), port=4560 + a.instance, step_times=step_times,
                                stop=stop)
            try:
                flight = fake.run(timeout_s=600.0)
            except (OSError, TimeoutError) as e:
                if not stop.is_set():
                    print(f"mission failed: {e}", flush=True)
                    missions["failed"] += 1
                continue
            if stop.is_set():
                break
            missions["flown"] += 1
            missions["sim_s"] += flight.end_time_s
            if not flight.completed:
                missions["failed"] += 1

    pilot = threading.Thread(target=fly, daemon=True)
    pilot.start()
    start = time.monotonic()
    rows = []
    print(f"soak: {a.airframe}, {a.minutes:g} min at --fast against the fake PX4; daemon pid {proc.pid}, logs {logs}")
    print(f"{'min':>4s} {'RSS MB':>7s} {'fds':>4s} {'thr':>4s} {'steps':>9s} {'missions':>8s} "
          f"{'p50 ms':>7s} {'p90 ms':>7s} {'p99 ms':>7s} {'max ms':>7s}", flush=True)
    minute = 0
    total_steps = 0
    try:
        while minute < a.minutes and proc.poll() is None:
            time.sleep(max(0.0, start + 60.0 * (minute + 1) - time.monotonic()))
            minute += 1
            chunk, step_times[:] = np.array(step_times[:]), []
            total_steps += chunk.size
            f = proc_figures(proc.pid)
            q = np.percentile(chunk, [50, 90, 99, 100]) * 1e3 if chunk.size else [np.nan] * 4
            rows.append(f)
            print(f"{minute:4d} {f['rss_mb']:7.1f} {f['fds']:4d} {f['threads']:4d} {total_steps:9d} "
                  f"{missions['flown']:8d} {q[0]:7.3f} {q[1]:7.3f} {q[2]:7.3f} {q[3]:7.1f}", flush=True)
    finally:
        stop.set()
        pilot.join(30.0)
        alive = proc.poll() is None
        if alive:
            proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=60)
    text = (out + rest).decode(errors="replace")
    stopped = [line for line in text.splitlines() if "stopped after" in line or "refused" in line]
    print("\n".join(stopped[-3:]))
    grew = bool(rows) and (rows[-1]["fds"] > rows[0]["fds"] + 2 or rows[-1]["threads"] > rows[0]["threads"]
                           or rows[-1]["rss_mb"] > rows[min(1, len(rows) - 1)]["rss_mb"] * 1.2)
    print(f"soak: {minute} min, {total_steps} steps, {missions['flown']} missions ({missions['failed']} failed), "
          f"daemon {'alive until stopped' if alive else 'DIED'}, "
          f"RSS {rows[0]['rss_mb']:.1f} -> {rows[-1]['rss_mb']:.1f} MB, fds {rows[0]['fds']} -> {rows[-1]['fds']}, "
          f"threads {rows[0]['threads']} -> {rows[-1]['threads']}" if rows else "soak: no figures")
    return 0 if alive and rows and not missions["failed"] and not grew else 1


if __name__ == "__main__":
    sys.exit(main())
