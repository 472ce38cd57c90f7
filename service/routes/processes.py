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
from gimbal_mc.service.routes import (OGC_EXCEPTION, Problem, QueueDep, SettingsDep, WorkerDep,
                                      summarize_errors)
from gimbal_mc.service.routes.documents import PARQUET, PROCESS_ID, job_status, link as _link

PROCESS_PATH = f"/processes/{PROCESS_ID}"
EXECUTION_PATH = f"{PROCESS_PATH}/execution"
#: wrapper members of an OGC execute request besides ``inputs``; accepted and ignored
OGC_EXECUTE_MEMBERS = {"inputs", "outputs", "response", "subscriber"}
RESULT_OUTPUTS = {
    "runs": ("runs.parquet", "one row per (sample, gain): drawn parameters, metrics, status"),
    "summary": ("summary.parquet", "statistics per gain and metric, paired benefit, compliance"),
    "sensitivity": ("sensitivity.parquet", "parameter drivers: Spearman ranking, Sobol indices for saltelli"),
}

router = APIRouter()
#: the OGC API - Processes Part 1 conformance classes this service implements
CONFORMANCE = ("core", "json", "job-list", "dismiss")
#: the version of the OpenAPI document at /openapi.json (FastAPI's), as its media type names it
OPENAPI_MEDIA = "application/vnd.oai.openapi+json;version=3.1"


@functools.cache
def spec_schema() -> dict[str, Any]:
    return CampaignSpec.model_json_schema()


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
    _link("/openapi.json", "service-desc", OPENAPI_MEDIA, "the API definition"),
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
    # no oas30: /openapi.json is OpenAPI 3.1 (FastAPI writes the JSON Schema 2020-12 that
    # pydantic produces), and a 3.0 client reading it on the strength of that claim would
    # misread its schemas (type lists, const, exclusiveMinimum as a number)
    return {"conformsTo": [base + c for c in CONFORMANCE]}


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

class _LongInt:
    """A JSON integer literal with more digits than allowed, kept unparsed: Python's
    ``int()`` is quadratic in the digits and refuses more than 4300 with a ValueError
    that names no field. The walk below reports it with its path."""

    __slots__ = ("digits",)

    def __init__(self, digits: int):
        self.digits = digits


def _invalid(field: str, message: str, kind: str, title: str = "Invalid campaign spec", **allowed) -> Problem:
    entry = {"field": field, "message": message, "type": kind}
    if allowed:
        entry["allowed"] = allowed
    return Problem(422, f"{field}: {message}", title=title, type_=OGC_EXCEPTION + "invalid-input", errors=[entry])


def _load_json(body: bytes, max_depth: int, max_int_digits: int) -> Any:
    """The body as JSON, refusing nesting deeper than ``max_depth`` and integer literals
    longer than ``max_int_digits`` (each a 422 naming where). Linear in the body."""

    def parse_int(text: str):
        digits = len(text) - text.startswith("-")
        return _LongInt(digits) if digits > max_int_digits else int(text)

    try:
        data = json.loads(body, parse_int=parse_int)
    except RecursionError:  # the C scanner's own limit, far beyond max_depth
        raise _invalid("(body)", f"JSON nested deeper than {max_depth} levels", "json_too_deep",
                       le=max_depth) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise Problem(400, f"the body is not JSON: {exc}", title="Malformed body") from None
    except ValueError as exc:  # anything else the decoder refuses: still the client's body
        raise Problem(400, f"the body is not JSON: {exc}", title="Malformed body") from None
    stack: list[tuple[Any, tuple, int]] = [(data, (), 1)]
    while stack:  # iterative: a deep document must not exhaust this walk's stack either
        node, path, depth = stack.pop()
        where = ".".join(str(p) for p in path) or "(body)"
        if isinstance(node, _LongInt):
            raise _invalid(where, f"an integer of {node.digits} digits; at most {max_int_digits} allowed",
                           "int_too_long", max_digits=max_int_digits)
        if isinstance(node, (dict, list)):
            if depth > max_depth:
                raise _invalid(where, f"JSON nested deeper than {max_depth} levels", "json_too_deep",
                               le=max_depth)
            items = node.items() if isinstance(node, dict) else enumerate(node)
            stack.extend((v, path + (k,), depth + 1) for k, v in items)
    return data


def _parse_spec(body: bytes, settings=None) -> CampaignSpec:
    """Parse and validate an execute body (JSON, a spec or OGC's inputs wrapper), then
    the server's limits. Runs in the thread pool, never on the event loop."""
    max_depth = settings.max_json_depth if settings is not None else 32
    max_digits = settings.max_int_digits if settings is not None else 20
    data = _load_json(body, max_depth, max_digits)
    if isinstance(data, dict) and "inputs" in data and set(data) <= OGC_EXECUTE_MEMBERS:
        data = data["inputs"]
    if not isinstance(data, dict):
        raise Problem(422, f"the body must be a JSON object (a campaign spec), got {type(data).__name__}",
                      title="Invalid campaign spec", errors=[{"field": "(body)", "message": "not an object",
                                                              "type": "model_type"}])
    try:
        spec = CampaignSpec.from_mapping(data)
    except ValidationError as exc:
        from gimbal_mc.jobs.spec_errors import spec_errors

        # the CLI's wording: each field once, and "did you mean" for a misspelt name
        errors = spec_errors(exc.errors(include_url=False))
        raise Problem(422, summarize_errors(errors), title="Invalid campaign spec",
                      type_=OGC_EXCEPTION + "invalid-input", errors=errors) from None
    if settings is not None:
        _check_limits(spec, settings)
    return spec


def _check_limits(spec: CampaignSpec, settings) -> None:
    """The server's limits on one job (settings), each a 422 naming the field and the limit."""
    max_samples = settings if isinstance(settings, int) else settings.max_samples_per_job
    size = spec.max_size()
    if size > max_samples:
        field = "adaptive.max_samples" if spec.adaptive is not None else "n_samples"
        raise _invalid(field, f"the campaign has {size} samples; this server runs at most {max_samples} per job "
                              f"(allowed: 1..{max_samples})", "too_many_samples", title="Campaign too large",
                       le=max_samples)
    if isinstance(settings, int):
        return
    if len(spec.gains) > settings.max_gains:
        raise _invalid("gains", f"{len(spec.gains)} gains; this server runs at most {settings.max_gains} per job "
                                f"(each gain is a full set of runs)", "too_many_gains", le=settings.max_gains)
    if len(spec.requirements) > settings.max_requirements:
        raise _invalid("requirements", f"{len(spec.requirements)} requirements; at most "
                                       f"{settings.max_requirements} allowed", "too_many_requirements",
                       le=settings.max_requirements)
    lists = [("levels_pct", spec.levels_pct)]
    for name, d in spec.dispersions.items():
        if d.kind == "one_at_a_time" and d.levels is not None:
            lists.append((f"dispersions.{name}.levels", d.levels))
        elif d.kind == "grid":
            lists.append((f"dispersions.{name}.pct_values", d.pct_values))
    for field, values in lists:
        if values is not None and len(values) > settings.max_levels:
            raise _invalid(field, f"{len(values)} values; at most {settings.max_levels} allowed",
                           "too_many_values", le=settings.max_levels)
    options = spec.sim_options()
    steps = options.n_steps
    if steps > settings.max_steps_per_sample:
        field = "options.dt_s" if "dt_s" in spec.options else "t_end_s"
        raise _invalid(field, f"t_end_s / dt_s = {steps} steps per sample; this server allows at most "
                              f"{settings.max_steps_per_sample}", "too_many_steps", le=settings.max_steps_per_sample)
    if options.max_events > settings.max_steps_per_sample:
        raise _invalid("options.max_events", f"{options.max_events} events per sample; this server allows at most "
                                             f"{settings.max_steps_per_sample}", "too_many_events",
                       le=settings.max_steps_per_sample)
    work = size * len(spec.gains) * steps
    if work > settings.max_work_steps:
        raise _invalid("n_samples", f"samples x gains x steps = {size} x {len(spec.gains)} x {steps} = {work:.3g} "
                                    f"integration steps; this server runs at most {settings.max_work_steps:.3g} per "
                                    f"job", "too_much_work", title="Campaign too large", le=settings.max_work_steps)


#: media types the execute endpoint reads (a browser's cross-site "simple" request can
#: only send text/plain, form data or multipart, so requiring JSON also forces a preflight)
JSON_TYPES = ("application/json",)


def _require_json(request: Request) -> None:
    media = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media not in JSON_TYPES:
        raise Problem(415, f"Content-Type: {media or 'none'} is not accepted; send the spec as application/json",
                      title="Unsupported media type", errors=[{
                          "field": "Content-Type", "message": f"got {media or 'none'}", "type": "media_type",
                          "allowed": {"enum": ", ".join(JSON_TYPES)}}])


def _submit_failed(exc: Exception, settings) -> Problem:
    """The queue could not store a valid job: the server's condition, not the client's input."""
    import errno
    import sqlite3

    text = str(exc)
    if (isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)) or "full" in text.lower():
        return Problem(507, f"the server's disk is full, so the job cannot be stored ({text}); retry later",
                       title="Insufficient storage", headers={"Retry-After": str(settings.queue_retry_after_s)})
    kind = "database" if isinstance(exc, sqlite3.Error) else "file system"
    return Problem(503, f"the queue's {kind} is unavailable ({text}); retry later", title="Queue unavailable",
                   headers={"Retry-After": str(settings.queue_retry_after_s)})


@router.post(EXECUTION_PATH, status_code=201, summary="Queue a dispersion campaign",
             responses={201: {"description": "queued: the job's status; Location: /jobs/{id}"},
                        200: {"description": "Idempotency-Key replay: the job created for that key"},
                        413: {"description": "body too large"}, 422: {"description": "invalid spec"},
                        429: {"description": "too many queued jobs (Retry-After)"}},
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                 "schema": {"$ref": "#/components/schemas/CampaignSpec"}}}}})
async def execute(request: Request, settings: SettingsDep, queue: QueueDep, worker: WorkerDep,
                  idempotency_key: str | None = Header(None, max_length=200,
                                                       description="same key, same job (200 on replay)"),
                  priority: int = Query(0, ge=-100, le=100, description="higher runs first; FIFO within one")):
    from gimbal_mc.jobs.queue import QueueFull

    import sqlite3

    _require_json(request)
    body = await request.body()
    # parsing and validation cost grows with the body: off the event loop, so that a
    # large spec never holds up /health or a status poll
    spec = await run_in_threadpool(_parse_spec, body, settings)
    try:
        job, created = await run_in_threadpool(queue.submit, spec, priority=priority,
                                               idempotency_key=idempotency_key)
    except QueueFull as exc:
        raise Problem(429, str(exc), title="Queue full",
                      headers={"Retry-After": str(settings.queue_retry_after_s)}) from None
    except (sqlite3.Error, OSError) as exc:
        raise _submit_failed(exc, settings) from None
    if created and worker is not None:
        worker.wake()
    if not created and job.spec != spec.model_dump(mode="json"):
        raise Problem(422, "Idempotency-Key: this key was used for a different campaign spec",
                      title="Idempotency-Key reused", errors=[{
                          "field": "Idempotency-Key", "message": "already used for a different spec",
                          "type": "idempotency_key_reused"}])
    return JSONResponse(job_status(job), status_code=201 if created else 200,
                        headers={"Location": f"/jobs/{job.id}"})
