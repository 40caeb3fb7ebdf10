"""The one daemon loop: plant, autopilot link, wall-clock pacing.

    plant.reset(); link.publish(plant.truth())
    loop: req = link.next_step(); None -> stop; req.reset -> plant.reset()
          plant.step(req.commands, req.dt_us); link.publish(plant.truth()); pace unless link.paces_itself

Pacing (PX4, autopilot-protocols.md §1.8 step 4: "the simulator does the wall-clock pacing; PX4 only
follows sim time"): at real time, at a speed factor (``--speed X``, else ``PX4_SIM_SPEED_FACTOR``,
which PX4 itself reads only to scale its timeouts, PX4 PR #12010), or not at all (``--fast``: as fast
as the autopilot answers in lockstep). While the link has no lockstep partner yet
(``link.wants_real_time``) the loop paces at real time whatever the setting: PX4's start-up scripts run
on the wall clock (px4-sitl-notes.md §2.5). A link that paces itself (ArduPilot, which paces to its
own ``--speedup``, §2.4) is never slowed down.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass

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
    check_speed(value, "PX4_SIM_SPEED_FACTOR")
    return value


def check_speed(value: float, name: str = "--speed") -> None:
    if not (value > 0 and value < 1e4):
        raise ValueError(f"{name} {value!r}: expected a positive speed factor below 10000")


class Pacer:
    """Keeps sim time at ``speed`` times the wall clock (``speed=None``: no pacing)."""

    MAX_LAG_S = 0.5      # further behind than this: re-anchor instead of running flat out to catch up

    def __init__(self, speed: float | None, clock=time.monotonic, sleep=time.sleep):
        self.speed = speed
        self.clock, self.sleep = clock, sleep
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
        delay = wall0 + (sim_us - sim0) * 1e-6 / speed - now
        if delay > 0:
            self.sleep(delay)
        elif delay < -self.MAX_LAG_S:
            self.overruns += 1
            self._anchor = (now, sim_us, speed)


@dataclass
class LoopStats:
    steps: int = 0
    resets: int = 0
    wall_s: float = 0.0
    plant_s: float = 0.0          # time inside plant.step and plant.truth (run_loop's clock)
    link_s: float = 0.0           # time inside link.next_step and link.publish
    sim_us: int = 0


def run_loop(plant, link, pacer: Pacer, *, max_steps: int | None = None, on_step=None,
             stats: LoopStats | None = None, clock=time.perf_counter) -> LoopStats:
    """The daemon loop (module docstring). Returns when the link shuts down or after max_steps.
    ``stats`` (optional) is filled as the loop runs, so that ``on_step`` can read it. ``clock`` times
    the plant and the link (``time.thread_time`` counts only this thread's CPU: ``sitl bench``)."""
    if not plant.warmed_up:
        raise RuntimeError("plant.warm_up() before the link listens: the autopilot must not wait for a compile")
    stats = LoopStats() if stats is None else stats
    t_start = time.perf_counter()
    plant.reset()
    link.publish(plant.truth())
    paces_itself = bool(link.paces_itself)
    while max_steps is None or stats.steps < max_steps:
        t0 = clock()
        req = link.next_step()
        t1 = clock()
        if req is None:
            break
        if req.reset:
            plant.reset()
            stats.resets += 1
        plant.step(req.commands, req.dt_us)
        truth = plant.truth()
        t2 = clock()
        link.publish(truth)
        t3 = clock()
        stats.link_s += (t1 - t0) + (t3 - t2)
        stats.plant_s += t2 - t1
        stats.steps += 1
        stats.sim_us = truth.time_us
        if on_step is not None:
            on_step(truth)
        if not paces_itself:
            pacer.pace(truth.time_us, real_time=bool(getattr(link, "wants_real_time", False)))
    stats.wall_s = time.perf_counter() - t_start
    return stats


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
    p.add_argument("--instance", type=int, default=0, help="vehicle instance N: TCP 4560+N (PX4), UDP 9002+10N (AP)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None,
                      help="speed factor against the wall clock (default PX4_SIM_SPEED_FACTOR or 1)")
    pace.add_argument("--fast", action="store_true", help="no pacing: as fast as the autopilot answers")
    p.add_argument("--udp", action="store_true",
                   help="PX4 UDP mode: PX4 listens on 14560+N (simulator_mavlink start -u), we send first")
    p.add_argument("--fidelity", default=None, help="override the airframe's propulsion fidelity")
    p.add_argument("--px4-battery-port", type=int, default=None, metavar="PORT",
                   help="also send the plant's battery as BATTERY_STATUS to PX4's MAVLink UDP PORT (docs/px4.md)")
    p.add_argument("--lockstep-timeout", type=float, default=0.05, metavar="S",
                   help="PX4 lockstep: wall seconds to wait for the answer to a HIL_SENSOR before stepping on the "
                        "previous controls (default 0.05; a stand-in that always answers can wait longer, and a "
                        "loaded machine then cannot change the flight)")
    p.add_argument("--sensor-seed", type=int, default=0, metavar="N",
                   help="seed of the PX4 link's sensor noise (sitl/sensors.py; default 0)")
    from sitl.monitoring import add_monitoring_arguments
    add_monitoring_arguments(p)


def run_command(args: argparse.Namespace) -> int:
    """``sitl run``: serve one autopilot until interrupted. Returns the exit code."""
    from sitl.plant import Plant
    from sitl.sensors import Home, SensorConfig

    try:
        airframe = load_airframe(resolve_airframe_path(args.airframe))
        speed = None if args.fast else (args.speed if args.speed is not None else speed_from_env())
        if speed is not None:
            check_speed(speed)
        home = Home.from_env()
        plant = Plant(airframe, fidelity=args.fidelity, home_altitude_m=home.alt_m)
        plant.warm_up()
        kw = {"home": home, "battery_port": args.px4_battery_port,
              "sensor_config": SensorConfig(seed=args.sensor_seed),
              "lockstep_timeout_s": args.lockstep_timeout} if args.autopilot == "px4" else {}
        link = make_link(args.autopilot, airframe, instance=args.instance, udp=args.udp, log=_log, **kw)
        from sitl.monitoring import attach_monitoring
        try:
            monitoring = attach_monitoring(plant, args, home=home, link=link, log=_log)
        except Exception:
            link.close()
            raise
    except (AirframeError, ValueError, OSError) as e:
        print(f"sitl run: {e}", file=sys.stderr)
        return 2
    pace = ("paced by the autopilot" if link.paces_itself else
            "as fast as the autopilot answers" if speed is None else f"at {speed:g}x real time")
    # the handler first: whoever reads 'listening on' may stop us at once
    stop = threading.Event()

    def _stop(signum, frame):
        stop.set()
        link.close()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop)
    _log(f"{airframe.name} ({plant.fidelity}) for {args.autopilot}, {pace}; listening on "
         f"{getattr(link, 'endpoint', '?')}")
    host, port = monitoring.monitor.endpoint
    _log(f"monitoring: MAVLink sysid {monitoring.monitor.sysid} on udp:{host}:{port}; "
         f"truth log: {monitoring.log_dir or 'off'}")
    try:
        stats = run_loop(plant, link, Pacer(speed), on_step=monitoring, clock=time.thread_time)
    except Exception as e:          # a diverged plant or a broken link: say what, stop cleanly
        if stop.is_set():
            return 0
        _log(f"stopped: {type(e).__name__}: {e}")
        link.close()
        return 1
    finally:
        link.close()
        monitoring.close()
    per_step_us = 1e6 / max(stats.steps, 1)
    _log(f"stopped after {stats.steps} steps, {stats.sim_us / 1e6:.1f} s of sim time in {stats.wall_s:.1f} s; "
         f"CPU per step: link {stats.link_s * per_step_us:.1f} us (receive, decode, sensors, encode, send), "
         f"plant {stats.plant_s * per_step_us:.1f} us")
    return 0


def run_demo(airframe_path, *, speed: float | None = 1.0, mission=None, port: int = 0, log=print,
             monitoring_args=None) -> dict:
    """``sitl demo``: the daemon and the fake PX4 (reference controller) over a real TCP socket on
    127.0.0.1; take off, hover, yaw, fly a square, land. Returns the summary (truth-based errors).
    ``monitoring_args`` (the parsed monitoring options, sitl/monitoring.py): also run the monitoring
    link, sim parameters, scenario and truth log."""
    import numpy as np

    from mavlink_bridge.fake_px4 import FakePx4, demo_mission
    from mavlink_bridge.px4 import Px4Link
    from sitl.plant import Plant
    from sitl.sensors import Home

    airframe = load_airframe(resolve_airframe_path(str(airframe_path)))
    home = Home.from_env()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    plant.warm_up()
    link = Px4Link(airframe, port=port, home=home, log=log)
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
    fake = FakePx4(airframe, mission, port=link.transport.address[1], notify=log)
    try:
        flight = fake.run(timeout_s=600.0)
    finally:
        link.close()
        thread.join(10.0)
        if monitoring is not None:
            monitoring.close()
    if "error" in result:
        raise result["error"]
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
        "stale_sensors": sorted(flight.stale),
    }


def _log(text: str) -> None:
    print(f"sitl: {text}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.daemon", description="run the simulator daemon")
    add_run_arguments(p)
    return run_command(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
