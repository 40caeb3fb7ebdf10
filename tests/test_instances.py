"""Instance reservation (sitl/instances.py): what another process holds or binds is never handed out."""
from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from sitl.instances import ardupilot_ports, px4_ports, reserve


@pytest.fixture(autouse=True)
def private_locks(tmp_path, monkeypatch):
    monkeypatch.setenv("SITL_LOCK_DIR", str(tmp_path / "locks"))


def test_the_ports_of_an_instance_are_the_autopilots_own():
    assert px4_ports(3) == [("tcp", 4563), ("udp", 14563), ("udp", 18573), ("udp", 14583), ("udp", 14543),
                            ("udp", 15603)]
    assert ardupilot_ports(2) == [("udp", 9022), ("udp", 9023), ("udp", 9025), ("udp", 5521), ("tcp", 5780),
                                  ("tcp", 5782), ("tcp", 5783), ("udp", 14570), ("udp", 15602)]


def test_two_reservations_never_share_a_port_or_a_number():
    with reserve("px4") as a, reserve("px4") as b, reserve("ardupilot") as c:
        assert len({a.instance, b.instance, c.instance}) == 3
        ports = [set(r.ports) for r in (a, b, c)]
        assert not (ports[0] & ports[1]) and not (ports[0] & ports[2]) and not (ports[1] & ports[2])
    with reserve("px4") as again:                 # released: the first number is free again
        assert again.instance == a.instance


def test_a_reservation_held_by_another_process_is_skipped(tmp_path):
    """A child process holds instance 1 (its locks die with it); we get another until it exits."""
    child = subprocess.Popen([sys.executable, "-c", "import sys; from sitl.instances import reserve; "
                              "r = reserve('px4'); print(r.instance, flush=True); sys.stdin.read()"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        held = int(child.stdout.readline())
        with reserve("px4") as mine:
            assert mine.instance != held
    finally:
        child.stdin.close()
        child.wait(30)
    with reserve("px4") as mine:
        assert mine.instance == held


def test_a_port_bound_outside_the_scheme_is_skipped():
    """Someone's own ArduPilot holds TCP 5770 + ... of the first instance: that instance is passed over;
    a PX4 instance whose API port is bound (UDP 14540 + N) likewise."""
    first = reserve("ardupilot")
    n = first.instance
    first.release()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as tcp, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        tcp.bind(("127.0.0.1", 5760 + 10 * n))
        tcp.listen()
        with reserve("ardupilot") as r:
            assert r.instance != n
        udp.bind(("127.0.0.1", 14540 + n))
        with reserve("px4") as r:
            assert r.instance != n


def test_none_free_says_what_was_busy():
    with reserve("px4", first=5, last=5):
        with pytest.raises(RuntimeError, match="no free px4 instance in 5..5"):
            reserve("px4", first=5, last=5)


def test_a_fleet_reservation_holds_consecutive_instances_that_no_one_else_gets():
    """`sitl run --count 3` needs N, N + 1, N + 2: all locked at once, and passed over when any is busy."""
    with reserve("ardupilot") as single:
        with reserve("ardupilot", count=3) as fleet:
            assert fleet.instance > single.instance
            assert set(fleet.ports) == {p for k in range(3) for p in ardupilot_ports(fleet.instance + k)}
            with reserve("ardupilot") as after:
                assert not fleet.instance <= after.instance <= fleet.instance + 2
    with pytest.raises(ValueError, match="count 0"):
        reserve("px4", count=0)
