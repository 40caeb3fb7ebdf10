"""Scripted flight tests from Python: the daemon, a real autopilot SITL, a ground-station client and
the plant's truth, each a small object that cleans up after itself.

    with SimDaemon("tricopter", autopilot="ardupilot") as sim, \\
         ArduCopterSitl(os.environ["SITL_ARDUCOPTER"], "tricopter") as copter:
        ap = AutopilotClient(copter.gcs_url)
        report = fly_standard_flight(ap, sim.monitor())
        assert report.hold_error_m < 1.0

`SimDaemon` runs `sitl run` as a subprocess; `TruthMonitor` reads the plant's truth from the
daemon's monitoring MAVLink system (docs/monitoring.md) and changes its live parameters (wind,
faults); `ArduCopterSitl` and `Px4Sitl` start the autopilots' own SITL builds with this project's
parameter or airframe files, `FakePx4Process` and `FakeArduCopterProcess` the stand-ins that CI
flies instead (each a process of its own, on the ports of its instance: sitl/instances.py);
`fly_standard_flight` is the flight the issues ask for (take off to 10 m, hold 20 s, a four-waypoint
mission, land) measured against the truth. The pytest fixtures are
in sitl/pytest_plugin.py. Every socket is on 127.0.0.1.
"""
from __future__ import annotations

import ctypes
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mavlink_bridge.autopilot_client import AutopilotClient, distance_to_path  # noqa: E402

from .instances import MONITOR_BASE_PORT  # noqa: E402

PROJECT = Path(__file__).resolve().parent.parent
ARDUPILOT_HOME = (-35.363261, 149.165230, 584.0, 0.0)


def die_with_parent() -> None:
    """In the child before exec (preexec_fn): SIGTERM when the thread that started it goes (Linux
    prctl PR_SET_PDEATHSIG), so a killed test or campaign worker leaves no daemon or autopilot behind."""
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)


def on_cpu(number: int) -> None:
    """preexec_fn: die_with_parent, and the child (every thread it starts) on CPU ``number`` only."""
    die_with_parent()
    os.sched_setaffinity(0, {number})


try:
    _PRCTL = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):           # not Linux: children outlive a killed parent
    _PRCTL = None


class _Process:
    """A subprocess whose output is kept (and echoed to a log file) by a reader thread."""

    def __init__(self, argv, cwd=None, env=None, log_path: Path | None = None, cpu: int | None = None):
        self.argv = [str(a) for a in argv]
        self.lines: list[str] = []
        self._log = open(log_path, "w") if log_path else None
        self.proc = subprocess.Popen(self.argv, cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     preexec_fn=die_with_parent if cpu is None else lambda: on_cpu(cpu))
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if self._log:
                self._log.write(line)
                self._log.flush()

    def wait_for_line(self, text: str, timeout_s: float) -> str:
        """The first line holding text. timeout_s counts from the start or from the last compile notice
        (`sitl run` prints one a kernel on a cold numba cache), so the time-out never includes a compile."""
        end, seen = time.monotonic() + timeout_s, 0
        while time.monotonic() < end:
            lines = self.lines[seen:]
            for line in lines:
                if text in line:
                    return line
                if "compil" in line:
                    end = time.monotonic() + timeout_s
            seen += len(lines)
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.argv[0]} exited with {self.proc.returncode}:\n" + "\n".join(self.lines[-20:]))
            time.sleep(0.05)
        raise TimeoutError(f"{self.argv[0]} did not print {text!r} within {timeout_s} s:\n" + "\n".join(self.lines[-20:]))

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(2)
        if self._log:
            self._log.close()
        return self.proc.returncode


class _Managed:
    """A context that runs self.argv in self.workdir while it is entered; output kept in a log."""

    argv: list
    workdir: Path
    env: dict | None = None
    log_name = "process.log"
    ready_line: str | None = None       # wait for this line on entering
    ready_timeout_s = 300.0             # a cold numba cache compiles for minutes on a loaded 2-core machine
    cpu: int | None = None              # run it on this CPU only

    def __enter__(self):
        self._process = _Process(self.argv, cwd=self.workdir, env=self.env, log_path=self.workdir / self.log_name,
                                 cpu=self.cpu)
        if self.ready_line:
            self._process.wait_for_line(self.ready_line, self.ready_timeout_s)
        return self

    def __exit__(self, *exc) -> None:
        if getattr(self, "_process", None):
            self._process.stop()

    @property
    def output(self) -> list[str]:
        return list(self._process.lines) if getattr(self, "_process", None) else []

    @property
    def pid(self) -> int:
        """The process id while it is entered."""
        return self._process.proc.pid

    def wait(self, timeout_s: float) -> int:
        """Its exit code once it has ended by itself (a scripted flight); TimeoutError after timeout_s."""
        try:
            code = self._process.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise TimeoutError(f"{self._process.argv[0]} still running after {timeout_s} s") from None
        self._process._reader.join(2)
        return code


class SimDaemon(_Managed):
    """`sitl run` as a subprocess (one vehicle instance); its log and truth log in log_dir."""

    log_name = "daemon.log"
    ready_line = "listening on"

    def __init__(self, airframe: str, autopilot: str = "px4", instance: int = 0, log_dir: Path | None = None,
                 params: dict[str, float] | None = None, scenario: Path | None = None, extra_args=()):
        self.airframe, self.autopilot, self.instance = airframe, autopilot, instance
        self.log_dir = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="sitl-run-"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.monitor_port = MONITOR_BASE_PORT + instance
        argv = [sys.executable, "-m", "sitl.cli", "run", "--airframe", airframe, "--autopilot", autopilot,
                "--instance", instance, "--log-dir", self.log_dir]
        for name, value in (params or {}).items():
            argv += ["--param", f"{name}={value}"]
        if scenario:
            argv += ["--scenario", scenario]
        self.argv = argv + list(extra_args)
        self.workdir = self.log_dir
        self.env = dict(os.environ, PYTHONPATH=str(PROJECT))
        self._monitor: TruthMonitor | None = None

    def __exit__(self, *exc) -> None:
        if self._monitor:
            self._monitor.close()
        super().__exit__(*exc)

    def monitor(self) -> "TruthMonitor":
        if self._monitor is None:
            self._monitor = TruthMonitor(self.monitor_port)
        return self._monitor


@dataclass
class TruthSample:
    wall_s: float                       # time.monotonic() when it arrived
    time_s: float                       # sim time
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]


class TruthMonitor:
    """Ground-station side of the daemon's monitoring system: the plant's truth and its parameters.
    A reader thread keeps every LOCAL_POSITION_NED and the latest message of each kind."""

    def __init__(self, port: int, host: str = "127.0.0.1"):
        self.conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=254, source_component=191)
        self.samples: list[TruthSample] = []
        self.last: dict[str, object] = {}
        self._stop = threading.Event()
        self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            kind = msg.get_type()
            self.last[kind] = msg
            if kind == "LOCAL_POSITION_NED":
                self.samples.append(TruthSample(time.monotonic(), msg.time_boot_ms * 1e-3, (msg.x, msg.y, msg.z),
                                                (msg.vx, msg.vy, msg.vz)))

    def since(self, wall_s: float) -> list[TruthSample]:
        return [s for s in list(self.samples) if s.wall_s >= wall_s]

    def position(self, timeout_s: float = 5.0) -> tuple[float, float, float]:
        end = time.monotonic() + timeout_s
        while not self.samples:
            if time.monotonic() > end:
                raise RuntimeError("no LOCAL_POSITION_NED from the monitoring system")
            time.sleep(0.05)
        return self.samples[-1].position_ned_m

    def set_param(self, name: str, value: float, timeout_s: float = 5.0) -> float:
        """PARAM_SET; returns the value the daemon answers with (the old one if it refused)."""
        before = self.last.get("PARAM_VALUE")
        self.conn.mav.param_set_send(0, 0, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            msg = self.last.get("PARAM_VALUE")
            if msg is not None and msg is not before and msg.param_id == name:
                return msg.param_value
            time.sleep(0.02)
        raise TimeoutError(f"no PARAM_VALUE for {name}")

    def close(self) -> None:
        self._stop.set()
        self._reader.join(1)
        self.conn.close()


class ArduCopterSitl(_Managed):
    """An ArduCopter SITL binary, started with `--model JSON` and this project's parameter file."""

    log_name = "arducopter.log"

    def __init__(self, binary: str | Path, airframe: str, instance: int = 0, home=ARDUPILOT_HOME,
                 defaults_dir: Path | None = None, speedup: float = 1.0, workdir: Path | None = None):
        self.binary = Path(binary)
        if defaults_dir is None:        # <ardupilot>/build/sitl/bin/arducopter -> <ardupilot>/Tools/...
            defaults_dir = self.binary.resolve().parents[3] / "Tools" / "autotest" / "default_params"
        params = PROJECT / "ardupilot_params" / f"{airframe}.parm"
        for f in (self.binary, defaults_dir / "copter.parm", params):
            if not f.exists():
                raise FileNotFoundError(f)
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="arducopter-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.gcs_port = 14550 + 10 * instance
        self.argv = [self.binary, "--model", "JSON:127.0.0.1", "--speedup", speedup, "-I", instance, "-w",
                     "--home", ",".join(str(h) for h in home),
                     "--defaults", f"{defaults_dir / 'copter.parm'},{params}",
                     "--serial0", f"udpclient:127.0.0.1:{self.gcs_port}"]

    @property
    def gcs_url(self) -> str:
        return f"udpin:127.0.0.1:{self.gcs_port}"


class Px4Sitl(_Managed):
    """A PX4 SITL build (px4_sitl_default) started with one of this project's PX4 airframes.

    The airframe file (`px4/airframes/<number>_<name>`, written by `sitl px4-airframe --write`) is
    copied into the build's ROMFS and selected with PX4_SYS_AUTOSTART; PX4 connects to the daemon on
    TCP 4560 + N. Every instance sends its ground-station stream to the one UDP 14550 (from 18570 + N),
    so the client listens where instance N's API link sends, UDP 14540 + N (from 14580 + N): one port
    per instance, as MAVSDK uses for several vehicles, so flights side by side never share a link."""

    log_name = "px4.log"

    def __init__(self, build_dir: str | Path, airframe: str, instance: int = 0, workdir: Path | None = None,
                 env: dict[str, str] | None = None):
        self.build_dir = Path(build_dir)
        matches = sorted((PROJECT / "px4" / "airframes").glob(f"*_sitl_{airframe}")) or \
            sorted((PROJECT / "px4" / "airframes").glob(f"*_{airframe}"))
        if not matches:
            raise FileNotFoundError(f"no PX4 airframe for {airframe!r} in {PROJECT / 'px4' / 'airframes'}")
        self.airframe_file = matches[0]
        self.autostart = self.airframe_file.name.split("_", 1)[0]
        target = self.build_dir / "etc" / "init.d-posix" / "airframes" / self.airframe_file.name
        partial = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}")
        shutil.copyfile(self.airframe_file, partial)
        os.replace(partial, target)         # atomic: a PX4 starting beside us never reads half a file
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="px4-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.instance = instance
        self.env = dict(os.environ, PX4_SYS_AUTOSTART=self.autostart, **(env or {}))
        self.env.pop("PX4_SIM_MODEL", None)
        self.argv = [self.build_dir / "bin" / "px4", "-d", "-i", instance, "-w", self.workdir, self.build_dir / "etc"]

    @property
    def gcs_url(self) -> str:
        return f"udpin:127.0.0.1:{14540 + self.instance}"


class FakePx4Process(_Managed):
    """The stand-in PX4 (mavlink_bridge/fake_px4.py) with PX4 v1.16's ground-station behaviour
    (mavlink_bridge/fake_px4_gcs.py), as a subprocess: what CI flies the client against instead of
    a PX4 build. Like PX4 instance N it connects to the daemon on TCP 4560 + N, has sysid 1 + N and
    sends its ground-station stream from UDP 18570 + N, to ``gcs_port`` (default 14540 + N, where
    Px4Sitl's client listens too). With ``mission`` = (altitude m, hold s, side m) it flies the
    standard flight on its own, timed by sim time (reproducible), and exits when it has landed."""

    log_name = "fake_px4.log"
    ready_line = "fake PX4"

    def __init__(self, airframe: str, instance: int = 0, gcs_port: int | None = None, workdir: Path | None = None,
                 mission: tuple[float, float, float] | None = None):
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="fake-px4-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.instance = instance
        self.gcs_port = 14540 + instance if gcs_port is None else gcs_port
        self.argv = [sys.executable, "-m", "mavlink_bridge.fake_px4", "--airframe", airframe, "--instance", instance]
        if mission is None:
            self.argv += ["--gcs-port", self.gcs_port]
        else:
            self.argv += ["--mission", "standard", "--flight", ",".join(f"{v:g}" for v in mission)]
        self.env = dict(os.environ, PYTHONPATH=str(PROJECT), PYTHONUNBUFFERED="1")

    @property
    def gcs_url(self) -> str:
        return f"udpin:127.0.0.1:{self.gcs_port}"


class FakeArduCopterProcess(_Managed):
    """The stand-in ArduCopter (mavlink_bridge/fake_ardupilot.py, with fake_copter_gcs.py's ground-station
    side) as a subprocess, on the ports of ArduPilot instance N: JSON to UDP 9002 + 10N, SERIAL0 to
    ``gcs_port`` (default 14550 + 10N, like ArduCopterSitl). With ``flight`` = (altitude m, hold s) it
    climbs, holds and lands on its own, timed by sim time (reproducible), and exits."""

    log_name = "fake_arducopter.log"
    ready_line = "fake ArduCopter"

    def __init__(self, airframe: str, instance: int = 0, gcs_port: int | None = None, workdir: Path | None = None,
                 flight: tuple[float, float] | None = None):
        self.workdir = Path(workdir or tempfile.mkdtemp(prefix="fake-arducopter-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.instance = instance
        self.gcs_port = 14550 + 10 * instance if gcs_port is None else gcs_port
        self.argv = [sys.executable, "-m", "mavlink_bridge.fake_ardupilot", "--airframe", airframe,
                     "--instance", instance]
        self.argv += ["--gcs-port", self.gcs_port] if flight is None else ["--fly", ",".join(f"{v:g}" for v in flight)]
        self.env = dict(os.environ, PYTHONPATH=str(PROJECT), PYTHONUNBUFFERED="1")

    @property
    def gcs_url(self) -> str:
        return f"udpin:127.0.0.1:{self.gcs_port}"


@dataclass
class FlightReport:
    hold_error_m: float                 # largest truth distance from the hover point while holding
    mission_path_error_m: float         # largest truth distance from the commanded polyline
    estimate_path_error_m: float        # the same from the autopilot's own estimate
    landing_error_m: float              # horizontal distance of the touchdown from home
    battery_v_autopilot: float          # what the autopilot reports (BATTERY_STATUS)
    battery_v_plant: float              # the plant's battery after landing (monitoring BATTERY_STATUS)
    battery_mah_plant: float
    statustext: list[str] = field(default_factory=list)


def fly_standard_flight(ap: AutopilotClient, monitor: TruthMonitor, altitude_m: float = 10.0, hold_s: float = 20.0,
                        side_m: float = 20.0, log=print) -> FlightReport:
    """Arm, take off to altitude_m, hold hold_s, fly a four-waypoint square, land; measured against
    the plant's truth (the daemon's LOCAL_POSITION_NED, origin at home)."""
    ap.wait_ready(timeout_s=240)
    ap.arm(timeout_s=180)
    log("armed")
    ap.takeoff(altitude_m, timeout_s=90)
    log(f"at {altitude_m:g} m")
    hover = (0.0, 0.0, -altitude_m)
    start = time.monotonic()
    while time.monotonic() < start + hold_s:
        ap.pump(0.1)
    hold = max(math.dist(s.position_ned_m, hover) for s in monitor.since(start))
    log(f"held {hold_s:g} s, largest error {hold:.2f} m")
    d = -altitude_m
    waypoints = [(side_m, 0.0, d), (side_m, side_m, d), (0.0, side_m, d), (0.0, 0.0, d)]
    start = time.monotonic()
    estimate_error = ap.fly_mission(waypoints, tolerance_m=2.0, timeout_s=300)
    truth_path_error = max(distance_to_path(s.position_ned_m, [hover] + waypoints) for s in monitor.since(start))
    log(f"mission flown, largest truth error {truth_path_error:.2f} m")
    ap.land(timeout_s=180)
    time.sleep(1.0)
    n, e, _ = monitor.position()
    voltage = ap.battery()[0] if "BATTERY_STATUS" in ap.last else math.nan
    plant = monitor.last.get("BATTERY_STATUS")
    plant_v = plant.voltages[0] * 1e-3 if plant else math.nan
    plant_mah = float(plant.current_consumed) if plant else math.nan
    return FlightReport(hold, truth_path_error, estimate_error, math.hypot(n, e), voltage, plant_v, plant_mah,
                        list(ap.statustext))
