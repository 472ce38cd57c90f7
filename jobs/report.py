"""The campaign report: one self-contained HTML file, ``DIR/report.html``.

Built from the files of a finished campaign directory (spec.json, runs.parquet,
summary.parquet, sensitivity.parquet) plus ``trajectories.parquet``: the step responses
of the first 200 samples at every gain (jobs.trajectories), computed and written on the
first build, read on later ones.

Self-contained: the plots are PNGs (matplotlib, Agg, fixed size and dpi, no "Software"
metadata) embedded as base64 data URIs, the style sheet is inline, and nothing refers to
the network. The same directory gives the same bytes on every build.

The page is the Jinja2 template ``templates/report.html.j2`` (autoescape on: the campaign's
name, the spec and every caption are the user's or the data's text). This module computes
the content: sections of blocks (a paragraph, a table, a figure, ...), plain text and data;
only the tables arrive as HTML, from pandas' ``to_html(escape=True)``.

Missing values: an unsettled response has a NaN settling time. Every table and plot
counts such runs and says so; histograms leave them out; the empirical CDFs are over all
runs, so a curve ends at the settled fraction.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd

from markupsafe import Markup

from gimbal_mc.jobs import store
from gimbal_mc.jobs.spec import CampaignSpec

REPORT = "report.html"
TRAJECTORIES = "trajectories.parquet"
TRAJECTORY_SAMPLES = 200
TRAJECTORY_DT_S = 0.5
#: designs with fewer cases than this get a table of the cases instead of distributions
CASE_TABLE_BELOW = 30
DPI = 100
#: points of an empirical CDF curve (thinned evenly beyond that)
ECDF_POINTS = 2000
HEADLINE = ("settling_time_2pct_s", "settling_time_5pct_s", "overshoot_pct", "quadratic_cost")
SETTLING = "settling_time_2pct_s"
LABELS = {
    "settling_time_2pct_s": "settling time, 2 % band [s]",
    "settling_time_5pct_s": "settling time, 5 % band [s]",
    "overshoot_pct": "overshoot [%]",
    "quadratic_cost": "quadratic cost",
}
UNITS = {"settling_time_2pct_s": "s", "settling_time_5pct_s": "s", "overshoot_pct": "%"}
COUNT_COLUMNS = ("n", "n_nan", "n_pairs", "n_wins", "n_ties", "n_losses", "successes", "n_only_gain_settled",
                 "n_only_baseline_settled", "n_neither", "n_boot_values", "tolerance_rank", "n_pairs_compared",
                 "n_censored_gain", "n_censored_baseline", "n_worse")
BASELINE_COLOR = "#4d4d4d"
GAIN_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")

#: the page's template and style sheet (package data, gimbal_mc.jobs/templates)
TEMPLATES = Path(__file__).resolve().parent / "templates"


# --------------------------------------------------------------------------- inputs

def load_trajectories(spec: CampaignSpec, out: Path, spec_text: str) -> pd.DataFrame:
    """DIR/trajectories.parquet if it is there and belongs to this spec; else computed
    (jobs.trajectories) and written there atomically, with the other files' metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = out / TRAJECTORIES
    if path.exists():
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException):  # a damaged cache is rebuilt
            table = None
        if table is not None and (table.schema.metadata or {}).get(b"gimbal_mc.spec") == spec_text.encode():
            return table.to_pandas()
    from gimbal_mc.jobs.trajectories import trajectory_subset

    traj = trajectory_subset(spec, out, n=TRAJECTORY_SAMPLES, dt_out_s=TRAJECTORY_DT_S)
    meta = store.file_metadata(spec_text, spec.preset)
    store.write_atomic(pa.Table.from_pandas(traj, preserve_index=False), path, meta)
    return traj


def _spec_text(out: Path) -> str:
    path = out / "spec.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found")
    return path.read_text()


# --------------------------------------------------------------------------- helpers

def gain_label(gain: float, gains: Sequence[float] = ()) -> str:
    """W/O (K_s = 0), W (K_s = ...): the feedback label (jobs.metric_info) with its gain."""
    from gimbal_mc.jobs.metric_info import feedback_label

    name = feedback_label(gain, list(gains) or [0.0, gain])
    return f"{name} (K_s = {gain:g})" if "(" not in name else name


def gain_color(gains: Sequence[float], gain: float) -> str:
    if gain == 0:
        return BASELINE_COLOR
    others = [g for g in gains if g != 0]
    return GAIN_COLORS[others.index(gain) % len(GAIN_COLORS)]


def table_html(frame: pd.DataFrame) -> dict:
    """A table block: the DataFrame as an HTML table (escaped by pandas), counts as integers,
    other numbers to 5 significant digits, missing values as n/a."""
    frame = frame.copy()
    for col in frame.columns:
        if col in COUNT_COLUMNS and pd.api.types.is_numeric_dtype(frame[col]):
            frame[col] = frame[col].round().astype("Int64")
    html_text = frame.to_html(index=False, na_rep="n/a", float_format=lambda x: f"{x:.5g}", border=0,
                              classes="tbl", escape=True)
    return {"kind": "table", "html": Markup(html_text)}


def _p(text: str, note: bool = False) -> dict:
    return {"kind": "p", "text": text, "note": note}


def _h3(text: str) -> dict:
    return {"kind": "h3", "text": text}



def _style(gain: float) -> str:
    """The W/O reference is dashed (and drawn on top), so that it stays visible where the curves coincide."""
    return "--" if gain == 0 else "-"


def _headroom(ax, factor: float = 1.3) -> None:
    """Room above the bars for the legend."""
    low, high = ax.get_ylim()
    ax.set_ylim(low, low + (high - low) * factor)


def _central(values: np.ndarray, share: float = 0.99) -> tuple[np.ndarray, int]:
    """The values inside the central ``share`` when the tails reach far beyond it (more than
    five times its width), else all of them; and how many were left out."""
    if values.size < 50:
        return values, 0
    lo, hi = np.quantile(values, [(1 - share) / 2, (1 + share) / 2])
    width = hi - lo
    if width <= 0 or (values.max() - values.min()) <= 5 * width:
        return values, 0
    inside = values[(values >= lo) & (values <= hi)]
    return inside, int(values.size - inside.size)


def _finite(values) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64)
    return x[np.isfinite(x)]


def _bins(values: np.ndarray, n: int | None = None) -> np.ndarray:
    if values.size == 0:
        return np.linspace(0.0, 1.0, 11)
    lo, hi = float(values.min()), float(values.max())
    if hi - lo <= 1e-12 * max(1.0, abs(lo)):
        half = max(abs(lo) * 1e-3, 1e-9)
        lo, hi = lo - half, hi + half
    if n is None:
        n = int(np.clip(np.sqrt(values.size) * 1.5, 10, 60))
    return np.linspace(lo, hi, n + 1)


class Figures:
    """matplotlib figures (no pyplot: nothing global), rendered to reproducible PNG bytes."""

    def __init__(self) -> None:
        import matplotlib
        import matplotlib.style

        self.mpl = matplotlib
        self.rc = {"font.size": 10, "axes.grid": True, "grid.alpha": 0.3, "axes.titlesize": 10,
                   "legend.fontsize": 8, "figure.dpi": DPI, "savefig.dpi": DPI, "path.simplify": True,
                   "svg.hashsalt": "gimbal-mc"}

    def new(self, ncols: int = 1, nrows: int = 1, width: float = 10.0, height: float = 3.8,
            left_in: float = 0.85, bottom_in: float = 0.85):
        """A figure of ``nrows`` x ``ncols`` axes with fixed margins in inches (``left_in`` for
        the y labels, ``bottom_in`` for two-line x labels). Fixed margins, not matplotlib's
        constrained layout: that measured every text box and was half the report's drawing time."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        total_h = height * nrows
        fig = Figure(figsize=(width, total_h), dpi=DPI)
        FigureCanvasAgg(fig)
        axes = fig.subplots(nrows, ncols, squeeze=False,
                            gridspec_kw={"left": left_in / width, "right": 1 - 0.2 / width,
                                         "bottom": bottom_in / total_h, "top": 1 - 0.35 / total_h,
                                         "wspace": (left_in + 0.1) * ncols / (width - left_in - 0.2),
                                         "hspace": (bottom_in + 0.4) * nrows / (total_h - bottom_in - 0.35)})
        return fig, [ax for row in axes for ax in row]

    def png(self, fig) -> bytes:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
        return buf.getvalue()

    @contextlib.contextmanager
    def context(self):
        """matplotlib's default style plus this report's settings, whatever the user's matplotlibrc;
        every figure is made and drawn inside it."""
        with self.mpl.style.context("default"), self.mpl.rc_context(self.rc):
            yield


# --------------------------------------------------------------------------- plots

#: a figure: (PNG bytes, caption, a note on missing values or None), both texts plain (the template escapes)
FigureResult = tuple[bytes, str, str | None]


def distribution_figure(figs: Figures, runs: pd.DataFrame, gains: Sequence[float], metric: str) -> FigureResult:
    """Histogram and empirical CDF of one metric, gain 0 and every other gain overlaid."""
    fig, (hist, ecdf) = figs.new(ncols=2)
    label = LABELS.get(metric, metric)
    values = {g: runs.loc[runs["gain"] == g, metric].to_numpy(dtype=np.float64) for g in gains}
    edges = _bins(np.concatenate([_finite(v) for v in values.values()]))
    notes = []
    for g in gains:
        v = values[g]
        ok = _finite(v)
        missing = v.size - ok.size
        color = gain_color(gains, g)
        name = f"{gain_label(g)}: {ok.size} runs" + (f" ({missing} more without a value, not shown)" if missing else "")
        if ok.size:
            hist.hist(ok, bins=edges, histtype="stepfilled", alpha=0.25, color=color)
            hist.hist(ok, bins=edges, histtype="step", linewidth=1.4, color=color, linestyle=_style(g), label=name,
                      zorder=3 if g == 0 else 2)
            x = np.sort(ok)
            y = np.arange(1, x.size + 1) / max(v.size, 1)
            if x.size > ECDF_POINTS:  # thinned to well below a pixel: the same curve, faster to draw
                keep = np.unique(np.linspace(0, x.size - 1, ECDF_POINTS).round().astype(np.int64))
                x, y = x[keep], y[keep]
            ecdf.step(np.concatenate([[x[0]], x]), np.concatenate([[0.0], y]), where="post", color=color,
                      linewidth=1.4, linestyle=_style(g), label=gain_label(g), zorder=3 if g == 0 else 2)
        else:
            hist.plot([], [], color=color, linestyle=_style(g), label=name)
            ecdf.plot([], [], color=color, linestyle=_style(g), label=gain_label(g))
        if missing:
            notes.append(f"{gain_label(g)}: {missing} of {v.size} runs")
    if not any(_finite(v).size for v in values.values()):
        for ax in (hist, ecdf):
            ax.text(0.5, 0.5, "no run has a value (all unsettled or failed)", transform=ax.transAxes,
                    ha="center", va="center")
    _headroom(hist)
    hist.set_xlabel(label)
    hist.set_ylabel("runs per bin")
    hist.set_title(f"{label}: histogram")
    hist.legend(loc="upper right")
    ecdf.set_xlabel(label)
    ecdf.set_ylabel("fraction of runs ≤ x")
    ecdf.set_ylim(-0.02, 1.02)
    ecdf.set_title(f"{label}: empirical CDF (over all runs)")
    ecdf.legend(loc="lower right")
    caption = f"{label}: histogram (left) and empirical CDF (right), per gain."
    note = ("Runs without a value (unsettled or failed) are left out of the histogram, and the CDF ends at the "
            f"fraction of runs that have one. Without a value: {'; '.join(notes)}.") if notes else None
    return figs.png(fig), caption, note


def paired_figure(figs: Figures, runs: pd.DataFrame, gains: Sequence[float], metric: str) -> FigureResult:
    """Histogram of the paired difference metric(gain) - metric(0) per non-zero gain."""
    others = [g for g in gains if g != 0]
    wide = runs.pivot(index="sample", columns="gain", values=metric)
    fig, axes = figs.new(ncols=len(others), width=min(10.0, 5.0 * len(others)) if len(others) > 1 else 8.0)
    unit = UNITS.get(metric, "")
    label = LABELS.get(metric, metric)
    notes: list[str] = []
    notes_range: list[str] = []
    for ax, g in zip(axes, others):
        d = (wide[g] - wide[0.0]).to_numpy(dtype=np.float64)
        ok = _finite(d)
        color = gain_color(gains, g)
        if ok.size:
            shown, outside = _central(ok)
            ax.hist(shown, bins=_bins(shown), color=color, alpha=0.6, edgecolor=color)
            mean = float(ok.mean())
            ax.axvline(mean, color="black", linewidth=1.6, label=f"mean {mean:.4g} {unit}".rstrip())
            if outside:
                notes_range.append(f"K_s = {g:g}: {outside} of {ok.size} pairs outside the central 99 % are not "
                                   f"drawn (the differences range from {ok.min():.4g} to {ok.max():.4g} {unit})")
        else:
            ax.text(0.5, 0.5, "no pair where both runs have a value", transform=ax.transAxes, ha="center")
        ax.axvline(0.0, color="black", linestyle="--", linewidth=1.0, label="zero (no difference)")
        ax.set_xlabel(f"difference in {label}\n({gain_label(g, gains)} minus W/O; negative = better with feedback)")
        _headroom(ax)
        ax.set_ylabel("sample pairs per bin")
        ax.set_title(f"paired difference, {gain_label(g, gains)} − W/O: {ok.size} of {d.size} pairs")
        ax.legend(loc="best")
        if d.size - ok.size:
            notes.append(f"K_s = {g:g}: {d.size - ok.size} of {d.size} pairs")
    caption = (f"Paired difference of the {label} (same samples at both gains), with the mean (solid) "
               "and zero (dashed); the mean is over every pair with both values.")
    if notes_range:
        caption += f" {'; '.join(notes_range)}."
    note = (f"Pairs where either run has no value (unsettled or failed) are left out: {'; '.join(notes)}."
            if notes else None)
    return figs.png(fig), caption, note


def level_figure(figs: Figures, tables: dict[str, pd.DataFrame], gains: Sequence[float],
                 metric: str) -> FigureResult:
    """A level sweep: the mean of ``metric`` per gain against the dispersion level (left) and
    the paired differences gain minus W/O, mean (t CI) and p95 (paired bootstrap CI), with
    their bands (right): the benefit and its tail at each level."""
    fig, (left, right) = figs.new(ncols=2)
    label = LABELS.get(metric, metric)
    unit = UNITS.get(metric, "")
    marginal = tables["marginal"][tables["marginal"]["metric"] == metric]
    paired = tables["paired"][tables["paired"]["metric"] == metric]
    qd = tables.get("quantile_diff", pd.DataFrame(columns=["metric", "quantile", "gain", "level_pct"]))
    qd = qd[(qd["metric"] == metric) & (qd["quantile"] == "p95")]
    for g in gains:
        rows = marginal[marginal["gain"] == g].sort_values("level_pct")
        color = gain_color(gains, g)
        left.plot(rows["level_pct"], rows["mean"], marker="o", color=color, linestyle=_style(g),
                  label=gain_label(g, gains))
        left.fill_between(rows["level_pct"], rows["mean_boot_ci_low"], rows["mean_boot_ci_high"], color=color,
                          alpha=0.15)
        if g == 0:
            continue
        rows = paired[paired["gain"] == g].sort_values("level_pct")
        right.plot(rows["level_pct"], rows["mean_diff"], marker="o", color=color,
                   label=f"{gain_label(g, gains)}: mean")
        right.fill_between(rows["level_pct"], rows["mean_diff_t_ci_low"], rows["mean_diff_t_ci_high"], color=color,
                           alpha=0.2)
        rows = qd[qd["gain"] == g].sort_values("level_pct")
        if not rows.empty:
            right.plot(rows["level_pct"], rows["q_diff"], marker="s", color=color, linestyle=":",
                       label=f"{gain_label(g, gains)}: p95")
            right.fill_between(rows["level_pct"], rows["q_diff_boot_ci_low"], rows["q_diff_boot_ci_high"],
                               color=color, alpha=0.1, hatch="//")
    right.axhline(0.0, color="black", linestyle="--", linewidth=1.0)
    left.set_xlabel("dispersion level [± % of nominal]")
    right.set_xlabel("dispersion level [± % of nominal]")
    left.set_ylabel(f"mean {label}")
    right.set_ylabel(f"paired difference W − W/O [{unit}]" if unit else "paired difference W − W/O")
    left.set_title("mean per gain (band: 95 % bootstrap CI)")
    right.set_title("W − W/O: mean (t CI) and p95 (paired bootstrap CI)")
    left.legend(loc="best")
    if len(gains) > 1:
        right.legend(loc="best")
    caption = (f"Benefit of sensitivity feedback against the dispersion level, {label}: every level runs "
               "the same draws (common random numbers across levels and gains), so the curves are paired. Right: "
               "the mean paired difference (solid) and the paired p95 difference (dotted, hatched band), "
               "negative = better with feedback.")
    return figs.png(fig), caption, None


def level_table(tables: dict[str, pd.DataFrame], metric: str) -> pd.DataFrame:
    """Per (level, gain): the mean paired difference and the p95 difference with their intervals."""
    paired = tables["paired"][tables["paired"]["metric"] == metric]
    cols = ["level_pct", "feedback", "n_pairs", "mean_diff", "mean_diff_t_ci_low", "mean_diff_t_ci_high", "win_rate"]
    out = paired[cols]
    qd = tables.get("quantile_diff")
    if qd is not None and not qd.empty:
        p95 = qd[(qd["metric"] == metric) & (qd["quantile"] == "p95")][
            ["level_pct", "feedback", "q_diff", "q_diff_boot_ci_low", "q_diff_boot_ci_high"]]
        p95 = p95.rename(columns={"q_diff": "p95_diff", "q_diff_boot_ci_low": "p95_diff_boot_ci_low",
                                  "q_diff_boot_ci_high": "p95_diff_boot_ci_high"})
        out = out.merge(p95, on=["level_pct", "feedback"], how="left")
    return out.sort_values(["feedback", "level_pct"], kind="stable")


def tornado_figure(figs: Figures, sens: pd.DataFrame, gains: Sequence[float]) -> FigureResult | None:
    """|Spearman rho| of each parameter: settling time at gain 0 and its benefit per non-zero gain."""
    panels = [(0.0, SETTLING, f"{LABELS[SETTLING]}, W/O (K_s = 0)")]
    panels += [(g, f"benefit:{SETTLING}", f"benefit ({gain_label(g, gains)} − W/O) in settling time, 2 % band")
               for g in gains if g != 0]
    chosen = []
    for g, m, title in panels:
        sub = sens[(sens["gain"] == g) & (sens["metric"] == m)]
        if not sub.empty:
            chosen.append((sub, title))
    if not chosen:
        return None
    n_params = max(len(sub) for sub, _ in chosen)
    ncols = min(2, len(chosen))
    nrows = math.ceil(len(chosen) / ncols)
    fig, axes = figs.new(ncols=ncols, nrows=nrows, height=max(2.6, 0.45 * n_params + 1.4), left_in=1.6, bottom_in=0.6)
    for ax, (sub, title) in zip(axes, chosen):
        rho = sub["spearman_rho"].to_numpy(dtype=np.float64)
        mag = np.where(np.isfinite(rho), np.abs(rho), 0.0)
        order = np.lexsort((sub["parameter"].astype(str).to_numpy(), mag))  # smallest at the bottom
        names = sub["parameter"].astype(str).to_numpy()[order]
        colors = ["#d62728" if r > 0 else "#1f77b4" if r < 0 else "#999999" for r in rho[order]]
        ax.barh(np.arange(len(order)), mag[order], color=colors)
        ax.set_yticks(np.arange(len(order)), names)
        for y, r, m in zip(range(len(order)), rho[order], mag[order]):
            text = "n/a" if not np.isfinite(r) else f"{r:+.2f}"
            if m > 0.85:
                ax.text(m - 0.02, y, text, va="center", ha="right", fontsize=8, color="white")
            else:
                ax.text(m + 0.02, y, text, va="center", ha="left", fontsize=8)
        ax.set_xlim(0.0, 1.0)
        ax.set_xlabel("|Spearman rank correlation ρ| (unitless)")
        ax.set_title(title)
        ax.grid(axis="y", visible=False)
    for ax in axes[len(chosen):]:
        ax.set_visible(False)
    from matplotlib.patches import Patch

    axes[0].legend(handles=[Patch(color="#d62728", label="ρ > 0 (larger parameter, larger value)"),
                            Patch(color="#1f77b4", label="ρ < 0")], loc="lower right")
    caption = ("Tornado chart: the magnitude of the Spearman rank correlation of each dispersed parameter with the "
               "settling time (2 % band) without feedback and with its paired benefit; the signed value is "
               "printed at each bar.")
    return figs.png(fig), caption, None


def envelope_figure(figs: Figures, traj: pd.DataFrame, gains: Sequence[float], step_rad: float) -> FigureResult:
    """p05 / p50 / p95 of beta over the samples at each t, per gain, with the 2 % band."""
    fig, (full, zoom) = figs.new(ncols=2, height=4.2)
    band = sorted((step_rad * 0.98, step_rad * 1.02))
    counts = []
    for ax in (full, zoom):
        ax.axhspan(band[0], band[1], color="#2ca02c", alpha=0.15, label=f"±2 % band around {step_rad:g} rad")
        ax.axhline(step_rad, color="#2ca02c", linewidth=0.8)
    for g in gains:
        sub = traj[traj["gain"] == g]
        if sub.empty:
            continue
        wide = sub.pivot_table(index="sample", columns="t_s", values="beta_rad", aggfunc="first", dropna=False)
        t = wide.columns.to_numpy(dtype=np.float64)
        y = wide.to_numpy(dtype=np.float64)
        counts.append(f"{gain_label(g)}: {y.shape[0]} samples")
        color = gain_color(gains, g)
        with warnings.catch_warnings():  # a time where every sample is NaN gives NaN, silently
            warnings.simplefilter("ignore", RuntimeWarning)
            p05, p50, p95 = np.nanpercentile(y, [5.0, 50.0, 95.0], axis=0)
        for ax in (full, zoom):
            if y.shape[0] < CASE_TABLE_BELOW:
                for row in y:
                    ax.plot(t, row, color=color, linewidth=0.5, alpha=0.35)
            ax.fill_between(t, p05, p95, color=color, alpha=0.2, linewidth=0, label=f"{gain_label(g)}: p05-p95")
            ax.plot(t, p50, color=color, linewidth=1.6, linestyle=_style(g), label=f"{gain_label(g)}: median",
                    zorder=3 if g == 0 else 2)
    lo, hi = sorted((step_rad * 0.95, step_rad * 1.05))
    zoom.set_ylim(lo, hi)
    full.set_title("step response β(t), percentile envelope over the samples")
    zoom.set_title("the same, within ±5 % of the commanded step")
    for ax in (full, zoom):
        ax.set_xlabel("time t [s]")
        ax.set_ylabel("gimbal angle β [rad]")
    full.legend(loc="lower right")
    caption = ("Percentile envelope (5th to 95th percentile, shaded; median, line, dashed for W/O) of the step "
               "response over "
               f"the first samples of the campaign ({'; '.join(counts)}), re-simulated with their "
               "trajectories; the green band is ±2 % of the commanded step.")
    return figs.png(fig), caption, None


# --------------------------------------------------------------------------- sections

def _section(ident: str, title: str, blocks: list[dict]) -> dict:
    """A section of the page: its anchor id, its heading and its blocks (see templates/report.html.j2)."""
    return {"id": ident, "title": title, "blocks": blocks}


def _runs_section(runs: pd.DataFrame, gains: Sequence[float]) -> dict:
    from gimbal_mc import engine

    rows = []
    for g in gains:
        frame = runs[runs["gain"] == g]
        row: dict[str, Any] = {"feedback": gain_label(g, gains), "runs": len(frame)}
        for m in ("settling_time_2pct_s", "settling_time_5pct_s"):
            if m in frame:
                row[f"no {m} (unsettled)"] = int((~np.isfinite(frame[m].to_numpy(dtype=np.float64))).sum())
        status = frame["status"].astype(str).value_counts()
        for s in engine.STATUS_NAMES:
            row[f"status {s}"] = int(status.get(s, 0))
        other = int(status.drop(list(engine.STATUS_NAMES), errors="ignore").sum())
        if other:
            row["status other"] = other
        rows.append(row)
    intro = _p("Runs per gain, how many have no settling time (the response did not stay in the band before "
               "the horizon: NaN, left out of the histograms and of the paired differences), and the engine's "
               "status counts.")
    return _section("runs", "Runs and unsettled responses", [intro, table_html(pd.DataFrame(rows))])


def _table_block(frame: pd.DataFrame | None, columns: tuple[str, ...], title: str, caption: str) -> list:
    """A heading, a caption and the table of ``frame``'s ``columns`` that it has; nothing
    when the campaign wrote no such table (or an empty one)."""
    if frame is None or frame.empty:
        return []
    return [_h3(title), _p(caption), table_html(frame[[c for c in columns if c in frame]])]


def _headline_section(tables: dict[str, pd.DataFrame]) -> dict:
    parts = []
    marginal = tables["marginal"][tables["marginal"]["metric"].isin(HEADLINE)]
    cols = [c for c in ("level_pct", "feedback", "metric", "n", "n_nan", "mean", "p50", "p95", "max", "tolerance_upper",
                        "p_comply") if c in marginal and (c != "p_comply" or marginal[c].notna().any())]
    parts += [_h3("Per gain (marginal)"),
              _p("n: runs with a value; n_nan: runs without one (unsettled or failed); tolerance_upper: Wilks "
                 "one-sided 95 %/95 % upper tolerance bound."),
              table_html(marginal[cols])]
    paired = tables.get("paired")
    if paired is not None:
        paired = paired[paired["metric"].isin(HEADLINE)]
    parts += _table_block(
        paired, ("level_pct", "feedback", "metric", "n_pairs", "mean_diff", "mean_diff_t_ci_low",
                 "mean_diff_t_ci_high", "win_rate", "win_wilson_ci_low", "win_wilson_ci_high",
                 "n_only_gain_settled", "n_only_baseline_settled"),
        "Paired against W/O (negative difference = better with feedback)",
        "mean_diff: mean of metric(W) − metric(W/O) over the samples where both have a value, with "
        "its 95 % t interval; win_rate: share of pairs where W is better, with its Wilson 95 % "
        "interval; n_only_*: pairs where only one side has a value.")
    parts += _table_block(
        tables.get("quantile_diff"),
        ("level_pct", "feedback", "metric", "quantile", "q_gain", "q_baseline", "q_diff",
         "q_diff_boot_ci_low", "q_diff_boot_ci_high", "n_censored_gain", "n_censored_baseline", "censored"),
        "The tail, paired: quantile differences W − W/O",
        "q_gain, q_baseline: the p50 to p99 of W and of W/O on the same samples; q_diff their "
        "difference with its 95 % paired bootstrap interval (pair indices resampled). A run without "
        "a settling time counts as the horizon t_end (n_censored_*); censored = the quantile falls "
        "on such runs, so it is a bound. |x| for the signed steady-state error.")
    parts += _table_block(
        tables.get("worse_by"),
        ("level_pct", "feedback", "metric", "threshold", "n_pairs_compared", "n_worse", "p_worse",
         "p_worse_wilson_ci_low", "p_worse_wilson_ci_high", "worst_diff"),
        "How often W is worse on the same sample",
        "p_worse: share of pairs where W is worse than W/O by more than the threshold (Wilson 95 % "
        "interval); worst_diff: the worst pair.")
    parts += _table_block(
        tables.get("compliance"),
        ("level_pct", "feedback", "requirement", "n", "successes", "probability", "cp_ci_low", "cp_ci_high"),
        "Requirements",
        "Probability of meeting each requirement (a run without a value fails it), with the "
        "Clopper-Pearson 95 % interval.")
    return _section("headline", "Headline statistics", parts)


def _verdict_section(verdict: dict | None) -> dict:
    if verdict is None:
        return _section("verdict", "Verdict", [_p("No verdict.json: rerun the campaign's statistics "
                                                  "(gimbal-mc run DIR --resume) to compute it.", note=True)])
    # per (level, gain): its first sentence (the conclusion) in bold, then the others
    items = [(e["sentences"][0], e["sentences"][1:]) for e in verdict["gains"]]
    tail = verdict["sentences"][sum(len(e["sentences"]) for e in verdict["gains"]):]
    items += [(None, [x]) for x in tail]
    intro = _p("Computed from the statistics below: better or worse means the 95 % interval of the paired "
               "difference excludes 0; the tail is the paired p95 difference.")
    return _section("verdict", "Verdict", [intro, {"kind": "verdict", "items": items}])


def provenance(path: Path) -> dict[str, str]:
    """The provenance keys of a result file's Parquet metadata (jobs.store.file_metadata), decoded."""
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    return {k.decode()[len("gimbal_mc."):]: v.decode() for k, v in meta.items()
            if k.startswith(b"gimbal_mc.") and k not in (b"gimbal_mc.spec", b"gimbal_mc.verdict")}


def _provenance_section(prov: dict[str, str]) -> dict:
    from gimbal_mc.engine.params import SPEC_BY_NAME

    items = [(k, prov[k] or "none") for k in ("version", "git_commit", "preset", "preset_sha256", "seed") if k in prov]
    blocks = [{"kind": "facts", "items": items, "code": True}]
    if "parameters" in prov:
        params = json.loads(prov["parameters"])
        nominal = pd.DataFrame([{"parameter": k, "value": v, "unit": SPEC_BY_NAME[k].unit if k in SPEC_BY_NAME else ""}
                                for k, v in params["nominal"].items()])
        options = "; ".join(f"{k} = {v}" for k, v in sorted(params["options"].items()))
        blocks += [_p("Nominal parameters (the preset's; dispersed ones vary around them):"),
                   table_html(nominal.set_index("parameter").T.reset_index(drop=True)),
                   _p(f"Options used: {options} (v_limit_V null: no limit).")]
    return _section("provenance", "Provenance (as recorded in every Parquet file)", blocks)


def _cases_section(runs: pd.DataFrame) -> dict:
    cols = ["case", "feedback", "overshoot_pct", "settling_time_2pct_s", "settling_time_5pct_s"]
    frame = runs.sort_values(["sample", "gain"], kind="stable")[[c for c in cols if c in runs]]
    intro = _p("One row per case and gain (a design with few cases: the values themselves instead of their "
               "distributions). n/a: no value (unsettled).")
    return _section("cases", "Cases", [intro, table_html(frame)])


def _facts(spec: CampaignSpec, runs: pd.DataFrame, runs_version: str | None) -> dict:
    items = [("campaign", spec.name), ("design", spec.design),
             ("sampler", spec.sampler if spec.design == "sampled" else "n/a"),
             ("samples", str(runs["sample"].nunique())),
             ("gains K_s", ", ".join(f"{gain_label(g, spec.gains)}" for g in spec.gains)),
             ("preset", spec.preset), ("horizon", f"{spec.t_end_s:g} s"), ("seed", str(spec.seed)),
             ("requirements", "; ".join(str(r) for r in spec.requirements) or "none"),
             ("gimbal-mc version", store.package_version())]
    if runs_version is not None and runs_version != store.package_version():
        items.append(("runs written by version", runs_version))
    return {"kind": "facts", "items": items, "code": False}


# --------------------------------------------------------------------------- the report

def build_report(out_dir: Path | str) -> Path:
    """Write DIR/report.html from a finished campaign directory; returns its path."""
    import pyarrow.parquet as pq

    out = Path(out_dir)
    for name in ("runs.parquet", "summary_marginal.parquet", "sensitivity.parquet"):
        if not (out / name).exists():
            raise FileNotFoundError(f"{out / name} not found (is the campaign complete?)")
    spec_text = _spec_text(out)
    spec = CampaignSpec.from_mapping(json.loads(spec_text))
    runs = store.read_runs(out / "runs.parquet")
    summary = store.read_summaries(out)
    verdict = store.read_verdict(out)
    prov = provenance(out / "runs.parquet")
    sens = pd.read_parquet(out / "sensitivity.parquet")
    runs_version = (pq.read_schema(out / "runs.parquet").metadata or {}).get(b"gimbal_mc.version")
    runs_version = runs_version.decode() if runs_version is not None else None
    traj = load_trajectories(spec, out, spec_text)
    figs = Figures()
    with figs.context():
        sections = _sections(spec, spec_text, runs, summary, sens, traj, figs)
    sections.insert(len(sections) - 1, _provenance_section(prov))
    # the verdict first, above the fold: it is what the campaign was run to find out
    doc = template().render(name=spec.name, verdict=_verdict_section(verdict),
                            facts=_facts(spec, runs, runs_version), sections=sections,
                            version=store.package_version())
    path = out / REPORT
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(doc, encoding="utf-8")
    os.replace(tmp, path)
    return path


def template():
    """The page's Jinja2 template; autoescape on, so that no text of the spec or the data is markup."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(TEMPLATES), autoescape=True, trim_blocks=True,
                             lstrip_blocks=True, keep_trailing_newline=True, undefined=jinja2.StrictUndefined)
    return env.get_template("report.html.j2")


def _sections(spec: CampaignSpec, spec_text: str, runs: pd.DataFrame, summary: dict[str, pd.DataFrame],
              sens: pd.DataFrame,
              traj: pd.DataFrame, figs: Figures) -> list[dict]:
    gains = sorted(float(g) for g in spec.gains)
    others = [g for g in gains if g != 0]
    n_samples = int(runs["sample"].nunique())
    case_table = "case" in runs.columns and spec.design != "sampled" and n_samples < CASE_TABLE_BELOW
    sections = [_runs_section(runs, gains), _headline_section(summary)]
    levels = spec.sweep_levels()
    if levels is not None:
        blocks = [_fig(level_figure(figs, summary, gains, m), f"{m} against the dispersion level")
                  for m in (SETTLING, "overshoot_pct") if m in runs]
        blocks += [_p(f"{SETTLING}: the paired mean and p95 differences W − W/O at each level, with their "
                      "95 % intervals (t; paired bootstrap)."), table_html(level_table(summary, SETTLING))]
        sections.append(_section("levels", "Benefit against the dispersion level", blocks))
        # the distributions and the paired histogram below are of the widest level
        runs = runs[runs["level_pct"].to_numpy() == max(levels)]
    if case_table:
        sections.append(_cases_section(runs))
    else:
        blocks = [_fig(distribution_figure(figs, runs, gains, m), f"distribution of {m}")
                  for m in (SETTLING, "overshoot_pct") if m in runs]
        title = "Distributions: settling time and overshoot, W versus W/O"
        if levels is not None:
            title += f" (the widest level, ±{max(levels):g} %)"
        sections.append(_section("distributions", title, blocks))
        if others:
            sections.append(_section("paired", "Paired differences of the settling time",
                                     [_fig(paired_figure(figs, runs, gains, SETTLING),
                                           "paired difference of settling_time_2pct_s")]))
    tornado = tornado_figure(figs, sens, gains)
    sections.append(_section("drivers", "Drivers: Spearman rank correlation",
                             [_fig(tornado, "tornado chart") if tornado is not None else
                              _p("No dispersed parameter: no rank correlations.", note=True)]))
    step_rad = spec.sim_options().step_rad
    sections.append(_section("envelope", "Step-response envelope",
                             [_fig(envelope_figure(figs, traj, gains, step_rad), "step response envelope")]))
    pretty = json.dumps(json.loads(spec_text), indent=2, sort_keys=True, ensure_ascii=False)
    sections.append(_section("spec", "Campaign spec", [{"kind": "pre", "text": pretty}]))
    return sections


def _fig(result: FigureResult, alt: str) -> dict:
    """A figure block: the PNG as base64 (a data URI in the page), its alt text, caption and note."""
    png, caption, note = result
    return {"kind": "figure", "png_base64": base64.b64encode(png).decode("ascii"), "alt": alt, "caption": caption,
            "note": note}
