"""The campaign's prediction option: predicted metrics in runs.parquet, errors in summary.parquet."""

import numpy as np
import pandas as pd
import pytest
from pydantic import ValidationError

from gimbal_mc.engine.predict import PREDICTED_METRICS
from gimbal_mc.jobs.prediction import STICK_CLASSES, basis_for, column
from gimbal_mc.jobs.run import run_campaign
from gimbal_mc.jobs.spec import CampaignSpec

pytestmark = pytest.mark.slow

SPEC = {
    "name": "predicted", "seed": 5, "n_samples": 14, "t_end_s": 100.0, "gains": [0.0, 50.0],
    # T_S = 7 in-lbf (fixed): the nominal does not stick, 3 of the 14 samples do
    "dispersions": {p: {"kind": "uniform", "pct": 25} for p in ("K_V", "T_C", "T_DL")} | {"T_S": {"kind": "fixed",
                                                                                              "value": 7.0}},
    "prediction": {"orders": [1, 2]},
    # the exact model on the motor of an earlier calibration, on which the counts above
    # were designed (the calibrated preset's velocity band sticks every sample)
    "options": {"derivative": "rate", "stick_band_rad_s": 0.0},
}
SPEC["dispersions"] |= {"K_BEMF": {"kind": "fixed", "value": 0.014236142469981882},
                        "K_T": {"kind": "fixed", "value": 10.917507025491997},
                        "J_A": {"kind": "fixed", "value": 2480.3729615503853}}


def spec(**changes):
    return CampaignSpec.from_mapping({**SPEC, **changes})


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("predicted")
    run_campaign(spec(), out, chunk=14)
    return out, pd.read_parquet(out / "runs.parquet"), pd.read_parquet(out / "summary.parquet")


def test_predicted_columns_sit_beside_the_simulated_ones(campaign):
    _, runs, _ = campaign
    for order in (1, 2):
        for m in PREDICTED_METRICS:
            assert column(m, order) in runs.columns
    smooth = runs["stick_count"] == 0
    assert smooth.sum() >= 5
    err1 = (runs[column("overshoot_pct", 1)] - runs["overshoot_pct"])[smooth].abs()
    err2 = (runs[column("overshoot_pct", 2)] - runs["overshoot_pct"])[smooth].abs()
    assert err1.max() < 0.02 and err2.max() < 1e-3
    assert err2.mean() < err1.mean() / 5


def test_prediction_error_rows_match_a_recomputation_from_runs(campaign):
    _, runs, summary = campaign
    pe = summary[summary["kind"] == "prediction_error"]
    assert len(pe) == 2 * 2 * len(PREDICTED_METRICS) * len(STICK_CLASSES)  # gains x orders x metrics x classes
    for (gain, order, metric), _ in pe.groupby(["gain", "order", "metric"]):
        at = runs[runs["gain"] == gain]
        e = (at[column(metric, int(order))] - at[metric]).to_numpy()
        ok = np.isfinite(e)
        row = pe[(pe["gain"] == gain) & (pe["order"] == order) & (pe["metric"] == metric)].set_index("stick_slip")
        assert row.loc["all", "n"] == len(at)
        assert row.loc["all", "n_nan"] == (~ok).sum()
        assert ok.sum() >= len(at) // 2, metric
        assert row.loc["all", "rms_error"] == pytest.approx(np.sqrt(np.mean(e[ok] ** 2)), rel=1e-12)
        assert row.loc["all", "max_abs_error"] == pytest.approx(np.abs(e[ok]).max(), rel=1e-12)
        # stick-slip samples are shown in their own class, never dropped
        assert row.loc["none", "n"] + row.loc["in_play", "n"] == len(at)
        assert row.loc["in_play_same", "n"] + row.loc["in_play_changed", "n"] == row.loc["in_play", "n"]
        assert row.loc["none", "n"] == (at["stick_count"] == 0).sum()
    sticky = pe[(pe["stick_slip"] == "in_play") & (pe["metric"] == "settling_time_5pct_s")]
    assert (sticky["n"] > 0).all()


def test_bitwise_identical_across_chunk_sizes(campaign, tmp_path):
    out, _, _ = campaign
    run_campaign(spec(), tmp_path / "chunk4", chunk=4)
    for name in ("runs.parquet", "summary.parquet"):
        assert (tmp_path / "chunk4" / name).read_bytes() == (out / name).read_bytes()


def test_the_nominal_case_of_a_design_is_predicted_from_the_fixed_nominal(tmp_path):
    s = spec(n_samples=None, dispersions={"T_S": {"kind": "fixed", "value": 0.0},
                                          "T_DL": {"kind": "one_at_a_time", "levels": [10, -10]}})
    assert basis_for(s, 0.0).nominal.T_S == 0.0
    run_campaign(s, tmp_path, chunk=3)
    runs = pd.read_parquet(tmp_path / "runs.parquet")
    nominal = runs[runs["case"] == "nominal"]
    for order in (1, 2):
        assert np.allclose(nominal[column("overshoot_pct", order)], nominal["overshoot_pct"], atol=1e-4, rtol=0)
        assert np.allclose(nominal[column("settling_time_5pct_s", order)], nominal["settling_time_5pct_s"],
                           atol=1e-3, rtol=0)


def test_without_the_option_nothing_is_added(tmp_path):
    s = spec(prediction=None, n_samples=3, gains=[0.0])
    run_campaign(s, tmp_path, chunk=3)
    runs = pd.read_parquet(tmp_path / "runs.parquet")
    assert not [c for c in runs.columns if "_pred" in c]
    assert "prediction_error" not in set(pd.read_parquet(tmp_path / "summary.parquet")["kind"])


@pytest.mark.parametrize("changes, where", [
    ({"prediction": {"orders": [3]}}, "prediction.orders"),
    ({"prediction": {"orders": [1, 1]}}, "prediction.orders"),
    ({"prediction": {"order": [1]}}, "prediction.order"),
    ({"dispersions": {"T_S": {"kind": "uniform", "pct": 10}}}, "prediction"),
])
def test_bad_prediction_options_name_the_field(changes, where):
    with pytest.raises(ValidationError) as e:
        spec(**changes)
    locs = [".".join(str(x) for x in err["loc"]) for err in e.value.errors()]
    assert any(loc.startswith(where) for loc in locs), locs
    if where == "prediction":
        assert "T_S" in str(e.value) and "K_V, T_C, T_DL" in str(e.value)
