"""The jet number type (engine/jets.py) and the model on jets (engine.model through
engine.closed_loop.jet_rhs), against central differences of the same code on floats.

The sensitivity engine differentiates the model by running engine.model's functions on
jets. Two things must hold for that to be right: each jet operation carries the first and
second derivatives of its float twin, and the value it carries is the float result, bit for
bit (so the two engines take the same branches, steps and events). Both are checked here:
operation by operation on an expression that uses every one the model may use, and on the
closed loop's right-hand side in each of its modes (engine.integrate.N_MODES).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from gimbal_mc.engine import _layout, integrate
from gimbal_mc.engine.closed_loop import _parameter_jets, jet_rhs
from gimbal_mc.engine.control import command_voltage
from gimbal_mc.engine.jets import M, N_COMPONENTS, PAIRS, jet_array, like, pair_index, value
from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
from gimbal_mc.engine.params import PARAMETER_NAMES, SENSITIVITY_PARAMS, SimOptions, load_preset
from gimbal_mc.engine.plant import dahl_shape

PARAM_COLUMNS = [getattr(_layout, a.upper()) for a in SENSITIVITY_PARAMS]


# ------------------------------------------------------------------ the operations

@numba.njit
def _expression(a, b, c):
    """Every operation engine.jets defines, on floats or on jets alike."""
    u = a * b - c / a + 2.0 * b - 1.5 + (3.0 - c) * 0.5 - 2 * a
    u = u / (1.0 + a * a) + 2.0 / b - b / 4.0
    v = -u + abs(c - 1.0) ** 2.5 + math.copysign(abs(b) ** 1.5, c - 0.7) + abs(a - b) + math.copysign(a - 3.0, c - 0.7)
    w = max(a, b * 0.9) * (v if v > a else like(0.25, a) + v)
    if w <= c or c >= 10.0 or w == 1e9 or w != w:
        w = w * 1.0001
    if w < 2.0 * c and w > -1e9:
        w = w + 0.125
    w += a
    w -= 0.5 * b
    w *= 1.1
    w /= 1.3
    return w


@numba.njit
def _on_jets(x):
    seeds = np.zeros((M, N_COMPONENTS))
    for i in range(M):
        seeds[i, 0] = x[i]
        seeds[i, 1 + i] = 1.0
    xs = jet_array(seeds)
    r = np.zeros((1, N_COMPONENTS))
    out = jet_array(r)
    out[0] = _expression(xs[0], xs[1], xs[2])
    return r[0]


@numba.njit
def _on_floats(x):
    return _expression(x[0], x[1], x[2])


def _fd_gradient_hessian(fun, x, h):
    """Central first and second differences of fun at x, steps h (each component)."""
    n = len(x)
    e = np.eye(n) * h
    grad = np.array([(fun(x + e[i]) - fun(x - e[i])) / (2.0 * h) for i in range(n)])
    hess = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            hess[i, j] = (fun(x + e[i] + e[j]) - fun(x + e[i] - e[j]) - fun(x - e[i] + e[j])
                          + fun(x - e[i] - e[j])) / (4.0 * h * h)
    return grad, hess


# a, b, c: both sides of each comparison and sign, away from the kinks
POINTS = [(0.8, 1.3, 2.1), (1.7, -0.6, 0.3), (-0.9, 2.2, 1.4), (2.5, 0.4, -1.2)]


@pytest.mark.parametrize("x", POINTS, ids=[str(p) for p in POINTS])
def test_jet_operations_carry_the_float_value_and_its_derivatives(x):
    """The value is the float result exactly; gradient and Hessian match central differences
    (h = 1e-4: truncation ~1e-8, round-off ~1e-12/h^2 = 1e-4 of the second differences'
    scale at worst; measured at most 2e-7). Fails (checked) with the product's
    a_i*b_j + a_j*b_i term halved, with the quotient's r_i*b_j term dropped, and with abs
    keeping the slope +1 for a negative value."""
    x = np.array(x)
    jet = _on_jets(x)
    assert jet[0] == _on_floats(x)
    grad, hess = _fd_gradient_hessian(_on_floats, x, 1e-4)
    np.testing.assert_allclose(jet[1:1 + M], grad, rtol=1e-6, atol=1e-6)
    for i, j in PAIRS:
        assert jet[pair_index(i, j)] == pytest.approx(hess[i, j], rel=1e-4, abs=1e-4), (i, j)


@numba.njit
def _value_and_like(x):
    seeds = np.zeros((1, N_COMPONENTS))
    seeds[0, 0] = x
    seeds[0, 1] = 1.0
    a = jet_array(seeds)[0]
    c = like(2.5, a)
    return value(a), value(c), c.c[1], like(2.5, x), value(x)


def test_value_and_like_keep_the_kind_of_number():
    assert _value_and_like(0.75) == (0.75, 2.5, 0.0, 2.5, 0.75)


@numba.njit
def _write_and_read(arr):
    v = jet_array(arr)
    v[0] = 3.5  # a float: a constant jet
    v[1] = v[2] * 2.0
    return v.shape[0]


def test_a_vector_of_jets_reads_and_writes_rows():
    arr = np.arange(3 * N_COMPONENTS, dtype=float).reshape(3, N_COMPONENTS)
    want = arr.copy()
    want[0] = 0.0
    want[0, 0] = 3.5
    want[1] = 2.0 * want[2]
    assert _write_and_read(arr) == 3
    np.testing.assert_array_equal(arr, want)


@numba.njit
def _at_zero(n):
    seeds = np.zeros((1, N_COMPONENTS))
    seeds[0, 1] = 1.0  # the value 0, d/dalpha_0 = 1
    a = jet_array(seeds)[0]
    r = np.zeros((3, N_COMPONENTS))
    out = jet_array(r)
    out[0] = a ** 1.0
    out[1] = a ** 2.0
    out[2] = dahl_shape(a, n)
    return r


@pytest.mark.parametrize("n", [1.0, 1.5, 3.0])
def test_derivatives_at_a_zero_value(n):
    """x**1 keeps its slope 1 and x**2 its second derivative 2 at x = 0, and the Dahl law's
    D(a) = |a|^n sgn a its slope D'(0), 1 at n = 1 and 0 above (both once zeroed there)."""
    r = _at_zero(n)
    d1, d2 = 1, pair_index(0, 0)
    assert (r[0, 0], r[0, d1], r[0, d2]) == (0.0, 1.0, 0.0)
    assert (r[1, 0], r[1, d1], r[1, d2]) == (0.0, 0.0, 2.0)
    assert (r[2, 0], r[2, d1]) == (0.0, 1.0 if n == 1.0 else 0.0)


# ------------------------------------------------------------------ the model on jets

KS = load_preset().K_s

#: (name, options, K_s, n_D, s, commanded voltage): each mode of the closed loop, with the
#: feedback filter, all three filters, the derivative filter, the bus and the current limit
CASES = [
    ("slip+", {}, KS, 2.0, 1.0, 50.0),
    ("slip-", {}, KS, 2.0, -1.0, -50.0),
    ("stuck", {}, KS, 2.0, 0.0, 20.0),
    ("slip_no_feedback", {}, 0.0, 2.0, 1.0, 30.0),
    ("slip_dahl_n1.5", {}, KS, 1.5, -1.0, 40.0),
    ("all_filters_rate_N20", {"derivative": "rate", "derivative_filter_N": 20.0, "feedback_param": "T_C",
                              "plant_sensitivities": ("K_V", "T_C", "T_DL")}, KS, 2.0, 1.0, 10.0),
    ("bus_saturated", {"v_limit_V": 100.0}, KS, 2.0, 1.0, 2e4),
    ("bus_saturated_stuck", {"v_limit_V": 100.0}, KS, 2.0, 0.0, -2e4),
    ("current_limited", {"i_limit_A": 5.0}, KS, 2.0, -1.0, -2e4),
    ("current_limited_stuck", {"i_limit_A": 5.0}, KS, 2.0, 0.0, 2e4),
]


def _inputs(opts_kw, ks, n_d):
    unlimited = {"v_limit_V": math.inf, "i_limit_A": math.inf}
    opts = SimOptions(**{**unlimited, **opts_kw})
    p = load_preset().replace(K_s=ks, n_D=n_d)
    row = np.array([getattr(p, n) for n in PARAMETER_NAMES], dtype=np.float64)
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    nf = len(codes) if (ks != 0.0 or opts.plant_sensitivities) else 0
    codes = codes[:nf]
    fb = _layout.N_BASE + fb_rel if (nf > 0 and ks != 0.0) else -1
    ny = _layout.N_BASE + _layout.FILTER_STRIDE * nf + (1 if opts.derivative_filter_N < math.inf else 0)
    return opts, row, cfg, codes, nf, fb, ny


def _state(row, cfg, fb, ny, s, v_cmd, opts, rng):
    y = rng.uniform(-0.01, 0.01, ny)
    y[_layout.I_M] = 0.5
    y[_layout.BETA] = opts.step_rad - 0.02
    y[_layout.BETA_DOT] = 0.3 * s
    y[_layout.T_D] = 0.3 * row[_layout.T_DL] * (s if s != 0.0 else 1.0)  # a = 0.7 while slipping
    pe = extend_parameters(row, cfg)
    y[_layout.Z] += (v_cmd - command_voltage(y, pe, cfg, fb)) / pe[_layout.KI]
    return y


@pytest.mark.parametrize("name,opts_kw,ks,n_d,s,v_cmd", CASES, ids=[c[0] for c in CASES])
def test_the_model_on_jets_is_the_float_model_and_its_derivatives(name, opts_kw, ks, n_d, s, v_cmd):
    """closed_loop_rhs on jets (jet_rhs) along the path y + sum_i t_i d_i, alpha + t (K_V, T_C,
    T_DL), with random state directions d_i: its value is the float closed_loop_rhs's bit for
    bit, and its gradient and Hessian in t match central differences of the float function
    along the same path, for every state component and the applied voltage. Tolerance: 1e-7
    (first) and 1e-6 (second) of each component's size, plus three times the gap between the
    differences at steps h and h/2 (measured: at most 0.44 of the tolerance). Fails (checked)
    with 1/T_DL left a constant jet in _parameter_jets, and with the jet operation faults
    of the test above."""
    rng = np.random.default_rng(11)
    opts, row, cfg, codes, nf, fb, ny = _inputs(opts_kw, ks, n_d)
    y0 = _state(row, cfg, fb, ny, s, v_cmd, opts, rng)
    alpha0 = row[PARAM_COLUMNS]
    # dy/dalpha_i along the path: a change of 1e-2 of each state's size per unit relative change of alpha_i
    dirs = rng.uniform(-1.0, 1.0, (M, ny)) * 1e-2 * (np.abs(y0) + 1e-2) / alpha0[:, None]

    def float_rhs(d_alpha):
        """f and V_M on floats at alpha0 + d_alpha (M,) and the state y0 + d_alpha @ dirs."""
        r = row.copy()
        r[PARAM_COLUMNS] = alpha0 + d_alpha
        f = np.zeros(ny)
        v = integrate.closed_loop_rhs(y0 + d_alpha @ dirs, extend_parameters(r, cfg), s, cfg, fb, codes, nf, f)
        return np.append(f, v)

    yj = np.zeros((ny, N_COMPONENTS))
    yj[:, 0] = y0
    yj[:, 1:1 + M] = dirs.T
    fj = np.zeros((ny, N_COMPONENTS))
    vm = np.zeros((1, N_COMPONENTS))
    jet_rhs(yj, _parameter_jets(extend_parameters(row, cfg)), s, cfg, fb, codes, nf, fj, vm)
    jets = np.vstack([fj, vm])
    f0 = float_rhs(np.zeros(M))
    np.testing.assert_array_equal(jets[:, 0], f0)
    h = 2e-3 * alpha0
    e = np.diag(h)
    size = np.abs(f0) + 1e-9 * np.abs(f0).max()

    def first(i, a):
        return (float_rhs(a * e[i]) - float_rhs(-a * e[i])) / (2.0 * a * h[i])

    def second(i, j, a):
        return (float_rhs(a * (e[i] + e[j])) - float_rhs(a * (e[i] - e[j])) - float_rhs(a * (e[j] - e[i]))
                + float_rhs(-a * (e[i] + e[j]))) / (4.0 * a * a * h[i] * h[j])

    # each difference at steps h and h/2: their gap bounds the finer one's error (truncation
    # and the round-off of the large feedback terms, which cancel in f), so a derivative off
    # by more than the differences can tell fails
    for i in range(M):
        coarse, fine = first(i, 1.0), first(i, 0.5)
        tol = 1e-7 * (np.abs(fine) + size / alpha0[i]) + 3.0 * np.abs(coarse - fine)
        bad = np.abs(jets[:, 1 + i] - fine) > tol
        assert not bad.any(), (f"d/d{SENSITIVITY_PARAMS[i]} of rows {np.flatnonzero(bad)}: jets {jets[bad, 1 + i]}, "
                               f"differences {fine[bad]}")
    for i, j in PAIRS:
        coarse, fine = second(i, j, 1.0), second(i, j, 0.5)
        tol = 1e-6 * (np.abs(fine) + size / (alpha0[i] * alpha0[j])) + 3.0 * np.abs(coarse - fine)
        got = jets[:, pair_index(i, j)]
        bad = np.abs(got - fine) > tol
        assert not bad.any(), (f"d2/d{SENSITIVITY_PARAMS[i]}d{SENSITIVITY_PARAMS[j]} of rows {np.flatnonzero(bad)}: "
                               f"jets {got[bad]}, differences {fine[bad]}")
