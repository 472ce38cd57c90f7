"""Which runs a change to the fast engine moved, and whether toward the reference model.

    python benchmarks/engine_diff.py BASE [NEW] [--samples 10000] [--seed 0] [--moved 1e-4]
                                     [--check 20] [--workers 2]

BASE and NEW are git revisions (NEW defaults to the installed working tree), loaded side by
side as in benchmarks/engine_ab.py. Both run the ``gimbal-mc bench`` samples at K_s = 0 and
at the preset's K_s. Printed per gain: how many runs moved by more than ``--moved`` in 2 %
settling time or time stuck, the largest moves, and the runs whose stick counts or
statuses differ. The ``--check`` runs that moved most are then run on the reference model
(Radau, rtol 1e-10, benchmarks/accuracy.py's), with each revision's error beside it: a change
that moves results at more than round-off should move them toward the reference.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from engine_ab import load  # noqa: E402

COMPARED = ("settling_time_2pct_s", "time_stuck_s", "overshoot_pct", "stick_count")


def reference_metrics(job):
    """The reference model's metrics (Radau, rtol 1e-10) of job = (friction values, K_s)."""
    from gimbal_mc import engine
    from gimbal_mc.engine.reference import reference_run

    values, gain = job
    p = engine.load_preset().replace(**values, K_s=gain)
    return reference_run(p, engine.make_options(), rtol=1e-10).metrics


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base")
    ap.add_argument("new", nargs="?", default=None, help="a revision (default: the installed working tree)")
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--moved", type=float, default=1e-4, help="s: a move larger than this is reported")
    ap.add_argument("--check", type=int, default=20, help="runs that moved most, checked on the reference")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)

    from gimbal_mc.service.cli import bench_samples

    engines = [importlib.import_module(f"{n}.engine") for n in load(a.base, a.new)]
    labels = [a.base, a.new or "working tree"]
    df = bench_samples(a.samples, a.seed)
    gain = engines[0].load_preset().K_s
    jobs = []
    for g in (0.0, gain):
        old, new = (e.simulate(df, gain=g) for e in engines)
        move = np.maximum(*(np.abs(old[c].to_numpy() - new[c].to_numpy()) for c in COMPARED[:2]))
        move = np.where(np.isnan(move), math.inf, move)
        sticks = np.flatnonzero(old.stick_count.to_numpy() != new.stick_count.to_numpy())
        status = np.flatnonzero(old.status.to_numpy() != new.status.to_numpy())
        moved = np.flatnonzero(move > a.moved)
        print(f"K_s = {g:.6g}: {len(moved)} of {a.samples} runs moved by more than {a.moved:g} s in 2 % settling or "
              f"time stuck (largest {np.max(move):.3g} s); stick counts differ on {len(sticks)}, statuses on "
              f"{len(status)}")
        for i in moved[np.argsort(-move[moved])][:a.check]:
            jobs.append((g, int(i), old.iloc[i], new.iloc[i]))
    if not jobs:
        return 0
    with ProcessPoolExecutor(a.workers) as pool:
        refs = list(pool.map(reference_metrics, [(df.iloc[i].to_dict(), g) for g, i, _, _ in jobs]))
    print(f"against the reference (Radau, rtol 1e-10): |error| of {labels[0]} -> {labels[1]}")
    closer = 0
    for (g, i, old, new), ref in zip(jobs, refs):
        errs = {c: (abs(old[c] - ref[c]), abs(new[c] - ref[c])) for c in COMPARED}
        closer += all(n <= o for o, n in errs.values())
        print(f"  K_s = {g:.6g}, sample {i}: " + "; ".join(f"{c} {o:.3g} -> {n:.3g}" for c, (o, n) in errs.items()))
    print(f"{closer} of {len(jobs)} checked runs at least as close to the reference on every metric")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
