"""The hand-written bootstrap of jobs.stats against scipy.stats.bootstrap: CPU time and agreement.

    python benchmarks/bootstrap_vs_scipy.py [--samples 10000] [--metrics 14] [--resamples 2000]

The workload is what jobs.run.summary_tables asks for per gain of a campaign of ``--samples``
samples with ``--metrics`` metric columns, ``--resamples`` resamples (the default n_boot):

* ``bootstrap_mean_p95``: percentile CIs of (mean, p95) of every metric column
  (stats.summarize). scipy: one ``scipy.stats.bootstrap`` per column, vectorized, batch 100.
* ``bootstrap_mean_p95(with_p95=False)``: the mean only, of every metric's paired difference
  (stats.paired_benefit). scipy: one ``scipy.stats.bootstrap`` of the stacked columns (axis 0).

Both sides draw the same resamples (the same generator, the same batches), so the CIs are
compared to round-off: the number printed is the largest difference relative to the width.
(The paired quantile bootstrap, measured here too at commit fef094b, was 1.1x faster than
scipy's and has been replaced by it.) CPU seconds (process_time) as well as wall seconds, since the machine may be shared.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings

import numpy as np
from scipy import stats as sps

from gimbal_mc.jobs import stats


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def mean_p95(columns, n_boot):
    fast, w_fast, c_fast = timed(lambda: stats.bootstrap_mean_p95(columns, n_boot=n_boot, rng=1))

    def with_scipy():
        out = []
        for x in columns:
            # the fast path resamples each column's sorted values (a permutation of the column: the
            # same bootstrap distribution); scipy gets the same sorted values and the same generator
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ci = sps.bootstrap((np.sort(x),), lambda v, axis: np.stack([v.mean(axis=axis),
                                                                            np.percentile(v, 95, axis=axis)]),
                                   n_resamples=n_boot, batch=100, vectorized=True, method="percentile",
                                   rng=np.random.default_rng(1)).confidence_interval
            out.append((np.asarray(ci.low), np.asarray(ci.high)))
        return out

    ref, w_ref, c_ref = timed(with_scipy)
    err = max(float(np.max(np.maximum(np.abs(f[0] - r[0]), np.abs(f[1] - r[1])) / (r[1] - r[0])))
              for f, r in zip(fast, ref))
    return w_fast, c_fast, w_ref, c_ref, err


def mean_only(columns, n_boot):
    fast, w_fast, c_fast = timed(lambda: stats.bootstrap_mean_p95(columns, n_boot=n_boot, rng=1, with_p95=False))

    def with_scipy():
        # all columns in one call (axis 0): scipy then draws the fast path's shared resamples
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return sps.bootstrap((np.column_stack([np.sort(x) for x in columns]),), np.mean, axis=0,
                                 n_resamples=n_boot, batch=100, vectorized=True, method="percentile",
                                 rng=np.random.default_rng(1)).confidence_interval

    ref, w_ref, c_ref = timed(with_scipy)
    low, high = np.array([f[0][0] for f in fast]), np.array([f[1][0] for f in fast])
    err = float(np.max(np.maximum(np.abs(low - ref.low), np.abs(high - ref.high)) / (ref.high - ref.low)))
    return w_fast, c_fast, w_ref, c_ref, err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--metrics", type=int, default=14)
    ap.add_argument("--resamples", type=int, default=2000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    columns = [rng.lognormal(1.0, 0.5, args.samples) for _ in range(args.metrics)]
    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; "
          f"{args.samples} samples, {args.metrics} metrics, {args.resamples} resamples", flush=True)
    w_f, c_f, w_r, c_r, err = mean_p95(columns, args.resamples)
    print(f"mean+p95 of {args.metrics} metrics: bootstrap_mean_p95 {w_f:.2f} s ({c_f:.2f} CPU s), scipy {w_r:.2f} s "
          f"({c_r:.2f} CPU s): {c_r / c_f:.1f}x in CPU time; largest CI difference {err:.1e} of the width", flush=True)
    w_f, c_f, w_r, c_r, err = mean_only(columns, args.resamples)
    print(f"mean of {args.metrics} paired differences: bootstrap_mean_p95(with_p95=False) {w_f:.2f} s ({c_f:.2f} "
          f"CPU s), scipy {w_r:.2f} s ({c_r:.2f} CPU s): {c_r / c_f:.1f}x in CPU time; largest CI difference "
          f"{err:.1e} of the width", flush=True)


if __name__ == "__main__":
    main()
