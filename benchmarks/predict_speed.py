"""Predicted against simulated step metrics: samples per second, in one process.

    python benchmarks/predict_speed.py [--samples 1000000] [--sim-samples 2000] [--gain 0]
                                       [--pct 25] [--dt-out 1.0] [--threads N] [--json]

The baseline is engine.simulate on ``--sim-samples`` of the same dispersed samples
(uniform +-pct% on K_V, T_C, T_DL) at the same gain, timed in this process; its
per-sample time is extrapolated to ``--samples`` (the batch kernel is a parallel loop
over independent samples, so its time is linear in the count). The prediction is
timed on all ``--samples``, first and second order, with and without the one jet run
that builds the basis. Everything is compiled (or loaded from the cache) first.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import pandas as pd


def dispersed(n: int, pct: float, seed: int) -> pd.DataFrame:
    from gimbal_mc import engine

    base = engine.load_preset()
    rng = np.random.default_rng(seed)
    return pd.DataFrame({a: getattr(base, a) * (1 + pct / 100 * rng.uniform(-1, 1, n)) for a in ("K_V", "T_C", "T_DL")})


def run(samples: int, sim_samples: int, gain: float, pct: float, dt_out_s: float | None, threads: int | None,
        seed: int = 0) -> dict:
    import numba

    from gimbal_mc import engine
    from gimbal_mc.engine._jit import set_threads
    from gimbal_mc.engine.predict import prediction_basis

    set_threads(threads)
    df = dispersed(max(samples, sim_samples), pct, seed)
    base = engine.load_preset()
    nominal = np.array([getattr(base, a) for a in df.columns])
    deltas = {a: df[a].to_numpy() - nominal[i] for i, a in enumerate(df.columns)}
    # warm-up: compile or load every kernel
    engine.simulate(df.iloc[:2], gain=gain)
    warm = prediction_basis(gain=gain, dt_out_s=dt_out_s)
    engine.predict({a: v[:2] for a, v in deltas.items()}, basis=warm)

    t0, c0 = time.perf_counter(), time.process_time()
    sim = engine.simulate(df.iloc[:sim_samples], gain=gain)
    sim_s, sim_cpu = time.perf_counter() - t0, time.process_time() - c0

    t0 = time.perf_counter()
    basis = prediction_basis(gain=gain, dt_out_s=dt_out_s)
    basis_s = time.perf_counter() - t0
    pred_s, pred_cpu, pred = {}, {}, {}
    for order in (1, 2):
        t0, c0 = time.perf_counter(), time.process_time()
        pred[order] = engine.predict(deltas, basis=basis, order=order)
        pred_s[order], pred_cpu[order] = time.perf_counter() - t0, time.process_time() - c0

    sim_per_sample = sim_s / sim_samples
    sim_extrapolated = sim_per_sample * samples
    out = {
        "samples": samples, "sim_samples": sim_samples, "gain": gain, "dispersion_pct": pct,
        "scan_grid_s": float(basis.t_s[1] - basis.t_s[0]), "threads": numba.get_num_threads(),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                    "python": platform.python_version(), "numba": numba.__version__},
        "simulate_seconds": sim_s, "simulate_cpu_seconds": sim_cpu, "simulate_samples_per_s": sim_samples / sim_s,
        "simulate_seconds_extrapolated": sim_extrapolated,
        "basis_seconds": basis_s,
    }
    for order in (1, 2):
        total = pred_s[order] + basis_s
        out[f"predict{order}_seconds"] = pred_s[order]
        out[f"predict{order}_cpu_seconds"] = pred_cpu[order]
        out[f"predict{order}_cpu_speedup"] = sim_cpu / sim_samples * samples / pred_cpu[order]
        out[f"predict{order}_samples_per_s"] = samples / pred_s[order]
        out[f"predict{order}_speedup"] = sim_extrapolated / pred_s[order]
        out[f"predict{order}_speedup_with_basis"] = sim_extrapolated / total
        # the same samples, simulated and predicted: a check that the timed work is the real one
        head = pred[order].iloc[:sim_samples]
        out[f"predict{order}_overshoot_max_abs_error_pct"] = float(
            np.nanmax(np.abs(head["overshoot_pct"].to_numpy() - sim["overshoot_pct"].to_numpy())))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--sim-samples", type=int, default=2000)
    ap.add_argument("--gain", type=float, default=0.0)
    ap.add_argument("--pct", type=float, default=25.0)
    ap.add_argument("--dt-out", type=float, default=None, help="scan grid, s (default: engine.predict.GRID_STEPS)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.samples < 1 or args.sim_samples < 1:
        print("predict_speed: error: samples: must be >= 1", file=sys.stderr)
        return 2
    if not 0 < args.pct < 100:
        print("predict_speed: error: pct: allowed 0 < pct < 100", file=sys.stderr)
        return 2
    r = run(args.samples, args.sim_samples, args.gain, args.pct, args.dt_out, args.threads)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"machine: {r['machine']['platform']}, {r['machine']['cpu_count']} CPUs, {r['threads']} threads, "
          f"numba {r['machine']['numba']}")
    print(f"simulate: {r['sim_samples']} samples in {r['simulate_seconds']:.2f} s = "
          f"{r['simulate_samples_per_s']:.0f} samples/s ({r['simulate_cpu_seconds']:.2f} CPU s) -> "
          f"{r['samples']:,} samples in {r['simulate_seconds_extrapolated']:.0f} s (extrapolated)")
    print(f"basis (one jet run, order 2): {r['basis_seconds'] * 1e3:.0f} ms; scan grid {r['scan_grid_s']:g} s")
    for order in (1, 2):
        print(f"predict order {order}: {r['samples']:,} samples in {r[f'predict{order}_seconds']:.2f} s "
              f"({r[f'predict{order}_cpu_seconds']:.2f} CPU s, {r[f'predict{order}_cpu_speedup']:.0f}x in CPU time) = "
              f"{r[f'predict{order}_samples_per_s']:,.0f} samples/s; "
              f"{r[f'predict{order}_speedup']:.0f}x simulating ({r[f'predict{order}_speedup_with_basis']:.0f}x "
              f"with the basis); overshoot max error on the simulated ones "
              f"{r[f'predict{order}_overshoot_max_abs_error_pct']:.2e} pct points")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
