"""Python API of the fast engine: batches of samples in, metrics or trajectories out."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from gimbal_mc.engine._layout import N_METRICS
from gimbal_mc.engine.integrate import REC_BASE, run_batch
from gimbal_mc.engine.kernel_inputs import filter_codes, output_grid, pack_options
from gimbal_mc.engine.metrics import METRIC_NAMES, STATUS_NAMES
from gimbal_mc.engine.params import (DEFAULT_PRESET, preset_options, PARAMETER_NAMES, SENSITIVITY_PARAMS, STATE_NAMES, ParameterError, Parameters,
                           SimOptions, load_preset, make_options, parameter_table)


def _base_parameters(preset: str | Parameters) -> Parameters:
    if isinstance(preset, Parameters):
        return preset
    return load_preset(preset)


def run_table(table: np.ndarray, opts: SimOptions, *, record: Sequence[int] = (), dt_out_s: float | None = None,
              always_filters: bool = False) -> dict[str, np.ndarray]:
    """Run a validated (n, N_PARAMS) table. Returns metrics, status, events and records.

    ``records`` has shape (len(record), n_out, 6 + 4*n_filters): REC_BASE columns then
    the plant-form filter states, on a grid of ``dt_out_s`` (any step: :func:`output_grid`).
    """
    n = table.shape[0]
    codes, fb_rel = filter_codes(opts)
    out_every, n_out = output_grid(opts, dt_out_s)
    n_steps = opts.n_steps
    rec_slot = np.full(n, -1, dtype=np.int64)
    for slot, i in enumerate(record):
        if not 0 <= i < n:
            raise ParameterError("record", f"sample {i} out of range", f"0..{n - 1}")
        rec_slot[i] = slot
    records = np.full((len(record), n_out, len(REC_BASE) + 4 * len(codes)), np.nan)
    metrics = np.empty((n, N_METRICS))
    status = np.empty(n, dtype=np.int8)
    events = np.empty(n, dtype=np.int64)
    run_batch(np.ascontiguousarray(table), pack_options(opts), opts.derivative == "error", fb_rel, codes,
              always_filters, n_steps, opts.dt_s, opts.t_end_s, opts.max_events, rec_slot, records, out_every,
              float(dt_out_s or opts.dt_s), metrics, status, events)
    return {"metrics": metrics, "status": status, "events": events, "records": records, "filters": codes}


def simulate(samples: Any = None, *, preset: str | Parameters = DEFAULT_PRESET, gain: float | None = None,
             t_end_s: float = 150.0, **options: Any) -> pd.DataFrame:
    """Step-response metrics of every sample, one row per sample in input order.

    ``samples``: DataFrame or mapping of arrays whose columns are parameter symbols
    (a missing symbol takes the preset's value); None runs the preset once.
    ``gain`` overrides K_s for every sample (0 is the paper's W/O case).
    Options: see engine.params.SimOptions. Columns: METRIC_NAMES, ``status``,
    ``event_count``; a failed sample has NaN metrics and a non-ok status.
    """
    base = _base_parameters(preset)
    opts = make_options(t_end_s=t_end_s, **_with_preset_options(preset, options))
    table = parameter_table({} if samples is None else samples, base)
    if gain is not None:
        table[:, PARAMETER_NAMES.index("K_s")] = _gain(gain)
    return _metrics_frame(run_table(table, opts), samples)


def simulate_with_trajectories(samples: Any = None, *, record: Sequence[int], dt_out_s: float = 1.0,
                               preset: str | Parameters = DEFAULT_PRESET, gain: float | None = None, t_end_s: float = 150.0,
                               **options: Any) -> tuple[pd.DataFrame, pd.DataFrame]:
    """:func:`simulate` plus decimated trajectories of the samples at positions ``record``.

    Returns (metrics, trajectories); trajectories is long format: ``sample`` (position
    in ``samples``) then the trajectory columns of :func:`trajectory` (states only), on a
    grid of ``dt_out_s`` (any step; between the integrator's steps the state is interpolated). Memory is O(len(record) x steps/decimation).
    """
    base = _base_parameters(preset)
    opts = make_options(t_end_s=t_end_s, **_with_preset_options(preset, options))
    table = parameter_table({} if samples is None else samples, base)
    if gain is not None:
        table[:, PARAMETER_NAMES.index("K_s")] = _gain(gain)
    record = [int(i) for i in record]
    res = run_table(table, opts, record=record, dt_out_s=dt_out_s)
    metrics = _metrics_frame(res, samples)
    frames = []
    for slot, i in enumerate(record):
        part = pd.DataFrame(res["records"][slot][:, :len(REC_BASE)], columns=list(REC_BASE))
        part.insert(0, "sample", i)
        frames.append(part)
    traj = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=["sample", *REC_BASE])
    return metrics, traj


def _metrics_frame(res: dict[str, np.ndarray], samples: Any) -> pd.DataFrame:
    df = pd.DataFrame(res["metrics"], columns=list(METRIC_NAMES))
    df["stick_count"] = df["stick_count"].astype("Int64")
    df["status"] = pd.Categorical.from_codes(res["status"].astype(np.int64), categories=list(STATUS_NAMES))
    df["event_count"] = res["events"]
    if hasattr(samples, "index"):
        df.index = samples.index
    return df


def warmup() -> None:
    """Compile (or load from the cache) every kernel a batch can need, so that worker
    processes forked or spawned afterwards do not each pay for compilation."""
    simulate({"K_s": [0.0, 50.0]}, t_end_s=0.2)
    simulate({"K_s": [50.0]}, t_end_s=0.2, v_limit_V=100.0)
    trajectory(t_end_s=0.2, sensitivity="plant")


def _with_preset_options(preset: str | Parameters, options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` over a named preset's own ``[options]`` (its derivative, limits, filter,
    band); a Parameters object takes SimOptions' defaults (the default preset's)."""
    if isinstance(preset, Parameters):
        return dict(options)
    return {**preset_options(preset), **options}


def _gain(gain: Any) -> float:
    try:
        g = float(gain)
    except (TypeError, ValueError):
        raise ParameterError("gain", f"not a number: {gain!r}", "finite") from None
    if not np.isfinite(g):
        raise ParameterError("gain", f"must be finite, got {g}", "finite")
    return g


def resolve_parameters(params: Parameters | Mapping[str, float] | None, preset: str | Parameters,
                       gain: float | None) -> Parameters:
    base = _base_parameters(preset)
    p = base if params is None else (params if isinstance(params, Parameters) else Parameters.from_mapping(params, base))
    return p if gain is None else p.replace(K_s=_gain(gain))


def trajectory(params: Parameters | Mapping[str, float] | None = None, *, preset: str | Parameters = DEFAULT_PRESET,
               gain: float | None = None, t_end_s: float = 150.0, dt_out_s: float = 0.1,
               sensitivity: str | None = "plant", sensitivity_params: Sequence[str] = SENSITIVITY_PARAMS,
               order: int = 1, reference: bool = False, **options: Any) -> pd.DataFrame:
    """One trajectory on a grid of ``dt_out_s``.

    Columns ``t_s, I_M_A, beta_rad, beta_dot_rad_s, T_D_inlbf, V_M_V`` and, per requested
    sensitivity, ``d{state}_d{param}`` (first order) and ``d2{state}_d{p}_d{q}`` (second
    order, closed_loop only). ``sensitivity``: "plant" (the controller's eq. 3 filter),
    "closed_loop" (exact derivatives of the response) or None. ``reference=True`` runs
    the scipy truth model instead (states only).
    """
    p = resolve_parameters(params, preset, gain)
    for name in sensitivity_params:
        if name not in SENSITIVITY_PARAMS:
            raise ParameterError("sensitivity_params", f"got {name!r}", ", ".join(SENSITIVITY_PARAMS))
    if sensitivity not in (None, "plant", "closed_loop"):
        raise ParameterError("sensitivity", f"got {sensitivity!r}", "plant, closed_loop or None")
    if order not in (1, 2):
        raise ParameterError("order", f"got {order!r}", "1 or 2")
    options = _with_preset_options(preset, options)
    opts = make_options(t_end_s=t_end_s, **options)
    if reference:
        from gimbal_mc.engine.reference import reference_run

        res = reference_run(p, opts, t_out=_grid(opts, dt_out_s))
        return pd.DataFrame({"t_s": res.t_s, **{c: res.states[c] for c in REC_BASE[1:]}})
    if sensitivity == "closed_loop":
        from gimbal_mc.engine.closed_loop import closed_loop_trajectory

        return closed_loop_trajectory(p, opts, dt_out_s=dt_out_s, params=tuple(sensitivity_params), order=order)
    if sensitivity == "plant":
        opts = make_options(t_end_s=t_end_s, **{**options, "plant_sensitivities": tuple(sensitivity_params)})
    table = parameter_table({}, p)
    res = run_table(table, opts, record=(0,), dt_out_s=dt_out_s, always_filters=sensitivity == "plant")
    rec = res["records"][0]
    cols = list(REC_BASE)
    for code in res["filters"]:
        cols += [f"d{st}_d{SENSITIVITY_PARAMS[code]}" for st in STATE_NAMES]
    df = pd.DataFrame(rec, columns=cols)
    if sensitivity == "plant":
        keep = list(REC_BASE) + [f"d{st}_d{a}" for a in sensitivity_params for st in STATE_NAMES]
        df = df[keep]
    else:
        df = df[list(REC_BASE)]
    return df


def _grid(opts: SimOptions, dt_out_s: float) -> np.ndarray:
    return np.arange(output_grid(opts, dt_out_s)[1]) * dt_out_s
