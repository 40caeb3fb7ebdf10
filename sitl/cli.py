"""The `sitl` command. Each subcommand is one small block: a parser and a function.

Machine-readable output (``--json``) is part of the interface: scripts and CI read it.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from .airframe import AirframeError, load_airframe, resolve_airframe_path
from .atmosphere import STANDARD_GRAVITY_M_S2


def _airframe_arg(p: argparse.ArgumentParser, flag: bool = True) -> None:
    help_text = "airframe file, or the name of a shipped one (tricopter, quad_x, ...)"
    if flag:
        p.add_argument("--airframe", default="tricopter", help=help_text + " (default: tricopter)")
    else:
        p.add_argument("file", help=help_text)


# --- sitl airframe check ------------------------------------------------------------------------
def cmd_airframe_check(args) -> int:
    from .trim import find_hover, full_throttle_thrust
    status = 0
    for name in args.files:
        path = resolve_airframe_path(name)
        try:
            a = load_airframe(path)
        except AirframeError as e:
            print(e, file=sys.stderr)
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
    p.add_argument("--fidelity", default=None, help="propulsion level for the throttles (default: the airframe's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_trim)


# --- sitl bench ---------------------------------------------------------------------------------
def cmd_bench(args) -> int:
    from .bench import bench_all
    paths = [resolve_airframe_path(a) for a in args.airframe] if args.airframe else None
    rows = bench_all(paths, seconds=args.seconds)
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'airframe':12s} {'fidelity':12s} {'steps/s':>10s} {'x real time':>12s} {'python steps/s':>15s}")
    for r in rows:
        print(f"{r['airframe']:12s} {r['fidelity']:12s} {r['steps_per_s']:10d} {r['real_time_factor']:12.1f}"
              f" {r['python_steps_per_s']:15d}")
    return 0


def add_bench(sub) -> None:
    p = sub.add_parser("bench", help="steps/s and real-time factor of each airframe and fidelity")
    p.add_argument("--airframe", action="append", help="only these (repeatable); default: every shipped airframe")
    p.add_argument("--seconds", type=float, default=1.0, help="time spent per measurement")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)


# --- sitl ardupilot-params ----------------------------------------------------------------------
def cmd_ardupilot_params(args) -> int:
    """Generate ArduPilot parameter files from the airframes (sitl/ardupilot_params.py)."""
    from .airframe import shipped_airframes
    from .ardupilot_params import format_parm, generate_params, parm_path, read_parm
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
            old = read_parm(path.read_text()) if path.exists() else {}
            new = read_parm(text)
            diff = sorted(k for k in old.keys() | new.keys()
                          if k not in old or k not in new or abs(old[k] - new[k]) > 1e-3 * max(1.0, abs(new[k])))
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
    mode.add_argument("--write", action="store_true", help="write ardupilot/<airframe>.parm")
    mode.add_argument("--check", action="store_true", help="fail if a shipped .parm differs from the airframe")
    p.add_argument("--strict", action="store_true", help="also fail on shipped airframes ArduPilot cannot fly")
    p.set_defaults(func=cmd_ardupilot_params)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sitl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (add_airframe, add_trim, add_bench):
        add(sub)
    add_ardupilot_params(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except AirframeError as e:
        print(e, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
