"""The JSON documents the routes answer with, built from jobs.queue records.

Both ``routes.processes`` (the created job's status) and ``routes.jobs`` (status, list,
results) build them, and ``service.app.JobStatusFastPath`` encodes the status body
itself; so they live here, below both route modules, and no route module imports
another.
"""

from __future__ import annotations

import json
import re
from typing import Any

from gimbal_mc.jobs.queue import Job, JobStatus
from gimbal_mc.jobs.store import SUMMARY_KINDS

PROCESS_ID = "dispersion-campaign"
PARQUET = "application/vnd.apache.parquet"
#: ids the queue hands out are token_urlsafe: this alphabet, and never long
JOB_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: the downloadable files of a finished job: URL name -> (file in the job dir, media type).
#: The tidy summary tables (jobs.run.write_statistics) are the summary's long-format views,
#: one file per analysis, for tools that read one table at a time.
RESULT_FILES = {
    "runs.parquet": ("runs.parquet", PARQUET),
    "summary.parquet": ("summary.parquet", PARQUET),
    "sensitivity.parquet": ("sensitivity.parquet", PARQUET),
    **{f"summary_{k}.parquet": (f"summary_{k}.parquet", PARQUET) for k in SUMMARY_KINDS},
    # the report's trajectories, the spec the job ran and its verdict: a fetched directory is
    # then a complete campaign directory (gimbal-mc summarize/report work on it)
    "trajectories.parquet": ("trajectories.parquet", PARQUET),
    "spec.json": ("spec.json", "application/json"),
    "verdict.json": ("verdict.json", "application/json"),
}
#: result files a campaign may or may not write, linked only when present
OPTIONAL_FILES = {"trajectories": "trajectories.parquet", "spec": "spec.json", "verdict": "verdict.json"}
#: the tidy summary tables' URL names, by kind (a campaign writes those its spec asks for)
SUMMARY_FILES = {k: f"summary_{k}.parquet" for k in SUMMARY_KINDS}


def link(href: str, rel: str, type_: str = "application/json", title: str | None = None) -> dict[str, str]:
    out = {"href": href, "rel": rel, "type": type_}
    if title:
        out["title"] = title
    return out


def iso(value) -> str | None:
    return None if value is None else value.isoformat().replace("+00:00", "Z")


def job_links(job: Job) -> list[dict[str, str]]:
    base = f"/jobs/{job.id}"
    links = [link(base, "self", title="status"), link(base, "monitor", title="status")]
    if job.status is JobStatus.SUCCESSFUL:
        links += [link(f"{base}/results", "http://www.opengis.net/def/rel/ogc/1.0/results", title="results"),
                  link(f"{base}/results/runs.parquet", "enclosure", PARQUET, "runs.parquet"),
                  link(f"{base}/results/summary.parquet", "enclosure", PARQUET, "summary.parquet"),
                  link(f"{base}/results/sensitivity.parquet", "enclosure", PARQUET, "sensitivity.parquet"),
                  link(f"{base}/results/summary", "describedby", title="summary (JSON)"),
                  link(f"{base}/report", "alternate", "text/html", "report")]
    return links


def job_status(job: Job) -> dict[str, Any]:
    """OGC statusInfo of ``job``, with the campaign's sample counts, its seed and its
    ``phase``: ``"finalizing"`` while it merges, computes statistics and writes the report
    after the last sample (the status stays ``running``: OGC has no status for it), else null."""
    seed = job.spec.get("seed") if isinstance(job.spec, dict) else None
    return {"jobID": job.id, "processID": PROCESS_ID, "type": "process", "name": job.name,
            "status": job.status.value, "message": job.message, "progress": job.progress,
            "samples_done": job.samples_done, "samples_total": job.samples_total, "priority": job.priority,
            "seed": seed, "created": iso(job.created), "started": iso(job.started),
            "finished": iso(job.finished), "updated": iso(job.updated), "phase": job.phase, "links": job_links(job)}


def status_json(queue, job_id: str) -> bytes | None:
    """The body of ``GET /jobs/{job_id}`` (what JSONResponse would encode), or None for
    an unknown or malformed id. Shared by the route and by service.app.JobStatusFastPath."""
    job = queue.get(job_id) if JOB_ID.match(job_id) else None
    if job is None:
        return None
    return json.dumps(job_status(job), ensure_ascii=False, allow_nan=False, indent=None,
                      separators=(",", ":")).encode("utf-8")
