"""Sensitivity-based prediction against simulation of the dispersed samples.

The convergence cases never stick (T_S = 0: the holding limit is T_C and the net torque
at each reversal exceeds it; each simulated sample's stick_count is checked), so the
response is a smooth function of alpha and the Taylor remainders are O(d^2) and O(d^3).
"""

import math

import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import EXACT_MODEL_OPTIONS as EXACT
from gimbal_mc.engine.predict import PREDICTED_METRICS, predict, predict_trajectories, prediction_basis

pytestmark = pytest.mark.slow

ALPHAS = ("K_V", "T_C", "T_DL")
DIRECTION = np.array([1.0, -0.7, 0.5])  # relative deltas per unit of d
LEVELS = (0.16, 0.08, 0.04, 0.02)


# the motor of an earlier calibration and the exact model, on which these cases (and the
# scan grid) were designed; the calibrated preset rises three times faster
EARLIER_PLANT = {"K_BEMF": 0.014236142469981882, "K_T": 10.917507025491997, "J_A": 2480.3729615503853}


def earlier_plant():
    return engine.load_preset().replace(**EARLIER_PLANT)


def no_stick_params():
    return earlier_plant().replace(T_S=0.0)


@pytest.fixture(scope="module", params=[0.0, 50.0], ids=["W/O", "K_s=50"])
def case(request):
    p = no_stick_params()
    basis = prediction_basis(p, gain=request.param, t_end_s=80.0, dt_out_s=0.25, **EXACT)
    return p, request.param, basis


def dispersed(p, rel):
    return {a: [getattr(p, a) * (1 + rel * u)] for a, u in zip(ALPHAS, DIRECTION)}


def simulated(p, gain, rel, t_end_s=80.0):
    samples = {**dispersed(p, rel), "T_S": [0.0]}
    metrics, traj = engine.simulate_with_trajectories(samples, preset=p, record=[0], gain=gain, t_end_s=t_end_s,
                                                      dt_out_s=0.25, **EXACT)
    return metrics.iloc[0], traj["beta_rad"].to_numpy()


def slope(levels, errors):
    return np.polyfit(np.log(levels), np.log(errors), 1)[0]


def test_trajectory_error_shrinks_like_d2_and_d3(case):
    p, gain, basis = case
    errors = {1: [], 2: []}
    for rel in LEVELS:
        metrics, beta = simulated(p, gain, rel)
        assert metrics["stick_count"] == 0
        deltas = {a: rel * u for a, u in zip(ALPHAS, DIRECTION)}
        for order in (1, 2):
            pred = predict_trajectories(deltas, basis=basis, order=order, relative=True)[0]
            errors[order].append(np.abs(pred - beta).max())
    s1, s2 = slope(LEVELS, errors[1]), slope(LEVELS, errors[2])
    assert 1.85 <= s1 <= 2.15, (s1, errors[1])
    assert 2.8 <= s2 <= 3.2, (s2, errors[2])
    assert all(e2 < e1 for e1, e2 in zip(errors[1], errors[2]))


def test_overshoot_error_shrinks_with_both_orders(case):
    # the peak is a reversal (a located event), so overshoot is smooth in alpha too; the
    # RMS over several directions, as one direction's remainder may change sign
    p, gain, basis = case
    directions = np.random.default_rng(5).uniform(-1.0, 1.0, size=(16, 3))
    levels = LEVELS[:3]

    def simulated_at(rel):
        d = rel * directions
        samples = {a: getattr(p, a) * (1 + d[:, i]) for i, a in enumerate(ALPHAS)}
        return d, engine.simulate(samples | {"T_S": np.zeros(len(d))}, preset=p, gain=gain, t_end_s=80.0, **EXACT)

    # the directions along which no level sticks (checked on every simulated sample below)
    smooth = np.logical_and.reduce([simulated_at(rel)[1]["stick_count"].to_numpy() == 0 for rel in levels])
    assert smooth.sum() >= 4
    directions = directions[smooth]
    errors = {1: [], 2: []}
    for rel in levels:
        d, metrics = simulated_at(rel)
        assert (metrics["stick_count"] == 0).all()
        for order in (1, 2):
            pred = predict({a: d[:, i] for i, a in enumerate(ALPHAS)}, basis=basis, order=order, relative=True)
            e = pred["overshoot_pct"].to_numpy() - metrics["overshoot_pct"].to_numpy()
            errors[order].append(np.sqrt(np.mean(e * e)))
    assert 1.7 <= slope(levels, errors[1]) <= 2.3, errors[1]
    assert errors[2][0] < errors[1][0] / 5, errors
    assert max(errors[2]) < 2e-3


def test_zero_delta_is_the_nominal_run_exactly(case):
    p, gain, basis = case
    for order in (1, 2):
        pred = predict_trajectories({"K_V": [0.0, 0.0]}, basis=basis, order=order)
        assert np.array_equal(pred[0], basis.beta[:, 0])
        assert np.array_equal(pred[1], basis.beta[:, 0])
    # the jets' value part is the fast engine's trajectory, bit for bit (one coding of the model)
    _, traj = engine.simulate_with_trajectories({k: [v] for k, v in p.as_dict().items()}, record=[0], gain=gain,
                                                t_end_s=80.0, dt_out_s=0.25, **EXACT)
    np.testing.assert_array_equal(traj["beta_rad"].to_numpy(), basis.beta[:, 0])


def test_zero_delta_metrics_match_the_simulated_nominal(case):
    _, _, basis = case
    sim = basis.nominal_metrics
    for order in (1, 2):
        pred = predict({}, basis=basis, order=order).iloc[0]
        # Hermite on the steps against the engine's online metrics (which locate the
        # reversal at the peak as an event)
        assert abs(pred["overshoot_pct"] - sim["overshoot_pct"]) < 2e-5
        assert abs(pred["peak_time_s"] - sim["peak_time_s"]) < 0.01  # a fifth of a step
        assert abs(pred["rise_time_s"] - sim["rise_time_s"]) < 1e-4
        for m in ("settling_time_2pct_s", "settling_time_5pct_s"):
            assert abs(pred[m] - sim[m]) < 1e-3 or (math.isnan(pred[m]) and math.isnan(sim[m]))
        assert abs(pred["steady_state_error_rad"] - sim["steady_state_error_rad"]) < 1e-12


def numpy_metrics(t, beta, r):
    """Step metrics of sampled trajectories (rows) by plain numpy, linear interpolation:
    an independent reading of docs/MODEL.md's definitions for the kernel's scan."""
    out = []
    for b in beta:
        row = {"overshoot_pct": max(0.0, 100 * (b.max() - r) / r), "steady_state_error_rad": r - b[-1]}

        def first_crossing(level, b=b):
            i = int(np.argmax(b >= level))
            return t[i - 1] + (level - b[i - 1]) / (b[i] - b[i - 1]) * (t[i] - t[i - 1])

        row["rise_time_s"] = first_crossing(0.9 * r) - first_crossing(0.1 * r)
        for band, name in ((0.02, "settling_time_2pct_s"), (0.05, "settling_time_5pct_s")):
            out_idx = np.nonzero(np.abs(r - b) > band * r)[0]
            j = out_idx[-1]
            if j == len(b) - 1:
                row[name] = math.nan
                continue
            level = r * (1 + band) if b[j] > r else r * (1 - band)
            row[name] = t[j] + (level - b[j]) / (b[j + 1] - b[j]) * (t[j + 1] - t[j])
        out.append(row)
    return out


def test_kernel_metrics_match_a_numpy_reading_on_a_fine_grid():
    p = earlier_plant()
    coarse = prediction_basis(p, gain=0.0, **EXACT)
    fine = prediction_basis(p, gain=0.0, dt_out_s=0.05, **EXACT)
    rng = np.random.default_rng(3)
    deltas = {a: rng.uniform(-0.3, 0.3, 40) for a in ALPHAS}
    pred = predict(deltas, basis=coarse, relative=True)
    ref = numpy_metrics(fine.t_s, predict_trajectories(deltas, basis=fine, relative=True), 1.0)
    for i, row in enumerate(ref):
        assert abs(pred["overshoot_pct"][i] - row["overshoot_pct"]) < 2e-3
        assert abs(pred["rise_time_s"][i] - row["rise_time_s"]) < 2e-3
        assert pred["steady_state_error_rad"][i] == pytest.approx(row["steady_state_error_rad"], abs=1e-12)
        for m in ("settling_time_2pct_s", "settling_time_5pct_s"):
            if math.isnan(row[m]):
                assert math.isnan(pred[m][i])
            else:
                assert abs(pred[m][i] - row[m]) < 0.02, (i, m, pred[m][i], row[m])


def test_the_scan_grid_changes_no_metric():
    p = earlier_plant()
    rng = np.random.default_rng(11)
    deltas = {a: rng.uniform(-0.5, 0.5, 3000) for a in ALPHAS}
    every_step = predict(deltas, basis=prediction_basis(p, gain=0.0, dt_out_s=0.05, **EXACT), relative=True)
    for dt in (0.25, 1.0, 2.0):
        coarse = predict(deltas, basis=prediction_basis(p, gain=0.0, dt_out_s=dt, **EXACT), relative=True)
        assert np.allclose(coarse.to_numpy(), every_step.to_numpy(), rtol=0, atol=1e-9, equal_nan=True), dt


def test_batches_are_bitwise_independent_of_their_split():
    basis = prediction_basis(gain=50.0, t_end_s=60.0)
    rng = np.random.default_rng(7)
    n = 1500  # not a multiple of the kernel's lane count
    deltas = {a: rng.uniform(-0.2, 0.2, n) for a in ALPHAS}
    whole = predict(deltas, basis=basis, relative=True).to_numpy()
    parts = [predict({a: v[a0:a1] for a, v in deltas.items()}, basis=basis, relative=True).to_numpy()
             for a0, a1 in ((0, 1), (1, 700), (700, n))]
    assert np.array_equal(whole, np.vstack(parts), equal_nan=True)


def test_relative_and_absolute_deltas_agree_and_a_subset_basis_matches():
    p = engine.load_preset()
    full = prediction_basis(p, gain=0.0, t_end_s=60.0)
    only = prediction_basis(p, gain=0.0, t_end_s=60.0, sensitivity_params=["T_DL"])
    rel = predict({"T_DL": [0.1, -0.2]}, basis=full, relative=True)
    ab = predict({"T_DL": [0.1 * p.T_DL, -0.2 * p.T_DL]}, basis=full)
    assert np.array_equal(rel.to_numpy(), ab.to_numpy(), equal_nan=True)
    sub = predict({"T_DL": [0.1, -0.2]}, basis=only, relative=True)
    assert np.allclose(sub.to_numpy(), rel.to_numpy(), rtol=0, atol=1e-9, equal_nan=True)


def test_negative_step_is_measured_on_minus_beta():
    basis = prediction_basis(gain=0.0, t_end_s=80.0, step_rad=-0.5)
    pred = predict({}, basis=basis).iloc[0]
    sim = basis.nominal_metrics
    assert sim["overshoot_pct"] > 1.0
    assert abs(pred["overshoot_pct"] - sim["overshoot_pct"]) < 1e-4
    assert abs(pred["settling_time_5pct_s"] - sim["settling_time_5pct_s"]) < 1e-3


def test_bad_input_names_the_field():
    basis = prediction_basis(gain=0.0, t_end_s=10.0, order=1, sensitivity_params=["K_V"])
    with pytest.raises(engine.ParameterError) as e:
        predict({"T_C": [0.1]}, basis=basis, order=1)
    assert e.value.field == "T_C"
    with pytest.raises(engine.ParameterError) as e:
        predict({"K_V": [math.nan]}, basis=basis, order=1)
    assert e.value.field == "K_V"
    with pytest.raises(engine.ParameterError) as e:
        predict({"K_V": [0.1]}, basis=basis, order=2)
    assert e.value.field == "order"
    with pytest.raises(engine.ParameterError) as e:
        prediction_basis(sensitivity_params=["sigma"])
    assert e.value.field == "sensitivity_params"


def test_columns_are_the_predicted_metrics():
    df = engine.predict({"K_V": [0.05]}, relative=True, gain=0.0, t_end_s=60.0)
    assert tuple(df.columns) == PREDICTED_METRICS
    assert set(PREDICTED_METRICS) <= set(engine.METRIC_NAMES)


def test_a_failed_nominal_run_predicts_nan_without_raising():
    basis = prediction_basis(gain=0.0, t_end_s=30.0, max_events=1)  # stops at its first event
    assert not basis.ok
    pred = predict({"K_V": [0.0, 1.0]}, basis=basis)
    assert pred.isna().all().all()
