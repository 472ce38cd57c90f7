"""Does a stuck interval hide a breakaway inside a grid step? The stuck steps test the
holding margin at their ends and, since integrate.stuck_graze_step, on the torque's Hermite
interpolant inside; a point over the limit inside a stuck interval is one that test missed.

    python benchmarks/stuck_graze_scan.py [--samples 300]

Runs the first ``--samples`` of the ``gimbal-mc bench`` samples at K_s = 0 and at the preset's
K_s with dense output every 1 ms (a recording takes no leaps, so every point is the exact
stuck flow), and prints, per gain, how many runs have a point strictly inside a stuck interval
where |K_T I_M - T_D| exceeds the holding limit max(T_S, T_C), and the closest approaches.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=300)
    a = ap.parse_args(argv)

    from gimbal_mc import engine
    from gimbal_mc.service.cli import bench_samples

    df = bench_samples(10_000, 0)
    for g in (0.0, engine.load_preset().K_s):
        worst = np.full(a.samples, -np.inf)
        for i in range(a.samples):
            p = engine.load_preset().replace(**df.iloc[i].to_dict(), K_s=g)
            tr = engine.trajectory(p, dt_out_s=0.001)
            stuck = tr.beta_dot_rad_s.to_numpy() == 0.0
            hold = np.abs(p.K_T * tr.I_M_A.to_numpy() - tr.T_D_inlbf.to_numpy())
            inner = stuck[1:-1] & stuck[2:] & stuck[:-2]  # stuck on both sides: not a breakaway's point
            excess = hold[1:-1][inner] - max(p.T_S, p.T_C)
            if excess.size:
                worst[i] = excess.max()
        print(f"K_s = {g:.6g}: {a.samples} runs; points inside a stuck interval over the holding limit in "
              f"{int(np.sum(worst > 0))} runs; closest approaches (in-lbf over the limit) "
              f"{', '.join(f'{v:.3g}' for v in np.sort(worst)[-3:])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
