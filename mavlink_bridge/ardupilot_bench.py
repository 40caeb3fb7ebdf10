"""``sitl bench`` figures of the ArduPilot JSON link: the daemon's own CPU time per exchange.

The partner is a lean stand-in for ArduCopter in a subprocess (``python -m
mavlink_bridge.ardupilot_bench --partner PORT``): it sends a servo packet (hover PWM, frame_count
+1), waits for the JSON reply, and sends the next at once, as ArduCopter does when it runs flat out
(``--speedup`` high). The figures are those of ``px4_bench``: the daemon thread's CPU time in
``link.next_step`` and ``link.publish`` and in the plant step, per step, per CPU placement, median of
``repeats`` runs, and the wall-clock steps/s of the whole exchange.
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import struct
import subprocess
import sys
import time

import numpy as np

from mavlink_bridge.ardupilot_json import PACKET_SIZES, ArduPilotJsonLink, encode_servo_packet
from mavlink_bridge.px4_bench import ROOT, _pinned, placements
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.atmosphere import STANDARD_GRAVITY_M_S2
from sitl.daemon import LoopStats, Pacer, run_loop
from sitl.plant import Plant

WARM_UP_STEPS = 250
FRAME_RATE_HZ = 1200


def _partner(port: int, steps: int, cpu: int | None, rate_hz: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "mavlink_bridge.ardupilot_bench", "--partner", str(port),
                          "--steps", str(steps), "--rate", str(rate_hz)], cwd=ROOT, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    if cpu is not None:
        os.sched_setaffinity(p.pid, {cpu})
    return p


def lockstep_run(airframe_path, steps: int, daemon_cpu: int | None = None, partner_cpu: int | None = None,
                 rate_hz: int = FRAME_RATE_HZ, exchange: bool = True) -> dict:
    """One run of ``steps`` exchanges at ``rate_hz`` (SIM_RATE_HZ) against the lean partner; microseconds.
    ``exchange``: the link is built with the plant, as ``sitl run`` builds it (one compiled call per
    ordinary exchange); False measures the next_step/publish path."""
    airframe = load_airframe(resolve_airframe_path(str(airframe_path)))
    plant = Plant(airframe)
    plant.warm_up()
    link = ArduPilotJsonLink(airframe, port=0, idle_timeout_s=30.0, log=lambda s: None,
                             plant=plant if exchange else None)
    stats = LoopStats()
    marks: dict = {}

    def on_step(truth):
        if stats.steps >= WARM_UP_STEPS and not marks:
            marks.update(t=time.perf_counter(), steps=stats.steps, link=stats.link_s, plant=stats.plant_s)
            on_step.next_due_us = 2 ** 62              # called once: no Truth per step (run_loop)

    on_step.next_due_us = WARM_UP_STEPS * 1_000_000 // rate_hz

    with _pinned(daemon_cpu):
        partner = _partner(link.address[1], WARM_UP_STEPS + steps, partner_cpu, rate_hz)
        try:
            run_loop(plant, link, Pacer(None), max_steps=WARM_UP_STEPS + steps, on_step=on_step, stats=stats,
                     clock=time.thread_time)
            wall = time.perf_counter() - marks["t"]
        finally:
            link.close()
            partner.wait(timeout=30)
    n = stats.steps - marks["steps"]
    return {"airframe": airframe.name, "fidelity": plant.fidelity, "steps": n,
            "daemon_us_per_step": (stats.link_s - marks["link"]) / n * 1e6,
            "plant_us_per_step": (stats.plant_s - marks["plant"]) / n * 1e6,
            "steps_per_s": n / wall, "real_time_factor": n / wall / rate_hz, "step_us": 1_000_000 // rate_hz}


def bench_lockstep(airframe_path, steps: int = 3000, repeats: int = 3, rate_hz: int = FRAME_RATE_HZ,
                   exchange: bool = True) -> list[dict]:
    """One row per placement, the median of ``repeats`` runs of every figure."""
    rows = []
    for name, daemon_cpu, partner_cpu in placements():
        runs = [lockstep_run(airframe_path, steps, daemon_cpu, partner_cpu, rate_hz, exchange) for _ in range(repeats)]
        row = {k: runs[0][k] for k in ("airframe", "fidelity", "steps", "step_us")}
        for k in ("daemon_us_per_step", "plant_us_per_step", "steps_per_s", "real_time_factor"):
            row[k] = round(statistics.median(r[k] for r in runs), 1)
        rows.append({"placement": name, **row})
    return rows


def serve_partner(port: int, steps: int, rate_hz: int) -> int:
    """The lean ArduCopter: one servo packet, wait for the reply, next frame."""
    pwm = [1500] * 4 + [1360] * 12
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(10.0)
        for frame in range(steps):
            s.sendto(encode_servo_packet(rate_hz, frame, pwm), ("127.0.0.1", port))
            try:
                s.recv(65000)
            except (socket.timeout, ConnectionRefusedError):
                return 0                # the daemon stopped after its last step
    return 0


def serve_null_simulator(port: int, idle_timeout_s: float = 10.0) -> int:
    """The other way round: a JSON simulator with no physics for a real ArduCopter (``sitl bench
    --arducopter``'s floor row). Every servo packet is answered at once with the vehicle at rest
    (level, specific force -g, at home), the timestamp advanced by 1/frame_rate per new frame, written
    by the link's compiled writer: what ArduCopter's speed is with a partner that costs next to
    nothing, the round trip over loopback UDP and ArduCopter's own JSON parsing alone."""
    from mavlink_bridge import ardupilot_wire as w
    rec = np.zeros(w.RECORD_SIZE)
    rec[w.R_QUAT] = 1.0
    rec[w.R_ACCEL + 2] = -STANDARD_GRAVITY_M_S2
    out = np.zeros(w.REPLY_BUFFER, np.uint8)
    rx = bytearray(4096)
    last_frame, steps, time_us = None, 0, 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(idle_timeout_s)
        while True:
            try:
                n, addr = s.recvfrom_into(rx)
            except socket.timeout:
                return 0
            if n not in PACKET_SIZES:
                continue
            _, rate, frame = struct.unpack_from("<HHI", rx)
            if frame != last_frame:
                steps = 0 if last_frame is not None and frame < last_frame else steps + 1
                last_frame = frame
                time_us = steps * 1_000_000 // max(rate, 1)
            length = w.write_reply(out, time_us, rec, False, False)
            s.sendto(memoryview(out)[:length], addr)


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m mavlink_bridge.ardupilot_bench")
    role = p.add_mutually_exclusive_group(required=True)
    role.add_argument("--partner", type=int, metavar="PORT", help="play ArduCopter to a daemon on PORT")
    role.add_argument("--null-simulator", type=int, metavar="PORT", help="play a physics-free simulator on PORT")
    p.add_argument("--steps", type=int, default=0)
    p.add_argument("--rate", type=int, default=FRAME_RATE_HZ, help="frame_rate of the packets (SIM_RATE_HZ)")
    a = p.parse_args()
    sys.exit(serve_partner(a.partner, a.steps, a.rate) if a.partner else serve_null_simulator(a.null_simulator))
