"""How far the sensitivity models can be trusted: predicted against simulated responses.

At each dispersion level L (percent), the same ``samples`` uniform draws u in [-1, 1]^m
(common random numbers: a level's samples are the previous level's, scaled) give the
parameters alpha0 * (1 + L/100 * u) for the differentiated parameters (K_V, T_C, T_DL
by default; the others stay nominal). Each sample is simulated (trajectory and
metrics) and predicted from the nominal run's sensitivities, first and second order
(engine.predict), at every gain.

Per (gain, level, order, stick-slip class) the report gives the RMS trajectory error
(beta, on a grid of ``TRAJECTORY_DT_S``), the same relative to the RMS deviation of
the simulated response from the nominal one (what the prediction has to explain), and
the RMS errors of overshoot and settling times. Metrics are predicted on the
integrator's own grid (dt_s), so the grid adds no error of its own.

Stick-slip: a sample is ``in_play`` when it or its nominal sticks (stick_count > 0),
and then ``in_play_same`` when it sticks as often, with as many switches, as the
nominal (the jets carry the sensitivities across those switches: the response is
smooth in alpha there, up to the jump conditions' accuracy) or ``in_play_changed``
when a stick or a switch appears or disappears: the response is not differentiable
there and no Taylor order converges. Every class is reported, and ``all``; no sample
is dropped. ``none`` is the smooth case without sticking.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pandas as pd

from gimbal_mc import engine
from gimbal_mc.engine.params import SENSITIVITY_PARAMS, load_preset
from gimbal_mc.engine.predict import predict, predict_trajectories, prediction_basis
from gimbal_mc.jobs.prediction import STICK_CLASSES, class_masks

DEFAULT_LEVELS = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0)
TRAJECTORY_DT_S = 0.25
#: First-order trust threshold: the relative trajectory error (error RMS over the RMS
#: of the deviation from nominal) above which the linear model misses more than a
#: tenth of the dispersion it is meant to describe.
DEFAULT_THRESHOLD = 0.10
PAPER_CLAIM_PCT = 25.0
METRIC_ERRORS = {"overshoot_pct": "overshoot_rms_error_pct", "settling_time_2pct_s": "settling_time_2pct_rms_error_s",
                 "settling_time_5pct_s": "settling_time_5pct_rms_error_s", "rise_time_s": "rise_time_rms_error_s"}
COLUMNS = (["gain", "level_pct", "order", "stick_slip", "n", "traj_rms_error_rad", "traj_rms_deviation_rad",
            "traj_rel_error", "traj_max_error_rad"] + list(METRIC_ERRORS.values())
           + ["settling_time_2pct_n_nan", "stick_fraction", "changed_fraction"])


@dataclass(frozen=True)
class ValidityResult:
    table: pd.DataFrame  # COLUMNS, one row per (gain, level, order, stick_slip)
    findings: dict  # threshold levels and order ratios, see :func:`findings`


def draws(n: int, m: int, seed: int) -> np.ndarray:
    """(n, m) uniform in [-1, 1]: one draw per sample, shared by every level and gain."""
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, m))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else math.nan


def level_rows(basis, gain: float, level: float, u: np.ndarray, t_end_s: float, options: dict) -> list[dict]:
    names = basis.params
    nominal = basis.nominal
    rel = (level / 100.0) * u
    samples = {a: getattr(nominal, a) * (1.0 + rel[:, i]) for i, a in enumerate(names)}
    full = {k: np.full(len(u), v) for k, v in nominal.as_dict().items()} | samples
    n = len(u)
    sim, traj = engine.simulate_with_trajectories(pd.DataFrame(full), record=range(n), preset=nominal, gain=gain,
                                                  t_end_s=t_end_s, dt_out_s=TRAJECTORY_DT_S, **options)
    beta_sim = traj["beta_rad"].to_numpy().reshape(n, -1)
    every = int(round(TRAJECTORY_DT_S / (basis.t_s[1] - basis.t_s[0])))
    deltas = {a: rel[:, i] for i, a in enumerate(names)}
    masks = class_masks(sim["stick_count"].to_numpy(dtype=np.float64), sim["event_count"].to_numpy(dtype=np.float64),
                        np.full(n, float(basis.nominal_stick_count)), np.full(n, float(basis.nominal_event_count)))
    deviation = beta_sim - basis.beta[::every, 0][None, :]
    rows = []
    for order in (1, 2):
        beta_pred = predict_trajectories(deltas, basis=basis, order=order, relative=True)[:, ::every]
        err = beta_pred - beta_sim
        pred = predict(deltas, basis=basis, order=order, relative=True)
        for name in STICK_CLASSES:
            sel = masks[name]
            e, dev = err[sel], deviation[sel]
            row = {"gain": gain, "level_pct": level, "order": order, "stick_slip": name, "n": int(sel.sum()),
                   "traj_rms_error_rad": _rms(e), "traj_rms_deviation_rad": _rms(dev),
                   "traj_max_error_rad": float(np.abs(e).max()) if e.size else math.nan,
                   "stick_fraction": float(masks["in_play"].mean()),
                   "changed_fraction": float(masks["in_play_changed"].mean())}
            row["traj_rel_error"] = row["traj_rms_error_rad"] / row["traj_rms_deviation_rad"] if e.size else math.nan
            for metric, col in METRIC_ERRORS.items():
                d = pred[metric].to_numpy()[sel] - sim[metric].to_numpy(dtype=np.float64)[sel]
                row[col] = _rms(d[np.isfinite(d)])
            d2 = pred["settling_time_2pct_s"].to_numpy()[sel] - sim["settling_time_2pct_s"].to_numpy(np.float64)[sel]
            row["settling_time_2pct_n_nan"] = int((~np.isfinite(d2)).sum())
            rows.append(row)
    return rows


def crossing_level(levels: np.ndarray, values: np.ndarray, threshold: float) -> float:
    """First level where ``values`` reaches ``threshold``, linear between levels (NaN: never)."""
    for i, v in enumerate(values):
        if np.isfinite(v) and v >= threshold:
            if i == 0 or not np.isfinite(values[i - 1]):
                return float(levels[i])
            v0 = values[i - 1]
            return float(levels[i - 1] + (threshold - v0) / (v - v0) * (levels[i] - levels[i - 1]))
    return math.nan


def findings(table: pd.DataFrame, threshold: float) -> dict:
    """Per gain and stick-slip class: where the first-order relative trajectory error
    passes ``threshold``; the order-2 / order-1 error ratio at the paper's 25%."""
    out = {"threshold_rel_error": threshold, "per_gain": {}}
    for gain, g in table.groupby("gain"):
        per = {}
        for cls in STICK_CLASSES:
            o1 = g[(g["order"] == 1) & (g["stick_slip"] == cls)].sort_values("level_pct")
            o2 = g[(g["order"] == 2) & (g["stick_slip"] == cls)].sort_values("level_pct")
            entry = {"first_order_passes_threshold_at_pct": crossing_level(o1["level_pct"].to_numpy(),
                                                                           o1["traj_rel_error"].to_numpy(), threshold),
                     "second_order_passes_threshold_at_pct": crossing_level(o2["level_pct"].to_numpy(),
                                                                            o2["traj_rel_error"].to_numpy(), threshold)}
            at = o1["level_pct"].to_numpy() == PAPER_CLAIM_PCT
            if at.any():
                e1 = float(o1["traj_rms_error_rad"].to_numpy()[at][0])
                e2 = float(o2["traj_rms_error_rad"].to_numpy()[o2["level_pct"].to_numpy() == PAPER_CLAIM_PCT][0])
                entry["order2_over_order1_at_25pct"] = e2 / e1 if e1 > 0 else math.nan
                entry["n_at_25pct"] = int(o1["n"].to_numpy()[at][0])
                at2 = o2["level_pct"].to_numpy() == PAPER_CLAIM_PCT
                entry["metric_order2_over_order1_at_25pct"] = {
                    m: (float(o2[col].to_numpy()[at2][0]) / float(o1[col].to_numpy()[at][0])
                        if float(o1[col].to_numpy()[at][0]) > 0 else math.nan)
                    for m, col in METRIC_ERRORS.items()}
            per[cls] = entry
        out["per_gain"][float(gain)] = per
    return out


def validity_report(levels: Sequence[float] = DEFAULT_LEVELS, samples: int = 300, *,
                    gains: Sequence[float] | None = None,
                    seed: int = 0, preset: str = "paper", t_end_s: float = 150.0,
                    params: Sequence[str] = SENSITIVITY_PARAMS, threshold: float = DEFAULT_THRESHOLD,
                    nominal: dict[str, float] | None = None,
                    progress: Callable[[int, int], None] | None = None, **options) -> ValidityResult:
    """Paired Monte Carlo of simulated against predicted responses at each level (see
    the module docstring). ``gains`` default: 0 (W/O) and the preset's K_s. ``nominal``:
    parameter values that replace the preset's (e.g. ``{"T_S": 0.0}``: no static
    friction above Coulomb's, so nothing sticks at nominal). ``progress(done, total)``
    hears of the samples simulated, after each (gain, level)."""
    base = load_preset(preset)
    if nominal:
        base = base.replace(**nominal)
    gains = [0.0, base.K_s] if gains is None else [float(g) for g in gains]
    levels = sorted(float(v) for v in levels)
    u = draws(samples, len(params), seed)
    rows = []
    total, done = len(gains) * len(levels) * samples, 0
    for gain in gains:
        basis = prediction_basis(base, gain=gain, t_end_s=t_end_s, sensitivity_params=params, order=2,
                                 dt_out_s=engine.make_options(t_end_s=t_end_s, **options).dt_s, **options)
        for level in levels:
            rows.extend(level_rows(basis, gain, level, u, t_end_s, options))
            done += samples
            if progress is not None:
                progress(done, total)
    table = pd.DataFrame(rows, columns=COLUMNS)
    return ValidityResult(table, findings(table, threshold))


REPORTED_CLASSES = ("none", "in_play_same", "in_play_changed", "all")


def summary_lines(result: ValidityResult) -> list[str]:
    """The findings in words, per gain and stick-slip class (classes without samples at
    25% are left out)."""
    f = result.findings
    thr = f["threshold_rel_error"]
    lines = []
    for gain, per in f["per_gain"].items():
        for cls in REPORTED_CLASSES:
            e = per[cls]
            if not e.get("n_at_25pct"):
                continue
            lvl = e["first_order_passes_threshold_at_pct"]
            where = f"{lvl:.1f}%" if math.isfinite(lvl) else "beyond the largest level"
            ratio = e.get("order2_over_order1_at_25pct", math.nan)
            lines.append(f"gain {gain:g}, stick-slip {cls}: first-order relative trajectory error passes "
                         f"{100 * thr:g}% at {where}; at 25% second/first order error = {ratio:.3f} "
                         f"(n = {e['n_at_25pct']})")
            metric_ratios = e.get("metric_order2_over_order1_at_25pct", {})
            if metric_ratios:
                lines.append("    at 25%, second/first order RMS error of " + ", ".join(
                    f"{m} {r:.3f}" for m, r in metric_ratios.items()))
    t = result.table
    pooled = t[(t["order"] == 1) & (t["stick_slip"] == "all")]
    for gain, g in pooled.groupby("gain"):
        sticking = g[g["stick_fraction"] > 0]
        changed = g[g["changed_fraction"] > 0]
        if not len(sticking):
            lines.append(f"gain {gain:g}: no sample sticks at any level")
            continue
        lines.append(f"gain {gain:g}: stick-slip in play from {sticking['level_pct'].min():g}% "
                     f"({100 * sticking['stick_fraction'].iloc[0]:.1f}% of samples; "
                     f"{100 * g['stick_fraction'].max():.1f}% at {g['level_pct'].max():g}%)")
        if len(changed):
            lines.append(f"gain {gain:g}: the stick/switch sequence differs from the nominal's from "
                         f"{changed['level_pct'].min():g}% ({100 * changed['changed_fraction'].iloc[0]:.1f}% of "
                         f"samples; {100 * g['changed_fraction'].max():.1f}% at {g['level_pct'].max():g}%): "
                         "there the response is not differentiable in alpha (class in_play_changed, "
                         "its errors above and in the table)")
    return lines


def level_table(result: ValidityResult, gain: float) -> list[str]:
    """A markdown table of the curves at one gain: per level and stick-slip class (those
    with samples), the relative trajectory error of both orders, their ratio, and the
    RMS errors of overshoot and settling times (order 1 / order 2)."""
    t = result.table[result.table["gain"] == gain]

    def f(x, spec):
        return "-" if not math.isfinite(x) else format(x, spec)

    header = ("| level | stick-slip | n | traj. error / deviation, order 1 | order 2 | order 2 / order 1 "
              "| overshoot RMS error, pct points, o1 / o2 | 5% settling RMS error, s, o1 / o2 "
              "| 2% settling RMS error, s, o1 / o2 |")
    lines = [header, "|---:|:---|---:|---:|---:|---:|---:|---:|---:|"]
    for level, x in t.groupby("level_pct"):
        for cls in REPORTED_CLASSES[:-1]:
            r1 = x[(x["order"] == 1) & (x["stick_slip"] == cls)]
            r2 = x[(x["order"] == 2) & (x["stick_slip"] == cls)]
            if not len(r1) or r1["n"].iloc[0] == 0:
                continue
            o1, o2 = r1.iloc[0], r2.iloc[0]
            cells = [f"{level:g}%", cls, str(int(o1["n"])), f(o1["traj_rel_error"], ".3f"),
                     f(o2["traj_rel_error"], ".4f"), f(o2["traj_rms_error_rad"] / o1["traj_rms_error_rad"], ".3f")]
            for col in ("overshoot_rms_error_pct", "settling_time_5pct_rms_error_s", "settling_time_2pct_rms_error_s"):
                cells.append(f"{f(o1[col], '.1e')} / {f(o2[col], '.1e')}")
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot(result: ValidityResult, path: Path) -> None:
    """The error curves against the level, one row of panels per gain."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.table
    gains = sorted(t["gain"].unique())
    panels = [("traj_rel_error", "trajectory error / deviation", True),
              ("overshoot_rms_error_pct", "overshoot RMS error (pct points)", True),
              ("settling_time_5pct_rms_error_s", "5% settling RMS error (s)", True),
              ("stick_fraction", "stick-slip in play (black), changed (red)", False)]
    fig, axes = plt.subplots(len(gains), len(panels), figsize=(4.2 * len(panels), 3.4 * len(gains)), squeeze=False)
    colors = {"none": "tab:blue", "in_play_same": "tab:green", "in_play_changed": "tab:red", "all": "0.4"}
    for gi, gain in enumerate(gains):
        g = t[t["gain"] == gain]
        for pi, (col, label, log) in enumerate(panels):
            ax = axes[gi, pi]
            for cls in colors:
                for order, style in ((1, "-o"), (2, "--s")):
                    s = g[(g["stick_slip"] == cls) & (g["order"] == order)].sort_values("level_pct")
                    if col == "stick_fraction":
                        if cls != "all" or order != 1:
                            continue
                        ax.plot(s["level_pct"], s[col], "-o", color="k", ms=3)
                        ax.plot(s["level_pct"], s["changed_fraction"], "-o", color="tab:red", ms=3)
                        ax.set_ylim(-0.03, 1.03)
                        continue
                    y = s[col].to_numpy(dtype=float)
                    if log:
                        y = np.where(y > 0, y, np.nan)
                    ax.plot(s["level_pct"], y, style, color=colors[cls], ms=3, lw=1.2,
                            label=f"order {order}, {cls}")
            if col == "traj_rel_error":
                ax.axhline(result.findings["threshold_rel_error"], color="k", lw=0.8, ls=":")
            ax.axvline(PAPER_CLAIM_PCT, color="0.6", lw=0.8, ls=":")
            if log:
                ax.set_yscale("log")
            ax.set_xlabel("dispersion level (%)")
            ax.set_title(f"{label}, K_s = {gain:g}", fontsize=9)
            ax.grid(alpha=0.3)
        axes[gi, 0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(result: ValidityResult, out: Path) -> dict[str, Path]:
    """DIR/validity.parquet, DIR/validity.png, DIR/validity.json (findings)."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    paths = {"table": out / "validity.parquet", "figure": out / "validity.png", "findings": out / "validity.json"}
    tmp = paths["table"].with_suffix(".parquet.tmp")
    result.table.to_parquet(tmp, index=False)
    tmp.replace(paths["table"])
    plot(result, paths["figure"])

    def clean(x):
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        return None if isinstance(x, float) and not math.isfinite(x) else x

    paths["findings"].write_text(json.dumps(clean(result.findings), indent=2) + "\n")
    return paths
