"""Chunks of a campaign on a ``distributed`` (Dask) cluster.

:class:`DaskRunner` implements :class:`jobs.run.Runner`: each chunk of samples becomes
one task, ``jobs.run.simulate_chunk(spec, start, stop)`` on some worker, and its rows
come back to the caller, which writes the part file; workers never touch the results
directory, so they need no shared disk. A chunk's rows depend only on the spec and its
sample range (jobs.sampling), and the kernel's results do not depend on the thread
count, so the Parquet files are bitwise identical to an in-process run.

Before fanning out, the runner loads the compiled Numba kernels on every worker
(``client.run(engine.warmup)``, from the on-disk cache where there is one), so that
the first chunks do not each wait for compilation. It keeps at most
``in_flight_per_thread`` chunks per worker thread submitted at a time: memory stays
bounded whatever the campaign size, and closing the iterator (a cancel) has only
those few to cancel.
"""

from __future__ import annotations

import itertools
import secrets
from typing import Iterator

import pandas as pd

from gimbal_mc.jobs.run import LocalRunner, Runner, simulate_chunk
from gimbal_mc.jobs.spec import CampaignSpec


class SchedulerError(ValueError):
    """The Dask scheduler cannot be reached or used (names the setting)."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"{field}: {message}")


def _simulate(spec: CampaignSpec, start: int, stop: int, numba_threads: int | None) -> pd.DataFrame:
    """The task run on a worker: one chunk's rows (jobs.run.simulate_chunk)."""
    if numba_threads is not None:
        import numba

        # per calling thread in Numba, so set in the task's own thread
        numba.set_num_threads(min(numba_threads, numba.config.NUMBA_NUM_THREADS))
    return simulate_chunk(spec, start, stop)


def _warmup() -> None:
    from gimbal_mc import engine

    engine.warmup()


class DaskRunner:
    """Runs chunks on the cluster at ``address_or_client`` (``tcp://HOST:8786`` or a
    ``distributed.Client``). ``numba_threads``: threads each chunk's batch kernel may use
    on its worker (None: the worker's Numba default, i.e. NUMBA_NUM_THREADS there)."""

    def __init__(self, address_or_client, *, in_flight_per_thread: int = 2, numba_threads: int | None = None,
                 connect_timeout_s: float = 10.0):
        from distributed import Client

        if in_flight_per_thread < 1:
            raise ValueError(f"in_flight_per_thread: must be >= 1, got {in_flight_per_thread}")
        if isinstance(address_or_client, Client):
            self.client = address_or_client
            self._owns_client = False
        else:
            address = str(address_or_client)
            try:
                self.client = Client(address, timeout=connect_timeout_s, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise SchedulerError("scheduler", f"cannot connect to the Dask scheduler at {address!r} "
                                     f"within {connect_timeout_s:g} s ({type(exc).__name__}: {exc})") from None
            self._owns_client = True
        self.in_flight_per_thread = in_flight_per_thread
        self.numba_threads = numba_threads
        self._warm: set[str] = set()

    def __repr__(self) -> str:
        return f"DaskRunner({self.client.scheduler.address!r})"

    def close(self) -> None:
        if self._owns_client:
            self.client.close()

    # ------------------------------------------------------------------ workers
    def warmup(self) -> int:
        """Compile (or load) the kernels on every worker not yet warmed; returns the
        number of workers. A worker that joins later is warmed at the next campaign."""
        workers = set(self.client.nthreads())
        cold = sorted(workers - self._warm)
        if cold:
            self.client.run(_warmup, workers=cold)
            self._warm |= set(cold)
        return len(workers)

    def in_flight_limit(self) -> int:
        """Chunks submitted at a time: in_flight_per_thread per worker thread (at least 1)."""
        threads = sum(self.client.nthreads().values())
        return max(1, self.in_flight_per_thread * threads)

    # ------------------------------------------------------------------ Runner
    def run_segments(self, spec: CampaignSpec, segments: list[tuple[int, int]]
                     ) -> Iterator[tuple[tuple[int, int], pd.DataFrame]]:
        from distributed import as_completed

        if not segments:
            return
        if self.warmup() == 0:
            raise SchedulerError("scheduler", "the Dask cluster has no workers")
        todo = iter(segments)
        run_id = secrets.token_hex(4)
        pending = {}

        def submit(seg):
            fut = self.client.submit(_simulate, spec, seg[0], seg[1], self.numba_threads,
                                     key=f"simulate_chunk-{run_id}-{seg[0]}-{seg[1]}", pure=False)
            pending[fut.key] = (fut, seg)
            return fut

        # loop=: the client is not the process's default one (set_as_default=False)
        done = as_completed([submit(s) for s in itertools.islice(todo, self.in_flight_limit())],
                            loop=self.client.loop)
        try:
            for fut in done:
                _, seg = pending.pop(fut.key)
                rows = fut.result()
                fut.release()
                nxt = next(todo, None)
                if nxt is not None:
                    done.add(submit(nxt))
                yield seg, rows
        finally:
            if pending:
                self.client.cancel([f for f, _ in pending.values()], force=True)
                pending.clear()


def make_runner(scheduler: str | None) -> Runner:
    """The runner for a setting: None or "" -> in this process (LocalRunner); an address
    such as ``tcp://HOST:8786`` -> DaskRunner (connects now, so a wrong address fails at start)."""
    if scheduler is None or not str(scheduler).strip():
        return LocalRunner()
    return DaskRunner(str(scheduler).strip())
