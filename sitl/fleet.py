"""`sitl run --count K`: several vehicles from one command, one daemon process each.

Vehicle i runs as `sitl run ... --instance N+i`, so every port shifts the way PX4 (TCP 4560+N) and
ArduPilot (UDP 9002+10N) shift theirs and each has its own monitoring port (15600+N) and sysid
(200+N). One process per vehicle keeps each lockstep loop on its own core-sized slice of the machine
(the Python loops would otherwise share one interpreter lock). SIGINT/SIGTERM to this process stop
them all (each vehicle gets it once).
"""
from __future__ import annotations

import signal
import subprocess
import sys

PER_VEHICLE_OPTIONS = ("--monitor-port", "--sysid", "--log-dir", "--px4-battery-port")


def child_argv(argv: list[str], instance: int) -> list[str]:
    """The `sitl run` arguments of one vehicle: argv without --count and --instance, plus its instance."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
            continue
        name = arg.split("=", 1)[0]
        if name in ("--count", "--instance"):
            skip = "=" not in arg
            continue
        out.append(arg)
    return out + ["--instance", str(instance)]


def run_fleet(argv: list[str], first_instance: int, count: int) -> int:
    """Start `count` vehicles; returns the worst exit code once all have stopped."""
    clash = [o for o in PER_VEHICLE_OPTIONS if any(a.split("=", 1)[0] == o for a in argv)]
    if clash:
        print(f"sitl run --count {count}: {', '.join(clash)} would be the same for every vehicle; "
              f"leave it out (each vehicle gets its own from its instance)", file=sys.stderr)
        return 2
    # each in its own session, so a terminal's Ctrl-C reaches only this process, which passes it on once
    procs = [subprocess.Popen([sys.executable, "-m", "sitl.cli", "run", *child_argv(argv, first_instance + i)],
                              start_new_session=True) for i in range(count)]

    def stop(signum, frame):
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    codes = [p.wait() for p in procs]
    return max(codes, key=abs)
