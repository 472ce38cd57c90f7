"""Calibration of the `paper` preset's unknown motor and inertia values against the
paper's two tables (shared/paper/READING.md lists the 20 numbers).

What is fitted and why
----------------------
* Continuous (log10 scale, differential evolution): ``K_T``, ``J_A``, ``K_BEMF`` and
  ``K_s_scale``. ``R_M`` is held at :data:`R_M_FIXED`: the response depends on the
  motor only through ``K_T/R_M`` (torque per volt), ``L_M/R_M`` (electrical time constant)
  and ``K_BEMF`` (scale the current by ``R_M`` and the equations are unchanged), so a free
  ``R_M`` would be an unidentifiable direction. ``L_M`` is held at :data:`L_M_FIXED`
  (L_M/R_M = 1 ms): any electrical time constant far below the mechanics' gives the same
  tables (the objective moves by 6e-6 between 20 us and 1 ms), and a free L_M drifts to
  needlessly stiff values.
* ``K_s_scale``: the effective sensitivity gain is ``K_s = K_s_scale * 50``. In the printed
  units the gain of 50 cannot matter: the plant-form filter d(beta_dot)/dK_V is a low-pass
  of ``-beta_dot/J_A`` whose DC gain is at most ``1/K_V`` and whose time constant is at most
  ``J_A/K_V``; the fed-back voltage is at most ``50*move/J_A``, which is 0.06 V for any
  ``J_A`` slow enough (>= ~800) to hold it over the 30 s the tables talk about, against
  ~150 V of PID voltage at the edge of the 2% band. docs/CALIBRATION.md has the numbers.
* Discrete choices: settling band (2% or 5%), sign of the sensitivity term and the
  Karnopp stick-slip velocity band (one of :data:`STICK_BANDS_RAD_S`, 0 = the exact
  model) are integer variables of the same search; a population is simulated in one batch
  call per distinct velocity band. Derivative placement (rate or error) and the voltage
  limit (none or one of :data:`V_LIMITS_V`) are searched as an outer loop.

Objective: the 20 residuals (model - paper), each divided by its acceptance tolerance
(1.5 percentage points of overshoot, 3.5 s of settling), through the soft-L1 loss
(:func:`objective_of_values`); the RMS of the same normalized residuals is reported beside
it. An unsettled run counts as settling at the horizon ``t_end_s``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from gimbal_mc import engine
from gimbal_mc.engine.params import Parameters, load_preset

#: The paper's tables: (case, feedback) -> (overshoot_pct, settling_time_s).
PAPER_TABLE: dict[tuple[str, str], tuple[float, float]] = {
    ("nominal", "W"): (10.0, 28.0), ("nominal", "W/O"): (10.0, 35.0),
    ("K_V+20%", "W"): (8.0, 28.0), ("K_V+20%", "W/O"): (8.0, 35.0),
    ("K_V-20%", "W"): (9.0, 33.0), ("K_V-20%", "W/O"): (9.0, 42.0),
    ("T_C+20%", "W"): (8.0, 30.0), ("T_C+20%", "W/O"): (8.0, 30.0),
    ("T_C-20%", "W"): (8.0, 30.0), ("T_C-20%", "W/O"): (8.0, 90.0),
}
#: Every case of the paper's experiments: parameter multipliers on the preset.
CASES: dict[str, dict[str, float]] = {
    "nominal": {},
    "K_V+20%": {"K_V": 1.2}, "K_V-20%": {"K_V": 0.8},
    "T_C+20%": {"T_C": 1.2}, "T_C-20%": {"T_C": 0.8},
    "T_DL+20%": {"T_DL": 1.2}, "T_DL-20%": {"T_DL": 0.8},
    "T_S+20%": {"T_S": 1.2}, "T_S-20%": {"T_S": 0.8},
}
TABLE_CASES: tuple[str, ...] = ("nominal", "K_V+20%", "K_V-20%", "T_C+20%", "T_C-20%")
FEEDBACK: tuple[str, ...] = ("W", "W/O")
METRICS: tuple[str, ...] = ("overshoot_pct", "settling_time_s")
TOLERANCE: dict[str, float] = {"overshoot_pct": 1.5, "settling_time_s": 3.5}
#: The 20 numbers in a fixed order: (case, feedback, metric).
TARGETS: tuple[tuple[str, str, str], ...] = tuple((c, f, m) for c in TABLE_CASES for f in FEEDBACK for m in METRICS)

PAPER_GAIN = 50.0  # V-in-lbf-s^2/rad, the paper's sensitivity gain
R_M_FIXED = 100.0  # ohm; only K_T/R_M and L_M/R_M are identifiable
L_M_FIXED = 0.1  # H; L_M/R_M = 1 ms, not identifiable from the tables
FIT_NAMES: tuple[str, ...] = ("K_T", "J_A", "K_BEMF", "K_s_scale")
#: log10 bounds of the continuous variables
LOG10_BOUNDS: dict[str, tuple[float, float]] = {
    # in-lbf/A, i.e. K_T/R_M from 1e-3 to 0.2 in-lbf/V: Coulomb friction takes at least
    # T_C*R_M/K_T = 30 V of motor voltage, so friction is material, as the tables say it is.
    # Above 0.2 lies a better-scoring but friction-blind optimum (docs/CALIBRATION.md).
    "K_T": (-1.0, 1.30103),
    "J_A": (-1.0, 5.0),      # in-lbf-s^2
    "K_BEMF": (-2.0, 4.5),   # V-s/rad
    "K_s_scale": (-1.0, 7.0),
}
BANDS: tuple[int, ...] = (2, 5)
#: Karnopp velocity bands searched, rad/s: the exact model (0) and a log grid up to 1e-2,
#: which is 10% of the peak rate of a 1 rad step in the paper's ~10 s rise
STICK_BANDS_RAD_S: tuple[float, ...] = (0.0, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2)
DERIVATIVES: tuple[str, ...] = ("rate", "error")
V_LIMITS_V: tuple[float, ...] = (math.inf, 3000.0)
T_END_S = 150.0


@dataclass(frozen=True)
class Choice:
    """The discrete model choices the paper leaves open."""

    band_pct: int = 2
    derivative: str = "rate"
    sign: int = 1  # sign of K_s in V_cmd = ... - K_s*S
    v_limit_V: float = math.inf
    stick_band_rad_s: float = 0.0

    def options(self) -> dict:
        return {"derivative": self.derivative, "v_limit_V": self.v_limit_V,
                "stick_band_rad_s": self.stick_band_rad_s}

    def as_dict(self) -> dict:
        return {"band_pct": self.band_pct, "derivative": self.derivative, "sign": self.sign,
                "v_limit_V": "none" if math.isinf(self.v_limit_V) else self.v_limit_V,
                "stick_band_rad_s": self.stick_band_rad_s}


def settling_column(band_pct: int) -> str:
    return f"settling_time_{int(band_pct)}pct_s"


def case_frame(candidates: pd.DataFrame, base: Parameters, case: str, gains: np.ndarray) -> pd.DataFrame:
    """One row per candidate: the candidate's columns over ``base``, the case's multipliers,
    and ``K_s`` = ``gains`` (shape (n,))."""
    frame = candidates.copy()
    for name in ("K_V", "T_C", "T_DL", "T_S"):
        if name not in frame.columns:
            frame[name] = getattr(base, name)
    for name, mult in CASES[case].items():
        frame[name] = frame[name] * mult
    frame["K_s"] = gains
    return frame.reset_index(drop=True)


def case_metrics(candidates: pd.DataFrame, gains_w: np.ndarray, choice_options: Mapping, *,
                 cases: Sequence[str] = TABLE_CASES, base: Parameters | None = None,
                 t_end_s: float = T_END_S, stick_bands: np.ndarray | None = None
                 ) -> dict[tuple[str, str], pd.DataFrame]:
    """Metrics of every (case, feedback) for n candidates, in ONE batch call per distinct
    velocity band.

    ``candidates``: n rows of parameter symbols; ``gains_w``: (n,) effective K_s of the W
    runs (W/O runs use 0); ``stick_bands``: (n,) velocity band of each candidate, rad/s
    (None: ``choice_options``' own, one call). Returns {(case, "W" or "W/O"): metrics
    frame of n rows}.
    """
    base = load_preset("paper-fit") if base is None else base
    n = len(candidates)
    if stick_bands is not None:
        stick_bands = np.broadcast_to(np.asarray(stick_bands, dtype=float), (n,))
        parts: dict[tuple[str, str], list[pd.DataFrame]] = {}
        order = []
        for band in np.unique(stick_bands):
            rows = np.flatnonzero(stick_bands == band)
            order.append(rows)
            got = case_metrics(candidates.iloc[rows], np.asarray(gains_w)[rows],
                               {**dict(choice_options), "stick_band_rad_s": float(band)}, cases=cases, base=base,
                               t_end_s=t_end_s)
            for key, frame in got.items():
                parts.setdefault(key, []).append(frame)
        back = np.argsort(np.concatenate(order), kind="stable")
        return {key: pd.concat(frames, ignore_index=True).iloc[back].reset_index(drop=True)
                for key, frames in parts.items()}
    zero = np.zeros(n)
    frames, keys = [], []
    for case in cases:
        for fb, g in (("W", gains_w), ("W/O", zero)):
            frames.append(case_frame(candidates, base, case, g))
            keys.append((case, fb))
    big = pd.concat(frames, ignore_index=True)
    metrics = engine.simulate(big, preset=base, t_end_s=t_end_s, **dict(choice_options))
    return {key: metrics.iloc[i * n:(i + 1) * n].reset_index(drop=True) for i, key in enumerate(keys)}


def model_values(metrics: Mapping[tuple[str, str], pd.DataFrame], band_pct: np.ndarray | int,
                 t_end_s: float = T_END_S) -> np.ndarray:
    """(n, 20) model values in TARGETS order; ``band_pct`` scalar or (n,) of 2/5.
    An unsettled run's settling time is ``t_end_s``."""
    n = len(next(iter(metrics.values())))
    band = np.broadcast_to(np.asarray(band_pct), (n,))
    out = np.empty((n, len(TARGETS)))
    for j, (case, fb, metric) in enumerate(TARGETS):
        m = metrics[(case, fb)]
        if metric == "overshoot_pct":
            v = m["overshoot_pct"].to_numpy(dtype=float)
        else:
            v = np.where(band == 2, m["settling_time_2pct_s"].to_numpy(dtype=float),
                         m["settling_time_5pct_s"].to_numpy(dtype=float))
            v = np.where(np.isfinite(v), v, t_end_s)
        out[:, j] = np.where(np.isfinite(v), v, 1e3)  # a failed run: far from everything
    return out


def paper_values() -> np.ndarray:
    """(20,) the paper's numbers in TARGETS order."""
    return np.array([PAPER_TABLE[(c, f)][METRICS.index(m)] for c, f, m in TARGETS])


def normalized_residuals(values: np.ndarray) -> np.ndarray:
    """(model - paper) / tolerance, same shape as ``values`` (..., 20)."""
    tol = np.array([TOLERANCE[m] for _, _, m in TARGETS])
    return (values - paper_values()) / tol


def rms_of_values(values: np.ndarray) -> np.ndarray:
    """RMS of the normalized residuals, shape values.shape[:-1]."""
    r = normalized_residuals(values)
    return np.sqrt(np.mean(r * r, axis=-1))


def objective_of_values(values: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The fit's objective, shape values.shape[:-1]: the mean soft-L1 loss
    2*(sqrt(1 + r^2) - 1) of the normalized residuals r. Quadratic within a tolerance,
    linear beyond it, so that one number the model cannot reach (the 90 s) does not
    outweigh all the others, as it would in a least-squares (RMS) fit."""
    r = normalized_residuals(values)
    loss = 2.0 * (np.sqrt(1.0 + r * r) - 1.0)
    if weights is None:
        return np.mean(loss, axis=-1)
    return np.sum(loss * weights, axis=-1) / np.sum(weights)


def target_weights(exclude: Sequence[tuple[str, str, str]] = ()) -> np.ndarray:
    """(20,) 1 for every target, 0 for the (case, feedback, metric) in ``exclude``:
    for the conflict analysis (a fit that leaves a number out)."""
    w = np.ones(len(TARGETS))
    for t in exclude:
        if tuple(t) not in TARGETS:
            raise engine.ParameterError("exclude", f"unknown target {t!r}", "(case, feedback, metric) of TARGETS")
        w[TARGETS.index(tuple(t))] = 0.0
    return w


# ------------------------------------------------------------------- decision vector

def decode(x: np.ndarray, stick_bands: Sequence[float] = STICK_BANDS_RAD_S
           ) -> tuple[pd.DataFrame, np.ndarray, np.ndarray, np.ndarray]:
    """Decision matrix (n, 7): log10 of FIT_NAMES, then settling-band index, sign index,
    velocity-band index into ``stick_bands`` (n, 6 when there is only one band to choose).
    Returns (candidate parameter frame, effective gains (n,), band_pct (n,),
    stick_band_rad_s (n,))."""
    x = np.atleast_2d(x)
    p = {name: 10.0 ** x[:, j] for j, name in enumerate(FIT_NAMES)}
    k = len(FIT_NAMES)
    band = np.where(np.rint(x[:, k]) >= 1, 5, 2)
    sign = np.where(np.rint(x[:, k + 1]) >= 1, -1.0, 1.0)
    idx = (np.clip(np.rint(x[:, k + 2]).astype(int), 0, len(stick_bands) - 1) if x.shape[1] > k + 2
           else np.zeros(len(x), dtype=int))
    stick = np.asarray(stick_bands, dtype=float)[idx]
    gains = sign * p.pop("K_s_scale") * PAPER_GAIN
    frame = pd.DataFrame({**p, "R_M": np.full(len(x), R_M_FIXED), "L_M": np.full(len(x), L_M_FIXED)})
    return frame, gains, band, stick


def bounds(stick_bands: Sequence[float] = STICK_BANDS_RAD_S) -> list[tuple[float, float]]:
    extra = [(0, len(stick_bands) - 1)] if len(stick_bands) > 1 else []
    return [LOG10_BOUNDS[n] for n in FIT_NAMES] + [(0, 1), (0, 1)] + extra


@dataclass
class Fit:
    """The best candidate of one outer (derivative, voltage limit, exact or banded) search."""

    choice: Choice
    parameters: dict[str, float]
    K_s_scale: float
    objective: float  # objective_of_values, whichever objective the search minimized
    values: np.ndarray  # (20,) model values in TARGETS order
    evaluations: int
    seconds: float
    violation: float = math.nan  # acceptance_violation: 0 when every acceptance criterion is met

    @property
    def criteria_met(self) -> int:
        return sum(acceptance(self.values).values())


@dataclass
class CalibrationResult:
    best: Fit
    fits: list[Fit] = field(default_factory=list)
    seed: int = 0
    settings: dict = field(default_factory=dict)


def search(derivative: str, v_limit_V: float, *, seed: int, popsize: int = 12, maxiter: int = 40,
           base: Parameters | None = None, progress: Callable[[str], None] | None = None,
           exclude: Sequence[tuple[str, str, str]] = (), stick_bands: Sequence[float] = (0.0,),
           objective: str = "residuals", robust: bool = False) -> Fit:
    """Differential evolution over the continuous variables, settling band, sign and
    velocity band (one of ``stick_bands``) for one (derivative, voltage limit); the whole
    population is evaluated in one batch call per distinct velocity band.

    ``objective``: "residuals" (:func:`objective_of_values`) or "acceptance"
    (:func:`acceptance_violation` first, the residuals' objective as the tie-break)."""
    from scipy.optimize import differential_evolution

    if objective not in OBJECTIVES:
        raise engine.ParameterError("objective", f"got {objective!r}", " or ".join(OBJECTIVES))
    stick_bands = tuple(float(b) for b in stick_bands)
    base = load_preset("paper-fit") if base is None else base
    opts = {"derivative": derivative, "v_limit_V": v_limit_V}
    weights = target_weights(exclude)
    count = [0]
    t0 = time.perf_counter()

    def f(xt: np.ndarray) -> np.ndarray:
        x = xt.T
        frame, gains, band, stick = decode(x, stick_bands)
        vals = model_values(case_metrics(frame, gains, opts, base=base, stick_bands=stick), band)
        count[0] += len(x)
        return score(vals)

    def score(vals: np.ndarray) -> np.ndarray:
        loss = objective_of_values(vals, weights)
        return loss if objective == "residuals" else ACCEPTANCE_WEIGHT * acceptance_violation(vals) + loss

    def cb(xk, convergence=None):
        if progress is not None:
            progress(f"  {derivative}/{v_limit_V:g} V: {count[0]} candidates, {time.perf_counter() - t0:.0f} s")

    dims = bounds(stick_bands)
    res = differential_evolution(f, dims, seed=seed, popsize=popsize, maxiter=maxiter, tol=1e-6,
                                 integrality=[False] * len(FIT_NAMES) + [True] * (len(dims) - len(FIT_NAMES)),
                                 vectorized=True,
                                 updating="deferred", polish=False, init="sobol", callback=cb)
    x_best = res.x
    if robust:
        x_best = robust_member(res.population, res.population_energies, stick_bands, opts, base)
    frame, gains, band, stick = decode(x_best, stick_bands)
    params = {k: float(frame[k].iloc[0]) for k in frame.columns}
    choice = Choice(band_pct=int(band[0]), derivative=derivative, sign=int(np.sign(gains[0])),
                    v_limit_V=v_limit_V, stick_band_rad_s=float(stick[0]))
    params["K_s"] = float(gains[0])
    vals = evaluate(params, choice, base=base)
    return Fit(choice=choice, parameters=params, K_s_scale=abs(float(gains[0])) / PAPER_GAIN,
               objective=float(objective_of_values(vals, weights)),
               violation=float(acceptance_violation(vals[None, :])[0]), values=vals, evaluations=count[0],
               seconds=time.perf_counter() - t0)


#: the relative move of each fitted constant in the robustness check (issue 11 item 4)
ROBUST_CHANGE = 0.01
#: how many of the final population's best members the robustness check examines
ROBUST_KEEP = 8


def criteria_under_moves(x: np.ndarray, stick_bands: Sequence[float], options: Mapping, base: Parameters
                         ) -> np.ndarray:
    """Criteria met (of 4) by decision vector ``x`` and by ``x`` with each FIT_NAMES
    constant moved by -ROBUST_CHANGE and +ROBUST_CHANGE, shape (1 + 2*len(FIT_NAMES),),
    the unmoved first; one batch call."""
    rows = [np.array(x, dtype=float)]
    for j in range(len(FIT_NAMES)):
        for f in (1.0 - ROBUST_CHANGE, 1.0 + ROBUST_CHANGE):
            xm = np.array(x, dtype=float)
            xm[j] += math.log10(f)  # the continuous variables are log10 of the constants
            rows.append(xm)
    frame, gains, band, stick = decode(np.array(rows), stick_bands)
    vals = model_values(case_metrics(frame, gains, options, base=base, stick_bands=stick), band)
    return np.array([sum(acceptance(v).values()) for v in vals])


def robust_member(population: np.ndarray, energies: np.ndarray, stick_bands: Sequence[float], options: Mapping,
                  base: Parameters) -> np.ndarray:
    """Among the final population's ROBUST_KEEP best members, the one whose worst ±1 % move
    of a fitted constant keeps the most acceptance criteria (ties: the better objective).
    A member that meets all four under every move therefore wins over a better-scoring one
    that loses a criterion at some move: fragile optima are rejected."""
    order = np.argsort(np.asarray(energies))[:ROBUST_KEEP]
    keys = [(-int(criteria_under_moves(population[i], stick_bands, options, base).min()), rank)
            for rank, i in enumerate(order)]
    return population[order[min(range(len(order)), key=lambda k: keys[k])]]


def evaluate(parameters: Mapping[str, float], choice: Choice, *, base: Parameters | None = None,
             t_end_s: float = T_END_S) -> np.ndarray:
    """(20,) model values in TARGETS order for one parameter set (K_s is the W gain)."""
    base = load_preset("paper-fit") if base is None else base
    p = dict(parameters)
    gain = float(p.pop("K_s"))
    frame = pd.DataFrame({k: [v] for k, v in p.items()})
    return model_values(case_metrics(frame, np.array([gain]), choice.options(), base=base, t_end_s=t_end_s),
                        choice.band_pct, t_end_s)[0]


#: Outer choices whose objectives differ by less than this fraction are tied: reruns with
#: another population size move an optimum by about that much (2.040 and 2.055 for the
#: same rate/none choice), so the optimizer cannot rank them.
TIE_FRACTION = 0.01


def choose(fits: Sequence[Fit]) -> Fit:
    """The fit to publish.

    1. Only fits that meet the most acceptance criteria compete.
    2. Among them, a velocity band (stick_band_rad_s > 0) is adopted only if no fit of the
       exact model is left: exact closed-loop sensitivities, and so ``engine.predict`` and
       ``gimbal-mc validity``, need the exact model, so a band has to earn its place by
       meeting more of the paper than the exact model can.
    3. The best objective; among those within TIE_FRACTION of it, the simpler controller
       (derivative on rate, no voltage limit) wins the tie.

    The published choice becomes the preset's ``[options]``, which are SimOptions'
    defaults (engine.params.calibrated_model_options): every command runs it."""
    most = max(f.criteria_met for f in fits)
    fits = [f for f in fits if f.criteria_met == most]
    exact = [f for f in fits if f.choice.stick_band_rad_s == 0.0]
    fits = exact or fits
    best = min(fits, key=lambda f: f.objective)
    for f in fits:
        if (f.choice.derivative == "rate" and math.isinf(f.choice.v_limit_V)
                and f.objective <= best.objective * (1.0 + TIE_FRACTION)):
            return f
    return best


#: the two stick-slip models searched as outer choices: the exact model, and a velocity
#: band chosen by the search from STICK_BANDS_RAD_S[1:]
STICK_MODELS: dict[str, tuple[float, ...]] = {"exact": (0.0,), "band": STICK_BANDS_RAD_S[1:]}


def calibrate(seed: int = 0, *, popsize: int = 12, maxiter: int = 40,
              derivatives: Sequence[str] = DERIVATIVES, v_limits_V: Sequence[float] = V_LIMITS_V,
              stick_models: Sequence[str] = tuple(STICK_MODELS), objective: str = "residuals",
              progress: Callable[[str], None] | None = None, robust: bool = False) -> CalibrationResult:
    """Outer loop over (stick-slip model, derivative, voltage limit), inner differential
    evolution seeded with ``seed + k`` for the k-th outer combination (the exact model's
    combinations first, so their seeds do not depend on whether bands are searched);
    :func:`choose` picks the fit to publish."""
    for m in stick_models:
        if m not in STICK_MODELS:
            raise engine.ParameterError("stick_models", f"got {m!r}", " or ".join(STICK_MODELS))
    base = load_preset("paper-fit")
    fits = []
    k = 0
    for m in stick_models:
        for d in derivatives:
            for v in v_limits_V:
                fit = search(d, float(v), seed=seed + k, popsize=popsize, maxiter=maxiter, base=base,
                             progress=progress, stick_bands=STICK_MODELS[m], objective=objective, robust=robust)
                fits.append(fit)
                if progress is not None:
                    progress(f"{m}, {d}, v_limit {v:g} V: objective {fit.objective:.3f}, acceptance violation "
                             f"{fit.violation:.3f} ({fit.criteria_met} of 4 met), band {fit.choice.band_pct}%, "
                             f"stick band {fit.choice.stick_band_rad_s:g} rad/s, sign {fit.choice.sign:+d}, "
                             f"K_s scale {fit.K_s_scale:.4g}, {fit.seconds:.0f} s")
                k += 1
    best = choose(fits)
    return CalibrationResult(best=best, fits=fits, seed=seed,
                             settings={"popsize": popsize, "maxiter": maxiter, "derivatives": list(derivatives),
                                       "v_limits_V": [("none" if math.isinf(v) else v) for v in v_limits_V],
                                       "stick_models": list(stick_models), "objective": objective,
                                       "robust": bool(robust)})


def fit_key(fit: Fit) -> str:
    """A fit's outer choice as a name: ``{derivative}_{limit}``, plus ``_band`` for a banded model."""
    c = fit.choice
    key = f"{c.derivative}_{'none' if math.isinf(c.v_limit_V) else int(c.v_limit_V)}"
    return key if c.stick_band_rad_s == 0.0 else key + "_band"


# ---------------------------------------------------------------------- the preset file

def acceptance(values: np.ndarray) -> dict[str, bool]:
    """The issue's acceptance criteria on (20,) model values in TARGETS order."""
    v = {t: values[i] for i, t in enumerate(TARGETS)}
    out = {}
    out["nominal within 1.5 pp and 3.5 s"] = all(
        abs(v[("nominal", f, "overshoot_pct")] - PAPER_TABLE[("nominal", f)][0]) <= 1.5
        and abs(v[("nominal", f, "settling_time_s")] - PAPER_TABLE[("nominal", f)][1]) <= 3.5 for f in FEEDBACK)
    order = True
    for c in TABLE_CASES:
        w, wo = v[(c, "W", "settling_time_s")], v[(c, "W/O", "settling_time_s")]
        order &= (abs(w - wo) <= 2.0) if c == "T_C+20%" else (w < wo)
    out["W settles before W/O (T_C+20%: within 2 s)"] = bool(order)
    out["T_C-20%: W/O settling >= 1.5 x W"] = bool(
        v[("T_C-20%", "W/O", "settling_time_s")] >= 1.5 * v[("T_C-20%", "W", "settling_time_s")])
    out["W overshoot <= W/O + 1 pp"] = all(
        v[(c, "W", "overshoot_pct")] <= v[(c, "W/O", "overshoot_pct")] + 1.0 for c in TABLE_CASES)
    return out


OBJECTIVES: tuple[str, ...] = ("residuals", "acceptance")
#: weight of the acceptance violation over the residuals' objective in objective="acceptance"
ACCEPTANCE_WEIGHT = 10.0


def acceptance_violation(values: np.ndarray) -> np.ndarray:
    """How far (n, 20) model values are from meeting :func:`acceptance`, shape (n,): the
    sum of hinge losses, each in units of its tolerance (1.5 pp, 3.5 s); 0 when all four
    criteria are met (W < W/O is met at W = W/O here)."""
    values = np.atleast_2d(values)
    v = {t: values[:, i] for i, t in enumerate(TARGETS)}
    os_tol, ts_tol = TOLERANCE["overshoot_pct"], TOLERANCE["settling_time_s"]
    total = np.zeros(len(values))
    for f in FEEDBACK:
        paper_os, paper_ts = PAPER_TABLE[("nominal", f)]
        total += np.maximum(0.0, np.abs(v[("nominal", f, "overshoot_pct")] - paper_os) - 1.5) / os_tol
        total += np.maximum(0.0, np.abs(v[("nominal", f, "settling_time_s")] - paper_ts) - 3.5) / ts_tol
    for c in TABLE_CASES:
        w, wo = v[(c, "W", "settling_time_s")], v[(c, "W/O", "settling_time_s")]
        total += (np.maximum(0.0, np.abs(w - wo) - 2.0) if c == "T_C+20%" else np.maximum(0.0, w - wo)) / ts_tol
        total += np.maximum(0.0, v[(c, "W", "overshoot_pct")] - v[(c, "W/O", "overshoot_pct")] - 1.0) / os_tol
    total += np.maximum(0.0, 1.5 * v[("T_C-20%", "W", "settling_time_s")]
                        - v[("T_C-20%", "W/O", "settling_time_s")]) / ts_tol
    return total


def preset_text(result: CalibrationResult, command: str = "gimbal-mc calibrate") -> str:
    """The `paper` preset's TOML text: parameters, options and provenance with residuals
    (written by tomli-w; the comments a TOML writer cannot place go in the header, and the
    parameters' units in a [units] table)."""
    import tomli_w

    base = load_preset("paper-fit")
    fit = result.best
    params = base.as_dict()
    params.update({k: fit.parameters[k] for k in ("R_M", "L_M", "K_BEMF", "K_T", "J_A", "K_s")})
    res = fit.values - paper_values()
    header = [
        "# The `paper-fit` preset (alias `paper`): Space Station Freedom beta gimbal, \"Space Station",
        "# Freedom beta gimbal control via sensitivity models\" (see shared/paper/). EFFECTIVE constants:",
        "# they reproduce the paper's tables, not a buildable plant (docs/CALIBRATION.md, \"paper-fit:",
        "# the effective fit\": a freed K_BEMF, the ideal derivative's impulse, no bus or current limit,",
        "# an inertia far below an array wing's). The physical preset is `ssf`.",
        "#",
        "# Friction and PID gains are the paper's. R_M and L_M are fixed (only K_T/R_M and L_M/R_M",
        "# matter, and L_M/R_M = 1 ms is not identifiable); K_BEMF, K_T, J_A, the effective gain K_s and the",
        "# discrete options below are FITTED to the paper's two tables by",
        f"# `{command}` (jobs/studies/calibration.py, docs/CALIBRATION.md). Written by that command.",
        "#",
        "# [options] are the SimOptions of the paper's experiments; settling_band_pct picks",
        "# settling_time_{2,5}pct_s. [provenance.searched_detail]: per outer choice, the velocity band",
        "# it chose (rad/s), its acceptance violation (0 = all four criteria met) and how many of the",
        "# four criteria it meets. [[provenance.residuals]]: one row per number of the paper's tables.",
        "",
    ]
    provenance = {
        "status": "calibrated",
        "command": command,
        "seed": int(result.seed),
        "objective": "mean over the 20 table numbers of 2*(sqrt(1 + r^2) - 1), r = (model - paper) / tolerance; "
                     "tolerance 1.5 pp overshoot, 3.5 s settling; unsettled = settling at t_end_s",
        "objective_value": float(fit.objective),
        "searched_for": str(result.settings.get("objective", "residuals")),
        "acceptance_violation": float(fit.violation),
        "rms_normalized": float(rms_of_values(fit.values)),
        "t_end_s": float(T_END_S),
        "popsize": int(result.settings.get("popsize")),
        "maxiter": int(result.settings.get("maxiter")),
        "paper_gain": float(PAPER_GAIN),
        "K_s_scale": float(fit.K_s_scale),
        "K_s_note": "K_s = sign * K_s_scale * paper_gain: the gain of 50 in its printed units has no measurable "
                    "effect (docs/CALIBRATION.md)",
        "rms_overshoot_pct": float(np.sqrt(np.mean(res[0::2] ** 2))),
        "rms_settling_time_s": float(np.sqrt(np.mean(res[1::2] ** 2))),
        "acceptance": {k: bool(ok) for k, ok in acceptance(fit.values).items()},
        "searched": {fit_key(f): float(f.objective) for f in result.fits},
        "searched_detail": {fit_key(f): {"stick_band_rad_s": float(f.choice.stick_band_rad_s),
                                         "violation": float(f.violation), "criteria_met": int(f.criteria_met)}
                            for f in result.fits},
        "residuals": [{"case": case, "feedback": fb, "metric": metric, "paper": float(paper), "model": float(model),
                       "residual": float(model - paper)}
                      for (case, fb, metric), model, paper in zip(TARGETS, fit.values, paper_values())],
    }
    options = {"settling_band_pct": int(fit.choice.band_pct), "derivative": str(fit.choice.derivative),
               "v_limit_V": float(fit.choice.v_limit_V), "stick_band_rad_s": float(fit.choice.stick_band_rad_s)}
    doc = {"provenance": provenance, "options": options,
           # the fit chooses K_BEMF apart from K_T: freed, not energy-consistent (engine.params)
           "parameters": {**{name: float(params[name]) for name in engine.PARAMETER_NAMES}, "K_BEMF_free": True},
           "units": {s.symbol: s.unit for s in engine.params.PARAMETER_SPECS if s.unit}}
    return "\n".join(header) + tomli_w.dumps(doc)


def preset_options(doc: Mapping | None = None) -> tuple[Choice, dict]:
    """(Choice, SimOptions kwargs) of the preset document's [options] table."""
    doc = engine.preset_document("paper-fit") if doc is None else doc
    params = doc["parameters"]
    options = engine.params.model_options(doc)
    choice = Choice(band_pct=int(doc.get("options", {}).get("settling_band_pct", 2)),
                    sign=1 if params.get("K_s", 0.0) >= 0 else -1,
                    **{k: options[k] for k in ("derivative", "v_limit_V", "stick_band_rad_s")})
    # every model choice of the preset (a current limit, a filter, the anti-windup time too),
    # not only the three paper-fit's search chooses
    return choice, options


def preset_residuals(doc: Mapping | None = None) -> tuple[np.ndarray, float]:
    """Recompute the preset's (20,) model - paper residuals and objective from its own
    parameters and options (the check that the published residuals are reproducible)."""
    doc = engine.preset_document("paper-fit") if doc is None else doc
    choice, options = preset_options(doc)
    p = engine.params.preset_parameters(doc)
    frame = pd.DataFrame({k: [getattr(p, k)] for k in ("R_M", "L_M", "K_BEMF", "K_T", "J_A")})
    values = model_values(case_metrics(frame, np.array([p.K_s]), options, base=p), choice.band_pct)[0]
    return values - paper_values(), float(objective_of_values(values))


def result_table(values: np.ndarray) -> pd.DataFrame:
    """Long table: case, feedback, metric, paper, model, residual, tolerance."""
    rows = []
    for (case, fb, metric), model, paper in zip(TARGETS, values, paper_values()):
        rows.append({"case": case, "feedback": fb, "metric": metric, "paper": paper, "model": float(model),
                     "residual": float(model - paper), "tolerance": TOLERANCE[metric]})
    return pd.DataFrame(rows)
