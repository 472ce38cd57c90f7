"""Chunked, resumable execution of a campaign: spec in, Parquet out.

A campaign is cut into chunks of samples. Each chunk is drawn (jobs.sampling: sample i
depends only on the seed, i and the spec), simulated once per gain on the same samples
(common random numbers: the benefit is a paired difference), and written as one part
file, atomically. An interrupted run therefore loses at most the chunk in flight, and
``resume=True`` computes only the missing chunks. When every chunk is there the parts
are merged, in sample order, into runs.parquet, and the statistics are computed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pandas as pd

import engine
from jobs import store
from jobs.sampling import draw
from jobs.spec import CampaignSpec

#: progress callback: (samples done, samples total, seconds elapsed)
Progress = Callable[[int, int, float], None]


class CampaignError(ValueError):
    """The campaign cannot run as asked (a field or the output directory is wrong)."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(f"{field}: {message}")


@dataclass(frozen=True)
class RunResult:
    out: Path
    n_samples: int
    n_rows: int
    chunks_run: int
    seconds: float


def spec_json(spec: CampaignSpec) -> str:
    return store.canonical_json(spec.model_dump(mode="json"))


def simulate_chunk(spec: CampaignSpec, start: int, stop: int) -> pd.DataFrame:
    """Rows (sample, gain) for samples [start, stop): the drawn parameters, metrics, status."""
    drawn = draw(spec, start, stop)
    params = drawn[spec.parameter_columns()]
    frames = []
    for gain in spec.gains:
        metrics = engine.simulate(params.reset_index(drop=True), gain=gain, **spec.simulate_kwargs())
        rows = drawn.reset_index(drop=True).copy()
        rows.insert(1, "gain", float(gain))
        metrics["status"] = metrics["status"].astype(str)
        metrics["stick_count"] = metrics["stick_count"].astype("float64")
        frames.append(pd.concat([rows, metrics.reset_index(drop=True)], axis=1))
    out = pd.concat(frames, ignore_index=True)
    return out.sort_values(["sample", "gain"], kind="stable").reset_index(drop=True)


def prepare_directory(out: Path, spec: CampaignSpec, resume: bool) -> None:
    existing = store.read_spec_json(out)
    wanted = spec_json(spec)
    if existing is None:
        if store.completed_chunks(out):
            raise CampaignError("out", f"{out} holds chunk files without a spec.json; choose another directory")
        store.write_spec_json(out, wanted)
        return
    if existing != wanted:
        raise CampaignError("out", f"{out} holds a different campaign (spec.json differs); choose another directory")
    if not resume and (store.completed_chunks(out) or (out / "runs.parquet").exists()):
        raise CampaignError("out", f"{out} already holds this campaign; use --resume to finish it")


def run_campaign(spec: CampaignSpec, out: Path | str, *, chunk: int = 2000, resume: bool = False,
                 progress: Progress | None = None, stop_after_chunks: int | None = None) -> RunResult:
    """Run (or finish) ``spec`` into ``out``. ``stop_after_chunks`` simulates an
    interruption after that many new chunks (tests); the directory is then resumable."""
    if chunk < 1:
        raise CampaignError("chunk", f"must be >= 1, got {chunk}")
    out = Path(out)
    prepare_directory(out, spec, resume)
    n = spec.design_size()
    n_chunks = math.ceil(n / chunk)
    meta = store.file_metadata(spec_json(spec), spec.preset)
    chunk_rows = store.completed_chunks(out)
    if chunk_rows and max(chunk_rows) >= n_chunks:
        raise CampaignError("chunk", "differs from the interrupted run's chunk size; resume with the same --chunk")
    engine.warmup()
    t0 = time.perf_counter()
    done_samples = sum(min(chunk, n - c * chunk) for c in chunk_rows)
    ran = 0
    for c in range(n_chunks):
        if c in chunk_rows:
            continue
        if stop_after_chunks is not None and ran >= stop_after_chunks:
            break
        start, stop = c * chunk, min(n, (c + 1) * chunk)
        store.write_part(out, c, simulate_chunk(spec, start, stop), meta)
        ran += 1
        done_samples += stop - start
        if progress is not None:
            progress(done_samples, n, time.perf_counter() - t0)
    complete = store.completed_chunks(out) >= set(range(n_chunks))
    rows = 0
    if complete:
        rows = store.merge_parts(out, range(n_chunks), out / "runs.parquet", meta)
        write_statistics(spec, out, meta)
    return RunResult(out, n, rows, ran, time.perf_counter() - t0)


def write_statistics(spec: CampaignSpec, out: Path, meta: dict[bytes, bytes]) -> None:
    """summary.parquet and sensitivity.parquet from runs.parquet (jobs.stats, jobs.drivers)."""
    import pyarrow as pa

    from jobs import drivers, stats

    runs = pd.read_parquet(out / "runs.parquet")
    requirements = [{"metric": r.metric, "op": r.op, "limit": r.limit} for r in spec.requirements]
    marginal = stats.summarize(runs, requirements=requirements, seed=spec.seed)
    paired = stats.paired_benefit(runs, seed=spec.seed)
    compliance = stats.compliance(runs, requirements) if requirements else None
    summary = pd.concat([marginal.assign(table="marginal"), paired.assign(table="paired")]
                        + ([compliance.assign(table="compliance")] if compliance is not None else []),
                        ignore_index=True, sort=False)
    store.write_atomic(pa.Table.from_pandas(summary, preserve_index=False), out / "summary.parquet", meta)
    params = [c for c in spec.parameter_columns() if runs[c].nunique() > 1]
    sens = drivers.spearman_drivers(runs, params)
    store.write_atomic(pa.Table.from_pandas(sens, preserve_index=False), out / "sensitivity.parquet", meta)
