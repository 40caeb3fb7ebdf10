"""The truth log of a run: a MAVLink .tlog of the monitoring stream, a CSV of the plant's state, run.json.

A log directory (``<base>/<UTC date-time>-<airframe>-<instance>/``) holds
- ``monitor.tlog``: every MAVLink frame the monitoring link sent or accepted, each preceded by its
  time as a big-endian uint64 of microseconds since the Unix epoch (the format MAVProxy writes and
  pymavlink's ``mavutil.mavlink_connection(path)`` / mavlogdump.py / MAVExplorer read). The time is
  the run's wall-clock start plus the *sim* time, so replay tools show sim time.
- ``truth.csv``: one row per ``rate_hz`` of sim time (0: every step), on its grid (the first step,
  then the first step at or after each multiple of the interval): position, velocity, quaternion,
  Euler angles, body rates, acceleration, specific force, air density, altitude, wind, ground
  contact, battery voltage/current/SOC/consumed charge, and per rotor its speed (rpm), thrust, DC
  current and, where the fidelity has them, phase currents (``switching``) or the line current of
  the DC-equivalent motor (``averaged``); per servo its angle.
- ``run.json``: airframe, fidelity, start time, the monitoring endpoint and every parameter change
  (time, name, value, source); ``logging_stopped`` (time, reason) if the log ended early.

Size: at the default rates a run writes about 118 MB per hour of sim time. ``max_bytes`` (``sitl run
--log-max-mb``, default DEFAULT_MAX_MB) caps the .tlog and the CSV together; at the cap, or when a
write fails (a full disk: ENOSPC), logging stops with one warning and the vehicle keeps flying.
"""
from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import struct
import threading
import time
from pathlib import Path

import numpy as np


TLOG_NAME, CSV_NAME, RUN_NAME = "monitor.tlog", "truth.csv", "run.json"
DEFAULT_MAX_MB = 1024.0                 # about 8.7 hours of sim time at the default rates


def make_log_dir(base, airframe_name: str, instance: int = 0) -> Path:
    """A new directory for one run under base (created; a suffix keeps runs in the same second apart)."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    root = Path(base)
    for k in range(1000):
        path = root / f"{stamp}-{airframe_name}-{instance}" if k == 0 else root / f"{stamp}-{airframe_name}-{instance}.{k}"
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            continue
    raise OSError(f"{root}: cannot create a new log directory")


def csv_columns(airframe, fidelity: str) -> list[str]:
    cols = ["time_s", "north_m", "east_m", "down_m", "vn_m_s", "ve_m_s", "vd_m_s", "qw", "qx", "qy", "qz",
            "roll_deg", "pitch_deg", "yaw_deg", "p_rad_s", "q_rad_s", "r_rad_s", "an_m_s2", "ae_m_s2", "ad_m_s2",
            "fx_m_s2", "fy_m_s2", "fz_m_s2", "air_density_kg_m3", "altitude_amsl_m", "wind_n_m_s", "wind_e_m_s",
            "wind_d_m_s", "on_ground", "battery_v", "battery_a", "battery_soc", "battery_mah"]
    for i in range(1, len(airframe.rotors) + 1):
        cols += [f"rotor{i}_rpm", f"rotor{i}_thrust_n", f"rotor{i}_dc_a"]
        if fidelity == "switching":
            cols += [f"rotor{i}_phase_a_a", f"rotor{i}_phase_b_a", f"rotor{i}_phase_c_a"]
        elif fidelity == "averaged":
            cols += [f"rotor{i}_line_a"]
    cols += [f"servo{k}_deg" for k in range(1, len(airframe.servos) + 1)]
    return cols


class TruthLog:
    """Writes one run's log directory (module docstring)."""

    def __init__(self, directory, plant, *, rate_hz: float = 50.0, info: dict | None = None,
                 max_bytes: float | None = DEFAULT_MAX_MB * 1e6, warn=print):
        if not (math.isfinite(rate_hz) and rate_hz >= 0):
            raise ValueError(f"log rate {rate_hz!r}: expected Hz >= 0 (0: every step)")
        if max_bytes is not None and not max_bytes > 0:
            raise ValueError(f"log size cap {max_bytes!r}: expected bytes > 0 (None: no cap)")
        self.max_bytes = max_bytes
        self.warn = warn
        self.bytes_written = 0
        self._lock = threading.Lock()       # .tlog: the receiver thread's replies too
        self.closed = False
        self.stopped: str | None = None      # why logging stopped early (cap, write error)
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.plant = plant
        self.interval_us = round(1e6 / rate_hz) if rate_hz > 0 else 0
        self.start_epoch_us = int(time.time() * 1e6)
        self.fidelity = plant.fidelity
        self.info = {"airframe": plant.airframe.name, "airframe_file": str(plant.airframe.path),
                     "fidelity": plant.fidelity, "start_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(),
                     "csv_rate_hz": rate_hz, **(info or {}), "events": []}
        self._tlog = open(self.dir / TLOG_NAME, "wb")
        self._csv_file = open(self.dir / CSV_NAME, "w", newline="")
        columns = csv_columns(plant.airframe, plant.fidelity)
        self._write_line(",".join(columns) + "\r\n", 0)
        # a row: the time to the microsecond, every value to 7 significant digits (one format, one
        # call: formatting value by value was most of a monitoring call's time)
        self._row_format = ",".join(["%.6f"] + ["%.7g"] * (len(columns) - 1)) + "\r\n"
        self._n_values = len(columns) - 1
        self._next_us = 0
        self._last_us = -1

    @property
    def tlog_path(self) -> Path:
        return self.dir / TLOG_NAME

    @property
    def csv_path(self) -> Path:
        return self.dir / CSV_NAME

    def write_frames(self, frames, sim_us: int) -> None:
        """MAVLink frames sent or received at one sim time into the .tlog, each behind its time stamp
        (the monitoring link calls this with the frames of each of its calls: one write for them all)."""
        stamp = struct.pack(">Q", self.start_epoch_us + int(sim_us))
        data = stamp + stamp.join(frames)
        with self._lock:
            if self.closed or self.stopped or not self._room_for(len(data), sim_us):
                return
            try:
                self._tlog.write(data)
            except OSError as e:
                self._stop(f"cannot write {self.tlog_path}: {e.strerror or e}", sim_us)

    def _room_for(self, n: int, sim_us: int) -> bool:
        if self.max_bytes is not None and self.bytes_written + n > self.max_bytes:
            self._stop(f"reached its size cap of {self.max_bytes / 1e6:g} MB (--log-max-mb)", sim_us)
            return False
        self.bytes_written += n
        return True

    def _write_line(self, line: str, sim_us: int) -> None:
        """One CSV line, CR LF ended (what the csv module's default dialect writes)."""
        with self._lock:
            if self.closed or self.stopped or not self._room_for(len(line), sim_us):
                return
            try:
                self._csv_file.write(line)
            except OSError as e:
                self._stop(f"cannot write {self.csv_path}: {e.strerror or e}", sim_us)

    def _stop(self, reason: str, sim_us: int) -> None:
        """Stop logging (one warning): the vehicle keeps flying, what was written stays readable."""
        if self.stopped:
            return
        self.stopped = reason
        self.info["logging_stopped"] = {"time_s": sim_us * 1e-6, "reason": reason}
        self.warn(f"truth log {self.dir}: {reason}; logging stopped at t {sim_us * 1e-6:.3f} s, the vehicle flies on")

    def event(self, time_us: int, name: str, value: float, source: str) -> None:
        self.info["events"].append({"time_s": time_us * 1e-6, "name": name, "value": value, "source": source})

    @property
    def next_row_us(self) -> int:
        """The sim time of the next CSV row (``record`` writes none before it)."""
        return self._next_us

    def record(self, time_us: int, values) -> None:
        """A CSV row if one is due at this sim time (rows restart after a plant reset); values: the
        plant's readout (sitl.readout), whose head is the row after time_s."""
        if self.row_due(time_us):
            self.write_row(time_us, values)

    def row_due(self, time_us: int) -> bool:
        """record's schedule without the writing: whether a row is due at this sim time (the next
        row's time moved on), for ``write_row`` now or on another thread."""
        t = time_us
        if t < self._last_us:
            self._next_us = 0
        self._last_us = t
        if self.closed or self.stopped or t < self._next_us:
            return False
        # on the sim clock's grid of the interval, as the monitoring streams are: the rows then fall
        # on the steps the daemon calls in anyway (a row half an interval off the streams' grid
        # doubled the monitoring calls, on the step's critical path)
        self._next_us = (t // self.interval_us + 1) * self.interval_us if self.interval_us else t
        return True

    def write_row(self, time_us: int, values) -> None:
        """The CSV row of sim time time_us from the readout values."""
        self._write_line(self._row_format % (time_us * 1e-6, *values[:self._n_values]), time_us)

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
        for f, path in ((self._tlog, self.tlog_path), (self._csv_file, self.csv_path)):
            try:
                f.close()                      # flushes: a full disk shows here too
            except OSError as e:
                self._stop(f"cannot write {path}: {e.strerror or e}", self._last_us)
        try:
            (self.dir / RUN_NAME).write_text(json.dumps(self.info, indent=1))
        except OSError as e:
            if not self.stopped:               # after a write error this one is expected: said once
                self.warn(f"truth log {self.dir}: cannot write {RUN_NAME}: {e.strerror or e}")


def read_csv(path) -> dict[str, np.ndarray]:
    """A truth.csv as columns of floats (NaN where a cell is empty or 'nan')."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = [[float(x) if x else math.nan for x in r] for r in reader if r]
    data = np.array(rows, float).reshape(len(rows), len(header))
    return {name: data[:, k] for k, name in enumerate(header)}
