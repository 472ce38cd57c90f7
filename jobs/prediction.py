"""Predicted metrics beside the simulated ones, and how far off they are.

With ``prediction = {orders = [1, 2]}`` in a campaign spec, every chunk also predicts
the step metrics of its samples from the nominal run's closed-loop sensitivities
(engine.predict), first and/or second order, into columns ``<metric>_pred<order>``
(e.g. ``overshoot_pct_pred1``) of runs.parquet; summary.parquet then gets rows with
``table == "prediction_error"``: per gain (and level), metric and order, the error
predicted minus simulated, split by whether stick-slip is in play.

The nominal is the preset with the spec's fixed values; a sample's deltas are its
drawn K_V, T_C, T_DL minus that nominal. Only those three have sensitivities, so a
spec that disperses anything else is refused. The basis (one jet run per gain) is a
pure function of the spec and the gain: every chunk, whatever its size, predicts from
the same numbers, so runs stay bitwise identical across chunkings.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, field_validator

from gimbal_mc.engine.params import SENSITIVITY_PARAMS
from gimbal_mc.engine.predict import PREDICTED_METRICS, PredictionBasis, predict, prediction_basis

#: Stick-slip classes of a sample: ``none`` (neither the nominal nor the sample sticks);
#: ``in_play`` (one of them sticks), split into ``in_play_same`` (the sample sticks as
#: often as the nominal, with as many switches: the same event sequence, which the
#: jets' jump conditions follow) and ``in_play_changed`` (a stick or a switch appears or
#: disappears: the response is not differentiable in alpha there); ``all``.
STICK_CLASSES = ("none", "in_play", "in_play_same", "in_play_changed", "all")
ERROR_COLUMNS = ["gain", "metric", "order", "stick_slip", "n", "n_nan", "bias", "rms_error", "mean_abs_error",
                 "p95_abs_error", "max_abs_error", "rms_simulated_spread"]


class PredictionOption(BaseModel):
    """``prediction`` in a campaign spec: which Taylor orders to predict."""

    model_config = ConfigDict(extra="forbid")

    orders: list[Literal[1, 2]] = Field(default_factory=lambda: [1, 2], min_length=1)

    @field_validator("orders")
    @classmethod
    def _distinct(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError(f"orders {v} must be distinct (allowed: 1, 2)")
        return sorted(v)


def column(metric: str, order: int) -> str:
    return f"{metric}_pred{order}"


def prediction_columns(orders: list[int]) -> list[str]:
    return [column(m, o) for o in orders for m in PREDICTED_METRICS]


def varying_params(spec: Any) -> list[str]:
    """Parameters the campaign varies (dispersed or in a design), fixed ones excluded."""
    fixed = spec.fixed_params()
    return [p for p in spec.parameter_columns() if p not in fixed]


def check_spec(spec: Any, err: Callable[..., None]) -> None:
    """Cross-check for CampaignSpec: the prediction needs every varied parameter to have
    a sensitivity. ``err(loc, kind, template, input, **ctx)`` as in jobs.spec."""
    if spec.prediction is None:
        return
    others = [p for p in varying_params(spec) if p not in SENSITIVITY_PARAMS]
    if others:
        err(("prediction",), "prediction_params", "prediction: the sensitivity model covers {allowed} only; this "
            "campaign also varies {names} (fix them, or remove prediction)", None,
            allowed=", ".join(SENSITIVITY_PARAMS), names=", ".join(others))


@functools.lru_cache(maxsize=16)
def _basis(spec_key: str, fixed_key: tuple, gain: float, order: int) -> PredictionBasis:
    import json

    kw = json.loads(spec_key)
    return prediction_basis(dict(fixed_key) or None, gain=gain, order=order, **kw)


def basis_for(spec: Any, gain: float) -> PredictionBasis:
    """The nominal run with sensitivities (order max(orders)) of ``spec`` at ``gain``."""
    import json

    kw = spec.simulate_kwargs()
    names = tuple(p for p in SENSITIVITY_PARAMS if p in varying_params(spec)) or SENSITIVITY_PARAMS
    kw["sensitivity_params"] = list(names)
    # scan every integrator step: no band excursion, however brief, is missed (engine.predict.GRID_STEPS)
    kw["dt_out_s"] = spec.sim_options().dt_s
    key = json.dumps(kw, sort_keys=True)
    return _basis(key, tuple(sorted(spec.fixed_params().items())), float(gain), max(spec.prediction.orders))


def predicted_metrics(spec: Any, drawn: pd.DataFrame, gain: float) -> pd.DataFrame:
    """The ``<metric>_pred<order>`` columns for the rows of ``drawn`` (jobs.sampling.draw)."""
    basis = basis_for(spec, gain)
    nominal = dict(zip(basis.params, basis.nominal_values()))
    deltas = {p: drawn[p].to_numpy(dtype=np.float64) - nominal[p] for p in basis.params if p in drawn.columns}
    if not deltas:
        deltas = {basis.params[0]: np.zeros(len(drawn))}
    parts = []
    for order in spec.prediction.orders:
        pred = predict(deltas, basis=basis, order=order)
        parts.append(pred.rename(columns={m: column(m, order) for m in PREDICTED_METRICS}))
    return pd.concat(parts, axis=1).reset_index(drop=True)


def class_masks(stick_count: np.ndarray, event_count: np.ndarray, nominal_sticks: np.ndarray,
                nominal_events: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks of STICK_CLASSES for samples with these counts, against their
    nominal's (arrays of the same length: a campaign mixes gains)."""
    sticks = np.asarray(stick_count, dtype=np.float64)
    in_play = (sticks > 0) | (np.asarray(nominal_sticks) > 0)
    same = (sticks == nominal_sticks) & (np.asarray(event_count, dtype=np.float64) == nominal_events)
    return {"none": ~in_play, "in_play": in_play, "in_play_same": in_play & same,
            "in_play_changed": in_play & ~same, "all": np.ones(len(sticks), bool)}


def error_rows(pred: np.ndarray, sim: np.ndarray) -> dict[str, float]:
    """Error statistics of pred - sim over the pairs where both are finite."""
    ok = np.isfinite(pred) & np.isfinite(sim)
    e = pred[ok] - sim[ok]
    n = int(len(pred))
    if not len(e):
        return {"n": n, "n_nan": n, **{k: np.nan for k in ERROR_COLUMNS[6:]}}
    a = np.abs(e)
    return {"n": n, "n_nan": int(n - ok.sum()), "bias": float(e.mean()), "rms_error": float(np.sqrt(np.mean(e * e))),
            "mean_abs_error": float(a.mean()), "p95_abs_error": float(np.quantile(a, 0.95)),
            "max_abs_error": float(a.max()), "rms_simulated_spread": float(np.std(sim[ok]))}


def prediction_error(spec: Any, runs: pd.DataFrame) -> pd.DataFrame:
    """summary.parquet rows (``table == "prediction_error"``): one per gain, [level,]
    metric, order and stick-slip class, columns ERROR_COLUMNS (+ ``level_pct``).

    ``n_nan``: pairs where the simulated or the predicted value is NaN (e.g. one of them
    unsettled); they are counted, not silently dropped. ``rms_simulated_spread``: the
    simulated metric's standard deviation, the scale the error is to be read against.
    """
    gain_col = runs["gain"]
    masks = class_masks(runs["stick_count"].to_numpy(dtype=np.float64), runs["event_count"].to_numpy(dtype=np.float64),
                        gain_col.map({g: basis_for(spec, g).nominal_stick_count for g in spec.gains}).to_numpy(float),
                        gain_col.map({g: basis_for(spec, g).nominal_event_count for g in spec.gains}).to_numpy(float))
    by_level = "level_pct" in runs.columns
    rows = []
    group_keys = ["gain", "level_pct"] if by_level else ["gain"]
    for key, idx in runs.groupby(group_keys, sort=True).indices.items():
        key = key if isinstance(key, tuple) else (key,)
        for order in spec.prediction.orders:
            for metric in PREDICTED_METRICS:
                sim = runs[metric].to_numpy(dtype=np.float64)[idx]
                pred = runs[column(metric, order)].to_numpy(dtype=np.float64)[idx]
                for name in STICK_CLASSES:
                    sel = masks[name][idx]
                    row = {"gain": float(key[0]), "metric": metric, "order": order, "stick_slip": name,
                           **error_rows(pred[sel], sim[sel])}
                    if by_level:
                        row["level_pct"] = float(key[1])
                    rows.append(row)
    return pd.DataFrame(rows, columns=ERROR_COLUMNS + (["level_pct"] if by_level else []))
