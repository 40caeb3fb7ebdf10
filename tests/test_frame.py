"""Frame assembly against seed 2's allocation matrices (eq. 1.13-1.16), gyroscopic torques (eq. 1.6),
body drag (eq. 1.19-1.20) and seed 1's tricopter equations (eq. 53-62, corrected where printed wrong)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.frame import allocation_matrix
from sitl.plant import KernelParams, evaluate_derivatives, state_size
from sitl.rigid_body import QUAT, RATE, RIGID_STATE_SIZE, VEL

from conftest import airframe_variant

S = math.sqrt(2) / 2
H = math.sqrt(3) / 2


def printed_matrix(name, c_t, c_m, d):
    """Seed 2 eq. 1.14 (with its '-cC_M' read as -C_M), 1.15, 1.16."""
    if name == "quad_plus":
        return np.array([[c_t] * 4, [0, -d * c_t, 0, d * c_t], [d * c_t, 0, -d * c_t, 0], [c_m, -c_m, c_m, -c_m]])
    if name == "quad_x":
        return np.array([[c_t] * 4, [S * d * c_t, -S * d * c_t, -S * d * c_t, S * d * c_t],
                         [S * d * c_t, S * d * c_t, -S * d * c_t, -S * d * c_t], [c_m, -c_m, c_m, -c_m]])
    return np.array([[c_t] * 6, [0, -H * d * c_t, -H * d * c_t, 0, H * d * c_t, H * d * c_t],
                     [d * c_t, d * c_t / 2, -d * c_t / 2, -d * c_t, -d * c_t / 2, d * c_t / 2],
                     [-c_m, c_m, -c_m, c_m, -c_m, c_m]])


@pytest.mark.parametrize("name", ["quad_plus", "quad_x", "hexa_plus"])
def test_allocation_from_geometry_equals_the_printed_matrix(name):
    a = load_airframe(resolve_airframe_path(name))
    p = a.propeller
    expected = printed_matrix(name, p["thrust_coefficient_n_s2"], p["torque_coefficient_n_m_s2"], 0.225)
    assert np.allclose(allocation_matrix(a), expected, rtol=1e-12, atol=1e-15)


def test_hexa_x_is_the_printed_hexa_turned_by_minus_30_degrees():
    a = load_airframe(resolve_airframe_path("hexa_x"))
    p = a.propeller
    m = printed_matrix("hexa_plus", p["thrust_coefficient_n_s2"], p["torque_coefficient_n_m_s2"], 0.225)
    c, s = math.cos(math.radians(-30)), math.sin(math.radians(-30))
    # turning the rotors by -30 deg turns their moment arms: tau' = Rz(-30) tau
    turned = m.copy()
    turned[1] = c * m[1] - s * m[2]
    turned[2] = s * m[1] + c * m[2]
    assert np.allclose(allocation_matrix(a), turned, atol=1e-12)


def level_state(airframe, servo=()):
    x = np.zeros(state_size(airframe))
    x[2] = -50.0
    x[QUAT] = 1.0
    x[RIGID_STATE_SIZE::2] = servo
    return x


@pytest.mark.parametrize("name", ["quad_plus", "quad_x", "hexa_plus", "hexa_x"])
def test_kernel_wrench_equals_allocation_matrix_times_squared_speeds(name):
    a = load_airframe(resolve_airframe_path(name))
    params = KernelParams.from_airframe(a)
    w = np.random.default_rng(1).uniform(300, 700, len(a.rotors))
    dx, _, _ = evaluate_derivatives(params, level_state(a), w, [])
    f_tau = allocation_matrix(a) @ w ** 2
    inertia = np.diag(a.inertia_kg_m2)
    assert -(dx[VEL + 2] - 9.80665) * a.mass_kg == pytest.approx(f_tau[0], rel=1e-12)
    assert np.allclose(dx[RATE:RATE + 3] * inertia, f_tau[1:], rtol=1e-10, atol=1e-12)


def test_gyroscopic_torque_matches_seed2_eq_1_6():
    a = load_airframe(resolve_airframe_path("quad_x"))
    params = KernelParams.from_airframe(a)
    w = np.array([500.0, 520.0, 540.0, 560.0])
    x = level_state(a)
    p_rate, q_rate = 0.7, -0.4
    x[RATE:RATE + 3] = [p_rate, q_rate, 0.0]
    dx, _, _ = evaluate_derivatives(params, x, w, [])
    dx0, _, _ = evaluate_derivatives(params, level_state(a), w, [])
    jm = a.propeller["rotor_inertia_kg_m2"]
    sign = np.array([(-1) ** (i + 2) for i in range(4)])        # (-1)^(i+1), i = 1..4
    g_phi = np.sum(jm * q_rate * sign * w)
    g_theta = np.sum(jm * p_rate * -sign * w)
    j = np.diag(a.inertia_kg_m2)
    omega = x[RATE:RATE + 3]
    euler = -np.cross(omega, j * omega)       # the rigid-body term of eq. 1.11
    moment = (dx[RATE:RATE + 3] - dx0[RATE:RATE + 3]) * j - euler
    assert moment[0] == pytest.approx(g_phi, rel=1e-10)
    assert moment[1] == pytest.approx(g_theta, rel=1e-10)
    assert moment[2] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("v", [-12.0, -3.0, 3.0, 12.0])
def test_body_drag_opposes_the_velocity_whatever_its_sign(v):
    a = airframe_variant("quad_x", body__drag_coefficient_n_s2_m2=[0.055, 0.08, 0.1])
    params = KernelParams.from_airframe(a)
    for axis, cd in enumerate([0.055, 0.08, 0.1]):
        x = level_state(a)
        x[VEL + axis] = v
        dx, _, _ = evaluate_derivatives(params, x, np.zeros(4), [])
        drag = dx[VEL + axis] * a.mass_kg - (9.80665 * a.mass_kg if axis == 2 else 0.0)
        assert drag == pytest.approx(-cd * v * abs(v), rel=1e-12)


# --- tricopter, seed 1 eq. 53-62 --------------------------------------------------------------
def tricopter_wrench(gamma, w, gamma_rate=0.0, rotor_accel=(0.0, 0.0, 0.0)):
    a = load_airframe(resolve_airframe_path("tricopter"))
    params = KernelParams.from_airframe(a)
    x = level_state(a, [gamma])
    x[RIGID_STATE_SIZE + 1] = gamma_rate
    dx, thrusts, torques = evaluate_derivatives(params, x, np.asarray(w, float), [gamma], rotor_accel=rotor_accel)
    force = (dx[VEL:VEL + 3] - [0, 0, 9.80665]) * a.mass_kg
    moment = dx[RATE:RATE + 3] * np.diag(a.inertia_kg_m2)
    return a, force, moment, thrusts, torques, dx


def test_tricopter_force_and_thrust_moment_follow_eq_53_54():
    gamma = 0.3
    a, force, moment, t, q, _ = tricopter_wrench(gamma, [450.0, 470.0, 430.0])
    d = 0.30
    assert np.allclose(force, [0.0, -t[2] * math.sin(gamma), -t[0] - t[1] - t[2] * math.cos(gamma)], atol=1e-12)
    # eq. 54 plus the shaft reactions (corrected eq. 61): rotors 1, 3 clockwise, rotor 2 counter-clockwise
    expected = np.array([
        (t[1] - t[0]) * d * math.sin(math.pi / 3),
        (t[0] + t[1]) * d * math.cos(math.pi / 3) - t[2] * d * math.cos(gamma) - q[2] * math.sin(gamma),
        t[2] * d * math.sin(gamma) + q[1] - q[0] - q[2] * math.cos(gamma),
    ])
    assert np.allclose(moment, expected, rtol=1e-10, atol=1e-12)


def test_tail_tilt_gyroscopic_torque_is_perpendicular_to_the_spin_axis():
    """Corrected eq. 59: I_s w_3 gamma_dot (0, -cos g, sin g); the servo-mount reaction of eq. 58/62
    about x is I_zn gamma_ddot and appears only while the servo accelerates."""
    gamma, w3, rate = 0.2, 450.0, 3.0
    a, _, m0, *_ = tricopter_wrench(gamma, [0.0, 0.0, w3])
    _, _, m1, _, _, dx = tricopter_wrench(gamma, [0.0, 0.0, w3], gamma_rate=rate)
    jm = a.propeller["rotor_inertia_kg_m2"]
    i_zn = a.servos[0].mount_inertia_kg_m2
    servo_accel = dx[RIGID_STATE_SIZE + 1]
    gyro = jm * w3 * rate * np.array([0.0, -math.cos(gamma), math.sin(gamma)])
    mount = np.array([i_zn * servo_accel, 0.0, 0.0])
    # the mount's own momentum I_zn gamma_dot (-x) adds nothing here: the body does not rotate
    assert np.allclose(m1 - m0, gyro + mount, rtol=1e-9, atol=1e-12)


def test_momentum_change_torque_follows_eq_60():
    gamma = 0.25
    accel = np.array([100.0, -50.0, 80.0])
    a, _, m0, *_ = tricopter_wrench(gamma, [400.0, 400.0, 400.0])
    _, _, m1, *_ = tricopter_wrench(gamma, [400.0, 400.0, 400.0], rotor_accel=accel)
    i_s = a.propeller["rotor_inertia_kg_m2"]
    expected = i_s * np.array([0.0, -accel[2] * math.sin(gamma), accel[1] - accel[0] - accel[2] * math.cos(gamma)])
    assert np.allclose(m1 - m0, expected, rtol=1e-10, atol=1e-12)


def test_tricopter_at_zero_tilt_yaws_the_way_its_net_rotor_torque_says():
    _, _, moment, _, q, dx = tricopter_wrench(0.0, [455.0, 455.0, 455.0])
    net_reaction = q[1] - q[0] - q[2]          # ccw rotor 2 yaws +, cw rotors 1 and 3 yaw -
    assert net_reaction < 0
    assert np.sign(dx[RATE + 2]) == np.sign(net_reaction)
