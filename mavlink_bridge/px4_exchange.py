"""PX4 served in compiled code: from PX4's bytes to the step's frames, and on to the next step (issue 10).

In lockstep PX4 answers every HIL_SENSOR with one HIL_ACTUATOR_CONTROLS and nothing else, and the
daemon's work between the two blocking waits was mostly the interpreter's: waiting with select,
decoding, mapping, a StepRequest, the plant's Python wrapper, the frames, the send. A serving run
(``serve_<level>``, called by ``Px4Link.exchange``) does all of it in one compiled call, step after
step, with the GIL released:

  0. wait for PX4's bytes with libc poll() (at most the lockstep time-out, and POLL_MS) and read
     them into the link's buffer (TCP: recv; UDP: recvfrom, from PX4's address only);
  1. ``_exchange``: the bytes are whole, valid HIL_ACTUATOR_CONTROLS frames and nothing else, each
     answering a HIL_SENSOR we sent (time_usec not after the newest one: else ``future_time``), none
     older than the controls already adopted (else ``stale_time``), the last one answering the newest
     HIL_SENSOR; if not, nothing is touched and the run returns them to the link's Python path
     (Px4Link._handle_bytes), which takes the same bytes as it always did, counting refusals;
  2. each frame mapped to the plant's commands as ActuatorMap.decode does (px4_wire.map_actuators:
     clipping, disarmed, non-finite values counted as 0), into the link's preallocated arrays;
  3. the plant stepped by its level's kernel (sitl.kernel.PLANT_STEPS) on its own buffer;
  4. the sensors and the frames of the step, px4_wire.frames_from_plant as Px4Link.publish_plant
     calls it, sent with libc send/sendto without waiting;
  5. with snapshots kept (io[X_KEEP_SNAPSHOTS] rows, sitl.snapshots), a copy of the plant's buffer
     after the step into the next row of the ring;
  6. the next step's scalars as Px4Link would set them (PX4 time, sequence number, the state
     stream's due time), until max_steps, the sim time until_us (the daemon's monitoring is due, or,
     with snapshots kept, a scenario event), a full ring or io[X_WAKE] set.
Anything else ends the run with a reason (the exit codes below): a time-out, the end of the stream,
a frame sent only in part, a sensor stream that needs a new block of noise, a refused step. The link
counts the run's steps and frames (Px4Link._settle) as its Python path counts them.

What it reads and writes besides the bytes is one ExchangeRecords, built once per link, whose
fields are records (numba named tuples, stored as plain tuples of their fields):
  ``io``        int64 array of the exchange's scalars (X_* layout below), in and out
  ``wire``      Px4Wire: the link's byte buffers and the projection origin
  ``actuators`` Actuators: the [px4] channel map and the command arrays it writes
  ``plant``     PlantOperands: what the plant's kernel takes besides the commands (Plant.kernel_operands)
  ``sensor_params``, ``sensor_state``: the sensor suite's records (SensorSuite.records; a new suite
                state is set with set_sensor_records)
  ``snapshots`` the ring's rows, one flat float64 array (PlantSnapshots.flat); io says how many
                are kept and taken (one flat array of the records' types compiles in 2 s less than
                a tuple with a 2-d array)
It is a numba structure (a StructRef) rather than arguments because numba types and unboxes every
argument of a call from Python: the 32 arrays of these records cost 6 us a call (hot caches), the
one structure about 1.5 us.

numba caches no function that takes another compiled function as an argument, so ``_serve``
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

from mavlink_bridge import libc
from mavlink_bridge.px4_wire import decode_actuator_controls, frames_from_plant, map_actuators
from sitl.kernel import (D_RHO, STEP_OK, step_averaged, step_first_order, step_switching, substep_count,
                         unpack)
from sitl.rigid_body import B_GRAVITY
from sitl.sensors import HAS_FIX, NEEDS_SERVICE

MODE_ARMED = 128                     # MAV_MODE_FLAG_SAFETY_ARMED
CPU_SAMPLE_EVERY = 8                 # calls: the link reads the thread's CPU clock (a system call) on these

# io: the exchange's scalars (int64); the first X_INPUTS are set before every call, in this order
X_SENT_US = 0          # in: time_usec of the newest HIL_SENSOR sent; a serving run: out, of the last one
X_ANSWERED_US = 1      # in: time_usec of the controls adopted so far; out: of the last frame adopted
X_PLANT_US = 2         # in: the plant's time after the step (a serving run: of the next step)
X_PX4_US = 3           # in: its PX4 time (HIL_SENSOR time_usec)
X_UTC_OFFSET_US = 4    # in: added to a fix's sim time for HIL_GPS
X_STATE_DUE = 5        # in: 1 when HIL_STATE_QUATERNION is due
X_SEQ = 6              # in: the first frame's sequence number (a serving run: out, the next one)
X_NEXT_STATE_US = 7    # in: when HIL_STATE_QUATERNION is due next (a serving run: out)
X_INPUTS = 8
X_DT_US = 8            # in, the link's constants: the step
X_SYSID = 9            # in
X_COMPID = 10          # in
X_STATE_INTERVAL_US = 11  # in: HIL_STATE_QUATERNION's interval, 0 for none (set when it changes)
X_FRAMES = 12          # out: HIL_ACTUATOR_CONTROLS frames adopted
X_MODE = 13            # out: the last one's mode
X_NON_FINITE = 14      # out: non-finite controls in them (counted as 0)
X_STATUS = 15          # out: the plant kernel's status (kernel.STEP_*)
X_SENSOR_RESULT = 16   # out: sensor_step's result (HAS_* bits, what SensorSuite.service serves)
X_END = 17             # out: the frames to send are Px4Wire.out[:end]
# what a serving run (serve_<level>) reports, summed over its steps
X_RUN_STEPS = 18       # steps made, stepped, encoded and sent (at least in part, X_SENT_BYTES)
X_RUN_FRAMES = 19      # HIL_ACTUATOR_CONTROLS frames adopted
X_RUN_NON_FINITE = 20  # non-finite controls in them
X_RUN_GPS = 21         # steps that sent a HIL_GPS
X_RUN_STATES = 22      # steps that sent a HIL_STATE_QUATERNION
X_CONTROLS_US = 23     # the HIL_SENSOR time the last frames adopted answered
X_RECEIVED = 24        # bytes in Px4Wire.rx of the last read (RECEIVED_FOR_PYTHON), else 0
X_SENT_BYTES = 25      # of the last step's out[:X_END] (SEND_INCOMPLETE)
X_WAITED_NS = 26       # the last wait's wall time (NOTHING_RECEIVED)
X_BLOCKED_NS = 27      # wall time waiting for PX4, summed
X_COMPUTE_NS = 28      # the thread's CPU time from the bytes to the frames, sampled (CPU_SAMPLE_EVERY) and scaled
X_KEEP_SNAPSHOTS = 29  # in: rows of the snapshot ring to fill, a copy of the plant after each step (0: none)
X_SNAPSHOTS = 30       # out: the rows filled
X_WAKE = 31            # in, set by any thread: end the run after its step (with snapshots kept)
X_SIZE = 32

# what an exchange returns
FALL_BACK = 0          # not the common case: nothing touched
STEPPED = 1            # stepped and encoded: send out[:io[X_END]]
PLANT_REFUSED = 2      # controls adopted; the kernel refused the step (io[X_STATUS], state restored)
NOT_FINITE = 3         # stepped, but a sensor input or reading is not finite: nothing encoded
# why a serving run returned, besides PLANT_REFUSED and NOT_FINITE (the last step's)
SERVED = 4             # max_steps made, or the plant's time reached until_us
RECEIVED_FOR_PYTHON = 5  # rx[:X_RECEIVED] is not the common case: the link's Python path takes it
NOTHING_RECEIVED = 6   # no bytes within the wait (X_WAITED_NS), the end of the stream, an error or a signal
FOREIGN_DATAGRAM = 7   # UDP: a datagram from another address than PX4's (dropped, the link counts it)
SEND_INCOMPLETE = 8    # the last step's frames went out only up to X_SENT_BYTES: the link sends the rest
SERVICE_DUE = 9        # the last step's sensor result needs SensorSuite.service before the next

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
    actuators, plant, sensor_params, sensor_state, snapshots), each record a plain tuple of its fields."""

    def __new__(cls, *fields):
        return _new_records(*fields)         # numba's own constructor would compile in every process


structref.define_proxy(ExchangeRecords, ExchangeRecordsType,
                       ["io", "wire", "actuators", "plant", "sensor_params", "sensor_state", "snapshots"])


@njit(cache=True)
def _new_records(io, wire, actuators, plant, sensor_params, sensor_state, snapshots):
    return ExchangeRecords(io, wire, actuators, plant, sensor_params, sensor_state, snapshots)


@njit(cache=True)
def set_sensor_records(records, sensor_params, sensor_state):
    """The sensor suite's records after it rebuilt them (SensorSuite.reset, a grown GPS delay line)."""
    records.sensor_params = sensor_params
    records.sensor_state = sensor_state


@njit(cache=True)
def _answers_newest(rx, n, io, wire):
    """Step 1 of the module docstring: whether rx[:n] holds only whole, valid HIL_ACTUATOR_CONTROLS
    frames that the link would adopt, the last answering the newest HIL_SENSOR."""
    pos = np.int64(0)               # not 0: a literal start compiles the decoder once more (px4_wire)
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
    pos, frames, bad, time_usec, mode = np.int64(0), 0, 0, 0, 0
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


class Px4Socket(NamedTuple):
    """The link's socket as a serving run uses it (the transport's descriptor and scratch)."""

    fd: int
    udp: bool                 # datagrams to and from PX4's address (else PX4's TCP connection)
    wait_ms: int              # the longest wait in one poll() (the lockstep time-out, at most POLL_MS)
    pollfd: np.ndarray        # int32[2], libc.wait_readable's struct pollfd
    px4_address: np.ndarray   # uint8[SOCKADDR_IN_SIZE], UDP: PX4's (struct sockaddr_in)
    source: np.ndarray        # uint8[SOCKADDR_IN_SIZE], UDP: the sender of a datagram
    source_len: np.ndarray    # uint32[1], socklen_t
    clock: np.ndarray         # int64[2], struct timespec


POLL_MS = 200                # a serving run looks at the link (shutdown, a new connection) this often
SOCKADDR_COMPARED = 8        # family, port, IPv4 address; the rest of a sockaddr_in is padding


@njit(cache=True, inline="always")
def _receive(rx, io, sock):
    """One read of what PX4 sent into rx after waiting for it (at most sock.wait_ms): the byte count,
    or 0 for nothing (io[X_WAITED_NS] the wait), -1 for a UDP datagram from another sender."""
    fd, udp, wait_ms, pollfd, px4_address, source, source_len, clock = sock
    t0 = libc.clock_ns(libc.CLOCK_MONOTONIC, clock)
    readable = libc.wait_readable(pollfd, fd, wait_ms)
    waited = libc.clock_ns(libc.CLOCK_MONOTONIC, clock) - t0
    io[X_BLOCKED_NS] += waited
    io[X_WAITED_NS] = waited
    if not readable:
        return 0
    if not udp:
        n = libc.recv(fd, rx.ctypes.data, rx.size, libc.MSG_DONTWAIT)
        return n if n > 0 else 0         # the end of the stream, an error: the Python path reads it again
    source_len[0] = libc.SOCKADDR_IN_SIZE
    n = libc.recvfrom(fd, rx.ctypes.data, rx.size, libc.MSG_DONTWAIT, source.ctypes.data, source_len.ctypes.data)
    if n <= 0:
        return 0                         # an ICMP error of an earlier datagram, or an empty one
    for i in range(SOCKADDR_COMPARED):
        if source[i] != px4_address[i]:
            return -1
    return n


@njit(cache=True, inline="always")
def _send(out, end, sock):
    """out[:end] to PX4 without waiting: the bytes taken (TCP may take part of them), -1 on an error."""
    fd, udp, wait_ms, pollfd, px4_address, source, source_len, clock = sock
    if udp:
        return libc.sendto(fd, out.ctypes.data, end, libc.MSG_DONTWAIT, px4_address.ctypes.data,
                           libc.SOCKADDR_IN_SIZE)
    return libc.send(fd, out.ctypes.data, end, libc.MSG_DONTWAIT | libc.MSG_NOSIGNAL)


@njit(cache=True, inline="always")
def _serve(step_kernel, max_steps, until_us, records, sock):
    """Serve PX4 from the link's socket: wait for its bytes, _exchange them, send the step's frames,
    and go on with the next step's scalars (what Px4Link._sent and _prepare_exchange would set),
    until max_steps are made or the plant's time reaches until_us (SERVED), or anything the link's
    Python path must see: returns why (the exit codes above), the X_RUN_* counts in records.io. With
    io[X_KEEP_SNAPSHOTS], each step's plant goes into the snapshot ring, and a full ring or its wake
    flag ends the run (SERVED) too."""
    io, wire, clock = records.io, Px4Wire(*records.wire), Px4Socket(*sock).clock
    buffer = PlantOperands(*records.plant).buffer
    ring, rows = records.snapshots, io[X_KEEP_SNAPSHOTS]
    io[X_SNAPSHOTS] = 0
    for k in range(X_RUN_STEPS, X_KEEP_SNAPSHOTS):
        io[k] = 0
    io[X_SENSOR_RESULT] = 0
    while True:
        n = _receive(wire.rx, io, sock)
        if n == 0:
            return NOTHING_RECEIVED
        if n < 0:
            return FOREIGN_DATAGRAM
        sampled = io[X_PX4_US] // io[X_DT_US] % CPU_SAMPLE_EVERY == 0
        t0 = libc.thread_cpu_mark(clock) if sampled else 0
        outcome = _exchange(step_kernel, n, records)
        if sampled:
            io[X_COMPUTE_NS] += (libc.thread_cpu_ns(clock) - t0) * CPU_SAMPLE_EVERY
        if outcome == FALL_BACK:
            io[X_RECEIVED] = n
            return RECEIVED_FOR_PYTHON
        io[X_RUN_FRAMES] += io[X_FRAMES]
        io[X_RUN_NON_FINITE] += io[X_NON_FINITE]
        io[X_CONTROLS_US] = io[X_SENT_US]
        if outcome != STEPPED:
            return outcome
        io[X_RUN_STEPS] += 1
        if rows:
            at = io[X_SNAPSHOTS] * buffer.size
            for i in range(buffer.size):
                ring[at + i] = buffer[i]
            io[X_SNAPSHOTS] += 1
        t, result, state_due = io[X_PX4_US], io[X_SENSOR_RESULT], io[X_STATE_DUE]
        gps = (result & HAS_FIX) != 0
        io[X_RUN_GPS] += gps
        io[X_RUN_STATES] += state_due
        io[X_SEQ] = (io[X_SEQ] + 1 + gps + state_due) & 0xFF
        if state_due:           # on the sim clock's grid of the interval (Px4Link._sent)
            io[X_NEXT_STATE_US] = (t // io[X_STATE_INTERVAL_US] + 1) * io[X_STATE_INTERVAL_US]
        io[X_SENT_US] = t
        end = io[X_END]
        sent = _send(wire.out, end, sock)
        if sent != end:
            io[X_SENT_BYTES] = max(sent, 0)
            return SEND_INCOMPLETE
        if result & NEEDS_SERVICE:
            return SERVICE_DUE
        if io[X_RUN_STEPS] >= max_steps or io[X_PLANT_US] >= until_us or rows and (io[X_SNAPSHOTS] == rows or io[X_WAKE]):
            return SERVED
        io[X_PLANT_US] += io[X_DT_US]
        io[X_PX4_US] = t + io[X_DT_US]
        io[X_STATE_DUE] = io[X_STATE_INTERVAL_US] > 0 and io[X_PX4_US] >= io[X_NEXT_STATE_US]


# nogil: the wait for PX4 lets the daemon's other threads run
@njit(cache=True, nogil=True)
def serve_first_order(max_steps, until_us, records, sock):
    return _serve(step_first_order, max_steps, until_us, records, sock)


@njit(cache=True, nogil=True)
def serve_averaged(max_steps, until_us, records, sock):
    return _serve(step_averaged, max_steps, until_us, records, sock)


@njit(cache=True, nogil=True)
def serve_switching(max_steps, until_us, records, sock):
    return _serve(step_switching, max_steps, until_us, records, sock)


# by fidelity (not mechanical: PX4 cannot command rotor speeds)
SERVES = {"first_order": serve_first_order, "averaged": serve_averaged, "switching": serve_switching}
