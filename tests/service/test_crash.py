"""Crash recovery through the service: ``kill -9`` the server while a campaign runs,
start it again on the same data directory, and the job finishes from its last
completed chunk (stale-heartbeat recovery) with the Parquet of an uninterrupted run."""

from __future__ import annotations

import pytest
import pyarrow.parquet as pq

from servers import finished, wait_for
from gimbal_mc.jobs.run import run_campaign
from gimbal_mc.jobs.spec import CampaignSpec

pytestmark = pytest.mark.slow

SPEC = {
    "name": "crash", "seed": 99, "n_samples": 1200, "t_end_s": 100.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25},
                    "T_DL": {"kind": "uniform", "pct": 25}, "T_S": {"kind": "uniform", "pct": 25}},
}
CHUNK = 200  # six chunks of a noticeable time each (a few tenths of a second)


def test_kill_9_mid_run_then_restart_completes_the_job_identically(server_factory, tmp_path):
    server = server_factory(chunk_samples=CHUNK, heartbeat_s=0.3, stale_after_s=2.0)
    with server.client() as client:
        job_id = client.post("/processes/dispersion-campaign/execution", json=SPEC).raise_for_status().json()["jobID"]
        wait_for(client, job_id, lambda j: j["samples_done"] >= CHUNK or finished(j), poll=0.02)
    server.kill()
    parts_dir = server.data_dir / "jobs" / job_id / "parts"
    before = {p.name: p.stat().st_mtime_ns for p in parts_dir.glob("runs-*.parquet")}
    assert 1 <= len(before) < SPEC["n_samples"] // CHUNK, "killed mid-run: some chunks done, not all"
    assert not (server.data_dir / "jobs" / job_id / "runs.parquet").exists()

    server.start()  # same port, same data directory
    with server.client() as client:
        job = wait_for(client, job_id, finished, timeout=180)
        assert job["status"] == "successful", (job, server.log())
        assert job["samples_done"] == job["samples_total"] == SPEC["n_samples"]
        served = client.get(f"/jobs/{job_id}/results/runs.parquet").raise_for_status().content
    assert f"requeued 1 job(s) with stale heartbeats: {job_id}" in server.log()
    # the chunks finished before the crash were not recomputed
    after = {p.name: p.stat().st_mtime_ns for p in parts_dir.glob("runs-*.parquet")}
    assert {name: after[name] for name in before} == before
    assert len(after) == SPEC["n_samples"] // CHUNK

    reference = tmp_path / "uninterrupted"
    run_campaign(CampaignSpec.from_mapping(SPEC), reference, chunk=SPEC["n_samples"])
    (tmp_path / "served.parquet").write_bytes(served)
    got, want = pq.read_table(tmp_path / "served.parquet"), pq.read_table(reference / "runs.parquet")
    assert got.equals(want)
    assert served == (reference / "runs.parquet").read_bytes()  # same spec, same version: same bytes
    samples = got.column("sample").to_pylist()
    assert sorted(samples) == sorted(list(range(SPEC["n_samples"])) * 2)  # none lost, none twice
