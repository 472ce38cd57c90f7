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
"""

from __future__ import annotations

import logging
import os
import secrets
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
    """

    def __init__(self, queue: JobQueue, *, runner: run.Runner | None = None, max_running: int = 1,
                 heartbeat_s: float = 2.0, stale_after_s: float = 30.0, poll_s: float = 0.5,
                 name: str | None = None, chunk: int | None = None):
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

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Requeue stale jobs, then poll the queue in a daemon thread."""
        if self._supervisor is not None and self._supervisor.is_alive():
            return
        self._stopping.clear()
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

    def wake(self) -> None:
        """Claim now rather than at the next poll (e.g. right after a submit)."""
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
        for a in active:
            if now - a.last_beat >= self.heartbeat_s:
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
        runner = self._runner()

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

        try:
            result = run.run_campaign(spec, self.queue.job_dir(job.id), chunk=chunk, resume=True,
                                      progress=progress, runner=runner, should_stop=a.stop.is_set)
        except run.Cancelled:
            # dismissed: the row already says so; requeued or shut down: another run resumes it
            return None, "", None
        return JobStatus.SUCCESSFUL, "", result.n_samples
