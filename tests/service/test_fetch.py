"""`gimbal-mc fetch` against a real server: every result file of the job (a campaign
directory that summarize and report work on), and a download that resumes where an
interrupted one stopped."""

from __future__ import annotations

import json

import httpx
import pytest

from servers import finished, wait_for
from gimbal_mc.service.cli import main

pytestmark = pytest.mark.slow

SPEC = {
    "name": "fetch", "seed": 11, "n_samples": 24, "t_end_s": 60.0, "gains": [0.0, -2.206e5],
    "requirements": ["settling_time_2pct_s <= 70"],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_S": {"kind": "uniform", "pct": 25}},
}


@pytest.fixture
def done_job(live_server):
    with live_server.client() as c:
        r = c.post("/processes/dispersion-campaign/execution", json=SPEC)
        assert r.status_code == 201, r.text
        job_id = r.json()["jobID"]
        job = wait_for(c, job_id, finished)
    assert job["status"] == "successful", job
    return live_server, job_id, live_server.data_dir / "jobs" / job_id


def test_fetch_writes_a_complete_campaign_directory(done_job, tmp_path, capsys, monkeypatch):
    server, job_id, job_dir = done_job
    monkeypatch.delenv("GIMBAL_MC_TOKEN", raising=False)
    out = tmp_path / "fetched"
    assert main(["fetch", job_id, "--out", str(out), "--server", server.url]) == 0
    capsys.readouterr()
    expected = {"runs.parquet", "summary.parquet", "sensitivity.parquet", "trajectories.parquet", "spec.json",
                "verdict.json", "report.html"} | {p.name for p in job_dir.glob("summary_*.parquet")}
    assert {p.name for p in out.iterdir()} == expected
    for name in expected:
        assert (out / name).read_bytes() == (job_dir / name).read_bytes(), name
    assert json.loads((out / "spec.json").read_text())["name"] == "fetch"
    # the fetched directory is a campaign directory: the CLI summarizes it as it would the job's own
    assert main(["summarize", str(out), "--json"]) == 0
    assert "verdict" in json.loads(capsys.readouterr().out)


def test_an_interrupted_download_resumes_with_range(done_job, tmp_path, capsys):
    server, job_id, job_dir = done_job
    out = tmp_path / "resumed"
    out.mkdir()
    whole = (job_dir / "runs.parquet").read_bytes()
    etag = httpx.head(f"{server.url}/jobs/{job_id}/results/runs.parquet").headers["etag"]
    half = len(whole) // 2
    (out / "runs.parquet.part").write_bytes(whole[:half])  # what a dropped connection leaves
    (out / "runs.parquet.part.etag").write_text(etag)
    assert main(["fetch", job_id, "--out", str(out), "--server", server.url]) == 0
    printed = capsys.readouterr().out
    assert f"runs.parquet  {len(whole)} bytes (resumed at {half})" in printed
    assert (out / "runs.parquet").read_bytes() == whole
    assert not list(out.glob("*.part*"))

    # a part whose ETag is not the server's file any more is fetched whole (If-Range)
    (out / "runs.parquet").unlink()
    (out / "runs.parquet.part").write_bytes(b"x" * half)
    (out / "runs.parquet.part.etag").write_text('"not-this-file"')
    assert main(["fetch", job_id, "--out", str(out), "--server", server.url]) == 0
    assert "resumed" not in capsys.readouterr().out.split("runs.parquet", 1)[1].splitlines()[0]
    assert (out / "runs.parquet").read_bytes() == whole
