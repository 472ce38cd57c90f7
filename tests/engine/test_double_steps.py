"""Double grid steps (engine.integrate.DOUBLE_ERR_MAX, SimOptions.double_steps): two
slipping grid steps taken as one step of 2 dt_s where its error estimate is far inside the
tolerance. They change the results at the tolerance's level, not round-off, so each test
compares runs with and without them, or against the reference model."""

from __future__ import annotations

import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine import integrate
from gimbal_mc.service.cli import bench_samples

GAINS = [0.0, None]  # None: the preset's K_s


def _gain(g):
    return engine.load_preset().K_s if g is None else g


@pytest.fixture(scope="module")
def samples():
    return bench_samples(60, 0)


@pytest.mark.parametrize("gain", GAINS)
def test_double_steps_move_the_metrics_by_far_less_than_the_accuracy_bars(samples, gain):
    """Measured over 300 bench samples: equal statuses, stick and event counts; 2 % settling
    within 9.7e-5 s, time stuck within 1e-3 s, IAE within 2.5e-5 relative, the overshoot
    bitwise the same (no double step before the first peak). The bounds are 10-20x those and
    far inside the accuracy bars against the reference (2e-4 pp, 1e-2 s). And the runs do
    differ: a run without a double step would pass this test vacuously."""
    g = _gain(gain)
    single = engine.simulate(samples, gain=g, double_steps=False)
    double = engine.simulate(samples, gain=g)
    assert (single.status == double.status).all()
    assert (single.stick_count == double.stick_count).all() and (single.event_count == double.event_count).all()
    np.testing.assert_allclose(double.overshoot_pct, single.overshoot_pct, rtol=0, atol=1e-6)
    np.testing.assert_allclose(double.settling_time_2pct_s, single.settling_time_2pct_s, rtol=0, atol=2e-3)
    np.testing.assert_allclose(double.settling_time_5pct_s, single.settling_time_5pct_s, rtol=0, atol=2e-3)
    np.testing.assert_allclose(double.time_stuck_s, single.time_stuck_s, rtol=0, atol=1e-2)
    np.testing.assert_allclose(double.iae, single.iae, rtol=5e-4)
    np.testing.assert_allclose(double.control_energy_V2s, single.control_energy_V2s, rtol=5e-5)
    assert (double.iae != single.iae).sum() >= len(samples) // 2, "double steps were not taken"


@pytest.mark.parametrize("dt_out", [0.05, 0.1, 0.03])
@pytest.mark.parametrize("gain", GAINS)
def test_recording_keeps_the_double_steps_and_interpolates_inside_them(samples, gain, dt_out):
    """A recorded run takes the same double steps as an unrecorded one: its metrics are the
    unrecorded run's to round-off (leaps, off while recording, differ by that much), not at
    the double steps' level (above). The grid points inside a double step (dt_out 0.05 s:
    every other one; 0.1 s: those at odd k) and the dense output (0.03 s) come from the
    step's cubic Hermite interpolant; against the run without double steps they are within
    3.3e-7 rad of beta and 3.4e-5 of I_M's size (measured)."""
    g = _gain(gain)
    few = samples.iloc[:6]
    plain = engine.simulate(few, gain=g)
    rec = list(range(len(few)))
    metrics, traj = engine.simulate_with_trajectories(few, record=rec, dt_out_s=dt_out, gain=g)
    _, single = engine.simulate_with_trajectories(few, record=rec, dt_out_s=dt_out, gain=g, double_steps=False)
    assert (metrics.status == plain.status).all()
    for c in ("settling_time_2pct_s", "iae", "control_energy_V2s", "time_stuck_s"):
        np.testing.assert_allclose(metrics[c], plain[c], rtol=1e-9, atol=1e-9, err_msg=c)
    np.testing.assert_array_equal(traj.t_s.to_numpy(), single.t_s.to_numpy())
    late = single.t_s.to_numpy() >= 1.0  # I_M starts at the derivative's impulse: not its size
    for col, tol in (("beta_rad", 3e-6), ("beta_dot_rad_s", 6e-6), ("I_M_A", 3e-4), ("T_D_inlbf", 3e-5)):
        a, b = traj[col].to_numpy(), single[col].to_numpy()
        size = np.abs(b[late]).max()
        assert np.abs(a - b).max() <= tol * max(size, 1.0), col


def test_the_thresholds_keep_a_double_step_inside_the_tolerance_of_a_typical_grid_step():
    """A double step is tried where the last whole grid step's error, times 8 (the same step
    doubled, a third-order method), is at most DOUBLE_ERR_MAX, and kept at that. At 1/8 the
    closed-loop jets against reference-model differences went from 3.3e-4 to 2.9e-3 of the
    peak (bar 1e-3, tests/engine/test_closed_loop.py), at 1 the overshoot from 8.8e-5 to
    4.5e-4 pp (bar 2e-4, benchmarks/accuracy.py)."""
    assert integrate.DOUBLE_BELOW * 8.0 == integrate.DOUBLE_ERR_MAX <= 1.0 / 32.0
    assert integrate.DOUBLE_ERR_MAX < integrate.ERR_KEEP_BELOW


def test_double_steps_option_is_a_boolean():
    with pytest.raises(engine.ParameterError, match="double_steps"):
        engine.simulate(None, t_end_s=1.0, double_steps=1)
