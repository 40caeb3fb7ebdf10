"""Rigid body and integrator: free fall, torque-free rotation, quaternion norm (seed 1 eq. 49-50, 63-68)."""
from __future__ import annotations

import numpy as np
import pytest

from sitl.atmosphere import STANDARD_GRAVITY_M_S2
from sitl.plant import Plant
from sitl.rigid_body import POS, QUAT, RATE, VEL
from sitl.rotations import dcm_body_to_ned, quaternion_from_euler
from sitl.types import ActuatorCommands

from conftest import airframe_variant


def airborne(plant: Plant, height=200.0, rates=(0.0, 0.0, 0.0), attitude=(0.0, 0.0, 0.0)) -> None:
    x = np.zeros_like(plant.x)
    x[POS + 2] = -height
    x[QUAT:QUAT + 4] = quaternion_from_euler(*attitude)
    x[RATE:RATE + 3] = rates
    plant.reset(x)


def stopped(plant: Plant) -> ActuatorCommands:
    return ActuatorCommands(np.zeros(plant.n_rotors), np.zeros(plant.n_servos), np.zeros(plant.n_rotors))


def test_free_fall_accelerates_at_g_and_the_accelerometer_reads_zero():
    a = airframe_variant("quad_x", body__drag_coefficient_n_s2_m2=[0.0, 0.0, 0.0])
    plant = Plant(a, "mechanical")
    airborne(plant, attitude=(0.3, -0.2, 1.0))
    for _ in range(250):
        plant.step(stopped(plant), 4000)
    t = plant.truth()
    assert t.velocity_ned_m_s[2] == pytest.approx(STANDARD_GRAVITY_M_S2 * 1.0, rel=1e-12)
    assert t.position_ned_m[2] + 200.0 == pytest.approx(0.5 * STANDARD_GRAVITY_M_S2, rel=1e-12)
    assert np.allclose(t.acceleration_ned_m_s2, [0, 0, STANDARD_GRAVITY_M_S2], atol=1e-9)
    assert np.allclose(t.specific_force_frd_m_s2, 0.0, atol=1e-9)


def test_hover_at_rest_accelerometer_reads_minus_g_along_body_z():
    plant = Plant(airframe_variant("quad_x"), "mechanical")
    for _ in range(50):
        plant.step(stopped(plant), 4000)
    assert np.allclose(plant.truth().specific_force_frd_m_s2, [0, 0, -STANDARD_GRAVITY_M_S2], atol=1e-6)


def spin_invariants(plant: Plant):
    dcm = np.empty((3, 3))
    dcm_body_to_ned(plant.x[QUAT:QUAT + 4], dcm)
    w = plant.x[RATE:RATE + 3]
    inertia = plant.airframe.inertia_kg_m2
    return dcm @ (inertia @ w), 0.5 * w @ inertia @ w


@pytest.mark.parametrize("step_us", [4000, 2000, 1000])
def test_torque_free_body_conserves_momentum_and_energy(step_us):
    """Tumbling about all three axes (including the unstable intermediate one) for 2 s."""
    plant = Plant(airframe_variant("tricopter", body__inertia_diag_kg_m2=[0.010, 0.016, 0.025]), "mechanical")
    airborne(plant, rates=(2.0, 3.0, -4.0))
    l0, e0 = spin_invariants(plant)
    for _ in range(2_000_000 // step_us):
        plant.step(stopped(plant), step_us)
    l1, e1 = spin_invariants(plant)
    # RK4: the error falls with dt^4; at 4 ms it is already below 1e-6 relative
    tolerance = 2e-6 * (step_us / 4000) ** 4
    assert np.linalg.norm(l1 - l0) / np.linalg.norm(l0) < tolerance
    assert abs(e1 - e0) / e0 < tolerance
    assert abs(np.linalg.norm(plant.x[QUAT:QUAT + 4]) - 1.0) < 1e-9


def test_integration_error_falls_with_the_fourth_power_of_the_step():
    errors = []
    for step_us in (4000, 2000):
        plant = Plant(airframe_variant("tricopter", body__inertia_diag_kg_m2=[0.010, 0.016, 0.025]), "mechanical")
        airborne(plant, rates=(2.0, 3.0, -4.0))
        _, e0 = spin_invariants(plant)
        for _ in range(1_000_000 // step_us):
            plant.step(stopped(plant), step_us)
        errors.append(abs(spin_invariants(plant)[1] - e0))
    assert errors[0] / errors[1] > 8.0     # 16 for a clean fourth order


def test_quaternion_norm_is_held_by_the_normalisation_term():
    plant = Plant(airframe_variant("quad_x"), "mechanical")
    airborne(plant, rates=(5.0, -3.0, 8.0))
    plant.x[QUAT:QUAT + 4] *= 1.001          # start off the unit sphere
    for _ in range(1000):
        plant.step(stopped(plant), 4000)
    assert abs(np.linalg.norm(plant.x[QUAT:QUAT + 4]) - 1.0) < 1e-6


def test_velocity_state_is_ned_and_position_integrates_it():
    plant = Plant(airframe_variant("quad_x", body__drag_coefficient_n_s2_m2=[0.0, 0.0, 0.0]), "mechanical")
    airborne(plant)
    plant.x[VEL:VEL + 3] = [3.0, -2.0, 0.0]
    for _ in range(100):
        plant.step(stopped(plant), 4000)
    p = plant.truth().position_ned_m
    assert p[0] == pytest.approx(1.2, rel=1e-12) and p[1] == pytest.approx(-0.8, rel=1e-12)
