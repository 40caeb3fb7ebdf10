"""Argument types of the ``sitl`` options: every number range-checked at parse time.

argparse turns the ``ArgumentTypeError`` of a type into ``error: argument --x: <message>`` and exit
status 2, so a nonsense value never gets as far as a traceback (or a compile). The ports a vehicle
instance derives from its number (PX4 TCP 4560+N and UDP 14560+N, ArduPilot UDP 9002+10N, the
monitoring link's 15600+N) are checked by :func:`check_instance_ports` once the autopilot is known.
"""
from __future__ import annotations

import argparse
import math
import os

PORT_MIN, PORT_MAX = 1, 65535
SPEED_MIN, SPEED_MAX = 0.01, 1000.0   # speed factor: 100x slower .. 1000x faster than the wall clock
COUNT_MAX = 64                        # `sitl run --count`: one process per vehicle


def _parse(text: str, kind, what: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None


def ranged_int(low: int, high: int | None = None, what: str = "an integer"):
    """An int type in [low, high] (high None: no upper bound)."""
    def parse(text: str) -> int:
        value = _parse(text, int, what)
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(
                f"{value}: expected {what} in {low}..{high}" if high is not None else f"{value}: expected {what} >= {low}")
        return value
    parse.__name__ = what          # argparse names the type in "invalid <name> value"
    parse.numeric = True
    return parse


def ranged_float(low: float, high: float, what: str = "a number", low_open: bool = False):
    """A finite float type in [low, high] ((low, high] with low_open)."""
    def parse(text: str) -> float:
        value = _parse(text, float, what)
        above = value > low if low_open else value >= low
        if not (math.isfinite(value) and above and value <= high):
            raise argparse.ArgumentTypeError(
                f"{text}: expected {what} in {'(' if low_open else '['}{low:g}, {high:g}]")
        return value
    parse.__name__ = what
    parse.numeric = True
    return parse


def cpu(text: str) -> int:
    """A CPU this process may run on (Linux affinity), for ``--cpu``."""
    value = _parse(text, int, "a CPU number")
    if not hasattr(os, "sched_getaffinity"):
        raise argparse.ArgumentTypeError("CPU affinity is not available on this system")
    allowed = sorted(os.sched_getaffinity(0))
    if value not in allowed:
        raise argparse.ArgumentTypeError(f"{value}: expected one of the CPUs this process may use, {allowed}")
    return value


cpu.numeric = True


def pin_to_cpu(number: int) -> None:
    """Every thread of this process on CPU ``number`` (Linux sets affinity a thread at a time; threads
    started later inherit it from the one that starts them)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {number})
        except ProcessLookupError:          # the thread ended meanwhile
            pass


def nonempty(text: str) -> str:
    """A path or name that is not empty (an empty path would mean the current folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a non-empty value")
    return text


def ipv4_host(text: str) -> str:
    """An IPv4 address to bind or send to (or ``localhost``): no name lookup, no surprise address."""
    import ipaddress
    if text == "localhost":
        return text
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an IPv4 address such as 127.0.0.1") from None


port = ranged_int(PORT_MIN, PORT_MAX, "a UDP/TCP port")
port_or_zero = ranged_int(0, PORT_MAX, "a UDP/TCP port (0: any free port)")
speed = ranged_float(SPEED_MIN, SPEED_MAX, "a speed factor")
count = ranged_int(1, COUNT_MAX, "a vehicle count")
instance = ranged_int(0, None, "an instance number")


def check_speed(value: float, name: str = "--speed") -> None:
    """The same range as the ``speed`` type, for a value from elsewhere (PX4_SIM_SPEED_FACTOR)."""
    if not (math.isfinite(value) and SPEED_MIN <= value <= SPEED_MAX):
        raise ValueError(f"{name} {value!r}: expected a speed factor in [{SPEED_MIN:g}, {SPEED_MAX:g}]")


def instance_ports(autopilot: str, udp: bool = False) -> dict[str, tuple[int, int]]:
    """The ports vehicle instance N uses by default, as (base, step): port = base + step N."""
    from mavlink_bridge.ardupilot_json import BASE_PORT as AP_BASE
    from mavlink_bridge.monitor import MONITOR_BASE_PORT
    from mavlink_bridge.px4 import TCP_BASE_PORT, UDP_BASE_PORT
    ports = {"the monitoring port 15600 + N": (MONITOR_BASE_PORT, 1)}
    if autopilot == "px4":
        ports["PX4's UDP port 14560 + N" if udp else "PX4's TCP port 4560 + N"] = \
            (UDP_BASE_PORT if udp else TCP_BASE_PORT, 1)
    else:
        ports["ArduPilot's JSON port 9002 + 10 N"] = (AP_BASE, 10)
    return ports


def max_instance(autopilot: str, udp: bool = False) -> int:
    """The highest instance whose every derived port is at most 65535 (PX4: and the link's limit)."""
    from mavlink_bridge.px4 import MAX_INSTANCE as PX4_MAX_INSTANCE
    top = min((PORT_MAX - base) // step for base, step in instance_ports(autopilot, udp).values())
    return min(top, PX4_MAX_INSTANCE) if autopilot == "px4" else top


def check_instance_ports(autopilot: str, first: int, count: int = 1, udp: bool = False) -> None:
    """ValueError naming the options if an instance from first to first + count - 1 derives a port
    above 65535."""
    last, top = first + count - 1, max_instance(autopilot, udp)
    if last <= top:
        return
    above = [f"{what} would be {base + step * last}, above {PORT_MAX}"
             for what, (base, step) in instance_ports(autopilot, udp).items() if base + step * last > PORT_MAX]
    given = f"--instance {first} --count {count}" if count > 1 else f"--instance {first}"
    raise ValueError(f"{given}: {'; '.join(above) or f'the {autopilot} link takes instances 0..{top}'}; expected "
                     f"{'--instance + --count - 1' if count > 1 else '--instance'} <= {top} with {autopilot}")
