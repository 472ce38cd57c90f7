"""OGC API - Processes jobs: list, status, dismiss, results (Parquet files, the summary as
JSON, the HTML report), plus /health and /metrics.

Result files are looked up in a fixed table of names inside ``JobQueue.job_dir(id)``,
after the id has been checked against the id alphabet: no part of a request path is
ever joined to a file system path, so a download cannot leave the data directory.
"""

from __future__ import annotations

import json
import os
import re
import stat as stat_mod
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, Response

from gimbal_mc.jobs.queue import Job, JobStatus
from gimbal_mc.service.routes import OGC_EXCEPTION, Problem, QueueDep, SupervisorDep, WorkerDep
from gimbal_mc.service.routes.documents import (JOB_ID, OPTIONAL_FILES, PARQUET, PROCESS_ID, RESULT_FILES, SUMMARY_FILES, job_status,
                                                link as _link, status_json)

router = APIRouter()

#: chunk files of an unfinished job (jobs.store.part_path's names)
PART_NAME = re.compile(r"^runs-\d{10}-\d{10}\.parquet$")
FINISHED = (JobStatus.SUCCESSFUL, JobStatus.FAILED, JobStatus.DISMISSED)
#: the largest list offset (SQLite's OFFSET is a signed 64-bit integer; no queue is near it)
MAX_OFFSET = 2**53


def _get_job(queue, job_id: str) -> Job:
    job = queue.get(job_id) if JOB_ID.match(job_id) else None
    if job is None:
        raise Problem(404, f"no job {job_id!r}", title="No such job", type_=OGC_EXCEPTION + "no-such-job")
    return job


# --------------------------------------------------------------------------- jobs

def _instant(text: str, parameter: str) -> float:
    """An RFC 3339 date-time as UTC epoch seconds (no offset: UTC); a 422 naming ``parameter``."""
    from datetime import datetime, timezone

    try:
        value = datetime.fromisoformat(text.strip())
    except ValueError:
        raise _bad_query(parameter, f"{text!r} is not an RFC 3339 date-time (e.g. 2025-01-31T12:00:00Z) "
                                    "nor '..'", "datetime_parsing") from None
    if value.tzinfo is None:
        value = value.replace(tzinfo=timezone.utc)
    return value.timestamp()


def _bad_query(parameter: str, message: str, kind: str, **allowed) -> Problem:
    entry = {"field": f"query.{parameter}", "message": message, "type": kind}
    if allowed:
        entry["allowed"] = allowed
    return Problem(422, f"query.{parameter}: {message}", title="Invalid request", errors=[entry])


def _datetime_range(text: str) -> tuple[float | None, float | None]:
    """OGC's ``datetime``: an instant, or an interval ``start/end`` with either end open
    (``..`` or empty). An instant selects the jobs created within that second (creation
    times have sub-second digits no client could match exactly)."""
    if "/" not in text:
        t = _instant(text, "datetime")
        return t, t + 1.0 - 1e-6 if t == int(t) else t
    start, _, end = text.partition("/")
    if "/" in end:
        raise _bad_query("datetime", f"{text!r} has more than one '/' (allowed: START/END, either '..')",
                         "datetime_interval")
    lo = None if start.strip() in ("", "..") else _instant(start, "datetime")
    hi = None if end.strip() in ("", "..") else _instant(end, "datetime")
    if lo is not None and hi is not None and lo > hi:
        raise _bad_query("datetime", f"the interval {text!r} ends before it starts", "datetime_interval")
    return lo, hi


@router.get("/jobs", summary="Jobs, newest first (paged; filtered as OGC API - Processes Part 1 defines)")
def list_jobs(queue: QueueDep,
              process_ids: list[str] | None = Query(None, alias="processID",
                                                    description="only jobs of these processes (repeatable)"),
              status: list[JobStatus] | None = Query(None, description="only jobs with these statuses (repeatable)"),
              datetime: str | None = Query(None, max_length=200, description="created at an instant, or in an "
                                           "interval START/END (RFC 3339; '..' leaves an end open)"),
              min_duration: int | None = Query(None, alias="minDuration", ge=0, le=MAX_OFFSET,
                                               description="only jobs that ran at least this many seconds"),
              max_duration: int | None = Query(None, alias="maxDuration", ge=0, le=MAX_OFFSET,
                                               description="only jobs that ran at most this many seconds"),
              limit: int = Query(50, ge=1, le=1000), offset: int = Query(0, ge=0, le=MAX_OFFSET)):
    from urllib.parse import urlencode

    from gimbal_mc.jobs.queue import JobFilter

    if min_duration is not None and max_duration is not None and min_duration > max_duration:
        raise _bad_query("maxDuration", f"{max_duration} is below minDuration = {min_duration}", "greater_than_equal",
                         ge=min_duration)
    created_from, created_to = _datetime_range(datetime) if datetime is not None else (None, None)
    where = JobFilter(statuses=None if status is None else tuple(status), created_from=created_from,
                      created_to=created_to, min_duration_s=min_duration, max_duration_s=max_duration)
    if process_ids is not None and PROCESS_ID not in process_ids:
        # this server runs one process: asking only for others selects nothing (never all)
        where = JobFilter(statuses=())
    jobs, matched = queue.page(where, limit=limit, offset=offset)

    filters: list[tuple[str, Any]] = [("processID", p) for p in process_ids or ()]
    filters += [("status", s.value) for s in status or ()]
    filters += [(k, v) for k, v in (("datetime", datetime), ("minDuration", min_duration),
                                    ("maxDuration", max_duration)) if v is not None]

    def page(off: int) -> str:
        return "/jobs?" + urlencode([("limit", limit), ("offset", off), *filters])

    links = [_link(page(offset), "self")]
    if offset + limit < matched:
        links.append(_link(page(offset + limit), "next"))
    if offset > 0:
        links.append(_link(page(max(offset - limit, 0)), "prev"))
    return {"jobs": [job_status(j) for j in jobs], "numberMatched": matched, "numberReturned": len(jobs),
            "links": links}


@router.get("/jobs/{job_id}", summary="A job's status and progress")
async def get_job(queue: QueueDep, job_id: str):
    # the polling hot path runs on the event loop: one indexed WAL read (tens of
    # microseconds, never waiting for a writer) costs less than the two GIL hand-offs
    # of a thread-pool round trip while a campaign's Python code holds the GIL. A found
    # job is normally answered before routing, by service.app.JobStatusFastPath; this
    # route answers the rest (404s) and documents the endpoint
    body = status_json(queue, job_id)
    if body is None:
        raise Problem(404, f"no job {job_id!r}", title="No such job", type_=OGC_EXCEPTION + "no-such-job")
    return Response(body, media_type="application/json")


@router.delete("/jobs/{job_id}", summary="Dismiss a queued or running job (finished chunks are kept)")
def dismiss_job(queue: QueueDep, worker: WorkerDep, job_id: str):
    _get_job(queue, job_id)
    job = queue.cancel(job_id)
    if job is None:
        raise Problem(404, f"no job {job_id!r}", title="No such job", type_=OGC_EXCEPTION + "no-such-job")
    if worker is not None:
        worker.wake()  # heartbeat now: the refused heartbeat stops the job without waiting heartbeat_s
    return job_status(job)


# --------------------------------------------------------------------------- results

def _job_dir(queue, job: Job) -> Path:
    """The job's directory; a 409 if it is not a plain directory of this data directory
    (a symlink put there by someone with access to the disk is not followed)."""
    from gimbal_mc.jobs.queue import InvalidJobId

    try:
        path = queue.job_dir(job.id)
    except InvalidJobId:
        path = None
    if path is None or os.path.islink(path) or \
            (os.path.lexists(path) and os.path.realpath(path) != os.path.join(os.path.realpath(queue.jobs_root), job.id)):
        raise Problem(409, f"job {job.id}: its directory is not a plain directory inside the data directory "
                      "(a symlink?); its files are not served", title="Job directory refused")
    return path


def _inside(path: Path, job_dir: Path) -> bool:
    """True when ``path`` has no symlink between the job directory and itself."""
    rel = os.path.relpath(path, job_dir)
    return os.path.realpath(path) == os.path.join(os.path.realpath(job_dir), rel)


def _part_links(queue, job: Job) -> list[dict[str, str]]:
    parts = _job_dir(queue, job) / "parts"
    names = sorted(p.name for p in parts.glob("runs-*.parquet")) if parts.is_dir() else []
    return [_link(f"/jobs/{job.id}/results/parts/{n}", "item", PARQUET, n) for n in names if PART_NAME.match(n)]


def _require_results(queue, job: Job) -> None:
    if job.status is JobStatus.SUCCESSFUL:
        return
    if job.status in (JobStatus.ACCEPTED, JobStatus.RUNNING):
        raise Problem(404, f"job {job.id} is {job.status.value} ({job.samples_done} of {job.samples_total} "
                      f"samples); results exist once it is successful", title="Results not ready",
                      type_=OGC_EXCEPTION + "result-not-ready")
    raise Problem(409, f"job {job.id} is {job.status.value}: {job.message or 'no message'}; it has no merged "
                  f"results, its finished chunks are listed under 'parts'", title="No results",
                  parts=_part_links(queue, job))


@router.get("/jobs/{job_id}/results", summary="Links to a successful job's result files")
def results(queue: QueueDep, job_id: str):
    job = _get_job(queue, job_id)
    _require_results(queue, job)
    job_dir = _job_dir(queue, job)
    base = f"/jobs/{job.id}/results"
    out = {key: {"href": f"{base}/{name}", "type": media} for key, (name, media) in
           (("runs", RESULT_FILES["runs.parquet"]), ("summary", RESULT_FILES["summary.parquet"]),
            ("sensitivity", RESULT_FILES["sensitivity.parquet"]))}
    # the tidy tables the campaign wrote (compliance needs requirements, prediction_error a prediction)
    for kind, name in SUMMARY_FILES.items():
        if _regular_file(job_dir / name, job_dir):
            out[f"summary_{kind}"] = {"href": f"{base}/{name}", "type": PARQUET}
    for key, name in OPTIONAL_FILES.items():
        if _regular_file(job_dir / name, job_dir):
            out[key] = {"href": f"{base}/{name}", "type": RESULT_FILES[name][1]}
    out["summary_json"] = {"href": f"{base}/summary", "type": "application/json"}
    out["report"] = {"href": f"/jobs/{job.id}/report", "type": "text/html"}
    return out


def _regular_file(path: Path, job_dir: Path) -> bool:
    """A plain file inside the job directory, reached through no symlink."""
    try:
        return stat_mod.S_ISREG(os.lstat(path).st_mode) and _inside(path, job_dir)
    except OSError:
        return False


def _verdict(job_dir: Path, summary: Path) -> Any:
    """The campaign's verdict: verdict.json, else the summary's ``gimbal_mc.verdict``
    metadata (the same text), else None (a campaign from before verdicts)."""
    path = job_dir / "verdict.json"
    if _regular_file(path, job_dir):
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
        with os.fdopen(fd, "rb") as f:
            return json.loads(f.read())
    import pyarrow.parquet as pq

    meta = pq.read_schema(summary).metadata or {}
    text = meta.get(b"gimbal_mc.verdict")
    return None if text is None else json.loads(text)


@router.get("/jobs/{job_id}/results/summary",
            summary="summary.parquet as JSON records (NaN as null), with the campaign's verdict")
def summary_json(queue: QueueDep, job_id: str):
    import pandas as pd

    from gimbal_mc.jobs.jsonable import to_jsonable

    job = _get_job(queue, job_id)
    _require_results(queue, job)
    job_dir = _job_dir(queue, job)
    path = job_dir / "summary.parquet"
    if not _regular_file(path, job_dir):
        raise Problem(404, f"job {job.id} has no summary.parquet", title="No such result")
    return {"jobID": job.id, "verdict": to_jsonable(_verdict(job_dir, path)),
            "records": to_jsonable(pd.read_parquet(path).to_dict("records"))}


def _file(request: Request, path: Path, media_type: str, filename: str | None = None) -> Response:
    """``path`` with ETag/Last-Modified; If-None-Match -> 304; Range and If-Range -> 206/416
    (Starlette's FileResponse). The files are written once, atomically, so the stat
    taken here describes the bytes that are sent."""
    job_dir = path.parents[1] if path.parent.name == "parts" else path.parent
    try:
        # lstat and O_NOFOLLOW: a symlink in place of a result is never followed (it could
        # point anywhere on the disk); the realpath check covers a symlinked parts/
        st = os.lstat(path)
        if stat_mod.S_ISREG(st.st_mode) and _inside(path, job_dir):
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
            try:
                st = os.fstat(fd)
            finally:
                os.close(fd)
        else:
            st = None
    except (FileNotFoundError, NotADirectoryError):
        st = None
    except OSError:  # ELOOP: it became a symlink meanwhile
        st = None
    if st is None or not stat_mod.S_ISREG(st.st_mode):
        raise Problem(404, f"{path.name} does not exist for this job", title="No such result")
    response = FileResponse(path, media_type=media_type, stat_result=st, filename=filename)
    etag = response.headers["etag"]
    wanted = request.headers.get("if-none-match")
    if wanted is not None:
        tags = {t.strip().removeprefix("W/") for t in wanted.split(",")}
        if etag in tags or "*" in tags:
            return Response(status_code=304, headers={"ETag": etag,
                                                      "Last-Modified": response.headers["last-modified"]})
    _check_range(request, response, st.st_size)
    return response


def _check_range(request: Request, response: FileResponse, size: int) -> None:
    """A Range header FileResponse would refuse, refused here first as a problem detail
    (Starlette answers those in plain text). The same parser, so the same decisions."""
    from starlette.responses import MalformedRangeHeader, RangeNotSatisfiable

    http_range = request.headers.get("range")
    if http_range is None or request.method not in ("GET", "HEAD"):
        return
    if_range = request.headers.get("if-range")
    if if_range is not None and not response._should_use_range(if_range):
        return
    try:
        FileResponse._parse_range_header(http_range, size)
    except MalformedRangeHeader as exc:
        raise Problem(400, f"Range: {exc.content or 'malformed'} (allowed: bytes=START-END within 0..{size - 1})",
                      title="Malformed Range", errors=[{"field": "Range", "message": str(exc.content),
                                                        "type": "range"}]) from None
    except RangeNotSatisfiable:
        raise Problem(416, f"Range: {http_range!r} starts beyond the end of the file ({size} bytes)",
                      title="Range not satisfiable", headers={"Content-Range": f"bytes */{size}"},
                      errors=[{"field": "Range", "message": f"the file has {size} bytes", "type": "range",
                               "allowed": {"lt": size}}]) from None


@router.get("/jobs/{job_id}/results/parts/{name}", summary="One finished chunk of an unfinished job", operation_id="getPartFile")
@router.head("/jobs/{job_id}/results/parts/{name}", summary="One finished chunk of an unfinished job (headers only)", operation_id="headPartFile")
def part_file(request: Request, queue: QueueDep, job_id: str, name: str):
    job = _get_job(queue, job_id)
    if not PART_NAME.match(name):
        raise Problem(404, f"no result {name!r}", title="No such result")
    return _file(request, _job_dir(queue, job) / "parts" / name, PARQUET, filename=name)


@router.get("/jobs/{job_id}/results/{name}", summary="A result file (runs, summary, sensitivity, trajectories or a tidy summary table as Parquet; spec.json, verdict.json)", operation_id="getResultFile")
@router.head("/jobs/{job_id}/results/{name}", summary="A result file (headers only)", operation_id="headResultFile")
def result_file(request: Request, queue: QueueDep, job_id: str, name: str):
    job = _get_job(queue, job_id)
    if name not in RESULT_FILES:
        raise Problem(404, f"no result {name!r} (allowed: {', '.join(RESULT_FILES)}, summary)",
                      title="No such result")
    _require_results(queue, job)
    fname, media = RESULT_FILES[name]
    return _file(request, _job_dir(queue, job) / fname, media, filename=f"{job.id}-{fname}")


@router.get("/jobs/{job_id}/report", summary="The campaign's HTML report", operation_id="getReport")
@router.head("/jobs/{job_id}/report", summary="The campaign's HTML report (headers only)", operation_id="headReport")
def report(request: Request, queue: QueueDep, job_id: str):
    job = _get_job(queue, job_id)
    _require_results(queue, job)
    return _file(request, _job_dir(queue, job) / "report.html", "text/html; charset=utf-8")


# --------------------------------------------------------------------------- operations

@router.get("/health", summary="Liveness (no token needed); 503 while the worker is down")
def health(queue: QueueDep, worker: WorkerDep, supervisor: SupervisorDep):
    counts = queue.counts()
    alive = worker is not None and getattr(worker, "is_alive", lambda: True)()
    body = {"status": "ok", "worker": None if worker is None else ("running" if alive else "stopped"),
            "jobs": {s.value: counts.get(s, 0) for s in JobStatus}}
    if supervisor is not None:
        body["worker_restarts"] = supervisor.restarts
    if worker is not None and not alive:
        # the supervisor restarts it within a heartbeat plus its backoff; until then no job runs
        body["status"] = "degraded"
        body["worker"] = "restarting" if supervisor is not None else "stopped"
        return JSONResponse(body, status_code=503)
    return body


class _QueueCollector:
    """The service's gauges, read from the queue and the worker at scrape time: a
    registry per request holds nothing between scrapes, so several workers of one
    process (tests, two apps) never share a value."""

    def __init__(self, counts: dict, rate: float):
        self.counts, self.rate = counts, rate

    def collect(self):
        from prometheus_client.core import GaugeMetricFamily

        jobs = GaugeMetricFamily("gimbal_mc_jobs", "Jobs in the queue database by status.", labels=["status"])
        for s in JobStatus:
            jobs.add_metric([s.value], self.counts.get(s, 0))
        yield jobs
        yield GaugeMetricFamily("gimbal_mc_queue_depth", "Jobs accepted and waiting for a worker.",
                                value=self.counts.get(JobStatus.ACCEPTED, 0))
        yield GaugeMetricFamily("gimbal_mc_running_jobs", "Jobs running now.",
                                value=self.counts.get(JobStatus.RUNNING, 0))
        yield GaugeMetricFamily("gimbal_mc_samples_per_second",
                                "Samples simulated per second by this server's worker, recently.", value=self.rate)


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
def metrics(queue: QueueDep, worker: WorkerDep):
    from prometheus_client import CollectorRegistry, generate_latest

    rate = float(worker.samples_per_second()) if worker is not None else 0.0
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_QueueCollector(queue.counts(), rate))
    # the 0.0.4 text format, as before (prometheus_client's newer default names 1.0.0,
    # which only changes the escaping of names this exposition does not use)
    return Response(generate_latest(registry), media_type="text/plain; version=0.0.4; charset=utf-8")
