"""ArduPilot's view of an airframe: output channels, PWM ranges, tail tilt, and the parameter file.

Everything ArduCopter must be told about a vehicle comes from the airframe's ``[ardupilot]``
section, so the shipped ``ardupilot/*.parm`` files are generated, not written by hand, and cannot
drift from the airframe files (``sitl ardupilot-params --check`` compares them).

References (all in /work/shared/reference):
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
        lists_ok = all(len(v) == n_servo for v in servo_lists.values())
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
