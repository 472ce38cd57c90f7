"""The persistent job queue: one SQLite file (WAL) in the data directory.

Every state change is one short ``BEGIN IMMEDIATE`` transaction, so two processes (or
two connections in one) on the same file serialise their writes and a claim can never
hand the same job to two workers. A RUNNING job carries its worker's name and a
heartbeat time; a worker that dies stops heartbeating, and :meth:`JobQueue.recover_stale`
(one UPDATE) puts its jobs back in the queue, where the next claim resumes them from
their last completed chunk (``run_campaign(..., resume=True)``). Crash recovery is
therefore a query on the table, not a hope about what was in memory.

Layout of the data directory::

    queue.sqlite3 (+ -wal, -shm)   the jobs table
    jobs/<id>/                     one campaign directory per job (jobs.store layout)

Times are stored as UTC seconds since the epoch (REAL) and returned as tz-aware
datetimes. Job ids are ``secrets.token_urlsafe(16)``: 22 characters of [A-Za-z0-9_-],
128 random bits, so they cannot be guessed and can never name a path outside ``jobs/``;
one that would start with "-" is drawn again, since a command line reads it as an option
(``gimbal-mc cancel -r...`` failed with "No such option '-r'" in 1 job of 64).
"""

from __future__ import annotations

import enum
import json
import re
import secrets
import shutil
import sqlite3
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from gimbal_mc.jobs.spec import CampaignSpec

DB_NAME = "queue.sqlite3"
JOBS_DIR = "jobs"
#: what a job id may contain (secrets.token_urlsafe's alphabet); anything else is refused
ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
#: how long a connection waits for another writer's lock before giving up (ms)
BUSY_TIMEOUT_MS = 30_000


class JobStatus(str, enum.Enum):
    """The one status vocabulary (OGC API - Processes statusCode)."""

    ACCEPTED = "accepted"
    RUNNING = "running"
    SUCCESSFUL = "successful"
    FAILED = "failed"
    DISMISSED = "dismissed"

    @property
    def finished(self) -> bool:
        return self in FINISHED


FINISHED = frozenset({JobStatus.SUCCESSFUL, JobStatus.FAILED, JobStatus.DISMISSED})


class QueueFull(Exception):
    """Too many jobs are waiting (``max_queued`` ACCEPTED jobs)."""

    def __init__(self, queued: int, max_queued: int):
        self.queued = queued
        self.max_queued = max_queued
        super().__init__(f"the queue holds {queued} waiting jobs (max_queued = {max_queued}); retry later")


class InvalidJobId(ValueError):
    """A job id outside the token alphabet [A-Za-z0-9_-] (1 to 64 characters)."""


def _dt(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, tz=timezone.utc)


@dataclass(frozen=True)
class Job:
    id: str
    status: JobStatus
    name: str
    spec: dict
    priority: int
    created: datetime
    started: datetime | None
    finished: datetime | None
    updated: datetime
    samples_done: int
    samples_total: int
    message: str
    worker: str | None
    idempotency_key: str | None
    #: times the job was claimed (1 for a run that was never interrupted)
    attempts: int = 0
    #: what a RUNNING job does after its last sample (``"finalizing"``: merge, statistics,
    #: report), None while it simulates and once it has ended
    phase: str | None = None

    @property
    def progress(self) -> int:
        """Percent of samples_total done, 0..100 (100 once successful)."""
        if self.status is JobStatus.SUCCESSFUL:
            return 100
        if self.samples_total <= 0:
            return 0
        return max(0, min(100, (100 * self.samples_done) // self.samples_total))

    @classmethod
    def _from_row(cls, row: sqlite3.Row) -> "Job":
        return cls(id=row["id"], status=JobStatus(row["status"]), name=row["name"],
                   spec=json.loads(row["spec"]), priority=row["priority"], created=_dt(row["created"]),
                   started=_dt(row["started"]), finished=_dt(row["finished"]), updated=_dt(row["updated"]),
                   samples_done=row["samples_done"], samples_total=row["samples_total"],
                   message=row["message"], worker=row["worker"], idempotency_key=row["idempotency_key"],
                   attempts=row["attempts"], phase=row["phase"])


# seq orders the queue (FIFO within a priority) and the listing (newest first): an
# autoincrement key never reuses a value, unlike the creation time, which may tie.
SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq             INTEGER PRIMARY KEY AUTOINCREMENT,
    id              TEXT    NOT NULL UNIQUE,
    status          TEXT    NOT NULL,
    name            TEXT    NOT NULL,
    spec            TEXT    NOT NULL,
    priority        INTEGER NOT NULL DEFAULT 0,
    created         REAL    NOT NULL,
    started         REAL,
    finished        REAL,
    updated         REAL    NOT NULL,
    heartbeat       REAL,
    samples_done    INTEGER NOT NULL DEFAULT 0,
    samples_total   INTEGER NOT NULL,
    message         TEXT    NOT NULL DEFAULT '',
    worker          TEXT,
    idempotency_key TEXT    UNIQUE,
    attempts        INTEGER NOT NULL DEFAULT 0,
    phase           TEXT
);
CREATE INDEX IF NOT EXISTS jobs_queue ON jobs (status, priority DESC, seq);
CREATE INDEX IF NOT EXISTS jobs_heartbeat ON jobs (status, heartbeat);
"""
#: columns added after the first release of the table (name -> declaration)
ADDED_COLUMNS = {"phase": "TEXT"}


@dataclass
class _Connection:
    """One thread's connection; ``lock`` is held for each transaction, so that close()
    from another thread never closes it mid-statement."""

    db: sqlite3.Connection
    lock: threading.Lock
    thread: threading.Thread
    generation: int

    def close(self) -> None:
        with self.lock:
            try:
                self.db.close()
            except sqlite3.ProgrammingError:
                pass


class JobQueue:
    """Jobs in ``data_dir/queue.sqlite3``; results in ``data_dir/jobs/<id>/``.

    Safe to share between threads: each thread gets its own connection (SQLite
    connections are not meant to be shared), and any number of JobQueue objects or
    processes may open the same file.
    """

    def __init__(self, data_dir: Path | str, *, max_queued: int | None = None):
        if max_queued is not None and max_queued < 1:
            raise ValueError(f"max_queued: must be >= 1 or None, got {max_queued}")
        self.data_dir = Path(data_dir).resolve()
        self.jobs_root = self.data_dir / JOBS_DIR
        self.jobs_root.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / DB_NAME
        self.max_queued = max_queued
        self._local = threading.local()
        self._connections: list[_Connection] = []
        self._generation = 0
        self._lock = threading.Lock()
        with self.transaction() as db:
            for statement in SCHEMA.split(";"):
                if statement.strip():
                    db.execute(statement)
            # a queue file from before a column existed: add it (NULL in the old rows)
            columns = {r["name"] for r in db.execute("PRAGMA table_info(jobs)")}
            for column, decl in ADDED_COLUMNS.items():
                if column not in columns:
                    db.execute(f"ALTER TABLE jobs ADD COLUMN {column} {decl}")

    # ------------------------------------------------------------------ connections
    def _connection(self) -> "_Connection":
        c = getattr(self._local, "connection", None)
        if c is not None and c.generation == self._generation:
            return c
        # isolation_level=None: no implicit transactions, every one is explicit below
        db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False,
                             timeout=BUSY_TIMEOUT_MS / 1000)
        db.row_factory = sqlite3.Row
        db.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        db.execute("PRAGMA journal_mode = WAL")
        # NORMAL in WAL mode: a committed transaction survives a process crash (kill -9);
        # only a power loss may drop the last few, which recover_stale would redo.
        db.execute("PRAGMA synchronous = NORMAL")
        c = self._local.connection = _Connection(db, threading.Lock(), threading.current_thread(),
                                                 self._generation)
        with self._lock:
            # a thread that has ended (a finished job's) no longer needs its connection:
            # close it here, or every job would leave three open files behind
            alive = []
            for other in self._connections:
                if other.thread.is_alive():
                    alive.append(other)
                else:
                    other.close()
            self._connections = alive + [c]
        return c

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (``ROLLBACK`` on an exception): the write lock
        is taken up front, so a read-then-write (claim, submit) cannot race another writer."""
        c = self._connection()
        with c.lock:
            c.db.execute("BEGIN IMMEDIATE")
            try:
                yield c.db
            except BaseException:
                c.db.execute("ROLLBACK")
                raise
            c.db.execute("COMMIT")

    @contextmanager
    def _snapshot(self) -> Iterator[sqlite3.Connection]:
        """A read transaction (``BEGIN DEFERRED``): a consistent view that never waits for a writer."""
        c = self._connection()
        with c.lock:
            c.db.execute("BEGIN")
            try:
                yield c.db
            finally:
                c.db.execute("COMMIT")

    def close(self) -> None:
        """Close every connection this object opened, in any thread, each once it is not
        in a transaction. The object stays usable: a later call opens a new connection."""
        with self._lock:
            for c in self._connections:
                c.close()
            self._connections = []
            self._generation += 1

    def open_connections(self) -> int:
        with self._lock:
            return len(self._connections)

    # ------------------------------------------------------------------ submit, read
    def submit(self, spec: CampaignSpec, *, priority: int = 0,
               idempotency_key: str | None = None) -> tuple[Job, bool]:
        """Queue a validated ``spec``; returns (job, created). The same ``idempotency_key``
        returns the job it first created (created=False), whatever the spec. Raises
        :class:`QueueFull` when ``max_queued`` jobs are already waiting."""
        if not isinstance(spec, CampaignSpec):
            raise TypeError("submit takes a validated CampaignSpec (validate at the boundary)")
        from gimbal_mc.jobs.run import checkpoints  # jobs.run loads the engine; only needed here

        body = json.dumps(spec.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        total = checkpoints(spec)[-1]
        with self.transaction() as db:
            if idempotency_key is not None:
                row = db.execute("SELECT * FROM jobs WHERE idempotency_key = ?", (idempotency_key,)).fetchone()
                if row is not None:
                    return Job._from_row(row), False
            if self.max_queued is not None:
                queued = db.execute("SELECT count(*) FROM jobs WHERE status = ?",
                                    (JobStatus.ACCEPTED.value,)).fetchone()[0]
                if queued >= self.max_queued:
                    raise QueueFull(queued, self.max_queued)
            now = time.time()
            job_id = secrets.token_urlsafe(16)
            while job_id.startswith("-"):
                job_id = secrets.token_urlsafe(16)
            row = db.execute(
                "INSERT INTO jobs (id, status, name, spec, priority, created, updated, samples_total,"
                " idempotency_key) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING *",
                (job_id, JobStatus.ACCEPTED.value, spec.name, body, int(priority), now, now, total,
                 idempotency_key)).fetchone()
        return Job._from_row(row), True

    def get(self, job_id: str) -> Job | None:
        if not valid_id(job_id):
            return None
        with self._snapshot() as db:
            row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else Job._from_row(row)

    def list(self, *, status: JobStatus | None = None, limit: int = 50, offset: int = 0,
             where: "JobFilter | None" = None) -> list[Job]:
        """Newest first; ``status`` or ``where`` filters."""
        return self.page(where or JobFilter.of(status), limit=limit, offset=offset)[0]

    def count(self, status: JobStatus | None = None, where: "JobFilter | None" = None) -> int:
        sql, args = (where or JobFilter.of(status)).sql(time.time())
        with self._snapshot() as db:
            return db.execute(f"SELECT count(*) FROM jobs {sql}", args).fetchone()[0]

    def page(self, where: "JobFilter", *, limit: int = 50, offset: int = 0) -> tuple[list[Job], int]:
        """(the jobs ``where`` selects, newest first, from ``offset``; how many it selects
        in all), both from one read transaction, so the page and its count agree."""
        sql, args = where.sql(time.time())
        with self._snapshot() as db:
            rows = db.execute(f"SELECT * FROM jobs {sql} ORDER BY seq DESC LIMIT ? OFFSET ?",
                              (*args, int(limit), int(offset))).fetchall()
            matched = db.execute(f"SELECT count(*) FROM jobs {sql}", args).fetchone()[0]
        return [Job._from_row(r) for r in rows], matched

    def counts(self) -> dict[JobStatus, int]:
        """Jobs per status; every status is a key (0 when none)."""
        with self._snapshot() as db:
            rows = db.execute("SELECT status, count(*) FROM jobs GROUP BY status").fetchall()
        found = {JobStatus(s): n for s, n in rows}
        return {s: found.get(s, 0) for s in JobStatus}

    # ------------------------------------------------------------------ worker side
    def claim(self, worker: str, *, max_running: int | None = None) -> Job | None:
        """Take the next ACCEPTED job (highest priority, then oldest) and mark it RUNNING
        for ``worker``; None when the queue is empty or ``max_running`` jobs already run."""
        with self.transaction() as db:
            if max_running is not None:
                running = db.execute("SELECT count(*) FROM jobs WHERE status = ?",
                                     (JobStatus.RUNNING.value,)).fetchone()[0]
                if running >= max_running:
                    return None
            now = time.time()
            row = db.execute(
                "UPDATE jobs SET status = ?, worker = ?, heartbeat = ?, updated = ?,"
                " started = coalesce(started, ?), attempts = attempts + 1, phase = NULL"
                " WHERE seq = (SELECT seq FROM jobs WHERE status = ? ORDER BY priority DESC, seq LIMIT 1)"
                " RETURNING *",
                (JobStatus.RUNNING.value, worker, now, now, now, JobStatus.ACCEPTED.value)).fetchone()
        return None if row is None else Job._from_row(row)

    def heartbeat(self, job_id: str, worker: str, samples_done: int) -> bool:
        """Record that ``worker`` is alive on ``job_id`` with ``samples_done`` samples on
        disk. False when the job is no longer RUNNING for this worker (dismissed, or
        requeued after a stale heartbeat): the worker must stop. A dismissed job still
        takes the count, so it tells how many samples stay readable."""
        now = time.time()
        with self.transaction() as db:
            cur = db.execute("UPDATE jobs SET heartbeat = ?, updated = ?, samples_done = ?"
                             " WHERE id = ? AND status = ? AND worker = ?",
                             (now, now, int(samples_done), job_id, JobStatus.RUNNING.value, worker))
            if cur.rowcount == 1:
                return True
            db.execute("UPDATE jobs SET samples_done = max(samples_done, ?) WHERE id = ? AND status = ? AND worker = ?",
                       (int(samples_done), job_id, JobStatus.DISMISSED.value, worker))
        return False

    def set_phase(self, job_id: str, worker: str, phase: str | None, message: str = "") -> bool:
        """Record what ``worker``'s RUNNING job does now (``"finalizing"``), with a message
        for a person; the status stays RUNNING. False when the job is no longer this
        worker's (dismissed or requeued meanwhile)."""
        now = time.time()
        with self.transaction() as db:
            cur = db.execute("UPDATE jobs SET phase = ?, message = ?, updated = ?, heartbeat = ?"
                             " WHERE id = ? AND status = ? AND worker = ?",
                             (phase, message, now, now, job_id, JobStatus.RUNNING.value, worker))
        return cur.rowcount == 1

    def finish(self, job_id: str, worker: str, status: JobStatus, message: str = "", *,
               samples_done: int | None = None) -> bool:
        """End ``worker``'s RUNNING job with a final ``status``. ``samples_done`` (optional)
        is the campaign's final size, which becomes samples_total too on success (adaptive
        stopping may end below the planned maximum). False when the job was no longer
        this worker's (dismissed meanwhile: it stays dismissed)."""
        status = JobStatus(status)
        if not status.finished:
            raise ValueError(f"status: must be one of {sorted(s.value for s in FINISHED)}, got {status.value}")
        now = time.time()
        sets = "status = ?, finished = ?, updated = ?, message = ?, heartbeat = NULL, phase = NULL"
        args: list[Any] = [status.value, now, now, message]
        if samples_done is not None:
            sets += ", samples_done = ?"
            args.append(int(samples_done))
            if status is JobStatus.SUCCESSFUL:
                sets += ", samples_total = ?"
                args.append(int(samples_done))
        with self.transaction() as db:
            cur = db.execute(f"UPDATE jobs SET {sets} WHERE id = ? AND status = ? AND worker = ?",
                             (*args, job_id, JobStatus.RUNNING.value, worker))
        return cur.rowcount == 1

    def release(self, job_id: str, worker: str, message: str = "requeued: the worker stopped") -> bool:
        """Give ``worker``'s RUNNING job back to the queue (a clean shutdown): the next
        claim resumes it from its last chunk without waiting for the heartbeat to go stale."""
        now = time.time()
        with self.transaction() as db:
            cur = db.execute("UPDATE jobs SET status = ?, worker = NULL, heartbeat = NULL, updated = ?,"
                             " message = ?, phase = NULL WHERE id = ? AND status = ? AND worker = ?",
                             (JobStatus.ACCEPTED.value, now, message, job_id, JobStatus.RUNNING.value, worker))
        return cur.rowcount == 1

    def cancel(self, job_id: str) -> Job | None:
        """ACCEPTED or RUNNING -> DISMISSED (a running job stops after its chunk in flight;
        its finished chunks stay in job_dir). A finished job is returned unchanged; None
        if there is no such job."""
        if not valid_id(job_id):
            return None
        now = time.time()
        with self.transaction() as db:
            db.execute("UPDATE jobs SET status = ?, finished = ?, updated = ?, heartbeat = NULL, phase = NULL,"
                       " message = 'dismissed on request' WHERE id = ? AND status IN (?, ?)",
                       (JobStatus.DISMISSED.value, now, now, job_id,
                        JobStatus.ACCEPTED.value, JobStatus.RUNNING.value))
            row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else Job._from_row(row)

    def recover_stale(self, stale_after_s: float) -> list[str]:
        """RUNNING jobs whose heartbeat is older than ``stale_after_s`` go back to ACCEPTED
        (their worker died); returns their ids. The next claim resumes them from the last
        completed chunk. One UPDATE, so two recovering workers cannot both requeue a job."""
        now = time.time()
        with self.transaction() as db:
            rows = db.execute(
                "UPDATE jobs SET status = ?, updated = ?, heartbeat = NULL, phase = NULL,"
                " message = 'requeued: the heartbeat of worker ' || coalesce(worker, '?') || ' went stale',"
                " worker = NULL WHERE status = ? AND coalesce(heartbeat, 0) < ? RETURNING id",
                (JobStatus.ACCEPTED.value, now, JobStatus.RUNNING.value, now - float(stale_after_s))).fetchall()
        return [r[0] for r in rows]

    def requeue_worker(self, worker: str, message: str = "requeued: its worker process died") -> list[str]:
        """RUNNING jobs of ``worker`` go back to ACCEPTED at once; returns their ids. For a
        worker known to be dead (its supervisor saw the process exit), so its job resumes
        from the last completed chunk without waiting for the heartbeat to go stale."""
        now = time.time()
        with self.transaction() as db:
            rows = db.execute("UPDATE jobs SET status = ?, worker = NULL, heartbeat = NULL, updated = ?, message = ?,"
                              " phase = NULL WHERE status = ? AND worker = ? RETURNING id",
                              (JobStatus.ACCEPTED.value, now, message, JobStatus.RUNNING.value, worker)).fetchall()
        return [r[0] for r in rows]

    def detach(self, job_id: str, worker: str) -> bool:
        """``worker`` no longer touches the files of ``job_id``, a job dismissed while it ran.
        Until then :meth:`purge_finished` leaves the job alone: its chunk in flight would
        recreate the directory retention had just deleted."""
        with self.transaction() as db:
            cur = db.execute("UPDATE jobs SET worker = NULL WHERE id = ? AND status = ? AND worker = ?",
                             (job_id, JobStatus.DISMISSED.value, worker))
        return cur.rowcount == 1

    # ------------------------------------------------------------------ files
    def job_dir(self, job_id: str) -> Path:
        """``data_dir/jobs/<id>``. Raises :class:`InvalidJobId` for an id outside the token
        alphabet, so no id (``..``, ``a/b``, ``%2e``) can name a path elsewhere."""
        if not valid_id(job_id):
            raise InvalidJobId(f"job id: must be 1 to 64 characters of [A-Za-z0-9_-], got {job_id!r}")
        path = self.jobs_root / job_id
        # belt and braces: the alphabet already excludes separators and dots
        if path.resolve().parent != self.jobs_root:
            raise InvalidJobId(f"job id: {job_id!r} names a path outside the data directory")
        return path

    def purge_finished(self, older_than_s: float, *, detach_grace_s: float = 3600.0) -> list[str]:
        """Result retention: delete finished jobs (successful, failed, dismissed) that
        finished more than ``older_than_s`` ago, with their result directories; returns
        their ids. The rows go first, so a crash in between leaves only orphan files, which
        the next purge removes.

        A job dismissed while running still names its worker until that worker has
        stopped writing (:meth:`detach`); it is kept until then, or until
        ``detach_grace_s`` after its last update (a worker that died before detaching)."""
        now = time.time()
        cutoff = now - float(older_than_s)
        done = tuple(s.value for s in FINISHED)
        with self.transaction() as db:
            rows = db.execute("DELETE FROM jobs WHERE status IN (?, ?, ?) AND finished < ?"
                              " AND (worker IS NULL OR status != ? OR updated < ?) RETURNING id",
                              (*done, cutoff, JobStatus.DISMISSED.value, now - float(detach_grace_s))).fetchall()
        ids = [r[0] for r in rows]
        for job_id in ids:
            shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
        self._remove_orphan_dirs()
        return ids

    def _remove_orphan_dirs(self) -> None:
        """Delete job directories without a row: what a crash between a purge's commit and
        its rmtree left. The directories are listed before the rows are read, and a row is
        always inserted before a worker creates its directory, so a job being submitted
        meanwhile is never taken for an orphan."""
        dirs = [p for p in self.jobs_root.iterdir() if p.is_dir() and valid_id(p.name)]
        if not dirs:
            return
        with self.transaction() as db:
            known = {r[0] for r in db.execute("SELECT id FROM jobs")}
        for path in dirs:
            if path.name not in known:
                shutil.rmtree(path, ignore_errors=True)


def valid_id(job_id: Any) -> bool:
    return isinstance(job_id, str) and ID_PATTERN.fullmatch(job_id) is not None


@dataclass(frozen=True)
class JobFilter:
    """Which jobs a listing selects; every field given must hold (AND), and an empty
    ``statuses`` selects nothing. Times are UTC epoch seconds.

    ``created_from``/``created_to``: the creation time, both ends inclusive (None: open).
    ``min_duration_s``/``max_duration_s``: seconds from start to finish, or to now for a
    running job; a job that has not started has no duration and is not selected."""

    statuses: tuple[JobStatus, ...] | None = None
    created_from: float | None = None
    created_to: float | None = None
    min_duration_s: float | None = None
    max_duration_s: float | None = None

    @classmethod
    def of(cls, status: JobStatus | str | None) -> "JobFilter":
        return cls(statuses=None if status is None else (JobStatus(status),))

    def sql(self, now: float) -> tuple[str, tuple]:
        """``WHERE ...`` (or "") and its arguments; every value is a bound parameter."""
        terms: list[str] = []
        args: list[Any] = []
        if self.statuses is not None:
            if not self.statuses:
                return "WHERE 0", ()
            terms.append(f"status IN ({', '.join('?' * len(self.statuses))})")
            args += [JobStatus(s).value for s in self.statuses]
        if self.created_from is not None:
            terms.append("created >= ?")
            args.append(float(self.created_from))
        if self.created_to is not None:
            terms.append("created <= ?")
            args.append(float(self.created_to))
        duration = "(coalesce(finished, ?) - started)"
        if self.min_duration_s is not None:
            terms.append(f"started IS NOT NULL AND {duration} >= ?")
            args += [now, float(self.min_duration_s)]
        if self.max_duration_s is not None:
            terms.append(f"started IS NOT NULL AND {duration} <= ?")
            args += [now, float(self.max_duration_s)]
        return ("WHERE " + " AND ".join(f"({t})" for t in terms) if terms else ""), tuple(args)
