"""The job service under load: while a campaign runs through a real ``gimbal-mc serve``,
``--clients`` concurrent clients (httpx async, one connection each) submit small jobs
and poll job status for ``--duration`` seconds.

    python benchmarks/service_load.py [--samples 12000] [--clients 50] [--duration 30] [--think 0.5]

Printed: the latency of ``GET /jobs/{id}`` (p50, p99, max; measured in the clients, so
it includes their own event loop's delay), the failed request count (a transport error
or any status >= 400), and the campaign's throughput through the service as a ratio to
the CLI's: ``run_campaign`` in this process on the same spec and chunk size, once
before and once after the service run (their mean is the baseline, which brackets
changes in the machine's other load). Both times are end to end: chunks, merge,
statistics and report; the service's is the job's started..finished. The service's
worker loads its kernels on a small job first, as the CLI baseline runs warm.

Each client, ``--think`` s apart (default 0.5 s, the poll interval of ``gimbal-mc submit
--wait``): a status poll (timed) of the campaign or of its own job, and every tenth
request a submit of a small low-priority job (which queues behind the campaign).

For scale, the same clients first poll the idle server for ``--reference`` s (status
polls only, so that the worker stays idle): the latency the machine gives without a
campaign. On a shared machine that floor moves with the other load; it is printed
beside the figures under load, with the load average.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402

from jobs.run import run_campaign  # noqa: E402
from jobs.spec import CampaignSpec  # noqa: E402
from jobs.worker import default_chunk  # noqa: E402

EXECUTE = "/processes/dispersion-campaign/execution"


def campaign(n_samples: int) -> dict:
    return {"name": "service-load", "seed": 42, "n_samples": n_samples, "t_end_s": 150.0, "gains": [0.0, 50.0],
            "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25},
                            "T_DL": {"kind": "uniform", "pct": 25}, "T_S": {"kind": "uniform", "pct": 25},
                            "sigma": {"kind": "uniform", "pct": 25}}}


SMALL = {"name": "load-client", "seed": 1, "n_samples": 4, "t_end_s": 10.0,
         "dispersions": {"K_V": {"kind": "uniform", "pct": 10}}}


def loadavg() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli_baseline(spec: CampaignSpec, chunk: int, out: Path) -> float:
    t0 = time.perf_counter()
    result = run_campaign(spec, out, chunk=chunk)
    seconds = time.perf_counter() - t0
    return result.n_samples / seconds


def start_server(data: Path, port: int, chunk: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIMBAL_MC_")}
    env.update(PYTHONPATH=str(ROOT), GIMBAL_MC_MAX_QUEUED_JOBS="1000000", GIMBAL_MC_CHUNK_SAMPLES=str(chunk))
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--data-dir",
                             str(data), "--log-level", "warning"], env=env, cwd=ROOT,
                            stdout=open(data.parent / "server.log", "wb"), stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {(data.parent / 'server.log').read_text()}")
        try:
            if httpx.get(url + "/health", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("server did not start")


def wait_job(client: httpx.Client, job_id: str, timeout: float = 3600) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{job_id}").json()
        if job["status"] in ("successful", "failed", "dismissed"):
            return job
        time.sleep(0.25)
    raise SystemExit(f"job {job_id} did not finish")


async def load(url: str, campaign_id: str, clients: int, duration: float, think: float,
               submit: bool = True) -> dict:
    latencies: list[float] = []
    failures: dict[str, int] = {}
    counts = {"requests": 0, "submits": 0}

    def fail(kind: str) -> None:
        failures[kind] = failures.get(kind, 0) + 1

    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=30) as http:
        stop_at = time.perf_counter() + duration

        async def client(k: int) -> None:
            own: str | None = None
            i = 0
            while time.perf_counter() < stop_at:
                i += 1
                try:
                    if submit and i % 10 == 1:
                        r = await http.post(EXECUTE, json={**SMALL, "name": f"load-{k}-{i}"},
                                            params={"priority": -1})
                        counts["submits"] += 1
                        if r.status_code == 201:
                            own = r.json()["jobID"]
                    else:
                        target = campaign_id if (i % 2 == 0 or own is None) else own
                        t0 = time.perf_counter()
                        r = await http.get(f"/jobs/{target}")
                        latencies.append(time.perf_counter() - t0)
                    counts["requests"] += 1
                    if r.status_code >= 400:
                        fail(f"HTTP {r.status_code}")
                except httpx.HTTPError as exc:
                    counts["requests"] += 1
                    fail(type(exc).__name__)
                await asyncio.sleep(think)

        await asyncio.gather(*(client(k) for k in range(clients)))
    return {"latencies": latencies, "failures": failures, **counts}


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=12_000)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--think", type=float, default=0.5, help="seconds between one client's requests")
    ap.add_argument("--reference", type=float, default=10.0, help="seconds of polls of the idle server first")
    args = ap.parse_args(argv)

    spec_doc = campaign(args.samples)
    spec = CampaignSpec.from_mapping(spec_doc)
    chunk = default_chunk(spec)
    print(f"gimbal-mc service load: {args.samples} samples x 2 gains, chunk {chunk}; {args.clients} clients "
          f"for {args.duration:g} s, {args.think:g} s think time; {os.cpu_count()} CPUs; load {loadavg()}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        import engine

        engine.warmup()
        cli_before = cli_baseline(spec, chunk, tmp / "cli1")
        print(f"  CLI run_campaign (before): {cli_before:8.1f} samples/s")

        data = tmp / "data"
        data.mkdir()
        port = free_port()
        proc = start_server(data, port, chunk)
        url = f"http://127.0.0.1:{port}"
        try:
            with httpx.Client(base_url=url, timeout=30) as client:
                warm = client.post(EXECUTE, json={**SMALL, "name": "warm-up"}).json()["jobID"]
                wait_job(client, warm)
                idle = asyncio.run(load(url, warm, args.clients, args.reference, args.think, submit=False)) \
                    if args.reference > 0 else None
                job_id = client.post(EXECUTE, json=spec_doc).json()["jobID"]
                load_start = time.time()
                res = asyncio.run(load(url, job_id, args.clients, args.duration, args.think))
                load_end = time.time()
                job = wait_job(client, job_id)
                metrics = client.get("/metrics").text
                served = client.get(f"/jobs/{job_id}/results/runs.parquet").content
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        cli_after = cli_baseline(spec, chunk, tmp / "cli2")
        print(f"  CLI run_campaign (after):  {cli_after:8.1f} samples/s")

        from datetime import datetime

        started = datetime.fromisoformat(job["started"]).timestamp()
        finished = datetime.fromisoformat(job["finished"]).timestamp()
        service_rate = job["samples_done"] / (finished - started)
        baseline = (cli_before + cli_after) / 2
        overlap = max(0.0, min(finished, load_end) - max(started, load_start)) / (finished - started)
        same = served == (tmp / "cli1" / "runs.parquet").read_bytes()
        lat = res["latencies"]
        n_fail = sum(res["failures"].values())
        print(f"  service job: {job['status']}, {finished - started:.1f} s, {service_rate:8.1f} samples/s; "
              f"load during {100 * overlap:.0f} % of it; runs.parquet identical to the CLI's: {same}")
        print(f"  requests: {res['requests']} ({res['submits']} submits), failed: {n_fail} {res['failures'] or ''}")
        print(f"  GET /jobs/{{id}} latency: p50 {1e3 * statistics.median(lat):.1f} ms, p99 "
              f"{1e3 * pct(lat, 99):.1f} ms, max {1e3 * max(lat):.1f} ms over {len(lat)} polls")
        if idle is not None and idle["latencies"]:
            il = idle["latencies"]
            print(f"  idle server, same clients (polls only): p50 {1e3 * statistics.median(il):.1f} ms, p99 "
                  f"{1e3 * pct(il, 99):.1f} ms over {len(il)} polls, failed: {sum(idle['failures'].values())}")
        print(f"  throughput through the service / CLI: {service_rate / baseline:.3f} "
              f"(targets: p99 <= 50 ms, 0 failed, ratio >= 0.90)")
        print(f"  load average at the end: {loadavg()}")
        qd = [line for line in metrics.splitlines() if line.startswith("gimbal_mc_queue_depth")]
        print(f"  {qd[0] if qd else ''}")
    return 0 if job["status"] == "successful" else 1


if __name__ == "__main__":
    raise SystemExit(main())
