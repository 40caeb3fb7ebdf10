"""Copies of the plant after the steps a link makes in compiled code, for the daemon's monitoring.

A link's compiled serving run (mavlink_bridge.px4_exchange) steps the plant many times a call, but
the monitoring (sitl.monitoring) has something due every few steps: the 50 Hz streams and truth-log
rows fall on every 5th PX4 step. Ending the run at each of those times cost, beside PX4, the run's
bookkeeping and a monitoring call out of cold caches each time (docs/performance.md). With a ring
kept, the run copies the plant's buffer after each step into the next row and goes on until

- the ring is full (``capacity`` steps),
- the plant's time reaches the daemon's ``until_us``: what must act on the plant at its own step
  (a scenario event; gusts and turbulence, which change the wind every step), or
- ``wake[0]`` is set: the monitoring link received a PARAM_SET or a command, which then takes effect
  at the next step instead of at the next parameter poll.

The daemon loop (sitl.daemon.run_loop) then hands the monitoring each row that was due, in order,
as the sim time and buffer of that step (``Monitoring.take_snapshot``), and the live plant for the
last step: the streams and the log hold what they held when the run ended at every due time.

    ring = link.snapshots                    # a PlantSnapshots, built with the link
    link.keep_snapshots(True); monitoring.wake_with(ring.wake)
    steps = link.exchange(plant, n, until_us)   # ring.taken[0] rows: ring.rows[k], the plant after
    times = ring.times_us(plant.time_us)        # the step that ended at times[k]
"""
from __future__ import annotations

import numpy as np


class PlantSnapshots:
    """A ring of plant buffers (module docstring), preallocated for ``capacity`` steps of step_us;
    ``taken`` (the rows the last run filled) and ``wake`` are one-element int64 arrays, views of
    the link's own counters (px4_exchange: io[X_SNAPSHOTS], io[X_WAKE])."""

    def __init__(self, plant, capacity: int, step_us: int, taken: np.ndarray, wake: np.ndarray):
        if capacity < 1:
            raise ValueError(f"snapshot ring of {capacity} rows: expected at least 1")
        self.flat = np.zeros(capacity * plant._buffer.size)      # what the compiled run writes
        self.rows = self.flat.reshape(capacity, plant._buffer.size)   # kernel.pack's buffer, one a step
        self.step_us = step_us
        self.taken = taken
        self.wake = wake

    @property
    def capacity(self) -> int:
        return self.rows.shape[0]

    def times_us(self, end_us: int) -> list[int]:
        """The sim time after each filled row's step, the last one's being end_us (a run's steps
        follow each other, step_us apart)."""
        n = int(self.taken[0])
        return [end_us - (n - 1 - k) * self.step_us for k in range(n)]
