"""What leaps over stuck grid steps (engine/stuck_leaps.py) cover and what their tables cost.

    python benchmarks/leap_cost.py [--samples 4] [--calls 300] [--reps 20]

Coverage: the first ``--samples`` samples of the `gimbal-mc bench` set at K_s = 0 and at
the preset's K_s, run through simulate_sample's Python form (``py_func``, slow) with the
compiled try_leap and stuck_grid_step wrapped to count. It prints, per run, the stuck grid
steps leapt over, the leaps, the refused tries and the stuck grid steps taken one by one.
Cost: build_leap_tables on the quiet stuck slot of the preset's first bench sample at the
two state sizes run_batch compiles for (5: K_s = 0; 9: the fed-back filter), best of
``--reps`` loops of ``--calls`` calls, wall time per call, 1 thread.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--reps", type=int, default=20)
    a = ap.parse_args(argv)

    from gimbal_mc.engine import _layout, integrate
    from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
    from gimbal_mc.engine.linear_flow import MAX_LEVELS, build_ladder
    from gimbal_mc.engine.params import PARAMETER_NAMES, load_preset, make_options, parameter_table
    from gimbal_mc.engine.simulate import _with_preset_options
    from gimbal_mc.engine.stuck_leaps import LEAP_LEVELS, N_FUNCTIONALS, build_leap_tables
    from gimbal_mc.service.cli import bench_samples

    base = load_preset()
    opts = make_options(**_with_preset_options(base, {}))
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    table = parameter_table(bench_samples(max(a.samples, 1), 0), base)
    k_s = PARAMETER_NAMES.index("K_s")

    counts = {}
    leap = integrate.try_leap
    grid = integrate.stuck_grid_step

    def counted_leap(*args):
        q, v = leap(*args)
        if q:
            counts["leaps"] += 1
            counts["leapt"] += 2 ** q
        else:
            counts["refused"] += 1
        return q, v

    def counted_grid(*args):
        counts["single"] += 1
        return grid(*args)

    print(f"coverage: the first {a.samples} bench samples, simulate_sample's Python form, per run")
    integrate.try_leap, integrate.stuck_grid_step = counted_leap, counted_grid
    try:
        for gain in (0.0, base.K_s):
            counts.update(leaps=0, leapt=0, refused=0, single=0)
            nf = len(codes) if gain != 0.0 else 0
            fb = fb_rel if nf else -1
            for row in table[:a.samples]:
                row = row.copy()
                row[k_s] = gain
                integrate.simulate_sample.py_func(row, cfg, opts.derivative == "error", fb, codes, nf, opts.n_steps,
                                                  opts.dt_s, opts.t_end_s, opts.max_events, np.zeros((0, 0)), 1, 0.0,
                                                  np.zeros(_layout.N_METRICS), ())
            per = {k: v / a.samples for k, v in counts.items()}
            stuck = per["leapt"] + per["single"]
            print(f"  K_s = {gain:.6g}: {per['leapt']:.0f} of {stuck:.0f} stuck grid steps leapt over "
                  f"({100 * per['leapt'] / stuck:.1f} %) in {per['leaps']:.1f} leaps; {per['refused']:.1f} refused "
                  f"tries; {per['single']:.0f} taken one by one")
    finally:
        integrate.try_leap, integrate.stuck_grid_step = leap, grid

    print(f"table cost: build_leap_tables, best of {a.reps} x {a.calls} calls, 1 thread")
    for gain in (0.0, base.K_s):
        nf = len(codes) if gain != 0.0 else 0
        fb = _layout.N_BASE + fb_rel if nf else -1
        row = table[0].copy()
        row[k_s] = gain
        pe = extend_parameters(row, cfg)
        ny = integrate.state_size(cfg, nf)
        y = np.zeros(ny)
        y[_layout.BETA] = 0.97 * opts.step_rad
        jac = np.zeros((ny, ny))
        integrate.linear_part(pe, cfg, integrate.MODE_STICK, fb, codes, nf, jac)
        gen = np.zeros((ny + 1, ny + 1))
        integrate.stuck_generator(jac, y, pe, cfg, fb, codes, nf, np.zeros(ny), gen)
        lad = np.empty((MAX_LEVELS, ny + 1, ny + 1))
        build_ladder(gen, opts.dt_s, lad, np.zeros((2, ny + 1, ny + 1)))
        m = ny + 1
        rows = np.zeros((N_FUNCTIONALS, m))
        integrate.leap_rows(pe, cfg, fb, gen, np.zeros(ny), rows)
        tables = (np.empty((LEAP_LEVELS + 1, m, m)), np.empty((LEAP_LEVELS + 1, m, m)),
                  np.empty((LEAP_LEVELS + 1, N_FUNCTIONALS, m)), np.zeros((2, m, m)), np.zeros((3, m)))
        e = lad[0].copy()
        assert build_leap_tables(e, rows, *tables)
        best = float("inf")
        for _ in range(a.reps):
            t0 = time.perf_counter()
            for _ in range(a.calls):
                build_leap_tables(e, rows, *tables)
            best = min(best, (time.perf_counter() - t0) / a.calls)
        print(f"  state size {ny} (K_s = {gain:.6g}): {best * 1e6:.1f} us per run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
