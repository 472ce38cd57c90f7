"""The REST API against a real uvicorn server on loopback: the OGC documents, a campaign
submitted, polled and downloaded (equal to the CLI's ``gimbal-mc run``), Range and
ETag, cancel, invalid input, paging, the bearer token and path traversal."""

from __future__ import annotations

import http.client
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest

from servers import ROOT, finished, wait_for
from gimbal_mc.jobs.spec import CampaignSpec

pytestmark = pytest.mark.slow

EXECUTE = "/processes/dispersion-campaign/execution"
PARQUET = "application/vnd.apache.parquet"
FILES = ("runs.parquet", "summary.parquet", "sensitivity.parquet")
SPEC = {
    "name": "api-small", "seed": 5, "n_samples": 24, "t_end_s": 30.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25},
                    "sigma": {"kind": "uniform", "pct": 25}},
    "requirements": ["overshoot_pct <= 12"],
}
#: long enough (tens of seconds) that it is still running when it is dismissed
LONG_SPEC = {**SPEC, "name": "api-long", "n_samples": 20_000, "t_end_s": 150.0}


@pytest.fixture(scope="module")
def client(live_server):
    with live_server.client() as c:
        yield c


@pytest.fixture(scope="module")
def done_job(live_server, client):
    """SPEC submitted through the API and run to the end: (status document, Location header)."""
    r = client.post(EXECUTE, json=SPEC)
    assert r.status_code == 201, r.text
    job = wait_for(client, r.json()["jobID"], finished)
    assert job["status"] == "successful", (job, live_server.log())
    return job, r.headers["location"]


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """The same spec through ``gimbal-mc run`` (another process, another chunk size)."""
    base = tmp_path_factory.mktemp("cli_run")
    (base / "spec.json").write_text(json.dumps(SPEC))
    proc = subprocess.run([sys.executable, "-m", "gimbal_mc.service.cli", "run", str(base / "spec.json"), "--out",
                           str(base / "out"), "--chunk", "7", "--quiet"], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return base / "out"


def raw_get(server, target: str) -> tuple[int, bytes]:
    """GET with the request target sent byte for byte (httpx would normalise dot segments)."""
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        conn.request("GET", target, headers=server.headers())
        response = conn.getresponse()
        return response.status, response.read()
    finally:
        conn.close()


# --------------------------------------------------------------------------- documents

def test_landing_page_json_and_html(client):
    doc = client.get("/").json()
    rels = {link["rel"] for link in doc["links"]}
    assert {"self", "service-desc", "service-doc", "http://www.opengis.net/def/rel/ogc/1.0/processes",
            "http://www.opengis.net/def/rel/ogc/1.0/job-list"} <= rels
    html = client.get("/", headers={"Accept": "text/html,application/xhtml+xml,*/*;q=0.8"})
    assert html.status_code == 200 and html.headers["content-type"].startswith("text/html")
    assert "<html" in html.text.lower()
    # an API client that also accepts HTML at a lower weight still gets JSON
    assert client.get("/", headers={"Accept": "application/json, text/html;q=0.5"}).json()["links"]


def test_process_list_and_description_carry_the_spec_schema(client):
    processes = client.get("/processes").json()["processes"]
    assert [p["id"] for p in processes] == ["dispersion-campaign"]
    desc = client.get("/processes/dispersion-campaign").json()
    schema = CampaignSpec.model_json_schema()
    assert desc["specSchema"] == schema
    assert set(desc["inputs"]) == set(schema["properties"])
    assert desc["inputs"]["name"]["minOccurs"] == 1 and desc["inputs"]["gains"]["minOccurs"] == 0
    assert set(desc["outputs"]) == {"runs", "summary", "sensitivity"}
    api = client.get("/openapi.json").json()
    assert EXECUTE in api["paths"] and "/jobs/{job_id}/results/{name}" in api["paths"]
    assert api["components"]["schemas"]["CampaignSpec"]["properties"].keys() == schema["properties"].keys()
    assert client.get("/docs").status_code == 200


# --------------------------------------------------------------------------- a campaign end to end

def test_submit_poll_download_equals_cli_run(live_server, client, done_job, cli_run, tmp_path):
    job, location = done_job
    assert location == f"/jobs/{job['jobID']}"
    assert job["progress"] == 100 and job["samples_done"] == job["samples_total"] == 24
    assert job["created"] <= job["started"] <= job["finished"] <= job["updated"]
    rels = {link["rel"] for link in job["links"]}
    assert {"self", "http://www.opengis.net/def/rel/ogc/1.0/results"} <= rels
    results = client.get(f"/jobs/{job['jobID']}/results").json()
    for name in FILES:
        key = name.removesuffix(".parquet")
        r = client.get(results[key]["href"])
        assert r.status_code == 200 and r.headers["content-type"] == PARQUET
        (tmp_path / name).write_bytes(r.content)
        served, cli = pq.read_table(tmp_path / name), pq.read_table(cli_run / name)
        assert served.equals(cli), name
        if served.schema.metadata == cli.schema.metadata:  # same spec and version: same bytes
            assert (tmp_path / name).read_bytes() == (cli_run / name).read_bytes(), name
    runs = pq.read_table(tmp_path / "runs.parquet").to_pandas()
    assert sorted(runs["sample"].unique()) == list(range(24)) and len(runs) == 48


def test_a_finishing_job_shows_its_finalizing_phase(client):
    """The seconds of statistics and report after the last sample are visible as such:
    status running (OGC has no other), phase finalizing, a message saying what it does."""
    job_id = client.post(EXECUTE, json={**SPEC, "name": "api-phase"}).json()["jobID"]
    seen = []
    job = wait_for(client, job_id, lambda j: seen.append(j) or finished(j), poll=0.01)
    assert job["status"] == "successful" and job["phase"] is None
    finalizing = [j for j in seen if j["phase"] is not None]
    assert finalizing, [(j["status"], j["samples_done"]) for j in seen]
    for j in finalizing:
        assert j["status"] == "running" and j["phase"] == "finalizing"
        assert j["message"] == "finalizing: statistics and report" and j["samples_done"] == j["samples_total"]


def test_tidy_summaries_and_the_verdict_are_served(client, done_job, cli_run, tmp_path):
    job, _ = done_job
    results = client.get(f"/jobs/{job['jobID']}/results").json()
    written = sorted(p.name for p in cli_run.glob("summary_*.parquet"))
    # SPEC has requirements but no prediction: compliance is there, prediction_error is not
    assert "summary_compliance.parquet" in written and "summary_prediction_error.parquet" not in written
    assert sorted(k for k in results if k.startswith("summary_") and k != "summary_json") == \
        sorted(n.removesuffix(".parquet") for n in written)
    for name in written:
        r = client.get(results[name.removesuffix(".parquet")]["href"])
        assert r.status_code == 200 and r.headers["content-type"] == PARQUET, name
        (tmp_path / name).write_bytes(r.content)
        assert pq.read_table(tmp_path / name).equals(pq.read_table(cli_run / name)), name
    missing = client.get(f"/jobs/{job['jobID']}/results/summary_prediction_error.parquet")
    assert missing.status_code == 404
    verdict = client.get(f"/jobs/{job['jobID']}/results/summary").json()["verdict"]
    assert verdict == json.loads((cli_run / "verdict.json").read_text())
    assert verdict["sentences"] and verdict["metric"]
    meta = pq.read_schema(cli_run / "summary_paired.parquet").metadata
    assert json.loads(meta[b"gimbal_mc.verdict"]) == verdict


def test_summary_json_matches_the_parquet(client, done_job, cli_run):
    job, _ = done_job
    records = client.get(f"/jobs/{job['jobID']}/results/summary").json()["records"]
    table = pd.read_parquet(cli_run / "summary.parquet")
    assert len(records) == len(table)
    for rec, (_, row) in zip(records, table.iterrows()):
        for col, value in row.items():
            if value is None or (not isinstance(value, str) and pd.isna(value)):
                assert rec[col] is None, col  # NaN -> null: the body is strict JSON
            elif isinstance(value, str):
                assert rec[col] == value, col
            else:
                assert rec[col] == float(value), col  # the same double, not a rounded one


def test_report_is_served_as_html(client, done_job):
    job, _ = done_job
    r = client.get(f"/jobs/{job['jobID']}/report")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "<html" in r.text.lower() and SPEC["name"] in r.text


def test_range_and_etag(client, done_job):
    job, _ = done_job
    url = f"/jobs/{job['jobID']}/results/runs.parquet"
    full = client.get(url)
    body, etag = full.content, full.headers["etag"]
    assert full.headers["accept-ranges"] == "bytes"
    part = client.get(url, headers={"Range": "bytes=100-299"})
    assert part.status_code == 206 and part.content == body[100:300]
    assert part.headers["content-range"] == f"bytes 100-299/{len(body)}"
    tail = client.get(url, headers={"Range": "bytes=-8"})
    assert tail.status_code == 206 and tail.content == body[-8:] and tail.content.endswith(b"PAR1")
    assert client.get(url, headers={"Range": f"bytes={len(body) + 10}-"}).status_code == 416
    assert client.get(url, headers={"If-None-Match": etag}).status_code == 304
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200
    # If-Range with the current ETag honours the range; with a stale one sends the whole file
    assert client.get(url, headers={"Range": "bytes=0-3", "If-Range": etag}).content == b"PAR1"
    assert client.get(url, headers={"Range": "bytes=0-3", "If-Range": '"stale"'}).content == body
    head = client.head(url)
    assert head.status_code == 200 and int(head.headers["content-length"]) == len(body) and not head.content


def test_metrics_and_health(live_server, client, done_job):
    from prometheus_client.parser import text_string_to_metric_families

    r = client.get("/metrics")
    assert r.headers["content-type"].startswith("text/plain; version=0.0.4")
    families = {f.name: f for f in text_string_to_metric_families(r.text)}
    assert set(families) == {"gimbal_mc_jobs", "gimbal_mc_queue_depth", "gimbal_mc_running_jobs",
                             "gimbal_mc_samples_per_second"}
    assert all(f.type == "gauge" and f.documentation for f in families.values())
    by_status = {s.labels["status"]: s.value for s in families["gimbal_mc_jobs"].samples}
    health = client.get("/health").json()["jobs"]
    assert by_status.keys() == health.keys() and by_status["successful"] >= 1
    assert families["gimbal_mc_queue_depth"].samples[0].value == by_status["accepted"]
    assert families["gimbal_mc_running_jobs"].samples[0].value == by_status["running"]
    assert families["gimbal_mc_samples_per_second"].samples[0].value >= 0
    assert client.get("/health").json()["status"] == "ok"


# --------------------------------------------------------------------------- cancel

def test_cancel_a_running_job_keeps_its_finished_chunks(live_server, client, done_job):
    job = client.post(EXECUTE, json=LONG_SPEC).json()
    job = wait_for(client, job["jobID"], lambda j: j["status"] == "running" and j["samples_done"] > 0, poll=0.05)
    r = client.delete(f"/jobs/{job['jobID']}")
    assert r.status_code == 200 and r.json()["status"] == "dismissed"
    # the worker stops after the chunk in flight: no job runs, the next one is served
    wait_for(client, job["jobID"], lambda j: "gimbal_mc_running_jobs 0" in client.get("/metrics").text)
    dismissed = client.get(f"/jobs/{job['jobID']}").json()
    assert dismissed["status"] == "dismissed" and 0 < dismissed["samples_done"] < LONG_SPEC["n_samples"]
    r = client.get(f"/jobs/{job['jobID']}/results")
    assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
    parts = r.json()["parts"]
    assert parts, "the finished chunks are listed"
    rows = 0
    for link in parts:
        chunk = pq.read_table(io.BytesIO(client.get(link["href"]).raise_for_status().content))
        rows += chunk.num_rows
    assert rows >= 2 * dismissed["samples_done"]  # two gains per sample; heartbeats may lag a chunk
    assert client.get(f"/jobs/{job['jobID']}/results/runs.parquet").status_code == 409
    again = client.delete(f"/jobs/{job['jobID']}")
    assert again.status_code == 200 and again.json()["status"] == "dismissed"


def test_cancel_a_queued_job(live_server, client):
    # priority -100 behind nothing else: dismissing it at once may race the worker, so
    # accept either a queued or a just-started job being dismissed
    job = client.post(EXECUTE, json={**LONG_SPEC, "name": "queued"}, params={"priority": -100}).json()
    r = client.delete(f"/jobs/{job['jobID']}")
    assert r.json()["status"] == "dismissed"
    assert client.get(f"/jobs/{job['jobID']}").json()["status"] == "dismissed"


# --------------------------------------------------------------------------- bad input

def problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    doc = r.json()
    assert doc["status"] == status and doc["title"] and doc["detail"] and doc["type"]
    return doc


def test_invalid_specs_are_422_naming_the_field(client):
    doc = problem(client.post(EXECUTE, json={**SPEC, "n_samples": 0}), 422)
    assert [e["field"] for e in doc["errors"]] == ["n_samples"]
    assert "greater than or equal to 1" in doc["errors"][0]["message"] and doc["errors"][0]["allowed"] == {"ge": 1}
    doc = problem(client.post(EXECUTE, json={**SPEC, "t_end_s": -1}), 422)
    assert doc["errors"][0]["field"] == "t_end_s" and "greater than 0" in doc["detail"]
    doc = problem(client.post(EXECUTE, json={**SPEC, "dispersions": {"K_V": {"kind": "uniform", "pct": -5}}}), 422)
    assert doc["errors"][0]["field"].startswith("dispersions.K_V") and doc["errors"][0]["field"].endswith("pct")
    doc = problem(client.post(EXECUTE, json={**SPEC, "colour": "red"}), 422)
    assert doc["errors"][0]["field"] == "colour"
    doc = problem(client.post(EXECUTE, json={**SPEC, "gains": [50.0]}), 422)
    assert doc["errors"][0]["field"] == "gains" and "must include 0" in doc["detail"]
    # the server's own limit (max_samples_per_job = 50000), with the allowed range
    doc = problem(client.post(EXECUTE, json={**SPEC, "n_samples": 60_000}), 422)
    assert doc["errors"][0]["field"] == "n_samples" and "1..50000" in doc["detail"]
    # OGC's {"inputs": ...} wrapper is validated the same way
    doc = problem(client.post(EXECUTE, json={"inputs": {**SPEC, "seed": -1}}), 422)
    assert doc["errors"][0]["field"] == "seed"


def test_malformed_and_oversized_bodies(client):
    problem(client.post(EXECUTE, content=b"{not json", headers={"Content-Type": "application/json"}), 400)
    problem(client.post(EXECUTE, json=[1, 2]), 422)
    big = {**SPEC, "name": "x" * 100, "options": {"pad": "y" * 70_000}}  # max_body_bytes = 65536
    doc = problem(client.post(EXECUTE, json=big), 413)
    assert "65536" in doc["detail"]

    def chunked():
        yield json.dumps(big).encode()
    problem(client.post(EXECUTE, content=chunked(), headers={"Content-Type": "application/json"}), 413)


def test_ogc_inputs_wrapper_and_idempotency_key(client):
    spec = {**SPEC, "name": "idem", "n_samples": 4}
    first = client.post(EXECUTE, json={"inputs": spec}, headers={"Idempotency-Key": "key-1"})
    assert first.status_code == 201
    replay = client.post(EXECUTE, json=spec, headers={"Idempotency-Key": "key-1"})
    assert replay.status_code == 200 and replay.json()["jobID"] == first.json()["jobID"]
    assert replay.headers["location"] == f"/jobs/{first.json()['jobID']}"
    doc = problem(client.post(EXECUTE, json={**spec, "seed": 6}, headers={"Idempotency-Key": "key-1"}), 422)
    assert doc["errors"][0]["field"] == "Idempotency-Key"
    other = client.post(EXECUTE, json=spec, headers={"Idempotency-Key": "key-2"})
    assert other.status_code == 201 and other.json()["jobID"] != first.json()["jobID"]


def test_job_status_is_the_listed_document(client, done_job):
    """GET /jobs/{id} is answered ahead of the router (service.app.JobStatusFastPath):
    the same document as the job list's entry, as JSON; a query string is ignored and
    another method is still the router's 405."""
    job_id = done_job[0]["jobID"]
    r = client.get(f"/jobs/{job_id}", params={"unused": "1"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert int(r.headers["content-length"]) == len(r.content)
    listed = [j for j in client.get("/jobs", params={"limit": 1000}).json()["jobs"] if j["jobID"] == job_id]
    assert r.json() == listed[0]
    assert client.put(f"/jobs/{job_id}").status_code == 405


def test_unknown_job_is_404(client):
    for path in ("/jobs/AAAAAAAAAAAAAAAAAAAAAA", "/jobs/AAAAAAAAAAAAAAAAAAAAAA/results",
                 "/jobs/AAAAAAAAAAAAAAAAAAAAAA/results/runs.parquet", "/jobs/AAAAAAAAAAAAAAAAAAAAAA/report"):
        doc = problem(client.get(path), 404)
        assert "AAAAAAAAAAAAAAAAAAAAAA" in doc["detail"]
    problem(client.delete("/jobs/AAAAAAAAAAAAAAAAAAAAAA"), 404)


def test_results_of_an_unfinished_job_are_404_with_a_reason(client):
    job = client.post(EXECUTE, json={**LONG_SPEC, "name": "not-yet"}, params={"priority": -100}).json()
    try:
        doc = problem(client.get(f"/jobs/{job['jobID']}/results/runs.parquet"), 404)
        assert "result-not-ready" in doc["type"] and "successful" in doc["detail"]
    finally:
        client.delete(f"/jobs/{job['jobID']}")


def test_job_list_pages_and_filters(client, done_job):
    total = client.get("/jobs").json()["numberMatched"]
    assert total >= 3
    seen, url = [], "/jobs?limit=2"
    while url:
        page = client.get(url).json()
        assert page["numberReturned"] == len(page["jobs"]) <= 2
        seen += [j["jobID"] for j in page["jobs"]]
        links = {link["rel"]: link["href"] for link in page["links"]}
        if "prev" in links:
            assert client.get(links["prev"]).json()["jobs"]
        url = links.get("next")
    assert len(seen) == len(set(seen)) == total  # every job once, newest first
    created = [client.get(f"/jobs/{i}").json()["created"] for i in seen]
    assert created == sorted(created, reverse=True)
    ok = client.get("/jobs", params={"status": "successful"}).json()
    assert ok["jobs"] and {j["status"] for j in ok["jobs"]} == {"successful"}
    assert done_job[0]["jobID"] in {j["jobID"] for j in ok["jobs"]}
    assert problem(client.get("/jobs", params={"status": "done"}), 422)["errors"][0]["field"] == "query.status"
    assert problem(client.get("/jobs", params={"limit": 0}), 422)["errors"][0]["field"] == "query.limit"


# --------------------------------------------------------------------------- security

def test_result_paths_cannot_escape_the_data_directory(live_server, done_job):
    job_id = done_job[0]["jobID"]
    (live_server.data_dir / "secret.txt").write_text("SECRET")
    attempts = [
        "/jobs/..%2F..%2Fqueue.sqlite3/results/runs.parquet",
        "/jobs/..%2F../results/runs.parquet",
        "/jobs/..%2Fqueue.sqlite3",
        "/jobs/%2e%2e/results/runs.parquet",
        f"/jobs/{job_id}/results/..%2Fqueue.sqlite3",
        f"/jobs/{job_id}/results/..%2F..%2Fqueue.sqlite3",
        f"/jobs/{job_id}/results/..%2F..%2Fsecret.txt",
        f"/jobs/{job_id}/results/%2e%2e%2f%2e%2e%2fsecret.txt",
        f"/jobs/{job_id}/results/parts",  # a folder of the job directory, not a result file
        f"/jobs/{job_id}/results/report.html.part",  # a name that is not among the results
        f"/jobs/{job_id}/results/parts/..%2F..%2F..%2Fqueue.sqlite3",
        f"/jobs/{job_id}/results/parts/..%2Fspec.json",
        f"/jobs/{job_id}/results/runs.parquet%00.txt",
        f"/jobs/{job_id}/report/..%2F..%2Fsecret.txt",
        f"/jobs/..%2F{job_id}/results/runs.parquet",
        f"/jobs/{job_id}%2F..%2F..%2Fsecret.txt/results/runs.parquet",
        f"/jobs/{job_id}/../../secret.txt",
    ]
    for target in attempts:
        status, body = raw_get(live_server, target)
        assert status in (400, 404), (target, status)
        assert b"SQLite format 3" not in body and b"SECRET" not in body and not body.startswith(b"PAR1"), target
    assert raw_get(live_server, f"/jobs/{job_id}/results/runs.parquet")[1].startswith(b"PAR1")


def test_bearer_token_queue_limit_and_retention(server_factory):
    """One server with a token, room for one queued job and a retention of ~1 s; its
    worker is a thread of the server process (the other servers' is a child process)."""
    server = server_factory(token="s3cret-token", max_queued_jobs=1, result_retention_days=1 / 86400,
                            purge_interval_s=0.3, chunk_samples=200, worker_process=False)
    import httpx

    assert httpx.get(server.url + "/health").status_code == 200  # the liveness probe stays open
    for path in ("/", "/jobs", "/processes", "/metrics", "/openapi.json", "/jobs/AAAAAAAAAAAAAAAAAAAAAA"):
        r = httpx.get(server.url + path)
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json", path
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert httpx.get(server.url + "/jobs", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert httpx.get(server.url + "/jobs", headers={"Authorization": "Basic czNjcmV0"}).status_code == 401
    assert httpx.post(server.url + EXECUTE, json=SPEC).status_code == 401
    with server.client() as c:
        assert c.get("/jobs").status_code == 200
        assert c.post(EXECUTE, json={**SPEC, "n_samples": 0}).status_code == 422

        # queue limit: one job runs, one waits, the next is refused with Retry-After
        running = c.post(EXECUTE, json=LONG_SPEC).json()["jobID"]
        wait_for(c, running, lambda j: j["status"] == "running")
        # a job that exists is no exception to the token (its status is answered before routing)
        r = httpx.get(f"{server.url}/jobs/{running}")
        assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json"
        queued = c.post(EXECUTE, json={**LONG_SPEC, "name": "second"}).json()["jobID"]
        doc = problem(c.post(EXECUTE, json={**LONG_SPEC, "name": "third"}), 429)
        assert "max_queued = 1" in doc["detail"]
        assert int(c.post(EXECUTE, json=SPEC).headers["retry-after"]) > 0
        for job_id in (queued, running):
            c.delete(f"/jobs/{job_id}")

        # retention: a finished job and its directory go once older than the retention
        small = c.post(EXECUTE, json={**SPEC, "n_samples": 4}).json()["jobID"]
        wait_for(c, small, lambda j: j["status"] == "successful")
        # the purge deletes the row, then the directory (a crash between leaves only orphan
        # files), so a 404 may precede the directory's removal by the rmtree's duration
        small_dir = server.data_dir / "jobs" / small
        deadline = time.monotonic() + 30
        while ((c.get(f"/jobs/{small}").status_code != 404 or small_dir.exists())
               and time.monotonic() < deadline):
            time.sleep(0.2)
        assert c.get(f"/jobs/{small}").status_code == 404
        assert not small_dir.exists()
        assert c.get(f"/jobs/{running}").status_code == 404  # dismissed jobs are purged too


def test_serve_refuses_a_public_address_without_a_token(tmp_path, monkeypatch, capsys):
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIMBAL_MC_")}
    proc = subprocess.run([sys.executable, "-m", "gimbal_mc.service.cli", "serve", "--host", "0.0.0.0", "--port", "0",
                           "--data-dir", str(tmp_path / "d")], cwd=ROOT, capture_output=True, text=True,
                          env={**env, "PYTHONPATH": str(ROOT)}, timeout=60)
    assert proc.returncode == 2
    assert "without a bearer token" in proc.stderr and "GIMBAL_MC_TOKEN" in proc.stderr
    assert "Traceback" not in proc.stderr and not Path(tmp_path / "d").exists()
    from gimbal_mc.service.cli import main

    monkeypatch.delenv("GIMBAL_MC_TOKEN", raising=False)
    for host in ("::", "192.0.2.10", "gimbal.example.org"):
        assert main(["serve", "--host", host, "--data-dir", str(tmp_path / "d")]) == 2
        assert "without a bearer token" in capsys.readouterr().err
    assert not Path(tmp_path / "d").exists()


def test_a_misspelt_field_or_parameter_gets_did_you_mean(client):
    """The CLI's wording (jobs.spec_errors, one implementation): the field once, and the
    closest known name."""
    for body, field, suggestion in (
            ({**SPEC, "n_sampels": 10}, "n_sampels", "n_samples"),
            ({**SPEC, "dispersions": {"T_CC": {"kind": "uniform", "pct": 25}}}, "dispersions.T_CC", "dispersions.T_C")):
        r = client.post(EXECUTE, json=body)
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
        doc = r.json()
        entry = next(e for e in doc["errors"] if e["field"] == field)
        assert entry["suggestion"] == suggestion and f"did you mean {suggestion!r}" in entry["message"]
        assert doc["detail"].count(field + ":") == 1, doc["detail"]
        assert field + ":" not in entry["message"]  # the message does not repeat the field
