"""The drive's current limit (issue 11 item 2): a clamp of the applied voltage to
K_BEMF*beta_dot +- R_M*i_limit_A, beside the bus limit +-v_limit_V (docs/MODEL.md).

The clamp makes |I_M| <= i_limit_A invariant (dI_M/dt <= R_M*(i_limit_A - I_M)/L_M), and
the engine keeps it exactly: at the limit I_M follows its exact solution, and the
saturation transitions are located like the stick-slip events. The right-hand side is
continuous across a transition (the clamp is continuous and back-calculation keeps dz/dt
continuous), so the continuous flow's jump conditions there are zero. The located
transition time still matters to the discrete scheme, and the jets do not differentiate
it: their accuracy across transitions is first order in dt_s, a documented limit tested
as such below.
"""

import math

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import ParameterError, load_preset, make_options
from gimbal_mc.engine.reference import reference_run

# an energy-consistent, actuator-limited plant of realistic inertia (docs/CALIBRATION.md):
# the current limit binds first (R_M*i_limit_A = 20 V < the 120 V bus)
PLANT = {"K_T": 100.0, "K_BEMF": 0.112985 * 100.0, "R_M": 10.0, "L_M": 0.01, "J_A": 2.0e4}
LIMITS = {"v_limit_V": 120.0, "i_limit_A": 2.0, "derivative": "error", "derivative_filter_N": 10.0,
          "anti_windup_time_s": 30.0, "stick_band_rad_s": 1e-3}
I_LIMIT = LIMITS["i_limit_A"]


def plant(**changes):
    return load_preset().replace(**{**PLANT, **changes})


def samples(n, seed=3, level=0.25):
    rng = np.random.default_rng(seed)
    p = plant()
    return pd.DataFrame({k: getattr(p, k) * rng.uniform(1 - level, 1 + level, n)
                         for k in ("K_V", "T_C", "T_DL", "T_S", "sigma")})


@pytest.mark.parametrize("gain", [0.0, 2.0e5])
def test_current_and_voltage_stay_within_their_limits_on_every_sample(gain):
    out = engine.simulate(samples(200), preset=plant(), gain=gain, **LIMITS)
    assert (out.status == "ok").all()
    assert out.peak_current_A.max() <= I_LIMIT * (1 + 1e-12)
    assert out.peak_voltage_V.max() <= LIMITS["v_limit_V"] * (1 + 1e-12)
    assert out.peak_current_A.min() >= 0.99 * I_LIMIT  # the limit binds in every run
    traj = engine.trajectory(plant(K_s=gain), dt_out_s=0.05, sensitivity=None, **LIMITS)
    assert np.abs(traj.I_M_A).max() <= I_LIMIT * (1 + 1e-12)


def test_the_limit_changes_the_response_and_a_wide_limit_does_not():
    free = engine.simulate(None, preset=plant(), gain=0.0, **{**LIMITS, "i_limit_A": np.inf}).iloc[0]
    limited = engine.simulate(None, preset=plant(), gain=0.0, **LIMITS).iloc[0]
    wide = engine.simulate(None, preset=plant(), gain=0.0, **{**LIMITS, "i_limit_A": 1e3}).iloc[0]
    assert free.peak_current_A > 2 * I_LIMIT
    assert limited.rise_time_s > free.rise_time_s
    assert wide.overshoot_pct == pytest.approx(free.overshoot_pct, abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("gain", [0.0, 2.0e5])
def test_current_limited_runs_agree_with_the_reference(gain):
    """Against the independent scipy model, which clamps the same bounds and locates the
    same transitions by its own events."""
    p = plant(K_s=gain)
    fast = engine.simulate(None, preset=p, t_end_s=60.0, **LIMITS).iloc[0]  # settled by 35 s
    ref = reference_run(p, make_options(t_end_s=60.0, **LIMITS))
    assert ref.status == "ok" and fast.status == "ok"
    assert ref.metrics["peak_current_A"] <= I_LIMIT * (1 + 1e-9)
    assert abs(fast.overshoot_pct - ref.metrics["overshoot_pct"]) < 2e-3
    assert abs(fast.settling_time_2pct_s - ref.metrics["settling_time_2pct_s"]) < 0.01
    assert fast.stick_count == ref.metrics["stick_count"]
    assert abs(fast.peak_voltage_V - ref.metrics["peak_voltage_V"]) < 1e-3 * LIMITS["v_limit_V"]


def test_current_at_the_limit_is_the_exact_exponential():
    """The kernel's I_M at the limit against the closed form target + (I0 - target) e^(-R t/L)."""
    from gimbal_mc.engine.integrate import current_at_limit
    from gimbal_mc.engine.kernel_inputs import extend_parameters, pack_options

    p = plant()
    row = np.array([getattr(p, n) for n in engine.PARAMETER_NAMES])
    cfg = pack_options(make_options(**LIMITS))
    pe = extend_parameters(row, cfg)
    for i0, h, side in ((0.0, 1e-3, 1.0), (1.5, 0.05, 1.0), (-1.0, 2e-4, -1.0)):
        want = side * I_LIMIT + (i0 - side * I_LIMIT) * np.exp(-p.R_M * h / p.L_M)
        assert current_at_limit(i0, h, pe, cfg, side) == pytest.approx(want, rel=1e-14)


def _beta_differences(p, alpha, run, rel):
    v = getattr(p, alpha)
    h = rel * v
    return (run(p.replace(**{alpha: v + h})) - run(p.replace(**{alpha: v - h}))) / (2 * h)


SENS_TIMES = np.array([12.0, 14.0, 20.0, 27.4])  # before and after the bang-bang reversal at 13 s


@pytest.mark.slow
def test_the_engine_is_differentiable_across_saturation_transitions():
    """The engine locates each saturation transition, so its response is a smooth function
    of the parameters there: its central differences of beta equal the reference model's
    (Radau, rtol 1e-10) to 1e-3 of peak, through a run that enters and leaves the current
    limit four times. (Without the located transitions they were 10-30 % off.)"""
    from gimbal_mc.engine.params import make_options

    p = plant(K_s=0.0)
    opts = make_options(t_end_s=30.0, **LIMITS)
    idx = np.rint(SENS_TIMES / 0.1).astype(int)

    def fast(q):
        return engine.trajectory(q, t_end_s=30.0, dt_out_s=0.1, sensitivity=None, **LIMITS).beta_rad.to_numpy()[idx]

    def ref(q):
        return reference_run(q, opts, t_out=SENS_TIMES).states["beta_rad"]

    fd_fast = _beta_differences(p, "K_V", fast, 1e-3)
    fd_ref = _beta_differences(p, "K_V", ref, 1e-3)
    assert np.abs(fd_fast - fd_ref).max() <= 1e-3 * np.abs(fd_ref).max()


@pytest.mark.slow
def test_jets_across_saturation_transitions_are_first_order_accurate_only():
    """A documented limit (docs/MODEL.md, "Saturation transitions"): the closed-loop jets
    hold each located transition time fixed, and in the discrete scheme the response
    depends on it (the graded sub-steps after it resolve the 2 ms sweep of the command
    through the current limit's linear range, which the L_M/R_M = 1 ms transient cannot
    follow). The jets are exact before the first transition and converge to the
    differences only as O(dt_s) after it: measured 5.3 % of peak at dt_s = 0.05 s, 1.0 % at
    0.01 s. This test holds that: exact before, within 8 % at 0.05 s, and better by at
    least 3x at 0.01 s, so a regression or a fix both show. That is the fixed-step scheme
    (rtol = inf). With the slipping steps error-controlled at the default tolerance the steps
    around each transition shrink, and at dt_s = 0.05 s the jets agree to 0.34 % of peak
    (held to 1 %)."""
    p = plant(K_s=0.0)
    errs = []
    for dt, rtol in ((0.05, math.inf), (0.01, math.inf), (0.05, None)):
        kw = dict(t_end_s=30.0, dt_out_s=0.1, dt_s=dt, **LIMITS) | ({} if rtol is None else {"rtol": rtol})
        cl = engine.trajectory(p, sensitivity="closed_loop", order=1, sensitivity_params=("K_V",), **kw)
        fd = _beta_differences(p, "K_V", lambda q: engine.trajectory(q, sensitivity=None, **kw).beta_rad.to_numpy(),
                               1e-4)
        sens = cl.dbeta_dK_V.to_numpy()
        peak = np.abs(sens).max()
        before = cl.t_s.to_numpy() < 12.9
        assert np.abs(fd - sens)[before].max() <= 1e-4 * peak
        errs.append(np.abs(fd - sens).max() / peak)
    assert errs[0] <= 0.08
    assert errs[1] <= errs[0] / 3
    assert errs[2] <= 0.01


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_a_bad_current_limit_names_the_field(bad):
    with pytest.raises(ParameterError, match="i_limit_A"):
        make_options(i_limit_A=bad)
