"""The second-core compile of a cold first run (sitl/compile_ahead.py): the main process waits for a
stage only as long as the helper works on it, and never for a helper that has gone."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from sitl import compile_ahead
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.plant import Plant

ROOT = Path(__file__).resolve().parent.parent


def _helper(script: str) -> compile_ahead.CompileAhead:
    return compile_ahead.CompileAhead(subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE,
                                                       stdout=subprocess.PIPE))


def test_wait_returns_when_the_helper_says_its_stage_is_ready_and_close_stops_it():
    with _helper("import time; print('ready propulsion', flush=True); time.sleep(60)") as ahead:
        t0 = time.monotonic()
        ahead.wait("propulsion")
        assert ahead.ready == {"propulsion"} and time.monotonic() - t0 < 30
        proc = ahead.proc
    assert proc.returncode is not None and ahead.proc is None      # terminated by close, not after 60 s


def test_a_helper_that_ends_early_is_not_waited_for():
    with _helper("import sys; sys.exit(3)") as ahead:
        ahead.wait("propulsion")
        ahead.wait("link")
        assert ahead.ready == set(compile_ahead.STAGES)


def test_the_helper_exits_with_its_parent():
    """Its stdin is a pipe from the parent: at EOF (the parent gone, even by os._exit) it exits,
    here in the middle of a minute's work."""
    script = ("import threading, time; from sitl.compile_ahead import _exit_with_parent;"
              "threading.Thread(target=_exit_with_parent, daemon=True).start(); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, cwd=ROOT)
    time.sleep(1.0)
    assert proc.poll() is None
    t0 = time.monotonic()
    proc.stdin.close()
    assert proc.wait(timeout=50) == 0 and time.monotonic() - t0 < 50


def test_a_warm_cache_starts_no_helper():
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    Plant(airframe).warm_up()                      # compiled or loaded: its index is in the cache now
    with compile_ahead.start(airframe.path, "first_order", "px4") as ahead:
        assert ahead.proc is None
        ahead.wait("link")


def test_the_cache_check_finds_the_index_numba_writes():
    """compile_ahead finds a level's cached step kernel without importing numba: the folder and
    file name it looks for are where numba keeps the index (a numba that names them otherwise
    fails here, instead of starting a helper on every warm run)."""
    import os

    from sitl import kernel, propulsion
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    Plant(airframe, fidelity="first_order").warm_up()
    index = kernel.PLANT_STEPS[propulsion.LEVELS["first_order"]]._cache._cache_file._index_path
    assert os.path.exists(index)
    assert os.path.dirname(index) == compile_ahead.step_cache_folder()
    assert compile_ahead.step_is_cached("first_order")
    assert not compile_ahead.step_is_cached("no_such_level")
    assert compile_ahead.FIDELITIES == tuple(propulsion.LEVELS)


def test_idle_cores_is_a_share_of_the_machine():
    import os
    assert 0.0 <= compile_ahead.idle_cores(0.05) <= (os.cpu_count() or 1)
