"""A simple cascaded multicopter controller that flies any shipped airframe through PX4-style outputs.

It is the flight controller of the fake PX4 (``mavlink_bridge/fake_px4.py``), which ``sitl demo``
and the tests use: position P -> velocity PI -> thrust vector (tilt-limited) -> attitude P on the
quaternion error -> body-rate PI -> moments M = J alpha + w x J w -> allocation -> outputs.

Allocation from the airframe geometry (FRD): a rotor at r with thrust T along t = (0, 0, -1) gives the
moment r x (T t) = (-y T, x T, 0) plus the reaction of its shaft torque, s kappa T about +z for a rotor
spinning counter-clockwise seen from above (s = +1; the motor turns the rotor about -z, the body feels
the opposite), kappa = Q / T from the hover trim. Collective thrust, roll and pitch (and yaw when no
servo can yaw) are solved by the pseudo-inverse of that effectiveness. A rotor tilted by a servo of
axis a yaws the vehicle through the thrust direction change dt/d(delta) = a x t: dN/d(delta) =
(r x (a x t))_z T, which flies the tricopter's yaw by the tail tilt (seed 1 eq. 53-54: M_z =
T3 d sin(gamma)); that servo then also cancels the unbalanced shaft torques.

Outputs are what PX4's pwm_out_sim sends (autopilot-protocols.md §1.7): motors in [0, 1], servos in
[-1, 1] mapped linearly to [min_rad, max_rad], at the HIL_ACTUATOR_CONTROLS indices of the airframe's
``[px4]`` section. Thrust to throttle uses T = T_hover (u / u_hover)^2 about the hover trim
(``sitl.trim.find_hover``); the vertical integrator absorbs the rest.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl.airframe import Airframe
from sitl.atmosphere import STANDARD_GRAVITY_M_S2
from sitl.sensors import rotation_body_to_ned

N_OUTPUTS = 16


@dataclass(frozen=True)
class Gains:
    pos_xy: float = 0.9          # 1/s
    pos_z: float = 1.2
    vel_xy: float = 2.0          # 1/s
    vel_xy_i: float = 0.4        # 1/s^2
    vel_z: float = 4.0
    vel_z_i: float = 2.0
    max_speed_xy_m_s: float = 2.5
    max_climb_m_s: float = 1.5
    max_descent_m_s: float = 1.0
    max_accel_xy_m_s2: float = 4.0
    max_tilt_rad: float = math.radians(30.0)
    att_rp: float = 6.0          # 1/s
    att_yaw: float = 2.5
    max_rate_rp_rad_s: float = math.radians(200.0)
    max_rate_yaw_rad_s: float = math.radians(60.0)
    rate_rp: float = 14.0        # 1/s
    rate_rp_i: float = 4.0       # 1/s^2
    rate_yaw: float = 5.0
    rate_yaw_i: float = 2.0


@dataclass
class VehicleState:
    """Position, velocity (NED), attitude (body->NED, w x y z) and body rates (FRD)."""

    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    quaternion_wxyz: np.ndarray
    angular_velocity_frd_rad_s: np.ndarray


def _quat_from_dcm(r: np.ndarray) -> np.ndarray:
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    i = int(np.argmax([r[0, 0], r[1, 1], r[2, 2]]))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-12))
    q = np.zeros(4)
    q[0] = (r[k, j] - r[j, k]) / s
    q[1 + i] = 0.25 * s
    q[1 + j] = (r[j, i] + r[i, j]) / s
    q[1 + k] = (r[k, i] + r[i, k]) / s
    return q


class ReferenceController:
    """Cascaded position/attitude controller; ``update`` once per autopilot step."""

    def __init__(self, airframe: Airframe, gains: Gains = Gains()):
        from sitl.trim import find_hover

        self.airframe = airframe
        self.gains = gains
        trim = find_hover(airframe)
        n = len(airframe.rotors)
        self.mass = airframe.mass_kg
        self.inertia = np.asarray(airframe.inertia_kg_m2, float)
        self.hover_thrust = np.asarray(trim.thrusts_n, float)
        self.hover_throttle = np.asarray(trim.throttles, float)
        self.max_thrust = self.hover_thrust / self.hover_throttle ** 2
        kappa = np.asarray(trim.shaft_torques_nm, float) / self.hover_thrust
        pos = np.array([r.position_m for r in airframe.rotors])
        spin = np.array([r.spin_sign for r in airframe.rotors], float)
        self.yaw_drag = spin * kappa                       # yaw moment per newton of thrust
        # a servo that tilts a rotor and whose tilt yaws the vehicle takes over yaw
        self.yaw_servo = -1
        for i, r in enumerate(airframe.rotors):
            if r.tilt_servo >= 0:
                s = airframe.servos[r.tilt_servo]
                d_thrust = np.cross(s.axis, r.thrust_axis)
                gain = float(np.cross(r.position_m, d_thrust)[2])
                if abs(gain) > 1e-3:
                    self.yaw_servo, self.yaw_rotor, self.yaw_gain_per_n = r.tilt_servo, i, gain
        rows = [np.ones(n), -pos[:, 1], pos[:, 0]]
        if self.yaw_servo < 0:
            rows.append(self.yaw_drag)
        self.effectiveness = np.array(rows)
        self.allocation = np.linalg.pinv(self.effectiveness)
        px4 = airframe.section("px4")
        self.motor_channels = list(px4["motor_channels"])
        self.servo_channels = list(px4["servo_channels"])
        self.servo_min = np.array([s.min_rad for s in airframe.servos])
        self.servo_max = np.array([s.max_rad for s in airframe.servos])
        self.servo_trim = np.asarray(trim.servo_angles_rad, float)
        self.reset()

    def reset(self) -> None:
        self.vel_int = np.zeros(3)
        self.rate_int = np.zeros(3)

    def update(self, state: VehicleState, position_sp_ned_m, yaw_sp_rad: float, dt_s: float,
               integrate: bool = True) -> np.ndarray:
        """PX4 outputs (16) for the setpoint; ``integrate=False`` holds the integrators (on the ground)."""
        g = self.gains
        p, v = state.position_ned_m, state.velocity_ned_m_s
        r_bn = rotation_body_to_ned(state.quaternion_wxyz)
        w = state.angular_velocity_frd_rad_s
        # position -> velocity setpoint
        err = np.asarray(position_sp_ned_m, float) - p
        v_sp = np.array([g.pos_xy * err[0], g.pos_xy * err[1], g.pos_z * err[2]])
        sp_xy = math.hypot(v_sp[0], v_sp[1])
        if sp_xy > g.max_speed_xy_m_s:
            v_sp[:2] *= g.max_speed_xy_m_s / sp_xy
        v_sp[2] = min(max(v_sp[2], -g.max_climb_m_s), g.max_descent_m_s)
        # velocity -> acceleration -> thrust vector
        ev = v_sp - v
        if integrate:
            self.vel_int += ev * dt_s
            self.vel_int = np.clip(self.vel_int, -3.0, 3.0)
        a_sp = np.array([g.vel_xy * ev[0] + g.vel_xy_i * self.vel_int[0],
                         g.vel_xy * ev[1] + g.vel_xy_i * self.vel_int[1],
                         g.vel_z * ev[2] + g.vel_z_i * self.vel_int[2]])
        a_xy = math.hypot(a_sp[0], a_sp[1])
        if a_xy > g.max_accel_xy_m_s2:
            a_sp[:2] *= g.max_accel_xy_m_s2 / a_xy
        force = self.mass * (a_sp - np.array([0.0, 0.0, STANDARD_GRAVITY_M_S2]))
        force[2] = min(force[2], -0.1 * self.mass * STANDARD_GRAVITY_M_S2)        # always some lift
        horizontal = math.hypot(force[0], force[1])
        max_h = -force[2] * math.tan(g.max_tilt_rad)
        if horizontal > max_h:
            force[:2] *= max_h / horizontal
        b3 = -force / np.linalg.norm(force)
        collective = float(-force @ r_bn[:, 2])
        # attitude setpoint from thrust direction and yaw
        xc = np.array([math.cos(yaw_sp_rad), math.sin(yaw_sp_rad), 0.0])
        b2 = np.cross(b3, xc)
        b2 /= np.linalg.norm(b2)
        r_sp = np.column_stack([np.cross(b2, b3), b2, b3])
        q_e = _quat_from_dcm(r_bn.T @ r_sp)
        if q_e[0] < 0:
            q_e = -q_e
        rate_sp = 2.0 * q_e[1:] * np.array([g.att_rp, g.att_rp, g.att_yaw])
        rate_sp[:2] = np.clip(rate_sp[:2], -g.max_rate_rp_rad_s, g.max_rate_rp_rad_s)
        rate_sp[2] = float(np.clip(rate_sp[2], -g.max_rate_yaw_rad_s, g.max_rate_yaw_rad_s))
        # body rates -> moments
        er = rate_sp - w
        if integrate:
            self.rate_int = np.clip(self.rate_int + er * dt_s, -0.5, 0.5)
        kp = np.array([g.rate_rp, g.rate_rp, g.rate_yaw])
        ki = np.array([g.rate_rp_i, g.rate_rp_i, g.rate_yaw_i])
        alpha = kp * er + ki * self.rate_int
        moment = self.inertia @ alpha + np.cross(w, self.inertia @ w)
        return self._allocate(max(collective, 0.0), moment)

    def _allocate(self, collective_n: float, moment: np.ndarray) -> np.ndarray:
        demand = [collective_n, moment[0], moment[1]]
        if self.yaw_servo < 0:
            demand.append(moment[2])
        thrust = np.clip(self.allocation @ np.array(demand), 0.0, self.max_thrust)
        out = np.zeros(N_OUTPUTS)
        throttle = self.hover_throttle * np.sqrt(thrust / self.hover_thrust)
        out[self.motor_channels] = np.clip(throttle, 0.0, 1.0)
        angles = self.servo_trim.copy()
        if self.yaw_servo >= 0:
            needed = moment[2] - float(self.yaw_drag @ thrust)
            lever = self.yaw_gain_per_n * max(thrust[self.yaw_rotor], 0.2 * self.hover_thrust[self.yaw_rotor])
            angles[self.yaw_servo] = math.asin(min(1.0, max(-1.0, needed / lever)))
        if len(angles):
            angles = np.clip(angles, self.servo_min, self.servo_max)
            out[self.servo_channels] = 2.0 * (angles - self.servo_min) / (self.servo_max - self.servo_min) - 1.0
        return out
