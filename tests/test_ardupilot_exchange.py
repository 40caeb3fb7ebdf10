"""ArduPilot's compiled exchange (ArduPilotJsonLink built with the plant; ardupilot_wire.exchange_<level>):
the daemon loop gets the same replies, byte for byte, and the same plant, as on the next_step/publish
path, for a packet stream with every case the Python path keeps (first frame, resend, skipped frame,
rate change, restart, refused and malformed datagrams) and with plant faults switched on and off.
Real UDP on 127.0.0.1: a thread plays ArduCopter."""
from __future__ import annotations

import socket
import struct
import threading

import numpy as np
import pytest

from mavlink_bridge.ardupilot_json import ArduPilotJsonLink, encode_servo_packet
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.daemon import NO_LIMIT, LoopStats, Pacer, run_loop
from sitl.plant import Plant, PlantDiverged

NO_REPLY = b""


def packet_stream(n_rotors_pwm: int, seed: int = 3) -> list[tuple[bytes, bool]]:
    """(datagram, whether ArduPilot's link answers it): ordinary frames with varying PWM and the
    exceptional ones in between."""
    rng = np.random.default_rng(seed)
    out: list[tuple[bytes, bool]] = []
    frame = 0

    def pwm():
        return [int(v) for v in rng.integers(1450, 1750, n_rotors_pwm)] + [1500] * (16 - n_rotors_pwm)

    def ordinary(count: int, rate: int = 1200):
        nonlocal frame
        for _ in range(count):
            out.append((encode_servo_packet(rate, frame, pwm()), True))
            frame += 1

    ordinary(300)
    out.append((encode_servo_packet(1200, frame - 1, pwm()), True))       # a resend: the cached reply again
    frame += 2                                                              # two frames skipped
    ordinary(50)
    out.append((b"\x00" * 17, False))                                       # malformed: dropped
    out.append((encode_servo_packet(1200, frame + 500, pwm()), False))      # frame_jump: refused
    ordinary(100, rate=800)                                                 # a rate change
    out.append((struct.pack("<HHI16H", 18458, 0, frame, *[1500] * 16), False))   # frame_rate 0: malformed
    frame = 0                                                               # ArduPilot restarted
    ordinary(200)
    return out


def fly(airframe_name: str, exchange: bool, stream, faults_at: tuple[int, int] | None = None):
    """Run the daemon loop on the stream; returns (replies, plant, link stats, loop stats)."""
    airframe = load_airframe(resolve_airframe_path(airframe_name))
    plant = Plant(airframe)
    plant.warm_up()
    link = ArduPilotJsonLink(airframe, port=0, log=lambda s: None, plant=plant if exchange else None)
    replies: list[bytes] = []
    answered = sum(1 for _, a in stream if a)

    def ardupilot():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for datagram, answers in stream:
                s.sendto(datagram, link.address)
                s.settimeout(10.0 if answers else 0.05)
                try:
                    replies.append(s.recv(65000))
                except TimeoutError:
                    replies.append(NO_REPLY)

    def on_step(truth):
        # plant faults switched on, then off again, between two steps (what a scenario event does)
        if faults_at is not None and stats.steps in (faults_at[0] - 1, faults_at[1] - 1):
            plant.faults.motor_efficiency[0] = 0.8 if stats.steps == faults_at[0] - 1 else 1.0
            plant.update_faults()

    stats = LoopStats()
    partner = threading.Thread(target=ardupilot, daemon=True)
    partner.start()
    try:
        run_loop(plant, link, Pacer(None), max_steps=answered - 1, on_step=on_step, stats=stats)
        partner.join(10)
    finally:
        link.close()
    return replies, plant, link, stats


@pytest.mark.parametrize("airframe_name", ["tricopter", "quad_x"])
def test_the_compiled_exchange_sends_what_the_python_path_sends(airframe_name):
    stream = packet_stream(4)
    old, old_plant, old_link, _ = fly(airframe_name, False, stream)
    new, new_plant, new_link, new_stats = fly(airframe_name, True, stream)
    assert len(new) == len(stream)
    assert new == old                                         # every reply, byte for byte, and the same silences
    assert [r == NO_REPLY for r in new] == [not a for _, a in stream]
    assert np.array_equal(new_plant.x, old_plant.x) and new_plant.time_us == old_plant.time_us
    assert new_link.stats == old_link.stats                   # packets, steps, resends, resets, skips, refusals
    assert new_link.stats.resets == 1 and new_link.stats.resends == 1 and new_link.stats.skipped_frames == 2
    # the ordinary frames went through the compiled call: its time is counted, and is the plant's share
    assert new_link.exchange_compiled_s > 0.0 and new_stats.plant_s >= new_link.exchange_compiled_s


def test_plant_faults_take_the_python_path_and_back():
    stream = packet_stream(4, seed=8)[:360]
    old, old_plant, _, _ = fly("tricopter", False, stream, faults_at=(120, 200))
    new, new_plant, _, _ = fly("tricopter", True, stream, faults_at=(120, 200))
    assert new == old and np.array_equal(new_plant.x, old_plant.x)
    no_faults, _, _, _ = fly("tricopter", True, stream)
    assert no_faults[:119] == new[:119] and no_faults[125:200] != new[125:200]     # the fault did act


def test_a_diverging_plant_is_refused_on_the_compiled_path_as_on_plant_step():
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    errors = []
    for exchange in (False, True):
        plant = Plant(airframe)
        plant.warm_up()
        link = ArduPilotJsonLink(airframe, port=0, log=lambda s: None, plant=plant if exchange else None)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(10.0)
            for frame in range(2):
                s.sendto(encode_servo_packet(1200, frame, [1500] * 16), link.address)
                if frame == 0:
                    request = link.next_step()
                    plant.step(request.commands, request.dt_us)
                    link.publish_plant(plant)
                    s.recv(65000)
            plant.x[4] = np.nan                              # the state goes non-finite in the next step
            saved = plant.x.copy()
            with pytest.raises(PlantDiverged) as e:
                if exchange:
                    link.exchange(plant, 1, NO_LIMIT)
                else:
                    request = link.next_step()
                    plant.step(request.commands, request.dt_us)
            errors.append(str(e.value))
            assert np.array_equal(plant.x, saved, equal_nan=True) and plant.time_us == 833   # nothing advanced
        link.close()
    assert errors[0] == errors[1] and "step refused" in errors[0]


def test_a_serving_run_stops_after_max_steps_and_at_until_us():
    airframe = load_airframe(resolve_airframe_path("tricopter"))
    plant = Plant(airframe)
    plant.warm_up()
    link = ArduPilotJsonLink(airframe, port=0, log=lambda s: None, plant=plant)
    replies: list[bytes] = []

    def ardupilot():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(10.0)
            for frame in range(40):
                s.sendto(encode_servo_packet(1200, frame, [1500] * 16), link.address)
                replies.append(s.recv(65000))

    partner = threading.Thread(target=ardupilot, daemon=True)
    partner.start()
    try:
        first = link.exchange(plant, 10, NO_LIMIT)
        assert not isinstance(first, int) and first.dt_us == 833     # the first frame: the loop steps it
        plant.step(first.commands, first.dt_us)
        link.publish_plant(plant)
        assert link.exchange(plant, 10, NO_LIMIT) == 10 and plant.time_us == 11 * 833 + 3   # 833, 833, 834, ...
        due = plant.time_us + 4 * 834 + 1                  # past four steps of 833-834 us
        assert link.exchange(plant, NO_LIMIT, due) == 5 and plant.time_us >= due           # the step that reaches it
        assert link.stats.steps == 16 and link.exchange_compiled_s > 0.0
        assert b'"timestamp":%.6f' % (plant.time_us * 1e-6) in link.last_reply
        link.exchange(plant, 24, NO_LIMIT)
        partner.join(10)
        assert len(replies) == 40 and replies[-1] == link.last_reply
    finally:
        link.close()
