"""Campaign execution: chunk-, thread- and resume-invariant Parquet, clear errors."""

import json

import numba
import pyarrow.parquet as pq
import pytest

from gimbal_mc.jobs.run import CampaignError, run_campaign
from gimbal_mc.service.cli import main

pytestmark = pytest.mark.slow

SPEC = {
    "name": "small", "seed": 11, "n_samples": 30, "t_end_s": 40.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25},
                    "T_S": {"kind": "uniform", "pct": 25}},
    "requirements": ["settling_time_5pct_s <= 40", "overshoot_pct <= 12"],
}
FILES = ("runs.parquet", "summary.parquet", "sensitivity.parquet", "summary_marginal.parquet", "summary_paired.parquet",
         "summary_quantile_diff.parquet", "summary_worse_by.parquet", "verdict.json")


@pytest.fixture(scope="module")
def reference_run(spec, contents, tmp_path_factory):
    out = tmp_path_factory.mktemp("one_chunk")
    run_campaign(spec(), out, chunk=30)
    return out, contents(out)


def test_results_are_complete_and_carry_provenance(reference_run):
    out, _ = reference_run
    runs = pq.read_table(out / "runs.parquet")
    assert runs.num_rows == 60
    df = runs.to_pandas()
    assert sorted(df.groupby("sample").size().unique()) == [2]
    assert {"sample", "gain", "K_V", "T_C", "T_S", "overshoot_pct", "settling_time_2pct_s", "status"} <= set(df)
    meta = runs.schema.metadata
    assert json.loads(meta[b"gimbal_mc.spec"])["name"] == "small"
    assert meta[b"gimbal_mc.preset"] == b"paper-fit" and meta[b"gimbal_mc.version"]
    assert json.loads(meta[b"gimbal_mc.parameters"])["nominal"]["K_V"] > 0 and meta[b"gimbal_mc.preset_sha256"]
    assert "feedback" in df and set(df["feedback"]) == {"W", "W/O"}
    assert json.loads((out / "spec.json").read_text())["seed"] == 11


def test_bitwise_identical_across_chunk_sizes_and_threads(spec, contents, reference_run, tmp_path):
    _, expected = reference_run
    run_campaign(spec(), tmp_path / "chunk7", chunk=7)
    assert contents(tmp_path / "chunk7") == expected
    previous = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        run_campaign(spec(), tmp_path / "one_thread", chunk=4)
    finally:
        numba.set_num_threads(previous)
    assert contents(tmp_path / "one_thread") == expected


def test_interrupted_then_resumed_run_is_identical_and_loses_nothing(spec, contents, reference_run, tmp_path):
    _, expected = reference_run
    out = tmp_path / "interrupted"
    partial = run_campaign(spec(), out, chunk=8, stop_after_chunks=2)
    assert partial.n_rows == 0 and not (out / "runs.parquet").exists()
    assert len(list((out / "parts").glob("*.parquet"))) == 2
    resumed = run_campaign(spec(), out, chunk=8, resume=True)
    assert resumed.chunks_run == 2  # only the missing chunks
    assert contents(out) == expected


def test_directory_guards(spec, reference_run, tmp_path):
    out, _ = reference_run
    with pytest.raises(CampaignError, match="--resume"):
        run_campaign(spec(), out, chunk=30)
    with pytest.raises(CampaignError, match="different campaign"):
        run_campaign(spec(seed=12), out, chunk=30, resume=True)


@pytest.mark.parametrize("dispersions, field", [
    ({"K_X": {"kind": "uniform", "pct": 10}}, "K_X"),
    ({"T_C": {"kind": "uniform", "pct": 150}}, "T_C"),
    ({"J_A": {"kind": "normal", "sigma_pct": 10}}, "J_A"),
])
def test_cli_refuses_bad_specs_with_exit_2(tmp_path, capsys, dispersions, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**SPEC, "dispersions": dispersions}))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert field in err and "Traceback" not in err


def test_cli_refuses_a_bad_requirement(tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**SPEC, "requirements": ["settling <= 40"]}))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "requirements" in capsys.readouterr().err


def test_cli_run_and_summarize(tmp_path, capsys):
    path = tmp_path / "small.json"
    path.write_text(json.dumps(SPEC))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--chunk", "16", "--quiet"]) == 0
    assert main(["summarize", str(tmp_path / "out"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {r["gain"] for r in report["paired"]} == {50.0}
    assert main(["summarize", str(tmp_path / "missing")]) == 2


def adaptive_spec(spec, target):
    return spec(n_samples=8, adaptive={"target_halfwidth_s": target, "max_samples": 24,
                                       "metric": "settling_time_5pct_s"})


def test_adaptive_stopping_stops_at_a_checkpoint_whatever_the_chunk(spec, contents, tmp_path):
    loose = run_campaign(adaptive_spec(spec, 1e6), tmp_path / "loose", chunk=5)
    assert loose.n_samples == 8 and loose.n_rows == 16
    tight = run_campaign(adaptive_spec(spec, 1e-12), tmp_path / "tight", chunk=5)
    assert tight.n_samples == 24 and tight.n_rows == 48  # never narrow enough: the cap
    other = run_campaign(adaptive_spec(spec, 1e-12), tmp_path / "tight3", chunk=3)
    assert contents(tmp_path / "tight3") == contents(tmp_path / "tight")
    # samples are the same as a fixed-size run's first samples
    fixed = run_campaign(spec(n_samples=24), tmp_path / "fixed", chunk=24)
    assert pq.read_table(tmp_path / "fixed" / "runs.parquet").to_pandas().equals(
        pq.read_table(tmp_path / "tight" / "runs.parquet").to_pandas())
    assert other.n_samples == fixed.n_samples == 24


def test_saltelli_campaign_writes_sobol_indices(spec, tmp_path):
    s = spec(n_samples=8, sampler="saltelli")
    run_campaign(s, tmp_path / "sobol", chunk=13)
    sens = pq.read_table(tmp_path / "sobol" / "sensitivity.parquet").to_pandas()
    sobol = sens[sens.method == "sobol"]
    assert set(sobol.parameter) == {"K_V", "T_C", "T_S"}
    assert {"S1", "ST", "S1_conf", "ST_conf"} <= set(sobol.columns)
    # the overshoot hardly depends on static friction once it breaks away
    row = sobol[(sobol.gain == 0.0) & (sobol.metric == "overshoot_pct")].set_index("parameter")
    assert row.loc["T_S", "ST"] < row.loc["K_V", "ST"] + row.loc["T_C", "ST"]
    assert (sens[sens.method == "spearman"].shape[0]) > 0


def test_level_sweep_runs_every_level_on_the_same_draws(spec, contents, tmp_path):
    import numpy as np
    import pandas as pd

    sweep = spec(n_samples=12, levels_pct=[0, 10, 25], requirements=["overshoot_pct <= 12"])
    out = tmp_path / "sweep"
    run_campaign(sweep, out, chunk=5)  # chunks straddle the levels
    runs = pd.read_parquet(out / "runs.parquet")
    assert len(runs) == 3 * 12 * 2
    assert runs.groupby("level_pct")["sample"].nunique().to_dict() == {0.0: 12, 10.0: 12, 25.0: 12}
    nominal = sweep.nominal()
    base = runs[runs["gain"] == 0].set_index("sample")
    # level 0 is the nominal plant: every sample gives the nominal run's metrics
    at0 = base[base["level_pct"] == 0]
    assert (at0["K_V"] == nominal["K_V"]).all() and at0["overshoot_pct"].nunique() == 1
    # draw j of level 10 is draw j of level 25 scaled by 10/25 (common random numbers across levels)
    for p in ("K_V", "T_C", "T_S"):
        rel10 = base.loc[12:23, p].to_numpy() / nominal[p] - 1
        rel25 = base.loc[24:35, p].to_numpy() / nominal[p] - 1
        np.testing.assert_allclose(rel10, rel25 * 10 / 25, rtol=1e-12, atol=1e-15)
        assert np.abs(rel25).max() <= 0.25 and np.abs(rel25).max() > 0.1
    summary = pd.read_parquet(out / "summary.parquet")
    paired = summary[(summary["kind"] == "paired") & (summary["metric"] == "overshoot_pct")]
    assert sorted(paired["level_pct"]) == [0.0, 10.0, 25.0]
    # each level's paired statistics are those of that level's runs alone
    at25 = runs[runs["level_pct"] == 25].pivot(index="sample", columns="gain", values="overshoot_pct")
    expected = (at25[50.0] - at25[0.0]).mean()
    got = paired.loc[paired["level_pct"] == 25, "mean_diff"].item()
    assert got == pytest.approx(expected, rel=1e-12)
    compliance = summary[summary["kind"] == "compliance"]
    assert set(compliance["level_pct"]) == {0.0, 10.0, 25.0}
    # the tidy file of a kind holds the same rows as its kind in the stacked one
    tidy = pd.read_parquet(out / "summary_paired.parquet")
    assert len(tidy) == (summary["kind"] == "paired").sum()
    html = (out / "report.html").read_text()
    assert 'id="levels"' in html and "Benefit against the dispersion level" in html
    assert "p95_diff" in html  # the level table shows the tail beside the mean
    verdict = json.loads((out / "verdict.json").read_text())
    assert [e["level_pct"] for e in verdict["gains"]] == [0.0, 10.0, 25.0]
    assert verdict["level_claim"] and any("paper's claim" in s for s in verdict["sentences"])
    # one chunk size or another: the same bytes
    run_campaign(sweep, tmp_path / "one_chunk", chunk=36)
    assert contents(tmp_path / "one_chunk") == contents(out)


def test_level_sweep_errors_name_the_field(spec):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"levels_pct: at the 125% level, dispersions.K_V: .*outside the physical range"):
        spec(levels_pct=[0, 125])
    with pytest.raises(ValidationError, match="levels_pct.*distinct"):
        spec(levels_pct=[5, 5])
    with pytest.raises(ValidationError, match="levels_pct.*adaptive"):
        spec(levels_pct=[5, 10], adaptive={"target_halfwidth_s": 0.1, "max_samples": 100})
    with pytest.raises(ValidationError, match="levels_pct"):
        spec(levels_pct=[-5])


def test_adaptive_stopping_with_several_gains_waits_for_the_widest_interval(spec, tmp_path):
    import numpy as np
    import pandas as pd

    from gimbal_mc.jobs.stats import t_interval

    def halfwidths(runs, n):
        wide = runs[runs["sample"] < n].pivot(index="sample", columns="gain", values="settling_time_5pct_s")
        return {g: float(np.subtract(*t_interval((wide[g] - wide[0.0]).to_numpy())[::-1]) / 2) for g in (25.0, 50.0)}

    # the half-widths at each checkpoint, from a fixed-size run of the cap
    full = spec(n_samples=24, gains=[0.0, 25.0, 50.0])
    run_campaign(full, tmp_path / "full", chunk=24)
    runs = pd.read_parquet(tmp_path / "full" / "runs.parquet")
    at8, at16 = halfwidths(runs, 8), halfwidths(runs, 16)
    # a target between the two gains' half-widths at 8 samples: one gain alone would stop there
    low, high = sorted(at8.values())
    assert low < high
    target = (low + high) / 2
    expected = 8 if max(at8.values()) < target else 16 if max(at16.values()) < target else 24
    assert expected > 8
    result = run_campaign(spec(n_samples=8, gains=[0.0, 25.0, 50.0],
                               adaptive={"target_halfwidth_s": target, "max_samples": 24,
                                         "metric": "settling_time_5pct_s"}), tmp_path / "adaptive", chunk=8)
    assert result.n_samples == expected


def test_progress_moves_by_samples_within_a_chunk_and_finalizing_is_announced(spec, contents, tmp_path, monkeypatch):
    """With the default runner the bar hears of every sub-batch of a chunk, not only of
    the chunk, then of the finalizing phase; the result is the same bytes as a run
    without progress (one batch per chunk)."""
    from gimbal_mc.jobs import run as run_mod

    calls, phases = [], []
    monkeypatch.setattr(run_mod, "PROGRESS_BATCH", 16)
    run_campaign(spec(), tmp_path / "p", chunk=60, progress=lambda d, t, s: calls.append((d, t)),
                 phase=phases.append)
    total = calls[-1][1]
    done = [d for d, _ in calls]
    assert done == sorted(done) and done[-1] == total
    assert len(calls) > -(-total // 60)  # more updates than chunks
    assert phases == ["finalizing"]
    run_campaign(spec(), tmp_path / "q", chunk=60)
    assert contents(tmp_path / "p") == contents(tmp_path / "q")
