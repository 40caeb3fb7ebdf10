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
step; a steady wind changes only with a parameter.
"""
from __future__ import annotations

import argparse

from .battery import S_ENERGY
from .scenario import ScenarioPlayer, load_scenario
from .sim_params import build_table, parse_assignment
from .truth_log import TruthLog, make_log_dir
from .wind import Wind

DEFAULT_LOG_BASE = "runs"           # ignored by git (.gitignore)
PARAM_POLL_US = 20_000              # sim time within which a PARAM_SET over MAVLink takes effect


def add_monitoring_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sitl run`` and ``sitl demo`` for monitoring, parameters, scenario and logs."""
    g = p.add_argument_group("monitoring, sim parameters and logs")
    g.add_argument("--monitor-port", type=int, default=None,
                   help="UDP port of the monitoring MAVLink system (default 15600 + instance; 0: any free port)")
    g.add_argument("--monitor-host", default="127.0.0.1", help="address it binds (default 127.0.0.1)")
    g.add_argument("--sysid", type=int, default=None, help="its MAVLink system id (default 200 + instance)")
    g.add_argument("--monitor-out", action="append", default=[], metavar="HOST:PORT",
                   help="also stream to this address, e.g. 127.0.0.1:14550 for QGroundControl (repeatable)")
    g.add_argument("--monitor-rate", action="append", default=[], metavar="MESSAGE=HZ",
                   help="rate of one streamed message in Hz of sim time, 0 = off (repeatable)")
    g.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a sim parameter at start, e.g. SIM_WIND_SPD=5 (repeatable; `sitl params` lists them)")
    g.add_argument("--scenario", default=None, help="scenario file: timed parameter changes (docs/monitoring.md)")
    g.add_argument("--log-dir", default=DEFAULT_LOG_BASE,
                   help=f"write the truth log of this run into a new directory under this one (default {DEFAULT_LOG_BASE})")
    g.add_argument("--no-log", action="store_true", help="write no truth log")
    g.add_argument("--log-rate", type=float, default=50.0, help="truth.csv rows per second of sim time (0: every step)")


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--monitor-out {text!r}: expected HOST:PORT, e.g. 127.0.0.1:14550")
    return host, int(port)


class Monitoring:
    """The on_step callback and what it drives (module docstring)."""

    def __init__(self, plant, *, instance: int = 0, home=None, link=None, port: int | None = None,
                 host: str = "127.0.0.1", sysid: int | None = None, params=(), scenario=None,
                 log_dir=DEFAULT_LOG_BASE, log_rate_hz: float = 50.0, rates=None, targets=(), log=print):
        from mavlink_bridge import monitor

        self.plant = plant
        self.log = log
        self.wind = Wind()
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
                                      rate_hz=log_rate_hz, info={"instance": instance, "sysid": sysid})
        try:
            self.monitor = monitor.MonitorLink(
                plant.airframe, home=home, params=self.table, port=port, host=host, sysid=sysid, rates=rates,
                targets=targets, faults=plant.faults, energy_j=lambda: float(plant.battery_state[S_ENERGY]),
                tlog=self.truth_log.write_frame if self.truth_log else None)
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
        self.next_due_us = 0                  # sitl.daemon.run_loop calls in from this sim time on
        truth = plant.truth()                 # the first step already flies in the configured wind
        plant.set_wind(self.wind.step(truth.time_us, 0.0, -float(truth.position_ned_m[2]), truth.velocity_ned_m_s))

    def _event(self, time_us: int, name: str, value: float, source: str) -> None:
        self.log(f"t {time_us * 1e-6:.3f} s: {name} = {value:g} ({source})")
        if self.truth_log:
            self.truth_log.event(time_us, name, value, source)

    def __call__(self, truth) -> None:
        t = truth.time_us
        applied, problems = self.table.apply_pending()
        for name, value in applied:
            self._event(t, name, value, "MAVLink PARAM_SET")
        for text in problems:
            self.log(f"refused: {text}")
        if self.scenario is not None:
            for e in self.scenario.due(t):
                self._event(t, e.name, e.value, e.where)
        if self._last_us is None or t <= self._last_us:      # first step, or the plant was reset
            if self._last_us is not None:
                self.wind.reset()
                self._event(t, "PLANT_RESET", 1.0, "the autopilot restarted; sim time starts again")
            dt_s = 0.0
        else:
            dt_s = (t - self._last_us) * 1e-6
        self._last_us = t
        self.plant.set_wind(self.wind.step(t, dt_s, -float(truth.position_ned_m[2]), truth.velocity_ned_m_s))
        self.monitor.publish(truth)
        if self.truth_log:
            self.truth_log.record(truth)
        self.next_due_us = self._next_due_us(t)

    def _next_due_us(self, t: int) -> int:
        """The sim time of the next call with something to do (module docstring)."""
        s = self.wind.settings
        if s.gust_amplitude_m_s > 0.0 or s.turbulence_w20_m_s > 0.0:
            return t
        due = t + PARAM_POLL_US
        for stream in self.monitor.streams.values():
            if stream.interval_us > 0 and stream.next_us < due:
                due = stream.next_us
        if self.truth_log and not self.truth_log.closed:
            due = min(due, self.truth_log.next_row_us)
        if self.scenario is not None:
            due = min(due, self.scenario.next_time_us)
        return due

    @property
    def log_dir(self):
        return self.truth_log.dir if self.truth_log else None

    def close(self) -> None:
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
                      rates=parse_rates(args.monitor_rate), targets=[_address(a) for a in args.monitor_out], log=log)
