"""Closed-loop sensitivities equal finite differences of the simulation.

Cases reverse direction but never stick (T_S = 0, so the holding limit is T_C and the
net torque at each reversal exceeds it): the nominal preset (one reversal at the peak)
and a heavy-inertia case with three reversals. Both run with the
sensitivity feedback on (K_s = 50), so the fed-back filter is differentiated too.
"""

import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine import trajectory
from gimbal_mc.engine.params import EXACT_MODEL_OPTIONS

pytestmark = pytest.mark.slow

STATES = {"I_M": "I_M_A", "beta": "beta_rad", "beta_dot": "beta_dot_rad_s", "T_D": "T_D_inlbf"}
ALPHAS = ("K_V", "T_C", "T_DL")
T_END = 40.0
DT_OUT = 0.1
# motor and inertia fixed here (the values these cases were designed on), so that a
# recalibrated preset does not change what they exercise
MOTOR = {"R_M": 100.0, "L_M": 0.1, "K_BEMF": 1.13, "K_T": 10.0, "J_A": 2500.0, "K_s": 50.0}
CASES = {"nominal": {**MOTOR, "T_S": 0.0}, "three_reversals": {**MOTOR, "T_S": 0.0, "J_A": 8000.0}}


# the motor of an earlier calibration of the paper preset, with its effective gain
BANDED_PLANT = {"R_M": 100.0, "L_M": 0.1, "K_BEMF": 0.014236142469981882, "K_T": 10.917507025491997,
                "J_A": 2480.3729615503853, "K_s": -268972.9406949727}


def params(case):
    return engine.load_preset().replace(**CASES[case])


def run(p, **kw):
    return trajectory(p, gain=50.0, t_end_s=T_END, dt_out_s=DT_OUT, **{**EXACT_MODEL_OPTIONS, **kw})


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    p = params(request.param)
    cl = run(p, sensitivity="closed_loop", order=2)
    return request.param, p, cl


def test_cases_reverse_but_never_stick(case):
    name, p, _ = case
    m = engine.simulate({k: [v] for k, v in p.as_dict().items()}, t_end_s=T_END, **EXACT_MODEL_OPTIONS)
    assert m.stick_count.iloc[0] == 0
    assert m.event_count.iloc[0] >= (4 if name == "three_reversals" else 2)  # breakaway + reversals


def central_difference(p, alpha, fn, rel=1e-4):
    v = getattr(p, alpha)
    h = rel * v
    return (fn(p.replace(**{alpha: v + h})) - fn(p.replace(**{alpha: v - h}))) / (2 * h)


def assert_close_to_peak(fd, sens, tol, label):
    peak = np.abs(sens).max()
    assert peak > 0, label
    err = np.abs(fd - sens).max() / peak
    assert err <= tol, f"{label}: max error {err:.2e} of peak {peak:.3e}"


@pytest.mark.parametrize("alpha", ALPHAS)
def test_first_order_matches_fast_engine_differences(case, alpha):
    name, p, cl = case
    fd = central_difference(p, alpha, lambda q: run(q, sensitivity=None)[list(STATES.values())].to_numpy())
    for j, st in enumerate(STATES):
        assert_close_to_peak(fd[:, j], cl[f"d{st}_d{alpha}"].to_numpy(), 1e-3, f"{name} d{st}/d{alpha}")


@pytest.mark.parametrize("alpha", ALPHAS)
def test_second_order_matches_differences_of_first_order(case, alpha):
    name, p, cl = case
    pairs = [(st, b) for st in ("beta", "beta_dot") for b in ALPHAS]
    cols = [f"d{st}_d{b}" for st, b in pairs]
    # the last reversal of the heavy case nearly grazes, so third derivatives are large:
    # a small step keeps the difference's truncation error below the tolerance
    fd = central_difference(p, alpha, lambda q: run(q, sensitivity="closed_loop", order=1)[cols].to_numpy(),
                            rel=1e-5)
    for k, (st, b) in enumerate(pairs):
        pair = sorted((alpha, b), key=ALPHAS.index)
        sens = cl[f"d2{st}_d{pair[0]}_d{pair[1]}"].to_numpy()
        assert_close_to_peak(fd[:, k], sens, 1e-3, f"{name} d2{st}/d{pair[0]}d{pair[1]}")


def test_values_equal_the_fast_engine(case):
    _, p, cl = case
    fast = run(p, sensitivity=None)
    # one coding of the model (engine.model) on floats and on jets: the same bits
    np.testing.assert_array_equal(cl[list(STATES.values())].to_numpy(), fast[list(STATES.values())].to_numpy())


@pytest.mark.parametrize("alpha", ALPHAS)
def test_first_order_matches_reference_model_differences(alpha):
    """Against the independent scipy model (Radau, rtol 1e-10): the derivative of the
    true continuous response, including the event-time shifts."""
    p = params("nominal")
    cl = run(p, sensitivity="closed_loop", order=1, sensitivity_params=(alpha,))
    fd = central_difference(p, alpha, lambda q: run(q, reference=True)[list(STATES.values())].to_numpy(), rel=1e-3)
    for j, st in enumerate(STATES):
        assert_close_to_peak(fd[:, j], cl[f"d{st}_d{alpha}"].to_numpy(), 1e-3, f"reference d{st}/d{alpha}")


def test_subset_selection_reports_only_what_it_asks():
    p = params("nominal")
    one = run(p, sensitivity="closed_loop", order=1, sensitivity_params=("T_C",))
    assert [c for c in one.columns if c.startswith("d")] == [f"d{s}_dT_C" for s in (*STATES, "V_M")]
    full = run(p, sensitivity="closed_loop", order=2)
    np.testing.assert_array_equal(one["dbeta_dT_C"].to_numpy(), full["dbeta_dT_C"].to_numpy())


def test_values_equal_the_fast_engine_with_a_short_last_step():
    """A horizon that is not a multiple of the step: both kernels take the same last step,
    and get the same bits (one coding of the model, engine.model)."""
    p = params("nominal")
    kw = dict(gain=50.0, t_end_s=12.33, dt_out_s=0.05)
    cl = trajectory(p, sensitivity="closed_loop", order=1, sensitivity_params=("K_V",), **kw)
    fast = trajectory(p, sensitivity=None, **kw)
    np.testing.assert_array_equal(cl[list(STATES.values())].to_numpy(), fast[list(STATES.values())].to_numpy())


def test_first_order_across_velocity_band_sticks_matches_differences():
    """Sticking inside a velocity band resets beta_dot (and all its derivatives) to 0 at
    an event time that depends on alpha; the jump conditions carry the jets across it.
    BANDED_PLANT (the motor of an earlier calibration) with a 1e-3 rad/s band sticks and
    breaks away here.

    At an in-band stick the rate term of the voltage jumps by Kd*band (17.5 V here) and the
    current relaxes to it on L_M/R_M = 1 ms. At the first grid point after a stick (19.1 s,
    8 ms after it) I_M is e^(-(t - t_stick)/tau) away from its stuck value, and t_stick
    moves with alpha, so I_M is strongly curved in alpha there: a central difference at
    1e-4 of alpha is off by 2.4e-3 of the peak at that point, at 1e-3 by 0.51, at 1e-5 by
    2.4e-5 (a difference's truncation error, shrinking as the square of its step, while
    the jets stay put). At 1e-5 every point of every state, that one included, agrees to
    6.3e-5 of the peak (measured); all are held to the bar, 1e-3."""
    from gimbal_mc.engine.params import make_options
    from gimbal_mc.engine.reference import reference_run

    p = engine.load_preset().replace(**BANDED_PLANT)
    kw = dict(t_end_s=T_END, dt_out_s=DT_OUT, stick_band_rad_s=1e-3, derivative="rate")
    events = reference_run(p, make_options(t_end_s=T_END, stick_band_rad_s=1e-3, derivative="rate")).events
    sticks = [t for t, kind in events if kind == "stick"]
    assert len(sticks) >= 2
    cl = trajectory(p, sensitivity="closed_loop", order=1, **kw)
    t = cl.t_s.to_numpy()
    assert all(t[np.searchsorted(t, ts)] - ts < 0.01 for ts in sticks[1:2])  # the case the docstring names
    for alpha in ALPHAS:
        fd = central_difference(p, alpha, lambda q: trajectory(q, **kw)[list(STATES.values())].to_numpy(),
                                rel=1e-5)
        for j, st in enumerate(STATES):
            assert_close_to_peak(fd[:, j], cl[f"d{st}_d{alpha}"].to_numpy(), 1e-3, f"banded d{st}/d{alpha}")


@pytest.mark.parametrize("alpha", ALPHAS)
def test_first_order_across_sticks_matches_reference_model_differences(alpha):
    """The same jets against differences of the independent scipy model (Radau, rtol
    1e-10), which locates each stick and breakaway itself. Measured at 1e-5 of alpha: the
    point 8 ms after the second stick within 3.3e-4 of the peak (dI_M/dT_DL; the
    reference's own error there, divided by the difference's step, dominates), every
    other point within 1.5e-5."""
    p = engine.load_preset().replace(**BANDED_PLANT)
    kw = dict(t_end_s=T_END, dt_out_s=DT_OUT, stick_band_rad_s=1e-3, derivative="rate")
    cl = trajectory(p, sensitivity="closed_loop", order=1, sensitivity_params=(alpha,), **kw)
    fd = central_difference(p, alpha, lambda q: trajectory(q, reference=True, **kw)[list(STATES.values())]
                            .to_numpy(), rel=1e-5)
    for j, st in enumerate(STATES):
        assert_close_to_peak(fd[:, j], cl[f"d{st}_d{alpha}"].to_numpy(), 1e-3, f"banded reference d{st}/d{alpha}")


def test_second_order_across_stuck_intervals_matches_differences_of_first_order():
    """The second-order jets across exactly propagated stuck intervals (and so through the
    K_V block flow of closed_loop._jet_stuck_flow, whose d2/dK_V2 and d2/dK_V dalpha terms
    nothing else exercises): BANDED_PLANT sticks three times in 40 s. Measured: within
    6.5e-5 of the peak everywhere (docs/MODEL.md said ~4e-3 across a stick before the
    stuck flow was exact)."""
    p = engine.load_preset().replace(**BANDED_PLANT)
    kw = dict(t_end_s=T_END, dt_out_s=DT_OUT, stick_band_rad_s=1e-3, derivative="rate")
    m = engine.simulate({k: [v] for k, v in p.as_dict().items()}, t_end_s=T_END, stick_band_rad_s=1e-3,
                        derivative="rate")
    assert m.stick_count.iloc[0] >= 2
    cl = trajectory(p, sensitivity="closed_loop", order=2, **kw)
    pairs = [(st, b) for st in ("beta", "beta_dot") for b in ALPHAS]
    cols = [f"d{st}_d{b}" for st, b in pairs]
    for alpha in ALPHAS:
        fd = central_difference(p, alpha, lambda q: trajectory(q, sensitivity="closed_loop", order=1, **kw)[cols]
                                .to_numpy(), rel=1e-5)
        for k, (st, b) in enumerate(pairs):
            pair = sorted((alpha, b), key=ALPHAS.index)
            sens = cl[f"d2{st}_d{pair[0]}_d{pair[1]}"].to_numpy()
            assert_close_to_peak(fd[:, k], sens, 1e-3, f"banded d2{st}/d{pair[0]}d{pair[1]}")
