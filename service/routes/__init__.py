"""Routes of the job service, and the one error format they share: RFC 9457 problem
details (``application/problem+json``: type, title, status, detail, and ``errors``, one
entry per offending field, named by its dotted path in the request)."""

from __future__ import annotations

import logging
import re
import uuid
from http import HTTPStatus
from typing import Annotated, Any, Iterable

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from gimbal_mc.jobs.queue import JobQueue
from gimbal_mc.service.settings import Settings

log = logging.getLogger("gimbal_mc.service")


# --------------------------------------------------------------------------- dependencies
# What the routes use of the app, as FastAPI dependencies: service.app.create_app puts
# them in app.state and these are the only readers of it, so a route names what it needs
# in its signature and a test can replace one (app.dependency_overrides).

def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_queue(request: Request) -> JobQueue:
    return request.app.state.queue


def get_worker(request: Request) -> Any:
    """The Worker or WorkerProcess (``wake``, ``is_alive``, ``samples_per_second``), None until started."""
    return request.app.state.worker


def get_supervisor(request: Request) -> Any:
    """The WorkerSupervisor of a worker process, else None."""
    return getattr(request.app.state, "supervisor", None)


SettingsDep = Annotated[Settings, Depends(get_settings)]
QueueDep = Annotated[JobQueue, Depends(get_queue)]
WorkerDep = Annotated[Any, Depends(get_worker)]
SupervisorDep = Annotated[Any, Depends(get_supervisor)]

PROBLEM_TYPE = "application/problem+json"
#: OGC API - Processes exception types, where one fits; otherwise ``about:blank`` (RFC 9457)
OGC_EXCEPTION = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/"


class Problem(Exception):
    """Raise from a route to answer with a problem detail."""

    def __init__(self, status: int, detail: str, *, title: str | None = None, type_: str = "about:blank",
                 errors: list[dict[str, Any]] | None = None, headers: dict[str, str] | None = None,
                 **extra: Any):
        super().__init__(detail)
        self.status = int(status)
        self.detail = detail
        self.title = title or HTTPStatus(self.status).phrase
        self.type = type_
        self.errors = errors
        self.headers = headers
        self.extra = extra

    def response(self) -> JSONResponse:
        return problem_response(self.status, self.detail, title=self.title, type_=self.type, errors=self.errors,
                                headers=self.headers, **self.extra)


def problem_response(status: int, detail: str, *, title: str | None = None, type_: str = "about:blank",
                     errors: list[dict[str, Any]] | None = None, headers: dict[str, str] | None = None,
                     **extra: Any) -> JSONResponse:
    body: dict[str, Any] = {"type": type_, "title": title or HTTPStatus(status).phrase, "status": status,
                            "detail": detail}
    if errors is not None:
        body["errors"] = errors
    body.update(extra)
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_TYPE)


def field_errors(errors: Iterable[dict[str, Any]], drop_prefix: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """pydantic errors as ``{"field": "dispersions.K_V.pct", "message": ..., "type": ...}``.

    The message is pydantic's, which names the allowed range (``Input should be greater
    than 0``) or, for the spec's cross checks, the allowed values."""
    out = []
    for err in errors:
        loc = [str(x) for x in err.get("loc", ())]
        if len(loc) == 3 and loc[0] in ("query", "header") and loc[2].isdigit():
            # one value of a repeated parameter (?status=a&status=b): the field is the parameter
            loc = loc[:2]
        if drop_prefix and tuple(loc[:len(drop_prefix)]) == drop_prefix:
            loc = loc[len(drop_prefix):]
        entry = {"field": ".".join(loc) or "(body)", "message": err.get("msg", ""), "type": err.get("type", "")}
        ctx = err.get("ctx")
        if ctx:
            entry["allowed"] = {k: v for k, v in ctx.items() if isinstance(v, (int, float, str, bool))}
        out.append(entry)
    return out


def summarize_errors(errors: list[dict[str, Any]]) -> str:
    return "; ".join(f"{e['field']}: {e['message']}" for e in errors)


def install_problem_handlers(app: FastAPI) -> None:
    """Every error the app answers (routing 404/405, validation 422, raised Problems) as a problem detail."""

    @app.exception_handler(Problem)
    async def _problem(_request: Request, exc: Problem) -> JSONResponse:
        return exc.response()

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        headers = getattr(exc, "headers", None)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no resource at {request.url.path}"
        if exc.status_code == 405:
            # the router names only the first route on the path; Allow must list them all
            from starlette.routing import Match

            def leaves(routes):  # included routers nest their routes
                for route in routes:
                    inner = getattr(route, "routes", None)
                    if inner is None:  # FastAPI's wrapper of an included router
                        inner = getattr(getattr(route, "original_router", None), "routes", None)
                    if inner is not None and not hasattr(route, "path"):
                        yield from leaves(inner)
                    else:
                        yield route

            allowed = sorted({m for route in leaves(request.app.router.routes)
                              if hasattr(route, "matches") and route.matches(request.scope)[0] is not Match.NONE
                              for m in (getattr(route, "methods", None) or ())})
            if allowed:
                headers = {**(headers or {}), "Allow": ", ".join(allowed)}
                detail = f"{request.method} is not allowed on {request.url.path} (allowed: {', '.join(allowed)})"
        return problem_response(exc.status_code, detail, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = field_errors(exc.errors())
        return problem_response(422, summarize_errors(errors), title="Invalid request", errors=errors)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # a bug or a broken environment: the client gets a problem detail with an id to
        # quote, the log gets the traceback under the same id (never the other way round)
        correlation_id = correlation_id_of(request)
        log.error("unhandled error [correlation_id=%s] %s %s", correlation_id, request.method, request.url.path,
                  exc_info=exc)
        return problem_response(500, f"internal error; quote correlation_id {correlation_id} to the operator "
                                     "(the server log has the details)", correlation_id=correlation_id,
                                headers={CORRELATION_HEADER: correlation_id})


#: the response header (and, when well-formed, the request header) carrying the correlation id
CORRELATION_HEADER = "X-Correlation-ID"
_CORRELATION_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def correlation_id_of(request: Request) -> str:
    """The client's X-Correlation-ID when it is a plain token, else a new random one."""
    given = request.headers.get(CORRELATION_HEADER, "")
    return given if _CORRELATION_ID.match(given) else uuid.uuid4().hex
