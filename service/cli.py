"""Command-line interface on click: ``gimbal-mc simulate``, ``bench``, ``run``, ``check``,
``examples``, ``summarize`` and ``report`` here, the other commands in cli_paper, cli_validity
and cli_jobs.

Bad input (unknown name, bad value, out of range) prints one line naming the field and
its allowed range to stderr and returns exit code 2; it never prints a traceback. Ranges and
choices are click's types (cli_common); the command bodies check what a type cannot
(cross-field rules, names the engine knows).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Sequence

import click

from gimbal_mc.jobs.spec_errors import names_at as _names_at, spec_error_lines  # noqa: F401
from gimbal_mc.service import cli_jobs, cli_paper, cli_validity
# EXIT_USAGE, _load_spec and sample_progress are re-exported: earlier callers import them from here
from gimbal_mc.service.cli_common import (EXIT_INTERRUPTED, EXIT_USAGE, FINITE, PARSE_ONLY, PROG,  # noqa: F401
                                          Choice, FloatRange, InputError, IntRange, _fmt, _jsonable, _load_spec, command,
                                          error_line, flag, option, preset_model_options, sample_progress)


# --------------------------------------------------------------------------- helpers

def _option_value(name: str, raw: str, default: Any) -> Any:
    """Convert ``raw`` to the type of the SimOptions field whose default is ``default``."""
    if isinstance(default, bool):
        low = raw.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise InputError(name, f"not a boolean: {raw!r}", "true or false")
    if isinstance(default, int):
        try:
            return int(raw)
        except ValueError:
            raise InputError(name, f"not an integer: {raw!r}", "an integer") from None
    if isinstance(default, float):
        try:
            return float(raw)
        except ValueError:
            raise InputError(name, f"not a number: {raw!r}", "a number") from None
    if isinstance(default, tuple):
        return tuple(s.strip() for s in raw.split(",") if s.strip())
    return raw


def split_settings(settings: Sequence[str]) -> tuple[dict[str, float | str], dict[str, Any]]:
    """Route ``NAME=VALUE`` strings to (parameters, options). Later settings win."""
    from gimbal_mc.engine.params import OPTION_NAMES, PARAMETER_NAMES, SimOptions

    defaults = {f.name: f.default for f in dataclasses.fields(SimOptions)}
    params: dict[str, float | str] = {}
    options: dict[str, Any] = {}
    for item in settings:
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise InputError("--set", f"expected NAME=VALUE, got {item!r}", "NAME=VALUE")
        if name in PARAMETER_NAMES:
            params[name] = raw.strip()  # validated (and converted) by engine.Parameters
        elif name in OPTION_NAMES:
            options[name] = _option_value(name, raw.strip(), defaults[name])
        else:
            raise InputError(name, "unknown parameter or option",
                             "parameters " + ", ".join(PARAMETER_NAMES) + "; options " + ", ".join(OPTION_NAMES))
    return params, options


def _resolve(args: SimpleNamespace):
    """(Parameters, SimOptions, option kwargs) from the preset, --set, --gain, --t-end, --dt."""
    from gimbal_mc.engine.params import Parameters, load_preset, make_options

    params, options = split_settings(args.set or [])
    base = load_preset(args.preset)
    p = Parameters.from_mapping(params, base)
    if args.gain is not None:  # finite: click's type checked it
        p = p.replace(K_s=args.gain)
    # a preset file carries its own model choices (derivative, limit, band), as calibrate wrote them
    kw: dict[str, Any] = {**preset_model_options(args.preset), "t_end_s": args.t_end}
    if args.dt is not None:
        kw["dt_s"] = args.dt
    kw.update(options)  # --set wins over the flags
    opts = make_options(**kw)
    return p, opts, kw


def _run_one(p, opts, kw: dict[str, Any], reference: bool) -> dict[str, Any]:
    """Metrics, status and event count of one run as a plain dict."""
    from gimbal_mc import engine
    from gimbal_mc.engine.metrics import METRIC_NAMES

    if reference:
        from gimbal_mc.engine.reference import reference_run

        res = reference_run(p, opts)
        m = dict(res.metrics)
        out = {name: m.get(name, math.nan) for name in METRIC_NAMES}
        status = m.get("status", getattr(res, "status", None))
        out["status"] = None if status is None else str(status)
        events = getattr(res, "events", None)
        out["event_count"] = m.get("event_count", None if events is None else len(events))
        return out
    t_end = kw.get("t_end_s", 150.0)
    rest = {k: v for k, v in kw.items() if k != "t_end_s"}
    df = engine.simulate(p.as_dict(), preset=p, t_end_s=t_end, **rest)
    row = df.iloc[0]
    out = {name: row[name] for name in METRIC_NAMES}
    out["status"] = str(row["status"])
    out["event_count"] = int(row["event_count"])
    return out


def _record(result: dict[str, Any], p, opts, engine_name: str) -> dict[str, Any]:
    from gimbal_mc.engine.params import energy_consistency

    return {**result, "engine": engine_name, "parameters": p.as_dict(), "options": dataclasses.asdict(opts),
            "motor": energy_consistency(p)}  # K_BEMF against 0.112985*K_T (issue 11)


# --------------------------------------------------------------------------- simulate

def cmd_simulate(args: SimpleNamespace) -> int:
    from gimbal_mc.engine.metrics import METRIC_NAMES

    p, opts, kw = _resolve(args)
    engine_name = "reference" if args.reference else "fast"
    if args.compare:
        runs = [("W/O", p.replace(K_s=0.0)), ("W", p)]
    else:
        runs = [(None, p)]
    records = []
    for label, pp in runs:
        records.append((label, pp, _record(_run_one(pp, opts, kw, args.reference), pp, opts, engine_name)))

    if args.trajectory:
        _write_trajectory(args, p, opts, kw)
    limits = _limits_check(args, records, opts, kw) if args.dispersed else None

    if args.json:
        if args.compare:
            doc = {"compare": [dict(r, label=label) for label, _, r in records]}
        else:
            doc = records[0][2]
        if limits is not None:
            doc["limits"] = limits
        print(json.dumps(_jsonable(doc), indent=2, allow_nan=False))
        return 0

    from rich.console import Console
    from rich.table import Table

    changed = {k: v for k, v in p.as_dict().items() if v != _preset_value(args.preset, k)}
    caption = f"preset {args.preset}, {engine_name} engine, t_end {opts.t_end_s:g} s, dt {opts.dt_s:g} s"
    table = Table(title="gimbal-mc simulate")
    table.add_column("metric")
    for label, pp, _ in records:
        table.add_column(f"{label} (K_s={pp.K_s:g})" if label else f"K_s={pp.K_s:g}", justify="right")
    for name in (*METRIC_NAMES, "status", "event_count"):
        table.add_row(name, *[_fmt(r[name]) for _, _, r in records])
    console = Console()
    console.print(table)
    console.print(caption)
    for note in dict.fromkeys(r["motor"]["note"] for _, _, r in records if r["motor"]["note"]):
        console.print(note)
    if changed:
        console.print("changed from preset: " + ", ".join(f"{k}={v:g}" for k, v in changed.items()))
    non_default = {k: v for k, v in kw.items() if k != "t_end_s"}
    if non_default:
        console.print("options: " + ", ".join(f"{k}={v}" for k, v in non_default.items()))
    if args.trajectory:
        console.print(f"trajectory written to {args.trajectory}")
    if limits is not None:
        d = limits["dispersed"]
        console.print(f"limits: |V_M| <= {_fmt(limits['v_limit_V'])} V, |I_M| <= {_fmt(limits['i_limit_A'])} A; "
                      f"{d['samples']} samples within +-{d['level_pct']:g} %: peak |V_M| {_fmt(d['max_peak_voltage_V'])} V, "
                      f"peak |I_M| {_fmt(d['max_peak_current_A'])} A, "
                      f"{'within the limits' if limits['within'] else 'LIMITS EXCEEDED'} ({d['engine']} engine)")
    return 0


#: the reference model's tolerance in the limits check: on ssf's nominal run its peak current
#: agrees with rtol 1e-10's to 4e-8 relative, at a tenth of the cost (2.4 s against 26 s)
LIMITS_REFERENCE_RTOL = 1e-8


def _reference_peaks(job: tuple[dict[str, float], dict[str, Any], str]) -> tuple[float, float, str]:
    """(peak |V_M|, peak |I_M|, status) of one reference run; a process-pool task."""
    from gimbal_mc.engine.params import Parameters, make_options
    from gimbal_mc.engine.reference import reference_run

    values, options, _ = job
    res = reference_run(Parameters(**values), make_options(**options), rtol=LIMITS_REFERENCE_RTOL,
                        atol=LIMITS_REFERENCE_RTOL * 1e-2)
    return float(res.metrics["peak_voltage_V"]), float(res.metrics["peak_current_A"]), str(res.status)


def _limits_check(args: SimpleNamespace, records, opts, kw: dict[str, Any]) -> dict[str, Any]:
    """Peak |V_M| and |I_M| of the run(s) and of ``--dispersed`` samples within +-``--level``
    % on the friction parameters, against the bus and current limits (issue 11)."""
    import math

    import numpy as np

    from gimbal_mc import engine

    p = records[-1][1]
    samples = bench_samples(args.dispersed, args.seed, args.preset, level=args.level / 100.0)
    if args.reference:
        from concurrent.futures import ProcessPoolExecutor

        opt_dict = dataclasses.asdict(opts)
        jobs = [({**p.as_dict(), **row}, opt_dict, "") for row in samples.to_dict("records")]
        with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            peaks = list(pool.map(_reference_peaks, jobs, chunksize=8))
        v_pk = np.array([a for a, _, _ in peaks])
        i_pk = np.array([b for _, b, _ in peaks])
        statuses = [c for _, _, c in peaks]
    else:
        out = engine.simulate(samples, preset=p, **kw)
        v_pk, i_pk, statuses = out.peak_voltage_V.to_numpy(), out.peak_current_A.to_numpy(), list(out.status.astype(str))
    nominal_v = max(r["peak_voltage_V"] for _, _, r in records)
    nominal_i = max(r["peak_current_A"] for _, _, r in records)
    # the fast engine holds the limits to round-off (it clamps V_M exactly and keeps I_M on its
    # exact solution at the current limit); the reference clamps exactly but its I_M is
    # integrated, to rtol 1e-10 on the nominal run and LIMITS_REFERENCE_RTOL on the samples,
    # so it may pass the current limit by that much: measured 8.0e-8 relative on 1,000 samples
    tol = 100.0 * LIMITS_REFERENCE_RTOL if args.reference else 1e-9
    v_max, i_max = max(nominal_v, float(np.nanmax(v_pk))), max(nominal_i, float(np.nanmax(i_pk)))
    within = bool(v_max <= opts.v_limit_V * (1 + tol) and i_max <= opts.i_limit_A * (1 + tol))
    return {"v_limit_V": opts.v_limit_V if math.isfinite(opts.v_limit_V) else None,
            "i_limit_A": opts.i_limit_A if math.isfinite(opts.i_limit_A) else None,
            "nominal": {"peak_voltage_V": nominal_v, "peak_current_A": nominal_i},
            "dispersed": {"engine": "reference" if args.reference else "fast", "samples": int(args.dispersed),
                          "level_pct": float(args.level), "seed": int(args.seed),
                          "max_peak_voltage_V": float(np.nanmax(v_pk)), "max_peak_current_A": float(np.nanmax(i_pk)),
                          "statuses": {s: statuses.count(s) for s in sorted(set(statuses))}},
            "tolerance_rel": tol,
            "max_excess_rel": {"voltage": v_max / opts.v_limit_V - 1.0 if math.isfinite(opts.v_limit_V) else None,
                               "current": i_max / opts.i_limit_A - 1.0 if math.isfinite(opts.i_limit_A) else None},
            "within": within}


def _preset_value(preset: str, name: str) -> float:
    from gimbal_mc.engine.params import load_preset

    return getattr(load_preset(preset), name)


def _write_trajectory(args: SimpleNamespace, p, opts, kw: dict[str, Any]) -> None:
    from gimbal_mc import engine

    dt_out = args.dt_out
    if dt_out is None:
        steps = max(1, round(0.1 / opts.dt_s))
        dt_out = steps * opts.dt_s
    sensitivity = None if args.sensitivity == "none" else args.sensitivity
    if args.reference:
        sensitivity = None
    t_end = kw.get("t_end_s", 150.0)
    rest = {k: v for k, v in kw.items() if k != "t_end_s"}
    df = engine.trajectory(p, preset=p, t_end_s=t_end, dt_out_s=dt_out, sensitivity=sensitivity,
                           reference=args.reference, **rest)
    df.to_parquet(args.trajectory, index=False)


# --------------------------------------------------------------------------- bench

def bench_samples(n: int, seed: int, preset: str = "paper", level: float = 0.25):
    """``n`` samples uniform within +-``level`` (a fraction) of nominal on the five friction parameters."""
    import numpy as np
    import pandas as pd
    from gimbal_mc.engine.params import FRICTION_NAMES, load_preset

    base = load_preset(preset)
    rng = np.random.default_rng(seed)
    cols = {name: getattr(base, name) * rng.uniform(1.0 - level, 1.0 + level, size=n) for name in FRICTION_NAMES}
    return pd.DataFrame(cols)


def _host_cpu_seconds() -> tuple[float, float] | None:
    """(busy, stolen) CPU seconds of the whole machine since boot, all cores, from
    /proc/stat (Linux); None elsewhere. Busy is user, nice, system, irq and softirq time
    (guests count in user); stolen is time the hypervisor gave to other guests."""
    try:
        with open("/proc/stat") as fh:
            fields = fh.readline().split()
        ticks = [int(x) for x in fields[1:9]]
    except (OSError, ValueError, IndexError):
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = ticks
    hz = os.sysconf("SC_CLK_TCK")
    return (user + nice + system + irq + softirq) / hz, steal / hz


def _contention(host0, host1, own_cpu_s: float, wall_s: float) -> dict[str, float] | None:
    """The cores other processes kept busy, and the cores the hypervisor took away, on
    average over a timed interval (its host times before and after, this process's CPU
    seconds in it): what a shared machine's load did to the figures timed in it."""
    if host0 is None or host1 is None or wall_s <= 0.0:
        return None
    busy = host1[0] - host0[0]
    return {"other_processes_cores": max(busy - own_cpu_s, 0.0) / wall_s,
            "stolen_cores": (host1[1] - host0[1]) / wall_s}


def _reference_overshoot(job: tuple[dict[str, float], dict[str, Any], str]) -> tuple[float, float]:
    """(overshoot_pct, CPU seconds) of one baseline run; a process-pool task."""
    from gimbal_mc.engine.params import load_preset, make_options
    from gimbal_mc.engine.reference import reference_run

    values, options, preset = job
    c0 = time.process_time()
    res = reference_run(load_preset(preset).replace(**values), make_options(**options),
                        method="LSODA", rtol=1e-6, atol=1e-9)
    return float(res.metrics["overshoot_pct"]), time.process_time() - c0


def run_bench(samples: int, baseline_samples: int, threads: int | None, seed: int = 0,
              preset: str = "paper", t_end_s: float = 150.0) -> dict[str, Any]:
    """Throughput of the fast engine against the LSODA reference, both at ``threads``
    (the engine's Numba threads; the baseline in as many worker processes), as paired runs
    per second of wall time and as CPU time per paired run (thread-count neutral)."""
    from concurrent.futures import ProcessPoolExecutor

    import numba
    import numpy as np

    from gimbal_mc import engine
    from gimbal_mc.engine._jit import set_threads
    from gimbal_mc.engine.params import load_preset

    if samples < 1:  # the CLI's IntRange checks these too; run_bench is also called directly
        raise InputError("samples", f"got {samples}", ">= 1")
    if baseline_samples < 0:
        raise InputError("baseline-samples", f"got {baseline_samples}", ">= 0")
    max_threads = numba.config.NUMBA_NUM_THREADS
    if threads is not None and not 1 <= threads <= max_threads:
        raise InputError("threads", f"got {threads}", f"1..{max_threads}")
    set_threads(threads)
    n_threads = numba.get_num_threads()
    base = load_preset(preset)
    model = preset_model_options(preset)
    gains = (0.0, base.K_s)
    df = bench_samples(max(samples, baseline_samples), seed, preset)
    fast_df = df.iloc[:samples]

    # warm-up: loads (or compiles) the kernels
    for g in gains:
        engine.simulate(fast_df.iloc[:2], preset=preset, gain=g, t_end_s=t_end_s, **model)

    fast = {}
    per_gain = {}
    host0 = _host_cpu_seconds()
    c0 = time.process_time()
    for g in gains:
        t0 = time.perf_counter()
        fast[g] = engine.simulate(fast_df, preset=preset, gain=g, t_end_s=t_end_s, **model)
        per_gain[g] = time.perf_counter() - t0
    fast_cpu = time.process_time() - c0
    host1 = _host_cpu_seconds()
    fast_s = sum(per_gain.values())
    events = np.concatenate([fast[g]["event_count"].to_numpy() for g in gains])
    statuses = {}
    for g in gains:
        for s, c in fast[g]["status"].value_counts().items():
            if c:
                statuses[str(s)] = statuses.get(str(s), 0) + int(c)

    out: dict[str, Any] = {
        "samples": samples,
        "gains": list(gains),
        "t_end_s": t_end_s,
        "seed": seed,
        "threads": n_threads,
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version()},
        "numba_version": numba.__version__,
        "fast_seconds": fast_s,
        "fast_paired_runs_per_s": samples / fast_s,
        "fast_cpu_seconds": fast_cpu,
        "fast_cpu_ms_per_paired_run": 1e3 * fast_cpu / samples,
        "fast_seconds_by_gain": {f"{g:g}": per_gain[g] for g in gains},
        "fast_events_per_run_mean": float(events.mean()),
        "fast_events_per_run_max": int(events.max()),
        "fast_status_counts": statuses,
        # None where /proc/stat is not there (not Linux)
        "fast_contention": _contention(host0, host1, fast_cpu, fast_s),
    }
    if baseline_samples == 0:
        return out

    sub = df.iloc[:baseline_samples]
    options = {"t_end_s": t_end_s, **model}
    jobs = [({k: float(v) for k, v in row.items()} | {"K_s": g}, options, preset)
            for g in gains for _, row in sub.iterrows()]
    t0 = time.perf_counter()
    # as many single-threaded processes as the engine had threads: the same cores for both
    with ProcessPoolExecutor(max_workers=n_threads) as pool:
        results = list(pool.map(_reference_overshoot, jobs))
    base_s = time.perf_counter() - t0
    base_cpu = sum(c for _, c in results)
    ref_overshoot = {g: [r[0] for r in results[i * baseline_samples:(i + 1) * baseline_samples]]
                     for i, g in enumerate(gains)}
    if baseline_samples <= samples:
        fast_sub = {g: fast[g]["overshoot_pct"].to_numpy()[:baseline_samples] for g in gains}
    else:
        fast_sub = {g: engine.simulate(sub, preset=preset, gain=g, t_end_s=t_end_s, **model)["overshoot_pct"].to_numpy()
                    for g in gains}
    diffs = np.concatenate([np.abs(fast_sub[g] - np.asarray(ref_overshoot[g])) for g in gains])
    out.update({
        "baseline": "engine.reference.reference_run(method='LSODA', rtol=1e-6, atol=1e-9)",
        "baseline_samples": baseline_samples,
        "baseline_processes": n_threads,
        "baseline_seconds": base_s,
        "baseline_paired_runs_per_s": baseline_samples / base_s,
        "baseline_cpu_seconds": base_cpu,
        "baseline_cpu_ms_per_paired_run": 1e3 * base_cpu / baseline_samples,
        "speedup": (samples / fast_s) / (baseline_samples / base_s),
        "cpu_speedup": (base_cpu / baseline_samples) / (fast_cpu / samples),
        "max_abs_overshoot_diff_pct": float(np.nanmax(diffs)) if np.isfinite(diffs).any() else math.nan,
    })
    return out


def cmd_bench(args: SimpleNamespace) -> int:
    res = run_bench(args.samples, args.baseline_samples, args.threads, seed=args.seed, preset=args.preset)
    if args.json:
        print(json.dumps(_jsonable(res), indent=2, allow_nan=False))
        return 0
    m = res["machine"]
    rows = [
        ("machine", f"{m['platform']}, {m['cpu_count']} CPUs"),
        ("python / numba", f"{m['python']} / {res['numba_version']}"),
        ("threads", str(res["threads"])),
        ("samples (fast)", f"{res['samples']} x gains {res['gains']}"),
        ("fast engine throughput", f"{res['fast_paired_runs_per_s']:.1f} paired runs/s ({res['fast_seconds']:.2f} s)"),
        ("fast engine CPU", f"{res['fast_cpu_ms_per_paired_run']:.3f} ms per paired run"),
        ("fast time by gain", ", ".join(f"K_s={k}: {v:.2f} s" for k, v in res["fast_seconds_by_gain"].items())),
        ("events per run (mean / max)", f"{res['fast_events_per_run_mean']:.1f} / {res['fast_events_per_run_max']}"),
        ("fast statuses", ", ".join(f"{k}: {v}" for k, v in res["fast_status_counts"].items())),
    ]
    if res["fast_contention"] is not None:
        c = res["fast_contention"]
        rows.append(("machine load while timed", f"other processes kept {c['other_processes_cores']:.2f} cores busy, "
                                                 f"the hypervisor took {c['stolen_cores']:.2f} (the fast figures "
                                                 "move with both)"))
    if "baseline_samples" in res:
        rows += [
            ("baseline model", res["baseline"]),
            ("samples (baseline)", f"{res['baseline_samples']} (first of the same set)"),
            ("baseline throughput", f"{res['baseline_paired_runs_per_s']:.3f} paired runs/s ({res['baseline_seconds']:.2f} s, "
                                    f"{res['baseline_processes']} processes)"),
            ("baseline CPU", f"{res['baseline_cpu_ms_per_paired_run']:.1f} ms per paired run"),
            ("speedup (fast / baseline)", f"{res['speedup']:.0f}x wall at {res['threads']} threads each, "
                                          f"{res['cpu_speedup']:.0f}x in CPU time"),
            ("max |overshoot diff| fast vs baseline", f"{res['max_abs_overshoot_diff_pct']:.3g} %-points"),
        ]
    width = max(len(k) for k, _ in rows)
    print("gimbal-mc bench (paired run = one sample simulated at K_s=0 and at the preset's K_s)")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    return 0


# --------------------------------------------------------------------------- campaigns

def cmd_run(args: SimpleNamespace) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from gimbal_mc.jobs.run import CampaignError, run_campaign

    spec = _load_spec(args.spec)
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]:.0f} samples/s"), TimeRemainingColumn())
    with Progress(*columns, disable=args.quiet, transient=False) as bar:
        task = bar.add_task(spec.name, total=spec.design_size(), rate=0.0)

        def progress(done: int, total: int, seconds: float) -> None:
            bar.update(task, completed=done, rate=done / seconds if seconds > 0 else 0.0)

        def phase(name: str) -> None:  # the seconds after the last sample: merge, statistics, report
            bar.update(task, description=f"{spec.name}: {name}")

        try:
            result = run_campaign(spec, Path(args.out), chunk=args.chunk, resume=args.resume, progress=progress,
                                  phase=phase)
        except CampaignError as exc:
            raise InputError(exc.field, str(exc).split(": ", 1)[1]) from None
        except KeyboardInterrupt:
            bar.stop()
            saved, planned = _chunks_saved(spec, Path(args.out), args.chunk)
            print(f"interrupted: {saved} of {planned} chunks saved; rerun with --resume", file=sys.stderr)
            return EXIT_INTERRUPTED
    if args.quiet:
        return 0
    print(f"{result.n_samples} samples x {len(spec.gains)} gains -> {result.out / 'runs.parquet'} "
          f"({result.chunks_run} chunks run in {result.seconds:.1f} s)")
    return cmd_summarize(SimpleNamespace(dir=args.out, json=False))


def _chunks_saved(spec, out: Path, chunk: int) -> tuple[int, int]:
    """(chunks on disk, chunks planned) of a campaign in ``out``: what --resume keeps."""
    from gimbal_mc.jobs import store
    from gimbal_mc.jobs.run import plan_segments

    plan = set(plan_segments(spec, chunk))
    return len(store.completed_segments(out) & plan), len(plan)


def cmd_check(args: SimpleNamespace) -> int:
    """Validate a spec without running it: exit 0 and one line, or exit 2 naming the field."""
    spec = _load_spec(args.spec)
    doc = {"spec": args.spec, "valid": True, "name": spec.name, "samples": spec.design_size(),
           "gains": list(spec.gains), "preset": spec.preset}
    if args.json:
        print(json.dumps(_jsonable(doc), indent=2, allow_nan=False))
    else:
        gains = ", ".join(f"{g:g}" for g in spec.gains)
        print(f"{args.spec}: valid: {spec.name!r}, {doc['samples']} samples x gains [{gains}], preset {spec.preset}")
    return 0


def cmd_examples(args: SimpleNamespace) -> int:
    """List the shipped example specs, or write them into a folder."""
    from gimbal_mc.jobs.examples import copy_examples, shipped_examples

    if args.copy is None:
        for example in shipped_examples():
            title = next((ln.lstrip("# ").strip() for ln in example.text.splitlines() if ln.startswith("#")), "")
            print(f"{example.file:<26} {title}")
        print("(gimbal-mc examples --copy DIR writes them out)")
        return 0
    try:
        written = copy_examples(args.copy, overwrite=args.force)
    except FileExistsError as exc:
        raise InputError("--copy", str(exc)) from None
    for path in written:
        print(path)
    return 0


def cmd_summarize(args: SimpleNamespace) -> int:
    from gimbal_mc.service.cli_summary import print_summary, summary_document

    out = Path(args.dir)
    path = out / "summary_marginal.parquet"
    if not path.exists():
        raise InputError("dir", f"{path} not found (is the campaign complete?)")
    if args.json:
        print(json.dumps(summary_document(out), indent=2, allow_nan=False))
        return 0
    print_summary(out)
    return 0


def cmd_report(args: SimpleNamespace) -> int:
    from gimbal_mc.jobs.report import build_report

    out = Path(args.dir)
    for name in ("runs.parquet", "summary.parquet", "sensitivity.parquet", "spec.json"):
        if not (out / name).exists():
            raise InputError("dir", f"{out / name} not found (is the campaign complete?)")
    print(build_report(out))
    return 0


# --------------------------------------------------------------------------- parser

def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gimbal-mc")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


_PRESET_HELP = "parameter preset: a shipped name or a preset .toml file (default: paper)"

COMMANDS = [
    command("simulate", cmd_simulate, "one step-response simulation, metrics as a table or JSON", [
        option("--preset", default="paper", metavar="NAME|FILE", help=_PRESET_HELP),
        option("--set", multiple=True, metavar="NAME=VALUE",
             help="override a parameter (K_V, T_C, ..., K_s, n_D) or a SimOptions field "
                  "(e.g. v_limit_V=100, derivative=error); repeatable"),
        option("--gain", type=FINITE, default=None, metavar="K", help="sensitivity-feedback gain K_s"),
        # the engine checks the horizon and the steps (its message names t_end_s, dt_s)
        option("--t-end", type=float, default=150.0, metavar="S", help="horizon in s (default 150)"),
        option("--dt", type=float, default=None, metavar="S",
             help="integration step dt_s (default: SimOptions.dt_s, 0.05)"),
        option("--dt-out", type=float, default=None, metavar="S",
             help="trajectory output grid (default: the multiple of --dt nearest 0.1 s)"),
        option("--sensitivity", type=Choice(("plant", "closed_loop", "none")), default="plant",
             help="sensitivity columns in the trajectory (default: plant)"),
        flag("--reference", "use the scipy reference model instead"),
        flag("--compare", "gain 0 (W/O) next to the preset's K_s (W)"),
        option("--trajectory", type=click.Path(dir_okay=False), metavar="FILE.parquet",
             help="also write the trajectory to Parquet"),
        option("--dispersed", type=IntRange(min=1), default=None, metavar="N",
               help="also run N samples within +-LEVEL % of the friction parameters and check peak |V_M| and "
                    "|I_M| against the bus and current limits (with --reference: on the reference model)"),
        option("--level", type=FloatRange(min=0.0, max=99.0), default=25.0, metavar="PCT",
               help="dispersion of --dispersed, % (default 25)"),
        option("--seed", type=IntRange(min=0), default=0, help="seed of --dispersed (default 0)"),
        flag("--json", "print JSON (NaN and infinity as null)"),
    ]),
    command("bench", cmd_bench, "fast-engine throughput against the LSODA reference baseline", [
        option("--samples", type=IntRange(min=1), default=2000, metavar="N", help="fast-engine samples (default 2000)"),
        option("--baseline-samples", type=IntRange(min=0), default=10, metavar="M",
             help="reference (LSODA) samples, the first M of the same set (default 10)"),
        # the upper bound is Numba's thread count, known only once numba is imported: run_bench checks it
        option("--threads", type=IntRange(min=1), default=None, metavar="T", help="Numba threads (default: all)"),
        option("--seed", type=IntRange(min=0), default=0, help="numpy Generator seed (default 0)"),
        option("--preset", default="paper", metavar="NAME|FILE", help="parameter preset (default: paper)"),
        flag("--json", "print JSON"),
    ]),
    command("run", cmd_run, "run a campaign spec (TOML, YAML or JSON) into a results directory", [
        click.Argument(["spec"]),
        option("--out", required=True, type=click.Path(file_okay=False), metavar="DIR", help="results directory"),
        option("--chunk", type=IntRange(min=1), default=2000, metavar="N", help="samples per chunk (default 2000)"),
        flag("--resume", "finish an interrupted run of the same spec"),
        flag("--quiet", "no progress bar and no summary"),
    ]),
    command("check", cmd_check, "validate a campaign spec without running it", [
        click.Argument(["spec"]),
        flag("--json", "print JSON"),
    ]),
    command("examples", cmd_examples, "list the shipped example campaign specs, or copy them into a folder", [
        option("--copy", type=click.Path(file_okay=False), metavar="DIR", default=None,
             help="write the example specs into DIR"),
        flag("--force", "overwrite files of the same name in DIR"),
    ]),
    command("summarize", cmd_summarize, "print a completed campaign's headline table", [
        click.Argument(["dir"]),
        flag("--json", "print JSON"),
    ]),
    command("report", cmd_report, "rebuild a completed campaign's report.html and print its path", [
        click.Argument(["dir"]),
    ]),
]


@click.group(PROG, help="Beta gimbal step response with sensitivity feedback.",
             context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(_version(), "--version", prog_name=PROG, message="%(prog)s %(version)s")
def cli() -> None:
    """The root group: each command below runs on its own."""


# the command modules import cli_common, never this module: no import circle
for _cmd in (*COMMANDS, *cli_paper.COMMANDS, *cli_validity.COMMANDS, *cli_jobs.COMMANDS):
    cli.add_command(_cmd)


def parse_command(argv: Sequence[str]) -> SimpleNamespace:
    """The values the command in ``argv`` would run with, as the body sees them (``args.port``,
    ``args.data_dir``, ...), and ``args.command`` (``"serve"``, ``"gain sweep"``); nothing runs.
    Raises click.UsageError for an argv gimbal-mc refuses."""
    result = cli.main(args=list(argv), prog_name=PROG, standalone_mode=False, obj=PARSE_ONLY)
    if not isinstance(result, SimpleNamespace):  # --help or --version: exited before any command
        raise click.UsageError(f"{list(argv)!r} names no command")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        rc = cli.main(args=args, prog_name=PROG, standalone_mode=False)
    except click.ClickException as exc:
        if type(exc).__name__ == "NoArgsIsHelpError":  # a bare group (click >= 8.2): its help, exit 2
            print(exc.format_message(), file=sys.stderr)
        else:
            print(error_line(exc), file=sys.stderr)
        return exc.exit_code
    except click.Abort:  # Ctrl-C while click itself was parsing (a command's own is run_body's)
        print(f"interrupted: {PROG} stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    # run as ``python -m gimbal_mc.service.cli``: use the importable module's main, so that
    # there is one root group (the command modules add theirs to that module's)
    from gimbal_mc.service.cli import main as _main

    raise SystemExit(_main())
