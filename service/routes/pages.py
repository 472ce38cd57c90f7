"""The web pages for a person in a browser.

- ``GET /ui/``: the jobs list (status and live progress, polled from ``GET /jobs``) and
  the form that submits a campaign spec (pasted JSON, or one of the shipped examples).
- ``GET /ui/jobs/{id}``: one job: its status, the summary table
  (``GET /jobs/{id}/results/summary``), the report's plots (``GET /jobs/{id}/report``)
  and download links for the three Parquet files.
- ``GET /ui/static/{name}``: the page's one script and one style sheet.

The pages are static HTML and one small script (no build step, no network beyond this
server) that calls the JSON API with ``fetch``. They carry no job data themselves, so
they need no token: the script sends the bearer token the user types in (kept in the
tab's sessionStorage) with every API call, and fetches the report and the Parquet
files itself for the same reason (an ``<iframe src>`` or a plain link cannot send an
``Authorization`` header).
"""

from __future__ import annotations

import functools
import html
import json
import logging
import re
import string
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

log = logging.getLogger(__name__)

router = APIRouter(include_in_schema=False)

_HERE = Path(__file__).resolve().parent.parent
TEMPLATES = _HERE / "templates"
STATIC = _HERE / "static"
#: the only files ``/ui/static/`` serves (a fixed list: no path from the URL reaches the disk)
STATIC_FILES = {"app.js": "text/javascript; charset=utf-8", "style.css": "text/css; charset=utf-8"}
#: a job id as the queue makes them (token_urlsafe); anything else cannot be a job
JOB_ID = re.compile(r"[A-Za-z0-9_-]{1,128}")

# The report (shown in a sandboxed frame) has an inline <style> and data: images; a
# srcdoc frame inherits this policy, hence 'unsafe-inline' for styles only.
CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
       "connect-src 'self'; frame-src 'self' blob:; object-src 'none'; base-uri 'none'; form-action 'self'; "
       "frame-ancestors 'self'")
HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
           "Cache-Control": "no-cache"}


@functools.cache
def _template(name: str) -> string.Template:
    return string.Template((TEMPLATES / name).read_text(encoding="utf-8"))


def example_specs() -> list[dict[str, Any]]:
    """``[{"file": "paper-oat.toml", "name": ..., "spec": {...}}]``: the examples shipped in
    the package (found wherever the server runs),
    validated and converted to the REST body's JSON by :func:`jobs.spec.load_spec`. A file
    that does not validate is left out (and logged), so the dropdown offers only specs
    the server accepts."""
    import tempfile

    from gimbal_mc.jobs.examples import shipped_examples
    from gimbal_mc.jobs.spec import load_spec

    out = []
    with tempfile.TemporaryDirectory() as tmp:  # load_spec reads a file (its suffix picks the format)
        for example in shipped_examples():
            path = Path(tmp) / example.file
            path.write_text(example.text, encoding="utf-8")
            try:
                spec = load_spec(path)
            except Exception as e:  # a broken example must not break the page
                log.warning("example %s left out: %s", example.file, e)
                continue
            out.append({"file": example.file, "name": spec.name,
                        "spec": spec.model_dump(mode="json", exclude_none=True)})
    return out


@functools.lru_cache(maxsize=1)
def _examples_json() -> str:
    # "</" cannot end the <script type="application/json"> element it is embedded in
    return json.dumps(example_specs(), indent=2).replace("</", "<\\/")


def _base(request: Request) -> str:
    """The path the app is mounted under (behind a proxy), '' at the root."""
    return str(request.scope.get("root_path", "")).rstrip("/")


def _page(request: Request, template: str, status_code: int = 200, **values: str) -> HTMLResponse:
    base = _base(request)
    # the bearer-token form is the same on every page: one partial, no $-placeholders of its own
    token_form = _template("_token_form.html").template.rstrip("\n")
    body = _template(template).substitute(base=html.escape(base), token_form=token_form, **values)
    return HTMLResponse(body, status_code=status_code, headers=HEADERS)


def jobs_page(request: Request) -> HTMLResponse:
    return _page(request, "jobs.html", examples_json=_examples_json())


def landing_html(request: Request) -> HTMLResponse:
    """What ``GET /`` returns to a browser: the jobs list and the submit form, with links
    to the API (``/processes``, ``/jobs``, ``/docs``)."""
    return jobs_page(request)


@router.get("/ui", response_class=HTMLResponse)
def ui_root(request: Request) -> Response:
    return RedirectResponse(f"{_base(request)}/ui/", status_code=307)


@router.get("/ui/", response_class=HTMLResponse)
def ui_jobs(request: Request) -> HTMLResponse:
    return jobs_page(request)


@router.get("/ui/jobs/{job_id}", response_class=HTMLResponse)
def ui_job(request: Request, job_id: str) -> HTMLResponse:
    if not JOB_ID.fullmatch(job_id):
        raise HTTPException(status_code=404, detail=f"no job {job_id!r}")
    # whether the job exists is the script's to find out: without the token this
    # handler may not even know
    return _page(request, "job.html", job_id=html.escape(job_id))


@router.get("/ui/static/{name}")
def ui_static(name: str) -> Response:
    media_type = STATIC_FILES.get(name)
    if media_type is None:
        raise HTTPException(status_code=404, detail=f"no static file {name!r}")
    return Response((STATIC / name).read_bytes(), media_type=media_type,
                    headers={"X-Content-Type-Options": "nosniff", "Cache-Control": "no-cache"})
