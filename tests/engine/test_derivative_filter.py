"""The filtered derivative Kd*s/(1 + s/N) (option ``derivative_filter_N``, issue 11 item 2).

The fast engine against the independent reference model, on the error and on the
measured angle, W/O and W; the t = 0 kick it makes of the step, against its closed form;
the ideal derivative as its limit; and the closed-loop sensitivities (jets) against
central differences of the fast engine with the filter on.
"""

import warnings

import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import EXACT_MODEL_OPTIONS, ParameterError, load_preset, make_options
from gimbal_mc.engine.reference import reference_run

pytestmark = pytest.mark.slow

T_END = 60.0


# The rate path is checked at 5/s: the reference model needed 405 s for (200/s, rate) and
# 137 s for (20/s, rate) in CI (a filter pole on the measured rate keeps Radau at short
# steps for the whole horizon), more than the rest of the engine tests together. 20/s and
# 200/s are covered on the error.
@pytest.mark.parametrize("N, derivative", [(20.0, "error"), (5.0, "rate"), (200.0, "error")])
def test_filtered_derivative_agrees_with_the_reference(derivative, N):
    base = load_preset()
    kw = {"derivative": derivative, "derivative_filter_N": N, "t_end_s": T_END}
    for gain in (0.0, base.K_s):
        p = base.replace(K_s=gain)
        fast = engine.simulate(None, preset=p, **kw).iloc[0]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # scipy's numerical Jacobian at the stiff start
            ref = reference_run(p, make_options(**kw))
        assert fast.stick_count == ref.metrics["stick_count"] >= 1
        assert fast.event_count == len(ref.events)
        assert abs(fast.overshoot_pct - ref.metrics["overshoot_pct"]) < 1e-3
        assert abs(fast.settling_time_5pct_s - ref.metrics["settling_time_5pct_s"]) < 0.01
        # on the error the peak is the kick at t = 0; on the rate a smooth maximum, which the
        # engine samples on its step grid and the reference finds on its dense output
        assert fast.peak_voltage_V == pytest.approx(ref.metrics["peak_voltage_V"],
                                                    rel=1e-9 if derivative == "error" else 1e-4)


def test_on_the_error_the_step_is_a_finite_kick():
    """Kd*s/(1+s/N) turns the step into V(0+) = (Kp + Kd*N)*step instead of an impulse:
    the peak voltage is that, the current starts at 0 and stays far below the ideal
    derivative's Kd*step/L_M."""
    p = load_preset().replace(K_s=0.0)
    N = 20.0
    m = engine.simulate(None, preset=p, derivative="error", derivative_filter_N=N, t_end_s=5.0).iloc[0]
    assert m.peak_voltage_V == pytest.approx((p.Kp + p.Kd * N) * 1.0, rel=1e-12)
    tr = engine.trajectory(p, derivative="error", derivative_filter_N=N, t_end_s=1.0, dt_out_s=0.05,
                           sensitivity=None)
    assert tr.I_M_A.iloc[0] == 0.0
    assert m.peak_current_A < 0.05 * p.Kd / p.L_M


@pytest.mark.parametrize("derivative", ["error", "rate"])
def test_a_fast_filter_tends_to_the_ideal_derivative(derivative):
    p = load_preset().replace(K_s=0.0)
    ideal = engine.simulate(None, preset=p, derivative=derivative, t_end_s=20.0).iloc[0]
    gaps = [abs(engine.simulate(None, preset=p, derivative=derivative, derivative_filter_N=N, t_end_s=20.0)
                .iloc[0].overshoot_pct - ideal.overshoot_pct) for N in (30.0, 300.0, 3000.0)]
    assert gaps[2] < gaps[1] < gaps[0]
    assert gaps[2] < 0.02


def test_a_filter_N_must_be_positive():
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ParameterError) as err:
            make_options(derivative_filter_N=bad)
        assert err.value.field == "derivative_filter_N"


# motor and inertia of tests/engine/test_closed_loop.py: reversals, no sticking (T_S = 0)
MOTOR = {"R_M": 100.0, "L_M": 0.1, "K_BEMF": 1.13, "K_T": 10.0, "J_A": 2500.0, "K_s": 50.0, "T_S": 0.0}
STATES = {"I_M": "I_M_A", "beta": "beta_rad", "beta_dot": "beta_dot_rad_s", "T_D": "T_D_inlbf"}


@pytest.mark.parametrize("derivative", ["error", "rate"])
def test_closed_loop_sensitivities_with_the_filter_match_differences(derivative):
    p = load_preset().replace(**MOTOR)
    kw = {**EXACT_MODEL_OPTIONS, "derivative": derivative, "derivative_filter_N": 20.0}

    def run(q, **extra):
        return engine.trajectory(q, t_end_s=30.0, dt_out_s=0.1, **kw, **extra)

    cl = run(p, sensitivity="closed_loop", order=1)
    fast = run(p, sensitivity=None)
    # On the error the kick starts a fast transient (~3e3 A, the Dahl torque swinging in
    # ~0.1 s) in which the Dahl step cap makes the step sizes themselves follow T_DL: a
    # difference of the discrete scheme then carries that too (1e-1 of the peak of
    # dI_M/dT_DL at 0.1 s), the jets do not. From 1 s on both agree; on the rate, throughout.
    checked = (cl.t_s >= 1.0).to_numpy() if derivative == "error" else np.ones(len(cl), dtype=bool)
    cols = list(STATES.values())
    np.testing.assert_allclose(cl[cols].to_numpy(), fast[cols].to_numpy(), rtol=1e-9, atol=1e-10)
    for alpha in ("K_V", "T_C", "T_DL"):
        v = getattr(p, alpha)
        h = 1e-4 * v
        fd = (run(p.replace(**{alpha: v + h}), sensitivity=None)[cols].to_numpy()
              - run(p.replace(**{alpha: v - h}), sensitivity=None)[cols].to_numpy()) / (2 * h)
        for j, st in enumerate(STATES):
            sens = cl[f"d{st}_d{alpha}"].to_numpy()
            peak = np.abs(sens).max()
            assert peak > 0
            assert np.abs(fd[checked, j] - sens[checked]).max() <= 1e-3 * peak, f"d{st}/d{alpha}"
