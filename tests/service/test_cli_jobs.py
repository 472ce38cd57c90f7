"""The job-service commands of gimbal-mc (submit, status, jobs, cancel, fetch) against a
real server: in-process through main() and, where the terminal matters (the progress
bar, a refused connection), as a subprocess."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from servers import ROOT, free_port, wait_for
from gimbal_mc.service.cli import main

SPEC = {
    "name": "cli-jobs", "seed": 3, "n_samples": 16, "t_end_s": 20.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_S": {"kind": "uniform", "pct": 25}},
}


@pytest.fixture
def server_env(live_server, monkeypatch):
    monkeypatch.setenv("GIMBAL_MC_SERVER", live_server.url)
    monkeypatch.delenv("GIMBAL_MC_TOKEN", raising=False)
    return live_server


@pytest.fixture
def spec_path(tmp_path):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(SPEC))
    return path


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if not k.startswith("GIMBAL_MC_")}
    return subprocess.run([sys.executable, "-m", "gimbal_mc.service.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          env={**base, "PYTHONPATH": str(ROOT), **(env or {})}, timeout=300)


def test_submit_wait_with_progress_bar_then_status_jobs_fetch(live_server, spec_path, tmp_path, capsys, monkeypatch):
    proc = run_cli("submit", str(spec_path), "--wait", "--server", live_server.url)
    assert proc.returncode == 0, proc.stderr
    job_id = proc.stdout.strip().splitlines()[-1].split()[0]  # the status line after the bar
    assert "successful" in proc.stdout and "16/16" in proc.stdout
    assert "cli-jobs" in proc.stdout  # the progress bar's line (rich, not a terminal: printed once at the end)
    assert "in the mean" in proc.stdout and "p95" in proc.stdout  # the verdict, printed when the job ends

    monkeypatch.setenv("GIMBAL_MC_SERVER", live_server.url)
    assert main(["status", job_id, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["jobID"] == job_id and doc["status"] == "successful" and doc["progress"] == 100

    assert main(["jobs", "--json", "--status", "successful"]) == 0
    assert job_id in {j["jobID"] for j in json.loads(capsys.readouterr().out)["jobs"]}
    assert main(["jobs"]) == 0
    assert job_id in capsys.readouterr().out

    out = tmp_path / "fetched"
    assert main(["fetch", job_id, "--out", str(out)]) == 0
    job_dir = live_server.data_dir / "jobs" / job_id
    for name in ("runs.parquet", "summary.parquet", "sensitivity.parquet", "report.html"):
        assert (out / name).read_bytes() == (job_dir / name).read_bytes(), name
    assert pq.read_table(out / "runs.parquet").num_rows == 32
    assert not list(out.glob("*.part"))


def test_cancel_and_fetch_of_an_unfinished_job(server_env, spec_path, tmp_path, capsys):
    spec_path.write_text(json.dumps({**SPEC, "name": "cli-cancel", "n_samples": 20_000, "t_end_s": 150.0}))
    assert main(["submit", str(spec_path), "--json", "--priority", "-5"]) == 0
    job_id = json.loads(capsys.readouterr().out)["jobID"]
    assert main(["cancel", job_id]) == 0
    assert "dismissed" in capsys.readouterr().out
    assert main(["fetch", job_id, "--out", str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err
    assert "dismissed" in err and "only a successful job" in err and len(err.strip().splitlines()) == 1


def test_idempotent_submit(server_env, spec_path, capsys):
    spec_path.write_text(json.dumps({**SPEC, "name": "cli-idem", "n_samples": 2}))
    ids = []
    for _ in range(2):
        assert main(["submit", str(spec_path), "--idempotency-key", "cli-key", "--json"]) == 0
        ids.append(json.loads(capsys.readouterr().out)["jobID"])
    assert ids[0] == ids[1]
    with server_env.client() as client:
        wait_for(client, ids[0], lambda j: j["status"] == "successful")


def test_errors_are_one_line_with_the_right_exit_code(server_env, spec_path, tmp_path, capsys):
    # unknown job: the server's 404, exit 1
    assert main(["status", "AAAAAAAAAAAAAAAAAAAAAA"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("gimbal-mc: error: 404") and "AAAAAAAAAAAAAAAAAAAAAA" in err
    assert len(err.strip().splitlines()) == 1
    assert main(["cancel", "AAAAAAAAAAAAAAAAAAAAAA"]) == 1
    capsys.readouterr()
    # a bad spec file fails here, before any request: exit 2 naming the field
    spec_path.write_text(json.dumps({**SPEC, "n_samples": -3}))
    assert main(["submit", str(spec_path)]) == 2
    assert "n_samples" in capsys.readouterr().err
    # a spec valid here but over the server's limit: the server's 422, exit 2
    spec_path.write_text(json.dumps({**SPEC, "n_samples": 60_000}))
    assert main(["submit", str(spec_path)]) == 2
    err = capsys.readouterr().err
    assert "422" in err and "n_samples" in err and "1..50000" in err


def test_refused_connection_and_missing_token_say_so(spec_path, server_factory, capsys, monkeypatch):
    nobody = f"http://127.0.0.1:{free_port()}"
    proc = run_cli("jobs", "--server", nobody)
    assert proc.returncode == 1
    assert "cannot connect" in proc.stderr and "connection refused" in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    monkeypatch.setenv("GIMBAL_MC_SERVER", nobody)
    monkeypatch.delenv("GIMBAL_MC_TOKEN", raising=False)
    assert main(["submit", str(spec_path)]) == 1
    assert "cannot connect" in capsys.readouterr().err

    server = server_factory(token="cli-token")
    monkeypatch.setenv("GIMBAL_MC_SERVER", server.url)
    assert main(["jobs"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("gimbal-mc: error: 401") and "Bearer" in err
    monkeypatch.setenv("GIMBAL_MC_TOKEN", "cli-token")
    assert main(["jobs", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["numberMatched"] == 0
