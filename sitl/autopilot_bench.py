"""``sitl bench --px4-build DIR --arducopter BIN``: real autopilots, their own physics against ours.

For each build given, in one run: the autopilot with its built-in physics, then with ``sitl run``
for quad_x and the tricopter (its airframe's fidelity, the switching level for the tricopter),
each idle on the ground and hovering (armed, taken off to HOVER_ALTITUDE_M with a pymavlink ground
station, ``mavlink_bridge.autopilot_client``):

- PX4: SIH (``PX4_SIMULATOR=sihsim``, airframe 10040, ``PX4_SIM_SPEED_FACTOR``) against
  ``sitl run --fast`` in lockstep (PX4 gets the same speed factor: it only scales its timeouts).
- ArduCopter: ``--model quad --speedup S`` against ``--model JSON --speedup S`` with ``sitl run``,
  at every SIM_RATE_HZ asked for, the same rate on both sides.
- Both: the autopilot idle against a partner without physics (``--null-simulator`` of
  ardupilot_bench and px4_bench): the link's round trip with a lean Python partner. It is not a
  ceiling: ``sitl run``'s compiled exchange costs less a step and beat it beside ArduCopter on one
  CPU (docs/performance.md, session 12); the ceiling is the autopilot's own CPU a step.

Speed = autopilot boot time advanced (``GLOBAL_POSITION_INT.time_boot_ms``, sim time on both stacks)
over the wall time of a window of ``window_s``. The daemon's CPU per step is its own stop line
(whole run: boot, idle and hover). A build that is not given is skipped with a message.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from mavlink_bridge.autopilot_client import AutopilotClient, AutopilotError
from sitl.flight_test import ARDUPILOT_HOME, PROJECT, Px4Sitl, SimDaemon, _Managed, on_cpu
from sitl.instances import reserve

HOVER_ALTITUDE_M = 5.0
PX4_SIH_AUTOSTART = "10040"        # sihsim_quadx
AIRFRAMES = ("quad_x", "tricopter")
PX4_STEP_US = 4000                 # PX4's lockstep step over the simulator link (HIL_SENSOR at 250 Hz)
STOP_LINE = re.compile(r"stopped after (\d+) steps, ([\d.]+) s of sim time in ([\d.]+) s; "
                       r"CPU per step: link ([\d.]+) us .*plant ([\d.]+) us, monitoring ([\d.]+) us"
                       r".*?\+ ([\d.]+) us on its writer thread")


@dataclass
class Row:
    autopilot: str
    physics: str                   # "built-in" or "sitl run <airframe>"
    rate_hz: int | None            # ArduCopter SIM_RATE_HZ
    idle_speed: float
    hover_speed: float
    link_us: float | None = None   # the daemon's stop line
    plant_us: float | None = None
    monitoring_us: float | None = None
    writer_us: float | None = None  # the monitoring's writer thread (off the step's path)
    note: str = ""


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, every thread) of a running process, from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuShare:
    """The CPU of named processes (every thread) per step_us of sim time over a window of ``_speed``:
    on a 2-core machine that the autopilot nearly fills, the speed is the cores over their sum."""

    def __init__(self, pids: dict[str, int], step_us: float):
        self.pids, self.step_us = pids, step_us
        self.per_step_us: dict[str, float] = {}

    def start(self) -> None:
        self._start = {name: process_cpu_s(pid) for name, pid in self.pids.items()}

    def stop(self, sim_s: float) -> None:
        steps = max(sim_s * 1e6 / self.step_us, 1.0)
        self.per_step_us = {name: (process_cpu_s(pid) - self._start[name]) / steps * 1e6
                            for name, pid in self.pids.items()}

    def __str__(self) -> str:
        return (f"CPU per {self.step_us / 1000:.4g} ms of sim time: "
                + ", ".join(f"{name} {us:.0f} us" for name, us in self.per_step_us.items()))


def _speed(ap: AutopilotClient, window_s: float, cpu: CpuShare | None = None) -> float:
    """Sim time over wall time across window_s (the autopilot's time_boot_ms); ``cpu`` is read over
    the same window."""
    ap.pump(0.5)
    t0, b0 = time.monotonic(), ap.last["GLOBAL_POSITION_INT"].time_boot_ms
    if cpu is not None:
        cpu.start()
    while time.monotonic() < t0 + window_s:
        ap.pump(0.2)
    sim_s = (ap.last["GLOBAL_POSITION_INT"].time_boot_ms - b0) * 1e-3
    if cpu is not None:
        cpu.stop(sim_s)
    return sim_s / (time.monotonic() - t0)


def _measure(url: str, window_s: float, log, cpu: CpuShare | None = None) -> tuple[float, float]:
    """Idle and hover speeds; with ``cpu``, each one's log line gives the processes' CPU a step."""
    said = (lambda: f" ({cpu})") if cpu is not None else (lambda: "")
    ap = AutopilotClient(url, timeout_s=120, log=lambda s: None)
    try:
        ap.wait_ready(timeout_s=300)
        idle = _speed(ap, window_s, cpu)
        log(f"    idle {idle:.1f}x{said()}; arming")
        for attempt in range(5):   # at 20-100x the GCS stream can drop a PARAM_VALUE or COMMAND_ACK: ask again
            try:
                # the auto-disarm on the ground (10 s of sim time) is a fraction of a second of wall time here
                ap.set_param(*(("COM_DISARM_PRFLT", -1.0) if ap.is_px4 else ("DISARM_DELAY", 0.0)))
                if not ap.armed:
                    ap.arm(timeout_s=180)
                ap.takeoff(HOVER_ALTITUDE_M, timeout_s=180)
                break
            except AutopilotError as e:
                log(f"    {e}; again")
        else:                      # the idle figure stands; the row shows no hover figure (nan)
            log("    no take-off after 5 attempts: no hover figure")
            return idle, float("nan")
        hover = _speed(ap, window_s, cpu)
        log(f"    hover {hover:.1f}x{said()}")
        return idle, hover
    finally:
        ap.close()


def _daemon_figures(daemon: SimDaemon) -> tuple[float | None, float | None, float | None, float | None]:
    """The stop line's link, plant and monitoring CPU a step on the daemon thread, and the
    monitoring writer thread's."""
    for line in reversed(daemon.output):
        m = STOP_LINE.search(line)
        if m:
            return float(m.group(4)), float(m.group(5)), float(m.group(6)), float(m.group(7))
    return None, None, None, None


class _ArduCopter(_Managed):
    """arducopter with a model (``quad`` or ``JSON:127.0.0.1``), copter.parm, extra parameter files
    and SIM_RATE_HZ; GCS on UDP. Stopped with SIGKILL (it ignores SIGTERM while waiting for JSON)."""

    log_name = "arducopter.log"

    def __init__(self, binary: Path, model: str, speedup: float, rate_hz: int, instance: int, param_files=(),
                 cpu: int | None = None):
        self.cpu = cpu
        defaults = binary.resolve().parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm"
        if not defaults.exists():
            raise FileNotFoundError(f"{defaults} (expected beside the arducopter build)")
        self.workdir = Path(tempfile.mkdtemp(prefix="bench-arducopter-"))
        rate_file = self.workdir / "rate.parm"
        rate_file.write_text(f"SIM_RATE_HZ {rate_hz}\n")
        self.gcs_port = 14550 + 10 * instance
        self.argv = [binary, "--model", model, "--speedup", speedup, "-I", instance, "-w",
                     "--home", ",".join(str(h) for h in ARDUPILOT_HOME),
                     "--defaults", ",".join(str(f) for f in (defaults, *param_files, rate_file)),
                     "--serial0", f"udpclient:127.0.0.1:{self.gcs_port}"]

    def __exit__(self, *exc) -> None:
        if getattr(self, "_process", None):
            self._process.proc.kill()
            self._process.stop()
        shutil.rmtree(self.workdir, ignore_errors=True)


def bench_arducopter(binary, rates=(1200,), speedup: float = 100.0, window_s: float = 10.0, airframes=AIRFRAMES,
                     cpu: int | None = None, log=print) -> list[Row]:
    """``cpu``: every process of every row (ArduCopter, the partner, ``sitl run --cpu``) on that CPU."""
    binary = Path(binary)
    rows = []
    where = "" if cpu is None else f", all on CPU {cpu}"
    with reserve("ardupilot") as held:              # an instance no other run on this machine uses
        n = held.instance
        gcs = f"udpin:127.0.0.1:{14550 + 10 * n}"
        for rate in rates:
            log(f"ArduCopter --model quad --speedup {speedup:g}, SIM_RATE_HZ {rate} (instance {n}{where})")
            with _ArduCopter(binary, "quad", speedup, rate, n, cpu=cpu) as ap:
                share = CpuShare({"arducopter": ap.pid}, 1e6 / rate)
                rows.append(Row("ArduCopter", "built-in quad", rate, *_measure(gcs, window_s, log, share)))
            log(f"ArduCopter --model JSON --speedup {speedup:g}, SIM_RATE_HZ {rate}, a JSON partner without physics "
                "(the round trip alone)")
            floor = _floor_speed("mavlink_bridge.ardupilot_bench", 9002 + 10 * n,
                                 _ArduCopter(binary, "JSON:127.0.0.1", speedup, rate, n, cpu=cpu), gcs, window_s, log,
                                 cpu=cpu)
            rows.append(Row("ArduCopter", "no-physics partner", rate, floor, float("nan")))
            for airframe in airframes:
                log(f"ArduCopter --model JSON --speedup {speedup:g}, SIM_RATE_HZ {rate}, sitl run {airframe}")
                params = PROJECT / "ardupilot_params" / f"{airframe}.parm"
                pin = [] if cpu is None else ["--cpu", str(cpu)]
                with SimDaemon(airframe, "ardupilot", n, extra_args=pin) as daemon:
                    with _ArduCopter(binary, "JSON:127.0.0.1", speedup, rate, n, [params], cpu=cpu) as ap:
                        share = CpuShare({"arducopter": ap.pid, "daemon": daemon.pid}, 1e6 / rate)
                        idle, hover = _measure(gcs, window_s, log, share)
                    daemon._process.stop()
                    rows.append(Row("ArduCopter", f"sitl run {airframe}", rate, idle, hover, *_daemon_figures(daemon)))
    return rows


def _floor_speed(partner_module: str, port: int, autopilot, url: str, window_s: float, log,
                 cpu: int | None = None) -> float:
    """The autopilot's idle speed against a partner without physics (``python -m partner_module
    --null-simulator port``: ardupilot_bench's or px4_bench's): the link's round trip with next to no
    simulator behind it (it cannot take off: no hover). ``autopilot`` is the
    context manager that runs the autopilot."""
    partner = subprocess.Popen([sys.executable, "-m", partner_module, "--null-simulator", str(port)], cwd=PROJECT,
                               preexec_fn=None if cpu is None else lambda: on_cpu(cpu))
    try:
        with autopilot:
            ap = AutopilotClient(url, timeout_s=120, log=lambda s: None)
            try:
                ap.wait_for("a position report", lambda: "GLOBAL_POSITION_INT" in ap.last, 300)
                ap.pump(10.0)              # past its start-up, as the other rows (wait_ready)
                idle = _speed(ap, window_s)
            finally:
                ap.close()
    finally:
        partner.kill()
        partner.wait()
    log(f"    idle {idle:.1f}x")
    return idle


def bench_px4(build_dir, speed_factor: float = 50.0, window_s: float = 10.0, airframes=AIRFRAMES,
              log=print) -> list[Row]:
    build = Path(build_dir)
    if not (build / "bin" / "px4").exists():
        raise FileNotFoundError(f"{build / 'bin' / 'px4'}: not a PX4 SITL build (px4_sitl_default)")
    url = "udpin:127.0.0.1:14550"
    rows = []
    log(f"PX4 SIH (airframe {PX4_SIH_AUTOSTART}), PX4_SIM_SPEED_FACTOR={speed_factor:g}")
    with reserve("px4") as held:                    # an instance no other run on this machine uses
        n = held.instance
        with _Px4Run(build, None, n, {"PX4_SIMULATOR": "sihsim", "PX4_SYS_AUTOSTART": PX4_SIH_AUTOSTART,
                                      "PX4_SIM_SPEED_FACTOR": f"{speed_factor:g}"}) as px4:
            share = CpuShare({"px4": px4.pid}, PX4_STEP_US)
            rows.append(Row("PX4", "built-in SIH", None, *_measure(url, window_s, log, share)))
        log(f"PX4 lockstep with a partner without physics (the round trip alone; quad_x, instance {n})")
        floor = _floor_speed("mavlink_bridge.px4_bench", 4560 + n,
                             _Px4Run(build, "quad_x", n, {"PX4_SIM_SPEED_FACTOR": f"{speed_factor:g}"}), url,
                             window_s, log)
        rows.append(Row("PX4", "no-physics partner", None, floor, float("nan")))
        for airframe in airframes:
            log(f"PX4 lockstep with sitl run --fast {airframe} (instance {n})")
            with SimDaemon(airframe, "px4", n, extra_args=["--fast"]) as daemon:
                with _Px4Run(build, airframe, n, {"PX4_SIM_SPEED_FACTOR": f"{speed_factor:g}"}) as px4:
                    share = CpuShare({"px4": px4.pid, "daemon": daemon.pid}, PX4_STEP_US)
                    idle, hover = _measure(url, window_s, log, share)
                daemon._process.stop()
                rows.append(Row("PX4", f"sitl run {airframe}", None, idle, hover, *_daemon_figures(daemon)))
    return rows


class _Px4Run(Px4Sitl):
    """Px4Sitl for one of our airframes, or (airframe None) for a built-in one chosen by env."""

    def __init__(self, build: Path, airframe: str | None, instance: int, env: dict[str, str]):
        if airframe is not None:
            super().__init__(build, airframe, instance, env=env)
            return
        self.build_dir, self.instance = build, instance
        self.workdir = Path(tempfile.mkdtemp(prefix="bench-px4-"))
        self.env = dict(os.environ, **env)
        self.env.pop("PX4_SIM_MODEL", None)
        self.argv = [build / "bin" / "px4", "-d", "-i", instance, "-w", self.workdir, build / "etc"]

    def __exit__(self, *exc) -> None:
        super().__exit__(*exc)
        shutil.rmtree(self.workdir, ignore_errors=True)


def load() -> str:
    return "load average " + ", ".join(f"{v:.2f}" for v in os.getloadavg())


def print_rows(rows: list[Row], log=print) -> None:
    log(f"{'autopilot':10s} {'physics':22s} {'rate':>5s} {'idle':>7s} {'hover':>7s} {'ratio idle/hover':>17s} "
        f"{'link us':>8s} {'plant us':>8s} {'monitoring us':>13s} {'writer us':>9s}")
    builtin = {}
    for r in rows:
        if r.physics.startswith("built-in"):
            builtin[(r.autopilot, r.rate_hz)] = r
        ref = builtin.get((r.autopilot, r.rate_hz))
        ratio = "" if ref is None or ref is r else \
            f"{r.idle_speed / ref.idle_speed:.2f} / {r.hover_speed / ref.hover_speed:.2f}"
        fmt = lambda v: "" if v is None else f"{v:.1f}"  # noqa: E731
        log(f"{r.autopilot:10s} {r.physics:22s} {r.rate_hz or '':>5} {r.idle_speed:6.1f}x {r.hover_speed:6.1f}x "
            f"{ratio:>17s} {fmt(r.link_us):>8s} {fmt(r.plant_us):>8s} {fmt(r.monitoring_us):>13s} "
            f"{fmt(r.writer_us):>9s}")


def run(px4_build=None, arducopter=None, rates=(1200,), window_s: float = 10.0, airframes=AIRFRAMES,
        arducopter_cpu: int | None = None, log=print) -> list[Row]:
    """The side-by-side benchmark of every build given; prints the table, returns its rows."""
    rows: list[Row] = []
    log(f"tree {PROJECT} at {git_revision()}; start: {load()}")
    if arducopter is None:
        log("ArduCopter: skipped (no --arducopter BIN given)")
    else:
        rows += bench_arducopter(arducopter, rates, window_s=window_s, airframes=airframes, cpu=arducopter_cpu,
                                 log=log)
    if px4_build is None:
        log("PX4: skipped (no --px4-build DIR given)")
    else:
        rows += bench_px4(px4_build, window_s=window_s, airframes=airframes, log=log)
    log(f"end: {load()}")
    print_rows(rows, log)
    return rows


def git_revision() -> str:
    try:
        return subprocess.run(["git", "-C", str(PROJECT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
    except OSError:
        return "?"
