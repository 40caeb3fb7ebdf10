"""Quaternion and rotation helpers (seed 1 section 4.1). q = (w, x, y, z) rotates FRD body
vectors into NED.

Seed 1 eq. 51 prints the NED-to-body matrix (its first row is 2(q1 q2 + q0 q3) ... ), while eqs. 65
and 67 use R as body-to-NED; here R = dcm_body_to_ned(q) throughout, the transpose of eq. 51 as
printed. Eq. 52 prints the pitch angle as arctan(-2(q1 q3 - q0 q2)); it is arcsin.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def dcm_body_to_ned(q, out):
    """Rotation matrix body -> NED of a unit quaternion (transpose of seed 1 eq. 51)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0, 0] = w * w + x * x - y * y - z * z
    out[0, 1] = 2.0 * (x * y - w * z)
    out[0, 2] = 2.0 * (x * z + w * y)
    out[1, 0] = 2.0 * (x * y + w * z)
    out[1, 1] = w * w - x * x + y * y - z * z
    out[1, 2] = 2.0 * (y * z - w * x)
    out[2, 0] = 2.0 * (x * z - w * y)
    out[2, 1] = 2.0 * (y * z + w * x)
    out[2, 2] = w * w - x * x - y * y + z * z


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def quaternion_derivative(q, omega, k_q, out):
    """Seed 1 eq. 49-50: q_dot = 1/2 Omega(w) q + K_q (1 - |q|^2) q, body rates omega (p, q, r)."""
    p, qq, r = omega[0], omega[1], omega[2]
    eps = 1.0 - (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out[0] = 0.5 * (-p * q[1] - qq * q[2] - r * q[3]) + k_q * eps * q[0]
    out[1] = 0.5 * (p * q[0] + r * q[2] - qq * q[3]) + k_q * eps * q[1]
    out[2] = 0.5 * (qq * q[0] - r * q[1] + p * q[3]) + k_q * eps * q[2]
    out[3] = 0.5 * (r * q[0] + qq * q[1] - p * q[2]) + k_q * eps * q[3]


def euler_from_quaternion(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad, seed 1 eq. 52 with arcsin for the pitch."""
    w, x, y, z = q.tolist() if isinstance(q, np.ndarray) else q    # Python floats: the same doubles, 5x faster
    roll = math.atan2(2 * (y * z + w * x), w * w - x * x - y * y + z * z)
    pitch = math.asin(max(-1.0, min(1.0, -2 * (x * z - w * y))))
    yaw = math.atan2(2 * (x * y + w * z), w * w + x * x - y * y - z * z)
    return roll, pitch, yaw


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> NED quaternion (w, x, y, z) of the 3-2-1 Euler angles."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product a (x) b (seed 1 eq. 45-46)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


@njit(cache=True, inline="always")
def specific_force_frd(x, accel_ned, gravity, out, at):
    """out[at:at+3] = R^T (a - g), what an ideal accelerometer reads, with R the body->NED matrix
    (dcm_body_to_ned) of the quaternion x[6:10] of a rigid state (rigid_body.py layout) as it is,
    unnormalised, like the plant's own DCM; g = (0, 0, gravity) NED."""
    w, qx, qy, qz = x[6], x[7], x[8], x[9]
    a0 = accel_ned[0]
    a1 = accel_ned[1]
    a2 = accel_ned[2] - gravity
    out[at] = (w * w + qx * qx - qy * qy - qz * qz) * a0 + 2.0 * (qx * qy + w * qz) * a1 \
        + 2.0 * (qx * qz - w * qy) * a2
    out[at + 1] = 2.0 * (qx * qy - w * qz) * a0 + (w * w - qx * qx + qy * qy - qz * qz) * a1 \
        + 2.0 * (qy * qz + w * qx) * a2
    out[at + 2] = 2.0 * (qx * qz + w * qy) * a0 + 2.0 * (qy * qz - w * qx) * a1 \
        + (w * w - qx * qx - qy * qy + qz * qz) * a2


@njit(cache=True, inline="always")
def unit_quaternion(x, out, at):
    """out[at:at+4] = the quaternion x[6:10] of a rigid state divided by its norm."""
    w, qx, qy, qz = x[6], x[7], x[8], x[9]
    norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    for i in range(4):
        out[at + i] = x[6 + i] / norm
