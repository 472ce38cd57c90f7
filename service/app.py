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

import hmac
import logging
import multiprocessing
import contextlib
import os
import re
import signal
import threading
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from gimbal_mc.jobs.queue import JobQueue
from gimbal_mc.jobs.spec import CampaignSpec
from gimbal_mc.service.routes import Problem, install_problem_handlers, problem_response
from gimbal_mc.service.routes.jobs import status_json
from gimbal_mc.service.routes.processes import _prefers_html
from gimbal_mc.service.settings import Settings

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


#: ``GET /jobs/{id}`` with an id of the queue's alphabet (routes.jobs.JOB_ID)
STATUS_PATH = re.compile(r"^/jobs/([A-Za-z0-9_-]{1,64})$")


class JobStatusFastPath:
    """``GET /jobs/{id}`` of a known job, answered before FastAPI's routing.

    It is the polling hot path (50 clients polling twice a second are 100 requests/s, on
    the cores the campaign runs on), and FastAPI's routing, dependency solving and inner
    middleware cost more than the query and the encoding themselves: 0.16-0.24 ms per
    request in the app through the router against 0.07 ms here; under uvicorn 0.7-0.8 ms
    of server CPU per request against 0.43 ms (measured on the 2-core machine). The body
    is the route's own (``routes.jobs.status_json``); everything else, an unknown id (the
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


def make_worker(queue: JobQueue, settings: Settings, runner=None):
    from gimbal_mc.jobs.worker import Worker

    # None: the worker's in-process default; distributed is imported only for a cluster
    if runner is None and settings.scheduler:
        from gimbal_mc.jobs.dask_runner import make_runner

        runner = make_runner(settings.scheduler)
    return Worker(queue, runner=runner, max_running=settings.max_running_jobs,
                  heartbeat_s=settings.heartbeat_s, stale_after_s=settings.stale_after_s,
                  chunk=settings.chunk_samples)


def _die_with_parent(parent_pid: int) -> None:
    """A worker must not outlive its server (after a kill -9 the restarted server's
    worker takes the job over): SIGKILL on the parent's death where the kernel sends it
    (Linux PR_SET_PDEATHSIG), and a watchdog on the parent pid every 0.2 s."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            threading.Event().wait(0.2)

    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=watch, name="gimbal-mc parent watch", daemon=True).start()


#: how much lower than the server the worker process runs (os.nice increment)
WORKER_NICENESS = 10


def _worker_process_main(settings_data: dict, wake, rate, parent_pid: int) -> None:
    """The child process: a Worker on the server's data directory until SIGTERM, which
    stops it cleanly (the job in flight goes back to the queue)."""
    _die_with_parent(parent_pid)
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
    worker = make_worker(queue, settings)
    worker.start()
    try:
        while not stop.is_set():
            if wake.wait(0.25):
                wake.clear()
                worker.wake()
            rate.value = worker.samples_per_second()
    finally:
        worker.stop()
        queue.close()


class WorkerProcess:
    """A Worker in a child process (spawned: a fresh interpreter, no inherited threads or
    locks), with the Worker interface the routes use: start, stop, wake, samples_per_second."""

    def __init__(self, settings: Settings):
        ctx = multiprocessing.get_context("spawn")
        self._wake = ctx.Event()
        self._rate = ctx.Value("d", 0.0, lock=False)
        self._proc = ctx.Process(target=_worker_process_main, name="gimbal-mc worker", daemon=True,
                                 args=(settings.model_dump(mode="json"), self._wake, self._rate, os.getpid()))

    def start(self) -> None:
        self._proc.start()

    def stop(self, timeout: float = 20.0) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout)
        if self._proc.is_alive():  # stuck in a chunk: the next worker's stale recovery takes the job
            self._proc.kill()
            self._proc.join(5)

    def wake(self) -> None:
        self._wake.set()

    def is_alive(self) -> bool:
        return self._proc.is_alive()

    def samples_per_second(self) -> float:
        return float(self._rate.value) if self._proc.is_alive() else 0.0


def _openapi(app: FastAPI):
    """The generated schema plus the campaign spec's models, which the execution route
    reads from the raw body (to accept the OGC ``inputs`` wrapper) and so does not declare."""
    if app.openapi_schema is None:
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        spec = CampaignSpec.model_json_schema(ref_template="#/components/schemas/{model}")
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(spec.pop("$defs", {}))
        components["CampaignSpec"] = spec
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
    # gimbal-mc serve checks this before listening; here it also covers `uvicorn --factory`
    # when GIMBAL_MC_HOST names the address uvicorn binds
    settings.check_exposure()
    queue = JobQueue(settings.data_dir, max_queued=settings.max_queued_jobs)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        purger = Purger(queue, settings.result_retention_days * 86400.0, settings.purge_interval_s)
        purger.start()
        if start_worker:
            if settings.worker_process and runner is None:
                app.state.worker = WorkerProcess(settings)
            else:
                app.state.worker = make_worker(queue, settings, runner)
            app.state.worker.start()
        try:
            yield
        finally:
            if app.state.worker is not None:
                app.state.worker.stop()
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
    return app
