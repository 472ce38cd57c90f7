"""What each error tolerance of the fast engine gives and costs: accuracy against the
reference model and CPU time, tolerance by tolerance.

    python benchmarks/tolerance_sweep.py [--rtols inf,1e-3,3e-4,1e-4,3e-5,1e-5,1e-6]
                                         [--samples 100] [--cpu-samples 500] [--workers 2]

The accuracy part is benchmarks/accuracy.py's (the same 2 x samples runs, the reference
model, Radau at rtol 1e-10, computed once for every tolerance), with the engine at
``SimOptions.rtol`` = each value (``inf``: fixed steps of dt_s). The CPU part times
``cpu-samples`` paired runs (K_s = 0 and the preset's) on one thread, the best of three
repetitions interleaved across the tolerances, so that a shared machine's load reaches
every tolerance alike. This is the table of docs/MODEL.md ("Slipping steps are
error-controlled") and the reason for the default.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import accuracy  # noqa: E402


def cpu_ms_per_paired_run(samples: int, rtols: list[float], repeats: int = 3) -> dict[float, float]:
    from gimbal_mc import engine
    from gimbal_mc.engine._jit import set_threads
    from gimbal_mc.service.cli import bench_samples

    set_threads(1)
    base = engine.load_preset()
    df = bench_samples(samples, 0)
    for rt in rtols:
        engine.simulate(df.iloc[:4], rtol=rt)  # compile or load the kernels
    best = {rt: float("inf") for rt in rtols}
    for _ in range(repeats):
        for rt in rtols:
            c0 = time.process_time()
            for gain in (0.0, base.K_s):
                engine.simulate(df, gain=gain, rtol=rt)
            best[rt] = min(best[rt], (time.process_time() - c0) / samples * 1e3)
    set_threads(None)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rtols", default="inf,1e-3,3e-4,1e-4,3e-5,1e-5,1e-6")
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--cpu-samples", type=int, default=500)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args(argv)
    rtols = [float(x) for x in a.rtols.split(",")]
    df, runs = accuracy.dispersed_runs(a.samples, 25.0, 0)
    refs, seconds = accuracy.reference_metrics(runs, a.workers, 1e-10)
    cpu = cpu_ms_per_paired_run(a.cpu_samples, rtols)
    print(f"fast engine against the reference (Radau, rtol 1e-10; {seconds:.0f} s) on {len(runs)} runs, "
          f"CPU per paired run on 1 thread ({a.cpu_samples} samples, best of 3)")
    print(f"  {'rtol':>6}  {'overshoot pp':>12}  {'2% settling s':>13}  {'5% settling s':>13}  "
          f"{'sticks equal':>12}  {'CPU ms':>7}")
    for rt in rtols:
        res = accuracy.compare(runs, accuracy.fast_metrics(df, runs, rtol=rt), refs)
        m = res["metrics"]
        print(f"  {rt:>6g}  {m['overshoot_pct']['max_abs_diff']:>12.2e}  {m['settling_time_2pct_s']['max_abs_diff']:>13.2e}"
              f"  {m['settling_time_5pct_s']['max_abs_diff']:>13.2e}"
              f"  {res['runs'] - res['stick_count_mismatches']:>5} of {res['runs']:<3}  {cpu[rt]:>7.3f}"
              + ("  meets the bars" if res["meets_bars"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
