"""Vehicle instance numbers that nobody else on this machine is using, for flights side by side.

An instance N fixes every port of one vehicle (the daemon's autopilot link and monitoring port, the
autopilot's own ports, the ground-station port our client listens on) and its sysids. Two flights
may run side by side (pytest-xdist workers, `sitl campaign` workers, a user's own `sitl run`) only
if they share none of these. :func:`reserve` finds the first free N and holds it:

- every port of instance N is reserved by an exclusive ``flock`` on ``<lock dir>/<proto>-<port>.lock``
  (and the number itself on ``instance-<N>.lock``, for sysids and work folders). The kernel drops a
  lock when its holder exits, however it exits, so a killed test leaves nothing stale. Ports are
  locked one by one, not instances: PX4 instance N and ArduPilot instance M overlap on some ports
  (14560+N is also ArduPilot's GCS port 14550+10M for N = 10M - 10), and a port lock sees that.
- every port is also bind-checked on 127.0.0.1 (TCP and UDP as the owner uses it), which finds a
  daemon or autopilot started by hand, outside this scheme.

Ports per instance N (docs/monitoring.md "Why 15600 + N", px4-sitl-notes.md, ardupilot-sitl-notes.md):
PX4: TCP 4560+N (our daemon listens, PX4 connects), UDP 14560+N (simulator, UDP mode), 18570+N (its
GCS link), 14580+N (its API link), 14540+N (where its API link sends: our client), sysid N+1.
ArduPilot: UDP 9002+10N, 9003+10N, 9005+10N (JSON/SIM), 5501+10N (RC in), TCP 5760/5762/5763+10N
(serial ports), UDP 14550+10N (SERIAL0 as a UDP client to our ground station). Both: monitoring UDP
15600+N, sysid 200+N (unique for N < 55).
"""
from __future__ import annotations

import errno
import fcntl
import os
import socket
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

MONITOR_BASE_PORT = 15600
FIRST_INSTANCE, LAST_INSTANCE = 1, 54      # 0 is left to a user's own `sitl run`; sysids 200+N stay unique


def px4_ports(n: int) -> list[tuple[str, int]]:
    return [("tcp", 4560 + n), ("udp", 14560 + n), ("udp", 18570 + n), ("udp", 14580 + n), ("udp", 14540 + n),
            ("udp", MONITOR_BASE_PORT + n)]


def ardupilot_ports(n: int) -> list[tuple[str, int]]:
    b = 10 * n
    return [("udp", 9002 + b), ("udp", 9003 + b), ("udp", 9005 + b), ("udp", 5501 + b), ("tcp", 5760 + b),
            ("tcp", 5762 + b), ("tcp", 5763 + b), ("udp", 14550 + b), ("udp", MONITOR_BASE_PORT + n)]


PORTS = {"px4": px4_ports, "ardupilot": ardupilot_ports}


def lock_dir() -> Path:
    """Where the locks live: $SITL_LOCK_DIR, else <tmp>/sitl-instances (one per machine and user)."""
    path = Path(os.environ.get("SITL_LOCK_DIR") or Path(tempfile.gettempdir()) / f"sitl-instances-{os.getuid()}")
    path.mkdir(parents=True, exist_ok=True)
    return path


def port_is_free(proto: str, port: int, host: str = "127.0.0.1") -> bool:
    """True if this process could bind the port now (TCP as a listener with SO_REUSEADDR, as our
    daemon does, so a TIME_WAIT left by an earlier flight does not count as busy; UDP plainly)."""
    kind = socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, kind) as s:
        if proto == "tcp":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno in (errno.EADDRINUSE, errno.EACCES):
                return False
            raise
    return True


def _try_lock(path: Path):
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


@dataclass
class Reservation:
    """Instance N of one autopilot stack, held until release() (or the end of a with block)."""

    stack: str
    instance: int
    ports: list[tuple[str, int]]
    _fds: list[int] = field(default_factory=list, repr=False)

    @property
    def monitor_port(self) -> int:
        return MONITOR_BASE_PORT + self.instance

    def release(self) -> None:
        for fd in self._fds:
            os.close(fd)            # closing the descriptor drops its flock
        self._fds.clear()

    def __enter__(self) -> Reservation:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def reserve(stack: str, first: int = FIRST_INSTANCE, last: int = LAST_INSTANCE, count: int = 1) -> Reservation:
    """The first instance N in first..last such that no other holder has locked, and no other process
    has bound, the number or a port of any of N .. N + count - 1 (``sitl run --count``); raises
    RuntimeError naming what was busy when there is none."""
    if stack not in PORTS:
        raise ValueError(f"unknown autopilot stack {stack!r}: expected one of {sorted(PORTS)}")
    if count < 1:
        raise ValueError(f"count {count}: expected at least 1 instance")
    where = lock_dir()
    busy = []
    for n in range(first, last - count + 2):
        ports = [port for k in range(count) for port in PORTS[stack](n + k)]
        fds = []
        names = [f"instance-{n + k}" for k in range(count)] + [f"{proto}-{port}" for proto, port in ports]
        for name in names:
            fd = _try_lock(where / f"{name}.lock")
            if fd is None:
                break
            fds.append(fd)
        else:
            taken = [f"{proto} {port}" for proto, port in ports if not port_is_free(proto, port)]
            if not taken:
                return Reservation(stack, n, ports, fds)
            busy.append(f"{n}: {', '.join(taken)} in use")
        for fd in fds:
            os.close(fd)
    raise RuntimeError(f"no free {stack} instance in {first}..{last} (locks in {where}); "
                       f"bound by other processes: {'; '.join(busy) or 'none, all locked'}")
