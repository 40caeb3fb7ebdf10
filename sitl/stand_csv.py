"""Thrust-stand CSV files: RCbenchmark / Tyto Robotics series 1520, 1580, 1585 exports as they come,
and a plain CSV with documented columns; which rows are steady data and which are dropped, and why.

Stand exports (UTF-8, usually with a byte order mark; the micro sign written as U+00B5 or U+03BC,
the dot of N·m as U+00B7): columns are ``Name (unit)``, e.g. ``Time (s)``, ``ESC signal (µs)``,
``Thrust (gf)`` / ``Thrust (kgf)`` / ``Thrust (N)``, ``Torque (N·m)`` (1580, 1585; the 1520 has
none), ``Voltage (V)``, ``Current (A)``, ``Motor Electrical Speed (RPM)`` (shaft rpm from the
electrical frequency and the pole count set in the stand's software), ``Motor Optical Speed (RPM)``.
Other columns (servos, accelerations, powers, efficiencies, app messages) are ignored. Thrust and
torque are taken as magnitudes (their sign depends on how the motor is mounted and its spin).

Plain CSV (PLAIN_COLUMNS): ``esc_us`` or ``throttle`` (0..1), ``thrust_n``, ``voltage_v``,
``current_a``, ``rpm``; optional ``torque_nm`` and ``time_s``.

Rows dropped (``StandFile.dropped``, each with its reason):
- the rotor not turning (no speed reading: the ESC did not start the motor);
- a supply's current limit: from the first row whose bus voltage falls more than
  CURRENT_LIMIT_SAG below the previous row's while the current is within CURRENT_LIMIT_BAND of the
  file's largest (the supply, not the motor, sets those rows);
- rows of a continuously logged test (a ramp, or a steps test logged through its transients;
  samples closer than CONTINUOUS_S) whose rotor speed changes faster than UNSTEADY_RATE_PER_S
  (relative): their speed lags the command (at a 0.1 s rotor time constant, 1 %). A steps export
  (one row per step, each the stand's own settled average) is taken row by row.
"""
from __future__ import annotations

import csv
import io
import math
import re
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .airframe import read_text_file
from .atmosphere import STANDARD_GRAVITY_M_S2

G = STANDARD_GRAVITY_M_S2
MAX_STAND_CSV_BYTES = 64 << 20   # an hour of a 1585's ramp log at 100 Hz; /dev/zero is not one
THRUST_UNITS_N = {"n": 1.0, "kgf": G, "kg": G, "gf": G / 1000.0, "g": G / 1000.0, "lbf": 4.4482216152605,
                  "ozf": 0.27801385095378}
TORQUE_UNITS_NM = {"n.m": 1.0, "nm": 1.0, "n-m": 1.0, "n.cm": 0.01, "kgf.m": G, "kgf.cm": G / 100.0,
                   "gf.cm": G / 1e5, "lbf.ft": 1.3558179483314, "lbf.in": 0.1129848290276, "ozf.in": 0.0070615518142}
PLAIN_COLUMNS = {"time_s": "time (s)", "esc_us": "esc signal (us)", "thrust_n": "thrust (n)",
                 "torque_nm": "torque (n.m)", "voltage_v": "voltage (v)", "current_a": "current (a)",
                 "rpm": "motor speed (rpm)", "throttle": "throttle"}
CURRENT_LIMIT_SAG = 0.05
CURRENT_LIMIT_BAND = 0.02
CONTINUOUS_S = 0.5
UNSTEADY_RATE_PER_S = 0.10


class StandCsvError(ValueError):
    """A file that is not a thrust-stand export or plain stand CSV: names the file and what is missing."""


@dataclass
class StandFile:
    path: Path
    format: str                       # "rcbenchmark" or "plain"
    columns: dict                     # quantity -> the file's column name
    rows: list = field(default_factory=list)       # the steady rows (dicts, SI, see read_stand_csv)
    dropped: list = field(default_factory=list)    # (row, reason)
    has_torque: bool = False

    @property
    def voltage_v(self) -> float:
        return float(np.median([r["voltage_v"] for r in self.rows])) if self.rows else float("nan")


def _normalise(name: str) -> str:
    s = unicodedata.normalize("NFKC", name).strip().lower()
    for a, b in (("\u00b5", "u"), ("\u03bc", "u"), ("\u00b7", "."), ("\u22c5", "."), ("*", "."), ("[", "("),
                 ("]", ")")):
        s = s.replace(a, b)
    return re.sub(r"\s+", " ", s)


def _unit(name: str) -> str:
    m = re.search(r"\(([^)]*)\)\s*$", name)
    return m.group(1).replace(" ", "") if m else ""


def _find(cols: dict, pattern: str) -> str | None:
    for norm, orig in cols.items():
        if re.fullmatch(pattern, norm):
            return orig
    return None


def _map_columns(fieldnames: list[str], path: Path) -> tuple[str, dict, dict]:
    """(format, quantity -> column, quantity -> factor to SI) from the header."""
    cols = {_normalise(f): f for f in fieldnames if f and f.strip()}
    if set(PLAIN_COLUMNS) & set(cols) and not _find(cols, r"esc signal \(us\)"):
        mapping = {q: cols[q] for q in PLAIN_COLUMNS if q in cols}
        factors = {q: 1.0 for q in mapping}
        fmt = "plain"
        need = [("esc_us", "throttle"), ("thrust_n",), ("voltage_v",), ("current_a",), ("rpm",)]
    else:
        mapping, factors = {}, {}
        for q, pat in (("time_s", r"time \(s\)"), ("esc_us", r"esc signal \(us\)"), ("voltage_v", r"voltage \(v\)"),
                       ("current_a", r"current \(a\)")):
            c = _find(cols, pat)
            if c:
                mapping[q], factors[q] = c, 1.0
        for q, pat, units in (("thrust_n", r"thrust \(.*\)", THRUST_UNITS_N), ("torque_nm", r"torque \(.*\)",
                                                                                  TORQUE_UNITS_NM)):
            c = _find(cols, pat)
            if c:
                unit = _unit(_normalise(c))
                if unit not in units:
                    raise StandCsvError(f"{path}: column {c!r}: unknown unit {unit!r}, expected one of "
                                        f"{', '.join(units)}")
                mapping[q], factors[q] = c, units[unit]
        for q, pat in (("rpm_electrical", r"motor electrical speed \(rpm\)"),
                       ("rpm_optical", r"motor optical speed \(rpm\)"), ("rpm", r"(motor )?speed \(rpm\)|rpm")):
            c = _find(cols, pat)
            if c:
                mapping[q], factors[q] = c, 1.0
        fmt = "rcbenchmark"
        need = [("esc_us",), ("thrust_n",), ("voltage_v",), ("current_a",), ("rpm_electrical", "rpm_optical", "rpm")]
    shown = {"esc_us": "ESC signal (µs)", "thrust_n": "Thrust (gf, kgf or N)", "voltage_v": "Voltage (V)",
             "current_a": "Current (A)", "rpm_electrical": "Motor Electrical Speed (RPM)",
             "rpm_optical": "Motor Optical Speed (RPM)", "rpm": "RPM"} if fmt == "rcbenchmark" else {}
    missing = [" or ".join(shown.get(q, q) for q in alt) for alt in need if not any(q in mapping for q in alt)]
    if missing:
        raise StandCsvError(f"{path}: not a thrust-stand CSV: no column for {', '.join(missing)} (header: "
                            f"{', '.join(f for f in fieldnames if f)}); an RCbenchmark/Tyto export or the plain "
                            f"columns {', '.join(PLAIN_COLUMNS)}")
    return fmt, mapping, factors


def _number(text) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def read_stand_csv(path: str | Path, esc_range_us: tuple[float, float] = (1000.0, 2000.0)) -> StandFile:
    """Every row of a stand CSV as a dict (time_s, esc_us, throttle, thrust_n, torque_nm or None,
    voltage_v, current_a, rpm, line), split into steady rows and dropped rows (module docstring).
    throttle = (esc_us - lo) / (hi - lo) for esc_range_us = (lo, hi), the ESC's calibrated range."""
    path = Path(path)
    try:
        text = read_text_file(path, MAX_STAND_CSV_BYTES).removeprefix("\ufeff")
    except ValueError as e:
        raise StandCsvError(f"{path}: {e}") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    fmt, mapping, factors = _map_columns(reader.fieldnames or [], path)
    records = list(reader)
    lo, hi = esc_range_us
    rows = []
    for k, rec in enumerate(records):
        val = {q: _number(rec.get(c)) * factors[q] for q, c in mapping.items()}
        if fmt == "plain" and "throttle" in val and "esc_us" not in val:
            val["esc_us"] = lo + val["throttle"] * (hi - lo)
        rpm = val.get("rpm", float("nan"))
        for q in ("rpm_electrical", "rpm_optical"):   # the electrical reading unless it is absent
            if not (rpm > 0.0) and val.get(q, 0.0) > 0.0:
                rpm = val[q]
        row = {"time_s": val.get("time_s", float(k)), "esc_us": val["esc_us"],
               "throttle": val["throttle"] if fmt == "plain" and "throttle" in val else (val["esc_us"] - lo) / (hi - lo),
               "thrust_n": abs(val["thrust_n"]), "torque_nm": abs(val["torque_nm"]) if "torque_nm" in val else None,
               "voltage_v": val["voltage_v"], "current_a": val["current_a"], "rpm": rpm if rpm == rpm else 0.0,
               "line": k + 2, "file": path.name}
        if all(math.isfinite(row[q]) for q in ("esc_us", "throttle", "thrust_n", "voltage_v", "current_a")):
            rows.append(row)
    if not rows:
        raise StandCsvError(f"{path}: no data rows with numbers in every needed column")
    out = StandFile(path, fmt, mapping, has_torque="torque_nm" in mapping)
    out.rows, out.dropped = select_steady(rows)
    out.has_torque = out.has_torque and all(r["torque_nm"] is not None and math.isfinite(r["torque_nm"])
                                            for r in out.rows)
    if not out.rows:
        raise StandCsvError(f"{path}: every row was dropped: " + "; ".join(f"line {r['line']}: {why}"
                                                                           for r, why in out.dropped))
    return out


def select_steady(rows: list[dict]) -> tuple[list[dict], list[tuple[dict, str]]]:
    """(steady rows, [(row, reason)]) by the rules of the module docstring."""
    dropped = []
    keep = []
    for r in rows:
        if r["rpm"] > 0.0 and r["throttle"] > 0.0:
            keep.append(r)
        else:
            dropped.append((r, "rotor not turning (no speed reading): the ESC did not start the motor"))
    if keep:
        i_max = max(r["current_a"] for r in keep)
        limited = False
        for prev, r in zip([None] + keep[:-1], keep):
            if prev is not None and not limited:
                limited = (r["voltage_v"] < (1.0 - CURRENT_LIMIT_SAG) * prev["voltage_v"]
                           and r["current_a"] >= (1.0 - CURRENT_LIMIT_BAND) * i_max)
            if limited and r["current_a"] >= (1.0 - CURRENT_LIMIT_BAND) * i_max:
                dropped.append((r, f"supply current limit: {r['voltage_v']:.2f} V at {r['current_a']:.2f} A "
                                   f"(the bus voltage sagged at the file's largest current)"))
                r["_drop"] = True
        keep = [r for r in keep if not r.pop("_drop", False)]
    t = np.array([r["time_s"] for r in keep])
    if len(keep) >= 3 and np.median(np.diff(t)) < CONTINUOUS_S:
        rpm = np.array([r["rpm"] for r in keep])
        rate = np.abs(np.gradient(rpm, t)) / rpm
        steady = []
        for r, q in zip(keep, rate):
            if q > UNSTEADY_RATE_PER_S:
                dropped.append((r, f"unsteady: speed changing {100 * q:.0f} %/s (limit "
                                   f"{100 * UNSTEADY_RATE_PER_S:.0f} %/s)"))
            else:
                steady.append(r)
        keep = steady
    dropped.sort(key=lambda d: d[0]["line"])
    return keep, dropped


def bin_by_throttle(rows: list[dict], bins: int) -> list[dict]:
    """Rows of a long ramp averaged in ``bins`` equal throttle intervals (each bin's mean)."""
    if len(rows) <= bins:
        return rows
    thr = np.array([r["throttle"] for r in rows])
    edges = np.linspace(thr.min(), thr.max() + 1e-12, bins + 1)
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        group = [r for r, x in zip(rows, thr) if a <= x < b]
        if group:
            avg = {q: float(np.mean([g[q] for g in group])) for q in ("time_s", "esc_us", "throttle", "thrust_n",
                                                                     "voltage_v", "current_a", "rpm")}
            avg["torque_nm"] = (float(np.mean([g["torque_nm"] for g in group]))
                                if all(g["torque_nm"] is not None for g in group) else None)
            avg["line"], avg["file"] = group[0]["line"], group[0]["file"]
            out.append(avg)
    return out
