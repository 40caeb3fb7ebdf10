"""Shared fixtures: airframes as shipped, and variants built from their TOML with changes; a
subprocess's output read until a pattern."""
from __future__ import annotations

import copy
import os
import re
import select
import subprocess
import time
import tomllib
from pathlib import Path

import pytest

from sitl.airframe import AIRFRAME_DIR, parse_airframe

SHARED = Path(__file__).resolve().parents[2] / "shared"


def airframe_data(name: str) -> dict:
    with open(AIRFRAME_DIR / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def airframe_variant(name: str, **changes):
    """Shipped airframe with section.key = value changes, e.g. body__drag_coefficient_n_s2_m2=[0, 0, 0]."""
    data = copy.deepcopy(airframe_data(name))
    for key, value in changes.items():
        section, field = key.split("__")
        data[section][field] = value
    return parse_airframe(data, f"{name} (variant)")


@pytest.fixture
def shared_dir() -> Path:
    assert SHARED.exists(), f"the shared data folder must sit beside the project: {SHARED} is missing"
    return SHARED


class ProcessOutput:
    """A subprocess's stdout (bytes, unbuffered pipe) read until a regex appears.

    ``quiet_s`` bounds the wait after the last compile notice, not the whole wait: on a cold numba
    cache `sitl run` compiles for minutes on a loaded machine before it listens, and it prints a
    line per kernel ("compiling ...", "compiled ..."), so no time-out here includes a compile."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.out = proc, b""

    def read_until(self, pattern: bytes, quiet_s: float):
        """The match, or None once quiet_s passed without one (or the process ended)."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + quiet_s
        while not (m := regex.search(self.out)) and time.monotonic() < deadline and self.proc.poll() is None:
            if select.select([self.proc.stdout], [], [], 0.2)[0]:
                chunk = os.read(self.proc.stdout.fileno(), 65536)
                self.out += chunk
                if b"compil" in chunk:
                    deadline = time.monotonic() + quiet_s
        return m
