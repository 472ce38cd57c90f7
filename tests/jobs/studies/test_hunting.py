"""The hunting case: the search finds one, the reference model confirms it, and the
"does feedback cure it" sentence follows the table."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.jobs.studies import hunting as h
from gimbal_mc.jobs.studies import paper

pytestmark = pytest.mark.slow  # the search and two Radau runs take about half a minute


@pytest.fixture(scope="module")
def table() -> pd.DataFrame:
    return h.hunting_table()


def _case(table: pd.DataFrame, source: str, feedback: str) -> pd.Series:
    sel = table[(table["experiment"] == "case") & (table["source"] == source) & (table["feedback"] == feedback)]
    assert len(sel) == 1
    return sel.iloc[0]


def test_the_searched_case_hunts_and_the_reference_agrees(table):
    wo = _case(table, "fast", "W/O")
    assert wo["T_C_in_lbf"] == pytest.approx(paper.preset_setup()[0].T_C * 0.8)
    assert wo["settling_time_2pct_s"] >= h.HUNT_SETTLING_S
    assert wo["sticks_after_overshoot"] >= 3 and wo["side_changes"] >= 2
    assert wo["longest_stick_s"] < 0.5 * wo["settling_time_2pct_s"]  # not one long stick
    assert wo["hunts"]
    # the row is an ordinary run of the constants it names (independent of the search code)
    p, options, band = paper.preset_setup()
    q = p.replace(T_C=wo["T_C_in_lbf"], T_S=wo["T_S_in_lbf"], Ki=p.Ki * wo["Ki_factor"], K_s=0.0)
    m = engine.simulate(None, preset=q, **options).iloc[0]
    assert wo["settling_time_2pct_s"] == pytest.approx(m[f"settling_time_{band}pct_s"], rel=1e-12)
    assert wo["stick_count"] == m["stick_count"]
    assert wo["Ki_V_rad_s"] == pytest.approx(q.Ki)
    # hunting near a knife edge would be a property of the integrator: the reference must agree
    for fb in ("W/O", "W"):
        fast, ref = _case(table, "fast", fb), _case(table, "reference", fb)
        assert ref["stick_count"] == fast["stick_count"]
        assert ref["sticks_after_overshoot"] == fast["sticks_after_overshoot"]
        # both settle within 0.05 s of each other, or neither settles in the horizon
        ts_ref, ts_fast = ref["settling_time_2pct_s"], fast["settling_time_2pct_s"]
        assert abs(ts_ref - ts_fast) <= 0.05 or (np.isnan(ts_ref) and np.isnan(ts_fast))
        assert ref["hunts"] == fast["hunts"]
    # the picked case is not itself on a knife edge
    assert abs(wo["nearest_band_margin_rad"]) >= h.MIN_PICK_MARGIN_RAD


def test_the_pick_and_the_boundary_follow_the_grid(table):
    grid = table[table["experiment"] == "search"]
    assert len(grid) == len(h.KI_FACTORS) * len(h.TS_RATIOS)
    kf, ratio = h.hunting_case(table)
    wo = _case(table, "fast", "W/O")
    assert (wo["Ki_factor"], wo["T_S_over_T_C"]) == pytest.approx((kf, ratio))
    eligible = grid["hunts"] & ~grid["unsettled"] & (grid["nearest_band_margin_rad"].abs() >= h.MIN_PICK_MARGIN_RAD)
    assert not (eligible & (grid["Ki_factor"] < kf - 1e-12)).any()
    b = h.boundary(table)
    assert list(b["T_S_over_T_C"]) == pytest.approx(sorted(h.TS_RATIOS))
    row = b[np.isclose(b["T_S_over_T_C"], ratio)].iloc[0]
    assert row["min_hunting_Ki_factor"] <= kf
    # the preset's own T_S/T_C (2.5) does not hunt at any Ki factor of the grid: the
    # calibrated model's 35.4 s is not hunting
    assert math.isnan(b.iloc[0]["min_hunting_Ki_factor"])
    # a late run through one long stick exists in the grid and is not called hunting
    late = grid[(grid["settling_time_2pct_s"] >= h.HUNT_SETTLING_S) & ~grid["hunts"]]
    assert (late["longest_stick_s"] > h.LONG_STICK_FRACTION * late["settling_time_2pct_s"]).any()


def test_the_K_s_sweep_is_the_case_at_each_gain(table):
    p = paper.preset_setup()[0]
    sweep = table[table["experiment"] == "K_s sweep"]
    assert list(sweep["K_s_multiple"]) == list(h.K_S_MULTIPLES)
    assert np.allclose(sweep["K_s"], np.array(h.K_S_MULTIPLES) * p.K_s)
    assert (np.sign(sweep["K_s"]) > 0).any() and (np.sign(sweep["K_s"]) < 0).any()  # both signs
    for mult, fb in ((0.0, "W/O"), (1.0, "W")):
        row = sweep[sweep["K_s_multiple"] == mult].iloc[0]
        case = _case(table, "fast", fb)
        for col in ("settling_time_2pct_s", "stick_count", "overshoot_pct"):
            assert row[col] == pytest.approx(case[col], rel=1e-12, nan_ok=True)
    lines = h.hunting_lines(table)
    assert lines[-1].strip() == h.feedback_verdict(table)
    assert any("reference" in line for line in lines)


def test_the_verdict_flips_when_the_W_run_is_one_that_cures_it(table):
    """Relabel a swept gain that does not hunt as W: the sentence must say 'cures it';
    relabel one that still hunts: it must not."""
    sweep = table[(table["experiment"] == "K_s sweep") & (table["K_s"] != 0.0)]
    cures = sweep[~sweep["hunts"] & (sweep["settling_time_2pct_s"] < h.HUNT_SETTLING_S)]
    hunts = sweep[sweep["hunts"]]
    for rows, expect in ((cures, True), (hunts, False)):
        if rows.empty:
            continue
        t = table.copy()
        w = t.index[(t["experiment"] == "case") & (t["source"] == "fast") & (t["feedback"] == "W")][0]
        for col in ("K_s", "settling_time_2pct_s", "stick_count", "overshoot_pct", "hunts"):
            t.at[w, col] = rows.iloc[0][col]
        assert ("cures it" in h.feedback_verdict(t)) is expect
    assert not (cures.empty and hunts.empty)


def _synthetic(s_wo: float, s_w: float, w_hunts: bool) -> pd.DataFrame:
    rows = [{"experiment": "case", "source": "fast", "feedback": fb, "K_s": k, "settling_time_2pct_s": s,
             "stick_count": n, "overshoot_pct": 10.0, "hunts": hu}
            for fb, k, s, n, hu in (("W/O", 0.0, s_wo, 7, True), ("W", -1.0, s_w, 5, w_hunts))]
    return pd.DataFrame(rows)


@pytest.mark.parametrize("s_w, w_hunts, word", [
    (40.0, False, "cures it"),
    (100.0, True, "helps but does not cure it"),
    (119.5, True, "does nothing"),
    (130.0, True, "makes it worse"),
    (95.0, False, "helps but does not cure it"),  # no longer hunting, but still late
    (float("nan"), True, "makes it worse"),  # unsettled counts as settling at the horizon
])
def test_verdict_on_synthetic_tables(s_w, w_hunts, word):
    text = h.feedback_verdict(_synthetic(120.0, s_w, w_hunts))
    assert f"K_s = -1 {word}:" in text


def test_stick_sequence_and_classification_on_a_synthetic_run():
    dt = 0.05
    t = np.round(np.arange(0.0, 10.0 + dt / 2, dt), 10)
    stuck = np.zeros(t.size, bool)
    beta = np.linspace(0.0, 1.0, t.size)
    stuck[0] = True  # the rest before the t = 0 breakaway
    for a, b_, angle in ((2.0, 3.0, 1.03), (4.0, 5.0, 0.97), (6.0, 7.0, 1.025), (8.0, 9.0, 0.98)):
        sel = (t >= a - 1e-9) & (t <= b_ + 1e-9)
        stuck[sel] = True
        beta[sel] = angle
    seq = h.stick_sequence(t, beta, stuck, dt)
    assert list(seq["start_s"]) == pytest.approx([2.0, 4.0, 6.0, 8.0])
    assert list(seq["duration_s"]) == pytest.approx([1.0] * 4)
    c = h.classify(seq, t_first_over_s=1.5, settling_s=95.0, t_end_s=150.0, r=1.0, edge_rad=0.02)
    assert (c["sticks_after_overshoot"], c["side_changes"], c["hunts"]) == (4, 3, True)
    # the same sticks all on one side: late, but not hunting
    one_side = seq.assign(angle_rad=[1.03, 1.025, 1.022, 1.021])
    assert not h.classify(one_side, 1.5, 95.0, 150.0, 1.0, 0.02)["hunts"]
    # one long stick dominating the settling time
    long = seq.assign(duration_s=[60.0, 1.0, 1.0, 1.0])
    assert not h.classify(long, 1.5, 95.0, 150.0, 1.0, 0.02)["hunts"]
    # settles early: not hunting however many sticks
    assert not h.classify(seq, 1.5, 30.0, 150.0, 1.0, 0.02)["hunts"]
