"""The validity report on a reduced size: the acceptance figures and the CLI."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from gimbal_mc.jobs.studies.validity import COLUMNS, crossing_level, level_table, summary_lines, validity_report
from gimbal_mc.service.cli import main

LEVELS = (5.0, 10.0, 25.0)
SAMPLES = 40
# the exact model on the motor of an earlier calibration, on which these figures were
# designed; the calibrated preset's model (a velocity band) is exercised by the CLI test
EARLIER = {"K_BEMF": 0.014236142469981882, "K_T": 10.917507025491997, "J_A": 2480.3729615503853}
EXACT = {"derivative": "rate", "stick_band_rad_s": 0.0}


@pytest.fixture(scope="module")
def smooth():
    """T_S = 0: the holding limit is T_C and the nominal never sticks."""
    return validity_report(LEVELS, SAMPLES, gains=[0.0], t_end_s=100.0, nominal={"T_S": 0.0, **EARLIER}, **EXACT)


@pytest.fixture(scope="module")
def preset():
    """The preset with a static friction that holds the gimbal once near the peak: the
    nominal sticks, so every sample has stick-slip in play (the calibrated preset's own
    W/O nominal never sticks)."""
    return validity_report(LEVELS, SAMPLES, gains=[0.0], t_end_s=100.0, nominal={"T_S": 60.0, **EARLIER}, **EXACT)


def rows(t, cls, order):
    return t[(t["stick_slip"] == cls) & (t["order"] == order)].set_index("level_pct")


@pytest.mark.parametrize("which", ["smooth", "preset"])
def test_no_sample_is_dropped(which, request):
    t = request.getfixturevalue(which).table
    assert list(t.columns) == COLUMNS
    for _, g in t.groupby(["level_pct", "order"]):
        n = g.set_index("stick_slip")["n"]
        assert n["all"] == SAMPLES == n["none"] + n["in_play"]
        assert n["in_play"] == n["in_play_same"] + n["in_play_changed"]


def test_second_order_is_five_times_better_at_25pct_where_nothing_sticks(smooth):
    t = smooth.table
    o1, o2 = rows(t, "none", 1), rows(t, "none", 2)
    assert o1.loc[25.0, "n"] >= 10
    assert o2.loc[25.0, "traj_rms_error_rad"] <= o1.loc[25.0, "traj_rms_error_rad"] / 5
    ratio = smooth.findings["per_gain"][0.0]["none"]["order2_over_order1_at_25pct"]
    assert ratio == pytest.approx(o2.loc[25.0, "traj_rms_error_rad"] / o1.loc[25.0, "traj_rms_error_rad"])
    # below any sticking the errors scale like d^2 and d^3 (levels 5 and 10: a factor 2 in d)
    assert (o1.loc[5.0, "n"], o1.loc[10.0, "n"]) == (SAMPLES, SAMPLES)
    assert 3.5 < o1.loc[10.0, "traj_rms_error_rad"] / o1.loc[5.0, "traj_rms_error_rad"] < 4.5
    assert 7.0 < o2.loc[10.0, "traj_rms_error_rad"] / o2.loc[5.0, "traj_rms_error_rad"] < 9.0


def test_stick_slip_is_classified_and_shown(smooth, preset):
    # where a sample sticks and the nominal does not, its event sequence changed
    t = smooth.table
    changed = rows(t, "in_play_changed", 1)
    assert changed.loc[25.0, "n"] > 0 and changed.loc[25.0, "changed_fraction"] > 0
    assert changed.loc[5.0, "n"] == 0
    assert np.isfinite(changed.loc[25.0, "traj_rms_error_rad"])
    assert any("not differentiable" in line for line in summary_lines(smooth))
    assert any("| 25% | in_play_changed |" in line for line in level_table(smooth, 0.0))
    # a nominal that sticks: every sample has stick-slip in play, none is hidden
    p = preset.table
    stuck = rows(p, "in_play", 1)
    assert (stuck["n"] == SAMPLES).all() and (stuck["stick_fraction"] == 1.0).all()
    assert any("stick-slip in play from 5%" in line for line in summary_lines(preset))


def test_crossing_level_interpolates_between_levels():
    levels = np.array([5.0, 10.0, 20.0])
    assert crossing_level(levels, np.array([0.02, 0.06, 0.14]), 0.10) == pytest.approx(15.0)
    assert crossing_level(levels, np.array([0.2, 0.3, 0.4]), 0.10) == 5.0
    assert math.isnan(crossing_level(levels, np.array([0.01, 0.02, 0.03]), 0.10))


def test_cli_writes_table_figure_and_findings(tmp_path, capsys):
    out = tmp_path / "v"
    rc = main(["validity", "--levels", "10,25", "--samples", "12", "--gains", "0", "--t-end", "100",
               "--set", "T_S=0", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "first-order relative trajectory error passes 10%" in text
    assert "| 25% |" in text  # the per-level table
    table = pd.read_parquet(out / "validity.parquet")
    assert sorted(table["level_pct"].unique()) == [10.0, 25.0]
    assert (out / "validity.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    findings = json.loads((out / "validity.json").read_text())
    assert set(findings["per_gain"]["0.0"]) == {"none", "in_play", "in_play_same", "in_play_changed", "all"}


@pytest.mark.parametrize("argv, field", [
    (["--levels", "0,10"], "levels"),
    (["--levels", "10,120"], "levels"),
    (["--levels", "a,b"], "levels"),
    (["--levels", "10,10"], "levels"),
    (["--samples", "0"], "samples"),
    (["--params", "sigma"], "params"),
    (["--threshold", "2"], "threshold"),
    (["--gains", "0,nan"], "gains"),
    (["--seed", "-1"], "seed"),
    (["--set", "K_s=3"], "--set"),
    (["--set", "T_S"], "--set"),
    (["--set", "T_S=abc"], "T_S"),
    (["--set", "T_S=-1"], "T_S"),
    (["--t-end", "0"], "t-end"),
])
def test_cli_bad_input_exits_2_naming_the_field(tmp_path, capsys, argv, field):
    rc = main(["validity", *argv, "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith(f"gimbal-mc: error: {field}:") and "Traceback" not in err
    assert err.count("\n") == 1


def test_progress_counts_samples_up_to_the_total():
    calls = []
    result = validity_report((5.0, 10.0), 8, gains=[0.0], t_end_s=30.0, nominal={"T_S": 0.0, **EARLIER},
                             progress=lambda done, total: calls.append((done, total)), **EXACT)
    assert calls == [(8, 16), (16, 16)]
    assert len(result.table) > 0
