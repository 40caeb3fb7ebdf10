"""Speed of the drive chain alone: advance_propulsion for an airframe's rotors at each level.

`python tools/bench_propulsion.py [AIRFRAME] [--dt 0.004] [--seconds 20] [--json]` runs the kernel
from a compiled loop (no Python call per step, as in the plant's kernel) at a hover-like throttle
and constant propeller load, and prints the real-time factor per level (simulated s / wall s).
The whole-plant figures are the lead's `sitl bench`; :func:`bench_levels` is what it can call.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

import sitl  # noqa: F401  (before numba: it sets NUMBA_CACHE_DIR, which numba reads when it is imported)
from numba import njit

from sitl import propulsion
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.atmosphere import isa
from sitl.propeller import build_propeller, thrust_torque


@njit(cache=True)
def _run(level, drive_state, battery_state, command, load_coef, dt, steps, drive_params, battery_params, table,
         out):
    for _ in range(steps):
        propulsion.advance_propulsion(level, drive_state, battery_state, command, load_coef, dt, drive_params,
                                      battery_params, table, out)


def bench_levels(airframe, dt: float = 0.004, seconds: float = 20.0, throttle: float = 0.5,
                 levels=("switching", "averaged", "first_order")) -> list[dict]:
    """Real-time factor of advance_propulsion for each level that the airframe supports."""
    prop = build_propeller(airframe)
    rho = isa(0.0)[2]
    w_probe = 500.0
    m_s = thrust_torque(w_probe, 0.0, rho, prop.scalars, prop.speed_rpm, prop.advance_ratio, prop.ct, prop.cp)[1]
    results = []
    for name in levels:
        try:
            model = propulsion.build_propulsion(airframe, name)
        except ValueError:
            continue
        n = model.n_rotors
        ds = propulsion.initial_drive_state(model)
        bs = propulsion.initial_battery_state(model)
        cmd = np.full(n, throttle)
        load = np.full(n, m_s / w_probe ** 2)
        out = np.zeros(2 * n + 4)
        args = (model.drive_params, model.battery_params, model.table, out)
        _run(model.level, ds, bs, cmd, load, dt, int(round(1.0 / dt)), *args)   # compile, spin up 1 s
        steps = int(round(seconds / dt))
        t0 = time.perf_counter()
        _run(model.level, ds, bs, cmd, load, dt, steps, *args)
        wall = time.perf_counter() - t0
        results.append({"fidelity": name, "rotors": n, "dt_s": dt, "simulated_s": steps * dt, "wall_s": wall,
                        "real_time_factor": steps * dt / wall, "us_per_step": 1e6 * wall / steps,
                        "rpm": float(ds[0, 0] * 30.0 / math.pi)})
    return results


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("airframe", nargs="?", default="tricopter")
    ap.add_argument("--dt", type=float, default=0.004)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = bench_levels(load_airframe(resolve_airframe_path(a.airframe)), a.dt, a.seconds)
    if a.json:
        print(json.dumps(res, indent=1))
        return
    for r in res:
        print(f"{r['fidelity']:12s} {r['rotors']} rotors dt {r['dt_s'] * 1e3:.1f} ms: "
              f"{r['real_time_factor']:8.0f}x real time, {r['us_per_step']:7.2f} us/step ({r['rpm']:.0f} rpm)")


if __name__ == "__main__":
    main()
