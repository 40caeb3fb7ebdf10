"""Scenario files: parameter changes at given sim times.

Format (plain text, one event per line; ``#`` starts a comment)::

    # time_s   NAME=VALUE [NAME=VALUE ...]
    0          SIM_WIND_SPD=4 SIM_WIND_DIR=270
    10         SIM_MOT1_FAIL=1
    12.5       SIM_SRV1_JAM=2 SIM_TURB_W20=7.7

Times are seconds of sim time since the plant started (the autopilot's clock, whatever the pacing).
Every line is checked when the file is loaded, against the vehicle's parameter table (name known,
value in range); all problems are reported at once, each as ``file:line: NAME: what was expected``.
Events fire once, in time order (lines with equal times in file order), at the first plant step
that reaches their time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from .airframe import read_text_file
from .sim_params import ParamError, ParamTable, parse_assignment


class ScenarioError(ValueError):
    """A scenario file was refused; the message lists every problem with file and line."""


@dataclass(frozen=True)
class Event:
    time_us: int
    name: str
    value: float
    where: str          # "file:line", for messages


def parse_scenario(text: str, source: str, table: ParamTable) -> list[Event]:
    events: list[Event] = []
    problems: list[str] = []
    for number, line in enumerate(text.splitlines(), 1):
        body = line.split("#", 1)[0].strip()
        if not body:
            continue
        where = f"{source}:{number}"
        time_text, *assignments = body.split()
        try:
            t = float(time_text)
        except ValueError:
            problems.append(f"{where}: {time_text!r}: expected a time in seconds, then NAME=VALUE ...")
            continue
        if not (math.isfinite(t) and 0.0 <= t < 1e7):
            problems.append(f"{where}: time {time_text}: expected seconds in [0, 1e7)")
            continue
        if not assignments:
            problems.append(f"{where}: time {time_text} with nothing to set: expected NAME=VALUE after it")
        for a in assignments:
            try:
                name, value = parse_assignment(a)
                events.append(Event(round(t * 1e6), name, table.check(name, value), where))
            except ParamError as e:
                problems.append(f"{where}: {e}")
    if problems:
        raise ScenarioError("\n".join(problems))
    return sorted(events, key=lambda e: e.time_us)


def load_scenario(path, table: ParamTable) -> list[Event]:
    p = Path(path)
    try:
        text = read_text_file(p)
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read the scenario file: {e.strerror or e}") from None
    except ValueError as e:
        raise ScenarioError(f"{p}: cannot read the scenario file: {e}") from None
    return parse_scenario(text, str(p), table)


class ScenarioPlayer:
    """Applies due events to the table; ``due(time_us)`` once per step (daemon thread)."""

    def __init__(self, events: list[Event], table: ParamTable):
        self.events = events
        self.table = table
        self._next = 0

    @property
    def next_time_us(self) -> float:
        """The sim time of the next event (inf when none is left)."""
        return self.events[self._next].time_us if self._next < len(self.events) else math.inf

    def due(self, time_us: int) -> list[Event]:
        fired = []
        while self._next < len(self.events) and self.events[self._next].time_us <= time_us:
            e = self.events[self._next]
            self.table.set(e.name, e.value)
            fired.append(e)
            self._next += 1
        return fired
