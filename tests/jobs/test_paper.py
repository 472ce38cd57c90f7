"""`gimbal-mc paper` on a reduced Monte Carlo, the gain sweep and the CLI's bad input."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.jobs import calibration as cal
from gimbal_mc.jobs import paper
from gimbal_mc.jobs.gain_sweep import dispersed_samples, gain_sweep
from gimbal_mc.service.cli import main


def test_paper_command_reduced_size(tmp_path, capsys):
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--samples", "6", "--levels", "0,10,25"]) == 0
    printed = capsys.readouterr().out
    assert "T_C-20%" in printed
    for name in ("paper_tables.parquet", "benefit_vs_level.parquet", "paper_tables.png", "benefit_vs_level.png"):
        assert (out / name).stat().st_size > 0
        if name.endswith(".png"):
            assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tables = pd.read_parquet(out / "paper_tables.parquet")
    assert {"case", "source", "feedback", "overshoot_pct", "settling_time_s"} <= set(tables.columns)
    assert set(tables["case"]) == set(cal.CASES)
    assert len(tables) == len(cal.CASES) * 2 * 2
    assert not tables.duplicated(["case", "source", "feedback"]).any()
    # paper rows are the paper's printed numbers; T_DL and T_S have none
    for (case, fb), (ov, st) in cal.PAPER_TABLE.items():
        row = tables[(tables["case"] == case) & (tables["source"] == "paper") & (tables["feedback"] == fb)].iloc[0]
        assert (row["overshoot_pct"], row["settling_time_s"]) == (ov, st)
    assert tables[(tables["source"] == "paper") & tables["case"].str.startswith(("T_DL", "T_S"))]["overshoot_pct"].isna().all()
    # a model row equals an independent single run of that case
    p, options, band = paper.preset_setup()
    m = engine.simulate({"T_S": [p.T_S * 0.8]}, preset=p, gain=0.0, **options).iloc[0]
    row = tables[(tables["case"] == "T_S-20%") & (tables["source"] == "model") & (tables["feedback"] == "W/O")].iloc[0]
    assert row["overshoot_pct"] == pytest.approx(m["overshoot_pct"], rel=1e-12)
    assert row["settling_time_s"] == pytest.approx(m[f"settling_time_{band}pct_s"], rel=1e-12, nan_ok=True)
    curve = pd.read_parquet(out / "benefit_vs_level.parquet")
    assert list(curve["level_pct"]) == [0.0, 10.0, 25.0]
    assert (curve["benefit_ci_low_s"] <= curve["benefit_mean_s"] + 1e-12).all()
    assert (curve["benefit_mean_s"] <= curve["benefit_ci_high_s"] + 1e-12).all()


def test_benefit_at_level_zero_is_the_nominal_difference():
    curve = paper.benefit_vs_level([0.0], samples=3)
    nominal = paper.paper_tables()
    model = nominal[(nominal["case"] == "nominal") & (nominal["source"] == "model")].set_index("feedback")
    t_end = cal.T_END_S
    s = {fb: (v if math.isfinite(v) else t_end) for fb, v in model["settling_time_s"].items()}
    assert curve["benefit_mean_s"].iloc[0] == pytest.approx(s["W/O"] - s["W"], abs=1e-9)
    assert curve["benefit_ci_low_s"].iloc[0] == pytest.approx(curve["benefit_ci_high_s"].iloc[0])


def test_sweep_and_benefit_curve_share_paired_samples():
    """The sweep at gains (K_s, 0) is the benefit curve's W and W/O on the same draw."""
    p, options, band = paper.preset_setup()
    sweep = gain_sweep([p.K_s, 0.0], level=0.2, samples=12, seed=5, base=p, options=options, band_pct=band,
                       statistic_name="mean_settling_time_s")
    curve = paper.benefit_vs_level([20.0], samples=12, seed=5)
    assert sweep["mean_settling_time_s"].iloc[0] == pytest.approx(curve["settling_W_mean_s"].iloc[0], rel=1e-12)
    assert sweep["mean_settling_time_s"].iloc[1] == pytest.approx(curve["settling_WO_mean_s"].iloc[0], rel=1e-12)
    assert sweep["best"].sum() == 1
    best = sweep.loc[sweep["best"]].iloc[0]
    assert best["mean_settling_time_s"] == sweep["mean_settling_time_s"].min()


def test_dispersed_samples_stay_within_the_level():
    p = engine.load_preset("paper")
    d = dispersed_samples(p, 0.25, 2000, seed=1)
    for name in d.columns:
        ratio = d[name] / getattr(p, name)
        assert ratio.min() >= 0.75 and ratio.max() <= 1.25
        assert ratio.min() < 0.76 and ratio.max() > 1.24  # it does spread over the whole interval
    assert dispersed_samples(p, 0.25, 5, seed=1).equals(d.iloc[:5])


def test_gain_commands(capsys, tmp_path):
    assert main(["gain", "lq", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["stable"] is True
    assert all(re < 0 for re, _ in doc["eigenvalues"])
    out = tmp_path / "sweep.parquet"
    assert main(["gain", "sweep", "--samples", "4", "--level", "10", "--gains", "0,1000", "--out", str(out),
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["best_K_s"] in (0.0, 1000.0)
    assert len(pd.read_parquet(out)) == 2


@pytest.mark.parametrize("argv, field", [
    (["gain", "sweep", "--level", "150"], "level"),
    (["gain", "sweep", "--gains", "0,abc"], "gains"),
    (["gain", "sweep", "--samples", "0"], "samples"),
    (["gain", "lq", "--r", "0"], "r"),
    (["paper", "--out", "x", "--samples", "1"], "samples"),
    (["paper", "--out", "x", "--levels", "5,200"], "levels"),
    (["calibrate", "--v-limit", "-3", "--out", "x.toml"], "v-limit"),
    (["calibrate", "--popsize", "2", "--out", "x.toml"], "popsize"),
])
def test_bad_input_exits_2_naming_the_field(argv, field, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"error: {field}:" in err
    assert "Traceback" not in err
