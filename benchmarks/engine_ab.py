"""Two versions of the fast engine in one process: CPU per run of each, interleaved.

    python benchmarks/engine_ab.py BASE [NEW] [--samples 300] [--reps 20] [--seed 0]
    python benchmarks/engine_ab.py BASE [NEW] --jets [--reps 20]

BASE and NEW are git revisions of this repository (NEW defaults to the working tree, as
installed). Each revision's package is extracted with ``git archive`` into a temporary
folder under its own import name (``gimbal_mc`` renamed to ``gimbal_mc_<rev>``), so both
load side by side with their own Numba caches (the first run of a revision compiles it,
about 100 s). Both run the same ``gimbal-mc bench`` samples at K_s = 0 and at the preset's
K_s on one thread, in alternating order, ``--reps`` times; the figures are the median and
the best of the per-run CPU time (``time.process_time``) and the median of the per-repetition
ratio NEW/BASE. On a shared machine the load moves between repetitions; interleaving in one
process lets it reach both versions alike, which comparing two processes does not.

With ``--jets`` it times the sensitivity engine instead: one closed_loop_trajectory of the
default preset over its 150 s (dt_out_s 0.05), for K_V to first order and for K_V, T_C, T_DL
to second order, wall time per call (pandas included), interleaved the same way.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PARTS = ("engine", "jobs", "service", "examples")


def extract(rev: str, into: str) -> str:
    """The package of ``rev`` under the import name gimbal_mc_<rev>, in ``into``; returns the name."""
    name = "gimbal_mc_" + re.sub(r"\W", "_", rev)
    pkg = os.path.join(into, name)
    os.makedirs(pkg)
    archive = subprocess.run(["git", "-C", ROOT, "archive", rev, *PARTS], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", pkg], input=archive, check=True)
    pattern = re.compile(r"\bgimbal_mc\b(?=[.\s])")
    for folder, _, files in os.walk(pkg):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                with open(path) as fh:
                    text = fh.read()
                with open(path, "w") as fh:
                    fh.write(pattern.sub(name, text))
    return name


def load(*revs: str | None) -> list[str]:
    """The import names of the packages of ``revs`` (None: the installed working tree,
    ``gimbal_mc``), extracted once into the temporary folder's gimbal_mc_engine_ab/<sha12>
    and put on sys.path."""
    tmp = os.path.join(tempfile.gettempdir(), "gimbal_mc_engine_ab")
    os.makedirs(tmp, exist_ok=True)
    names = []
    for rev in revs:
        if rev is None:
            names.append("gimbal_mc")
            continue
        sha = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short=12", rev], check=True, capture_output=True,
                             text=True).stdout.strip()
        folder = os.path.join(tmp, sha)
        name = "gimbal_mc_" + sha
        if not os.path.isdir(os.path.join(folder, name)):
            os.makedirs(folder, exist_ok=True)
            extract(sha, folder)
        sys.path.insert(0, folder)
        names.append(name)
    return names


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base")
    ap.add_argument("new", nargs="?", default=None, help="a revision (default: the installed working tree)")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jets", action="store_true", help="time closed_loop_trajectory instead of simulate")
    ap.add_argument("--held", action="store_true",
                    help="T_S and T_C x 1e4: every run stuck for the whole horizon (benchmarks/stuck_cost.py)")
    a = ap.parse_args(argv)

    from gimbal_mc.service.cli import bench_samples

    names = load(a.base, a.new)
    engines = [importlib.import_module(f"{n}.engine") for n in names]
    for n in names:
        importlib.import_module(f"{n}.engine._jit").set_threads(1)
    if a.jets:
        return _jets(names, engines, a)
    gain = engines[0].load_preset().K_s
    df = bench_samples(a.samples, a.seed)
    if a.held:
        df["T_S"] *= 1e4
        df["T_C"] *= 1e4
    for e in engines:
        for g in (0.0, gain):
            e.simulate(df.iloc[:4], gain=g)  # compile (or load the cache) before timing
    cpu = {(i, g): [] for i in range(2) for g in (0.0, gain)}
    for rep in range(a.reps):
        for i in ((0, 1) if rep % 2 == 0 else (1, 0)):
            for g in (0.0, gain):
                t0 = time.process_time()
                engines[i].simulate(df, gain=g)
                cpu[(i, g)].append((time.process_time() - t0) / len(df) * 1e6)
    labels = [a.base, a.new or "working tree"]
    print(f"{a.samples} samples (seed {a.seed}{', held stuck' if a.held else ''}), 1 thread, {a.reps} interleaved repetitions; CPU per run, us")
    for g in (0.0, gain):
        base = np.array(cpu[(0, g)])
        new = np.array(cpu[(1, g)])
        ratio = new / base
        print(f"  K_s = {g:.6g}: {labels[0]} median {np.median(base):.1f} (best {base.min():.1f}); "
              f"{labels[1]} median {np.median(new):.1f} (best {new.min():.1f}); "
              f"ratio median {np.median(ratio):.3f} [{ratio.min():.3f}, {ratio.max():.3f}]")
    pb = np.array(cpu[(0, 0.0)]) + np.array(cpu[(0, gain)])
    pn = np.array(cpu[(1, 0.0)]) + np.array(cpu[(1, gain)])
    print(f"  paired run: {labels[0]} median {np.median(pb):.1f}, {labels[1]} median {np.median(pn):.1f}; "
          f"ratio median {np.median(pn / pb):.3f}")
    return 0


def _jets(names, engines, a) -> int:
    mods = [importlib.import_module(f"{n}.engine.closed_loop") for n in names]
    cases = [(("K_V",), 1), (("K_V", "T_C", "T_DL"), 2)]
    args = [(e.load_preset(), e.make_options()) for e in engines]
    for mod, (p, o) in zip(mods, args):
        for params, order in cases:
            mod.closed_loop_trajectory(p, o, dt_out_s=0.05, params=params, order=order)  # compile or load
    wall = {(i, c): [] for i in range(2) for c in range(len(cases))}
    for rep in range(a.reps):
        for i in ((0, 1) if rep % 2 == 0 else (1, 0)):
            p, o = args[i]
            for c, (params, order) in enumerate(cases):
                t0 = time.perf_counter()
                mods[i].closed_loop_trajectory(p, o, dt_out_s=0.05, params=params, order=order)
                wall[(i, c)].append((time.perf_counter() - t0) * 1e3)
    labels = [a.base, a.new or "working tree"]
    print(f"closed_loop_trajectory, default preset, 150 s, {a.reps} interleaved repetitions; wall per call, ms")
    for c, (params, order) in enumerate(cases):
        base, new = np.array(wall[(0, c)]), np.array(wall[(1, c)])
        print(f"  {'+'.join(params)}, order {order}: {labels[0]} median {np.median(base):.2f} (best {base.min():.2f}); "
              f"{labels[1]} median {np.median(new):.2f} (best {new.min():.2f}); ratio median {np.median(new / base):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
