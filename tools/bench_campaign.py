"""Speed-up of `sitl campaign` with 2 workers against 1 on this machine, for stand-in flights, and
what one run and one Dask task cost (the figures of docs/campaign.md "At scale").

    PYTHONPATH=. python3 tools/bench_campaign.py [--runs 8] [--workers 1,2] [--json]

Each configuration flies the same campaign (fake PX4, quad_x, the standard flight at 1.5 m, hold
0.5 s, a 1 m square, --fast) on a fresh LocalCluster started beforehand; the wall time from the
client's connecting and first submit to its last result (no report figures) is what counts.
Then: the scheduler's own cost per task (no-op tasks through a LocalCluster of 2), the start-up of
the daemon and of the fake PX4 (to the lines they print when ready), and the size of a run's logs.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sitl.campaign import load_campaign, run_campaign  # noqa: E402

CAMPAIGN = """
[campaign]
name = "bench"
seed = 1
timeout_s = 600
[autopilot]
kind = "fake_px4"
[flight]
altitude_m = 1.5
hold_s = 0.5
side_m = 1.0
[monte_carlo]
runs = {runs}
SIM_TURB_W20 = {{uniform = [0, 4]}}
"""


def noop(x):
    return x


def local_cluster(workers: int):
    from distributed import LocalCluster
    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                        host="127.0.0.1", silence_logs=40)


def scheduler_cost(n_tasks: int = 2000) -> float:
    """Seconds of client + scheduler + worker round trip per no-op task, 2 workers, pipelined."""
    from distributed import Client
    with local_cluster(2) as cluster, Client(cluster) as client:
        client.gather(client.map(noop, range(50)))
        start = time.perf_counter()
        client.gather(client.map(noop, range(n_tasks), pure=False))
        return (time.perf_counter() - start) / n_tasks


def run_phases(out: Path) -> dict:
    """Medians over the runs of a campaign folder: wall time, sim time and bytes of logs per run."""
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    logs = [sum(f.stat().st_size for f in (out / r["log_dir"]).rglob("*") if f.is_file()) for r in rows]
    return {"wall_s_per_run": statistics.median(r["wall_time_s"] for r in rows),
            "sim_s_per_run": statistics.median(r["sim_time_s"] for r in rows),
            "log_bytes_per_run": statistics.median(logs)}


def startup_s() -> dict:
    """Wall seconds from starting `sitl run` to its 'listening on' line, and from starting the fake
    PX4 to its first line, once each, on an idle instance."""
    from sitl.flight_test import FakePx4Process, SimDaemon
    from sitl.instances import reserve
    with tempfile.TemporaryDirectory() as tmp, reserve("px4") as held:
        t0 = time.monotonic()
        with SimDaemon("quad_x", instance=held.instance, log_dir=Path(tmp) / "d", extra_args=["--fast"]):
            t1 = time.monotonic()
            with FakePx4Process("quad_x", instance=held.instance, workdir=Path(tmp) / "p"):
                t2 = time.monotonic()
    return {"daemon_startup_s": t1 - t0, "autopilot_startup_s": t2 - t1}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--workers", default="1,2")
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    figures: dict = {"runs": a.runs, "campaigns": []}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(CAMPAIGN.format(runs=a.runs))
        campaign = load_campaign(path)
        for n in (int(w) for w in a.workers.split(",")):
            out = Path(tmp) / f"w{n}"
            with local_cluster(n) as cluster:
                start = time.perf_counter()
                rows = run_campaign(campaign, out, scheduler=cluster.scheduler_address, progress=False, report=False,
                                    log=lambda s: None)
                wall = time.perf_counter() - start
            passed = sum(r["outcome"] == "passed" for r in rows)
            figures["campaigns"].append({"workers": n, "wall_s": wall, "passed": passed, **run_phases(out)})
        base = figures["campaigns"][0]["wall_s"]
        for c in figures["campaigns"]:
            c["speed_up"] = base / c["wall_s"]
    figures.update(startup_s())
    figures["scheduler_s_per_task"] = scheduler_cost()
    if a.json:
        print(json.dumps(figures))
        return 0
    print(f"{a.runs} stand-in flights (fake PX4, quad_x, --fast):")
    for c in figures["campaigns"]:
        print(f"  {c['workers']} worker(s): {c['wall_s']:6.1f} s wall, {c['passed']}/{a.runs} passed, speed-up "
              f"{c['speed_up']:.2f}x; per run {c['wall_s_per_run']:.1f} s wall for {c['sim_s_per_run']:.1f} s sim, "
              f"{c['log_bytes_per_run'] / 1e6:.2f} MB of logs")
    print(f"  start-up: daemon {figures['daemon_startup_s']:.1f} s, fake PX4 {figures['autopilot_startup_s']:.1f} s")
    print(f"  Dask scheduler: {figures['scheduler_s_per_task'] * 1e3:.2f} ms per no-op task (2 workers, pipelined)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
