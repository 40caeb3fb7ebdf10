"""Wind: mean vector, 1-cosine gusts and Dryden turbulence (MIL-F-8785C low altitude) with the
variance, spectrum and correlation the standard gives."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, signal

from sitl.wind import FT, DrydenTurbulence, Wind, WindSettings, dryden_psd, low_altitude_turbulence, mean_wind_ned


def test_mean_wind_comes_from_its_direction():
    assert mean_wind_ned(WindSettings(speed_m_s=5.0, direction_deg=0.0)) == pytest.approx([-5.0, 0.0, 0.0])
    assert mean_wind_ned(WindSettings(speed_m_s=5.0, direction_deg=90.0)) == pytest.approx([0.0, -5.0, 0.0], abs=1e-12)
    w = Wind(WindSettings(speed_m_s=3.0, direction_deg=270.0, down_m_s=0.5))
    assert w.step(0, 0.004, 10.0, np.zeros(3)) == pytest.approx([0.0, 3.0, 0.5], abs=1e-12)


def test_low_altitude_model_matches_the_standard_at_its_limits():
    # at 1000 ft the low-altitude model meets the medium-altitude one: sigma_u = sigma_v = sigma_w, L = 1000 ft
    (su, sv, sw), (lu, lv, lw) = low_altitude_turbulence(1000 * FT, 15.0)
    assert sw == pytest.approx(1.5)
    assert su == pytest.approx(sw, rel=1e-9) and sv == pytest.approx(sw, rel=1e-9)
    assert lu == pytest.approx(1000 * FT) and lw == pytest.approx(1000 * FT)
    # at 20 ft: sigma_u / sigma_w = 1 / (0.177 + 0.000823 * 20)^0.4, L_u = 20 / (...)^1.2 ft
    (su, _, sw), (lu, _, lw) = low_altitude_turbulence(20 * FT, 15.0)
    base = 0.177 + 0.000823 * 20
    assert su / sw == pytest.approx(base ** -0.4)
    assert lu == pytest.approx(20 / base ** 1.2 * FT) and lw == pytest.approx(20 * FT)
    # below 10 ft the model is held at 10 ft (L_w = h would vanish)
    assert low_altitude_turbulence(0.0, 15.0)[1] == low_altitude_turbulence(10 * FT, 15.0)[1]


@pytest.mark.parametrize("longitudinal", [True, False])
def test_dryden_spectra_integrate_to_the_variance(longitudinal):
    total, _ = integrate.quad(lambda w: dryden_psd(w, 2.0, 150.0, 10.0, longitudinal), 0, np.inf, limit=400)
    assert total == pytest.approx(4.0, rel=1e-6)


def test_second_order_step_keeps_the_stationary_covariance():
    """Exact discretisation: from the stationary covariance, one step (any length) stays there."""
    p_inf = np.array([[0.5, 0.25], [0.25, 0.25]])
    for r in (1e-3, 0.1, 1.0, 5.0):
        e = math.exp(-r)
        phi = e * np.array([[1.0, 0.0], [r, 1.0]])
        rng_cov = np.zeros((2, 2))
        for basis in (np.eye(2)[0], np.eye(2)[1]):      # Q from the step's own noise gains
            x = [0.0, 0.0]
            DrydenTurbulence._second_order(x, r, basis[0], basis[1])
            rng_cov += np.outer(x, x)
        assert phi @ p_inf @ phi.T + rng_cov == pytest.approx(p_inf, abs=1e-12)
        out = np.array([math.sqrt(3), 1 - math.sqrt(3)])
        assert out @ p_inf @ out == pytest.approx(1.0)


def _turbulence_series(n, dt, settings, height_m, seed=7):
    wind = Wind(settings, seed=seed)
    out = np.empty((n, 3))
    for k in range(n):
        out[k] = wind.step(round(k * dt * 1e6), dt, height_m, np.zeros(3))
    return out


def test_dryden_turbulence_has_the_standard_variance_spectrum_and_correlation():
    # mean wind 10 m/s from north (so u is along -north), moderate turbulence, scale lengths x0.2
    s = WindSettings(speed_m_s=10.0, direction_deg=0.0, turbulence_w20_m_s=15.0, turbulence_scale=0.2)
    dt, n, h = 0.05, 100_000, 30.0
    x = _turbulence_series(n, dt, s, h)
    u = -(x[:, 0] + 10.0)           # along the airflow (southward)
    v = -x[:, 1]                    # across it (to the right of the airflow: west)
    w = x[:, 2]
    (su, sv, sw), (lu, lv, lw) = low_altitude_turbulence(h, 15.0, 0.2)
    # variances: tolerance ~3 standard errors of a correlated sample (sqrt(2 tau / T))
    assert np.std(u) == pytest.approx(su, rel=0.12)
    assert np.std(v) == pytest.approx(sv, rel=0.08)
    assert np.std(w) == pytest.approx(sw, rel=0.06)
    assert abs(np.mean(u)) < 0.25 * su
    # u: exponential autocorrelation exp(-V t / L_u) (Dryden longitudinal)
    lag = round(lu / 10.0 / dt)
    r = np.mean((u[:-lag] - u.mean()) * (u[lag:] - u.mean())) / np.var(u)
    assert r == pytest.approx(math.exp(-1.0), abs=0.08)
    # w: Welch spectrum against the Dryden form, in bands below a tenth of Nyquist
    f, p = signal.welch(w, fs=1.0 / dt, nperseg=2048)
    model = 2 * math.pi * dryden_psd(2 * math.pi * f, sw, lw, 10.0, longitudinal=False)
    for lo, hi in ((0.02, 0.1), (0.1, 0.3), (0.3, 1.0)):
        band = (f >= lo) & (f < hi)
        assert np.mean(p[band]) == pytest.approx(np.mean(model[band]), rel=0.2), (lo, hi)
    # v has the same lateral form with its own scale length
    f, p = signal.welch(v, fs=1.0 / dt, nperseg=2048)
    model = 2 * math.pi * dryden_psd(2 * math.pi * f, sv, lv, 10.0, longitudinal=False)
    for lo, hi in ((0.01, 0.05), (0.05, 0.2), (0.2, 1.0)):
        band = (f >= lo) & (f < hi)
        assert np.mean(p[band]) == pytest.approx(np.mean(model[band]), rel=0.25), (lo, hi)


def test_turbulence_is_reproducible_and_depends_on_the_seed():
    s = WindSettings(turbulence_w20_m_s=10.0)
    a = _turbulence_series(200, 0.004, s, 5.0, seed=3)
    b = _turbulence_series(200, 0.004, s, 5.0, seed=3)
    c = _turbulence_series(200, 0.004, s, 5.0, seed=4)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_gusts_are_one_minus_cosine_with_poisson_onsets():
    s = WindSettings(gust_amplitude_m_s=4.0, gust_duration_s=2.0, gust_interval_s=10.0)
    dt, n = 0.01, 200_000
    north = _turbulence_series(n, dt, s, 10.0)[:, 0]        # calm mean: gusts along north
    assert north.max() == pytest.approx(4.0, rel=1e-3)
    assert north.min() == pytest.approx(0.0, abs=1e-12)
    active = north > 1e-9
    starts = np.flatnonzero(active[1:] & ~active[:-1]) + 1
    ends = np.flatnonzero(~active[1:] & active[:-1]) + 1
    durations = (ends[: len(starts)] - starts[: len(ends)]) * dt
    assert np.all(np.abs(durations - 2.0) < 0.03)
    gaps = (starts[1:] - ends[: len(starts) - 1]) * dt
    assert np.mean(gaps) == pytest.approx(10.0, rel=0.25)
    # mid-gust the profile is (A/2)(1 - cos(2 pi t / T))
    k = starts[3]
    t = np.arange(0, 200) * dt
    assert north[k:k + 200] == pytest.approx(2.0 * (1 - np.cos(2 * np.pi * (t + dt * 0.5) / 2.0)), abs=0.07)
