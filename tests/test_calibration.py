"""The calibration of the 5-inch drive on a1_11.csv and a1_7.csv: re-runnable, shipped as airframe data,
robust, and checked on the same motor's 2S sweeps with other propellers."""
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
    """Both voltages with one set of parameters (an 11 V-only fit reaches 0.8 % / 1.6 % there, and
    misses the 2S current by up to 34 %)."""
    assert len(result["points_2s"]) == 10
    for p in result["points"] + result["points_2s"]:
        assert abs(p["rpm_error_pct"]) < 5.0
        assert abs(p["current_error_pct"]) < 7.0
    for p in result["points"]:
        assert abs(p["thrust_error_pct"]) < 10.0
    assert result["rms_residual_pct"] < 3.0


def test_held_out_2s_sweeps_of_other_propellers(result):
    """The same motor and ESC with propellers 2 and 6: their C_P fitted on their 11 V sweep, their
    2S sweep (in no fit) predicted. The ripple loss is what carries the current across voltages:
    the same joint fit without it predicts those 2S currents worse."""
    cross = cal.cross_check(result)
    assert cross["a2"]["check_max_rpm_pct"] < 5.0 and cross["a2"]["check_max_current_pct"] < 5.0
    assert cross["a6"]["check_max_rpm_pct"] < 7.0 and cross["a6"]["check_max_current_pct"] < 12.0
    study = cal.voltage_loss_study()
    ripple = study["forms"]["pwm_ripple"]["joint_a1"]["cross_check"]
    none = study["forms"]["none"]["joint_a1"]["cross_check"]
    for k in ("a2", "a6"):
        assert ripple[k]["check_rms_current_pct"] < 0.7 * none[k]["check_rms_current_pct"]
    # the study's ripple term is the model's, c = R_r / (12 (L f)^2): the same value within its
    # standard error (the fits stop at different points of a shallow valley)
    c = study["forms"]["pwm_ripple"]["joint_a1"]["coefficient"]
    r_r = c * 12 * (result["inductance_h"] * result["pwm_frequency_hz"]) ** 2
    name = "pwm_ripple_resistance_ohm"
    assert abs(r_r - result["params"][name]) < result["std_error"][name]


def test_physical_parameters_not_a_curve(result):
    p = result["params"]
    assert result["k_e"] == pytest.approx(60 / (2 * np.pi * 2600) / 2)      # the nameplate KV
    assert 0.03 <= p["phase_to_phase_resistance_ohm"] <= 0.15
    # no-load current at 11 V: data sheets of 2205 motors give 1-2 A; the lumped mechanical loss here
    # (B at its bound: the data's w^2 losses are split between B and C_P only loosely) is above that
    w0 = 11.0 * 2600 * np.pi / 30
    no_load_a = (p["friction_torque_n_m"] + p["viscous_damping_n_m_s_rad"] * w0) / (2 * result["k_e"])
    assert 1.0 < no_load_a < 6.0
    # the ripple sees far more than the DC winding resistance (iron and AC copper losses at f_pwm)
    assert p["pwm_ripple_resistance_ohm"] > 3 * p["phase_to_phase_resistance_ohm"]
    # the static figure of merit C_T^1.5 / (sqrt 2 C_P) of a 5-inch propeller: 0.4-0.7
    cp = p["power_coefficient"] + p["power_coefficient_per_krpm"] * 12.0
    assert 0.4 < result["thrust_coefficient"][2] ** 1.5 / (np.sqrt(2) * cp) < 0.7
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
        assert cal.calibrate(**kwargs)["rms_residual_pct"] < 3.5


def test_other_packs_are_plausible(result):
    by = {(r["voltage_v"], r["throttle"]): r for r in cal.other_voltages(result)}
    for t in (0.5, 1.0):
        assert by[(7.4, t)]["rpm"] < by[(11.1, t)]["rpm"] < by[(14.8, t)]["rpm"]
    assert 20.0 < by[(14.8, 1.0)]["current_a"] < 40.0        # a 2205 on 4S with a 5-inch prop
    assert by[(7.4, 1.0)]["current_a"] < by[(11.1, 1.0)]["current_a"]


def test_voltage_loss_study_states_the_evidence():
    """The held-out 2S sweep: at equal rpm and thrust the 11 V sweep draws more power, the more the
    faster; each candidate loss term is fitted on one sweep and checked on the other, per point."""
    study = cal.voltage_loss_study()
    dp = [q["difference_w"] for q in study["matched_power_difference"]]
    assert len(dp) == 6 and all(d > 0 for d in dp) and np.all(np.diff(dp[1:]) > 0)
    top = study["matched_power_difference"][-1]
    assert top["thrust_hi_n"] == pytest.approx(top["thrust_lo_n"], rel=0.02)       # equal shaft power
    assert top["difference_w"] > 0.15 * top["power_hi_w"]
    assert set(study["forms"]) == {"none", *cal.LOSS_FORMS}
    for name, entry in study["forms"].items():
        for tag, n_check in (("fit_11V_check_2S", 10), ("fit_2S_check_11V", 9)):
            r = entry[tag]
            assert len(r["check_rpm_pct"]) == len(r["check_current_pct"]) == n_check
            # no candidate carries over within the thrust-stand tolerance (docs/electrical.md section 6)
            assert r["check_max_current_pct"] > 10.0 or r["check_max_rpm_pct"] > 5.0, (name, tag)
    # the 11 V sweep alone rejects the ripple term (its coefficient goes to its bound, zero)
    assert study["forms"]["pwm_ripple"]["fit_11V_check_2S"]["coefficient"] < 1e-3
