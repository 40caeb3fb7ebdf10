"""Ground contact: at rest it stays put, no energy is gained, touchdown is damped."""
from __future__ import annotations

import numpy as np
import pytest

from sitl.atmosphere import STANDARD_GRAVITY_M_S2
from sitl.plant import Plant
from sitl.rigid_body import POS, VEL
from sitl.rotations import dcm_body_to_ned
from sitl.types import ActuatorCommands

from conftest import airframe_variant


def energy(plant: Plant) -> float:
    """Kinetic + gravitational + elastic energy of the feet's springs."""
    m = plant.airframe.mass_kg
    v = plant.x[VEL:VEL + 3]
    w = plant.x[10:13]
    gear = plant.airframe.section("landing_gear")
    dcm = np.empty((3, 3))
    dcm_body_to_ned(plant.x[6:10], dcm)
    depth = plant.x[POS + 2] + (dcm @ np.array(gear["contact_points_m"]).T)[2]
    elastic = 0.5 * gear["stiffness_n_m"] * np.sum(np.clip(depth, 0, None) ** 2)
    return (0.5 * m * v @ v + 0.5 * w @ plant.airframe.inertia_kg_m2 @ w
            - m * STANDARD_GRAVITY_M_S2 * plant.x[POS + 2] + elastic)


@pytest.mark.parametrize("name", ["tricopter", "quad_x", "hexa_x"])
def test_vehicle_at_rest_on_the_ground_stays_there(name):
    plant = Plant(airframe_variant(name))
    start = plant.x.copy()
    idle = ActuatorCommands.idle(plant.n_rotors, plant.n_servos)
    for _ in range(1250):
        plant.step(idle, 4000)
    assert np.max(np.abs(plant.x - start)) < 1e-9
    assert plant.truth().on_ground


def test_touchdown_is_damped_and_gains_no_energy():
    plant = Plant(airframe_variant("quad_x"))
    rest = plant.x.copy()
    drop = rest.copy()
    drop[POS + 2] -= 0.3
    drop[10:13] = [0.2, -0.1, 0.05]
    plant.reset(drop)
    idle = ActuatorCommands.idle(plant.n_rotors, plant.n_servos)
    e_prev = energy(plant)
    for _ in range(750):
        plant.step(idle, 4000)
        e = energy(plant)
        assert e <= e_prev + 1e-6 * abs(e_prev) + 1e-9
        e_prev = e
    assert np.linalg.norm(plant.x[VEL:VEL + 3]) < 1e-3
    assert abs(plant.x[POS + 2] - rest[POS + 2]) < 2e-3


def test_thrust_lifts_the_vehicle_off():
    plant = Plant(airframe_variant("quad_x"))
    cmd = ActuatorCommands(np.full(4, 0.8), np.zeros(0))
    for _ in range(500):
        plant.step(cmd, 4000)
    t = plant.truth()
    assert t.position_ned_m[2] < -1.0 and not t.on_ground
