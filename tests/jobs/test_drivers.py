"""jobs.drivers: Spearman ranking on a synthetic table, Sobol indices on SALib designs."""

import numpy as np
import pandas as pd
import pytest
from SALib.sample import sobol as sobol_sample  # no skip: SALib is required for these tests

from gimbal_mc.jobs import drivers


def synthetic_runs(n=2000, seed=0):
    """metric = 3*K_V + noise (T_C irrelevant); gain 50 cuts the metric by 0.5*K_V (benefit ~ K_V)."""
    rng = np.random.default_rng(seed)
    params = pd.DataFrame({"sample": np.arange(n), "K_V": rng.uniform(0.8, 1.2, n), "T_C": rng.uniform(0.5, 1.5, n)})
    frames = []
    for gain in (0.0, 50.0):
        y = 3.0 * params.K_V + rng.normal(0.0, 0.05, n) - (gain / 100.0) * params.K_V
        frames.append(params.assign(gain=gain, settling_time_2pct_s=y, status="ok"))
    return pd.concat(frames, ignore_index=True)


def test_spearman_ranks_the_driver_first():
    out = drivers.spearman_drivers(synthetic_runs(), ["T_C", "K_V"])
    assert list(out.columns) == ["gain", "metric", "parameter", "n", "spearman_rho", "p_value", "rank"]
    for gain in (0.0, 50.0):
        sub = out[(out.gain == gain) & (out.metric == "settling_time_2pct_s")].set_index("parameter")
        assert sub.loc["K_V", "rank"] == 1 and sub.loc["T_C", "rank"] == 2
        assert sub.loc["K_V", "spearman_rho"] > 0.9
        assert abs(sub.loc["T_C", "spearman_rho"]) < 0.1
        assert sub.loc["K_V", "p_value"] < 1e-6 and sub.loc["K_V", "n"] == 2000


def test_spearman_benefit_rows():
    out = drivers.spearman_drivers(synthetic_runs(), ["K_V", "T_C"])
    ben = out[out.metric == "benefit:settling_time_2pct_s"].set_index("parameter")
    assert set(out.metric) == {"settling_time_2pct_s", "benefit:settling_time_2pct_s"}
    assert ben.gain.unique().tolist() == [50.0]  # no benefit row for the baseline itself
    assert ben.loc["K_V", "rank"] == 1 and ben.loc["K_V", "spearman_rho"] < -0.5  # larger K_V: larger gain
    assert drivers.spearman_drivers(synthetic_runs(), ["K_V"], baseline_gain=None).metric.nunique() == 1


def test_spearman_nan_and_constant_parameter():
    runs = synthetic_runs(n=200).assign(T_S=1.0)
    runs.loc[runs.index[:20], "settling_time_2pct_s"] = np.nan
    out = drivers.spearman_drivers(runs, ["K_V", "T_S"], ["settling_time_2pct_s"])
    sub = out[(out.gain == 0.0) & (out.metric == "settling_time_2pct_s")].set_index("parameter")
    assert sub.loc["K_V", "n"] == 180
    assert np.isnan(sub.loc["T_S", "spearman_rho"]) and sub.loc["T_S", "rank"] == 2
    with pytest.raises(ValueError):
        drivers.spearman_drivers(runs, ["nope"])


PROBLEM = {"num_vars": 3, "names": ["K_V", "T_C", "T_S"], "bounds": [[0.0, 1.0]] * 3}


def saltelli_runs(problem, model, n_base, second_order=False, gains=(0.0, 50.0)):
    """Runs table on SALib's Saltelli design; metric 'iae' = model(x, gain)."""
    x = sobol_sample.sample(problem, n_base, calc_second_order=second_order, seed=1)
    frames = []
    for gain in gains:
        frame = pd.DataFrame(x, columns=problem["names"]).assign(sample=np.arange(len(x)), gain=gain)
        frames.append(frame.assign(iae=model(x, gain)))
    return pd.concat(frames, ignore_index=True).sample(frac=1.0, random_state=0)  # order must not matter


def test_sobol_linear_model():
    runs = saltelli_runs(PROBLEM, lambda x, g: 2 * x[:, 0] + x[:, 1] + (g / 50.0) * x[:, 1], 1024)
    out = drivers.sobol_indices(runs, PROBLEM, ["iae"])
    assert list(out.columns) == ["gain", "metric", "parameter", "S1", "S1_conf", "ST", "ST_conf", "n_nan"]
    g0 = out[(out.gain == 0.0) & (out.metric == "iae")].set_index("parameter")
    assert g0.S1.to_numpy() == pytest.approx([0.8, 0.2, 0.0], abs=0.03)
    assert g0.ST.to_numpy() == pytest.approx([0.8, 0.2, 0.0], abs=0.03)
    g50 = out[(out.gain == 50.0) & (out.metric == "iae")].set_index("parameter")  # 2 x1 + 2 x2
    assert g50.S1.to_numpy() == pytest.approx([0.5, 0.5, 0.0], abs=0.03)
    ben = out[out.metric == "benefit:iae"].set_index("parameter")  # benefit = x2 only
    assert ben.S1.to_numpy() == pytest.approx([0.0, 1.0, 0.0], abs=0.03)
    assert out.S1_conf.notna().all() and out.ST_conf.notna().all()


def test_sobol_ishigami_second_order_design():
    a, b = 7.0, 0.1
    problem = {"num_vars": 3, "names": ["x1", "x2", "x3"], "bounds": [[-np.pi, np.pi]] * 3}

    def ishigami(x, g):
        return np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])

    runs = saltelli_runs(problem, ishigami, 2048, second_order=True, gains=(0.0,))
    out = drivers.sobol_indices(runs, problem, ["iae"], calc_second_order=True).set_index("parameter")
    assert out.S1.to_numpy() == pytest.approx([0.3139, 0.4424, 0.0], abs=0.04)
    assert out.ST.to_numpy() == pytest.approx([0.5576, 0.4424, 0.2437], abs=0.04)


def test_sobol_nan_and_layout_errors():
    runs = saltelli_runs(PROBLEM, lambda x, g: x[:, 0], 64, gains=(0.0,))
    runs.loc[runs.index[0], "iae"] = np.nan
    out = drivers.sobol_indices(runs, PROBLEM, ["iae"])
    assert out.n_nan.tolist() == [1, 1, 1] and out.S1.isna().all()
    shuffled = runs.assign(sample=np.random.default_rng(0).permutation(len(runs)))
    with pytest.raises(ValueError, match="Saltelli order"):
        drivers.sobol_indices(shuffled, PROBLEM, ["iae"])
    with pytest.raises(ValueError):  # sample 0..N-1 broken
        drivers.sobol_indices(runs[runs["sample"] != 5], PROBLEM, ["iae"])
    bare = runs.drop(columns=PROBLEM["names"])  # 320 rows fit D+2 and 2D+2 blocks: must be told
    with pytest.raises(ValueError, match="calc_second_order"):
        drivers.sobol_indices(bare, PROBLEM, ["iae"])
    assert drivers.sobol_indices(bare, PROBLEM, ["iae"], calc_second_order=False).n_nan.tolist() == [1, 1, 1]
    five = {"num_vars": 5, "names": [*PROBLEM["names"], "x4", "x5"], "bounds": [[0.0, 1.0]] * 5}
    with pytest.raises(ValueError, match="do not fit"):  # 320 rows: neither 7 nor 12 rows per base sample
        drivers.sobol_indices(bare, five, ["iae"])



def test_fast_rank_path_equals_scipy_spearmanr():
    import scipy.stats as sps

    from gimbal_mc.jobs import drivers as d

    rng = np.random.default_rng(9)
    x = rng.uniform(size=500)
    y = np.round(3 * x + rng.normal(size=500), 1)  # ties, as in integer metrics
    rho, p = d._pearson_of_ranks(d._centred_ranks(x), d._centred_ranks(y))
    ref = sps.spearmanr(x, y)
    assert rho == pytest.approx(ref.statistic, abs=1e-12) and p == pytest.approx(ref.pvalue, rel=1e-6, abs=1e-300)
