"""The daemon's stop line beside a real PX4, idle on the ground: `sitl run --fast AIRFRAME` and PX4
SITL (PX4_SIM_SPEED_FACTOR=50) as `sitl bench --px4-build` starts them, the speed over a window of
wall time, then the daemon stopped and its CPU per step (link, plant, monitoring) printed.

    python tools/px4_stop_line.py --px4-build PX4/build/px4_sitl_default --airframe tricopter --window 30

A longer window than `sitl bench`'s 10 s weighs PX4's boot (counted in the stop line) less. To
compare two trees, run it from each in turn (PYTHONPATH=<tree>): the daemon runs from the tree
that this script imports sitl from.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mavlink_bridge.autopilot_client import AutopilotClient
from sitl.autopilot_bench import _daemon_figures, _Px4Run, _speed, load
from sitl.flight_test import SimDaemon
from sitl.instances import reserve


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--px4-build", required=True, type=Path, help="PX4 SITL build (build/px4_sitl_default)")
    p.add_argument("--airframe", default="tricopter")
    p.add_argument("--window", type=float, default=30.0, help="seconds of wall time measured (default 30)")
    a = p.parse_args(argv)
    if not (a.px4_build / "bin" / "px4").exists():
        print(f"{a.px4_build}: no bin/px4 in it (expected build/px4_sitl_default)", file=sys.stderr)
        return 2
    start = load()
    with reserve("px4") as held:
        with SimDaemon(a.airframe, "px4", held.instance, extra_args=["--fast"]) as daemon:
            with _Px4Run(a.px4_build, a.airframe, held.instance, {"PX4_SIM_SPEED_FACTOR": "50"}):
                gcs = AutopilotClient("udpin:127.0.0.1:14550", timeout_s=120, log=lambda s: None)
                try:
                    gcs.wait_ready(timeout_s=300)
                    speed = _speed(gcs, a.window)
                finally:
                    gcs.close()
            daemon._process.stop()
            link, plant, monitoring, writer = _daemon_figures(daemon)
    if link is None:
        print("no stop line from the daemon:", *daemon.output[-5:], sep="\n  ", file=sys.stderr)
        return 1
    print(f"{a.airframe}: {speed:.1f}x real time idle; CPU per step: link {link:.1f} + plant {plant:.1f} + "
          f"monitoring {monitoring:.1f} = {link + plant + monitoring:.1f} us on the daemon thread, + {writer:.1f} us "
          f"on the monitoring's writer thread; {start} -> {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
