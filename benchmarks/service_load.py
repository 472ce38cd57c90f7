"""The job service under load: while a campaign runs through a real ``gimbal-mc serve``,
``--clients`` concurrent clients (aiohttp, one connection each) submit small jobs and
poll job status.

    python benchmarks/service_load.py [--samples 12000] [--rounds 3] [--clients 50] [--think 0.5]

Needs aiohttp (``pip install '.[bench]'``).

Rounds alternate a CLI run and a service run of the same campaign: CLI, service, CLI,
service, ..., CLI (``run_campaign`` in this process, the same spec and chunk size as the
server's worker). The clients load the server from the campaign's submit until it has
finished, and only then: a poll counts towards the latency figures when it started
while the campaign was running (between the job's ``started`` and ``finished``), and the
seconds of load are those of the campaigns, which together must reach ``--min-load``
(a warning says when they do not: raise ``--samples``). A round's throughput ratio is
the service run's samples per second (the job's started..finished) over the mean of the
CLI runs just before and after it, which brackets changes in the machine's other load;
the median over the rounds is the figure. Both times are end to end: chunks, merge,
statistics, report. The server's worker loads its kernels on a small job first, as the
CLI baseline runs warm. Every service run's runs.parquet must equal the CLI's bytes.

Printed: the latency of ``GET /jobs/{id}`` (p50, p99, max; measured in the clients, so
it includes their own event loop's delay), the failed request count (a transport error,
a timeout or any status >= 400, over every request sent), and the throughput ratio per
round. For scale, the same clients first poll the idle server for ``--reference`` s
(polls only, so the worker stays idle): the latency this machine gives without a
campaign, which on a shared machine moves with the other load (the load average is
printed). Then the CPU seconds per round of the campaign alone (CLI), of the server
process alone (the requests) and with its worker (campaign and requests), and of the
clients, with their CPU per request and share of the machine: on a real deployment the
clients run elsewhere, here they take their CPU from the cores the campaign runs on.

Each client, ``--think`` s apart (default 0.5 s, the poll interval of ``gimbal-mc
submit --wait``): a status poll (timed) of the campaign or of its own job, and every
tenth request a submit of a small low-priority job, which queues behind the campaign;
those are dismissed between rounds (and any the worker started, waited for) so that the
worker is idle during the CLI runs.

The load generator is kept light so that it measures the server, not itself: aiohttp
(about 0.5 ms of client CPU per request here, against 1.3-3.6 ms for httpx's async
client) on uvloop where it is installed (uvicorn's ``standard`` extra brings it). Real
clients do not poll in phase: each client starts at a random offset within its first
``--think`` s (``random.Random(--seed)``, the same offsets in every period), so the 50
polls of one interval are spread over it instead of arriving as one burst. In phase,
a burst of 50 requests queues behind itself (the last one waits for the 49 others in
the server and in the clients' own event loop), which was most of the 200 ms p99 that
the same clients measured on an idle server.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import shutil
import json
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402

try:
    import aiohttp  # noqa: E402
except ModuleNotFoundError:  # pragma: no cover - an optional dependency
    raise SystemExit("benchmarks/service_load.py needs aiohttp: pip install '.[bench]'") from None

from gimbal_mc.jobs.run import run_campaign  # noqa: E402
from gimbal_mc.jobs.spec import CampaignSpec  # noqa: E402
from gimbal_mc.jobs.worker import default_chunk  # noqa: E402

EXECUTE = "/processes/dispersion-campaign/execution"
FINISHED = ("successful", "failed", "dismissed")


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


def cli_rate(spec: CampaignSpec, chunk: int, out: Path) -> tuple[float, bytes, float]:
    """Samples per second of run_campaign in this process; the runs.parquet bytes; CPU seconds."""
    t0, c0 = time.perf_counter(), time.process_time()
    result = run_campaign(spec, out, chunk=chunk)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    runs = (out / "runs.parquet").read_bytes()
    shutil.rmtree(out)
    return result.n_samples / seconds, runs, cpu


def process_cpu_s(pid: int, children: bool = True) -> float:
    """User + system CPU seconds of process ``pid`` and (``children``) its live
    descendants (the server's worker process), all threads (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    total = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    if not children:
        return total
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children = (task / "children").read_text().split()
        except OSError:
            continue
        total += sum(process_cpu_s(int(c)) for c in children)
    return total


def start_server(data: Path, port: int, chunk: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIMBAL_MC_")}
    env.update(PYTHONPATH=str(ROOT), GIMBAL_MC_MAX_QUEUED_JOBS="1000000", GIMBAL_MC_CHUNK_SAMPLES=str(chunk))
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_mc.service.cli", "serve", "--port", str(port), "--data-dir",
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
        if job["status"] in FINISHED:
            return job
        time.sleep(0.25)
    raise SystemExit(f"job {job_id} did not finish")


def dismiss_waiting(client: httpx.Client, timeout: float = 120) -> int:
    """Dismiss the clients' queued jobs, then wait for any the worker had started (they
    are small), so that the worker is idle for the next CLI run."""
    n = 0
    while True:
        page = client.get("/jobs", params={"status": "accepted", "limit": 1000}).json()["jobs"]
        if not page:
            break
        for job in page:
            client.delete(f"/jobs/{job['jobID']}")
            n += 1
    deadline = time.monotonic() + timeout
    while client.get("/jobs", params={"status": "running", "limit": 1}).json()["jobs"]:
        if time.monotonic() > deadline:
            raise SystemExit("a job is still running after the round")
        time.sleep(0.1)
    return n


class Load:
    """Figures gathered by the clients over one or more periods."""

    def __init__(self) -> None:
        self.latencies: list[float] = []
        self.failures: dict[str, int] = {}
        self.requests = 0
        self.submits = 0
        #: seconds of load that count: the campaigns' running time (or the idle period)
        self.seconds = 0.0
        self.cpu_s = 0.0
        #: seconds the clients ran (a little longer than ``seconds`` under load)
        self.wall = 0.0

    def fail(self, kind: str) -> None:
        self.failures[kind] = self.failures.get(kind, 0) + 1


def _loop_factory():
    try:
        import uvloop
    except ModuleNotFoundError:
        return asyncio.new_event_loop
    return uvloop.new_event_loop


def run_async(coro):
    with asyncio.Runner(loop_factory=_loop_factory()) as runner:
        return runner.run(coro)


async def run_load(url: str, target: str, clients: int, think: float, figures: Load, *, submit: bool,
                   duration: float | None = None, seed: int = 0) -> list[tuple[float, float]]:
    """Clients until ``duration`` s have passed, or (duration None) until job ``target``
    is finished. Returns every poll's (wall-clock start, latency in s): the caller keeps
    those it counts."""
    stop = asyncio.Event()
    phases = random.Random(seed)
    offsets = [phases.uniform(0.0, think) for _ in range(clients)]
    timeout = aiohttp.ClientTimeout(total=30)
    timed: list[tuple[float, float]] = []
    c_start, t_start = time.process_time(), time.perf_counter()

    async def watch() -> None:
        async with aiohttp.ClientSession(url, timeout=timeout) as http:
            while True:
                await asyncio.sleep(0.25)
                if duration is not None:
                    if time.perf_counter() - t_start >= duration:
                        break
                    continue
                try:
                    async with http.get(f"/jobs/{target}") as r:
                        if (await r.json())["status"] in FINISHED:
                            break
                except (aiohttp.ClientError, asyncio.TimeoutError):
                    pass
        stop.set()

    async def client(k: int) -> None:
        own: str | None = None
        i = 0
        # one connection per client, kept alive between its requests
        async with aiohttp.ClientSession(url, timeout=timeout, connector=aiohttp.TCPConnector(limit=1)) as http:
            await asyncio.sleep(offsets[k])
            while not stop.is_set():
                i += 1
                try:
                    if submit and i % 10 == 1:
                        async with http.post(EXECUTE, json={**SMALL, "name": f"load-{k}-{i}"},
                                             params={"priority": "-1"}) as r:
                            body = await r.read()
                        figures.submits += 1
                        if r.status == 201:
                            own = json.loads(body)["jobID"]
                    else:
                        job = target if (i % 2 == 0 or own is None) else own
                        w0, t0 = time.time(), time.perf_counter()
                        async with http.get(f"/jobs/{job}") as r:
                            await r.read()
                        timed.append((w0, time.perf_counter() - t0))
                    figures.requests += 1
                    if r.status >= 400:
                        figures.fail(f"HTTP {r.status}")
                except (aiohttp.ClientError, asyncio.TimeoutError, OSError) as exc:
                    figures.requests += 1
                    figures.fail(type(exc).__name__)
                await asyncio.sleep(think)

    await asyncio.gather(watch(), *(client(k) for k in range(clients)))
    figures.cpu_s += time.process_time() - c_start
    figures.wall += time.perf_counter() - t_start
    return timed


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]


def latency_line(figures: Load) -> str:
    lat = figures.latencies
    if not lat:
        return "no polls"
    return (f"p50 {1e3 * statistics.median(lat):.1f} ms, p99 {1e3 * pct(lat, 99):.1f} ms, "
            f"max {1e3 * max(lat):.1f} ms over {len(lat)} polls")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=12000,
                    help="campaign size (each round); the campaigns must run --min-load s in all")
    ap.add_argument("--rounds", type=int, default=3, help="service runs (between CLI runs)")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--think", type=float, default=0.5, help="seconds between one client's requests")
    ap.add_argument("--min-load", type=float, default=30.0,
                    help="seconds of load while a campaign runs, in all, at least")
    ap.add_argument("--reference", type=float, default=10.0, help="seconds of polls of the idle server first")
    ap.add_argument("--seed", type=int, default=0, help="of the clients' start offsets")
    args = ap.parse_args(argv)

    spec_doc = campaign(args.samples)
    spec = CampaignSpec.from_mapping(spec_doc)
    chunk = default_chunk(spec)
    print(f"gimbal-mc service load: {args.samples} samples x 2 gains (chunk {chunk}), {args.rounds} rounds; "
          f"{args.clients} clients, {args.think:g} s think time; {os.cpu_count()} CPUs; load {loadavg()}")
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        from gimbal_mc import engine

        engine.warmup()
        data = tmp / "data"
        data.mkdir()
        port = free_port()
        proc = start_server(data, port, chunk)
        url = f"http://127.0.0.1:{port}"
        idle, loaded = Load(), Load()
        cli_rates, service_rates, ratios = [], [], []
        cli_cpu, server_cpu, request_cpu = [], [], []
        try:
            with httpx.Client(base_url=url, timeout=30) as client:
                warm = client.post(EXECUTE, json={**SMALL, "name": "warm-up"}).json()["jobID"]
                wait_job(client, warm)
                if args.reference > 0:
                    timed = run_async(run_load(url, warm, args.clients, args.think, idle, submit=False,
                                               duration=args.reference, seed=args.seed))
                    idle.latencies += [lat for _, lat in timed]
                    idle.seconds += args.reference
                rate, cli_runs, cpu = cli_rate(spec, chunk, tmp / "cli")
                cli_rates.append(rate)
                cli_cpu.append(cpu)
                for r in range(args.rounds):
                    cpu0, own0 = process_cpu_s(proc.pid), process_cpu_s(proc.pid, children=False)
                    job_id = client.post(EXECUTE, json=spec_doc).json()["jobID"]
                    timed = run_async(run_load(url, job_id, args.clients, args.think, loaded, submit=True,
                                               seed=args.seed))
                    job = wait_job(client, job_id)
                    server_cpu.append(process_cpu_s(proc.pid) - cpu0)
                    request_cpu.append(process_cpu_s(proc.pid, children=False) - own0)
                    dismiss_waiting(client)
                    started = datetime.fromisoformat(job["started"]).timestamp()
                    finished = datetime.fromisoformat(job["finished"]).timestamp()
                    # the clients ran from the submit until they saw the job finished: the
                    # polls that count are those sent while the campaign was running
                    loaded.latencies += [lat for t0, lat in timed if started <= t0 <= finished]
                    loaded.seconds += finished - started
                    service_rates.append(job["samples_done"] / (finished - started))
                    same = client.get(f"/jobs/{job_id}/results/runs.parquet").content == cli_runs
                    ok = ok and same and job["status"] == "successful"
                    rate, _, cpu = cli_rate(spec, chunk, tmp / "cli")
                    cli_rates.append(rate)
                    cli_cpu.append(cpu)
                    ratios.append(service_rates[-1] / ((cli_rates[-2] + cli_rates[-1]) / 2))
                    print(f"  round {r + 1}: CLI {cli_rates[-2]:6.1f}, service {service_rates[-1]:6.1f}, CLI "
                          f"{cli_rates[-1]:6.1f} samples/s -> ratio {ratios[-1]:.3f}; "
                          f"runs.parquet identical to the CLI's: {same}; load {loadavg()}")
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        n_fail = sum(loaded.failures.values()) + sum(idle.failures.values())
        print(f"  under load ({loaded.seconds:.0f} s of campaigns in all): {loaded.requests} requests "
              f"({loaded.submits} submits), failed: {n_fail} {loaded.failures or ''}{idle.failures or ''}")
        print(f"  GET /jobs/{{id}} while a campaign runs: {latency_line(loaded)}")
        if args.reference > 0:
            print(f"  GET /jobs/{{id}}, idle server, same clients: {latency_line(idle)}")
        if ratios:
            print(f"  throughput through the service / CLI, median of {len(ratios)} rounds: "
                  f"{statistics.median(ratios):.3f} (rounds: {', '.join(f'{x:.3f}' for x in ratios)})")
        if server_cpu:
            n = len(server_cpu)
            per_request = 1e3 * loaded.cpu_s / loaded.requests if loaded.requests else 0.0
            share = loaded.cpu_s / (loaded.wall * (os.cpu_count() or 1)) if loaded.wall else 0.0
            print(f"  CPU seconds per round: the campaign in the CLI {statistics.mean(cli_cpu):.1f}; the server "
                  f"and its worker (campaign and requests) {statistics.mean(server_cpu):.1f}, of which the "
                  f"server process (the requests) {statistics.mean(request_cpu):.2f}; the clients "
                  f"{loaded.cpu_s / n:.2f} ({per_request:.2f} ms per request, {100 * share:.1f} % of the "
                  f"machine's {os.cpu_count()} CPUs while they ran)")
        print("  targets: p99 <= 50 ms, 0 failed, ratio >= 0.90")
        if args.rounds and loaded.seconds < args.min_load:
            print(f"  WARNING: the campaigns ran {loaded.seconds:.0f} s under load in all, less than --min-load "
                  f"{args.min_load:g} s: raise --samples")
        print(f"  load average at the end: {loadavg()}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
