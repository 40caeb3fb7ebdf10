"""Hover trim and its stability: the use the seed-1 model was built for.

The hover equilibrium is found with scipy over the rotor speeds, the servo angles (the tail tilt
that cancels the yaw torque) and the roll and pitch angles (a tilted tail thrust has a sideways
component that the vehicle must lean against), with the vehicle out of ground effect and contact.
The plant (ideal rotors, servos in their loops) is then linearised numerically about it, with the
attitude perturbed as a small rotation vector so that the state has no redundant coordinate, and
its eigenvalues are reported.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from . import propulsion
from .airframe import Airframe
from .atmosphere import STANDARD_GRAVITY_M_S2
from .plant import KernelParams, evaluate_derivatives, state_size
from .rigid_body import POS, QUAT, RATE, RIGID_STATE_SIZE, VEL
from .rotations import quaternion_from_euler, quaternion_multiply

TRIM_HEIGHT_M = 10.0


@dataclass
class Trim:
    airframe: str
    fidelity: str
    rotor_speeds_rad_s: np.ndarray
    throttles: np.ndarray
    servo_angles_rad: np.ndarray
    roll_rad: float
    pitch_rad: float
    thrusts_n: np.ndarray
    shaft_torques_nm: np.ndarray
    state: np.ndarray
    max_state_derivative: float
    eigenvalues: np.ndarray
    unstable_modes: int

    def as_dict(self) -> dict:
        d = {
            "airframe": self.airframe,
            "fidelity": self.fidelity,
            "rotor_speeds_rad_s": self.rotor_speeds_rad_s.tolist(),
            "throttles": self.throttles.tolist(),
            "servo_angles_rad": self.servo_angles_rad.tolist(),
            "roll_rad": self.roll_rad,
            "pitch_rad": self.pitch_rad,
            "thrusts_n": self.thrusts_n.tolist(),
            "shaft_torques_nm": self.shaft_torques_nm.tolist(),
            "max_state_derivative": self.max_state_derivative,
            "eigenvalues": [[float(e.real), float(e.imag)] for e in self.eigenvalues],
            "unstable_modes": self.unstable_modes,
        }
        if len(self.servo_angles_rad):
            d["tail_tilt_rad"] = float(self.servo_angles_rad[0])
        return d


def hover_state(airframe: Airframe, servo_angles, roll: float, pitch: float) -> np.ndarray:
    x = np.zeros(state_size(airframe))
    x[POS + 2] = -TRIM_HEIGHT_M
    x[QUAT:QUAT + 4] = quaternion_from_euler(roll, pitch, 0.0)
    x[RIGID_STATE_SIZE::2] = servo_angles
    return x


def find_hover(airframe: Airframe, fidelity: str | None = None, home_altitude_m: float = 0.0) -> Trim:
    """Hover equilibrium and its linearisation; raises RuntimeError if no equilibrium is found."""
    params = KernelParams.from_airframe(airframe)
    n, m = len(airframe.rotors), len(airframe.servos)

    def unpack(v):
        return v[:n], v[n:n + m], v[n + m], v[n + m + 1]

    def residual(v):
        w, s, roll, pitch = unpack(v)
        dx, _, _ = evaluate_derivatives(params, hover_state(airframe, s, roll, pitch), w, s,
                                        home_altitude_m=home_altitude_m)
        return np.concatenate([dx[VEL:VEL + 3], dx[RATE:RATE + 3]])

    # initial guess: equal speeds for equal thrusts (found on the vehicle itself)
    weight = airframe.mass_kg * STANDARD_GRAVITY_M_S2
    w_guess = 100.0
    for _ in range(60):
        _, thrusts, _ = evaluate_derivatives(params, hover_state(airframe, np.zeros(m), 0, 0), np.full(n, w_guess),
                                             np.zeros(m), home_altitude_m=home_altitude_m)
        w_guess *= np.sqrt(weight / max(thrusts.sum(), 1e-9))
    v0 = np.concatenate([np.full(n, w_guess), np.zeros(m), [0.0, 0.0]])
    sol = least_squares(residual, v0, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    v = sol.x
    # polish with minimum-norm Newton steps (the hexa has more unknowns than equations)
    for _ in range(5):
        r = residual(v)
        jac = np.array([(residual(v + e) - residual(v - e)) / (2e-7) for e in np.eye(len(v)) * 1e-7]).T
        v = v - np.linalg.pinv(jac) @ r
    w, s, roll, pitch = unpack(v)
    x = hover_state(airframe, s, roll, pitch)
    dx, thrusts, torques = evaluate_derivatives(params, x, w, s, home_altitude_m=home_altitude_m)
    worst = float(np.max(np.abs(dx)))
    if worst > 1e-6 or np.any(w <= 0) or any(not (sv.min_rad <= a <= sv.max_rad) for sv, a in zip(airframe.servos, s)):
        raise RuntimeError(f"{airframe.path}: no hover equilibrium found (largest derivative {worst:.3g}, "
                           f"rotor speeds {w}, servo angles {s})")
    model = propulsion.build_propulsion(airframe, fidelity)
    throttles = propulsion.steady_throttle(model, airframe, w, torques)
    eig = np.linalg.eigvals(linearise(params, x, w, s, home_altitude_m))
    eig = eig[np.lexsort((eig.imag, eig.real))]
    return Trim(airframe=airframe.name, fidelity=fidelity or airframe.fidelity, rotor_speeds_rad_s=w,
                throttles=np.asarray(throttles), servo_angles_rad=s, roll_rad=float(roll), pitch_rad=float(pitch),
                thrusts_n=thrusts, shaft_torques_nm=torques, state=x, max_state_derivative=worst, eigenvalues=eig,
                unstable_modes=int(np.sum(eig.real > 1e-6)))


def linearise(params: KernelParams, x0: np.ndarray, rotor_speed, servo_cmd, home_altitude_m: float = 0.0,
              step: float = 1e-6) -> np.ndarray:
    """Jacobian A of the error state [position, velocity, rotation vector, body rates, servos]."""
    q0 = x0[QUAT:QUAT + 4]
    q0_conj = q0 * np.array([1.0, -1.0, -1.0, -1.0])
    n_err = x0.shape[0] - 1

    def to_full(e):
        x = x0.copy()
        x[POS:POS + 6] = x0[POS:POS + 6] + e[0:6]
        dq = np.concatenate([[1.0], 0.5 * e[6:9]])
        q = quaternion_multiply(q0, dq / np.linalg.norm(dq))
        x[QUAT:QUAT + 4] = q
        x[RATE:] = x0[RATE:] + e[9:]
        return x

    def f(e):
        x = to_full(e)
        dx, _, _ = evaluate_derivatives(params, x, rotor_speed, servo_cmd, home_altitude_m=home_altitude_m)
        # rotation-vector rate: 2 vec(q0^-1 (x) q_dot), the body rate for small errors
        drot = 2.0 * quaternion_multiply(q0_conj, dx[QUAT:QUAT + 4])[1:]
        return np.concatenate([dx[POS:POS + 6], drot, dx[RATE:]])

    a = np.zeros((n_err, n_err))
    for j in range(n_err):
        e = np.zeros(n_err)
        e[j] = step
        a[:, j] = (f(e) - f(-e)) / (2 * step)
    return a


class StaticRotors:
    """Every rotor at one speed, static and out of ground effect: the steady throttle that holds that
    speed (propulsion.steady_throttle, the largest over the rotors; inf where no throttle can, e.g.
    the battery cannot deliver the power) and the total thrust."""

    def __init__(self, airframe: Airframe, fidelity: str | None = None):
        self.airframe = airframe
        self.params = KernelParams.from_airframe(airframe)
        self.model = propulsion.build_propulsion(airframe, fidelity)
        self.n, self.m = len(airframe.rotors), len(airframe.servos)
        self.state = hover_state(airframe, np.zeros(self.m), 0.0, 0.0)

    def at(self, w: float) -> tuple[float, float]:
        """(steady throttle, total thrust N) with every rotor at w rad/s."""
        _, thrusts, torques = evaluate_derivatives(self.params, self.state, np.full(self.n, w), np.zeros(self.m))
        try:
            u = float(np.max(propulsion.steady_throttle(self.model, self.airframe, np.full(self.n, w), torques)))
        except ValueError:
            u = float("inf")
        return u, float(thrusts.sum())

    def full_throttle_speed(self) -> float:
        """The rotor speed full throttle holds (bisection on at())."""
        lo, hi = 0.0, 20000.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.at(mid)[0] < 1.0 else (lo, mid)
        return lo


def full_throttle_thrust(airframe: Airframe, fidelity: str | None = None) -> float:
    """Static thrust of all rotors together at full throttle, in steady state (N)."""
    rotors = StaticRotors(airframe, fidelity)
    return rotors.at(rotors.full_throttle_speed())[1]
