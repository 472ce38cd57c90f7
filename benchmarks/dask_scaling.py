"""Campaign throughput through DaskRunner with 1 and with 2 local worker processes.

    python benchmarks/dask_scaling.py [--samples 1200] [--chunk 40] [--repeat 3]

Each worker process has one thread and NUMBA_NUM_THREADS=1, so the cluster's size is
its core count. The figure is samples per second of the chunk phase (first chunk
submitted to last chunk written, from run_campaign's progress callback); the merge and
statistics at the end run in the client whatever the cluster and are shown apart. The
kernels are loaded on the workers before timing (DaskRunner.warmup). Both clusters
are up at once and the runs alternate between them; the best of ``--repeat`` runs
each counts, as the least disturbed by other load on the machine; the
2-worker run must give the same runs.parquet bytes as the 1-worker run.

On a shared machine the other load caps any speed-up, so the same chunks are also run,
in the same alternation, over 1 and 2 plain worker processes (a ProcessPoolExecutor:
no Dask, no files): their ratio is what the machine allows at that moment, and the
Dask ratio is reported as a fraction of it too.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gimbal_mc.jobs.dask_runner import DaskRunner  # noqa: E402
from gimbal_mc.jobs.run import run_campaign  # noqa: E402
from gimbal_mc.jobs.spec import CampaignSpec  # noqa: E402


def campaign(n_samples: int) -> CampaignSpec:
    return CampaignSpec.from_mapping({
        "name": "dask-scaling", "seed": 7, "n_samples": n_samples, "gains": [0.0, 50.0],
        "dispersions": {"K_V": {"kind": "uniform", "pct": 20}, "T_C": {"kind": "uniform", "pct": 20},
                        "T_S": {"kind": "uniform", "pct": 20}, "J_A": {"kind": "uniform", "pct": 10}},
    })


def _numba_threads() -> int:
    import numba

    return numba.config.NUMBA_NUM_THREADS


def one_run(runner: DaskRunner, spec: CampaignSpec, chunk: int, out: Path) -> dict:
    """One campaign; also how busy the workers were (task compute time over workers x
    wall time: near 1 means the runner kept every worker fed, so a ratio below the
    worker count comes from the tasks themselves getting less CPU) and the mean chunk time."""
    import distributed

    marks = []
    n_workers = len(runner.client.nthreads())
    t0, cpu0 = time.perf_counter(), time.process_time()
    with distributed.get_task_stream(runner.client) as stream:
        result = run_campaign(spec, out, chunk=chunk, runner=runner,
                              progress=lambda done, total, s: marks.append((s, time.process_time())))
    total_s = time.perf_counter() - t0
    # this process during the chunks: the caller writing part files, the local scheduler
    chunks_s = marks[-1][0]
    client_cpu = (marks[-1][1] - cpu0) / chunks_s
    compute = [ss["stop"] - ss["start"] for t in stream.data if str(t["key"]).startswith("simulate_chunk")
               for ss in t["startstops"] if ss["action"] == "compute"]
    return {"chunks_s": chunks_s, "total_s": total_s, "samples": result.n_samples,
            "rate": result.n_samples / chunks_s, "out": out,
            "busy": sum(compute) / (n_workers * chunks_s), "task_s": sum(compute) / max(len(compute), 1),
            "client_cpu": client_cpu}


def _pool_init() -> None:
    from gimbal_mc import engine

    engine.warmup()


def _pool_chunk(job: tuple[CampaignSpec, int, int]):
    from gimbal_mc.jobs.run import simulate_chunk

    return simulate_chunk(*job)


def pool_run(pool, spec: CampaignSpec, chunk: int) -> float:
    """The machine's ceiling: the same chunks over plain worker processes (no Dask, no
    part files), samples per second."""
    from gimbal_mc.jobs.run import plan_segments

    jobs = [(spec, a, b) for a, b in plan_segments(spec, chunk)]
    t0 = time.perf_counter()
    for _ in pool.map(_pool_chunk, jobs):
        pass
    return spec.max_size() / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1200)
    ap.add_argument("--chunk", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    spec = campaign(args.samples)
    print(f"campaign: {args.samples} samples x {len(spec.gains)} gains, chunk {args.chunk}, "
          f"best of {args.repeat}; cpu count {os.cpu_count()}; load average at start "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    import distributed

    # worker processes inherit the environment at spawn; Numba reads it at import there
    os.environ["NUMBA_NUM_THREADS"] = "1"
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    clusters, runners, pools = [], {}, {}
    with tempfile.TemporaryDirectory(prefix="dask-scaling-") as tmp:
        try:
            for n in (1, 2):
                pools[n] = ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=_pool_init)
                list(pools[n].map(_pool_chunk, [(spec, 0, 1)] * n))
            for n in (1, 2):
                cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                                   dashboard_address=":0", silence_logs=logging.ERROR)
                clusters.append((distributed.Client(cluster), cluster))
                runners[n] = DaskRunner(clusters[-1][0], numba_threads=1)
                runners[n].warmup()
                threads = clusters[-1][0].run(_numba_threads)
                print(f"{n} worker(s): Numba threads per worker {sorted(threads.values())}")
            # alternate 1, 2, 1, 2, ...: a change in the machine's other load hits both alike
            results: dict[int, dict] = {}
            ceiling: dict[int, float] = {}
            for i in range(args.repeat):
                for n in (1, 2):
                    rate = pool_run(pools[n], spec, args.chunk)
                    ceiling[n] = max(ceiling.get(n, 0.0), rate)
                    print(f"  run {i + 1}, {n} plain process(es): {rate:6.1f} samples/s")
                    r = one_run(runners[n], spec, args.chunk, Path(tmp) / f"w{n}-{i}")
                    print(f"  run {i + 1}, {n} worker(s): {r['rate']:6.1f} samples/s, workers busy "
                          f"{100 * r['busy']:3.0f} %, mean chunk {1000 * r['task_s']:.0f} ms, "
                          f"client and scheduler CPU {100 * r['client_cpu']:.0f} % of a core")
                    if n not in results or r["rate"] > results[n]["rate"]:
                        results[n] = r
        finally:
            for client, cluster in clusters:
                client.close()
                cluster.close()
            for pool in pools.values():
                pool.shutdown()
        for n in (1, 2):
            r = results[n]
            print(f"{n} worker process{'es' if n > 1 else '  '} (1 thread each): {r['rate']:8.1f} samples/s "
                  f"(chunks {r['chunks_s']:.2f} s, workers busy {100 * r['busy']:.0f} %, mean chunk "
                  f"{1000 * r['task_s']:.0f} ms; end to end with statistics and report {r['total_s']:.2f} s)")
        same = (results[1]["out"] / "runs.parquet").read_bytes() == (results[2]["out"] / "runs.parquet").read_bytes()
        ratio = results[2]["rate"] / results[1]["rate"]
        print(f"ratio 2 workers / 1 worker: {ratio:.2f}x (target >= 1.7x); runs.parquet identical: {same}")
        machine = ceiling[2] / ceiling[1]
        print(f"the machine's ceiling now, 2 / 1 plain processes on the same chunks: {machine:.2f}x "
              f"({ceiling[1]:.1f} -> {ceiling[2]:.1f} samples/s); Dask reaches {100 * ratio / machine:.0f} % of it")
        print(f"load average at end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
