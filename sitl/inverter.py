"""Six-switch inverter (seed 1 Fig. 6, eqs. 35-37, Table 1) with freewheeling diodes.

Leg voltages are relative to the DC-link midpoint, as eqs. 35-37 give them:
V_a = (S_1 - S_4) V_dd / 2, V_b = (S_3 - S_6) V_dd / 2, V_c = (S_5 - S_2) V_dd / 2.

Commutation (Table 1) by electrical sector k = floor(theta_e / 60 deg): the row for 0 deg holds for
0 <= theta_e < 60 deg, and so on. Checked against the back-EMF of eq. 26-28 with eq. 32: in every
sector the table switches the phase whose f is at +1 to the positive rail and the one at -1 to
the negative rail (sector 0: f_c = +1, f_b = -1, S_5 and S_6), so the table is consistent with the
phase order a, b, c and gives the maximum torque; the third phase is on its back-EMF ramp.

PWM: complementary (synchronous) chopping of the high-side leg, averaged over the PWM period
(the PWM frequency, 24-48 kHz on hobby ESCs, is far above the electrical frequencies resolved
here): the chopped leg sits at (2 d - 1) V_dd / 2 on average, its upper switch carrying the leg
current a fraction d of the time. The low-side leg is on (-V_dd / 2).

The undriven leg has both switches open. While its current flows it is carried by a diode, which
clamps the terminal to a rail: i > 0 (into the motor) through the lower diode, -V_dd / 2; i < 0
through the upper diode, +V_dd / 2 (back into the DC link). When its current has decayed to zero
the leg floats at the star point plus its back-EMF, v = v_n + e, until that would leave the rails,
where the diode starts to conduct again. With the ESC off all six switches are open.

DC-link current: i_dc = sum over legs of (fraction of time the upper device conducts) x i_leg.

Open phase (a fault, issue 6): one winding disconnected (a broken lead or solder joint). Its leg is
held open and carries no current; unlike an undriven leg its terminal is not clamped by the
diodes (the wire is cut between them and the winding), so the two other phases form the only
path: they carry current only when both have a defined voltage (driven, or a diode conducting).
"""
from __future__ import annotations

from numba import njit

# Table 1: phase switched high / low in each 60 deg sector (a = 0, b = 1, c = 2)
HIGH_PHASE = (2, 0, 0, 1, 1, 2)
LOW_PHASE = (1, 1, 2, 2, 0, 0)
# leg modes returned by leg_voltages
ALL_KNOWN, NO_PATH = 3, -1


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def commutation(sector):
    """(high phase, low phase) of Table 1 for sector 0..5."""
    return HIGH_PHASE[sector], LOW_PHASE[sector]


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def leg_voltages(on, high, low, duty, v_dd, i, e, v, up, cut=-1):
    """Leg voltages v (midpoint reference) and upper-device conduction fractions up.

    on: the ESC drives (high, low) with duty; otherwise all switches are open.
    i: phase currents, e: phase back-EMFs, cut: the disconnected phase (-1: none). Returns
    ALL_KNOWN when the three legs have a defined voltage, the index of the one open (floating,
    zero-current) leg, or NO_PATH when no current can flow (ESC off, currents zero, line back-EMF
    below the bus voltage; with a cut phase also: only one other leg has a defined voltage).
    """
    if cut >= 0:
        return _legs_with_cut(on, high, low, duty, v_dd, i, e, v, up, cut)
    half = 0.5 * v_dd
    n_open = 0
    open_leg = -1
    for x in range(3):
        up[x] = 0.0
        if on and x == high:
            v[x] = (2.0 * duty - 1.0) * half
            up[x] = duty
        elif on and x == low:
            v[x] = -half
        elif i[x] > 0.0:
            v[x] = -half
        elif i[x] < 0.0:
            v[x] = half
            up[x] = 1.0
        else:
            n_open += 1
            open_leg = x
    if n_open == 0:
        return ALL_KNOWN
    if n_open == 1:
        p = (open_leg + 1) % 3
        q = (open_leg + 2) % 3
        v_f = 0.5 * (v[p] + v[q] - e[p] - e[q]) + e[open_leg]
        if v_f > half:
            v[open_leg] = half
            up[open_leg] = 1.0
            return ALL_KNOWN
        if v_f < -half:
            v[open_leg] = -half
            return ALL_KNOWN
        v[open_leg] = v_f
        return open_leg
    # all legs open and no current: the diodes rectify only if the line back-EMF exceeds V_dd
    hi = 0
    lo = 0
    for x in range(3):
        if e[x] > e[hi]:
            hi = x
        if e[x] < e[lo]:
            lo = x
    if e[hi] - e[lo] <= v_dd:
        return NO_PATH
    v[hi] = half
    up[hi] = 1.0
    v[lo] = -half
    f = 3 - hi - lo
    v[f] = 0.5 * (v[hi] + v[lo] - e[hi] - e[lo]) + e[f]
    return f


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _leg(on, high, low, duty, half, i, x, v, up):
    """Voltage of a connected leg x if defined (driven, or its diode conducting); False if floating."""
    up[x] = 0.0
    if on and x == high:
        v[x] = (2.0 * duty - 1.0) * half
        up[x] = duty
    elif on and x == low:
        v[x] = -half
    elif i[x] > 0.0:
        v[x] = -half
    elif i[x] < 0.0:
        v[x] = half
        up[x] = 1.0
    else:
        return False
    return True


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def _legs_with_cut(on, high, low, duty, v_dd, i, e, v, up, cut):
    """leg_voltages with phase cut disconnected: the line x-y of the two others is the only path.

    A floating leg (no current, undriven) of the pair gets a defined voltage only where its
    terminal, at the other leg's voltage plus the line back-EMF (no current: no drop), would
    leave the rails: its diode then conducts. Returns cut (the line carries current) or NO_PATH.
    """
    half = 0.5 * v_dd
    x = (cut + 1) % 3
    y = (cut + 2) % 3
    up[cut] = 0.0
    v[cut] = 0.0
    kx = _leg(on, high, low, duty, half, i, x, v, up)
    ky = _leg(on, high, low, duty, half, i, y, v, up)
    if not kx and not ky:
        # both float: the diodes rectify the line back-EMF if it exceeds V_dd
        if abs(e[x] - e[y]) <= v_dd:
            return NO_PATH
        hi, lo = (x, y) if e[x] > e[y] else (y, x)
        v[hi] = half
        up[hi] = 1.0
        v[lo] = -half
        return cut
    if kx and ky:
        return cut
    known, free = (x, y) if kx else (y, x)
    v_f = v[known] - e[known] + e[free]
    if v_f > half:
        v[free] = half
        up[free] = 1.0
        return cut
    if v_f < -half:
        v[free] = -half
        return cut
    return NO_PATH


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def dc_current(up, i):
    """Current drawn from the DC link: sum of upper-device conduction fraction x leg current."""
    return up[0] * i[0] + up[1] * i[1] + up[2] * i[2]
