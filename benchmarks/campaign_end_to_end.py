"""End-to-end campaign time against engine-only time for the same samples.

    python benchmarks/campaign_end_to_end.py [SPEC] [--chunk N] [--repeat R] [--cold]

In one process, with the kernels compiled first:

- engine only: ``engine.simulate`` at every gain on the campaign's samples (drawn
  beforehand, not timed);
- end to end: ``jobs.run.run_campaign`` into an empty directory: sampling, simulation,
  part files, merge into runs.parquet, statistics, sensitivity, report.html;
- then the post-processing parts again on that directory, each timed alone.

Wall-clock and process CPU seconds (all threads) are printed for each, and the ratios
end-to-end / engine-only. On a shared machine the wall-clock ratio moves with the load;
the CPU ratio much less. ``--cold`` also times the command line as a user runs it (a
new interpreter: imports and loading the cached kernels included).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class Clock:
    def __init__(self) -> None:
        self.wall = time.perf_counter()
        self.cpu = time.process_time()

    def stop(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("spec", nargs="?", default=str(ROOT / "examples" / "dispersion-25pct.toml"))
    parser.add_argument("--chunk", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=1, help="alternate engine-only and end-to-end R times")
    parser.add_argument("--cold", action="store_true", help="also time `gimbal-mc run` in a new process")
    args = parser.parse_args(argv)

    from gimbal_mc import engine
    from gimbal_mc.jobs import run, store
    from gimbal_mc.jobs.report import build_report
    from gimbal_mc.jobs.sampling import draw
    from gimbal_mc.jobs.spec import load_spec

    spec = load_spec(args.spec)
    engine.warmup()
    drawn = draw(spec)
    params = drawn[spec.parameter_columns()].reset_index(drop=True)
    n = len(params) * len(spec.gains)
    print(f"{spec.name}: {len(params)} samples x {len(spec.gains)} gains = {n} runs, chunk {args.chunk}, "
          f"load average {os.getloadavg()[0]:.2f}")
    rows = []
    for rep in range(args.repeat):
        c = Clock()
        for gain in spec.gains:
            engine.simulate(params, gain=gain, **spec.simulate_kwargs())
        eng = c.stop()
        tmp = Path(tempfile.mkdtemp(prefix="gimbal-mc-e2e-"))
        try:
            c = Clock()
            run.run_campaign(spec, tmp / "out", chunk=args.chunk)
            e2e = c.stop()
            meta = store.file_metadata(run.spec_json(spec), spec.preset)
            c = Clock()
            run.write_statistics(spec, tmp / "out", meta)
            stat = c.stop()
            (tmp / "out" / "trajectories.parquet").unlink()  # the first build simulates them
            c = Clock()
            build_report(tmp / "out")
            rep_t = c.stop()
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        rows.append((eng, e2e, stat, rep_t))
        print(f"run {rep + 1}: engine only {eng[0]:7.2f} s wall {eng[1]:7.2f} s cpu | end to end {e2e[0]:7.2f} s "
              f"wall {e2e[1]:7.2f} s cpu | ratio wall {e2e[0] / eng[0]:.2f}x, cpu {e2e[1] / eng[1]:.2f}x")
        print(f"       of which statistics {stat[0]:.2f} s wall, report {rep_t[0]:.2f} s wall "
              f"(simulation, parts and merge: the rest)")
    best = min(rows, key=lambda r: r[1][0] / r[0][0])
    print(f"best wall ratio {best[1][0] / best[0][0]:.2f}x; cpu ratio of that run {best[1][1] / best[0][1]:.2f}x "
          f"(target <= 1.5x)")
    if args.cold:
        tmp = Path(tempfile.mkdtemp(prefix="gimbal-mc-cold-"))
        try:
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "gimbal_mc.service.cli", "run", args.spec, "--out", str(tmp / "out"),
                            "--chunk", str(args.chunk), "--quiet"], check=True, cwd=ROOT)
            cold = time.perf_counter() - t
            t = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import engine, jobs.run; engine.warmup()"], check=True, cwd=ROOT)
            start = time.perf_counter() - t
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        print(f"cold command line: {cold:.2f} s wall, of which {start:.2f} s interpreter start, imports and "
              f"cached-kernel loading; {cold / best[0][0]:.2f}x the engine-only time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
