"""Frame: forces and moments of the rotors (and tilt mounts) on the body, in FRD.

One formulation serves the tricopter of seed 1 and the multicopters of seed 2. Rotor i sits at r_i,
pushes along the unit thrust axis a_i (up = -z; a tilt servo turns a_i about its axis e by gamma)
and spins with speed w_i, spin sign s_i = +1 when it turns counter-clockwise seen from above (its
spin vector is +w_i a_i). Then

  F = sum T_i a_i                                              (seed 1 eq. 53, 56; seed 2 eq. 1.9)
  M = sum r_i x T_i a_i                                        (eq. 54, 57; seed 2 eq. 1.13)
      - sum s_i M_S,i a_i                                      (shaft reaction, eq. 61 / 1.5)
      - dh/dt - omega x h,  h = sum J_m s_i w_i a_i + sum I_zn gamma_dot e    (eq. 58-60; eq. 1.6)

where the last line is the reaction of the internal angular momentum h carried by the rotors and the
tilt mounts: J_m s_i w_i_dot a_i is the momentum-change torque (eq. 60), J_m s_i w_i a_i_dot the
gyroscopic torque of tilting (eq. 59), I_zn gamma_ddot e the servo reaction (eq. 58), and omega x h
the gyroscopic torque of the body rates (seed 2 eq. 1.6, which this reproduces for w = (p, q, 0)).

What the printed seed 1 equations get wrong, derived from the geometry of eq. 53 (a_3 = (0, -sin g,
-cos g), i.e. the tail mount turns about e = -x; rotors 1 and 3 spin clockwise, rotor 2
counter-clockwise, which is what the signs of eq. 60-62 and the text say):
- eq. 58 has I_zn gamma_dot, an angular momentum, not a torque; eq. 62 has gamma_ddot, which is
  right. The sign follows e: the reaction is -I_zn gamma_ddot e = +I_zn gamma_ddot x here.
- eq. 59: the gyroscopic torque of tilting is perpendicular to the spin axis:
  -J_m s_3 w_3 da_3/dt = I_s w_3 gamma_dot (0, -cos g, sin g), not I_s w_3 gamma_dot (0, sin g, -cos g)
  (at gamma = 0 a spin about z turned about x gives a torque about y, not about z).
- eq. 61: the y component of the tail rotor's reaction is -C_2 w_3^2 sin g (same sign pattern as the
  momentum-change term of eq. 60), not +; and M_P is the shaft torque (see propeller.py).
- eq. 62 inherits both.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .propeller import thrust_torque
from .servo import S_AXIS, S_INERTIA

# layout of one row of the rotor parameter array
R_POS, R_AXIS, R_SPIN, R_SERVO, R_INERTIA, R_THRUST_SCALE, R_SIZE = 0, 3, 6, 7, 8, 9, 10


def build_rotor_params(airframe) -> np.ndarray:
    rows = np.zeros((len(airframe.rotors), R_SIZE))
    for i, r in enumerate(airframe.rotors):
        rows[i, R_POS:R_POS + 3] = r.position_m
        rows[i, R_AXIS:R_AXIS + 3] = r.thrust_axis
        rows[i, R_SPIN] = r.spin_sign
        rows[i, R_SERVO] = r.tilt_servo
        rows[i, R_INERTIA] = airframe.propeller["rotor_inertia_kg_m2"]
        rows[i, R_THRUST_SCALE] = 1.0        # < 1 for a damaged propeller (faults.py)
    return rows


def allocation_matrix(airframe) -> np.ndarray:
    """Seed 2 eq. 1.13: [f, tau_x, tau_y, tau_z] = M [w_1^2 ... w_n^2] for untilted rotors with the
    lumped coefficients (rotors in the body plane; a rotor height adds no moment to a vertical thrust).
    Yaw: delta_i = +1 for counter-clockwise rotors, whose reaction yaws the body clockwise (+z)."""
    p = airframe.propeller
    c_t, c_m = p["thrust_coefficient_n_s2"], p["torque_coefficient_n_m_s2"]
    m = np.zeros((4, len(airframe.rotors)))
    for i, r in enumerate(airframe.rotors):
        x, y = r.position_m[0], r.position_m[1]
        m[:, i] = [c_t, -y * c_t, x * c_t, c_m * r.spin_sign]
    return m


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def thrust_axis(rotor, servo_state, servos, out_axis, out_axis_rate):
    """Thrust axis a_i of a rotor and its rate, turned by its tilt servo (Rodrigues' formula)."""
    ax, ay, az = rotor[R_AXIS], rotor[R_AXIS + 1], rotor[R_AXIS + 2]
    k = int(rotor[R_SERVO])
    if k < 0:
        out_axis[0], out_axis[1], out_axis[2] = ax, ay, az
        out_axis_rate[0] = out_axis_rate[1] = out_axis_rate[2] = 0.0
        return
    ex, ey, ez = servos[k, S_AXIS], servos[k, S_AXIS + 1], servos[k, S_AXIS + 2]
    g, gdot = servo_state[2 * k], servo_state[2 * k + 1]
    c, s = np.cos(g), np.sin(g)
    # e x a, e . a
    cx, cy, cz = ey * az - ez * ay, ez * ax - ex * az, ex * ay - ey * ax
    d = ex * ax + ey * ay + ez * az
    out_axis[0] = ax * c + cx * s + ex * d * (1.0 - c)
    out_axis[1] = ay * c + cy * s + ey * d * (1.0 - c)
    out_axis[2] = az * c + cz * s + ez * d * (1.0 - c)
    # d a / dt = gamma_dot e x a(gamma)
    out_axis_rate[0] = gdot * (ey * out_axis[2] - ez * out_axis[1])
    out_axis_rate[1] = gdot * (ez * out_axis[0] - ex * out_axis[2])
    out_axis_rate[2] = gdot * (ex * out_axis[1] - ey * out_axis[0])


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def rotor_thrust_torque(row, v_air_body, omega, rho, w, servo_state, servos, prop_scalars, prop_rpm, prop_adv,
                        prop_ct, prop_cp, axis, axis_rate):
    """Thrust T (N, times the rotor's R_THRUST_SCALE) and shaft torque M_S (N m) of one rotor at speed w;
    its thrust axis and the axis's rate are left in axis, axis_rate."""
    thrust_axis(row, servo_state, servos, axis, axis_rate)
    px, py, pz = row[R_POS], row[R_POS + 1], row[R_POS + 2]
    # air velocity at the hub: body air velocity plus omega x r
    ux = v_air_body[0] + omega[1] * pz - omega[2] * py
    uy = v_air_body[1] + omega[2] * px - omega[0] * pz
    uz = v_air_body[2] + omega[0] * py - omega[1] * px
    v_axial = ux * axis[0] + uy * axis[1] + uz * axis[2]
    t, q = thrust_torque(w, v_axial, rho, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp)
    return t * row[R_THRUST_SCALE], q


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def rotor_thrusts(v_air_body, omega, rho, rotor_speed, servo_state, rotors, servos, prop_scalars, prop_rpm, prop_adv,
                  prop_ct, prop_cp, thrusts, torques, axis, axis_rate):
    """thrusts[i] (N) and torques[i] (shaft torque M_S, N m) of every rotor, as rotor_wrench finds them."""
    for i in range(rotors.shape[0]):
        thrusts[i], torques[i] = rotor_thrust_torque(rotors[i], v_air_body, omega, rho, rotor_speed[i], servo_state,
                                                     servos, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp,
                                                     axis, axis_rate)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def rotor_wrench(v_air_body, omega, rho, rotor_speed, rotor_accel, servo_state, servo_accel,
                 rotors, servos, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp,
                 force, moment, thrusts, torques, axis, axis_rate):
    """Add the rotors' and tilt mounts' force and moment (body, FRD) to force and moment.

    Also fills thrusts[i] (N) and torques[i] (shaft torque M_S, N m) per rotor."""
    hx = hy = hz = 0.0      # internal angular momentum h
    dx = dy = dz = 0.0      # its rate dh/dt (relative to the body)
    for k in range(servos.shape[0]):
        inertia = servos[k, S_INERTIA]
        if inertia == 0.0:
            continue
        gdot, gddot = servo_state[2 * k + 1], servo_accel[k]
        hx += inertia * gdot * servos[k, S_AXIS]
        hy += inertia * gdot * servos[k, S_AXIS + 1]
        hz += inertia * gdot * servos[k, S_AXIS + 2]
        dx += inertia * gddot * servos[k, S_AXIS]
        dy += inertia * gddot * servos[k, S_AXIS + 1]
        dz += inertia * gddot * servos[k, S_AXIS + 2]
    for i in range(rotors.shape[0]):
        row = rotors[i]
        w = rotor_speed[i]
        t, q = rotor_thrust_torque(row, v_air_body, omega, rho, w, servo_state, servos, prop_scalars, prop_rpm,
                                   prop_adv, prop_ct, prop_cp, axis, axis_rate)
        thrusts[i] = t
        torques[i] = q
        px, py, pz = row[R_POS], row[R_POS + 1], row[R_POS + 2]
        fx, fy, fz = t * axis[0], t * axis[1], t * axis[2]
        force[0] += fx
        force[1] += fy
        force[2] += fz
        spin = row[R_SPIN]
        moment[0] += py * fz - pz * fy - spin * q * axis[0]
        moment[1] += pz * fx - px * fz - spin * q * axis[1]
        moment[2] += px * fy - py * fx - spin * q * axis[2]
        jm = row[R_INERTIA] * spin
        hx += jm * w * axis[0]
        hy += jm * w * axis[1]
        hz += jm * w * axis[2]
        wdot = rotor_accel[i]
        dx += jm * (wdot * axis[0] + w * axis_rate[0])
        dy += jm * (wdot * axis[1] + w * axis_rate[1])
        dz += jm * (wdot * axis[2] + w * axis_rate[2])
    # - dh/dt - omega x h
    moment[0] += -dx - (omega[1] * hz - omega[2] * hy)
    moment[1] += -dy - (omega[2] * hx - omega[0] * hz)
    moment[2] += -dz - (omega[0] * hy - omega[1] * hx)


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def add_body_drag(v_air_body, drag_coef, force):
    """Seed 2 eq. 1.19-1.20, f = -C_d v |v| per body axis: it opposes the velocity whatever its sign
    (the printed -C_d v^2 would push a vehicle flying backwards further back)."""
    for a in range(3):
        force[a] -= drag_coef[a] * v_air_body[a] * abs(v_air_body[a])
