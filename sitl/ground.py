"""Ground contact: flat ground at z = 0 (NED), one compliant foot per landing-gear point.

Each foot that is below the ground gets a normal force N = max(0, k delta + c delta_dot) (a spring
and damper that can push but never pull, so touchdown is damped and lift-off is clean) and a
Coulomb friction force -mu N v_t / sqrt(|v_t|^2 + v_s^2) against its sliding velocity, smoothed
below v_s so that the integrator sees a continuous force. At rest on the ground every force
balances, so a vehicle placed at its static equilibrium stays there.
"""
from __future__ import annotations

import numpy as np
from numba import njit

G_STIFFNESS, G_DAMPING, G_FRICTION, G_SLIP_SPEED, G_SIZE = 0, 1, 2, 3, 4
SLIP_SPEED_M_S = 0.05


def build_gear_params(airframe) -> tuple[np.ndarray, np.ndarray]:
    """Contact points: the landing-gear feet, then the rotor hubs, which only touch the ground when
    the vehicle lies on its side or upside down (after a crash it rests on its arms, not its CoG)."""
    g = airframe.section("landing_gear")
    points = np.vstack([np.array(g["contact_points_m"], float)] + [r.position_m for r in airframe.rotors])
    params = np.zeros(G_SIZE)
    params[G_STIFFNESS], params[G_DAMPING] = g["stiffness_n_m"], g["damping_n_s_m"]
    params[G_FRICTION], params[G_SLIP_SPEED] = g["friction_coefficient"], SLIP_SPEED_M_S
    return points, params


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _foot(j, pos_ned, vel_ned, dcm, omega, points, params):
    """Normal force of contact point j (<= 0: not in contact) and its velocity (NED)."""
    cx, cy, cz = points[j, 0], points[j, 1], points[j, 2]
    depth = pos_ned[2] + dcm[2, 0] * cx + dcm[2, 1] * cy + dcm[2, 2] * cz
    if depth <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    # foot velocity in body: omega x c, then to NED
    ux = omega[1] * cz - omega[2] * cy
    uy = omega[2] * cx - omega[0] * cz
    uz = omega[0] * cy - omega[1] * cx
    vx = vel_ned[0] + dcm[0, 0] * ux + dcm[0, 1] * uy + dcm[0, 2] * uz
    vy = vel_ned[1] + dcm[1, 0] * ux + dcm[1, 1] * uy + dcm[1, 2] * uz
    vz = vel_ned[2] + dcm[2, 0] * ux + dcm[2, 1] * uy + dcm[2, 2] * uz
    return params[G_STIFFNESS] * depth + params[G_DAMPING] * vz, vx, vy, vz


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def contact_count(pos_ned, vel_ned, dcm, omega, points, params):
    """The number of feet in contact (what add_contact_wrench returns), without their forces."""
    n_contact = 0
    for j in range(points.shape[0]):
        if _foot(j, pos_ned, vel_ned, dcm, omega, points, params)[0] > 0.0:
            n_contact += 1
    return n_contact


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def add_contact_wrench(pos_ned, vel_ned, dcm, omega, points, params, force_ned, moment_body):
    """Add the ground forces (NED) and their moments about the CoG (body) of every foot; returns
    the number of feet in contact."""
    n_contact = 0
    for j in range(points.shape[0]):
        normal, vx, vy, vz = _foot(j, pos_ned, vel_ned, dcm, omega, points, params)
        if normal <= 0.0:
            continue
        cx, cy, cz = points[j, 0], points[j, 1], points[j, 2]
        n_contact += 1
        slip = np.sqrt(vx * vx + vy * vy + params[G_SLIP_SPEED] ** 2)
        fx = -params[G_FRICTION] * normal * vx / slip
        fy = -params[G_FRICTION] * normal * vy / slip
        fz = -normal
        force_ned[0] += fx
        force_ned[1] += fy
        force_ned[2] += fz
        # force in body, moment c x f
        bx = dcm[0, 0] * fx + dcm[1, 0] * fy + dcm[2, 0] * fz
        by = dcm[0, 1] * fx + dcm[1, 1] * fy + dcm[2, 1] * fz
        bz = dcm[0, 2] * fx + dcm[1, 2] * fy + dcm[2, 2] * fz
        moment_body[0] += cy * bz - cz * by
        moment_body[1] += cz * bx - cx * bz
        moment_body[2] += cx * by - cy * bx
    return n_contact
