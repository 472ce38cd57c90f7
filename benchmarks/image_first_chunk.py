"""Time to first chunk of a Dask worker started from the image: the Numba kernels compiled
at build time are loaded, not compiled again.

    python benchmarks/image_first_chunk.py [--samples 200] [--bound-s 10] [--build] [--cold]

Needs root and buildah (docker/buildah/build.sh; the image is built when it is missing, or
with --build). A scheduler and a worker, each in its own container of the image, run
docker/compose.yaml's commands on loopback. The clock starts when the worker's container
process is launched and stops when the rows of the first chunk it was given are back in
this process: the worker's start (Python, dask), its registration with the scheduler and
the chunk itself (the task DaskRunner submits, jobs.dask_runner._simulate, sent without
DaskRunner's warm-up call, so the import and loading of the kernels count in the chunk).

It asserts that the total is under --bound-s, that the worker's Numba cache directory
holds the same files before and after (nothing was compiled, nothing was added to the
cache), and that the rows equal those of the same chunk computed in this process.
--cold runs a second worker with an empty cache directory, for what compilation costs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "docker"))

import buildah_image as bi  # noqa: E402
from test_compose import COMPOSE, _by_command, _command  # noqa: E402


def cache_files(root: Path, cache_dir: str) -> dict[str, tuple[int, int]]:
    """{relative path: (size, mtime_ns)} of every file under the container's cache directory."""
    base = root / cache_dir.lstrip("/")
    return {str(p.relative_to(base)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(base.rglob("*")) if p.is_file()}


def first_chunk(client, image: str, worker_argv: list[str], spec, samples: int, expected, logs: Path,
                env: dict[str, str] | None = None) -> dict:
    from gimbal_mc.jobs.dask_runner import _simulate

    cache_dir = next(e.split("=", 1)[1] for e in bi.config(image)["Env"] if e.startswith("NUMBA_CACHE_DIR="))
    if env and "NUMBA_CACHE_DIR" in env:
        cache_dir = env["NUMBA_CACHE_DIR"]
    with bi.Container(image, name="worker", logs=logs) as ctr:
        root = ctr.mount()
        before = cache_files(root, cache_dir) if (root / cache_dir.lstrip("/")).is_dir() else {}
        known = set(client.nthreads())
        t0 = time.perf_counter()
        proc = ctr.start(worker_argv, env=env)
        while not set(client.nthreads()) - known:
            assert proc.poll() is None, bi.logs([proc])
            assert time.perf_counter() - t0 < 600, bi.logs([proc])
            time.sleep(0.02)
        t_registered = time.perf_counter()
        worker, = set(client.nthreads()) - known
        rows = client.submit(_simulate, spec, 0, samples, None, workers=[worker], pure=False).result()
        t_done = time.perf_counter()
        after = cache_files(root, cache_dir) if (root / cache_dir.lstrip("/")).is_dir() else {}
        assert rows.equals(expected), "the worker's rows differ from this process's"
    return {"registered_s": t_registered - t0, "chunk_s": t_done - t_registered, "total_s": t_done - t0,
            "cache_unchanged": before == after, "cache_files": (len(before), len(after))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=200, help="samples in the chunk (each at both gains)")
    ap.add_argument("--bound-s", type=float, default=10.0, help="time to first chunk must be below this")
    ap.add_argument("--build", action="store_true", help="build the image even when it exists")
    ap.add_argument("--cold", action="store_true", help="also time a worker with an empty Numba cache")
    args = ap.parse_args()

    import tempfile
    import warnings

    import distributed
    import yaml

    from gimbal_mc.jobs.run import simulate_chunk
    from gimbal_mc.jobs.spec import CampaignSpec

    # this Python against the image's (3.11.x against 3.11.2): dask warns, nothing differs
    warnings.filterwarnings("ignore", category=distributed.versions.VersionMismatchWarning)
    reason = bi.unavailable()
    if reason:
        print(f"image_first_chunk: {reason}", file=sys.stderr)
        return 2
    if args.build or not bi.image_exists():
        print(f"image built in {bi.build():.1f} s")
    print(f"image {bi.TAG}: {bi.image_size_bytes() / 1e6:.0f} MB")

    spec = CampaignSpec.from_mapping({
        "name": "first-chunk", "seed": 3, "n_samples": args.samples, "t_end_s": 150.0,
        "dispersions": {p: {"kind": "uniform", "pct": 25} for p in ("K_V", "T_C", "T_DL", "T_S", "sigma")}})
    expected = simulate_chunk(spec, 0, args.samples)

    compose = yaml.safe_load(COMPOSE.read_text(encoding="utf-8"))
    port = bi.free_port()
    words = {"0.0.0.0": "127.0.0.1", "8786": str(port), "tcp://dask-scheduler:8786": f"tcp://127.0.0.1:{port}"}
    (_, scheduler), = _by_command(compose, "dask", "scheduler").items()
    worker = next(iter(_by_command(compose, "dask", "worker").values()))
    sched_argv = [words.get(w, w) for w in _command(scheduler)]
    worker_argv = [words.get(w, w) for w in _command(worker)]
    with tempfile.TemporaryDirectory() as tmp, bi.Container(bi.TAG, name="scheduler", logs=Path(tmp)) as sched:
        proc = sched.start(sched_argv)
        with distributed.Client(f"tcp://127.0.0.1:{port}", timeout=120, set_as_default=False) as client:
            print(f"worker command: {' '.join(worker_argv)}")
            print(f"chunk: {args.samples} samples x 2 gains, 150 s each (one worker thread)")
            r = first_chunk(client, bi.TAG, worker_argv, spec, args.samples, expected, Path(tmp))
            print(f"  worker start to registered      {r['registered_s']:6.2f} s")
            print(f"  registered to first chunk back  {r['chunk_s']:6.2f} s")
            print(f"  time to first chunk             {r['total_s']:6.2f} s  (bound {args.bound_s:g} s)")
            print(f"  Numba cache files before/after  {r['cache_files'][0]} / {r['cache_files'][1]}, "
                  f"{'unchanged: nothing compiled' if r['cache_unchanged'] else 'CHANGED: the worker compiled'}")
            print("  rows equal to this process's    yes")
            if args.cold:
                c = first_chunk(client, bi.TAG, worker_argv, spec, args.samples, expected, Path(tmp),
                                env={"NUMBA_CACHE_DIR": "/tmp/empty-numba-cache"})
                print(f"  with an empty cache (compiles)  {c['total_s']:6.2f} s  "
                      f"(chunk {c['chunk_s']:.2f} s; {c['cache_files'][1]} cache files written)")
        assert proc.poll() is None, bi.logs([proc])
    assert r["cache_unchanged"], "the worker compiled kernels instead of loading the image's cache"
    assert r["total_s"] < args.bound_s, f"time to first chunk {r['total_s']:.2f} s >= {args.bound_s:g} s"
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
