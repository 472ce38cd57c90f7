"""``gimbal-mc serve`` (the job service) and its client commands ``submit``, ``status``,
``jobs``, ``cancel`` and ``fetch``.

The client finds the server in ``--server``, else ``GIMBAL_MC_SERVER``, else
http://127.0.0.1:8000, and sends ``GIMBAL_MC_TOKEN`` as the bearer token. A spec is
validated here first (the same ``CampaignSpec`` as the server's), so a bad file fails
without a round trip. A server error becomes one line: exit 2 for a 422 (bad input), 1
otherwise; a server that cannot be reached says so, without a traceback.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable

import click

from gimbal_mc.service.cli_common import (EXIT_USAGE, Choice, FloatRange, InputError, _fmt, _load_spec, command,
                                          flag, option)

DEFAULT_SERVER = "http://127.0.0.1:8000"
#: what ``fetch`` downloads: URL path under /jobs/<id>/ -> file name in --out
FINISHED = ("successful", "failed", "dismissed")
#: GIL switch interval of the server process (see cmd_serve)
SWITCH_INTERVAL_S = 0.001
#: seconds uvicorn keeps an idle client connection open
KEEP_ALIVE_S = 75


class ServerError(Exception):
    """The server answered with an error, or could not be reached."""

    def __init__(self, message: str, code: int = 1):
        self.code = code
        super().__init__(message)


def _client_command(fn: Callable[[Any], int]) -> Callable[[Any], int]:
    @functools.wraps(fn)
    def run(args) -> int:
        try:
            return fn(args)
        except ServerError as exc:
            print(f"gimbal-mc: error: {exc}", file=sys.stderr)
            return exc.code
    return run


class Client:
    """The REST API over httpx, with the bearer token and one-line errors."""

    def __init__(self, server: str | None = None, token: str | None = None, timeout: float = 30.0):
        import httpx

        self.server = (server or os.environ.get("GIMBAL_MC_SERVER") or DEFAULT_SERVER).rstrip("/")
        token = token if token is not None else os.environ.get("GIMBAL_MC_TOKEN")
        headers = {"Accept": "application/json"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.http = httpx.Client(base_url=self.server, headers=headers, timeout=timeout)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.http.close()

    def _check(self, response) -> None:
        if response.status_code < 400:
            return
        try:
            problem = response.json()
            detail = problem.get("detail") or problem.get("title") or response.reason_phrase
        except ValueError:
            detail = response.text.strip()[:200] or response.reason_phrase
        code = EXIT_USAGE if response.status_code == 422 else 1
        raise ServerError(f"{response.status_code} {response.reason_phrase}: {detail}", code)

    def request(self, method: str, path: str, **kw) -> Any:
        import httpx

        try:
            response = self.http.request(method, path, **kw)
        except httpx.ConnectError:
            raise ServerError(f"cannot connect to {self.server}: connection refused "
                              f"(is 'gimbal-mc serve' running there? set --server or GIMBAL_MC_SERVER)") from None
        except httpx.TimeoutException:
            raise ServerError(f"{self.server} did not answer {method} {path} in time") from None
        except httpx.HTTPError as exc:
            raise ServerError(f"{method} {self.server}{path}: {exc}") from None
        self._check(response)
        return response

    def json(self, method: str, path: str, **kw) -> Any:
        return self.request(method, path, **kw).json()

    def download(self, path: str, dest: Path) -> tuple[int, int]:
        """Stream ``path`` into ``dest`` through ``dest.part`` (the file is whole or absent).
        An interrupted download leaves ``dest.part`` and the server's ETag beside it; the
        next call resumes with ``Range`` and ``If-Range`` (a file that changed on the server
        since then comes whole again). Returns (bytes in the file, bytes it resumed from)."""
        import httpx

        tmp = dest.with_name(dest.name + ".part")
        tag_file = dest.with_name(dest.name + ".part.etag")
        headers: dict[str, str] = {}
        have = tmp.stat().st_size if tmp.is_file() else 0
        if have and tag_file.is_file():
            headers = {"Range": f"bytes={have}-", "If-Range": tag_file.read_text().strip()}
        try:
            with self.http.stream("GET", path, headers=headers) as response:
                if response.status_code == 416:  # the part is already whole (or stale): start over
                    response.read()
                    tmp.unlink(missing_ok=True)
                    tag_file.unlink(missing_ok=True)
                    return self.download(path, dest)
                if response.status_code >= 400:
                    response.read()
                    self._check(response)
                resumed = have if response.status_code == 206 else 0
                etag = response.headers.get("etag")
                if etag:
                    tag_file.write_text(etag)
                with open(tmp, "ab" if resumed else "wb") as fh:
                    for block in response.iter_bytes(1 << 16):
                        fh.write(block)
        except httpx.ConnectError:
            raise ServerError(f"cannot connect to {self.server}: connection refused") from None
        except httpx.HTTPError as exc:  # the part stays for the next fetch to resume
            raise ServerError(f"GET {self.server}{path}: {exc} (rerun fetch to resume)") from None
        os.replace(tmp, dest)
        tag_file.unlink(missing_ok=True)
        return dest.stat().st_size, resumed


# --------------------------------------------------------------------------- serve

def cmd_serve(args) -> int:
    from pydantic import ValidationError

    from gimbal_mc.service.settings import InsecureBind, Settings

    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "data_dir": args.data_dir,
                                   "max_running_jobs": args.workers, "scheduler": args.scheduler}.items()
                 if v is not None}
    try:
        settings = Settings(**overrides)
        settings.check_exposure()
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(x) for x in err["loc"])
        raise InputError(field, err["msg"]) from None
    except InsecureBind as exc:
        raise InputError("host", str(exc).removeprefix("host: ")) from None

    import uvicorn

    from gimbal_mc.service.app import create_app

    runner = None
    if settings.scheduler:
        from gimbal_mc.jobs.dask_runner import SchedulerError, make_runner

        try:  # connect before listening: a wrong address is bad input, not a failed startup
            runner = make_runner(settings.scheduler)
        except SchedulerError as exc:
            raise InputError("scheduler", str(exc).split(": ", 1)[-1]) from None
        if settings.worker_process:  # the worker process connects on its own
            runner.close()
            runner = None

    # the worker's Python (between nogil kernel calls) and the event loop share the GIL;
    # a waiting thread gets it after at most this long (default 5 ms), and a request
    # needs it several times, so a shorter interval bounds the latency a campaign adds
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    app = create_app(settings, runner=runner)
    print(f"gimbal-mc serve: http://{settings.host}:{settings.port} data {settings.data_dir.resolve()} "
          f"runner {settings.scheduler or 'in-process'}, {settings.max_running_jobs} concurrent job(s)"
          f"{', bearer token required' if settings.token else ''}", file=sys.stderr, flush=True)
    # keep-alive well above a polling client's interval and above httpx's own 5 s pool
    # expiry: a server closing an idle connection just as the client reuses it fails
    # that request (the keep-alive race)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level,
                access_log=args.log_level in ("info", "debug"), timeout_keep_alive=KEEP_ALIVE_S,
                timeout_graceful_shutdown=15)
    return 0


# --------------------------------------------------------------------------- client commands

def _state(job: dict[str, Any]) -> str:
    """The status, with the phase while there is one: ``running/finalizing`` after the
    last sample (the status alone would sit at "running 100 %" for seconds)."""
    return f"{job['status']}/{job['phase']}" if job.get("phase") else job["status"]


def _print_status(job: dict[str, Any]) -> None:
    print(f"{job['jobID']}  {_state(job):<10}  {job['progress']:>3}%  {job['samples_done']}/{job['samples_total']} "
          f"samples  {job['name']}" + (f"  ({job['message']})" if job.get("message") else ""))


def _wait(client: Client, job: dict[str, Any], poll_s: float, quiet: bool) -> dict[str, Any]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[status]}"), TimeElapsedColumn())
    with Progress(*columns, disable=quiet, transient=False) as bar:
        task = bar.add_task(job["name"], total=max(job["samples_total"], 1), status=_state(job))
        phase = job.get("phase")
        while job["status"] not in FINISHED:
            time.sleep(poll_s)
            job = client.json("GET", f"/jobs/{job['jobID']}")
            bar.update(task, completed=job["samples_done"], total=max(job["samples_total"], 1),
                       status=_state(job))
            if job.get("phase") and job.get("phase") != phase and not quiet:
                # one line as the phase begins, for a log that keeps no progress bar
                bar.console.print(job.get("message") or job["phase"])
            phase = job.get("phase")
    return job


@_client_command
def cmd_submit(args) -> int:
    spec = _load_spec(args.spec)
    headers = {"Idempotency-Key": args.idempotency_key} if args.idempotency_key else {}
    with Client(args.server) as client:
        job = client.json("POST", "/processes/dispersion-campaign/execution", json=spec.model_dump(mode="json"),
                          headers=headers, params={"priority": args.priority})
        if args.json and not args.wait:
            print(json.dumps(job, indent=2))
            return 0
        if not args.wait:
            _print_status(job)
            return 0
        print(f"job {job['jobID']} {job['status']} at {client.server}/jobs/{job['jobID']}", file=sys.stderr)
        job = _wait(client, job, args.poll, args.quiet)
        if job["status"] == "successful" and not args.json:  # the answer, not only the status
            from gimbal_mc.service.cli_summary import served_verdict

            verdict = served_verdict(client, job["jobID"])
    if args.json:
        print(json.dumps(job, indent=2))
    else:
        for line in verdict if job["status"] == "successful" else []:
            print(f"- {line}")
        _print_status(job)  # the last line, as without --wait
    return 0 if job["status"] == "successful" else 1


@_client_command
def cmd_status(args) -> int:
    with Client(args.server) as client:
        job = client.json("GET", f"/jobs/{args.id}")
        if args.wait:
            job = _wait(client, job, args.poll, args.quiet)
    if args.json:
        print(json.dumps(job, indent=2))
    else:
        for key in ("jobID", "name", "status", "phase", "progress", "samples_done", "samples_total", "message",
                    "created", "started", "finished", "updated"):
            print(f"{key:<14} {_fmt(job.get(key))}")
    return 0


@_client_command
def cmd_jobs(args) -> int:
    params: dict[str, Any] = {"limit": args.limit, "offset": args.offset}
    if args.status:
        params["status"] = args.status
    with Client(args.server) as client:
        page = client.json("GET", "/jobs", params=params)
    if args.json:
        print(json.dumps(page, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{page['numberMatched']} jobs (showing {page['numberReturned']} from {args.offset})")
    table.add_column("id", no_wrap=True, min_width=22)
    for col in ("name", "status", "progress", "samples", "created"):
        table.add_column(col, justify="right" if col in ("progress", "samples") else "left")
    for job in page["jobs"]:
        table.add_row(job["jobID"], job["name"], _state(job), f"{job['progress']}%",
                      f"{job['samples_done']}/{job['samples_total']}", job["created"])
    Console().print(table)
    return 0


@_client_command
def cmd_cancel(args) -> int:
    with Client(args.server) as client:
        job = client.json("DELETE", f"/jobs/{args.id}")
    _print_status(job)
    return 0


@_client_command
def cmd_fetch(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with Client(args.server) as client:
        job = client.json("GET", f"/jobs/{args.id}")
        if job["status"] != "successful":
            raise ServerError(f"job {args.id} is {job['status']} ({job['samples_done']}/{job['samples_total']} "
                              f"samples): only a successful job has results to fetch")
        # every file the results document links (Parquet, the spec, the verdict, the
        # trajectories) and the report: a complete campaign directory
        links = client.json("GET", f"/jobs/{args.id}/results")
        files = {doc["href"]: doc["href"].rsplit("/", 1)[-1] for key, doc in links.items()
                 if key not in ("summary_json", "report")}
        files[f"/jobs/{args.id}/report"] = "report.html"
        for href, name in files.items():
            size, resumed = client.download(href, out / name)
            print(f"{out / name}  {size} bytes" + (f" (resumed at {resumed})" if resumed else ""))
    return 0


# --------------------------------------------------------------------------- commands

def _client_options() -> list[click.Option]:
    return [option("--server", default=None, metavar="URL",
                   help=f"service URL (default: $GIMBAL_MC_SERVER or {DEFAULT_SERVER})"),
            flag("--json", "print the server's JSON")]


def _wait_options() -> list[click.Option]:
    return [flag("--wait", "show a progress bar until the job finishes"),
            option("--poll", type=FloatRange(min=0.0, min_open=True), default=0.5, metavar="S",
                   help="seconds between polls with --wait"),
            flag("--quiet", "no progress bar with --wait")]


#: the statuses OGC API - Processes defines, which /jobs?status= filters on
JOB_STATUSES = ("accepted", "running", "successful", "failed", "dismissed")

# serve's port, workers and the client's priority, limit and offset stay plain integers:
# Settings and the server check them, with the same messages as for the environment and the API
COMMANDS = [
    command("serve", cmd_serve,
            "run the REST job service (uvicorn, one process)\n\n"
            "Settings not given here come from GIMBAL_MC_* environment variables "
            "(see service/settings.py); GIMBAL_MC_TOKEN sets the bearer token.",
            short_help="run the REST job service (uvicorn, one process)", params=[
                option("--host", default=None, help="bind address (default 127.0.0.1; others need a token)"),
                option("--port", type=int, default=None, help="port (default 8000)"),
                option("--data-dir", default=None, metavar="DIR", help="queue and results (default ./gimbal-mc-data)"),
                option("--workers", type=int, default=None, metavar="N", help="jobs running at once (default 1)"),
                option("--scheduler", default=None, metavar="ADDRESS",
                       help="Dask scheduler (tcp://HOST:8786): chunks run on that cluster"),
                option("--log-level", default="info", type=Choice(("critical", "error", "warning", "info", "debug")),
                       help="uvicorn's log level (default info)"),
            ]),
    command("submit", cmd_submit, "queue a campaign spec on a server", [
        click.Argument(["spec"]),
        *_client_options(),
        *_wait_options(),
        option("--priority", type=int, default=0, help="higher runs first (-100..100, default 0)"),
        option("--idempotency-key", default=None, metavar="KEY", help="the same key returns the same job"),
    ]),
    command("status", cmd_status, "a job's status and progress", [
        click.Argument(["id"]), *_client_options(), *_wait_options(),
    ]),
    command("jobs", cmd_jobs, "list a server's jobs, newest first", [
        *_client_options(),
        option("--status", type=Choice(JOB_STATUSES), default=None, help="only jobs of this status"),
        option("--limit", type=int, default=50, help="jobs per page (default 50)"),
        option("--offset", type=int, default=0, help="jobs to skip (default 0)"),
    ]),
    command("cancel", cmd_cancel, "dismiss a queued or running job (finished chunks are kept)", [
        click.Argument(["id"]), *_client_options(),
    ]),
    command("fetch", cmd_fetch, "download a successful job's Parquet files and report", [
        click.Argument(["id"]),
        option("--out", required=True, type=click.Path(file_okay=False), metavar="DIR", help="directory for the files"),
        *_client_options(),
    ]),
]
