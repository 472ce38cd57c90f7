"""Guards of the model's wiring (issue 13 item 5): three places where two codings of one
thing must agree and nothing else would notice if they drifted apart.

1. The kernels' column constants (engine/_layout.py) against the names the Python side
   uses for the same columns (params, metrics). Catches a parameter, state, metric or
   status inserted, removed or reordered on one side only: the kernels would then read
   T_C where they mean T_DL, or write the stick count under "time_stuck_s", silently.
2. The W-method's stage matrix, engine.integrate.linear_part, against a central-difference
   Jacobian of the right-hand side it stands for (engine.integrate.closed_loop_rhs), in
   every mode of engine.integrate.N_MODES. A W-method keeps its order with ANY matrix, so
   a wrong entry costs no accuracy test anything: it only loses the implicit treatment
   of that term (a stiff term left explicit: a step size limit, or a blow-up at a large
   gain or filter N that looks like a physical instability). Catches a dropped, doubled,
   mis-signed or mis-placed entry (e.g. the K_s feedback column, the 1/L_M couplings, the
   anti-windup rows, the filtered derivative's rows) and a mode whose matrix is built
   for another mode's right-hand side.
3. The float engine (engine.trajectory, sensitivity=None) against the jet engine's
   values (engine.closed_loop.closed_loop_trajectory) over a whole default-preset run
   that sticks, bit for bit: both evaluate engine.model's one coding of the right-hand
   side, but the jet engine restates the stepping loop (the step, the event location and
   the jump across stick/breakaway events), and its derivatives are only right if its
   values are the float engine's. Catches any divergence of the two loops (the sub-step
   plan, the velocity-band test, the event handling, the double steps).

How each was checked to fail is noted on the test.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine import _layout, integrate
from gimbal_mc.engine.closed_loop import closed_loop_trajectory
from gimbal_mc.engine.control import command_voltage
from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
from gimbal_mc.engine.metrics import METRIC_NAMES, STATUS_NAMES
from gimbal_mc.engine.params import (PARAMETER_NAMES, SENSITIVITY_PARAMS, STATE_NAMES, Parameters, SimOptions,
                                     load_preset, make_options)


# ----------------------------------------------------------------------------- 1. layout

def _constants(prefix: str) -> dict[str, int]:
    return {k: v for k, v in vars(_layout).items() if k.startswith(prefix) and k.isupper()}


def test_parameter_columns_follow_parameter_names():
    """Each parameter column constant is the index of its symbol (SIGMA <-> "sigma",
    KP <-> "Kp", N_D <-> "n_D"), and N_PARAMS is their number. Fails (checked) when two
    symbols swap in params.PARAMETER_SPECS, or a parameter is added on one side only."""
    for j, name in enumerate(PARAMETER_NAMES):
        const = name.upper()
        assert hasattr(_layout, const), f"_layout has no column constant {const} for parameter {name!r}"
        assert getattr(_layout, const) == j, f"_layout.{const} = {getattr(_layout, const)}, but {name!r} is column {j}"
    assert _layout.N_PARAMS == len(PARAMETER_NAMES)
    # the rows the kernels get are built in this order from the dataclass's fields
    assert tuple(f.name for f in dataclasses.fields(Parameters)) == PARAMETER_NAMES
    # the derived constants extend_parameters appends must not overwrite a parameter
    derived = [_layout.INV_L_M, _layout.INV_J_A, _layout.INV_T_DL, _layout.AW_GAIN]
    assert sorted(derived) == list(range(_layout.N_PARAMS, _layout.N_EXTENDED))


def test_state_indices_follow_state_names():
    """I_M, BETA, BETA_DOT, T_D are the indices of params.STATE_NAMES (which also names
    the filter columns d{state}_d{param}); a filter block is one plant state vector."""
    for j, name in enumerate(STATE_NAMES):
        const = name.upper()
        assert getattr(_layout, const) == j, f"_layout.{const} = {getattr(_layout, const)}, but {name!r} is state {j}"
    assert _layout.N_PLANT == _layout.FILTER_STRIDE == len(STATE_NAMES)
    assert _layout.Z == _layout.N_PLANT and _layout.N_BASE == _layout.Z + 1
    # the record columns after t_s are the plant states, in this order
    assert integrate.REC_BASE[1:5] == ("I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf")
    for j, name in enumerate(SENSITIVITY_PARAMS):
        assert getattr(_layout, "ALPHA_" + name.upper()) == j


# M_* constant -> its metric's name (the names are not derivable from the constants)
METRIC_COLUMNS = {
    "M_OVERSHOOT": "overshoot_pct", "M_PEAK_TIME": "peak_time_s", "M_RISE": "rise_time_s",
    "M_TS2": "settling_time_2pct_s", "M_TS5": "settling_time_5pct_s", "M_SSE": "steady_state_error_rad",
    "M_IAE": "iae", "M_ISE": "ise", "M_ENERGY": "control_energy_V2s", "M_COST": "quadratic_cost",
    "M_PEAK_V": "peak_voltage_V", "M_PEAK_I": "peak_current_A", "M_STICKS": "stick_count",
    "M_STUCK_TIME": "time_stuck_s",
}


def test_metric_columns_follow_metric_names():
    """Each M_* column is the index of its name in metrics.METRIC_NAMES; every M_* constant
    and every name is in METRIC_COLUMNS (a new metric must be added to both sides and
    here). Fails (checked) when two names swap in METRIC_NAMES."""
    assert set(_constants("M_")) == set(METRIC_COLUMNS), "a metric column constant without an entry here, or gone"
    assert sorted(METRIC_COLUMNS.values()) == sorted(METRIC_NAMES)
    for const, name in METRIC_COLUMNS.items():
        assert getattr(_layout, const) == METRIC_NAMES.index(name), f"_layout.{const} is not the column of {name!r}"
    assert _layout.N_METRICS == len(METRIC_NAMES)


def test_status_codes_follow_status_names():
    """ST_<NAME> is the index of <name> in metrics.STATUS_NAMES (simulate() turns the codes
    into those categories), and every code has a name."""
    codes = _constants("ST_")
    assert {k[3:].lower() for k in codes} == set(STATUS_NAMES)
    for const, code in codes.items():
        assert STATUS_NAMES[code] == const[3:].lower(), f"_layout.{const} = {code} is status {STATUS_NAMES[code]!r}"


# --------------------------------------------------------------------- 2. linear part

KS = load_preset().K_s  # the preset's effective gain (large: its column dominates the I_M row)
HAS_I_LIMIT = "i_limit_A" in {f.name for f in dataclasses.fields(SimOptions)}
#: perturbation of each state component; the non-Dahl rows are linear in the state within a
#: mode, so the difference is exact up to round-off for any step that stays in the mode
H = 1e-3
#: relative tolerance on an entry, on top of the difference's round-off (see _compare)
RTOL = 1e-9


# (derivative, derivative filter N, K_s, extra options): the feedback filter at K_s != 0
# (fb = N_BASE + fb_rel), none at K_s = 0 (fb = -1, nf = 0, as simulate runs it); with all
# three filter codes and another fed-back state; and at K_s = 0 with the filters run
# anyway (trajectory(sensitivity="plant"): nf > 0, fb = -1)
FILTER_SETS = {
    "no_feedback": (0.0, {}),
    "feedback": (KS, {}),
    "all_filters_fb_T_C_beta": (KS, {"feedback_param": "T_C", "feedback_state": "beta",
                                     "plant_sensitivities": ("K_V", "T_DL")}),
    "all_filters_no_feedback": (0.0, {"plant_sensitivities": ("K_V", "T_C", "T_DL")}),
}
CASES = [(d, n, fs) for d in ("rate", "error") for n in (math.inf, 20.0) for fs in FILTER_SETS]


def _kernel_inputs(derivative, n_d, filter_set, limits):
    ks, extra = FILTER_SETS[filter_set]
    unlimited = {"v_limit_V": math.inf, **({"i_limit_A": math.inf} if HAS_I_LIMIT else {})}
    opts = SimOptions(derivative=derivative, derivative_filter_N=n_d, **{**unlimited, **extra, **limits})
    p = load_preset().replace(K_s=ks)
    cfg = pack_options(opts)
    codes, fb_rel = filter_codes(opts)
    # as integrate.run_batch / simulate_sample choose them
    always = bool(opts.plant_sensitivities)
    nf = len(codes) if (always or ks != 0.0) else 0
    fb = _layout.N_BASE + fb_rel if (nf > 0 and ks != 0.0) else -1
    ny = _layout.N_BASE + _layout.FILTER_STRIDE * nf + (1 if n_d < math.inf else 0)
    pe = extend_parameters(np.array([getattr(p, n) for n in PARAMETER_NAMES], dtype=np.float64), cfg)
    return opts, pe, cfg, codes, nf, fb, ny


def _state(pe, cfg, fb, ny, s, v_target, opts):
    """A state with every component nonzero (so a wrong column cannot hide behind a zero)
    whose commanded voltage is v_target (set through the integrator state z)."""
    rng = np.random.default_rng(7)
    y = rng.uniform(-0.01, 0.01, ny)
    y[_layout.I_M] = 0.5
    # beta near the step on the error, near 0 on the angle: the derivative's input, and so
    # the size of the Kd*N terms (and the difference's round-off), stays small
    y[_layout.BETA] = opts.step_rad - 0.02 if opts.derivative == "error" else 0.02
    y[_layout.BETA_DOT] = 0.3 * s if s != 0.0 else 0.02  # any value: stuck, the column must still be right
    y[_layout.T_D] = 3.0
    if opts.derivative_filter_N < math.inf:  # keep Kd*N*(d - x_D) moderate
        d = (opts.step_rad - y[_layout.BETA]) if opts.derivative == "error" else -y[_layout.BETA]
        y[ny - 1] = d + 2e-3
    v0 = command_voltage(y, pe, cfg, fb)
    y[_layout.Z] += (v_target - v0) / pe[_layout.KI]
    return y


def _limit_variants():
    out = [{}, {"v_limit_V": 2000.0}]
    if HAS_I_LIMIT:
        out.append({"i_limit_A": 5.0})  # R_M*i_limit_A = 500 V: the current limit, not the bus
    return out


def _probe_point(derivative, n_d, filter_set, mode):
    """Options and a state (and s) that put step_mode into ``mode`` at the state and at
    every perturbed state of the probe. None if no candidate does."""
    for limits in _limit_variants():
        opts, pe, cfg, codes, nf, fb, ny = _kernel_inputs(derivative, n_d, filter_set, limits)
        for s in (1.0, 0.0, -1.0):
            for v_target in (0.0, 2e4, -2e4):
                y = _state(pe, cfg, fb, ny, s, v_target, opts)
                points = [y] + [y + sg * H * np.eye(ny)[j] for j in range(ny) for sg in (1.0, -1.0)]
                if all(integrate.step_mode(q, pe, s, cfg, fb)[0] == mode for q in points):
                    return opts, pe, cfg, codes, nf, fb, ny, s, y
    return None


def _dahl_rows(nf):
    """The rows linear_part leaves out on purpose: the Dahl law and each filter's Dahl row."""
    return [_layout.T_D] + [_layout.N_BASE + _layout.FILTER_STRIDE * k + 3 for k in range(nf)]


def _compare(derivative, n_d, filter_set, mode):
    """(linear part, probed Jacobian, tolerance, mask of the compared entries)."""
    found = _probe_point(derivative, n_d, filter_set, mode)
    assert found is not None, (f"no probe state puts step_mode into mode {mode} ({_mode_name(mode)}): extend "
                               "_limit_variants / _probe_point for it")
    opts, pe, cfg, codes, nf, fb, ny, s, y = found
    a = np.zeros((ny, ny))
    integrate.linear_part(pe, cfg, mode, fb, codes, nf, a)
    jac = np.zeros((ny, ny))
    fp, fm, f0 = np.zeros(ny), np.zeros(ny), np.zeros(ny)
    integrate.closed_loop_rhs(y, pe, s, cfg, fb, codes, nf, f0)
    fmax = np.abs(f0)
    for j in range(ny):
        e = np.eye(ny)[j] * H
        integrate.closed_loop_rhs(y + e, pe, s, cfg, fb, codes, nf, fp)
        integrate.closed_loop_rhs(y - e, pe, s, cfg, fb, codes, nf, fm)
        jac[:, j] = (fp - fm) / (2.0 * H)
        fmax = np.maximum(fmax, np.maximum(np.abs(fp), np.abs(fm)))
    # round-off of the difference: each f_i is a sum of terms no larger than
    # |f_i| + sum_k |A_ik|*|y_k|, each evaluation is off by a few ulps of that, and the
    # difference divides by 2H
    terms = fmax + np.abs(a) @ (np.abs(y) + H)
    tol = RTOL * np.abs(a) + 8.0 * np.finfo(float).eps * terms[:, None] / H
    mask = np.ones((ny, ny), dtype=bool)
    if s != 0.0:
        # while stuck there is nothing to leave out: the Dahl law is frozen and the filters'
        # Dahl rows are linear, so the stuck flow (integrate.stuck_generator) is exact
        mask[_dahl_rows(nf), :] = False
    return a, jac, tol, mask, codes, nf


def _mode_name(mode):
    names = [k for k, v in vars(integrate).items() if k.startswith("MODE_") and v == mode]
    return names[0] if names else str(mode)


@pytest.mark.parametrize("mode", range(integrate.N_MODES), ids=_mode_name)
@pytest.mark.parametrize("derivative,n_d,filter_set", CASES,
                         ids=[f"{d}-N{n:g}-{fs}" for d, n, fs in CASES])
def test_linear_part_matches_the_probed_jacobian(derivative, n_d, filter_set, mode):
    """Every entry of linear_part but the Dahl rows equals the central-difference Jacobian of
    closed_loop_rhs at a state in that mode, to 1e-9 relative plus the difference's
    round-off bound (at most 7e-9 of an entry here; the measured differences are under
    1/20 of that bound). Checked to fail, each in a scratch copy of engine/integrate.py:
    the K_s column dropped from the I_M row ([0,7]: 0 vs 2.2e6, feedback cases), the
    anti-windup z column dropped (saturated modes), Kd*N left out of dV/dbeta (filtered
    cases), the slip rows kept while stuck, -K_V/J_A written as -K_V, and, at the current
    limit, the back-EMF column not cancelled in the I_M row."""
    a, jac, tol, mask, codes, nf = _compare(derivative, n_d, filter_set, mode)
    bad = np.argwhere(mask & (np.abs(jac - a) > tol))
    assert not len(bad), "linear_part differs from the probed Jacobian at " + "; ".join(
        f"[{i},{j}]: linear_part {a[i, j]!r}, probed {jac[i, j]!r}" for i, j in bad)


# ----------------------------------------------------------------- 3. float vs jet values

VALUE_COLUMNS = ["I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]
DT_OUT = 0.05  # every grid point
#: The two engines run the model's one coding (engine.model) on floats and on jets, whose
#: value components are computed by the float operations themselves (engine.jets), with the
#: same step, stage arithmetic, event search and flow: so the values agree bit for bit.
#: (Before the model was written once, jet_rhs's own operation order left them 1e-14 apart,
#: and 3e-9 A after a stick, where the event searches stopped on those ulps.)


@pytest.fixture(scope="module", params=["K_s=0", "K_s=preset"])
def float_and_jet(request):
    p = load_preset()
    if request.param == "K_s=0":
        p = p.replace(K_s=0.0)
    opts = make_options()  # the default preset's options: 150 s, derivative on error, velocity band
    m = engine.simulate(None, preset=p, t_end_s=opts.t_end_s).iloc[0]
    fast = engine.trajectory(p, sensitivity=None, dt_out_s=DT_OUT, t_end_s=opts.t_end_s)
    jet = closed_loop_trajectory(p, opts, dt_out_s=DT_OUT, params=("K_V",), order=1)
    return m, fast, jet


def test_float_and_jet_values_agree_on_a_run_that_sticks(float_and_jet):
    """The float and the jet engine's values, over the whole run, bit for bit. Checked to
    fail, each in a scratch copy of the engine: the velocity-band test dropped from run_jets,
    and the jets' W matrix built for a step 1 + 1e-12 times dt_s."""
    m, fast, jet = float_and_jet
    assert m.status == "ok" and m.stick_count >= 2, "the case must stick for the events to be exercised"
    assert len(fast) == len(jet) == round(make_options().t_end_s / DT_OUT) + 1
    np.testing.assert_array_equal(fast.t_s.to_numpy(), jet.t_s.to_numpy())
    for col in VALUE_COLUMNS:
        f, j = fast[col].to_numpy(), jet[col].to_numpy()
        differ = np.flatnonzero(f != j)
        assert not len(differ), (f"{col}: {len(differ)} points differ, the first at t = {fast.t_s[differ[0]]} s: "
                                 f"float {f[differ[0]]!r}, jet {j[differ[0]]!r}")
