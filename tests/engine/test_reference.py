"""The fast engine against the independent reference model (scipy Radau, rtol 1e-10).

20 random samples within +-25% of all five friction parameters, gain 0 (W/O) and 50 (W),
on the exact model (EXACT_MODEL_OPTIONS); the velocity band on its own; and the
calibrated preset's own model (its default options) on the paper's table cases.
"""

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import EXACT_MODEL_OPTIONS, FRICTION_NAMES, load_preset, make_options
from gimbal_mc.engine.reference import reference_run

pytestmark = pytest.mark.slow

T_END = 100.0
N = 20
# the motor of an earlier calibration, on which the hand-made cases below were designed
PLANT_OF_AN_EARLIER_CALIBRATION = {"K_BEMF": 0.014236142469981882, "K_T": 10.917507025491997,
                                   "J_A": 2480.3729615503853}


def friction_samples(seed=2026, n=N, level=0.25):
    base = load_preset()
    rng = np.random.default_rng(seed)
    return pd.DataFrame({k: getattr(base, k) * rng.uniform(1 - level, 1 + level, n) for k in FRICTION_NAMES})


@pytest.fixture(scope="module", params=[0.0, 50.0], ids=["W/O", "W"])
def paired(request):
    gain = request.param
    samples = friction_samples()
    fast = engine.simulate(samples, gain=gain, t_end_s=T_END, **EXACT_MODEL_OPTIONS)
    opts = make_options(t_end_s=T_END, **EXACT_MODEL_OPTIONS)
    base = load_preset().replace(K_s=gain)
    refs = [reference_run(base.replace(**{k: float(v) for k, v in row.items()}), opts)
            for _, row in samples.iterrows()]
    return gain, samples, fast, refs


def test_overshoot_and_stick_count_agree_on_every_sample(paired):
    _, _, fast, refs = paired
    ref = pd.DataFrame([r.metrics for r in refs])
    assert (fast.status == "ok").all()
    np.testing.assert_allclose(fast.overshoot_pct, ref.overshoot_pct, rtol=0, atol=0.1)
    np.testing.assert_array_equal(fast.stick_count.to_numpy(), ref.stick_count.to_numpy())


def band_edge_touch(ref, band, t_fast, t_ref):
    """True when, between the two settling estimates, the reference error only grazes the
    band edge (within 1e-4 rad of it) instead of leaving it: a band-edge crossing."""
    lo, hi = sorted((t_fast, t_ref))
    t = np.linspace(lo - 1.0, hi + 1.0, 2001)
    e = np.abs(ref.state_at(t)["beta_rad"] - 1.0)
    return abs(e.max() - band) < 1e-4 if np.any(e > band) else True


@pytest.mark.parametrize("col, band", [("settling_time_2pct_s", 0.02), ("settling_time_5pct_s", 0.05)])
def test_settling_times_agree(paired, col, band):
    _, _, fast, refs = paired
    ref = np.array([r.metrics[col] for r in refs])
    diff = np.abs(fast[col].to_numpy() - ref)
    bad = np.flatnonzero(~(diff <= 0.2))
    assert len(bad) <= 1, f"{col}: {len(bad)} samples off by more than 0.2 s: {diff[bad]}"
    for i in bad:
        assert band_edge_touch(refs[i], band, fast[col].iloc[i], ref[i]), f"sample {i} is a model difference"


def test_other_metrics_agree(paired):
    _, _, fast, refs = paired
    ref = pd.DataFrame([r.metrics for r in refs])
    np.testing.assert_allclose(fast.rise_time_s, ref.rise_time_s, atol=1e-3)
    np.testing.assert_allclose(fast.peak_time_s, ref.peak_time_s, atol=1e-3)
    np.testing.assert_allclose(fast.steady_state_error_rad, ref.steady_state_error_rad, atol=5e-6)
    np.testing.assert_allclose(fast.iae, ref.iae, rtol=1e-3)
    np.testing.assert_allclose(fast.ise, ref.ise, rtol=1e-3)
    np.testing.assert_allclose(fast.time_stuck_s, ref.time_stuck_s, atol=0.05)


def test_step_is_not_limited_by_the_electrical_time_constant():
    """L_M/R_M = 1 us against a 0.05 s step: still stable and accurate (stiff part implicit)."""
    p = load_preset().replace(L_M=1e-4)
    fast = engine.simulate({"L_M": [1e-4]}, gain=50.0, t_end_s=40.0, **EXACT_MODEL_OPTIONS)
    ref = reference_run(p.replace(K_s=50.0), make_options(t_end_s=40.0, **EXACT_MODEL_OPTIONS))
    assert fast.status.iloc[0] in ("ok", "unsettled_2pct")
    assert abs(fast.overshoot_pct.iloc[0] - ref.metrics["overshoot_pct"]) < 0.1
    assert fast.stick_count.iloc[0] == ref.metrics["stick_count"]


def test_stick_slip_hunting_without_chatter():
    """Static friction far above Coulomb with a strong integrator: the gimbal sticks and
    slips around the target. Each stick and breakaway is one located event, exactly as
    in the reference; nothing chatters at the boundary."""
    changes = {"T_S": 40.0, "T_C": 2.0, "Ki": 2500.0, **PLANT_OF_AN_EARLIER_CALIBRATION}
    fast = engine.simulate({k: [v] for k, v in changes.items()}, gain=0.0, t_end_s=150.0,
                           **EXACT_MODEL_OPTIONS).iloc[0]
    ref = reference_run(load_preset().replace(K_s=0.0, **changes), make_options(t_end_s=150.0, **EXACT_MODEL_OPTIONS))
    assert ref.metrics["stick_count"] >= 5
    assert fast.stick_count == ref.metrics["stick_count"]
    assert fast.event_count == len(ref.events)
    assert abs(fast.time_stuck_s - ref.metrics["time_stuck_s"]) < 0.05
    assert abs(fast.overshoot_pct - ref.metrics["overshoot_pct"]) < 0.1


@pytest.mark.parametrize("band", [1e-4, 1e-3])
def test_velocity_band_agrees_with_the_reference(band):
    """The Karnopp velocity band (a rate falling into |beta_dot| <= band while held sticks)
    in both models: the same events, the same response. While stuck near the target the
    integrator winds up slowly, so a breakaway instant is ill-conditioned (a state error
    of 1e-7 moves it by ms); the angle is compared to 5e-4 rad, 2.5% of the 2% band."""
    samples = friction_samples(seed=7, n=6)
    base = load_preset().replace(**PLANT_OF_AN_EARLIER_CALIBRATION, K_s=-268972.9406949727)
    for gain in (0.0, base.K_s):
        banded = {**EXACT_MODEL_OPTIONS, "stick_band_rad_s": band}
        fast = engine.simulate(samples, preset=base, gain=gain, t_end_s=T_END, **banded)
        assert (fast.status == "ok").all()
        opts = make_options(t_end_s=T_END, **banded)
        sticks = 0
        for i, (_, row) in enumerate(samples.iterrows()):
            p = base.replace(K_s=gain, **{k: float(v) for k, v in row.items()})
            ref = reference_run(p, opts)
            traj = engine.trajectory(p, t_end_s=T_END, dt_out_s=1.0, **banded)
            beta_ref = ref.state_at(traj.t_s.to_numpy())["beta_rad"]
            np.testing.assert_allclose(traj.beta_rad.to_numpy(), beta_ref, rtol=0, atol=5e-4)
            f = fast.iloc[i]
            assert abs(f.overshoot_pct - ref.metrics["overshoot_pct"]) < 0.01
            assert abs(f.settling_time_5pct_s - ref.metrics["settling_time_5pct_s"]) < 0.2
            sticks += ref.metrics["stick_count"]
            assert f.stick_count == ref.metrics["stick_count"]
            assert f.event_count == len(ref.events)
            assert abs(f.time_stuck_s - ref.metrics["time_stuck_s"]) < 0.1
        assert sticks >= 1  # the band is exercised


def test_velocity_band_sticks_before_the_rate_reaches_zero():
    """Without a band this plant's W/O run never sticks (it reverses once and creeps in);
    with one it sticks while still moving slowly, short of where the exact model goes."""
    p = load_preset().replace(**PLANT_OF_AN_EARLIER_CALIBRATION)
    exact = engine.simulate(None, preset=p, gain=0.0, t_end_s=T_END, **EXACT_MODEL_OPTIONS).iloc[0]
    banded = engine.simulate(None, preset=p, gain=0.0, t_end_s=T_END,
                             **{**EXACT_MODEL_OPTIONS, "stick_band_rad_s": 1e-3}).iloc[0]
    assert exact.stick_count == 0 and banded.stick_count >= 1
    assert banded.time_stuck_s > 1.0


def test_the_calibrated_model_agrees_with_the_reference_on_the_paper_cases():
    """The preset's own model (its calibrated options are SimOptions' defaults: derivative
    on error, a 1e-3 rad/s velocity band) on the nominal and the four +-20% cases of the
    paper's tables, W and W/O: the numbers the calibration publishes."""
    base = load_preset()
    opts = make_options(t_end_s=150.0)
    for changes in ({}, {"K_V": 1.2}, {"K_V": 0.8}, {"T_C": 1.2}, {"T_C": 0.8}):
        for gain in (base.K_s, 0.0):
            p = base.replace(K_s=gain, **{k: getattr(base, k) * m for k, m in changes.items()})
            fast = engine.simulate(None, preset=p, t_end_s=150.0).iloc[0]
            run = reference_run(p, opts)
            ref = run.metrics
            assert fast.event_count == len(run.events)  # the t = 0 breakaway of the impulse included
            # measured 6e-5 pp and 4e-4 s; before the Dahl step cap overshoot was 2.4e-3 pp off
            assert abs(fast.overshoot_pct - ref["overshoot_pct"]) < 1e-3
            for col in ("settling_time_2pct_s", "settling_time_5pct_s"):
                assert abs(fast[col] - ref[col]) < 0.01, col
            assert fast.stick_count == ref["stick_count"]
            assert abs(fast.time_stuck_s - ref["time_stuck_s"]) < 0.1
