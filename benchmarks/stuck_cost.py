"""What a stuck step costs: CPU per run of the `gimbal-mc bench` samples as they are, and
of the same samples held stuck for the whole horizon (T_S and T_C x 1e4: the gimbal breaks
away at the t = 0 current impulse, sticks at once and never moves again), on 1 thread.

    python benchmarks/stuck_cost.py [--samples 500] [--reps 3] [--leaps]

The difference between the two, per stuck step, is what a stuck step costs taken one by
one (``stuck_leaps = false``, the default here); the rest of a real run is slipping and
events. With ``--leaps`` the engine's default, leaps over stuck grid steps
(engine/stuck_leaps.py), is on. The held runs are then no guide to real ones: their
integrator winds up without end, V_M sets a new peak at every grid step, and no leap is
allowed, so they time the refused tries. Best of ``--reps``, process CPU time.
"""

from __future__ import annotations

import argparse
import sys
import time


def cpu_per_run_us(df, gain: float, reps: int, leaps: bool = False) -> tuple[float, object]:
    from gimbal_mc import engine

    best = float("inf")
    out = None
    for _ in range(reps):
        t0 = time.process_time()
        out = engine.simulate(df, gain=gain, stuck_leaps=leaps)
        best = min(best, (time.process_time() - t0) / len(df) * 1e6)
    return best, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--leaps", action="store_true", help="leap over stuck grid steps (the engine's default)")
    a = ap.parse_args(argv)

    from gimbal_mc import engine
    from gimbal_mc.engine._jit import set_threads
    from gimbal_mc.service.cli import bench_samples

    set_threads(1)
    base = engine.load_preset()
    df = bench_samples(a.samples, 0)
    held = df.copy()
    held["T_S"] *= 1e4
    held["T_C"] *= 1e4
    engine.simulate(df.iloc[:4])
    engine.simulate(df.iloc[:4], gain=base.K_s)
    steps = round(engine.make_options().t_end_s / engine.make_options().dt_s)
    print(f"{a.samples} samples, 1 thread, best of {a.reps}, {steps} grid steps per run, "
          f"leaps {'on' if a.leaps else 'off'}")
    for gain in (0.0, base.K_s):
        real, r = cpu_per_run_us(df, gain, a.reps, a.leaps)
        stuck, s = cpu_per_run_us(held, gain, a.reps, a.leaps)
        print(f"K_s = {gain:.6g}: as sampled {real:.1f} us/run (stuck {r.time_stuck_s.mean():.1f} s of "
              f"{engine.make_options().t_end_s:g}, {r.event_count.mean():.1f} events); held stuck {stuck:.1f} us/run "
              f"(stuck {s.time_stuck_s.mean():.1f} s, {s.event_count.mean():.1f} events), "
              f"{stuck / steps * 1e3:.0f} ns per step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
