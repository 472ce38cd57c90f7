"""The paper's experiments rerun with the calibrated `paper` preset, beside its numbers.

* :func:`paper_tables` -- every case of :data:`jobs.studies.calibration.CASES` (nominal, K_V, T_C,
  T_DL and T_S +-20%), W (the preset's K_s) and W/O (K_s = 0): long format, one row per
  (case, source, feedback) with ``overshoot_pct`` and ``settling_time_s`` (the preset's
  settling band). The paper prints no numbers for T_DL and T_S ("no improvement, no
  degradation"): those paper rows carry NaN.
* :func:`benefit_vs_level` -- the paper's claim that the benefit is small below 5%
  tolerance and large near 25%: at each level a paired Monte Carlo (the same seeded
  samples, uniform +-level on every friction parameter, run W and W/O); the benefit is
  settling(W/O) - settling(W), mean with a Student t interval. An unsettled run counts as
  settling at the horizon.
* :func:`band_margins` -- how far each case's stuck angles sit from the settling band's
  edge (rad): the final one, and the one nearest the edge. The settling time is
  discontinuous where a stuck angle crosses the edge (inside: the run has settled;
  outside: it settles only after the next breakaway), so a margin of micro-radians next
  to a settling time says that number is a knife edge. :func:`paper_tables` carries both
  margins on its model rows.
* :func:`robustness` -- the four acceptance criteria with each fitted constant (K_T, J_A,
  K_BEMF, K_s) moved by +-1 %: a criterion that flips there is held by the calibration
  only on a knife edge. It reports; it does not recalibrate.
* :func:`run_paper` writes the tables as Parquet and a PNG of the first two, and the
  hunting experiment (:mod:`jobs.studies.hunting`, written beside them by ``gimbal-mc paper``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from gimbal_mc import engine
from gimbal_mc.jobs.studies import calibration as cal
from gimbal_mc.jobs.studies.gain_sweep import dispersed_samples, settling_values
from gimbal_mc.jobs.stats import t_interval

LEVELS_PCT: tuple[float, ...] = tuple(np.arange(0.0, 30.01, 2.5))
PAPER_NOTES = {"T_DL": "paper: no improvement, no degradation", "T_S": "paper: no improvement, no degradation"}


def preset_setup(preset: str = "paper"):
    """(Parameters, SimOptions kwargs, settling band in %) of a preset: a shipped name or a
    preset file (the paper's experiments themselves run on the `paper` preset)."""
    doc = engine.preset_document(preset)
    choice, options = cal.preset_options(doc)
    return engine.params.preset_parameters(doc), options, choice.band_pct


def case_parameters(p: engine.Parameters, case: str, feedback: str) -> engine.Parameters:
    """The preset with a case's multipliers applied; K_s = 0 for W/O."""
    changes = {name: getattr(p, name) * mult for name, mult in cal.CASES[case].items()}
    return p.replace(K_s=p.K_s if feedback == "W" else 0.0, **changes)


def stuck_angles(p: engine.Parameters, options: dict, t_end_s: float = cal.T_END_S) -> tuple[np.ndarray, np.ndarray]:
    """(times s, angles rad) of the grid points at which the gimbal is stuck, shape (k,) each.

    While stuck the engine holds beta_dot at exactly 0.0 and beta frozen, so a grid point
    with beta_dot == 0 is a stuck point and its beta is that stick's angle exactly (a
    slipping rate is never exactly 0 on the grid). The rest at t = 0 is included.
    """
    tr = engine.trajectory(p, t_end_s=t_end_s, dt_out_s=engine.SimOptions().dt_s, sensitivity=None, **options)
    stuck = tr["beta_dot_rad_s"].to_numpy() == 0.0
    return tr["t_s"].to_numpy()[stuck], tr["beta_rad"].to_numpy()[stuck]


def band_margins(t_end_s: float = cal.T_END_S, cases: Sequence[str] = tuple(cal.CASES), *,
                 preset: str = "paper") -> pd.DataFrame:
    """Distance of each case's stuck angles from the settling band's edge, rad.

    One row per (case, feedback): ``final_angle_rad`` (beta at t_end_s),
    ``band_margin_rad`` = band*|r| - |r - beta(t_end_s)| (> 0: inside the band; the final
    stuck angle when the run ends stuck), ``nearest_stuck_angle_rad`` and
    ``nearest_band_margin_rad``: the stuck angle, after the first breakaway, whose signed
    margin is smallest in magnitude, and ``nearest_stick_t_s``, when that stick began
    (to the output grid). A settling time whose nearest margin is micro-radians flips
    with a change of the plant that moves that angle by as much.
    """
    p, options, band = preset_setup(preset)
    r = engine.SimOptions().step_rad
    edge = band / 100.0 * abs(r)
    rows = []
    for case in cases:
        for fb in cal.FEEDBACK:
            q = case_parameters(p, case, fb)
            t, beta = stuck_angles(q, options, t_end_s)
            m = engine.simulate(None, preset=q, t_end_s=t_end_s, **options).iloc[0]
            final = r - float(m["steady_state_error_rad"])
            moved = t > 0.0  # the rest before the t = 0 breakaway is not a stick
            margins = edge - np.abs(r - beta[moved])
            row = {"case": case, "feedback": fb, "final_angle_rad": final,
                   "band_margin_rad": edge - abs(r - final),
                   "nearest_stuck_angle_rad": math.nan, "nearest_band_margin_rad": math.nan,
                   "nearest_stick_t_s": math.nan}
            if margins.size:
                k = int(np.argmin(np.abs(margins)))
                start = np.flatnonzero(beta[moved] == beta[moved][k])[0]
                row.update(nearest_stuck_angle_rad=float(beta[moved][k]), nearest_band_margin_rad=float(margins[k]),
                           nearest_stick_t_s=float(t[moved][start]))
            rows.append(row)
    return pd.DataFrame(rows)


def paper_tables(t_end_s: float = cal.T_END_S, *, preset: str = "paper") -> pd.DataFrame:
    """Columns: case, source ('paper'/'model'), feedback ('W'/'W/O'), overshoot_pct,
    settling_time_s, band_margin_rad, nearest_band_margin_rad (model rows; see
    :func:`band_margins`), K_BEMF_ratio (model rows: K_BEMF / (0.112985*K_T), 1 for an
    energy-consistent motor, engine.params.energy_consistency), note. 36 rows (9 cases x
    2 sources x 2 feedbacks)."""
    p, options, band = preset_setup(preset)
    cases = tuple(cal.CASES)
    frame = pd.DataFrame({k: [getattr(p, k)] for k in ("R_M", "L_M", "K_BEMF", "K_T", "J_A")})
    metrics = cal.case_metrics(frame, np.array([p.K_s]), options, cases=cases, base=p, t_end_s=t_end_s)
    margins = band_margins(t_end_s, cases, preset=preset).set_index(["case", "feedback"])
    rows = []
    for case in cases:
        note = PAPER_NOTES.get(case.split("+")[0].split("-")[0], "")
        for fb in cal.FEEDBACK:
            paper = cal.PAPER_TABLE.get((case, fb), (math.nan, math.nan))
            rows.append({"case": case, "source": "paper", "feedback": fb, "overshoot_pct": paper[0],
                         "settling_time_s": paper[1], "band_margin_rad": math.nan,
                         "nearest_band_margin_rad": math.nan, "K_BEMF_ratio": math.nan, "note": note})
        for fb in cal.FEEDBACK:
            m = metrics[(case, fb)].iloc[0]
            s = float(m[cal.settling_column(band)])
            mg = margins.loc[(case, fb)]
            rows.append({"case": case, "source": "model", "feedback": fb, "overshoot_pct": float(m["overshoot_pct"]),
                         "settling_time_s": s if math.isfinite(s) else math.nan,
                         "band_margin_rad": float(mg["band_margin_rad"]),
                         "nearest_band_margin_rad": float(mg["nearest_band_margin_rad"]),
                         "K_BEMF_ratio": p.K_BEMF_ratio,
                         "note": "" if math.isfinite(s) else f"unsettled at {t_end_s:g} s"})
    return pd.DataFrame(rows)


#: the constants the calibration fits (K_s stands for its K_s_scale)
FITTED_CONSTANTS: tuple[str, ...] = ("K_T", "J_A", "K_BEMF", "K_s")
#: an energy-consistent preset (ssf): K_BEMF follows K_T, and R_M is fitted
CONSISTENT_FITTED_CONSTANTS: tuple[str, ...] = ("K_T", "R_M", "J_A", "K_s")
#: fitted model options, moved when the preset sets them (finite)
FITTED_OPTIONS: tuple[str, ...] = ("v_limit_V", "i_limit_A", "derivative_filter_N", "anti_windup_time_s")


def fitted_constants(p: engine.Parameters, options: dict) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(parameters, options) a preset was fitted in: paper-fit's K_T, J_A, K_BEMF, K_s; an
    energy-consistent preset's K_T (K_BEMF following), R_M, J_A, K_s, plus every finite limit,
    its filter and, when limited, the anti-windup time."""
    params = CONSISTENT_FITTED_CONSTANTS if p.energy_consistent else FITTED_CONSTANTS
    limited = math.isfinite(options["v_limit_V"]) or math.isfinite(options["i_limit_A"])
    opts = tuple(k for k in FITTED_OPTIONS
                 if (k == "anti_windup_time_s" and limited) or (k != "anti_windup_time_s" and math.isfinite(options[k])))
    return params, opts


def robustness(change_pct: float = 1.0, t_end_s: float = cal.T_END_S, *, preset: str = "paper") -> pd.DataFrame:
    """The acceptance criteria with each fitted constant moved by -change_pct and +change_pct %.

    One row per perturbation, the unperturbed preset first (constant ``"none"``):
    ``constant``, ``change_pct``, ``value`` (the constant's value in that run),
    ``K_BEMF_ratio`` (K_BEMF / (0.112985*K_T) in that run), one bool
    column per criterion of :func:`jobs.studies.calibration.acceptance`, ``criteria_met`` (of 4),
    and the settling times (s) the criteria turn on: ``T_C+20%_W_s``, ``T_C+20%_WO_s``,
    ``T_C-20%_W_s``, ``T_C-20%_WO_s``. The constants are :func:`fitted_constants`'.
    """
    p, options, band = preset_setup(preset)
    params, opts = fitted_constants(p, options)
    runs = [("none", 0.0)] + [(c, sgn * change_pct) for c in params + opts for sgn in (-1.0, 1.0)]
    rows = []
    for constant, pct in runs:
        q, o = p, dict(options)
        factor = 1.0 + pct / 100.0
        if constant in params:
            q = p.replace(**{constant: getattr(p, constant) * factor})  # a consistent K_BEMF follows K_T
        elif constant in opts:
            o[constant] = options[constant] * factor
        frame = pd.DataFrame({k: [getattr(q, k)] for k in ("R_M", "L_M", "K_BEMF", "K_T", "J_A")})
        values = cal.model_values(cal.case_metrics(frame, np.array([q.K_s]), o, base=q, t_end_s=t_end_s), band,
                                  t_end_s)[0]
        crit = cal.acceptance(values)
        v = {t: values[i] for i, t in enumerate(cal.TARGETS)}
        value = math.nan if constant == "none" else (getattr(q, constant) if constant in params else o[constant])
        rows.append({"constant": constant, "change_pct": pct, "value": value,
                     "K_BEMF_ratio": q.K_BEMF / engine.params.consistent_K_BEMF(q.K_T), **crit,
                     "criteria_met": int(sum(crit.values())),
                     **{f"{c}_{fb.replace('/', '')}_s": float(v[(c, fb, "settling_time_s")])
                        for c in ("T_C+20%", "T_C-20%") for fb in cal.FEEDBACK}})
    return pd.DataFrame(rows)


def benefit_vs_level(levels_pct: Sequence[float] = LEVELS_PCT, samples: int = 400, seed: int = 0,
                     t_end_s: float = cal.T_END_S, confidence: float = 0.95, *,
                     preset: str = "paper") -> pd.DataFrame:
    """One row per level: level_pct, samples, mean settling W and W/O, mean benefit with its
    t interval (s), the fraction of samples W settles faster, p95 settling W and W/O."""
    if samples < 2:
        raise engine.ParameterError("samples", f"got {samples!r}", ">= 2")
    p, options, band = preset_setup(preset)
    draws = [dispersed_samples(p, lv / 100.0, samples, seed + k) for k, lv in enumerate(levels_pct)]
    stacked = pd.concat(draws, ignore_index=True)
    big = pd.concat([stacked.assign(K_s=p.K_s), stacked.assign(K_s=0.0)], ignore_index=True)
    m = engine.simulate(big, preset=p, t_end_s=t_end_s, **options)
    n_all = len(stacked)
    w_all = settling_values(m.iloc[:n_all], band, t_end_s)
    wo_all = settling_values(m.iloc[n_all:], band, t_end_s)
    rows = []
    for k, lv in enumerate(levels_pct):
        sl = slice(k * samples, (k + 1) * samples)
        w, wo = w_all[sl], wo_all[sl]
        d = wo - w
        lo, hi = t_interval(d, confidence) if np.ptp(d) > 0 else (float(d.mean()), float(d.mean()))
        rows.append({"level_pct": float(lv), "samples": samples, "settling_W_mean_s": float(w.mean()),
                     "settling_WO_mean_s": float(wo.mean()), "benefit_mean_s": float(d.mean()),
                     "benefit_ci_low_s": lo, "benefit_ci_high_s": hi,
                     "win_rate": float(np.mean(d > 1e-9)),
                     "settling_W_p95_s": float(np.percentile(w, 95)), "settling_WO_p95_s": float(np.percentile(wo, 95))})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------- figures

def tables_png(tables: pd.DataFrame) -> bytes:
    from gimbal_mc.jobs.report import Figures

    figs = Figures()
    with figs.context():
        fig, axes = figs.new(ncols=2, width=11.0, height=4.2, bottom_in=1.1)
        cases = list(dict.fromkeys(tables["case"]))
        x = np.arange(len(cases))
        styles = {("paper", "W"): ("o", "C0", "paper W"), ("paper", "W/O"): ("s", "C1", "paper W/O"),
                  ("model", "W"): ("x", "C0", "model W"), ("model", "W/O"): ("+", "C1", "model W/O")}
        for ax, col, label in zip(axes, ("overshoot_pct", "settling_time_s"), ("overshoot (%)", "settling time (s)")):
            for (src, fb), (mk, color, name) in styles.items():
                sel = tables[(tables["source"] == src) & (tables["feedback"] == fb)].set_index("case").reindex(cases)
                off = -0.12 if fb == "W" else 0.12
                ax.plot(x + off, sel[col].to_numpy(float), mk, color=color, ms=8 if src == "model" else 6,
                        mfc="none" if src == "paper" else color, label=name, ls="none")
            ax.set_xticks(x)
            ax.set_xticklabels(cases, rotation=45, ha="right")
            ax.set_ylabel(label)
        axes[0].legend(loc="best")
        axes[0].set_title("paper (open markers) and calibrated model (crosses)")
        return figs.png(fig)


def benefit_png(curve: pd.DataFrame) -> bytes:
    from gimbal_mc.jobs.report import Figures

    figs = Figures()
    with figs.context():
        fig, (ax,) = figs.new(width=8.0, height=4.0)
        lv = curve["level_pct"].to_numpy(float)
        ax.fill_between(lv, curve["benefit_ci_low_s"], curve["benefit_ci_high_s"], alpha=0.3, color="C0",
                        label="95% t interval")
        ax.plot(lv, curve["benefit_mean_s"], "o-", color="C0", label="mean benefit")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.axvspan(0, 5, color="0.9", zorder=0, label="paper: little benefit below 5%")
        ax.set_xlabel("dispersion level (+- %, uniform on every friction parameter)")
        ax.set_ylabel("settling W/O - W (s)")
        ax.set_title(f"paired Monte Carlo, {int(curve['samples'].iloc[0])} samples per level")
        ax.legend(loc="best")
        return figs.png(fig)


def run_paper(out: Path | str, *, samples: int = 400, seed: int = 0,
              levels_pct: Sequence[float] = LEVELS_PCT, preset: str = "paper") -> dict[str, Path]:
    """Write paper_tables.parquet/.png, benefit_vs_level.parquet/.png and robustness.parquet
    under ``out`` (the hunting experiment, which builds on this module, is
    :func:`jobs.studies.hunting.write_hunting`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tables = paper_tables(preset=preset)
    curve = benefit_vs_level(levels_pct, samples=samples, seed=seed, preset=preset)
    robust = robustness(preset=preset)
    paths = {"paper_tables": out / "paper_tables.parquet", "benefit_vs_level": out / "benefit_vs_level.parquet",
             "robustness": out / "robustness.parquet",
             "paper_tables_png": out / "paper_tables.png", "benefit_vs_level_png": out / "benefit_vs_level.png"}
    tables.to_parquet(paths["paper_tables"], index=False)
    curve.to_parquet(paths["benefit_vs_level"], index=False)
    robust.to_parquet(paths["robustness"], index=False)
    paths["paper_tables_png"].write_bytes(tables_png(tables))
    paths["benefit_vs_level_png"].write_bytes(benefit_png(curve))
    return paths
