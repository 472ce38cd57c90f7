"""The calibration: its objective reproduces the preset's published residuals, a
reduced-size run is reproducible and writes a preset that reproduces its own residuals,
and the claims it rests on (non-identifiable R_M, the printed gain's size) hold."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.jobs.studies import calibration as cal

pytestmark = pytest.mark.slow


def test_preset_published_residuals_are_reproduced():
    doc = engine.preset_document("paper")
    prov = doc["provenance"]
    assert prov["status"] == "calibrated"
    published = prov["residuals"]
    assert [(r["case"], r["feedback"], r["metric"]) for r in published] == list(cal.TARGETS)
    paper = np.array([r["paper"] for r in published])
    assert np.array_equal(paper, cal.paper_values())
    residuals, objective = cal.preset_residuals(doc)
    np.testing.assert_allclose(residuals, [r["residual"] for r in published], rtol=0, atol=1e-6)
    assert objective == pytest.approx(prov["objective_value"], rel=1e-9, abs=1e-12)
    values = residuals + cal.paper_values()
    assert float(cal.rms_of_values(values)) == pytest.approx(prov["rms_normalized"], rel=1e-9)
    assert cal.acceptance(values) == dict(prov["acceptance"])
    # the stored effective gain is the paper's gain times the published scale
    assert abs(doc["parameters"]["K_s"]) == pytest.approx(prov["K_s_scale"] * prov["paper_gain"], rel=1e-12)


def test_objective_and_acceptance_on_known_values():
    paper = cal.paper_values()
    assert float(cal.objective_of_values(paper)) == 0.0
    assert float(cal.rms_of_values(paper)) == 0.0
    tol = np.array([cal.TOLERANCE[m] for _, _, m in cal.TARGETS])
    # every number off by exactly one tolerance: RMS 1, soft-L1 2*(sqrt(2) - 1)
    assert float(cal.rms_of_values(paper + tol)) == pytest.approx(1.0)
    assert float(cal.objective_of_values(paper - tol)) == pytest.approx(2 * (math.sqrt(2) - 1))
    # the paper's own numbers meet every acceptance criterion
    assert all(cal.acceptance(paper).values())
    worse = paper.copy()
    worse[cal.TARGETS.index(("T_C-20%", "W/O", "settling_time_s"))] = 40.0
    acc = cal.acceptance(worse)
    assert not acc["T_C-20%: W/O settling >= 1.5 x W"]
    assert acc["nominal within 1.5 pp and 3.5 s"]


def test_decode_maps_band_and_sign():
    x = np.array([[1.0, 2.0, 0.0, 0.0, 0.0, 0.0],
                  [1.0, 2.0, 0.0, 1.0, 1.0, 1.0]])
    frame, gains, band, stick = cal.decode(x)
    assert list(band) == [2, 5]
    assert list(stick) == [0.0, 0.0]  # no velocity-band column: the only (first) choice
    _, _, _, stick = cal.decode(np.column_stack([x, [0.0, 3.0]]))
    assert list(stick) == [0.0, cal.STICK_BANDS_RAD_S[3]]
    np.testing.assert_allclose(gains, [cal.PAPER_GAIN, -10.0 * cal.PAPER_GAIN])
    np.testing.assert_allclose(frame["K_T"], 10.0)
    np.testing.assert_allclose(frame["J_A"], 100.0)
    assert (frame["L_M"] == cal.L_M_FIXED).all()
    assert (frame["R_M"] == cal.R_M_FIXED).all()


def test_only_K_T_over_R_M_and_L_M_over_R_M_matter():
    """The reason R_M is not fitted: scaling R_M, K_T and L_M together changes nothing."""
    p = engine.load_preset("paper")
    _, options = cal.preset_options()
    rows = pd.DataFrame({"R_M": [p.R_M, 3.0 * p.R_M], "K_T": [p.K_T, 3.0 * p.K_T], "L_M": [p.L_M, 3.0 * p.L_M],
                         "T_C": [4.8, 4.8]})
    m = engine.simulate(rows, preset=p, t_end_s=100.0, **options)
    for col in ("overshoot_pct", "settling_time_2pct_s", "settling_time_5pct_s", "iae"):
        a, b = m[col].to_numpy(float)
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9), col


def test_printed_gain_of_50_has_no_measurable_effect():
    """Why an effective gain scale is fitted: on the calibrated plant, and on slower and
    faster inertias, K_s = 50 moves the settling time by far less than the table's 7 s."""
    p = engine.load_preset("paper")
    choice, options = cal.preset_options()
    col = cal.settling_column(choice.band_pct)
    for J in (p.J_A, 10.0 * p.J_A, 2500.0):
        frame = pd.DataFrame({"J_A": [J, J], "K_s": [0.0, choice.sign * cal.PAPER_GAIN]})
        m = engine.simulate(frame, preset=p, t_end_s=150.0, **options)
        s0, s50 = m[col].to_numpy(float)
        assert abs(s50 - s0) < 0.5 or (np.isnan(s0) and np.isnan(s50)), J


def test_reduced_calibration_is_reproducible_and_self_consistent(tmp_path):
    kw = {"popsize": 5, "maxiter": 1, "derivatives": ("rate",), "v_limits_V": (math.inf,)}
    a = cal.calibrate(7, **kw)
    b = cal.calibrate(7, **kw)
    assert a.best.objective == b.best.objective
    assert a.best.parameters == b.best.parameters
    assert [cal.fit_key(f) for f in a.fits] == ["rate_none", "rate_none_band"]
    assert a.fits[0].choice.stick_band_rad_s == 0.0 and a.fits[1].choice.stick_band_rad_s > 0.0
    assert np.isfinite(a.best.objective) and a.best.evaluations > 0
    text = cal.preset_text(a, command="test")
    doc = tomllib.loads(text)
    assert doc["provenance"]["seed"] == 7
    assert len(doc["provenance"]["residuals"]) == len(cal.TARGETS)
    engine.Parameters.from_mapping(doc["parameters"])  # a valid parameter set
    assert doc["options"]["stick_band_rad_s"] == a.best.choice.stick_band_rad_s
    assert doc["provenance"]["acceptance_violation"] == pytest.approx(
        float(cal.acceptance_violation(a.best.values)[0]))
    # the TOML writer keeps every number as it was computed (floats round-trip exactly)
    assert doc["provenance"]["objective_value"] == a.best.objective
    for k in ("K_BEMF", "K_T", "J_A", "K_s"):
        assert doc["parameters"][k] == a.best.parameters[k]
    assert [r["model"] for r in doc["provenance"]["residuals"]] == [float(v) for v in a.best.values]
    assert doc["options"]["v_limit_V"] == a.best.choice.v_limit_V  # inf is a TOML float
    assert doc["units"]["K_T"] == "in-lbf/A"
    residuals, objective = cal.preset_residuals(doc)
    np.testing.assert_allclose(residuals, [r["residual"] for r in doc["provenance"]["residuals"]], atol=1e-6)
    assert objective == pytest.approx(a.best.objective, rel=1e-9)


def test_ties_go_to_the_engine_default_options():
    def fit(d, v, obj):
        return cal.Fit(choice=cal.Choice(derivative=d, v_limit_V=v), parameters={}, K_s_scale=1.0, objective=obj,
                       values=np.zeros(len(cal.TARGETS)), evaluations=0, seconds=0.0)

    tied = [fit("error", math.inf, 2.044), fit("rate", math.inf, 2.055), fit("rate", 3000.0, 2.0)]
    assert cal.choose(tied).objective == 2.0  # 2.055 is not within 1% of 2.0
    tied[2] = fit("rate", 3000.0, 2.6)
    assert cal.choose(tied).choice.derivative == "rate" and math.isinf(cal.choose(tied).choice.v_limit_V)
    clear = [fit("error", math.inf, 1.5), fit("rate", math.inf, 2.055)]
    assert cal.choose(clear).choice.derivative == "error"


def test_acceptance_violation_is_zero_exactly_when_every_criterion_is_met():
    paper = cal.paper_values()
    assert float(cal.acceptance_violation(paper)[0]) == 0.0
    rng = np.random.default_rng(3)
    for _ in range(200):
        v = paper + rng.normal(0.0, 3.0, paper.shape)
        met = all(cal.acceptance(v).values())
        assert (float(cal.acceptance_violation(v)[0]) == 0.0) == met
    worse = paper.copy()
    worse[cal.TARGETS.index(("nominal", "W", "overshoot_pct"))] -= 1.5 + 0.75  # half a tolerance beyond
    assert float(cal.acceptance_violation(worse)[0]) == pytest.approx(0.5)


def test_a_velocity_band_must_meet_more_of_the_paper_than_the_exact_model():
    """The exact model wins unless a banded fit meets more acceptance criteria: the band
    costs the exact closed-loop sensitivities (prediction, validity)."""
    paper = cal.paper_values()
    one_miss = paper.copy()
    one_miss[cal.TARGETS.index(("T_C-20%", "W/O", "settling_time_s"))] = 30.0

    def fit(band, obj, values):
        return cal.Fit(choice=cal.Choice(stick_band_rad_s=band), parameters={}, K_s_scale=1.0, objective=obj,
                       values=values, evaluations=0, seconds=0.0)

    exact, banded = fit(0.0, 2.0, one_miss), fit(3e-3, 1.0, one_miss)
    assert cal.choose([exact, banded]) is exact  # same criteria met: better objective is not enough
    banded = fit(3e-3, 3.0, paper)
    assert cal.choose([exact, banded]) is banded  # meets all four


def test_search_refuses_an_unknown_objective():
    with pytest.raises(engine.ParameterError) as err:
        cal.search("rate", math.inf, seed=0, objective="rms")
    assert err.value.field == "objective"


@pytest.mark.slow
def test_the_robustness_check_agrees_with_the_paper_commands_table():
    """cal.criteria_under_moves (decision-vector space, what --robust selects with) against
    jobs.studies.paper.robustness (parameter space, what `gimbal-mc paper` prints) on the
    shipped paper-fit: two codings of "move each fitted constant by +-1 %"."""
    from gimbal_mc.jobs.studies import paper

    p = engine.load_preset("paper-fit")
    choice, options = cal.preset_options()
    bands = cal.STICK_MODELS["band"]
    x = np.array([math.log10(p.K_T), math.log10(p.J_A), math.log10(p.K_BEMF),
                  math.log10(abs(p.K_s) / cal.PAPER_GAIN), 0 if choice.band_pct == 2 else 1,
                  1 if p.K_s < 0 else 0, bands.index(options["stick_band_rad_s"])])
    met = cal.criteria_under_moves(x, bands, options, p)
    table = paper.robustness(preset="paper-fit")
    assert list(met) == list(table["criteria_met"])
    assert met[0] == 4 and met.min() == 4  # the shipped fit is the robust one: every move keeps all four
    other = x.copy()
    other[1] += 1.0  # ten times the inertia: a worse member
    pop = np.array([other, x])
    # the member whose worst move keeps the most criteria, the better objective on a tie
    picked = cal.robust_member(pop, np.array([1.0, 0.0]), bands, options, p)
    worst = [cal.criteria_under_moves(m, bands, options, p).min() for m in pop]
    assert worst[0] != worst[1]
    assert np.array_equal(picked, pop[int(np.argmax(worst))])
