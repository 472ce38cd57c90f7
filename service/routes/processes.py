"""OGC API - Processes: the landing page, the one process (``dispersion-campaign``), its
description (the campaign spec's JSON schema) and its asynchronous execution.

The execution body is a campaign spec, the same document as a spec file (as JSON), or
OGC's ``{"inputs": {...spec...}}`` wrapper around it. It is validated by the same
``CampaignSpec`` the CLI's ``gimbal-mc run`` uses.
"""

from __future__ import annotations

import functools
import importlib.util
import json
from typing import Any

from fastapi import APIRouter, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import ValidationError

from gimbal_mc.jobs.spec import CampaignSpec
from gimbal_mc.service.routes import OGC_EXCEPTION, Problem, field_errors, summarize_errors

PROCESS_ID = "dispersion-campaign"
PROCESS_PATH = f"/processes/{PROCESS_ID}"
EXECUTION_PATH = f"{PROCESS_PATH}/execution"
#: wrapper members of an OGC execute request besides ``inputs``; accepted and ignored
OGC_EXECUTE_MEMBERS = {"inputs", "outputs", "response", "subscriber"}
RESULT_OUTPUTS = {
    "runs": ("runs.parquet", "one row per (sample, gain): drawn parameters, metrics, status"),
    "summary": ("summary.parquet", "statistics per gain and metric, paired benefit, compliance"),
    "sensitivity": ("sensitivity.parquet", "parameter drivers: Spearman ranking, Sobol indices for saltelli"),
}
PARQUET = "application/vnd.apache.parquet"

router = APIRouter()


@functools.cache
def spec_schema() -> dict[str, Any]:
    return CampaignSpec.model_json_schema()


def _link(href: str, rel: str, type_: str = "application/json", title: str | None = None) -> dict[str, str]:
    link = {"href": href, "rel": rel, "type": type_}
    if title:
        link["title"] = title
    return link


def _prefers_html(accept: str) -> bool:
    """True when the Accept header ranks text/html above application/json (a browser)."""
    best: dict[str, float] = {}
    for part in accept.split(","):
        media, *params = [p.strip() for p in part.split(";")]
        q = 1.0
        for p in params:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        best[media.lower()] = max(q, best.get(media.lower(), 0.0))
    html = best.get("text/html", 0.0)
    json_q = max(best.get("application/json", 0.0), best.get("application/*", 0.0), best.get("*/*", 0.0) * 0.99)
    return html > 0 and html >= json_q


LANDING_LINKS = [
    _link("/", "self", title="this document"),
    _link("/openapi.json", "service-desc", "application/vnd.oai.openapi+json;version=3.0", "the API definition"),
    _link("/docs", "service-doc", "text/html", "the API documentation"),
    _link("/conformance", "http://www.opengis.net/def/rel/ogc/1.0/conformance", title="conformance classes"),
    _link("/processes", "http://www.opengis.net/def/rel/ogc/1.0/processes", title="processes"),
    _link("/jobs", "http://www.opengis.net/def/rel/ogc/1.0/job-list", title="jobs"),
    _link("/health", "service-meta", title="health"),
    _link("/metrics", "service-meta", "text/plain", "Prometheus metrics"),
]


def _minimal_landing_html() -> HTMLResponse:
    items = "".join(f'<li><a href="{link["href"]}">{link.get("title", link["href"])}</a></li>'
                    for link in LANDING_LINKS)
    return HTMLResponse(f"<!doctype html><html><head><meta charset='utf-8'><title>gimbal-mc</title></head>"
                        f"<body><h1>gimbal-mc job service</h1><ul>{items}</ul></body></html>")


@router.get("/", summary="Landing page (JSON, or HTML for a browser)")
def landing(request: Request):
    if _prefers_html(request.headers.get("accept", "")):
        if importlib.util.find_spec("gimbal_mc.service.routes.pages") is not None:
            from gimbal_mc.service.routes import pages

            return pages.landing_html(request)
        return _minimal_landing_html()
    return {"title": "gimbal-mc job service",
            "description": "Monte Carlo dispersion campaigns of the Space Station Freedom beta gimbal, "
                           "queued, run and served as Parquet",
            "links": LANDING_LINKS}


@router.get("/conformance", summary="OGC conformance classes")
def conformance():
    base = "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/"
    return {"conformsTo": [base + c for c in ("core", "json", "oas30", "job-list", "dismiss")]}


def process_summary() -> dict[str, Any]:
    return {"id": PROCESS_ID, "title": "Dispersion campaign", "version": "1.0.0",
            "description": "Sample the gimbal's parameters from the spec's dispersions, simulate every sample "
                           "at every gain, and compute statistics, drivers and a report",
            "jobControlOptions": ["async-execute", "dismiss"], "outputTransmission": ["reference"],
            "links": [_link(PROCESS_PATH, "self", title="process description"),
                      _link(EXECUTION_PATH, "http://www.opengis.net/def/rel/ogc/1.0/execute",
                            title="execute (POST a campaign spec)")]}


@router.get("/processes", summary="The processes this service runs")
def list_processes():
    return {"processes": [process_summary()], "links": [_link("/processes", "self")]}


@router.get(PROCESS_PATH, summary="Describe the dispersion campaign process and its input")
def describe_process():
    schema = spec_schema()
    required = set(schema.get("required", ()))
    inputs = {name: {"title": prop.get("title", name), "description": prop.get("description", ""),
                     "minOccurs": 1 if name in required else 0, "maxOccurs": 1, "schema": prop}
              for name, prop in schema["properties"].items()}
    outputs = {key: {"title": fname, "description": text,
                     "schema": {"type": "string", "contentEncoding": "binary", "contentMediaType": PARQUET}}
               for key, (fname, text) in RESULT_OUTPUTS.items()}
    return {**process_summary(), "inputs": inputs, "outputs": outputs,
            # the inputs' $refs point here; this is also the whole spec's schema
            "$defs": schema.get("$defs", {}), "specSchema": schema}


# --------------------------------------------------------------------------- execution

def _parse_spec(body: bytes) -> CampaignSpec:
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise Problem(400, f"the body is not JSON: {exc}", title="Malformed body") from None
    if isinstance(data, dict) and "inputs" in data and set(data) <= OGC_EXECUTE_MEMBERS:
        data = data["inputs"]
    if not isinstance(data, dict):
        raise Problem(422, f"the body must be a JSON object (a campaign spec), got {type(data).__name__}",
                      title="Invalid campaign spec", errors=[{"field": "(body)", "message": "not an object",
                                                              "type": "model_type"}])
    try:
        return CampaignSpec.from_mapping(data)
    except ValidationError as exc:
        errors = field_errors(exc.errors(include_url=False))
        raise Problem(422, summarize_errors(errors), title="Invalid campaign spec",
                      type_=OGC_EXCEPTION + "invalid-input", errors=errors) from None


def _check_limits(spec: CampaignSpec, max_samples: int) -> None:
    size = spec.max_size()
    if size > max_samples:
        field = "adaptive.max_samples" if spec.adaptive is not None else "n_samples"
        message = (f"the campaign has {size} samples; this server runs at most {max_samples} per job "
                   f"(allowed: 1..{max_samples})")
        raise Problem(422, f"{field}: {message}", title="Campaign too large", type_=OGC_EXCEPTION + "invalid-input",
                      errors=[{"field": field, "message": message, "type": "too_many_samples",
                               "allowed": {"le": max_samples}}])


@router.post(EXECUTION_PATH, status_code=201, summary="Queue a dispersion campaign",
             responses={201: {"description": "queued: the job's status; Location: /jobs/{id}"},
                        200: {"description": "Idempotency-Key replay: the job created for that key"},
                        413: {"description": "body too large"}, 422: {"description": "invalid spec"},
                        429: {"description": "too many queued jobs (Retry-After)"}},
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": {"$ref": "#/components/schemas/CampaignSpec"}}}}})
async def execute(request: Request,
                  idempotency_key: str | None = Header(None, max_length=200,
                                                       description="same key, same job (200 on replay)"),
                  priority: int = Query(0, ge=-100, le=100, description="higher runs first; FIFO within one")):
    from gimbal_mc.jobs.queue import QueueFull
    from gimbal_mc.service.routes.jobs import job_status

    settings = request.app.state.settings
    spec = _parse_spec(await request.body())
    _check_limits(spec, settings.max_samples_per_job)
    queue = request.app.state.queue
    try:
        job, created = await run_in_threadpool(queue.submit, spec, priority=priority,
                                               idempotency_key=idempotency_key)
    except QueueFull as exc:
        raise Problem(429, str(exc), title="Queue full",
                      headers={"Retry-After": str(settings.queue_retry_after_s)}) from None
    worker = request.app.state.worker
    if created and worker is not None:
        worker.wake()
    if not created and job.spec != spec.model_dump(mode="json"):
        raise Problem(422, "Idempotency-Key: this key was used for a different campaign spec",
                      title="Idempotency-Key reused", errors=[{
                          "field": "Idempotency-Key", "message": "already used for a different spec",
                          "type": "idempotency_key_reused"}])
    return JSONResponse(job_status(job), status_code=201 if created else 200,
                        headers={"Location": f"/jobs/{job.id}"})
