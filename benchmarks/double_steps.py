"""How many slipping grid steps the double grid steps (engine.integrate.DOUBLE_ERR_MAX) cover.

    python benchmarks/double_steps.py [--samples 6] [--below 0.00390625 ...]

The first ``--samples`` samples of the `gimbal-mc bench` set at K_s = 0 and at the preset's
K_s, run through simulate_sample's Python form (``py_func``; a few seconds in all) with the
compiled helpers it calls wrapped to count. Per run it prints the slipping
(sub-)steps, those of one grid step (dt_s) and of two (2 dt_s), the double steps tried, the
ROS34PW2 steps in all, and the median scaled error estimate (step_error) of the steps of dt_s. ``--below`` reruns the count with other triggers (DOUBLE_BELOW,
the whole grid step's error under which a double step is tried; the Python form reads the
module's value, so no compilation is needed), to show whether a looser one would take more.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=6)
    ap.add_argument("--below", type=float, nargs="*", default=[])
    a = ap.parse_args(argv)

    from gimbal_mc.engine import _layout, integrate
    from gimbal_mc.engine.kernel_inputs import filter_codes, pack_options
    from gimbal_mc.engine.params import PARAMETER_NAMES, load_preset, make_options, parameter_table
    from gimbal_mc.engine.simulate import _with_preset_options
    from gimbal_mc.service.cli import bench_samples

    base = load_preset()
    opts = make_options(**_with_preset_options(base, {}))
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    n = max(a.samples, 1)
    table = parameter_table(bench_samples(n, 0), base)
    k_s = PARAMETER_NAMES.index("K_s")
    dt = opts.dt_s
    counts = {}
    update, slot, ros, error = integrate.metrics_update, integrate.double_slot, integrate.ros_step, integrate.step_error
    judge = integrate.judge_step
    grid_errors = []

    def counted_update(acc, t0, h, *rest):
        if not rest[-1]:  # a slipping (sub-)step
            counts["slipping"] += 1
            counts["grid"] += h == dt
            counts["double"] += h == 2.0 * dt
        return update(acc, t0, h, *rest)

    def counted_slot(mode):
        counts["tried"] += 1
        return slot(mode)

    def counted_ros(*args):
        counts["ros"] += 1
        return ros(*args)

    def counted_error(work, minv_t, h, *rest):
        err = error(work, minv_t, h, *rest)
        if h == dt:
            grid_errors.append(err)
        return err

    triggers = [integrate.DOUBLE_BELOW] + list(a.below)
    print(f"the first {n} bench samples, simulate_sample's Python form, per run "
          f"(DOUBLE_ERR_MAX {integrate.DOUBLE_ERR_MAX:g})")
    saved = integrate.DOUBLE_BELOW
    integrate.metrics_update, integrate.double_slot, integrate.ros_step = counted_update, counted_slot, counted_ros
    integrate.step_error = counted_error
    # judge_step reads DOUBLE_BELOW; compiled, it would keep the value it was compiled with
    integrate.judge_step = judge.py_func
    try:
        for below in triggers:
            integrate.DOUBLE_BELOW = below
            for gain in (0.0, base.K_s):
                counts.update(slipping=0, grid=0, double=0, tried=0, ros=0)
                grid_errors.clear()
                nf = len(codes) if gain != 0.0 else 0
                fb = fb_rel if nf else -1
                for row in table[:n]:
                    row = row.copy()
                    row[k_s] = gain
                    integrate.simulate_sample.py_func(row, cfg, opts.derivative == "error", fb, codes, nf, opts.n_steps,
                                                      opts.dt_s, opts.t_end_s, opts.max_events, np.zeros((0, 0)), 1,
                                                      0.0, np.zeros(_layout.N_METRICS), ())
                per = {k: v / n for k, v in counts.items()}
                print(f"  trigger {below:.3g}, K_s = {gain:.6g}: {per['slipping']:.1f} slipping steps, "
                      f"{per['grid']:.1f} of dt_s, {per['double']:.1f} of 2 dt_s ({per['tried']:.1f} tried); "
                      f"{per['ros']:.1f} ROS34PW2 steps; median error of a step of dt_s "
                      f"{np.median(grid_errors):.3g}")
    finally:
        integrate.metrics_update, integrate.double_slot, integrate.ros_step = update, slot, ros
        integrate.step_error = error
        integrate.judge_step = judge
        integrate.DOUBLE_BELOW = saved
    return 0


if __name__ == "__main__":
    sys.exit(main())
