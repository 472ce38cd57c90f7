"""The exact flow of a linear system (engine.linear_flow) and the stuck loop built on it.

Against scipy.linalg.expm (Pade, an independent algorithm) and, for the stuck closed loop,
against scipy's Radau on closed_loop_rhs itself: the stuck flow is only as exact as the
claim that the stuck loop is linear with the generator integrate.stuck_generator builds.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from gimbal_mc.engine import _layout, integrate
from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
from gimbal_mc.engine.linear_flow import MAX_LEVELS, build_ladder, flow
from gimbal_mc.engine.params import PARAMETER_NAMES, SimOptions, load_preset


def _ladder(gen, dt):
    n = gen.shape[0]
    lad = np.empty((MAX_LEVELS, n, n))
    levels = build_ladder(gen, dt, lad, np.zeros((2, n, n)))
    return lad, levels


def _flow(gen, lad, levels, dt, t, x):
    out = np.zeros_like(x)
    flow(lad, levels, gen, dt, t, x, out, np.zeros((2, x.size)))
    return out


@pytest.mark.parametrize("seed", [0, 2])
def test_flow_equals_the_matrix_exponential_at_any_time(seed):
    """A stiff generator (eigenvalues from -1e4 to +0.5, a constant forcing column, an
    eigenvector basis of condition ~10) at the grid step, at non-dyadic fractions of it
    and at 0. Measured against 40-digit mpmath: the flow is off by at most 3.3e-13 of the
    result's size, scipy's expm by 1.1e-13 (seed 0: 4e-14 and 3e-14), so 2e-12 of it
    separates the two algorithms' round-off from a wrong rung or a dropped digit."""
    rng = np.random.default_rng(seed)
    n = 6
    v = rng.normal(size=(n, n))
    a = v @ np.diag([-1e4, -300.0, -2.0, -0.1, 0.5, 0.0]) @ np.linalg.inv(v)
    gen = np.zeros((n + 1, n + 1))
    gen[:n, :n] = a
    gen[:n, n] = rng.normal(size=n) * 100.0
    dt = 0.05
    lad, levels = _ladder(gen, dt)
    assert 0 < levels < MAX_LEVELS
    x = np.append(rng.normal(size=n), 1.0)
    for t in (dt, dt / 3.0, 0.7 * dt, 1e-9, 0.0, dt * (1 - 1e-13)):
        want = expm(gen * t) @ x
        got = _flow(gen, lad, levels, dt, t, x)
        scale = np.abs(want).max() + np.abs(x).max()
        assert np.abs(got - want).max() <= 2e-12 * scale, (t, np.abs(got - want).max(), scale)


def test_a_generator_that_is_not_finite_is_reported_not_raised():
    gen = np.zeros((3, 3))
    gen[0, 1] = math.inf
    assert build_ladder(gen, 0.05, np.empty((MAX_LEVELS, 3, 3)), np.zeros((2, 3, 3))) == -1
    gen[0, 1] = math.nan
    assert build_ladder(gen, 0.05, np.empty((MAX_LEVELS, 3, 3)), np.zeros((2, 3, 3))) == -1


@pytest.mark.parametrize("limits,mode", [({}, integrate.MODE_STICK),
                                          ({"v_limit_V": 50.0}, integrate.MODE_STICK_SAT),
                                          ({"i_limit_A": 0.2}, integrate.MODE_STICK_ILIM)])
def test_stuck_flow_equals_radau_on_the_closed_loop(limits, mode):
    """The stuck loop of the default preset with its feedback filter, its derivative filter
    and each clamp: integrate.stuck_flow over one grid step and over a third of one
    against solve_ivp(Radau, rtol 1e-12) of closed_loop_rhs with s = 0."""
    opts = SimOptions(derivative_filter_N=20.0, **limits)
    p = load_preset()
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    nf = len(codes)
    fb = _layout.N_BASE + fb_rel
    ny = _layout.N_BASE + _layout.FILTER_STRIDE * nf + 1
    pe = extend_parameters(np.array([getattr(p, n) for n in PARAMETER_NAMES], dtype=np.float64), cfg)
    y0 = np.zeros(ny)
    y0[_layout.BETA] = 0.3 * opts.step_rad
    y0[_layout.T_D] = 1.5
    y0[_layout.I_M] = 0.01
    y0[_layout.Z] = 1e-3 if mode == integrate.MODE_STICK else 0.5
    y0[_layout.N_BASE:_layout.N_BASE + 4] = [1e-4, 2e-3, -1e-3, 0.2]
    got_mode, side = integrate.step_mode(y0, pe, 0.0, cfg, fb)
    assert got_mode == mode
    jac = np.zeros((ny, ny))
    integrate.linear_part(pe, cfg, mode, fb, codes, nf, jac)
    gen = np.zeros((ny + 1, ny + 1))
    integrate.stuck_generator(jac, y0, pe, cfg, fb, codes, nf, np.zeros(ny), gen)
    dt = 0.05
    lad, levels = _ladder(gen, dt)

    def rhs(_t, y):
        out = np.zeros(ny)
        integrate.closed_loop_rhs(y, pe, 0.0, cfg, fb, codes, nf, out)
        return out

    for t in (dt, dt / 3.0):
        out = np.zeros(ny)
        integrate.stuck_flow(lad, levels, gen, dt, y0, t, np.zeros((4, ny + 1)), out)
        ref = solve_ivp(rhs, (0.0, t), y0, method="Radau", rtol=1e-12, atol=1e-14).y[:, -1]
        assert integrate.step_mode(ref, pe, 0.0, cfg, fb)[0] == mode, "the case must stay in its mode"
        err = np.abs(out - ref) / (np.abs(ref) + np.abs(y0) + 1e-12)
        assert err.max() <= 1e-8, (t, int(err.argmax()), out, ref)
    # the frozen states' rows of exp(G dt) are unit rows, which the lean stuck grid step
    # relies on to copy them (integrate.stuck_grid_step): a term that moved beta, beta_dot
    # or T_D while stuck would break this, and the lean step with it
    frozen = [_layout.BETA, _layout.BETA_DOT, _layout.T_D]
    np.testing.assert_array_equal(lad[0][frozen], np.eye(ny + 1)[frozen])
    out = np.zeros(ny)
    integrate.stuck_flow(lad, levels, gen, dt, y0, dt, np.zeros((4, ny + 1)), out)
    lean = np.zeros(ny)
    integrate.stuck_grid_step(lad[None], 0, y0, lean)
    np.testing.assert_array_equal(lean, out)


def test_breakaway_is_located_at_the_root_of_the_exact_flow(default_loop):
    """integrate.locate_stuck_event on the default preset's stuck loop (its fed-back filter
    with the preset's K_s, or K_s = 0), from a held state whose current rises through the
    holding limit on its 1 ms transient early in the grid step: the returned instant is on
    the switched side, its state is the flow's there, and it is the root of the margin along
    scipy.linalg.expm's flow (brentq, an independent exponential and root) to 1e-11 of the
    step. The margin's own round-off moves the root by 1e-13 to 1e-12 of the step
    (integrate.ROOT_BRACKET_TOL), so a search stopped on its bracket is well inside that.
    Failed (checked) with the search's fallback a plain secant, which crept from the step's
    end and stopped at its 60 tries 3.3 ms past the root, and with a search that stops at
    its first crossed point."""
    from scipy.optimize import brentq

    opts, p, cfg, codes, nf, fb, ny, pe = default_loop
    y0 = np.zeros(ny)
    y0[_layout.BETA] = 0.3 * opts.step_rad
    # the command's steady current holds 0.05 in-lbf more than the limit, and the current
    # starts at a tenth of it: it rises through the limit on L_M/R_M = 1 ms, early in the
    # step and curved (a secant through the step's ends lands far from the root)
    i_steady = (max(p.T_S, p.T_C) + 0.05) / p.K_T
    y0[_layout.I_M] = 0.1 * i_steady
    y0[_layout.Z] = (p.R_M * i_steady - p.Kp * (opts.step_rad - y0[_layout.BETA])) / p.Ki
    mode, side = integrate.step_mode(y0, pe, 0.0, cfg, fb)
    assert mode == integrate.MODE_STICK
    jac = np.zeros((ny, ny))
    integrate.linear_part(pe, cfg, mode, fb, codes, nf, jac)
    gen = np.zeros((ny + 1, ny + 1))
    integrate.stuck_generator(jac, y0, pe, cfg, fb, codes, nf, np.zeros(ny), gen)
    dt = opts.dt_s
    lad, levels = _ladder(gen, dt)
    fw = np.zeros((4, ny + 1))

    def state(t):
        out = np.zeros(ny)
        integrate.stuck_flow(lad, levels, gen, dt, y0, t, fw, out)
        return out

    def margin(y):
        return integrate.event_margin(y, pe, 0.0, 0.0, cfg, fb, integrate.MOTION)

    y_end = state(dt)
    assert margin(y0) > 0.0 and integrate.event_switched(y_end, pe, 0.0, 0.0, cfg, fb, integrate.MOTION)
    out = y_end.copy()
    h = integrate.locate_stuck_event(y0, dt, margin(y_end), pe, 0.0, cfg, fb, integrate.MOTION, lad, levels, gen, dt,
                                     fw, np.zeros(ny), np.zeros(ny), out)
    assert 0.0 < h < 0.5 * dt
    assert integrate.event_switched(out, pe, 0.0, 0.0, cfg, fb, integrate.MOTION)
    np.testing.assert_array_equal(out, state(h))
    x0 = np.append(y0, 1.0)
    root = brentq(lambda t: margin((expm(gen * t) @ x0)[:ny]), 0.0, dt, xtol=1e-18, rtol=4 * np.finfo(float).eps)
    assert abs(h - root) <= 1e-11 * dt, (h, root, (h - root) / dt)
