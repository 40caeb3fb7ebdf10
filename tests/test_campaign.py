"""`sitl campaign`: parameters drawn from the file and seed alone, metrics against a known truth,
4 stand-in flights on a LocalCluster of 2 workers and again on a real `dask scheduler` with two
`dask worker` processes over TCP on 127.0.0.1 (bit-for-bit the same truth logs), --resume, and the
runs that hang or crash recorded with their logs and retried once."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.campaign import CampaignError, load_campaign, run_campaign, truth_metrics
from sitl.flight_test import PROJECT

# side by side (pytest -n 2 --dist loadgroup): one worker, one Dask cluster (a module fixture)
pytestmark = pytest.mark.xdist_group("campaign")

CAMPAIGN = """
[campaign]
name = "ci"
seed = 11
airframes = ["quad_x"]
timeout_s = 200

[autopilot]
kind = "fake_px4"

[flight]
altitude_m = 1.5
hold_s = 0.5
side_m = 1.0

[pass]
hold_error_m = 0.6
max_tilt_deg = 30

[grid]
SIM_WIND_SPD = [0.0, 2.0]

[monte_carlo]
runs = 4
SIM_TURB_W20 = {uniform = [0, 4]}
SIM_WIND_DIR = {choice = [0, 90, 180, 270]}
"SIM_MOT1_EFF@3" = {uniform = [0.85, 1.0]}
"scale:body.inertia_diag_kg_m2" = {normal = [1.0, 0.05]}
"body.mass_kg" = {uniform = [1.4, 1.6]}
"""


# what the Dask test flies: 2 wind speeds x 2 Monte Carlo draws (the 8 of CAMPAIGN cost a minute more
# of the suite and test nothing the 4 do not)
FLOWN = CAMPAIGN.replace("runs = 4", "runs = 2")


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_same_file_and_seed_give_the_same_runs_and_another_seed_others(tmp_path):
    a, b = load_campaign(write(tmp_path, CAMPAIGN)), load_campaign(write(tmp_path, CAMPAIGN, "same.toml"))
    other = load_campaign(write(tmp_path, CAMPAIGN.replace("seed = 11", "seed = 12"), "other.toml"))
    assert len(a.runs) == 8 and [r.axes for r in a.runs] == [r.axes for r in b.runs]
    assert [r.seed for r in a.runs] == [r.seed for r in b.runs]
    assert [r.axes for r in a.runs] != [r.axes for r in other.runs]
    assert len({r.seed for r in a.runs}) == 8
    # grid outer, draws inner; every run its own seed, given to the wind and to the sensors
    assert [r.params["SIM_WIND_SPD"] for r in a.runs] == [0.0] * 4 + [2.0] * 4
    assert all(r.params["SIM_WIND_SEED"] == r.seed for r in a.runs)
    assert all(0 <= r.params["SIM_TURB_W20"] <= 4 and r.params["SIM_WIND_DIR"] in (0, 90, 180, 270) for r in a.runs)
    assert all(r.events == [[3.0, "SIM_MOT1_EFF", r.axes["SIM_MOT1_EFF@3"]]] for r in a.runs)
    assert all(set(r.overrides) == {"scale:body.inertia_diag_kg_m2", "body.mass_kg"} for r in a.runs)
    # draws of the normal distribution scatter about its mean
    scales = [r.axes["scale:body.inertia_diag_kg_m2"] for r in a.runs]
    assert 0.85 < min(scales) and max(scales) < 1.15 and np.std(scales) > 0.005


@pytest.mark.parametrize("change, bad", [
    ('SIM_WIND_SPD = [0.0, 2.0]', "SIM_WIND_SPD = [0.0, 99.0]"),
    ('kind = "fake_px4"', 'kind = "betaflight"'),
    ('"body.mass_kg" = {uniform = [1.4, 1.6]}', '"body.mass_kilograms" = {uniform = [1.4, 1.6]}'),
    ('"body.mass_kg" = {uniform = [1.4, 1.6]}', '"body.mass_kg" = {uniform = [-2, -1]}'),
    ('SIM_TURB_W20 = {uniform = [0, 4]}', 'SIM_TURB_W20 = {gauss = [0, 4]}'),
    ('SIM_TURB_W20 = {uniform = [0, 4]}', 'SIM_NO_SUCH = {uniform = [0, 4]}'),
])
def test_a_bad_campaign_file_names_the_key_and_what_was_expected(tmp_path, change, bad):
    path = write(tmp_path, CAMPAIGN.replace(change, bad))
    with pytest.raises(CampaignError) as e:
        load_campaign(path)
    text = str(e.value)
    assert str(path) in text and bad.split("=")[0].strip().strip('"') in text, text


def test_an_empty_campaign_file_is_refused_not_flown_with_defaults(tmp_path):
    path = write(tmp_path, "")
    with pytest.raises(CampaignError, match=r"campaign: missing section: expected \[campaign\]") as e:
        load_campaign(path)
    assert str(path) in str(e.value)


def test_metrics_of_a_known_trajectory():
    """A made-up truth: rest, climb to 2 m, hold 1 s 0.3 m off, a 4 m square at 2 m with the far side
    0.2 m wide, back, land 0.5 m east of the start; 12 V at 10 A throughout."""
    t = np.arange(0, 20, 0.02)
    n = np.zeros_like(t)
    e = np.zeros_like(t)
    h = np.clip(t - 1, 0, 2)                    # 1..3 s climb
    e[(t >= 3) & (t < 4)] = 0.3                 # hold, 0.3 m off
    leg = (t >= 4) & (t < 14)
    s = (t[leg] - 4) / 2.5                      # four legs of 2.5 s
    corners = np.array([[0, 0], [4, 0], [4, 4.2], [0, 4], [0, 0]])
    k = np.minimum(s.astype(int), 3)
    frac = s - k
    p = corners[k] + (corners[k + 1] - corners[k]) * frac[:, None]
    n[leg], e[leg] = p[:, 0], p[:, 1]
    e[t >= 14] = 0.5 * np.clip(t[t >= 14] - 14, 0, 1)
    h[t >= 15] = np.clip(2 - (t[t >= 15] - 15), 0, 2)
    zero = np.zeros_like(t)
    d = {"time_s": t, "north_m": n, "east_m": e, "down_m": -h - 0.15, "vn_m_s": np.gradient(n, t),
         "ve_m_s": np.gradient(e, t), "vd_m_s": -np.gradient(h, t),
         "qx": np.full_like(t, np.sin(np.radians(10) / 2)), "qy": zero,
         "battery_v": np.full_like(t, 12.0), "battery_a": np.full_like(t, 10.0)}
    m = truth_metrics(d, {"altitude_m": 2.0, "hold_s": 1.0, "side_m": 4.0})
    assert m["hold_error_m"] == pytest.approx(0.3, abs=1e-9)
    assert m["path_error_m"] == pytest.approx(0.2, abs=0.01)
    assert m["landing_error_m"] == pytest.approx(0.5)
    assert m["max_tilt_deg"] == pytest.approx(10.0)
    assert m["energy_used_wh"] == pytest.approx(120.0 * t[-1] / 3600.0)
    assert m["min_battery_v"] == 12.0 and m["sim_time_s"] == pytest.approx(t[-1])


def _truths(out: Path) -> dict[str, bytes]:
    return {p.parts[-3]: p.read_bytes() for p in sorted((out / "runs").glob("*/attempt-*/truth.csv"))}


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """`dask scheduler` and two `dask worker` processes on 127.0.0.1 over TCP, on ports the OS picks
    (the scheduler writes its address into a scheduler file)."""
    from distributed import Client
    where = tmp_path_factory.mktemp("dask")
    scheduler_file = where / "scheduler.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PROJECT), os.environ.get("PYTHONPATH", "")]))
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(scheduler_file)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        end = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < end:
            time.sleep(0.1)
        time.sleep(0.2)
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for k in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--host", "127.0.0.1",
                                           "--nthreads", "1", "--no-dashboard", "--name", f"w{k}",
                                           "--local-directory", str(where / f"w{k}")], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_campaign_on_a_local_cluster_and_on_a_tcp_scheduler_gives_the_same_truth_bit_for_bit(tmp_path, dask_cluster):
    campaign = load_campaign(write(tmp_path, FLOWN))
    local = run_campaign(campaign, tmp_path / "local", workers=2, progress=False, log=lambda s: None)
    remote = run_campaign(campaign, tmp_path / "tcp", scheduler=dask_cluster, progress=False, report=False,
                          log=lambda s: None)
    for rows, out in ((local, tmp_path / "local"), (remote, tmp_path / "tcp")):
        assert len(rows) == 4 and [r["run_id"] for r in rows] == [r.run_id for r in campaign.runs]
        assert all(r["outcome"] == "passed" for r in rows), [(r["run_id"], r["reason"]) for r in rows]
        assert all(r["attempts"] == 1 for r in rows)
        for r in rows:                   # the stand-in flew the standard flight's shape on the plant's truth
            assert 0 <= r["hold_error_m"] < 0.6 and r["path_error_m"] < 1.0 and r["landing_error_m"] < 0.5
            assert r["energy_used_wh"] > 0 and 10.0 < r["min_battery_v"] < 16.9 and r["sim_time_s"] > 5
        table = (out / "results.csv").read_text().splitlines()
        assert len(table) == 5 and table[0].startswith("run_id,airframe,seed,outcome")
        assert len((out / "results.jsonl").read_text().splitlines()) == 4
        assert all((out / "runs" / r["run_id"] / "attempt-1" / "autopilot" / "fake_px4.log").exists() for r in rows)
    # the report (the local campaign's; figures take time, so only once)
    assert (tmp_path / "local" / "report" / "distributions.png").stat().st_size > 10_000
    assert (tmp_path / "local" / "report" / "vs_SIM_TURB_W20.png").exists()
    assert list((tmp_path / "local" / "report").glob("worst-*/trajectory.png"))
    # reproducible: same file and seed, other cluster, other instances and workers: the same truth
    a, b = _truths(tmp_path / "local"), _truths(tmp_path / "tcp")
    assert len(a) == 4 and a == b
    # and the conditions really changed the flights
    assert len(set(a.values())) == 4
    # --resume: the runs already done are skipped, the missing ones flown again, identically
    lines = (tmp_path / "local" / "results.jsonl").read_text().splitlines()
    (tmp_path / "local" / "results.jsonl").write_text("\n".join(lines[:3]) + "\n")
    flown = {r["run_id"] for r in map(json.loads, lines[3:])}
    before = {k: (tmp_path / "local" / "runs" / k / "attempt-1" / "truth.csv").stat().st_mtime_ns for k in a}
    again = run_campaign(campaign, tmp_path / "local", workers=2, resume=True, progress=False, report=False,
                         log=lambda s: None)
    assert len(again) == 4
    after = {k: (tmp_path / "local" / "runs" / k / "attempt-1" / "truth.csv").stat().st_mtime_ns for k in a}
    assert {k for k in a if after[k] != before[k]} == flown
    assert _truths(tmp_path / "local") == b
    with pytest.raises(CampaignError, match="differs"):
        other = load_campaign(write(tmp_path, FLOWN.replace("seed = 11", "seed = 5"), "other.toml"))
        run_campaign(other, tmp_path / "local", workers=2, resume=True, progress=False, log=lambda s: None)


FLAKY = """
[campaign]
name = "flaky"
seed = 3
airframes = ["quad_x"]
timeout_s = 30

[autopilot]
kind = "fake_arducopter"

[flight]
kind = "{flights}:by_index"
speed = 4

[grid]
SIM_WIND_SPD = [0.0, 1.0, 2.0]
"""


def test_a_run_that_hangs_or_crashes_is_recorded_with_its_logs_and_retried_once(tmp_path, dask_cluster):
    flights = Path(__file__).parent / "campaign_flights" / "flights.py"
    path = write(tmp_path, FLAKY.replace("{flights}", str(flights)))
    rows = run_campaign(load_campaign(path), tmp_path / "out", scheduler=dask_cluster, progress=False,
                        log=lambda s: None)
    ok, hung, crashed = rows
    assert ok["outcome"] == "passed" and ok["attempts"] == 1, ok["reason"]
    assert ok["flight.top_m"] > 1.0 and ok["landing_error_m"] < 0.5
    assert hung["outcome"] == "error" and hung["attempts"] == 2 and hung["reason"].startswith("timeout")
    assert hung["earlier_errors"][0].startswith("timeout")
    assert crashed["outcome"] == "error" and crashed["attempts"] == 2 and "exited with 3" in crashed["reason"]
    for r in (hung, crashed):
        for attempt in (1, 2):
            folder = tmp_path / "out" / "runs" / r["run_id"] / f"attempt-{attempt}"
            assert (folder / "autopilot" / "fake_arducopter.log").exists(), folder
            assert (folder / "run.log").exists()


def _processes_mentioning(text: str) -> list[str]:
    found = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline and proc.name != str(os.getpid()):
            found.append(cmdline)
    return found


def test_ctrl_c_stops_the_campaign_and_every_flight_it_started(tmp_path):
    """SIGINT to the campaign's process group (what a terminal's Ctrl-C does) while two flights are
    airborne on a LocalCluster: exit 130, and no daemon or autopilot of it is left running."""
    flights = Path(__file__).parent / "campaign_flights" / "flights.py"
    text = FLAKY.replace("{flights}:by_index", f"{flights}:hang").replace("[0.0, 1.0, 2.0]", "[0.0, 1.0]")
    path = write(tmp_path, text.replace("timeout_s = 30", "timeout_s = 600"))
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PROJECT), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.Popen([sys.executable, "-m", "sitl.cli", "campaign", str(path), "--workers", "2", "--out", str(out),
                          "--shared-logs", "--no-progress"], env=env, start_new_session=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 240
        while time.monotonic() < end:
            logs = list(out.glob("runs/*/attempt-1/autopilot/fake_arducopter.log"))
            if len(logs) == 2 and all("fake ArduCopter" in f.read_text() for f in logs):
                break
            time.sleep(0.5)
        assert len(_processes_mentioning(str(out))) >= 2          # the two daemons (their --log-dir)
        time.sleep(2.0)
        os.killpg(p.pid, signal.SIGINT)
        output, _ = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, output
    assert "interrupted: 2 runs not finished" in output, output
    end = time.monotonic() + 20
    while _processes_mentioning(str(out)) and time.monotonic() < end:
        time.sleep(0.5)
    assert not _processes_mentioning(str(out))
    assert (out / "results.jsonl").exists() is False or not (out / "results.jsonl").read_text().strip()
