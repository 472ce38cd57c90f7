"""The job-service test helpers: ``LiveServer`` (``gimbal-mc serve`` under uvicorn in a
subprocess on a free loopback port, with its own data directory and ``GIMBAL_MC_*``
settings), ``wait_for``, ``finished``, ``free_port`` and ``ROOT``.

A module of its own rather than conftest.py's, so that the test files import it by a name
no other folder's conftest shares (``from servers import ...``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("CHROMIUM_PATH", "/usr/bin/chromium")
# without the background-networking flags chromium keeps trying to reach Google's
# services, and on a closed network those attempts fail the page's own connections
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

START_TIMEOUT_S = 90.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    def __init__(self, base: Path, cwd: Path | None = None, **settings: Any):
        self.base = base
        self.cwd = ROOT if cwd is None else cwd  # the server's working directory
        self.data_dir = base / "data"
        self.log_path = base / "server.log"
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.token = settings.get("token")
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("GIMBAL_MC_")}
        self.env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
        for key, value in settings.items():
            if value is not None:
                self.env[f"GIMBAL_MC_{key.upper()}"] = str(value)
        self.proc: subprocess.Popen | None = None
        #: run in the server's process before exec (a resource limit, for a test)
        self.preexec_fn = None

    def start(self) -> "LiveServer":
        cmd = [sys.executable, "-m", "gimbal_mc.service.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--data-dir", str(self.data_dir), "--log-level", "warning"]
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, cwd=self.cwd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                     preexec_fn=self.preexec_fn)
        log.close()
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.url}/health", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"server did not answer /health in {START_TIMEOUT_S} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def client(self, **kw: Any) -> httpx.Client:
        kw.setdefault("timeout", 30)
        return httpx.Client(base_url=self.url, headers=self.headers(), **kw)

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs (a crash)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        """SIGTERM: uvicorn's graceful shutdown (the worker gives its job back)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()

    def restart(self) -> "LiveServer":
        """Stop (if running) and start again on the same port and data directory."""
        self.stop()
        return self.start()


def wait_for(client: httpx.Client, job_id: str, predicate, timeout: float = 120.0, poll: float = 0.1) -> dict:
    """Poll GET /jobs/{id} until ``predicate(job)``; the last status document."""
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/jobs/{job_id}").raise_for_status().json()
        if predicate(job):
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['status']} ({job['samples_done']}/{job['samples_total']}) "
                                 f"after {timeout} s")
        time.sleep(poll)


def finished(job: dict) -> bool:
    return job["status"] in ("successful", "failed", "dismissed")
