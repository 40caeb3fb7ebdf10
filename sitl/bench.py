"""`sitl bench`: how fast the plant steps, per airframe and fidelity level.

The figure is the compiled step loop (kernel.PLANT_STEPS[level] called back to back from compiled code, as
the daemon's hot path runs it) at a 250 Hz mechanical step, holding the hover commands in the air;
``python_steps_per_s`` adds the Python-level Plant.step around it (the command's shape and type,
the call from Python; the kernel itself clips and checks the commands and saves the state for a
refused step). Real-time factor = steps/s / 250; ``cpu_real_time_factor`` counts the CPU time
the loop's thread got instead of the wall clock (on a busy machine the wall figure drops with the
share of a core the benchmark gets, the CPU figure does not).
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit

from . import kernel, propulsion
from .airframe import load_airframe, shipped_airframes
from .plant import Plant
from .trim import find_hover
from .types import ActuatorCommands

STEP_US = 4000
STEP_RATE_HZ = 1e6 / STEP_US


@njit(cache=True)
def run_steps(level, n_steps, buffer, layout, rotor_cmd, servo_cmd, wind, dt, n_sub, home_alt):
    """n_steps of kernel.PLANT_STEPS[level] back to back (compiling this compiles every level);
    returns the worst status."""
    status = kernel.STEP_OK
    for _ in range(n_steps):
        if level == propulsion.MECHANICAL:
            s = kernel.step_mechanical(buffer, layout, rotor_cmd, servo_cmd, wind, dt, n_sub, home_alt)
        elif level == propulsion.FIRST_ORDER:
            s = kernel.step_first_order(buffer, layout, rotor_cmd, servo_cmd, wind, dt, n_sub, home_alt)
        elif level == propulsion.AVERAGED:
            s = kernel.step_averaged(buffer, layout, rotor_cmd, servo_cmd, wind, dt, n_sub, home_alt)
        else:
            s = kernel.step_switching(buffer, layout, rotor_cmd, servo_cmd, wind, dt, n_sub, home_alt)
        status = max(status, s)
    return status


def _hover_plant(airframe, fidelity):
    trim = find_hover(airframe, None if fidelity == "mechanical" else fidelity)
    plant = Plant(airframe, fidelity)
    plant.reset(trim.state)
    cmd = ActuatorCommands(np.clip(trim.throttles, 0, 1), trim.servo_angles_rad.copy(),
                           trim.rotor_speeds_rad_s.copy() if fidelity == "mechanical" else None)
    rotor_cmd = trim.rotor_speeds_rad_s.copy() if fidelity == "mechanical" else cmd.rotor_throttle
    return plant, cmd, rotor_cmd


def bench_plant(airframe, fidelity: str, seconds: float = 1.0) -> dict:
    plant, cmd, rotor_cmd = _hover_plant(airframe, fidelity)
    servo = cmd.servo_angle_rad if plant.n_servos else np.zeros(1)
    level = propulsion.LEVELS[fidelity]
    # the arguments as Plant.step gives them, so the kernels are the same
    args = (plant._buffer, plant._layout, np.array(rotor_cmd, float), servo, plant.wind_ned, STEP_US * 1e-6, 1,
            plant.home_altitude_m)
    run_steps(level, 10, *args)
    n, elapsed = 100, 0.0
    while elapsed < seconds:
        n *= 2
        t0, cpu0 = time.perf_counter(), time.thread_time()
        run_steps(level, n, *args)
        elapsed, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
    steps_per_s = n / elapsed
    plant.step(cmd, STEP_US)        # compile the Python-level entry before timing it
    m, t0 = max(200, n // 20), time.perf_counter()
    for _ in range(m):
        plant.step(cmd, STEP_US)
    py_rate = m / (time.perf_counter() - t0)
    return {"airframe": airframe.name, "fidelity": fidelity, "steps_per_s": round(steps_per_s),
            "real_time_factor": round(steps_per_s / STEP_RATE_HZ, 1), "python_steps_per_s": round(py_rate),
            "cpu_real_time_factor": round(n / max(cpu, 1e-9) / STEP_RATE_HZ, 1),
            "step_us": STEP_US}


def levels_of(airframe) -> list[str]:
    """Fidelity levels the airframe has data for."""
    out = []
    for level in propulsion.LEVELS:
        try:
            propulsion.build_propulsion(airframe, level)
        except ValueError:
            continue
        out.append(level)
    return out


def bench_all(paths=None, seconds: float = 1.0, lockstep_steps: int = 3000) -> list[dict]:
    """Every airframe at every level; then, per airframe, the PX4 lockstep loop against the fake PX4
    (rows with ``link`` = ``px4_lockstep``, one per CPU placement: the daemon's own microseconds per
    step beside the socket floor, mavlink_bridge/px4_bench.py) and the ArduPilot JSON exchange
    against a lean ArduCopter stand-in (``ardupilot_lockstep``, mavlink_bridge/ardupilot_bench.py)."""
    from mavlink_bridge import ardupilot_bench
    from mavlink_bridge.px4_bench import bench_lockstep
    rows = []
    for path in paths or shipped_airframes():
        airframe = load_airframe(path)
        for level in levels_of(airframe):
            rows.append(bench_plant(airframe, level, seconds))
        if lockstep_steps:
            rows.extend({"link": "px4_lockstep", **row} for row in bench_lockstep(path, lockstep_steps))
            rows.extend({"link": "ardupilot_lockstep", **row}
                        for row in ardupilot_bench.bench_lockstep(path, lockstep_steps))
    return rows
