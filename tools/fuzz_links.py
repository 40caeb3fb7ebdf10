"""Long-run byte-level fuzz of the daemon's three ports (sitl/link_fuzz.py; CI runs ~10^5 packets in all).

`python tools/fuzz_links.py [--packets 1000000] [--seed 1] [--port px4 --port monitor --port ardupilot]`
sends that many hostile packets to each port over real sockets on 127.0.0.1, with a well-behaved
autopilot flying between them, and prints per port: packets sent by class, accepted, refused by
reason (as the daemon counts them, against what the protocol says they must be), crashes, wrong
states and how far the vehicle climbed at full throttle afterwards. Exit 1 unless every count adds
up with 0 crashes and 0 wrong states.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.link_fuzz import Daemon, fuzz_ardupilot, fuzz_monitor, fuzz_px4  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--packets", type=int, default=1_000_000, help="hostile packets per port (default 10^6)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--port", action="append", choices=("px4", "monitor", "ardupilot"),
                   help="only these ports (repeatable; default all three)")
    a = p.parse_args(argv)
    ports = a.port or ["px4", "monitor", "ardupilot"]
    reports = []
    if "px4" in ports or "monitor" in ports:
        d = Daemon("px4", "quad_x")
        try:
            if "px4" in ports:
                reports.append(fuzz_px4(d, a.packets, seed=a.seed))
                print(reports[-1].line(), flush=True)
            if "monitor" in ports:
                reports.append(fuzz_monitor(d, a.packets, seed=a.seed + 1))
                print(reports[-1].line(), flush=True)
        finally:
            d.close()
    if "ardupilot" in ports:
        d = Daemon("ardupilot", "tricopter")
        try:
            reports.append(fuzz_ardupilot(d, a.packets, seed=a.seed + 2))
            print(reports[-1].line(), flush=True)
        finally:
            d.close()
    print()
    for r in reports:
        print(f"{r.port}: sent by class {dict(sorted(r.sent.items()))}")
        print(f"{' ' * len(r.port)}  accepted {r.accepted}; refused by reason {dict(sorted(r.refused.items()))} "
              f"(expected {dict(sorted(r.expected_refused.items()))}); crashes {r.crashes}; wrong states "
              f"{r.wrong_states}; {r.total_sent / r.wall_s:.0f} packets/s")
    ok = all(r.adds_up and r.crashes == 0 and r.wrong_states == 0 for r in reports)
    print("all counts add up, 0 crashes, 0 wrong states" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
