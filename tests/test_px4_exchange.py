"""Px4Link.exchange (one compiled call from PX4's bytes to the step's frames, px4_exchange) against
the Python path it replaces (next_step, Plant.step, publish_plant), over real TCP and UDP sockets on
127.0.0.1 with a PX4 stand-in that answers every HIL_SENSOR: the same bytes to PX4, the same plant
state and the same counters through a take-off with GPS and state frames, clipped, disarmed and
non-finite controls, two frames in one read, and the cases that must fall back to the Python path
(a HEARTBEAT before or after the controls, a frame from the future, a stale one, a frame split
across two reads, a SET_MESSAGE_INTERVAL); nothing compiled once the port is open."""
from __future__ import annotations

import math
import os
import socket
import threading
import time
from typing import NamedTuple

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge import px4_exchange  # noqa: E402
from mavlink_bridge.px4 import Px4Link  # noqa: E402
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.daemon import Pacer, run_loop  # noqa: E402
from sitl.plant import Plant, PlantDiverged  # noqa: E402
from sitl.sensors import Home, SensorConfig  # noqa: E402

STEPS = 1200                      # 4.8 s: 48 GPS fixes, ~960 state frames
# answer k (to the k-th HIL_SENSOR) -> what the stand-in sends instead of one frame
HEARTBEAT_FIRST, HEARTBEAT_AFTER, FUTURE, STALE, SPLIT, TWO_FRAMES, INTERVAL = 200, 250, 300, 350, 400, 450, 500
FALL_BACKS = 6                    # all of them but TWO_FRAMES (UDP: and HEARTBEAT_AFTER, see _Px4StandIn)


def _controls(k: int, n: int = 16) -> list[float]:
    """A take-off, then a tilt and yaw, with clipped (> 1, < 0) and non-finite values on the way."""
    base = 0.8 if k < 600 else 0.55
    c = [base + 0.03 * math.sin(0.01 * k + i) for i in range(n)]
    if 700 <= k < 720:
        c = [1.4] * n                                    # clipped to 1
    if 720 <= k < 730:
        c = [-0.3] * n                                   # clipped to 0 (servos to -1)
    if k in (100, 101, 900):
        c[1], c[5] = math.nan, math.inf                  # counted, used as 0
    return c


class _Px4StandIn(threading.Thread):
    """Connects like PX4 (TCP), or binds its port (UDP), and answers each HIL_SENSOR with
    HIL_ACTUATOR_CONTROLS at its time_usec (disarmed for the first 20), recording every byte it
    receives. Over UDP a second HEARTBEAT means a restarted PX4 (a reset), so it sends only one."""

    def __init__(self, udp: bool):
        super().__init__(daemon=True)
        self.udp = udp
        self.address = None                       # TCP: the link's, set before start()
        if udp:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("127.0.0.1", 0))
            self.sock.settimeout(0.2)
        self.stop = threading.Event()
        self.received = bytearray()
        self.first_answer = threading.Event()
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.error: BaseException | None = None

    def frame(self, time_usec: int, k: int) -> bytes:
        mode = 0 if k < 20 else mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return mavlink.MAVLink_hil_actuator_controls_message(time_usec, _controls(k), mode, 1).pack(self.mav)

    def reply(self, k: int, t: int, previous: int) -> list[bytes]:
        """The chunks to send, each with one sendall (one read on the other side, but for SPLIT)."""
        frame = self.frame(t, k)
        heartbeat = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(self.mav)
        if k == HEARTBEAT_FIRST:
            return [heartbeat + frame]
        if k == HEARTBEAT_AFTER and not self.udp:
            return [frame + heartbeat]
        if k == FUTURE:
            return [self.frame(t + 10_000_000, k) + frame]
        if k == STALE:
            return [self.frame(previous - 4000, k) + frame]
        if k == SPLIT:
            return [frame[:30], frame[30:]]
        if k == TWO_FRAMES:
            return [self.frame(t, k + 1) + frame]        # both answer t: the second one counts
        if k == INTERVAL:
            interval = mavlink.MAVLink_command_long_message(
                0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 8000,
                0, 0, 0, 0, 0).pack(self.mav)
            return [interval + frame]
        return [frame]

    def _datagrams(self):
        """(bytes, send) as they come, until the link closes (TCP) or stop is set (UDP)."""
        if self.udp:
            with self.sock:
                while True:
                    try:
                        data, peer = self.sock.recvfrom(65536)
                    except socket.timeout:
                        if self.stop.is_set():
                            return                       # and everything the link sent has been read
                        continue
                    yield data, lambda chunk, peer=peer: self.sock.sendto(chunk, peer)
            return
        with socket.create_connection(self.address, timeout=30) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while data := sock.recv(65536):
                yield data, sock.sendall

    def run(self) -> None:
        parser = mavlink.MAVLink(None)
        k, previous = 0, 0
        try:
            for data, send in self._datagrams():
                self.received += data
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() != "HIL_SENSOR":
                        continue
                    for i, chunk in enumerate(self.reply(k, m.time_usec, previous)):
                        if i:
                            time.sleep(0.05)             # the rest of a split frame, in a later read
                        send(chunk)
                    previous = m.time_usec
                    k += 1
                    self.first_answer.set()
        except (ConnectionResetError, BrokenPipeError):
            pass                          # the link closed with our last answer unread: the end of the run
        except BaseException as e:        # noqa: BLE001 - reported by the test
            self.error = e
            self.first_answer.set()


class Flight(NamedTuple):
    received: bytes                # every byte the stand-in got
    link: Px4Link
    plant: Plant
    top_m: float                   # the highest the plant flew
    diverged: str | None           # the PlantDiverged that ended the flight


def _fly(name: str, exchange: bool, fault_at: int | None = None, udp: bool = False,
         diverge_at: int | None = None) -> Flight:
    airframe = load_airframe(resolve_airframe_path(name))
    home = Home()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    plant.warm_up()
    px4 = _Px4StandIn(udp)
    link = Px4Link(airframe, udp=udp, port=px4.sock.getsockname()[1] if udp else 0, home=home,
                   utc_start_us=1_765_000_000_000_000, lockstep_timeout_s=5.0,
                   sensor_config=SensorConfig(magnetic_year=2026.9, seed=3), plant=plant if exchange else None,
                   log=lambda s: None)
    compiled = list(px4_exchange.SERVES.values())
    signatures = [len(f.signatures) for f in compiled]
    px4.address = None if udp else link.transport.address
    px4.start()
    exchanged, top, diverged = 0, 0.0, None
    try:
        plant.reset()
        link.publish(plant.truth())
        for k in range(STEPS):                      # the daemon loop (sitl.daemon.run_loop), one step at a time
            if k == fault_at:                       # a motor fails: Plant.step applies it, in Python
                plant.faults.motor_failed[0] = True
                plant.update_faults()
            if k == (0 if udp else 1):
                # PX4's answer to the first HIL_SENSOR (UDP: sent at t = 0; TCP: after the first step,
                # the connection's) is in the socket: lockstep from the next step on, whatever the
                # timing of the two threads
                assert px4.first_answer.wait(30)
            if k == diverge_at:
                plant.x[10] = np.nan                # a corrupt state: the kernel refuses the step
            try:
                req = link.exchange(plant) if exchange else link.next_step()
                top = max(top, -plant.x[2])
                if type(req) is int:                # the steps the link made (one)
                    exchanged += 1
                    continue
                if req.reset:
                    plant.reset()
                plant.step(req.commands, req.dt_us)
            except PlantDiverged as e:
                diverged = str(e)
                break
            link.publish_plant(plant)
        assert [len(f.signatures) for f in compiled] == signatures   # compiled before the port opened
    finally:
        link.close()
        px4.stop.set()
        px4.join(10)
    assert px4.error is None
    assert exchanged == link.stats.exchanged_steps
    return Flight(bytes(px4.received), link, plant, top, diverged)


@pytest.mark.parametrize("name, udp", [("quad_x", False), ("tricopter", False), ("quad_x", True)])
def test_the_exchange_sends_the_bytes_of_the_python_path(name, udp):
    python_bytes, python_link, python_plant, _, _ = _fly(name, exchange=False, udp=udp)
    exchange_bytes, link, plant, top_m, _ = _fly(name, exchange=True, udp=udp)
    lockstep_from, fall_backs = (1, FALL_BACKS - 1) if udp else (2, FALL_BACKS)
    assert len(exchange_bytes) == len(python_bytes) and exchange_bytes == python_bytes
    assert np.array_equal(plant.x, python_plant.x) and plant.time_us == python_plant.time_us == STEPS * 4000
    assert np.array_equal(plant.battery_state, python_plant.battery_state)
    assert top_m > 1.0                                        # it took off: the commands reached the plant
    # every step after lockstep engaged but the fall-backs went through the compiled call (a split
    # frame read whole under load is exchanged too)
    assert STEPS - lockstep_from - fall_backs <= link.stats.exchanged_steps <= STEPS - lockstep_from - fall_backs + 1
    assert python_link.stats.exchanged_steps == 0 and link.exchange_compiled_s > 0
    stats = {k: v for k, v in vars(link.stats).items() if k != "exchanged_steps"}
    assert stats == {k: v for k, v in vars(python_link.stats).items() if k != "exchanged_steps"}
    assert link.refusals() == python_link.refusals() == {"future_time": 1, "stale_time": 1}
    assert link.stats.non_finite_controls == 6 and link.stats.heartbeats == (1 if udp else 2)
    # every HIL_SENSOR sent but the last answered (UDP: one at t = 0 too), + the future, the stale and the
    # extra frame
    assert link.stats.actuator_messages == STEPS - 1 + udp + 3
    assert link._state_interval_us == 8000                         # the SET_MESSAGE_INTERVAL was handled
    parser = mavlink.MAVLink(None)
    kinds: dict = {}
    for m in parser.parse_buffer(exchange_bytes):
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    assert kinds["HIL_SENSOR"] == STEPS + udp and kinds["HIL_GPS"] > 40 and kinds["HIL_STATE_QUATERNION"] > STEPS // 2
    assert "BAD_DATA" not in kinds


def test_plant_faults_take_the_python_path_from_the_step_they_start():
    python_bytes, _, python_plant, _, _ = _fly("quad_x", exchange=False, fault_at=800)
    exchange_bytes, link, plant, _, _ = _fly("quad_x", exchange=True, fault_at=800)
    assert exchange_bytes == python_bytes and np.array_equal(plant.x, python_plant.x)
    assert 800 - 2 - FALL_BACKS <= link.stats.exchanged_steps <= 800 - 2 - FALL_BACKS + 1
    assert plant.drive_state[0, 0] < python_plant.drive_state[1, 0] / 2        # the failed motor spun down


def test_a_step_the_kernel_refuses_raises_what_plant_step_raises_and_sends_nothing():
    python, exchange = (_fly("quad_x", exchange=e, diverge_at=300) for e in (False, True))
    assert exchange.diverged == python.diverged and "state became non-finite at t = 1200000 us" in python.diverged
    assert exchange.received == python.received                # nothing of the refused step was sent
    assert exchange.link.stats.exchanged_steps > 250 and exchange.plant.time_us == python.plant.time_us == 1200000
    assert vars(exchange.link.stats) | {"exchanged_steps": 0} == vars(python.link.stats)


def test_the_mechanical_level_has_no_exchange():
    """Its commands are rotor speeds, which HIL_ACTUATOR_CONTROLS does not carry."""
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    link = Px4Link(airframe, port=0, plant=Plant(airframe, fidelity="mechanical"), log=lambda s: None)
    try:
        assert link.exchange_plant is None
    finally:
        link.close()


def _fly_loop(name: str, exchange: bool) -> tuple[bytes, Px4Link, Plant, list[int]]:
    """The daemon loop unpaced (sitl run --fast) with a gated on_step every 100 steps, as
    sitl.monitoring.Monitoring is: with the plant, one exchange call serves up to 100 steps.
    Returns the stand-in's bytes, the link, the plant, and the steps each exchange call made."""
    airframe = load_airframe(resolve_airframe_path(name))
    home = Home()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    plant.warm_up()
    px4 = _Px4StandIn(False)
    link = Px4Link(airframe, port=0, home=home, utc_start_us=1_765_000_000_000_000, lockstep_timeout_s=5.0,
                   sensor_config=SensorConfig(magnetic_year=2026.9, seed=3), plant=plant if exchange else None,
                   log=lambda s: None)
    calls: list[int] = []
    serve = link.exchange

    def counted(*args):
        r = serve(*args)
        calls.append(r if type(r) is int else 0)
        return r

    link.exchange = counted

    def on_step(truth):
        if on_step.next_due_us == link.step_us:      # lockstep from the next step on (see _fly)
            assert px4.first_answer.wait(30)
        on_step.next_due_us += 100 * link.step_us

    on_step.next_due_us = link.step_us
    px4.address = link.transport.address
    px4.start()
    try:
        run_loop(plant, link, Pacer(None), max_steps=STEPS, on_step=on_step)
    finally:
        link.close()
        px4.stop.set()
        px4.join(10)
    assert px4.error is None
    return bytes(px4.received), link, plant, calls


def test_an_unpaced_loop_serves_many_steps_a_call_with_the_bytes_of_the_python_path():
    python_bytes, python_link, python_plant, _ = _fly_loop("tricopter", exchange=False)
    exchange_bytes, link, plant, calls = _fly_loop("tricopter", exchange=True)
    assert exchange_bytes == python_bytes
    assert np.array_equal(plant.x, python_plant.x) and plant.time_us == python_plant.time_us == STEPS * 4000
    stats = {k: v for k, v in vars(link.stats).items() if k != "exchanged_steps"}
    assert stats == {k: v for k, v in vars(python_link.stats).items() if k != "exchanged_steps"}
    assert link.refusals() == {"future_time": 1, "stale_time": 1}
    assert sum(calls) == link.stats.exchanged_steps >= STEPS - 2 - FALL_BACKS - 12
    assert max(calls) == 100                # up to the next monitoring call, no further
    assert len(calls) < STEPS // 10         # not one call a step


def test_the_no_physics_partner_serves_the_vehicle_at_rest_whatever_the_controls():
    """sitl bench's PX4 floor row (px4_bench.serve_null_simulator): the stand-in commands a take-off,
    the partner answers every HIL_SENSOR from a vehicle that stays where it stood."""
    from mavlink_bridge.px4_bench import null_simulator
    plant, link = null_simulator(0)
    plant.reset()
    rest = plant.x[:6].copy()                    # where run_loop puts it (position, velocity)
    px4 = _Px4StandIn(False)
    px4.address = link.transport.address
    px4.start()
    try:
        run_loop(plant, link, Pacer(None), max_steps=400)
    finally:
        link.close()
        px4.stop.set()
        px4.join(10)
    assert px4.error is None and link.stats.exchanged_steps > 350
    assert link.stats.sensor_messages == 400 and link.armed           # armed, full take-off thrust asked
    assert np.allclose(plant.x[:3], rest[:3], atol=1e-3) and not plant.x[3:6].any()     # where it stood, still
