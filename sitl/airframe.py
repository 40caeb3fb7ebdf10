"""Airframe files: the one place that reads TOML.

An airframe file (``airframes/*.toml``) holds every number of a vehicle: geometry, mass,
propeller, propulsion, battery, landing gear and the autopilot channel maps. This module
validates it against the declarative ``SCHEMA`` below and returns an immutable
:class:`Airframe`. Every problem in a file is reported at once, each naming the file, the key
and what was expected (:class:`AirframeError`).

Units are in the key names (``_m``, ``_kg``, ``_rad_s`` ...). Body frame is FRD; a rotor is
placed by its arm angle from the nose, positive towards the right wing (clockwise seen from
above, as seed 2 numbers the rotors, Fig. 2), and its arm length.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np


class AirframeError(ValueError):
    """All problems found in one airframe file."""

    def __init__(self, path: str | Path, problems: list[str]):
        self.path = str(path)
        self.problems = problems
        lines = "\n".join(f"  - {p}" for p in problems)
        super().__init__(f"{self.path}: {len(problems)} problem(s):\n{lines}")


@dataclass(frozen=True)
class Key:
    """One key of the schema: its kind, whether it is required, its range.

    kind: ``float``, ``int``, ``str``, ``bool``, ``floats`` (list of numbers, ``length`` if set),
    ``ints``, ``table`` (list of lists of numbers), ``points`` (list of [x, y, z]).
    """

    kind: str
    required: bool = True
    low: float | None = None
    high: float | None = None
    choices: tuple = ()
    length: int | None = None
    default: Any = None
    doc: str = ""

    def expected(self) -> str:
        what = {
            "float": "a number", "int": "an integer", "str": "a string", "bool": "true or false",
            "floats": "a list of numbers", "ints": "a list of integers",
            "table": "a list of lists of numbers", "points": "a list of [x, y, z] points in metres",
        }[self.kind]
        if self.length is not None:
            what += f" of length {self.length}"
        if self.choices:
            what += " among " + ", ".join(repr(c) for c in self.choices)
        if self.low is not None or self.high is not None:
            lo = "-inf" if self.low is None else f"{self.low:g}"
            hi = "inf" if self.high is None else f"{self.high:g}"
            what += f" in [{lo}, {hi}]"
        return what


MAX_CONTACT_POINTS = 32

# Sections that appear once (TOML tables) and sections that repeat (arrays of tables).
# A section absent from an airframe is allowed only if it is listed in OPTIONAL_SECTIONS.
SCHEMA: dict[str, dict[str, Key]] = {
    "airframe": {
        "name": Key("str"),
        "description": Key("str", required=False, default=""),
        "source": Key("str", required=False, default="", doc="where the numbers come from"),
    },
    "body": {
        "mass_kg": Key("float", low=0.01, high=1000.0),
        "inertia_diag_kg_m2": Key("floats", length=3, low=1e-7, high=1000.0,
                                  doc="J_xx, J_yy, J_zz about the CoG, FRD (seed 2 eq. 1.3)"),
        "drag_coefficient_n_s2_m2": Key("floats", length=3, low=0.0, high=100.0,
                                        doc="C_d per body axis x, y, z (seed 2 eq. 1.19)"),
        "quaternion_norm_gain_per_s": Key("float", required=False, low=0.0, high=100.0, default=1.0,
                                          doc="K_q of seed 1 eq. 49"),
    },
    "propeller": {
        "model": Key("str", choices=("table", "lumped")),
        "diameter_m": Key("float", low=0.01, high=5.0),
        "blade_count": Key("int", required=False, low=1, high=8, default=2),
        "rotor_inertia_kg_m2": Key("float", low=0.0, high=1.0,
                                   doc="I_s + I_P of seed 1 (J_m of seed 2): spinning motor bell and propeller"),
        # model = "table" (seed 1 eq. 7-12): C_T, C_P against advance ratio J, one row per rpm
        "speed_rpm": Key("floats", required=False, low=0.0, high=100000.0),
        "advance_ratio": Key("floats", required=False, low=0.0, high=5.0),
        "thrust_coefficient": Key("table", required=False, low=-1.0, high=1.0),
        "power_coefficient": Key("table", required=False, low=-1.0, high=1.0),
        # model = "lumped" (seed 2 eq. 1.4-1.5): T = C_T w^2, M = C_M w^2
        "thrust_coefficient_n_s2": Key("float", required=False, low=0.0, high=10.0),
        "torque_coefficient_n_m_s2": Key("float", required=False, low=0.0, high=10.0),
    },
    "rotor": {
        "name": Key("str"),
        "arm_angle_deg": Key("float", low=-360.0, high=360.0),
        "arm_length_m": Key("float", low=0.0, high=10.0),
        "height_m": Key("float", required=False, low=-2.0, high=2.0, default=0.0,
                        doc="z of the rotor hub in FRD (negative = above the CoG)"),
        "spin": Key("str", choices=("cw", "ccw"), doc="sense of rotation seen from above"),
        "tilt_servo": Key("str", required=False, default="", doc="name of the [[servo]] that tilts it"),
    },
    "servo": {
        "name": Key("str"),
        "axis": Key("floats", length=3, low=-1.0, high=1.0,
                    doc="body axis the mount turns about; the angle is right-handed about it"),
        "min_rad": Key("float", low=-math.pi, high=math.pi),
        "max_rad": Key("float", low=-math.pi, high=math.pi),
        "rate_limit_rad_s": Key("float", low=0.01, high=100.0),
        "natural_frequency_rad_s": Key("float", low=0.1, high=1000.0),
        "damping_ratio": Key("float", low=0.05, high=5.0),
        "mount_inertia_kg_m2": Key("float", low=0.0, high=1.0, doc="I_zn of seed 1 eq. 58/62"),
    },
    "propulsion": {
        "fidelity": Key("str", choices=("first_order", "averaged", "switching")),
        # first_order (seed 2 eq. 1.17)
        "throttle_to_speed_slope_rad_s": Key("float", required=False, low=0.0, high=1e5, doc="C_R"),
        "throttle_to_speed_offset_rad_s": Key("float", required=False, low=-1e5, high=1e5, doc="w_b"),
        "time_constant_s": Key("float", required=False, low=1e-4, high=10.0, doc="T_m"),
        "drive_efficiency": Key("float", required=False, low=0.05, high=1.0,
                                doc="first_order: shaft power / battery power of one motor and ESC"),
        # averaged / switching (propulsion.py): numerical sub-steps of the electrical plant
        "electrical_substep_s": Key("float", required=False, low=1e-7, high=1e-3, default=1e-3,
                                    doc="switching: longest sub-step (exact between events for the speed "
                                        "held over a sub-step; shorter only shortens that hold)"),
        "averaged_substep_s": Key("float", required=False, low=1e-6, high=1e-2, default=1e-3,
                                  doc="averaged: sub-step of the sector-averaged motors and battery"),
    },
    # BLDC motor, seed 1 eq. 22-32 (bldc_motor.py); required by fidelity averaged and switching
    "motor": {
        "phase_to_phase_resistance_ohm": Key("float", low=1e-4, high=100.0,
                                             doc="R of seed 1 eq. 22 (R_a + R_b), between two motor leads"),
        "phase_to_phase_inductance_h": Key("float", low=1e-7, high=1.0, doc="L of seed 1 eq. 22 (L_a + L_b)"),
        "back_emf_constant_v_s_rad": Key("float", low=1e-5, high=10.0,
                                         doc="k_e of seed 1 eq. 26 per phase (= k_i of eq. 29 in SI); "
                                             "KV = 60 / (2 pi 2 k_e) rpm/V"),
        "pole_count": Key("int", low=2, high=100, doc="P of seed 1 eq. 30-31 (magnet poles, even)"),
        "viscous_damping_n_m_s_rad": Key("float", low=0.0, high=1.0, doc="B of seed 1 eq. 25"),
        "friction_torque_n_m": Key("float", low=0.0, high=10.0, doc="Coulomb friction / no-load loss torque"),
        "pwm_ripple_resistance_ohm": Key("float", required=False, low=0.0, high=1000.0, default=0.0,
                                         doc="effective phase-to-phase resistance the PWM ripple current "
                                             "sees (copper AC and iron losses; bldc_motor.pwm_ripple_loss)"),
        "source": Key("str", required=False, default="", doc="where the numbers come from"),
    },
    # ESC (esc.py): throttle to duty; all keys have defaults (an ideal, linear ESC)
    "esc": {
        "throttle_dead_band": Key("float", required=False, low=0.0, high=0.5, default=0.0,
                                  doc="throttle at or below which the ESC is off (all switches open)"),
        "min_duty": Key("float", required=False, low=0.0, high=1.0, default=0.0,
                        doc="PWM duty just above the dead band"),
        "max_duty": Key("float", required=False, low=0.0, high=1.0, default=1.0, doc="PWM duty at throttle 1"),
        "duty_curve": Key("floats", required=False, low=0.0, high=1.0, length=11, default=[],
                          doc="duty at 11 evenly spaced throttles from the dead band to 1 (replaces "
                              "min_duty/max_duty; a measured ESC's map)"),
        "duty_slew_per_s": Key("float", required=False, low=0.0, high=1e6, default=0.0,
                               doc="ramp: largest duty change per second (0 = no ramp)"),
        "timing_advance_deg": Key("float", required=False, low=0.0, high=30.0, default=0.0,
                                  doc="commutation advance, electrical degrees (switching level only)"),
        "quiescent_current_a": Key("float", required=False, low=0.0, high=5.0, default=0.0,
                                   doc="DC current the ESC draws for itself (MCU, gate drivers, switching)"),
        "pwm_frequency_hz": Key("float", required=False, low=1000.0, high=200000.0, default=24000.0,
                                doc="PWM frequency (sets the ripple current of the PWM ripple loss)"),
        "source": Key("str", required=False, default=""),
    },
    # Li-Po battery, seed 1 eq. 38-43 (battery.py)
    "battery": {
        "cells_in_series": Key("int", low=1, high=24),
        "cells_in_parallel": Key("int", required=False, low=1, high=20, default=1),
        "capacity_mah": Key("float", low=1.0, high=1e6, doc="pack capacity as labelled (C of seed 1 eq. 38)"),
        "cell_ocv_soc": Key("floats", low=0.0, high=1.0, doc="SOC grid of the open-circuit voltage table"),
        "cell_ocv_v": Key("floats", low=2.0, high=4.5, doc="E(SOC) of one cell (seed 1 eq. 39), V"),
        "cell_series_resistance_ohm": Key("float", low=0.0, high=10.0, doc="R_S of one cell (seed 1 eq. 39)"),
        "cell_transient_resistance_ohm": Key("float", low=0.0, high=10.0, doc="R_T of one cell (seed 1 eq. 40)"),
        "cell_transient_capacitance_f": Key("float", low=0.0, high=1e7, doc="C_T of one cell (seed 1 eq. 40)"),
        "initial_soc": Key("float", required=False, low=0.0, high=1.0, default=1.0),
        "source": Key("str", required=False, default="", doc="where the numbers come from"),
    },
    "landing_gear": {
        "contact_points_m": Key("points", low=-10.0, high=10.0,
                                doc=f"FRD body positions of the feet, 3 to {MAX_CONTACT_POINTS}, around the CoG"),
        "stiffness_n_m": Key("float", low=1.0, high=1e6),
        "damping_n_s_m": Key("float", low=0.0, high=1e5),
        "friction_coefficient": Key("float", low=0.0, high=5.0),
    },
    # full-scale ranges of the sensors (sitl/sensors.py SensorRanges); defaults: common flight parts
    "sensors": {
        "accel_full_scale_g": Key("float", required=False, low=2.0, high=64.0, default=16.0,
                                  doc="accelerometer saturates at +- this (ICM-42688-P, BMI088: 16 g)"),
        "gyro_full_scale_deg_s": Key("float", required=False, low=125.0, high=4000.0, default=2000.0,
                                     doc="gyro saturates at +- this (ICM-42688-P, BMI088: 2000 deg/s)"),
        "baro_min_pressure_pa": Key("float", required=False, low=0.0, high=120000.0, default=1000.0,
                                    doc="lowest pressure the barometer reports (MS5611: 10 mbar)"),
        "baro_max_pressure_pa": Key("float", required=False, low=50000.0, high=200000.0, default=120000.0,
                                    doc="highest pressure the barometer reports (MS5611: 1200 mbar)"),
        "gps_max_speed_m_s": Key("float", required=False, low=1.0, high=2000.0, default=500.0,
                                 doc="fastest velocity the GPS reports (u-blox M8/M9: 500 m/s)"),
        "gps_max_altitude_m": Key("float", required=False, low=100.0, high=100000.0, default=50000.0,
                                  doc="highest altitude AMSL the GPS reports (u-blox M8/M9: 50 000 m)"),
    },
    "px4": {
        "motor_channels": Key("ints", low=0, high=15,
                              doc="HIL_ACTUATOR_CONTROLS index that drives each rotor, in rotor order"),
        "servo_channels": Key("ints", required=False, low=0, high=15, default=[],
                              doc="HIL_ACTUATOR_CONTROLS index of each servo, in servo order"),
    },
    "ardupilot": {
        "frame_class": Key("int", low=0, high=20),
        "frame_type": Key("int", low=0, high=20),
        "motor_channels": Key("ints", low=1, high=32, doc="SERVOn (1-based) that drives each rotor"),
        "servo_channels": Key("ints", required=False, low=1, high=32, default=[]),
        # PWM ranges of the outputs (ardupilot-sitl-notes.md section 4); written to the .parm files
        # by sitl/ardupilot_params.py and used by mavlink_bridge/ardupilot_json.py to decode them.
        "motor_pwm_min_us": Key("int", required=False, low=800, high=2200, default=1000, doc="MOT_PWM_MIN"),
        "motor_pwm_max_us": Key("int", required=False, low=800, high=2200, default=2000, doc="MOT_PWM_MAX"),
        "servo_pwm_min_us": Key("ints", required=False, low=800, high=2200, default=None,
                                doc="SERVOn_MIN of each servo, in servo order"),
        "servo_pwm_trim_us": Key("ints", required=False, low=800, high=2200, default=None,
                                 doc="SERVOn_TRIM of each servo, in servo order"),
        "servo_pwm_max_us": Key("ints", required=False, low=800, high=2200, default=None,
                                doc="SERVOn_MAX of each servo, in servo order"),
        "servo_reversed": Key("ints", required=False, low=0, high=1, default=None,
                              doc="SERVOn_REVERSED (0 or 1) of each servo, in servo order"),
        "yaw_servo_angle_deg": Key("float", required=False, low=5.0, high=80.0, default=None,
                                   doc="MOT_YAW_SV_ANGLE: tail tilt at SERVOn_MAX (tricopter)"),
    },
}
ARRAY_SECTIONS = {"rotor", "servo"}
OPTIONAL_SECTIONS = {"servo", "px4", "ardupilot", "motor", "esc", "sensors"}


def _check_value(key: Key, value: Any) -> str | None:
    """Return None when value fits key, else what was wrong."""

    def number_ok(v: Any, integer: bool = False) -> bool:
        if isinstance(v, bool):
            return False
        if integer:
            return isinstance(v, int)
        return isinstance(v, (int, float)) and math.isfinite(v)

    def in_range(v: float) -> bool:
        return (key.low is None or v >= key.low) and (key.high is None or v <= key.high)

    k = key.kind
    if k in ("float", "int"):
        if not number_ok(value, k == "int"):
            return f"got {value!r}"
        if not in_range(value):
            return f"got {value!r}, out of range"
    elif k == "str":
        if not isinstance(value, str):
            return f"got {value!r}"
        if key.choices and value not in key.choices:
            return f"got {value!r}"
    elif k == "bool":
        if not isinstance(value, bool):
            return f"got {value!r}"
    elif k in ("floats", "ints"):
        if not isinstance(value, list) or not all(number_ok(v, k == "ints") for v in value):
            return f"got {value!r}"
        if key.length is not None and len(value) != key.length:
            return f"got {len(value)} values"
        if not all(in_range(v) for v in value):
            return f"got {value!r}, out of range"
    elif k == "table":
        if (not isinstance(value, list) or not value
                or not all(isinstance(r, list) and r and all(number_ok(v) for v in r) for r in value)):
            return "got something else"
        if len({len(r) for r in value}) != 1:
            return "rows of different lengths"
        if not all(in_range(v) for r in value for v in r):
            return "a value out of range"
    elif k == "points":
        if (not isinstance(value, list) or not value
                or not all(isinstance(p, list) and len(p) == 3 and all(number_ok(v) for v in p)
                           for p in value)):
            return "got something else"
        if not all(in_range(v) for p in value for v in p):
            return "a coordinate out of range"
    return None


def _validate_section(name: str, data: Any, where: str, problems: list[str]) -> dict:
    schema = SCHEMA[name]
    if not isinstance(data, dict):
        problems.append(f"[{where}]: expected a table of keys, got {type(data).__name__}")
        return {}
    out: dict[str, Any] = {}
    for key_name, value in data.items():
        if key_name not in schema:
            known = ", ".join(sorted(schema))
            problems.append(f"{where}.{key_name}: unknown key (known keys: {known})")
            continue
        spec = schema[key_name]
        wrong = _check_value(spec, value)
        if wrong:
            problems.append(f"{where}.{key_name}: expected {spec.expected()}, {wrong}")
        else:
            out[key_name] = value
    for key_name, spec in schema.items():
        if key_name not in data:
            if spec.required:
                problems.append(f"{where}.{key_name}: missing, expected {spec.expected()}"
                                + (f" ({spec.doc})" if spec.doc else ""))
            else:
                out[key_name] = spec.default
    return out


@dataclass(frozen=True)
class Rotor:
    name: str
    position_m: np.ndarray          # FRD body
    spin_sign: int                  # +1 = ccw seen from above: spin vector along the thrust axis
    thrust_axis: np.ndarray         # unit vector of thrust, FRD, before any tilt (up = -z)
    tilt_servo: int                 # index into Airframe.servos, or -1


@dataclass(frozen=True)
class Servo:
    name: str
    axis: np.ndarray
    min_rad: float
    max_rad: float
    rate_limit_rad_s: float
    natural_frequency_rad_s: float
    damping_ratio: float
    mount_inertia_kg_m2: float


@dataclass(frozen=True)
class Airframe:
    """Validated, immutable vehicle parameters. ``sections`` holds every section as read."""

    path: str
    name: str
    mass_kg: float
    inertia_kg_m2: np.ndarray       # 3x3, diagonal
    rotors: tuple[Rotor, ...]
    servos: tuple[Servo, ...]
    sections: Mapping[str, Any] = field(repr=False)

    def section(self, name: str) -> Mapping[str, Any]:
        return self.sections[name]

    @property
    def fidelity(self) -> str:
        return self.sections["propulsion"]["fidelity"]

    @property
    def propeller(self) -> Mapping[str, Any]:
        return self.sections["propeller"]


def _freeze(value: Any) -> Any:
    if isinstance(value, dict):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _cross_checks(sec: dict, problems: list[str]) -> None:
    """Checks that involve several keys."""
    prop = sec.get("propeller", {})
    if prop.get("model") == "table":
        for k in ("speed_rpm", "advance_ratio", "thrust_coefficient", "power_coefficient"):
            if prop.get(k) is None:
                problems.append(f"propeller.{k}: missing, required when model = 'table'")
        rpm, adv = prop.get("speed_rpm"), prop.get("advance_ratio")
        for k in ("thrust_coefficient", "power_coefficient"):
            tab = prop.get(k)
            if tab is not None and rpm is not None and adv is not None:
                if len(tab) != len(rpm) or len(tab[0]) != len(adv):
                    problems.append(f"propeller.{k}: expected {len(rpm)} rows (speed_rpm) of "
                                    f"{len(adv)} values (advance_ratio), got {len(tab)} x {len(tab[0])}")
        for k in ("speed_rpm", "advance_ratio"):
            v = prop.get(k)
            if v is not None and (len(v) < 1 or any(b <= a for a, b in zip(v, v[1:]))):
                problems.append(f"propeller.{k}: expected strictly increasing values")
    elif prop.get("model") == "lumped":
        for k in ("thrust_coefficient_n_s2", "torque_coefficient_n_m_s2"):
            if prop.get(k) is None:
                problems.append(f"propeller.{k}: missing, required when model = 'lumped'")
    pro = sec.get("propulsion", {})
    if pro.get("fidelity") == "first_order":
        for k in ("throttle_to_speed_slope_rad_s", "throttle_to_speed_offset_rad_s", "time_constant_s"):
            if pro.get(k) is None:
                problems.append(f"propulsion.{k}: missing, required when fidelity = 'first_order'")
        if pro.get("drive_efficiency") is None:
            problems.append("propulsion.drive_efficiency: missing, required when fidelity = 'first_order' "
                            "(battery power = shaft power / drive_efficiency)")
    if pro.get("fidelity") in ("averaged", "switching") and "motor" not in sec:
        problems.append(f"[motor]: missing section, required when propulsion.fidelity = '{pro['fidelity']}'")
    mot = sec.get("motor", {})
    if mot.get("pole_count", 2) % 2:
        problems.append(f"motor.pole_count: expected an even number of magnet poles, got {mot['pole_count']}")
    esc = sec.get("esc", {})
    if esc and esc.get("min_duty", 0.0) >= esc.get("max_duty", 1.0):
        problems.append(f"esc.max_duty: expected more than esc.min_duty = {esc['min_duty']}")
    curve = esc.get("duty_curve") or []
    if curve and (curve[1] <= curve[0] or any(b < a for a, b in zip(curve, curve[1:]))):
        problems.append(f"esc.duty_curve: expected duties that rise from the first point and never fall, got {curve}")
    bat = sec.get("battery", {})
    soc, ocv = bat.get("cell_ocv_soc"), bat.get("cell_ocv_v")
    if soc is not None and ocv is not None:
        if len(soc) != len(ocv) or len(soc) < 2:
            problems.append(f"battery.cell_ocv_v: expected one voltage per cell_ocv_soc point "
                            f"(at least 2), got {len(ocv)} for {len(soc)}")
        if any(b <= a for a, b in zip(soc, soc[1:])):
            problems.append("battery.cell_ocv_soc: expected strictly increasing values")
        if any(b < a for a, b in zip(ocv, ocv[1:])):
            problems.append("battery.cell_ocv_v: expected values that do not fall as the SOC rises")
    if bat and bat.get("cell_transient_resistance_ohm", 0.0) > 0.0 and bat.get("cell_transient_capacitance_f") == 0.0:
        problems.append("battery.cell_transient_capacitance_f: expected > 0 when cell_transient_resistance_ohm > 0")
    servo_names = [s.get("name") for s in sec.get("servo", [])]
    if len(servo_names) > 8:
        problems.append(f"[[servo]]: expected at most 8 servos, got {len(servo_names)}")
    for i, s in enumerate(sec.get("servo", [])):
        if "min_rad" in s and "max_rad" in s and s["min_rad"] >= s["max_rad"]:
            problems.append(f"servo[{i}].max_rad: expected more than min_rad = {s['min_rad']}")
        if "axis" in s and abs(np.linalg.norm(s["axis"]) - 1.0) > 1e-6:
            problems.append(f"servo[{i}].axis: expected a unit vector, got {s['axis']}")
    for i, r in enumerate(sec.get("rotor", [])):
        t = r.get("tilt_servo", "")
        if t and t not in servo_names:
            problems.append(f"rotor[{i}].tilt_servo: expected one of the [[servo]] names {servo_names}, got {t!r}")
    n_rotor, n_servo = len(sec.get("rotor", [])), len(sec.get("servo", []))
    for ap in ("px4", "ardupilot"):
        if ap in sec:
            motors, servos = list(sec[ap].get("motor_channels", [])), list(sec[ap].get("servo_channels", []))
            if len(motors) != n_rotor:
                problems.append(f"{ap}.motor_channels: expected {n_rotor} channels (one per [[rotor]])")
            if len(servos) != n_servo:
                problems.append(f"{ap}.servo_channels: expected {n_servo} channels (one per [[servo]])")
            twice = sorted({c for c in motors + servos if (motors + servos).count(c) > 1})
            if twice:
                problems.append(f"{ap}.motor_channels / servo_channels: expected every output channel once, "
                                f"got {twice} more than once (one output cannot drive two actuators)")
    sensors = sec.get("sensors", {})
    if sensors and sensors["baro_min_pressure_pa"] >= sensors["baro_max_pressure_pa"]:
        problems.append(f"sensors.baro_max_pressure_pa: expected more than baro_min_pressure_pa = "
                        f"{sensors['baro_min_pressure_pa']}")
    if "landing_gear" in sec:
        _check_support(sec["landing_gear"].get("contact_points_m"), problems)


def _check_support(points, problems: list[str]) -> None:
    """The feet must be 3..MAX_CONTACT_POINTS and surround the CoG: else the gear has no static
    equilibrium (sitl/plant.py ground_equilibrium) and the vehicle cannot stand on the ground."""
    if points is None:
        return
    where = "landing_gear.contact_points_m"
    if not 3 <= len(points) <= MAX_CONTACT_POINTS:
        problems.append(f"{where}: expected 3 to {MAX_CONTACT_POINTS} feet, got {len(points)}")
        return
    hull = _convex_hull([(float(p[0]), float(p[1])) for p in points])
    margin = 1e-3                   # m: the CoG this far inside every edge
    inside = len(hull) >= 3 and all(
        (bx - ax) * (0.0 - ay) - (by - ay) * (0.0 - ax) > margin * math.hypot(bx - ax, by - ay)
        for (ax, ay), (bx, by) in zip(hull, hull[1:] + hull[:1]))
    if not inside:
        problems.append(f"{where}: expected feet whose footprint (x, y) surrounds the CoG (0, 0) by at least "
                        f"{margin * 1e3:g} mm, else the vehicle has no static equilibrium on the ground")


def _convex_hull(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Counter-clockwise convex hull (Andrew's monotone chain), collinear points dropped."""
    pts = sorted(set(points))
    if len(pts) < 3:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    upper: list = []
    for chain, seq in ((lower, pts), (upper, reversed(pts))):
        for p in seq:
            while len(chain) >= 2 and cross(chain[-2], chain[-1], p) <= 0:
                chain.pop()
            chain.append(p)
    return lower[:-1] + upper[:-1]


def parse_airframe(data: dict, path: str | Path = "<airframe>") -> Airframe:
    problems: list[str] = []
    sec: dict[str, Any] = {}
    for name, value in data.items():
        if name not in SCHEMA:
            problems.append(f"[{name}]: unknown section (known sections: {', '.join(sorted(SCHEMA))})")
            continue
        if name in ARRAY_SECTIONS:
            if not isinstance(value, list):
                problems.append(f"[[{name}]]: expected an array of tables ([[{name}]])")
                continue
            sec[name] = [_validate_section(name, v, f"{name}[{i}]", problems) for i, v in enumerate(value)]
        else:
            sec[name] = _validate_section(name, value, name, problems)
    for name in SCHEMA:
        if name not in data and name not in OPTIONAL_SECTIONS:
            problems.append(f"[{name}]: missing section")
    if not problems:
        _cross_checks(sec, problems)
    if problems:
        raise AirframeError(path, problems)

    servos = tuple(
        Servo(name=s["name"], axis=np.asarray(s["axis"], float), min_rad=s["min_rad"], max_rad=s["max_rad"],
              rate_limit_rad_s=s["rate_limit_rad_s"], natural_frequency_rad_s=s["natural_frequency_rad_s"],
              damping_ratio=s["damping_ratio"], mount_inertia_kg_m2=s["mount_inertia_kg_m2"])
        for s in sec.get("servo", []))
    servo_index = {s.name: i for i, s in enumerate(servos)}
    rotors = []
    for r in sec["rotor"]:
        a = math.radians(r["arm_angle_deg"])
        pos = np.array([r["arm_length_m"] * math.cos(a), r["arm_length_m"] * math.sin(a), r["height_m"]])
        rotors.append(Rotor(name=r["name"], position_m=pos, spin_sign=1 if r["spin"] == "ccw" else -1,
                            thrust_axis=np.array([0.0, 0.0, -1.0]),
                            tilt_servo=servo_index.get(r["tilt_servo"], -1)))
    for arr in [*(r.position_m for r in rotors), *(s.axis for s in servos)]:
        arr.setflags(write=False)
    inertia = np.diag(sec["body"]["inertia_diag_kg_m2"]).astype(float)
    inertia.setflags(write=False)
    return Airframe(path=str(path), name=sec["airframe"]["name"], mass_kg=float(sec["body"]["mass_kg"]),
                    inertia_kg_m2=inertia, rotors=tuple(rotors), servos=servos, sections=_freeze(sec))


MAX_FILE_BYTES = 4 << 20          # an airframe or scenario file is a few kB; /dev/zero is not one


def read_text_file(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> str:
    """The UTF-8 text of a small regular file; OSError or ValueError with a message that says what
    is wrong (not a regular file, too large, not UTF-8, unreadable) without the path (the caller
    names the file)."""
    import os
    import stat
    with open(path, "rb") as f:          # FileNotFoundError, PermissionError, IsADirectoryError
        mode = os.fstat(f.fileno()).st_mode
        if not stat.S_ISREG(mode):
            raise ValueError("not a regular file" + (" (a directory)" if stat.S_ISDIR(mode) else
                                                     " (a device, pipe or socket)"))
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"larger than {max_bytes} bytes: not the file expected here")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise ValueError(f"not UTF-8 text: byte 0x{data[e.start]:02x} on line {line}") from None


def load_airframe(path: str | Path) -> Airframe:
    """Read and validate an airframe file; raises AirframeError listing every problem."""
    path = Path(path)
    try:
        data = tomllib.loads(read_text_file(path))
    except FileNotFoundError:
        raise AirframeError(path, ["file not found"]) from None
    except OSError as e:
        raise AirframeError(path, [f"cannot read it: {e.strerror or e}"]) from None
    except tomllib.TOMLDecodeError as e:
        raise AirframeError(path, [f"not valid TOML: {e}"]) from None
    except ValueError as e:
        raise AirframeError(path, [str(e)]) from None
    return parse_airframe(data, path)


AIRFRAME_DIR = Path(__file__).resolve().parent.parent / "airframes"


def shipped_airframes() -> list[Path]:
    return sorted(AIRFRAME_DIR.glob("*.toml"))


def resolve_airframe_path(name_or_path: str) -> Path:
    """Accept a path or the stem of a shipped airframe (``tricopter``)."""
    p = Path(name_or_path)
    if p.exists() or p.suffix == ".toml":
        return p
    return AIRFRAME_DIR / f"{name_or_path}.toml"
