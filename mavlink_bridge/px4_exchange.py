"""One compiled call per PX4 lockstep exchange: PX4's bytes in, the step's frames out (issue 10).

In lockstep PX4 answers every HIL_SENSOR with one HIL_ACTUATOR_CONTROLS and nothing else, and the
daemon's work between the two blocking waits was mostly the interpreter's: decoding, mapping, a
StepRequest, the plant's Python wrapper, the frames. ``Px4Link.exchange`` hands the received bytes to
one compiled function of this module, which, when they are the common case, does all of it:

  1. the bytes are whole, valid HIL_ACTUATOR_CONTROLS frames and nothing else, each answering a
     HIL_SENSOR we sent (time_usec not after the newest one: else ``future_time``), none older than
     the controls already adopted (else ``stale_time``), the last one answering the newest
     HIL_SENSOR; if not, nothing is touched and FALL_BACK is returned, for the link's Python path
     (Px4Link._handle_bytes) to take the same bytes as it always did, counting refusals;
  2. each frame mapped to the plant's commands as ActuatorMap.decode does (px4_wire.map_actuators:
     clipping, disarmed, non-finite values counted as 0), into the link's preallocated arrays;
  3. the plant stepped by its level's kernel (sitl.kernel.PLANT_STEPS) on its own buffer;
  4. the sensors and the frames of the step, px4_wire.frames_from_plant as Px4Link.publish_plant
     calls it.
Python only receives into the link's buffer before it, and sends the frames and updates the counters
after it (Px4Link._exchange_received).

What it reads and writes besides the bytes is one ExchangeRecords, built once per link, whose
fields are records (numba named tuples, stored as plain tuples of their fields):
  ``io``        int64 array of the exchange's scalars (X_* layout below), in and out
  ``wire``      Px4Wire: the link's byte buffers and the projection origin
  ``actuators`` Actuators: the [px4] channel map and the command arrays it writes
  ``plant``     PlantOperands: what the plant's kernel takes besides the commands (Plant.kernel_operands)
  ``sensor_params``, ``sensor_state``: the sensor suite's records (SensorSuite.records; a new suite
                state is set with set_sensor_records)
It is a numba structure (a StructRef) rather than arguments because numba types and unboxes every
argument of a call from Python: the 32 arrays of these records cost 6 us a call (hot caches), the
one structure about 1.5 us.

numba caches no function that takes another compiled function as an argument, so ``_exchange``
takes the level's step kernel as its first argument and a two-line wrapper per level, which names
its kernel, is what the link calls and what the cache keeps: a run compiles only its own level.
PX4 flies the levels whose commands are throttles (first_order, averaged, switching); the
mechanical level takes rotor speeds, which HIL_ACTUATOR_CONTROLS does not carry.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, types
from numba.experimental import structref

from mavlink_bridge.px4_wire import decode_actuator_controls, frames_from_plant, map_actuators
from sitl.kernel import (D_RHO, STEP_OK, step_averaged, step_first_order, step_switching, substep_count,
                         unpack)
from sitl.rigid_body import B_GRAVITY

MODE_ARMED = 128                     # MAV_MODE_FLAG_SAFETY_ARMED
CPU_SAMPLE_EVERY = 8                 # calls: the link reads the thread's CPU clock (a system call) on these

# io: the exchange's scalars (int64); the first X_INPUTS are set before every call, in this order
X_SENT_US = 0          # in: time_usec of the newest HIL_SENSOR sent
X_ANSWERED_US = 1      # in: time_usec of the controls adopted so far; out: of the last frame adopted
X_PLANT_US = 2         # in: the plant's time after the step
X_PX4_US = 3           # in: its PX4 time (HIL_SENSOR time_usec)
X_UTC_OFFSET_US = 4    # in: added to a fix's sim time for HIL_GPS
X_STATE_DUE = 5        # in: 1 when HIL_STATE_QUATERNION is due
X_SEQ = 6              # in: the first frame's sequence number
X_INPUTS = 7
X_DT_US = 7            # in, the link's constants: the step
X_SYSID = 8            # in
X_COMPID = 9           # in
X_FRAMES = 10          # out: HIL_ACTUATOR_CONTROLS frames adopted
X_MODE = 11            # out: the last one's mode
X_NON_FINITE = 12      # out: non-finite controls in them (counted as 0)
X_STATUS = 13          # out: the plant kernel's status (kernel.STEP_*)
X_SENSOR_RESULT = 14   # out: sensor_step's result (HAS_* bits, what SensorSuite.service serves)
X_END = 15             # out: the frames to send are Px4Wire.out[:end]
X_SIZE = 16

# what an exchange returns
FALL_BACK = 0          # not the common case: nothing touched
STEPPED = 1            # stepped and encoded: send out[:io[X_END]]
PLANT_REFUSED = 2      # controls adopted; the kernel refused the step (io[X_STATUS], state restored)
NOT_FINITE = 3         # stepped, but a sensor input or reading is not finite: nothing encoded


class Px4Wire(NamedTuple):
    """The link's byte buffers (px4_wire) and the map projection's origin."""

    rx: np.ndarray            # what PX4 sent, read into by the link's transport
    rx_payload: np.ndarray    # 256 bytes, 8-aligned: the payload being decoded
    controls: np.ndarray      # 16 floats: the controls of the frame being decoded
    out: np.ndarray           # the frames to send
    tx_payload: np.ndarray    # 256 bytes, 8-aligned: the payload being encoded
    origin: np.ndarray        # (lat0 rad, lon0 rad, home altitude m), px4.projection_origin
    sensor_inputs: np.ndarray  # SensorSuite.inputs, scratch


class Actuators(NamedTuple):
    """The airframe's [px4] channels (ActuatorMap) and the commands they are mapped into."""

    motor_channels: np.ndarray   # int64, HIL_ACTUATOR_CONTROLS index of each rotor
    servo_channels: np.ndarray   # int64, of each servo
    servo_min: np.ndarray        # rad
    servo_max: np.ndarray        # rad
    throttle: np.ndarray         # out: per rotor, [0, 1]
    servo: np.ndarray            # out: per servo, rad


class PlantOperands(NamedTuple):
    """What the plant's level kernel takes besides the commands (Plant.kernel_operands)."""

    buffer: np.ndarray        # kernel.pack's buffer: the plant's records
    layout: np.ndarray
    servo_cmd: np.ndarray     # the servo command array the kernel reads (Actuators.servo, or a placeholder)
    wind_ned: np.ndarray
    home_alt: float


@structref.register
class ExchangeRecordsType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class ExchangeRecords(structref.StructRefProxy):
    """What one link's exchange reads and writes (module docstring): ExchangeRecords(io, wire,
    actuators, plant, sensor_params, sensor_state), each record a plain tuple of its fields."""

    def __new__(cls, *fields):
        return _new_records(*fields)         # numba's own constructor would compile in every process


structref.define_proxy(ExchangeRecords, ExchangeRecordsType,
                       ["io", "wire", "actuators", "plant", "sensor_params", "sensor_state"])


@njit(cache=True)
def _new_records(io, wire, actuators, plant, sensor_params, sensor_state):
    return ExchangeRecords(io, wire, actuators, plant, sensor_params, sensor_state)


@njit(cache=True)
def set_sensor_records(records, sensor_params, sensor_state):
    """The sensor suite's records after it rebuilt them (SensorSuite.reset, a grown GPS delay line)."""
    records.sensor_params = sensor_params
    records.sensor_state = sensor_state


@njit(cache=True)
def _answers_newest(rx, n, io, wire):
    """Step 1 of the module docstring: whether rx[:n] holds only whole, valid HIL_ACTUATOR_CONTROLS
    frames that the link would adopt, the last answering the newest HIL_SENSOR."""
    pos = 0
    sent, answered = io[X_SENT_US], io[X_ANSWERED_US]
    while pos < n:
        end, time_usec, mode, flags = decode_actuator_controls(rx, pos, n, wire.rx_payload, wire.controls)
        # time_usec < 0: a uint64 beyond 2^63, after any time we sent
        if end == pos or time_usec < 0 or time_usec > sent or time_usec < answered:
            return False
        answered, pos = time_usec, end
    return pos > 0 and answered >= sent


@njit(cache=True, inline="always")     # as an argument the kernel would be an address: uncacheable
def _exchange(step_kernel, n, records):
    """One exchange of the n bytes received, records.wire.rx[:n] (module docstring), with the plant's
    level kernel step_kernel; returns FALL_BACK, STEPPED, PLANT_REFUSED or NOT_FINITE, the details in
    records.io."""
    io, wire, actuators = records.io, Px4Wire(*records.wire), Actuators(*records.actuators)
    plant = PlantOperands(*records.plant)
    rx = wire.rx
    if not _answers_newest(rx, n, io, wire):
        return FALL_BACK
    pos, frames, bad, time_usec, mode = 0, 0, 0, 0, 0
    while pos < n:
        pos, time_usec, mode, flags = decode_actuator_controls(rx, pos, n, wire.rx_payload, wire.controls)
        bad += map_actuators(wire.controls, (mode & MODE_ARMED) != 0, actuators.motor_channels,
                             actuators.servo_channels, actuators.servo_min, actuators.servo_max, actuators.throttle,
                             actuators.servo)
        frames += 1
    io[X_FRAMES], io[X_ANSWERED_US], io[X_MODE], io[X_NON_FINITE] = frames, time_usec, mode, bad
    dt = io[X_DT_US] * 1e-6
    status = step_kernel(plant.buffer, plant.layout, actuators.throttle, plant.servo_cmd, plant.wind_ned, dt,
                         substep_count(dt), plant.home_alt)
    io[X_STATUS] = status
    if status != STEP_OK:
        return PLANT_REFUSED
    state, out, params, chain, scratch = unpack(plant.buffer, plant.layout)
    r = frames_from_plant(wire.out, wire.tx_payload, io[X_SEQ], io[X_SYSID], io[X_COMPID], io[X_PLANT_US],
                          io[X_PX4_US], io[X_UTC_OFFSET_US], io[X_STATE_DUE] != 0, state.x, out.accel_ned,
                          params.body[B_GRAVITY], plant.home_alt, plant.wind_ned, out.diag[D_RHO], wire.origin,
                          wire.sensor_inputs, records.sensor_params, records.sensor_state)
    if r < 0:
        return NOT_FINITE
    io[X_SENSOR_RESULT], io[X_END] = r >> 16, r & 0xFFFF
    return STEPPED


@njit(cache=True)
def exchange_first_order(n, records):
    return _exchange(step_first_order, n, records)


@njit(cache=True)
def exchange_averaged(n, records):
    return _exchange(step_averaged, n, records)


@njit(cache=True)
def exchange_switching(n, records):
    return _exchange(step_switching, n, records)


# by fidelity (not mechanical: PX4 cannot command rotor speeds)
EXCHANGES = {"first_order": exchange_first_order, "averaged": exchange_averaged, "switching": exchange_switching}
