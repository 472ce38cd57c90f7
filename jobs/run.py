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
from gimbal_mc.jobs import metric_info, prediction, store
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


#: samples per progress update of the default runner: small enough for a bar that moves,
#: large enough that the batch kernel's fan-out over the cores stays cheap
PROGRESS_BATCH = 250


class LocalRunner:
    """In this process, one chunk at a time (the batch kernel itself uses every core).

    With ``on_samples``, a chunk is simulated in sub-batches of ``batch`` samples and
    ``on_samples(k)`` is called after each, so a progress bar moves by samples, not by
    chunk. Every sample is independent (bitwise invariant to batch size), so the chunk's
    rows are the same either way.
    """

    def __init__(self, on_samples: Callable[[int], None] | None = None, batch: int | None = None):
        self.on_samples = on_samples
        self.batch = PROGRESS_BATCH if batch is None else batch

    def run_segments(self, spec, segments):
        for start, stop in segments:
            if self.on_samples is None or stop - start <= self.batch:
                rows = simulate_chunk(spec, start, stop)
            else:
                pieces = []
                for a in range(start, stop, self.batch):
                    b = min(a + self.batch, stop)
                    pieces.append(simulate_chunk(spec, a, b))
                    if b < stop:
                        self.on_samples(b - a)
                # each piece is sorted by (sample, gain) and the pieces follow each other
                rows = pd.concat(pieces, ignore_index=True)
            yield (start, stop), rows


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
    impulse = impulse_current(spec, drawn)
    frames = []
    for gain in spec.gains:
        metrics = engine.simulate(params, gain=gain, **spec.simulate_kwargs())
        rows = drawn.copy()
        rows.insert(1, "gain", float(gain))
        rows.insert(2, "feedback", metric_info.feedback_label(float(gain), spec.gains))
        metrics["status"] = metrics["status"].astype(str)
        metrics["stick_count"] = metrics["stick_count"].astype("float64")
        # the ideal derivative's t = 0 impulse sets peak_current_A whenever I_M(0+) is the peak:
        # flagged per run, since the engine's peak includes t = 0 (docs/MODEL.md)
        metrics["impulse_current_A"] = impulse
        metrics["peak_current_is_impulse"] = (impulse > 0) & (metrics["peak_current_A"].to_numpy() <= impulse * (1 + 1e-9))
        parts = [rows, metrics.reset_index(drop=True)]
        if spec.prediction is not None:
            parts.append(prediction.predicted_metrics(spec, drawn, gain))
        frames.append(pd.concat(parts, axis=1))
    out = pd.concat(frames, ignore_index=True)
    return out.sort_values(["sample", "gain"], kind="stable").reset_index(drop=True)


def impulse_current(spec: CampaignSpec, drawn: pd.DataFrame):
    """I_M(0+) = Kd step_rad / L_M per sample (A): the current the ideal derivative on the error
    puts into the inductance at t = 0 (engine.control.initial_current); 0 with a voltage or
    current limit, a derivative filter, or the derivative on the rate. Shape (len(drawn),)."""
    import numpy as np

    opts = spec.sim_options()
    nominal = spec.nominal()
    n = len(drawn)
    if (opts.derivative != "error" or math.isfinite(opts.v_limit_V) or math.isfinite(opts.i_limit_A)
            or math.isfinite(opts.derivative_filter_N)):
        return np.zeros(n)  # a limit clips the impulse; a filter turns it into a finite kick
    kd = drawn["Kd"].to_numpy(float) if "Kd" in drawn else np.full(n, nominal["Kd"])
    lm = drawn["L_M"].to_numpy(float) if "L_M" in drawn else np.full(n, nominal["L_M"])
    return kd * opts.step_rad / lm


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
                 runner: Runner | None = None, should_stop: Callable[[], bool] | None = None,
                 phase: Callable[[str], None] | None = None) -> RunResult:
    """Run (or finish) ``spec`` into ``out``. ``stop_after_chunks`` simulates an
    interruption after that many new chunks (tests); the directory is then resumable.
    ``runner`` (default :class:`LocalRunner`) simulates the chunks; ``should_stop`` is
    polled after every chunk and raises :class:`Cancelled` when it returns True.
    ``progress(done, total, seconds)`` is called as samples finish (within a chunk with the
    default runner); ``phase(name)`` when the campaign enters ``"finalizing"`` (merging the
    parts, statistics and report, which take seconds after the last sample).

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
    meta = store.file_metadata(spec_json(spec), spec.preset, spec)
    t0 = time.perf_counter()
    total = checkpoints(spec)[-1]
    done_samples = sum(b - a for a, b in done)
    in_chunk = 0  # samples of the chunk in flight that have finished

    def chunk_samples(k: int) -> None:
        nonlocal in_chunk
        in_chunk += k
        progress(done_samples + in_chunk, total, time.perf_counter() - t0)

    if runner is None:
        runner = LocalRunner(on_samples=chunk_samples if progress is not None else None)
        engine.warmup()
    _preload_post_processing()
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
                in_chunk = 0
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
    if phase is not None:
        phase("finalizing")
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


#: the tidy summaries, one Parquet file per kind (DIR/summary_<kind>.parquet)
SUMMARY_KINDS = store.SUMMARY_KINDS
VERDICT = "verdict.json"


def summary_tables(spec: CampaignSpec, runs: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Every summary table of a campaign, by kind (:data:`SUMMARY_KINDS`); a level sweep's
    tables carry ``level_pct`` (statistics per level)."""
    from gimbal_mc.jobs import stats

    requirements = [{"metric": r.metric, "op": r.op, "limit": r.limit} for r in spec.requirements]
    levels = spec.sweep_levels()
    vmetric = spec.verdict.metric
    qmetrics = [m for m in dict.fromkeys((vmetric, *QUANTILE_METRICS))
                if m in runs.columns and metric_info.direction(m) != "none"]
    out: dict[str, list[pd.DataFrame]] = {k: [] for k in SUMMARY_KINDS}
    for level in (levels if levels is not None else [None]):
        at = runs if level is None else runs[runs["level_pct"].to_numpy() == level].reset_index(drop=True)
        # the same resampling seed at every level: the levels' intervals differ by the data only
        parts = {"marginal": stats.summarize(at, requirements=requirements, seed=spec.seed),
                 "paired": stats.paired_benefit(at, seed=spec.seed),
                 "quantile_diff": stats.quantile_differences(at, metrics=qmetrics, t_end_s=spec.t_end_s,
                                                             seed=spec.seed)}
        if metric_info.direction(vmetric) != "none":
            parts["worse_by"] = stats.worse_by(at, vmetric, spec.verdict.worse_by, t_end_s=spec.t_end_s)
        if requirements:
            parts["compliance"] = stats.compliance(at, requirements)
        for kind, table in parts.items():
            if level is not None:
                table = table.assign(level_pct=level)
            table.insert(0, "feedback", [metric_info.feedback_label(g, spec.gains) for g in table["gain"]])
            out[kind].append(table)
    if spec.prediction is not None:
        out["prediction_error"].append(prediction.prediction_error(spec, runs))
    return {k: pd.concat(v, ignore_index=True) for k, v in out.items() if v}


#: metrics whose paired p50/p90/p95/p99 differences are computed (with the verdict's metric):
#: the headline ones; the paired bootstrap of quantiles costs about a second per metric at 10,000 pairs
QUANTILE_METRICS = ("settling_time_2pct_s", "settling_time_5pct_s", "overshoot_pct", "steady_state_error_rad")


def impulse_note(runs: pd.DataFrame) -> str | None:
    """A sentence when the t = 0 derivative impulse sets peak_current_A (and peak_voltage_V), else None."""
    if "peak_current_is_impulse" not in runs.columns:
        return None
    k = int(runs["peak_current_is_impulse"].sum())
    if not k:
        return None
    i0 = float(runs["impulse_current_A"].median())
    return (f"peak_current_A is the ideal derivative's t = 0 impulse I_M(0+) = Kd·step/L_M (median {i0:,.0f} A) in "
            f"{k:,} of {len(runs):,} runs, and peak_voltage_V (median {float(runs['peak_voltage_V'].median()):,.0f} V) "
            "is dominated by the same impulse (on the nominal run it is reached within the first integration step): "
            "both describe the unlimited ideal derivative, not a physical demand. The engine's peaks include t = 0; "
            "set options.v_limit_V or derivative = \"rate\" for a physical peak.")


def write_statistics(spec: CampaignSpec, out: Path, meta: dict[bytes, bytes]) -> None:
    """The summaries, the verdict and sensitivity.parquet from runs.parquet (jobs.stats,
    jobs.verdict, jobs.drivers).

    Tidy summaries: ``summary_<kind>.parquet``, one per kind of :data:`SUMMARY_KINDS`
    present. ``summary.parquet`` stacks them (column ``kind``; the union of their columns,
    counts as nullable integers) for the service's summary JSON. ``verdict.json`` holds the
    verdict (also in every summary file's metadata, ``gimbal_mc.verdict``).
    """

    import pyarrow as pa

    from gimbal_mc.jobs import drivers
    from gimbal_mc.jobs.verdict import build_verdict

    runs = store.read_runs(out / "runs.parquet")
    levels = spec.sweep_levels()
    tables = summary_tables(spec, runs)
    verdict = build_verdict(tables, metric=spec.verdict.metric, gains=spec.gains, levels=levels,
                            t_end_s=spec.t_end_s, impulse_note=impulse_note(runs))
    verdict_text = store.canonical_json(verdict)
    smeta = {**meta, b"gimbal_mc.verdict": verdict_text.encode()}
    for kind, table in tables.items():
        store.write_atomic(pa.Table.from_pandas(table, preserve_index=False), out / f"summary_{kind}.parquet", smeta)
    stacked = pd.concat([t.assign(kind=k) for k, t in tables.items()], ignore_index=True, sort=False)
    stacked.insert(0, "kind", stacked.pop("kind"))
    for col in stacked.columns:  # counts stay integers in the union (nullable where a kind lacks them)
        kinds = [t[col] for t in tables.values() if col in t.columns]
        if kinds and all(pd.api.types.is_integer_dtype(c) for c in kinds):
            stacked[col] = stacked[col].astype("Int64")
    store.write_atomic(pa.Table.from_pandas(stacked, preserve_index=False), out / "summary.parquet", smeta)
    store.write_text_atomic(out / VERDICT, verdict_text)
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
    if "gain" in sens.columns:  # W / W/O beside the gain, as in runs.parquet and the summaries
        sens.insert(sens.columns.get_loc("gain") + 1, "feedback",
                    [metric_info.feedback_label(float(g), spec.gains) for g in sens["gain"]])
    store.write_atomic(pa.Table.from_pandas(sens, preserve_index=False), out / "sensitivity.parquet", meta)
