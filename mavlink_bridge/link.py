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

``wants_real_time`` (optional, default False): a link may set it while it has no lockstep partner yet,
so the daemon paces at real time even in ``--fast`` mode (PX4 start-up, px4-sitl-notes.md §2.5).
"""
from __future__ import annotations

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
