"""Which dispersed parameters drive each metric (and each gain's benefit).

Input is the long ``runs`` table of :mod:`jobs.stats` (one row per (sample, gain); the
parameters are identical across gains for a sample). Two analyses:

* :func:`spearman_drivers` -- rank correlation of every parameter with every metric, per
  gain, and with the paired benefit ``metric(gain) - metric(baseline)`` per sample (rows
  whose metric is named ``"benefit:<metric>"``). Works on any random design.
* :func:`sobol_indices` -- variance-based first-order and total Sobol indices (SALib) for
  a campaign drawn on a Saltelli design: ``sample`` must be the row index of the design
  produced by ``SALib.sample.sobol.sample`` (the Saltelli scheme; the older
  ``SALib.sample.saltelli.sample`` gives the same layout).
"""

from __future__ import annotations

import math
import warnings
from typing import Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import stats as sps

from gimbal_mc.jobs.stats import gains, metric_columns, paired_wide

BENEFIT_PREFIX = "benefit:"


def _per_sample(runs: pd.DataFrame, params: Sequence[str], metrics: Sequence[str],
                baseline_gain: float | None) -> dict[tuple[float, str], tuple[pd.DataFrame, np.ndarray]]:
    """{(gain, metric name): (params per sample, y per sample)} for metrics and benefits."""
    out = {}
    wide = paired_wide(runs, metrics)
    x = runs.drop_duplicates("sample").set_index("sample")[list(params)].reindex(wide.index)
    all_gains = gains(runs)
    for gain in all_gains:
        for m in metrics:
            out[(gain, m)] = (x, wide[(m, gain)].to_numpy(dtype=float))
    if baseline_gain is not None and float(baseline_gain) in all_gains:
        base = float(baseline_gain)
        for gain in (g for g in all_gains if g != base):
            for m in metrics:
                d = wide[(m, gain)].to_numpy(dtype=float) - wide[(m, base)].to_numpy(dtype=float)
                out[(gain, BENEFIT_PREFIX + m)] = (x, d)
    return out


def _spearman(x: np.ndarray, y: np.ndarray) -> tuple[int, float, float]:
    ok = np.isfinite(x) & np.isfinite(y)
    n = int(ok.sum())
    if n < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
        return n, math.nan, math.nan
    res = sps.spearmanr(x[ok], y[ok])
    return n, float(res.statistic), float(res.pvalue)


def _centred_ranks(v: np.ndarray) -> np.ndarray:
    r = sps.rankdata(v)
    return r - r.mean()


def _pearson_of_ranks(rx: np.ndarray, ry: np.ndarray) -> tuple[float, float]:
    """Spearman's rho as the Pearson correlation of (centred, average) ranks, with
    scipy.stats.spearmanr's two-sided p-value (Student t, n - 2 degrees of freedom)."""
    sx, sy = float(np.dot(rx, rx)), float(np.dot(ry, ry))
    if sx == 0.0 or sy == 0.0:
        return math.nan, math.nan
    rho = float(np.clip(np.dot(rx, ry) / math.sqrt(sx * sy), -1.0, 1.0))
    n = rx.size
    if abs(rho) == 1.0:
        return rho, 0.0
    t = rho * math.sqrt((n - 2) / ((1.0 - rho) * (1.0 + rho)))
    return rho, float(2.0 * sps.t.sf(abs(t), n - 2))


def spearman_drivers(runs: pd.DataFrame, params: Sequence[str], metrics: Sequence[str] | None = None, *,
                     baseline_gain: float | None = 0.0) -> pd.DataFrame:
    """Spearman rank correlation of each parameter with each metric, per gain.

    Inputs: ``runs`` (long table), ``params`` (parameter columns), ``metrics`` (default: every
    engine.METRIC_NAMES column present). Also the benefit ``metric(gain) - metric(baseline)``
    per sample for each gain != ``baseline_gain`` (None: no benefit rows), named
    ``"benefit:<metric>"``. Missing values drop that sample from that pair only.

    Returns rows (gain, metric, parameter, n, spearman_rho, p_value, rank): rho is unitless
    in [-1, 1] (NaN for a constant parameter or metric or fewer than 3 pairs), the p-value
    is scipy's two-sided test of rho = 0, rank = 1 for the largest |rho| within each
    (gain, metric) (NaN rho ranked last). Sorted by gain, metric, rank.
    """
    cols = metric_columns(runs, metrics)
    missing = [p for p in params if p not in runs.columns]
    if missing:
        raise ValueError(f"parameters not in runs: {missing}")
    rows = []
    param_ranks: dict[int, dict[str, np.ndarray]] = {}
    for (gain, name), (x, y) in _per_sample(runs, params, cols, baseline_gain).items():
        complete = np.isfinite(y).all() and all(np.isfinite(x[p].to_numpy(dtype=float)).all() for p in params)
        if complete and y.size >= 3 and np.ptp(y) > 0:
            # every pair uses every sample: rank each column once (a million-sample
            # campaign ranks 1e6 values per column; per-pair spearmanr re-ranked them 2x per pair)
            ranks = param_ranks.setdefault(id(x), {p: _centred_ranks(x[p].to_numpy(dtype=float)) for p in params})
            ry = _centred_ranks(y)
            for p in params:
                rho, pval = _pearson_of_ranks(ranks[p], ry)
                rows.append({"gain": gain, "metric": name, "parameter": p, "n": int(y.size), "spearman_rho": rho,
                             "p_value": pval})
            continue
        for p in params:
            n, rho, pval = _spearman(x[p].to_numpy(dtype=float), y)
            rows.append({"gain": gain, "metric": name, "parameter": p, "n": n, "spearman_rho": rho,
                         "p_value": pval})
    out = pd.DataFrame(rows, columns=["gain", "metric", "parameter", "n", "spearman_rho", "p_value"])
    return _rank(out, "spearman_rho")


def _rank(frame: pd.DataFrame, column: str) -> pd.DataFrame:
    """Add ``rank`` (1 = largest |column|, NaN last) within (gain, metric) and sort by it."""
    if frame.empty:
        return frame.assign(rank=pd.Series(dtype=int))
    key = frame[column].abs().fillna(-1.0)
    frame = frame.assign(rank=key.groupby([frame["gain"], frame["metric"]], sort=False)
                         .rank(method="first", ascending=False).astype(int))
    return frame.sort_values(["gain", "metric", "rank"], kind="stable").reset_index(drop=True)


# ----------------------------------------------------------------------------- Sobol


def _second_order(n_rows: int, d: int, calc_second_order: bool | None, x: np.ndarray | None) -> bool:
    """Whether the design has the BA blocks (2D+2 rows per base sample) or not (D+2).

    Given: checked against the size. Inferred (None): from the size, and where both sizes
    fit, from the layout of the parameter values ``x`` (None when not in runs: ValueError).
    """
    kinds = [k for k in (False, True) if n_rows and n_rows % ((2 if k else 1) * d + 2) == 0]
    if calc_second_order is not None:
        kinds = [k for k in kinds if k == bool(calc_second_order)]
    elif len(kinds) == 2 and x is not None:
        kinds = [k for k in kinds if saltelli_layout_ok(x, k)]
        if not kinds:
            raise ValueError("runs are not in Saltelli order: sample must be the design's row index")
    if len(kinds) != 1:
        what = "fit with and without second order: pass calc_second_order" if kinds else "do not fit"
        raise ValueError(f"{n_rows} samples of {d} variables {what} (Saltelli design, "
                         f"calc_second_order={calc_second_order})")
    return kinds[0]


def saltelli_layout_ok(x: np.ndarray, second_order: bool) -> bool:
    """Whether the rows of ``x`` (n_rows, D) follow SALib's Saltelli layout.

    Per base sample: A, AB_1..AB_D (A with column i from B), [BA_1..BA_D (B with column i
    from A)], B.
    """
    d = x.shape[1]
    step = 2 * d + 2 if second_order else d + 2
    if x.shape[0] % step:
        return False
    blocks = x.reshape(-1, step, d)
    a, b = blocks[:, 0], blocks[:, -1]
    for i in range(d):
        ab, ba = a.copy(), b.copy()
        ab[:, i], ba[:, i] = b[:, i], a[:, i]
        if not np.allclose(blocks[:, 1 + i], ab, rtol=1e-9, atol=0.0, equal_nan=True):
            return False
        if second_order and not np.allclose(blocks[:, 1 + d + i], ba, rtol=1e-9, atol=0.0, equal_nan=True):
            return False
    return True


def sobol_indices(runs: pd.DataFrame, problem: Mapping, metrics: Sequence[str] | None = None, *,
                  calc_second_order: bool | None = None, num_resamples: int = 100, confidence: float = 0.95,
                  seed: int = 0, baseline_gain: float | None = 0.0) -> pd.DataFrame:
    """First-order and total Sobol indices (SALib.analyze.sobol) per gain and metric.

    ``problem`` is SALib's dict (num_vars, names, bounds[, dists]); ``runs`` holds, per gain,
    one row per design point with ``sample`` = row index of the Saltelli design (no groups).
    Where the parameter columns are in ``runs`` the layout is checked (ValueError if the rows
    are not the design's). ``calc_second_order`` (with or without the BA blocks) is inferred
    from the size and that layout unless given; S2 is not returned. Benefit
    rows ``"benefit:<metric>"`` use metric(gain) - metric(baseline) per sample.

    Returns rows (gain, metric, parameter, S1, S1_conf, ST, ST_conf, n_nan): indices are
    unitless shares of variance, ``*_conf`` the half-width of SALib's bootstrap CI at
    ``confidence``. A metric with any missing value cannot be analysed (the estimator needs
    every design point): its indices are NaN and n_nan says how many were missing.
    """
    from SALib.analyze import sobol as sobol_analyze  # optional dependency, imported lazily

    if problem.get("groups"):
        raise NotImplementedError("grouped Sobol designs are not supported")
    names = list(problem["names"])
    cols = metric_columns(runs, metrics)
    per = _per_sample(runs, [n for n in names if n in runs.columns], cols, baseline_gain)
    samples = np.sort(pd.unique(runs["sample"]))
    n_rows = samples.size
    if not np.array_equal(samples, np.arange(n_rows)):
        raise ValueError("sample must run 0..N-1 over the Saltelli design")
    x = None
    if per and all(n in runs.columns for n in names):
        x = next(iter(per.values()))[0][names].to_numpy(dtype=float)
    second = _second_order(n_rows, len(names), calc_second_order, x)
    if x is not None and not saltelli_layout_ok(x, second):
        raise ValueError("runs are not in Saltelli order: sample must be the design's row index")
    rows = []
    for (gain, name), (_, y) in per.items():
        n_nan = int(np.sum(~np.isfinite(y)))
        res = None
        if n_nan == 0:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                res = sobol_analyze.analyze(dict(problem), y, calc_second_order=second, num_resamples=num_resamples,
                                            conf_level=confidence, seed=seed)
        for i, p in enumerate(names):
            vals = {k: float(res[k][i]) if res is not None else math.nan for k in ("S1", "S1_conf", "ST", "ST_conf")}
            rows.append({"gain": gain, "metric": name, "parameter": p, **vals, "n_nan": n_nan})
    return pd.DataFrame(rows, columns=["gain", "metric", "parameter", "S1", "S1_conf", "ST", "ST_conf", "n_nan"])
