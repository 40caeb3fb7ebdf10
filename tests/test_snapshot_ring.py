"""The snapshot ring (sitl/snapshots.py): unpaced beside PX4, a serving run goes on past the
monitoring's due times and the monitoring takes those steps from the ring afterwards. Flown with the
real Monitoring over real TCP (a PX4 stand-in answering every HIL_SENSOR) and UDP (a ground station
sending PARAM_SET) on 127.0.0.1: the truth log, the .tlog and the bytes to PX4 are those of a
monitoring called every step, a scenario event acts at its own step, and a PARAM_SET from the
monitoring link ends the run at the next step instead of waiting for the parameter poll."""
from __future__ import annotations

import json
import os
import socket
import threading
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.px4 import Px4Link  # noqa: E402
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.daemon import Pacer, run_loop  # noqa: E402
from sitl.monitoring import PARAM_POLL_US, Monitoring  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.sensors import Home, SensorConfig  # noqa: E402
from sitl.truth_log import CSV_NAME, RUN_NAME, TLOG_NAME  # noqa: E402

STEPS = 900                       # 3.6 s at 250 Hz
PARAM_AT = 612                    # the answer before which the ground station sets the wind (off the grids)


class Px4StandIn(threading.Thread):
    """Connects like PX4 and answers each HIL_SENSOR with armed HIL_ACTUATOR_CONTROLS at its
    time_usec (a take-off, then a hover with a slow tilt), recording every byte it receives. With
    ``monitor`` (the monitoring link), before answer PARAM_AT it sends SIM_WIND_SPD=6 to its UDP
    port, waits until the link has taken it, and notes that HIL_SENSOR's time."""

    def __init__(self, address, monitor=None):
        super().__init__(daemon=True)
        self.address, self.monitor = address, monitor
        self.received = bytearray()
        self.param_sent_us: int | None = None
        self.first_answer = threading.Event()
        self.error: BaseException | None = None
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def controls(self, k: int) -> list[float]:
        base = 0.85 if k < 300 else 0.6
        return [base + 0.02 * np.sin(0.013 * k + i) for i in range(16)]

    def run(self) -> None:
        parser = mavlink.MAVLink(None)
        k = 0
        try:
            with socket.create_connection(self.address, timeout=30) as sock, \
                    socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                while data := sock.recv(65536):
                    self.received += data
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() != "HIL_SENSOR":
                            continue
                        if k == PARAM_AT and self.monitor is not None:
                            gcs.sendto(mavlink.MAVLink_param_set_message(
                                200, 1, b"SIM_WIND_SPD", 6.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(self.mav),
                                self.monitor.endpoint)
                            self.param_sent_us = m.time_usec
                            deadline = time.monotonic() + 30
                            while not self.monitor.stats.param_sets and time.monotonic() < deadline:
                                time.sleep(0.01)
                            time.sleep(0.05)         # and called on_request after it
                        sock.sendall(mavlink.MAVLink_hil_actuator_controls_message(
                            m.time_usec, self.controls(k), mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1).pack(self.mav))
                        k += 1
                        self.first_answer.set()
        except (ConnectionResetError, BrokenPipeError):
            pass                          # the link closed with our last answer unread
        except BaseException as e:        # noqa: BLE001 - reported by the test
            self.error = e
            self.first_answer.set()


class LockstepMonitoring(Monitoring):
    """Its first call (after the first step) waits until the stand-in's first answer is in the
    socket: lockstep from the next step on, whatever the timing of the threads, so that two flights
    make the same steps (before lockstep the link steps on without waiting for PX4)."""

    px4: Px4StandIn

    def __call__(self, truth=None) -> None:
        if self._last_us is None:
            assert self.px4.first_answer.wait(30)
        super().__call__(truth)


def fly(tmp_path, name: str, every_step: bool, scenario: str = "", param: bool = False, rates=None,
        send_delay_s: float = 0.0):
    """A flight of STEPS; ``send_delay_s``: each packing of the streams takes that much longer (a
    monitoring writer thread falling behind the steps). ``monitoring.senders``: the threads that packed."""
    airframe = load_airframe(resolve_airframe_path("tricopter"))
    home = Home()
    plant = Plant(airframe, home_altitude_m=home.alt_m)
    plant.warm_up()
    link = Px4Link(airframe, port=0, home=home, utc_start_us=1_765_000_000_000_000, lockstep_timeout_s=5.0,
                   sensor_config=SensorConfig(magnetic_year=2026.9, seed=5), plant=plant, log=lambda s: None)
    scenario_file = None
    if scenario:
        scenario_file = tmp_path / f"{name}.scenario"
        scenario_file.write_text(scenario)
    monitoring = LockstepMonitoring(plant, port=0, home=home, link=link, scenario=scenario_file, log_dir=tmp_path / name,
                            log_rate_hz=50.0, rates=rates, log=lambda s: None)
    send, monitoring.senders = monitoring.monitor.send_streams, set()

    def timed_send(names, t, v):
        if names != ("HEARTBEAT",):       # not the receiver thread's wall-clock heartbeat
            monitoring.senders.add(threading.current_thread().name)
        time.sleep(send_delay_s)
        send(names, t, v)

    monitoring.monitor.send_streams = timed_send
    px4 = monitoring.px4 = Px4StandIn(link.transport.address, monitoring.monitor if param else None)
    runs: list[int] = []
    serve = link.exchange

    def counted(*args):
        r = serve(*args)
        runs.append(r if type(r) is int else 0)
        return r

    link.exchange = counted
    px4.start()
    try:
        on_step = (lambda truth: monitoring(truth)) if every_step else monitoring
        run_loop(plant, link, Pacer(None), max_steps=STEPS, on_step=on_step)
    finally:
        link.close()
        monitoring.close()
        px4.join(10)
    assert px4.error is None
    events = json.loads((monitoring.log_dir / RUN_NAME).read_text())["events"]
    return monitoring, px4, runs, link, events


def tlog_frames(monitoring) -> list[tuple[int, int, bytes]]:
    """(sim us, msgid, payload) of every frame but HEARTBEAT (also sent on the wall clock)."""
    log = monitoring.truth_log
    data, out, pos = (log.dir / TLOG_NAME).read_bytes(), [], 0
    while pos < len(data):
        stamp = int.from_bytes(data[pos:pos + 8], "big")
        n = data[pos + 9]
        frame = data[pos + 8:pos + 8 + 12 + n]
        pos += 8 + 12 + n
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        if msgid != 0:
            out.append((stamp - log.start_epoch_us, msgid, frame[10:10 + n]))
    return out


def test_the_ring_writes_what_a_monitoring_called_every_step_wrote(tmp_path):
    scenario = "1.0 SIM_WIND_SPD=5 SIM_WIND_DIR=45\n2.2002 SIM_WIND_SPD=0\n"
    ring, ring_px4, ring_runs, ring_link, ring_events = fly(tmp_path, "ring", False, scenario)
    every, every_px4, _, _, every_events = fly(tmp_path, "every", True, scenario)
    assert ring_link.snapshots.taken[0] >= 1
    capacity = ring_link.snapshots.capacity
    assert max(ring_runs) == capacity                       # past the 50 Hz due times, to a full ring
    assert len(ring_runs) < 2 * STEPS // capacity + 10      # not a run per due time (every 5th step)
    csv = (ring.log_dir / CSV_NAME).read_bytes()
    assert csv == (every.log_dir / CSV_NAME).read_bytes()
    assert len(csv.splitlines()) == 2 + 180     # header, the first step, then 50 Hz over 3.6 s
    frames = tlog_frames(ring)
    assert frames == tlog_frames(every) and len(frames) > 400
    assert [(e["time_s"], e["name"], e["value"]) for e in ring_events] == \
        [(e["time_s"], e["name"], e["value"]) for e in every_events]
    assert [round(e["time_s"] * 1e6) for e in ring_events] == [1_000_000, 1_000_000, 2_204_000]   # at their steps
    # the wind reached the plant at the same step: PX4 got the same bytes
    assert bytes(ring_px4.received) == bytes(every_px4.received)
    # with the ring, the streams were packed on the monitoring's writer thread, not the daemon's
    assert ring.senders == {"monitoring-writer"} and every.senders == {threading.current_thread().name}


def test_a_fault_reaches_the_streams_at_its_step_when_the_writer_lags(tmp_path):
    # ESC_INFO (motor failed flags, read from plant.faults when packed) at every due step; the
    # writer 2 ms behind for each of them, so that steps before the failure are still unsent when
    # the scenario fails the motor: they must go out as they were
    rates = {"ESC_INFO": 50.0}
    scenario = "1.0 SIM_MOT2_FAIL=1\n"
    ring, _, _, _, _ = fly(tmp_path, "ring", False, scenario, rates=rates, send_delay_s=0.002)
    every, _, _, _, _ = fly(tmp_path, "every", True, scenario, rates=rates)
    frames, expected = tlog_frames(ring), tlog_frames(every)
    # ESC_INFO's failure_flags (uint16[4] after time_usec, error_count[4] and counter in the wire order)
    flags = [(t, payload[26:34]) for t, msgid, payload in expected if msgid == 290]
    failed_from = min(t for t, f in flags if f != flags[0][1])
    assert len(flags) > 150 and failed_from == 1_000_000
    assert frames == expected


def test_a_param_set_ends_the_run_at_the_next_step(tmp_path):
    monitoring, px4, runs, link, events = fly(tmp_path, "param", False, param=True)
    (event,) = [e for e in events if e["name"] == "SIM_WIND_SPD"]
    assert event["value"] == 6.0 and event["source"] == "MAVLink PARAM_SET"
    # over TCP, PX4's time is the plant's (the connection's first HIL_SENSOR follows the first step):
    # the step answering the HIL_SENSOR at param_sent_us ends a step later, and the run ends there.
    # Or the parameter was taken at param_sent_us, by a monitoring call under way when it came
    event_us = round(event["time_s"] * 1e6)
    assert event_us in (px4.param_sent_us + link.step_us, px4.param_sent_us)
    assert max(runs) == link.snapshots.capacity        # the ring was in use: without the flag, up to 25 steps late
    assert monitoring.plant.wind_ned[0] != 0.0 or monitoring.plant.wind_ned[1] != 0.0


def test_a_stream_the_writer_cannot_send_is_said_once_and_costs_no_truth_log_row(tmp_path):
    airframe = load_airframe(resolve_airframe_path("tricopter"))
    plant = Plant(airframe)
    plant.warm_up()
    plant.reset()
    said: list[str] = []
    monitoring = Monitoring(plant, port=0, log_dir=tmp_path, log_rate_hz=50.0, log=said.append)

    def broken(names, t, v):
        if names != ("HEARTBEAT",):       # the receiver thread's wall-clock heartbeat goes on
            raise RuntimeError("no route")

    monitoring.monitor.send_streams = broken
    monitoring.wake_with(np.zeros(1, np.int64))          # as run_loop does while it keeps a ring
    for k in range(50):                                  # 50 steps of 4 ms: the first, then 50 Hz
        t = 4000 * (k + 1)
        if t >= monitoring.next_due_us:
            monitoring.take_snapshot(plant._buffer, t)
    monitoring.wake_with(None)
    monitoring.close()
    rows = (monitoring.log_dir / CSV_NAME).read_text().splitlines()[1:]
    assert [round(float(r.split(",")[0]), 3) for r in rows] == [0.004] + [round(0.02 * (k + 1), 3) for k in range(10)]
    assert [s for s in said if "cannot send or log" in s] == \
        ["monitoring: cannot send or log the step at t 0.004 s: RuntimeError: no route"]


def test_the_writer_backlog_is_bounded_when_the_writer_is_slow(tmp_path, monkeypatch):
    from sitl import monitoring as monitoring_module
    monkeypatch.setattr(monitoring_module, "WRITER_BACKLOG", 5)
    airframe = load_airframe(resolve_airframe_path("tricopter"))
    plant = Plant(airframe)
    plant.warm_up()
    plant.reset()
    monitoring = Monitoring(plant, port=0, log_dir=tmp_path, log_rate_hz=50.0, log=lambda s: None)
    write_row = monitoring.truth_log.write_row

    def slow_row(t, values):
        time.sleep(0.005)
        write_row(t, values)

    monitoring.truth_log.write_row = slow_row
    monitoring.wake_with(np.zeros(1, np.int64))
    backlog = []
    for k in range(200):                                 # 0.8 s: the first step, then 40 rows at 50 Hz
        t = 4000 * (k + 1)
        if t >= monitoring.next_due_us:
            monitoring.take_snapshot(plant._buffer, t)
            backlog.append(monitoring._writer._queue.qsize())
    monitoring.wake_with(None)
    monitoring.close()
    assert max(backlog) <= 5 + 1 and max(backlog) >= 5      # it filled up, and no further
    assert len((monitoring.log_dir / CSV_NAME).read_text().splitlines()) == 1 + 41   # nothing lost
