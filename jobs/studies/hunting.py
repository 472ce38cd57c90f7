"""The hunting case: where the `paper` preset's model settles late through repeated stick-slip.

The paper's T_C -20 % W/O case settles in 90 s; the calibrated preset gives 35.4 s, by a
few sticks creeping in from one side. Hunting is a different mechanism: after the first
overshoot the gimbal sticks, the integrator winds up until the drive torque reaches T_S,
and the breakaway (the torque excess T_S - T_C released at once) carries the gimbal across
the target to stick on the other side, again and again. Its 2 % settling time is late
because those excursions keep leaving the band, not because one stick lasts long.

* :func:`stick_sequence` -- the sticks of one run from its stuck grid points.
* :func:`hunting_row` -- one run's metrics and hunting classification, on the fast engine
  or the reference model (scipy Radau, rtol 1e-10).
* :func:`search` -- a grid over the integrator gain factor and the T_S/T_C ratio at T_C -20 %
  W/O (the preset's model otherwise), plus one-direction scans (Ki alone, T_C alone, T_S/T_C
  alone, the velocity band, the derivative placement) from the T_C -20 % case.
* :func:`boundary` -- per T_S/T_C ratio, the smallest Ki factor that hunts.
* :func:`hunting_case` -- the case the search picks (rule in its docstring).
* :func:`hunting_table` -- the search, the case on both models, and a K_s sweep: the table
  ``gimbal-mc paper`` writes as ``hunting.parquet``.
* :func:`feedback_verdict` / :func:`hunting_lines` -- the sentence "does feedback cure it",
  computed from the table, and the lines the CLI prints.

All functions are pure functions of the preset and their arguments (no files).
"""

from __future__ import annotations

import math
from pathlib import Path
from collections.abc import Sequence

import numpy as np
import pandas as pd

from gimbal_mc import engine
from gimbal_mc.engine.reference import reference_run
from gimbal_mc.jobs.studies import calibration as cal
from gimbal_mc.jobs.studies import paper

#: the paper's T_C -20 % W/O settling time (s): "about 90 s or more" is the target
HUNT_SETTLING_S = 90.0
#: sticks after the first overshoot, before settling, that make it "repeated" stick-slip
HUNT_MIN_STICKS = 3
#: a run whose longest stick before settling exceeds this fraction of its settling time
#: is late through one long stick, not through hunting
LONG_STICK_FRACTION = 0.5
#: the T_C -20 % case of the paper's table
T_C_FACTOR = 0.8
#: search grid: Ki multiplied by 2**(k/2), k = 0..8 (1 to 16), and T_S/T_C from the
#: preset's 2.5 at T_C -20 % (T_S = 12, T_C = 4.8) to 12.5
KI_FACTORS: tuple[float, ...] = tuple(float(2.0 ** (k / 2)) for k in range(9))
TS_RATIOS: tuple[float, ...] = tuple(float(x) for x in np.arange(2.5, 12.51, 1.25))
#: a hunting case whose nearest stuck angle is closer than this to the band edge (rad) is
#: a knife edge, and the search does not pick it
MIN_PICK_MARGIN_RAD = 1e-4
#: the K_s sweep: multiples of the preset's K_s (both signs, up to 2x its magnitude)
K_S_MULTIPLES: tuple[float, ...] = (-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0)
#: a settling change smaller than this (s) is "does nothing"
NOTHING_S = 1.0

COLUMNS = ("experiment", "direction", "source", "feedback", "Ki_factor", "Ki_V_rad_s", "T_C_in_lbf", "T_S_in_lbf",
           "T_S_over_T_C", "stick_band_rad_s", "derivative", "K_s", "K_s_multiple", "settling_time_2pct_s",
           "unsettled", "stick_count", "sticks_after_overshoot", "side_changes", "longest_stick_s",
           "overshoot_pct", "band_margin_rad", "nearest_band_margin_rad", "hunts")


def base_case(Ki_factor: float = 1.0, T_S_over_T_C: float | None = None, *, T_C_factor: float = T_C_FACTOR,
              K_s: float = 0.0, preset: str = "paper") -> engine.Parameters:
    """The preset at T_C*T_C_factor, Ki*Ki_factor, T_S = T_S_over_T_C*T_C (the preset's T_S
    when None) and the given K_s (0 = W/O)."""
    p, _, _ = paper.preset_setup(preset)
    T_C = p.T_C * T_C_factor
    T_S = p.T_S if T_S_over_T_C is None else T_S_over_T_C * T_C
    return p.replace(T_C=T_C, T_S=T_S, Ki=p.Ki * Ki_factor, K_s=K_s)


def stick_sequence(t_s: np.ndarray, beta_rad: np.ndarray, stuck: np.ndarray, dt_s: float) -> pd.DataFrame:
    """The sticks of one run from its output grid (shape (n,) each; ``stuck`` bool).

    Consecutive stuck grid points (spacing dt_s) form one stick. Columns: ``start_s``,
    ``end_s`` (first and last stuck grid point), ``duration_s``, ``angle_rad`` (beta at the
    stick's first point: beta is frozen while stuck). The rest before the t = 0 breakaway
    is dropped.
    """
    t, b = np.asarray(t_s)[stuck], np.asarray(beta_rad)[stuck]
    if t.size == 0:
        return pd.DataFrame({"start_s": [], "end_s": [], "duration_s": [], "angle_rad": []})
    split = np.flatnonzero(np.diff(t) > 1.5 * dt_s) + 1
    first = np.r_[0, split]
    last = np.r_[split - 1, t.size - 1]
    seq = pd.DataFrame({"start_s": t[first], "end_s": t[last], "duration_s": t[last] - t[first],
                        "angle_rad": b[first]})
    return seq[seq["end_s"] > 0.0].reset_index(drop=True)


def classify(seq: pd.DataFrame, t_first_over_s: float, settling_s: float, t_end_s: float, r: float,
             edge_rad: float) -> dict:
    """Hunting classification of a stick sequence (see :func:`stick_sequence`).

    ``settling_s`` is NaN for a run not settled by t_end_s (then counted as t_end_s).
    ``sticks_after_overshoot``: sticks beginning after the first crossing of the target and
    before the settling time; ``side_changes``: how often consecutive ones are on opposite
    sides of the target (each breakaway carried the gimbal across); ``longest_stick_s``: the
    longest stick beginning before settling. ``hunts``: settling >= HUNT_SETTLING_S,
    >= HUNT_MIN_STICKS such sticks, side_changes >= HUNT_MIN_STICKS - 1, and no single stick
    longer than LONG_STICK_FRACTION of the settling time.
    """
    s = t_end_s if not math.isfinite(settling_s) else settling_s
    before = seq[seq["start_s"] < s]
    after = before[before["start_s"] > t_first_over_s]
    sides = np.sign(after["angle_rad"].to_numpy() - r)
    side_changes = int(np.sum(sides[1:] * sides[:-1] < 0)) if sides.size > 1 else 0
    longest = float(before["duration_s"].max()) if len(before) else 0.0
    margins = edge_rad - np.abs(r - seq["angle_rad"].to_numpy())
    hunts = (s >= HUNT_SETTLING_S and len(after) >= HUNT_MIN_STICKS and side_changes >= HUNT_MIN_STICKS - 1
             and longest <= LONG_STICK_FRACTION * s)
    return {"sticks_after_overshoot": int(len(after)), "side_changes": side_changes, "longest_stick_s": longest,
            "nearest_band_margin_rad": float(margins[np.argmin(np.abs(margins))]) if margins.size else math.nan,
            "hunts": bool(hunts)}


def hunting_row(q: engine.Parameters, options: dict, band_pct: int, *, source: str = "fast",
                t_end_s: float = cal.T_END_S) -> dict:
    """One run of ``q`` classified: the settling time (s; NaN unsettled), engine stick count,
    overshoot (%), band_margin_rad (edge - |r - beta(t_end_s)|, as in
    :func:`jobs.studies.paper.band_margins`), and :func:`classify`'s columns.

    ``source`` ``"fast"`` runs :func:`gimbal_mc.engine.simulate` and reads the stuck grid
    points from :func:`jobs.studies.paper.stuck_angles` (beta_dot exactly 0); ``"reference"``
    runs :func:`gimbal_mc.engine.reference.reference_run` (Radau, rtol 1e-10) on the same
    0.05 s grid and reads them from its friction mode (0 = stuck).
    """
    r = engine.SimOptions().step_rad
    dt = engine.SimOptions().dt_s
    edge = band_pct / 100.0 * abs(r)
    col = cal.settling_column(band_pct)
    if source == "fast":
        m = engine.simulate(None, preset=q, t_end_s=t_end_s, **options).iloc[0].to_dict()
        t, beta = paper.stuck_angles(q, options, t_end_s)
        tr = engine.trajectory(q, t_end_s=t_end_s, dt_out_s=dt, sensitivity=None, **options)
        t_first_over = _first_crossing(tr["t_s"].to_numpy(), tr["beta_rad"].to_numpy(), r)
        seq = stick_sequence(t, beta, np.ones(t.size, bool), dt)
    elif source == "reference":
        grid = np.arange(0.0, t_end_s + dt / 2, dt)
        ref = reference_run(q, engine.make_options(t_end_s=t_end_s, **options), t_out=grid)
        m = dict(ref.metrics)
        beta = ref.states["beta_rad"]
        t_first_over = _first_crossing(grid, beta, r)
        seq = stick_sequence(grid, beta, ref.states["mode"] == 0, dt)
    else:
        raise ValueError(f"source must be 'fast' or 'reference', got {source!r}")
    settling = float(m[col])
    settling = settling if math.isfinite(settling) else math.nan
    final = r - float(m["steady_state_error_rad"])
    return {"source": source, "Ki_V_rad_s": q.Ki, "T_C_in_lbf": q.T_C, "T_S_in_lbf": q.T_S,
            "T_S_over_T_C": q.T_S / q.T_C, "K_s": q.K_s, "feedback": "W/O" if q.K_s == 0.0 else "W",
            "settling_time_2pct_s": settling, "unsettled": not math.isfinite(settling),
            "stick_count": int(m["stick_count"]), "overshoot_pct": float(m["overshoot_pct"]),
            "band_margin_rad": edge - abs(r - final),
            **classify(seq, t_first_over, settling, t_end_s, r, edge)}


def _first_crossing(t_s: np.ndarray, beta_rad: np.ndarray, r: float) -> float:
    """The first output time at which beta exceeds the target r (inf if never)."""
    above = np.flatnonzero(np.asarray(beta_rad) > r)
    return float(np.asarray(t_s)[above[0]]) if above.size else math.inf


def search(ki_factors: Sequence[float] = KI_FACTORS, ts_ratios: Sequence[float] = TS_RATIOS,
           t_end_s: float = cal.T_END_S, *, preset: str = "paper") -> pd.DataFrame:
    """The hunting search at T_C -20 % W/O on the preset's model.

    ``experiment = "search"``: the grid Ki_factor x T_S/T_C (``direction = "Ki x T_S/T_C"``).
    ``experiment = "scan"``: one direction at a time from the T_C -20 % W/O case, the rest
    of the preset unchanged: ``Ki`` (the grid's Ki factors), ``T_C`` (T_C factor 0.3 to 0.8
    at the preset's T_S), ``T_S/T_C`` (the grid's ratios), ``stick_band_rad_s`` (1e-4 to
    1e-2) and ``derivative`` ("error", "rate"). Every row is a fast-engine run classified
    by :func:`hunting_row`. The grid is deterministic (no random draw).
    """
    _, options, band = paper.preset_setup(preset)
    rows = []

    def add(experiment, direction, q, opts, Ki_factor):
        row = hunting_row(q, opts, band, t_end_s=t_end_s)
        rows.append({"experiment": experiment, "direction": direction, "Ki_factor": Ki_factor,
                     "stick_band_rad_s": opts["stick_band_rad_s"], "derivative": opts["derivative"],
                     "K_s_multiple": 0.0, **row})

    for kf in ki_factors:
        for ratio in ts_ratios:
            add("search", "Ki x T_S/T_C", base_case(kf, ratio, preset=preset), options, kf)
    for kf in ki_factors:
        add("scan", "Ki", base_case(kf, preset=preset), options, kf)
    for tcf in (0.3, 0.4, 0.5, 0.6, 0.7, 0.8):
        add("scan", "T_C", base_case(1.0, T_C_factor=tcf, preset=preset), options, 1.0)
    for ratio in ts_ratios:
        add("scan", "T_S/T_C", base_case(1.0, ratio, preset=preset), options, 1.0)
    for sb in (1e-4, 3e-4, 1e-3, 3e-3, 1e-2):
        add("scan", "stick_band_rad_s", base_case(preset=preset), {**options, "stick_band_rad_s": sb}, 1.0)
    for der in ("error", "rate"):
        add("scan", "derivative", base_case(preset=preset), {**options, "derivative": der}, 1.0)
    return _frame(rows)


def _frame(rows: list[dict]) -> pd.DataFrame:
    df = pd.DataFrame(rows)
    for c in COLUMNS:
        if c not in df:
            df[c] = math.nan
    return df[list(COLUMNS)]


def boundary(grid: pd.DataFrame) -> pd.DataFrame:
    """Per T_S/T_C ratio of the search grid: ``min_hunting_Ki_factor`` (the smallest Ki factor
    whose run hunts; NaN if none does) and ``min_late_Ki_factor`` (the smallest whose
    settling is >= HUNT_SETTLING_S or unsettled, hunting or not)."""
    g = grid[grid["experiment"] == "search"]
    late = g["unsettled"] | (g["settling_time_2pct_s"] >= HUNT_SETTLING_S)
    out = []
    for ratio, sel in g.groupby("T_S_over_T_C", sort=True):
        h = sel.loc[sel["hunts"], "Ki_factor"]
        lt = sel.loc[late[sel.index], "Ki_factor"]
        out.append({"T_S_over_T_C": float(ratio), "min_hunting_Ki_factor": float(h.min()) if len(h) else math.nan,
                    "min_late_Ki_factor": float(lt.min()) if len(lt) else math.nan})
    return pd.DataFrame(out)


def hunting_case(grid: pd.DataFrame) -> tuple[float, float]:
    """(Ki_factor, T_S/T_C) of the case the search picks: among the grid's hunting runs that
    settle within the horizon and whose nearest stuck angle is at least MIN_PICK_MARGIN_RAD
    from the band edge (not a knife edge), the smallest Ki factor, then the smallest ratio
    (the least departure from the preset). Raises LookupError if none qualifies."""
    g = grid[(grid["experiment"] == "search") & grid["hunts"] & ~grid["unsettled"]
             & (grid["nearest_band_margin_rad"].abs() >= MIN_PICK_MARGIN_RAD)]
    if g.empty:
        raise LookupError("no grid point hunts away from a knife edge")
    best = g.sort_values(["Ki_factor", "T_S_over_T_C"]).iloc[0]
    return float(best["Ki_factor"]), float(best["T_S_over_T_C"])


def feedback_runs(Ki_factor: float, T_S_over_T_C: float, *, multiples: Sequence[float] = K_S_MULTIPLES,
                  reference: bool = True, t_end_s: float = cal.T_END_S, preset: str = "paper") -> pd.DataFrame:
    """The hunting case W/O and W (the preset's K_s) on the fast engine and, with
    ``reference``, on the reference model (``experiment = "case"``), and the K_s sweep
    (``experiment = "K_s sweep"``, K_s = multiple x the preset's K_s) on the fast engine."""
    p, options, band = paper.preset_setup(preset)
    rows = []
    for src in ("fast", "reference") if reference else ("fast",):
        for mult in (0.0, 1.0):
            q = base_case(Ki_factor, T_S_over_T_C, K_s=mult * p.K_s + 0.0, preset=preset)  # + 0.0: no -0.0
            rows.append({"experiment": "case", "direction": "hunting case", "Ki_factor": Ki_factor,
                         "stick_band_rad_s": options["stick_band_rad_s"], "derivative": options["derivative"],
                         "K_s_multiple": mult, **hunting_row(q, options, band, source=src, t_end_s=t_end_s)})
    for mult in multiples:
        q = base_case(Ki_factor, T_S_over_T_C, K_s=mult * p.K_s + 0.0, preset=preset)  # + 0.0: no -0.0
        rows.append({"experiment": "K_s sweep", "direction": "K_s", "Ki_factor": Ki_factor,
                     "stick_band_rad_s": options["stick_band_rad_s"], "derivative": options["derivative"],
                     "K_s_multiple": float(mult), **hunting_row(q, options, band, t_end_s=t_end_s)})
    df = _frame(rows)
    df.loc[(df["experiment"] == "K_s sweep") & (df["K_s"] != 0.0), "feedback"] = [
        f"W(K_s={k:.4g})" for k in df.loc[(df["experiment"] == "K_s sweep") & (df["K_s"] != 0.0), "K_s"]]
    return df


def hunting_table(t_end_s: float = cal.T_END_S, *, ki_factors: Sequence[float] = KI_FACTORS,
                  ts_ratios: Sequence[float] = TS_RATIOS, reference: bool = True,
                  preset: str = "paper") -> pd.DataFrame:
    """The search, the picked case (fast and reference) and the K_s sweep in one long table
    (columns :data:`COLUMNS`; settling s, angles and margins rad, torques in-lbf, K_s in
    V-in-lbf-s^2/rad)."""
    grid = search(ki_factors, ts_ratios, t_end_s, preset=preset)
    try:
        kf, ratio = hunting_case(grid)
    except LookupError:
        return grid  # a finding too: nothing searched hunts on this preset (hunting_lines says so)
    return pd.concat([grid, feedback_runs(kf, ratio, reference=reference, t_end_s=t_end_s, preset=preset)],
                     ignore_index=True)


def _settling(row: pd.Series, t_end_s: float) -> float:
    s = float(row["settling_time_2pct_s"])
    return s if math.isfinite(s) else t_end_s


def feedback_verdict(table: pd.DataFrame, t_end_s: float = cal.T_END_S) -> str:
    """One sentence on whether the preset's K_s cures the hunting case, computed from the
    fast ``experiment == "case"`` rows (W/O and W) and the K_s sweep.

    "cures it" if W does not hunt and settles before HUNT_SETTLING_S; otherwise "helps" /
    "makes it worse" if W settles more than NOTHING_S earlier / later than W/O, else "does
    nothing". The sweep adds how many of its non-zero gains cure it and the best one.
    """
    case = table[(table["experiment"] == "case") & (table["source"] == "fast")].set_index("feedback")
    wo, w = case.loc["W/O"], case.loc["W"]
    s_wo, s_w = _settling(wo, t_end_s), _settling(w, t_end_s)
    if not bool(w["hunts"]) and s_w < HUNT_SETTLING_S:
        word = "cures it"
    elif s_w < s_wo - NOTHING_S:
        word = "helps but does not cure it"
    elif s_w > s_wo + NOTHING_S:
        word = "makes it worse"
    else:
        word = "does nothing"
    text = (f"the preset's K_s = {w['K_s']:.4g} {word}: settling {s_wo:.1f} s W/O -> {s_w:.1f} s W, "
            f"sticks {int(wo['stick_count'])} -> {int(w['stick_count'])}, "
            f"overshoot {wo['overshoot_pct']:.2f} -> {w['overshoot_pct']:.2f} %")
    sweep = table[(table["experiment"] == "K_s sweep") & (table["K_s"] != 0.0)]
    if len(sweep):
        cured = sweep[~sweep["hunts"] & (sweep["settling_time_2pct_s"].fillna(t_end_s) < HUNT_SETTLING_S)]
        best = sweep.loc[sweep["settling_time_2pct_s"].fillna(t_end_s).idxmin()]
        text += (f"; {len(cured)} of {len(sweep)} swept gains (+-2x, both signs) cure it, the best "
                 f"K_s = {best['K_s']:.4g} settles in {_settling(best, t_end_s):.1f} s")
    return text


def hunting_lines(table: pd.DataFrame, t_end_s: float = cal.T_END_S) -> list[str]:
    """The lines ``gimbal-mc paper`` prints for the hunting experiment."""
    b = boundary(table)
    case = table[table["experiment"] == "case"]
    if case.empty:
        runs = table[table["experiment"].isin(("search", "scan"))]
        late = runs.loc[runs["settling_time_2pct_s"].fillna(t_end_s).idxmax()]
        return [f"hunting: none of the {len(runs)} searched runs (Ki x 1-16 by T_S/T_C 2.5-12.5 at T_C -20 % W/O, and "
                "one-direction scans of Ki, T_C, T_S/T_C, the velocity band and the derivative) hunts on this preset "
                f"(>= {HUNT_MIN_STICKS} sticks across the target and W/O settling >= {HUNT_SETTLING_S:g} s). The latest: "
                f"{late['direction']} (Ki x {late['Ki_factor']:.4g}, T_C {late['T_C_in_lbf']:.4g}, "
                f"T_S {late['T_S_in_lbf']:.4g} in-lbf) settles at {_settling(late, t_end_s):.1f} s with "
                f"{int(late['stick_count'])} sticks, {int(late['side_changes'])} side changes."]
    head = case.iloc[0]
    lines = [f"hunting case (T_C = {head['T_C_in_lbf']:.4g} in-lbf, Ki x {head['Ki_factor']:.4g}, "
             f"T_S/T_C = {head['T_S_over_T_C']:.4g} (T_S = {head['T_S_in_lbf']:.4g} in-lbf), W/O settling >= {HUNT_SETTLING_S:g} s through "
             f">= {HUNT_MIN_STICKS} sticks across the target):",
             "  smallest hunting Ki factor per T_S/T_C: "
             + ", ".join(f"{r:.4g}: {'none' if not math.isfinite(k) else f'{k:.4g}'}"
                         for r, k in zip(b["T_S_over_T_C"], b["min_hunting_Ki_factor"]))]
    for _, row in case.iterrows():
        lines.append(f"  {row['source']:9s} {row['feedback']:3s} settling {_settling(row, t_end_s):6.2f} s  "
                     f"sticks {int(row['stick_count']):2d} ({int(row['sticks_after_overshoot'])} after overshoot)  "
                     f"overshoot {row['overshoot_pct']:5.2f} %  nearest band-edge margin "
                     f"{row['nearest_band_margin_rad']:+.1e} rad  hunts {bool(row['hunts'])}")
    sweep = table[table["experiment"] == "K_s sweep"]
    for _, row in sweep.iterrows():
        lines.append(f"  K_s {row['K_s']:+.3e} ({row['K_s_multiple']:+.1f} x preset): settling "
                     f"{_settling(row, t_end_s):6.2f} s  sticks {int(row['stick_count']):2d}  "
                     f"overshoot {row['overshoot_pct']:5.2f} %  hunts {bool(row['hunts'])}")
    lines.append("  " + feedback_verdict(table, t_end_s))
    return lines


def write_hunting(out: Path | str, preset: str = "paper") -> Path:
    """Write :func:`hunting_table` as ``out/hunting.parquet`` and return the path."""
    path = Path(out) / "hunting.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    hunting_table(preset=preset).to_parquet(path, index=False)
    return path
