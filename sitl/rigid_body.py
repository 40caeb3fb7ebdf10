"""Rigid body: quaternion 6-DOF equations of motion in NED (seed 1 eq. 63-68, seed 2 eq. 1.12).

State layout (one flat array, also used by the integrator):
  x[0:3] position NED (m), x[3:6] velocity NED (m/s), x[6:10] quaternion body->NED (w, x, y, z),
  x[10:13] body rates (p, q, r) FRD (rad/s).
Velocity is integrated in NED: v_dot = R F_b / m + g e_3, which is eq. 65 rotated by eq. 67 (the
omega x V_b term of eq. 65 is the frame rotation that eq. 67 undoes) and seed 2 eq. 1.9.
Mass and inertia are constant (the m_dot and I_dot terms of eq. 63-64 vanish).
"""
from __future__ import annotations

from numba import njit

from .rotations import quaternion_derivative

POS, VEL, QUAT, RATE, RIGID_STATE_SIZE = 0, 3, 6, 10, 13
B_MASS, B_INERTIA, B_KQ, B_DRAG, B_GRAVITY, B_SIZE = 0, 1, 4, 5, 8, 9


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def rigid_body_derivatives(x, dcm, force_body, force_ned, moment_body, body, dx):
    """Fill dx[0:13]. force_body: rotor, drag forces (FRD); force_ned: ground forces (NED)."""
    m = body[B_MASS]
    for a in range(3):
        dx[POS + a] = x[VEL + a]
        dx[VEL + a] = (dcm[a, 0] * force_body[0] + dcm[a, 1] * force_body[1]
                       + dcm[a, 2] * force_body[2] + force_ned[a]) / m
    dx[VEL + 2] += body[B_GRAVITY]
    quaternion_derivative(x[QUAT:QUAT + 4], x[RATE:RATE + 3], body[B_KQ], dx[QUAT:QUAT + 4])
    # eq. 66: omega_dot = I^-1 (M - omega x I omega), I diagonal
    p, q, r = x[RATE], x[RATE + 1], x[RATE + 2]
    jx, jy, jz = body[B_INERTIA], body[B_INERTIA + 1], body[B_INERTIA + 2]
    dx[RATE] = (moment_body[0] - (q * jz * r - r * jy * q)) / jx
    dx[RATE + 1] = (moment_body[1] - (r * jx * p - p * jz * r)) / jy
    dx[RATE + 2] = (moment_body[2] - (p * jy * q - q * jx * p)) / jz
