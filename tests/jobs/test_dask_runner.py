"""DaskRunner against a real distributed.LocalCluster with two worker processes:
identical Parquet bytes to the in-process runner, kernels loaded on every worker before
the fan-out, a bounded number of chunks in flight, and closing the iterator cancels."""

import os
import time
from collections import Counter

import distributed
import pytest

from gimbal_mc.jobs.dask_runner import DaskRunner, SchedulerError, make_runner
from gimbal_mc.jobs.queue import JobQueue, JobStatus
from gimbal_mc.jobs.run import LocalRunner, run_campaign
from gimbal_mc.jobs.worker import Worker

pytestmark = pytest.mark.slow

SPEC = {
    "name": "dask", "seed": 21, "n_samples": 36, "t_end_s": 30.0, "gains": [0.0, 50.0],
    "dispersions": {"K_V": {"kind": "uniform", "pct": 25}, "T_C": {"kind": "uniform", "pct": 25},
                    "J_A": {"kind": "uniform", "pct": 10}},
    "requirements": ["settling_time_5pct_s <= 40"],
}
FILES = ("runs.parquet", "summary.parquet", "sensitivity.parquet")


@pytest.fixture(scope="module")
def client():
    # one Numba thread per worker process (they inherit the environment when spawned)
    previous = os.environ.get("NUMBA_NUM_THREADS")
    os.environ["NUMBA_NUM_THREADS"] = "1"
    try:
        cluster = distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                           dashboard_address=":0")
    finally:
        if previous is None:
            os.environ.pop("NUMBA_NUM_THREADS")
        else:
            os.environ["NUMBA_NUM_THREADS"] = previous
    # not the process's default client, as in the service: nothing may rely on one
    client = distributed.Client(cluster, set_as_default=False)
    assert set(client.run(_numba_threads).values()) == {1}
    yield client
    client.close()
    cluster.close()


def _numba_threads():
    import numba

    return numba.config.NUMBA_NUM_THREADS


def _kernel_signatures():
    from gimbal_mc.engine import integrate

    return len(integrate.run_batch.signatures)


def _scheduler_tasks(dask_scheduler):
    return len(dask_scheduler.tasks)


def test_dask_results_are_bitwise_identical_to_the_local_runner(spec, contents, client, tmp_path):
    local = tmp_path / "local"
    run_campaign(spec(), local, chunk=36, runner=LocalRunner())
    runner = DaskRunner(client)
    # fresh worker processes (this is the cluster's first use): nothing compiled or loaded yet
    assert set(client.run(_kernel_signatures).values()) == {0}
    assert runner.warmup() == 2
    assert all(n > 0 for n in client.run(_kernel_signatures).values())
    with distributed.get_task_stream(client) as stream:
        result = run_campaign(spec(), tmp_path / "dask", chunk=4, runner=runner)
    assert result.n_rows == 72 and result.chunks_run == 9
    assert contents(tmp_path / "dask") == contents(local)
    # both worker processes simulated a share of the chunks (nothing pins them to one)
    per_worker = Counter(t["worker"] for t in stream.data if str(t["key"]).startswith("simulate_chunk"))
    assert len(per_worker) == 2 and min(per_worker.values()) >= 2, per_worker


def test_chunks_in_flight_are_bounded_and_closing_cancels_them(spec, client):
    runner = DaskRunner(client, in_flight_per_thread=2)
    assert runner.in_flight_limit() == 4  # 2 workers x 1 thread x 2
    segments = [(a, a + 2) for a in range(0, 36, 2)]
    results = runner.run_segments(spec(), segments)
    seg, rows = next(results)
    assert seg in segments and len(rows) == 4
    # the scheduler never holds more than the limit
    assert client.run_on_scheduler(_scheduler_tasks) <= 4
    results.close()
    deadline = time.monotonic() + 20
    while client.run_on_scheduler(_scheduler_tasks) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert client.run_on_scheduler(_scheduler_tasks) == 0  # nothing left running or held


def test_a_queued_job_through_dask_equals_a_direct_run(spec, contents, client, tmp_path):
    reference = tmp_path / "reference"
    run_campaign(spec(seed=22), reference, chunk=36)
    queue = JobQueue(tmp_path / "data")
    worker = Worker(queue, runner=DaskRunner(client), chunk=6, heartbeat_s=0.2, stale_after_s=5, poll_s=0.05)
    job = queue.submit(spec(seed=22))[0]
    worker.start()
    try:
        deadline = time.monotonic() + 60
        while not queue.get(job.id).status.finished and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        worker.stop()
    done = queue.get(job.id)
    assert done.status is JobStatus.SUCCESSFUL, done.message
    assert contents(queue.job_dir(job.id)) == contents(reference)
    queue.close()


def test_a_runner_made_from_the_scheduler_address(spec, contents, client, tmp_path):
    runner = make_runner(client.scheduler.address)
    try:
        assert isinstance(runner, DaskRunner)
        run_campaign(spec(seed=23), tmp_path / "dask", chunk=12, runner=runner)
    finally:
        runner.close()
    run_campaign(spec(seed=23), tmp_path / "local", chunk=36)
    assert contents(tmp_path / "dask") == contents(tmp_path / "local")


def test_make_runner():
    assert isinstance(make_runner(None), LocalRunner)
    assert isinstance(make_runner(""), LocalRunner)
    t0 = time.monotonic()
    with pytest.raises(SchedulerError, match="scheduler: cannot connect"):
        DaskRunner("tcp://127.0.0.1:9", connect_timeout_s=1.0)
    assert time.monotonic() - t0 < 15
