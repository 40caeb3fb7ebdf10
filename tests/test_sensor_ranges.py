"""Sensor full-scale ranges (issue 13 item 8): a tumbling vehicle's IMU saturates as a real one does,
on the PX4 link's sensors and on what the ArduPilot JSON link sends; baro and GPS are clipped to
what their parts report; the truth stays unclipped; an airframe's [sensors] section overrides the
ranges and is validated."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from mavlink_bridge.ardupilot_json import ArduPilotJsonLink, encode_reply
from mavlink_bridge.px4 import Px4Link
from sitl.airframe import AirframeError, load_airframe, resolve_airframe_path
from sitl.atmosphere import STANDARD_GRAVITY_M_S2, isa
from sitl.plant import Plant
from sitl.rigid_body import POS, RATE
from sitl.sensors import Home, SensorConfig, SensorRanges, SensorSuite
from sitl.types import ActuatorCommands

TUMBLE_RAD_S = np.array([145.0, 0.0, 3.0])        # rad/s: the roll spin that made ArduCopter SITL abort


def tumbling(airframe, steps=5):
    """A real plant spinning at TUMBLE_RAD_S, 200 m up, motors off: its truths."""
    plant = Plant(airframe)
    state = plant.x.copy()
    state[POS + 2] = -200.0
    state[RATE:RATE + 3] = TUMBLE_RAD_S
    plant.reset(state)
    idle = ActuatorCommands.idle(len(airframe.rotors), len(airframe.servos))
    truths = []
    for _ in range(steps):
        plant.step(idle, 4000)
        truths.append(plant.truth())
    return truths


def _quad_with_sensors(tmp_path, text: str):
    src = resolve_airframe_path("quad_x").read_text()
    path = tmp_path / "quad_sensors.toml"
    path.write_text(src + "\n[sensors]\n" + text)
    return path


def test_a_tumbling_vehicle_saturates_the_gyro_and_the_truth_stays_unclipped():
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    truths = tumbling(airframe)
    assert truths[-1].angular_velocity_frd_rad_s[0] > 140.0                             # the truth: unclipped
    suite = SensorSuite(Home(), SensorConfig(magnetic_year=2026.9, ranges=SensorRanges.from_airframe(airframe)))
    full = math.radians(2000.0)
    for t in truths:
        gyro = suite.sample(t).gyro_frd_rad_s
        assert np.max(np.abs(gyro)) == pytest.approx(full)                             # +-2000 deg/s
        assert gyro[0] == pytest.approx(full)
        assert np.abs(gyro[1:] - t.angular_velocity_frd_rad_s[1:]).max() < 0.1     # in range: as it is
    # the ArduPilot JSON link sends the same saturated IMU: the reference encoder, and the compiled
    # writer from a Truth and from the plant's arrays (the daemon loop's path)
    expected = [full, *truths[-1].angular_velocity_frd_rad_s[1:]]
    msg = json.loads(encode_reply(truths[-1], ranges=SensorRanges.from_airframe(airframe)))
    assert msg["imu"]["gyro"] == pytest.approx(expected)
    plant = Plant(airframe)
    state = plant.x.copy()
    state[POS + 2] = -200.0
    state[RATE:RATE + 3] = TUMBLE_RAD_S
    plant.reset(state)
    plant.step(ActuatorCommands.idle(len(airframe.rotors), len(airframe.servos)), 4000)
    link = ArduPilotJsonLink(airframe, port=0)
    try:
        for publish in (lambda: link.publish(plant.truth()), lambda: link.publish_plant(plant)):
            link._reply_pending = True            # as after a servo packet; no peer, so nothing is sent
            publish()
            sent = json.loads(link.last_reply)
            assert sent["imu"]["gyro"] == pytest.approx([full, *plant.truth().angular_velocity_frd_rad_s[1:]], abs=1e-8)
    finally:
        link.close()
    assert plant.truth().angular_velocity_frd_rad_s[0] > 140.0 and truths[-1].angular_velocity_frd_rad_s[0] > 100.0


def test_a_crash_saturates_the_accelerometer_at_16_g():
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    truth = tumbling(airframe, 1)[0]
    crash = dataclasses.replace(truth, specific_force_frd_m_s2=np.array([400.0, -9.0, -900.0]))
    r = SensorRanges.from_airframe(airframe)
    accel, _ = r.clip_imu(crash.specific_force_frd_m_s2, crash.angular_velocity_frd_rad_s)
    assert accel == pytest.approx([16 * STANDARD_GRAVITY_M_S2, -9.0, -16 * STANDARD_GRAVITY_M_S2])
    suite = SensorSuite(Home(), SensorConfig(magnetic_year=2026.9, ranges=r))
    a = suite.sample(crash).accel_frd_m_s2
    assert abs(a[0]) == pytest.approx(16 * STANDARD_GRAVITY_M_S2) and abs(a[2]) == pytest.approx(16 * STANDARD_GRAVITY_M_S2)
    assert abs(a[1] + 9.0) < 0.5
    assert crash.specific_force_frd_m_s2[2] == -900.0


def test_the_airframe_overrides_the_ranges_on_both_links(tmp_path):
    airframe = load_airframe(_quad_with_sensors(tmp_path, "accel_full_scale_g = 8.0\ngyro_full_scale_deg_s = 500.0\n"))
    r = SensorRanges.from_airframe(airframe)
    assert r.accel_m_s2 == pytest.approx(8 * STANDARD_GRAVITY_M_S2) and r.gyro_rad_s == pytest.approx(math.radians(500))
    assert r.baro_min_pa == 1000.0 and r.gps_max_speed_m_s == 500.0                     # the rest: defaults
    px4 = Px4Link(airframe, port=0, home=Home(), sensor_config=SensorConfig(magnetic_year=2026.9), log=lambda s: None)
    ap = ArduPilotJsonLink(airframe, port=0)
    try:
        assert px4.sensors.ranges == r and ap.sensor_ranges == r
        gyro = px4.sensors.sample(tumbling(airframe, 1)[0]).gyro_frd_rad_s
        assert np.max(np.abs(gyro)) == pytest.approx(math.radians(500))
    finally:
        px4.close()
        ap.close()


@pytest.mark.parametrize("text, problem", [
    ("gyro_full_scale_deg_s = -1.0\n", "sensors.gyro_full_scale_deg_s: expected a number in [125, 4000]"),
    ("gyro_range = 2000.0\n", "sensors.gyro_range: unknown key"),
    ("accel_full_scale_g = \"16 g\"\n", "sensors.accel_full_scale_g: expected a number"),
    ("baro_min_pressure_pa = 90000.0\nbaro_max_pressure_pa = 80000.0\n",
     "sensors.baro_max_pressure_pa: expected more than baro_min_pressure_pa"),
])
def test_the_sensors_section_is_validated(tmp_path, text, problem):
    path = _quad_with_sensors(tmp_path, text)
    with pytest.raises(AirframeError) as e:
        load_airframe(path)
    assert str(path) in str(e.value) and problem in str(e.value)


def test_baro_and_gps_are_clipped_to_what_their_parts_report():
    base = tumbling(load_airframe(resolve_airframe_path("quad_x")), 1)[0]

    def truth_at(t_us, position, velocity=(0.0, 0.0, 0.0)):
        p = np.array(position, float)
        return dataclasses.replace(base, time_us=t_us, position_ned_m=p, velocity_ned_m_s=np.array(velocity, float),
                                   altitude_amsl_m=Home().alt_m - p[2])

    suite = SensorSuite(Home(), SensorConfig(magnetic_year=2026.9, gps_delay_us=0))
    high = SensorSuite(Home(), SensorConfig(magnetic_year=2026.9)).sample(truth_at(4000, position=(0.0, 0.0, -35000.0)))
    assert isa(35000.0 + 488.0)[1] < 1000.0 and high.pressure_pa == pytest.approx(1000.0)       # MS5611: 10 mbar
    low = SensorSuite(Home(), SensorConfig(magnetic_year=2026.9)).sample(truth_at(4000, position=(0.0, 0.0, 3500.0)))
    assert isa(488.0 - 3500.0)[1] > 120000.0 and low.pressure_pa == pytest.approx(120000.0)     # 1200 mbar
    fixes = [suite.sample(truth_at(4000 * k, position=(0.0, 0.0, -60000.0), velocity=(700.0, 0.0, -100.0))).gps
             for k in range(2, 40)]
    fix = next(f for f in fixes if f is not None)
    assert np.linalg.norm(fix.velocity_ned_m_s) == pytest.approx(500.0)                         # u-blox M8
    assert fix.alt_m == pytest.approx(50000.0)
