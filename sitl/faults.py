"""Plant-side faults: what a broken propeller, motor or servo does to the physics.

Each fault is a field of :class:`PlantFaults`; the plant applies them where they act:
- ``propeller_thrust_scale[i]``: a damaged propeller (chipped or cracked blade) keeps this fraction
  of its C_T (the kernel scales the rotor's thrust; its torque is left as it was);
- ``motor_efficiency[i]``: the drive delivers this fraction of the commanded throttle (like
  ArduPilot's SIM_ENGINE_MUL on the command);
- ``motor_failed[i]``: the ESC stops driving the motor (throttle 0: the rotor spins down);
- ``servo_jam_rad[k]``: the servo goes to this angle and stays there whatever it is told (NaN: not jammed);
- ``servo_rate_scale[k]``: a slowed servo (its rate limit scaled).
Electrical and battery faults (open phase, ESC desync, capacity, resistance, dead cell) belong to the
propulsion model and sensor faults to the sensors.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PlantFaults:
    propeller_thrust_scale: np.ndarray
    motor_efficiency: np.ndarray
    motor_failed: np.ndarray
    servo_jam_rad: np.ndarray
    servo_rate_scale: np.ndarray

    @classmethod
    def none(cls, n_rotors: int, n_servos: int) -> "PlantFaults":
        return cls(np.ones(n_rotors), np.ones(n_rotors), np.zeros(n_rotors, bool), np.full(n_servos, np.nan),
                   np.ones(n_servos))

    def rotor_command(self, throttle: np.ndarray) -> np.ndarray:
        """Throttle as the drive sees it."""
        return np.where(self.motor_failed, 0.0, throttle * self.motor_efficiency)

    def servo_command(self, angle: np.ndarray) -> np.ndarray:
        return np.where(np.isnan(self.servo_jam_rad), angle, self.servo_jam_rad)
