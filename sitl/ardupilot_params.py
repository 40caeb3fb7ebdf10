"""ArduPilot's view of an airframe: output channels, PWM ranges, tail tilt, and the parameter file.

Everything ArduCopter must be told about a vehicle comes from the airframe's ``[ardupilot]``
section, so the shipped ``ardupilot_params/*.parm`` files are generated, not written by hand, and cannot
drift from the airframe files (``sitl ardupilot-params --check`` compares them).

References (all in ../shared/reference/, beside the checkout):
- motor numbering: ``AP_MotorsMatrix::setup_quad_matrix`` / ``setup_hexa_matrix`` and
  ``AP_MotorsTri`` (ArduPilot master 2025-07); motor n is driven by ``SERVOn_FUNCTION = 32 + n``
  (k_motor1 = 33, autopilot-protocols.md section 3.1);
- PWM ranges, tail servo and its sign: ardupilot-sitl-notes.md section 4;
- SITL battery: with ``BATT_MONITOR 4`` ArduPilot reads analogue pins that SITL fills from the JSON
  ``battery`` voltage/current through a "3DR power brick" (V/10.1, I/17: ``update_voltage_current``
  in AP_HAL_SITL/SITL_State_common.cpp, HAL_BATT_VOLT_SCALE/HAL_BATT_CURR_SCALE in board/sitl.h).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .airframe import Airframe, AirframeError

# ArduPilot motor n -> (arm angle deg from the nose, positive right; spin seen from above or None when
# the mixer does not use it). AP_MotorsMatrix.cpp: MotorDef {angle, yaw factor, test order}, the n-th
# entry is motor n; AP_MOTORS_MATRIX_YAW_FACTOR_CCW = +1 means the prop turns counter-clockwise.
# The tricopter yaws with the tail servo only, so its spins are free (AP_MotorsTri.cpp, section 3.1).
MOTOR_LAYOUTS: dict[tuple[int, int], dict[int, tuple[float, str | None]]] = {
    (1, 0): {1: (90, "ccw"), 2: (-90, "ccw"), 3: (0, "cw"), 4: (180, "cw")},              # quad +
    (1, 1): {1: (45, "ccw"), 2: (-135, "ccw"), 3: (-45, "cw"), 4: (135, "cw")},           # quad X
    (1, 6): {1: (90, "cw"), 2: (-90, "cw"), 3: (0, "ccw"), 4: (180, "ccw")},              # quad PLUSREV
    (1, 18): {1: (135, "ccw"), 2: (45, "cw"), 3: (-135, "cw"), 4: (-45, "ccw")},          # quad BF_X_REV
    (2, 0): {1: (0, "cw"), 2: (180, "ccw"), 3: (-120, "cw"), 4: (60, "ccw"),              # hexa +
             5: (-60, "ccw"), 6: (120, "cw")},
    (2, 1): {1: (90, "cw"), 2: (-90, "ccw"), 3: (-30, "cw"), 4: (150, "ccw"),             # hexa X
             5: (30, "ccw"), 6: (-150, "cw")},
    (7, 0): {1: (60, None), 2: (-60, None), 4: (180, None)},                               # tri
}
FRAME_NAMES = {(1, 0): "quad +", (1, 1): "quad X", (1, 6): "quad PLUSREV", (1, 18): "quad BF_X_REV", (2, 0): "hexa +", (2, 1): "hexa X", (7, 0): "tricopter"}
TRI_CLASS = 7
TRI_YAW_CHANNEL = 7             # AP_MOTORS_CH_TRI_YAW = CH_7, SERVO7_FUNCTION = 39 (k_motor7)
MOTOR_FUNCTION_BASE = 32        # SERVOn_FUNCTION of motor n is 32 + n
ANGLE_TOLERANCE_DEG = 1.0


@dataclass(frozen=True)
class ArduPilotOutputs:
    """Validated meaning of ArduPilot's servo outputs for one airframe.

    ``servo_sign[j]``: our servo angle = servo_sign[j] * ArduPilot's pivot angle. ArduPilot's
    pivot > 0 (PWM above trim) asks for a positive, nose-right yaw torque (ardupilot-sitl-notes.md
    section 4); the sign is derived from our geometry so that this holds whatever servo axis the
    airframe file uses.
    """

    frame_class: int
    frame_type: int
    motor_channels: tuple[int, ...]          # SERVOn (1-based) of each rotor, rotor order
    servo_channels: tuple[int, ...]          # SERVOn of each servo, servo order
    motor_pwm_min_us: int
    motor_pwm_max_us: int
    servo_pwm_min_us: tuple[int, ...]
    servo_pwm_trim_us: tuple[int, ...]
    servo_pwm_max_us: tuple[int, ...]
    servo_reversed: tuple[int, ...]
    yaw_servo_angle_rad: float               # MOT_YAW_SV_ANGLE
    servo_sign: tuple[int, ...]

    @property
    def is_tricopter(self) -> bool:
        return self.frame_class == TRI_CLASS


def _yaw_per_tilt(airframe: Airframe, servo_index: int) -> float:
    """d(yaw moment)/d(tilt angle) per newton of thrust at zero tilt: (r x (e x a0))_z summed over the
    rotors the servo turns (frame.py: a tilt turns the thrust axis a0 about e, right-handed). The
    shaft reaction -s M_S a adds nothing to z at zero tilt because (e x a0)_z = 0 for a0 = -z."""
    e = airframe.servos[servo_index].axis
    total = 0.0
    for r in airframe.rotors:
        if r.tilt_servo == servo_index:
            total += float(np.cross(r.position_m, np.cross(e, r.thrust_axis))[2])
    return total


def ardupilot_outputs(airframe: Airframe) -> ArduPilotOutputs:
    """Read and cross-check the ``[ardupilot]`` section; raises AirframeError naming every bad key."""
    if "ardupilot" not in airframe.sections:
        raise AirframeError(airframe.path, ["[ardupilot]: missing section, needed to fly with ArduPilot"])
    ap = airframe.section("ardupilot")
    problems: list[str] = []
    n_servo = len(airframe.servos)
    key = (ap["frame_class"], ap["frame_type"])
    if key[0] == TRI_CLASS:
        key = (TRI_CLASS, 0)    # every tri frame type uses the same outputs; PLUSREV only flips pitch
    layout = MOTOR_LAYOUTS.get(key)
    if layout is None:
        known = ", ".join(f"{c}/{t} ({FRAME_NAMES[c, t]})" for c, t in MOTOR_LAYOUTS)
        problems.append(f"ardupilot.frame_class/frame_type: expected one of {known}, got {ap['frame_class']}/"
                        f"{ap['frame_type']}")
    motors = tuple(ap["motor_channels"])
    if len(set(motors)) != len(motors):
        problems.append(f"ardupilot.motor_channels: expected distinct channels, got {list(motors)}")
    if layout is not None:
        if sorted(motors) != sorted(layout):
            problems.append(f"ardupilot.motor_channels: {FRAME_NAMES[key]} uses SERVO{sorted(layout)}, "
                            f"got {list(motors)}")
        else:
            for rotor, ch in zip(airframe.rotors, motors):
                angle, spin = layout[ch]
                ours = math.degrees(math.atan2(rotor.position_m[1], rotor.position_m[0]))
                if abs((ours - angle + 180.0) % 360.0 - 180.0) > ANGLE_TOLERANCE_DEG:
                    problems.append(f"ardupilot.motor_channels: rotor {rotor.name!r} sits at {ours:.1f} deg but "
                                    f"ArduPilot's motor {ch} ({FRAME_NAMES[key]}) sits at {angle} deg")
                our_spin = "ccw" if rotor.spin_sign > 0 else "cw"
                if spin is not None and spin != our_spin:
                    problems.append(f"ardupilot.motor_channels: rotor {rotor.name!r} spins {our_spin} but "
                                    f"ArduPilot's motor {ch} ({FRAME_NAMES[key]}) spins {spin}")
    if ap["motor_pwm_min_us"] >= ap["motor_pwm_max_us"]:
        problems.append(f"ardupilot.motor_pwm_max_us: expected more than motor_pwm_min_us = {ap['motor_pwm_min_us']}")

    servo_lists = {}
    for k in ("servo_pwm_min_us", "servo_pwm_trim_us", "servo_pwm_max_us", "servo_reversed"):
        v = ap[k]
        if v is None:
            v = ()
            if n_servo:
                problems.append(f"ardupilot.{k}: missing, expected {n_servo} value(s), one per [[servo]]")
        elif len(v) != n_servo:
            problems.append(f"ardupilot.{k}: expected {n_servo} value(s), one per [[servo]], got {len(v)}")
        servo_lists[k] = tuple(v)
    servos = tuple(ap["servo_channels"])
    if set(servos) & set(motors):
        problems.append(f"ardupilot.servo_channels: expected channels not used by motor_channels, got {list(servos)}")
    yaw_angle = ap["yaw_servo_angle_deg"]
    signs: list[int] = []
    if n_servo:
        if key[0] != TRI_CLASS:
            problems.append("[ardupilot]: servos are only mapped for the tricopter (frame_class 7, the yaw "
                            "servo on SERVO7); expected no [[servo]] for this frame")
        elif servos != (TRI_YAW_CHANNEL,):
            problems.append(f"ardupilot.servo_channels: the tricopter yaw servo is SERVO{TRI_YAW_CHANNEL} "
                            f"(AP_MotorsTri), expected [{TRI_YAW_CHANNEL}], got {list(servos)}")
        if yaw_angle is None:
            problems.append("ardupilot.yaw_servo_angle_deg: missing, expected MOT_YAW_SV_ANGLE in [5, 80] deg")
        lists_ok = all(len(servo_lists[k]) == n_servo
                       for k in ("servo_pwm_min_us", "servo_pwm_trim_us", "servo_pwm_max_us"))
        for j, s in enumerate(airframe.servos):
            if lists_ok:
                lo, tr, hi = (servo_lists[k][j] for k in ("servo_pwm_min_us", "servo_pwm_trim_us", "servo_pwm_max_us"))
                if not lo < tr < hi:
                    problems.append(f"ardupilot.servo_pwm_trim_us: expected min < trim < max for servo {s.name!r}, "
                                    f"got {lo} / {tr} / {hi}")
            if yaw_angle is not None and math.radians(yaw_angle) > min(-s.min_rad, s.max_rad) + 1e-9:
                problems.append(f"ardupilot.yaw_servo_angle_deg: expected at most the travel of servo {s.name!r} "
                                f"({math.degrees(min(-s.min_rad, s.max_rad)):.1f} deg), got {yaw_angle}")
            k_yaw = _yaw_per_tilt(airframe, j)
            if abs(k_yaw) < 1e-6:
                problems.append(f"ardupilot.servo_channels: servo {s.name!r} does not yaw the vehicle when it "
                                "tilts (no rotor on it, or a tilt axis through the CoG); expected a tail tilt")
                signs.append(1)
            else:
                signs.append(1 if k_yaw > 0 else -1)
    if problems:
        raise AirframeError(airframe.path, problems)
    return ArduPilotOutputs(
        frame_class=ap["frame_class"], frame_type=ap["frame_type"], motor_channels=motors,
        servo_channels=servos, motor_pwm_min_us=ap["motor_pwm_min_us"], motor_pwm_max_us=ap["motor_pwm_max_us"],
        servo_pwm_min_us=servo_lists["servo_pwm_min_us"], servo_pwm_trim_us=servo_lists["servo_pwm_trim_us"],
        servo_pwm_max_us=servo_lists["servo_pwm_max_us"], servo_reversed=servo_lists["servo_reversed"],
        yaw_servo_angle_rad=math.radians(yaw_angle) if yaw_angle is not None else 0.0, servo_sign=tuple(signs))


# --- the parameter file -------------------------------------------------------------------------
# ArduCopter's defaults for the motor range (AP_MotorsMulticopter var_info; notes section 4)
SPIN_ARM, SPIN_MIN, SPIN_MAX = 0.10, 0.15, 0.95
THST_HOVER_MIN, THST_HOVER_MAX = 0.125, 0.6875    # AP_MOTORS_THST_HOVER_MIN/MAX (AP_MotorsMulticopter.h)
SPIN_MARGIN = 0.03          # MOT_SPIN_MIN guidance: the throttle where the rotors start, plus 0.03
PARM_DIR = Path(__file__).resolve().parent.parent / "ardupilot_params"


@dataclass(frozen=True)
class Param:
    name: str
    value: float
    why: str = ""


@dataclass(frozen=True)
class ThrustCurve:
    """Static thrust against throttle of one rotor, with ArduPilot's fit of it.

    ArduPilot linearises thrust = (1 - e) a + e a^2 over a = (throttle - spin_min) / (spin_max - spin_min)
    (MOT_THST_EXPO = e, AP_Motors_Thrust_Linearization); MOT_THST_HOVER is the thrust fraction of the
    hover (a number in thrust space, learned in flight from this start value).
    """

    throttle: np.ndarray
    thrust_n: np.ndarray
    start_throttle: float       # lowest throttle with thrust (the rotor's dead band)
    spin_min: float
    expo: float
    hover_thrust: float
    hover_throttle: float


def static_thrust(airframe: Airframe, throttles, speeds: int = 161) -> np.ndarray:
    """Total static thrust (N) of the rotors at each throttle, in steady state, out of ground effect.

    Swept over the rotor speed up to the speed full throttle holds (trim.StaticRotors); thrust at a
    throttle is interpolated on that curve."""
    from .trim import StaticRotors
    rotors = StaticRotors(airframe)
    u, t = np.array([rotors.at(w) for w in np.linspace(0.0, rotors.full_throttle_speed(), speeds)]).T
    # where a range of speeds shares one throttle (an ESC that idles the rotor at zero throttle), the
    # rotor runs at the fastest of them: keep the points below every later throttle
    later_min = np.minimum.accumulate(np.r_[u[1:], math.inf][::-1])[::-1]
    keep = u < later_min
    return np.interp(np.asarray(throttles, float), u[keep], t[keep])


def thrust_curve(airframe: Airframe, points: int = 81) -> ThrustCurve:
    from .trim import find_hover
    u = np.linspace(0.0, 1.0, points)
    t = static_thrust(airframe, u)
    started = u[t > 1e-9 * t[-1]]
    start = float(started[0]) if len(started) else 0.0
    spin_min = max(SPIN_MIN, round(start + SPIN_MARGIN, 2))
    t_lo, t_hi = np.interp(spin_min, u, t), np.interp(SPIN_MAX, u, t)
    inside = (u >= spin_min) & (u <= SPIN_MAX)
    a = (u[inside] - spin_min) / (SPIN_MAX - spin_min)
    y = (t[inside] - t_lo) / (t_hi - t_lo)
    # least squares of y - a = e (a^2 - a)
    basis = a * a - a
    expo = float(np.clip(np.dot(basis, y - a) / np.dot(basis, basis), 0.0, 1.0))
    hover_u = float(np.mean(find_hover(airframe).throttles))
    a_h = (hover_u - spin_min) / (SPIN_MAX - spin_min)
    hover_t = (1.0 - expo) * a_h + expo * a_h * a_h
    return ThrustCurve(u, t, start, spin_min, round(expo, 3), round(float(hover_t), 3), hover_u)


def rest_battery_voltage(airframe: Airframe) -> float:
    """Terminal voltage of the plant's battery at rest, full (NaN when its fidelity has no battery)."""
    from .plant import Plant
    return Plant(airframe).truth().battery_voltage_v


def generate_params(airframe: Airframe) -> list[Param]:
    """ArduCopter parameters for the airframe, meant to be loaded after ArduPilot's own SITL defaults
    (``--defaults copter.parm,<ours>``): frame, outputs, motor range and thrust curve, tail servo,
    battery. Attitude gains stay ArduCopter's defaults (its SITL tuning for a 1-2 kg copter)."""
    o = ardupilot_outputs(airframe)
    p: list[Param] = [
        Param("FRAME_CLASS", o.frame_class, FRAME_NAMES[(o.frame_class, 0 if o.is_tricopter else o.frame_type)]),
        Param("FRAME_TYPE", o.frame_type),
    ]
    functions = {ch: MOTOR_FUNCTION_BASE + ch for ch in o.motor_channels}
    for j, ch in enumerate(o.servo_channels):
        functions[ch] = MOTOR_FUNCTION_BASE + TRI_YAW_CHANNEL       # 39: the tricopter yaw servo
    names = {ch: f"rotor {r.name}" for r, ch in zip(airframe.rotors, o.motor_channels)}
    names.update({ch: f"servo {s.name}" for s, ch in zip(airframe.servos, o.servo_channels)})
    for ch in range(1, max(8, max(functions)) + 1):
        p.append(Param(f"SERVO{ch}_FUNCTION", functions.get(ch, 0), names.get(ch, "")))
    for j, ch in enumerate(o.servo_channels):
        p += [Param(f"SERVO{ch}_MIN", o.servo_pwm_min_us[j]), Param(f"SERVO{ch}_TRIM", o.servo_pwm_trim_us[j]),
              Param(f"SERVO{ch}_MAX", o.servo_pwm_max_us[j]), Param(f"SERVO{ch}_REVERSED", o.servo_reversed[j])]
    if o.is_tricopter:
        p += [Param("MOT_YAW_SV_ANGLE", round(math.degrees(o.yaw_servo_angle_rad), 3),
                    "tail tilt at SERVO7_MAX (deg)"),
              Param("ATC_RAT_YAW_FLTE", 5.0, "as ArduPilot's copter-tri.parm")]
    curve = thrust_curve(airframe)
    p += [
        Param("MOT_PWM_TYPE", 0, "normal PWM"),
        Param("MOT_PWM_MIN", o.motor_pwm_min_us), Param("MOT_PWM_MAX", o.motor_pwm_max_us),
        Param("MOT_SPIN_ARM", round(max(SPIN_ARM, curve.spin_min - 0.05), 2)),
        Param("MOT_SPIN_MIN", curve.spin_min, f"rotors start at throttle {curve.start_throttle:.3f}"),
        Param("MOT_SPIN_MAX", SPIN_MAX),
        Param("MOT_THST_EXPO", curve.expo, "least-squares fit of the plant's static thrust curve"),
        Param("MOT_THST_HOVER", min(max(curve.hover_thrust, THST_HOVER_MIN), THST_HOVER_MAX),
              f"hover trim throttle {curve.hover_throttle:.4f}, thrust fraction {curve.hover_thrust:.3f}"
              + ("" if THST_HOVER_MIN <= curve.hover_thrust <= THST_HOVER_MAX else
                 f" (ArduPilot clamps it to [{THST_HOVER_MIN}, {THST_HOVER_MAX}])")),
        Param("MOT_HOVER_LEARN", 2, "learn and save the hover thrust"),
    ]
    volts = rest_battery_voltage(airframe)
    p += [Param("BATT_MONITOR", 4, "analogue voltage and current, which SITL feeds from the JSON battery"),
          Param("BATT_VOLT_MULT", 10.1, "SITL's power-brick model (V/10.1 on the pin)"),
          Param("BATT_AMP_PERVLT", 17.0, "SITL's power-brick model (I/17 on the pin)")]
    if math.isnan(volts):
        p += [Param("MOT_BAT_VOLT_MAX", 0, f"fidelity {airframe.fidelity} has no battery: no voltage compensation"),
              Param("MOT_BAT_VOLT_MIN", 0)]
    else:
        cells = max(1, round(volts / 4.2))
        p += [Param("SIM_BATT_VOLTAGE", round(volts, 3), "for SITL versions that ignore the JSON battery"),
              Param("MOT_BAT_VOLT_MAX", round(4.2 * cells, 2), f"{cells} cells, 4.2 V each"),
              Param("MOT_BAT_VOLT_MIN", round(3.3 * cells, 2), f"{cells} cells, 3.3 V each")]
    return p


def _value_text(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:.6g}"


def format_parm(airframe: Airframe, params: list[Param]) -> str:
    """The file ArduPilot reads (``NAME value`` lines; ``#`` starts a comment line, AP_Param::parse_param_line)."""
    lines = [f"# ArduCopter parameters for the {airframe.name} airframe (airframes/{Path(airframe.path).name}).",
             "# Generated by `sitl ardupilot-params --write`; do not edit: change the airframe file instead.",
             "# Load after ArduPilot's SITL defaults: --defaults $AP/Tools/autotest/default_params/copter.parm,<this file>",
             f"# Thrust curve and hover computed with the airframe's propulsion fidelity ({airframe.fidelity})."]
    for prm in params:
        if prm.why:
            lines.append(f"# {prm.why}")
        lines.append(f"{prm.name} {_value_text(prm.value)}")
    return "\n".join(lines) + "\n"


def parm_path(airframe: Airframe) -> Path:
    return PARM_DIR / f"{Path(airframe.path).stem}.parm"


def read_parm(text: str) -> dict[str, float]:
    """Parse a parameter file as ArduPilot does (AP_Param::parse_param_line): ``#`` lines are comments,
    name and value are split at blanks, commas, ``=`` or tabs."""
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line.startswith("#"):
            continue
        tokens = line.replace(",", " ").replace("=", " ").split()
        if len(tokens) >= 2:
            out[tokens[0]] = float(tokens[1])
    return out


# Values fitted to the plant's propulsion may move a little when it is retuned without the file going
# stale: ArduPilot learns the hover thrust in flight anyway. Everything else must match exactly.
FITTED_TOLERANCE = {"MOT_THST_EXPO": 0.02, "MOT_THST_HOVER": 0.02, "MOT_SPIN_MIN": 0.011, "MOT_SPIN_ARM": 0.011}


def stale_params(shipped: dict[str, float], generated: dict[str, float]) -> list[str]:
    """Names whose shipped value differs from the generated one (or that only one side has)."""
    return sorted(k for k in shipped.keys() | generated.keys()
                  if k not in shipped or k not in generated
                  or abs(shipped[k] - generated[k]) > FITTED_TOLERANCE.get(k, 1e-6 * max(1.0, abs(generated[k]))))
