"""Self-checks of the independent reference model (engine/reference.py).

These hold the reference to things it must satisfy on its own: the exact linear
closed-loop step response when friction vanishes, and a consistent hybrid event log.
They do not compare it with the fast engine (that is a separate test).
"""

import math

import numpy as np
import pytest
from scipy import signal

from gimbal_mc.engine.params import load_preset, make_options
from gimbal_mc.engine.reference import REFERENCE_METRIC_NAMES, reference_run

pytestmark = pytest.mark.slow


def _frictionless(p):
    # T_DL > 0 and sigma > 0 are required; sigma = 1e-9 makes the Dahl torque ~1e-9 in-lbf
    return p.replace(K_V=0.0, T_C=0.0, T_S=0.0, sigma=1e-9, K_s=0.0)


@pytest.mark.parametrize("derivative", ["rate", "error"])
def test_frictionless_equals_linear_closed_loop(derivative):
    p = _frictionless(load_preset("paper"))
    opts = make_options(t_end_s=40.0, dt_s=0.01, derivative=derivative, step_rad=1.0)
    res = reference_run(p, opts)
    assert res.status in ("ok", "unsettled_2pct", "unsettled")

    R, L, Kb, KT, J = p.R_M, p.L_M, p.K_BEMF, p.K_T, p.J_A
    Kp, Ki, Kd = p.Kp, p.Ki, p.Kd
    r = opts.step_rad
    # x = [I, beta, w, z]; V = Kp*(r - beta) + Ki*z - Kd*w, input u = r (a constant)
    A = np.array([
        [-R / L, -Kp / L, -(Kd + Kb) / L, Ki / L],
        [0.0, 0.0, 1.0, 0.0],
        [KT / J, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
    ])
    B = np.array([[Kp / L], [0.0], [0.0], [1.0]])
    x0 = np.zeros(4)
    if derivative == "error":
        x0[0] = Kd * r / L  # the derivative impulse, applied exactly
    sys = signal.StateSpace(A, B, np.eye(4), np.zeros((4, 1)))
    t = res.t_s
    _, _, x = signal.lsim(sys, U=np.full(t.size, r), T=t, X0=x0)

    for j, col in enumerate(["I_M_A", "beta_rad", "beta_dot_rad_s"]):
        ref = x[:, j]
        scale = max(np.max(np.abs(ref)), 1e-12)
        err = np.max(np.abs(res.states[col] - ref)) / scale
        assert err < 1e-6, (col, err)
    v_lin = Kp * (r - x[:, 1]) + Ki * x[:, 3] - Kd * x[:, 2]
    assert np.max(np.abs(res.states["V_M_V"] - v_lin)) / np.max(np.abs(v_lin)) < 1e-6
    # a frictionless gimbal never sticks: it reverses at every rate zero
    assert all(k in ("breakaway", "reverse") for _, k in res.events)
    assert res.events[0][1] == "breakaway" and res.events[0][0] == 0.0


def _check_event_log(res):
    """Stuck at t = 0; from stuck only a breakaway; from slipping a stick or a reversal."""
    times = [t for t, _ in res.events]
    assert all(b > a for a, b in zip(times, times[1:])), "event times not strictly increasing"
    stuck = True
    for t, kind in res.events:
        if stuck:
            assert kind == "breakaway", (t, kind)
            stuck = False
        else:
            assert kind in ("stick", "reverse"), (t, kind)
            stuck = kind == "stick"
    # every stick is followed by a breakaway (unless it is the last event)
    kinds = [k for _, k in res.events]
    for a, b in zip(kinds, kinds[1:]):
        if a == "stick":
            assert b == "breakaway"
    assert res.metrics["stick_count"] == kinds.count("stick")


def _check_friction_logic(res, p):
    """At sticks |N| <= T_S_eff, at reversals |N| > T_S_eff; stuck means beta_dot = 0."""
    t_eff = max(p.T_S, p.T_C)
    for t, kind in res.events:
        st = res.state_at([t])
        n = abs(p.K_T * st["I_M_A"][0] - st["T_D_inlbf"][0])
        if kind == "stick":
            assert n <= t_eff * (1 + 1e-9)
        elif kind == "reverse":
            assert n > t_eff
        else:
            assert n >= t_eff * (1 - 1e-6)
    stuck = res.states["mode"] == 0
    assert np.all(res.states["beta_dot_rad_s"][stuck] == 0.0)


@pytest.mark.parametrize("k_s", [0.0, 50.0])
def test_nominal_paper_runs(k_s):
    p = load_preset("paper").replace(K_s=k_s)
    opts = make_options(t_end_s=150.0)
    res = reference_run(p, opts)
    assert res.t_s.shape == (opts.n_steps + 1,)
    for col in ("I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"):
        assert res.states[col].shape == res.t_s.shape
        assert np.all(np.isfinite(res.states[col])), col
    assert set(REFERENCE_METRIC_NAMES) <= set(res.metrics)
    m = res.metrics
    assert math.isfinite(m["overshoot_pct"]) and m["overshoot_pct"] >= 0
    assert math.isfinite(m["iae"]) and m["iae"] > 0
    # peak: the max of beta on the grid cannot exceed the dense maximum
    beta_max = np.max(res.states["beta_rad"])
    assert beta_max <= 1.0 + m["overshoot_pct"] / 100 + 1e-12
    assert m["peak_voltage_V"] >= np.max(np.abs(res.states["V_M_V"])) - 1e-9
    _check_event_log(res)
    _check_friction_logic(res, p)


def test_no_static_friction_event_times_increase():
    p = load_preset("paper").replace(T_S=0.0)
    res = reference_run(p, make_options(t_end_s=150.0))
    _check_event_log(res)
    _check_friction_logic(res, p)


def test_stick_slip_hunting_consistent():
    # strong static friction and a fast integrator: repeated stick-slip near the target
    p = load_preset("paper").replace(T_S=40.0, T_C=2.0, Ki=2500.0)
    opts = make_options(t_end_s=150.0)
    fine = reference_run(p, opts, method="LSODA", rtol=1e-10, atol=1e-12)
    coarse = reference_run(p, opts, method="LSODA", rtol=1e-7, atol=1e-9)
    _check_event_log(fine)
    _check_friction_logic(fine, p)
    assert fine.metrics["stick_count"] >= 3
    assert [k for _, k in fine.events] == [k for _, k in coarse.events]
    assert np.max(np.abs(np.array([t for t, _ in fine.events]) - [t for t, _ in coarse.events])) < 1e-4
    # time stuck after the first breakaway, from the event log
    ev = fine.events
    stuck = sum((ev[i + 1][0] if i + 1 < len(ev) else 150.0) - t for i, (t, k) in enumerate(ev) if k == "stick")
    assert fine.metrics["time_stuck_s"] == pytest.approx(stuck, abs=1e-9)
    for k in ("overshoot_pct", "settling_time_5pct_s", "iae"):
        assert fine.metrics[k] == pytest.approx(coarse.metrics[k], rel=1e-4, abs=1e-6)
