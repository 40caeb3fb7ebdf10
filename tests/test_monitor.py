"""The monitoring MAVLink system over real UDP sockets on 127.0.0.1, read by a real pymavlink client:
telemetry against the plant's truth, message intervals, the PARAM protocol, malformed input, and
parameter changes that change the physics of a hovering vehicle."""
from __future__ import annotations

import math
import os
import socket
import struct

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge import monitor  # noqa: E402
from mavlink_bridge.esc_messages import ESC_INFO, ESC_STATUS  # noqa: E402
from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402
from sitl.monitoring import Monitoring  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.reference_controller import ReferenceController, VehicleState  # noqa: E402
from sitl.rotations import euler_from_quaternion  # noqa: E402
from sitl.sensors import Home, MapProjection  # noqa: E402
from sitl.trim import find_hover  # noqa: E402
from sitl.types import ActuatorCommands  # noqa: E402

DT_US = 4000


class Hover:
    """A plant hovering under the reference controller, with its Monitoring, stepped by hand."""

    def __init__(self, name: str, **kw):
        self.airframe = load_airframe(resolve_airframe_path(name))
        self.plant = Plant(self.airframe, home_altitude_m=Home().alt_m)
        trim = find_hover(self.airframe)
        self.plant.reset(trim.state)
        self.plant.drive_state[:, 0] = trim.rotor_speeds_rad_s
        self.setpoint = self.plant.truth().position_ned_m.copy()
        self.controller = ReferenceController(self.airframe)
        self.messages: list[str] = []
        kw.setdefault("log_dir", None)
        self.monitoring = Monitoring(self.plant, port=0, log=self.messages.append, **kw)
        self.truths: dict[int, object] = {}
        self.clients = []

    def client(self):
        port = self.monitoring.monitor.endpoint[1]
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self.clients.append(c)
        # the heartbeat registers us as a peer; wait for the link's first answer to be sure
        self.step(1)
        assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
        return c

    def commands(self, truth) -> ActuatorCommands:
        state = VehicleState(truth.position_ned_m, truth.velocity_ned_m_s, truth.quaternion_wxyz,
                             truth.angular_velocity_frd_rad_s)
        out = self.controller.update(state, self.setpoint, 0.0, DT_US * 1e-6)
        c = self.controller
        servos = c.servo_min + (out[c.servo_channels] + 1.0) / 2.0 * (c.servo_max - c.servo_min)
        return ActuatorCommands(out[c.motor_channels], servos)

    def step(self, n: int) -> None:
        for _ in range(n):
            self.plant.step(self.commands(self.plant.truth()), DT_US)
            truth = self.plant.truth()
            self.truths[truth.time_us] = truth
            self.monitoring(truth)

    def seconds(self, s: float) -> None:
        self.step(round(s * 1e6 / DT_US))

    def close(self):
        for c in self.clients:
            c.close()
        self.monitoring.close()


@pytest.fixture
def hover(request):
    h = Hover(request.param if hasattr(request, "param") else "tricopter")
    yield h
    h.close()


def drain(c) -> list:
    out = []
    while (m := c.recv_match(blocking=True, timeout=0.3)) is not None:
        out.append(m)
    return out


def of(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


def test_esc_messages_have_the_common_xml_byte_layout():
    mav = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    frame = ESC_STATUS(4, 123456789, [1000, -2, 3, 4], [11.1, 11.2, 11.3, 11.4], [1.5, 2.5, 3.5, 4.5]).pack(mav)
    assert frame[0] == 0xFD and frame[1] == 57 and int.from_bytes(frame[7:10], "little") == 291
    payload = frame[10:10 + 57]
    assert payload == struct.pack("<Q4i4f4fB", 123456789, 1000, -2, 3, 4, 11.1, 11.2, 11.3, 11.4, 1.5, 2.5, 3.5,
                                  4.5, 4)
    crc = mavutil.x25crc(frame[1:10 + 57])
    crc.accumulate(bytes([10]))               # ESC_STATUS CRC extra
    assert int.from_bytes(frame[-2:], "little") == crc.crc
    frame = ESC_INFO(0, 42, 7, 6, 0, 0b1101, [0, 64, 0, 0], [1, 2, 3, 4], [2500, 32767, 32767, 32767]).pack(mav)
    assert frame[1] == 46 and int.from_bytes(frame[7:10], "little") == 290
    assert frame[10:56] == struct.pack("<Q4IH4H4hBBBB", 42, 1, 2, 3, 4, 7, 0, 64, 0, 0, 2500, 32767, 32767, 32767,
                                       0, 6, 0, 0b1101)
    crc = mavutil.x25crc(frame[1:56])
    crc.accumulate(bytes([251]))              # ESC_INFO CRC extra
    assert int.from_bytes(frame[-2:], "little") == crc.crc


_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
           "uint32_t": (0, 2 ** 32 - 1), "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint64_t": (0, 2 ** 64 - 1)}


def _random_field(rng, kind: str, length: int):
    """A random value of one MAVLink field (zeros often: the trailing-zero cut must be exercised)."""
    def one():
        if rng.random() < 0.4:
            return 0.0 if kind == "float" else 0
        if kind == "float":
            return float(np.float32(rng.normal(0.0, 10.0 ** rng.integers(-3, 6))))
        lo, hi = _RANGES[kind]
        return int(rng.integers(lo, hi, endpoint=True, dtype=np.uint64 if kind == "uint64_t" else np.int64))
    if kind == "char":
        return bytes(rng.integers(65, 91, int(rng.integers(0, length + 1))).tolist())
    return [one() for _ in range(length)] if length else one()


@pytest.mark.parametrize("signed", [False, True])
def test_frame_writer_packs_the_bytes_pymavlink_packs(signed):
    """Every message the monitoring streams, 300 random field sets each: FrameWriter's frame from the
    values in wire order equals pymavlink's MAVLink_message.pack of the same values, signed or not."""
    from mavlink_bridge.frame_writer import FrameWriter

    rng = np.random.default_rng(7)
    ours, theirs = (mavlink.MAVLink(None, srcSystem=201, srcComponent=1) for _ in range(2))
    if signed:
        for mav in (ours, theirs):
            mav.signing.secret_key = monitor.signing_key("frames")
            mav.signing.sign_outgoing = True
            mav.signing.link_id = 3
            mav.signing.timestamp = 123456789
    writer = FrameWriter(ours)
    streamed = [mavlink.mavlink_map[monitor.MESSAGE_IDS[name]] for name in monitor.DEFAULT_RATES_HZ]
    for cls in streamed:
        layout = writer.layout(cls)
        for _ in range(300):
            kinds = dict(zip(cls.fieldnames, cls.fieldtypes))          # pymavlink: declared order
            fields = {name: _random_field(rng, kinds[name], length)     # ... array lengths: wire order
                      for name, length in zip(cls.ordered_fieldnames, cls.array_lengths)}
            msg = cls(*(fields[n] for n in cls.fieldnames))
            expected = msg.pack(theirs)
            theirs.seq = (theirs.seq + 1) % 256
            wire = []
            for name in cls.ordered_fieldnames:
                value = fields[name]
                wire += value if isinstance(value, list) else [value]
            assert writer.frame(layout, *wire) == expected, cls.msgname
            assert ours.seq == theirs.seq
    assert ours.signing.timestamp == theirs.signing.timestamp


def test_every_streamed_message_matches_the_truth(hover):
    c = hover.client()
    start = max(hover.truths)
    hover.seconds(1.0)
    msgs = drain(c)
    proj = MapProjection(Home().lat_deg, Home().lon_deg)
    hb = of(msgs, "HEARTBEAT")
    assert hb and hb[0].type == mavlink.MAV_TYPE_TRICOPTER and hb[0].autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    assert hb[0].get_srcSystem() == 200 and hb[0].get_srcComponent() == 1
    assert any(h.system_status == mavlink.MAV_STATE_ACTIVE for h in hb)          # airborne
    att = of(msgs, "ATTITUDE")
    assert len(att) == pytest.approx(50, abs=1)                      # 50 Hz of sim time
    for m in att:
        tr = hover.truths[m.time_boot_ms * 1000]
        assert [m.roll, m.pitch, m.yaw] == pytest.approx(euler_from_quaternion(tr.quaternion_wxyz), abs=1e-6)
        assert [m.rollspeed, m.pitchspeed, m.yawspeed] == pytest.approx(tr.angular_velocity_frd_rad_s, abs=1e-6)
    for m in of(msgs, "ATTITUDE_QUATERNION"):
        tr = hover.truths[m.time_boot_ms * 1000]
        assert [m.q1, m.q2, m.q3, m.q4] == pytest.approx(tr.quaternion_wxyz, abs=1e-6)
    lp = of(msgs, "LOCAL_POSITION_NED")
    assert len(lp) == pytest.approx(25, abs=1)
    for m in lp:
        tr = hover.truths[m.time_boot_ms * 1000]
        assert [m.x, m.y, m.z] == pytest.approx(tr.position_ned_m, abs=1e-5)
        assert [m.vx, m.vy, m.vz] == pytest.approx(tr.velocity_ned_m_s, abs=1e-5)
    for m in of(msgs, "GLOBAL_POSITION_INT"):
        tr = hover.truths[m.time_boot_ms * 1000]
        lat, lon = proj.reproject(*tr.position_ned_m[:2])
        assert m.lat == round(lat * 1e7) and m.lon == round(lon * 1e7)
        assert m.alt == pytest.approx(tr.altitude_amsl_m * 1000, abs=1) and m.alt > 480_000
        assert m.relative_alt == pytest.approx(-tr.position_ned_m[2] * 1000, abs=1)
        assert [m.vx, m.vy, m.vz] == pytest.approx(tr.velocity_ned_m_s * 100, abs=1)
        hdg = math.degrees(euler_from_quaternion(tr.quaternion_wxyz)[2]) * 100
        assert 0 <= m.hdg < 36000 and abs((m.hdg - hdg + 18000) % 36000 - 18000) <= 1
    # untimed messages: the truth of the ATTITUDE sent just before them in the same step
    now = None
    batteries = 0
    sys_status = []
    for m in msgs:
        if m.get_type() == "ATTITUDE":
            now = hover.truths[m.time_boot_ms * 1000]
            for s in sys_status:             # SYS_STATUS goes out just before ATTITUDE in its step
                assert s.voltage_battery == pytest.approx(now.battery_voltage_v * 1000, abs=1)
                assert s.current_battery == pytest.approx(now.battery_current_a * 100, abs=1)
                assert s.battery_remaining == round(now.battery_soc * 100)
            sys_status.clear()
        elif m.get_type() == "BATTERY_STATUS" and now is not None:
            batteries += 1
            assert m.voltages[0] == pytest.approx(now.battery_voltage_v * 1000, abs=1) and m.voltages[1] == 65535
            assert m.current_battery == pytest.approx(now.battery_current_a * 100, abs=1) and m.current_battery > 0
            assert m.current_consumed == round(now.battery_consumed_mah)
            assert m.battery_remaining == round(now.battery_soc * 100)
            assert m.energy_consumed >= 0 and m.type == mavlink.MAV_BATTERY_TYPE_LIPO
        elif m.get_type() == "SYS_STATUS":
            sys_status.append(m)
    assert batteries >= 4
    esc = of(msgs, "ESC_STATUS")
    assert len(esc) == pytest.approx(10, abs=1)
    for m in esc:
        tr = hover.truths[m.time_usec]
        assert m.index == 0
        assert m.rpm[:3] == [round(w * 60 / (2 * math.pi)) for w in tr.rotor_speed_rad_s] and m.rpm[3] == 0
        assert m.rpm[0] > 1000
        assert m.voltage[:3] == pytest.approx([tr.battery_voltage_v] * 3, rel=1e-6)
        assert m.current[:3] == pytest.approx(tr.motor_current_a, rel=1e-5)
    info = of(msgs, "ESC_INFO")
    assert info and info[0].count == 3 and info[0].info == 0b111 and info[0].failure_flags == [0, 0, 0, 0]
    tilt = of(msgs, "NAMED_VALUE_FLOAT")
    assert tilt and all(m.name == "SRV1_DEG" for m in tilt)
    for m in tilt:
        assert m.value == pytest.approx(math.degrees(hover.truths[m.time_boot_ms * 1000].servo_angle_rad[0]), abs=1e-4)
    for m in of(msgs, "WIND_COV"):
        assert [m.wind_x, m.wind_y, m.wind_z] == pytest.approx(hover.truths[m.time_usec].wind_ned_m_s, abs=1e-6)
    assert min(m.time_boot_ms for m in att) * 1000 >= start


def command(c, cmd, *params, target=200, timeout=3.0):
    c.mav.command_long_send(target, 1, cmd, 0, *(list(params) + [0] * (7 - len(params))))
    while (ack := c.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout)) is not None and ack.command != cmd:
        pass
    return ack


def test_set_message_interval_changes_the_rates(hover):
    c = hover.client()
    ack = command(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 100_000)        # ATTITUDE at 10 Hz
    assert ack.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert ack.target_system == 255
    assert command(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, -1).result == mavlink.MAV_RESULT_ACCEPTED
    assert command(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 147, 0).result == mavlink.MAV_RESULT_ACCEPTED
    drain(c)
    hover.seconds(1.0)
    msgs = drain(c)
    assert len(of(msgs, "ATTITUDE")) == pytest.approx(10, abs=1)
    assert of(msgs, "LOCAL_POSITION_NED") == []
    assert len(of(msgs, "BATTERY_STATUS")) == pytest.approx(5, abs=1)                # default restored
    c.mav.command_long_send(200, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 30, 0, 0, 0, 0, 0, 0)
    interval = c.recv_match(type="MESSAGE_INTERVAL", blocking=True, timeout=3)
    assert interval.message_id == 30 and interval.interval_us == 100_000
    assert command(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 999, 1000).result == mavlink.MAV_RESULT_DENIED
    assert command(c, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_UNSUPPORTED
    # REQUEST_MESSAGE of a stream that is off: sent once, at the next step
    assert command(c, mavlink.MAV_CMD_REQUEST_MESSAGE, 32).result == mavlink.MAV_RESULT_ACCEPTED
    drain(c)
    hover.step(3)
    assert len(of(drain(c), "LOCAL_POSITION_NED")) == 1
    # a command for another system gets no answer
    assert command(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20_000, target=1, timeout=0.5) is None


def test_param_protocol_lists_reads_sets_and_refuses(hover):
    c = hover.client()
    table = hover.monitoring.table
    c.mav.param_request_list_send(200, 1)
    values = []
    while len(values) < len(table) and (m := c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)):
        values.append(m)
    assert [m.param_id for m in values] == table.names
    assert [m.param_index for m in values] == list(range(len(table)))
    assert {m.param_count for m in values} == {len(table)}
    assert {m.param_type for m in values} == {mavlink.MAV_PARAM_TYPE_REAL32}
    c.mav.param_request_read_send(200, 1, b"SIM_PROP2_CT", -1)
    m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
    assert m.param_id == "SIM_PROP2_CT" and m.param_value == 1.0 and m.param_index == table.index("SIM_PROP2_CT")
    c.mav.param_request_read_send(200, 1, b"", 3)
    assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_id == table.names[3]
    # in range: accepted and applied at the next step
    c.mav.param_set_send(200, 1, b"SIM_PROP2_CT", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
    m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
    assert m.param_id == "SIM_PROP2_CT" and m.param_value == 0.5
    hover.step(1)
    assert hover.plant.faults.propeller_thrust_scale[1] == 0.5
    assert any("SIM_PROP2_CT = 0.5 (MAVLink PARAM_SET)" in t for t in hover.messages)
    # out of range: refused with the old value and a reason
    c.mav.param_set_send(200, 1, b"SIM_PROP2_CT", 1.5, mavlink.MAV_PARAM_TYPE_REAL32)
    m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
    assert m.param_id == "SIM_PROP2_CT" and m.param_value == 0.5
    text = c.recv_match(type="STATUSTEXT", blocking=True, timeout=3)
    assert text.severity == mavlink.MAV_SEVERITY_WARNING and "outside [0, 1]" in text.text
    c.mav.param_set_send(200, 1, b"SIM_MOT1_FAIL", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_value == 0.0
    assert "not a whole number" in c.recv_match(type="STATUSTEXT", blocking=True, timeout=3).text
    c.mav.param_set_send(200, 1, b"SIM_NOPE", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert "no parameter 'SIM_NOPE'" in c.recv_match(type="STATUSTEXT", blocking=True, timeout=3).text
    hover.step(1)
    assert hover.plant.faults.propeller_thrust_scale[1] == 0.5 and not hover.plant.faults.motor_failed.any()
    # for another system: ignored
    c.mav.param_set_send(1, 1, b"SIM_PROP2_CT", 0.7, mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5) is None
    stats = hover.monitoring.monitor.stats
    assert stats.param_sets == 1 and stats.param_refused == 3


def test_malformed_datagrams_are_counted_and_dropped(hover):
    c = hover.client()
    endpoint = hover.monitoring.monitor.endpoint
    good = mavlink.MAVLink(None, srcSystem=255, srcComponent=190).param_request_read_encode(
        200, 1, b"SIM_WIND_SPD", -1).pack(mavlink.MAVLink(None, srcSystem=255))
    corrupt = bytearray(good)
    corrupt[12] ^= 0xFF
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.settimeout(3)
    try:
        for junk in (b"not mavlink at all", good[:-4], bytes(corrupt), b"\xfd"):
            raw.sendto(junk, endpoint)
        raw.sendto(good, endpoint)
        parser = mavlink.MAVLink(None)
        answer = None
        while answer is None:                  # the answer goes to the asker; then the stream follows
            for m in parser.parse_buffer(raw.recv(4096)) or []:
                if m.get_type() == "PARAM_VALUE":
                    answer = m
    finally:
        raw.close()
    assert answer.param_id == "SIM_WIND_SPD"
    assert hover.monitoring.monitor.stats.malformed == 4
    hover.step(10)                             # the link still streams
    assert c.recv_match(type="ATTITUDE", blocking=True, timeout=2) is not None


@pytest.mark.parametrize("hover", ["quad_x"], indirect=True)
def test_param_set_wind_pushes_the_hovering_quad_downwind(hover):
    c = hover.client()
    hover.seconds(1.0)
    calm = hover.plant.truth().position_ned_m.copy()
    c.mav.param_set_send(200, 1, b"SIM_WIND_SPD", 8.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_value == 8.0
    north, pitch = [], []
    for _ in range(750):                       # 3 s
        hover.step(1)
        t = hover.plant.truth()
        north.append(t.position_ned_m[0] - calm[0])
        pitch.append(euler_from_quaternion(t.quaternion_wxyz)[1])
    assert hover.plant.truth().wind_ned_m_s == pytest.approx([-8.0, 0.0, 0.0])
    assert min(north) < -0.3                   # wind from the north pushes it south
    assert np.degrees(np.mean(pitch[-250:])) < -3.0     # and it leans into the wind (nose down) to hold


@pytest.mark.parametrize("hover", ["quad_x"], indirect=True)
def test_param_set_failed_motor_makes_the_quad_lose_attitude(hover):
    c = hover.client()
    hover.seconds(0.5)
    c.mav.param_set_send(200, 1, b"SIM_MOT1_FAIL", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_value == 1.0
    drain(c)
    tilt = []
    for _ in range(375):                       # 1.5 s
        hover.step(1)
        q = hover.plant.truth().quaternion_wxyz
        tilt.append(math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (q[1] ** 2 + q[2] ** 2))))))
    assert max(tilt) > 30.0
    assert hover.plant.truth().rotor_speed_rad_s[0] < 0.05 * hover.plant.truth().rotor_speed_rad_s[1]
    info = of(drain(c), "ESC_INFO")
    assert info and info[-1].failure_flags[0] == 64 and info[-1].info == 0b1110


def test_two_instances_side_by_side_have_their_own_ports_and_sysids(sitl_instances):
    a = load_airframe(resolve_airframe_path("quad_x"))
    first = sitl_instances.free("ardupilot", count=2)
    vehicles = [Monitoring(Plant(a), instance=n, log_dir=None, log=lambda s: None) for n in (first, first + 1)]
    try:
        assert [v.monitor.endpoint for v in vehicles] == [("127.0.0.1", 15600 + first), ("127.0.0.1", 15601 + first)]
        for n, v in zip((first, first + 1), vehicles):
            c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{15600 + n}", source_system=255)
            c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)     # idle heartbeat, wall clock
            v.plant.step(ActuatorCommands.idle(4, 0), DT_US)
            v(v.plant.truth())
            assert hb.get_srcSystem() == monitor.default_sysid(n) and hb.type == mavlink.MAV_TYPE_QUADROTOR
            c.close()
    finally:
        for v in vehicles:
            v.close()


def test_port_and_sysid_rules():
    assert monitor.default_port(3) == 15603 and monitor.default_sysid(3) == 203
    assert monitor.default_sysid(54) == 254 and monitor.default_sysid(55) == 200 and monitor.default_sysid(400) == 215
    taken = {14550, 14551} | set(range(14540, 14550))
    for n in range(256):
        taken |= {4560 + n, 14560 + n, 14580 + n, 18570 + n}                          # PX4
        taken |= {p + 10 * n for p in (5760, 5762, 5763, 5501, 9002, 9003, 9005)}    # ArduPilot
    assert not taken & {monitor.default_port(m) for m in range(256)}
    with pytest.raises(ValueError, match="sysid 255"):
        monitor.check_identity(255, 15600)
    with pytest.raises(ValueError, match="MESSAGE=HZ"):
        monitor.parse_rates(["ATTITUDES=5"])
    assert monitor.parse_rates(["attitude=100", "WIND_COV=0"]) == {"ATTITUDE": 100.0, "WIND_COV": 0.0}


def test_daemon_subprocess_is_watched_and_perturbed_while_arducopter_flies(tmp_path, sitl_instances):
    """`python -m sitl.daemon` as a real process with the fake ArduCopter flying it: the monitoring
    link streams the truth under sysid 200 + N on 15600 + N, a PARAM_SET in flight and a scenario
    event change the wind, and the run leaves its truth log."""
    import json
    import signal
    import subprocess
    import sys
    import threading
    from pathlib import Path

    from mavlink_bridge.ardupilot_json import ardupilot_port
    from mavlink_bridge.fake_ardupilot import FakeArduPilot
    from sitl.ardupilot_params import parm_path, read_parm
    from sitl.truth_log import read_csv

    root = Path(__file__).resolve().parent.parent
    n = sitl_instances.free("ardupilot")
    scenario = tmp_path / "gust.txt"
    scenario.write_text("4.0 SIM_WIND_DIR=90\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.daemon", "--airframe", "quad_x", "--autopilot", "ardupilot", "--instance", str(n),
         "--log-dir", str(tmp_path / "runs"), "--param", "SIM_WIND_SPD=1", "--scenario", str(scenario)],
        cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    try:
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{monitor.default_port(n)}", source_system=255)
        hb = None
        for _ in range(60):                      # the daemon needs a few seconds to start
            c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if (hb := c.recv_match(type="HEARTBEAT", blocking=True, timeout=1)) is not None:
                break
        assert hb is not None and hb.get_srcSystem() == monitor.default_sysid(n)
        params = read_parm(parm_path(load_airframe(resolve_airframe_path("quad_x"))).read_text())
        ap = FakeArduPilot(params, ("127.0.0.1", ardupilot_port(n)), frame_rate_hz=400)
        flight = {}
        thread = threading.Thread(target=lambda: flight.update(
            record=ap.fly(altitude_m=2.0, hold_s=3.0, climb_m_s=1.0, descent_m_s=1.0, timeout_s=40.0)))
        thread.start()
        heights, sent = [], False
        while thread.is_alive():
            m = c.recv_match(blocking=True, timeout=0.5)
            if m is None:
                continue
            if m.get_type() == "LOCAL_POSITION_NED":
                heights.append(-m.z)
                if m.time_boot_ms > 3000 and not sent:
                    c.mav.param_set_send(monitor.default_sysid(n), 1, b"SIM_WIND_SPD", 3.0, mavlink.MAV_PARAM_TYPE_REAL32)
                    sent = True
        thread.join()
        ap.close()
        assert "record" in flight and sent
        assert max(heights) - min(heights) == pytest.approx(2.0, abs=0.4)      # watched it climb to 2 m
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert f"monitoring: MAVLink sysid {monitor.default_sysid(n)} on udp:127.0.0.1:{15600 + n}" in out
    (log_dir,) = (tmp_path / "runs").iterdir()
    events = json.loads((log_dir / "run.json").read_text())["events"]
    assert [(e["name"], e["value"], e["source"]) for e in events] == [
        ("SIM_WIND_SPD", 1.0, "command line"), ("SIM_WIND_SPD", 3.0, "MAVLink PARAM_SET"),
        ("SIM_WIND_DIR", 90.0, f"{scenario}:1")]
    d = read_csv(log_dir / "truth.csv")
    t = d["time_s"]
    assert np.allclose(d["wind_n_m_s"][t < 2.5], -1.0) and np.allclose(d["wind_e_m_s"][t < 2.5], 0.0, atol=1e-9)
    assert np.allclose(d["wind_e_m_s"][t > 4.1], -3.0)
    assert mavutil.mavlink_connection(str(log_dir / "monitor.tlog")).recv_match(type="ESC_STATUS") is not None


def test_monitor_out_streams_to_a_fixed_address_without_being_asked():
    """--monitor-out 127.0.0.1:P: a ground station listening there (QGC on 14550) gets the stream."""
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(3)
    h = Hover("quad_x", targets=[listener.getsockname()])
    try:
        h.step(5)
        parser = mavlink.MAVLink(None)
        kinds = set()
        while "ATTITUDE" not in kinds:
            kinds |= {m.get_type() for m in parser.parse_buffer(listener.recv(4096)) or []}
        assert "HEARTBEAT" in kinds
    finally:
        h.close()
        listener.close()
