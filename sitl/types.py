"""The two records that cross the plant's boundary: commands in, truth out."""
from __future__ import annotations

from dataclasses import MISSING, dataclass, fields

import numpy as np


@dataclass
class ActuatorCommands:
    """What the autopilot asks of the actuators, in SI units.

    rotor_throttle: one value in [0, 1] per rotor, in the airframe file's rotor order.
    servo_angle_rad: commanded angle of each [[servo]] of the airframe, in its order.
    rotor_speed_rad_s: only for the ``mechanical`` fidelity (ideal rotors, used by trim):
    the rotor speeds themselves.
    """

    rotor_throttle: np.ndarray
    servo_angle_rad: np.ndarray
    rotor_speed_rad_s: np.ndarray | None = None

    @classmethod
    def idle(cls, n_rotors: int, n_servos: int) -> "ActuatorCommands":
        return cls(np.zeros(n_rotors), np.zeros(n_servos))


@dataclass(frozen=True)
class Truth:
    """The plant's true state after a step (NED, FRD, body->NED quaternion w,x,y,z, SI)."""

    time_us: int
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    quaternion_wxyz: np.ndarray
    angular_velocity_frd_rad_s: np.ndarray
    acceleration_ned_m_s2: np.ndarray        # kinematic acceleration of the CoG
    specific_force_frd_m_s2: np.ndarray      # what an ideal accelerometer reads (a - g, in body)
    rotor_speed_rad_s: np.ndarray            # magnitude of each rotor's speed
    servo_angle_rad: np.ndarray
    air_density_kg_m3: float
    altitude_amsl_m: float
    wind_ned_m_s: np.ndarray
    on_ground: bool
    battery_voltage_v: float                 # terminal voltage U_AB (seed 1 eq. 39)
    battery_current_a: float
    battery_soc: float                       # 0..1
    battery_consumed_mah: float
    motor_current_a: np.ndarray              # DC current drawn by each ESC

    @classmethod
    def from_fields(cls, values: dict) -> "Truth":
        """Truth(**values), for the plant's hot path: the same object without the generated frozen
        __init__, which spends ~2 us of a ~10 us Plant.truth() on one object.__setattr__ per field.
        values must name every field, in the order of the class (Plant.truth does; nothing is checked)."""
        truth = object.__new__(cls)
        truth.__dict__.update(values)
        return truth


# from_fields is Truth(**values) only while __init__ does nothing but store the fields
if (hasattr(Truth, "__post_init__") or hasattr(Truth, "__slots__")
        or any(f.default is not MISSING or f.default_factory is not MISSING or not f.init for f in fields(Truth))):
    raise TypeError("Truth.from_fields assumes a plain frozen dataclass: update it with the class")
