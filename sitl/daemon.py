"""The one daemon loop: plant, autopilot link, wall-clock pacing.

    plant.reset(); link.publish(plant.truth())
    loop: req = link.next_step(); None -> stop; req.reset -> plant.reset()
          plant.step(req.commands, req.dt_us); link.publish(plant.truth()); pace unless link.paces_itself
    (``run_loop``: a link with ``publish_plant`` sends from the plant's arrays, no Truth per step; a
    link built with the plant steps it and replies itself in one compiled call, ``link.exchange``,
    and unpaced keeps each step's plant for the monitoring in a snapshot ring, sitl.snapshots)

Pacing (PX4, autopilot-protocols.md §1.8 step 4: "the simulator does the wall-clock pacing; PX4 only
follows sim time"): at real time, at a speed factor (``--speed X``, else ``PX4_SIM_SPEED_FACTOR``,
which PX4 itself reads only to scale its timeouts, PX4 PR #12010), or not at all (``--fast``: as fast
as the autopilot answers in lockstep). While the link has no lockstep partner yet
(``link.wants_real_time``) the loop paces at real time whatever the setting: PX4's start-up scripts run
on the wall clock (px4-sitl-notes.md §2.5). A link that paces itself (ArduPilot, which paces to its
own ``--speedup``, §2.4) is never slowed down.
"""
from __future__ import annotations

if __name__ == "__main__":
    # A stop signal while the imports below run: nothing is open yet, so exit at once. Not by raising
    # SystemExit: raised inside a destructor (llvmlite's ObjectRef.__del__ while numba loads) it is
    # printed as "Exception ignored" and swallowed, and the daemon ran on (fresh-clone CI, SIGINT).
    import os as _os
    import signal as _signal
    for _sig in (_signal.SIGINT, _signal.SIGTERM):
        _signal.signal(_sig, lambda signum, frame: _os._exit(128 + signum))

import argparse
import faulthandler
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

from sitl import compile_ahead, options
from sitl.airframe import AirframeError, load_airframe, resolve_airframe_path


def speed_from_env(env=None) -> float:
    """PX4_SIM_SPEED_FACTOR (default 1); a bad value is an error, not a silent 1."""
    env = os.environ if env is None else env
    raw = env.get("PX4_SIM_SPEED_FACTOR", "").strip()
    if not raw:
        return 1.0
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"PX4_SIM_SPEED_FACTOR={raw!r}: expected a positive number") from None
    options.check_speed(value, "PX4_SIM_SPEED_FACTOR")
    return value


class Pacer:
    """Keeps sim time at ``speed`` times the wall clock (``speed=None``: no pacing). A sleep is cut
    into slices of at most SLICE_S and ends early once ``stop`` (a threading.Event) is set."""

    MAX_LAG_S = 0.5      # further behind than this: re-anchor instead of running flat out to catch up
    SLICE_S = 0.1

    def __init__(self, speed: float | None, clock=time.monotonic, stop: threading.Event | None = None):
        self.speed = speed
        self.clock = clock
        self.stop = threading.Event() if stop is None else stop
        self._anchor: tuple[float, int, float | None] | None = None
        self.overruns = 0

    def pace(self, sim_us: int, real_time: bool = False) -> None:
        speed = 1.0 if real_time else self.speed
        if speed is None:
            self._anchor = None
            return
        now = self.clock()
        if self._anchor is None or self._anchor[2] != speed or sim_us < self._anchor[1]:
            self._anchor = (now, sim_us, speed)
            return
        wall0, sim0, _ = self._anchor
        due = wall0 + (sim_us - sim0) * 1e-6 / speed
        delay = due - now
        if delay < -self.MAX_LAG_S:
            self.overruns += 1
            self._anchor = (now, sim_us, speed)
        while delay > 0 and not self.stop.is_set():
            self.stop.wait(min(delay, self.SLICE_S))
            delay = due - self.clock()


NO_LIMIT = 2 ** 62          # of steps or sim time, for a link's exchange
MONITORING_SAMPLE = 4       # on_step calls timed: one in this many (a thread_time read is 1.6 us)


@dataclass
class LoopStats:
    """What run_loop counts. ``plant_s`` is the time in the plant's step (wall clock: perf_counter, it
    never blocks; for steps a link made in compiled code, the link's ``exchange_compiled_s``: the
    thread's CPU in its plant step, decode and reply), ``monitoring_s`` in ``on_step`` on the loop's
    ``clock``, read around one call in MONITORING_SAMPLE and scaled by the calls (the wall clock
    counted the time the thread was preempted, on a machine the autopilot keeps busy); ``link_s``
    is the rest of the loop's ``clock`` since it started, read at the start, the end and when asked:
    a per-step read of time.thread_time costs 1.6 us on this VM, a twentieth of the step the daemon
    aims at."""

    steps: int = 0
    resets: int = 0
    wall_s: float = 0.0
    plant_s: float = 0.0
    monitoring_calls: int = 0
    monitoring_sampled: int = 0
    monitoring_sampled_s: float = 0.0
    sim_us: int = 0
    clock: object = field(default=time.perf_counter, repr=False, compare=False)
    clock_start: float | None = field(default=None, repr=False, compare=False)
    clock_end: float | None = field(default=None, repr=False, compare=False)

    @property
    def monitoring_s(self) -> float:
        """The clock time in on_step, estimated from the sampled calls."""
        if not self.monitoring_sampled:
            return 0.0
        return self.monitoring_sampled_s * self.monitoring_calls / self.monitoring_sampled

    @property
    def link_s(self) -> float:
        """The loop's clock time outside the plant and the monitoring: receive, decode, sensors,
        encode, send, and the loop itself."""
        if self.clock_start is None:
            return 0.0
        end = self.clock() if self.clock_end is None else self.clock_end
        return max(0.0, end - self.clock_start - self.plant_s - self.monitoring_s)


def run_loop(plant, link, pacer: Pacer, *, max_steps: int | None = None, on_step=None,
             stats: LoopStats | None = None, clock=time.perf_counter) -> LoopStats:
    """The daemon loop (module docstring). Returns when the link shuts down or after max_steps.
    ``stats`` (optional) is filled as the loop runs, so that ``on_step`` can read it. ``clock`` is the
    loop's own clock, read at its start and end (``time.thread_time`` counts only this thread's CPU:
    ``sitl run``'s stop line, ``sitl bench``); LoopStats says how the time is split.

    The per-step path builds no Python object it does not need: a link with ``publish_plant``
    (PX4, ArduPilot) sends straight from the plant's arrays (Plant.outputs) instead of a Truth, and an ``on_step`` with a
    ``next_due_us`` attribute (sitl.monitoring.Monitoring: the sim time of its next stream, log row,
    scenario event or parameter poll) is called only from that time on and on the step after a reset,
    with the step's Truth if the loop built one, else None (it reads the plant itself); any other
    ``on_step`` every step, with a Truth. Unpaced, with a link that keeps a snapshot ring and an
    ``on_step`` that takes snapshots (Monitoring), a serving run goes on past those due times to
    ``on_step.next_wake_us``, a full ring or the ring's wake flag, and ``on_step.take_snapshot`` gets
    the due steps but the last from the ring (sitl.snapshots)."""
    if not plant.warmed_up:
        raise RuntimeError("plant.warm_up() before the link listens: the autopilot must not wait for a compile")
    stats = LoopStats() if stats is None else stats
    stats.clock, stats.clock_start, stats.clock_end = clock, clock(), None
    t_start = time.perf_counter()
    plant.reset()
    link.publish(plant.truth())
    paces_itself = bool(link.paces_itself)
    publish_plant = getattr(link, "publish_plant", None)
    exchange = link.exchange if getattr(link, "exchange_plant", None) is plant else None
    many = paces_itself or pacer.speed is None          # else the pacer runs between steps
    compiled_s = getattr(link, "exchange_compiled_s", 0.0)
    gated = on_step is not None and hasattr(on_step, "next_due_us")
    # unpaced, a serving run goes on past the monitoring's due times, and the monitoring takes the
    # steps it had due from the link's snapshot ring afterwards (sitl.snapshots)
    ring = getattr(link, "snapshots", None) if exchange is not None and many and gated \
        and hasattr(on_step, "take_snapshot") else None
    if ring is not None:
        link.keep_snapshots(True)
        on_step.wake_with(ring.wake)
    wall = time.perf_counter
    sim_us = 0
    try:
        while max_steps is None or stats.steps < max_steps:
            if exchange is None:
                req = link.next_step()
            else:                           # as many steps as can go before on_step or max_steps
                req = exchange(plant, 1 if not many else max_steps - stats.steps if max_steps else NO_LIMIT,
                               on_step.next_wake_us if ring is not None else on_step.next_due_us if gated
                               else sim_us + 1 if on_step is not None else NO_LIMIT)
            if req is None:
                break
            truth = None
            if type(req) is int:            # steps made and answered inside the link, in compiled code
                reset = False
                stats.plant_s += link.exchange_compiled_s - compiled_s
                compiled_s = link.exchange_compiled_s
                stats.steps += req - 1
                if ring is not None and ring.taken[0] > 1:
                    _monitor_snapshots(ring, plant.time_us, on_step, stats, clock)
            else:
                reset = req.reset
                if reset:
                    plant.reset()
                    stats.resets += 1
                t0 = wall()
                plant.step(req.commands, req.dt_us)
                stats.plant_s += wall() - t0
                if publish_plant is None:
                    truth = plant.truth()
                    link.publish(truth)
                else:
                    publish_plant(plant)
            stats.steps += 1
            sim_us = stats.sim_us = plant.time_us
            if on_step is not None and (not gated or reset or sim_us >= on_step.next_due_us
                                        or ring is not None and ring.wake[0]):
                if truth is None and not gated:
                    truth = plant.truth()
                _monitor(on_step, (truth,), stats, clock)
            if not paces_itself:
                pacer.pace(sim_us, real_time=bool(getattr(link, "wants_real_time", False)))
    finally:
        if ring is not None:
            link.keep_snapshots(False)
            on_step.wake_with(None)
    stats.clock_end = clock()
    stats.wall_s = time.perf_counter() - t_start
    return stats


def _monitor(call, args, stats: LoopStats, clock) -> None:
    """One monitoring call, timed on one in MONITORING_SAMPLE (LoopStats)."""
    stats.monitoring_calls += 1
    if stats.monitoring_calls % MONITORING_SAMPLE == 1:
        t0 = clock()
        call(*args)
        stats.monitoring_sampled_s += clock() - t0
        stats.monitoring_sampled += 1
    else:
        call(*args)


def _monitor_snapshots(ring, end_us: int, on_step, stats: LoopStats, clock) -> None:
    """The monitoring's due steps of a serving run but its last, from the ring (sitl.snapshots)."""
    for k, t in enumerate(ring.times_us(end_us)[:-1]):
        if t >= on_step.next_due_us:
            _monitor(on_step.take_snapshot, (ring.rows[k], t), stats, clock)


def make_link(autopilot: str, airframe, *, instance: int = 0, udp: bool = False, log=print, **kw):
    """The link for an autopilot name: ``px4`` (this package) or ``ardupilot`` (ardupilot_json)."""
    if autopilot == "px4":
        from mavlink_bridge.px4 import Px4Link
        return Px4Link(airframe, instance=instance, udp=udp, log=log, **kw)
    if autopilot == "ardupilot":
        if udp:
            raise ValueError("--udp is a PX4 option; ArduPilot's JSON link is always UDP")
        from mavlink_bridge import ardupilot_json
        return ardupilot_json.make_link(airframe, instance=instance, log=log, **kw)
    raise ValueError(f"unknown autopilot {autopilot!r}: expected px4 or ardupilot")


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--airframe", required=True, help="airframe file or shipped name (tricopter, quad_x, ...)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--instance", type=options.instance, default=0,
                   help="vehicle instance N: TCP 4560+N (PX4), UDP 9002+10N (AP)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=options.speed, default=None,
                      help=f"speed factor against the wall clock, {options.SPEED_MIN:g}..{options.SPEED_MAX:g} "
                           "(default PX4_SIM_SPEED_FACTOR or 1)")
    pace.add_argument("--fast", action="store_true", help="no pacing: as fast as the autopilot answers")
    p.add_argument("--udp", action="store_true",
                   help="PX4 UDP mode: PX4 listens on 14560+N (simulator_mavlink start -u), we send first")
    p.add_argument("--fidelity", default=None, choices=("mechanical", "first_order", "averaged", "switching"),
                   help="override the airframe's propulsion fidelity")
    p.add_argument("--px4-battery-port", type=options.port, default=None, metavar="PORT",
                   help="also send the plant's battery as BATTERY_STATUS to PX4's MAVLink UDP PORT (docs/px4.md)")
    p.add_argument("--lockstep-timeout", type=options.ranged_float(0.001, 60.0, "a time-out (s)"), default=0.05,
                   metavar="S",
                   help="PX4 lockstep: wall seconds to wait for the answer to a HIL_SENSOR before stepping on the "
                        "previous controls (default 0.05; a stand-in that always answers can wait longer, and a "
                        "loaded machine then cannot change the flight)")
    p.add_argument("--cpu", type=options.cpu, default=None, metavar="N",
                   help="serve from CPU N only (Linux), once compiled. With ArduCopter, start it on the same CPU "
                        "(taskset -c N arducopter ...): their lockstep round trip is cheaper on one CPU "
                        "(docs/performance.md)")
    p.add_argument("--sensor-seed", type=options.ranged_int(0, 2**32 - 1, "a seed"), default=0, metavar="N",
                   help="seed of the PX4 link's sensor noise (sitl/sensors.py; default 0)")
    from sitl.monitoring import add_monitoring_arguments
    add_monitoring_arguments(p)


def _stop_on_signals(stop: threading.Event, on_stop) -> dict:
    """Install the SIGINT/SIGTERM handlers of ``sitl run``: set ``stop`` and call ``on_stop()`` (which
    closes the link, so a blocked ``next_step`` returns None within its poll interval). Returns the
    handlers they replace."""
    def handler(signum, frame):
        stop.set()
        on_stop(signum)

    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def run_command(args: argparse.Namespace) -> int:
    """``sitl run``: serve one autopilot until interrupted. Returns the exit code. A stop signal ends
    it within a second in every state: start-up (compile, bind), waiting for the autopilot, lockstep
    wait, pacing sleep."""
    stop = threading.Event()
    opened: dict = {}
    # `kill -USR1 PID` prints every thread's stack to stderr and the daemon runs on: where a hung
    # daemon is (tests/test_stop_signals.py sends it before a kill); the process's own stderr, as
    # sys.stderr may be replaced by one without a file descriptor (run_command called in-process)
    if sys.__stderr__ is not None:
        faulthandler.register(signal.SIGUSR1, file=sys.__stderr__, all_threads=True)

    def on_stop(signum):
        if "link" not in opened:
            # Still starting up (compile, bind): nothing is flown or written yet, and the ports and
            # instance locks close with the process, so exit here. An exception raised from this
            # handler lands wherever the main thread is, often in a destructor (numba and llvmlite
            # free compiler objects in __del__ all through a compile), which swallows it.
            _log(f"stopped by {signal.Signals(signum).name} during start-up")
            os._exit(0)
        opened["link"].close()

    previous = _stop_on_signals(stop, on_stop)
    try:
        return _serve(args, stop, opened)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _serve(args: argparse.Namespace, stop: threading.Event, opened: dict) -> int:
    try:
        options.check_instance_ports(args.autopilot, args.instance, getattr(args, "count", 1), args.udp)
        airframe = load_airframe(resolve_airframe_path(args.airframe))
        speed = None if args.fast else (args.speed if args.speed is not None else speed_from_env())
        # a cold cache: the second core starts compiling while this process imports the plant
        with compile_ahead.start(airframe.path, args.fidelity or airframe.fidelity, args.autopilot) as ahead:
            from sitl.plant import Plant
            from sitl.readout import Readout
            from sitl.sensors import Home, SensorConfig, SensorSuite

            home = Home.from_env()
            plant = Plant(airframe, fidelity=args.fidelity, home_altitude_m=home.alt_m)
            if ahead.active and args.autopilot == "px4":
                SensorSuite(home)                # the link's sensors, while the second core compiles the propulsion
            ahead.wait("propulsion")
            plant.warm_up()
            Readout(plant).take()           # the monitoring's readout compiles while the second core does the link
            ahead.wait("link")
        kw = {"home": home, "battery_port": args.px4_battery_port,
              "sensor_config": SensorConfig(seed=args.sensor_seed),
              "lockstep_timeout_s": args.lockstep_timeout} if args.autopilot == "px4" else {}
        # with the plant, the link compiles (before its port opens) and serves its exchange: the plant
        # stepped and the reply sent in compiled code (mavlink_bridge.link)
        link = make_link(args.autopilot, airframe, instance=args.instance, udp=args.udp, log=_log, plant=plant, **kw)
        from sitl.monitoring import attach_monitoring
        try:
            monitoring = attach_monitoring(plant, args, home=home, link=link, log=_log)
        except BaseException:
            link.close()
            raise
    except (AirframeError, ValueError, OSError) as e:
        print(f"sitl run: {e}", file=sys.stderr)
        return 2
    opened["link"] = link          # from here a stop signal closes the link instead
    if args.cpu is not None:       # after the compile, which the second core shares (compile_ahead)
        options.pin_to_cpu(args.cpu)
    pace = ("paced by the autopilot" if link.paces_itself else
            "as fast as the autopilot answers" if speed is None else f"at {speed:g}x real time")
    _log(f"{airframe.name} ({plant.fidelity}) for {args.autopilot}, {pace}; listening on "
         f"{getattr(link, 'endpoint', '?')}")
    host, port = monitoring.monitor.endpoint
    _log(f"monitoring: MAVLink sysid {monitoring.monitor.sysid} on udp:{host}:{port}; "
         f"truth log: {monitoring.log_dir or 'off'}")
    try:
        stats = run_loop(plant, link, Pacer(speed, stop=stop), on_step=monitoring, clock=time.thread_time)
    except Exception as e:          # a diverged plant or a broken link: say what, stop cleanly
        if stop.is_set():
            return 0
        _log(f"stopped: {type(e).__name__}: {e}")
        link.close()
        _log(refusal_line(link, monitoring.monitor))
        return 1
    finally:
        link.close()
        monitoring.close()
    per_step_us = 1e6 / max(stats.steps, 1)
    _log(f"stopped after {stats.steps} steps, {stats.sim_us / 1e6:.1f} s of sim time in {stats.wall_s:.1f} s; "
         f"CPU per step: link {stats.link_s * per_step_us:.1f} us (receive, decode, sensors, encode, send), "
         f"plant {stats.plant_s * per_step_us:.1f} us, monitoring {stats.monitoring_s * per_step_us:.1f} us "
         f"(truth log, MAVLink stream, parameters) + {monitoring.writer_cpu_s * per_step_us:.1f} us on its "
         "writer thread")
    _log(refusal_line(link, monitoring.monitor))
    return 0


def refusal_line(link, monitor) -> str:
    """What the links refused, by reason (mavlink_bridge.link): part of the stop report, never silent."""
    from mavlink_bridge.link import format_refusals

    return (f"refused: autopilot link {format_refusals(link.refusals())}; monitoring "
            f"{format_refusals(monitor.stats.refused)}, malformed datagrams {monitor.stats.malformed}")


def run_demo(airframe_path, *, speed: float | None = 1.0, mission=None, port: int = 0, log=print,
             monitoring_args=None, fake_kw=None) -> dict:
    """``sitl demo``: the daemon and the fake PX4 (reference controller) over a real TCP socket on
    127.0.0.1; take off, hover, yaw, fly a square, land. Returns the summary (truth-based errors).
    ``monitoring_args`` (the parsed monitoring options, sitl/monitoring.py): also run the monitoring
    link, sim parameters, scenario and truth log; its port is checked before the compile (the default
    15600, if taken, gives way to a free one). A flight that fails (a waypoint not reached, the fake
    PX4 timing out) returns a summary with ``completed`` False and ``failure`` saying why."""
    airframe = load_airframe(resolve_airframe_path(str(airframe_path)))
    # a cold cache: the second core starts compiling while this process imports the plant
    with compile_ahead.start(airframe.path, airframe.fidelity, "px4") as ahead:
        if monitoring_args is not None:
            monitoring_args = _demo_monitoring_port(monitoring_args, log)
        import numpy as np

        from mavlink_bridge.fake_px4 import FakePx4, demo_mission
        from mavlink_bridge.px4 import Px4Link
        from sitl.plant import Plant
        from sitl.reference_controller import ReferenceController
        from sitl.readout import Readout
        from sitl.sensors import Home, SensorSuite

        home = Home.from_env()
        plant = Plant(airframe, home_altitude_m=home.alt_m)
        if ahead.active:
            SensorSuite(home)                    # the link's sensors, while the second core compiles the propulsion
        ahead.wait("propulsion")
        plant.warm_up()
        if monitoring_args is not None:
            Readout(plant).take()           # the monitoring's readout compiles while the second core does the link
        controller = ReferenceController(airframe)   # its hover trim compiles here too (sector_average)
        ahead.wait("link")
    link = Px4Link(airframe, port=port, home=home, log=log, plant=plant)
    monitoring = None
    if monitoring_args is not None:
        from sitl.monitoring import attach_monitoring
        monitoring = attach_monitoring(plant, monitoring_args, home=home, link=link, log=log)
    mission = demo_mission() if mission is None else mission
    track: list = []
    last_print = [-1.0]
    rest = plant.truth().position_ned_m.copy()

    def on_step(truth):
        if monitoring is not None:
            monitoring(truth)
        track.append((truth.time_us, truth.position_ned_m.copy(), truth.quaternion_wxyz.copy(),
                      truth.battery_voltage_v, truth.battery_consumed_mah))
        t = truth.time_us * 1e-6
        if t - last_print[0] >= 2.0:
            last_print[0] = t
            p = truth.position_ned_m - rest
            log(f"t {t:6.1f} s  north {p[0]:6.2f}  east {p[1]:6.2f}  up {-p[2]:5.2f} m  "
                f"battery {truth.battery_voltage_v:5.2f} V")

    result: dict = {}

    def serve():
        try:
            result["stats"] = run_loop(plant, link, Pacer(speed), on_step=on_step)
        except Exception as e:      # reported by the caller
            result["error"] = e
            link.close()

    thread = threading.Thread(target=serve, name="sitl-daemon", daemon=True)
    thread.start()
    fake = FakePx4(airframe, mission, port=link.transport.address[1], notify=log, controller=controller,
                   **(fake_kw or {}))
    failure = None
    try:
        flight = fake.run(timeout_s=600.0)
    except (TimeoutError, ConnectionError) as e:      # a failed flight: the summary says so
        flight, failure = fake.flight, str(e)
    finally:
        link.close()
        thread.join(10.0)
        if monitoring is not None:
            monitoring.close()
    if "error" in result:
        raise result["error"]
    if not track:
        raise RuntimeError(f"demo: the daemon never stepped ({failure or 'no PX4 connected'})")
    times = np.array([t for t, *_ in track])
    pos = np.array([p for _, p, *_ in track])
    origin = pos[0]
    worst = 0.0
    for hold, wp in zip(flight.holds, [w for w in mission]):
        t0 = flight.first_sensor_time_us + hold.reached_at_s * 1e6
        sel = (times >= t0) & (times <= t0 + wp.hold_s * 1e6)
        if sel.any():
            worst = max(worst, float(np.max(np.linalg.norm(pos[sel] - origin - np.array(wp.position_ned_m), axis=1))))
    stats = result.get("stats")
    return {
        "airframe": airframe.name, "completed": flight.completed, "waypoints_reached": len(flight.holds),
        "waypoints": len(mission), "max_altitude_m": float(-(pos[:, 2] - origin[2]).min()),
        "max_hold_error_m": worst, "flight_time_s": flight.disarmed_at_s - flight.armed_at_s,
        "final_offset_m": float(np.linalg.norm((pos[-1] - origin)[:2])),
        "battery_consumed_mah": float(track[-1][4]), "battery_voltage_v": float(track[-1][3]),
        "steps": stats.steps if stats else 0, "wall_s": stats.wall_s if stats else 0.0,
        "lockstep_timeouts": link.stats.lockstep_timeouts, "sensor_groups": dict(flight.groups_accepted),
        "stale_sensors": sorted(flight.stale), "failure": failure,
    }


def _demo_monitoring_port(args: argparse.Namespace, log) -> argparse.Namespace:
    """The demo's monitoring options with a port that is free now (checked before the compile): the
    one asked for (OSError if taken), else the default 15600 or, if taken, any free one."""
    import socket

    from mavlink_bridge.monitor import default_port
    wanted = args.monitor_port if args.monitor_port is not None else default_port(0)
    if wanted == 0:
        return args
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((args.monitor_host, wanted))
            return args
        except OSError as e:
            if args.monitor_port is not None:
                raise OSError(e.errno, f"monitoring port udp:{args.monitor_host}:{wanted} is taken ({e.strerror}); "
                                       "give another --monitor-port, or 0 for any free one") from None
    log(f"monitoring port {wanted} is taken (another daemon?); using a free one")
    return argparse.Namespace(**{**vars(args), "monitor_port": 0})


def exit_now(code: int) -> None:
    """End the daemon process once it has stopped and closed its link and logs: flush and leave
    without the interpreter's teardown (unloading numba and LLVM takes 1-2 s on a loaded machine,
    which a stop signal must not wait for)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _log(text: str) -> None:
    """One line in one write: the vehicles of `sitl run --count K` share a pipe, and print() writes
    the text and its newline apart on an unbuffered stream, so two lines could run together."""
    sys.stdout.write(f"sitl: {text}\n")
    sys.stdout.flush()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.daemon", description="run the simulator daemon")
    add_run_arguments(p)
    return run_command(p.parse_args(argv))


if __name__ == "__main__":
    # imports done: from here a stop signal raises SystemExit(128 + signal), which each command
    # handles (sitl run replaces it with its own handlers; a campaign stops its flights)
    for _sig in (_signal.SIGINT, _signal.SIGTERM):
        _signal.signal(_sig, lambda signum, frame: sys.exit(128 + signum))
    exit_now(main())
