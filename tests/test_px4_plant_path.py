"""The PX4 link's per-step path (Px4Link.publish_plant: one compiled call from the plant's arrays to
the frames) against its reference (publish(plant.truth()): SensorSuite.sample and the encoders one by
one), over real UDP sockets on 127.0.0.1: the same bytes for the same seed, through GPS fixes, state
frames, block refills and sensor faults, and the same BATTERY_STATUS reports; a non-finite reading
refused; nothing compiled on the way."""
from __future__ import annotations

import os
import socket

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge import px4_wire  # noqa: E402
from mavlink_bridge.px4 import Px4Link  # noqa: E402
from sitl import sensors  # noqa: E402
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.sensors import Home, SensorConfig  # noqa: E402
from sitl.types import ActuatorCommands  # noqa: E402

STEPS = 1400                  # 5.6 s: 56 GPS fixes, > BLOCK draws of every per-step stream


def _receiver() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(5.0)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    return s


def _link(airframe, port: int, seed: int, battery_port: int) -> Px4Link:
    # UDP mode: the link talks first, to the port we listen on (PX4's role)
    return Px4Link(airframe, udp=True, port=port, home=Home(), utc_start_us=1_765_000_000_000_000,
                   sensor_config=SensorConfig(magnetic_year=2026.9, seed=seed), battery_port=battery_port,
                   log=lambda s: None)


def _faults(link: Px4Link, k: int) -> None:
    """The same fault schedule on every link: stuck, off, bias and noise scale, GPS loss and stuck."""
    f = link.sensors.faults
    if k == 300:
        f.gyro.stuck, f.gps.bias, f.baro.noise_scale = True, 3.0, 4.0
    elif k == 500:
        f.gyro.stuck, f.mag.off, f.gps.stuck, f.accel.bias = False, True, True, 0.5
    elif k == 700:
        f.mag.off, f.gps.stuck, f.gps.off, f.baro.stuck = False, False, True, True
    elif k == 900:
        f.gps.off, f.baro.stuck, f.gps.noise_scale, f.accel.noise_scale = False, False, 2.0, 3.0


def _fly(name: str, publish: str, seed: int, nan_at: int | None = None) -> list[bytes]:
    """One plant flown through a take-off and a tilt; every step published by one path."""
    airframe = load_airframe(resolve_airframe_path(name))
    plant = Plant(airframe, home_altitude_m=Home().alt_m)
    plant.warm_up()
    rx, battery = _receiver(), _receiver()
    link = _link(airframe, rx.getsockname()[1], seed, battery.getsockname()[1])
    compiled = [px4_wire.frames_from_plant, sensors.sensor_step, px4_wire.encode_hil_gps]
    signatures = [len(f.signatures) for f in compiled]
    n, m = plant.n_rotors, plant.n_servos
    sent = []
    try:
        plant.reset()
        link.publish(plant.truth())                             # t = 0: the daemon loop's first frames
        sent.append(rx.recv(4096))
        for k in range(STEPS):
            throttle = np.full(n, 0.75 if k < 600 else 0.55)
            throttle[0] += 0.05 * (k > 800)                     # roll and yaw it: the attitude moves
            plant.step(ActuatorCommands(throttle, np.full(m, 0.1)), link.step_us)
            _faults(link, k)
            if k == nan_at:
                plant.x[10] = np.nan                            # a corrupt rate: PX4 must not get it
            try:
                link.publish(plant.truth()) if publish == "truth" else link.publish_plant(plant)
            except ValueError:
                rx.setblocking(False)
                with pytest.raises(BlockingIOError):
                    rx.recv(4096)                               # nothing of the refused step was sent
                raise
            sent.append(rx.recv(4096))
        assert [len(f.signatures) for f in compiled] == signatures      # compiled before the port opened
        stats = link.stats
        assert stats.gps_messages > 40 and stats.state_messages > STEPS // 2
        assert link.battery.sent == STEPS * link.step_us // link.battery.INTERVAL_US + 1
        sent += [battery.recv(4096) for _ in range(link.battery.sent)]  # BATTERY_STATUS at 10 Hz, from the plant
    finally:
        link.close()
        rx.close()
        battery.close()
    return sent


@pytest.mark.parametrize("name", ["quad_x", "tricopter"])
def test_the_compiled_path_sends_the_bytes_of_the_reference_path(name):
    reference = _fly(name, "truth", seed=5)
    compiled = _fly(name, "plant", seed=5)
    battery_reports = STEPS * 4000 // 100_000 + 1
    assert len(compiled) == len(reference) == STEPS + 1 + battery_reports
    mismatched = [k for k, (a, b) in enumerate(zip(reference, compiled)) if a != b]
    assert mismatched == []
    parser = mavlink.MAVLink(None)
    kinds: dict = {}
    for datagram in compiled[:STEPS + 1]:
        msgs = parser.parse_buffer(datagram)
        assert msgs[0].get_type() == "HIL_SENSOR"
        for msg in msgs:
            kinds[msg.get_type()] = kinds.get(msg.get_type(), 0) + 1
    assert kinds["HIL_SENSOR"] == STEPS + 1 and kinds["HIL_GPS"] > 40 and kinds["HIL_STATE_QUATERNION"] > STEPS // 2
    assert "BAD_DATA" not in kinds
    battery = [mavlink.MAVLink(None).parse_buffer(d)[0] for d in compiled[STEPS + 1:]]
    assert {m.get_type() for m in battery} == {"BATTERY_STATUS"}
    assert battery[-1].current_consumed > battery[0].current_consumed   # it drew current: the readout moves
    if name == "quad_x":
        other_seed = _fly(name, "plant", seed=6)
        assert sum(a != b for a, b in zip(compiled, other_seed)) > STEPS // 2


def test_a_non_finite_reading_is_refused_and_not_sent():
    for publish in ("truth", "plant"):
        with pytest.raises(ValueError, match=r"not finite at t = 1604000 us: \['angular_velocity_frd_rad_s'\]"):
            _fly("quad_x", publish, seed=0, nan_at=400)


def test_plant_outputs_stay_valid_through_reset_and_wind():
    """Plant.outputs reads what Plant.truth() is made of, and stays valid through reset and set_wind
    (they write into its arrays)."""
    plant = Plant(load_airframe(resolve_airframe_path("tricopter")))
    plant.warm_up()
    plant.step(ActuatorCommands(np.full(3, 0.6), np.array([0.05])), 4000)
    view, truth = plant.outputs, plant.truth()
    assert view is plant.outputs                                        # one view while nothing is replaced
    n = plant.n_rotors
    assert np.array_equal(view.x[0:3], truth.position_ned_m) and np.array_equal(view.x[3:6], truth.velocity_ned_m_s)
    assert np.array_equal(view.accel_ned, truth.acceleration_ned_m_s2)
    assert np.array_equal(view.rotor_speed, truth.rotor_speed_rad_s) and view.rotor_speed.max() > 0
    assert view.prop[n:n + 4].tolist() == [truth.battery_voltage_v, truth.battery_current_a, truth.battery_soc,
                                           truth.battery_consumed_mah]
    assert view.diag[0] == truth.air_density_kg_m3 and view.gravity == 9.80665
    plant.set_wind([3.0, -1.0, 0.0])
    plant.reset(plant.x + 1.0)                                          # written into the same arrays
    after = plant.outputs
    assert after is view and after.x is plant.x and after.wind_ned.tolist() == [3.0, -1.0, 0.0]
    assert np.array_equal(after.x[0:3], plant.truth().position_ned_m) and after.rotor_speed.max() == 0.0
