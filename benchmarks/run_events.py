"""One bench run's event instants at the defaults, at tight settings and on the reference.

    python benchmarks/run_events.py SAMPLE [--gain K_S] [--seed 0] [--peak T0 T1]

SAMPLE indexes the ``gimbal-mc bench`` samples (10,000, ``--seed``); ``--gain`` defaults to
the preset's K_s. Prints the reference's (Radau, rtol 1e-10) events, then the instants where
the fast engine's rate becomes or stops being 0.0 (sticks and breakaways) on 0.5 ms dense
output, at the defaults and at rtol 1e-8, atol 1e-10, dt_s 0.01, each with beta and T_D just
after it, and with ``--peak`` the largest |beta_dot| in [T0, T1] over the velocity band, at
the defaults and at rtol 1e-6, 1e-8 and 1e-10: where a stick sequence parts, and why.
"""

from __future__ import annotations

import argparse

import numpy as np

TIGHT = {"rtol": 1e-8, "atol": 1e-10, "dt_s": 0.01}
PEAK_SETTINGS = ({}, {"rtol": 1e-6}, TIGHT, {"rtol": 1e-10, "atol": 1e-12, "dt_s": 0.005})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sample", type=int)
    ap.add_argument("--gain", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--peak", type=float, nargs=2, default=None, metavar=("T0", "T1"))
    a = ap.parse_args(argv)

    from gimbal_mc import engine
    from gimbal_mc.engine.reference import reference_run
    from gimbal_mc.service.cli import bench_samples

    base = engine.load_preset()
    p = base.replace(**bench_samples(10_000, a.seed).iloc[a.sample].to_dict(),
                     K_s=base.K_s if a.gain is None else a.gain)
    ref = reference_run(p, engine.make_options())
    print("reference: " + ", ".join(f"{kind} {t:.4f}" for t, kind in ref.events))
    for label, settings in (("defaults", {}), ("tight", TIGHT)):
        tr = engine.trajectory(p, dt_out_s=0.0005, **settings)
        t, w = tr.t_s.to_numpy(), tr.beta_dot_rad_s.to_numpy()
        stuck = w == 0.0
        k = np.flatnonzero(stuck[1:] != stuck[:-1]) + 1
        print(f"{label}: " + ", ".join(
            f"{'stick' if stuck[j] else 'breakaway'} {t[j]:.4f} (beta {tr.beta_rad.iloc[j]:.9f}, T_D "
            f"{tr.T_D_inlbf.iloc[j]:.6f})" for j in k))
    if a.peak is not None:
        band = engine.make_options().stick_band_rad_s
        for settings in PEAK_SETTINGS:
            tr = engine.trajectory(p, dt_out_s=0.0005, **settings)
            m = ((tr.t_s >= a.peak[0]) & (tr.t_s <= a.peak[1])).to_numpy()
            w = np.abs(tr.beta_dot_rad_s.to_numpy()[m])
            print(f"peak |beta_dot| / band - 1 in [{a.peak[0]:g}, {a.peak[1]:g}] s at {settings or 'the defaults'}: "
                  f"{w.max() / band - 1:.3e} at {tr.t_s.to_numpy()[m][w.argmax()]:.4f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
