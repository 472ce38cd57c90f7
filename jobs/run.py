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
from typing import Callable, Iterator, Protocol

import pandas as pd

from gimbal_mc import engine
from gimbal_mc.jobs import prediction, store
from gimbal_mc.jobs.sampling import draw
from gimbal_mc.jobs.spec import CampaignSpec

#: progress callback: (samples done, samples total, seconds elapsed)
Progress = Callable[[int, int, float], None]


class Runner(Protocol):
    """Where chunks are simulated. ``run_segments`` yields (segment, rows) pairs, in any
    order, for every segment it is given; rows are :func:`simulate_chunk`'s. The caller
    writes each part file itself, so a runner never touches the results directory, and
    may close the iterator early (cancel), after which the runner drops the rest."""

    def run_segments(self, spec: CampaignSpec, segments: list[tuple[int, int]]
                     ) -> Iterator[tuple[tuple[int, int], pd.DataFrame]]: ...


class LocalRunner:
    """In this process, one chunk at a time (the batch kernel itself uses every core)."""

    def run_segments(self, spec, segments):
        for seg in segments:
            yield seg, simulate_chunk(spec, *seg)


class Cancelled(Exception):
    """``should_stop`` asked the campaign to stop; finished chunks stay on disk (resumable)."""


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
    drawn = draw(spec, start, stop).reset_index(drop=True)
    params = drawn[spec.parameter_columns()]
    frames = []
    for gain in spec.gains:
        metrics = engine.simulate(params, gain=gain, **spec.simulate_kwargs())
        rows = drawn.copy()
        rows.insert(1, "gain", float(gain))
        metrics["status"] = metrics["status"].astype(str)
        metrics["stick_count"] = metrics["stick_count"].astype("float64")
        parts = [rows, metrics.reset_index(drop=True)]
        if spec.prediction is not None:
            parts.append(prediction.predicted_metrics(spec, drawn, gain))
        frames.append(pd.concat(parts, axis=1))
    out = pd.concat(frames, ignore_index=True)
    return out.sort_values(["sample", "gain"], kind="stable").reset_index(drop=True)


def prepare_directory(out: Path, spec: CampaignSpec, resume: bool) -> None:
    existing = store.read_spec_json(out)
    wanted = spec_json(spec)
    if existing is None:
        if store.completed_segments(out):
            raise CampaignError("out", f"{out} holds chunk files without a spec.json; choose another directory")
        store.write_spec_json(out, wanted)
        return
    if existing != wanted:
        raise CampaignError("out", f"{out} holds a different campaign (spec.json differs); choose another directory")
    if not resume and (store.completed_segments(out) or (out / "runs.parquet").exists()):
        raise CampaignError("out", f"{out} already holds this campaign; use --resume to finish it")


def checkpoints(spec: CampaignSpec) -> list[int]:
    """Sample counts at which the campaign may stop: the design size, or with adaptive
    stopping n_samples, 2*n_samples, ... up to adaptive.max_samples. They depend on the
    spec alone, so where a campaign stops does not depend on the chunk size."""
    n = spec.design_size()
    if spec.adaptive is None:
        return [n]
    cap = spec.adaptive.max_samples
    return sorted({min(k * n, cap) for k in range(1, math.ceil(cap / n) + 1)})


def plan_segments(spec: CampaignSpec, chunk: int) -> list[store.Segment]:
    """Chunks of at most ``chunk`` samples, also cut at every checkpoint."""
    stops = checkpoints(spec)
    cuts = sorted(set(range(0, stops[-1], chunk)) | set(stops) | {0})
    return list(zip(cuts[:-1], cuts[1:]))


def benefit_halfwidth(out: Path, spec: CampaignSpec, segments: list[store.Segment]) -> float:
    """Largest confidence half-width, over the non-zero gains, of the mean paired benefit
    (gain minus 0) of adaptive.metric, from the finished chunks; inf below 2 pairs."""
    from gimbal_mc.jobs.stats import t_interval

    adaptive = spec.adaptive
    cols = ["sample", "gain", adaptive.metric]
    runs = pd.concat([t.to_pandas() for t in store.iter_parts(out, segments, cols)], ignore_index=True)
    wide = runs.pivot(index="sample", columns="gain", values=adaptive.metric)
    worst = 0.0
    for gain in spec.gains:
        if gain == 0.0:
            continue
        d = (wide[gain] - wide[0.0]).to_numpy()
        low, high = t_interval(d, adaptive.confidence)
        worst = max(worst, (high - low) / 2.0 if math.isfinite(low) else math.inf)
    return worst


def run_campaign(spec: CampaignSpec, out: Path | str, *, chunk: int = 2000, resume: bool = False,
                 progress: Progress | None = None, stop_after_chunks: int | None = None,
                 runner: Runner | None = None, should_stop: Callable[[], bool] | None = None) -> RunResult:
    """Run (or finish) ``spec`` into ``out``. ``stop_after_chunks`` simulates an
    interruption after that many new chunks (tests); the directory is then resumable.
    ``runner`` (default :class:`LocalRunner`) simulates the chunks; ``should_stop`` is
    polled after every chunk and raises :class:`Cancelled` when it returns True.

    With adaptive stopping the campaign ends at the first checkpoint where the mean
    benefit's half-width is below the target, or at adaptive.max_samples.
    """
    if chunk < 1:
        raise CampaignError("chunk", f"must be >= 1, got {chunk}")
    out = Path(out)
    prepare_directory(out, spec, resume)
    plan = plan_segments(spec, chunk)
    done = store.completed_segments(out)
    if not done <= set(plan):
        raise CampaignError("chunk", "differs from the interrupted run's chunk size; resume with the same --chunk")
    meta = store.file_metadata(spec_json(spec), spec.preset)
    if runner is None:
        runner = LocalRunner()
        engine.warmup()
    _preload_post_processing()
    t0 = time.perf_counter()
    total = checkpoints(spec)[-1]
    done_samples = sum(b - a for a, b in done)
    ran = 0
    stop_at = None
    for ckpt in checkpoints(spec):
        todo = [s for s in plan if s[1] <= ckpt and s not in done]
        if stop_after_chunks is not None:
            todo = todo[:max(stop_after_chunks - ran, 0)]
        results = runner.run_segments(spec, todo) if todo else iter(())
        try:
            for seg, rows in results:
                store.write_part(out, seg, rows, meta)
                done.add(seg)
                ran += 1
                done_samples += seg[1] - seg[0]
                if progress is not None:
                    progress(done_samples, total, time.perf_counter() - t0)
                if should_stop is not None and should_stop():
                    raise Cancelled(f"stopped after {done_samples} of {total} samples")
        finally:
            close = getattr(results, "close", None)
            if close is not None:
                close()
        if stop_after_chunks is not None and ran >= stop_after_chunks and \
                any(s[1] <= ckpt and s not in done for s in plan):
            return RunResult(out, 0, 0, ran, time.perf_counter() - t0)
        finished = [s for s in plan if s[1] <= ckpt]
        if spec.adaptive is None or ckpt == total or \
                benefit_halfwidth(out, spec, finished) < spec.adaptive.target_halfwidth_s:
            stop_at = ckpt
            break
    segments = [s for s in plan if s[1] <= stop_at]
    rows = store.merge_parts(out, segments, out / "runs.parquet", meta)
    write_statistics(spec, out, meta)
    from gimbal_mc.jobs.report import build_report  # matplotlib is loaded only here
    build_report(out)
    return RunResult(out, stop_at, rows, ran, time.perf_counter() - t0)


def _import_post_processing() -> None:
    import matplotlib.backends.backend_agg  # noqa: F401
    import matplotlib.figure  # noqa: F401

    import gimbal_mc.jobs.drivers  # noqa: F401  (scipy.stats)
    import gimbal_mc.jobs.report  # noqa: F401
    import gimbal_mc.jobs.stats  # noqa: F401


def _preload_post_processing() -> None:
    """Import the statistics and report modules (scipy.stats, matplotlib: about a second)
    in a background thread while the chunks simulate: the kernels release the GIL, so the
    imports cost the campaign a little CPU instead of a second of wall time at the end."""
    import sys
    import threading

    if "matplotlib.figure" not in sys.modules:
        threading.Thread(target=_import_post_processing, name="gimbal-mc preload", daemon=True).start()


def write_statistics(spec: CampaignSpec, out: Path, meta: dict[bytes, bytes]) -> None:
    """summary.parquet and sensitivity.parquet from runs.parquet (jobs.stats, jobs.drivers)."""
    import pyarrow as pa

    from gimbal_mc.jobs import drivers, stats

    runs = store.read_runs(out / "runs.parquet")
    requirements = [{"metric": r.metric, "op": r.op, "limit": r.limit} for r in spec.requirements]
    levels = spec.sweep_levels()
    tables = []
    for level in (levels if levels is not None else [None]):
        at = runs if level is None else runs[runs["level_pct"].to_numpy() == level].reset_index(drop=True)
        # the same resampling seed at every level: the levels' intervals differ by the data only
        parts = [stats.summarize(at, requirements=requirements, seed=spec.seed).assign(table="marginal"),
                 stats.paired_benefit(at, seed=spec.seed).assign(table="paired")]
        if requirements:
            parts.append(stats.compliance(at, requirements).assign(table="compliance"))
        if level is not None:
            parts = [t.assign(level_pct=level) for t in parts]
        tables.extend(parts)
    if spec.prediction is not None:
        tables.append(prediction.prediction_error(spec, runs).assign(table="prediction_error"))
    summary = pd.concat(tables, ignore_index=True, sort=False)
    store.write_atomic(pa.Table.from_pandas(summary, preserve_index=False), out / "summary.parquet", meta)
    if levels is not None:  # the drivers of the widest level: pooling levels would mix in the level itself
        runs = runs[runs["level_pct"].to_numpy() == max(levels)].reset_index(drop=True)
    params = [c for c in spec.parameter_columns() if runs[c].nunique() > 1]
    sens = drivers.spearman_drivers(runs, params).assign(method="spearman")
    if spec.sampler == "saltelli":
        from gimbal_mc.jobs.spec import SALTELLI_SECOND_ORDER

        sobol = drivers.sobol_indices(runs, spec.saltelli_problem(), calc_second_order=SALTELLI_SECOND_ORDER,
                                      seed=spec.seed)
        sens = pd.concat([sens, sobol.assign(method="sobol")], ignore_index=True, sort=False)
    if levels is not None:
        sens = sens.assign(level_pct=max(levels))
    store.write_atomic(pa.Table.from_pandas(sens, preserve_index=False), out / "sensitivity.parquet", meta)
