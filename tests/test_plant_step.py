"""Plant.step's command checks and Plant.truth's record: the fast paths keep the plain numpy semantics."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl.airframe import load_airframe, resolve_airframe_path
from sitl import propulsion
from sitl.plant import Plant, PlantDiverged
from sitl.types import ActuatorCommands, Truth


@pytest.fixture(scope="module")
def tricopter():
    return load_airframe(resolve_airframe_path("tricopter"))


def stepped(airframe, throttle, servo, fidelity="first_order", steps=3):
    plant = Plant(airframe, fidelity)
    for _ in range(steps):
        plant.step(ActuatorCommands(np.asarray(throttle, float), np.asarray(servo, float)), 4000)
    return plant


@pytest.mark.parametrize("throttle", [[1.5, -0.2, 0.7], [math.inf, -math.inf, 0.7], [1e308, 1e308, 0.7],
                                      [-0.0, 0.0, 1.0]])
def test_throttle_is_clipped_to_0_1_as_np_clip_does(tricopter, throttle):
    """Out-of-range and infinite throttles (and sums that overflow) take the exact path: np.clip."""
    got = stepped(tricopter, throttle, [0.1])
    want = stepped(tricopter, np.clip(np.asarray(throttle, float), 0.0, 1.0), [0.1])
    assert np.array_equal(got.x, want.x) and np.array_equal(got.drive_state, want.drive_state)


@pytest.mark.parametrize("throttle, servo", [([0.5, math.nan, 0.5], [0.0]), ([0.5, 0.5, 0.5], [math.inf]),
                                             ([0.5, 0.5, 0.5], [-math.inf]), ([math.nan, 2.0, -1.0], [0.0])])
def test_non_finite_command_is_refused_with_the_clipped_values(tricopter, throttle, servo):
    plant = Plant(tricopter)
    before = plant.x.copy()
    shown = np.clip(np.asarray(throttle, float), 0.0, 1.0)
    with pytest.raises(ValueError, match=r"non-finite actuator command") as err:
        plant.step(ActuatorCommands(np.asarray(throttle), np.asarray(servo)), 4000)
    assert str(err.value) == f"non-finite actuator command: rotors {shown}, servos {np.asarray(servo, float)}"
    assert np.array_equal(plant.x, before) and plant.time_us == 0


def test_commands_of_the_wrong_shape_or_type(tricopter):
    plant = Plant(tricopter)
    with pytest.raises(ValueError, match=r"expected 3 rotor and 1 servo commands, got \(3, 1\) and \(1,\)"):
        plant.step(ActuatorCommands(np.zeros((3, 1)), np.zeros(1)), 4000)
    with pytest.raises(ValueError, match=r"got \(3,\) and \(\)"):
        plant.step(ActuatorCommands(np.zeros(3), np.float64(0.0)), 4000)
    plant.step(ActuatorCommands([0.5, 0.5, 0.5], [0.0]), 4000)                         # lists are fine
    plant.step(ActuatorCommands(np.full(3, 0.5, np.float32), np.zeros(1, np.float32)), 4000)
    with pytest.raises(ValueError, match="needs ActuatorCommands.rotor_speed_rad_s"):
        Plant(tricopter, "mechanical").step(ActuatorCommands(np.zeros(3), np.zeros(1)), 4000)


def test_the_caller_keeps_its_command_arrays(tricopter):
    plant = Plant(tricopter)
    throttle, servo = np.full(3, 0.6), np.array([0.05])
    plant.step(ActuatorCommands(throttle, servo), 4000)
    assert np.array_equal(throttle, np.full(3, 0.6)) and np.array_equal(servo, [0.05])


def test_diverged_step_keeps_the_state_before_it(tricopter):
    plant = Plant(tricopter)
    plant.x[3:5] = 1e300
    before = (plant.x.copy(), plant.drive_state.copy(), plant.battery_state.copy())
    with pytest.raises(PlantDiverged, match="state became non-finite at t = 0 us"):
        plant.step(ActuatorCommands(np.full(3, 0.5), np.zeros(1)), 4000)
    assert all(np.array_equal(a, b) for a, b in zip((plant.x, plant.drive_state, plant.battery_state), before))
    assert plant.time_us == 0


def test_a_drive_that_goes_non_finite_mid_step_keeps_the_state_before_it(tricopter):
    """advance_propulsion raises inside the kernel after earlier sub-steps moved the state on."""
    plant = stepped(tricopter, [0.6, 0.6, 0.6], [0.1], fidelity="averaged")
    before = (plant.x.copy(), plant.drive_state.copy(), plant.battery_state.copy(), plant.time_us)
    plant.propulsion.drive_params[0, propulsion.R_PH] = np.nan       # a corrupted winding resistance
    with pytest.raises(PlantDiverged, match="drive state became non-finite"):
        plant.step(ActuatorCommands(np.full(3, 0.6), np.array([0.1])), 4000)
    after = (plant.x, plant.drive_state, plant.battery_state)
    assert all(np.array_equal(a, b) for a, b in zip(after, before)) and plant.time_us == before[3]


def test_truth_is_a_plain_frozen_record_of_its_own(tricopter):
    plant = stepped(tricopter, [0.6, 0.6, 0.6], [0.1])
    truth = plant.truth()
    assert list(vars(truth)) == [f.name for f in dataclasses.fields(Truth)]
    with pytest.raises(dataclasses.FrozenInstanceError):
        truth.time_us = 0
    rebuilt = Truth(**vars(truth))
    assert all(np.array_equal(getattr(rebuilt, k), v) for k, v in vars(truth).items())
    assert type(truth.air_density_kg_m3) is float and type(truth.on_ground) is bool
    assert np.linalg.norm(truth.quaternion_wxyz) == pytest.approx(1.0, abs=1e-15)
    kept = {k: np.copy(v) for k, v in vars(truth).items()}
    plant.x[:] = 7.0
    plant.step(ActuatorCommands(np.full(3, 0.9), np.array([0.2])), 4000)
    plant.truth()
    assert all(np.array_equal(getattr(truth, k), v) for k, v in kept.items())
    arrays = [v for v in vars(truth).values() if isinstance(v, np.ndarray)]
    for mine in (plant.x, plant.drive_state, plant.battery_state, plant.wind_ned, plant._accel, plant._prop_out):
        assert not any(np.shares_memory(mine, a) for a in arrays)


@pytest.mark.parametrize("name, fidelity", [("tricopter", "switching"), ("tricopter", "averaged"),
                                            ("quad_x", "first_order")])
def test_truth_holds_the_doubles_of_its_numpy_definitions(name, fidelity):
    """Plant.truth's compiled fill gives, bit for bit, what the numpy expressions of each field give:
    x[6:10] / sqrt(q . q), R^T (a - g) with the step's DCM (sums left to right), the ISA density and 'on the ground' at t = 0,
    over a flight with random commands and winds."""
    from sitl import kernel
    from sitl.atmosphere import STANDARD_GRAVITY_M_S2, isa
    from sitl.rigid_body import RIGID_STATE_SIZE

    rng = np.random.default_rng(5)
    plant = Plant(load_airframe(resolve_airframe_path(name)), fidelity, home_altitude_m=488.0)
    n = plant.n_rotors
    for k in range(400):
        truth, x = plant.truth(), plant.x
        q = x[6:10]
        # sums left to right: not R.T @ d or q . q, which numpy hands to BLAS, free to fuse the
        # multiply-adds and to reorder them (OpenBLAS does on an AVX-512 machine: the last bit differs)
        d, dcm = plant._accel - [0.0, 0.0, STANDARD_GRAVITY_M_S2], plant._dcm
        specific_force = dcm[0] * d[0] + dcm[1] * d[1] + dcm[2] * d[2]
        expected = {
            "time_us": plant.time_us, "position_ned_m": x[0:3], "velocity_ned_m_s": x[3:6],
            "quaternion_wxyz": q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), "angular_velocity_frd_rad_s": x[10:13],
            "acceleration_ned_m_s2": plant._accel,
            "specific_force_frd_m_s2": specific_force,
            "rotor_speed_rad_s": plant.drive_state[:, 0], "servo_angle_rad": x[RIGID_STATE_SIZE::2],
            "air_density_kg_m3": plant._diag[kernel.D_RHO] if k else isa(488.0 - x[2])[2],
            "altitude_amsl_m": 488.0 - x[2], "wind_ned_m_s": plant.wind_ned,
            "on_ground": bool(plant._diag[kernel.D_CONTACTS] > 0) if k else True,
            "battery_voltage_v": plant._prop_out[n], "battery_current_a": plant._prop_out[n + 1],
            "battery_soc": plant._prop_out[n + 2], "battery_consumed_mah": plant._prop_out[n + 3],
            "motor_current_a": plant._prop_out[n + 4:2 * n + 4]}
        for field, value in expected.items():
            assert np.array_equal(getattr(truth, field), value), (k, field)
        if k % 100 == 0:
            plant.set_wind(rng.normal(0.0, 3.0, 3))
        plant.step(ActuatorCommands(np.clip(0.65 + 0.1 * rng.normal(size=n), 0, 1),
                                    0.1 * rng.normal(size=plant.n_servos)), 4000)
    assert not truth.on_ground and plant.truth().position_ned_m[2] < -0.5      # it flew


def test_a_refused_step_restores_the_outputs_and_the_load_and_keeps_every_array():
    """The kernel saves the state and the outputs and puts them back itself; Plant's arrays are views
    of the kernel's buffer that stay the same objects (other code holds them)."""
    plant = stepped(load_airframe(resolve_airframe_path("tricopter")), [0.6, 0.6, 0.6], [0.1])
    names = ("x", "drive_state", "battery_state", "_load_coef", "_accel", "_prop_out", "_diag", "_dcm", "_thrusts")
    arrays = [getattr(plant, n) for n in names]
    assert all(np.shares_memory(a, plant._buffer) for a in arrays)
    before = [a.copy() for a in arrays]
    plant.x[3:5] = 1e300
    before[0] = plant.x.copy()
    with pytest.raises(PlantDiverged):
        plant.step(ActuatorCommands(np.full(3, 0.5), np.zeros(1)), 4000)
    assert all(np.array_equal(a, b) for a, b in zip(arrays, before))
    plant.reset()
    plant.step(ActuatorCommands(np.full(3, 0.5), np.zeros(1)), 4000)
    assert all(getattr(plant, n) is a for n, a in zip(names, arrays))
