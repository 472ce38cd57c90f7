"""Online metrics against python-control's step_info on the same trajectories.

Where the definitions differ, python-control works on the sample grid: its rise and
settling instants are the first grid point at or after the crossing, its peak is the
largest grid value. The engine locates crossings inside the step (cubic Hermite) and
takes the peak at the located beta_dot = 0 instant. So: engine <= control, by less
than one step, for rise and settling; overshoot within a grid-curvature term.
"""

import control
import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import EXACT_MODEL_OPTIONS, load_preset

DT = 0.05
CASES = {
    "nominal W/O": ({}, 0.0),
    "nominal W": ({}, 50.0),
    "light friction": ({"T_C": 3.0, "T_S": 4.0, "K_V": 60.0}, 50.0),
    "heavy inertia": ({"J_A": 4000.0}, 0.0),
}


@pytest.mark.parametrize("case", list(CASES))
def test_metrics_match_step_info(case):
    changes, gain = CASES[case]
    p = load_preset().replace(**changes)
    traj = engine.trajectory(p, gain=gain, t_end_s=150.0, dt_out_s=DT, sensitivity=None)
    m = engine.simulate({k: [v] for k, v in changes.items()} if changes else None, gain=gain, t_end_s=150.0).iloc[0]
    t, y = traj.t_s.to_numpy(), traj.beta_rad.to_numpy()
    for band, col in ((0.02, "settling_time_2pct_s"), (0.05, "settling_time_5pct_s")):
        info = control.step_info(y, T=t, yfinal=1.0, SettlingTimeThreshold=band)
        assert 0.0 <= info["SettlingTime"] - m[col] < DT + 1e-9, (band, info["SettlingTime"], m[col])
    info = control.step_info(y, T=t, yfinal=1.0)
    assert abs(info["RiseTime"] - m.rise_time_s) < DT + 1e-9
    assert 0.0 <= m.overshoot_pct - info["Overshoot"] < 1e-3
    assert abs(info["PeakTime"] - m.peak_time_s) <= DT / 2 + 1e-9
    assert np.isclose(m.steady_state_error_rad, 1.0 - y[-1], atol=1e-12)


def test_integral_metrics_against_quadrature_of_a_fine_trajectory():
    """iae, ise, energy and cost are trapezoidal sums on the step grid: compare with
    Simpson's rule on a trajectory ten times finer (same model)."""
    from scipy.integrate import simpson

    fine = engine.trajectory(gain=50.0, t_end_s=150.0, dt_out_s=0.005, dt_s=0.005, sensitivity=None,
                             **EXACT_MODEL_OPTIONS)
    m = engine.simulate(None, gain=50.0, t_end_s=150.0, q_weight=2.0, r_weight=1e-7, **EXACT_MODEL_OPTIONS).iloc[0]
    e = 1.0 - fine.beta_rad.to_numpy()
    v = fine.V_M_V.to_numpy()
    t = fine.t_s.to_numpy()
    np.testing.assert_allclose(m.iae, simpson(np.abs(e), x=t), rtol=1e-3)
    np.testing.assert_allclose(m.ise, simpson(e**2, x=t), rtol=1e-3)
    np.testing.assert_allclose(m.control_energy_V2s, simpson(v**2, x=t), rtol=2e-3)
    np.testing.assert_allclose(m.quadratic_cost, 2.0 * m.ise + 1e-7 * m.control_energy_V2s, rtol=1e-12)
    assert m.peak_voltage_V == pytest.approx(np.abs(v).max(), rel=1e-3)
    assert m.peak_current_A == pytest.approx(np.abs(fine.I_M_A).max(), rel=1e-2)
