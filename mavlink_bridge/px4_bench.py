"""``sitl bench`` figures of the PX4 link: the daemon's own time per lockstep round trip, and steps/s.

The lockstep partner is the fake PX4's echo responder in a subprocess (so that its Python work does
not compete with the daemon for the GIL); it answers every HIL_SENSOR at once. The daemon's own time
per step is the CPU time of the daemon thread inside ``link.next_step`` and ``link.publish`` (receive,
decode, sensors, encode, send, and the kernel's cost of the blocking wait itself); the partner's work
is not in it, and the plant's step is measured apart. The link is built with the plant, so it steps
it in one compiled call per exchange (px4_exchange): that call's time counts as the plant's
(sitl.daemon.run_loop), the rest of ``link.exchange`` as the daemon's. Steps/s and the real-time factor are wall-clock
figures of the whole loop, partner included.

Where the partner runs changes these figures by a factor of two on a virtual machine: on the daemon's
CPU it runs while the daemon waits, on another CPU every round trip wakes an idle virtual CPU (an
inter-processor interrupt, a halted vCPU rescheduled by the host, cold caches). So each figure is
taken with both pinned to one CPU and to two different CPUs (where the machine allows it), as the
median of ``repeats`` runs, beside the *socket floor*: the daemon side's CPU time of a bare TCP
ping-pong of the same frames with the same placement (no plant, no parsing), which no simulator
written against this kernel can go below.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import select
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

from mavlink_bridge import px4_exchange
from mavlink_bridge.px4 import Encoder, Px4Link, pack_hil_sensor
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.daemon import LoopStats, Pacer, run_loop
from sitl.kernel import STEP_OK, unpack
from sitl.plant import Plant
from sitl.rigid_body import RATE, VEL
from sitl.sensors import HAS_ACCEL, HAS_GYRO, Home, SensorConfig, SensorSample

ROOT = Path(__file__).resolve().parent.parent
WARM_UP_STEPS = 250                       # connect, engage lockstep, first calls compiled


def placements() -> list[tuple[str, int | None, int | None]]:
    """(name, daemon CPU, partner CPU): one CPU, two CPUs, or unpinned where affinity is unavailable."""
    if not hasattr(os, "sched_setaffinity"):
        return [("unpinned", None, None)]
    cpus = sorted(os.sched_getaffinity(0))
    out = [("same CPU", cpus[0], cpus[0])]
    if len(cpus) > 1:
        out.append(("separate CPUs", cpus[0], cpus[1]))
    return out


@contextlib.contextmanager
def _pinned(cpu: int | None):
    """Run the calling thread on one CPU for the block (Linux: pid 0 is the calling thread)."""
    if cpu is None:
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def _partner(args: list[str], port: int, cpu: int | None) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "mavlink_bridge.fake_px4", *args, "--port", str(port)], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    if cpu is not None:
        os.sched_setaffinity(p.pid, {cpu})
    return p


def lockstep_run(airframe_path, steps: int, daemon_cpu: int | None = None, partner_cpu: int | None = None) -> dict:
    """One run of ``steps`` lockstep steps in --fast mode against the echo fake PX4; microseconds."""
    airframe = load_airframe(resolve_airframe_path(str(airframe_path)))
    home = Home()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    plant.warm_up()
    link = Px4Link(airframe, port=0, home=home, sensor_config=SensorConfig(magnetic_year=2026.9),
                   lockstep_timeout_s=1.0, plant=plant, log=lambda s: None)
    stats = LoopStats()
    marks: dict = {}

    def on_step(truth):
        if stats.steps == WARM_UP_STEPS:
            marks.update(t=time.perf_counter(), link=stats.link_s, plant=stats.plant_s,
                         blocked=link.transport.blocked_s, timeouts=link.stats.lockstep_timeouts)
            on_step.next_due_us = 2 ** 62              # called once: no Truth per step (run_loop)

    on_step.next_due_us = WARM_UP_STEPS * link.step_us

    with _pinned(daemon_cpu):
        responder = _partner(["--echo", "0.0"], link.transport.address[1], partner_cpu)
        try:
            run_loop(plant, link, Pacer(None), max_steps=WARM_UP_STEPS + steps, on_step=on_step, stats=stats,
                     clock=time.thread_time)
            wall = time.perf_counter() - marks["t"]
            blocked = link.transport.blocked_s - marks["blocked"]
        finally:
            link.close()
            responder.wait(timeout=30)
    n = stats.steps - WARM_UP_STEPS
    return {
        "airframe": airframe.name, "fidelity": plant.fidelity, "steps": n,
        "daemon_us_per_step": (stats.link_s - marks["link"]) / n * 1e6,
        "plant_us_per_step": (stats.plant_s - marks["plant"]) / n * 1e6,
        "waiting_us_per_step": blocked / n * 1e6,                       # wall, blocked in select
        "steps_per_s": n / wall, "real_time_factor": n / wall * link.step_us * 1e-6,
        "lockstep_timeouts": link.stats.lockstep_timeouts - marks["timeouts"],
    }


def socket_floor_us(round_trips: int, daemon_cpu: int | None = None, partner_cpu: int | None = None) -> float:
    """Daemon-side CPU microseconds of one bare round trip: send a HIL_SENSOR frame, wait with
    select, receive the fixed answer, over the same loopback TCP as the link."""
    frame = pack_hil_sensor(Encoder(), 4000, SensorSample(4000, np.zeros(12), HAS_ACCEL | HAS_GYRO))
    with _pinned(daemon_cpu), socket.socket(socket.AF_INET, socket.SOCK_STREAM) as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        partner = _partner(["--bare"], server.getsockname()[1], partner_cpu)
        conn, _ = server.accept()
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.setblocking(False)
            cpu = 0.0
            for k in range(WARM_UP_STEPS + round_trips):
                if k == WARM_UP_STEPS:
                    cpu = time.thread_time()
                conn.send(frame)
                select.select([conn], [], [], 5.0)
                conn.recv(65536)
            cpu = time.thread_time() - cpu
        finally:
            conn.close()
            partner.wait(timeout=30)
    return cpu / round_trips * 1e6


def bench_lockstep(airframe_path, steps: int = 3000, repeats: int = 3) -> list[dict]:
    """One row per placement: the median of ``repeats`` runs of every figure, and the socket floor."""
    rows = []
    for name, daemon_cpu, partner_cpu in placements():
        runs = [lockstep_run(airframe_path, steps, daemon_cpu, partner_cpu) for _ in range(repeats)]
        row = {k: runs[0][k] for k in ("airframe", "fidelity", "steps")}
        for k in ("daemon_us_per_step", "plant_us_per_step", "waiting_us_per_step", "steps_per_s", "real_time_factor"):
            row[k] = round(statistics.median(r[k] for r in runs), 1)
        row["lockstep_timeouts"] = sum(r["lockstep_timeouts"] for r in runs)
        row["socket_floor_us_per_step"] = round(statistics.median(
            socket_floor_us(steps, daemon_cpu, partner_cpu) for _ in range(repeats)), 1)
        rows.append({"placement": name, **row})
    return rows


@njit(cache=True)
def _at_rest(buffer, layout, rotor_cmd, servo_cmd, wind_ned, dt, n_sub, home_alt):
    """A plant step that holds the vehicle still where it is (no velocity, rotation or acceleration):
    the no-physics partner's."""
    state, out, _, _, _ = unpack(buffer, layout)
    for a in range(3):
        state.x[VEL + a] = 0.0
        state.x[RATE + a] = 0.0
        out.accel_ned[a] = 0.0
    return STEP_OK


@njit(cache=True, nogil=True)
def serve_at_rest(max_steps, until_us, records, sock):
    return px4_exchange._serve(_at_rest, max_steps, until_us, records, sock)


def null_simulator(port: int, airframe_name: str = "quad_x") -> tuple[Plant, Px4Link]:
    """The daemon's own plant and link, with a step that leaves the vehicle at rest once lockstep
    is engaged (serve_at_rest), compiled before the port opens."""
    airframe = load_airframe(resolve_airframe_path(airframe_name))
    home = Home.from_env()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    plant.warm_up()
    link = Px4Link(airframe, port=port, home=home, plant=plant, log=lambda s: None)
    link._serve_kernel = serve_at_rest
    link._warm_up_codec()
    return plant, link


def serve_null_simulator(port: int) -> int:
    """The other way round: a simulator with no physics for a real PX4 (``sitl bench --px4-build``'s
    floor row). PX4 gets the sensors of a vehicle standing still on the ground (with their noise, so
    that nothing is stale) at once for every HIL_ACTUATOR_CONTROLS: its round trip over loopback TCP
    and its own work alone. Serves until it is killed."""
    plant, link = null_simulator(port)
    try:
        run_loop(plant, link, Pacer(None))
    finally:
        link.close()
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m mavlink_bridge.px4_bench")
    p.add_argument("--null-simulator", type=int, required=True, metavar="PORT",
                   help="play a physics-free simulator for PX4 on TCP PORT")
    sys.exit(serve_null_simulator(p.parse_args().null_simulator))
