"""Airframe files: every shipped one passes `sitl airframe check`; a bad one gets errors naming keys."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sitl.airframe import AirframeError, load_airframe, shipped_airframes


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sitl.cli", *args], capture_output=True, text=True, timeout=120)


def test_every_shipped_airframe_passes_the_check():
    files = [str(p) for p in shipped_airframes()]
    assert len(files) >= 5
    r = run_cli("airframe", "check", "--json", *files)
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(rows) == len(files)
    for row in rows:
        assert row["thrust_to_weight"] > 1.5
        assert all(t > 0 for t in row["hover_thrust_per_rotor_n"])


def bad_copy(tmp_path, name, edit):
    src = next(p for p in shipped_airframes() if p.stem == name).read_text()
    path = tmp_path / f"bad_{name}.toml"
    path.write_text(edit(src))
    return path


def test_every_problem_is_reported_at_once_with_file_and_key(tmp_path):
    path = bad_copy(tmp_path, "quad_x", lambda s: s.replace("mass_kg = 1.4", "mass_kgs = 1.4")
                    .replace('spin = "cw"', 'spin = "clockwise"', 1)
                    .replace("arm_length_m = 0.225", 'arm_length_m = "long"', 1))
    with pytest.raises(AirframeError) as e:
        load_airframe(path)
    text = str(e.value)
    assert str(path) in text
    assert "body.mass_kgs: unknown key" in text
    assert "body.mass_kg: missing" in text
    assert "rotor[1].spin: expected a string among 'cw', 'ccw'" in text
    assert "rotor[0].arm_length_m: expected a number" in text
    assert len(e.value.problems) == 4


def test_the_check_command_exits_non_zero_and_names_the_key(tmp_path):
    path = bad_copy(tmp_path, "tricopter", lambda s: s.replace("min_rad = -0.61", "min_rad = -9.0"))
    r = run_cli("airframe", "check", str(path))
    assert r.returncode != 0
    assert str(path) in r.stderr and "servo[0].min_rad" in r.stderr and "out of range" in r.stderr


def test_cross_checks_name_the_key(tmp_path):
    path = bad_copy(tmp_path, "tricopter", lambda s: s.replace('tilt_servo = "tail_tilt"', 'tilt_servo = "tial"'))
    with pytest.raises(AirframeError, match=r"rotor\[2\]\.tilt_servo: expected one of the \[\[servo\]\] names"):
        load_airframe(path)


def test_broken_toml_is_reported_with_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[body\nmass_kg = 1")
    with pytest.raises(AirframeError, match="not valid TOML") as e:
        load_airframe(path)
    assert str(path) in str(e.value)
