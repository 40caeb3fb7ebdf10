"""Property-based tests (hypothesis) of everything that decodes outside input: the PX4 frame decoders
(compiled and pymavlink, and what the link adopts), the ArduPilot servo-packet decoder and link, the
monitoring PARAM protocol, and the airframe loader. Whatever the input: no exception other than the
documented one, counts that add up, and no state a real autopilot could not have caused."""
from __future__ import annotations

import copy
import math
import os
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge import ardupilot_wire as wire  # noqa: E402
from mavlink_bridge import px4_wire  # noqa: E402
from mavlink_bridge.ardupilot_json import (MAX_FRAME_JUMP, RESTART_MAX_FRAME_COUNT, ArduPilotJsonLink,  # noqa: E402
                                           MalformedPacket, ServoPacket, decode_servo_packet,
                                           encode_servo_packet)
from mavlink_bridge.monitor import MonitorLink  # noqa: E402
from mavlink_bridge.px4 import Px4Link  # noqa: E402
from sitl.airframe import AirframeError, load_airframe, parse_airframe, resolve_airframe_path  # noqa: E402
from sitl.plant import Plant  # noqa: E402
from sitl.sim_params import build_table  # noqa: E402
from sitl.wind import Wind  # noqa: E402
from conftest import airframe_data  # noqa: E402

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                         HealthCheck.too_slow])
floats32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
u64 = st.integers(0, 2 ** 64 - 1)


def actuator_frame(time_usec, controls, mode, flags, seq=0) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = seq
    return mavlink.MAVLink_hil_actuator_controls_message(time_usec, controls, mode, flags).pack(mav)


def fast_decode(frame: bytes):
    buf = np.frombuffer(frame, np.uint8)
    controls = np.zeros(16)
    end, t, mode, flags = px4_wire.decode_actuator_controls(buf, 0, len(frame), px4_wire.payload_buffer(), controls)
    return end, t & 0xFFFF_FFFF_FFFF_FFFF, mode, flags & 0xFFFF_FFFF_FFFF_FFFF, controls


# --- PX4 -----------------------------------------------------------------------------------------
@FAST
@given(u64, st.lists(floats32, min_size=16, max_size=16), st.integers(0, 255), u64, st.integers(0, 255))
def test_compiled_decoder_agrees_with_pymavlink_on_every_valid_frame(time_usec, controls, mode, flags, seq):
    frame = actuator_frame(time_usec, controls, mode, flags, seq)
    end, t, m, f, got = fast_decode(frame)
    ref = mavlink.MAVLink(None).parse_buffer(frame)[0]
    assert end == len(frame) and (t, m, f) == (ref.time_usec, ref.mode, ref.flags)
    np.testing.assert_array_equal(got, np.array(ref.controls, float))          # NaN where NaN


@FAST
@given(st.binary(max_size=120), st.integers(0, 119))
def test_compiled_decoder_takes_a_frame_only_when_pymavlink_agrees(prefix, flip):
    """Random bytes, or a real frame with one bit flipped: the compiled path takes nothing, or exactly
    the frame pymavlink also reads."""
    good = actuator_frame(123456, [0.5] * 16, 129, 1)
    for data in (prefix, bytes(b ^ (1 if i == flip % len(good) else 0) for i, b in enumerate(good)) + prefix):
        end, t, *_ = fast_decode(data)
        if end:
            parser = mavlink.MAVLink(None)
            ref = parser.parse_buffer(data[:end])
            assert ref and ref[0].get_type() == "HIL_ACTUATOR_CONTROLS" and ref[0].time_usec == t


@pytest.fixture(scope="module")
def px4_link():
    link = Px4Link(load_airframe(resolve_airframe_path("quad_x")), port=0, log=lambda s: None)
    yield link
    link.close()


frames = st.one_of(
    st.tuples(st.just("controls"), u64, st.lists(floats32, min_size=16, max_size=16), st.integers(0, 255)),
    st.tuples(st.just("bytes"), st.binary(max_size=64), st.none(), st.none()),
    st.tuples(st.just("interval"), floats32, st.none(), st.none()))


@FAST
@given(st.integers(4000, 10 ** 9), st.lists(frames, max_size=30), st.integers(1, 7))
def test_px4_link_never_adopts_a_control_it_did_not_ask_for(px4_link, sent_us, stream, cuts):
    link = px4_link
    link._new_session()
    link.stats.refused.clear()
    link._sent_time_us = sent_us
    px4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    data, valid = b"", []
    for kind, a, b, c in stream:
        if kind == "controls":
            t = a if a % 3 else sent_us - a % 100_000            # some in the window, many anywhere
            t = max(t, 0)
            data += mavlink.MAVLink_hil_actuator_controls_message(t, b, c, 1).pack(px4)
            valid.append(t)
        elif kind == "bytes":
            data += bytes(x for x in a if x not in (0xFD, 0xFE))   # noise that cannot start a frame
        else:
            data += mavlink.MAVLink_command_long_message(0, 0, 511, 0, 115, a, 0, 0, 0, 0, 0).pack(px4)
    before = link.stats.actuator_messages
    step = max(1, len(data) // cuts)
    for i in range(0, len(data), step):
        link._handle_bytes(data[i:i + step])
    adopted = [t for t in valid if t <= sent_us]
    adopted = [t for k, t in enumerate(adopted) if t >= max(adopted[:k], default=-1)]
    assert link.stats.actuator_messages - before == len(valid)
    refused = link.stats.refused
    assert len(adopted) + refused.get("future_time", 0) + refused.get("stale_time", 0) == len(valid)
    assert link._answered_time_us == (adopted[-1] if adopted else -1) <= sent_us
    throttle = link._controls.rotor_throttle
    assert np.all(np.isfinite(throttle)) and np.all((throttle >= 0) & (throttle <= 1))
    assert link._state_interval_us == 0 or 1 <= link._state_interval_us <= 60_000_000


# --- ArduPilot -----------------------------------------------------------------------------------
@FAST
@given(st.binary(max_size=100))
def test_servo_decoder_raises_only_malformed_packet(data):
    try:
        pkt = decode_servo_packet(data)
    except MalformedPacket as e:
        assert e.reason in ("size", "magic", "frame_rate")
        return
    assert isinstance(pkt, ServoPacket) and len(data) in (40, 72) and pkt.frame_rate_hz > 0
    assert encode_servo_packet(pkt.frame_rate_hz, pkt.frame_count, pkt.pwm_us) == data


@pytest.fixture(scope="module")
def ap_link():
    link = ArduPilotJsonLink(load_airframe(resolve_airframe_path("tricopter")), port=0)
    yield link
    link.close()


datagrams = st.one_of(
    st.tuples(st.integers(0, 2 ** 32 - 1), st.integers(0, 65535), st.lists(st.integers(0, 65535), min_size=16,
                                                                            max_size=16)),
    st.tuples(st.integers(-3, 3), st.integers(1, 2000), st.just([1000] * 16)),     # near the last frame
    st.binary(max_size=80))


@FAST
@given(st.lists(datagrams, max_size=40))
def test_ardupilot_link_counts_add_up_and_resets_only_on_a_restart(ap_link, stream):
    link = ap_link
    frames = link._lockstep                     # ardupilot_wire.LS_*, the link's frame bookkeeping
    frames[[wire.LS_LAST_FRAME, wire.LS_RATE_HZ, wire.LS_STEPS_AT_RATE]] = 1000, 1200, 0
    link.stats.malformed.clear(), link.stats.refused.clear()
    p0, s0, r0 = link.stats.packets, link.stats.steps, link.stats.resends
    for item in stream:
        last = int(frames[wire.LS_LAST_FRAME])
        if isinstance(item, bytes):
            data = item
        else:
            fc, rate, pwm = item
            fc = last + fc if -3 <= fc <= 3 else fc
            data = encode_servo_packet(rate, max(fc, 0), pwm)
        n = min(len(data), len(link._rx))       # what recvfrom_into(link._rx) leaves of the datagram
        link._rx[:n] = data[:n]
        req = link._handle(n, ("127.0.0.1", 1))
        if req is not None:
            assert req.dt_us > 0 and np.all(np.isfinite(req.commands.rotor_throttle))
            if req.reset:
                assert frames[wire.LS_LAST_FRAME] <= RESTART_MAX_FRAME_COUNT < last
            else:
                assert last < frames[wire.LS_LAST_FRAME] <= last + MAX_FRAME_JUMP
        else:
            assert frames[wire.LS_LAST_FRAME] == last
        link._reply_pending = False
    st_ = link.stats
    assert st_.packets - p0 + st_.malformed_total == len(stream)
    assert st_.packets - p0 == (st_.steps - s0) + (st_.resends - r0) + sum(st_.refused.values())


# --- monitoring PARAM protocol -------------------------------------------------------------------
@pytest.fixture(scope="module")
def monitor():
    airframe = load_airframe(resolve_airframe_path("quad_x"))
    plant = Plant(airframe)
    table = build_table(plant, Wind())
    link = MonitorLink(airframe, params=table, port=0)
    yield link, table
    link.close()


names = st.one_of(st.sampled_from(["SIM_WIND_SPD", "SIM_WIND_DIR", "SIM_MOT1_FAIL", "SIM_TURB", "NOPE"]),
                  st.binary(max_size=16))


@FAST
@given(st.lists(st.tuples(names, st.floats(width=32, allow_nan=True, allow_infinity=True)), max_size=20))
def test_param_set_of_anything_keeps_every_parameter_in_range(monitor, sets):
    link, table = monitor
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    before = (link.stats.param_sets, link.stats.param_refused, link.stats.malformed)
    for name, value in sets:
        raw = name.encode() if isinstance(name, str) else name
        link._datagram(mavlink.MAVLink_param_set_message(0, 0, raw, value, 9).pack(gcs), ("127.0.0.1", 9))
    table.apply_pending()
    after = (link.stats.param_sets, link.stats.param_refused, link.stats.malformed)
    assert sum(after) - sum(before) == len(sets)                     # each accepted, refused or malformed
    for row in table.describe():
        v = table.value(row["name"])
        assert math.isfinite(v) and row["min"] <= v <= row["max"], row


# --- airframe loader -----------------------------------------------------------------------------
toml_values = st.recursive(
    st.one_of(st.integers(-2 ** 63, 2 ** 63 - 1), st.floats(), st.text(max_size=8), st.booleans()),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)


@settings(max_examples=120, deadline=None)
@given(st.sampled_from(["tricopter", "quad_x", "hexa_x"]), st.data())
def test_airframe_loader_reports_any_damage_as_airframe_error_naming_file_and_key(name, data):
    tree = copy.deepcopy(airframe_data(name))
    section = data.draw(st.sampled_from(sorted(tree)))
    target = tree[section][0] if isinstance(tree[section], list) else tree[section]
    action = data.draw(st.sampled_from(["replace", "delete", "add", "section"]))
    key = data.draw(st.sampled_from(sorted(target))) if target else "x"
    if action == "replace":
        target[key] = data.draw(toml_values)
    elif action == "delete":
        target.pop(key, None)
    elif action == "add":
        target[data.draw(st.text(max_size=8))] = data.draw(toml_values)
    else:
        tree[section] = data.draw(toml_values)
    path = f"airframes/{name}-damaged.toml"
    try:
        parse_airframe(tree, path)
    except AirframeError as e:
        text = str(e)
        assert text.startswith(path) and e.problems
        for problem in e.problems:                                   # [section] or section(.[i]).key
            assert re.match(r"(\[|[a-z0-9_]+(\[\d+\])?\.)", problem), problem
