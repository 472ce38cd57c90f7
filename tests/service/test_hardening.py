"""Hostile input against a real uvicorn server: every bad request is a 4xx problem
detail naming the field (never a 500, never a job that fails at run time), results are
never read through a symlink, the factory refuses an exposed bind without a token, and
the errors that remain (a full disk, a bug) are problem details too."""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time

import httpx
import pytest

from servers import ROOT, LiveServer, finished, free_port, wait_for

pytestmark = pytest.mark.slow

EXECUTE = "/processes/dispersion-campaign/execution"
SPEC = {"name": "hard", "seed": 5, "n_samples": 8, "t_end_s": 20.0, "gains": [0.0, 50.0],
        "dispersions": {"K_V": {"kind": "uniform", "pct": 25}}}


@pytest.fixture(scope="module")
def client(live_server):
    with live_server.client() as c:
        yield c


@pytest.fixture(scope="module")
def done_job(client):
    job_id = client.post(EXECUTE, json=SPEC).raise_for_status().json()["jobID"]
    job = wait_for(client, job_id, finished)
    assert job["status"] == "successful", job
    return job_id


def problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:500])
    assert r.headers["content-type"] == "application/problem+json", r.headers
    doc = r.json()
    assert doc["status"] == status and doc["title"] and doc["detail"]
    return doc


def fields(doc: dict) -> list[str]:
    return [e["field"] for e in doc.get("errors", [])]


# --------------------------------------------------------------------------- items 3, 5, 6, 8

def test_work_per_request_is_bounded_by_named_limits(client):
    # 1000 gains in an 8 KB body: 2 GB in the worker before; now the limit, named
    doc = problem(client.post(EXECUTE, json={**SPEC, "gains": [float(g) for g in range(1000)]}), 422)
    assert fields(doc) == ["gains"] and "at most 64" in doc["detail"]
    doc = problem(client.post(EXECUTE, json={**SPEC, "gains": [float(g) for g in range(20)]}), 422)
    assert fields(doc) == ["gains"] and doc["errors"][0]["allowed"] == {"le": 16}
    doc = problem(client.post(EXECUTE, json={**SPEC, "requirements": ["overshoot_pct <= 10"] * 101}), 422)
    assert fields(doc) == ["requirements"]
    doc = problem(client.post(EXECUTE, json={**SPEC, "t_end_s": 1e6}), 422)  # 2e7 steps per sample
    assert fields(doc) == ["t_end_s"] and "200000" in doc["detail"]
    doc = problem(client.post(EXECUTE, json={**SPEC, "t_end_s": 2000.0, "options": {"dt_s": 0.001}}), 422)
    assert fields(doc) == ["options.dt_s"]
    many = {**SPEC, "n_samples": 50_000, "t_end_s": 5000.0, "gains": [float(g) for g in range(16)]}
    doc = problem(client.post(EXECUTE, json=many), 422)
    assert fields(doc) == ["n_samples"] and "integration steps" in doc["detail"]
    grid = {**SPEC, "n_samples": None, "dispersions": {"K_V": {"kind": "grid", "pct_values": list(range(1, 102))}}}
    assert fields(problem(client.post(EXECUTE, json=grid), 422)) == ["dispersions.K_V.grid.pct_values"]


def test_malformed_numbers_and_nesting_are_422_not_500(client):
    deep = b"[" * 5000 + b"]" * 5000
    doc = problem(client.post(EXECUTE, content=deep, headers={"Content-Type": "application/json"}), 422)
    assert fields(doc) == ["(body)"] and "nested deeper" in doc["detail"]
    nested = {**SPEC, "options": {"dt_s": {"a": {"b": {"c": [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]}}}}}
    doc = problem(client.post(EXECUTE, json=nested), 422)
    assert doc["errors"][0]["field"].startswith("options.dt_s.a.b.c")
    for field in ("seed", "n_samples"):
        body = json.dumps(SPEC).replace(f'"{field}": {SPEC[field]}', f'"{field}": {"9" * 5000}').encode()
        doc = problem(client.post(EXECUTE, content=body, headers={"Content-Type": "application/json"}), 422)
        assert fields(doc) == [field] and "5000 digits" in doc["detail"]
    doc = problem(client.get("/jobs", params={"offset": "99999999999999999999"}), 422)
    assert fields(doc) == ["query.offset"]


@pytest.mark.parametrize("change, field", [
    ({"n_samples": "5"}, "n_samples"),
    ({"n_samples": True}, "n_samples"),
    ({"seed": "1"}, "seed"),
    ({"t_end_s": "20"}, "t_end_s"),
    ({"options": {"dt_s": True}}, "options.dt_s"),
    ({"dispersions": {"K_V": {"kind": "uniform", "pct": "25"}}}, "dispersions.K_V.uniform.pct"),
])
def test_numbers_stay_numbers(client, change, field):
    doc = problem(client.post(EXECUTE, json={**SPEC, **change}), 422)
    assert fields(doc) == [field]


@pytest.mark.parametrize("change, field", [
    ({"options": {"step_rad": 1e308}}, "options.step_rad"),
    ({"options": {"max_events": 1e30}}, "options.max_events"),
    ({"options": {"max_events": 10**30}}, "options.max_events"),
    ({"options": {"max_events": 2**63}}, "options.max_events"),
    ({"dispersions": {"T_C": {"kind": "normal", "sigma_pct": 1e308, "truncate": True}}},
     "dispersions.T_C.normal.sigma_pct"),
    ({"dispersions": {"J_A": {"kind": "lognormal", "sigma_pct": 1e6}}}, "dispersions.J_A.lognormal.sigma_pct"),
    ({"dispersions": {"L_M": {"kind": "lognormal", "sigma_pct": 1e6}}}, "dispersions.L_M.lognormal.sigma_pct"),
])
def test_meaningless_values_are_refused_at_submit(client, change, field):
    doc = problem(client.post(EXECUTE, json={**SPEC, **change}), 422)
    assert fields(doc) == [field], doc
    assert "allowed" in doc["detail"] or "less than or equal" in doc["detail"]


# --------------------------------------------------------------------------- item 7

def test_execute_takes_only_json_and_checks_the_origin(live_server, client):
    body = json.dumps(SPEC)
    for content_type in ("text/plain", "application/x-www-form-urlencoded", None):
        headers = {"Content-Type": content_type} if content_type else {}
        r = httpx.post(live_server.url + EXECUTE, content=body.encode(), headers=headers)
        doc = problem(r, 415)
        assert fields(doc) == ["Content-Type"]
    evil = {"Origin": "https://evil.example"}
    doc = problem(client.post(EXECUTE, json=SPEC, headers=evil), 403)
    assert fields(doc) == ["Origin"]
    # DNS rebinding: the page's origin matches the Host it sent, but that host is not loopback
    rebound = {"Origin": "http://evil.example:8000", "Host": "evil.example:8000"}
    problem(client.post(EXECUTE, json=SPEC, headers=rebound), 403)
    problem(client.delete("/jobs/AAAAAAAAAAAAAAAAAAAAAA", headers=evil), 403)
    own = client.post(EXECUTE, json=SPEC, headers={"Origin": live_server.url})
    assert own.status_code == 201, own.text  # the server's own pages


# --------------------------------------------------------------------------- items 9, 13

def test_results_are_never_read_through_a_symlink(live_server, client, done_job, tmp_path):
    job_dir = live_server.data_dir / "jobs" / done_job
    secret = tmp_path / "secret.txt"
    secret.write_text("SECRET")
    verdict = client.get(f"/jobs/{done_job}/results/summary").json()["verdict"]
    assert verdict["sentences"]
    names = ("summary.parquet", "report.html", "summary_paired.parquet", "verdict.json")
    for name in names:
        os.replace(job_dir / name, job_dir / (name + ".real"))
        os.symlink(secret, job_dir / name)
    try:
        for path in (f"/jobs/{done_job}/results/summary.parquet", f"/jobs/{done_job}/report",
                     f"/jobs/{done_job}/results/summary", f"/jobs/{done_job}/results/summary_paired.parquet"):
            r = client.get(path)
            assert b"SECRET" not in r.content
            problem(r, 404)
        assert "summary_paired" not in client.get(f"/jobs/{done_job}/results").json()
        # a symlinked verdict.json is not read: the verdict comes from the summary's metadata
        os.unlink(job_dir / "summary.parquet")
        os.replace(job_dir / "summary.parquet.real", job_dir / "summary.parquet")
        assert client.get(f"/jobs/{done_job}/results/summary").json()["verdict"] == verdict
    finally:
        for name in names:
            if (job_dir / (name + ".real")).exists():
                os.unlink(job_dir / name)
                os.replace(job_dir / (name + ".real"), job_dir / name)
    assert client.get(f"/jobs/{done_job}/results/summary.parquet").status_code == 200
    assert client.get(f"/jobs/{done_job}/results/summary_paired.parquet").status_code == 200

    # a job directory that is itself a symlink: a 409, not a 500
    other = client.post(EXECUTE, json={**SPEC, "name": "moved"}).json()["jobID"]
    assert wait_for(client, other, finished)["status"] == "successful"
    moved = tmp_path / "moved"
    os.replace(live_server.data_dir / "jobs" / other, moved)
    os.symlink(moved, live_server.data_dir / "jobs" / other)
    for path in (f"/jobs/{other}/results/runs.parquet", f"/jobs/{other}/report", f"/jobs/{other}/results/summary"):
        problem(client.get(path), 409)


def test_range_errors_and_500s_are_problem_details(live_server, client, done_job, tmp_path):
    url = f"/jobs/{done_job}/results/runs.parquet"
    size = len(client.get(url).content)
    doc = problem(client.get(url, headers={"Range": "bytes=abc"}), 400)
    assert fields(doc) == ["Range"]
    r = client.get(url, headers={"Range": f"bytes={size + 10}-"})
    doc = problem(r, 416)
    assert r.headers["content-range"] == f"bytes */{size}" and fields(doc) == ["Range"]
    assert client.get(url, headers={"Range": "bytes=0-3"}).content == b"PAR1"

    # a corrupt result file breaks the summary route: a 500, as a problem with an id the log has
    job_dir = live_server.data_dir / "jobs" / done_job
    good = (job_dir / "summary.parquet").read_bytes()
    (job_dir / "summary.parquet").write_bytes(b"PAR1 not really parquet PAR1")
    try:
        r = client.get(f"/jobs/{done_job}/results/summary")
    finally:
        (job_dir / "summary.parquet").write_bytes(good)
    doc = problem(r, 500)
    cid = doc["correlation_id"]
    assert r.headers["x-correlation-id"] == cid and cid in doc["detail"]
    deadline = time.monotonic() + 5
    while cid not in live_server.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert f"correlation_id={cid}" in live_server.log()


# --------------------------------------------------------------------------- item 5: a full disk

def test_a_full_disk_on_submit_is_a_problem_detail(tmp_path):
    server = LiveServer(tmp_path, chunk_samples=100)

    def small_files() -> None:
        # every file the server process writes is capped (RLIMIT_FSIZE), and a write past
        # the cap fails with EFBIG instead of killing the process: the disk is "full"
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (400_000, 400_000))

    server.preexec_fn = small_files
    server.start()
    try:
        spec = {**SPEC, "name": "f" * 200, "requirements": ["overshoot_pct <= 10"] * 50}
        statuses = []
        with server.client() as c:
            for i in range(400):
                r = c.post(EXECUTE, json={**spec, "seed": i})
                statuses.append(r.status_code)
                if r.status_code != 201:
                    break
        assert r.status_code in (503, 507), (statuses[-3:], r.text[:300], server.log()[-2000:])
        doc = problem(r, r.status_code)
        assert int(r.headers["retry-after"]) > 0 and "retry later" in doc["detail"]
        assert statuses.count(201) >= 1
    finally:
        server.kill()


# --------------------------------------------------------------------------- item 12

def test_the_factory_refuses_an_exposed_bind_without_a_real_token(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIMBAL_MC_")}
    env.update(PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               GIMBAL_MC_DATA_DIR=str(tmp_path / "d"))
    factory = [sys.executable, "-m", "uvicorn", "--factory", "gimbal_mc.service.app:create_app",
               "--port", str(free_port())]
    for extra, extra_env in (([ "--host", "0.0.0.0"], {}), ([f"--host=::"], {}),
                             (["--host", "127.0.0.1"], {"GIMBAL_MC_TOKEN": "   "})):
        proc = subprocess.run(factory + extra, cwd=ROOT, env={**env, **extra_env}, capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode != 0, (extra, proc.stderr[-1000:])
        assert "without a bearer token" in proc.stderr or "whitespace" in proc.stderr, proc.stderr[-1000:]
    assert not (tmp_path / "d").exists()
