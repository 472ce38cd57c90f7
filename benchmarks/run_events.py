"""One run's event instants at the defaults, at tight settings and on the reference.

    python benchmarks/run_events.py SAMPLE [--gain K_S] [--seed 0] [--spec SPEC] [--peak T0 T1]
                                    [--hold T0 T1] [--at T]

SAMPLE indexes the ``gimbal-mc bench`` samples (10,000, ``--seed``), or with ``--spec`` that
campaign's drawn samples (its preset; ``--gain`` then defaults to its first nonzero gain);
``--gain`` defaults to the preset's K_s. Prints the reference's (Radau, rtol 1e-10) events
and metrics, then the instants where the fast engine's rate becomes or stops being 0.0
(sticks and breakaways) on 0.5 ms dense output, at the defaults and at rtol 1e-8, atol 1e-10,
dt_s 0.01, each with beta and T_D just after it. At the defaults and at rtol 1e-6, 1e-8 and
1e-10, on the same output: with ``--peak`` the largest |beta_dot| in [T0, T1] over the
velocity band (where a stick sequence parts, and why); with ``--hold`` the largest holding
torque |K_T I_M - T_D| against the holding limit max(T_S, T_C) at points strictly inside a
stuck interval in [T0, T1] (a breakaway's knife edge); with ``--at`` beta at T and its
distance inside the 2 % settling band's edge (a settling time's knife edge).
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
    ap.add_argument("--spec", default=None)
    ap.add_argument("--peak", type=float, nargs=2, default=None, metavar=("T0", "T1"))
    ap.add_argument("--hold", type=float, nargs=2, default=None, metavar=("T0", "T1"))
    ap.add_argument("--at", type=float, default=None, metavar="T")
    a = ap.parse_args(argv)

    from gimbal_mc import engine
    from gimbal_mc.engine.params import FRICTION_NAMES
    from gimbal_mc.engine.reference import reference_run

    if a.spec is None:
        from gimbal_mc.service.cli import bench_samples

        base = engine.load_preset()
        drawn = bench_samples(10_000, a.seed).iloc[a.sample]
        gain = base.K_s if a.gain is None else a.gain
    else:
        from gimbal_mc.jobs.sampling import draw
        from gimbal_mc.jobs.spec import load_spec

        spec = load_spec(a.spec)
        base = engine.load_preset(spec.preset)
        drawn = draw(spec, a.sample, a.sample + 1).iloc[0]
        gain = next(g for g in spec.gains if g != 0.0) if a.gain is None else a.gain
    p = base.replace(**{k: float(drawn[k]) for k in FRICTION_NAMES}, K_s=gain)
    ref = reference_run(p, engine.make_options())
    print("reference: " + ", ".join(f"{kind} {t:.4f}" for t, kind in ref.events))
    print(f"reference: 2 % settling {ref.metrics['settling_time_2pct_s']:.4f} s, "
          f"{ref.metrics['stick_count']:.0f} sticks")
    for label, settings in (("defaults", {}), ("tight", TIGHT)):
        tr = engine.trajectory(p, dt_out_s=0.0005, **settings)
        t, w = tr.t_s.to_numpy(), tr.beta_dot_rad_s.to_numpy()
        stuck = w == 0.0
        k = np.flatnonzero(stuck[1:] != stuck[:-1]) + 1
        print(f"{label}: " + ", ".join(
            f"{'stick' if stuck[j] else 'breakaway'} {t[j]:.4f} (beta {tr.beta_rad.iloc[j]:.9f}, T_D "
            f"{tr.T_D_inlbf.iloc[j]:.6f})" for j in k))
    if a.peak is None and a.hold is None and a.at is None:
        return 0
    opts = engine.make_options()
    for settings in PEAK_SETTINGS:
        tr = engine.trajectory(p, dt_out_s=0.0005, **settings)
        t = tr.t_s.to_numpy()
        where = settings or "the defaults"
        if a.peak is not None:
            m = (t >= a.peak[0]) & (t <= a.peak[1])
            w = np.abs(tr.beta_dot_rad_s.to_numpy()[m])
            print(f"peak |beta_dot| / band - 1 in [{a.peak[0]:g}, {a.peak[1]:g}] s at {where}: "
                  f"{w.max() / opts.stick_band_rad_s - 1:.3e} at {t[m][w.argmax()]:.4f} s")
        if a.hold is not None:
            stuck = tr.beta_dot_rad_s.to_numpy() == 0.0
            inner = np.zeros_like(stuck)
            inner[1:-1] = stuck[1:-1] & stuck[2:] & stuck[:-2]  # stuck on both sides: not a breakaway's point
            m = inner & (t >= a.hold[0]) & (t <= a.hold[1])
            excess = np.abs(p.K_T * tr.I_M_A.to_numpy()[m] - tr.T_D_inlbf.to_numpy()[m]) - max(p.T_S, p.T_C)
            print(f"largest holding torque - limit inside a stuck interval in [{a.hold[0]:g}, {a.hold[1]:g}] s at "
                  f"{where}: {excess.max():+.3e} in-lbf at {t[m][excess.argmax()]:.4f} s")
        if a.at is not None:
            beta = float(np.interp(a.at, t, tr.beta_rad.to_numpy()))
            inside = 0.02 * opts.step_rad - abs(beta - opts.step_rad)
            print(f"beta at {a.at:g} s at {where}: {beta:.10f} rad, {inside:+.3e} rad inside the 2 % band's edge")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
