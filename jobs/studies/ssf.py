"""Calibration of the physical `ssf` preset against the paper's tables (docs/CALIBRATION.md).

Unlike paper-fit (jobs/studies/calibration.py), every constant here is held to a range a
hardware designer could defend:

* the motor is energy-consistent by construction: K_BEMF = 0.112985*K_T (K_T is the
  torque constant at the gimbal, a gear ratio included: a gear scales K_T and K_BEMF alike);
* the drive is limited: a bus of 120-160 V (SSF's secondary and primary distribution
  voltages) and a current limit;
* the derivative is filtered (Kd*s/(1 + s/N)) and the integrator has back-calculation
  anti-windup: both are what a digital controller would run;
* J_A lies in the range derived from the array's size in docs/CALIBRATION.md;
* the motor must be able to break static friction away with margin:
  K_T*min(i_limit_A, v_limit_V/R_M) >= STALL_MARGIN*T_S at T_S + 25 %.

The paper's PID gains and friction values are kept. The objective is the acceptance
objective of paper-fit (criteria first, the 20 residuals as tie-break). Robustness
(issue 11 item 4): the best candidates of the final population are re-evaluated with each
fitted constant moved by +-1 %, and a candidate that loses a criterion under any of these
is rejected in favour of one that does not (:func:`robust_choice`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from gimbal_mc.engine.params import K_BEMF_PER_K_T, load_preset
from gimbal_mc.jobs.studies import calibration as cal

#: SSF's secondary (120 V) and primary (160 V) DC distribution voltages
BUS_RANGE_V = (120.0, 160.0)
#: the electrical time constant L_M/R_M, s (not identifiable from the tables, see paper-fit)
L_OVER_R_S = 1e-3
#: J_A range, in-lbf-s^2, derived in docs/CALIBRATION.md ("The inertia of an SSF array
#: wing"): two 4.7 m x 32.6 m blankets at 0.8-2.0 kg/m^2, inner edges 0.3-1.0 m off the mast
J_A_RANGE = (1.9e4, 7.1e4)
#: the drive must produce this multiple of the highest T_S of the experiments (T_S + 25 %)
STALL_MARGIN = 1.5
T_S_HIGH_FACTOR = 1.25
#: continuous decision variables and their bounds; log10 where the name says so
BOUNDS: dict[str, tuple[float, float]] = {
    "log10_K_T": (-0.3, 3.6),         # in-lbf/A at the gimbal: 0.5 to 4000 (a motor's 0.5-5 x a gear 1-1000)
    "log10_R_M": (-0.5, 1.5),         # ohm
    "J_A": J_A_RANGE,                 # in-lbf-s^2
    "v_limit_V": BUS_RANGE_V,
    "log10_i_limit_A": (-0.3, 1.3),   # A: 0.5 to 20
    "log10_N": (0.0, 2.0),            # 1/s: derivative filter 1 to 100 (tau_d 1 s to 10 ms)
    "log10_T_t": (0.0, 2.0),          # s: back-calculation time 1 to 100
    "log10_K_s_scale": (-1.0, 7.0),
}
VARIABLES = tuple(BOUNDS)
#: the fitted constants a robustness check moves by +-1 % (the physical values, not their logs)
ROBUST_NAMES = ("K_T", "R_M", "J_A", "v_limit_V", "i_limit_A", "derivative_filter_N", "anti_windup_time_s", "K_s")
STICK_BANDS = cal.STICK_BANDS_RAD_S
PERTURBATION = 0.01


@dataclass(frozen=True)
class Candidate:
    """One physical plant and controller: parameters (a K_s with its sign) and options."""

    K_T: float
    R_M: float
    J_A: float
    v_limit_V: float
    i_limit_A: float
    derivative_filter_N: float
    anti_windup_time_s: float
    K_s: float
    derivative: str
    stick_band_rad_s: float
    band_pct: int = 2

    def parameters(self) -> dict[str, float]:
        return {"K_T": self.K_T, "K_BEMF": K_BEMF_PER_K_T * self.K_T, "R_M": self.R_M,
                "L_M": L_OVER_R_S * self.R_M, "J_A": self.J_A}

    def options(self) -> dict:
        return {"derivative": self.derivative, "v_limit_V": self.v_limit_V, "i_limit_A": self.i_limit_A,
                "derivative_filter_N": self.derivative_filter_N, "anti_windup_time_s": self.anti_windup_time_s,
                "stick_band_rad_s": self.stick_band_rad_s}

    def stall_torque(self) -> float:
        """K_T*min(i_limit_A, v_limit_V/R_M): the most torque the drive gives at rest, in-lbf."""
        return self.K_T * min(self.i_limit_A, self.v_limit_V / self.R_M)

    def moved(self, name: str, factor: float) -> "Candidate":
        return Candidate(**{**self.__dict__, name: getattr(self, name) * factor})


def decode(x: np.ndarray, derivative: str) -> Candidate:
    """A decision vector: VARIABLES, then the sign index, the velocity-band index and the settling band index."""
    v = dict(zip(VARIABLES, x[:len(VARIABLES)]))
    k = len(VARIABLES)
    sign = -1.0 if np.rint(x[k]) >= 1 else 1.0
    band = STICK_BANDS[int(np.clip(np.rint(x[k + 1]), 0, len(STICK_BANDS) - 1))]
    band_pct = 5 if np.rint(x[k + 2]) >= 1 else 2
    return Candidate(K_T=10.0 ** v["log10_K_T"], R_M=10.0 ** v["log10_R_M"], J_A=float(v["J_A"]),
                     v_limit_V=float(v["v_limit_V"]), i_limit_A=10.0 ** v["log10_i_limit_A"],
                     derivative_filter_N=10.0 ** v["log10_N"], anti_windup_time_s=10.0 ** v["log10_T_t"],
                     K_s=sign * 10.0 ** v["log10_K_s_scale"] * cal.PAPER_GAIN, derivative=derivative,
                     stick_band_rad_s=float(band), band_pct=band_pct)


def evaluate(c: Candidate, base=None) -> np.ndarray:
    """(20,) model values in calibration.TARGETS order."""
    base = load_preset("ssf") if base is None else base
    frame = pd.DataFrame({k: [v] for k, v in c.parameters().items()})
    m = cal.case_metrics(frame, np.array([c.K_s]), c.options(), base=base)
    return cal.model_values(m, c.band_pct)[0]


def stall_violation(c: Candidate, base) -> float:
    """Hinge on the stall-torque requirement, in units of T_S (0 when met)."""
    need = STALL_MARGIN * T_S_HIGH_FACTOR * base.T_S
    return max(0.0, need - c.stall_torque()) / base.T_S


def score(values: np.ndarray, c: Candidate, base) -> float:
    """The acceptance objective (calibration.acceptance_violation x 10 + the soft-L1 residual
    loss) plus the stall requirement, weighted like a criterion."""
    v = values[None, :]
    return float(cal.ACCEPTANCE_WEIGHT * (cal.acceptance_violation(v)[0] + stall_violation(c, base))
                 + cal.objective_of_values(v)[0])


@dataclass
class Robustness:
    """Each fitted constant moved by +-1 %: criteria met, and the T_C+-20 % settling times."""

    rows: list[dict] = field(default_factory=list)

    @property
    def min_criteria(self) -> int:
        return min(r["criteria_met"] for r in self.rows)

    def frame(self) -> pd.DataFrame:
        return pd.DataFrame(self.rows)


def robustness(c: Candidate, base) -> Robustness:
    rows = []
    for name in (None, *ROBUST_NAMES):
        for f in ((1.0,) if name is None else (1.0 - PERTURBATION, 1.0 + PERTURBATION)):
            cc = c if name is None else c.moved(name, f)
            vals = evaluate(cc, base)
            acc = cal.acceptance(vals)
            rows.append({"moved": "none" if name is None else f"{name} {'-' if f < 1 else '+'}1%",
                         "criteria_met": int(sum(acc.values())), "lost": "; ".join(k for k, ok in acc.items() if not ok),
                         "objective": float(cal.objective_of_values(vals[None, :])[0]),
                         "stall_ok": stall_violation(cc, base) == 0.0})
    return Robustness(rows)


@dataclass
class SsfFit:
    candidate: Candidate
    values: np.ndarray
    score: float
    robustness: Robustness
    evaluations: int
    seconds: float
    searched: dict = field(default_factory=dict)

    @property
    def criteria_met(self) -> int:
        return int(sum(cal.acceptance(self.values).values()))


def robust_choice(ranked: Sequence[Candidate], base, keep: int = 6) -> tuple[Candidate, Robustness]:
    """Among the ``keep`` best candidates, the one whose worst ±1 % move keeps the most
    acceptance criteria with the stall margin intact (ties: the better score), as
    calibration.robust_member does for paper-fit."""
    scored = []
    for rank, c in enumerate(ranked[:keep]):
        r = robustness(c, base)
        worst = min(row["criteria_met"] if row["stall_ok"] else -1 for row in r.rows)
        scored.append(((-worst, rank), c, r))
    _, c, r = min(scored, key=lambda t: t[0])
    return c, r


def calibrate(seed: int = 0, *, popsize: int = 8, maxiter: int = 40, derivatives: Sequence[str] = ("rate", "error"),
              progress: Callable[[str], None] | None = None) -> SsfFit:
    """Differential evolution per derivative placement (seed + k for the k-th), then the
    robust choice among the best of all final populations."""
    from scipy.optimize import differential_evolution

    base = load_preset("ssf")
    bounds = [BOUNDS[v] for v in VARIABLES] + [(0, 1), (0, len(STICK_BANDS) - 1), (0, 1)]
    integrality = [False] * len(VARIABLES) + [True, True, True]
    pool: list[tuple[float, Candidate]] = []
    searched = {}
    count = [0]
    t0 = time.perf_counter()
    for k, derivative in enumerate(derivatives):
        def f(x, derivative=derivative):
            c = decode(x, derivative)
            count[0] += 1
            return score(evaluate(c, base), c, base)

        def cb(xk, convergence=None):
            if progress is not None:
                progress(f"  {derivative}: {count[0]} candidates, {time.perf_counter() - t0:.0f} s")

        res = differential_evolution(f, bounds, seed=seed + k, popsize=popsize, maxiter=maxiter, tol=1e-6,
                                     integrality=integrality, polish=False, init="sobol", callback=cb)
        energies = np.asarray(res.population_energies)
        for j in np.argsort(energies)[:8]:
            pool.append((float(energies[j]), decode(res.population[j], derivative)))
        searched[derivative] = float(res.fun)
        if progress is not None:
            progress(f"{derivative}: best score {res.fun:.3f}")
    pool.sort(key=lambda t: t[0])
    chosen, rob = robust_choice([c for _, c in pool], base)
    vals = evaluate(chosen, base)
    return SsfFit(candidate=chosen, values=vals, score=score(vals, chosen, base), robustness=rob,
                  evaluations=count[0], seconds=time.perf_counter() - t0, searched=searched)


def preset_text(fit: SsfFit, command: str) -> str:
    """The `ssf` preset's TOML: [parameters] (K_BEMF derived from K_T, not stated),
    [options], [provenance] with residuals, acceptance, the robustness table and the
    physical ranges the search was held to."""
    import tomli_w

    from gimbal_mc import engine

    base = load_preset("ssf")
    c = fit.candidate
    params = {**base.as_dict(), **c.parameters(), "K_s": c.K_s}
    params.pop("K_BEMF")  # derived: 0.112985*K_T (engine.params.preset_parameters)
    header = [
        "# The `ssf` preset: a physical Space Station Freedom beta gimbal (docs/CALIBRATION.md).",
        "# Friction and PID gains are the paper's; the motor is energy-consistent (K_BEMF = 0.112985*K_T,",
        "# derived, so not stated), the drive has a 120-160 V bus and a current limit, the derivative is",
        "# filtered and J_A lies in the range derived from the array's size. K_T, R_M, J_A, the bus, the",
        "# current limit, the filter, the anti-windup time and K_s are FITTED to the paper's tables within",
        f"# those ranges by `{command}` (jobs/studies/ssf.py). Written by that command.",
        "",
    ]
    res = fit.values - cal.paper_values()
    provenance = {
        "status": "calibrated",
        "command": command,
        "objective": "acceptance: 10 x (acceptance violation + stall-torque violation) + mean soft-L1 of the residuals",
        "score": float(fit.score),
        "objective_value": float(cal.objective_of_values(fit.values[None, :])[0]),
        "acceptance_violation": float(cal.acceptance_violation(fit.values[None, :])[0]),
        "rms_normalized": float(cal.rms_of_values(fit.values)),
        "rms_overshoot_pct": float(np.sqrt(np.mean(res[0::2] ** 2))),
        "rms_settling_time_s": float(np.sqrt(np.mean(res[1::2] ** 2))),
        "stall_torque_inlbf": float(c.stall_torque()),
        "evaluations": int(fit.evaluations),
        "searched": fit.searched,
        "ranges": {"K_T_inlbf_per_A": [10.0 ** b for b in BOUNDS["log10_K_T"]],
                   "R_M_ohm": [10.0 ** b for b in BOUNDS["log10_R_M"]], "J_A_inlbf_s2": list(J_A_RANGE),
                   "v_limit_V": list(BUS_RANGE_V), "i_limit_A": [10.0 ** b for b in BOUNDS["log10_i_limit_A"]],
                   "derivative_filter_N_per_s": [10.0 ** b for b in BOUNDS["log10_N"]],
                   "anti_windup_time_s": [10.0 ** b for b in BOUNDS["log10_T_t"]],
                   "L_M_over_R_M_s": L_OVER_R_S,
                   "stall_torque_min_inlbf": STALL_MARGIN * T_S_HIGH_FACTOR * base.T_S},
        "acceptance": {k: bool(ok) for k, ok in cal.acceptance(fit.values).items()},
        "robustness": fit.robustness.rows,
        "residuals": [{"case": case, "feedback": fb, "metric": metric, "paper": float(paper), "model": float(model),
                       "residual": float(model - paper)}
                      for (case, fb, metric), model, paper in zip(cal.TARGETS, fit.values, cal.paper_values())],
    }
    options = {"settling_band_pct": int(c.band_pct), **{k: (float(v) if not isinstance(v, str) else v)
                                                         for k, v in c.options().items()}}
    doc = {"provenance": provenance, "options": options,
           "parameters": {name: float(params[name]) for name in engine.PARAMETER_NAMES if name != "K_BEMF"},
           "units": {s.symbol: s.unit for s in engine.params.PARAMETER_SPECS if s.unit}}
    return "\n".join(header) + tomli_w.dumps(doc)


#: torque per volt K_T/R_M (in-lbf/V) of the authority scan: from a drive that cannot break
#: T_S away at 160 V (0.075) to one 130 times stronger
AUTHORITY_K_T_OVER_R_M = (0.075, 0.15, 0.3, 1.0, 3.0, 10.0)


def authority_scan(preset: str = "ssf", k_t_over_r_m: Sequence[float] = AUTHORITY_K_T_OVER_R_M,
                   inertias: Sequence[float] = J_A_RANGE, bus_V: float = BUS_RANGE_V[1],
                   R_M: float = 10.0) -> pd.DataFrame:
    """Why no physical plant reproduces the tables: the W/O step response and its friction
    sensitivity against the drive's torque per volt K_T/R_M, at both ends of the J_A range,
    on the most favourable bus (160 V, no current limit) and the preset's other options.

    One row per (J_A, K_T/R_M): ``stall_torque_inlbf`` (K_T/R_M x bus), nominal
    ``overshoot_pct`` and ``settling_s`` (the preset's band; NaN: not settled in the
    horizon), and the settling change at T_C +20 %, T_C -20 % and K_V -20 % (s; the paper:
    -5, +55 and +7 s). Where friction moves the settling time the drive is too weak to
    settle a 1 rad step within the tables' 30-40 s, and where it settles in time friction
    moves it by a fraction of a second.
    """
    from gimbal_mc.jobs.studies import paper

    base, options, band = paper.preset_setup(preset)
    opts = {**options, "v_limit_V": float(bus_V), "i_limit_A": math.inf}
    cases = ("nominal", "T_C+20%", "T_C-20%", "K_V-20%")
    col = cal.settling_column(band)
    rows = []
    for J in inertias:
        for ratio in k_t_over_r_m:
            k_t = ratio * R_M
            frame = pd.DataFrame({"K_T": [k_t], "K_BEMF": [K_BEMF_PER_K_T * k_t], "R_M": [R_M],
                                  "L_M": [L_OVER_R_S * R_M], "J_A": [float(J)]})
            m = cal.case_metrics(frame, np.array([0.0]), opts, base=base, cases=cases)
            ts = {c: float(m[(c, "W/O")][col].iloc[0]) for c in cases}
            rows.append({"J_A_inlbf_s2": float(J), "K_T_over_R_M_inlbf_per_V": float(ratio),
                         "stall_torque_inlbf": float(ratio * bus_V),
                         "overshoot_pct": float(m[("nominal", "W/O")]["overshoot_pct"].iloc[0]),
                         "settling_s": ts["nominal"],
                         "T_C+20%_change_s": ts["T_C+20%"] - ts["nominal"],
                         "T_C-20%_change_s": ts["T_C-20%"] - ts["nominal"],
                         "K_V-20%_change_s": ts["K_V-20%"] - ts["nominal"]})
    return pd.DataFrame(rows)
