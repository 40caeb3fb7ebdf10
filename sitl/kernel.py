"""The compiled plant step: the one place that sets the update order.

One mechanical step of length dt:
  1. the rotors' aerodynamic load at the current state (M_S = c w^2 per rotor, c from the shaft
     torques of the previous step's last evaluation: update_load_coef);
  2. propulsion (ESC, motor, battery) advanced over dt with its own sub-steps
     (propulsion.advance_propulsion): new rotor speeds and their mean acceleration;
  3. rigid body and tilt servos integrated with classical RK4 over dt (in n_sub equal sub-steps),
     the rotor speed taken linear in time over the step;
  4. the mean acceleration over the step (delta-v / dt) is what the accelerometer sees.
Derivatives (``derivatives``) are kept apart from the integrator (``rk4_step``), so another
integrator can be swapped in. Everything works on flat float64 arrays built once by plant.py.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .atmosphere import isa
from .frame import add_body_drag, rotor_wrench
from .ground import add_contact_wrench
from .propeller import thrust_torque
from .propulsion import advance_propulsion
from .rigid_body import B_DRAG, POS, QUAT, RATE, RIGID_STATE_SIZE, VEL, rigid_body_derivatives
from .rotations import dcm_body_to_ned
from .servo import servo_acceleration

# diag layout: filled by derivatives()
D_RHO, D_CONTACTS, D_SIZE = 0, 1, 2
LOAD_PROBE_RAD_S = 50.0
# scratch space of derivatives(), allocated once per step rather than once per evaluation
MAX_SERVOS = 8
W_DCM, W_VAIR, W_FB, W_FN, W_M, W_AX, W_AXR, W_SERVO = 0, 9, 12, 15, 18, 21, 24, 27
WORK_SIZE = W_SERVO + MAX_SERVOS


@njit(cache=True)
def derivatives(x, rotor_speed, rotor_accel, servo_cmd, wind_ned, home_alt, body, rotors, servos,
                gear_points, gear_params, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp,
                dx, thrusts, torques, diag, work):
    """State derivative dx of x = [rigid body (13), servo angle and rate per servo].
    work: float64[WORK_SIZE] scratch."""
    dcm = work[W_DCM:W_DCM + 9].reshape((3, 3))
    dcm_body_to_ned(x[QUAT:QUAT + 4], dcm)
    n_servo = (x.shape[0] - RIGID_STATE_SIZE) // 2
    servo_state = x[RIGID_STATE_SIZE:]
    servo_acc = work[W_SERVO:W_SERVO + MAX_SERVOS]
    for k in range(n_servo):
        servo_acc[k] = servo_acceleration(servo_state[2 * k], servo_state[2 * k + 1], servo_cmd[k], servos[k])
        dx[RIGID_STATE_SIZE + 2 * k] = servo_state[2 * k + 1]
        dx[RIGID_STATE_SIZE + 2 * k + 1] = servo_acc[k]
    # air velocity in body: R^T (v - wind)
    v_air = work[W_VAIR:W_VAIR + 3]
    for a in range(3):
        v_air[a] = (dcm[0, a] * (x[VEL] - wind_ned[0]) + dcm[1, a] * (x[VEL + 1] - wind_ned[1])
                    + dcm[2, a] * (x[VEL + 2] - wind_ned[2]))
    rho = isa(home_alt - x[POS + 2])[2]
    force_body = work[W_FB:W_FB + 3]
    force_ned = work[W_FN:W_FN + 3]
    moment = work[W_M:W_M + 3]
    force_body[:] = 0.0
    force_ned[:] = 0.0
    moment[:] = 0.0
    axis = work[W_AX:W_AX + 3]
    axis_rate = work[W_AXR:W_AXR + 3]
    omega = x[RATE:RATE + 3]
    rotor_wrench(v_air, omega, rho, rotor_speed, rotor_accel, servo_state, servo_acc, rotors, servos,
                 prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, force_body, moment, thrusts, torques,
                 axis, axis_rate)
    add_body_drag(v_air, body[B_DRAG:B_DRAG + 3], force_body)
    contacts = add_contact_wrench(x[POS:POS + 3], x[VEL:VEL + 3], dcm, omega, gear_points, gear_params,
                                  force_ned, moment)
    rigid_body_derivatives(x, dcm, force_body, force_ned, moment, body, dx)
    diag[D_RHO] = rho
    diag[D_CONTACTS] = contacts


@njit(cache=True)
def rk4_step(x, h, t0, speed0, accel, servo_cmd, wind_ned, home_alt, body, rotors, servos, gear_points,
             gear_params, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, thrusts, torques, diag, work, rk_work):
    """Advance x by h with classical RK4; rotor speed = speed0 + accel * t, t from t0.
    rk_work: float64[5 n_state + n_rotor] scratch."""
    n = x.shape[0]
    k1, k2, k3, k4 = rk_work[0:n], rk_work[n:2 * n], rk_work[2 * n:3 * n], rk_work[3 * n:4 * n]
    xs = rk_work[4 * n:5 * n]
    w = rk_work[5 * n:5 * n + speed0.shape[0]]
    for i in range(w.shape[0]):
        w[i] = speed0[i] + accel[i] * t0
    derivatives(x, w, accel, servo_cmd, wind_ned, home_alt, body, rotors, servos, gear_points, gear_params,
                prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, k1, thrusts, torques, diag, work)
    for i in range(w.shape[0]):
        w[i] = speed0[i] + accel[i] * (t0 + 0.5 * h)
    for j in range(n):
        xs[j] = x[j] + 0.5 * h * k1[j]
    derivatives(xs, w, accel, servo_cmd, wind_ned, home_alt, body, rotors, servos, gear_points, gear_params,
                prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, k2, thrusts, torques, diag, work)
    for j in range(n):
        xs[j] = x[j] + 0.5 * h * k2[j]
    derivatives(xs, w, accel, servo_cmd, wind_ned, home_alt, body, rotors, servos, gear_points, gear_params,
                prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, k3, thrusts, torques, diag, work)
    for i in range(w.shape[0]):
        w[i] = speed0[i] + accel[i] * (t0 + h)
    for j in range(n):
        xs[j] = x[j] + h * k3[j]
    derivatives(xs, w, accel, servo_cmd, wind_ned, home_alt, body, rotors, servos, gear_points, gear_params,
                prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, k4, thrusts, torques, diag, work)
    for j in range(n):
        x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@njit(cache=True)
def update_load_coef(x, rotor_speed, thrusts, torques, home_alt, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp,
                     load_coef):
    """Aerodynamic load coefficient c (M_S = c w^2) of each rotor for the next step, from the shaft
    torques just evaluated; below LOAD_PROBE_RAD_S (where the advance ratio is ill-defined) the static
    coefficient at that speed."""
    rho = isa(home_alt - x[POS + 2])[2]
    for i in range(rotor_speed.shape[0]):
        w = rotor_speed[i]
        if w > LOAD_PROBE_RAD_S:
            load_coef[i] = torques[i] / (w * w)
        else:
            load_coef[i] = thrust_torque(LOAD_PROBE_RAD_S, 0.0, rho, prop_scalars, prop_rpm, prop_adv, prop_ct,
                                         prop_cp)[1] / LOAD_PROBE_RAD_S ** 2


@njit(cache=True)
def plant_step(x, drive_state, battery_state, rotor_cmd, servo_cmd, wind_ned, dt, n_sub, level, home_alt,
               body, rotors, servos, gear_points, gear_params, prop_scalars, prop_rpm, prop_adv, prop_ct,
               prop_cp, drive_params, battery_params, table, load_coef, prop_out, accel_ned, thrusts, torques,
               diag):
    """One mechanical step (see the module docstring). load_coef holds the rotors' load at the
    current state on entry and is updated for the next step. Returns False if the state went
    non-finite."""
    n_rotor = rotors.shape[0]
    speed0 = drive_state[:, 0].copy()
    # 2. propulsion over dt (1. is load_coef, computed at the end of the previous step)
    advance_propulsion(level, drive_state, battery_state, rotor_cmd, load_coef, dt, drive_params,
                       battery_params, table, prop_out)
    rotor_accel = prop_out[:n_rotor]
    work = np.empty(WORK_SIZE)
    rk_work = np.empty(5 * x.shape[0] + n_rotor)
    if level == 0:
        speed0[:] = drive_state[:, 0]
    # 3. rigid body and servos
    v0 = x[VEL:VEL + 3].copy()
    h = dt / n_sub
    for s in range(n_sub):
        rk4_step(x, h, s * h, speed0, rotor_accel, servo_cmd, wind_ned, home_alt, body, rotors, servos,
                 gear_points, gear_params, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, thrusts,
                 torques, diag, work, rk_work)
    # 4. mean acceleration over the step; the outputs and the rotor load at the end state
    for a in range(3):
        accel_ned[a] = (x[VEL + a] - v0[a]) / dt
    scratch = np.empty(x.shape[0])
    derivatives(x, drive_state[:, 0], rotor_accel, servo_cmd, wind_ned, home_alt, body, rotors, servos,
                gear_points, gear_params, prop_scalars, prop_rpm, prop_adv, prop_ct, prop_cp, scratch, thrusts,
                torques, diag, work)
    update_load_coef(x, drive_state[:, 0], thrusts, torques, home_alt, prop_scalars, prop_rpm, prop_adv, prop_ct,
                     prop_cp, load_coef)
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return False
    return True
