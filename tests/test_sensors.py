"""Sensor models against analytic results: noise statistics, Gauss-Markov bias, WMM, ISA, GPS delay, projection."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sitl.atmosphere import isa
from sitl.sensors import (EARTH_RADIUS_M, _GaussMarkov3, Home, MapProjection, NoiseModel, SensorConfig, SensorSuite,
                          wmm_field_ned_gauss)
from sitl.types import Truth

YEAR = 2026.9


def truth_at(t_us: int, position=(0.0, 0.0, -10.0), velocity=(0.0, 0.0, 0.0), yaw_rad=0.0,
             specific_force=(0.0, 0.0, -9.80665), rates=(0.0, 0.0, 0.0), home_alt=488.0) -> Truth:
    q = np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])
    p = np.array(position, float)
    return Truth(time_us=t_us, position_ned_m=p, velocity_ned_m_s=np.array(velocity, float), quaternion_wxyz=q,
                 angular_velocity_frd_rad_s=np.array(rates, float), acceleration_ned_m_s2=np.zeros(3),
                 specific_force_frd_m_s2=np.array(specific_force, float), rotor_speed_rad_s=np.zeros(4),
                 servo_angle_rad=np.zeros(0), air_density_kg_m3=1.17, altitude_amsl_m=home_alt - p[2],
                 wind_ned_m_s=np.zeros(3), on_ground=False, battery_voltage_v=16.0, battery_current_a=0.0,
                 battery_soc=1.0, battery_consumed_mah=0.0, motor_current_a=np.zeros(4))


def suite(**changes) -> SensorSuite:
    return SensorSuite(Home(), dataclasses.replace(SensorConfig(magnetic_year=YEAR), **changes))


def run(s: SensorSuite, n: int, **truth_kw):
    return [s.sample(truth_at(4000 * (k + 1), **truth_kw)) for k in range(n)]


def test_projection_round_trip_and_scale():
    p = MapProjection(47.397742, 8.545594)
    lat, lon = p.reproject(1000.0, -2000.0)
    assert p.project(lat, lon) == pytest.approx((1000.0, -2000.0), abs=1e-6)
    lat1, lon1 = p.reproject(1.0, 0.0)
    assert math.radians(lat1 - 47.397742) * EARTH_RADIUS_M == pytest.approx(1.0, rel=1e-9)
    lat2, lon2 = p.reproject(0.0, 1.0)
    assert math.radians(lon2 - 8.545594) * EARTH_RADIUS_M * math.cos(math.radians(47.397742)) == \
        pytest.approx(1.0, rel=1e-6)
    assert p.reproject(0.0, 0.0) == pytest.approx((47.397742, 8.545594), abs=1e-12)


def test_home_from_environment_and_bad_values():
    assert Home.from_env({}) == Home(47.397742, 8.545594, 488.0)
    h = Home.from_env({"PX4_HOME_LAT": "-35.363261", "PX4_HOME_LON": "149.16523", "PX4_HOME_ALT": "584"})
    assert (h.lat_deg, h.lon_deg, h.alt_m) == (-35.363261, 149.16523, 584.0)
    with pytest.raises(ValueError, match="PX4_HOME_LAT"):
        Home.from_env({"PX4_HOME_LAT": "north"})
    with pytest.raises(ValueError, match="latitude"):
        Home.from_env({"PX4_HOME_LAT": "95"})


def test_wmm_field_at_zurich_matches_what_px4_accepted():
    b = wmm_field_ned_gauss(Home(), YEAR)
    # px4-sitl-notes.md section 3: NED (0.2149, 0.0113, 0.4274) G worked at this place
    assert b == pytest.approx([0.2149, 0.0113, 0.4274], abs=0.01)
    inclination = math.degrees(math.atan2(b[2], math.hypot(b[0], b[1])))
    assert 62.0 < inclination < 65.0


def test_accel_and_gyro_white_noise_follow_the_noise_density():
    s = suite(accel=NoiseModel(6.37e-3, 0.0, 300.0), gyro=NoiseModel(8.727e-4, 0.0, 1000.0))
    out = run(s, 20000, rates=(0.1, -0.2, 0.3))
    acc = np.array([o.accel_frd_m_s2 for o in out])
    gyr = np.array([o.gyro_frd_rad_s for o in out])
    assert acc.mean(axis=0) == pytest.approx([0, 0, -9.80665], abs=0.005)
    assert acc.std(axis=0) == pytest.approx(np.full(3, 6.37e-3 / math.sqrt(0.004)), rel=0.04)
    assert gyr.mean(axis=0) == pytest.approx([0.1, -0.2, 0.3], abs=0.001)
    assert gyr.std(axis=0) == pytest.approx(np.full(3, 8.727e-4 / math.sqrt(0.004)), rel=0.04)


def test_gauss_markov_bias_reaches_its_stationary_variance():
    rw, tau = 0.02, 0.5
    process = _GaussMarkov3(NoiseModel(0.0, rw, tau), np.random.default_rng(1))    # the bias alone
    gyr = np.array([process.sample(0.004) for _ in range(50000)])
    # stationary variance of the first-order Gauss-Markov process: RW^2 tau / 2
    assert gyr.var(axis=0) == pytest.approx(np.full(3, rw * rw * tau / 2), rel=0.15)
    # and it is correlated over tau: lag-one correlation exp(-dt / tau)
    x = gyr[:, 0] - gyr[:, 0].mean()
    assert np.dot(x[1:], x[:-1]) / np.dot(x, x) == pytest.approx(math.exp(-0.004 / tau), abs=0.003)


def test_same_seed_same_noise_other_seed_other_noise_and_reset_replays():
    a = [o.accel_frd_m_s2 for o in run(suite(seed=7), 50)]
    b_suite = suite(seed=7)
    b = [o.accel_frd_m_s2 for o in run(b_suite, 50)]
    c = [o.accel_frd_m_s2 for o in run(suite(seed=8), 50)]
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    b_suite.reset()
    assert np.array_equal(a, [o.accel_frd_m_s2 for o in run(b_suite, 50)])


def test_imu_saturates_at_px4_fifo_range():
    out = run(suite(), 3, specific_force=(0.0, 0.0, -300.0), rates=(0.0, 0.0, 50.0))
    assert out[0].accel_frd_m_s2[2] == pytest.approx(-16 * 9.80665)
    assert out[0].gyro_frd_rad_s[2] == pytest.approx(math.radians(2000))


def test_magnetometer_rotates_the_earth_field_into_the_body():
    s = suite(mag=NoiseModel(4e-5, 0.0, 600.0))
    b = s.field_ned_gauss
    mags = [o.mag_frd_gauss for o in run(s, 500, yaw_rad=math.pi / 2) if o.mag_frd_gauss is not None]
    # nose east: body x = east, body y = south
    assert np.mean(mags, axis=0) == pytest.approx([b[1], -b[0], b[2]], abs=2e-4)


def test_barometer_reads_isa_with_its_noise_and_temperature():
    s = suite()
    out = [o for o in run(s, 5000, position=(0, 0, -12.0)) if o.pressure_pa is not None]
    t_k, p_pa, _ = isa(500.0)
    p = np.array([o.pressure_pa for o in out])
    assert p.mean() == pytest.approx(p_pa, abs=0.2)
    assert p.std() == pytest.approx(1.0, rel=0.1)
    assert out[0].temperature_c == pytest.approx(t_k - 273.15)
    assert np.mean([o.pressure_altitude_m for o in out]) == pytest.approx(500.0, abs=0.05)


def test_rates_of_mag_baro_and_gps():
    out = run(suite(), 250)
    assert sum(o.mag_frd_gauss is not None for o in out) == 50
    assert sum(o.pressure_pa is not None for o in out) == 50
    # 10 Hz from t = 4 ms; the slots at 4 and 104 ms come before the 120 ms delay line has filled
    assert sum(o.gps is not None for o in out) == 8


def test_gps_reports_the_delayed_truth_projected_like_px4():
    s = suite(gps_horizontal_sigma_m=1e-6, gps_vertical_sigma_m=1e-6, gps_velocity_sigma_m_s=1e-6)
    fixes = []
    for k in range(500):
        t = 4000 * (k + 1)
        tr = truth_at(t, position=(3.0 * t * 1e-6, -1.0 * t * 1e-6, -10.0), velocity=(3.0, -1.0, 0.0))
        o = s.sample(tr)
        if o.gps is not None:
            fixes.append((t, o.gps))
    proj = MapProjection(47.397742, 8.545594)
    for t, fix in fixes:
        assert fix.time_us == t - 120000
        n, e = proj.project(fix.lat_deg, fix.lon_deg)
        assert (n, e) == pytest.approx((3.0 * fix.time_us * 1e-6, -1.0 * fix.time_us * 1e-6), abs=1e-4)
        assert fix.alt_m == pytest.approx(498.0, abs=1e-4)
        assert fix.velocity_ned_m_s == pytest.approx([3.0, -1.0, 0.0], abs=1e-4)
        assert fix.fix_type == 3 and fix.satellites >= 6 and fix.eph_m < 3.0 and fix.epv_m < 5.0


def test_noise_below_a_px4_quantisation_step_is_refused_as_stale():
    with pytest.raises(ValueError, match="STALE"):
        suite(accel=NoiseModel(1e-5, 0.0, 300.0))
    with pytest.raises(ValueError, match="STALE"):
        suite(baro_noise_pa=0.0)
