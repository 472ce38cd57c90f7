"""Sensitivity-gain sweep: the K_s that minimizes a statistic of a dispersed campaign.

At a dispersion level L every friction parameter (engine.FRICTION_NAMES) is drawn uniform
in nominal*(1 +- L), seeded; the SAME samples run at every gain of the grid (common random
numbers), so the curve is smooth in the gain and differences between gains are paired.
An unsettled run counts as settling at the horizon (a censored value: the statistic is
then a lower bound, stated in the output as ``n_unsettled``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from gimbal_mc import engine
from gimbal_mc.engine.params import FRICTION_NAMES, Parameters, load_preset

STATISTICS: tuple[str, ...] = ("p95_settling_time_s", "mean_settling_time_s", "mean_quadratic_cost")


def dispersed_samples(base: Parameters, level: float, n: int, seed: int,
                      names: Sequence[str] = FRICTION_NAMES) -> pd.DataFrame:
    """(n, len(names)) uniform +-``level`` (a fraction, 0.25 = 25%) around ``base``."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, size=(n, len(names)))
    return pd.DataFrame({name: getattr(base, name) * (1.0 + level * u[:, j]) for j, name in enumerate(names)})


def settling_values(metrics: pd.DataFrame, band_pct: int, t_end_s: float) -> np.ndarray:
    v = metrics[f"settling_time_{int(band_pct)}pct_s"].to_numpy(dtype=float)
    return np.where(np.isfinite(v), v, t_end_s)


def statistic(metrics: pd.DataFrame, name: str, band_pct: int, t_end_s: float) -> float:
    if name == "p95_settling_time_s":
        return float(np.percentile(settling_values(metrics, band_pct, t_end_s), 95.0))
    if name == "mean_settling_time_s":
        return float(np.mean(settling_values(metrics, band_pct, t_end_s)))
    if name == "mean_quadratic_cost":
        return float(np.nanmean(metrics["quadratic_cost"].to_numpy(dtype=float)))
    raise engine.ParameterError("statistic", f"got {name!r}", ", ".join(STATISTICS))


def gain_sweep(gains: Sequence[float], *, level: float = 0.25, samples: int = 200, seed: int = 0,
               statistic_name: str = "p95_settling_time_s", base: Parameters | None = None,
               options: Mapping | None = None, band_pct: int = 2, t_end_s: float = 150.0) -> pd.DataFrame:
    """One row per gain: ``K_s``, every statistic of STATISTICS, ``n_unsettled``, and
    ``best`` (True on the row minimizing ``statistic_name``). All gains in one batch."""
    if statistic_name not in STATISTICS:
        raise engine.ParameterError("statistic", f"got {statistic_name!r}", ", ".join(STATISTICS))
    if not 0.0 <= level < 1.0:
        raise engine.ParameterError("level", f"got {level!r}", "0 <= level < 1")
    if samples < 1:
        raise engine.ParameterError("samples", f"got {samples!r}", ">= 1")
    gains = [float(g) for g in gains]
    if not gains:
        raise engine.ParameterError("gains", "empty", "at least one gain")
    base = load_preset("paper") if base is None else base
    draw = dispersed_samples(base, level, samples, seed)
    big = pd.concat([draw.assign(K_s=g) for g in gains], ignore_index=True)
    m = engine.simulate(big, preset=base, t_end_s=t_end_s, **dict(options or {}))
    rows = []
    for k, g in enumerate(gains):
        part = m.iloc[k * samples:(k + 1) * samples]
        row = {"K_s": g, "level": level, "samples": samples}
        for name in STATISTICS:
            row[name] = statistic(part, name, band_pct, t_end_s)
        row["n_unsettled"] = int((~np.isfinite(part[f"settling_time_{int(band_pct)}pct_s"].to_numpy(float))).sum())
        rows.append(row)
    out = pd.DataFrame(rows)
    out["best"] = False
    out.loc[out[statistic_name].idxmin(), "best"] = True
    return out
