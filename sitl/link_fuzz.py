"""Byte-level fuzz of the daemon's three ports over real sockets on 127.0.0.1 (issue 13): the PX4
lockstep link, the ArduPilot JSON link and the monitoring link, each against the daemon loop in a
thread (plant, link, monitoring, as ``sitl run`` wires them).

Each hostile packet belongs to a class whose fate the protocol fixes, so the counts can be checked
exactly: sent = accepted + refused by reason. Between the hostile packets a well-behaved autopilot
keeps flying: it answers every step (PX4) or sends the next frame (ArduPilot); a *wrong state* is a
step that did not follow from its good frame alone (a sensor time or reply timestamp other than one
step on, a plant reset, a non-finite truth, a monitoring parameter that changed). At the end the
autopilot flies at full throttle: the vehicle must climb (``climbed_m``).

``tools/fuzz_links.py`` runs 10^6 packets per port; ``tests/test_fuzz_links.py`` about 10^5 in all.
"""
from __future__ import annotations

import json
import math
import os
import select
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.daemon import Pacer, make_link, run_loop  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.sensors import Home  # noqa: E402

MAGICS = (0xFD, 0xFE)


@dataclass
class FuzzReport:
    port: str
    sent: dict = field(default_factory=dict)          # class -> packets sent
    accepted: dict = field(default_factory=dict)      # what the daemon says it accepted
    refused: dict = field(default_factory=dict)       # what the daemon says it refused, by reason
    expected_refused: dict = field(default_factory=dict)
    crashes: int = 0
    wrong_states: int = 0
    climbed_m: float = 0.0
    wall_s: float = 0.0

    def count(self, kind: str, n: int = 1) -> None:
        self.sent[kind] = self.sent.get(kind, 0) + n

    @property
    def total_sent(self) -> int:
        return sum(self.sent.values())

    @property
    def adds_up(self) -> bool:
        return self.refused == self.expected_refused and sum(self.accepted.values()) + sum(
            self.refused_packets.values()) == self.total_sent

    @property
    def refused_packets(self) -> dict:
        """Refused counted in packets (noise is refused byte by byte, reported per datagram here)."""
        return {k: v for k, v in self.sent.items() if k not in self.accepted}

    def line(self) -> str:
        refused = ", ".join(f"{k} {v}" for k, v in sorted(self.refused.items()))
        return (f"{self.port}: sent {self.total_sent}, accepted {sum(self.accepted.values())}, refused "
                f"{sum(self.refused_packets.values())} ({refused}), crashes {self.crashes}, wrong states "
                f"{self.wrong_states}, counts {'add up' if self.adds_up else 'DO NOT ADD UP'}, climbed "
                f"{self.climbed_m:.1f} m, {self.wall_s:.1f} s")


def _noise(rng, n: int) -> bytes:
    """Random bytes that cannot start a MAVLink frame: pymavlink refuses each run of them as one
    "Bad prefix" (up to the next magic byte)."""
    b = rng.integers(0, 256, n, dtype=np.uint8)
    b[np.isin(b, MAGICS)] = 0x55
    return b.tobytes()


def _flip(rng, frame: bytes) -> bytes:
    """One bit flipped in the payload or CRC (the length stays): a frame whose CRC fails."""
    b = bytearray(frame)
    i = int(rng.integers(10, len(b)))
    b[i] ^= 1 << int(rng.integers(0, 8))
    return bytes(b)


class Daemon:
    """The daemon loop in a thread: plant, link, monitoring (sitl run's wiring), real sockets."""

    def __init__(self, autopilot: str, airframe: str, lockstep_timeout_s: float = 5.0):
        from sitl.monitoring import Monitoring

        self.airframe = load_airframe(resolve_airframe_path(airframe))
        home = Home()
        self.plant = Plant(self.airframe, home_altitude_m=home.alt_m)
        self.plant.warm_up()
        kw = dict(port=0, home=home, lockstep_timeout_s=lockstep_timeout_s) if autopilot == "px4" else dict(port=0)
        kw["plant"] = self.plant           # as sitl run builds it: the link's compiled exchange steps the plant
        self.lines: list[str] = []
        self.link = make_link(autopilot, self.airframe, log=self.lines.append, **kw)
        self.monitoring = Monitoring(self.plant, port=0, link=self.link, log_dir=None, log=self.lines.append)
        self.truths: list = []
        self.errors: list = []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        def on_step(truth):
            self.monitoring(truth)
            self.truths.append((truth.time_us, float(truth.position_ned_m[2]),
                                math.isfinite(sum(truth.position_ned_m.tolist() + truth.quaternion_wxyz.tolist()))))
            if len(self.truths) > 20000:
                del self.truths[:10000]
        try:
            run_loop(self.plant, self.link, Pacer(None), on_step=on_step)
        except Exception as e:        # a crash: counted by the caller
            self.errors.append(e)

    def close(self):
        """Stop the loop and its monitoring (again: nothing)."""
        self.link.close()
        self.thread.join(20.0)
        self.monitoring.close()


# --- PX4 -------------------------------------------------------------------------------------------
def fuzz_px4(daemon: Daemon, packets: int, seed: int = 1) -> FuzzReport:
    rng = np.random.default_rng(seed)
    rep = FuzzReport("px4")
    link = daemon.link
    sock = socket.create_connection(("127.0.0.1", link.transport.address[1]), timeout=10.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    queue: list = []
    t_start = time.monotonic()

    def controls(t, throttle):
        return mavlink.MAVLink_hil_actuator_controls_message(t, [throttle] * 16, 129, 1).pack(mav)

    def next_sensor(timeout_s=30.0):
        deadline = time.monotonic() + timeout_s
        while True:
            for i, m in enumerate(queue):
                if m.get_type() == "HIL_SENSOR":
                    extra = [x for x in queue[i + 1:] if x.get_type() == "HIL_SENSOR"]
                    del queue[:]
                    return m, extra
            if time.monotonic() > deadline:
                raise TimeoutError("no HIL_SENSOR")
            if select.select([sock], [], [], 0.5)[0]:
                data = sock.recv(1 << 16)
                if not data:
                    raise ConnectionError("daemon closed the connection")
                queue.extend(parser.parse_buffer(data) or [])

    sock.sendall(mavlink.MAVLink_heartbeat_message(0, 12, 0, 0, 0, 3).pack(mav))
    next_sensor(120.0)
    # engage lockstep (the link streams at real time until then): answer the newest sensor seen; the
    # link then waits for the answer to the newest it sent, which arrives in the next moments
    for _ in range(2):
        time.sleep(0.3)
        while select.select([sock], [], [], 0.0)[0]:
            queue.extend(parser.parse_buffer(sock.recv(1 << 16)) or [])
        m = max((x for x in queue if x.get_type() == "HIL_SENSOR"), key=lambda x: x.time_usec)
        queue.clear()
        if _ == 0:
            sock.sendall(controls(m.time_usec, 0.0))
            rep.count("good")
    answered = 0
    sent = 0
    climb_rounds = 400
    expected = {"future_time": 0, "stale_time": 0, "malformed_frame": 0, "bad_interval": 0}
    z0 = None
    while sent < packets or climb_rounds > 0:
        t = m.time_usec
        throttle = 0.0 if sent < packets else 1.0
        out = []
        previous = None
        for _ in range(int(rng.integers(1, 20)) if sent < packets else 0):
            kind = ("future", "stale", "corrupt", "noise", "interval")[int(rng.integers(0, 5))]
            if kind == "stale" and answered == 0:
                kind = "future"
            if kind == "future":
                out.append(controls(int(rng.integers(t + 1, 2 ** 64, dtype=np.uint64)), 1.0))
                expected["future_time"] += 1
            elif kind == "stale":
                out.append(controls(int(rng.integers(0, answered)), 1.0))
                expected["stale_time"] += 1
            elif kind == "corrupt":
                out.append(_flip(rng, controls(t, 1.0)))
                expected["malformed_frame"] += 1
            elif kind == "noise":
                out.append(_noise(rng, int(rng.integers(1, 64))))
                expected["malformed_frame"] += previous != "noise"       # one run with the noise before it
            else:
                bad = (0.4, -0.5, -2.0, float("nan"), 1e12, 0.999)[int(rng.integers(0, 6))]
                out.append(mavlink.MAVLink_command_long_message(0, 0, 511, 0, 115, bad, 0, 0, 0, 0, 0).pack(mav))
                expected["bad_interval"] += 1
            rep.count(kind)
            previous = kind
            sent += 1
        out.append(controls(t, throttle))
        rep.count("good")
        sock.sendall(b"".join(out))
        answered = t
        m, extra = next_sensor()
        if m.time_usec != t + 4000 or extra:
            rep.wrong_states += 1
        if sent >= packets:
            climb_rounds -= 1
            if z0 is None:
                z0 = daemon.truths[-1][1]
    sock.close()
    rep.wall_s = time.monotonic() - t_start
    time.sleep(0.2)
    s = link.stats
    rep.refused = {k: v for k, v in link.refusals().items()}
    rep.expected_refused = {k: v for k, v in expected.items() if v}
    adopted = s.actuator_messages - s.refused.get("future_time", 0) - s.refused.get("stale_time", 0)
    rep.accepted = {"good": adopted}
    rep.crashes = len(daemon.errors)
    rep.wrong_states += _truth_faults(daemon)
    rep.climbed_m = z0 - min(z for _, z, _ in daemon.truths[-400:]) if z0 is not None else 0.0
    return rep


def _truth_faults(daemon: Daemon) -> int:
    """Steps whose truth is not finite, or sim time that went back (a plant reset) after the first session."""
    times = [t for t, _, _ in daemon.truths]
    return sum(1 for _, _, ok in daemon.truths if not ok) + int(np.sum(np.diff(times) <= 0)) if times else 0


# --- ArduPilot -------------------------------------------------------------------------------------
def fuzz_ardupilot(daemon: Daemon, packets: int, seed: int = 2) -> FuzzReport:
    from mavlink_bridge.ardupilot_json import (MAGIC_16, MAX_FRAME_JUMP, RESTART_MAX_FRAME_COUNT,
                                               encode_servo_packet)

    rng = np.random.default_rng(seed)
    rep = FuzzReport("ardupilot")
    link = daemon.link
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(30.0)
    target = link.address
    rate = 1200
    t_start = time.monotonic()
    expected: dict = {}
    fc, sent, climb_frames = 0, 0, 1800
    last_reply = None
    z0 = None
    while sent < packets or climb_frames > 0:
        pwm = [1000] * 16 if sent < packets else [2000] * 16
        dups = 0
        for _ in range(int(rng.integers(1, 20)) if sent < packets and fc > 0 else 0):
            kind = ("size", "magic", "frame_rate", "frame_jump", "stale_frame", "resend")[int(rng.integers(0, 6))]
            if kind == "stale_frame" and fc - 1 <= RESTART_MAX_FRAME_COUNT + 1:
                kind = "frame_jump"
            if kind == "size":
                n = int(rng.integers(0, 120))
                data = bytes(rng.integers(0, 256, n if n not in (40, 72) else 41, dtype=np.uint8))
            elif kind == "magic":
                raw = bytearray(rng.integers(0, 256, 40, dtype=np.uint8).tobytes())
                if int.from_bytes(raw[:2], "little") == MAGIC_16:
                    raw[0] ^= 1
                data = bytes(raw)
            elif kind == "frame_rate":
                data = encode_servo_packet(0, fc, [2000] * 16)
            elif kind == "frame_jump":
                data = encode_servo_packet(rate, int(rng.integers(fc - 1 + MAX_FRAME_JUMP + 1, 2 ** 32)), [2000] * 16)
            elif kind == "stale_frame":
                data = encode_servo_packet(rate, int(rng.integers(RESTART_MAX_FRAME_COUNT + 1, fc - 1)), [2000] * 16)
            else:
                data = encode_servo_packet(rate, fc - 1, [2000] * 16)       # our reply was lost: answered again
                dups += 1
            if kind != "resend":
                expected[kind] = expected.get(kind, 0) + 1
            sock.sendto(data, target)
            rep.count(kind)
            sent += 1
        sock.sendto(encode_servo_packet(rate, fc, pwm), target)
        rep.count("good")
        replies = [sock.recv(65000) for _ in range(dups + 1)]
        if any(r != last_reply for r in replies[:-1]):
            rep.wrong_states += 1                                          # a resend that was not the last reply
        stamp = json.loads(replies[-1])["timestamp"]
        if abs(stamp - (fc + 1) / rate) > 1e-9 * (fc + 1) + 2e-6:
            rep.wrong_states += 1
        last_reply = replies[-1]
        fc += 1
        if sent >= packets:
            climb_frames -= 1
            if z0 is None:
                z0 = daemon.truths[-1][1]
    sock.close()
    rep.wall_s = time.monotonic() - t_start
    # the counts once the loop has stopped: a serving run (ardupilot_wire.serve_<level>) sends its last
    # reply before it returns and counts its steps, so a count read while it runs can be a step behind
    daemon.close()
    s = link.stats
    rep.refused = link.refusals()
    rep.expected_refused = expected
    rep.accepted = {"good": s.steps, "resend": s.resends}
    rep.crashes = len(daemon.errors)
    rep.wrong_states += _truth_faults(daemon) + s.resets
    rep.climbed_m = z0 - min(z for _, z, _ in daemon.truths[-1800:]) if z0 is not None else 0.0
    return rep


# --- monitoring ------------------------------------------------------------------------------------
def fuzz_monitor(daemon: Daemon, packets: int, seed: int = 3, batch: int = 100) -> FuzzReport:
    """Datagrams at the monitoring port: noise, corrupt frames, PARAM_SETs that must be refused (no such
    name, out of range, NaN), nonsense SET_MESSAGE_INTERVALs, reads; no parameter may change."""
    rng = np.random.default_rng(seed)
    rep = FuzzReport("monitor")
    mon = daemon.monitoring.monitor
    table = daemon.monitoring.table
    before = {n: table.value(n) for n in table.names}
    rows = table.describe()
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    s0 = (mon.stats.received, mon.stats.malformed, mon.stats.param_sets, mon.stats.param_refused)
    expect = {"received": 0, "malformed": 0, "param_refused": 0, "bad_interval": 0}
    r0 = mon.stats.refused.get("bad_interval", 0)
    t_start = time.monotonic()
    sent = 0
    while sent < packets:
        for _ in range(min(batch, packets - sent)):
            kind = ("noise", "corrupt", "param_set", "interval", "read")[int(rng.integers(0, 5))]
            if kind == "noise":
                data = _noise(rng, int(rng.integers(1, 80)))
                expect["malformed"] += 1
            elif kind == "corrupt":
                data = _flip(rng, mavlink.MAVLink_param_set_message(0, 0, b"SIM_WIND_SPD", 5.0, 9).pack(gcs))
                expect["malformed"] += 1
            elif kind == "param_set":
                row = rows[int(rng.integers(0, len(rows)))]
                value = (row["max"] + max(1.0, abs(row["max"])), row["min"] - max(1.0, abs(row["min"])),
                         float("nan"), -float("inf"))[int(rng.integers(0, 4))]
                name = row["name"] if rng.random() < 0.7 else "NO_" + "".join(
                    chr(c) for c in rng.integers(65, 91, int(rng.integers(1, 12))))
                data = mavlink.MAVLink_param_set_message(0, 0, name.encode(), value, 9).pack(gcs)
                expect["received"] += 1
                expect["param_refused"] += 1
            elif kind == "interval":
                bad = (0.4, -0.5, -2.0, float("nan"), 1e12)[int(rng.integers(0, 5))]
                data = mavlink.MAVLink_command_long_message(mon.sysid, 1, 511, 0, 30, bad, 0, 0, 0, 0, 0).pack(gcs)
                expect["received"] += 1
                expect["bad_interval"] += 1
            else:
                data = mavlink.MAVLink_param_request_read_message(mon.sysid, 1, b"", int(rng.integers(-1, 100))).pack(gcs)
                expect["received"] += 1
            sock.sendto(data, mon.endpoint)
            rep.count(kind)
            sent += 1
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            s = mon.stats
            if s.received - s0[0] >= expect["received"] and s.malformed - s0[1] >= expect["malformed"]:
                break
            try:
                while sock.recv(65536):
                    pass
            except BlockingIOError:
                pass
            time.sleep(0.001)
    sock.close()
    rep.wall_s = time.monotonic() - t_start
    s = mon.stats
    rep.refused = {"malformed": s.malformed - s0[1], "param_refused": s.param_refused - s0[3],
                   "bad_interval": s.refused.get("bad_interval", 0) - r0}
    rep.expected_refused = {k: v for k, v in expect.items() if k != "received"}
    # every parsed message was a read or one of the refused kinds; no PARAM_SET was applied
    reads = (s.received - s0[0]) - (s.param_refused - s0[3]) - rep.refused["bad_interval"] - (s.param_sets - s0[2])
    rep.accepted = {"read": reads}
    rep.crashes = len(daemon.errors) + int(not mon._thread.is_alive())
    rep.wrong_states = sum(1 for n, v in before.items() if table.value(n) != v and not (v != v))
    return rep
