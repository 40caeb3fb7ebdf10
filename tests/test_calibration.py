"""The calibration of the 5-inch drive on a1_11.csv: re-runnable, shipped as airframe data, robust."""
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import calibrate_thrust_stand as cal  # noqa: E402

from sitl.airframe import load_airframe, resolve_airframe_path  # noqa: E402

pytestmark = pytest.mark.skipif(not cal.DEFAULT_CSV.exists(), reason="shared measured data not present")


@pytest.fixture(scope="module")
def result():
    return cal.calibrate()


def test_only_the_current_limited_rows_are_dropped(result):
    assert [p["esc_us"] for p in result["points"]] == [1050, 1145, 1240, 1335, 1430, 1525, 1620, 1715, 1810]
    assert result["dropped_esc_us"] == [1905.0, 2000.0]


def test_residuals_at_every_point(result):
    for p in result["points"]:
        assert abs(p["rpm_error_pct"]) < 2.0
        assert abs(p["current_error_pct"]) < 3.0
        assert abs(p["thrust_error_pct"]) < 4.0
    assert result["rms_residual_pct"] < 1.0


def test_physical_parameters_not_a_curve(result):
    p = result["params"]
    assert result["k_e"] == pytest.approx(60 / (2 * np.pi * 2600) / 2)      # the nameplate KV
    assert 0.03 <= p["phase_to_phase_resistance_ohm"] <= 0.15
    # no-load current at 11 V: data sheets of 2205 motors give 1-2 A; the lumped loss here also
    # carries the ESC's switching and conduction losses (not modelled apart), so it comes out higher
    w0 = 11.0 * 2600 * np.pi / 30
    no_load_a = (p["friction_torque_n_m"] + p["viscous_damping_n_m_s_rad"] * w0) / (2 * result["k_e"])
    assert 1.0 < no_load_a < 5.0
    assert np.all(np.diff(result["duty_curve"]) >= 0) and result["duty_curve"][0] > 0


def test_shipped_airframes_carry_the_fit(result):
    for name in ("quad_x_5inch", "tricopter_5inch"):
        a = load_airframe(resolve_airframe_path(name))
        mot, esc, prop = a.section("motor"), a.section("esc"), a.propeller
        p = result["params"]
        assert mot["friction_torque_n_m"] == pytest.approx(p["friction_torque_n_m"], rel=1e-3)
        assert mot["viscous_damping_n_m_s_rad"] == pytest.approx(p["viscous_damping_n_m_s_rad"], rel=1e-3)
        assert mot["back_emf_constant_v_s_rad"] == pytest.approx(result["k_e"], rel=1e-4)
        assert esc["quiescent_current_a"] == pytest.approx(p["quiescent_current_a"], abs=1e-4)
        assert np.allclose(esc["duty_curve"], result["duty_curve"], atol=1e-4)
        assert np.allclose([row[0] for row in prop["thrust_coefficient"]], result["thrust_coefficient"], atol=1e-4)


def test_fit_is_insensitive_to_what_the_data_cannot_give():
    """R and L are taken, not fitted: other plausible values leave the residuals where they are."""
    for kwargs in ({"fixed": {"phase_to_phase_resistance_ohm": 0.05}},
                   {"fixed": {"phase_to_phase_resistance_ohm": 0.10}}, {"inductance_h": 24e-6}):
        assert cal.calibrate(**kwargs)["rms_residual_pct"] < 1.0


def test_other_packs_are_plausible(result):
    by = {(r["voltage_v"], r["throttle"]): r for r in cal.other_voltages(result)}
    for t in (0.5, 1.0):
        assert by[(7.4, t)]["rpm"] < by[(11.1, t)]["rpm"] < by[(14.8, t)]["rpm"]
    assert 20.0 < by[(14.8, 1.0)]["current_a"] < 40.0        # a 2205 on 4S with a 5-inch prop
    assert by[(7.4, 1.0)]["current_a"] < by[(11.1, 1.0)]["current_a"]
