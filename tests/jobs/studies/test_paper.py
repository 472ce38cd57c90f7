"""`gimbal-mc paper` on a reduced Monte Carlo, the gain sweep and the CLI's bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.jobs.studies import calibration as cal
from gimbal_mc.jobs.studies import paper
from gimbal_mc.jobs.studies.gain_sweep import dispersed_samples, gain_sweep
from gimbal_mc.engine.reference import reference_run
from gimbal_mc.service.cli import main

pytestmark = pytest.mark.slow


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
    # the band-edge margins beside the settling times, and the robustness table, printed and written
    assert "band-edge margin" in printed and "+-1 %" in printed
    assert "preset motor: motor not energy-consistent" in printed  # the paper-fit's freed K_BEMF
    p_preset = paper.preset_setup()[0]
    assert (tables.loc[tables["source"] == "model", "K_BEMF_ratio"] == p_preset.K_BEMF_ratio).all()
    model_rows = tables[tables["source"] == "model"]
    assert model_rows["band_margin_rad"].notna().all() and model_rows["nearest_band_margin_rad"].notna().all()
    robust = pd.read_parquet(out / "robustness.parquet")
    assert len(robust) == 1 + 2 * len(paper.FITTED_CONSTANTS)
    # the hunting experiment, with its documented columns (units in the names)
    hunt = pd.read_parquet(out / "hunting.parquet")
    assert {"Ki_factor", "T_C_in_lbf", "T_S_in_lbf", "K_s", "feedback", "settling_time_2pct_s", "stick_count",
            "overshoot_pct", "band_margin_rad", "nearest_band_margin_rad", "source", "hunts"} <= set(hunt.columns)
    assert set(hunt["experiment"]) == {"search", "scan", "case", "K_s sweep"}
    assert set(hunt["source"]) == {"fast", "reference"}
    assert str(out / "hunting.parquet") in printed  # the CLI lists it among what it wrote
    curve = pd.read_parquet(out / "benefit_vs_level.parquet")
    assert list(curve["level_pct"]) == [0.0, 10.0, 25.0]
    assert (curve["benefit_ci_low_s"] <= curve["benefit_mean_s"] + 1e-12).all()
    assert (curve["benefit_mean_s"] <= curve["benefit_ci_high_s"] + 1e-12).all()


def test_band_margins_are_the_stuck_angles_distance_from_the_band_edge():
    """Each margin against an independent run: the final one from the run's own
    steady-state error, the nearest stuck angle from the reference model at that stick;
    and a stuck angle outside the band (margin < 0) comes before the settling time."""
    p, options, band = paper.preset_setup()
    edge = band / 100.0
    cases = ("T_C+20%", "K_V-20%")
    margins = paper.band_margins(cases=cases)
    assert len(margins) == 2 * len(cases)
    for _, row in margins.iterrows():
        q = paper.case_parameters(p, row["case"], row["feedback"])
        m = engine.simulate(None, preset=q, **options).iloc[0]
        assert row["band_margin_rad"] == pytest.approx(edge - abs(m["steady_state_error_rad"]), abs=1e-15)
        ref = reference_run(q, engine.make_options(**options), t_out=np.array([row["nearest_stick_t_s"]]))
        # to the engine's accuracy at dt_s = 0.05 s after several sticks (measured: up to 3e-6 rad)
        assert row["nearest_stuck_angle_rad"] == pytest.approx(ref.states["beta_rad"][0], abs=1e-5)
        assert ref.states["mode"][0] == 0  # the reference is stuck there too
        assert row["nearest_band_margin_rad"] == pytest.approx(edge - abs(1.0 - row["nearest_stuck_angle_rad"]))
        if row["nearest_band_margin_rad"] < 0:
            assert m[f"settling_time_{band}pct_s"] > row["nearest_stick_t_s"]


def test_robustness_moves_one_fitted_constant_by_one_percent():
    robust = paper.robustness()
    p, options, band = paper.preset_setup()
    assert list(robust["constant"]) == ["none"] + [c for c in paper.FITTED_CONSTANTS for _ in (0, 1)]
    criteria = list(cal.acceptance(np.zeros(len(cal.TARGETS))).keys())
    # the unperturbed row is the preset's own published acceptance
    residuals, _ = cal.preset_residuals()
    nominal = cal.acceptance(residuals + cal.paper_values())
    assert {c: bool(robust.iloc[0][c]) for c in criteria} == nominal
    for _, row in robust.iloc[1:].iterrows():
        assert row["value"] == pytest.approx(getattr(p, row["constant"]) * (1 + row["change_pct"] / 100), rel=1e-14)
        assert row["criteria_met"] == sum(bool(row[c]) for c in criteria)
        # the settling time a criterion turns on, from an independent run of that case
        q = paper.case_parameters(p.replace(**{row["constant"]: row["value"]}), "T_C+20%", "W/O")
        m = engine.simulate(None, preset=q, **options).iloc[0]
        assert row["T_C+20%_WO_s"] == pytest.approx(m[f"settling_time_{band}pct_s"], rel=1e-12)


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


def test_the_tables_run_on_a_preset_file(tmp_path):
    """A preset file whose only change is half the K_s: the W/O rows are the paper preset's,
    bitwise, and every W row differs."""
    import tomllib
    from importlib import resources

    text = (resources.files("gimbal_mc.engine.presets") / "paper-fit.toml").read_text()
    k_s = tomllib.loads(text)["parameters"]["K_s"]
    path = tmp_path / "half.toml"
    path.write_text(text.replace(f"K_s = {k_s!r}", f"K_s = {k_s * 0.5!r}"))
    assert paper.preset_setup(str(path))[0].K_s == k_s * 0.5
    mine = paper.paper_tables(preset=str(path))
    ours = paper.paper_tables()
    model = (mine["source"] == "model")
    wo, w = model & (mine["feedback"] == "W/O"), model & (mine["feedback"] == "W")
    pd.testing.assert_frame_equal(mine[wo].reset_index(drop=True), ours[wo].reset_index(drop=True))
    assert (mine.loc[w, "overshoot_pct"].to_numpy() != ours.loc[w, "overshoot_pct"].to_numpy()).all()
