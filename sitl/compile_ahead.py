"""Compile on the second core what a run needs later, while this process compiles the plant.

On a cold numba cache (a fresh machine, or new sources) a first run spends most of its start-up
compiling, one function after another in one thread (numba's compiler lock). A run knows what it
needs: its plant's step at one fidelity level, and its link's codec and sensors. ``start`` launches
one helper process (``python -m sitl.compile_ahead``) that compiles into the same cache, in this
order, the electrical propulsion of that level (propulsion._averaged or _switching, the bulk of
the step; stage "propulsion") and then the link (stage "link"), while this process compiles the
mechanics (the ground equilibrium's derivatives, then the step). ``wait(stage)`` holds this
process back until the helper has cached that stage, which it then loads instead of compiling.
A PX4 run's main process also compiles the link's sensors first, before its step kernel (it would
wait for the propulsion otherwise), while the helper's link stage begins with the frame codec: by
the time the helper builds the link, the sensors are in the cache. The helper's chain (propulsion,
link, then PX4's compiled exchange, which links all of it again) is the longer one, and the sensors
are the larger compile of the two (8 s against 7 s for the codec, cold, on this VM); the figures are
in docs/performance.md.

It starts only when a core is idle. The helper says what it compiles as this process does
(compile_notice.py, lines marked "second core"), and ends with its parent: its stdin is a pipe from it, and ``close`` stops it. A warm cache
starts no helper; a stage the helper has not done (it failed or was stopped) compiles here, as it
would without it.
"""
from __future__ import annotations

import glob
import hashlib
import os
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

STAGES = ("propulsion", "link")
FIDELITIES = ("mechanical", "first_order", "averaged", "switching")   # sitl.propulsion.LEVELS
WAIT_LIMIT_S = 300.0            # a helper that says nothing for this long is not waited for


def step_cache_folder() -> str:
    """The folder of numba's cache that holds this package's compiled functions, named as numba's
    cache locator for NUMBA_CACHE_DIR names it (the source folder's name and the SHA-1 of its
    path), found without importing numba: a cold run starts its helper before its own 1.5 s of
    imports. tests/test_compile_ahead.py checks it against numba's own path."""
    source_dir = os.path.dirname(os.path.abspath(__file__))
    folder = f"{os.path.basename(source_dir)}_{hashlib.sha1(source_dir.encode()).hexdigest()}"
    return os.path.join(os.path.abspath(os.environ.get("NUMBA_CACHE_DIR", "")), folder)


def step_is_cached(fidelity: str) -> bool:
    """Whether numba's cache has an index for this level's step kernel (sitl/kernel.py
    ``step_<fidelity>``: ``kernel.step_<fidelity>-<line>.py<version>.nbi``). The cache folder is
    keyed by the compiled sources (sitl/__init__.py): an index there is this code's."""
    version = f"py{sys.version_info[0]}{sys.version_info[1]}"
    return bool(glob.glob(os.path.join(glob.escape(step_cache_folder()), f"kernel.step_{fidelity}-*.{version}.nbi")))


class CompileAhead:
    """The helper process of one run (or none: then wait and close do nothing)."""

    def __init__(self, proc: subprocess.Popen | None = None):
        self.proc = proc
        self.ready: set[str] = set()

    @property
    def active(self) -> bool:
        """Whether a helper runs (a cold cache): this process may then compile what the helper leaves
        to it, the PX4 link's frame codec (mavlink_bridge.px4.compile_codec), while it waits."""
        return self.proc is not None

    def wait(self, stage: str) -> None:
        """Return once the helper has cached stage (or has ended, or was silent for WAIT_LIMIT_S)."""
        if self.proc is None or stage in self.ready or self.proc.stdout is None:
            return
        deadline = time.monotonic() + WAIT_LIMIT_S
        while stage not in self.ready:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.proc.stdout], [], [], left)[0]:
                return
            line = self.proc.stdout.readline()
            if not line:                 # the helper ended: what it did not do compiles here
                self.ready.update(STAGES)
                return
            word, _, done = line.decode(errors="replace").strip().partition(" ")
            if word == "ready":
                self.ready.add(done)

    def close(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                f.close()
        self.proc = None

    def __enter__(self) -> "CompileAhead":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def idle_cores(interval_s: float = 0.2) -> float:
    """How many cores were idle over interval_s (/proc/stat; the load average lags by a minute).
    Where /proc/stat cannot be read: every core."""
    def sample():
        with open("/proc/stat") as f:
            ticks = [int(v) for v in f.readline().split()[1:]]
        return ticks[3] + ticks[4], sum(ticks)           # idle + iowait, all
    cores = os.cpu_count() or 1
    try:
        idle0, all0 = sample()
        time.sleep(interval_s)
        idle1, all1 = sample()
    except (OSError, ValueError, IndexError):
        return float(cores)
    return cores * (idle1 - idle0) / max(all1 - all0, 1)


def start(airframe_path, fidelity: str, link: str | None) -> CompileAhead:
    """A helper compiling fidelity's propulsion and then the link ("px4", "ardupilot" or None) for
    this airframe, if this level's step is not in numba's cache yet and at least half a core is
    idle (on a machine whose cores are taken the helper only adds its own imports and compiles:
    12.7 s of CPU more for a tricopter demo, docs/performance.md). Imports nothing heavy: a run
    calls it before it imports the plant, so that both processes import at once."""
    if fidelity not in FIDELITIES or step_is_cached(fidelity) or idle_cores() < 0.5:
        return CompileAhead()
    cmd = [sys.executable, "-m", "sitl.compile_ahead", str(Path(airframe_path).resolve()), fidelity, link or "none"]
    # run from the folder that holds this sitl package, so that "-m" imports this very code
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None,
                            cwd=Path(__file__).resolve().parent.parent)
    return CompileAhead(proc)


def _compile_propulsion(airframe, fidelity: str) -> None:
    """advance_<level> as the step kernel calls it (the same array types). The hover trim's
    sector_average is left to the demo's main process (its fake PX4 trims its hover, and no other
    run needs it), which has time for it while this process builds the link."""
    import numpy as np

    from . import propulsion
    level = propulsion.LEVELS[fidelity]
    if level not in (propulsion.AVERAGED, propulsion.SWITCHING):
        return                       # mechanical and first_order: little to compile, done in the step
    model = propulsion.build_propulsion(airframe, fidelity)
    n = model.n_rotors
    advance = propulsion.advance_averaged if level == propulsion.AVERAGED else propulsion.advance_switching
    advance(propulsion.initial_drive_state(model), propulsion.initial_battery_state(model), np.zeros(n),
            np.zeros(n), 1e-4, model.drive_params, model.battery_params, model.table, np.zeros(2 * n + 4))


def _compile_link(airframe, fidelity: str, link: str) -> None:
    """Build the link on an ephemeral loopback port and close it: its constructor compiles its codec
    and sensors before it listens (Px4Link, ArduPilotJsonLink), and PX4's its exchange with this
    fidelity's plant (px4_exchange; the plant's step kernel with it, where this process gets to it
    first)."""
    from .daemon import make_link
    if link == "px4":
        from mavlink_bridge.px4 import compile_codec
        from .plant import Plant
        from .sensors import Home
        compile_codec(airframe)      # first: the main process compiles the link's sensors meanwhile
        home = Home.from_env()
        plant = Plant(airframe, fidelity=fidelity, home_altitude_m=home.alt_m)
        make_link("px4", airframe, port=0, home=home, plant=plant, log=lambda *a: None).close()
    elif link == "ardupilot":
        make_link("ardupilot", airframe, port=0, log=lambda *a: None).close()


def _exit_with_parent() -> None:
    # the raw descriptor: a daemon thread blocked in sys.stdin's buffered reader holds its lock, and
    # the interpreter aborts at shutdown ("could not acquire lock for <stdin>")
    while os.read(0, 4096):
        pass
    os._exit(0)                      # EOF: the parent has gone


def main(argv: list[str]) -> int:
    airframe_path, fidelity, link = argv
    threading.Thread(target=_exit_with_parent, daemon=True).start()
    from .airframe import load_airframe
    from .compile_notice import announce_compiles
    announce_compiles(lambda line: print(f"  (second core) {line.strip()}", file=sys.stderr, flush=True))
    airframe = load_airframe(airframe_path)
    for stage, job in (("propulsion", lambda: _compile_propulsion(airframe, fidelity)),
                       ("link", lambda: _compile_link(airframe, fidelity, link))):
        job()
        print(f"ready {stage}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
