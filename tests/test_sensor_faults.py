"""Sensor faults (off, stuck, bias, extra noise, GPS loss) as the PX4 link sends them, and their
live parameters."""
from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.px4 import FIELDS_ACCEL, FIELDS_BARO, FIELDS_GYRO, Encoder, pack_hil_sensor  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.sensors import Home, SensorSuite  # noqa: E402
from sitl.sim_params import ParamError, ParamTable, sensor_fault_params  # noqa: E402

from conftest import airframe_variant  # noqa: E402


@pytest.fixture(scope="module")
def at_rest():
    plant = Plant(airframe_variant("quad_x"))
    return plant.truth()


def run(suite, truth, steps, step_us=4000):
    from dataclasses import replace
    return [suite.sample(replace(truth, time_us=(k + 1) * step_us)) for k in range(steps)]


def decode(frame: bytes):
    return mavlink.MAVLink(None).parse_char(frame)


def test_accelerometer_off_leaves_its_group_out_of_hil_sensor(at_rest):
    suite = SensorSuite(Home.from_env({}))
    suite.faults.accel.off = True
    sample = run(suite, at_rest, 1)[0]
    assert sample.accel_frd_m_s2 is None and sample.gyro_frd_rad_s is not None
    msg = decode(pack_hil_sensor(Encoder(), 4000, sample))
    assert msg.fields_updated & FIELDS_ACCEL == 0 and msg.fields_updated & FIELDS_GYRO == FIELDS_GYRO
    assert (msg.xacc, msg.yacc, msg.zacc) == (0.0, 0.0, 0.0)


def test_stuck_gyro_repeats_its_last_sample(at_rest):
    suite = SensorSuite(Home.from_env({}))
    last = run(suite, at_rest, 5)[-1].gyro_frd_rad_s
    suite.faults.gyro.stuck = True
    samples = run(suite, at_rest, 20)
    assert all(np.array_equal(s.gyro_frd_rad_s, last) for s in samples)
    assert not np.array_equal(samples[0].accel_frd_m_s2, samples[1].accel_frd_m_s2)    # the others go on


def test_bias_shifts_the_mean_and_noise_scale_widens_the_spread(at_rest):
    healthy = np.array([s.accel_frd_m_s2 for s in run(SensorSuite(Home.from_env({})), at_rest, 4000)])
    suite = SensorSuite(Home.from_env({}))
    suite.faults.accel.bias = 0.5
    suite.faults.accel.noise_scale = 3.0
    faulty = np.array([s.accel_frd_m_s2 for s in run(suite, at_rest, 4000)])
    # same seed: the faulty noise is exactly 3 x the healthy noise plus the bias
    assert np.allclose(faulty - at_rest.specific_force_frd_m_s2,
                       3.0 * (healthy - at_rest.specific_force_frd_m_s2) + 0.5, atol=1e-12)
    assert np.std(faulty[:, 0]) == pytest.approx(3.0 * np.std(healthy[:, 0]), rel=1e-9)


def test_baro_off_and_gps_loss(at_rest):
    suite = SensorSuite(Home.from_env({}))
    suite.faults.baro.off = True
    suite.faults.gps.off = True
    samples = run(suite, at_rest, 500)
    assert all(s.pressure_pa is None and s.gps is None for s in samples)
    msg = decode(pack_hil_sensor(Encoder(), 4000, samples[-1]))
    assert msg.fields_updated & FIELDS_BARO == 0


def test_gps_bias_moves_the_reported_position(at_rest):
    a, b = SensorSuite(Home.from_env({})), SensorSuite(Home.from_env({}))
    b.faults.gps.bias = 10.0
    fa = [s.gps for s in run(a, at_rest, 500) if s.gps]
    fb = [s.gps for s in run(b, at_rest, 500) if s.gps]
    north = np.radians(fb[-1].lat_deg - fa[-1].lat_deg) * 6371000.0
    assert north == pytest.approx(10.0, abs=0.01)
    assert fa[-1].alt_m - fb[-1].alt_m == pytest.approx(10.0, abs=1e-6)     # +10 m down


class _Link:
    def __init__(self):
        self.sensors = SensorSuite(Home.from_env({}))


def test_sensor_fault_parameters_act_on_the_link_and_are_range_checked():
    link = _Link()
    table = ParamTable(sensor_fault_params(link))
    assert len(table.names) == 20 and all(len(n) <= 16 for n in table.names)
    table.set("SIM_MAG_OFF", 1)
    table.set("SIM_GYR_BIAS", 0.02)
    assert link.sensors.faults.mag.off and link.sensors.faults.gyro.bias == 0.02
    with pytest.raises(ParamError):
        table.set("SIM_BARO_NOISE", 1000.0)
    with pytest.raises(ParamError):
        table.set("SIM_GPS_OFF", 0.5)
    assert sensor_fault_params(object()) == []
