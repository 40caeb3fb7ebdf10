"""Say what numba compiles while it compiles: on a cold cache the first run spends tens of seconds
there, and a silent terminal looks hung.

``announce_compiles(log)`` listens to numba's "numba:compile" events, which fire only on a cache
miss (a function loaded from the cache is silent), and logs a line when a top-level compile starts
(which kernel group: the plant's step at its fidelity level, the sensors, the PX4 codec, ...) and
one with its duration when it ends; the functions it calls compile inside it and are not listed
(tools/compile_profile.py prints the whole tree). The first line says where the cache is, and
that the next run loads it.
"""
from __future__ import annotations

import sys
import threading
import time

from numba.core import config, event

# module -> what a user reads
_GROUPS = {
    "sitl.kernel": "plant",
    "sitl.propulsion": "propulsion",
    "sitl.sensors": "sensors",
    "sitl.bench": "benchmark loop",
    "mavlink_bridge.px4_wire": "PX4 MAVLink codec",
    "mavlink_bridge.ardupilot_wire": "ArduPilot JSON codec",
}


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class CompileNotices(event.Listener):
    def __init__(self, log):
        self.log = log
        self.depth = 0
        self.first = True
        self.t0 = 0.0

    def on_start(self, ev):
        if self.depth == 0:
            if self.first:
                self.first = False
                self.log(f"compiling the simulator's kernels (first run with these sources; cached in "
                         f"{config.CACHE_DIR}, later runs load them from there)")
            f = ev.data["dispatcher"].py_func
            self.name = f"{_GROUPS.get(f.__module__, f.__module__)}: {f.__name__}"
            self.log(f"  compiling {self.name} ...")
            self.t0 = time.perf_counter()
        self.depth += 1

    def on_end(self, ev):
        self.depth -= 1
        if self.depth == 0:
            self.log(f"  compiled {self.name} in {time.perf_counter() - self.t0:.1f} s")


_installed: list = []
_lock = threading.Lock()


def announce_compiles(log=_stderr) -> None:
    """Log every top-level numba compile from now on (once per process; numba serialises compiles)."""
    with _lock:
        if not _installed:
            listener = CompileNotices(log)
            event.register("numba:compile", listener)
            _installed.append(listener)
