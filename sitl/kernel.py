"""The compiled plant step: the one place that sets the update order.

One mechanical step of length dt:
  1. the rotors' aerodynamic load at the current state (M_S = c w^2 per rotor, c from the shaft
     torques at the end of the previous step: update_load_coef);
  2. propulsion (ESC, motor, battery) advanced over dt with its own sub-steps
     (propulsion.advance_<level>): new rotor speeds and their mean acceleration;
  3. rigid body and tilt servos integrated with classical RK4 over dt (in n_sub equal sub-steps),
     the rotor speed taken linear in time over the step;
  4. the mean acceleration over the step (delta-v / dt) is what the accelerometer sees; the rotors'
     thrust and shaft torque, the air density and the feet in contact at the end state are the
     step's outputs (end_state_loads: what a derivative evaluation there would give, without it).
Derivatives (``derivatives``) are kept apart from the integrator (``rk4_step``), so another
integrator can be swapped in.

What a kernel reads and writes comes in named records (numba-compatible named tuples of flat
float64 arrays, built once by plant.py; the index constants of each array are in its module):
  KernelParams             the airframe: body, rotors, servos, gear, propeller table   read only
  propulsion.DriveChain    drive_params, battery_params, table                          read only
  PlantState               x, drive, battery, load_coef: what a step advances           in place
  StepOutputs              prop, accel_ned, thrusts, torques, diag, dcm: what it reports written
  Scratch                  work space, allocated once (no allocation per step)         anything
All of them are views into one flat float64 buffer (``pack``), so that the step's entry takes one
array and its layout (``unpack`` names the records again): numba unboxes every array argument of a
call from Python (about 55 ns each, 26 of them), which cost more than the first_order step itself.
There is one step kernel per fidelity level (PLANT_STEPS[level], same arguments), so that a run
compiles only its own level's propulsion. The mechanics compile with numpy's error model (no
division-by-zero check in the hot path): a non-finite result ends the step with STEP_DIVERGED, checked on
the whole state at its end.

The step's functions (here and in the physics modules it calls) compile with ``_nrt=False``: numba's
reference counting of arrays, an atomic operation through a call on every view and record field
taken, cost more than half of a derivative evaluation (1.0 -> 0.41 us for the tricopter). Without
it a function must neither allocate (numba refuses to compile that) nor return an array (its
caller would release a reference it never got): they write into the arrays they are given
(tests/test_kernel_compile.py checks the return types). Only propulsion._switching, which
allocates its scratch, keeps it. The one-caller wrappers and the small physics helpers
inline at numba's IR level (inline="always"): as separate functions each was its own LLVM module,
optimised again in every caller (a cold compile 22.3 -> 19.1 s of CPU, a derivative 0.41 -> 0.35 us).
The larger functions of the hot path (derivatives and the physics it calls: frame.rotor_wrench,
propeller.thrust_torque, ground.add_contact_wrench, rigid_body.rigid_body_derivatives,
atmosphere.isa; the end-state loads' rotor_thrusts and contact_count; the drive chain's
sector_average and its parts, _averaged_drive and the battery, esc, inverter and bldc_motor
helpers) compile once each and inline at LLVM's level instead (forceinline=True: alwaysinline once
linked into the caller). A call passes every array argument as its 7 or 9 words (data, shape,
strides, ...): rotor_wrench's 20 arrays cost more than its arithmetic, and a fifth of a derivative
evaluation was its caller pushing 216 words (a derivative 0.45 -> 0.27 us; inlining derivatives
too, a first_order step 1.78 -> 1.59 us).
Inlined at numba's level each copy would be typed and compiled again (+4 s of CPU on a cold
first_order plant, against +1 s this way). rk4_step's stages are one loop, so that derivatives
inlines once. numba passes forceinline on to the functions a forceinlined one calls unless they
set it themselves: the fault paths, which need not be inlined, say forceinline=False.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit
from numba.core import cgutils, types
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

from .atmosphere import STANDARD_GRAVITY_M_S2, isa
from .frame import add_body_drag, build_rotor_params, rotor_thrusts, rotor_wrench
from .ground import add_contact_wrench, build_gear_params, contact_count
from .propeller import build_propeller, thrust_torque
from .propulsion import DriveChain, advance_averaged, advance_first_order, advance_mechanical, advance_switching
from .rigid_body import (B_DRAG, B_GRAVITY, B_INERTIA, B_KQ, B_MASS, B_SIZE, POS, QUAT, RATE, RIGID_STATE_SIZE, VEL,
                         rigid_body_derivatives)
from .rotations import dcm_body_to_ned
from .servo import build_servo_params, servo_acceleration

# diag layout: filled by derivatives() and end_state_loads()
D_RHO, D_CONTACTS, D_SIZE = 0, 1, 2
LOAD_PROBE_RAD_S = 50.0
# layout of Scratch.work, the scratch space of derivatives()
MAX_SERVOS = 8
W_VAIR, W_FB, W_FN, W_M, W_AX, W_AXR, W_SERVO = 0, 3, 6, 9, 12, 15, 18
WORK_SIZE = W_SERVO + MAX_SERVOS


class KernelParams(NamedTuple):
    """Everything the compiled kernel needs about one airframe, as flat arrays (a numba record)."""

    body: np.ndarray          # rigid_body.py B_* layout
    rotors: np.ndarray        # [n_rotors, R_SIZE] (frame.py)
    servos: np.ndarray        # [max(n_servos, 1), S_SIZE] (servo.py)
    gear_points: np.ndarray   # contact points, body (ground.py)
    gear_params: np.ndarray   # ground.py G_* layout
    prop_scalars: np.ndarray  # propeller.py P_* layout
    prop_rpm: np.ndarray      # propeller table rows (rpm)
    prop_adv: np.ndarray      # propeller table columns (advance ratio)
    prop_ct: np.ndarray       # C_T table
    prop_cp: np.ndarray       # C_P table

    @classmethod
    def from_airframe(cls, airframe) -> "KernelParams":
        b = airframe.section("body")
        body = np.zeros(B_SIZE)
        body[B_MASS] = airframe.mass_kg
        body[B_INERTIA:B_INERTIA + 3] = np.diag(airframe.inertia_kg_m2)
        body[B_KQ] = b["quaternion_norm_gain_per_s"]
        body[B_DRAG:B_DRAG + 3] = b["drag_coefficient_n_s2_m2"]
        body[B_GRAVITY] = STANDARD_GRAVITY_M_S2
        points, gear = build_gear_params(airframe)
        p = build_propeller(airframe)
        return cls(body, build_rotor_params(airframe), build_servo_params(airframe), points, gear,
                   p.scalars, p.speed_rpm, p.advance_ratio, p.ct, p.cp)


class PlantState(NamedTuple):
    """What a step advances, in place."""

    x: np.ndarray          # rigid body (rigid_body.py layout), then angle and rate of each servo
    drive: np.ndarray      # [n_rotors, DRIVE_STATE_SIZE] (propulsion.py), column W the rotor speed
    battery: np.ndarray    # battery.py layout
    load_coef: np.ndarray  # per rotor, M_S = c w^2 at the current state (updated for the next step)


class StepOutputs(NamedTuple):
    """What a step reports (Plant.truth reads them)."""

    prop: np.ndarray       # propulsion.py's out layout: mean rotor acceleration, battery, ESC currents
    accel_ned: np.ndarray  # mean acceleration over the step (m/s^2)
    thrusts: np.ndarray    # per rotor at the end state (N)
    torques: np.ndarray    # shaft torque per rotor at the end state (N m)
    diag: np.ndarray       # D_RHO air density, D_CONTACTS feet in contact, at the end state
    dcm: np.ndarray        # [3, 3] body -> NED at the end state


class Scratch(NamedTuple):
    """Work space of the step, allocated once; nothing in it survives a call."""

    dcm: np.ndarray        # [3, 3] body -> NED at the state being evaluated
    work: np.ndarray       # WORK_SIZE (W_* layout), for derivatives()
    rk: np.ndarray         # 5 n_state + n_rotors, for rk4_step()
    speed0: np.ndarray     # rotor speeds at the start of the step
    v0: np.ndarray         # velocity at the start of the step
    command: np.ndarray    # the rotor commands the step runs with (throttles clipped to [0, 1])
    saved: np.ndarray      # PlantState and StepOutputs before the step (pack: the buffer's head), for a refusal

    @classmethod
    def for_sizes(cls, n_state: int, n_rotors: int, n_saved: int = 1) -> "Scratch":
        return cls(np.zeros((3, 3)), np.zeros(WORK_SIZE), np.zeros(5 * n_state + n_rotors), np.zeros(n_rotors),
                   np.zeros(3), np.zeros(n_rotors), np.zeros(n_saved))


def empty_outputs(n_rotors: int) -> StepOutputs:
    return StepOutputs(np.zeros(2 * n_rotors + 4), np.zeros(3), np.zeros(n_rotors), np.zeros(n_rotors),
                       np.zeros(D_SIZE), np.zeros((3, 3)))


# The buffer's records in order (pack, unpack): PlantState and StepOutputs first, the part of the
# buffer a step changes, so that saving and restoring it is one copy.
PACKED_RECORDS = (PlantState, StepOutputs, KernelParams, DriveChain, Scratch)
_L_STATE = 0
_L_OUT = _L_STATE + len(PlantState._fields)
_L_PARAMS = _L_OUT + len(StepOutputs._fields)
_L_CHAIN = _L_PARAMS + len(KernelParams._fields)
_L_SCRATCH = _L_CHAIN + len(DriveChain._fields)
_L_SIZE = _L_SCRATCH + len(Scratch._fields)
# what unpack() gives each field: 1 or 2 dimensions (pack checks the arrays against it)
PACKED_NDIM = (1, 2, 1, 1,  1, 1, 1, 1, 1, 2,  1, 2, 2, 2, 1, 1, 1, 1, 2, 2,  2, 1, 2,  2, 1, 1, 1, 1, 1, 1)


def pack(state: PlantState, out: StepOutputs, params: KernelParams, chain: DriveChain, scratch: Scratch):
    """One float64 buffer holding every array of the records, and its layout (per field: offset,
    rows, columns); returns (buffer, layout, the records as views into the buffer). scratch.saved
    must be as long as state and out together."""
    fields = [a for record in (state, out, params, chain, scratch) for a in record]
    assert len(fields) == _L_SIZE == len(PACKED_NDIM)
    layout = np.zeros((_L_SIZE, 3), np.int64)
    offset = 0
    for k, (a, ndim) in enumerate(zip(fields, PACKED_NDIM)):
        a = np.asarray(a, float)
        if a.ndim != ndim:
            raise ValueError(f"kernel.pack: field {k} has {a.ndim} dimensions, expected {ndim}")
        layout[k] = offset, a.shape[0], a.shape[1] if ndim == 2 else 0
        offset += a.size
    head = sum(a.size for a in (*state, *out))
    if scratch.saved.size != head:
        raise ValueError(f"kernel.pack: scratch.saved holds {scratch.saved.size} values, the state and outputs {head}")
    buffer = np.empty(offset)
    views = []
    for (start, rows, cols), a in zip(layout, fields):
        v = buffer[start:start + rows * max(cols, 1)]
        v = v.reshape(rows, cols) if cols else v
        v[...] = a
        views.append(v)
    records, k = [], 0
    for record in PACKED_RECORDS:
        records.append(record(*views[k:k + len(record._fields)]))
        k += len(record._fields)
    return buffer, layout, records


def _view_codegen(ndim):
    def codegen(context, builder, sig, args):
        flat_type = sig.args[0]
        src = make_array(flat_type)(context, builder, args[0])
        view = make_array(sig.return_type)(context, builder)
        itemsize = context.get_constant(types.intp, context.get_abi_sizeof(context.get_data_type(flat_type.dtype)))
        start, *dims = (context.cast(builder, v, t, types.intp) for v, t in zip(args[1:], sig.args[1:]))
        strides = [itemsize] if ndim == 1 else [builder.mul(dims[1], itemsize), itemsize]
        populate_array(view, data=builder.gep(src.data, [start]), shape=cgutils.pack_array(builder, dims),
                       strides=cgutils.pack_array(builder, strides), itemsize=itemsize, meminfo=src.meminfo,
                       parent=src.parent)
        return impl_ret_borrowed(context, builder, sig.return_type, view._getvalue())
    return codegen


@intrinsic
def _vector_view(typingctx, flat, start, n):
    """flat[start:start + n] (pack checked the bounds), typed directly: a helper function per field
    would be inlined thirty times into a step kernel, seconds of a cold compile."""
    return types.Array(flat.dtype, 1, "C")(flat, start, n), _view_codegen(1)


@intrinsic
def _matrix_view(typingctx, flat, start, rows, cols):
    """flat[start:start + rows * cols] as a C-order rows x cols matrix view (what reshape gives,
    without its run-time search for a no-copy layout, a call into numba's helper library)."""
    return types.Array(flat.dtype, 2, "C")(flat, start, rows, cols), _view_codegen(2)


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def unpack(b, lay):
    """The records of a pack()ed buffer: (PlantState, StepOutputs, KernelParams, DriveChain, Scratch)."""
    at, n, m = lay[:, 0], lay[:, 1], lay[:, 2]
    s, o, p, c, w = _L_STATE, _L_OUT, _L_PARAMS, _L_CHAIN, _L_SCRATCH
    return (PlantState(_vector_view(b, at[s], n[s]), _matrix_view(b, at[s + 1], n[s + 1], m[s + 1]),
                       _vector_view(b, at[s + 2], n[s + 2]), _vector_view(b, at[s + 3], n[s + 3])),
            StepOutputs(_vector_view(b, at[o], n[o]), _vector_view(b, at[o + 1], n[o + 1]),
                        _vector_view(b, at[o + 2], n[o + 2]), _vector_view(b, at[o + 3], n[o + 3]),
                        _vector_view(b, at[o + 4], n[o + 4]), _matrix_view(b, at[o + 5], n[o + 5], m[o + 5])),
            KernelParams(_vector_view(b, at[p], n[p]), _matrix_view(b, at[p + 1], n[p + 1], m[p + 1]),
                         _matrix_view(b, at[p + 2], n[p + 2], m[p + 2]),
                         _matrix_view(b, at[p + 3], n[p + 3], m[p + 3]), _vector_view(b, at[p + 4], n[p + 4]),
                         _vector_view(b, at[p + 5], n[p + 5]), _vector_view(b, at[p + 6], n[p + 6]),
                         _vector_view(b, at[p + 7], n[p + 7]), _matrix_view(b, at[p + 8], n[p + 8], m[p + 8]),
                         _matrix_view(b, at[p + 9], n[p + 9], m[p + 9])),
            DriveChain(_matrix_view(b, at[c], n[c], m[c]), _vector_view(b, at[c + 1], n[c + 1]),
                       _matrix_view(b, at[c + 2], n[c + 2], m[c + 2])),
            Scratch(_matrix_view(b, at[w], n[w], m[w]), _vector_view(b, at[w + 1], n[w + 1]),
                    _vector_view(b, at[w + 2], n[w + 2]), _vector_view(b, at[w + 3], n[w + 3]),
                    _vector_view(b, at[w + 4], n[w + 4]), _vector_view(b, at[w + 5], n[w + 5]),
                    _vector_view(b, at[w + 6], n[w + 6])))


@njit(cache=True, _nrt=False, error_model="numpy")
def restore(buffer, layout):
    """Put back the state and outputs saved at the start of the last step (after a refusal)."""
    k = _L_SCRATCH + 6        # Scratch.saved
    saved = buffer[layout[k, 0]:layout[k, 0] + layout[k, 1]]
    for j in range(saved.shape[0]):
        buffer[j] = saved[j]


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _air(x, wind_ned, home_alt, scratch):
    """DCM body -> NED into scratch.dcm, air velocity in body R^T (v - wind) into scratch.work[W_VAIR];
    returns the air density."""
    dcm = scratch.dcm
    dcm_body_to_ned(x[QUAT:QUAT + 4], dcm)
    v_air = scratch.work[W_VAIR:W_VAIR + 3]
    for a in range(3):
        v_air[a] = (dcm[0, a] * (x[VEL] - wind_ned[0]) + dcm[1, a] * (x[VEL + 1] - wind_ned[1])
                    + dcm[2, a] * (x[VEL + 2] - wind_ned[2]))
    return isa(home_alt - x[POS + 2])[2]


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def derivatives(x, rotor_speed, rotor_accel, servo_cmd, wind_ned, home_alt, params, dx, out, scratch):
    """State derivative dx of x = [rigid body (13), servo angle and rate per servo] (params: a
    KernelParams); also each rotor's thrust and shaft torque, and diag, into out (StepOutputs)."""
    rho = _air(x, wind_ned, home_alt, scratch)
    dcm, work = scratch.dcm, scratch.work
    v_air = work[W_VAIR:W_VAIR + 3]
    n_servo = (x.shape[0] - RIGID_STATE_SIZE) // 2
    servo_state = x[RIGID_STATE_SIZE:]
    servo_acc = work[W_SERVO:W_SERVO + MAX_SERVOS]
    for k in range(n_servo):
        servo_acc[k] = servo_acceleration(servo_state[2 * k], servo_state[2 * k + 1], servo_cmd[k], params.servos[k])
        dx[RIGID_STATE_SIZE + 2 * k] = servo_state[2 * k + 1]
        dx[RIGID_STATE_SIZE + 2 * k + 1] = servo_acc[k]
    force_body = work[W_FB:W_FB + 3]
    force_ned = work[W_FN:W_FN + 3]
    moment = work[W_M:W_M + 3]
    force_body[:] = 0.0
    force_ned[:] = 0.0
    moment[:] = 0.0
    omega = x[RATE:RATE + 3]
    rotor_wrench(v_air, omega, rho, rotor_speed, rotor_accel, servo_state, servo_acc, params.rotors, params.servos,
                 params.prop_scalars, params.prop_rpm, params.prop_adv, params.prop_ct, params.prop_cp, force_body,
                 moment, out.thrusts, out.torques, work[W_AX:W_AX + 3], work[W_AXR:W_AXR + 3])
    add_body_drag(v_air, params.body[B_DRAG:B_DRAG + 3], force_body)
    contacts = add_contact_wrench(x[POS:POS + 3], x[VEL:VEL + 3], dcm, omega, params.gear_points, params.gear_params,
                                  force_ned, moment)
    rigid_body_derivatives(x, dcm, force_body, force_ned, moment, params.body, dx)
    out.diag[D_RHO] = rho
    out.diag[D_CONTACTS] = contacts


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def end_state_loads(x, rotor_speed, wind_ned, home_alt, params, out, scratch):
    """The thrusts, shaft torques and diag that derivatives() would give at x, with the same
    arithmetic, without the rest of a derivative evaluation."""
    rho = _air(x, wind_ned, home_alt, scratch)
    dcm, work = scratch.dcm, scratch.work
    v_air = work[W_VAIR:W_VAIR + 3]
    omega = x[RATE:RATE + 3]
    rotor_thrusts(v_air, omega, rho, rotor_speed, x[RIGID_STATE_SIZE:], params.rotors, params.servos,
                  params.prop_scalars, params.prop_rpm, params.prop_adv, params.prop_ct, params.prop_cp, out.thrusts,
                  out.torques, work[W_AX:W_AX + 3], work[W_AXR:W_AXR + 3])
    out.diag[D_RHO] = rho
    out.diag[D_CONTACTS] = contact_count(x[POS:POS + 3], x[VEL:VEL + 3], dcm, omega, params.gear_points,
                                     params.gear_params)


# classical RK4: stage i evaluated at t0 + c_i h, at x + c_i h k_(i-1)
RK4_NODES = (0.0, 0.5, 0.5, 1.0)


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def rk4_step(x, h, t0, speed0, accel, servo_cmd, wind_ned, home_alt, params, out, scratch):
    """Advance x by h with classical RK4; rotor speed = speed0 + accel * t, t from t0 (out: the
    StepOutputs the derivative evaluations write their thrusts, torques and diag to). The four
    stages are one loop, so that derivatives() inlines once."""
    n = x.shape[0]
    rk = scratch.rk
    xs = rk[4 * n:5 * n]
    w = rk[5 * n:5 * n + speed0.shape[0]]
    for stage in range(4):
        c = RK4_NODES[stage]
        for i in range(w.shape[0]):
            w[i] = speed0[i] + accel[i] * (t0 + c * h)
        if stage == 0:
            for j in range(n):
                xs[j] = x[j]
        else:
            k = rk[(stage - 1) * n:stage * n]
            for j in range(n):
                xs[j] = x[j] + c * h * k[j]
        derivatives(xs, w, accel, servo_cmd, wind_ned, home_alt, params, rk[stage * n:(stage + 1) * n], out, scratch)
    k1, k2, k3, k4 = rk[0:n], rk[n:2 * n], rk[2 * n:3 * n], rk[3 * n:4 * n]
    for j in range(n):
        x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@njit(cache=True, _nrt=False, error_model="numpy")
def update_load_coef(rotor_speed, torques, rho, params, load_coef):
    """Aerodynamic load coefficient c (M_S = c w^2) of each rotor for the next step, from the shaft
    torques just evaluated at air density rho; below LOAD_PROBE_RAD_S (where the advance ratio is
    ill-defined) the static coefficient at that speed."""
    for i in range(rotor_speed.shape[0]):
        w = rotor_speed[i]
        if w > LOAD_PROBE_RAD_S:
            load_coef[i] = torques[i] / (w * w)
        else:
            load_coef[i] = thrust_torque(LOAD_PROBE_RAD_S, 0.0, rho, params.prop_scalars, params.prop_rpm,
                                         params.prop_adv, params.prop_ct, params.prop_cp)[1] / LOAD_PROBE_RAD_S ** 2


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _start_speeds(state, scratch):
    for i in range(scratch.speed0.shape[0]):
        scratch.speed0[i] = state.drive[i, 0]


@njit(cache=True, _nrt=False, error_model="numpy")     # not inlined: one compile serves every level
def _mechanics(state, servo_cmd, wind_ned, dt, n_sub, home_alt, params, out, scratch):
    """Items 3 and 4 of the module docstring, once propulsion has advanced (its mean rotor
    accelerations in out.prop). Returns False if the state went non-finite."""
    x = state.x
    rotor_accel = out.prop[:params.rotors.shape[0]]
    v0 = scratch.v0
    for a in range(3):
        v0[a] = x[VEL + a]
    h = dt / n_sub
    for s in range(n_sub):
        rk4_step(x, h, s * h, scratch.speed0, rotor_accel, servo_cmd, wind_ned, home_alt, params, out, scratch)
    for a in range(3):
        out.accel_ned[a] = (x[VEL + a] - v0[a]) / dt
    end_state_loads(x, state.drive[:, 0], wind_ned, home_alt, params, out, scratch)
    update_load_coef(state.drive[:, 0], out.torques, out.diag[D_RHO], params, state.load_coef)   # rho of the end state
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return False
    return True


# status of a step (what Plant.step turns into an error)
STEP_OK, STEP_BAD_COMMAND, STEP_DIVERGED = 0, 1, 2
MAX_RIGID_SUBSTEP_S = 0.004   # RK4 is stable here for the gear, friction and servo time scales


@njit(cache=True, inline="always")
def substep_count(dt_s):
    """The RK4 sub-steps of a step of dt_s: the fewest of at most MAX_RIGID_SUBSTEP_S each (Plant.step
    and the links' compiled exchanges, which step the plant themselves)."""
    return max(1, int(np.ceil(dt_s / MAX_RIGID_SUBSTEP_S - 1e-9)))


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _begin_step(buffer, layout, rotor_cmd, servo_cmd, throttles):
    """The records; the rotor commands into scratch.command (throttles clipped to [0, 1] as np.clip
    does) and the state and outputs saved, or None if a command is non-finite (NaN; an infinite
    throttle clips) before anything is touched."""
    state, out, params, chain, scratch = unpack(buffer, layout)
    ok = True
    for k in range(servo_cmd.shape[0]):
        ok = ok and np.isfinite(servo_cmd[k])
    command = scratch.command
    for r in range(command.shape[0]):
        c = rotor_cmd[r]
        if throttles:
            ok = ok and not np.isnan(c)
            c = 0.0 if c < 0.0 else (1.0 if c > 1.0 else c)
        else:
            ok = ok and np.isfinite(c)
        command[r] = c
    saved = scratch.saved
    for j in range(saved.shape[0]):
        saved[j] = buffer[j]
    return ok, state, out, params, chain, scratch


@njit(cache=True, _nrt=False, error_model="numpy", inline="always")
def _end_step(ok, buffer, layout, out, scratch):
    """STEP_OK with the end state's DCM in out.dcm, or the state and outputs restored."""
    if not ok:
        restore(buffer, layout)
        return STEP_DIVERGED
    for a in range(3):
        for b in range(3):
            out.dcm[a, b] = scratch.dcm[a, b]     # end_state_loads left the end state's there
    return STEP_OK


# One mechanical step (module docstring) per fidelity level, all with the same arguments:
#   buffer, layout (pack: the records), rotor_cmd (throttle per rotor; mechanical: rotor speed
#   rad/s), servo_cmd (rad, one value when there are no servos), wind_ned (m/s), dt (s), n_sub (RK4
#   sub-steps), home_alt (m AMSL of z = 0).
# state.load_coef holds the rotors' load at the current state on entry and is updated for the next
# step. Returns STEP_OK; STEP_BAD_COMMAND for a non-finite command (nothing touched); STEP_DIVERGED
# if the state went non-finite (state and outputs restored). Propulsion raises ValueError if it
# refuses a sub-step: then the caller calls restore(buffer, layout).
@njit(cache=True, _nrt=False, error_model="numpy")
def step_mechanical(buffer, layout, rotor_cmd, servo_cmd, wind_ned, dt, n_sub, home_alt):
    ok, state, out, params, chain, scratch = _begin_step(buffer, layout, rotor_cmd, servo_cmd, False)
    if not ok:
        return STEP_BAD_COMMAND
    advance_mechanical(state.drive, state.battery, scratch.command, state.load_coef, dt, chain.drive_params,
                       chain.battery_params, chain.table, out.prop)
    _start_speeds(state, scratch)       # ideal rotors: the commanded speed over the whole step
    ok = _mechanics(state, servo_cmd, wind_ned, dt, n_sub, home_alt, params, out, scratch)
    return _end_step(ok, buffer, layout, out, scratch)


@njit(cache=True, _nrt=False, error_model="numpy")
def step_first_order(buffer, layout, rotor_cmd, servo_cmd, wind_ned, dt, n_sub, home_alt):
    ok, state, out, params, chain, scratch = _begin_step(buffer, layout, rotor_cmd, servo_cmd, True)
    if not ok:
        return STEP_BAD_COMMAND
    _start_speeds(state, scratch)
    advance_first_order(state.drive, state.battery, scratch.command, state.load_coef, dt, chain.drive_params,
                        chain.battery_params, chain.table, out.prop)
    ok = _mechanics(state, servo_cmd, wind_ned, dt, n_sub, home_alt, params, out, scratch)
    return _end_step(ok, buffer, layout, out, scratch)


@njit(cache=True, _nrt=False, error_model="numpy")
def step_averaged(buffer, layout, rotor_cmd, servo_cmd, wind_ned, dt, n_sub, home_alt):
    ok, state, out, params, chain, scratch = _begin_step(buffer, layout, rotor_cmd, servo_cmd, True)
    if not ok:
        return STEP_BAD_COMMAND
    _start_speeds(state, scratch)
    advance_averaged(state.drive, state.battery, scratch.command, state.load_coef, dt, chain.drive_params,
                     chain.battery_params, chain.table, out.prop)
    ok = _mechanics(state, servo_cmd, wind_ned, dt, n_sub, home_alt, params, out, scratch)
    return _end_step(ok, buffer, layout, out, scratch)


@njit(cache=True, _nrt=False, error_model="numpy")
def step_switching(buffer, layout, rotor_cmd, servo_cmd, wind_ned, dt, n_sub, home_alt):
    ok, state, out, params, chain, scratch = _begin_step(buffer, layout, rotor_cmd, servo_cmd, True)
    if not ok:
        return STEP_BAD_COMMAND
    _start_speeds(state, scratch)
    advance_switching(state.drive, state.battery, scratch.command, state.load_coef, dt, chain.drive_params,
                      chain.battery_params, chain.table, out.prop)
    ok = _mechanics(state, servo_cmd, wind_ned, dt, n_sub, home_alt, params, out, scratch)
    return _end_step(ok, buffer, layout, out, scratch)


PLANT_STEPS = (step_mechanical, step_first_order, step_averaged, step_switching)   # by propulsion.LEVELS
