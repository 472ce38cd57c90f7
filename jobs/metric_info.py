"""What every column of a campaign's tables means: unit, direction and description, declared once.

Used by jobs.stats (which way a paired difference is a win), by jobs.store (Arrow field
metadata ``unit`` and ``description`` on every column of every Parquet file) and by the
report and the command line (labels, the derivative-impulse note).

Direction of a metric:

* ``"min"``: smaller is better (settling time, overshoot, cost);
* ``"abs_min"``: smaller magnitude is better; the metric is signed (steady-state error),
  so statistics that rank runs compare |x|;
* ``"max"``: larger is better (none of the engine's metrics, kept for derived columns);
* ``"none"``: no better or worse (peak time, stick count: descriptive only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from gimbal_mc.engine.params import PARAMETER_SPECS

Direction = Literal["min", "abs_min", "max", "none"]


@dataclass(frozen=True)
class MetricInfo:
    name: str
    unit: str
    direction: Direction
    description: str
    #: NaN means "not reached before the horizon" (censored at t_end_s), not "undefined"
    censored_at_horizon: bool = False
    #: with the ideal derivative on the error (no voltage limit) the value is set by the t = 0 impulse
    impulse_dominated: bool = False


METRICS: dict[str, MetricInfo] = {m.name: m for m in (
    MetricInfo("overshoot_pct", "%", "min", "100 (max beta - r)/r, 0 when beta never exceeds the step r"),
    MetricInfo("peak_time_s", "s", "none", "time of the maximum of beta"),
    MetricInfo("rise_time_s", "s", "min", "time from 10 % to 90 % of the step", censored_at_horizon=True),
    MetricInfo("settling_time_2pct_s", "s", "min",
               "last instant |e| leaves the 2 % band; NaN (unsettled) when outside it at t_end",
               censored_at_horizon=True),
    MetricInfo("settling_time_5pct_s", "s", "min",
               "last instant |e| leaves the 5 % band; NaN (unsettled) when outside it at t_end",
               censored_at_horizon=True),
    MetricInfo("steady_state_error_rad", "rad", "abs_min", "signed error e = r - beta at t_end; |e| ranks runs"),
    MetricInfo("iae", "rad s", "min", "integral of |e| dt"),
    MetricInfo("ise", "rad^2 s", "min", "integral of e^2 dt"),
    MetricInfo("control_energy_V2s", "V^2 s", "min", "integral of V_M^2 dt"),
    MetricInfo("quadratic_cost", "1", "min", "integral of q e^2 + r V_M^2 dt (the LQ cost, its own scaling)"),
    MetricInfo("peak_voltage_V", "V", "min", "max |V_M| on the step grid, t = 0 included",
               impulse_dominated=True),
    MetricInfo("peak_current_A", "A", "min", "max |I_M| on the step grid, t = 0 included",
               impulse_dominated=True),
    MetricInfo("stick_count", "1", "min", "number of sticks (stick-slip events; fewer is better: less hunting)"),
    MetricInfo("time_stuck_s", "s", "none", "time stuck after the first breakaway"),
)}

#: other columns of runs.parquet and of the summaries: (unit, description)
COLUMNS: dict[str, tuple[str, str]] = {
    "sample": ("1", "sample number: draw i depends only on the seed, i and the spec"),
    "case": ("", "design case label (one-at-a-time and grid designs)"),
    "level_pct": ("%", "dispersion level of a level sweep (+- % of nominal)"),
    "gain": ("V-in-lbf-s^2/rad", "sensitivity-feedback gain K_s of the run (0: W/O)"),
    "feedback": ("", "W/O for K_s = 0, W (or W(K_s=...) with several non-zero gains) otherwise"),
    "status": ("", "engine status: ok, unsettled_2pct, unsettled, diverged, nonfinite, event_limit"),
    "event_count": ("1", "friction events of the run"),
    "impulse_current_A": ("A", "I_M(0+) = Kd step/L_M: the current the ideal derivative's t = 0 impulse "
                               "injects (0 with a voltage limit or the derivative on the rate)"),
    "peak_current_is_impulse": ("", "True when peak_current_A is the t = 0 impulse I_M(0+), not the response"),
    "metric": ("", "metric name (its unit is in the name)"),
    "direction": ("", "min: smaller is better; abs_min: smaller |x| is better; max: larger; none: no order"),
    "compared_on": ("", "x or |x|: what the wins and the quantile differences compare"),
    "requirement": ("", "requirement label, e.g. settling_time_2pct_s <= 70"),
    "op": ("", "comparison of the requirement"),
    "quantile": ("", "p50, p90, p95 or p99"),
    "method": ("", "sensitivity method: spearman or sobol"),
    "parameter": ("", "dispersed parameter symbol"),
}


def info(name: str) -> MetricInfo | None:
    """The MetricInfo of a metric column (also ``<metric>_pred1`` etc. predicted columns), or None."""
    if name in METRICS:
        return METRICS[name]
    base = name.rsplit("_pred", 1)[0]
    return METRICS.get(base)


def direction(metric: str) -> Direction:
    m = info(metric)
    return m.direction if m is not None else "min"


def score(metric: str, values):
    """The values as ranked: |x| for ``abs_min``, x otherwise (numpy array in, array out)."""
    import numpy as np

    x = np.asarray(values, dtype=float)
    return np.abs(x) if direction(metric) == "abs_min" else x


def better_sign(metric: str) -> float:
    """-1 where a negative paired difference (on :func:`score`) is better, +1 where positive is, 0 for none."""
    d = direction(metric)
    return {"min": -1.0, "abs_min": -1.0, "max": 1.0}.get(d, 0.0)


def unit_of(metric: str) -> str:
    m = info(metric)
    if m is not None:
        return m.unit
    spec = _PARAMS.get(metric)
    return spec.unit if spec is not None else ""


_PARAMS = {p.symbol: p for p in PARAMETER_SPECS}


def column_info(name: str) -> tuple[str, str]:
    """(unit, description) of any column of a campaign's Parquet files; ('', '') if unknown.

    Summary columns are named ``<statistic>`` of the row's metric: their unit is the
    metric's, held in the ``metric`` column, hence the unit ``"of metric"``.
    """
    if name in COLUMNS:
        return COLUMNS[name]
    m = info(name)
    if m is not None:
        suffix = name[len(m.name):]
        desc = m.description if not suffix else f"{m.name} predicted from the sensitivities ({suffix[1:]})"
        return m.unit, desc
    if name in _PARAMS:
        p = _PARAMS[name]
        return p.unit, p.description
    return SUMMARY_COLUMNS.get(name, ("", ""))


_OF = "unit of metric"
SUMMARY_COLUMNS: dict[str, tuple[str, str]] = {
    "n": ("1", "runs with a finite value"),
    "n_nan": ("1", "runs without a value (NaN or inf: unsettled or failed)"),
    "mean": (_OF, "mean of the finite values"), "std": (_OF, "standard deviation (ddof = 1)"),
    "min": (_OF, "minimum"), "max": (_OF, "maximum"),
    "p05": (_OF, "5th percentile (linear)"), "p50": (_OF, "median"), "p95": (_OF, "95th percentile"),
    "p99": (_OF, "99th percentile"),
    "mean_boot_ci_low": (_OF, "mean: percentile-bootstrap 95 % interval, low"),
    "mean_boot_ci_high": (_OF, "mean: percentile-bootstrap 95 % interval, high"),
    "p95_boot_ci_low": (_OF, "p95: percentile-bootstrap 95 % interval, low"),
    "p95_boot_ci_high": (_OF, "p95: percentile-bootstrap 95 % interval, high"),
    "n_boot_values": ("1", "values the bootstrap resampled"),
    "tolerance_upper": (_OF, "Wilks one-sided 95 %/95 % upper tolerance bound"),
    "tolerance_rank": ("1", "its 1-based order-statistic rank (0: too few values)"),
    "p_comply": ("1", "probability that every requirement on the metric holds"),
    "p_comply_cp_ci_low": ("1", "its Clopper-Pearson 95 % interval, low"),
    "p_comply_cp_ci_high": ("1", "its Clopper-Pearson 95 % interval, high"),
    "n_pairs": ("1", "samples where both runs have a value"),
    "mean_diff": (_OF, "mean paired difference gain - W/O (on |x| for abs_min metrics)"),
    "mean_diff_t_ci_low": (_OF, "its Student t 95 % interval, low"),
    "mean_diff_t_ci_high": (_OF, "its Student t 95 % interval, high"),
    "mean_diff_boot_ci_low": (_OF, "its percentile-bootstrap 95 % interval, low"),
    "mean_diff_boot_ci_high": (_OF, "its percentile-bootstrap 95 % interval, high"),
    "median_diff": (_OF, "median paired difference"),
    "median_diff_sign_ci_low": (_OF, "its sign-test interval, low"),
    "median_diff_sign_ci_high": (_OF, "its sign-test interval, high"),
    "median_diff_sign_ci_level": ("1", "the sign-test interval's exact coverage"),
    "n_wins": ("1", "pairs where the gain is better"), "n_ties": ("1", "pairs within the tie tolerance"),
    "n_losses": ("1", "pairs where the gain is worse"),
    "win_rate": ("1", "n_wins / n_pairs"), "win_wilson_ci_low": ("1", "Wilson 95 % interval, low"),
    "win_wilson_ci_high": ("1", "Wilson 95 % interval, high"), "tie_rate": ("1", "n_ties / n_pairs"),
    "n_only_gain_settled": ("1", "pairs where only the gain's run has a value"),
    "n_only_baseline_settled": ("1", "pairs where only the W/O run has a value"),
    "n_neither": ("1", "pairs where neither run has a value"),
    "probability": ("1", "probability of meeting the requirement (a run without a value fails)"),
    "successes": ("1", "runs meeting the requirement"), "limit": (_OF, "requirement limit"),
    "cp_ci_low": ("1", "Clopper-Pearson 95 % interval, low"),
    "cp_ci_high": ("1", "Clopper-Pearson 95 % interval, high"),
    "q": ("1", "quantile probability (0.5, 0.9, 0.95, 0.99)"),
    "q_gain": (_OF, "quantile of the gain's runs (unsettled censored at t_end_s)"),
    "q_baseline": (_OF, "quantile of the W/O runs (unsettled censored at t_end_s)"),
    "q_diff": (_OF, "q_gain - q_baseline on the same samples"),
    "q_diff_boot_ci_low": (_OF, "paired percentile-bootstrap 95 % interval, low"),
    "q_diff_boot_ci_high": (_OF, "paired percentile-bootstrap 95 % interval, high"),
    "censored": ("", "True when either quantile falls on censored (unsettled) runs: a lower bound"),
    "n_censored_gain": ("1", "gain's runs without a value, counted as t_end_s"),
    "n_censored_baseline": ("1", "W/O runs without a value, counted as t_end_s"),
    "threshold": (_OF, "worse-by threshold"),
    "n_worse": ("1", "pairs where the gain is worse by more than the threshold"),
    "p_worse": ("1", "n_worse / pairs"),
    "p_worse_wilson_ci_low": ("1", "Wilson 95 % interval, low"),
    "p_worse_wilson_ci_high": ("1", "Wilson 95 % interval, high"),
    "worst_diff": (_OF, "largest paired difference in the worse direction"),
    "n_pairs_compared": ("1", "pairs compared (unsettled censored at t_end_s)"),
    "order": ("1", "prediction order (1 or 2)"),
    "stick_slip": ("", "stick-slip class of the samples"),
    "mean_abs_error": (_OF, "mean |predicted - simulated|"), "p95_abs_error": (_OF, "p95 of |predicted - simulated|"),
    "max_abs_error": (_OF, "max |predicted - simulated|"),
    "rms_simulated_spread": (_OF, "standard deviation of the simulated metric"),
    "bias": (_OF, "mean predicted - simulated"), "rms_error": (_OF, "root-mean-square prediction error"),
    "spearman_rho": ("1", "Spearman rank correlation"), "abs_rho": ("1", "|Spearman rho|"),
    "rank": ("1", "rank by |rho| (1 = strongest)"), "p_value": ("1", "p-value"),
    "S1": ("1", "first-order Sobol index"), "ST": ("1", "total Sobol index"),
    "S1_conf": ("1", "S1 confidence half-width"), "ST_conf": ("1", "ST confidence half-width"),
    "kind": ("", "summary kind: marginal, paired, quantile_diff, worse_by, compliance, prediction_error"),
}


def feedback_label(gain: float, gains) -> str:
    """``W/O`` for 0, ``W`` when there is one non-zero gain, else ``W(K_s=-2.206e+05)``."""
    if gain == 0:
        return "W/O"
    others = [g for g in gains if g != 0]
    return "W" if len(others) <= 1 else f"W(K_s={gain:g})"


def finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None
