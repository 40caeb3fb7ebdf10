"""The `sitl` command. Each subcommand is one small block: a parser and a function.

Machine-readable output (``--json``) is part of the interface: scripts and CI read it.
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
import json
import sys

import numpy as np

from . import options
from .airframe import AirframeError, load_airframe, resolve_airframe_path


def _airframe_arg(p: argparse.ArgumentParser, flag: bool = True) -> None:
    help_text = "airframe file, or the name of a shipped one (tricopter, quad_x, ...)"
    if flag:
        p.add_argument("--airframe", default="tricopter", help=help_text + " (default: tricopter)")
    else:
        p.add_argument("file", help=help_text)


# --- sitl airframe check ------------------------------------------------------------------------
def cmd_airframe_check(args) -> int:
    from .plant import Plant
    from .atmosphere import STANDARD_GRAVITY_M_S2       # numba: not in every command's start-up
    from .trim import find_hover, full_throttle_thrust
    status = 0
    for name in args.files:
        path = resolve_airframe_path(name)
        try:
            a = load_airframe(path)
            Plant(a)                     # what `sitl run` builds: the gear's equilibrium, the drive chain
        except AirframeError as e:
            print(e, file=sys.stderr)
            status = 1
            continue
        except ValueError as e:
            print(f"{path}: {e}", file=sys.stderr)
            status = 1
            continue
        weight = a.mass_kg * STANDARD_GRAVITY_M_S2
        try:
            trim = find_hover(a)
        except RuntimeError as e:
            print(f"{path}: {e}", file=sys.stderr)
            status = 1
            continue
        max_thrust = full_throttle_thrust(a)
        summary = {
            "airframe": a.name, "file": str(path), "mass_kg": a.mass_kg, "rotors": len(a.rotors),
            "servos": len(a.servos), "fidelity": a.fidelity,
            "hover_thrust_per_rotor_n": [round(float(t), 4) for t in trim.thrusts_n],
            "hover_throttle": [round(float(t), 4) for t in trim.throttles],
            "thrust_to_weight": round(max_thrust / weight, 3),
        }
        if args.json:
            print(json.dumps(summary))
        else:
            print(f"{path}: ok: {a.name}, {a.mass_kg:g} kg, {len(a.rotors)} rotors, {len(a.servos)} servos, "
                  f"fidelity {a.fidelity}\n  hover thrust per rotor (N): {summary['hover_thrust_per_rotor_n']}\n"
                  f"  hover throttle: {summary['hover_throttle']}\n  thrust-to-weight: {summary['thrust_to_weight']}")
    return status


def add_airframe(sub) -> None:
    p = sub.add_parser("airframe", help="airframe files")
    s = p.add_subparsers(dest="airframe_cmd", required=True)
    c = s.add_parser("check", help="validate airframe files; print a summary or every problem")
    c.add_argument("files", nargs="+")
    c.add_argument("--json", action="store_true", help="one JSON object per valid file")
    c.set_defaults(func=cmd_airframe_check)


# --- sitl trim ----------------------------------------------------------------------------------
def cmd_trim(args) -> int:
    from .trim import find_hover
    a = load_airframe(resolve_airframe_path(args.airframe))
    trim = find_hover(a, args.fidelity)
    d = trim.as_dict()
    if args.json:
        print(json.dumps(d))
        return 0
    print(f"hover trim of {a.name} ({a.path}), fidelity {trim.fidelity}, {10:g} m above ground")
    for r, w, sigma, t in zip(a.rotors, trim.rotor_speeds_rad_s, trim.throttles, trim.thrusts_n):
        print(f"  rotor {r.name:12s} {w:9.3f} rad/s ({w * 60 / (2 * np.pi):7.1f} rpm)  throttle {sigma:.4f}"
              f"  thrust {t:.4f} N")
    for s, g in zip(a.servos, trim.servo_angles_rad):
        print(f"  servo {s.name:12s} {g:+.5f} rad ({np.degrees(g):+.3f} deg)")
    print(f"  roll {np.degrees(trim.roll_rad):+.4f} deg, pitch {np.degrees(trim.pitch_rad):+.4f} deg, "
          f"largest state derivative {trim.max_state_derivative:.2e}")
    print(f"  eigenvalues of the linearised plant ({trim.unstable_modes} unstable):")
    for e in trim.eigenvalues:
        print(f"    {e.real:+12.5f} {e.imag:+12.5f}j")
    return 0


def add_trim(sub) -> None:
    p = sub.add_parser("trim", help="hover equilibrium and its eigenvalues")
    _airframe_arg(p)
    p.add_argument("--fidelity", default=None, choices=("first_order", "averaged", "switching"),
                   help="propulsion level for the throttles (default: the airframe's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_trim)


# --- sitl bench ---------------------------------------------------------------------------------
def cmd_bench(args) -> int:
    if args.px4_build or args.arducopter:
        import os
        from .autopilot_bench import run
        if args.px4_build and not os.path.isfile(os.path.join(args.px4_build, "bin", "px4")):
            raise ValueError(f"--px4-build {args.px4_build}: no bin/px4 in it (expected build/px4_sitl_default)")
        if args.arducopter and not (os.path.isfile(args.arducopter) and os.access(args.arducopter, os.X_OK)):
            raise ValueError(f"--arducopter {args.arducopter}: not an executable file (build/sitl/bin/arducopter)")
        run(args.px4_build, args.arducopter, rates=args.sim_rate or [1200], window_s=args.window,
            airframes=args.airframe or ("quad_x", "tricopter"), arducopter_cpu=args.arducopter_cpu)
        return 0
    from .bench import bench_all
    paths = [resolve_airframe_path(a) for a in args.airframe] if args.airframe else None
    rows = bench_all(paths, seconds=args.seconds, lockstep_steps=0 if args.no_lockstep else args.lockstep_steps)
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'airframe':16s} {'fidelity':12s} {'steps/s':>10s} {'x real time':>12s} {'python steps/s':>15s}"
          f" {'x real time per cpu s':>22s}")
    for r in rows:
        if "link" not in r:
            print(f"{r['airframe']:16s} {r['fidelity']:12s} {r['steps_per_s']:10d} {r['real_time_factor']:12.1f}"
                  f" {r['python_steps_per_s']:15d} {r['cpu_real_time_factor']:22.1f}")
    print("\nPX4 lockstep against the fake PX4 in --fast mode (median of 3 runs; the daemon's own CPU time per step,"
          "\nexcluding the plant; the socket floor is a bare TCP ping-pong of the same frames, same placement):")
    print(f"{'airframe':16s} {'placement':14s} {'daemon us/step':>15s} {'socket floor us':>16s} "
          f"{'plant us/step':>14s} {'steps/s':>8s} {'x real time':>12s}")
    for r in rows:
        if r.get("link") == "px4_lockstep":
            print(f"{r['airframe']:16s} {r['placement']:14s} {r['daemon_us_per_step']:15.1f} "
                  f"{r['socket_floor_us_per_step']:16.1f} {r['plant_us_per_step']:14.1f} {r['steps_per_s']:8.0f} "
                  f"{r['real_time_factor']:12.1f}")
    print("\nArduPilot JSON exchange at 1200 Hz against a lean ArduCopter stand-in (median of 3 runs; the daemon's"
          "\nown CPU time per step, excluding the plant):")
    print(f"{'airframe':16s} {'placement':14s} {'daemon us/step':>15s} {'plant us/step':>14s} {'steps/s':>8s} "
          f"{'x real time':>12s}")
    for r in rows:
        if r.get("link") == "ardupilot_lockstep":
            print(f"{r['airframe']:16s} {r['placement']:14s} {r['daemon_us_per_step']:15.1f} "
                  f"{r['plant_us_per_step']:14.1f} {r['steps_per_s']:8.0f} {r['real_time_factor']:12.1f}")
    return 0


def add_bench(sub) -> None:
    p = sub.add_parser("bench", help="steps/s and real-time factor of each airframe and fidelity")
    p.add_argument("--airframe", action="append", help="only these (repeatable); default: every shipped airframe")
    p.add_argument("--seconds", type=options.ranged_float(0.001, 3600.0, "seconds"), default=1.0,
                   help="time spent per measurement")
    p.add_argument("--no-lockstep", action="store_true", help="leave out the PX4 lockstep round trip")
    p.add_argument("--lockstep-steps", type=options.ranged_int(1, 10 ** 7, "a step count"), default=3000, metavar="N",
                   help="lockstep steps per run (3 runs per CPU placement; default 3000)")
    p.add_argument("--json", action="store_true")
    real = p.add_argument_group("real autopilots, their built-in physics against sitl run (docs/performance.md)")
    real.add_argument("--px4-build", type=options.nonempty, metavar="DIR", help="PX4 SITL build (build/px4_sitl_default)")
    real.add_argument("--arducopter", type=options.nonempty, metavar="BIN", help="ArduCopter SITL binary (build/sitl/bin/arducopter)")
    real.add_argument("--sim-rate", type=options.ranged_int(50, 10000, "a physics rate in Hz"), action="append",
                      metavar="HZ",
                      help="ArduCopter SIM_RATE_HZ, both sides (repeatable; default 1200)")
    real.add_argument("--arducopter-cpu", type=options.cpu, default=None, metavar="N",
                      help="run every ArduCopter row's processes (ArduCopter, its partner, sitl run --cpu N) on CPU N")
    real.add_argument("--window", type=options.ranged_float(1.0, 3600.0, "seconds"), default=10.0,
                      help="wall seconds per speed measurement (default 10)")
    p.set_defaults(func=cmd_bench)


# --- sitl ardupilot-params ----------------------------------------------------------------------
def cmd_ardupilot_params(args) -> int:
    """Generate ArduPilot parameter files from the airframes (sitl/ardupilot_params.py)."""
    from .airframe import shipped_airframes
    from .ardupilot_params import format_parm, generate_params, parm_path, read_parm, stale_params
    names = args.airframe or [p.stem for p in shipped_airframes()]
    status = 0
    for name in names:
        try:
            a = load_airframe(resolve_airframe_path(name))
            text = format_parm(a, generate_params(a))
        except AirframeError as e:
            print(f"not flyable with ArduPilot: {e}", file=sys.stderr)
            status = 1 if args.airframe or args.strict else status
            continue
        path = parm_path(a)
        if args.check:
            diff = stale_params(read_parm(path.read_text()) if path.exists() else {}, read_parm(text))
            if diff:
                print(f"{path}: out of date ({', '.join(diff)}); run `sitl ardupilot-params --write`", file=sys.stderr)
                status = 1
            else:
                print(f"{path}: up to date")
        elif args.write:
            path.parent.mkdir(exist_ok=True)
            path.write_text(text)
            print(f"wrote {path}")
        else:
            print(text, end="")
    return status


def add_ardupilot_params(sub) -> None:
    p = sub.add_parser("ardupilot-params", help="ArduPilot parameter files generated from the airframes")
    p.add_argument("airframe", nargs="*", help="airframe files or shipped names (default: every shipped one)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="write ardupilot_params/<airframe>.parm")
    mode.add_argument("--check", action="store_true", help="fail if a shipped .parm differs from the airframe")
    p.add_argument("--strict", action="store_true", help="also fail on shipped airframes ArduPilot cannot fly")
    p.set_defaults(func=cmd_ardupilot_params)


# --- sitl run / demo / px4-airframe (PX4 link, sitl/daemon.py) ---------------------------------
def cmd_run(args) -> int:
    from .daemon import run_command
    from .options import check_instance_ports
    if args.count > 1:
        from .fleet import run_fleet
        try:
            check_instance_ports(args.autopilot, args.instance, args.count, args.udp)
        except ValueError as e:
            print(f"sitl run: {e}", file=sys.stderr)
            return 2
        return run_fleet(sys.argv[sys.argv.index("run") + 1:], args.instance, args.count)
    return run_command(args)


def add_run(sub) -> None:
    from .daemon import add_run_arguments
    p = sub.add_parser("run", help="the simulator daemon: serve PX4 (TCP 4560+N) or ArduPilot (JSON)")
    add_run_arguments(p)
    p.add_argument("--count", type=options.count, default=1,
                   help=f"1..{options.COUNT_MAX}: start this many vehicles, instances N, N+1, ... (one process each; sitl/fleet.py)")
    p.set_defaults(func=cmd_run)


def cmd_demo(args) -> int:
    from .daemon import run_demo
    try:
        summary = run_demo(args.airframe, speed=None if args.fast else args.speed, monitoring_args=args)
    except KeyboardInterrupt:                # Ctrl-C: the link and logs are closed on the way out
        print("sitl demo: interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(summary))
    else:
        if summary["failure"]:
            print(f"demo {summary['airframe']}: FAILED: {summary['failure']}")
        print(f"demo {summary['airframe']}: {'completed' if summary['completed'] else 'NOT completed'}, "
              f"{summary['waypoints_reached']}/{summary['waypoints']} waypoints, max altitude "
              f"{summary['max_altitude_m']:.2f} m, largest error while holding {summary['max_hold_error_m']:.2f} m, "
              f"landed {summary['final_offset_m']:.2f} m from take-off, flight {summary['flight_time_s']:.1f} s, "
              f"battery {summary['battery_voltage_v']:.2f} V after {summary['battery_consumed_mah']:.0f} mAh, "
              f"{summary['steps']} steps in {summary['wall_s']:.1f} s wall")
    return 0 if summary["completed"] else 1


def add_demo(sub) -> None:
    p = sub.add_parser("demo", help="fly take-off, hover, yaw, square, land against a built-in PX4 stand-in")
    _airframe_arg(p)
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=options.speed, default=1.0,
                      help=f"speed factor against the wall clock, {options.SPEED_MIN:g}..{options.SPEED_MAX:g} (default 1)")
    pace.add_argument("--fast", action="store_true", help="as fast as the controller answers")
    p.add_argument("--json", action="store_true")
    from .monitoring import add_monitoring_arguments
    add_monitoring_arguments(p)
    p.set_defaults(func=cmd_demo)


def cmd_px4_airframe(args) -> int:
    from .airframe import shipped_airframes
    from .px4_airframe import REPO_DIR, file_name, generate
    names = args.files or [str(p) for p in shipped_airframes()]
    for name in names:
        a = load_airframe(resolve_airframe_path(name))
        if "px4" not in a.sections and not args.files:
            continue
        text = generate(a)
        if args.write:
            REPO_DIR.mkdir(parents=True, exist_ok=True)
            (REPO_DIR / file_name(a)).write_text(text)
            print(REPO_DIR / file_name(a))
        else:
            print(text, end="")
    return 0


def add_px4_airframe(sub) -> None:
    p = sub.add_parser("px4-airframe", help="the PX4 posix airframe file (control allocation) of an airframe")
    p.add_argument("files", nargs="*", help="airframe files or shipped names (default: every shipped one)")
    p.add_argument("--write", action="store_true", help="write them to px4/airframes/ instead of printing")
    p.set_defaults(func=cmd_px4_airframe)


# --- sitl thrust-stand (electrical plant, thrust_stand.py) ---------------------------------------
def cmd_thrust_stand(args) -> int:
    from .thrust_stand import COLUMNS, parse_throttle_range, run_thrust_stand
    try:
        throttles = parse_throttle_range(args.throttle)
        rows = run_thrust_stand(load_airframe(resolve_airframe_path(args.airframe)), throttles, rotor=args.rotor,
                                voltage_v=args.voltage, use_battery=args.voltage is None, fidelity=args.fidelity)
    except ValueError as e:
        print(f"sitl thrust-stand: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows))
    elif args.csv:
        print(",".join(COLUMNS))
        for r in rows:
            print(",".join(f"{r[c]:.6g}" for c in COLUMNS))
    else:
        print(" throttle    rpm  thrust N  thrust gf  torque Nm  current A  voltage V  P_el W  P_shaft W  eff")
        for r in rows:
            print(f"  {r['throttle']:6.3f} {r['rpm']:7.0f} {r['thrust_n']:9.3f} {r['thrust_gf']:10.1f} "
                  f"{r['torque_nm']:10.4f} {r['current_a']:10.3f} {r['voltage_v']:10.3f} {r['electrical_power_w']:7.1f} "
                  f"{r['shaft_power_w']:10.1f} {r['efficiency']:5.3f}")
    return 0


def add_thrust_stand(sub) -> None:
    p = sub.add_parser("thrust-stand", help="one rotor to steady state at each throttle: rpm, thrust, current, power")
    _airframe_arg(p)
    p.add_argument("--rotor", type=options.ranged_int(0, None, "a rotor index"), default=0,
                   help="rotor index in the airframe file (default 0)")
    supply = p.add_mutually_exclusive_group()
    supply.add_argument("--voltage", type=options.ranged_float(0.0, 1000.0, "volts", low_open=True), help="stiff bench supply of this voltage (default: the battery)")
    supply.add_argument("--battery", action="store_true", help="the airframe's battery at its initial state")
    p.add_argument("--throttle", default="0.1:1.0:0.1", help="START:STOP:STEP or one value (default 0.1:1.0:0.1)")
    p.add_argument("--fidelity", choices=("first_order", "averaged", "switching"), help="default: the airframe's")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true")
    out.add_argument("--csv", action="store_true")
    p.set_defaults(func=cmd_thrust_stand)


# --- sitl calibrate (an airframe from thrust-stand files, calibrate.py) ----------------------------
def add_calibrate(sub) -> None:
    from .calibrate import add_arguments, run_command
    p = sub.add_parser("calibrate", help="motor, ESC and propeller of an airframe fitted to thrust-stand CSV files")
    add_arguments(p)
    p.set_defaults(func=run_command)


# --- sitl plot / sitl params (truth logs, sim parameters: sitl/plot.py, sitl/sim_params.py) ------------
def cmd_plot(args) -> int:
    from .plot import plot_log
    try:
        paths = plot_log(args.log, args.out)
    except (OSError, ValueError) as e:
        print(f"sitl plot: {e}", file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0


def add_plot(sub) -> None:
    p = sub.add_parser("plot", help="PNG figures of a truth log: trajectory, attitude, rotors, battery, tilt, wind")
    p.add_argument("log", help="a log directory (logs/<run>/) or its truth.csv")
    p.add_argument("--out", default=None, help="folder for the PNGs (default: the log directory)")
    p.set_defaults(func=cmd_plot)


def cmd_params(args) -> int:
    from .plant import Plant
    from .sim_params import build_table
    from .wind import Wind
    table = build_table(Plant(load_airframe(resolve_airframe_path(args.airframe))), Wind())
    rows = table.describe()
    if args.json:
        print(json.dumps(rows))
        return 0
    for r in rows:
        print(f"{r['name']:16s} {r['default']:8g}  [{r['min']:g}, {r['max']:g}]  {r['doc']}")
    return 0


def add_params(sub) -> None:
    p = sub.add_parser("params", help="the sim parameters of an airframe (wind, faults): name, default, range")
    _airframe_arg(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_params)


# --- sitl campaign (many flights on a Dask cluster, sitl/campaign.py) --------------------------------
def add_campaign(sub) -> None:
    from .campaign import add_campaign_arguments, campaign_command
    p = sub.add_parser("campaign", help="flight-test campaign: grids / Monte Carlo of flights on Dask workers")
    add_campaign_arguments(p)
    p.set_defaults(func=campaign_command)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sitl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (add_airframe, add_trim, add_bench):
        add(sub)
    add_ardupilot_params(sub)
    for add in (add_run, add_demo, add_px4_airframe, add_thrust_stand):
        add(sub)
    for add in (add_plot, add_params):
        add(sub)
    add_calibrate(sub)
    add_campaign(sub)
    return parser


def main(argv: list[str] | None = None, stop_by_exit: bool = False) -> int:
    """The program (argv None: sys.argv) or an in-process call (tests). ``stop_by_exit`` (``python -m
    sitl.cli``): a stop signal raises SystemExit(128 + signal) from here on, which each command
    handles (a campaign stops its flights), but for ``sitl run``: it keeps the exit-at-once handler of
    the imports until it installs its own (daemon.run_command), as nothing is open before that. A
    SystemExit raised there lands in a lazy import (numba's, for announce_compiles), where it became
    "ImportError: initialization failed" or was swallowed by a destructor and the daemon ran on
    (fresh-clone CI, a stop 1 s after the start)."""
    args = build_parser().parse_args(argv)
    if stop_by_exit and args.func is not cmd_run:
        import signal
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, frame: sys.exit(128 + signum))
    from .compile_notice import announce_compiles
    announce_compiles()          # a cold numba cache compiles for tens of seconds: say what, as it happens
    try:
        code = args.func(args)
    except AirframeError as e:
        print(e, file=sys.stderr)
        code = 1
    except (ValueError, OSError) as e:      # bad input found past the parser: a message, never a traceback
        print(f"sitl {args.command}: {e}", file=sys.stderr)
        code = 2
    if argv is None and args.func is cmd_run:
        from .daemon import exit_now
        exit_now(code)
    return code


if __name__ == "__main__":
    sys.exit(main(stop_by_exit=True))
