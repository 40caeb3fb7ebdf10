"""The interface between the one daemon loop (``sitl.daemon``) and an autopilot link.

The daemon owns the plant and the wall clock; a link owns its socket and the protocol. The loop is::

    plant.reset(); link.publish(plant.truth())
    while (req := link.next_step()) is not None:
        if req.reset:
            plant.reset()
        plant.step(req.commands, req.dt_us)
        link.publish(plant.truth())
        if not link.paces_itself:
            pace()                      # real time, a speed factor, or not at all (--fast)
    link.close()

``publish`` hands the link the state after every step (and at t = 0); the link decides what to send
(PX4: HIL_SENSOR every step, GPS/baro/mag at their rates; ArduPilot: one JSON reply per servo packet).
``next_step`` blocks until the autopilot asks for a step (PX4 before its first HIL_ACTUATOR_CONTROLS:
immediately, with the last commands, so that sensors stream from t = 0; see px4-sitl-notes.md §2.5)
and returns how far to advance. ``reset`` is set on the first step after the autopilot restarted: the
daemon then puts the plant back on the ground before stepping. ``None`` means shut down.

``paces_itself`` is True for ArduPilot (its ``--speedup`` paces, the simulator must never sleep,
autopilot-protocols.md §2.4) and False for PX4 (the simulator paces, §1.8 step 4).

``refusals()`` (optional): what the link refused, by reason ({"future_time": 3, ...}); the daemon's stop
line and the monitoring link (SYS_STATUS errors_count1, a STATUSTEXT when refusals start) report it.

``exchange(plant, max_steps, until_us)`` (optional; used when ``link.exchange_plant is plant``, the
plant the link was built with and compiled its exchange for before its port opened): the common case
without Python on the per-step path. The link receives the autopilot's messages and, for each
ordinary next step, steps the plant and sends the reply in compiled code, until it has made max_steps
or the plant's time reaches until_us (when the daemon's monitoring is due); it returns how many steps
it made (an int). A message that is not an ordinary step (a reset, a rate change, a resend, plant
faults, a refusal) gets the StepRequest that ``next_step`` would give, for the loop to handle as
above; None = shut down. The link adds the thread's CPU time of its compiled steps to ``exchange_compiled_s``
(seconds), which the daemon's stop line counts as the plant's (with the decode and the encoders they
include) and the rest as the link's.

``snapshots`` and ``keep_snapshots(keep)`` (optional, PX4): a sitl.snapshots.PlantSnapshots the
link's compiled runs copy the plant into after each step while kept; the daemon loop keeps it when
unpaced, and its runs then go on past the monitoring's due times (until_us is then only what must
act at its own step), to a full ring or the ring's wake flag.

``wants_real_time`` (optional, default False): a link may set it while it has no lockstep partner yet,
so the daemon paces at real time even in ``--fast`` mode (PX4 start-up, px4-sitl-notes.md §2.5).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from sitl.types import ActuatorCommands, Truth


@dataclass
class StepRequest:
    """One step asked for by the autopilot."""

    commands: ActuatorCommands      # from sitl.types, SI units, airframe rotor/servo order
    dt_us: int                      # how far to advance the plant
    reset: bool = False             # autopilot restarted: plant.reset() before this step


@runtime_checkable
class AutopilotLink(Protocol):
    paces_itself: bool              # True for ArduPilot (never sleep), False for PX4

    def publish(self, truth: Truth) -> None:
        """Send the state after a step (and at t = 0)."""
        ...

    def next_step(self) -> StepRequest | None:
        """Block until the autopilot asks for a step; None = shut down."""
        ...

    def close(self) -> None:
        """Release sockets; idempotent."""
        ...


WARN_INTERVAL_S = 5.0
MAX_INTERVAL_US = 60_000_000            # a message at least once a minute


class RateLimitedWarning:
    """At most one log line per reason every WARN_INTERVAL_S, with the count since the last line."""

    def __init__(self, say, interval_s: float = WARN_INTERVAL_S):
        self.say = say
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._pending: dict[str, int] = {}

    def __call__(self, reason: str, message: str) -> None:
        now = time.monotonic()
        self._pending[reason] = self._pending.get(reason, 0) + 1
        if now - self._last.get(reason, -math.inf) >= self.interval_s:
            n = self._pending.pop(reason)
            self.say(message + (f" ({n} such events since the last warning)" if n > 1 else ""))
            self._last[reason] = now


def message_interval_us(param2: float, default_us: int) -> int | None:
    """MAV_CMD_SET_MESSAGE_INTERVAL's param2 (mavlink.io "Message Rates": -1 disables the stream, 0
    restores its default, > 0 is the interval in us) -> the interval to use, 0 meaning off; None for a
    value the command does not define (NaN, below -1, between -1 and 0 or 0 and 1 us, i.e. 0.4 or -0.5,
    or above a minute), which the caller refuses (MAV_RESULT_DENIED) and leaves the stream as it was."""
    if not math.isfinite(param2):
        return None
    if param2 == -1:
        return 0
    if param2 == 0:
        return default_us
    if 1 <= param2 <= MAX_INTERVAL_US:
        return round(param2)
    return None


def format_refusals(refusals: dict[str, int]) -> str:
    """{"future_time": 3, "stale_time": 1} -> "4 (future_time 3, stale_time 1)"; "0" when none."""
    total = sum(refusals.values())
    return f"{total} ({', '.join(f'{k} {v}' for k, v in sorted(refusals.items()))})" if total else "0"
