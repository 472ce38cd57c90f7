"""The OpenAPI document and the job list against a real server over a queue filled
beforehand: unique operationIds, conformance classes that match the document, ``GET
/jobs`` filtered by processID, status, datetime and duration (OGC API - Processes Part
1), bad values as 422s; a job's seed and its ``finalizing`` phase in the status, the CLI
and the web pages (jobs list and job page, in headless Chromium)."""

from __future__ import annotations

import collections
import subprocess
import sys

import pytest

from playwright.sync_api import expect

from servers import ROOT, LiveServer
from gimbal_mc.jobs.queue import JobQueue, JobStatus
from gimbal_mc.jobs.spec import CampaignSpec

pytestmark = pytest.mark.slow

SPEC = {"name": "listed", "seed": 3, "n_samples": 10, "t_end_s": 5.0, "gains": [0.0],
        "dispersions": {"K_V": {"kind": "uniform", "pct": 10}}}
#: creation times of the five jobs (UTC): 2025-01-01T00:00:00Z and then one hour apart
T0 = 1735689600.0


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A server over a queue filled beforehand: two successful, one failed, one dismissed
    and one running (a worker of another name, whose heartbeat never goes stale here), so
    the server's own worker finds nothing to run and every status stays as set."""
    base = tmp_path_factory.mktemp("openapi")
    # retention far beyond 2025: the purger must not delete the finished jobs dated then
    srv = LiveServer(base, stale_after_s=86400, heartbeat_s=1, result_retention_days=1e6)
    queue = JobQueue(srv.data_dir)
    ids = [queue.submit(CampaignSpec.from_mapping({**SPEC, "name": f"job{i}", "seed": 100 + i,
                                                   "n_samples": 10 + i}))[0].id for i in range(5)]
    for job_id in ids:
        queue.claim("elsewhere")
    for job_id, status in zip(ids, (JobStatus.SUCCESSFUL, JobStatus.SUCCESSFUL, JobStatus.FAILED)):
        queue.finish(job_id, "elsewhere", status, "")
    queue.cancel(ids[3])
    with queue.transaction() as db:
        for i, job_id in enumerate(ids):
            db.execute("UPDATE jobs SET created = ?, started = ?, finished = CASE WHEN finished IS NULL"
                       " THEN NULL ELSE ? END WHERE id = ?",
                       (T0 + 3600 * i, T0 + 3600 * i, T0 + 3600 * i + 60 * (i + 1), job_id))
    # the running job is past its last sample, in the phase its worker reports
    assert queue.set_phase(ids[4], "elsewhere", "finalizing", "finalizing: statistics and report")
    with queue.transaction() as db:
        db.execute("UPDATE jobs SET heartbeat = 1e12, samples_done = samples_total WHERE id = ?", (ids[4],))
    queue.close()
    srv.start()
    yield srv, ids
    srv.kill()


@pytest.fixture(scope="module")
def client(server):
    with server[0].client() as c:
        yield c


def listed(client, **params) -> list[str]:
    r = client.get("/jobs", params=params)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["numberMatched"] == body["numberReturned"] == len(body["jobs"])
    return [j["jobID"] for j in body["jobs"]]


def test_every_operation_id_is_unique(client):
    api = client.get("/openapi.json").json()
    ids = [op["operationId"] for item in api["paths"].values() for method, op in item.items()
           if method in ("get", "head", "post", "put", "patch", "delete", "options")]
    assert ids, "no operations"
    assert [k for k, n in collections.Counter(ids).items() if n > 1] == []
    head = api["paths"]["/jobs/{job_id}/results/{name}"]
    assert head["get"]["operationId"] != head["head"]["operationId"]


def test_conformance_matches_the_document(client):
    api = client.get("/openapi.json").json()
    classes = client.get("/conformance").json()["conformsTo"]
    base = "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/"
    assert {base + c for c in ("core", "json", "job-list", "dismiss")} <= set(classes)
    # oas30 promises an OpenAPI 3.0 document; this one is 3.1, and says so in the landing link
    assert api["openapi"].startswith("3.1.")
    assert base + "oas30" not in classes
    desc = next(link for link in client.get("/").json()["links"] if link["rel"] == "service-desc")
    assert desc["type"].endswith(f"version={'.'.join(api['openapi'].split('.')[:2])}")


def test_status_and_process_filters(server, client):
    _, ids = server
    assert listed(client) == ids[::-1]
    assert listed(client, status="successful") == [ids[1], ids[0]]
    assert listed(client, status=["failed", "running"]) == [ids[4], ids[2]]
    assert listed(client, processID="dispersion-campaign") == ids[::-1]
    assert listed(client, processID=["other", "dispersion-campaign"], status="dismissed") == [ids[3]]
    # an unknown process is no match, not "no filter"
    assert listed(client, processID="no-such-process") == []
    job = client.get(f"/jobs/{ids[0]}").json()
    assert job["seed"] == 100 and job["name"] == "job0" and job["phase"] is None


def test_datetime_and_duration_filters(server, client):
    _, ids = server
    assert listed(client, datetime="2025-01-01T01:00:00Z/2025-01-01T03:00:00Z") == [ids[3], ids[2], ids[1]]
    assert listed(client, datetime="../2025-01-01T00:30:00Z") == [ids[0]]
    assert listed(client, datetime="2025-01-01T03:30:00+00:00/..") == [ids[4]]
    assert listed(client, datetime="2025-01-01T02:00:00Z") == [ids[2]]  # an instant: that second
    # durations 60, 120, 180, 240 s for the finished jobs; the running one since 2025
    assert listed(client, minDuration=100, maxDuration=200) == [ids[2], ids[1]]
    assert listed(client, minDuration=10**6) == [ids[4]]
    r = client.get("/jobs", params={"status": "successful", "limit": 1})
    body = r.json()
    assert body["numberMatched"] == 2 and body["numberReturned"] == 1
    nxt = next(link["href"] for link in body["links"] if link["rel"] == "next")
    assert "status=successful" in nxt and [j["jobID"] for j in client.get(nxt).json()["jobs"]] == [ids[0]]


@pytest.mark.parametrize("params, field", [
    ({"status": "done"}, "query.status"),
    ({"datetime": "yesterday"}, "query.datetime"),
    ({"datetime": "2025-01-02T00:00:00Z/2025-01-01T00:00:00Z"}, "query.datetime"),
    ({"datetime": "a/b/c"}, "query.datetime"),
    ({"minDuration": "-1"}, "query.minDuration"),
    ({"minDuration": "10", "maxDuration": "5"}, "query.maxDuration"),
])
def test_bad_filters_are_422_naming_the_parameter(client, params, field):
    r = client.get("/jobs", params=params)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", r.text
    fields = [e["field"] for e in r.json()["errors"]]
    assert fields and all(f == field or f.startswith(field + ".") for f in fields), fields


# --------------------------------------------------------------------------- seed and phase

def cli(server, *args: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "gimbal_mc.service.cli", *args, "--server", server.url],
                          cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**server.env, "COLUMNS": "200"})  # rich fits its table to the width
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_the_finalizing_phase_in_the_status_and_the_cli(server, client):
    srv, ids = server
    job = client.get(f"/jobs/{ids[4]}").json()  # the fast path's body
    assert job["status"] == "running" and job["phase"] == "finalizing"
    assert job["message"] == "finalizing: statistics and report" and job["seed"] == 104
    listed_job = next(j for j in client.get("/jobs").json()["jobs"] if j["jobID"] == ids[4])
    assert listed_job == job  # the list builds the same document
    out = cli(srv, "status", ids[4])
    assert "finalizing" in dict(line.split(None, 1) for line in out.splitlines() if " " in line)["phase"]
    assert "running/finalizing" in cli(srv, "jobs")


@pytest.mark.browser
def test_the_jobs_list_shows_id_name_seed_n_status_and_created(server, page):
    srv, ids = server
    page.goto(srv.url + "/ui/")
    rows = page.locator("#jobs-table tbody tr")
    expect(rows).to_have_count(5)
    headers = page.locator("#jobs-table thead th").all_inner_texts()
    assert headers[:8] == ["Id", "Name", "Seed", "n", "Status", "Progress", "Samples", "Created"]
    for i, job_id in enumerate(ids):
        row = page.locator(f'#jobs-table tr[data-job-id="{job_id}"]')
        cell = row.locator(".job-id")
        expect(cell).to_have_attribute("title", job_id)  # the full id on hover
        short = cell.inner_text()
        assert short.rstrip("…") == job_id[:len(short.rstrip("…"))] and len(short) < len(job_id)
        expect(row.locator(".job-link")).to_have_text(f"job{i}")
        expect(row.locator(".seed")).to_have_text(str(100 + i))
        expect(row.locator(".n")).to_have_text(str(10 + i))
        expect(row.locator(".created")).to_have_attribute("title", client_iso(T0 + 3600 * i))
    ids_shown = page.locator("#jobs-table .job-id").all_inner_texts()
    assert len(set(ids_shown)) == 5  # the short ids tell the jobs apart
    finalizing = page.locator(f'#jobs-table tr[data-job-id="{ids[4]}"] .status')
    expect(finalizing).to_have_text("running · finalizing")
    expect(finalizing).to_have_attribute("data-phase", "finalizing")
    expect(page.locator(f'#jobs-table tr[data-job-id="{ids[0]}"] .status')).to_have_text("successful")


@pytest.mark.browser
def test_the_job_page_shows_the_phase_and_the_seed(server, page):
    srv, ids = server
    page.goto(f"{srv.url}/ui/jobs/{ids[4]}")
    expect(page.locator("#job-status")).to_have_text("running · finalizing")
    expect(page.locator('#job-details td[data-field="phase"]')).to_have_text("finalizing")
    expect(page.locator('#job-details td[data-field="message"]')).to_have_text("finalizing: statistics and report")
    expect(page.locator('#job-details td[data-field="seed"]')).to_have_text("104")


def client_iso(t: float) -> str:
    from datetime import datetime, timezone

    return datetime.fromtimestamp(t, tz=timezone.utc).isoformat().replace("+00:00", "Z")
