"""The tail of the paired comparison and the verdict built on it.

Paired quantile differences against a direct numpy computation (on a real campaign's
runs.parquet and on synthetic data), the paired bootstrap (scipy's) against the count-based
one it replaced, the direction-aware win rate, and a verdict whose conclusion follows the data's tail.
"""

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from gimbal_mc.jobs import metric_info, stats, store
from gimbal_mc.jobs.run import run_campaign, summary_tables
from gimbal_mc.jobs.spec import CampaignSpec
from gimbal_mc.jobs.verdict import build_verdict, classify, mean_tail_phrase

PROBS = [0.5, 0.9, 0.95, 0.99]


def _runs(base, with_fb, metric="settling_time_2pct_s"):
    n = base.size
    return pd.concat([pd.DataFrame({"sample": np.arange(n), "gain": 0.0, metric: base, "status": "ok"}),
                      pd.DataFrame({"sample": np.arange(n), "gain": -1.0, metric: with_fb, "status": "ok"})],
                     ignore_index=True)


def count_based_paired_quantile_bootstrap(g, b, probs, n_boot, rng, batch=100):
    """The hand-written bootstrap jobs.stats used before scipy's: the same index draws, a
    resample's quantiles from index counts on each side's sorted values. Returns (low, high)."""
    n = g.size
    rng = np.random.default_rng(rng)
    h = probs * (n - 1)
    k0 = np.floor(h).astype(np.int64)
    k1 = np.minimum(k0 + 1, n - 1)
    frac = h - k0
    sides = [(np.argsort(x, kind="stable"), np.sort(x, kind="stable")) for x in (g, b)]
    theta = np.empty((probs.size, n_boot))
    for start in range(0, n_boot, batch):
        k = min(batch, n_boot - start)
        i = rng.integers(0, n, (k, n))
        counts = np.bincount((i + (np.arange(k) * n)[:, None]).ravel(), minlength=k * n).reshape(k, n)
        q = []
        for order, xs in sides:
            cum = np.cumsum(counts[:, order], axis=1)
            j0 = np.stack([np.minimum((cum <= a).sum(axis=1), n - 1) for a in k0])
            j1 = np.stack([np.minimum((cum <= a).sum(axis=1), n - 1) for a in k1])
            q.append(xs[j0] + frac[:, None] * (xs[j1] - xs[j0]))
        theta[:, start:start + k] = q[0] - q[1]
    return np.quantile(theta, [0.025, 0.975], axis=-1)


def test_paired_bootstrap_unchanged_by_scipy():
    rng = np.random.default_rng(4)
    g = np.round(rng.gamma(3.0, 10.0, 400), 1)  # ties: both ways of taking quantiles must still agree
    b = g * 0.9 + rng.normal(0.0, 3.0, 400)
    est, low, high = stats.paired_quantile_bootstrap(g, b, PROBS, n_boot=999, batch=100, rng=11)
    ref_low, ref_high = count_based_paired_quantile_bootstrap(g, b, np.asarray(PROBS), 999, 11)
    np.testing.assert_allclose(low, ref_low, rtol=0, atol=1e-12)
    np.testing.assert_allclose(high, ref_high, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est, np.quantile(g, PROBS) - np.quantile(b, PROBS), rtol=0, atol=1e-12)
    assert np.all(low < est) and np.all(est < high)
    # pairs stay together: with b = g + 1 every resample's difference is exactly -1
    _, low, high = stats.paired_quantile_bootstrap(g, g + 1.0, PROBS, n_boot=200)
    np.testing.assert_allclose(np.r_[low, high], -1.0, atol=1e-12)


def test_unsettled_runs_are_censored_at_the_horizon_and_counted():
    base = np.linspace(10.0, 40.0, 100)
    fb = base - 2.0
    fb[-3:] = np.nan  # three unsettled with feedback
    qd = stats.quantile_differences(_runs(base, fb), metrics=["settling_time_2pct_s"], t_end_s=150.0, n_boot=200)
    row = qd.set_index("quantile")
    assert (row["n_censored_gain"] == 3).all() and (row["n_censored_baseline"] == 0).all()
    assert (row["n_pairs_compared"] == 100).all()  # no pair dropped
    filled = np.where(np.isnan(fb), 150.0, fb)
    assert row.loc["p99", "q_diff"] == pytest.approx(np.quantile(filled, 0.99) - np.quantile(base, 0.99))
    assert bool(row.loc["p99", "censored"]) and not bool(row.loc["p50", "censored"])


def test_steady_state_error_wins_on_magnitude():
    # W has the smaller |error| in every pair, but the larger signed value in every pair
    base = np.full(50, -0.01)
    fb = np.full(50, 0.002)
    runs = _runs(base, fb, "steady_state_error_rad")
    row = stats.paired_benefit(runs, metrics=["steady_state_error_rad"], n_boot=100).iloc[0]
    assert metric_info.direction("steady_state_error_rad") == "abs_min"
    assert row.compared_on == "|x|" and row.n_wins == 50 and row.win_rate == 1.0
    assert row.mean_diff == pytest.approx(0.002 - 0.01)
    # the reverse: W's |error| larger though its signed value is smaller
    row = stats.paired_benefit(_runs(base * -0.1, base, "steady_state_error_rad"),
                               metrics=["steady_state_error_rad"], n_boot=100).iloc[0]
    assert row.n_wins == 0 and row.n_losses == 50


def _verdict_of(base, fb):
    runs = _runs(base, fb)
    tables = {"marginal": stats.summarize(runs, n_boot=300), "paired": stats.paired_benefit(runs, n_boot=300),
              "quantile_diff": stats.quantile_differences(runs, t_end_s=150.0, n_boot=300),
              "worse_by": stats.worse_by(runs, "settling_time_2pct_s", [1.0, 5.0], t_end_s=150.0)}
    return build_verdict(tables, metric="settling_time_2pct_s", gains=[0.0, -1.0], levels=None, t_end_s=150.0)


def test_verdict_direction_flips_with_the_tail():
    rng = np.random.default_rng(7)
    base = 30.0 + rng.normal(0.0, 3.0, 2000)
    # W: 3 s faster on 85 % of the samples, 12 s slower on the other 15 %
    slow = rng.random(2000) < 0.15
    fb_bad_tail = np.where(slow, base + 12.0, base - 3.0)
    v = _verdict_of(base, fb_bad_tail)
    entry = v["gains"][0]
    assert entry["mean"] == "better" and entry["tail"] == "worse"
    assert "better in the mean, worse in the tail" in v["sentences"][0]
    assert entry["quantile_diffs"]["p95"]["ci_low"] > 0
    assert any("p95" in s and "paired bootstrap" in s for s in v["sentences"])
    assert entry["worse_by"][1]["p_worse"] == pytest.approx(np.mean(fb_bad_tail - base > 5.0))
    # the same mean benefit, but the slow samples now 1 s faster: the tail flips
    fb_good_tail = np.where(slow, base - 1.0, base - 3.0)
    v = _verdict_of(base, fb_good_tail)
    assert v["gains"][0]["tail"] == "better"
    assert "better in the mean and in the tail" in v["sentences"][0]
    # W worse everywhere
    v = _verdict_of(base, base + 2.0)
    assert "worse in the mean and in the tail" in v["sentences"][0]


def test_classify_and_phrases():
    assert classify(-3.0, -1.0, -1.0) == "better" and classify(1.0, 2.0, -1.0) == "worse"
    assert classify(-1.0, 1.0, -1.0) == "not clearly different"
    assert classify(1.0, 2.0, 1.0) == "better"  # a larger-is-better metric
    assert mean_tail_phrase("better", "worse") == "better in the mean, worse in the tail"


@pytest.fixture(scope="module")
def small_campaign(tmp_path_factory):
    spec = CampaignSpec.from_mapping({
        "name": "tail", "seed": 5, "n_samples": 150, "t_end_s": 60.0,
        "requirements": ["settling_time_2pct_s <= 40"],
        "dispersions": {p: {"kind": "uniform", "pct": 25} for p in ("K_V", "T_C", "T_DL", "T_S", "sigma")}})
    out = tmp_path_factory.mktemp("tail")
    run_campaign(spec, out, chunk=75)
    return spec, out


def test_quantile_diffs_match_numpy_on_runs_parquet(small_campaign):
    spec, out = small_campaign
    runs = pd.read_parquet(out / "runs.parquet")
    qd = pd.read_parquet(out / "summary_quantile_diff.parquet")
    k_s = [g for g in spec.gains if g != 0][0]
    for metric in ("settling_time_2pct_s", "overshoot_pct", "steady_state_error_rad"):
        w = runs[runs.gain == k_s].sort_values("sample")[metric].to_numpy()
        wo = runs[runs.gain == 0.0].sort_values("sample")[metric].to_numpy()
        if metric == "steady_state_error_rad":
            w, wo = np.abs(w), np.abs(wo)
        if metric == "settling_time_2pct_s":  # unsettled: at least the horizon
            w, wo = np.nan_to_num(w, nan=spec.t_end_s), np.nan_to_num(wo, nan=spec.t_end_s)
        for name, p in zip(("p50", "p90", "p95", "p99"), PROBS):
            row = qd[(qd.metric == metric) & (qd["quantile"] == name)].iloc[0]
            assert row.q_diff == pytest.approx(np.quantile(w, p) - np.quantile(wo, p), rel=1e-12, abs=1e-12)
            assert row.q_diff_boot_ci_low <= row.q_diff <= row.q_diff_boot_ci_high or row.censored
    verdict = store.read_verdict(out)
    p95 = verdict["gains"][0]["quantile_diffs"]["p95"]
    row = qd[(qd.metric == "settling_time_2pct_s") & (qd["quantile"] == "p95")].iloc[0]
    assert (p95["estimate"], p95["ci_low"], p95["ci_high"]) == pytest.approx(
        (row.q_diff, row.q_diff_boot_ci_low, row.q_diff_boot_ci_high))


def test_parquet_provenance_units_and_tidy_summaries(small_campaign):
    spec, out = small_campaign
    schema = pq.read_schema(out / "runs.parquet")
    meta = schema.metadata
    params = json.loads(meta[b"gimbal_mc.parameters"])
    assert params["nominal"]["K_V"] == spec.nominal()["K_V"] and params["options"]["dt_s"] == 0.05
    assert params["options"]["v_limit_V"] is None  # no limit: infinity as null
    assert len(meta[b"gimbal_mc.preset_sha256"]) == 64 and meta[b"gimbal_mc.version"]
    assert meta[b"gimbal_mc.seed"] == b"5" and b"gimbal_mc.git_commit" in meta
    assert json.loads(meta[b"gimbal_mc.spec"])["name"] == "tail"
    runs = pd.read_parquet(out / "runs.parquet")
    assert set(runs["feedback"]) == {"W", "W/O"}
    assert (runs.loc[runs.gain == 0, "feedback"] == "W/O").all()
    sens = pd.read_parquet(out / "sensitivity.parquet")
    assert (sens["feedback"] == [("W/O" if g == 0 else "W") for g in sens["gain"]]).all()
    assert runs["peak_current_is_impulse"].all()  # the ideal derivative's t = 0 impulse sets the peak
    np.testing.assert_allclose(runs["impulse_current_A"], spec.nominal()["Kd"] / spec.nominal()["L_M"])
    for name in ("runs.parquet", "summary.parquet", "summary_marginal.parquet", "summary_paired.parquet",
                 "summary_quantile_diff.parquet", "summary_worse_by.parquet", "summary_compliance.parquet",
                 "sensitivity.parquet"):
        sch = pq.read_schema(out / name)
        for f in sch:
            assert f.metadata is not None and b"unit" in f.metadata and b"description" in f.metadata, (name, f.name)
            assert f.metadata[b"description"] != b"undeclared column", (name, f.name)
        assert "table" not in sch.names, name
        assert b"gimbal_mc.preset_sha256" in sch.metadata, name
    assert pq.read_schema(out / "runs.parquet").field("settling_time_2pct_s").metadata[b"unit"] == b"s"
    assert pq.read_schema(out / "runs.parquet").field("K_V").metadata[b"unit"] == b"in-lbf-s/rad"
    import pyarrow as pa
    for name, cols in (("summary_paired.parquet", ("n_pairs", "n_wins", "n_only_gain_settled")),
                       ("summary_marginal.parquet", ("n", "n_nan")), ("summary.parquet", ("n", "n_pairs")),
                       ("summary_compliance.parquet", ("n", "successes"))):
        sch = pq.read_schema(out / name)
        for c in cols:
            assert pa.types.is_integer(sch.field(c).type), (name, c)
    paired = pq.read_schema(out / "summary_paired.parquet").names
    assert "mean_diff_t_ci_low" in paired and "mean_diff_boot_ci_low" in paired
    assert "mean_boot_ci_low" in pq.read_schema(out / "summary_marginal.parquet").names


def test_summary_tables_are_plain_sql(small_campaign):
    import duckdb  # a test dependency: plain SQL over the tidy files is what a user runs

    _, out = small_campaign
    con = duckdb.connect()
    n = con.execute(f"SELECT count(*) FROM '{out / 'summary.parquet'}' WHERE kind = 'paired'").fetchone()[0]
    assert n > 0
    row = con.execute(f"SELECT q_diff FROM '{out / 'summary_quantile_diff.parquet'}' "
                      "WHERE metric = 'settling_time_2pct_s' AND quantile = 'p95'").fetchone()
    assert row is not None


def test_cli_tables_fit_80_columns_and_json_has_the_verdict(small_campaign, capsys):
    from rich.console import Console

    from gimbal_mc.service.cli import main
    from gimbal_mc.service.cli_summary import HEADLINE, print_summary

    _, out = small_campaign
    console = Console(width=80, record=True, force_terminal=False)
    print_summary(out, console)
    text = console.export_text()
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "…" not in text
    for metric in HEADLINE:
        assert metric in text  # whole, never cut
    assert "p95" in text and "paired bootstrap" in text  # the verdict's tail sentence
    capsys.readouterr()  # the recorded console printed too
    assert main(["summarize", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    q = doc["verdict"]["gains"][0]["quantile_diffs"]
    assert set(q) == {"p50", "p90", "p95", "p99"}
    assert all({"estimate", "ci_low", "ci_high"} <= set(v) for v in q.values())
