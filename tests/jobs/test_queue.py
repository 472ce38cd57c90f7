"""The SQLite job queue against a real file: claims, order, idempotency, cancel, crash
recovery (a requeued job resumes to the same Parquet as an uninterrupted run), retention."""

import sqlite3
import threading
import time
from datetime import timezone

import pytest

from gimbal_mc.jobs.queue import InvalidJobId, Job, JobQueue, JobStatus, QueueFull
from gimbal_mc.jobs.run import run_campaign
from gimbal_mc.jobs.spec import CampaignSpec

pytestmark = pytest.mark.slow

SPEC = {
    "name": "queued", "seed": 5, "n_samples": 24, "t_end_s": 30.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25}},
}


def spec(**changes):
    return CampaignSpec.from_mapping({**SPEC, **changes})


@pytest.fixture
def queue(tmp_path):
    q = JobQueue(tmp_path)
    yield q
    q.close()


def test_submit_persists_in_a_wal_file_and_reads_back(tmp_path):
    q = JobQueue(tmp_path)
    job, created = q.submit(spec(), priority=3)
    assert created and job.status is JobStatus.ACCEPTED and job.priority == 3
    assert job.name == "queued" and job.spec["seed"] == 5 and job.samples_total == 24
    assert job.progress == 0 and job.started is None and job.worker is None
    assert job.created.tzinfo is timezone.utc and job.updated >= job.created
    q.close()
    # a fresh connection (as after a restart) sees the same row; the file is in WAL mode
    again = JobQueue(tmp_path)
    assert again.get(job.id) == job
    assert sqlite3.connect(tmp_path / "queue.sqlite3").execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    again.close()


def test_job_ids_are_unguessable_tokens(queue):
    ids = {queue.submit(spec())[0].id for _ in range(20)}
    assert len(ids) == 20
    for job_id in ids:
        assert len(job_id) >= 22 and set(job_id) <= set(
            "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")


def test_submit_refuses_an_unvalidated_spec(queue):
    with pytest.raises(TypeError, match="CampaignSpec"):
        queue.submit(dict(SPEC))


def test_fifo_within_a_priority_and_higher_priority_first(queue):
    low1 = queue.submit(spec(name="low1"))[0]
    high1 = queue.submit(spec(name="high1"), priority=5)[0]
    low2 = queue.submit(spec(name="low2"))[0]
    high2 = queue.submit(spec(name="high2"), priority=5)[0]
    urgent = queue.submit(spec(name="urgent"), priority=9)[0]
    order = [queue.claim("w").id for _ in range(5)]
    assert order == [urgent.id, high1.id, high2.id, low1.id, low2.id]
    assert queue.claim("w") is None
    # listing is newest first, and filters by status
    assert [j.id for j in queue.list()] == [urgent.id, high2.id, low2.id, high1.id, low1.id]
    assert [j.id for j in queue.list(limit=2, offset=1)] == [high2.id, low2.id]
    assert queue.count(JobStatus.RUNNING) == 5 and queue.count(JobStatus.ACCEPTED) == 0


def test_claim_marks_running_and_respects_max_running(queue):
    a = queue.submit(spec())[0]
    queue.submit(spec())
    job = queue.claim("w1", max_running=1)
    assert job.id == a.id and job.status is JobStatus.RUNNING and job.worker == "w1"
    assert job.started is not None and job.attempts == 1
    assert queue.claim("w2", max_running=1) is None  # the limit counts every worker's jobs
    assert queue.claim("w2", max_running=2) is not None
    assert queue.counts() == {JobStatus.ACCEPTED: 0, JobStatus.RUNNING: 2, JobStatus.SUCCESSFUL: 0,
                              JobStatus.FAILED: 0, JobStatus.DISMISSED: 0}


def test_two_queues_on_one_file_racing_never_double_claim(tmp_path):
    """Two JobQueue objects (separate connections; several threads each) race to claim
    60 jobs: every job is claimed exactly once."""
    first, second = JobQueue(tmp_path), JobQueue(tmp_path)
    submitted = {first.submit(spec())[0].id for _ in range(30)} | {second.submit(spec())[0].id for _ in range(30)}
    claims: list[tuple[str, str]] = []
    lock = threading.Lock()
    start = threading.Barrier(8)

    def claimer(q, name):
        start.wait()
        while (job := q.claim(name)) is not None:
            with lock:
                claims.append((job.id, name))
            time.sleep(0.002)  # let the other claimers in (one thread would else take all)

    threads = [threading.Thread(target=claimer, args=(q, f"{i}")) for i, q in enumerate([first, second] * 4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ids = [c[0] for c in claims]
    assert len(ids) == len(set(ids)) == 60 and set(ids) == submitted
    assert len({c[1] for c in claims}) > 1  # the race really had several claimers
    # the database agrees with what each claimer was told
    for job_id, name in claims:
        assert first.get(job_id).worker == name
    first.close()
    second.close()


def test_idempotency_key_returns_the_same_job(queue):
    job, created = queue.submit(spec(), idempotency_key="key-1")
    again, created_again = queue.submit(spec(seed=99), idempotency_key="key-1")
    assert created and not created_again and again == job
    other, created_other = queue.submit(spec(), idempotency_key="key-2")
    assert created_other and other.id != job.id
    assert queue.count() == 2


def test_max_queued_counts_waiting_jobs_only(tmp_path):
    q = JobQueue(tmp_path, max_queued=2)
    q.submit(spec(), idempotency_key="k")
    q.submit(spec())
    with pytest.raises(QueueFull, match="max_queued = 2"):
        q.submit(spec())
    # the same idempotency key still answers with its job when the queue is full
    assert q.submit(spec(), idempotency_key="k")[1] is False
    q.claim("w")  # one job leaves the queue: room for one more
    q.submit(spec())
    with pytest.raises(QueueFull):
        q.submit(spec())
    q.close()


def test_cancel_queued_running_finished_and_unknown(queue):
    running_job = queue.submit(spec())[0]
    done_job = queue.submit(spec())[0]
    queue.claim("w")
    queue.claim("w")
    assert queue.finish(done_job.id, "w", JobStatus.SUCCESSFUL, samples_done=24)
    queued = queue.submit(spec())[0]

    dismissed = queue.cancel(queued.id)
    assert dismissed.status is JobStatus.DISMISSED and dismissed.finished is not None
    assert queue.claim("w") is None  # a dismissed job is never claimed

    assert queue.cancel(running_job.id).status is JobStatus.DISMISSED
    # the worker learns of it at its next heartbeat, and its finish does not undo it
    assert queue.heartbeat(running_job.id, "w", 8) is False
    assert queue.finish(running_job.id, "w", JobStatus.SUCCESSFUL) is False
    dismissed_running = queue.get(running_job.id)
    assert dismissed_running.status is JobStatus.DISMISSED
    assert dismissed_running.samples_done == 8  # what stays readable is still counted

    finished = queue.get(done_job.id)
    assert queue.cancel(done_job.id) == finished  # unchanged
    assert finished.status is JobStatus.SUCCESSFUL and finished.progress == 100
    assert queue.cancel("NoSuchJobNoSuchJob0000") is None
    assert queue.cancel("../../etc") is None


def test_heartbeat_progress_and_finish(queue):
    job = queue.submit(spec())[0]
    queue.claim("w")
    assert queue.heartbeat(job.id, "other", 5) is False  # not that worker's job
    assert queue.heartbeat(job.id, "w", 6) is True
    got = queue.get(job.id)
    assert got.samples_done == 6 and got.progress == 25
    with pytest.raises(ValueError, match="status"):
        queue.finish(job.id, "w", JobStatus.RUNNING)
    assert queue.finish(job.id, "w", JobStatus.FAILED, "boom")
    failed = queue.get(job.id)
    assert failed.status is JobStatus.FAILED and failed.message == "boom" and failed.finished is not None
    assert failed.progress == 25


def test_release_requeues_at_once(queue):
    job = queue.submit(spec())[0]
    queue.claim("w")
    assert queue.release(job.id, "w")
    back = queue.get(job.id)
    assert back.status is JobStatus.ACCEPTED and back.worker is None
    again = queue.claim("w2")
    assert again.id == job.id and again.attempts == 2 and again.started == back.started


def test_recover_stale_requeues_and_the_resumed_run_equals_an_uninterrupted_one(tmp_path):
    q = JobQueue(tmp_path / "data")
    job = q.submit(spec())[0]
    other = q.submit(spec(seed=6))[0]
    claimed = q.claim("dead-worker")
    assert claimed.id == job.id
    q.claim("live-worker")
    # the dead worker wrote 2 of 3 chunks, then died (no more heartbeats)
    run_campaign(spec(), q.job_dir(job.id), chunk=8, stop_after_chunks=2)
    q.heartbeat(job.id, "dead-worker", 16)
    assert q.recover_stale(3600.0) == []  # a fresh heartbeat is left alone
    time.sleep(0.3)
    q.heartbeat(other.id, "live-worker", 0)
    assert q.recover_stale(0.2) == [job.id]
    requeued = q.get(job.id)
    assert requeued.status is JobStatus.ACCEPTED and requeued.worker is None
    assert "dead-worker" in requeued.message and requeued.samples_done == 16
    assert q.get(other.id).status is JobStatus.RUNNING
    # the dead worker's late heartbeat is refused: it must not write beside the new one
    assert q.heartbeat(job.id, "dead-worker", 16) is False

    again = q.claim("new-worker")
    assert again.id == job.id
    result = run_campaign(CampaignSpec.model_validate(again.spec), q.job_dir(again.id), chunk=8, resume=True)
    assert result.chunks_run == 1  # only the missing chunk: nothing lost, nothing redone
    reference = tmp_path / "reference"
    run_campaign(spec(), reference, chunk=24)
    for name in ("runs.parquet", "summary.parquet"):
        assert (q.job_dir(job.id) / name).read_bytes() == (reference / name).read_bytes()
    q.close()


@pytest.mark.parametrize("bad", ["..", ".", "../x", "a/b", "a\\b", "", "x" * 65, "é", "%2e%2e", "a b", "/etc",
                                 None, 7])
def test_job_dir_refuses_ids_outside_the_token_alphabet(queue, bad):
    with pytest.raises(InvalidJobId, match="job id"):
        queue.job_dir(bad)
    assert queue.get(bad) is None


def test_job_dir_is_inside_the_data_dir(queue, tmp_path):
    job = queue.submit(spec())[0]
    path = queue.job_dir(job.id)
    assert path.parent == (tmp_path / "jobs").resolve() and path.name == job.id


def test_purge_finished_deletes_old_finished_jobs_and_their_files(queue):
    old = queue.submit(spec())[0]
    recent = queue.submit(spec())[0]
    running_job = queue.submit(spec())[0]
    waiting = queue.submit(spec())[0]
    for _ in range(3):
        queue.claim("w")
    queue.finish(old.id, "w", JobStatus.SUCCESSFUL)
    for job in (old, recent, running_job, waiting):
        queue.job_dir(job.id).mkdir(parents=True)
        (queue.job_dir(job.id) / "runs.parquet").write_bytes(b"x")
    time.sleep(0.3)
    queue.finish(recent.id, "w", JobStatus.FAILED, "x")
    assert queue.purge_finished(0.2) == [old.id]
    assert queue.get(old.id) is None and not queue.job_dir(old.id).exists()
    for job in (recent, running_job, waiting):
        assert queue.get(job.id) is not None and queue.job_dir(job.id).exists()
    assert queue.purge_finished(3600.0) == []


def test_purge_removes_the_directories_a_crash_left_without_a_row(queue):
    """A purge commits the rows' deletion, then deletes the directories: a process killed in
    between leaves directories no row names. The next purge removes them, and only them."""
    kept = queue.submit(spec())[0]
    orphan = queue.submit(spec())[0]
    for job in (kept, orphan):
        queue.job_dir(job.id).mkdir(parents=True)
        (queue.job_dir(job.id) / "runs.parquet").write_bytes(b"x")
    with queue.transaction() as db:  # the crash: the row is gone, its files are not
        db.execute("DELETE FROM jobs WHERE id = ?", (orphan.id,))
    stray = queue.jobs_root / "README.txt"  # not a job id's directory: not ours to delete
    stray.write_text("x")
    assert queue.purge_finished(3600.0) == []
    assert not queue.job_dir(orphan.id).exists()
    assert queue.job_dir(kept.id).exists() and queue.get(kept.id) is not None and stray.exists()


def test_a_failed_transaction_rolls_back(queue):
    job = queue.submit(spec())[0]
    with pytest.raises(RuntimeError):
        with queue.transaction() as db:
            db.execute("UPDATE jobs SET status = 'running' WHERE id = ?", (job.id,))
            raise RuntimeError("abort")
    assert queue.get(job.id).status is JobStatus.ACCEPTED


def test_job_is_a_frozen_record(queue):
    job = queue.submit(spec())[0]
    assert isinstance(job, Job)
    with pytest.raises(AttributeError):
        job.status = JobStatus.FAILED


CLAIMER = """
import sys, time
from gimbal_mc.jobs.queue import JobQueue
q = JobQueue(sys.argv[1])
start = float(sys.argv[3])
while time.time() < start:
    time.sleep(0.001)
while (job := q.claim(sys.argv[2])) is not None:
    print(job.id, flush=True)
"""


def test_two_processes_racing_never_double_claim(tmp_path):
    """The same race across processes (SQLite's file locks, not a Python lock)."""
    import subprocess
    import sys

    q = JobQueue(tmp_path)
    submitted = {q.submit(spec())[0].id for _ in range(40)}
    start = time.time() + 3.0  # both interpreters are up and waiting by then
    procs = [subprocess.Popen([sys.executable, "-c", CLAIMER, str(tmp_path), f"p{i}", str(start)],
                              stdout=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=120)[0].split() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    claimed = outs[0] + outs[1]
    assert len(claimed) == len(set(claimed)) == 40 and set(claimed) == submitted
    for name, ids in zip(("p0", "p1"), outs):
        assert all(q.get(i).worker == name for i in ids)
    q.close()


def test_connections_of_ended_threads_are_closed(queue):
    """Each job runs in its own thread with its own connection: they must not pile up."""
    job = queue.submit(spec())[0]
    for _ in range(20):
        t = threading.Thread(target=queue.get, args=(job.id,))
        t.start()
        t.join()
    queue.get(job.id)
    assert queue.open_connections() <= 2  # this thread's, and at most the last ended one
    queue.close()
    assert queue.open_connections() == 0
    assert queue.get(job.id) == job  # usable again after close


def test_requeue_worker_takes_back_only_that_workers_running_jobs(queue):
    mine, theirs, waiting = (queue.submit(spec(seed=s))[0] for s in (1, 2, 3))
    queue.claim("dead")
    queue.claim("alive")
    queue.heartbeat(mine.id, "dead", 8)
    assert queue.requeue_worker("dead") == [mine.id]
    back = queue.get(mine.id)
    assert back.status is JobStatus.ACCEPTED and back.worker is None and back.samples_done == 8
    assert "died" in back.message
    assert queue.get(theirs.id).status is JobStatus.RUNNING
    assert queue.get(waiting.id).status is JobStatus.ACCEPTED
    assert queue.requeue_worker("dead") == []
    assert not queue.heartbeat(mine.id, "dead", 16)  # the dead worker's late beat is refused


def test_purge_waits_until_a_dismissed_jobs_worker_has_let_go(queue):
    job = queue.submit(spec())[0]
    queue.claim("w")
    queue.cancel(job.id)  # dismissed while its chunk still runs
    queue.job_dir(job.id).mkdir(parents=True)
    time.sleep(0.05)
    assert queue.purge_finished(0.0) == []  # the worker may still write there
    assert queue.job_dir(job.id).exists()
    assert queue.detach(job.id, "w")
    assert queue.purge_finished(0.0) == [job.id]
    assert not queue.job_dir(job.id).exists()
    # a worker that died before it let go holds the job at most detach_grace_s
    other = queue.submit(spec())[0]
    queue.claim("gone")
    queue.cancel(other.id)
    time.sleep(0.05)
    assert queue.purge_finished(0.0) == []
    assert queue.purge_finished(0.0, detach_grace_s=0.01) == [other.id]


def test_job_filter_selects_in_the_query_by_status_creation_time_and_duration(queue):
    from gimbal_mc.jobs.queue import JobFilter

    ids = [queue.submit(spec(name=f"j{i}"))[0].id for i in range(5)]
    # creation 1000 s apart, and known start/finish times, so every bound is exact
    with queue.transaction() as db:
        for i, job_id in enumerate(ids):
            db.execute("UPDATE jobs SET created = ? WHERE id = ?", (1000.0 * (i + 1), job_id))
    for job_id in ids[:3]:
        assert queue.claim("w").id == job_id
    queue.finish(ids[0], "w", JobStatus.SUCCESSFUL)
    queue.finish(ids[1], "w", JobStatus.FAILED, "boom")
    with queue.transaction() as db:
        db.execute("UPDATE jobs SET started = 0, finished = 10 WHERE id = ?", (ids[0],))
        db.execute("UPDATE jobs SET started = 0, finished = 100 WHERE id = ?", (ids[1],))
    # ids[2] is running (duration: until now), ids[3], ids[4] have not started

    def sel(**kw):
        jobs, matched = queue.page(JobFilter(**kw), limit=10)
        assert matched == len(jobs) == queue.count(where=JobFilter(**kw))
        return [j.id for j in jobs]

    assert sel() == ids[::-1]
    assert sel(statuses=(JobStatus.SUCCESSFUL, JobStatus.FAILED)) == [ids[1], ids[0]]
    assert sel(statuses=()) == []
    assert sel(created_from=2000.0, created_to=4000.0) == [ids[3], ids[2], ids[1]]
    assert sel(created_to=1000.0) == [ids[0]]
    assert sel(min_duration_s=10, max_duration_s=100) == [ids[1], ids[0]]
    assert sel(max_duration_s=50) == [ids[2], ids[0]]  # the running job started just now
    assert sel(min_duration_s=101) == []
    assert sel(min_duration_s=0, statuses=(JobStatus.RUNNING,)) == [ids[2]]
    assert sel(statuses=(JobStatus.ACCEPTED,), created_from=5000.0) == [ids[4]]
    # the page and its count come from one snapshot; paging keeps the count
    jobs, matched = queue.page(JobFilter(), limit=2, offset=1)
    assert [j.id for j in jobs] == [ids[3], ids[2]] and matched == 5


def test_a_queue_file_from_before_the_phase_column_gains_it(tmp_path):
    from gimbal_mc.jobs.queue import SCHEMA

    old = SCHEMA.replace(",\n    phase           TEXT\n", "\n")
    assert "phase" not in old
    db = sqlite3.connect(tmp_path / "queue.sqlite3")
    db.executescript(old)
    db.close()
    q = JobQueue(tmp_path)
    job = q.submit(spec())[0]
    assert q.get(job.id).phase is None
    assert q.claim("w").id == job.id
    assert q.set_phase(job.id, "w", "finalizing", "finalizing: statistics and report")
    assert not q.set_phase(job.id, "other", "finalizing")  # not that worker's job
    now = q.get(job.id)
    assert (now.status, now.phase, now.message) == (JobStatus.RUNNING, "finalizing", "finalizing: statistics and report")
    q.finish(job.id, "w", JobStatus.SUCCESSFUL)
    assert q.get(job.id).phase is None
    q.close()


def test_a_job_id_never_starts_with_a_dash(queue, monkeypatch):
    """A command line reads "-r..." as an option (`gimbal-mc cancel -r...` exited 2 in CI):
    an id that would start with "-" is drawn again."""
    import secrets

    draws = iter(["-rAAAAAAAAAAAAAAAAAAAAA", "-xBBBBBBBBBBBBBBBBBBBBB", "okCCCCCCCCCCCCCCCCCCCC"])
    monkeypatch.setattr(secrets, "token_urlsafe", lambda n: next(draws))
    assert queue.submit(spec())[0].id == "okCCCCCCCCCCCCCCCCCCCC"
