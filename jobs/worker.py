"""The queue worker: claims jobs from a :class:`jobs.queue.JobQueue` and runs them.

One supervisor thread polls the queue: it requeues stale jobs (at start and every
``stale_after_s / 2``), heartbeats every running job every ``heartbeat_s`` whatever the
length of the chunk in flight, and claims jobs while fewer than ``max_running`` run.
Each job runs ``jobs.run.run_campaign(spec, queue.job_dir(id), resume=True)`` in its
own thread, so a requeued job resumes from its last completed chunk.

A job stops after the chunk in flight (run_campaign's ``should_stop``) when a heartbeat
is refused (the job was dismissed, or requeued because this worker looked dead) or
when the worker stops; on a clean stop the job goes straight back to the queue
(:meth:`JobQueue.release`). Any exception from the campaign marks the job FAILED with
the message; it never ends the job thread's caller or the supervisor.

With ``isolate`` (the service's default) each job's ``run_campaign`` runs in a warm
child process, a campaign host, and a stop kills that process: a dismissed job stops
within a poll (0.05 s) of the refused heartbeat, whether it is in a chunk of any length,
in the statistics or in the report. Only the chunk in flight is lost; the finished part
files are written atomically and stay. A host that dies on its own (the OOM killer)
fails its job with that reason; the next job gets a fresh host.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import secrets
import signal
import socket
import sqlite3
import threading
import time
from dataclasses import dataclass, field

from gimbal_mc.jobs import run, store
from gimbal_mc.jobs.queue import Job, JobQueue, JobStatus
from gimbal_mc.jobs.spec import CampaignSpec

log = logging.getLogger(__name__)

#: chunks a job is cut into by default: progress and cancel every ~5 %
CHUNKS_PER_JOB = 20
MIN_CHUNK = 10
MAX_CHUNK = 2000


def default_chunk(spec: CampaignSpec) -> int:
    """Chunk size for ``spec``: about 1/20 of its samples, within [10, 2000]. It depends
    on the spec alone, so a job resumed by another process cuts the same chunks (the
    results do not depend on the chunk size; run_campaign's resume does)."""
    total = run.checkpoints(spec)[-1]
    return max(MIN_CHUNK, min(MAX_CHUNK, -(-total // CHUNKS_PER_JOB)))


#: how often a job thread looks at its stop flag and its campaign host's messages
HOST_POLL_S = 0.05
#: the status message of a job in each phase run_campaign reports (``phase(name)``)
PHASE_MESSAGES = {"finalizing": "finalizing: statistics and report"}


def die_with_parent(parent_pid: int, *, pdeathsig: bool = True) -> None:
    """A child must not outlive its parent (after a kill -9 the restarted server's
    worker takes the job over): SIGKILL on the parent's death where the kernel sends it
    (Linux PR_SET_PDEATHSIG), and a watchdog on the parent pid every 0.2 s. The kernel
    signal follows the parent *thread* that started the child, so a child started from
    a short-lived thread (a campaign host) relies on the watchdog alone."""
    if pdeathsig:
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


def _host_main(conn, parent_pid: int) -> None:
    """A campaign host: warm the kernels, then run one campaign per request until the
    pipe closes. It reports progress and the outcome over the pipe; its parent kills it
    to cancel, so nothing here needs to poll for a stop."""
    die_with_parent(parent_pid, pdeathsig=False)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C on the server: the parent stops us
    from gimbal_mc import engine

    engine.warmup()
    conn.send(("ready",))
    while True:
        try:
            spec_data, out, chunk = conn.recv()
        except (EOFError, OSError):
            return
        try:
            spec = CampaignSpec.model_validate(spec_data)
            result = run.run_campaign(spec, out, chunk=chunk, resume=True,
                                      progress=lambda d, t, sec: conn.send(("progress", d, t, sec)),
                                      phase=lambda name: conn.send(("phase", name)))
            conn.send(("done", result.n_samples))
        except Exception as exc:  # noqa: BLE001 (reported as the job's failure; the host lives on)
            log.exception("campaign in %s failed", out)
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class _Host:
    """One campaign host process and the parent's end of its pipe."""

    def __init__(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_host_main, args=(child, os.getpid()), name="gimbal-mc campaign",
                                daemon=True)
        self.proc.start()
        child.close()
        self.ready = False

    def wait_ready(self, stop: threading.Event) -> bool:
        """True once warmed up; False if ``stop`` is set first. Raises if the host dies."""
        while not self.ready:
            if stop.is_set():
                return False
            if self.conn.poll(HOST_POLL_S):
                try:
                    msg = self.conn.recv()
                except (EOFError, OSError):
                    raise RuntimeError(f"the campaign process exited while starting (exit code "
                                       f"{self.proc.exitcode})") from None
                self.ready = msg[0] == "ready"
        return True

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.conn.close()


class _HostPool:
    """Warm campaign hosts: one is started ahead, so a job does not wait for the imports
    and the kernel load (seconds), and a killed host is replaced at once."""

    def __init__(self) -> None:
        self._idle: list[_Host] = []
        self._lock = threading.Lock()

    def prewarm(self) -> None:
        with self._lock:
            if not self._idle:
                self._idle.append(_Host())

    def acquire(self) -> _Host:
        with self._lock:
            while self._idle:
                host = self._idle.pop()
                if host.proc.is_alive():
                    return host
                host.kill()
        return _Host()

    def release(self, host: _Host) -> None:
        with self._lock:
            self._idle.append(host)

    def discard(self, host: _Host) -> None:
        host.kill()
        self.prewarm()

    def close(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for host in idle:
            host.kill()


_WARMUP = threading.Lock()
_KERNEL = threading.Lock()


class _OneAtATime(run.LocalRunner):
    """The in-process runner, one chunk at a time across every job of this process."""

    def run_segments(self, spec, segments):
        for seg in segments:
            with _KERNEL:
                rows = run.simulate_chunk(spec, *seg)
            yield seg, rows


@dataclass
class _Active:
    job: Job
    thread: threading.Thread | None = None
    samples_done: int = 0
    #: samples already on disk when this worker took the job (a resumed job)
    samples_at_start: int | None = None
    seconds: float = 0.0
    last_beat: float = field(default_factory=time.monotonic)
    stop: threading.Event = field(default_factory=threading.Event)
    #: why it stops: "dismissed" (refused heartbeat), "shutdown" (Worker.stop), or
    #: "reclaimed" (requeued and claimed back by this worker: give it back to the queue)
    reason: str = ""


class Worker:
    """Runs queued campaigns in background threads (see the module docstring).

    ``runner``: where chunks are simulated (default: in this process, run.LocalRunner).
    ``chunk``: samples per chunk, or None for :func:`default_chunk`. A job must be
    resumed with the chunk size it started with, so change it only between jobs.
    ``isolate``: run each job in a campaign host process, killed on a stop (module
    docstring); only without a ``runner`` (a Dask runner stops between chunks).
    """

    def __init__(self, queue: JobQueue, *, runner: run.Runner | None = None, max_running: int = 1,
                 heartbeat_s: float = 2.0, stale_after_s: float = 30.0, poll_s: float = 0.5,
                 name: str | None = None, chunk: int | None = None, isolate: bool = False):
        if max_running < 1:
            raise ValueError(f"max_running: must be >= 1, got {max_running}")
        if heartbeat_s <= 0 or poll_s <= 0:
            raise ValueError("heartbeat_s and poll_s: must be > 0")
        if stale_after_s <= heartbeat_s:
            raise ValueError(f"stale_after_s: must exceed heartbeat_s ({heartbeat_s}), got {stale_after_s}")
        self.queue = queue
        self.runner = runner
        self.max_running = max_running
        self.heartbeat_s = heartbeat_s
        self.stale_after_s = stale_after_s
        self.poll_s = poll_s
        self.chunk = chunk
        self.name = name or f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(3)}"
        self._active: dict[str, _Active] = {}
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._wake = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._samples_processed = 0
        self._warm = False
        self._beat_now = False
        self._hosts = _HostPool() if isolate and runner is None else None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Requeue stale jobs, then poll the queue in a daemon thread."""
        if self._supervisor is not None and self._supervisor.is_alive():
            return
        self._stopping.clear()
        if self._hosts is not None:
            self._hosts.prewarm()
        self._recover()
        self._supervisor = threading.Thread(target=self._supervise, name=f"gimbal-mc worker {self.name}",
                                            daemon=True)
        self._supervisor.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop claiming; ask running jobs to stop after their chunk in flight and give
        them back to the queue. A job still running after ``timeout`` s is left to the
        stale-heartbeat recovery of the next worker."""
        self._stopping.set()
        self._wake.set()
        deadline = time.monotonic() + timeout
        # the supervisor first: a job it is claiming right now must be in the list below
        if self._supervisor is not None:
            self._supervisor.join(max(0.0, deadline - time.monotonic()))
        with self._lock:
            active = list(self._active.values())
        for a in active:
            a.reason = a.reason or "shutdown"
            a.stop.set()
        for a in active:
            if a.thread is not None:
                a.thread.join(max(0.0, deadline - time.monotonic()))
        if self._hosts is not None:
            self._hosts.close()

    def wake(self) -> None:
        """Claim now rather than at the next poll (e.g. right after a submit), and
        heartbeat every running job now (right after a dismiss: the refused heartbeat
        stops the job without waiting for ``heartbeat_s``)."""
        self._beat_now = True
        self._wake.set()

    # ------------------------------------------------------------------ figures
    def samples_per_second(self) -> float:
        """Current throughput: over the running jobs, samples simulated by this worker
        divided by the time it has spent on each; 0.0 when idle."""
        with self._lock:
            active = list(self._active.values())
        rate = 0.0
        for a in active:
            if a.samples_at_start is not None and a.seconds > 0:
                rate += (a.samples_done - a.samples_at_start) / a.seconds
        return rate

    def samples_processed(self) -> int:
        """Samples simulated by this worker since it was created (a counter)."""
        with self._lock:
            return self._samples_processed

    def running_jobs(self) -> list[str]:
        with self._lock:
            return list(self._active)

    # ------------------------------------------------------------------ supervisor
    def _recover(self) -> None:
        try:
            ids = self.queue.recover_stale(self.stale_after_s)
        except Exception:  # a locked or unreadable database must not end the worker
            log.exception("recover_stale failed")
            return
        if ids:
            log.warning("requeued %d job(s) with stale heartbeats: %s", len(ids), ", ".join(ids))

    def _supervise(self) -> None:
        last_recover = time.monotonic()
        while not self._stopping.is_set():
            try:
                now = time.monotonic()
                if now - last_recover >= self.stale_after_s / 2:
                    self._recover()
                    last_recover = now
                self._heartbeat_all()
                self._claim_while_free()
            except Exception:
                log.exception("worker loop error (continuing)")
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _heartbeat_all(self) -> None:
        with self._lock:
            active = list(self._active.values())
        now = time.monotonic()
        beat_all, self._beat_now = self._beat_now, False
        for a in active:
            if beat_all or now - a.last_beat >= self.heartbeat_s:
                self._beat(a)

    def _beat(self, a: _Active) -> None:
        a.last_beat = time.monotonic()
        try:
            alive = self.queue.heartbeat(a.job.id, self.name, a.samples_done)
        except sqlite3.Error:
            # a database that is locked or briefly unwritable is not a reason to fail the
            # job; if it lasts past stale_after_s the job is requeued and resumed
            log.exception("heartbeat of job %s failed", a.job.id)
            return
        if not alive:
            a.reason = a.reason or "dismissed"
            a.stop.set()

    def _claim_while_free(self) -> None:
        while not self._stopping.is_set():
            with self._lock:
                if len(self._active) >= self.max_running:
                    return
            job = self.queue.claim(self.name, max_running=self.max_running)
            if job is None:
                return
            with self._lock:
                if job.id in self._active:
                    # our own job, requeued while our heartbeats were late (a stalled
                    # process) and claimed back: the thread still running it goes on,
                    # or, if told to stop meanwhile, gives it back to the queue
                    self._active[job.id].reason = "reclaimed"
                    continue
            a = _Active(job=job, samples_done=job.samples_done)
            a.thread = threading.Thread(target=self._run_job, args=(a,), name=f"gimbal-mc job {job.id}",
                                        daemon=True)
            with self._lock:
                self._active[job.id] = a
            a.thread.start()

    # ------------------------------------------------------------------ one job
    def _runner(self) -> run.Runner:
        if self.runner is not None:
            return self.runner
        from gimbal_mc import engine
        import numba

        with _WARMUP:
            if not self._warm:
                engine.warmup()
                self._warm = True
        if self.max_running > 1 and numba.threading_layer() == "workqueue":
            # Numba's fallback thread pool aborts the process when two threads launch
            # parallel kernels at once (OpenMP and TBB allow it): run one chunk at a time
            return _OneAtATime()
        return run.LocalRunner()

    def _run_job(self, a: _Active) -> None:
        job = a.job
        try:
            status, message, n = self._campaign(a)
        except BaseException as exc:  # noqa: BLE001 (the job fails, the worker lives)
            status, message, n = JobStatus.FAILED, f"{type(exc).__name__}: {exc}", None
            log.exception("job %s failed", job.id)
        # leave the active set before the row changes: once the job is back in the queue
        # (release) a claim by this worker must start a new thread, not find this one
        with self._lock:
            self._active.pop(job.id, None)
            reason = a.reason
        try:
            if status is None:
                if reason in ("shutdown", "reclaimed"):
                    self.queue.release(job.id, self.name)
            else:
                self.queue.finish(job.id, self.name, status, message, samples_done=n)
            if reason == "dismissed":
                # this worker no longer writes to the job's directory: retention may delete it
                self.queue.detach(job.id, self.name)
        except Exception:
            log.exception("could not record the end of job %s (recovery will requeue it)", job.id)
        finally:
            self._wake.set()

    def _campaign(self, a: _Active) -> tuple[JobStatus | None, str, int | None]:
        """Run the job; (final status or None when it stopped unfinished, message, samples)."""
        job = a.job
        try:
            spec = CampaignSpec.model_validate(job.spec)
        except Exception as exc:
            return JobStatus.FAILED, f"invalid spec: {exc}", None
        chunk = self.chunk or default_chunk(spec)
        runner = self._runner() if self._hosts is None else None

        # what earlier runs left on disk, so a resumed job's rate counts only this run's samples
        on_disk = sum(b - s for s, b in store.completed_segments(self.queue.job_dir(job.id)))
        with self._lock:
            a.samples_done = a.samples_at_start = on_disk

        def progress(done: int, total: int, seconds: float) -> None:
            with self._lock:
                self._samples_processed += max(0, done - a.samples_done)
                a.samples_done = done
                a.seconds = seconds
            self._beat(a)

        def phase(name: str) -> None:
            # the seconds of merging, statistics and report after the last sample: the
            # status says so instead of sitting at 100 % "running"
            try:
                if not self.queue.set_phase(job.id, self.name, name, PHASE_MESSAGES.get(name, name)):
                    a.reason = a.reason or "dismissed"
                    a.stop.set()
            except sqlite3.Error:
                log.exception("could not record phase %s of job %s", name, job.id)

        if self._hosts is not None:
            return self._campaign_in_host(a, spec, chunk, progress, phase)
        try:
            result = run.run_campaign(spec, self.queue.job_dir(job.id), chunk=chunk, resume=True,
                                      progress=progress, runner=runner, should_stop=a.stop.is_set, phase=phase)
        except run.Cancelled:
            # dismissed: the row already says so; requeued or shut down: another run resumes it
            return None, "", None
        return JobStatus.SUCCESSFUL, "", result.n_samples

    def _campaign_in_host(self, a: _Active, spec: CampaignSpec, chunk: int, progress: run.Progress,
                          phase) -> tuple[JobStatus | None, str, int | None]:
        """Run the job in a campaign host, relaying its progress; a stop kills the host."""
        host = self._hosts.acquire()
        reusable = False
        try:
            if not host.wait_ready(a.stop):
                reusable = True  # stopped before it started: the host is still good
                return None, "", None
            host.conn.send((spec.model_dump(mode="json"), str(self.queue.job_dir(a.job.id)), chunk))
            while True:
                if a.stop.is_set():
                    return None, "", None
                if not host.conn.poll(HOST_POLL_S):
                    continue
                try:
                    msg = host.conn.recv()
                except (EOFError, OSError):
                    host.proc.join(1)
                    return (JobStatus.FAILED, f"the campaign process died (exit code {host.proc.exitcode}; "
                            "killed, or out of memory); its finished chunks are kept", None)
                if msg[0] == "progress":
                    progress(*msg[1:])
                elif msg[0] == "phase":
                    phase(msg[1])
                elif msg[0] == "done":
                    reusable = True
                    return JobStatus.SUCCESSFUL, "", msg[1]
                elif msg[0] == "error":
                    reusable = True
                    return JobStatus.FAILED, msg[1], None
        finally:
            if reusable:
                self._hosts.release(host)
            else:
                self._hosts.discard(host)
