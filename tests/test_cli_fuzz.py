"""CLI fuzz (issue 13): every option of every `sitl` subcommand (read from the argparse parsers of
sitl/cli.py, so a new option is fuzzed too) with nonsense values - negative, huge, NaN, inf, empty,
non-UTF-8 paths, directories, /dev/zero - never gives a traceback: a message and exit 2 (exit 1 where
the value is a file the command reports on, exit 0 where the value is valid).

The cases run in-process (``sitl.cli.main``) in one driver subprocess (this file run as a script)
under a timeout, so a value that hangs fails the test instead of the suite; a `sitl run` that a
value does not stop is stopped by SIGTERM after a few seconds and counts as accepted (exit 0). A
sample runs as real `python -m sitl.cli` subprocesses too."""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAND_CSV = ROOT.parent / "shared" / "data" / "thrust_stand" / "a1_11.csv"
NUMBERS = ["-1", "0", "-0.0", "1e309", "99999999999999999999", "nan", "inf", "-inf", "", "x"]
# {} is replaced by the case's scratch folder
PATHS = ["", "{}", "{}/latin1-\udcff.toml", "/dev/zero", "{}/missing.toml", "{}/latin1.toml", "-1", "nan"]
ACCEPTED_RUN_WAIT_S = 0.3
# options whose nonsense a program may accept and run with: only fuzzed where the run is stopped
RUNS_IF_ACCEPTED = {"demo": {"--log-dir", "--monitor-host"}}
BASE = {"run": ["--airframe", "quad_x", "--monitor-port", "0", "--fast"],
        "demo": ["--airframe", "quad_x", "--monitor-port", "0", "--no-log", "--fast"],
        "trim": [], "bench": ["--no-lockstep", "--airframe=quad_x", "--seconds=0.01"], "thrust-stand": [], "params": [], "plot": ["{}"],
        "px4-airframe": [], "ardupilot-params": ["--check"], "airframe check": ["quad_x"],
        # options as --name=value, so that a fuzzed positional keeps them (and _without drops them)
        "campaign": [],
        "calibrate": [str(STAND_CSV), "--kv=2600", "--poles=14", "--diameter-m=0.127", "--out={}/out.toml"]}


def _commands(parser: argparse.ArgumentParser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*prefix, name))
            return
    yield " ".join(prefix), parser


def cases(scratch: str, free_instance: int) -> list[dict]:
    from sitl.cli import build_parser
    out = []
    for command, parser in _commands(build_parser()):
        base = [a.replace("{}", scratch) for a in BASE[command]]
        if command == "run":
            base += ["--instance", str(free_instance)]
        for action in parser._actions:
            if action.nargs == 0 or isinstance(action, argparse._HelpAction):
                continue                               # flags take no value
            numeric = action.type in (int, float) or getattr(action.type, "numeric", False)
            values = NUMBERS if numeric else NUMBERS + [p.replace("{}", scratch) for p in PATHS]
            if action.choices:
                values = ["", "nonsense", "-1"]
            for value in values:
                if value in ("0", "-0.0") and command != "run":
                    continue                           # often valid: would run a benchmark or a flight
                if action.option_strings:
                    option = action.option_strings[-1]
                    if option in RUNS_IF_ACCEPTED.get(command, ()):
                        continue
                    rest = _without(base, option)
                    argv = [*command.split(), *rest, f"{option}={value}"]
                else:                                  # a positional: replaces the base's
                    option = action.dest
                    argv = [*command.split(), *[a for a in base if a.startswith("--")], value]
                out.append({"command": command, "option": option, "value": value, "argv": argv,
                            "numeric": numeric or bool(action.choices)})
    return out


def _without(base: list[str], option: str) -> list[str]:
    out, skip = [], False
    for a in base:
        if skip:
            skip = False
        elif a == option:
            skip = True
        elif a.startswith(option + "="):
            continue
        else:
            out.append(a)
    return out


def _stop_once_listening(std: io.StringIO, done: threading.Event) -> None:
    """SIGTERM to this process once the daemon of the case listens (an accepted value), never
    during its start-up: a stop there ends a real daemon, but would leave this process's numba
    half-way through loading the kernel."""
    deadline = time.monotonic() + 120.0
    while not done.wait(0.05) and time.monotonic() < deadline:
        if "listening on" in std.getvalue():
            time.sleep(ACCEPTED_RUN_WAIT_S)
            if not done.is_set():
                os.kill(os.getpid(), signal.SIGTERM)
            return


def drive(case_file: str) -> None:
    """Run each case in-process; one JSON line per case on stdout."""
    from sitl.cli import main
    signal.signal(signal.SIGTERM, signal.SIG_IGN)          # a stop timer firing between cases
    for case in json.loads(Path(case_file).read_text()):
        print(json.dumps({"start": case["argv"]}), flush=True)
        started = time.monotonic()
        err, std = io.StringIO(), io.StringIO()
        done = threading.Event()
        if case["command"] == "run":                       # accepted: the daemon runs until stopped
            threading.Thread(target=_stop_once_listening, args=(std, done), daemon=True).start()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
                try:
                    code = main(case["argv"])
                except SystemExit as e:
                    code = e.code if isinstance(e.code, int) else 1
            crash = None
        except BaseException as e:                         # an uncaught exception: the bug this looks for
            code, crash = None, f"{type(e).__name__}: {e}"
        finally:
            done.set()
        print(json.dumps({**case, "code": code, "crash": crash, "stderr": err.getvalue()[-400:],
                          "stdout_traceback": "Traceback" in std.getvalue(),
                          "wall_s": round(time.monotonic() - started, 3)}), flush=True)


def _run_driver(workdir: Path, selected: list[dict], timeout_s: float) -> list[dict]:
    """The driver over selected cases in workdir; on a hang, the case it hangs in is the failure."""
    workdir.mkdir()
    (workdir / "cases.json").write_text(json.dumps(selected))
    with open(workdir / "out.jsonl", "wb") as out, open(workdir / "err.txt", "wb") as err:
        proc = subprocess.Popen([sys.executable, __file__, "cases.json"], cwd=workdir, stdout=out, stderr=err,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    lines = [json.loads(line) for line in (workdir / "out.jsonl").read_text(errors="replace").splitlines()
             if line.startswith("{")]
    results = [r for r in lines if "code" in r]
    assert len(results) == len(selected), (proc.returncode, (workdir / "err.txt").read_text(errors="replace")[-3000:],
                                           "last case started:", lines[-1:])
    return results


WARM_UP = """
from mavlink_bridge.px4 import Px4Link
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.plant import Plant
airframe = load_airframe(resolve_airframe_path("quad_x"))
Plant(airframe).warm_up()
Px4Link(airframe, port=0, log=lambda s: None).close()
"""


def _compile_first() -> None:
    """Compile (or load) what the cases run - the plant kernel, the PX4 codec - before the drivers'
    time-outs start: on a cold cache of a loaded 2-core machine that takes minutes, and a time-out
    must catch a hang, not a compile."""
    subprocess.run([sys.executable, "-c", WARM_UP], cwd=ROOT, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})


def _scratch(tmp_path) -> str:
    d = tmp_path / "scratch"
    d.mkdir()
    (d / "latin1.toml").write_bytes('[airframe]\nname = "\xe9"\n'.encode("latin-1"))
    (d / os.fsdecode(b"latin1-\xff.toml")).write_bytes(b"[airframe]\nname = 1\n")
    return str(d)


def test_every_option_of_every_subcommand_with_nonsense_gives_a_message_not_a_traceback(tmp_path, sitl_instances):
    scratch = _scratch(tmp_path)
    first, second = sitl_instances.free("px4"), sitl_instances.free("px4")
    all_cases = cases(scratch, first)
    assert {c["command"] for c in all_cases} >= {"run", "demo", "trim", "bench", "airframe check", "plot"}
    assert len(all_cases) > 300
    halves = [all_cases[0::2], cases(scratch, second)[1::2]]         # two drivers, one per core
    _compile_first()
    results: list = []
    failures: list = []

    def drive_half(k):
        try:
            results.extend(_run_driver(tmp_path / f"driver{k}", halves[k], 240.0))
        except AssertionError as e:
            failures.append(e)

    threads = [threading.Thread(target=drive_half, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not failures, failures
    assert len(results) == len(all_cases)
    bad = [r for r in results if r["crash"] or r["stdout_traceback"] or "Traceback" in r["stderr"]
           or r["code"] not in (0, 1, 2) or (r["numeric"] and r["code"] != 2 and r["value"] not in ("0", "-0.0"))
           or (r["code"] in (1, 2) and not r["stderr"].strip())]
    assert not bad, json.dumps(bad[:10], indent=1)
    by_code = {k: sum(r["code"] == k for r in results) for k in (0, 1, 2)}
    print(f"CLI fuzz: {len(results)} cases, exit codes {by_code}, 0 tracebacks")


def test_a_sample_as_real_subprocesses(tmp_path):
    scratch = _scratch(tmp_path)
    argvs = [["run", "--airframe", "quad_x", "--speed", "1e-300"],
             ["run", "--airframe", "quad_x", "--autopilot", "ardupilot", "--instance", "7000"],
             ["run", "--airframe", "quad_x", "--count", "-1"],
             ["run", "--airframe", os.fsdecode(b"/nonexistent/\xff.toml")],
             ["airframe", "check", "/dev/zero", scratch, f"{scratch}/latin1.toml"],
             ["trim", "--airframe", scratch], ["demo", "--speed", "nan"]]
    procs = [subprocess.Popen([sys.executable, "-m", "sitl.cli", *a], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, env={**os.environ, "PYTHONPATH": str(ROOT)}) for a in argvs]
    for argv, p in zip(argvs, procs):
        out, _ = p.communicate(timeout=120)
        text = out.decode(errors="replace")
        assert p.returncode in (1, 2) and "Traceback" not in text and text.strip(), (argv, p.returncode, text)


if __name__ == "__main__":
    drive(sys.argv[1])
