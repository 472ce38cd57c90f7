"""Step-response trajectories of a subset of a campaign's samples, for the report.

The campaign itself stores only metrics (no trajectories). For the percentile envelope of
the report the first ``n`` samples are simulated again, at every gain, with their
trajectories recorded on a coarse output grid. Sample i depends only on the seed, i and
the spec (jobs.sampling), so the subset is the same rows as in runs.parquet and the
result is deterministic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from gimbal_mc import engine
from gimbal_mc.jobs.sampling import draw
from gimbal_mc.jobs.spec import CampaignSpec

#: Columns of :func:`trajectory_subset`.
COLUMNS = ["gain", "sample", "t_s", "beta_rad"]


def output_step(spec: CampaignSpec, dt_out_s: float) -> float:
    """``dt_out_s`` rounded to the nearest (non-zero) multiple of the integration step dt_s."""
    dt = spec.sim_options().dt_s
    return max(1, round(dt_out_s / dt)) * dt


def subset_start(spec: CampaignSpec) -> int:
    """First sample of the subset: 0, or for a level sweep the first sample of its widest level."""
    levels = spec.sweep_levels()
    return 0 if levels is None else levels.index(max(levels)) * spec.n_samples


def subset_size(spec: CampaignSpec, out_dir: Path | str | None, n: int) -> int:
    """min(n, samples in the campaign): the design size, or the rows of runs.parquet where
    it exists (an adaptive campaign may have stopped past n_samples); for a level sweep,
    min(n, n_samples)."""
    size = spec.design_size()
    if spec.sweep_levels() is not None:
        return max(0, min(int(n), spec.n_samples))
    if out_dir is not None:
        path = Path(out_dir) / "runs.parquet"
        if path.exists():
            import pyarrow.parquet as pq

            samples = pq.read_table(path, columns=["sample"]).column("sample").to_numpy()
            size = int(np.unique(samples).size)
    return max(0, min(int(n), size))


def trajectory_subset(spec: CampaignSpec, out_dir: Path | str | None = None, n: int = 200,
                      dt_out_s: float = 0.5) -> pd.DataFrame:
    """Trajectories of the first min(n, campaign size) samples at every gain of ``spec``
    (of a level sweep: of its widest level).

    Returns a long table: ``gain`` (float64), ``sample`` (int64, the campaign's sample
    number), ``t_s`` (float64, on a grid of ``dt_out_s`` rounded to a multiple of dt_s) and
    ``beta_rad`` (float32), sorted by gain, sample, t_s.
    """
    k = subset_size(spec, out_dir, n)
    if k == 0:
        return pd.DataFrame({"gain": pd.Series(dtype="float64"), "sample": pd.Series(dtype="int64"),
                             "t_s": pd.Series(dtype="float64"), "beta_rad": pd.Series(dtype="float32")})
    first = subset_start(spec)
    drawn = draw(spec, first, first + k)
    params = drawn[spec.parameter_columns()].reset_index(drop=True)
    sample_ids = drawn["sample"].to_numpy(dtype=np.int64)
    step = output_step(spec, dt_out_s)
    frames = []
    for gain in spec.gains:
        _, traj = engine.simulate_with_trajectories(params, record=range(k), dt_out_s=step, gain=gain,
                                                    **spec.simulate_kwargs())
        frames.append(pd.DataFrame({
            "gain": np.full(len(traj), float(gain)),
            "sample": sample_ids[traj["sample"].to_numpy(dtype=np.int64)],
            # the engine accumulates t; snap it to the exact grid so that every sample shares its times
            "t_s": np.rint(traj["t_s"].to_numpy(dtype=np.float64) / step) * step,
            "beta_rad": traj["beta_rad"].to_numpy(dtype=np.float32),
        }))
    out = pd.concat(frames, ignore_index=True)
    return out.sort_values(["gain", "sample", "t_s"], kind="stable").reset_index(drop=True)
