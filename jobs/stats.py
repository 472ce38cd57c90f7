"""Statistics of a Monte Carlo campaign's ``runs`` table.

``runs`` is long: one row per (sample, gain) with ``sample`` (int), ``gain`` (float; 0 is the
"W/O" baseline), the dispersed parameters, the metric columns of :data:`engine.METRIC_NAMES`
(units in the names: s, pct, rad, V, A, V2s; NaN where undefined, e.g. the settling time of an
unsettled run) and ``status``. Which way a metric is better (smaller, smaller |x|, larger, or
neither) is declared once in :mod:`jobs.metric_info`; win rates and paired tails use it.

Functions (each returns a tidy DataFrame):

* :func:`summarize` -- one row per (gain, metric), one column per statistic (marginal
  distribution, bootstrap CIs, Wilks 95/95 upper tolerance bound, optional compliance).
* :func:`compliance` -- one row per (gain, requirement): probability of meeting it, with an
  exact Clopper-Pearson CI.
* :func:`paired_benefit` -- one row per (gain != baseline, metric): the paired difference
  gain - baseline on the same samples (common random numbers).
* :func:`quantile_differences` -- one row per (gain, metric, p50/p90/p95/p99): the paired
  quantile difference q_p(gain) - q_p(baseline), paired bootstrap CI.
* :func:`worse_by` -- P(gain worse than the baseline on a sample by more than t), per threshold.
* :func:`status_counts` -- one row per gain, a column per status.

Documented choices
------------------
* Missing values: NaN and +-inf are "missing"; marginal statistics use the finite values only
  and count the others in ``n_nan``. For compliance a missing metric is NOT compliant.
* Percentiles: numpy's default (linear interpolation between order statistics, Hyndman-Fan 7).
* Bootstrap: :func:`scipy.stats.bootstrap`, ``method="percentile"`` by default (BCa needs a
  jackknife, O(n^2), ~10x slower at n = 20000 and undefined for constant data; pass
  ``method="BCa"`` for small tables), vectorized, ``n_boot`` resamples, seeded per
  (gain, metric) so a result does not depend on which other metrics are asked for. The
  marginal (mean, p95) and the paired mean differences use :func:`bootstrap_mean_p95`, the
  same percentile bootstrap on shared resamples, kept for its measured speed. When a
  group has more than ``max_boot_values`` (20000) finite values the bootstrap runs on a
  seeded subsample of that size, without replacement: the interval is then slightly wider
  (conservative) than the full-data one; ``n_boot_values`` reports the size used.
* Tolerance bound: Wilks' one-sided non-parametric bound, see :func:`wilks_upper_index`.
* Binomial CIs: Clopper-Pearson (exact, never below nominal coverage) for requirement
  compliance; Wilson score (close to nominal, no continuity correction) for win rates.
* Paired mean difference: Student t interval (``mean_diff_t_ci_*``) and percentile bootstrap
  (``mean_diff_boot_ci_*``): the CI method is in every interval column's name. Median difference: the distribution-free sign-test (binomial
  order-statistic) interval, whose exact coverage (>= nominal) is in ``median_ci_level``.
  Wins are pairs where the gain is strictly better by more than ``tie_tol``; ties
  are reported separately (``n_ties``, ``tie_rate``), not counted as half wins.
"""

from __future__ import annotations

import math
import operator
import warnings
import zlib
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import stats as sps

from gimbal_mc import engine
from gimbal_mc.jobs import metric_info

OPS: dict[str, Callable] = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt}
FAILED_STATUSES = ("diverged", "nonfinite", "event_limit")
MAX_BOOT_VALUES = 20000
PERCENTILES = {"p05": 5.0, "p50": 50.0, "p95": 95.0, "p99": 99.0}


# ----------------------------------------------------------------------------- helpers


def metric_columns(runs: pd.DataFrame, metrics: Sequence[str] | None = None) -> list[str]:
    """The metric columns to analyse: ``metrics`` (all must exist) or every METRIC_NAMES column present."""
    if metrics is None:
        return [m for m in engine.METRIC_NAMES if m in runs.columns]
    missing = [m for m in metrics if m not in runs.columns]
    if missing:
        raise ValueError(f"metrics not in runs: {missing}")
    return list(metrics)


def gains(runs: pd.DataFrame) -> list[float]:
    """The distinct gains of ``runs``, ascending."""
    return sorted(float(g) for g in pd.unique(runs["gain"]))


def group_rng(seed: int, *keys) -> np.random.Generator:
    """A generator seeded by ``seed`` and the group's keys (stable across runs and selections)."""
    key = zlib.crc32(repr(tuple(float(k) if isinstance(k, (int, float, np.number)) else k
                                for k in keys)).encode())
    return np.random.default_rng([int(seed), key])


def finite(values) -> np.ndarray:
    """The finite entries of ``values`` as a float array."""
    x = np.asarray(values, dtype=float)
    return x[np.isfinite(x)]


# ----------------------------------------------------------------------------- order statistics


def wilks_upper_index(n: int, coverage: float = 0.95, confidence: float = 0.95) -> int | None:
    """1-based rank r of the order statistic X_(r) that is a one-sided upper tolerance bound.

    r is the smallest rank with P(at least ``coverage`` of the population lies below X_(r))
    >= ``confidence``. Since F(X_(r)) ~ Beta(r, n - r + 1), that probability is
    P(Binomial(n, coverage) <= r - 1). Returns None when even the maximum (r = n) does not
    reach the confidence (n < 59 at 95/95). n = 59 -> 59 (max), 93 -> 92, 124 -> 122.
    """
    if n < 1:
        return None
    cdf = sps.binom.cdf(np.arange(n), n, coverage)  # cdf[r - 1] = P(Bin <= r - 1)
    ok = np.flatnonzero(cdf >= confidence)
    return int(ok[0]) + 1 if ok.size else None


def wilks_upper_bound(values, coverage: float = 0.95, confidence: float = 0.95) -> float:
    """Wilks' upper tolerance bound of the finite ``values`` (same unit); NaN when too few."""
    x = np.sort(finite(values))
    r = wilks_upper_index(x.size, coverage, confidence)
    return float(x[r - 1]) if r is not None else math.nan


def sign_test_median_ci(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """Distribution-free CI of the median: (low, high, exact coverage) from order statistics.

    [X_(k), X_(n-k+1)] with the largest k such that P(Binomial(n, 1/2) <= k - 1) <=
    (1 - confidence)/2 (:func:`scipy.stats.quantile_test`, the sign test's interval); its
    coverage 1 - 2 P(Bin <= k - 1), from the sign test's one-sided p-value of k - 1
    (:func:`scipy.stats.binomtest`), is >= ``confidence`` for continuous data. NaNs when n is
    too small (n < 6 at 95%).
    """
    x = np.sort(finite(values))
    n = x.size
    if n == 0:
        return math.nan, math.nan, math.nan
    # The interval's ends are order statistics whose ranks depend on n only: scipy's interval of
    # the distinct ranks 0..n-1 is (k - 1, n - k), which picks them out of x whatever its ties.
    ranks = sps.quantile_test(np.arange(n, dtype=float), q=(n - 1) / 2.0, p=0.5).confidence_interval(confidence)
    if not (math.isfinite(ranks.low) and math.isfinite(ranks.high)):
        return math.nan, math.nan, math.nan
    k = int(ranks.low) + 1
    tail = sps.binomtest(k - 1, n, 0.5, alternative="less").pvalue  # P(Bin(n, 1/2) <= k - 1)
    return float(x[k - 1]), float(x[n - k]), float(1.0 - 2.0 * tail)


# ----------------------------------------------------------------------------- binomial CIs


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion (no continuity correction), by
    ``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``: exactly 0 at k = 0 and 1
    at k = n; NaNs when n = 0.

    One interval per call, about 2 ms (binomtest computes its p-value too; the formula alone
    took 0.15 ms): a campaign's statistics ask for one per (gain, metric) and per worse-by
    threshold, a few hundred at most.
    """
    if n <= 0:
        return math.nan, math.nan
    ci = sps.binomtest(int(successes), int(n)).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


def clopper_pearson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a proportion, by ``scipy.stats.binomtest(k,
    n).proportion_ci(method="exact")``: exactly 0 at k = 0 and 1 at k = n; NaNs when n = 0.

    About 8 ms a call (root finding on the binomial CDF; the beta quantiles took 0.4 ms),
    one per (gain, requirement).
    """
    if n <= 0:
        return math.nan, math.nan
    ci = sps.binomtest(int(successes), int(n)).proportion_ci(confidence, method="exact")
    return float(ci.low), float(ci.high)


# ----------------------------------------------------------------------------- bootstrap


def _mean_p95(x, axis=-1):
    return np.stack([np.mean(x, axis=axis), np.percentile(x, 95.0, axis=axis)])


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def bootstrap_ci(values, statistic: Callable = _mean, *, confidence: float = 0.95, n_boot: int = 2000,
                 rng: np.random.Generator | int = 0, method: str = "percentile",
                 max_values: int = MAX_BOOT_VALUES) -> tuple[np.ndarray, np.ndarray, int]:
    """Bootstrap CI of a vectorized ``statistic(x, axis)`` (scalar or k-vector) of the finite values.

    Returns (low, high, n_used) with low/high arrays of the statistic's shape, NaN when fewer
    than 2 finite values. More than ``max_values`` values -> a seeded subsample of that size.
    """
    rng = np.random.default_rng(rng)
    x = finite(values)
    if x.size > max_values:
        x = rng.choice(x, size=max_values, replace=False)
    shape = np.shape(statistic(x[:1] if x.size else np.zeros(1)))
    if x.size < 2:
        return np.full(shape, np.nan), np.full(shape, np.nan), int(x.size)
    batch = max(1, min(n_boot, 1_000_000 // x.size))
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        res = sps.bootstrap((x,), statistic, n_resamples=n_boot, batch=batch, vectorized=True,
                            confidence_level=confidence, method=method, rng=rng)
    ci = res.confidence_interval
    return np.asarray(ci.low, dtype=float), np.asarray(ci.high, dtype=float), int(x.size)


def bootstrap_mean_p95(columns: Sequence[np.ndarray], *, confidence: float = 0.95, n_boot: int = 2000,
                       rng: np.random.Generator | int = 0, batch: int = 100,
                       with_p95: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
    """Percentile-bootstrap CIs of the mean and the p95 of several columns at once.

    ``columns``: finite value arrays (metric units). Columns of equal length share their
    resamples (drawn as index counts on each column's sorted values), which makes the cost
    one resampling plan per distinct length plus one matrix product per batch. The p95 of a
    resample uses numpy's default linear interpolation, as np.percentile. Returns, per
    column, (low, high) arrays of shape (2,) = (mean, p95); NaN below 2 values (and for the
    p95 when ``with_p95`` is False: the mean only, for paired differences).

    Why not scipy.stats.bootstrap: this is the same bootstrap (the same index draws for the
    same generator and batch, equal to scipy's on the sorted columns to 1e-12 of the
    interval's width, tests/jobs/test_stats.py), measured faster in CPU time at 10,000
    samples, 14 metrics and 2000 resamples (``python benchmarks/bootstrap_vs_scipy.py``,
    BENCHMARKS.md): mean and p95 0.77 s against scipy's 4.94 s (6.4x), the mean of the
    paired differences 0.52 s against 1.45 s (2.8x); per gain and per dispersion level.
    """
    rng = np.random.default_rng(rng)
    out: list = [None] * len(columns)
    alpha = (1.0 - confidence) / 2.0
    by_length: dict[int, list[int]] = {}
    for i, col in enumerate(columns):
        by_length.setdefault(int(np.size(col)), []).append(i)
    for n, idx in sorted(by_length.items()):
        if n < 2:
            for i in idx:
                out[i] = (np.full(2, np.nan), np.full(2, np.nan))
            continue
        xs = np.column_stack([np.sort(np.asarray(columns[i], dtype=float)) for i in idx])
        h = 0.95 * (n - 1)
        k0 = int(math.floor(h))
        frac = h - k0
        k1 = min(k0 + 1, n - 1)
        means = np.empty((n_boot, len(idx)))
        p95 = np.empty((n_boot, len(idx)))
        offsets = None
        for start in range(0, n_boot, batch):
            b = min(batch, n_boot - start)
            draws = rng.integers(0, n, size=(b, n))
            if offsets is None or offsets.shape[0] != b:
                offsets = (np.arange(b) * n)[:, None]
            counts = np.bincount((draws + offsets).ravel(), minlength=b * n).reshape(b, n).astype(float)
            # one matrix product for all columns of this length (8x faster than a strided
            # product per column); its bits depend on the group, which the data alone fixes
            means[start:start + b] = counts @ xs / n
            if not with_p95:
                p95[start:start + b] = np.nan
                continue
            cum = np.cumsum(counts, axis=1)
            j0 = np.minimum((cum <= k0).sum(axis=1), n - 1)
            j1 = np.minimum((cum <= k1).sum(axis=1), n - 1)
            p95[start:start + b] = xs[j0] + frac * (xs[j1] - xs[j0])
        lows = np.quantile(np.stack([means, p95]), alpha, axis=1)
        highs = np.quantile(np.stack([means, p95]), 1.0 - alpha, axis=1)
        for k, i in enumerate(idx):
            out[i] = (lows[:, k], highs[:, k])
    return out


def t_interval(values, confidence: float = 0.95) -> tuple[float, float]:
    """Student t interval of the mean of the finite values (their unit), by
    :func:`scipy.stats.ttest_1samp`'s ``confidence_interval``: (mean, mean) for constant
    values, NaNs when fewer than 2."""
    x = finite(values)
    if x.size < 2:
        return math.nan, math.nan
    with warnings.catch_warnings():  # constant values: scipy warns of the zero variance
        warnings.simplefilter("ignore", RuntimeWarning)
        ci = sps.ttest_1samp(x, 0.0).confidence_interval(confidence)
    return float(ci.low), float(ci.high)


# ----------------------------------------------------------------------------- requirements


def requirement_label(req: Mapping) -> str:
    """A requirement's name: its ``name`` key, else e.g. ``"settling_time_2pct_s <= 30"``."""
    return str(req.get("name") or f"{req['metric']} {req['op']} {float(req['limit']):g}")


def check_requirements(runs: pd.DataFrame, requirements: Iterable[Mapping]) -> list[Mapping]:
    """Validate ``{metric, op, limit}`` dicts (extra keys ignored); ValueError if malformed."""
    out = []
    for req in requirements:
        if not {"metric", "op", "limit"} <= set(req):
            raise ValueError(f"requirement needs metric, op and limit: {req!r}")
        if req["op"] not in OPS:
            raise ValueError(f"requirement op must be one of {sorted(OPS)}: {req!r}")
        if req["metric"] not in runs.columns:
            raise ValueError(f"requirement metric not in runs: {req['metric']!r}")
        if not np.isfinite(float(req["limit"])):
            raise ValueError(f"requirement limit must be finite: {req!r}")
        out.append(req)
    return out


def compliant(frame: pd.DataFrame, req: Mapping, failed_statuses: Sequence[str] = FAILED_STATUSES) -> np.ndarray:
    """Boolean per row: the requirement holds. Missing metric values, and rows whose ``status``
    is one of ``failed_statuses`` (a diverged run), are NOT compliant."""
    x = frame[req["metric"]].to_numpy(dtype=float)
    with np.errstate(invalid="ignore"):
        ok = OPS[req["op"]](x, float(req["limit"])) & np.isfinite(x)
    if "status" in frame.columns and failed_statuses:
        ok &= ~frame["status"].isin(list(failed_statuses)).to_numpy()
    return ok


COMPLIANCE_COLUMNS = ["gain", "requirement", "metric", "op", "limit", "n", "successes", "probability",
                      "cp_ci_low", "cp_ci_high"]


def compliance(runs: pd.DataFrame, requirements: Iterable[Mapping], confidence: float = 0.95, *,
               failed_statuses: Sequence[str] = FAILED_STATUSES) -> pd.DataFrame:
    """Probability of meeting each requirement, per gain, with a Clopper-Pearson CI.

    Rows (gain, requirement, metric, op, limit, n, successes, probability, cp_ci_low, cp_ci_high):
    n counts every row of the gain (missing metrics included, as failures).
    """
    reqs = check_requirements(runs, requirements)
    rows = []
    for gain, frame in runs.groupby("gain", sort=True):
        for req in reqs:
            ok = compliant(frame, req, failed_statuses)
            k, n = int(ok.sum()), int(ok.size)
            low, high = clopper_pearson_interval(k, n, confidence)
            rows.append({"gain": float(gain), "requirement": requirement_label(req), "metric": req["metric"],
                         "op": req["op"], "limit": float(req["limit"]), "n": n, "successes": k,
                         "probability": k / n if n else math.nan, "cp_ci_low": low, "cp_ci_high": high})
    return pd.DataFrame(rows, columns=COMPLIANCE_COLUMNS)


# ----------------------------------------------------------------------------- marginal summary


def describe(values, *, confidence: float = 0.95, n_boot: int = 2000, rng=0, method: str = "percentile",
             max_boot_values: int = MAX_BOOT_VALUES, tolerance: tuple[float, float] = (0.95, 0.95),
             boot: tuple[np.ndarray, np.ndarray, int] | None = None) -> dict:
    """Statistics of one group's values (unit of the metric); see :func:`summarize` for the keys.

    ``boot``: precomputed (low, high, n_used) of (mean, p95), else bootstrapped here.
    """
    raw = np.asarray(values, dtype=float)
    x = finite(raw)
    out = {"n": int(x.size), "n_nan": int(raw.size - x.size)}
    if x.size:
        out.update(mean=float(x.mean()), std=float(x.std(ddof=1)) if x.size > 1 else math.nan,
                   min=float(x.min()), max=float(x.max()))
        out.update({k: float(np.percentile(x, q)) for k, q in PERCENTILES.items()})
    else:
        out.update({k: math.nan for k in ("mean", "std", "min", "max", *PERCENTILES)})
    low, high, used = boot if boot is not None else bootstrap_ci(
        x, _mean_p95, confidence=confidence, n_boot=n_boot, rng=rng, method=method, max_values=max_boot_values)
    out.update(mean_boot_ci_low=float(low[0]), mean_boot_ci_high=float(high[0]), p95_boot_ci_low=float(low[1]),
               p95_boot_ci_high=float(high[1]), n_boot_values=used)
    r = wilks_upper_index(x.size, *tolerance)
    out.update(tolerance_upper=float(np.sort(x)[r - 1]) if r else math.nan, tolerance_rank=r or 0)
    return out


SUMMARY_COLUMNS = ["gain", "metric", "n", "n_nan", "mean", "std", "min", "p05", "p50", "p95", "p99", "max",
                   "mean_boot_ci_low", "mean_boot_ci_high", "p95_boot_ci_low", "p95_boot_ci_high", "n_boot_values",
                   "tolerance_upper", "tolerance_rank"]
REQUIREMENT_COLUMNS = ["requirement", "p_comply", "p_comply_cp_ci_low", "p_comply_cp_ci_high"]


def _joint_compliance(frame, reqs, confidence, failed_statuses) -> dict:
    ok = np.logical_and.reduce([compliant(frame, r, failed_statuses) for r in reqs])
    k, n = int(ok.sum()), int(ok.size)
    low, high = clopper_pearson_interval(k, n, confidence)
    return {"requirement": " & ".join(requirement_label(r) for r in reqs),
            "p_comply": k / n if n else math.nan, "p_comply_cp_ci_low": low, "p_comply_cp_ci_high": high}


def summarize(runs: pd.DataFrame, *, metrics: Sequence[str] | None = None, requirements: Iterable[Mapping] = (),
              confidence: float = 0.95, n_boot: int = 2000, seed: int = 0, method: str = "percentile",
              max_boot_values: int = MAX_BOOT_VALUES, tolerance: tuple[float, float] = (0.95, 0.95),
              failed_statuses: Sequence[str] = FAILED_STATUSES) -> pd.DataFrame:
    """Marginal statistics per gain and metric: one row per (gain, metric), a column per statistic.

    Columns (values in the metric's unit unless said): gain, metric, n (finite values), n_nan
    (NaN or inf), mean, std (ddof=1), min, p05, p50, p95, p99, max, mean_boot_ci_low/high and
    p95_boot_ci_low/high (percentile bootstrap, ``confidence``), n_boot_values (values the bootstrap used),
    tolerance_upper (Wilks one-sided upper bound at ``tolerance`` = (coverage, confidence),
    NaN when n is too small), tolerance_rank (its 1-based order-statistic rank, 0 if none).
    With ``requirements`` also: requirement, p_comply, p_comply_cp_ci_low/high -- the probability
    that every requirement on the row's metric holds (Clopper-Pearson CI; NaN metric = fail);
    rows of metrics without a requirement have NaN there. Per-requirement results: :func:`compliance`.
    """
    cols = metric_columns(runs, metrics)
    reqs = check_requirements(runs, requirements)
    rows = []
    for gain, frame in runs.groupby("gain", sort=True):
        boots = _shared_bootstrap(frame, cols, confidence, n_boot, seed, gain, max_boot_values) \
            if method == "percentile" else {}
        for m in cols:
            row = {"gain": float(gain), "metric": m}
            row.update(describe(frame[m], confidence=confidence, n_boot=n_boot, rng=group_rng(seed, gain, m),
                                method=method, max_boot_values=max_boot_values, tolerance=tolerance,
                                boot=boots.get(m)))
            mine = [r for r in reqs if r["metric"] == m]
            if mine:
                row.update(_joint_compliance(frame, mine, confidence, failed_statuses))
            rows.append(row)
    columns = SUMMARY_COLUMNS + (REQUIREMENT_COLUMNS if reqs else [])
    return pd.DataFrame(rows, columns=columns)


def _shared_bootstrap(frame, cols, confidence, n_boot, seed, gain, max_values) -> dict:
    """(low, high, n_used) per metric of one gain, by :func:`bootstrap_mean_p95`."""
    rng = group_rng(seed, gain, "bootstrap")
    values = []
    for m in cols:
        x = finite(frame[m])
        if x.size > max_values:
            x = group_rng(seed, gain, m).choice(x, size=max_values, replace=False)
        values.append(x)
    cis = bootstrap_mean_p95(values, confidence=confidence, n_boot=n_boot, rng=rng)
    return {m: (low, high, int(x.size)) for m, x, (low, high) in zip(cols, values, cis)}


def status_counts(runs: pd.DataFrame) -> pd.DataFrame:
    """Rows per gain: n and the count of each status of engine.STATUS_NAMES (others in ``other``)."""
    rows = []
    for gain, frame in runs.groupby("gain", sort=True):
        counts = frame["status"].value_counts()
        row = {"gain": float(gain), "n": int(len(frame))}
        row.update({s: int(counts.get(s, 0)) for s in engine.STATUS_NAMES})
        row["other"] = int(len(frame) - sum(row[s] for s in engine.STATUS_NAMES))
        rows.append(row)
    return pd.DataFrame(rows, columns=["gain", "n", *engine.STATUS_NAMES, "other"])


# ----------------------------------------------------------------------------- paired benefit


def paired_wide(runs: pd.DataFrame, metrics: Sequence[str]) -> pd.DataFrame:
    """Metrics per sample (index) and (metric, gain) column; ValueError on duplicate (sample, gain)."""
    if runs.duplicated(["sample", "gain"]).any():
        raise ValueError("runs has duplicate (sample, gain) rows")
    frame = runs.assign(gain=runs["gain"].astype(float))
    return frame.set_index(["sample", "gain"])[list(metrics)].unstack("gain").sort_index()


def pair_statistics(gain_values, base_values, *, confidence: float = 0.95, n_boot: int = 2000, rng=0,
                    tie_tol: float = 0.0, max_boot_values: int = MAX_BOOT_VALUES,
                    boot: tuple[float, float] | None = None, direction: str = "min") -> dict:
    """Paired comparison of one metric: difference d = gain - baseline per sample (metric unit).

    ``direction`` (jobs.metric_info): ``"abs_min"`` compares |x| (d = |gain| - |baseline|);
    ``"min"`` counts d < -tie_tol as a win, ``"max"`` d > tie_tol; ``"none"`` counts no wins
    (the win columns are then None).

    Keys: n_pairs (both finite), mean_diff, mean_diff_t_ci_low/high (Student t),
    mean_diff_boot_ci_low/high (percentile bootstrap), median_diff,
    median_diff_sign_ci_low/high/level (sign test), n_wins, n_ties (|d| <= tie_tol),
    n_losses, win_rate, win_wilson_ci_low/high, tie_rate, n_only_gain_settled (baseline
    missing, gain finite), n_only_baseline_settled (the reverse), n_neither. ``boot``: the
    bootstrap interval of the mean, when computed already (:func:`paired_benefit` does all
    metrics of a gain at once).
    """
    g = np.asarray(gain_values, dtype=float)
    b = np.asarray(base_values, dtype=float)
    if direction == "abs_min":
        g, b = np.abs(g), np.abs(b)
    fg, fb = np.isfinite(g), np.isfinite(b)
    d = g[fg & fb] - b[fg & fb]
    n = int(d.size)
    t_low, t_high = t_interval(d, confidence)
    if boot is None:
        b_low, b_high, _ = bootstrap_ci(d, _mean, confidence=confidence, n_boot=n_boot, rng=rng,
                                        max_values=max_boot_values)
    else:
        b_low, b_high = boot
    m_low, m_high, m_level = sign_test_median_ci(d, confidence)
    out = {"direction": direction, "compared_on": "|x|" if direction == "abs_min" else "x",
           "n_pairs": n, "mean_diff": float(d.mean()) if n else math.nan,
           "mean_diff_t_ci_low": t_low, "mean_diff_t_ci_high": t_high,
           "mean_diff_boot_ci_low": float(b_low), "mean_diff_boot_ci_high": float(b_high),
           "median_diff": float(np.median(d)) if n else math.nan,
           "median_diff_sign_ci_low": m_low, "median_diff_sign_ci_high": m_high,
           "median_diff_sign_ci_level": m_level}
    if direction in ("min", "abs_min", "max"):
        better = d < -tie_tol if direction != "max" else d > tie_tol
        wins, ties = int(np.sum(better)), int(np.sum(np.abs(d) <= tie_tol))
        w_low, w_high = wilson_interval(wins, n, confidence)
        out.update(n_wins=wins, n_ties=ties, n_losses=n - wins - ties, win_rate=wins / n if n else math.nan,
                   win_wilson_ci_low=w_low, win_wilson_ci_high=w_high, tie_rate=ties / n if n else math.nan)
    else:  # no better or worse: no wins to count
        out.update(n_wins=None, n_ties=None, n_losses=None, win_rate=math.nan, win_wilson_ci_low=math.nan,
                   win_wilson_ci_high=math.nan, tie_rate=math.nan)
    out.update(n_only_gain_settled=int(np.sum(fg & ~fb)), n_only_baseline_settled=int(np.sum(~fg & fb)),
               n_neither=int(np.sum(~fg & ~fb)))
    return out


PAIRED_COLUMNS = ["gain", "metric", "direction", "compared_on", "n_pairs", "mean_diff", "mean_diff_t_ci_low",
                  "mean_diff_t_ci_high", "mean_diff_boot_ci_low", "mean_diff_boot_ci_high", "median_diff",
                  "median_diff_sign_ci_low", "median_diff_sign_ci_high", "median_diff_sign_ci_level",
                  "n_wins", "n_ties", "n_losses", "win_rate", "win_wilson_ci_low", "win_wilson_ci_high", "tie_rate",
                  "n_only_gain_settled", "n_only_baseline_settled", "n_neither"]
#: integer columns that are None where a metric has no direction (nullable Int64 in pandas)
NULLABLE_COUNTS = ("n_wins", "n_ties", "n_losses")


def paired_benefit(runs: pd.DataFrame, *, metrics: Sequence[str] | None = None, confidence: float = 0.95,
                   n_boot: int = 2000, seed: int = 0, baseline_gain: float = 0.0, tie_tol: float = 0.0,
                   max_boot_values: int = MAX_BOOT_VALUES) -> pd.DataFrame:
    """Paired benefit of each gain versus ``baseline_gain`` on the same samples.

    One row per (gain != baseline, metric), columns :data:`PAIRED_COLUMNS` (see
    :func:`pair_statistics`). Differences are gain - baseline in the metric's unit, on |x|
    for a signed metric whose magnitude matters (jobs.metric_info ``abs_min``): negative is
    an improvement for a smaller-is-better metric. A sample missing for one gain counts
    like a missing value.
    """
    cols = metric_columns(runs, metrics)
    wide = paired_wide(runs, cols)
    all_gains = gains(runs)
    base = float(baseline_gain)
    if base not in all_gains:
        raise ValueError(f"baseline gain {base:g} not in runs (gains {all_gains})")
    rows = []
    for gain in (g for g in all_gains if g != base):
        # one shared resampling plan for the differences of every metric of this gain
        diffs = []
        for m in cols:
            d = finite(metric_info.score(m, wide[(m, gain)]) - metric_info.score(m, wide[(m, base)]))
            if d.size > max_boot_values:
                d = group_rng(seed, gain, m, "paired").choice(d, size=max_boot_values, replace=False)
            diffs.append(d)
        boots = bootstrap_mean_p95(diffs, confidence=confidence, n_boot=n_boot,
                                   rng=group_rng(seed, gain, "paired"), with_p95=False)
        for m, (low, high) in zip(cols, boots):
            row = {"gain": gain, "metric": m}
            row.update(pair_statistics(wide[(m, gain)], wide[(m, base)], confidence=confidence, n_boot=n_boot,
                                       tie_tol=tie_tol, max_boot_values=max_boot_values,
                                       boot=(float(low[0]), float(high[0])), direction=metric_info.direction(m)))
            rows.append(row)
    out = pd.DataFrame(rows, columns=PAIRED_COLUMNS)
    for c in NULLABLE_COUNTS:
        out[c] = out[c].astype("Int64")
    return out


# ----------------------------------------------------------------------------- the tail, paired

QUANTILES = {"p50": 0.50, "p90": 0.90, "p95": 0.95, "p99": 0.99}


def censored_values(metric: str, values, t_end_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(values as ranked, missing mask): |x| for ``abs_min`` metrics; for a metric whose NaN means
    "not reached before the horizon" (an unsettled run's settling time) NaN becomes ``t_end_s``,
    a lower bound of the true value (censored), so that quantiles keep every run."""
    x = metric_info.score(metric, values).copy()
    missing = ~np.isfinite(x)
    m = metric_info.info(metric)
    if t_end_s is not None and m is not None and m.censored_at_horizon:
        x[missing] = float(t_end_s)
    return x, missing


def paired_quantile_bootstrap(g: np.ndarray, b: np.ndarray, probs: Sequence[float], *, n_boot: int = 2000,
                              confidence: float = 0.95, rng: np.random.Generator | int = 0,
                              batch: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paired percentile bootstrap of q_p(g) - q_p(b) for every p in ``probs`` (quantiles linear,
    numpy's default): :func:`scipy.stats.bootstrap` with ``paired=True`` (the pair indices are
    resampled, so both sides keep their samples together), ``method="percentile"``, vectorized
    over the quantiles, ``batch`` resamples at a time (memory 2 x batch x n floats).

    ``g``, ``b``: shape (n,) finite values of the same samples (metric unit). Returns
    (estimate, low, high), each shape (len(probs),), in the metric's unit. NaN below 2 pairs.
    A hand-written count-based version was only 1.1x-1.8x faster in CPU time
    (benchmarks/bootstrap_vs_scipy.py, BENCHMARKS.md), so scipy's is used.
    """
    probs = np.asarray(probs, dtype=float)
    g = np.asarray(g, dtype=float)
    b = np.asarray(b, dtype=float)
    n = g.size
    est = np.quantile(g, probs) - np.quantile(b, probs) if n else np.full(probs.size, np.nan)
    if n < 2:
        return est, np.full(probs.size, np.nan), np.full(probs.size, np.nan)

    def q_diff(x, y, axis=-1):  # shape (len(probs), resamples)
        return np.quantile(x, probs, axis=axis) - np.quantile(y, probs, axis=axis)

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")  # constant differences: a degenerate, not a wrong, interval
        ci = sps.bootstrap((g, b), q_diff, paired=True, vectorized=True, n_resamples=n_boot, batch=batch,
                           confidence_level=confidence, method="percentile",
                           rng=np.random.default_rng(rng)).confidence_interval
    return est, np.asarray(ci.low, dtype=float), np.asarray(ci.high, dtype=float)


QUANTILE_DIFF_COLUMNS = ["gain", "metric", "direction", "compared_on", "quantile", "q", "n_pairs_compared",
                         "n_censored_gain", "n_censored_baseline", "q_gain", "q_baseline", "q_diff",
                         "q_diff_boot_ci_low", "q_diff_boot_ci_high", "censored"]


def _pairs(wide: pd.DataFrame, metric: str, gain: float, base: float, t_end_s: float | None):
    g, mg = censored_values(metric, wide[(metric, gain)].to_numpy(dtype=float), t_end_s)
    b, mb = censored_values(metric, wide[(metric, base)].to_numpy(dtype=float), t_end_s)
    keep = np.isfinite(g) & np.isfinite(b)
    return g[keep], b[keep], mg[keep], mb[keep]


def quantile_differences(runs: pd.DataFrame, *, metrics: Sequence[str] | None = None,
                         t_end_s: float | None = None, quantiles: Mapping[str, float] = QUANTILES,
                         confidence: float = 0.95, n_boot: int = 2000, seed: int = 0,
                         baseline_gain: float = 0.0, max_boot_values: int = MAX_BOOT_VALUES) -> pd.DataFrame:
    """Paired quantile differences q_p(gain) - q_p(baseline) on the same samples, with a paired
    bootstrap CI (:func:`paired_quantile_bootstrap`), one row per (gain, metric, quantile).

    Unsettled runs: a metric declared ``censored_at_horizon`` (settling and rise times) counts a
    missing value as ``t_end_s`` (it is at least that), so every pair is kept; the counts are
    ``n_censored_gain`` / ``n_censored_baseline``, and ``censored`` is True where either
    quantile lands on such a run (the difference is then a bound, not an estimate). Other
    metrics keep the pairs where both are finite. ``abs_min`` metrics compare |x|.
    Default metrics: those with a direction (jobs.metric_info). Columns :data:`QUANTILE_DIFF_COLUMNS`.
    """
    if metrics is None:
        metrics = [m for m in metric_columns(runs) if metric_info.direction(m) != "none"]
    cols = metric_columns(runs, metrics)
    wide = paired_wide(runs, cols)
    base = float(baseline_gain)
    names, probs = list(quantiles), np.array([quantiles[k] for k in quantiles], dtype=float)
    rows = []
    for gain in (g for g in gains(runs) if g != base):
        for m in cols:
            g, b, mg, mb = _pairs(wide, m, gain, base, t_end_s)
            if g.size > max_boot_values:  # a seeded subsample, as the marginal bootstrap
                pick = group_rng(seed, gain, m, "quantile-subsample").choice(g.size, size=max_boot_values,
                                                                             replace=False)
                gs, bs = g[pick], b[pick]
            else:
                gs, bs = g, b
            _, low, high = paired_quantile_bootstrap(gs, bs, probs, n_boot=n_boot, confidence=confidence,
                                                     rng=group_rng(seed, gain, m, "quantiles"))
            qg = np.quantile(g, probs) if g.size else np.full(probs.size, np.nan)
            qb = np.quantile(b, probs) if b.size else np.full(probs.size, np.nan)
            info = metric_info.info(m)
            horizon = float(t_end_s) if t_end_s is not None and info is not None and info.censored_at_horizon \
                else math.inf
            for k, name in enumerate(names):
                rows.append({"gain": gain, "metric": m, "direction": metric_info.direction(m),
                             "compared_on": "|x|" if metric_info.direction(m) == "abs_min" else "x",
                             "quantile": name, "q": float(probs[k]), "n_pairs_compared": int(g.size),
                             "n_censored_gain": int(mg.sum()), "n_censored_baseline": int(mb.sum()),
                             "q_gain": float(qg[k]), "q_baseline": float(qb[k]), "q_diff": float(qg[k] - qb[k]),
                             "q_diff_boot_ci_low": float(low[k]), "q_diff_boot_ci_high": float(high[k]),
                             "censored": bool(qg[k] >= horizon or qb[k] >= horizon)})
    return pd.DataFrame(rows, columns=QUANTILE_DIFF_COLUMNS)


WORSE_BY_COLUMNS = ["gain", "metric", "direction", "threshold", "n_pairs_compared", "n_worse", "p_worse",
                    "p_worse_wilson_ci_low", "p_worse_wilson_ci_high", "worst_diff"]


def worse_by(runs: pd.DataFrame, metric: str, thresholds: Sequence[float], *, t_end_s: float | None = None,
             confidence: float = 0.95, baseline_gain: float = 0.0) -> pd.DataFrame:
    """P(the gain is worse than the baseline on the same sample by more than each threshold).

    For a smaller-is-better metric "worse by t" is d = x(gain) - x(baseline) > t (|x| for
    ``abs_min``; for ``max`` d < -t), on the pairs of :func:`quantile_differences` (unsettled
    runs counted as ``t_end_s``). ``worst_diff``: the largest difference in the worse
    direction (signed as d). Wilson interval. One row per (gain, threshold).
    """
    direction = metric_info.direction(metric)
    if direction == "none":
        raise ValueError(f"{metric} has no better or worse (direction 'none')")
    wide = paired_wide(runs, [metric])
    base = float(baseline_gain)
    rows = []
    for gain in (g for g in gains(runs) if g != base):
        g, b, _, _ = _pairs(wide, metric, gain, base, t_end_s)
        d = g - b
        worse = d if direction != "max" else -d
        n = int(d.size)
        for t in thresholds:
            k = int(np.sum(worse > float(t)))
            low, high = wilson_interval(k, n, confidence)
            rows.append({"gain": gain, "metric": metric, "direction": direction, "threshold": float(t),
                         "n_pairs_compared": n, "n_worse": k, "p_worse": k / n if n else math.nan,
                         "p_worse_wilson_ci_low": low, "p_worse_wilson_ci_high": high,
                         "worst_diff": float(d[np.argmax(worse)]) if n else math.nan})
    return pd.DataFrame(rows, columns=WORSE_BY_COLUMNS)
