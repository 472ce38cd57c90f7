"""What one slipping step and one stage-matrix inversion cost, on 1 thread, at the two
state sizes the batch kernel is compiled for (5: K_s = 0; 9: the fed-back filter).

    python benchmarks/step_cost.py [--steps 200000] [--reps 5]

Each is timed in a compiled loop over the preset's parameters (ROS34PW2 at dt_s, slipping
forward), best of ``--reps``, wall time per call. The inversion is timed as a call (sizes at
run time: a run's start, partial steps, the jets) and inlined where the size is a constant
(the stepping loop's graded and error-controlled sub-steps). A run of the ``gimbal-mc
bench`` set takes about a thousand slipping steps and a few dozen inversions.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args(argv)

    from gimbal_mc.engine import integrate as kernel
    from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
    from gimbal_mc.engine.params import PARAMETER_NAMES, load_preset, make_options, parameter_table

    @numba.njit
    def slipping_steps(p_row, cfg, filters, nf, fb, dt, n, size):
        ny = len(size)  # a compile-time constant, as in run_batch
        p = extend_parameters(p_row, cfg)
        y = np.zeros(ny)
        y_new = np.zeros(ny)
        work = np.zeros((4, ny))
        ys = np.zeros(ny)
        f = np.zeros(ny)
        minvs = np.empty((kernel.N_STAGE_SLOTS, ny, ny))
        jac = np.zeros((ny, ny))
        mwork = np.zeros((ny, ny))
        kernel.linear_part(p, cfg, 0, fb, filters, nf, jac)
        kernel.invert_stage_matrix(jac, dt, mwork, minvs[0])
        total = 0.0
        for k in range(n):
            y[kernel.BETA_DOT] = 1e-3 + 1e-12 * (k & 7)  # the same step, not foldable
            kernel.ros_step(y, dt, minvs, 0, p, 1.0, cfg, fb, filters, nf, work, ys, f, y_new)
            total += y_new[kernel.BETA]
        return total

    def inversions_with(invert):
        @numba.njit
        def inversions(p_row, cfg, filters, nf, fb, dt, n, size):
            ny = len(size)
            p = extend_parameters(p_row, cfg)
            minv = np.empty((ny, ny))
            jac = np.zeros((ny, ny))
            mwork = np.zeros((ny, ny))
            kernel.linear_part(p, cfg, 0, fb, filters, nf, jac)
            total = 0.0
            for k in range(n):
                invert(jac, dt * (1.0 + 1e-12 * (k & 7)), mwork, minv)
                total += minv[0, 0]
            return total
        return inversions

    base = load_preset()
    opts = make_options()
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    row = parameter_table({}, base)[0]
    print(f"1 thread, {a.steps} calls, best of {a.reps}, dt_s = {opts.dt_s}")
    for size, nf, fb in ((kernel.SIZE_A, 0, -1), (kernel.SIZE_B, 1, kernel.N_BASE + fb_rel)):
        p = row.copy()
        if nf == 0:
            p[PARAMETER_NAMES.index("K_s")] = 0.0
        for fn, what in ((slipping_steps, "ROS34PW2 step"),
                         (inversions_with(kernel.invert_stage_matrix), "inversion, called"),
                         (inversions_with(kernel.invert_stage_matrix_inline), "inversion, inlined")):
            fn(p, cfg, codes, nf, fb, opts.dt_s, 10, size)
            best = float("inf")
            for _ in range(a.reps):
                t0 = time.perf_counter()
                fn(p, cfg, codes, nf, fb, opts.dt_s, a.steps, size)
                best = min(best, (time.perf_counter() - t0) / a.steps)
            print(f"state size {len(size)}: {what:24s} {best * 1e9:6.0f} ns")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
