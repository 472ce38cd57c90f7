"""The physical `ssf` preset and its calibration (jobs/studies/ssf.py, issue 11 item 3)."""

import math

import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import K_BEMF_PER_K_T, model_options, preset_document, preset_parameters
from gimbal_mc.jobs.studies import calibration as cal
from gimbal_mc.jobs.studies import ssf


@pytest.fixture(scope="module")
def doc():
    return preset_document("ssf")


def test_the_ssf_preset_is_held_to_its_physical_ranges(doc):
    p = preset_parameters(doc)
    o = model_options(doc)
    assert "K_BEMF" not in doc["parameters"] and not doc["parameters"].get("K_BEMF_free", False)
    assert p.energy_consistent and p.K_BEMF == pytest.approx(K_BEMF_PER_K_T * p.K_T, rel=1e-15)
    assert ssf.BUS_RANGE_V[0] <= o["v_limit_V"] <= ssf.BUS_RANGE_V[1]
    assert math.isfinite(o["i_limit_A"]) and math.isfinite(o["derivative_filter_N"])
    assert ssf.J_A_RANGE[0] <= p.J_A <= ssf.J_A_RANGE[1]
    assert p.L_M == pytest.approx(ssf.L_OVER_R_S * p.R_M, rel=1e-12)
    for name in ("K_V", "T_C", "T_DL", "T_S", "sigma", "Kp", "Ki", "Kd"):  # the paper's
        assert getattr(p, name) == getattr(engine.load_preset("paper-fit"), name), name
    stall = p.K_T * min(o["i_limit_A"], o["v_limit_V"] / p.R_M)
    assert stall >= ssf.STALL_MARGIN * ssf.T_S_HIGH_FACTOR * p.T_S  # it breaks T_S + 25 % away with margin


def test_the_published_residuals_and_verdicts_are_reproduced(doc):
    residuals, _ = cal.preset_residuals(doc)
    published = doc["provenance"]["residuals"]
    assert [(r["case"], r["feedback"], r["metric"]) for r in published] == list(cal.TARGETS)
    np.testing.assert_allclose(residuals, [r["residual"] for r in published], atol=1e-6)
    values = residuals + cal.paper_values()
    assert cal.acceptance(values) == doc["provenance"]["acceptance"]


def test_the_published_robustness_is_reproduced(doc):
    """The preset's [provenance] robustness rows (each fitted constant +-1 %) come back
    from its own constants."""
    o = model_options(doc)
    p = preset_parameters(doc)
    c = ssf.Candidate(K_T=p.K_T, R_M=p.R_M, J_A=p.J_A, v_limit_V=o["v_limit_V"], i_limit_A=o["i_limit_A"],
                      derivative_filter_N=o["derivative_filter_N"], anti_windup_time_s=o["anti_windup_time_s"],
                      K_s=p.K_s, derivative=o["derivative"], stick_band_rad_s=o["stick_band_rad_s"],
                      band_pct=int(doc["options"]["settling_band_pct"]))
    rows = ssf.robustness(c, p).rows
    published = doc["provenance"]["robustness"]
    assert [r["moved"] for r in rows] == [r["moved"] for r in published]
    assert [r["criteria_met"] for r in rows] == [r["criteria_met"] for r in published]


def test_decode_maps_the_decision_vector_to_a_consistent_plant():
    x = np.array([2.0, 1.0, 3.0e4, 130.0, 0.5, 1.0, 1.5, 5.0, 1.0, 5.0, 0.0])
    c = ssf.decode(x, "error")
    assert c.K_T == pytest.approx(100.0) and c.R_M == pytest.approx(10.0) and c.J_A == 3.0e4
    assert c.i_limit_A == pytest.approx(10 ** 0.5) and c.derivative_filter_N == pytest.approx(10.0)
    assert c.K_s == pytest.approx(-1e5 * cal.PAPER_GAIN) and c.stick_band_rad_s == ssf.STICK_BANDS[5]
    assert c.band_pct == 2
    assert c.parameters()["K_BEMF"] == pytest.approx(K_BEMF_PER_K_T * 100.0)
    assert c.parameters()["L_M"] == pytest.approx(ssf.L_OVER_R_S * 10.0)
    assert c.stall_torque() == pytest.approx(100.0 * min(10 ** 0.5, 130.0 / 10.0))


def test_a_weak_drive_is_penalized_as_a_criterion():
    base = engine.load_preset("ssf")
    c = ssf.Candidate(K_T=1.0, R_M=10.0, J_A=3e4, v_limit_V=120.0, i_limit_A=1.0, derivative_filter_N=10.0,
                      anti_windup_time_s=10.0, K_s=0.0, derivative="rate", stick_band_rad_s=0.0)
    assert ssf.stall_violation(c, base) == pytest.approx(1.5 * 1.25 - 1.0 / 12.0)
    assert ssf.stall_violation(c.moved("K_T", 100.0), base) == 0.0


@pytest.mark.slow
def test_a_reduced_ssf_calibration_is_reproducible(tmp_path):
    kw = {"popsize": 5, "maxiter": 1, "derivatives": ("rate",)}
    a = ssf.calibrate(3, **kw)
    b = ssf.calibrate(3, **kw)
    assert a.candidate == b.candidate and a.score == b.score
    assert a.score == pytest.approx(ssf.score(ssf.evaluate(a.candidate), a.candidate, engine.load_preset("ssf")))
    text = ssf.preset_text(a, command="test")
    path = tmp_path / "ssf.toml"
    path.write_text(text)
    p = engine.load_preset(str(path))
    assert p.energy_consistent and p.K_T == pytest.approx(a.candidate.K_T)
    assert engine.params.preset_options(str(path))["i_limit_A"] == pytest.approx(a.candidate.i_limit_A)


def test_paper_is_an_alias_of_paper_fit_and_unknown_names_list_both():
    assert engine.load_preset("paper") == engine.load_preset("paper-fit")
    assert engine.params.preset_options("paper") == engine.params.preset_options("paper-fit")
    with pytest.raises(engine.ParameterError, match="paper-fit, ssf"):
        engine.load_preset("nope")


def test_a_named_preset_brings_its_own_options_to_simulate():
    """simulate(preset="ssf") runs ssf's limits and filter, not the default preset's options."""
    o = engine.params.preset_options("ssf")
    named = engine.simulate(None, preset="ssf").iloc[0]
    explicit = engine.simulate(None, preset=engine.load_preset("ssf"), **o).iloc[0]
    assert named.overshoot_pct == explicit.overshoot_pct
    assert named.peak_current_A <= o["i_limit_A"] * (1 + 1e-12)
