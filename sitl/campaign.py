"""``sitl campaign CAMPAIGN.toml``: many flights under varied conditions, on every core or a cluster.

A campaign file (docs/campaign.md) names the autopilot, the airframes, the flight and the axes; each
run is one flight in fresh processes (the daemon and the autopilot, on an instance of its own:
sitl/instances.py), its outcome and metrics measured on the plant's truth log. Runs are Dask tasks:
a LocalCluster (one worker per core) unless ``--scheduler`` names a running scheduler. Per run the
task starts ``python -m sitl.campaign --run-one DIR`` and waits for it, so a hung or crashed flight
is killed (its whole process group) and recorded with its logs; the client retries an error once.
"""
from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import importlib
import importlib.util
import io
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .airframe import read_text_file
from .flight_test import PROJECT, die_with_parent

AUTOPILOTS = {"px4": "px4", "fake_px4": "px4", "arducopter": "ardupilot", "fake_arducopter": "ardupilot"}
DISTRIBUTIONS = {"uniform": 2, "normal": 2, "choice": None}
METRICS = ("hold_error_m", "path_error_m", "landing_error_m", "max_tilt_deg", "energy_used_wh",
           "min_battery_v", "sim_time_s", "wall_time_s")
COLUMNS = ("run_id", "airframe", "seed", "outcome", "reason", "attempts") + METRICS
RESULTS_JSONL, RESULTS_CSV, CAMPAIGN_COPY = "results.jsonl", "results.csv", "campaign.toml"
NEAR_M = 0.5                    # "at the hold point": within this of it


class CampaignError(ValueError):
    """A campaign file that cannot run: file, key and what was expected."""


@dataclass
class RunSpec:
    """One flight, everything its process needs (JSON-able: it travels to a worker)."""

    run_id: str
    index: int
    airframe: str
    seed: int
    autopilot: dict
    flight: dict
    params: dict = field(default_factory=dict)          # NAME -> value at t = 0 (--param)
    events: list = field(default_factory=list)          # [time_s, NAME, value] (a scenario file)
    overrides: dict = field(default_factory=dict)       # "section.key[i]" / "scale:section.key" -> value
    axes: dict = field(default_factory=dict)            # axis name -> the value of this run
    limits: dict = field(default_factory=dict)          # metric -> largest value that passes
    timeout_s: float = 300.0
    attempt: int = 1


@dataclass
class Campaign:
    path: Path
    name: str
    seed: int
    runs: list[RunSpec]
    axes: list[str]
    retries: int
    digest: str                 # of the file's bytes: --resume refuses another file


# --- the campaign file ------------------------------------------------------------------------------
def _err(path, key: str, what: str) -> CampaignError:
    return CampaignError(f"{path}: {key}: {what}")


def _axis_kind(path, name: str):
    """('param', NAME, None) | ('at', NAME, T) | ('time', NAME, V) | ('override', KEY, None)."""
    if name.startswith("at:"):
        target, _, value = name[3:].partition("=")
        try:
            return "time", target, float(value)
        except ValueError:
            raise _err(path, name, "expected at:NAME=VALUE (the axis is the sim time of NAME=VALUE)") from None
    if "@" in name:
        target, _, at = name.partition("@")
        try:
            return "at", target, float(at)
        except ValueError:
            raise _err(path, name, "expected NAME@TIME_S") from None
    if name.startswith("SIM_"):
        return "param", name, None
    key = name.removeprefix("scale:")
    if "." not in key:
        raise _err(path, name, "expected a sim parameter (SIM_...), NAME@TIME_S, at:NAME=VALUE, or an airframe "
                   "key section.key, section.key[i] or scale:section.key")
    return "override", name, None


def _draw(path, name: str, spec, rng: np.random.Generator) -> float:
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise _err(path, f"monte_carlo.{name}", f"expected one of {{uniform = [low, high]}}, {{normal = [mean, sd]}}, "
                   f"{{choice = [v1, v2, ...]}}; got {spec!r}")
    kind, args = next(iter(spec.items()))
    if not isinstance(args, list) or not args or (DISTRIBUTIONS[kind] and len(args) != DISTRIBUTIONS[kind]):
        raise _err(path, f"monte_carlo.{name}.{kind}", f"expected a list of {DISTRIBUTIONS[kind] or 'values'}")
    if kind == "uniform":
        return float(rng.uniform(*args))
    if kind == "normal":
        return float(rng.normal(*args))
    return float(args[int(rng.integers(len(args)))])


def _apply_override(data: dict, key: str, value: float, where: str) -> None:
    scale = key.startswith("scale:")
    section, _, rest = key.removeprefix("scale:").partition(".")
    name, _, index = rest.partition("[")
    table = data.get(section)
    if isinstance(table, list):
        raise CampaignError(f"{where}: {key}: [[{section}]] is a list of tables; overrides reach [section] keys")
    if not isinstance(table, dict) or name not in table:
        raise CampaignError(f"{where}: {key}: the airframe has no {section}.{name}")
    old = table[name]
    if index:
        i = int(index.rstrip("]"))
        old[i] = old[i] * value if scale else value
    elif isinstance(old, list):
        if not scale:
            raise CampaignError(f"{where}: {key}: {section}.{name} is a list: use {key}[i] or scale:{key}")
        table[name] = [v * value for v in old]
    else:
        table[name] = old * value if scale else value


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def dump_toml(data: dict) -> str:
    """The few TOML forms an airframe file has: tables, arrays of tables, scalars and lists."""
    out = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, (dict, list)) or
           (isinstance(v, list) and not (v and isinstance(v[0], dict)))]

    def table(prefix, t, header):
        out.append(f"\n{header}")
        for k, v in t.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v, f"[{prefix}.{k}]")
            else:
                out.append(f"{k} = {_toml_value(v)}")

    for k, v in data.items():
        if isinstance(v, dict):
            table(k, v, f"[{k}]")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                table(k, item, f"[[{k}]]")
    return "\n".join(out) + "\n"


def airframe_with_overrides(name: str, overrides: dict, where: str) -> str:
    """The TOML text of a shipped airframe (or file) with the overrides applied, checked by the loader."""
    from .airframe import AirframeError, parse_airframe, resolve_airframe_path
    path = resolve_airframe_path(name)
    with open(path, "rb") as f:
        data = tomllib.load(f)
    data = copy.deepcopy(data)
    for key, value in overrides.items():
        _apply_override(data, key, value, where)
    try:
        parse_airframe(copy.deepcopy(data), f"{path} with {overrides}")
    except AirframeError as e:
        raise CampaignError(f"{where}: airframe overrides {overrides}: {e}") from None
    return dump_toml(data)


def _param_table(airframe: str):
    from .airframe import load_airframe, resolve_airframe_path
    from .plant import Plant
    from .sim_params import build_table
    from .wind import Wind
    return build_table(Plant(load_airframe(resolve_airframe_path(airframe))), Wind())


def load_campaign(path) -> Campaign:
    """Read and check a campaign file; every run's parameters are drawn here, from the seed alone."""
    path = Path(path)
    try:
        text = read_text_file(path)
        doc = tomllib.loads(text)
    except (OSError, ValueError) as e:              # tomllib.TOMLDecodeError is a ValueError
        raise CampaignError(f"{path}: {e}") from None
    known = {"campaign", "autopilot", "flight", "pass", "grid", "monte_carlo"}
    for key in doc:
        if key not in known:
            raise _err(path, key, f"unknown section; expected {sorted(known)}")
    if "campaign" not in doc:               # an empty or wrong file would fly one default run
        raise _err(path, "campaign", "missing section: expected [campaign] with at least airframes "
                   "(docs/campaign.md)")
    c = doc["campaign"]
    seed, name = c.get("seed", 0), c.get("name", path.stem)
    if not isinstance(seed, int) or seed < 0:
        raise _err(path, "campaign.seed", f"expected a whole number >= 0, got {seed!r}")
    airframes = c.get("airframes", ["quad_x"])
    if not isinstance(airframes, list) or not airframes or not all(isinstance(a, str) for a in airframes):
        raise _err(path, "campaign.airframes", "expected a list of airframe names or files")
    from .airframe import resolve_airframe_path
    for a in airframes:
        if not resolve_airframe_path(a).is_file():
            raise _err(path, "campaign.airframes", f"{a!r}: no such airframe (airframes/{a}.toml or a file)")
    timeout_s, retries = float(c.get("timeout_s", 300.0)), int(c.get("retries", 1))

    ap = dict(doc.get("autopilot", {"kind": "fake_px4"}))
    if ap.get("kind") not in AUTOPILOTS:
        raise _err(path, "autopilot.kind", f"expected one of {sorted(AUTOPILOTS)}, got {ap.get('kind')!r}")
    need = {"px4": "build", "arducopter": "binary"}.get(ap["kind"])
    if need and not Path(str(ap.get(need, ""))).exists():
        raise _err(path, f"autopilot.{need}", f"expected the path of the {ap['kind']} "
                   f"{'build/px4_sitl_default folder' if need == 'build' else 'SITL binary'}, got {ap.get(need)!r}")

    flight = {"kind": "standard", "altitude_m": 10.0, "hold_s": 20.0, "side_m": 20.0, "speed": "fast"}
    flight.update(doc.get("flight", {}))
    if flight["kind"] != "standard" and ":" not in flight["kind"]:
        raise _err(path, "flight.kind", "expected \"standard\" or \"module:function\" (or \"file.py:function\")")
    if ":" in flight["kind"] and flight["kind"].split(":")[0].endswith(".py"):
        file, _, fn = flight["kind"].partition(":")
        flight["kind"] = f"{(path.parent / file).resolve()}:{fn}"
    if flight["speed"] != "fast" and not (isinstance(flight["speed"], (int, float)) and flight["speed"] > 0):
        raise _err(path, "flight.speed", "expected \"fast\" or a speed factor > 0")
    limits = dict(doc.get("pass", {}))
    for k in limits:
        if k not in METRICS and not k.startswith("flight."):
            raise _err(path, f"pass.{k}", f"expected a metric: {', '.join(METRICS)}")

    grid = doc.get("grid", {})
    mc = dict(doc.get("monte_carlo", {}))
    draws = mc.pop("runs", 1 if not mc else None)
    if not isinstance(draws, int) or draws < 1:
        raise _err(path, "monte_carlo.runs", "expected the number of draws (a whole number >= 1)")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise _err(path, f"grid.{k}", "expected a list of values")
    axes = ["airframe"] * (len(airframes) > 1) + list(grid) + list(mc)
    kinds = {k: _axis_kind(path, k) for k in list(grid) + list(mc)}
    tables = {a: _param_table(a) for a in airframes}
    runs = []
    for point in itertools.product(airframes, *[grid[k] for k in grid]):
        airframe, values = point[0], dict(zip(grid, point[1:]))
        for _ in range(draws):
            index = len(runs)
            rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
            run = dict(values)
            for k in sorted(mc):
                run[k] = _draw(path, k, mc[k], rng)
            run_seed = int(rng.integers(2 ** 24))
            spec = RunSpec(f"{index:05d}", index, airframe, run_seed, ap, flight, axes=dict(run), limits=limits,
                           timeout_s=timeout_s)
            spec.params["SIM_WIND_SEED"] = run_seed
            for k, v in run.items():
                kind, target, extra = kinds[k]
                where = f"{path}: run {index} ({'grid' if k in grid else 'monte_carlo'}.{k} = {v!r})"
                try:
                    if kind == "override":
                        spec.overrides[target] = float(v)
                        continue
                    value = tables[airframe].check(target, extra if kind == "time" else v)
                except (KeyError, ValueError, TypeError) as e:
                    raise CampaignError(f"{where}: {e}") from None
                if kind == "param":
                    spec.params[target] = value
                elif kind == "at":
                    spec.events.append([extra, target, value])
                else:
                    spec.events.append([float(v), target, value])
            if spec.overrides:
                airframe_with_overrides(airframe, spec.overrides, f"{path}: run {index}")
            runs.append(spec)
    return Campaign(path, name, seed, runs, axes, retries, hashlib.sha256(text.encode()).hexdigest())


# --- one run, in its own process (python -m sitl.campaign --run-one DIR) -----------------------------
def first_session(d: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows up to the first plant reset (sim time going back)."""
    t = d["time_s"]
    back = np.nonzero(np.diff(t) < 0)[0]
    end = back[0] + 1 if len(back) else len(t)
    return {k: v[:end] for k, v in d.items()}


def _polyline_distance(p: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (rows of p) to the polyline through the rows of path."""
    best = np.full(len(p), np.inf)
    for a, b in zip(path[:-1], path[1:]):
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (a + t[:, None] * ab), axis=1))
    return best


def truth_metrics(d: dict[str, np.ndarray], flight: dict) -> dict[str, float]:
    """The metrics of one flight from its truth log (first session). Positions relative to where the
    vehicle rested at the start; the hold window starts when the truth first comes within NEAR_M of
    the hold point below 0.5 m/s and lasts hold_s; the path is what follows until the vehicle is back
    within NEAR_M of the hold point after the square's far corner, against the polyline hold point ->
    square -> hold point (the standard flight)."""
    d = first_session(d)
    t = d["time_s"]
    pos = np.column_stack([d["north_m"], d["east_m"], d["down_m"]])
    pos = pos - pos[0]
    alt, hold_s, side = (float(flight.get(k, 0)) for k in ("altitude_m", "hold_s", "side_m"))
    m = {"sim_time_s": float(t[-1]), "landing_error_m": float(np.hypot(*pos[-1, :2]))}
    qx, qy = d["qx"], d["qy"]
    m["max_tilt_deg"] = float(np.degrees(np.arccos(np.clip(1 - 2 * (qx ** 2 + qy ** 2), -1, 1))).max())
    power = d["battery_v"] * d["battery_a"]
    m["energy_used_wh"] = float(np.sum(0.5 * (power[1:] + power[:-1]) * np.diff(t)) / 3600.0)
    m["min_battery_v"] = float(np.nanmin(d["battery_v"]))
    m["hold_error_m"] = m["path_error_m"] = math.nan
    if alt > 0 and hold_s > 0:
        hover = np.array([0.0, 0.0, -alt])
        err = np.linalg.norm(pos - hover, axis=1)
        speed = np.linalg.norm(np.column_stack([d["vn_m_s"], d["ve_m_s"], d["vd_m_s"]]), axis=1)
        near = np.nonzero((err < NEAR_M) & (speed < 0.5))[0]
        if len(near):
            t0 = t[near[0]]
            m["hold_error_m"] = float(err[(t >= t0) & (t <= t0 + hold_s)].max())
            far = np.nonzero((t > t0 + hold_s) & (np.linalg.norm(pos - [side, side, -alt], axis=1) < 1.0))[0]
            back = np.nonzero((np.arange(len(t)) > far[0]) & (err < NEAR_M))[0] if side > 0 and len(far) else []
            if len(back):
                square = np.array([hover, (side, 0, -alt), (side, side, -alt), (0, side, -alt), hover], float)
                path = (t > t0 + hold_s) & (t <= t[back[0]])
                m["path_error_m"] = float(_polyline_distance(pos[path], square).max())
    return m


def _load_function(kind: str):
    module, _, name = kind.rpartition(":")
    if module.endswith(".py"):
        spec = importlib.util.spec_from_file_location(Path(module).stem, module)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    else:
        mod = importlib.import_module(module)
    return getattr(mod, name)


def standard_client_flight(ap, monitor, run: RunSpec) -> dict:
    """The standard flight flown through the ground-station client (real autopilots)."""
    from .flight_test import fly_standard_flight
    f = run.flight
    report = fly_standard_flight(ap, monitor, altitude_m=f["altitude_m"], hold_s=f["hold_s"], side_m=f["side_m"],
                                 log=lambda s: None)
    return {"hold_error_m": report.hold_error_m, "path_error_m": report.mission_path_error_m,
            "landing_error_m": report.landing_error_m}


def _autopilot(run: RunSpec, instance: int, workdir: Path, scripted: bool):
    from .flight_test import ArduCopterSitl, FakeArduCopterProcess, FakePx4Process, Px4Sitl
    kind, f, name = run.autopilot["kind"], run.flight, run.airframe
    if kind == "fake_px4":
        mission = (f["altitude_m"], f["hold_s"], f["side_m"]) if scripted else None
        return FakePx4Process(name, instance=instance, workdir=workdir, mission=mission)
    if kind == "fake_arducopter":
        flight = (f["altitude_m"], f["hold_s"]) if scripted else None
        return FakeArduCopterProcess(name, instance=instance, workdir=workdir, flight=flight)
    if kind == "px4":
        return Px4Sitl(run.autopilot["build"], name, instance=instance, workdir=workdir)
    return ArduCopterSitl(run.autopilot["binary"], name, instance=instance, workdir=workdir,
                          speedup=float(run.autopilot.get("speedup", 1.0)))


def fly_run(run: RunSpec, workdir: Path) -> dict:
    """Fly one run in workdir (fresh daemon and autopilot processes); the result row."""
    from .flight_test import SimDaemon
    from .instances import reserve
    from .truth_log import read_csv
    from mavlink_bridge.autopilot_client import AutopilotClient

    started = time.monotonic()
    airframe = run.airframe
    if run.overrides:
        airframe = str(workdir / "airframe.toml")
        Path(airframe).write_text(airframe_with_overrides(run.airframe, run.overrides, run.run_id))
    scenario = None
    if run.events:
        scenario = workdir / "scenario.txt"
        scenario.write_text("".join(f"{t:g} {n}={v:g}\n" for t, n, v in sorted(run.events)))
    speed = run.flight["speed"]
    extra = ["--fast"] if speed == "fast" else ["--speed", str(speed)]
    scripted = run.flight["kind"] == "standard" and run.autopilot["kind"].startswith("fake_")
    if run.autopilot["kind"] == "fake_px4":
        extra += ["--lockstep-timeout", "10"]   # it answers every step: never step without it (reproducible)
    result = {"outcome": "error", "reason": ""}
    metrics: dict = {}
    with reserve(AUTOPILOTS[run.autopilot["kind"]]) as held:
        daemon = SimDaemon(airframe, autopilot=AUTOPILOTS[run.autopilot["kind"]], instance=held.instance,
                           log_dir=workdir / "truth", params=run.params, scenario=scenario,
                           extra_args=extra + ["--sensor-seed", str(run.seed)])
        with daemon as sim, _autopilot(run, held.instance, workdir / "autopilot", scripted) as pilot:
            if scripted:
                code = pilot.wait(run.timeout_s)
                text = "\n".join(pilot.output[-5:])
                result = ({"outcome": "passed", "reason": ""} if code == 0 else
                          {"outcome": "failed", "reason": f"autopilot: {pilot.output[-1] if pilot.output else code}"})
                if code not in (0, 1):
                    result = {"outcome": "error", "reason": f"autopilot exited with {code}: {text}"}
            else:
                fn = standard_client_flight if run.flight["kind"] == "standard" else _load_function(run.flight["kind"])
                ap = AutopilotClient(pilot.gcs_url, timeout_s=60, log=lambda s: None)
                try:
                    metrics.update(fn(ap, sim.monitor(), run) or {})
                    result = {"outcome": "passed", "reason": ""}
                except AssertionError as e:
                    result = {"outcome": "failed", "reason": f"flight: {e}"}
                except Exception as e:          # the autopilot refused or timed out: the flight failed
                    result = {"outcome": "failed", "reason": f"flight: {type(e).__name__}: {e}"}
                finally:
                    ap.close()
            if sim._process.proc.poll() is not None:
                result = {"outcome": "error", "reason": "daemon died: " + " | ".join(sim.output[-3:])}
    logs = sorted((workdir / "truth").glob("*/truth.csv"))
    for f in [*(logs[0].parent.iterdir() if logs else []), *(workdir / "truth").glob("*.log")]:
        shutil.move(str(f), workdir / f.name)       # truth/<date>-<airframe>-<N>/*, daemon.log -> the run folder
    shutil.rmtree(workdir / "truth", ignore_errors=True)
    if logs:
        truth = read_csv(workdir / "truth.csv")
        if len(truth["time_s"]) > 1:
            metrics = {**truth_metrics(truth, run.flight), **metrics}
    elif result["outcome"] != "error":
        result = {"outcome": "error", "reason": "no truth log"}
    metrics["wall_time_s"] = time.monotonic() - started
    if result["outcome"] == "passed":
        over = [f"{k} {metrics.get(k, math.nan):.3g} > {v:g}" for k, v in run.limits.items()
                if not metrics.get(k, math.inf) <= v]
        if over:
            result = {"outcome": "failed", "reason": "; ".join(over)}
    return {**result, **{k: float(v) for k, v in metrics.items()}}


def _run_one_main(workdir: Path) -> int:
    run = RunSpec(**json.loads((workdir / "spec.json").read_text()))
    try:
        row = fly_run(run, workdir)
    except Exception as e:
        row = {"outcome": "error", "reason": f"{type(e).__name__}: {e}"}
    (workdir / "result.json").write_text(json.dumps(row))
    return 0


# --- one run, as a Dask task on a worker ---------------------------------------------------------
def execute_run(spec: dict, log_root: str | None) -> dict:
    """Run one flight in a fresh process group under the run's wall-clock timeout. Its logs stay in
    log_root/<run>/attempt-<k> (a folder the workers share) or come back as a .tar.gz in the result."""
    run = RunSpec(**spec)
    base = Path(log_root) if log_root else Path(tempfile.mkdtemp(prefix="sitl-campaign-"))
    workdir = base / run.run_id / f"attempt-{run.attempt}"
    if workdir.exists():
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True)
    (workdir / "spec.json").write_text(json.dumps(asdict(run)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PROJECT), os.environ.get("PYTHONPATH", "")]))
    _compile_untimed(run, env)
    started = time.monotonic()
    with open(workdir / "run.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "sitl.campaign", "--run-one", str(workdir)], env=env,
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                preexec_fn=die_with_parent)
        try:
            code = proc.wait(run.timeout_s)
        except subprocess.TimeoutExpired:
            code = None
        finally:
            _kill_group(proc)
    result_file = workdir / "result.json"
    if code is None:
        row = {"outcome": "error", "reason": f"timeout: not finished after {run.timeout_s:g} s"}
    elif result_file.exists():
        row = json.loads(result_file.read_text())
    else:
        tail = (workdir / "run.log").read_text().strip().splitlines()[-3:]
        row = {"outcome": "error", "reason": f"run process exited with {code}: {' | '.join(tail)}"}
    row.setdefault("wall_time_s", time.monotonic() - started)
    row.update(run_id=run.run_id, attempt=run.attempt, host=os.uname().nodename)
    if not log_root:
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz") as tar:
            tar.add(workdir, arcname=f"{run.run_id}/attempt-{run.attempt}")
        row["logs_tar_gz"] = buf.getvalue()
        shutil.rmtree(base, ignore_errors=True)
    return row


_COMPILED: set[tuple[str, str]] = set()        # (airframe, stack) compiled by this worker process


def _compile_untimed(run: RunSpec, env: dict) -> None:
    """Compile (or load from numba's cache) the plant and link a run's daemon uses, once per worker
    process and outside the run's timeout: the timeout is for the flight, and no timeout may include
    a compile (on a cold cache of a loaded machine that took the first flight of a fresh-clone CI
    run past its 30 s). The cache is on disk, so the run's own daemon then only loads."""
    key = (run.airframe, AUTOPILOTS[run.autopilot["kind"]])
    if key in _COMPILED:
        return
    try:
        subprocess.run([sys.executable, "-m", "sitl.campaign", "--compile", *key], env=env, stdin=subprocess.DEVNULL,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=1800, check=False)
    except subprocess.TimeoutExpired:
        pass                                       # the run itself then says what went wrong
    _COMPILED.add(key)


def _compile_main(airframe_name: str, stack: str) -> int:
    from .airframe import load_airframe, resolve_airframe_path
    from .daemon import make_link
    from .plant import Plant
    airframe = load_airframe(resolve_airframe_path(airframe_name))
    plant = Plant(airframe)
    plant.warm_up()
    # both links step this plant in one compiled exchange: compiled here with it
    make_link(stack, airframe, port=0, plant=plant, log=lambda s: None).close()      # codec, sensors, exchange
    return 0


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the run's process group (its daemon and autopilot too), SIGKILL after 10 s."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        except ProcessLookupError:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)         # whatever of the group is left
    except (ProcessLookupError, PermissionError):
        pass


# --- the client ------------------------------------------------------------------------------------
def _client(workers: int | None, scheduler: str | None):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise CampaignError("sitl campaign needs Dask distributed: pip install -e \".[campaign]\"") from None
    if scheduler:
        return Client(scheduler, timeout=30), None
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                           dashboard_address="127.0.0.1:0", host="127.0.0.1", silence_logs=40)
    return Client(cluster), cluster


def _done_runs(out: Path, campaign: Campaign) -> dict[str, dict]:
    copy_ = out / CAMPAIGN_COPY
    if not copy_.exists():
        raise CampaignError(f"--resume {out}: no {CAMPAIGN_COPY} there (not a campaign folder)")
    if hashlib.sha256(copy_.read_bytes()).hexdigest() != campaign.digest:
        raise CampaignError(f"--resume {out}: its {CAMPAIGN_COPY} differs from {campaign.path}; "
                            f"resume with the same file, or start a new --out")
    rows = {}
    if (out / RESULTS_JSONL).exists():
        for line in (out / RESULTS_JSONL).read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                rows[row["run_id"]] = row
    return rows


def run_campaign(campaign: Campaign, out: Path, *, workers: int | None = None, scheduler: str | None = None,
                 resume: bool = False, shared_logs: bool = False, progress: bool = True, report: bool = True,
                 log=print) -> list[dict]:
    """Every run of the campaign not yet in out/results.jsonl; returns all rows (old and new)."""
    out.mkdir(parents=True, exist_ok=True)
    done = _done_runs(out, campaign) if resume else {}
    if not resume:
        for name in (RESULTS_JSONL, RESULTS_CSV):
            (out / name).unlink(missing_ok=True)
        shutil.copyfile(campaign.path, out / CAMPAIGN_COPY)
    todo = [r for r in campaign.runs if r.run_id not in done]
    by_id = {r.run_id: r for r in campaign.runs}
    log(f"campaign {campaign.name}: {len(campaign.runs)} runs, {len(done)} already done, {len(todo)} to fly; "
        f"results in {out}")
    rows = dict(done)
    if not todo:
        return _finish(campaign, out, rows, log, report)
    client, cluster = _client(workers, scheduler)
    from distributed import as_completed
    from tqdm import tqdm
    log(f"dask: {len(client.scheduler_info()['workers'])} workers; dashboard {client.dashboard_link}")
    log_root = str((out / "runs").resolve()) if shared_logs else None
    errors: dict[str, list[str]] = {}
    bar = tqdm(total=len(todo), unit="run", disable=not progress, dynamic_ncols=True)
    failed = 0

    def submit(run: RunSpec):
        key = f"run-{run.run_id}-{run.attempt}-{campaign.digest[:8]}"
        return client.submit(execute_run, asdict(run), log_root, key=key, pure=False, retries=0)

    futures = as_completed([submit(r) for r in todo])
    running = set(r.run_id for r in todo)
    try:
        for fut in futures:
            run_id = fut.key.split("-")[1]
            run = by_id[run_id]
            try:
                row = fut.result()
            except Exception as e:              # the worker died, or the task could not run there
                row = {"outcome": "error", "reason": f"worker: {type(e).__name__}: {e}", "run_id": run_id,
                       "attempt": run.attempt}
            tar = row.pop("logs_tar_gz", None)
            if tar:
                with tarfile.open(fileobj=io.BytesIO(tar), mode="r:gz") as t:
                    t.extractall(out / "runs", filter="data")
            if row["outcome"] == "error" and run.attempt <= campaign.retries:
                errors.setdefault(run_id, []).append(row["reason"])
                by_id[run_id] = retry = RunSpec(**{**asdict(run), "attempt": run.attempt + 1})
                futures.add(submit(retry))
                continue
            running.discard(run_id)
            row = _row(run, row, errors.get(run_id, []))
            rows[run_id] = row
            with open(out / RESULTS_JSONL, "a") as f:
                f.write(json.dumps(row) + "\n")
            failed += row["outcome"] != "passed"
            bar.update(1)
            bar.set_postfix(failed=failed, running=min(len(running), len(client.scheduler_info()["workers"])))
    except (KeyboardInterrupt, SystemExit):      # Ctrl-C (`python -m sitl.cli` turns a signal into SystemExit)
        client.cancel(list(futures.futures))     # queued runs are dropped; a remote worker ends its current one
        log(f"\ninterrupted: {len(running)} runs not finished (they are not recorded; --resume {out} flies them)")
        raise
    finally:
        bar.close()
        client.close()
        if cluster is not None:
            cluster.close()
    return _finish(campaign, out, rows, log, report)


def _row(run: RunSpec, row: dict, earlier_errors: list[str]) -> dict:
    out = {"run_id": run.run_id, "airframe": run.airframe, "seed": run.seed, "outcome": row["outcome"],
           "reason": row.get("reason", ""), "attempts": run.attempt, "earlier_errors": earlier_errors,
           "host": row.get("host", ""), "log_dir": f"runs/{run.run_id}/attempt-{run.attempt}"}
    out.update({k: row.get(k, math.nan) for k in METRICS})
    out.update({k: v for k, v in row.items() if k not in out and k not in ("attempt",)})
    out["axes"] = run.axes
    return out


def _finish(campaign: Campaign, out: Path, rows: dict, log, report: bool = True) -> list[dict]:
    ordered = [rows[r.run_id] for r in campaign.runs if r.run_id in rows]
    with open(out / RESULTS_CSV, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(COLUMNS) + campaign.axes)
        for row in ordered:
            axes = {"airframe": row["airframe"], **row["axes"]}
            w.writerow([row.get(c, "") for c in COLUMNS] + [axes.get(a, "") for a in campaign.axes])
    log(summary(ordered))
    if not report:
        return ordered
    try:
        figures = write_report(ordered, campaign.axes, out)
        log(f"report: {len(figures)} figures in {out / 'report'}")
    except Exception as e:                  # figures are a convenience: never lose the table to them
        log(f"report: not written ({type(e).__name__}: {e})")
    return ordered


def summary(rows: list[dict]) -> str:
    counts = {k: sum(r["outcome"] == k for r in rows) for k in ("passed", "failed", "error")}
    lines = [f"{len(rows)} runs: {counts['passed']} passed, {counts['failed']} failed, {counts['error']} error"]
    lines.append(f"  {'metric':18s} {'min':>9s} {'median':>9s} {'max':>9s}  worst run")
    for m in METRICS:
        v = np.array([r.get(m, math.nan) for r in rows], float)
        ok = np.isfinite(v)
        if ok.any():
            worst = rows[int(np.nanargmax(np.where(ok, v, -np.inf)))]["run_id"]
            lines.append(f"  {m:18s} {v[ok].min():9.3f} {np.median(v[ok]):9.3f} {v[ok].max():9.3f}  {worst}")
    for r in rows:
        if r["outcome"] != "passed":
            lines.append(f"  {r['run_id']} {r['outcome']}: {r['reason']}")
    return "\n".join(lines)


def worst_runs(rows: list[dict], k: int = 3) -> list[dict]:
    """Errors and failures first, then the largest hold, path and landing errors."""
    def badness(r):
        rank = {"error": 2, "failed": 1}.get(r["outcome"], 0)
        return (rank, max((r.get(m, 0.0) for m in ("hold_error_m", "path_error_m", "landing_error_m")
                           if math.isfinite(r.get(m, math.nan))), default=0.0))
    return sorted(rows, key=badness, reverse=True)[:k]


def write_report(rows: list[dict], axes: list[str], out: Path) -> list[Path]:
    """PNGs in out/report: each metric's distribution, each metric against each axis, and the
    sitl plot figures of the worst runs."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plot import plot_log
    report = out / "report"
    report.mkdir(exist_ok=True)
    written = []
    metrics = [m for m in METRICS if any(math.isfinite(r.get(m, math.nan)) for r in rows)]
    colours = {"passed": "tab:green", "failed": "tab:orange", "error": "tab:red"}
    n = len(metrics)
    fig, axs = plt.subplots((n + 3) // 4, 4, figsize=(14, 3.2 * ((n + 3) // 4)), squeeze=False)
    for ax, m in zip(axs.flat, metrics):
        v = [r[m] for r in rows if math.isfinite(r.get(m, math.nan))]
        ax.hist(v, bins=min(30, max(5, len(v) // 2)), color="tab:blue")
        ax.set_xlabel(m)
        ax.set_ylabel("runs")
    for ax in list(axs.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(report / "distributions.png", dpi=100)
    plt.close(fig)
    written.append(report / "distributions.png")
    for axis in axes:
        x = [r["airframe"] if axis == "airframe" else r["axes"].get(axis) for r in rows]
        labels = sorted(set(map(str, x))) if axis == "airframe" else None
        fig, axs = plt.subplots((n + 3) // 4, 4, figsize=(14, 3.2 * ((n + 3) // 4)), squeeze=False)
        for ax, m in zip(axs.flat, metrics):
            xs = [labels.index(str(v)) for v in x] if labels else x
            ax.scatter(xs, [r.get(m, math.nan) for r in rows], c=[colours[r["outcome"]] for r in rows], s=14)
            ax.set_xlabel(axis)
            ax.set_ylabel(m)
            if labels:
                ax.set_xticks(range(len(labels)), labels)
        for ax in list(axs.flat)[n:]:
            ax.axis("off")
        fig.tight_layout()
        name = "vs_" + "".join(c if c.isalnum() or c in "._-" else "_" for c in axis) + ".png"
        fig.savefig(report / name, dpi=100)
        plt.close(fig)
        written.append(report / name)
    for r in worst_runs(rows):
        log_dir = out / r["log_dir"]
        if (log_dir / "truth.csv").exists():
            try:
                written += plot_log(log_dir, report / f"worst-{r['run_id']}")
            except ValueError:
                pass
    return written


# --- the command ---------------------------------------------------------------------------------
def add_campaign_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("campaign", help="campaign file (TOML, docs/campaign.md)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: one per core)")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="a running Dask scheduler, tcp://HOST:8786 (dask scheduler / dask worker)")
    p.add_argument("--out", default=None, help="results folder (default campaigns/<name>)")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the campaign in DIR: skip runs done")
    p.add_argument("--shared-logs", action="store_true",
                   help="workers write logs straight into the results folder (it must be shared with them); "
                        "default: each run's logs come back to this machine with its result")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def campaign_command(args) -> int:
    try:
        campaign = load_campaign(args.campaign)
        out = Path(args.resume or args.out or Path("campaigns") / campaign.name)
        rows = run_campaign(campaign, out, workers=args.workers, scheduler=args.scheduler,
                            resume=args.resume is not None, shared_logs=args.shared_logs,
                            progress=not args.no_progress)
    except CampaignError as e:
        print(f"sitl campaign: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except SystemExit as e:                       # a stop signal, as SystemExit(128 + signal) from sitl.cli
        return e.code if isinstance(e.code, int) else 130
    return 0 if all(r["outcome"] == "passed" for r in rows) else 1


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--run-one":
        sys.exit(_run_one_main(Path(sys.argv[2])))
    if len(sys.argv) == 4 and sys.argv[1] == "--compile":
        sys.exit(_compile_main(sys.argv[2], sys.argv[3]))
    parser = argparse.ArgumentParser(prog="python -m sitl.campaign")
    add_campaign_arguments(parser)
    sys.exit(campaign_command(parser.parse_args()))
