"""MAVLink 2 signing on the monitoring link, with real pymavlink clients over UDP on 127.0.0.1: a signed
PARAM_SET is applied, an unsigned, wrongly signed or replayed one is refused, counted and reported;
a non-loopback --monitor-host needs a key; and nonsense SET_MESSAGE_INTERVAL values are DENIED."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavlink_bridge.monitor import signing_key, signing_timestamp  # noqa: E402
from sitl.monitoring import check_monitor_host, monitor_key  # noqa: E402
from test_monitor import Hover, command, drain, of  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KEY = signing_key("correct horse battery staple")


@pytest.fixture
def signed():
    h = Hover("quad_x", key=KEY)
    yield h
    h.close()


def client(h, key=None, sysid=255):
    """A pymavlink ground station; one with a key other than KEY still reads our (signed) stream."""
    port = h.monitoring.monitor.endpoint[1]
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=190)
    if key is not None:
        c.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None if key == KEY else lambda mav, i: True)
    c.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)   # unsigned is fine
    h.clients.append(c)
    h.step(1)
    assert c.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is not None
    return c


def param_set(c, name: str, value: float):
    c.mav.param_set_send(0, 0, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)


def test_signed_param_set_is_applied_and_our_stream_is_signed(signed):
    c = client(signed, KEY)
    param_set(c, "SIM_WIND_SPD", 3.0)
    reply = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
    assert reply.param_id == "SIM_WIND_SPD" and reply.param_value == pytest.approx(3.0)
    signed.step(1)
    assert signed.monitoring.table.value("SIM_WIND_SPD") == pytest.approx(3.0)
    assert c.mav.signing.goodsig_count > 0 and c.mav.signing.badsig_count == 0     # it checked our signatures
    assert signed.monitoring.monitor.stats.refused == {}


@pytest.mark.parametrize("key, reason", [(None, "unsigned"), (signing_key("wrong"), "bad_signature")])
def test_unsigned_or_wrongly_signed_state_changes_are_refused_and_reported(signed, key, reason):
    c = client(signed, key)
    drain(c)
    param_set(c, "SIM_WIND_SPD", 7.0)
    c.mav.command_long_send(signed.monitoring.monitor.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 30, -1,
                            0, 0, 0, 0, 0)
    signed.step(300)                                                      # 1.2 s: SYS_STATUS at 2 Hz
    msgs = drain(c)
    assert signed.monitoring.table.value("SIM_WIND_SPD") == 0.0
    assert of(msgs, "PARAM_VALUE") == [] and of(msgs, "COMMAND_ACK") == []
    assert len(of(msgs, "ATTITUDE")) > 50                                 # the stream was not switched off
    assert signed.monitoring.monitor.stats.refused == {reason: 2}
    texts = [t.text for t in of(msgs, "STATUSTEXT")]
    assert f"refused msg 23: {reason} (signing on)" in texts             # told once (1/s), about the first
    assert of(msgs, "SYS_STATUS")[-1].errors_count2 == 2
    assert any("refused message 23 from 127.0.0.1" in line and reason in line for line in signed.messages)
    # reading needs no signature
    c.mav.param_request_read_send(0, 0, b"SIM_WIND_SPD", -1)
    assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_value == 0.0


def test_a_replayed_signed_frame_is_refused(signed):
    c = client(signed, KEY)
    frame = c.mav.param_set_encode(0, 0, b"SIM_WIND_SPD", 4.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(c.mav)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", 0))
    for _ in range(2):
        raw.sendto(frame, signed.monitoring.monitor.endpoint)
    signed.step(5)
    deadline = 50
    while signed.monitoring.monitor.stats.param_sets + sum(signed.monitoring.monitor.stats.refused.values()) < 2 \
            and deadline:
        signed.step(5)
        deadline -= 1
    assert signed.monitoring.monitor.stats.param_sets == 1                # the first copy
    assert signed.monitoring.monitor.stats.refused == {"old_timestamp": 1}
    raw.close()


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_the_real_client_out(signed):
    """pymavlink stores a frame's timestamp before it checks the signature; the monitor must not."""
    forger = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    forger.signing.secret_key = signing_key("not the key")
    forger.signing.sign_outgoing = True
    forger.signing.link_id = 7
    forger.signing.timestamp = signing_timestamp() + 10 ** 10
    c = client(signed, KEY)
    c.mav.signing.link_id = 7                                              # the same stream as the forgery
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.sendto(forger.param_set_encode(0, 0, b"SIM_WIND_SPD", 9.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(forger),
               signed.monitoring.monitor.endpoint)
    raw.close()
    signed.step(5)
    param_set(c, "SIM_WIND_SPD", 2.0)
    assert c.recv_match(type="PARAM_VALUE", blocking=True, timeout=3).param_value == pytest.approx(2.0)
    assert signed.monitoring.monitor.stats.refused == {"bad_signature": 1}


def test_set_message_interval_nonsense_is_denied_and_leaves_the_stream_alone():
    h = Hover("quad_x")
    try:
        c = h.client()
        for value in (0.4, -0.5, -2, 0.999, float("nan"), 1e12):
            assert command(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, value).result == mavlink.MAV_RESULT_DENIED
        assert command(c, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 1).result == mavlink.MAV_RESULT_ACCEPTED
        for msg_id, expected in ((30, 20_000), (31, 1)):                    # ATTITUDE: its default kept
            c.mav.command_long_send(200, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0)
            while (m := c.recv_match(type="MESSAGE_INTERVAL", blocking=True, timeout=3)).message_id != msg_id:
                pass
            assert m.interval_us == expected
        drain(c)
        h.step(50)
        msgs = drain(c)
        assert len(of(msgs, "ATTITUDE")) == pytest.approx(10, abs=1)      # still streamed, at 50 Hz
    finally:
        h.close()


def test_key_sources_and_the_non_loopback_rule(tmp_path):
    f = tmp_path / "key"
    f.write_text("correct horse battery staple\nsecond line ignored\n")
    assert monitor_key(str(f), env={}) == KEY
    assert monitor_key(None, env={"SITL_MONITOR_KEY": "correct horse battery staple"}) == KEY
    assert monitor_key(None, env={}) is None
    (tmp_path / "empty").write_text("\n")
    for bad, text in ((tmp_path / "missing", "No such file"), (tmp_path / "empty", "no passphrase"),
                      (tmp_path, "Is a directory"), ("/dev/zero", "control characters")):
        with pytest.raises(ValueError, match=text) as e:
            monitor_key(str(bad), env={})
        assert str(bad) in str(e.value)
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        check_monitor_host(host, None, False)
    for host in ("0.0.0.0", "192.168.1.10", "::"):
        with pytest.raises(ValueError, match="--monitor-key-file"):
            check_monitor_host(host, None, False)
        check_monitor_host(host, KEY, False)
        check_monitor_host(host, None, True)


def test_sitl_run_refuses_a_public_monitor_host_without_a_key():
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "run", "--airframe", "quad_x", "--instance",
                        str(80 + os.getpid() % 15), "--monitor-port", "0", "--no-log", "--monitor-host", "0.0.0.0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT),
                                                                                      SITL_MONITOR_KEY=""))
    assert r.returncode == 2, r.stderr
    assert "--monitor-host 0.0.0.0: not a loopback address" in r.stderr and "Traceback" not in r.stderr
