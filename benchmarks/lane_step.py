"""What stepping samples in SIMD lanes would gain per slipping step (issue 13 item 4).

    python benchmarks/lane_step.py [--steps 50000] [--reps 5]

The engine steps one sample at a time: each slipping step is ``integrate.ros_step`` at a
state size compiled as a constant (SPECIALISED_SIZES). Item 4 asks whether stepping several
samples together, in the vector units, would be faster. This times, on 1 thread, best of
``--reps``, wall time per sample and step:

- the engine's ``ros_step`` on L samples, one after the other (as run_batch does);
- the same ROS34PW2 step over L samples at once in structure-of-arrays form (state, stage
  matrices and parameters laid out [component, lane], the lane loop innermost once the
  short loops over the state are unrolled, so LLVM vectorises it), for L = 4 and 8.

Both run a chain of dependent steps (y <- (y + y_new)/2, bounded), as a run does. The
lane step is written out here for the two cases it needs, K_s = 0 (state size 5) and the
preset's K_s with its fed-back d/dK_V filter (state size 9), no limits, slipping forward: a second coding of engine.model's right-hand side, kept in this benchmark
only, and checked to give the engine's results bit for bit on every lane. The samples are
the preset's, with K_V, T_C, T_DL, T_S and sigma drawn within +-25 %.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args(argv)

    from gimbal_mc.engine import integrate as kernel
    from gimbal_mc.engine import _layout as lay
    from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
    from gimbal_mc.engine.params import PARAMETER_NAMES, load_preset, make_options, parameter_table

    @numba.njit
    def one_at_a_time(P, cfg, filters, nf, fb, dt, n, size, Y0, M):
        ny = len(size)  # a compile-time constant, as in run_batch
        out = np.empty((P.shape[0], ny))
        for lane in range(P.shape[0]):
            p = P[lane]
            y = Y0[lane].copy()
            y_new = np.zeros(ny)
            work = np.zeros((4, ny))
            ys = np.zeros(ny)
            f = np.zeros(ny)
            minvs = np.empty((kernel.N_STAGE_SLOTS, ny, ny))
            minvs[kernel.MODE_SLIP] = M[lane]
            for _ in range(n):
                kernel.ros_step(y, dt, minvs, kernel.MODE_SLIP, p, 1.0, cfg, fb, filters, nf, work, ys, f, y_new)
                for j in range(ny):
                    y[j] = y_new[j] * 0.5 + 0.5 * y[j]
            out[lane] = y
        return out

    @numba.njit(inline="always")
    def lane_rhs(y, P, s, r, out, nl, fb):
        """engine.model.closed_loop_rhs without limits, slipping, per lane: K_s = 0 (fb < 0)
        or with the fed-back d/dK_V filter in y[N_BASE:N_BASE + 4] (fb its beta_dot row)."""
        for q in range(nl):
            w = y[lay.BETA_DOT, q]
            v = P[lay.KP, q] * (r - y[lay.BETA, q]) + P[lay.KI, q] * y[lay.Z, q]
            v -= P[lay.KD, q] * w
            if fb >= 0:
                v -= P[lay.K_S, q] * y[fb, q]
            out[lay.I_M, q] = (v - P[lay.K_BEMF, q] * w - P[lay.R_M, q] * y[lay.I_M, q]) * P[lay.INV_L_M, q]
            out[lay.BETA, q] = w
            out[lay.BETA_DOT, q] = ((P[lay.K_T, q] * y[lay.I_M, q] - P[lay.K_V, q] * w - P[lay.T_C, q] * s[q]
                                     - y[lay.T_D, q]) * P[lay.INV_J_A, q])
            d = 1.0 - y[lay.T_D, q] * s[q] * P[lay.INV_T_DL, q]
            out[lay.T_D, q] = P[lay.SIGMA, q] * (d * abs(d)) * w
            out[lay.Z, q] = r - y[lay.BETA, q]
            if fb >= 0:  # engine.sensitivity.filter_rhs for K_V, the Dahl exponent 2
                k = lay.N_BASE
                tau1 = P[lay.SIGMA, q] * (d * abs(d))
                tau2 = -P[lay.SIGMA, q] * (2.0 * abs(d)) * s[q] * w * P[lay.INV_T_DL, q]
                pi, pw, pt = y[k, q], y[k + 2, q], y[k + 3, q]
                out[k, q] = -(P[lay.K_BEMF, q] * pw + P[lay.R_M, q] * pi) * P[lay.INV_L_M, q]
                out[k + 1, q] = pw
                dw = (P[lay.K_T, q] * pi - P[lay.K_V, q] * pw - pt) * P[lay.INV_J_A, q]
                dw -= w * P[lay.INV_J_A, q]
                out[k + 2, q] = dw
                out[k + 3, q] = tau1 * pw + tau2 * pt

    @numba.njit(inline="always")
    def lane_stage(M, inv_h, work, k, f, c1, c2, c3, n, nl):
        for j in range(n):
            for q in range(nl):
                f[j, q] += (c1 * work[0, j, q] + c2 * work[1, j, q] + c3 * work[2, j, q]) * inv_h
        for i in range(n):
            for q in range(nl):
                acc = 0.0
                for j in range(n):
                    acc += M[j, i, q] * f[j, q]
                work[k, i, q] = acc

    @numba.njit
    def in_lanes(P, s, r, dt, n, Y0, M, size, lane_count, fb):
        ny = len(size)
        nl = len(lane_count)  # a compile-time constant too: LLVM vectorises a loop of 4 only then
        y = Y0.copy()
        work = np.zeros((4, ny, nl))
        ys = np.zeros((ny, nl))
        f = np.zeros((ny, nl))
        inv_h = 1.0 / dt
        for _ in range(n):
            work[:3] = 0.0
            lane_rhs(y, P, s, r, f, nl, fb)
            lane_stage(M, inv_h, work, 0, f, 0.0, 0.0, 0.0, ny, nl)
            for j in range(ny):
                for q in range(nl):
                    ys[j, q] = y[j, q] + kernel.ROS_A21 * work[0, j, q]
            lane_rhs(ys, P, s, r, f, nl, fb)
            lane_stage(M, inv_h, work, 1, f, kernel.ROS_C21, 0.0, 0.0, ny, nl)
            for j in range(ny):
                for q in range(nl):
                    ys[j, q] = y[j, q] + kernel.ROS_A31 * work[0, j, q] + kernel.ROS_A32 * work[1, j, q]
            lane_rhs(ys, P, s, r, f, nl, fb)
            lane_stage(M, inv_h, work, 2, f, kernel.ROS_C31, kernel.ROS_C32, 0.0, ny, nl)
            for j in range(ny):
                for q in range(nl):
                    ys[j, q] = (y[j, q] + kernel.ROS_A41 * work[0, j, q] + kernel.ROS_A42 * work[1, j, q]
                                + kernel.ROS_A43 * work[2, j, q])
            lane_rhs(ys, P, s, r, f, nl, fb)
            lane_stage(M, inv_h, work, 3, f, kernel.ROS_C41, kernel.ROS_C42, kernel.ROS_C43, ny, nl)
            for j in range(ny):
                for q in range(nl):
                    y[j, q] = (ys[j, q] + work[3, j, q]) * 0.5 + 0.5 * y[j, q]
        return y.T.copy()

    opts = make_options()
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    rng = np.random.default_rng(0)
    row = parameter_table({}, load_preset())[0]

    def best_of(steps, lanes):
        """Best wall time per sample-step of steps(n), a run of n steps on each of the lanes."""
        steps(10)
        best = float("inf")
        for _ in range(a.reps):
            t0 = time.perf_counter()
            steps(a.steps)
            best = min(best, (time.perf_counter() - t0) / (a.steps * lanes))
        return best

    print(f"1 thread, {a.steps} dependent steps per sample, best of {a.reps}; slipping, dt_s = {opts.dt_s}")
    for size, nf, fb in ((kernel.SIZE_A, 0, -1), (kernel.SIZE_B, 1, lay.N_BASE + fb_rel)):
        ny = len(size)
        for lanes in (4, 8):
            rows = np.repeat(row[None, :], lanes, axis=0)
            for name in ("K_V", "T_C", "T_DL", "T_S", "sigma"):
                rows[:, PARAMETER_NAMES.index(name)] *= rng.uniform(0.75, 1.25, lanes)
            if nf == 0:
                rows[:, PARAMETER_NAMES.index("K_s")] = 0.0
            P = np.array([extend_parameters(r, cfg) for r in rows])
            M = np.empty((lanes, ny, ny))
            for q in range(lanes):
                jac = np.zeros((ny, ny))
                kernel.linear_part(P[q], cfg, kernel.MODE_SLIP, fb, codes, nf, jac)
                kernel.invert_stage_matrix(jac, opts.dt_s, np.zeros((ny, ny)), M[q])
            Y0 = np.zeros((lanes, ny))
            Y0[:, lay.BETA_DOT] = rng.uniform(0.2, 0.4, lanes)
            Y0[:, lay.I_M] = 1.0
            P_soa, Y_soa = np.ascontiguousarray(P.T), np.ascontiguousarray(Y0.T)
            M_soa, s = np.ascontiguousarray(np.moveaxis(M, 0, -1)), np.ones(lanes)

            def scalar(n):
                return one_at_a_time(P, cfg, codes, nf, fb, opts.dt_s, n, size, Y0, M)

            def vector(n):
                return in_lanes(P_soa, s, cfg[lay.CFG_STEP], opts.dt_s, n, Y_soa, M_soa, size, (0,) * lanes, fb)

            same = np.array_equal(scalar(1000), vector(1000))
            t_one = best_of(scalar, lanes)
            t_lanes = best_of(vector, lanes)
            print(f"state size {ny} ({'K_s = 0' if nf == 0 else 'the preset K_s'}), {lanes} samples: one at a time "
                  f"{t_one * 1e9:6.1f} ns, in {lanes} lanes {t_lanes * 1e9:6.1f} ns per sample-step "
                  f"({t_one / t_lanes:.2f}x); results bit for bit equal: {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
