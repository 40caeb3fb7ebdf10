"""Everything the daemon runs beside the autopilot link: sim parameters, scenario, wind, monitoring
link and truth log, behind one ``on_step`` callback for ``sitl.daemon.run_loop``.

    monitoring = attach_monitoring(plant, args, home=home, link=link)
    run_loop(plant, link, pacer, on_step=monitoring)
    monitoring.close()

After the plant has stepped (daemon thread): parameter changes received over MAVLink are applied,
due scenario events are applied, the wind for the next step is computed and handed to
``plant.set_wind``, the monitoring stream is sent and the truth log written. Not every step:
``next_due_us`` is the sim time of the next thing to do (a stream or truth-log row due at its rate, a
scenario event, the poll for parameters set over MAVLink every PARAM_POLL_US), and the daemon loop
calls in only from then on (and after a reset), so the streams and the log hold exactly what they
held when this ran every step. Gusts or turbulence change the wind every step: then it runs every
step; a steady wind changes only with a parameter, so it is computed and set again only on a call
that applied one (or a scenario event, or after a reset).

Unpaced beside PX4 the daemon loop does not end the link's compiled run at each of those times: the
run keeps each step's plant in a snapshot ring (sitl.snapshots) and ends at ``next_wake_us`` (the
first call, gusts, a scenario event), at a full ring, or one step after a PARAM_SET or command came
in over MAVLink (``wake_with``: the receiver thread sets the ring's flag, and no parameter poll is
due then); ``take_snapshot`` then sends and writes, for each due step but the last, what a call at
that step would have. While the ring is kept, the sending and writing (the streams' packing, the
.tlog and the CSV rows: most of a call's time) runs on a writer thread of its own, in step order,
while the daemon thread serves the next steps in compiled code (which holds no GIL): the daemon
thread only takes the readout and works out what is due (``_Writer``).
"""
from __future__ import annotations

import argparse
import ipaddress
import os
import queue
import socket
import threading
import time

from . import options
from .truth_log import DEFAULT_MAX_MB, TruthLog, make_log_dir
from .wind import Wind

DEFAULT_LOG_BASE = "runs"           # ignored by git (.gitignore)
KEY_ENV = "SITL_MONITOR_KEY"
PARAM_POLL_US = 20_000              # sim time within which a PARAM_SET over MAVLink takes effect
WRITER_BACKLOG = 1000               # steps handed to the writer thread and not yet written, at most
                                    # (20 s of sim time at 50 Hz): beyond it the daemon thread waits
NEVER_US = 2 ** 62


def add_monitoring_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sitl run`` and ``sitl demo`` for monitoring, parameters, scenario and logs."""
    g = p.add_argument_group("monitoring, sim parameters and logs")
    g.add_argument("--monitor-port", type=options.port_or_zero, default=None,
                   help="UDP port of the monitoring MAVLink system (default 15600 + instance; 0: any free port)")
    g.add_argument("--monitor-host", type=options.ipv4_host, default="127.0.0.1",
                   help="address it binds (default 127.0.0.1; another one needs a signing key or --monitor-insecure)")
    g.add_argument("--monitor-key-file", type=options.nonempty, default=None, metavar="PATH",
                   help=f"sign the monitoring link (MAVLink 2 signing) with the SHA-256 of the passphrase on the first "
                        f"line of PATH (as MAVProxy's `signing setup`; or the passphrase in ${KEY_ENV}): unsigned "
                        f"PARAM_SET and commands are then refused (docs/monitoring.md)")
    g.add_argument("--monitor-insecure", action="store_true",
                   help="allow a non-loopback --monitor-host without a signing key: anyone who reaches it can set "
                        "wind and fail motors")
    g.add_argument("--sysid", type=options.ranged_int(1, 254, "a MAVLink system id"), default=None,
                   help="its MAVLink system id (default 200 + instance)")
    g.add_argument("--monitor-out", action="append", default=[], metavar="HOST:PORT",
                   help="also stream to this address, e.g. 127.0.0.1:14550 for QGroundControl (repeatable)")
    g.add_argument("--monitor-rate", action="append", default=[], metavar="MESSAGE=HZ",
                   help="rate of one streamed message in Hz of sim time, 0 = off (repeatable)")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a sim parameter at start, e.g. SIM_WIND_SPD=5 (repeatable; `sitl params` lists them)")
    g.add_argument("--scenario", type=options.nonempty, default=None, help="scenario file: timed parameter changes (docs/monitoring.md)")
    g.add_argument("--log-dir", type=options.nonempty, default=DEFAULT_LOG_BASE,
                   help=f"write the truth log of this run into a new directory under this one (default {DEFAULT_LOG_BASE})")
    g.add_argument("--no-log", action="store_true", help="write no truth log")
    g.add_argument("--log-rate", type=options.ranged_float(0.0, 100000.0, "a rate in Hz"), default=50.0, help="truth.csv rows per second of sim time (0: every step)")
    g.add_argument("--log-max-mb", type=options.ranged_float(0.0, 1e7, "megabytes"), default=DEFAULT_MAX_MB,
                   help=f"cap of the truth log's size; logging stops there, the vehicle flies on "
                        f"(default {DEFAULT_MAX_MB:g} MB, about 8.7 h of sim time; 0: no cap)")


def monitor_key(key_file: str | None, env=None) -> bytes | None:
    """The monitoring link's signing key: from --monitor-key-file (its first line), else $SITL_MONITOR_KEY,
    else None (unsigned). ValueError naming the file when it cannot be read or holds no passphrase."""
    from mavlink_bridge.monitor import signing_key

    env = os.environ if env is None else env
    if key_file is None:
        phrase = env.get(KEY_ENV, "")
        return signing_key(phrase) if phrase else None
    try:
        with open(key_file, "rb") as f:
            raw = f.read(4096)
        phrase = raw.decode("utf-8").splitlines()[0].strip() if raw.strip() else ""
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"--monitor-key-file {key_file}: {getattr(e, 'strerror', None) or e}") from None
    if not phrase:
        raise ValueError(f"--monitor-key-file {key_file}: no passphrase on its first line")
    if not phrase.isprintable():
        raise ValueError(f"--monitor-key-file {key_file}: its first line holds control characters, "
                         "not a passphrase (a binary file or a device?)")
    return signing_key(phrase)


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and names that resolve only there (localhost)."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        try:
            return all(ipaddress.ip_address(a[4][0]).is_loopback for a in socket.getaddrinfo(host, None))
        except (OSError, UnicodeError):
            return False


def check_monitor_host(host: str, key: bytes | None, insecure: bool) -> None:
    """Refuse to open the parameters (wind, motor failures) to a network without a signing key."""
    if key is None and not insecure and not is_loopback(host):
        raise ValueError(f"--monitor-host {host}: not a loopback address, and anyone who reaches it could set "
                         f"parameters (fail a motor): give a signing key (--monitor-key-file PATH or ${KEY_ENV}), "
                         "or --monitor-insecure to allow it unsigned")


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    try:
        host = options.ipv4_host(host)
    except argparse.ArgumentTypeError:
        host = ""
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--monitor-out {text!r}: expected IPV4:PORT, e.g. 127.0.0.1:14550")
    return host, int(port)


class _Writer:
    """The monitoring's output on a thread of its own: for each step handed over (sim time, readout,
    the streams due, whether a truth-log row is due), in order, the streams sent and the row written.
    ``cpu_s`` is the thread's CPU once it has been closed."""

    def __init__(self, monitor, truth_log, log):
        self.monitor, self.truth_log, self.log = monitor, truth_log, log
        self.cpu_s = 0.0
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="monitoring-writer", daemon=True)
        self._thread.start()

    def put(self, time_us: int, values, streams, row: bool) -> None:
        """One step to send and write; if WRITER_BACKLOG are waiting (a slow disk, a stalled
        writer), first wait until they are done, so that the backlog's memory stays bounded."""
        if self._queue.qsize() >= WRITER_BACKLOG:
            self.drain()
        self._queue.put((time_us, values, streams, row))

    def _run(self) -> None:
        start = time.thread_time()
        failed = False
        while (item := self._queue.get()) is not None:
            if isinstance(item, threading.Event):
                item.set()
                continue
            t, values, streams, row = item
            try:                            # the row first: a stream that cannot be sent does not cost it
                if row:
                    self.truth_log.write_row(t, values)
                if streams:
                    self.monitor.send_streams(streams, t, values)
            except Exception as e:          # said once; the vehicle flies on
                if not failed:
                    self.log(f"monitoring: cannot send or log the step at t {t * 1e-6:.3f} s: {type(e).__name__}: {e}")
                failed = True
        self.cpu_s = time.thread_time() - start

    def drain(self) -> None:
        """Once everything handed over so far is sent and written."""
        done = threading.Event()
        self._queue.put(done)
        done.wait()

    def close(self) -> None:
        """Once everything handed over is sent and written."""
        self._queue.put(None)
        self._thread.join()


class Monitoring:
    """The on_step callback and what it drives (module docstring)."""

    def __init__(self, plant, *, instance: int = 0, home=None, link=None, port: int | None = None,
                 host: str = "127.0.0.1", sysid: int | None = None, params=(), scenario=None,
                 log_dir=DEFAULT_LOG_BASE, log_rate_hz: float = 50.0, log_max_mb: float = DEFAULT_MAX_MB,
                 rates=None, targets=(), log=print, key: bytes | None = None, insecure: bool = False):
        # compiled code (numba) imported here, not with the module: the command line's parser
        # (add_monitoring_arguments) stays light, and a cold run's second core starts at once
        from mavlink_bridge import monitor

        from .readout import Readout
        from .scenario import ScenarioPlayer, load_scenario
        from .sim_params import build_table, parse_assignment

        check_monitor_host(host, key, insecure)
        self.plant = plant
        self.log = log
        self.wind = Wind()
        self.readout = Readout(plant)
        self.readout.take()                   # compiled (or loaded from the cache) now, not in the first step
        self.table = build_table(plant, self.wind, link)
        assignments = [parse_assignment(a) if isinstance(a, str) else a for a in params]
        for name, value in assignments:
            self.table.check(name, value)
        self.scenario = ScenarioPlayer(load_scenario(scenario, self.table), self.table) if scenario else None
        port = monitor.default_port(instance) if port is None else port
        sysid = monitor.default_sysid(instance) if sysid is None else sysid
        monitor.check_identity(sysid, port)
        self.truth_log = None
        if log_dir:
            self.truth_log = TruthLog(make_log_dir(log_dir, plant.airframe.name, instance), plant,
                                      rate_hz=log_rate_hz, info={"instance": instance, "sysid": sysid},
                                      max_bytes=log_max_mb * 1e6 if log_max_mb else None, warn=log)
        try:
            self.monitor = monitor.MonitorLink(
                plant.airframe, home=home, params=self.table, port=port, host=host, sysid=sysid, rates=rates,
                targets=targets, faults=plant.faults, readout=self.readout.layout,
                tlog=self.truth_log.write_frames if self.truth_log else None, key=key,
                link_refusals=getattr(link, "refusals", None), log=log)
        except OSError:
            if self.truth_log:
                self.truth_log.close()
            raise
        if self.truth_log:
            self.truth_log.info["monitor"] = f"udp:{self.monitor.endpoint[0]}:{self.monitor.endpoint[1]}"
        for name, value in assignments:
            self.table.set(name, value)
            self._event(0, name, value, "command line")
        self._last_us: int | None = None
        self._wake = None                     # a snapshot ring's wake flag (wake_with)
        self._writer: _Writer | None = None   # while a snapshot ring is kept (wake_with)
        self.writer_cpu_s = 0.0               # the writer threads' CPU so far
        self.next_due_us = 0                  # sitl.daemon.run_loop calls in from this sim time on
        truth = plant.truth()                 # the first step already flies in the configured wind
        plant.set_wind(self.wind.step(truth.time_us, 0.0, -float(truth.position_ned_m[2]), truth.velocity_ned_m_s))

    def _event(self, time_us: int, name: str, value: float, source: str) -> None:
        self.log(f"t {time_us * 1e-6:.3f} s: {name} = {value:g} ({source})")
        if self.truth_log:
            self.truth_log.event(time_us, name, value, source)

    def __call__(self, truth=None) -> None:
        """After a step: truth is the plant's Truth now if the caller has one, or None. Nothing of it
        is read but for the wind, and only when that changes: the streams and the log read the
        plant's readout (sitl/readout.py), one compiled call instead of a Truth taken apart."""
        t = self.plant.time_us
        if self._wake is not None:
            self._wake[0] = 0                 # before taking what is pending: a later one wakes again
        if self._writer is not None and (self.table.has_pending or self.scenario is not None
                                         and self.scenario.next_time_us <= t):
            self._writer.drain()              # the steps before a change are sent as they were (ESC_INFO reads plant.faults)
        applied, problems = self.table.apply_pending()
        for name, value in applied:
            self._event(t, name, value, "MAVLink PARAM_SET")
        for text in problems:
            self.log(f"refused: {text}")
        changed = bool(applied)
        if self.scenario is not None:
            for e in self.scenario.due(t):
                self._event(t, e.name, e.value, e.where)
                changed = True
        if self._last_us is None or t <= self._last_us:      # first step, or the plant was reset
            if self._last_us is not None:
                self.wind.reset()
                self._event(t, "PLANT_RESET", 1.0, "the autopilot restarted; sim time starts again")
            dt_s = 0.0
            changed = True
        else:
            dt_s = (t - self._last_us) * 1e-6
        self._last_us = t
        s = self.wind.settings
        if changed or s.gust_amplitude_m_s > 0.0 or s.turbulence_w20_m_s > 0.0:   # a steady wind stays as set
            truth = self.plant.truth() if truth is None else truth
            self.plant.set_wind(self.wind.step(t, dt_s, -float(truth.position_ned_m[2]), truth.velocity_ned_m_s))
        self._emit(t, self.readout.take())

    def take_snapshot(self, buffer, t: int) -> None:
        """A step of a serving run before its last (sitl.snapshots: ``buffer`` is the plant after the
        step that ended at sim time t): its streams and truth-log row, as a call at that step would
        have sent and written them. Nothing was there to apply: a scenario event or gusts end the run
        at their step (next_wake_us), a parameter or command from the monitoring link at the next."""
        self._last_us = t
        self._emit(t, self.readout.take_snapshot(buffer, t))

    def _emit(self, t: int, values) -> None:
        """The streams and truth-log row due at sim time t sent and written, here or by the writer
        thread; the next due time."""
        if self._writer is None:
            self.monitor.publish(t, values)
            if self.truth_log:
                self.truth_log.record(t, values)
        else:
            streams = self.monitor.due_streams(t, values)
            row = self.truth_log is not None and self.truth_log.row_due(t)
            if streams or row:
                self._writer.put(t, values, streams, row)
        self.next_due_us = self._next_due_us(t)

    def wake_with(self, flag) -> None:
        """While a snapshot ring is kept (sitl.snapshots): set ``flag[0]`` when the monitoring link
        receives a parameter or a command, so that the serving run ends after its step; ``None``: stop.
        Meanwhile the streams and truth-log rows are sent and written by a writer thread (_Writer);
        stopping waits until it has done everything handed to it."""
        def wake():
            flag[0] = 1

        self._wake = flag
        self.monitor.on_request = None if flag is None else wake
        if flag is None:
            self._close_writer()
        elif self._writer is None:
            self._writer = _Writer(self.monitor, self.truth_log, self.log)

    def _close_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self.writer_cpu_s += self._writer.cpu_s
            self._writer = None

    @property
    def next_wake_us(self) -> int:
        """With a snapshot ring: the sim time a serving run must end at, for a call on the live plant
        (the first call; gusts, every step; a scenario event), else never."""
        s = self.wind.settings
        if self._last_us is None or s.gust_amplitude_m_s > 0.0 or s.turbulence_w20_m_s > 0.0:
            return self.next_due_us
        return self.scenario.next_time_us if self.scenario is not None else NEVER_US

    def _next_due_us(self, t: int) -> int:
        """The sim time of the next call with something to do (module docstring)."""
        s = self.wind.settings
        if s.gust_amplitude_m_s > 0.0 or s.turbulence_w20_m_s > 0.0:
            return t
        # the parameter poll: with a snapshot ring, the wake flag ends the run instead
        due = min(NEVER_US if self._wake is not None else t + PARAM_POLL_US, self.monitor.next_stream_us)
        if self.truth_log and not self.truth_log.closed:
            due = min(due, self.truth_log.next_row_us)
        if self.scenario is not None:
            due = min(due, self.scenario.next_time_us)
        return due

    @property
    def log_dir(self):
        return self.truth_log.dir if self.truth_log else None

    def close(self) -> None:
        self._close_writer()
        self.monitor.close()
        if self.truth_log:
            self.truth_log.close()


def attach_monitoring(plant, args: argparse.Namespace, *, home=None, link=None, log=print) -> Monitoring:
    """The Monitoring of ``sitl run`` / ``sitl demo`` from their parsed arguments (ValueError or OSError
    with a message naming the option if one is wrong)."""
    from mavlink_bridge.monitor import parse_rates

    return Monitoring(plant, instance=getattr(args, "instance", 0), home=home, link=link, port=args.monitor_port,
                      host=args.monitor_host, sysid=args.sysid, params=args.param, scenario=args.scenario,
                      log_dir=None if args.no_log else args.log_dir, log_rate_hz=args.log_rate,
                      log_max_mb=args.log_max_mb,
                      rates=parse_rates(args.monitor_rate), targets=[_address(a) for a in args.monitor_out], log=log,
                      key=monitor_key(getattr(args, "monitor_key_file", None)),
                      insecure=getattr(args, "monitor_insecure", False))
