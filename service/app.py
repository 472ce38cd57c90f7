"""The job service: a FastAPI app over one JobQueue and the Worker that runs its jobs.

Run it with ``gimbal-mc serve`` or ``uvicorn --factory service.app:create_app`` (which
reads every setting from ``GIMBAL_MC_*`` variables).

What keeps the API responsive while a campaign runs: by default (``worker_process``)
the Worker runs in a child process on the same SQLite file, so the campaign's Python
code between kernel calls (drawing, pandas, Parquet) never holds this process's GIL;
the queue is built for several processes, so this costs nothing in correctness. With
``worker_process = False`` the Worker is a thread here, where the Numba kernels release
the GIL (``nogil``) and the event loop competes for it only between kernel calls. The
status poll reads SQLite on the event loop (a WAL snapshot never waits for a writer);
the routes that write or read files are plain ``def`` (Starlette's thread pool).
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import multiprocessing
import contextlib
import os
import re
import signal
import threading
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from gimbal_mc.jobs.queue import JobQueue
from gimbal_mc.jobs.spec import CampaignSpec
from gimbal_mc.service.routes import Problem, install_problem_handlers, problem_response
from gimbal_mc.service.routes.documents import status_json
from gimbal_mc.service.routes.processes import _prefers_html
from gimbal_mc.service.settings import ENV_PREFIX, Settings, is_loopback

log = logging.getLogger("gimbal_mc.service")

#: paths that answer without the bearer token (a load balancer's liveness probe)
OPEN_PATHS = frozenset({"/health", "/ui"})
#: the web pages: static HTML and script, no job data (the script sends the token the
#: user types in with every API call; a browser cannot add it to a page request)
OPEN_PREFIXES = ("/ui/",)


class BodyTooLarge(Problem):
    def __init__(self, limit: int):
        super().__init__(413, f"the request body exceeds max_body_bytes = {limit} bytes", title="Body too large")


class BearerAuth:
    """Every request but OPEN_PATHS needs ``Authorization: Bearer <token>`` (ASGI
    middleware, so it also covers /docs, /openapi.json and the HTML pages)."""

    def __init__(self, app: ASGIApp, token: str):
        self.app = app
        self.token = token.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS or scope["path"].startswith(OPEN_PREFIXES):
            return await self.app(scope, receive, send)
        if scope["path"] == "/" and _prefers_html(Headers(scope=scope).get("accept", "")):
            return await self.app(scope, receive, send)  # a browser's landing page is the web page
        scheme, _, credentials = Headers(scope=scope).get("authorization", "").partition(" ")
        if scheme.lower() == "bearer" and hmac.compare_digest(credentials.strip().encode(), self.token):
            return await self.app(scope, receive, send)
        detail = "this server needs 'Authorization: Bearer <token>'" if not scheme else "wrong bearer token"
        response = problem_response(401, detail, title="Unauthorized",
                                    headers={"WWW-Authenticate": 'Bearer realm="gimbal-mc"'})
        await response(scope, receive, send)


class BodyLimit:
    """413 for a body over ``limit`` bytes: at once from Content-Length, or while
    streaming a chunked body (the route reading it gets :class:`BodyTooLarge`)."""

    def __init__(self, app: ASGIApp, limit: int):
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = Headers(scope=scope).get("content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await BodyTooLarge(self.limit).response()(scope, receive, send)
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise BodyTooLarge(self.limit)
            return message

        await self.app(scope, limited, send)


#: methods a cross-site page could use to change something (GET and HEAD change nothing)
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


class OriginCheck:
    """Without a token, a request that changes something must come from this server's own
    pages or an allowed origin. Otherwise any web page the user opens could queue or
    dismiss jobs on a loopback server (a cross-site request needs no token it cannot
    read). ``Origin`` must be in ``allowed`` or be the request's own loopback origin
    (``http://127.0.0.1:8000`` asking ``127.0.0.1:8000``); a missing Origin (curl, the
    CLI, scripts) passes, as browsers always send one on a cross-origin POST."""

    def __init__(self, app: ASGIApp, allowed: list[str]):
        self.app = app
        self.allowed = {o.rstrip("/").lower() for o in allowed}

    def _allowed(self, origin: str, host: str) -> bool:
        origin = origin.rstrip("/").lower()
        if origin in self.allowed:
            return True
        scheme, _, authority = origin.partition("://")
        if scheme not in ("http", "https") or authority != host.lower():
            return False
        hostname = authority.rsplit(":", 1)[0] if not authority.endswith("]") else authority
        return is_loopback(hostname.strip("[]"))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in UNSAFE_METHODS:
            headers = Headers(scope=scope)
            origin = headers.get("origin")
            if origin is not None and not self._allowed(origin, headers.get("host", "")):
                response = problem_response(
                    403, f"Origin: {origin!r} may not change jobs on this server (no token is set; allowed: this "
                         f"server's own loopback origin{', ' + ', '.join(sorted(self.allowed)) if self.allowed else ''}"
                         f"; set {ENV_PREFIX}ALLOWED_ORIGINS or a token)", title="Cross-origin request refused",
                    errors=[{"field": "Origin", "message": f"{origin!r} is not allowed", "type": "origin"}])
                return await response(scope, receive, send)
        await self.app(scope, receive, send)


class ExposureGuard:
    """Without a token, refuse every request that reached this server on a non-loopback
    address: the last line behind the start-up checks, for a launcher they cannot see
    (``uvicorn.run(app, host="0.0.0.0")``, gunicorn, a container's port mapping)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        server = scope.get("server") if scope["type"] == "http" else None
        if server and _is_ip(str(server[0])) and not is_loopback(str(server[0])) and scope["path"] != "/health":
            response = problem_response(
                403, f"this server has no bearer token and was reached on {server[0]}, which is not a loopback "
                     f"address; set {ENV_PREFIX}TOKEN", title="Token required off loopback")
            return await response(scope, receive, send)
        await self.app(scope, receive, send)


def _is_ip(text: str) -> bool:
    """A socket's address (an in-process test transport names a host, "testserver", instead)."""
    import ipaddress

    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def launcher_host(argv: list[str] | None = None, environ: dict[str, str] | None = None) -> str | None:
    """The address ``uvicorn`` was told to bind (``--host X``, ``--host=X`` or
    ``UVICORN_HOST``), or None. create_app runs before uvicorn binds, so this is how the
    factory sees an off-loopback bind that GIMBAL_MC_HOST does not name."""
    import sys

    argv = sys.argv if argv is None else argv
    environ = os.environ if environ is None else environ
    if not argv or "uvicorn" not in os.path.basename(argv[0]) and not any("uvicorn" in a for a in argv[:3]):
        return None
    for i, arg in enumerate(argv):
        if arg == "--host" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--host="):
            return arg.split("=", 1)[1]
    return environ.get("UVICORN_HOST")


#: ``GET /jobs/{id}`` with an id of the queue's alphabet (routes.documents.JOB_ID)
STATUS_PATH = re.compile(r"^/jobs/([A-Za-z0-9_-]{1,64})$")


class JobStatusFastPath:
    """``GET /jobs/{id}`` of a known job, answered before FastAPI's routing.

    It is the polling hot path (50 clients polling twice a second are 100 requests/s, on
    the cores the campaign runs on), and FastAPI's routing, dependency solving and inner
    middleware cost more than the query and the encoding themselves: 0.16-0.24 ms per
    request in the app through the router against 0.07 ms here; under uvicorn 0.7-0.8 ms
    of server CPU per request against 0.43 ms (measured on the 2-core machine). The body
    is the route's own (``routes.documents.status_json``); everything else, an unknown id (the
    route's 404 problem) included, goes on to the app."""

    def __init__(self, app: ASGIApp, queue: JobQueue):
        self.app = app
        self.queue = queue

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET":
            match = STATUS_PATH.match(scope["path"])
            if match is not None:
                body = status_json(self.queue, match.group(1))
                if body is not None:
                    await send({"type": "http.response.start", "status": 200,
                                "headers": [(b"content-length", str(len(body)).encode("latin-1")),
                                            (b"content-type", b"application/json")]})
                    await send({"type": "http.response.body", "body": body})
                    return
        await self.app(scope, receive, send)


class Purger:
    """Result retention: every ``interval_s``, delete finished jobs older than the retention."""

    def __init__(self, queue: JobQueue, retention_s: float, interval_s: float):
        self.queue, self.retention_s, self.interval_s = queue, retention_s, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="gimbal-mc-purge", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _loop(self) -> None:
        while True:
            try:
                purged = self.queue.purge_finished(self.retention_s)
                if purged:
                    log.info("purged %d finished jobs older than %.0f s", len(purged), self.retention_s)
            except Exception:  # a locked or broken database must not kill the thread: retry next time
                log.exception("result purge failed")
            if self._stop.wait(self.interval_s):
                return


def make_worker(queue: JobQueue, settings: Settings, runner=None, name: str | None = None):
    from gimbal_mc.jobs.worker import Worker

    # None: the worker's in-process default; distributed is imported only for a cluster
    if runner is None and settings.scheduler:
        from gimbal_mc.jobs.dask_runner import make_runner

        runner = make_runner(settings.scheduler)
    # without a runner of its own, each job runs in a campaign host process that a
    # dismiss kills: cancellation reaches into the kernel (jobs.worker)
    return Worker(queue, runner=runner, max_running=settings.max_running_jobs,
                  heartbeat_s=settings.heartbeat_s, stale_after_s=settings.stale_after_s,
                  chunk=settings.chunk_samples, name=name, isolate=runner is None)


#: how much lower than the server the worker process runs (os.nice increment)
WORKER_NICENESS = 10
#: restart delays after a worker process dies, one step longer per death within RESTART_RESET_S
#: (a worker that dies at once on every start must not spin)
RESTART_BACKOFF_S = (1.0, 2.0, 5.0, 10.0, 30.0)
#: a worker that has lived this long is healthy again: the backoff starts over
RESTART_RESET_S = 60.0


def _worker_process_main(settings_data: dict, wake_fd, rate, parent_pid: int, name: str) -> None:
    """The child process: a Worker on the server's data directory until SIGTERM, which
    stops it cleanly (the job in flight goes back to the queue)."""
    import select

    from gimbal_mc.jobs.worker import die_with_parent

    die_with_parent(parent_pid)
    # the campaign's kernel threads fill every core: below the server's priority, a status
    # request is answered as soon as it arrives instead of after the kernels' time slice
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the server's shutdown stops us
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s:     %(name)s: %(message)s")
    settings = Settings(**settings_data)
    queue = JobQueue(settings.data_dir, max_queued=settings.max_queued_jobs)
    worker = make_worker(queue, settings, name=name)
    worker.start()
    fd = wake_fd.fileno()
    try:
        while not stop.is_set():
            readable, _, _ = select.select([fd], [], [], 0.25)
            if readable:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    data = b""
                if not data:  # the server closed its end: it is gone
                    break
                worker.wake()
            rate.value = worker.samples_per_second()
    finally:
        worker.stop()
        queue.close()


class WorkerProcess:
    """A Worker in a child process (spawned: a fresh interpreter, no inherited threads or
    locks), with the Worker interface the routes use: start, stop, wake, samples_per_second.

    Nothing here can block on the child: a wake-up is one byte written to a non-blocking
    pipe (a dead or busy child just misses it; it polls the queue anyway), and the shared
    rate is a lock-free double. A ``multiprocessing.Event`` would not do: its lock, held
    by a child that dies inside ``wait``, is never released, and ``set()`` on the event
    loop would then wait forever, freezing every route."""

    def __init__(self, settings: Settings):
        ctx = multiprocessing.get_context("spawn")
        self._ctx = ctx
        self._settings = settings
        self._rate = ctx.Value("d", 0.0, lock=False)
        self.generation = 0
        self._new_process()

    def _new_process(self) -> None:
        import secrets
        import socket

        self.generation += 1
        #: the name the child's Worker claims jobs under: the supervisor requeues that
        #: name's jobs when the process dies
        self.name = f"{socket.gethostname()}:{os.getpid()}:w{self.generation}:{secrets.token_hex(3)}"
        reader, self._writer = self._ctx.Pipe(duplex=False)
        self._reader = reader
        os.set_blocking(self._writer.fileno(), False)
        self._rate.value = 0.0
        # not daemonic: a daemonic process may not start children (its campaign hosts);
        # it dies with the server all the same (die_with_parent)
        self._proc = self._ctx.Process(target=_worker_process_main, name="gimbal-mc worker", daemon=False,
                                       args=(self._settings.model_dump(mode="json"), reader, self._rate,
                                             os.getpid(), self.name))
        self.started_at = None

    def start(self) -> None:
        import time

        self._proc.start()
        self._reader.close()  # the child's copy is its own; ours would keep the pipe open
        self.started_at = time.monotonic()

    def restart(self) -> None:
        """A new child process (after this one died); call from the event loop's thread,
        so that the parent-death signal is tied to a thread that lives as long as the server."""
        self._writer.close()
        self._proc.join(0)  # reap the dead child (it has exited: no wait)
        self._new_process()
        self.start()

    def stop(self, timeout: float = 20.0) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout)
        if self._proc.is_alive():  # stuck: the next worker's stale recovery takes the job
            self._proc.kill()
            self._proc.join(5)
        self._writer.close()

    def wake(self) -> None:
        try:
            os.write(self._writer.fileno(), b"w")
        except (BlockingIOError, BrokenPipeError, OSError):
            pass  # a full pipe already holds a wake-up; a dead child is the supervisor's business

    def is_alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def exitcode(self) -> int | None:
        return self._proc.exitcode

    def samples_per_second(self) -> float:
        return float(self._rate.value) if self._proc.is_alive() else 0.0


class WorkerSupervisor:
    """Watches the worker process from the event loop, every heartbeat: a dead worker is
    reported (``/health``: degraded, 503), its running jobs are requeued at once (one
    UPDATE, off the loop) and a new worker starts after a backoff. Nothing here waits on
    the child: ``is_alive`` is a non-blocking ``waitpid``."""

    def __init__(self, worker: WorkerProcess, queue: JobQueue, interval_s: float):
        self.worker, self.queue, self.interval_s = worker, queue, interval_s
        self.restarts = 0
        self.deaths: list[float] = []
        self.degraded_since: float | None = None
        self.last_exit: int | None = None

    @property
    def degraded(self) -> bool:
        return self.degraded_since is not None

    async def run(self) -> None:
        import asyncio
        import time

        from starlette.concurrency import run_in_threadpool

        while True:
            await asyncio.sleep(self.interval_s)
            if self.worker.is_alive():
                continue
            now = time.monotonic()
            self.degraded_since = self.degraded_since or now
            self.last_exit = self.worker.exitcode
            if self.worker.started_at is not None and now - self.worker.started_at > RESTART_RESET_S:
                self.deaths.clear()
            self.deaths.append(now)
            dead_name = self.worker.name
            log.error("the worker process %s (pid %s) died with exit code %s; requeueing its jobs and "
                      "restarting it", dead_name, self.worker.pid, self.last_exit)
            try:
                ids = await run_in_threadpool(self.queue.requeue_worker, dead_name)
                if ids:
                    log.warning("requeued %d job(s) of the dead worker: %s", len(ids), ", ".join(ids))
            except Exception:  # the stale-heartbeat recovery of the next worker covers it
                log.exception("could not requeue the dead worker's jobs")
            delay = RESTART_BACKOFF_S[min(len(self.deaths) - 1, len(RESTART_BACKOFF_S) - 1)]
            if delay:
                await asyncio.sleep(delay)
            try:
                self.worker.restart()
                self.restarts += 1
            except Exception:
                log.exception("could not restart the worker process; retrying")
                continue
            self.degraded_since = None


PROBLEM_SCHEMA = {
    "type": "object", "title": "Problem", "required": ["type", "title", "status", "detail"],
    "description": "RFC 9457 problem details; errors names each offending field",
    "properties": {"type": {"type": "string"}, "title": {"type": "string"}, "status": {"type": "integer"},
                   "detail": {"type": "string"}, "correlation_id": {"type": "string"},
                   "errors": {"type": "array", "items": {"type": "object", "properties": {
                       "field": {"type": "string"}, "message": {"type": "string"}, "type": {"type": "string"},
                       "allowed": {"type": "object"}}}}},
}
_PROBLEM_CONTENT = {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
_PARQUET = "application/vnd.apache.parquet"
_FILE = {"200": ("the file", None), "206": ("a byte range (Range)", None),
         "304": ("not modified (If-None-Match)", ()), "400": ("malformed Range", "problem"),
         "409": ("the job did not succeed", "problem"), "416": ("Range beyond the end", "problem")}
#: what each route can answer besides its 200 and the common 403/404/422/500 (and 401
#: with a token): status -> (description, media types; "problem"; () for no body)
ROUTE_RESPONSES: dict[tuple[str, str], dict[str, tuple[str, Any]]] = {
    ("get", "/"): {"200": ("JSON links, or HTML for a browser", ("application/json", "text/html"))},
    ("post", "/processes/dispersion-campaign/execution"): {
        "400": ("the body is not JSON", "problem"), "413": ("body too large", "problem"),
        "415": ("not application/json", "problem"), "429": ("too many queued jobs (Retry-After)", "problem"),
        "503": ("the queue is unavailable (Retry-After)", "problem"),
        "507": ("the server's disk is full (Retry-After)", "problem")},
    ("get", "/jobs/{job_id}/results"): {"409": ("the job did not succeed; its finished chunks", "problem")},
    ("get", "/jobs/{job_id}/results/summary"): {"409": ("the job did not succeed", "problem")},
    ("get", "/health"): {"503": ("degraded: the worker is down and being restarted", ("application/json",))},
    ("get", "/metrics"): {"200": ("Prometheus text", ("text/plain",))},
}
for _method in ("get", "head"):
    ROUTE_RESPONSES[(_method, "/jobs/{job_id}/results/parts/{name}")] = {
        k: (d, t if t is not None else (_PARQUET,)) for k, (d, t) in _FILE.items()}
    # Parquet tables, and the job's spec.json and verdict.json
    ROUTE_RESPONSES[(_method, "/jobs/{job_id}/results/{name}")] = {
        k: (d, t if t is not None else (_PARQUET, "application/json")) for k, (d, t) in _FILE.items()}
    ROUTE_RESPONSES[(_method, "/jobs/{job_id}/report")] = {
        k: (d, t if t is not None else ("text/html",)) for k, (d, t) in _FILE.items()}
ROUTE_RESPONSES[("get", "/ui")] = ROUTE_RESPONSES[("get", "/ui/")] = {"200": ("the web page", ("text/html",))}
ROUTE_RESPONSES[("get", "/ui/jobs/{job_id}")] = {"200": ("the job's web page", ("text/html",))}
ROUTE_RESPONSES[("get", "/ui/static/{name}")] = {
    "200": ("script or style sheet", ("application/javascript", "text/javascript", "text/css"))}


def _declare_responses(schema: dict[str, Any], token: bool) -> None:
    """Every status code and media type each route can answer, in the OpenAPI document:
    FastAPI declares only the 200 (as JSON) and a 422 of its own shape."""
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            if method not in ("get", "head", "post", "put", "patch", "delete"):
                continue
            responses = op.setdefault("responses", {})
            extra = dict(ROUTE_RESPONSES.get((method, path), {}))
            common = {"403": "refused: a cross-origin change, or no token off loopback",
                      "500": "internal error (the log has the correlation_id)"}
            if "{" in path:
                common["404"] = "no such job or file"
            if op.get("parameters") or "requestBody" in op:
                common["422"] = "invalid input; errors names each field"
            if token and path != "/health" and not path.startswith("/ui"):
                common["401"] = "the bearer token is missing or wrong"
            for status, text in common.items():
                extra.setdefault(status, (text, "problem"))
            for status, (text, media) in extra.items():
                if media == "problem":
                    content = _PROBLEM_CONTENT
                elif media == ():
                    content = None
                else:
                    content = {m: {"schema": responses.get(status, {}).get("content", {})
                                   .get("application/json", {}).get("schema", {})}
                               if m == "application/json" else
                               {"schema": {"type": "string", **({} if m.startswith("text/") or m.endswith("json")
                                                                 else {"format": "binary"})}}
                               for m in media}
                entry = {"description": text}
                if content is not None:
                    entry["content"] = content
                responses[status] = entry
    # the created job's id leads to every job route (clients and fuzzers follow these)
    created = schema["paths"].get("/processes/dispersion-campaign/execution", {}).get("post", {}) \
        .get("responses", {}).get("201")
    if created is not None:
        links = {}
        for path, item in schema["paths"].items():
            if path.startswith("/jobs/{job_id}"):
                for method in item:
                    name = f"{method.upper()} {path}"
                    ref = "#/paths/" + path.replace("~", "~0").replace("/", "~1") + f"/{method}"
                    params = {"job_id": "$response.body#/jobID"}
                    if "{name}" in path:
                        params["name"] = "runs.parquet" if path.endswith("/results/{name}") else \
                            "runs-0000000000-0000000050.parquet"
                    links[name] = {"operationRef": ref, "parameters": params}
        created["links"] = links


def _openapi(app: FastAPI):
    """The generated schema plus the campaign spec's models, which the execution route
    reads from the raw body (to accept the OGC ``inputs`` wrapper) and so does not declare,
    and every response each route can give (:func:`_declare_responses`)."""
    if app.openapi_schema is None:
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        spec = CampaignSpec.model_json_schema(ref_template="#/components/schemas/{model}")
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(spec.pop("$defs", {}))
        components["CampaignSpec"] = spec
        components["Problem"] = PROBLEM_SCHEMA
        _declare_responses(schema, bool(app.state.settings.token))
        app.openapi_schema = schema
    return app.openapi_schema


def create_app(settings: Settings | None = None, *, start_worker: bool = True, runner=None) -> FastAPI:
    """The service over ``settings.data_dir``. With ``start_worker`` the app's lifespan
    starts a Worker (and stops it on shutdown: a job in flight goes back to the queue)
    with ``runner`` (a jobs.run.Runner), or else the one ``settings.scheduler`` names.
    ``app.state`` holds ``settings``, ``queue`` and ``worker`` (None until started)."""
    from importlib import metadata

    from gimbal_mc.service.routes import jobs as jobs_routes
    from gimbal_mc.service.routes import processes

    settings = settings or Settings()
    # gimbal-mc serve checks this before listening; here it also covers `uvicorn --factory`,
    # whether GIMBAL_MC_HOST or uvicorn's own --host names the address it binds
    settings.check_exposure()
    bound = launcher_host()
    if bound is not None and "host" not in settings.model_fields_set:
        settings.model_copy(update={"host": bound}).check_exposure()
    queue = JobQueue(settings.data_dir, max_queued=settings.max_queued_jobs)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        purger = Purger(queue, settings.result_retention_days * 86400.0, settings.purge_interval_s)
        purger.start()
        supervision = None
        if start_worker:
            if settings.worker_process and runner is None:
                app.state.worker = WorkerProcess(settings)
                app.state.supervisor = WorkerSupervisor(app.state.worker, queue, settings.heartbeat_s)
            else:
                app.state.worker = make_worker(queue, settings, runner)
            app.state.worker.start()
            if app.state.supervisor is not None:
                supervision = asyncio.get_running_loop().create_task(app.state.supervisor.run())
        try:
            yield
        finally:
            if supervision is not None:
                supervision.cancel()
            if app.state.worker is not None:
                # off the loop: a stop waits for the child (up to its timeout)
                await run_in_threadpool(app.state.worker.stop)
            purger.stop()
            queue.close()

    try:
        version = metadata.version("gimbal-mc")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    app = FastAPI(title="gimbal-mc", version=version, lifespan=lifespan,
                  description="Dispersion campaigns of the beta gimbal over OGC API - Processes")
    app.state.settings = settings
    app.state.queue = queue
    app.state.worker = None
    app.state.supervisor = None
    install_problem_handlers(app)
    app.include_router(processes.router)
    app.include_router(jobs_routes.router)
    try:
        from gimbal_mc.service.routes import pages
    except ModuleNotFoundError as exc:
        if exc.name != "gimbal_mc.service.routes.pages":
            raise
    else:
        app.include_router(pages.router)
    app.openapi = lambda: _openapi(app)
    # added first, so innermost: behind the bearer token check like every route
    app.add_middleware(JobStatusFastPath, queue=queue)
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    if settings.token:
        app.add_middleware(BearerAuth, token=settings.token)
    else:
        app.add_middleware(OriginCheck, allowed=settings.allowed_origins)
        app.add_middleware(ExposureGuard)
    return app
