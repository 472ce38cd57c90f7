"""The queue worker on tiny campaigns: success, failure (the worker lives on), cancel
after the chunk in flight, a clean stop that requeues, and recovery of a dead worker's
job at start-up, each ending in the same Parquet bytes as a direct run."""

import threading
import time

import pyarrow.parquet as pq
import pytest

from gimbal_mc.jobs import store
from gimbal_mc.jobs.queue import JobQueue, JobStatus
from gimbal_mc.jobs.run import LocalRunner, run_campaign, simulate_chunk
from gimbal_mc.jobs.worker import Worker, default_chunk

pytestmark = pytest.mark.slow

SPEC = {
    "name": "worked", "seed": 3, "n_samples": 24, "t_end_s": 30.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_S": {"kind": "uniform", "pct": 25}},
}
FILES = ("runs.parquet", "summary.parquet", "sensitivity.parquet")
FAST = dict(heartbeat_s=0.1, stale_after_s=1.0, poll_s=0.05)


@pytest.fixture(scope="module")
def reference(spec, contents, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    run_campaign(spec(), out, chunk=24)
    return contents(out)


class GatedRunner:
    """The in-process runner, one chunk per ``release()``: lets a test act between chunks."""

    def __init__(self):
        self.gate = threading.Semaphore(0)

    def release(self, n=1):
        for _ in range(n):
            self.gate.release()

    def run_segments(self, spec, segments):
        for seg in segments:
            if not self.gate.acquire(timeout=60):
                raise TimeoutError("the test never released the gate")
            yield seg, simulate_chunk(spec, *seg)


def wait_for(predicate, timeout=60.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def finished(queue, job_id):
    return wait_for(lambda: (j := queue.get(job_id)).status.finished and j, what=f"job {job_id} to finish")


def parts(queue, job_id):
    return sorted(store.completed_segments(queue.job_dir(job_id)))


def test_default_chunk_depends_on_the_spec_alone(spec):
    assert default_chunk(spec()) == 10
    assert default_chunk(spec(n_samples=1000)) == 50
    assert default_chunk(spec(n_samples=10**6)) == 2000


def test_a_job_runs_to_the_same_bytes_as_a_direct_run(spec, contents, tmp_path, reference):
    queue = JobQueue(tmp_path)
    worker = Worker(queue, **FAST)
    job = queue.submit(spec())[0]
    worker.start()
    try:
        done = finished(queue, job.id)
    finally:
        worker.stop()
    assert done.status is JobStatus.SUCCESSFUL, done.message
    assert done.samples_done == done.samples_total == 24 and done.progress == 100
    assert done.finished >= done.started >= done.created
    assert parts(queue, job.id) == [(0, 10), (10, 20), (20, 24)]  # default_chunk
    assert contents(queue.job_dir(job.id)) == reference
    assert worker.samples_processed() == 24
    assert worker.samples_per_second() == 0.0  # idle again
    queue.close()


@pytest.mark.parametrize("isolate", [False, True], ids=["in-process", "campaign-host"])
def test_the_finalizing_phase_is_recorded_while_it_lasts(spec, tmp_path, isolate):
    """After the last sample the row says running/finalizing (the merge, statistics and
    report take seconds); the phase is gone once the job has ended."""
    queue = JobQueue(tmp_path)
    worker = Worker(queue, isolate=isolate, **FAST)
    job = queue.submit(spec())[0]
    seen = []
    worker.start()
    try:
        while not (now := queue.get(job.id)).status.finished:
            seen.append((now.status, now.phase, now.message, now.samples_done))
            time.sleep(0.01)
    finally:
        worker.stop()
    assert now.status is JobStatus.SUCCESSFUL and now.phase is None and now.message == ""
    finalizing = [s for s in seen if s[1] is not None]
    assert finalizing, f"the phase was never seen in {len(seen)} polls"
    assert set(finalizing) == {(JobStatus.RUNNING, "finalizing", "finalizing: statistics and report", 24)}
    # before it, the job simulated with no phase
    assert seen.index(finalizing[0]) > 0 and all(s[1] is None for s in seen[:seen.index(finalizing[0])])
    queue.close()


def test_a_failing_job_is_failed_with_its_message_and_the_worker_goes_on(spec, contents, tmp_path, reference):
    queue = JobQueue(tmp_path)
    bad = queue.submit(spec())[0]
    good = queue.submit(spec())[0]
    # the bad job's directory already holds another campaign: run_campaign refuses it
    queue.job_dir(bad.id).mkdir(parents=True)
    (queue.job_dir(bad.id) / "spec.json").write_text('{"name": "someone else"}')
    worker = Worker(queue, **FAST)
    worker.start()
    try:
        failed = finished(queue, bad.id)
        ok = finished(queue, good.id)
    finally:
        worker.stop()
    assert failed.status is JobStatus.FAILED
    assert "CampaignError" in failed.message and "different campaign" in failed.message
    assert ok.status is JobStatus.SUCCESSFUL and contents(queue.job_dir(good.id)) == reference
    queue.close()


def test_cancel_while_running_stops_after_the_chunk_in_flight(spec, tmp_path):
    queue = JobQueue(tmp_path)
    runner = GatedRunner()
    worker = Worker(queue, runner=runner, chunk=6, **FAST)
    job = queue.submit(spec())[0]
    waiting = queue.submit(spec(seed=4))[0]
    worker.start()
    try:
        runner.release()
        wait_for(lambda: queue.get(job.id).samples_done == 6, what="the first chunk")
        assert worker.samples_per_second() > 0
        assert queue.get(waiting.id).status is JobStatus.ACCEPTED  # max_running = 1
        assert queue.cancel(job.id).status is JobStatus.DISMISSED
        time.sleep(0.5)  # several heartbeats: the worker has been told
        runner.release()  # the chunk in flight completes; nothing after it starts
        wait_for(lambda: job.id not in worker.running_jobs(), what="the job to stop")
        assert parts(queue, job.id) == [(0, 6), (6, 12)]
        # the next job is claimed by the same (living) worker
        wait_for(lambda: queue.get(waiting.id).status is JobStatus.RUNNING, what="the next job")
        runner.release(4)
        assert finished(queue, waiting.id).status is JobStatus.SUCCESSFUL
    finally:
        runner.release(10)
        worker.stop()
    stopped = queue.get(job.id)
    # the count includes the chunk that was in flight at the cancel
    assert stopped.status is JobStatus.DISMISSED and stopped.samples_done == 12
    # what was computed stays readable
    for seg in parts(queue, job.id):
        assert pq.read_table(store.part_path(queue.job_dir(job.id), seg)).num_rows == 12
    assert not (queue.job_dir(job.id) / "runs.parquet").exists()
    queue.close()


def test_a_clean_stop_requeues_and_another_worker_finishes_identically(spec, contents, tmp_path, reference):
    queue = JobQueue(tmp_path)
    runner = GatedRunner()
    first = Worker(queue, runner=runner, chunk=6, name="first", **FAST)
    job = queue.submit(spec())[0]
    first.start()
    runner.release()
    wait_for(lambda: queue.get(job.id).samples_done == 6, what="the first chunk")
    stopper = threading.Thread(target=first.stop, kwargs={"timeout": 30})
    stopper.start()
    time.sleep(0.2)
    runner.release()  # the chunk in flight
    stopper.join()
    back = queue.get(job.id)
    assert back.status is JobStatus.ACCEPTED and back.worker is None
    assert parts(queue, job.id) == [(0, 6), (6, 12)]

    second = Worker(queue, runner=LocalRunner(), chunk=6, name="second", **FAST)
    second.start()
    try:
        done = finished(queue, job.id)
    finally:
        second.stop()
    assert done.status is JobStatus.SUCCESSFUL and done.attempts == 2 and done.samples_done == 24
    assert second.samples_processed() == 12  # only the missing half was simulated again
    assert contents(queue.job_dir(job.id)) == reference
    queue.close()


def test_start_up_recovers_a_dead_workers_job(spec, contents, tmp_path, reference):
    queue = JobQueue(tmp_path)
    job = queue.submit(spec())[0]
    queue.claim("killed")
    # the killed process had written one chunk (default_chunk: 10) and heartbeated it
    run_campaign(spec(), queue.job_dir(job.id), chunk=10, stop_after_chunks=1)
    queue.heartbeat(job.id, "killed", 10)
    time.sleep(1.2)  # older than stale_after_s
    worker = Worker(queue, **FAST)
    worker.start()
    try:
        done = finished(queue, job.id)
    finally:
        worker.stop()
    assert done.status is JobStatus.SUCCESSFUL and done.worker == worker.name
    assert worker.samples_processed() == 14
    assert contents(queue.job_dir(job.id)) == reference
    queue.close()


def test_worker_settings_are_checked(tmp_path):
    queue = JobQueue(tmp_path)
    with pytest.raises(ValueError, match="max_running"):
        Worker(queue, max_running=0)
    with pytest.raises(ValueError, match="stale_after_s"):
        Worker(queue, heartbeat_s=5.0, stale_after_s=5.0)
    queue.close()


CHILD_WORKER = """
import sys, time
from gimbal_mc.jobs.queue import JobQueue
from gimbal_mc.jobs.run import LocalRunner
from gimbal_mc.jobs.worker import Worker


class Paced(LocalRunner):
    # real chunks, spaced out so that the parent can kill this process between two of them
    def run_segments(self, spec, segments):
        for item in super().run_segments(spec, segments):
            time.sleep(0.3)
            yield item


Worker(JobQueue(sys.argv[1]), runner=Paced(), chunk=6, name="doomed", heartbeat_s=0.1,
       stale_after_s=1.0, poll_s=0.05).start()
time.sleep(600)
"""


def test_a_worker_process_killed_mid_job_loses_nothing(spec, contents, tmp_path, reference):
    """kill -9 of the process running a job: the job stays RUNNING until its heartbeat
    goes stale, then another worker requeues and resumes it, to the same bytes."""
    import signal
    import subprocess
    import sys

    queue = JobQueue(tmp_path)
    job = queue.submit(spec())[0]
    child = subprocess.Popen([sys.executable, "-c", CHILD_WORKER, str(tmp_path)])
    try:
        wait_for(lambda: queue.get(job.id).samples_done >= 6, timeout=120, what="the child's first chunk")
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    killed = queue.get(job.id)
    assert killed.status is JobStatus.RUNNING and killed.worker == "doomed"
    on_disk = sum(b - a for a, b in parts(queue, job.id))
    assert 6 <= on_disk < 24 and not (queue.job_dir(job.id) / "runs.parquet").exists()

    worker = Worker(queue, chunk=6, name="survivor", **FAST)
    worker.start()
    try:
        done = finished(queue, job.id)
    finally:
        worker.stop()
    assert done.status is JobStatus.SUCCESSFUL and done.worker == "survivor" and done.attempts == 2
    assert worker.samples_processed() == 24 - on_disk  # the dead worker's chunks were not redone
    assert contents(queue.job_dir(job.id)) == reference
    queue.close()


def test_a_job_requeued_under_a_live_worker_is_finished_once(spec, contents, tmp_path, reference):
    """The worker looked dead (its job was requeued) but was not: it claims the job
    back, and the job still ends SUCCESSFUL with the uninterrupted run's bytes."""
    queue = JobQueue(tmp_path)
    runner = GatedRunner()
    worker = Worker(queue, runner=runner, chunk=6, max_running=2, **FAST)
    job = queue.submit(spec())[0]
    worker.start()
    try:
        runner.release()
        wait_for(lambda: queue.get(job.id).samples_done == 6, what="the first chunk")
        assert queue.recover_stale(0.0) == [job.id]  # as if its heartbeat had gone stale
        wait_for(lambda: queue.get(job.id).attempts == 2, what="the worker to claim it back")
        runner.release(10)
        done = finished(queue, job.id)
    finally:
        runner.release(10)
        worker.stop()
    assert done.status is JobStatus.SUCCESSFUL and done.samples_done == 24
    assert contents(queue.job_dir(job.id)) == reference
    assert worker.running_jobs() == []
    queue.close()
