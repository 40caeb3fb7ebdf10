"""``sitl bench`` figures of the PX4 link: the daemon's own time per lockstep round trip, and steps/s.

The lockstep partner is the fake PX4's echo responder in a subprocess (so that its Python work does
not compete with the daemon for the GIL); it answers every HIL_SENSOR at once. The daemon's own time
per step is the CPU time of the daemon thread inside ``link.next_step`` and ``link.publish`` (receive,
decode, sensors, encode, send): on a loopback socket the kernel may run the partner inside our
``send`` on a busy machine, which wall time would count as ours. The plant's step is measured apart;
steps/s and the real-time factor are wall-clock figures of the whole loop, partner included.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from mavlink_bridge.px4 import Px4Link
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.daemon import LoopStats, Pacer, run_loop
from sitl.plant import Plant
from sitl.sensors import Home, SensorConfig

ROOT = Path(__file__).resolve().parent.parent


def bench_lockstep(airframe_path, steps: int = 5000) -> dict:
    """Run ``steps`` lockstep steps in --fast mode against the echo fake PX4; figures in microseconds."""
    airframe = load_airframe(resolve_airframe_path(str(airframe_path)))
    home = Home()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    link = Px4Link(airframe, port=0, home=home, sensor_config=SensorConfig(magnetic_year=2026.9),
                   lockstep_timeout_s=1.0, log=lambda s: None)
    responder = subprocess.Popen([sys.executable, "-m", "mavlink_bridge.fake_px4", "--echo", "0.0",
                                  "--port", str(link.transport.address[1])], cwd=ROOT,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    warm_up = 250                          # connect, engage lockstep, first calls compiled
    stats = LoopStats()
    marks: dict = {}

    def on_step(truth):
        if stats.steps == warm_up:
            marks.update(t=time.perf_counter(), link=stats.link_s, plant=stats.plant_s,
                         blocked=link.transport.blocked_s, timeouts=link.stats.lockstep_timeouts)

    try:
        run_loop(plant, link, Pacer(None), max_steps=warm_up + steps, on_step=on_step, stats=stats,
                 clock=time.thread_time)
        wall = time.perf_counter() - marks["t"]
        blocked = link.transport.blocked_s - marks["blocked"]
    finally:
        link.close()
        responder.wait(timeout=30)
    n = stats.steps - warm_up
    return {
        "airframe": airframe.name, "fidelity": plant.fidelity, "steps": n,
        "daemon_us_per_step": round((stats.link_s - marks["link"]) / n * 1e6, 1),
        "plant_us_per_step": round((stats.plant_s - marks["plant"]) / n * 1e6, 1),
        "waiting_us_per_step": round(blocked / n * 1e6, 1),            # wall, blocked in select
        "steps_per_s": round(n / wall), "real_time_factor": round(n / wall * link.step_us * 1e-6, 1),
        "lockstep_timeouts": link.stats.lockstep_timeouts - marks["timeouts"],
    }
