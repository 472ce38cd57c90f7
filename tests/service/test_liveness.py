"""Liveness against a real uvicorn server and its real worker process: a dead worker is
noticed, reported and replaced while the API keeps answering; a hostile requirement
does not hold the event loop; a dismiss frees the worker within the cancel bound.

The bounds asserted are a few times the targets in docs/service.md (the development
machine has 2 cores shared with other work); each test prints what it measured."""

from __future__ import annotations

import pytest
import os
import signal
import threading
import time
from pathlib import Path

import httpx

from servers import finished, wait_for

pytestmark = pytest.mark.slow

EXECUTE = "/processes/dispersion-campaign/execution"
SMALL = {"name": "small", "seed": 5, "n_samples": 24, "t_end_s": 30.0, "gains": [0.0, 50.0],
         "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25}}}
#: six chunks of some tenths of a second each
MEDIUM = {**SMALL, "name": "medium", "seed": 99, "n_samples": 1200, "t_end_s": 100.0}
#: one chunk of 2000 samples x 2 gains x 20000 steps: tens of seconds in the kernel
LONG_CHUNK = {**SMALL, "name": "long-chunk", "n_samples": 2000, "t_end_s": 1000.0}


def children(pid: int) -> list[int]:
    """Direct children of ``pid`` (Linux /proc)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(x) for x in text]
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except FileNotFoundError:
        return ""


def worker_pid(server) -> int:
    """The server's worker process: its spawned child that is not multiprocessing's resource tracker."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        pids = [p for p in children(server.proc.pid) if "spawn_main" in cmdline(p)]
        if len(pids) == 1:
            return pids[0]
        time.sleep(0.1)
    raise AssertionError(f"no single worker process under the server: {children(server.proc.pid)}")


def test_a_killed_worker_is_replaced_its_job_resumed_and_submits_never_block(server_factory):
    server = server_factory(heartbeat_s=0.5, stale_after_s=600, chunk_samples=200)
    with server.client(timeout=10) as client:
        first = client.post(EXECUTE, json=MEDIUM).raise_for_status().json()["jobID"]
        wait_for(client, first, lambda j: j["samples_done"] >= 200 or finished(j), poll=0.02)
        victim = worker_pid(server)
        os.kill(victim, signal.SIGKILL)  # what the OOM killer does

        # noticed within a heartbeat and reported: degraded, 503
        t0 = time.monotonic()
        while True:
            health = client.get("/health")
            if health.status_code == 503:
                break
            assert time.monotonic() - t0 < 5, f"/health still {health.status_code} {health.text}"
            time.sleep(0.05)
        noticed_s = time.monotonic() - t0
        assert health.json()["status"] == "degraded" and health.json()["worker"] == "restarting"

        # a submit while the worker is down answers at once (the wake-up cannot block)
        t0 = time.monotonic()
        r = client.post(EXECUTE, json=SMALL)
        submit_s = time.monotonic() - t0
        assert r.status_code == 201, r.text
        assert submit_s < 3.0, f"submit took {submit_s:.2f} s with a dead worker (target 1 s)"
        t0 = time.monotonic()
        assert client.get("/health").status_code in (200, 503)
        assert time.monotonic() - t0 < 1.0

        # a new worker finishes both: the one in flight resumed, not restarted from 0
        job = wait_for(client, first, finished, timeout=180)
        assert job["status"] == "successful", (job, server.log())
        assert job["samples_done"] == MEDIUM["n_samples"]
        second = wait_for(client, r.json()["jobID"], finished, timeout=120)
        assert second["status"] == "successful", (second, server.log())
        health = client.get("/health")
        assert health.status_code == 200 and health.json()["worker_restarts"] == 1
        assert worker_pid(server) != victim
    assert "requeued 1 job(s) of the dead worker" in server.log()
    print(f"\ndead worker noticed in {noticed_s:.2f} s; submit with the worker down {submit_s * 1000:.0f} ms")
    server.stop()  # SIGTERM is honoured: a clean stop (uvicorn re-raises it once shut down: -15)
    assert server.proc.returncode in (0, -signal.SIGTERM), server.log()


def test_a_hostile_requirement_is_a_fast_422_while_health_answers(server_factory):
    server = server_factory()
    hostile = {**SMALL, "requirements": ["overshoot_pct <=" + " " * 120_000 + "1x"]}
    latencies: list[float] = []
    done = threading.Event()

    def poll_health() -> None:
        with httpx.Client(base_url=server.url, timeout=10) as c:
            while not done.is_set():
                t0 = time.monotonic()
                c.get("/health").raise_for_status()
                latencies.append(time.monotonic() - t0)
                time.sleep(0.01)

    with server.client(timeout=120) as client:
        client.get("/health")
        poller = threading.Thread(target=poll_health)
        poller.start()
        time.sleep(0.2)
        t0 = time.monotonic()
        r = client.post(EXECUTE, json=hostile)
        post_s = time.monotonic() - t0
        time.sleep(0.2)
        done.set()
        poller.join()
    assert r.status_code == 422, r.text
    assert r.json()["errors"][0]["field"] == "requirements.0"
    assert "at most 200" in r.json()["errors"][0]["message"]
    assert post_s < 3.0, f"the 422 took {post_s:.2f} s (target 1 s)"
    assert max(latencies) < 0.5, f"/health took up to {max(latencies) * 1000:.0f} ms (target 100 ms)"
    print(f"\nhostile requirement: 422 in {post_s * 1000:.0f} ms; /health max {max(latencies) * 1000:.0f} ms "
          f"over {len(latencies)} polls")


def test_dismiss_frees_the_worker_within_the_cancel_bound(server_factory):
    server = server_factory(heartbeat_s=2.0, chunk_samples=2000)
    with server.client() as client:
        long_id = client.post(EXECUTE, json=LONG_CHUNK).raise_for_status().json()["jobID"]
        wait_for(client, long_id, lambda j: j["status"] == "running", poll=0.05)
        time.sleep(3.0)  # well inside its one long chunk
        # progress moves by samples within a chunk, but no chunk has finished: none is on disk
        assert client.get(f"/jobs/{long_id}").json()["samples_done"] < LONG_CHUNK["n_samples"]
        assert not list((server.data_dir / "jobs" / long_id).glob("parts/runs-*.parquet"))
        next_id = client.post(EXECUTE, json=SMALL).raise_for_status().json()["jobID"]
        t0 = time.monotonic()
        assert client.delete(f"/jobs/{long_id}").json()["status"] == "dismissed"
        wait_for(client, next_id, lambda j: j["status"] != "accepted", timeout=20, poll=0.02)
        freed_s = time.monotonic() - t0
        job = wait_for(client, next_id, finished, timeout=120)
        done_s = time.monotonic() - t0
    assert job["status"] == "successful", (job, server.log())
    assert freed_s < 6.0, f"the worker took {freed_s:.2f} s to take the next job (target 2 s)"
    print(f"\ndismiss -> next job claimed in {freed_s:.2f} s, finished in {done_s:.1f} s")


def test_retention_never_races_a_dismissed_jobs_chunk(server_factory):
    # a retention of ~9 ms, applied every 0.2 s: a dismissed job is due at once
    server = server_factory(heartbeat_s=2.0, chunk_samples=100, result_retention_days=1e-7, purge_interval_s=0.2)
    with server.client() as client:
        job_id = client.post(EXECUTE, json={**MEDIUM, "n_samples": 3000}).raise_for_status().json()["jobID"]
        wait_for(client, job_id, lambda j: j["samples_done"] >= 100, poll=0.02)
        job_dir = server.data_dir / "jobs" / job_id
        assert client.delete(f"/jobs/{job_id}").json()["status"] == "dismissed"
        deadline = time.monotonic() + 30
        while client.get(f"/jobs/{job_id}").status_code != 404:
            assert time.monotonic() < deadline, "the dismissed job was never purged"
            time.sleep(0.05)
        # the row goes first, then the directory
        while job_dir.exists():
            assert time.monotonic() < deadline, "the purged job's directory was never deleted"
            time.sleep(0.02)
        # the purge came after the worker let go: nothing writes the directory again. Watched,
        # not sampled once: a purge also removes directories without a row, so one a chunk
        # recreated would be gone again by the next purge, 0.2 s later
        watch_end = time.monotonic() + 3.0
        while time.monotonic() < watch_end:
            assert not job_dir.exists(), sorted(p.name for p in job_dir.rglob("*"))
            time.sleep(0.01)
