"""The fast engine's accuracy at its default settings, measured against the independent
reference model (scipy Radau, rtol 1e-10, located events) on dispersed samples.

    python benchmarks/accuracy.py [--samples 100] [--pct 25] [--seed 0] [--workers 2]
                                  [--rtol 1e-10] [--json]

Each sample runs at K_s = 0 (W/O) and at the preset's K_s (W), so ``--samples 100`` is 200
runs. The samples are uniform within +-pct % of nominal on the five friction parameters
(the `gimbal-mc bench` set). Printed: the largest |fast - reference| of overshoot (pp), 2 %
and 5 % settling (s), and the number of runs whose stick counts differ, with the runs that
set each maximum, next to the accuracy bars of docs/MODEL.md. This is the figure the docs
quote; a self-consistency test of the engine against itself is not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

#: the bars the engine's docs state (issue: overshoot 2e-4 pp, settling 0.01 s, stick counts equal)
BARS = {"overshoot_pct": 2e-4, "settling_time_2pct_s": 0.01, "settling_time_5pct_s": 0.01}
COMPARED = ("overshoot_pct", "settling_time_2pct_s", "settling_time_5pct_s", "stick_count", "time_stuck_s")


def _reference(job: tuple[dict, float]) -> dict:
    from gimbal_mc import engine
    from gimbal_mc.engine.reference import reference_run

    values, rtol = job
    p = engine.load_preset().replace(**values)
    res = reference_run(p, engine.make_options(), rtol=rtol)
    out = {k: float(res.metrics.get(k, math.nan)) for k in COMPARED}
    out["status"] = str(res.status)
    return out


def dispersed_runs(samples: int, pct: float, seed: int) -> tuple:
    """(the sample table, the runs: one dict per sample and gain with its parameter values)."""
    from gimbal_mc import engine
    from gimbal_mc.service.cli import bench_samples

    base = engine.load_preset()
    df = bench_samples(samples, seed)
    if pct != 25:
        rng = np.random.default_rng(seed)
        df = df.apply(lambda c: getattr(base, c.name) * rng.uniform(1 - pct / 100, 1 + pct / 100, len(c)))
    runs = []
    for gain in (0.0, base.K_s):
        for i in range(samples):
            values = {k: float(df.iloc[i][k]) for k in df.columns} | {"K_s": gain}
            runs.append({"sample": i, "K_s": gain, "values": values})
    return df, runs


def reference_metrics(runs: list, workers: int, rtol: float) -> tuple[list, float]:
    """(the reference model's metrics for each run, seconds it took)."""
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        refs = list(pool.map(_reference, [(r["values"], rtol) for r in runs], chunksize=4))
    return refs, time.perf_counter() - t0


def fast_metrics(df, runs: list, **options) -> list:
    """The fast engine's metrics for each run (engine defaults unless ``options`` says)."""
    from gimbal_mc import engine

    out = []
    for gain in dict.fromkeys(r["K_s"] for r in runs):
        fast = engine.simulate(df, gain=gain, **options)
        out += [{k: float(fast.iloc[i][k]) for k in COMPARED} | {"status": str(fast.iloc[i]["status"])}
                for i in range(len(df))]
    return out


def compare(runs: list, fast: list, refs: list) -> dict:
    """The differences of fast against reference, metric by metric, and the mismatched stick counts."""
    runs = [r | {"fast": f, "reference": ref} for r, f, ref in zip(runs, fast, refs)]

    def diff(r, k):
        a, b = r["fast"][k], r["reference"][k]
        if math.isnan(a) and math.isnan(b):
            return 0.0
        return abs(a - b) if not (math.isnan(a) or math.isnan(b)) else math.inf

    out: dict = {"runs": len(runs), "metrics": {}}
    for k in ("overshoot_pct", "settling_time_2pct_s", "settling_time_5pct_s", "time_stuck_s"):
        d = np.array([diff(r, k) for r in runs])
        worst = int(np.argmax(d))
        out["metrics"][k] = {"max_abs_diff": float(d.max()), "median_abs_diff": float(np.median(d)),
                             "p99_abs_diff": float(np.quantile(d, 0.99)),
                             "runs_over_bar": int((d > BARS[k]).sum()) if k in BARS else None,
                             "bar": BARS.get(k),
                             "worst": {"sample": runs[worst]["sample"], "K_s": runs[worst]["K_s"],
                                       "fast": runs[worst]["fast"][k], "reference": runs[worst]["reference"][k]}}
    mismatched = [r for r in runs if r["fast"]["stick_count"] != r["reference"]["stick_count"]]
    out["stick_count_mismatches"] = len(mismatched)
    out["stick_count_examples"] = [{"sample": r["sample"], "K_s": r["K_s"], "fast": r["fast"]["stick_count"],
                                    "reference": r["reference"]["stick_count"]} for r in mismatched[:5]]
    out["status_mismatches"] = sum(r["fast"]["status"] != r["reference"]["status"] for r in runs)
    out["meets_bars"] = (all(m["runs_over_bar"] == 0 for m in out["metrics"].values() if m["bar"] is not None)
                         and not mismatched)
    return out


def measure(samples: int, pct: float, seed: int, workers: int, rtol: float) -> dict:
    df, runs = dispersed_runs(samples, pct, seed)
    fast = fast_metrics(df, runs)
    refs, seconds = reference_metrics(runs, workers, rtol)
    out = {"samples": samples, "pct": pct, "seed": seed, "reference_rtol": rtol, "reference_seconds": seconds,
           "options": "engine defaults (SimOptions)"}
    return out | compare(runs, fast, refs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--pct", type=float, default=25.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--rtol", type=float, default=1e-10)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = measure(a.samples, a.pct, a.seed, a.workers, a.rtol)
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"fast engine (defaults) against reference (Radau, rtol {a.rtol:g}): {res['runs']} runs, "
          f"+-{a.pct:g} % on the five friction parameters, K_s = 0 and the preset's, seed {a.seed}")
    for k, m in res["metrics"].items():
        bar = f"bar {m['bar']:g}, {m['runs_over_bar']} runs over" if m["bar"] is not None else "no bar"
        w = m["worst"]
        print(f"  {k:<22} max {m['max_abs_diff']:.3g}  p99 {m['p99_abs_diff']:.3g}  median {m['median_abs_diff']:.3g}"
              f"  ({bar}; worst: sample {w['sample']} K_s {w['K_s']:g}: {w['fast']:.6g} vs {w['reference']:.6g})")
    print(f"  stick counts differ on {res['stick_count_mismatches']} of {res['runs']} runs"
          + (f" (e.g. {res['stick_count_examples'][:3]})" if res["stick_count_mismatches"] else ""))
    print(f"  status differs on {res['status_mismatches']} runs; reference took {res['reference_seconds']:.0f} s")
    print(f"  meets the bars: {'yes' if res['meets_bars'] else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
