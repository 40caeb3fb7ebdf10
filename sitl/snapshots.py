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

    ring = link.snapshots                    # PlantSnapshots(plant, capacity), built with the link
    link.keep_snapshots(True); monitoring.wake_with(ring.wake)
    steps = link.exchange(plant, n, until_us)   # ring.taken[0] rows: ring.rows[k] after ring.times_us[k]
"""
from __future__ import annotations

import numpy as np


class PlantSnapshots:
    """A ring of plant buffers (module docstring), preallocated for ``capacity`` steps."""

    def __init__(self, plant, capacity: int):
        if capacity < 1:
            raise ValueError(f"snapshot ring of {capacity} rows: expected at least 1")
        self.rows = np.zeros((capacity, plant._buffer.size))    # kernel.pack's buffer, one a step
        self.times_us = np.zeros(capacity, np.int64)             # the plant's time after that step
        self.taken = np.zeros(1, np.int64)                       # rows the last run filled
        self.wake = np.zeros(1, np.int64)                        # set: end the run after this step

    @property
    def capacity(self) -> int:
        return self.rows.shape[0]

    def record(self) -> tuple:
        """What the compiled serving run reads and writes (px4_exchange.ExchangeRecords.snapshots)."""
        return self.rows, self.times_us, self.taken, self.wake
