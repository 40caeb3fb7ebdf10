"""Shared fixtures: airframes as shipped, and variants built from their TOML with changes."""
from __future__ import annotations

import copy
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
