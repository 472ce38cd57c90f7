"""jobs.stats against textbook cases."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from gimbal_mc.jobs import stats


def make_runs(n=200, seed=1, gains=(0.0, 50.0)):
    """Synthetic paired table: settling 30 s +- noise at gain 0, exactly 5 s faster at gain 50."""
    rng = np.random.default_rng(seed)
    base = 30.0 + rng.normal(0.0, 2.0, n)
    frames = []
    for g in gains:
        frames.append(pd.DataFrame({
            "sample": np.arange(n), "gain": float(g), "K_V": rng.uniform(0.9, 1.1, n),
            "settling_time_2pct_s": base - 0.1 * g, "overshoot_pct": rng.uniform(0, 10, n),
            "status": "ok"}))
    return pd.concat(frames, ignore_index=True)


# ----------------------------------------------------------------------------- Wilks


@pytest.mark.parametrize("n, rank", [(59, 59), (92, 92), (93, 92), (123, 122), (124, 122), (153, 150)])
def test_wilks_rank_95_95(n, rank):
    assert stats.wilks_upper_index(n) == rank


def test_wilks_rank_is_binomial_definition():
    for n in (59, 93, 124, 300):
        r = stats.wilks_upper_index(n)
        # P(at least 95% below X_(r)) = P(Bin(n, .95) <= r - 1): reaches 0.95 at r, not at r - 1
        assert sps.binom.cdf(r - 1, n, 0.95) >= 0.95 > sps.binom.cdf(r - 2, n, 0.95)
        # the same through the beta law of the r-th uniform order statistic
        assert sps.beta.sf(0.95, r, n - r + 1) == pytest.approx(sps.binom.cdf(r - 1, n, 0.95))


def test_wilks_too_few_is_none_and_nan():
    assert stats.wilks_upper_index(58) is None
    assert math.isnan(stats.wilks_upper_bound(np.arange(58.0)))


def test_wilks_bound_picks_order_statistic():
    x = np.random.default_rng(0).permutation(np.arange(1.0, 125.0))
    assert stats.wilks_upper_bound(x[:59]) == np.max(x[:59])
    assert stats.wilks_upper_bound(x[:93]) == np.sort(x[:93])[-2]
    assert stats.wilks_upper_bound(x) == 122.0  # third largest of 1..124
    assert stats.wilks_upper_bound(np.r_[x[:59], np.nan, np.inf]) == np.max(x[:59])  # non-finite ignored


def test_wilks_bound_covers_at_nominal_rate():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(2000, 59))
    bounds = np.array([stats.wilks_upper_bound(row) for row in x])
    covered = np.mean(sps.norm.cdf(bounds) >= 0.95)
    assert 0.93 <= covered <= 0.97  # exact confidence 1 - 0.95**59 = 0.9515


# ----------------------------------------------------------------------------- binomial intervals


def test_wilson_textbook():
    low, high = stats.wilson_interval(8, 10, 0.95)
    assert (round(low, 3), round(high, 3)) == (0.490, 0.943)


def test_clopper_pearson_textbook():
    low, high = stats.clopper_pearson_interval(8, 10, 0.95)
    assert (round(low, 3), round(high, 3)) == (0.444, 0.975)
    assert stats.clopper_pearson_interval(0, 10) == (0.0, pytest.approx(1 - 0.025 ** 0.1))
    assert stats.clopper_pearson_interval(10, 10) == (pytest.approx(0.025 ** 0.1), 1.0)


# The formulas jobs.stats computed by hand before it called scipy: the numbers must not move.

def old_wilson(k, n, confidence):
    z = sps.norm.ppf(0.5 + confidence / 2.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def old_clopper_pearson(k, n, confidence):
    a = 1.0 - confidence
    low = 0.0 if k == 0 else float(sps.beta.ppf(a / 2, k, n - k + 1))
    high = 1.0 if k == n else float(sps.beta.ppf(1 - a / 2, k + 1, n - k))
    return low, high


def old_t(x, confidence):
    half = sps.t.ppf(0.5 + confidence / 2.0, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return x.mean() - half, x.mean() + half


def old_sign(x, confidence):
    x = np.sort(x)
    n = x.size
    cdf = sps.binom.cdf(np.arange(n), n, 0.5)
    ok = np.flatnonzero(cdf <= (1.0 - confidence) / 2.0)
    if not ok.size:
        return math.nan, math.nan, math.nan
    k = int(ok[-1]) + 1
    return x[k - 1], x[n - k], 1.0 - 2.0 * cdf[k - 1]


CASES = [(k, n) for n in (1, 2, 7, 51, 1000, 20000) for k in sorted({0, 1, n // 3, n - 1, n})]


@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_binomial_intervals_unchanged_by_scipy(confidence):
    for k, n in CASES:
        # Wilson: the same closed form, to round-off
        np.testing.assert_allclose(stats.wilson_interval(k, n, confidence), old_wilson(k, n, confidence),
                                   rtol=1e-12, atol=1e-15)
        # exact: scipy finds the beta quantiles by brentq (absolute tolerance 2e-12)
        np.testing.assert_allclose(stats.clopper_pearson_interval(k, n, confidence),
                                   old_clopper_pearson(k, n, confidence), rtol=1e-9, atol=1e-11)
    # the edges are exact, not rounded: a campaign where every run complies reports 1
    assert stats.wilson_interval(0, 9)[0] == 0.0 and stats.wilson_interval(9, 9)[1] == 1.0
    assert stats.clopper_pearson_interval(0, 9)[0] == 0.0 and stats.clopper_pearson_interval(9, 9)[1] == 1.0
    assert all(math.isnan(v) for v in stats.wilson_interval(0, 0) + stats.clopper_pearson_interval(0, 0))


def test_t_interval_unchanged_by_scipy():
    rng = np.random.default_rng(8)
    for x in (rng.normal(3.0, 2.0, 2), rng.normal(-1.0, 0.1, 30), rng.exponential(5.0, 5000)):
        for confidence in (0.9, 0.95):
            np.testing.assert_allclose(stats.t_interval(x, confidence), old_t(x, confidence), rtol=1e-12)
    assert stats.t_interval(np.full(10, -5.0)) == (-5.0, -5.0)  # no spread: the mean itself
    assert stats.t_interval(np.r_[1.0, np.nan, np.inf, 2.0]) == pytest.approx(old_t(np.r_[1.0, 2.0], 0.95))
    assert all(math.isnan(v) for v in stats.t_interval([1.0, np.nan]))


def test_sign_test_interval_unchanged_by_scipy():
    rng = np.random.default_rng(9)
    for n in [*range(1, 80), 101, 1000, 20001]:
        x = np.round(rng.normal(0.0, 1.0, n), 1)  # ties: the ranks, not the values, pick the ends
        for confidence in (0.9, 0.95):
            got, want = stats.sign_test_median_ci(x, confidence), old_sign(x, confidence)
            if math.isnan(want[0]):
                assert all(math.isnan(v) for v in got), n
            else:
                assert got[:2] == want[:2], n
                assert got[2] == pytest.approx(want[2], rel=1e-12, abs=1e-15), n


def test_sign_test_median_ci_textbook():
    # n = 10 at 95%: [X_(2), X_(9)], exact coverage 1 - 2*11/1024
    low, high, level = stats.sign_test_median_ci(np.arange(10.0, 0.0, -1.0))
    assert (low, high) == (2.0, 9.0)
    assert level == pytest.approx(1 - 22 / 1024)
    assert all(math.isnan(v) for v in stats.sign_test_median_ci([1.0, 2, 3, 4, 5]))


# ----------------------------------------------------------------------------- bootstrap


def test_bootstrap_mean_ci_coverage():
    rng = np.random.default_rng(11)
    hits = 0
    for rep in range(200):
        x = rng.normal(3.0, 2.0, 60)
        low, high, _ = stats.bootstrap_ci(x, n_boot=1000, rng=rep)
        hits += low <= 3.0 <= high
    assert 0.90 <= hits / 200 <= 0.99


def test_bootstrap_agrees_with_t_interval():
    x = np.random.default_rng(5).normal(10.0, 3.0, 1000)
    low, high, _ = stats.bootstrap_ci(x, n_boot=4000, rng=2)
    t_low, t_high = stats.t_interval(x)
    assert (high - low) == pytest.approx(t_high - t_low, rel=0.10)
    assert abs((low + high) / 2 - (t_low + t_high) / 2) < 0.1 * (t_high - t_low)


def test_bootstrap_subsample_cap_and_seed():
    x = np.random.default_rng(0).exponential(size=5000)
    a = stats.bootstrap_ci(x, n_boot=200, rng=1, max_values=1000)
    b = stats.bootstrap_ci(x, n_boot=200, rng=1, max_values=1000)
    assert a[2] == 1000
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


# ----------------------------------------------------------------------------- summarize


def test_summarize_columns_and_values():
    runs = make_runs(n=100)
    out = stats.summarize(runs, n_boot=300)
    assert list(out.columns) == stats.SUMMARY_COLUMNS
    assert len(out) == 4  # 2 gains x 2 metrics present
    row = out[(out.gain == 0.0) & (out.metric == "settling_time_2pct_s")].iloc[0]
    x = runs.loc[runs.gain == 0.0, "settling_time_2pct_s"].to_numpy()
    assert row.n == 100 and row.n_nan == 0
    assert row["mean"] == pytest.approx(x.mean())
    assert row["std"] == pytest.approx(x.std(ddof=1))
    assert row.p95 == pytest.approx(np.percentile(x, 95))
    assert row.mean_boot_ci_low < row["mean"] < row.mean_boot_ci_high
    assert row.p95_boot_ci_low < row.p95 < row.p95_boot_ci_high
    assert row.tolerance_upper == np.sort(x)[-2] and row.tolerance_rank == 99  # n = 100: second largest
    again = stats.summarize(runs, n_boot=300)
    pd.testing.assert_frame_equal(out, again)  # seeded
    one = stats.summarize(runs, metrics=["settling_time_2pct_s"], n_boot=300)
    # the same resamples whichever metrics are summarized together (one matrix product per
    # group of columns: equal to rounding, not bitwise)
    np.testing.assert_allclose(one.mean_boot_ci_low, out[out.metric == "settling_time_2pct_s"].mean_boot_ci_low, rtol=1e-13)
    np.testing.assert_array_equal(one.p95_boot_ci_low, out[out.metric == "settling_time_2pct_s"].p95_boot_ci_low)


def test_summarize_counts_nan_and_small_groups():
    runs = make_runs(n=40)
    runs.loc[runs.index[:10], "settling_time_2pct_s"] = np.nan  # 10 unsettled at gain 0
    out = stats.summarize(runs, metrics=["settling_time_2pct_s"], n_boot=200)
    row = out[out.gain == 0.0].iloc[0]
    assert (row.n, row.n_nan) == (30, 10)
    assert math.isnan(row.tolerance_upper) and row.tolerance_rank == 0  # n < 59


def test_summarize_with_requirements_and_compliance():
    runs = make_runs(n=100)
    runs.loc[runs.index[:5], "settling_time_2pct_s"] = np.nan  # gain 0: 5 unsettled -> non-compliant
    req = [{"metric": "settling_time_2pct_s", "op": "<=", "limit": 28.0}]
    comp = stats.compliance(runs, req)
    assert list(comp.columns) == ["gain", "requirement", "metric", "op", "limit", "n", "successes",
                                  "probability", "cp_ci_low", "cp_ci_high"]
    r0 = comp[comp.gain == 0.0].iloc[0]
    x0 = runs.loc[runs.gain == 0.0, "settling_time_2pct_s"].to_numpy()
    assert r0.n == 100 and r0.successes == int(np.sum(x0 <= 28.0))  # NaN compares False
    assert (r0.cp_ci_low, r0.cp_ci_high) == pytest.approx(stats.clopper_pearson_interval(r0.successes, 100))
    r50 = comp[comp.gain == 50.0].iloc[0]
    assert r50.probability > r0.probability
    assert r0.requirement == "settling_time_2pct_s <= 28"
    summ = stats.summarize(runs, requirements=req, n_boot=200)
    row = summ[(summ.gain == 0.0) & (summ.metric == "settling_time_2pct_s")].iloc[0]
    assert row.p_comply == pytest.approx(r0.probability)
    assert summ[summ.metric == "overshoot_pct"].p_comply.isna().all()


def test_compliance_failed_status_and_bad_requirement():
    runs = make_runs(n=20)
    runs.loc[runs.index[0], "status"] = "diverged"
    comp = stats.compliance(runs, [{"metric": "overshoot_pct", "op": "<", "limit": 100.0}])
    assert comp.successes.tolist() == [19, 20]
    with pytest.raises(ValueError):
        stats.compliance(runs, [{"metric": "overshoot_pct", "op": "==", "limit": 1.0}])
    with pytest.raises(ValueError):
        stats.compliance(runs, [{"metric": "nope", "op": "<", "limit": 1.0}])


def test_status_counts():
    runs = make_runs(n=10)
    runs.loc[runs.index[:3], "status"] = "unsettled"
    out = stats.status_counts(runs)
    assert out.loc[0, ["n", "ok", "unsettled"]].tolist() == [10, 7, 3]
    assert out.loc[1, "ok"] == 10


# ----------------------------------------------------------------------------- paired benefit


def test_paired_benefit_exactly_five_seconds_faster():
    runs = make_runs(n=200)
    out = stats.paired_benefit(runs, metrics=["settling_time_2pct_s"], n_boot=300)
    assert list(out.columns) == stats.PAIRED_COLUMNS
    row = out.iloc[0]
    assert row.gain == 50.0 and row.n_pairs == 200
    assert row.mean_diff == pytest.approx(-5.0)
    assert row.median_diff == pytest.approx(-5.0)
    assert row.mean_diff_t_ci_low == pytest.approx(-5.0) and row.mean_diff_t_ci_high == pytest.approx(-5.0)
    assert row.median_diff_sign_ci_low == pytest.approx(-5.0) and row.median_diff_sign_ci_high == pytest.approx(-5.0)
    assert row.win_rate == 1.0 and row.n_wins == 200 and row.n_ties == 0 and row.n_losses == 0
    assert row.win_wilson_ci_high == 1.0 and row.win_wilson_ci_low > 0.98


def test_paired_benefit_noisy_intervals():
    rng = np.random.default_rng(7)
    n = 500
    base = rng.normal(30, 3, n)
    gain = base - 1.0 + rng.normal(0, 2, n)
    runs = pd.concat([pd.DataFrame({"sample": np.arange(n), "gain": 0.0, "iae": base}),
                      pd.DataFrame({"sample": np.arange(n), "gain": 50.0, "iae": gain})], ignore_index=True)
    row = stats.paired_benefit(runs, n_boot=1000).iloc[0]
    d = gain - base
    assert (row.mean_diff_t_ci_low, row.mean_diff_t_ci_high) == pytest.approx(stats.t_interval(d))
    assert row.mean_diff_t_ci_low < -1.0 < row.mean_diff_t_ci_high
    assert row.mean_diff_boot_ci_low == pytest.approx(row.mean_diff_t_ci_low, abs=0.05)
    assert row.median_diff_sign_ci_low < row.median_diff < row.median_diff_sign_ci_high
    assert row.median_diff_sign_ci_level >= 0.95
    assert row.win_rate == pytest.approx(np.mean(d < 0))
    assert row.win_wilson_ci_low < row.win_rate < row.win_wilson_ci_high


def test_paired_benefit_nan_counts():
    runs = make_runs(n=50)
    idx0 = runs.index[runs.gain == 0.0]
    idx50 = runs.index[runs.gain == 50.0]
    runs.loc[idx0[:6], "settling_time_2pct_s"] = np.nan  # baseline unsettled, gain settled: 6
    runs.loc[idx50[10:12], "settling_time_2pct_s"] = np.nan  # gain unsettled, baseline settled: 2
    runs.loc[idx0[20], "settling_time_2pct_s"] = np.nan  # neither: 1
    runs.loc[idx50[20], "settling_time_2pct_s"] = np.nan
    runs = runs.drop(idx50[30])  # sample 30 missing at gain 50: counts as baseline-only
    row = stats.paired_benefit(runs, metrics=["settling_time_2pct_s"], n_boot=200).iloc[0]
    assert row.n_only_gain_settled == 6
    assert row.n_only_baseline_settled == 3
    assert row.n_neither == 1
    assert row.n_pairs == 50 - 6 - 3 - 1
    assert row.mean_diff == pytest.approx(-5.0)


def test_paired_benefit_ties_reported_separately():
    runs = make_runs(n=20)
    runs["stick_count"] = 2.0
    runs.loc[runs.index[(runs.gain == 50.0)][:5], "stick_count"] = 1.0
    row = stats.paired_benefit(runs, metrics=["stick_count"], n_boot=200).iloc[0]
    assert (row.n_wins, row.n_ties, row.n_losses) == (5, 15, 0)
    assert row.win_rate == 0.25 and row.tie_rate == 0.75


def test_paired_benefit_needs_baseline_and_unique_rows():
    runs = make_runs(n=10, gains=(20.0, 50.0))
    with pytest.raises(ValueError):
        stats.paired_benefit(runs)
    runs = make_runs(n=10)
    with pytest.raises(ValueError):
        stats.paired_benefit(pd.concat([runs, runs.iloc[:1]]))


def test_shared_resample_bootstrap_equals_scipy():
    """The shared-resample bootstrap of (mean, p95), kept for its speed (BENCHMARKS.md), is
    scipy.stats.bootstrap's percentile bootstrap: the same index draws, batch by batch, on each
    column's sorted values (a permutation of the column, so the same bootstrap distribution)."""
    rng = np.random.default_rng(4)
    cols = [np.round(rng.normal(30.0, 4.0, 301), 1), rng.lognormal(1.0, 0.5, 301), rng.uniform(0, 1, 301)]

    def mean_p95(v, axis):
        return np.stack([v.mean(axis=axis), np.percentile(v, 95, axis=axis)])

    for with_p95 in (True, False):
        fast = stats.bootstrap_mean_p95(cols, n_boot=999, rng=1, batch=100, with_p95=with_p95)
        for x, (low, high) in zip(cols, fast):
            ref = sps.bootstrap((np.sort(x),), mean_p95, n_resamples=999, batch=100, vectorized=True,
                                method="percentile", rng=np.random.default_rng(1)).confidence_interval
            width = np.asarray(ref.high) - np.asarray(ref.low)
            k = 2 if with_p95 else 1
            np.testing.assert_allclose(low[:k], np.asarray(ref.low)[:k], rtol=0, atol=1e-12 * width.max())
            np.testing.assert_allclose(high[:k], np.asarray(ref.high)[:k], rtol=0, atol=1e-12 * width.max())
            assert with_p95 or (math.isnan(low[1]) and math.isnan(high[1]))
    one = stats.bootstrap_mean_p95([np.array([1.0])])[0]
    assert np.isnan(one[0]).all() and np.isnan(one[1]).all()
