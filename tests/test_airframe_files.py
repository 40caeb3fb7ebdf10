"""Airframe files: every shipped one passes `sitl airframe check`; a bad one gets errors naming keys."""
from __future__ import annotations

import json
import os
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


# --- files that are not airframe files, and airframes that cannot stand (issue 13 items 4, 5) -----
def _bad_paths(tmp_path):
    non_utf8 = tmp_path / "latin1.toml"
    non_utf8.write_bytes('[airframe]\nname = "quad\xe9"\n'.encode("latin-1"))
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    plain = tmp_path / "plain"
    plain.write_text("x")
    return {"not UTF-8 text: byte 0xe9 on line 2": non_utf8, "Is a directory": folder,
            "not a regular file (a device": "/dev/zero", "file not found": tmp_path / "missing.toml",
            "Not a directory": plain / "child.toml"}


@pytest.mark.parametrize("command", [["airframe", "check"], ["run", "--airframe"], ["trim", "--airframe"],
                                     ["params", "--airframe"], ["thrust-stand", "--airframe"],
                                     ["px4-airframe"], ["ardupilot-params"]])
def test_a_path_that_is_no_airframe_file_is_named_with_what_is_wrong(tmp_path, capsys, command):
    """In-process main(): a message naming the file, exit 1 or 2, no traceback; /dev/zero
    is not read (it would be read until memory runs out)."""
    from sitl.cli import main
    for what, path in _bad_paths(tmp_path).items():
        code = main([*command, str(path)])
        err = capsys.readouterr().err
        assert code in (1, 2), (command, path, err)
        assert f"{path}: 1 problem(s)" in err and what in err, err


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file without read permission")
def test_an_unreadable_airframe_file_is_named(tmp_path):
    path = tmp_path / "secret.toml"
    path.write_text("[airframe]\n")
    path.chmod(0)
    with pytest.raises(AirframeError, match="cannot read it: Permission denied"):
        load_airframe(path)


def test_a_file_larger_than_the_cap_is_refused_unread(tmp_path):
    from sitl.airframe import MAX_FILE_BYTES
    path = tmp_path / "huge.toml"
    path.write_text("# " + "x" * MAX_FILE_BYTES + "\n")
    with pytest.raises(AirframeError, match=f"larger than {MAX_FILE_BYTES} bytes"):
        load_airframe(path)


@pytest.mark.parametrize("edit, problem", [
    (lambda s: s.replace("motor_channels = [0, 1, 2, 3]", "motor_channels = [0, 0, 0, 0]"),
     "px4.motor_channels / servo_channels: expected every output channel once, got [0]"),
    (lambda s: s.replace("motor_channels = [4, 2, 1, 3]", "motor_channels = [4, 2, 3, 3]"),
     "ardupilot.motor_channels / servo_channels: expected every output channel once, got [3]"),
    (lambda s: s.replace("contact_points_m = [[0.15, 0.15, 0.15], [0.15, -0.15, 0.15], [-0.15, -0.15, 0.15], "
                         "[-0.15, 0.15, 0.15]]", "contact_points_m = [" + ", ".join(["[0.1, 0.1, 0.15]"] * 100000) + "]"),
     "landing_gear.contact_points_m: expected 3 to 32 feet, got 100000"),
    (lambda s: s.replace("contact_points_m = [[0.15, 0.15, 0.15], [0.15, -0.15, 0.15], [-0.15, -0.15, 0.15], "
                         "[-0.15, 0.15, 0.15]]", "contact_points_m = [[0.3, 0.1, 0.15], [0.3, -0.1, 0.15], "
                         "[0.1, -0.1, 0.15], [0.1, 0.1, 0.15]]"),
     "landing_gear.contact_points_m: expected feet whose footprint (x, y) surrounds the CoG"),
])
def test_check_refuses_what_run_cannot_fly_and_run_names_the_file(tmp_path, capsys, edit, problem):
    """`sitl airframe check` runs every validation `sitl run` does: duplicate autopilot channels, a
    landing gear without a static equilibrium (feet not around the CoG, 100,000 identical feet)."""
    from sitl.cli import main
    path = bad_copy(tmp_path, "quad_x", edit)
    assert main(["airframe", "check", str(path)]) == 1
    err = capsys.readouterr().err
    assert str(path) in err and problem in err, err
    assert main(["run", "--airframe", str(path), "--monitor-port", "0", "--no-log"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and problem in err, err
