"""The libc calls of the compiled serving loops (ardupilot_wire.serve_<level>, px4_exchange.serve_<level>).

Declared by name with ``numba.types.ExternalFunction``: numba caches a call to a named external
symbol (it would not cache one through a ctypes pointer), and the dynamic linker gives it the
process's own libc. Constants are Linux's (x86-64 and aarch64 alike).
"""
from __future__ import annotations

from numba import njit, types

recvfrom = types.ExternalFunction("recvfrom", types.intp(types.intc, types.voidptr, types.uintp, types.intc,
                                                         types.voidptr, types.voidptr))
sendto = types.ExternalFunction("sendto", types.intp(types.intc, types.voidptr, types.uintp, types.intc,
                                                     types.voidptr, types.uint32))
recv = types.ExternalFunction("recv", types.intp(types.intc, types.voidptr, types.uintp, types.intc))
send = types.ExternalFunction("send", types.intp(types.intc, types.voidptr, types.uintp, types.intc))
poll = types.ExternalFunction("poll", types.intc(types.voidptr, types.uintp, types.intc))
clock_gettime = types.ExternalFunction("clock_gettime", types.intc(types.intc, types.voidptr))

SOCKADDR_IN_SIZE = 16                  # struct sockaddr_in
CLOCK_MONOTONIC = 1                    # <time.h>: read in user space (vDSO), cheap
CLOCK_THREAD_CPUTIME_ID = 3            # a system call (1.5 us on a VM): sample it
POLLIN = 0x001                         # <poll.h>
MSG_DONTWAIT = 0x40                    # <sys/socket.h>
MSG_NOSIGNAL = 0x4000                  # no SIGPIPE when the peer has gone: send returns EPIPE


@njit(cache=True, inline="always")
def clock_ns(clock_id, timespec):
    """clock_gettime(clock_id) in nanoseconds; timespec is an int64[2] scratch (struct timespec)."""
    clock_gettime(clock_id, timespec.ctypes.data)
    return timespec[0] * 1000000000 + timespec[1]


@njit(cache=True, inline="always")
def wait_readable(pollfd, fd, timeout_ms):
    """poll() one descriptor for input: whether it is readable (or at its end) within timeout_ms.
    pollfd is an int32[2] scratch, struct pollfd {int fd; short events; short revents;} on a
    little-endian machine: [1] holds events in its low and revents in its high 16 bits."""
    pollfd[0] = fd
    pollfd[1] = POLLIN
    if poll(pollfd.ctypes.data, 1, timeout_ms) <= 0:
        return False                   # timed out, or a signal (EINTR), or an error
    return (pollfd[1] >> 16) != 0      # POLLIN, POLLHUP, POLLERR: recv will tell


@njit(cache=True, inline="always")
def thread_cpu_mark(timespec):
    """The start of a sampled interval on the thread's CPU clock: ``thread_cpu_ns(timespec) - mark``
    is then the CPU time between. A read is a system call whose cost (1.5 us on a VM) the interval
    would hold once (the end of one read, the start of the next), so the mark is moved on by what
    two reads back to back measure."""
    first = clock_ns(CLOCK_THREAD_CPUTIME_ID, timespec)
    second = clock_ns(CLOCK_THREAD_CPUTIME_ID, timespec)
    return second + (second - first)


@njit(cache=True, inline="always")
def thread_cpu_ns(timespec):
    return clock_ns(CLOCK_THREAD_CPUTIME_ID, timespec)
