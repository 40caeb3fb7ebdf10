"""BLDC motor (seed 1, section 2.1, eqs. 22-33): star-connected windings, trapezoidal back-EMF.

Parameters are given as the seed defines them: R and L phase-to-phase (R = R_a + R_b, what an
ohmmeter reads between two motor leads), k_e per phase (eq. 26), P poles.

Corrections to the printed equations (derivation in docs/electrical.md):
- eq. 22-24 write V_ab = R (i_a - i_b) + L d(i_a - i_b)/dt + E_a - E_b with R, L phase-to-phase;
  Kirchhoff on the star gives V_ab = R_a i_a - R_b i_b + ... = (R/2)(i_a - i_b) + (L/2) d/dt(...).
  The printed form is right only with R, L per phase; here per-phase R_ph = R/2, L_ph = L/2.
- eq. 33 (with i_c = -i_a - i_b): its 2/(3L), 1/(3L), -1/(3L), 1/(3L) entries are right for the
  per-phase L (so 4/(3L), 2/(3L) ... with L phase-to-phase); the state vector multiplying the
  first matrix is printed with derivatives (i_a dot, b dot) where it must be (i_a, i_b), and the
  load term -M_S / (I_s + I_P) is printed twice but enters once.
  The form used here is the equivalent per-phase one, di_x/dt = (v_x - v_n - e_x - R_ph i_x)/L_ph,
  v_n = (sum v - sum e) / 3 (the star point), which is (33) when all three legs are driven and
  also holds when one leg is open (inverter.py).
- eq. 32 as printed is continuous and 2 pi-periodic (f(0) = f(2 pi) = -1, ramps of 60 deg, flat
  tops of 120 deg); it is used as printed.
- eq. 29 with k_i = k_e (SI): the power the back-EMFs absorb, sum e_x i_x = k_e w sum f_x i_x,
  equals M_e w only then; the data (no torque column) cannot separate them anyway.
"""
from __future__ import annotations

import math

from numba import njit

THIRD_PI = math.pi / 3.0
TWO_PI = 2.0 * math.pi


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def trapezoid(theta_e):
    """f(theta_e) of seed 1 eq. 32, for any angle (reduced to [0, 2 pi)).

    The callers' angles are within one turn of [0, 2 pi): there one addition or subtraction of
    2 pi gives the very double t % 2 pi gives (in [2 pi, 4 pi), t - 2 pi is exact by Sterbenz's
    lemma, as fmod is; in (-2 pi, 0), Python's % is fmod(t, 2 pi) = t, plus 2 pi), without the
    call to fmod (a tenth of the switching level's time)."""
    t = theta_e
    if t >= TWO_PI:
        t = t - TWO_PI if t < 2.0 * TWO_PI else t % TWO_PI
    elif t < 0.0:
        t = t + TWO_PI if t > -TWO_PI else t % TWO_PI
    if t < THIRD_PI:
        return 6.0 / math.pi * t - 1.0
    if t < math.pi:
        return 1.0
    if t < 4.0 * THIRD_PI:
        return -6.0 / math.pi * t + 7.0
    return -1.0


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def back_emf_shapes(theta_e, f):
    """f_a, f_b, f_c: eq. 26-28 (b lags a by 120 deg, c leads it by 120 deg)."""
    f[0] = trapezoid(theta_e)
    f[1] = trapezoid(theta_e - 2.0 * THIRD_PI + TWO_PI)
    f[2] = trapezoid(theta_e + 2.0 * THIRD_PI)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def torque(k_e, f, i):
    """Electromagnetic torque M_e = k_i (f_a i_a + f_b i_b + f_c i_c), eq. 29, k_i = k_e."""
    return k_e * (f[0] * i[0] + f[1] * i[1] + f[2] * i[2])


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def exponential_current(i0, u, r, a):
    """Current after a sub-step of a winding r i + l di/dt = u with u held: exact, a = exp(-h r/l)."""
    i_inf = u / r
    return i_inf + (i0 - i_inf) * a


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def square_integral(i0, u, r, a, tau, h):
    """Integral of i^2 over the sub-step for the exact exponential solution (for copper loss)."""
    i_inf = u / r
    d = i0 - i_inf
    return i_inf * i_inf * h + 2.0 * i_inf * d * tau * (1.0 - a) + d * d * 0.5 * tau * (1.0 - a * a)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def mean_current(i0, u, r, a, tau, h):
    """Mean of i over the sub-step for the exact exponential solution."""
    i_inf = u / r
    return i_inf + (i0 - i_inf) * tau * (1.0 - a) / h


def ripple_coefficient(ripple_resistance_ohm: float, inductance_h: float, pwm_frequency_hz: float) -> float:
    """c of pwm_ripple_loss: R_r / (12 (L f_pwm)^2), with R_r and L phase to phase (see there)."""
    return ripple_resistance_ohm / (12.0 * (inductance_h * pwm_frequency_hz) ** 2)


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def pwm_ripple_loss(duty, v_dd, coef):
    """Loss of the PWM ripple current in the windings, drawn from the bus (no mean torque), W.

    Chopping at f_pwm, the conducting line (L phase to phase) sees V - e during the on-time and
    -e in the off-time, so its current ripples by di_pp = V d (1 - d) / (L f_pwm) about the mean
    the averaged model follows (triangular: rms di_pp / sqrt(12)). Its loss R_r di_rms^2 =
    coef (V d (1 - d))^2, coef = ripple_coefficient(R_r, L, f_pwm); R_r is the effective
    resistance at the PWM frequency (copper with skin and proximity effect, and the eddy-current
    and hysteresis losses of the ripple flux in laminations and magnets referred to the winding),
    well above the DC value, and fitted (`sitl calibrate`, calibrate.py). Not in seed 1.
    """
    ripple = v_dd * duty * (1.0 - duty)
    return coef * ripple * ripple


@njit(cache=True, _nrt=False, error_model="numpy", forceinline=True)
def shaft_speed_step(w, m_e, load_coef, damping, friction, inertia, h):
    """Eq. 25 with M_L = I_P dw/dt + M_S: (I_s + I_P) dw/dt = M_e - B w - M_f - M_S, M_S = c w^2.

    Explicit over a sub-step (the electrical sub-step is far below the mechanical time constant).
    Coulomb friction M_f acts as stiction at rest; the rotor does not reverse (no 3D mode).
    Returns (new speed, resisting torque B w + M_f applied, aerodynamic torque applied).
    """
    if w <= 0.0 and m_e <= friction:
        return 0.0, 0.0, 0.0
    m_fric = damping * w + friction
    m_aero = load_coef * w * w
    w1 = w + h * (m_e - m_fric - m_aero) / inertia
    if w1 < 0.0:
        w1 = 0.0
    return w1, m_fric, m_aero
