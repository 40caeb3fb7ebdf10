"""The plant: an airframe's parameters packed once into flat arrays, its state, and its step.

    plant = Plant(load_airframe("airframes/tricopter.toml"))
    plant.step(ActuatorCommands(throttle, servo_angles), dt_us=4000)
    truth = plant.truth()

The update order lives in kernel.py (kernel.PLANT_STEPS, one step per fidelity level). The plant starts, and resets, at rest on flat ground
in the static equilibrium of its landing gear, so it stays put until the rotors lift it.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
from numba import njit
from scipy.optimize import fsolve

from . import kernel, propulsion
from .airframe import Airframe, AirframeError
from .atmosphere import isa
from .faults import PlantFaults
from .frame import R_THRUST_SCALE
from .kernel import KernelParams
from .rigid_body import B_MASS, B_GRAVITY, POS, QUAT, RATE, RIGID_STATE_SIZE, VEL
from .rotations import dcm_body_to_ned, quaternion_from_euler
from .servo import S_RATE
from .types import ActuatorCommands, Truth

# Plant.truth's array (fill_truth): the rigid state x[0:13] (rigid_body layout, the quaternion
# normalised), then these; per rotor its speed, then per rotor its DC current, then per servo its angle
T_ACCEL, T_FORCE, T_WIND = RIGID_STATE_SIZE, RIGID_STATE_SIZE + 3, RIGID_STATE_SIZE + 6
T_RHO, T_ALT, T_GROUND, T_VOLT, T_CURR, T_SOC, T_MAH, T_ROTORS = range(RIGID_STATE_SIZE + 9, RIGID_STATE_SIZE + 17)


def _kernel_array(values) -> np.ndarray:
    """values as the step kernel's compiled signature takes them (a C-contiguous, writable float64
    array): anything else would compile another specialisation in the middle of a run."""
    a = np.asarray(values, float)
    return a if a.flags.c_contiguous and a.flags.writeable else a.copy()


class PlantDiverged(RuntimeError):
    """The state became non-finite: the step is refused and the state before it kept."""


def state_size(airframe: Airframe) -> int:
    return RIGID_STATE_SIZE + 2 * len(airframe.servos)


def evaluate_derivatives(params: KernelParams, x: np.ndarray, rotor_speed: np.ndarray, servo_cmd: np.ndarray,
                         wind_ned=np.zeros(3), home_altitude_m: float = 0.0,
                         rotor_accel: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """State derivative at x with given rotor speeds (for trim, linearisation and tests).
    Returns (dx, thrust per rotor, shaft torque per rotor)."""
    n = params.rotors.shape[0]
    dx = np.zeros_like(x)
    out = kernel.empty_outputs(n)
    kernel.derivatives(x, np.asarray(rotor_speed, float),
                       np.zeros(n) if rotor_accel is None else np.asarray(rotor_accel, float),
                       np.asarray(servo_cmd, float), np.asarray(wind_ned, float), float(home_altitude_m),
                       params, dx, out, kernel.Scratch.for_sizes(x.shape[0], n))
    return dx, out.thrusts, out.torques


def ground_equilibrium(params: KernelParams, n_state: int) -> np.ndarray:
    """State at rest on the ground: height, roll and pitch at which the gear carries the weight."""
    n_rotor = params.rotors.shape[0]
    feet = params.gear_points

    def state(v):
        x = np.zeros(n_state)
        x[POS + 2] = v[0]
        x[QUAT:QUAT + 4] = quaternion_from_euler(v[1], v[2], 0.0)
        return x

    def residual(v):
        dx, _, _ = evaluate_derivatives(params, state(v), np.zeros(n_rotor), np.zeros(max(n_state - 13, 0) // 2))
        return [dx[VEL + 2], dx[RATE], dx[RATE + 1]]

    z_touch = -float(np.max(feet[:, 2]))
    weight = params.body[B_MASS] * params.body[B_GRAVITY]
    guess = [z_touch + weight / (params.gear_params[0] * len(feet)), 0.0, 0.0]
    v, info, ok, msg = fsolve(residual, guess, full_output=True, xtol=1e-13)
    if ok != 1 or np.max(np.abs(residual(v))) > 1e-8:
        raise ValueError(f"landing gear has no static equilibrium ({msg}); check landing_gear.contact_points_m")
    return state(v)


@njit(cache=True, _nrt=False, error_model="numpy")
def fill_truth(buffer, layout, wind_ned, home_alt, at_start, t):
    """Plant.truth's array t (the T_* layout) from the plant's buffer after a step: the quaternion
    divided by its norm, the specific force R^T (a - g) with R the step's DCM (the unnormalised
    quaternion's, as the kernel's), the battery readout; at_start (time 0, nothing stepped yet): the
    air density of the ISA at the state's altitude and the vehicle on the ground. Each value is the
    double the numpy expressions Plant.truth used before gave (tests/test_plant_step.py)."""
    state, out, params = kernel.unpack(buffer, layout)[:3]
    x, accel, dcm = state.x, out.accel_ned, out.dcm
    n = state.drive.shape[0]
    for i in range(RIGID_STATE_SIZE):
        t[i] = x[i]
    w, qx, qy, qz = x[QUAT], x[QUAT + 1], x[QUAT + 2], x[QUAT + 3]
    norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    for i in range(4):
        t[QUAT + i] = x[QUAT + i] / norm
    for i in range(3):
        t[T_ACCEL + i] = accel[i]
        t[T_WIND + i] = wind_ned[i]
    down = accel[2] - params.body[B_GRAVITY]
    for i in range(3):
        t[T_FORCE + i] = dcm[0, i] * accel[0] + dcm[1, i] * accel[1] + dcm[2, i] * down
    t[T_ALT] = home_alt - x[POS + 2]
    if at_start:
        t[T_RHO] = isa(home_alt - x[POS + 2])[2]
        t[T_GROUND] = 1.0
    else:
        t[T_RHO] = out.diag[kernel.D_RHO]
        t[T_GROUND] = 1.0 if out.diag[kernel.D_CONTACTS] > 0 else 0.0
    for k in range(4):                  # battery voltage, current, state of charge, consumed mAh
        t[T_VOLT + k] = out.prop[n + k]
    for i in range(n):
        t[T_ROTORS + i] = state.drive[i, 0]
        t[T_ROTORS + n + i] = out.prop[n + 4 + i]
    for k in range((x.shape[0] - RIGID_STATE_SIZE) // 2):
        t[T_ROTORS + 2 * n + k] = x[RIGID_STATE_SIZE + 2 * k]


class PlantOutputs(NamedTuple):
    """What the plant's step writes in place, for a link that encodes straight from the arrays
    instead of building a Truth per step (``Plant.outputs``). Read-only by contract: the plant
    writes them, nobody else may. Valid after a step (at t = 0, after a reset, ``diag`` is not yet
    written; Plant.truth() covers that case).

    x            the state: rigid body (sitl.rigid_body layout: POS, VEL, QUAT not normalised, RATE),
                 then angle and rate of each servo
    accel_ned    mean kinematic acceleration of the CoG over the last step, NED m/s^2
    rotor_speed  each rotor's speed, rad/s (a strided view of the drive state)
    prop         propulsion outputs (propulsion.py layout): each rotor's mean acceleration, then battery
                 voltage V, current A, state of charge, consumed mAh (from index n_rotors), then each
                 ESC's DC current A
    wind_ned     the wind of the step, NED m/s
    diag         kernel.D_RHO air density kg/m^3, kernel.D_CONTACTS feet in contact (end of the step)
    gravity      the gravity the step used, m/s^2, NED down
    """

    x: np.ndarray
    accel_ned: np.ndarray
    rotor_speed: np.ndarray
    prop: np.ndarray
    wind_ned: np.ndarray
    diag: np.ndarray
    gravity: float


class Plant:
    """One vehicle: parameters, state, and the step that advances it."""

    def __init__(self, airframe: Airframe, fidelity: str | None = None, home_altitude_m: float = 0.0):
        self.airframe = airframe
        self.fidelity = fidelity or airframe.fidelity
        if self.fidelity not in propulsion.LEVELS:
            raise ValueError(f"unknown fidelity {self.fidelity!r}; expected one of {sorted(propulsion.LEVELS)}")
        self.home_altitude_m = float(home_altitude_m)
        self.params = KernelParams.from_airframe(airframe)
        self.propulsion = propulsion.build_propulsion(airframe, self.fidelity)
        self.n_rotors = len(airframe.rotors)
        self.n_servos = len(airframe.servos)
        try:
            self._rest_state = ground_equilibrium(self.params, state_size(airframe))
        except ValueError as e:          # the file's name with it: `sitl run` says which file
            raise AirframeError(airframe.path, [str(e)]) from None
        self.wind_ned = np.zeros(3)
        # every array the step kernel reads or writes, as views into one buffer (kernel.pack); the
        # attributes below stay those views, updated in place by every step and reset
        n_state = state_size(airframe)
        state = kernel.PlantState(self._rest_state.copy(), propulsion.initial_drive_state(self.propulsion),
                                  propulsion.initial_battery_state(self.propulsion), np.zeros(self.n_rotors))
        outputs = kernel.empty_outputs(self.n_rotors)
        n_saved = sum(a.size for a in (*state, *outputs))
        self._buffer, self._layout, records = kernel.pack(
            state, outputs, self.params, self.propulsion.chain,
            kernel.Scratch.for_sizes(n_state, self.n_rotors, n_saved))
        state, self._outputs, self.params, chain, self._scratch = records
        self.x, self.drive_state, self.battery_state, self._load_coef = state
        self._prop_out, self._accel, self._thrusts, self._torques, self._diag, self._dcm = self._outputs
        # the step's outputs in place, for the links (no copy, no Truth): every array in it is written in
        # place by step, reset and set_wind, never replaced
        self.outputs = PlantOutputs(self.x, self._accel, self.drive_state[:, 0], self._prop_out, self.wind_ned,
                                    self._diag, float(self.params.body[B_GRAVITY]))
        # set_drive_fault writes the model's drive_params: the buffer's
        self.propulsion = dataclasses.replace(self.propulsion, drive_params=chain.drive_params,
                                              battery_params=chain.battery_params, table=chain.table)
        self._chain = chain
        self._servo_rate_limit = self.params.servos[:, S_RATE].copy()
        self._mechanical = self.fidelity == "mechanical"
        self._level = propulsion.LEVELS[self.fidelity]
        self._step_kernel = kernel.PLANT_STEPS[self._level]     # compiles only this level's propulsion
        self._command_shapes = ((self.n_rotors,), (self.n_servos,))
        self._no_servo = np.zeros(1)          # the kernel's servo command when there are no servos
        self._substeps = {}                   # dt_us -> RK4 sub-steps
        self.faults = PlantFaults.none(self.n_rotors, self.n_servos)
        self._faults_active = False
        self.warmed_up = False
        self.reset()

    def warm_up(self) -> None:
        """One throw-away step, then back to rest: the first step compiles the kernel (or loads it from
        numba's cache), which takes seconds on a cold cache. Call it before any link listens: no
        protocol timeout may include a compile (a real PX4 v1.16 printed "poll timeout" five times, and
        a cold-cache CI run timed out an ArduPilot exchange). ``daemon.run_loop`` refuses a plant that
        was not warmed up."""
        commands = ActuatorCommands(np.zeros(self.n_rotors), np.zeros(self.n_servos), np.zeros(self.n_rotors))
        self.step(commands, 4000)
        self.truth()                                     # fill_truth: compiled (or loaded) here too
        kernel.restore(self._buffer, self._layout)       # what a refused step runs (reset() follows)
        self.reset()
        self.warmed_up = True

    def reset(self, state: np.ndarray | None = None) -> None:
        """At rest on the ground (or at a given state), rotors stopped, battery as initially."""
        self.x[:] = self._rest_state if state is None else np.asarray(state, float)
        self.drive_state[:] = propulsion.initial_drive_state(self.propulsion)
        self.battery_state[:] = propulsion.initial_battery_state(self.propulsion)
        self.time_us = 0
        self._accel[:] = 0.0
        self._prop_out[:] = 0.0
        self._prop_out[self.n_rotors:self.n_rotors + 4] = propulsion.battery_readout(self.propulsion,
                                                                                      self.battery_state)
        self._load_coef[:] = 0.0
        kernel.update_load_coef(self.drive_state[:, 0], self._torques,
                                float(kernel.isa(self.home_altitude_m - self.x[POS + 2])[2]), self.params,
                                self._load_coef)
        dcm_body_to_ned(self.x[QUAT:QUAT + 4], self._dcm)

    def update_faults(self) -> None:
        """Apply self.faults (call after changing any of its fields); faults survive reset()."""
        f = self.faults
        for name, values in (("propeller_thrust_scale", f.propeller_thrust_scale), ("motor_efficiency", f.motor_efficiency),
                             ("servo_rate_scale", f.servo_rate_scale)):
            if not np.all(np.isfinite(values)) or np.any(values < 0) or np.any(values > 1):
                raise ValueError(f"fault {name} must be in [0, 1], got {values}")
        self.params.rotors[:, R_THRUST_SCALE] = f.propeller_thrust_scale
        self.params.servos[:self.n_servos, S_RATE] = self._servo_rate_limit[:self.n_servos] * np.maximum(
            f.servo_rate_scale, 1e-3)
        self._faults_active = bool(np.any(f.motor_failed) or np.any(f.motor_efficiency != 1.0)
                                   or np.any(~np.isnan(f.servo_jam_rad)))

    def set_drive_fault(self, rotor: int, open_phase: int | None = None, desync: bool | None = None) -> None:
        """Open one phase of a motor (0 none, 1/2/3 phase a/b/c) or desynchronise its ESC (bool),
        from the next step on (propulsion.py; what each level does: docs/electrical.md section 8).
        Raises ValueError if the rotor or value is out of range or the fidelity cannot represent it."""
        propulsion.set_drive_fault(self.propulsion, rotor, open_phase, desync)

    def set_wind(self, wind_ned_m_s) -> None:
        """The wind (NED, m/s) from the next step on; the monitoring sets it on each of its calls, so
        the check is on Python floats (numpy's per-call overhead was 11 us of it)."""
        w = np.asarray(wind_ned_m_s, float)
        values = w.tolist() if w.shape == (3,) else None
        if values is None or not (math.isfinite(values[0]) and math.isfinite(values[1]) and math.isfinite(values[2])):
            raise ValueError(f"wind must be three finite numbers (NED, m/s), got {wind_ned_m_s!r}")
        self.wind_ned[0], self.wind_ned[1], self.wind_ned[2] = values   # in place: Plant.outputs and the step read it

    def step(self, commands: ActuatorCommands, dt_us: int) -> None:
        """Advance by dt_us microseconds holding the commands."""
        if dt_us <= 0:
            raise ValueError(f"dt_us must be positive, got {dt_us}")
        if self._mechanical:
            if commands.rotor_speed_rad_s is None:
                raise ValueError("fidelity 'mechanical' needs ActuatorCommands.rotor_speed_rad_s")
            rotor_cmd = _kernel_array(commands.rotor_speed_rad_s)
        else:
            rotor_cmd = _kernel_array(commands.rotor_throttle)
        servo_cmd = _kernel_array(commands.servo_angle_rad)
        if (rotor_cmd.shape, servo_cmd.shape) != self._command_shapes:
            raise ValueError(f"expected {self.n_rotors} rotor and {self.n_servos} servo commands, "
                             f"got {rotor_cmd.shape} and {servo_cmd.shape}")
        if self._faults_active:          # the kernel's command check first, then the faults on the clipped throttles
            if np.isnan(rotor_cmd).any() or not np.isfinite(servo_cmd).all() or (
                    self._mechanical and not np.isfinite(rotor_cmd).all()):
                self._refuse_command(rotor_cmd, servo_cmd)
            if not self._mechanical:
                rotor_cmd = self.faults.rotor_command(np.clip(rotor_cmd, 0.0, 1.0))
            servo_cmd = self.faults.servo_command(servo_cmd)
        n_sub = self._substeps.get(dt_us)
        if n_sub is None:
            n_sub = self._substeps[dt_us] = kernel.substep_count.py_func(dt_us * 1e-6)
        # the kernel clips the throttles, checks the commands, saves the state and outputs, steps, and
        # restores them if the state went non-finite (kernel.STEP_*)
        try:
            status = self._step_kernel(self._buffer, self._layout, rotor_cmd,
                                       servo_cmd if self.n_servos else self._no_servo, self.wind_ned, dt_us * 1e-6,
                                       n_sub, self.home_altitude_m)
        except ValueError as e:          # advance_propulsion refused a sub-step: the state is half-advanced
            self.refuse_half_step(e, rotor_cmd, servo_cmd)
        self.finish_step(status, dt_us, rotor_cmd, servo_cmd)

    @property
    def faults_active(self) -> bool:
        """Plant faults that act on the commands in Python (Plant.step): a link's compiled exchange,
        which steps the kernel itself, must then leave the step to Plant.step."""
        return self._faults_active

    def kernel_operands(self, servo_cmd: np.ndarray) -> tuple:
        """(buffer, layout, servo command, wind_ned, home altitude): what this plant's level kernel
        (kernel.PLANT_STEPS) takes besides the rotor commands, dt and the sub-steps, for a compiled
        caller that steps the plant itself and then calls finish_step. servo_cmd is the caller's array
        the kernel reads the servo angles from (a placeholder is used when the airframe has none); the
        arrays are this plant's for its whole life."""
        if servo_cmd.shape != (self.n_servos,):
            raise ValueError(f"expected {self.n_servos} servo commands, got an array of shape {servo_cmd.shape}")
        return (self._buffer, self._layout, servo_cmd if self.n_servos else self._no_servo, self.wind_ned,
                self.home_altitude_m)

    def finish_step(self, status: int, dt_us: int, rotor_cmd, servo_cmd, why: str = "") -> None:
        """After the level's kernel stepped this plant's buffer (Plant.step, or a link's compiled
        exchange): on kernel.STEP_OK the time moves on by dt_us; otherwise (the kernel restored the state)
        the command or the divergence is refused with an error."""
        if status != kernel.STEP_OK:
            if status == kernel.STEP_BAD_COMMAND:
                self._refuse_command(rotor_cmd, servo_cmd)
            raise PlantDiverged(f"state became non-finite at t = {self.time_us} us with rotor commands "
                                f"{self._scratch.command.copy()} and servo commands {servo_cmd}; step refused{why}")
        self.time_us += int(dt_us)

    def refuse_half_step(self, error: ValueError, rotor_cmd, servo_cmd) -> None:
        """The propulsion refused a sub-step (a ValueError from inside the kernel): the state is half
        advanced, so put it back as it was before the step and raise PlantDiverged."""
        kernel.restore(self._buffer, self._layout)
        self.finish_step(kernel.STEP_DIVERGED, 0, rotor_cmd, servo_cmd, f" ({error})")

    def _refuse_command(self, rotor_cmd, servo_cmd):
        shown = rotor_cmd if self._mechanical else np.clip(rotor_cmd, 0.0, 1.0)
        raise ValueError(f"non-finite actuator command: rotors {shown}, servos {servo_cmd}")

    @property
    def thrusts_n(self) -> np.ndarray:
        return self._thrusts.copy()

    def truth(self) -> Truth:
        """The state after the last step, in arrays of its own (the plant never writes to them again):
        views of one new array that one compiled call (fill_truth) writes, instead of a dozen numpy
        operations (10 us, and 45 us on the daemon's critical path with PX4 beside it, where every
        numpy call runs out of cold caches)."""
        n, m = self.n_rotors, self.n_servos
        t = np.empty(T_ROTORS + 2 * n + m)
        fill_truth(self._buffer, self._layout, self.wind_ned, self.home_altitude_m, self.time_us == 0, t)
        rho, alt, on_ground, voltage, current, soc, consumed = t[T_RHO:T_ROTORS].tolist()
        return Truth.from_fields({
            "time_us": self.time_us,
            "position_ned_m": t[POS:POS + 3],
            "velocity_ned_m_s": t[VEL:VEL + 3],
            "quaternion_wxyz": t[QUAT:QUAT + 4],
            "angular_velocity_frd_rad_s": t[RATE:RATE + 3],
            "acceleration_ned_m_s2": t[T_ACCEL:T_ACCEL + 3],
            "specific_force_frd_m_s2": t[T_FORCE:T_FORCE + 3],
            "rotor_speed_rad_s": t[T_ROTORS:T_ROTORS + n],
            "servo_angle_rad": t[T_ROTORS + 2 * n:],
            "air_density_kg_m3": rho,
            "altitude_amsl_m": alt,
            "wind_ned_m_s": t[T_WIND:T_WIND + 3],
            "on_ground": on_ground > 0.0,
            "battery_voltage_v": voltage,
            "battery_current_a": current,
            "battery_soc": soc,
            "battery_consumed_mah": consumed,
            "motor_current_a": t[T_ROTORS + n:T_ROTORS + 2 * n],
        })
