"""The daemon loop's per-step path (sitl/daemon.py run_loop): monitoring called only when it has
something due writes the same truth log and monitoring stream as when it ran every step, and the
ArduPilot link sends from the plant's arrays. Real UDP on 127.0.0.1: a thread plays ArduCopter."""
from __future__ import annotations

import json
import socket
import struct
import threading

import pytest

from mavlink_bridge.ardupilot_json import ArduPilotJsonLink, encode_servo_packet
from sitl.airframe import load_airframe, resolve_airframe_path
from sitl.daemon import Pacer, run_loop
from sitl.monitoring import Monitoring
from sitl.plant import Plant
from sitl.truth_log import CSV_NAME, RUN_NAME, TLOG_NAME

STEPS = 1500                                   # 1.25 s at 1200 Hz


class CountingMonitoring(Monitoring):
    calls = 0

    def __call__(self, truth) -> None:
        self.calls += 1
        super().__call__(truth)


def arducopter(port: int, replies: list, steps: int = STEPS) -> threading.Thread:
    """Servo packets at 1200 Hz (motors near hover, then more), each sent once its reply came."""
    def run():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(10.0)
            for frame in range(steps):
                pwm = [1550 if frame < 700 else 1750] * 4 + [0] * 12
                s.sendto(encode_servo_packet(1200, frame, pwm), ("127.0.0.1", port))
                replies.append(s.recv(65000))
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def fly(tmp_path, name: str, every_step: bool):
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    plant = Plant(airframe)
    plant.warm_up()
    scenario = tmp_path / f"{name}.scenario"
    scenario.write_text("0.3 SIM_WIND_SPD=4 SIM_WIND_DIR=90\n0.9001 SIM_WIND_SPD=0\n")
    monitoring = CountingMonitoring(plant, port=0, scenario=scenario, log_dir=tmp_path / name, log_rate_hz=50.0,
                                    log=lambda s: None)
    link = ArduPilotJsonLink(airframe, port=0, log=lambda s: None)
    replies: list = []
    partner = arducopter(link.address[1], replies)
    try:
        on_step = (lambda truth: monitoring(truth)) if every_step else monitoring
        stats = run_loop(plant, link, Pacer(None), max_steps=STEPS, on_step=on_step)
        partner.join(10)
    finally:
        link.close()
        monitoring.close()
    assert stats.steps == STEPS and len(replies) == STEPS
    return monitoring, monitoring.log_dir, replies


def tlog_frames(monitoring) -> list[tuple[int, int, bytes]]:
    """(sim us, msgid, payload) of every non-HEARTBEAT frame (heartbeats also go out on the wall
    clock from the monitoring thread)."""
    log = monitoring.truth_log
    data, out, pos, start = (log.dir / TLOG_NAME).read_bytes(), [], 0, log.start_epoch_us
    while pos < len(data):
        stamp = struct.unpack(">Q", data[pos:pos + 8])[0]
        n = data[pos + 9]
        frame = data[pos + 8:pos + 8 + 12 + n]
        pos += 8 + 12 + n
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        if msgid != 0:
            out.append((stamp - start, msgid, frame[10:10 + n]))
    return out


def test_monitoring_at_its_due_times_writes_what_it_wrote_every_step(tmp_path):
    gated, gated_dir, gated_replies = fly(tmp_path, "gated", every_step=False)
    every, every_dir, every_replies = fly(tmp_path, "every", every_step=True)
    assert every.calls == STEPS
    assert gated.calls < STEPS / 10                              # 50 Hz rows, 50 Hz streams: ~1 step in 24
    assert (gated_dir / CSV_NAME).read_bytes() == (every_dir / CSV_NAME).read_bytes()
    assert len((gated_dir / CSV_NAME).read_text().splitlines()) == 1 + 63   # header + 50 Hz over 1.25 s
    frames = tlog_frames(gated)
    assert frames == tlog_frames(every) and len(frames) > 100
    events = [(e["time_s"], e["name"], e["value"]) for e in json.loads((gated_dir / RUN_NAME).read_text())["events"]]
    assert events == [(e["time_s"], e["name"], e["value"])
                      for e in json.loads((every_dir / RUN_NAME).read_text())["events"]]
    assert [n for _, n, _ in events] == ["SIM_WIND_SPD", "SIM_WIND_DIR", "SIM_WIND_SPD"]
    # the scenario's wind reached the plant at the same step: every reply to ArduPilot is the same
    assert gated_replies == every_replies
    assert any(b'"velocity_wind":[0.0,-4.0,0.0]' in r for r in gated_replies)


def test_gusts_make_monitoring_run_every_step(tmp_path):
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    plant = Plant(airframe)
    plant.warm_up()
    monitoring = CountingMonitoring(plant, port=0, params=["SIM_GUST_AMP=3"], log_dir=None, log=lambda s: None)
    link = ArduPilotJsonLink(airframe, port=0, log=lambda s: None)
    replies: list = []
    partner = arducopter(link.address[1], replies, 300)
    try:
        run_loop(plant, link, Pacer(None), max_steps=300, on_step=monitoring)
    finally:
        link.close()
        monitoring.close()
        partner.join(10)
    assert monitoring.calls == 300


@pytest.mark.parametrize("airframe_name", ["tricopter"])
def test_the_link_sends_what_the_plant_truth_holds(airframe_name):
    """run_loop hands the ArduPilot link the plant, not a Truth: the reply is the plant's state."""
    airframe = load_airframe(resolve_airframe_path(airframe_name))
    plant = Plant(airframe)
    plant.warm_up()
    link = ArduPilotJsonLink(airframe, port=0, log=lambda s: None)
    truths: list = []
    replies: list = []
    partner = arducopter(link.address[1], replies, 200)
    try:
        run_loop(plant, link, Pacer(None), max_steps=200, on_step=truths.append)
    finally:
        link.close()
        partner.join(10)
    last = json.loads(replies[-1])
    assert last["timestamp"] == pytest.approx(truths[-1].time_us * 1e-6, abs=1e-12)
    assert last["position"] == pytest.approx(list(truths[-1].position_ned_m), abs=1e-9)
    assert last["imu"]["accel_body"] == pytest.approx(list(truths[-1].specific_force_frd_m_s2), abs=1e-9)
    assert last["battery"]["voltage"] == pytest.approx(truths[-1].battery_voltage_v, abs=1e-9)


def test_the_monitoring_share_counts_cpu_time_not_a_preempted_wait():
    """LoopStats.monitoring_s: on_step timed on the loop's clock (the thread's CPU for `sitl run`) in
    one call of MONITORING_SAMPLE and scaled to all calls. An on_step that burns 2 ms of CPU and then
    sleeps 2 ms counts about 2 ms a call, and the link's share does not go negative or swallow it."""
    import time

    from sitl.daemon import MONITORING_SAMPLE

    airframe = load_airframe(resolve_airframe_path("quad_x"))
    plant = Plant(airframe)
    plant.warm_up()
    link = ArduPilotJsonLink(airframe, port=0, log=lambda s: None)
    replies: list = []
    steps = 60
    partner = arducopter(link.address[1], replies, steps)

    def on_step(truth):
        end = time.thread_time() + 0.002
        while time.thread_time() < end:
            pass
        time.sleep(0.002)

    try:
        stats = run_loop(plant, link, Pacer(None), max_steps=steps, on_step=on_step, clock=time.thread_time)
        partner.join(10)
    finally:
        link.close()
    assert stats.monitoring_calls == steps and stats.monitoring_sampled == -(-steps // MONITORING_SAMPLE)
    assert 0.0019 * steps < stats.monitoring_s < 0.0030 * steps
    assert 0.0 < stats.link_s < 0.001 * steps
