"""Wind at the vehicle: a mean vector, discrete gusts and Dryden turbulence, in NED, m/s.

The daemon calls :meth:`Wind.step` once per plant step and hands the result to ``plant.set_wind``,
so the wind enters the propellers' inflow and the body drag (the kernel works with the airspeed
v - w).

- Mean wind: ``speed_m_s`` from ``direction_deg`` (where the wind comes *from*, clockwise from
  north, as ArduPilot's SIM_WIND_DIR), plus a vertical component ``down_m_s`` (+ = downward).
- Gusts: the discrete "1 - cosine" gust of MIL-F-8785C §3.7.2.3 (MIL-HDBK-1797 §B.4.5.3.1),
  v = (v_m / 2) (1 - cos(pi x / d_m)) over 0 <= x <= 2 d_m, written in time over its duration T:
  v = (A / 2) (1 - cos(2 pi t / T)), along the mean wind's horizontal direction (north when calm).
  Onsets form a Poisson process: after each gust the next starts an exponentially distributed time
  (mean ``gust_interval_s``) later.
- Turbulence: the Dryden forms of MIL-F-8785C §3.7.2.2 with the low-altitude model of §3.7.2.3
  (MIL-HDBK-1797 §B.4.5.1, h in ft, 10 ft <= h <= 1000 ft):
  sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4,
  L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (MIL-F-8785C lengths; MIL-HDBK-1797 writes the
  same spectra with 2 L_v = L_u and 2 L_w = h), and the one-sided spectra over Omega = omega / V
  Phi_u = sigma_u^2 (2 L_u / pi) / (1 + (L_u Omega)^2),
  Phi_v = sigma_v^2 (L_v / pi) (1 + 3 (L_v Omega)^2) / (1 + (L_v Omega)^2)^2 (Phi_w likewise),
  turned into time by Taylor's frozen field at the relative airspeed V. The shaping filters
  H_u = sigma_u sqrt(2 tau_u / pi) / (1 + tau_u s) and
  H_v = sigma_v sqrt(tau_v / pi) (1 + sqrt(3) tau_v s) / (1 + tau_v s)^2, tau = L / V, are
  discretised exactly for each step (zero-order hold of nothing: exact transition matrix and exact
  noise covariance), so variance and spectrum do not depend on the step length. u is along the
  horizontal relative airflow, v across it, w down (the low-altitude axes of MIL-HDBK-1797).
  Below MIN_AIRSPEED_M_S the frozen-field conversion uses MIN_AIRSPEED_M_S: a hovering vehicle in
  calm mean air still sees (slow) turbulence instead of a frozen field that never changes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FT = 0.3048
MIN_HEIGHT_M = 10.0 * FT            # the low-altitude model's floor (L_w = h -> 0 below)
MAX_HEIGHT_M = 1000.0 * FT          # and its ceiling
MIN_AIRSPEED_M_S = 1.0
SQRT3 = math.sqrt(3.0)


@dataclass
class WindSettings:
    """What the SIM_WIND_* / SIM_GUST_* / SIM_TURB_* parameters set (see sitl/sim_params.py)."""

    speed_m_s: float = 0.0
    direction_deg: float = 0.0          # where the wind comes from, clockwise from north
    down_m_s: float = 0.0
    gust_amplitude_m_s: float = 0.0     # peak of each 1 - cosine gust (0: no gusts)
    gust_duration_s: float = 2.0
    gust_interval_s: float = 10.0       # mean time between gusts
    turbulence_w20_m_s: float = 0.0     # wind speed at 20 ft that sets the intensity (0: none)
    turbulence_scale: float = 1.0       # multiplies the MIL-F-8785C scale lengths


def mean_wind_ned(s: WindSettings) -> np.ndarray:
    """The mean wind vector: blowing *from* direction_deg, so towards direction_deg + 180."""
    d = math.radians(s.direction_deg)
    return np.array([-s.speed_m_s * math.cos(d), -s.speed_m_s * math.sin(d), s.down_m_s])


def low_altitude_turbulence(height_m: float, w20_m_s: float, scale: float = 1.0):
    """(sigma_u, sigma_v, sigma_w) in m/s and (L_u, L_v, L_w) in m, MIL-F-8785C low altitude."""
    h_ft = min(max(height_m, MIN_HEIGHT_M), MAX_HEIGHT_M) / FT
    base = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20_m_s
    sigma_uv = sigma_w / base ** 0.4
    l_uv = h_ft / base ** 1.2 * FT * scale
    l_w = h_ft * FT * scale
    return (sigma_uv, sigma_uv, sigma_w), (l_uv, l_uv, l_w)


def dryden_psd(omega_rad_s, sigma: float, length_m: float, airspeed_m_s: float, longitudinal: bool):
    """One-sided temporal Dryden spectrum (m/s)^2 per rad/s; integrates to sigma^2 over [0, inf)."""
    tau = length_m / airspeed_m_s
    x = (tau * np.asarray(omega_rad_s, float)) ** 2
    if longitudinal:
        return sigma ** 2 * 2.0 * tau / math.pi / (1.0 + x)
    return sigma ** 2 * tau / math.pi * (1.0 + 3.0 * x) / (1.0 + x) ** 2


class DrydenTurbulence:
    """Unit-variance shaping-filter states of u (first order) and v, w (second order)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.u = 0.0
        self.v = [0.0, 0.0]
        self.w = [0.0, 0.0]

    def start_stationary(self) -> None:
        """Draw the states from their stationary distribution (no start-up transient)."""
        self.u = float(self.rng.standard_normal())
        chol = np.linalg.cholesky(np.array([[0.5, 0.25], [0.25, 0.25]]))
        self.v = (chol @ self.rng.standard_normal(2)).tolist()
        self.w = (chol @ self.rng.standard_normal(2)).tolist()

    @staticmethod
    def _second_order(x: list, r: float, n0: float, n1: float) -> None:
        """Exact step of x1' = (n - x1)/tau, x2' = (x1 - x2)/tau over r = dt/tau, in place; the
        noise covariance is that of unit output variance (module docstring)."""
        e, e2 = math.exp(-r), math.exp(-2.0 * r)
        q11 = 0.5 * (1.0 - e2)
        q12 = 0.25 - e2 * (0.5 * r + 0.25)
        q22 = 0.25 - e2 * (0.5 * r * r + 0.5 * r + 0.25)
        l11 = math.sqrt(max(q11, 0.0))
        l21 = q12 / l11 if l11 > 0 else 0.0
        l22 = math.sqrt(max(q22 - l21 * l21, 0.0))
        x[0], x[1] = e * x[0] + l11 * n0, e * (r * x[0] + x[1]) + l21 * n0 + l22 * n1

    def step(self, dt_s: float, airspeed_m_s: float, lengths_m) -> tuple[float, float, float]:
        """Advance by dt_s; returns the unit-variance (u, v, w) filter outputs."""
        v_air = max(airspeed_m_s, MIN_AIRSPEED_M_S)
        n = self.rng.standard_normal(5).tolist()
        phi = math.exp(-dt_s * v_air / lengths_m[0])
        self.u = phi * self.u + math.sqrt(1.0 - phi * phi) * n[0]
        self._second_order(self.v, dt_s * v_air / lengths_m[1], n[1], n[2])
        self._second_order(self.w, dt_s * v_air / lengths_m[2], n[3], n[4])
        return (self.u, SQRT3 * self.v[0] + (1.0 - SQRT3) * self.v[1],
                SQRT3 * self.w[0] + (1.0 - SQRT3) * self.w[1])


class Wind:
    """Mean wind + gusts + turbulence; ``step`` once per plant step, seeded and reproducible."""

    def __init__(self, settings: WindSettings | None = None, seed: int = 0):
        self.settings = settings or WindSettings()
        self.seed = int(seed)
        self.reset()

    def reset(self) -> None:
        gust_seq, turb_seq = np.random.SeedSequence(self.seed).spawn(2)
        self._gust_rng = np.random.default_rng(gust_seq)
        self.turbulence = DrydenTurbulence(np.random.default_rng(turb_seq))
        self.turbulence.start_stationary()
        self._gust_start_s: float | None = None

    def reseed(self, seed: int) -> None:
        self.seed = int(seed)
        self.reset()

    def gust(self, time_s: float) -> float:
        """Magnitude of the discrete gust at time_s (m/s, along the mean wind)."""
        s = self.settings
        if s.gust_amplitude_m_s <= 0.0:
            self._gust_start_s = None
            return 0.0
        if self._gust_start_s is None:
            self._gust_start_s = time_s + self._gust_rng.exponential(s.gust_interval_s)
        while time_s > self._gust_start_s + s.gust_duration_s:
            self._gust_start_s += s.gust_duration_s + self._gust_rng.exponential(s.gust_interval_s)
        t = time_s - self._gust_start_s
        if t < 0.0:
            return 0.0
        return 0.5 * s.gust_amplitude_m_s * (1.0 - math.cos(2.0 * math.pi * t / s.gust_duration_s))

    def step(self, time_us: int, dt_s: float, height_m: float, vehicle_velocity_ned_m_s) -> np.ndarray:
        """The wind (NED, m/s) for the next step, at sim time time_us, height_m above ground."""
        s = self.settings
        wn, we, wd = mean_wind_ned(s)
        heading = math.atan2(we, wn) if s.speed_m_s > 0.0 else 0.0      # where the mean wind blows to
        gust = self.gust(time_us * 1e-6)
        wn, we = float(wn) + gust * math.cos(heading), float(we) + gust * math.sin(heading)
        if s.turbulence_w20_m_s > 0.0:
            vn, ve, vd = (float(c) for c in vehicle_velocity_ned_m_s)
            rn, re, rd = wn - vn, we - ve, wd - vd                  # air past the vehicle
            axis = math.atan2(re, rn) if math.hypot(rn, re) > 0.1 else heading
            sigmas, lengths = low_altitude_turbulence(height_m, s.turbulence_w20_m_s, s.turbulence_scale)
            u, v, w = self.turbulence.step(dt_s, math.sqrt(rn * rn + re * re + rd * rd), lengths)
            c, sn = math.cos(axis), math.sin(axis)
            wn += sigmas[0] * u * c - sigmas[1] * v * sn
            we += sigmas[0] * u * sn + sigmas[1] * v * c
            wd += sigmas[2] * w
        return np.array([wn, we, wd])
