"""The validity report on a reduced size: the acceptance figures and the CLI."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from jobs.validity import COLUMNS, crossing_level, validity_report
from service.cli import main

LEVELS = (5.0, 10.0, 25.0)
SAMPLES = 40


@pytest.fixture(scope="module")
def report():
    return validity_report(LEVELS, SAMPLES, gains=[0.0], t_end_s=100.0)


def rows(t, cls, order):
    return t[(t["stick_slip"] == cls) & (t["order"] == order)].set_index("level_pct")


def test_no_sample_is_dropped(report):
    t = report.table
    assert list(t.columns) == COLUMNS
    for _, g in t.groupby(["level_pct", "order"]):
        n = g.set_index("stick_slip")["n"]
        assert n["all"] == SAMPLES == n["none"] + n["in_play"]


def test_second_order_is_five_times_better_at_25pct_where_nothing_sticks(report):
    t = report.table
    o1, o2 = rows(t, "none", 1), rows(t, "none", 2)
    assert o1.loc[25.0, "n"] >= 10
    assert o2.loc[25.0, "traj_rms_error_rad"] <= o1.loc[25.0, "traj_rms_error_rad"] / 5
    ratio = report.findings["per_gain"][0.0]["none"]["order2_over_order1_at_25pct"]
    assert ratio == pytest.approx(o2.loc[25.0, "traj_rms_error_rad"] / o1.loc[25.0, "traj_rms_error_rad"])
    # below any sticking the errors scale like d^2 and d^3 (levels 5 and 10: a factor 2 in d)
    assert (o1.loc[5.0, "n"], o1.loc[10.0, "n"]) == (SAMPLES, SAMPLES)
    assert 3.5 < o1.loc[10.0, "traj_rms_error_rad"] / o1.loc[5.0, "traj_rms_error_rad"] < 4.5
    assert 7.0 < o2.loc[10.0, "traj_rms_error_rad"] / o2.loc[5.0, "traj_rms_error_rad"] < 9.0


def test_stick_slip_is_shown_and_breaks_the_second_order(report):
    t = report.table
    stuck1, stuck2 = rows(t, "in_play", 1), rows(t, "in_play", 2)
    assert stuck1.loc[25.0, "n"] > 0 and stuck1.loc[25.0, "stick_fraction"] > 0
    # where a sample sticks and the nominal does not, the Taylor series does not converge
    assert stuck2.loc[25.0, "traj_rms_error_rad"] > stuck1.loc[25.0, "traj_rms_error_rad"] / 5
    assert stuck2.loc[25.0, "traj_rms_error_rad"] > 5 * rows(t, "none", 2).loc[25.0, "traj_rms_error_rad"]


def test_crossing_level_interpolates_between_levels():
    levels = np.array([5.0, 10.0, 20.0])
    assert crossing_level(levels, np.array([0.02, 0.06, 0.14]), 0.10) == pytest.approx(15.0)
    assert crossing_level(levels, np.array([0.2, 0.3, 0.4]), 0.10) == 5.0
    assert math.isnan(crossing_level(levels, np.array([0.01, 0.02, 0.03]), 0.10))


def test_cli_writes_table_figure_and_findings(tmp_path, capsys):
    out = tmp_path / "v"
    rc = main(["validity", "--levels", "10,25", "--samples", "12", "--gains", "0", "--t-end", "100",
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "first-order relative trajectory error passes 10%" in text
    assert "| 25% |" in text  # the per-level table
    table = pd.read_parquet(out / "validity.parquet")
    assert sorted(table["level_pct"].unique()) == [10.0, 25.0]
    assert (out / "validity.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    findings = json.loads((out / "validity.json").read_text())
    assert set(findings["per_gain"]["0.0"]) == {"none", "in_play", "all"}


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
    (["--t-end", "0"], "t-end"),
])
def test_cli_bad_input_exits_2_naming_the_field(tmp_path, capsys, argv, field):
    rc = main(["validity", *argv, "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith(f"gimbal-mc: error: {field}:") and "Traceback" not in err
    assert err.count("\n") == 1
