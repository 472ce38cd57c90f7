"""The accuracy's tail: every bench run at default settings against the engine at tight
settings, and the runs furthest apart against the reference model.

    python benchmarks/accuracy_screen.py [--samples 10000] [--seed 0] [--check 20] [--workers 2]
                                         [--rtol R] [--dt-s DT] [--perturb REL]

benchmarks/accuracy.py measures 200 runs against the reference (Radau, rtol 1e-10), which
takes minutes; an error in one run of a thousand passes it unseen. This screens all the
``gimbal-mc bench`` samples (±25 % on the five friction parameters) at K_s = 0 and at the
preset's K_s: each run at the defaults against the same run at rtol 1e-8, atol 1e-10,
dt_s 0.01 (the fast engine converged; about 25 s for 10,000 paired runs). Printed per gain:
the largest and 99.9th-percentile differences of overshoot, 2 % settling and time stuck,
the runs over the accuracy bars, and the runs whose stick counts differ, with where their
stick sequences part (on dense output at 0.01 s), and on how many runs the stick counts
differ up to the 2 % settling time (every run simulated again to that time). ``--rtol``/``--dt-s`` screen other
settings than the defaults (with their CPU time); ``--perturb REL`` reruns the tight
settings with T_C moved by REL (relative) and counts the runs whose stick counts change: how
sensitive the model itself is, against which the default's errors can be read. Then the
``--check`` runs furthest apart (every stick-count difference first, then the largest 2 %
settling differences) run on the reference model, with the default's and the tight run's
errors beside each: the screen is a self-convergence check, and the reference says which
side is right.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from engine_diff import reference_metrics  # noqa: E402

#: the tight settings the defaults are screened against
TIGHT = {"rtol": 1e-8, "atol": 1e-10, "dt_s": 0.01}
BARS = {"overshoot_pct": 2e-4, "settling_time_2pct_s": 0.01}


def _stick_starts(engine, p, settings):
    """The instants a run sticks, s, on dense output at 0.01 s (beta_dot is 0.0 while stuck)."""
    tr = engine.trajectory(p, dt_out_s=0.01, **settings)
    w, t = tr.beta_dot_rad_s.to_numpy(), tr.t_s.to_numpy()
    stuck = w == 0.0
    return t[1:][stuck[1:] & ~stuck[:-1]]


def _sticks_to_settling(engine, df, g, default, tight, screened):
    """How many runs' stick counts differ up to the 2 % settling time: each run simulated
    again at both settings to the later of its two settling times, rounded up to 0.05 s
    (a multiple of both grids), so the counts are the kernel's own, not read off sampled
    output. Returns (runs that differ, runs unsettled in either, compared over the horizon)."""
    late = np.fmax(default.settling_time_2pct_s.to_numpy(), tight.settling_time_2pct_s.to_numpy())
    unsettled = np.isnan(default.settling_time_2pct_s.to_numpy()) | np.isnan(tight.settling_time_2pct_s.to_numpy())
    horizon = np.where(unsettled, np.inf, np.ceil(late / 0.05 - 1e-9) * 0.05)
    a, b = default.stick_count.to_numpy().copy(), tight.stick_count.to_numpy().copy()
    for t_end in np.unique(horizon[np.isfinite(horizon)]):
        rows = np.flatnonzero(horizon == t_end)
        a[rows] = engine.simulate(df.iloc[rows], gain=g, t_end_s=float(t_end), **screened).stick_count.to_numpy()
        b[rows] = engine.simulate(df.iloc[rows], gain=g, t_end_s=float(t_end), **TIGHT).stick_count.to_numpy()
    return int((a != b).sum()), int(unsettled.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--check", type=int, default=20, help="runs furthest apart, checked on the reference")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rtol", type=float, default=None, help="screen this rtol instead of the default")
    ap.add_argument("--dt-s", type=float, default=None, help="screen this dt_s instead of the default")
    ap.add_argument("--perturb", type=float, default=None, metavar="REL",
                    help="also run the tight settings at T_C x (1 + REL): the model's own sensitivity")
    a = ap.parse_args(argv)
    screened = {k: v for k, v in (("rtol", a.rtol), ("dt_s", a.dt_s)) if v is not None}
    label = ", ".join(f"{k} {v:g}" for k, v in screened.items()) or "the defaults"

    from gimbal_mc import engine
    from gimbal_mc.service.cli import bench_samples

    df = bench_samples(a.samples, a.seed)
    gain = engine.load_preset().K_s
    picks = []
    for g in (0.0, gain):
        c0 = time.process_time()
        default = engine.simulate(df, gain=g, **screened)
        cpu = time.process_time() - c0
        tight = engine.simulate(df, gain=g, **TIGHT)
        print(f"K_s = {g:.6g}: {a.samples} runs at {label} ({cpu:.2f} CPU s) against {TIGHT}")
        for c in ("overshoot_pct", "settling_time_2pct_s", "time_stuck_s"):
            d = np.abs(default[c].to_numpy() - tight[c].to_numpy())
            over = f", {(d > BARS[c]).sum()} over the bar {BARS[c]:g}" if c in BARS else ""
            print(f"  {c}: max {np.nanmax(d):.3g}, p99.9 {np.nanquantile(d, 0.999):.3g}{over}")
        sticks = default.stick_count.to_numpy() != tight.stick_count.to_numpy()
        print(f"  stick counts differ on {sticks.sum()} runs; statuses on "
              f"{(default.status.to_numpy() != tight.status.to_numpy()).sum()}")
        for i in np.flatnonzero(sticks):
            p = engine.load_preset().replace(**df.iloc[i].to_dict(), K_s=g)
            x, y = _stick_starts(engine, p, screened), _stick_starts(engine, p, TIGHT)
            k = next((j for j in range(min(len(x), len(y))) if abs(x[j] - y[j]) > 0.05), min(len(x), len(y)))
            at = min(x[k] if k < len(x) else np.inf, y[k] if k < len(y) else np.inf)
            print(f"    sample {i}: {len(x)} / {len(y)} sticks, the sequences part at stick {k + 1} (t = {at:.2f} s), "
                  f"2 % settling {default.settling_time_2pct_s.iloc[i]:.2f} s")
        early, unsettled = _sticks_to_settling(engine, df, g, default, tight, screened)
        print(f"  stick counts up to the 2 % settling time (the later run's, rounded up to 0.05 s) differ on "
              f"{early} runs ({unsettled} unsettled runs compared over the horizon)")
        if a.perturb is not None:
            moved = df.assign(T_C=df.T_C * (1.0 + a.perturb))
            other = engine.simulate(moved, gain=g, **TIGHT)
            flips = other.stick_count.to_numpy() != tight.stick_count.to_numpy()
            both = flips & sticks
            print(f"  the tight run at T_C x (1 + {a.perturb:g}): stick counts differ from the tight run's on "
                  f"{flips.sum()} runs ({both.sum()} of them among the {sticks.sum()} above); 2 % settling by more "
                  f"than 0.01 s on {(np.abs(other.settling_time_2pct_s - tight.settling_time_2pct_s) > 0.01).sum()}")
        score = np.abs(default.settling_time_2pct_s.to_numpy() - tight.settling_time_2pct_s.to_numpy())
        score = np.nan_to_num(score, nan=np.inf) + np.where(sticks, np.inf, 0.0)
        picks += [(g, int(i), default.iloc[i], tight.iloc[i]) for i in np.argsort(-score, kind="stable")[:a.check // 2]]
    with ProcessPoolExecutor(a.workers) as pool:
        refs = list(pool.map(reference_metrics, [(df.iloc[i].to_dict(), g) for g, i, _, _ in picks]))
    print(f"against the reference (Radau, rtol 1e-10): |error| at {label} / at the tight settings")
    tight_right = 0
    for (g, i, d, t), r in zip(picks, refs):
        e = {c: (abs(d[c] - r[c]), abs(t[c] - r[c])) for c in ("settling_time_2pct_s", "stick_count", "overshoot_pct")}
        tight_right += e["stick_count"][1] == 0 and e["settling_time_2pct_s"][1] <= BARS["settling_time_2pct_s"]
        print(f"  K_s = {g:.6g}, sample {i}: " + "; ".join(f"{c} {x:.3g} / {y:.3g}" for c, (x, y) in e.items()))
    print(f"the tight run is within the bars and has the reference's stick count on {tight_right} of {len(picks)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
