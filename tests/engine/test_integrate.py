"""Batch integrator: determinism, failure as data, options that change the control law."""

import math

import numba
import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.params import EXACT_MODEL_OPTIONS, FRICTION_NAMES, load_preset, make_options
from gimbal_mc.engine.reference import reference_run


def samples(n, seed=3, level=0.5):
    base = load_preset()
    rng = np.random.default_rng(seed)
    return pd.DataFrame({k: getattr(base, k) * rng.uniform(1 - level, 1 + level, n) for k in FRICTION_NAMES})


def as_array(df):
    return df.drop(columns=["status"]).to_numpy(dtype=float), df.status.to_numpy()


def test_bitwise_identical_whatever_batch_size_chunking_and_threads():
    s = samples(48)
    full, st = as_array(engine.simulate(s, gain=50.0, t_end_s=60.0))
    chunks = [engine.simulate(s.iloc[a:b], gain=50.0, t_end_s=60.0) for a, b in ((0, 5), (5, 6), (6, 48))]
    chunked, st2 = as_array(pd.concat(chunks))
    previous = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        single, st3 = as_array(engine.simulate(s, gain=50.0, t_end_s=60.0))
    finally:
        numba.set_num_threads(previous)
    reordered, st4 = as_array(engine.simulate(s.iloc[::-1], gain=50.0, t_end_s=60.0).iloc[::-1])
    for other in (chunked, single, reordered):
        assert np.array_equal(full, other, equal_nan=True)
    assert (st == st2).all() and (st == st3).all() and (st == st4).all()


def test_a_failing_sample_is_a_status_and_the_batch_goes_on():
    s = pd.DataFrame({"Kd": [17530.0, 0.0, 17530.0], "Kp": [7430.0, 7430.0, 7430.0], "Ki": [250.0, 2.5e6, 250.0]})
    out = engine.simulate(s, gain=0.0, t_end_s=150.0)
    assert list(out.status[[0, 2]]) == ["ok", "ok"]
    assert out.status[1] in ("diverged", "nonfinite")
    assert out.iloc[1][list(engine.METRIC_NAMES)].isna().all()
    limited = engine.simulate(s.iloc[:1], gain=0.0, max_events=1)
    assert limited.status[0] == "event_limit"


def test_unsettled_is_reported_not_invented():
    short = engine.simulate(None, gain=0.0, t_end_s=2.0).iloc[0]  # still rising
    assert short.status == "unsettled" and np.isnan(short.settling_time_5pct_s)
    mid = engine.simulate(None, gain=0.0, t_end_s=20.0).iloc[0]
    assert mid.status == "unsettled_2pct"
    assert np.isnan(mid.settling_time_2pct_s) and mid.settling_time_5pct_s < 50.0


@pytest.mark.parametrize("options", [
    {"v_limit_V": 2000.0},
    {"v_limit_V": 2000.0, "anti_windup_time_s": 5.0},
    {"derivative": "error"},
    {"step_rad": -0.5},
    {"feedback_param": "T_C", "feedback_state": "beta"},
])
def test_control_options_agree_with_the_reference(options):
    """Each option on top of the exact model (derivative on rate, no limit, no band)."""
    options = {**EXACT_MODEL_OPTIONS, **options}
    p = load_preset()
    fast = engine.simulate(None, gain=50.0, t_end_s=80.0, **options).iloc[0]
    ref = reference_run(p.replace(K_s=50.0), make_options(t_end_s=80.0, **options))
    assert abs(fast.overshoot_pct - ref.metrics["overshoot_pct"]) < 0.1
    assert fast.stick_count == ref.metrics["stick_count"]
    # derivative on error: the peak comes within a millisecond of the t = 0 impulse, where
    # the graded sub-steps sample it; 0.4% is the measured error there (docs/MODEL.md)
    rel = 5e-3 if options["derivative"] == "error" else 1e-3
    assert abs(fast.peak_voltage_V - ref.metrics["peak_voltage_V"]) <= rel * ref.metrics["peak_voltage_V"] + 1.0


def test_voltage_limit_is_respected_and_changes_the_response():
    free = engine.simulate(None, gain=0.0).iloc[0]
    limited = engine.simulate(None, gain=0.0, v_limit_V=1000.0).iloc[0]
    assert limited.peak_voltage_V <= 1000.0 + 1e-9 < free.peak_voltage_V
    assert limited.rise_time_s > free.rise_time_s


def test_trajectory_columns_and_grid():
    traj = engine.trajectory(gain=50.0, t_end_s=10.0, dt_out_s=0.5, sensitivity="plant", sensitivity_params=("K_V",))
    assert list(traj.columns) == ["t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V",
                                  "dI_M_dK_V", "dbeta_dK_V", "dbeta_dot_dK_V", "dT_D_dK_V"]
    np.testing.assert_allclose(traj.t_s, np.arange(21) * 0.5, atol=1e-9)
    # while the gimbal moves forward, more viscous friction slows it: d(beta_dot)/dK_V < 0
    moving = traj.beta_dot_rad_s > 1e-3
    assert moving.any() and (traj.dbeta_dot_dK_V[moving & (traj.t_s < 5.0)] < 0).all()
    # not a multiple of dt_s: dense output (it used to be refused)
    odd = engine.trajectory(dt_out_s=0.07, t_end_s=1.0)
    np.testing.assert_allclose(odd.t_s, np.arange(15) * 0.07, atol=1e-12)
    with pytest.raises(engine.ParameterError, match="dt_out_s"):
        engine.trajectory(dt_out_s=-0.07)


def test_decimated_trajectories_of_chosen_samples_match_single_runs():
    s = samples(6)
    metrics, traj = engine.simulate_with_trajectories(s, record=[1, 4], dt_out_s=1.0, gain=50.0, t_end_s=30.0)
    assert list(traj["sample"].unique()) == [1, 4] and len(traj) == 2 * 31
    pd.testing.assert_frame_equal(metrics, engine.simulate(s, gain=50.0, t_end_s=30.0))
    one = engine.trajectory({k: s.iloc[4][k] for k in s.columns}, gain=50.0, t_end_s=30.0, dt_out_s=1.0,
                            sensitivity=None)
    np.testing.assert_array_equal(traj[traj["sample"] == 4].drop(columns="sample").to_numpy(), one.to_numpy())


# --------------------------------------------------------------- error-controlled slipping

#: a grazing stick (issue 13's accuracy benchmark, sample 63 at the W gain): the robust
#: paper-fit's constants with these frictions, pinned so that a recalibration cannot move
#: the case. At fixed 0.05 s steps its angle at the fifth stick was 1.8e-5 rad off, so the
#: integrator's slow ramp reached the holding limit at 147 s and the gimbal broke away a
#: sixth time; the reference stays stuck to the horizon.
GRAZING = {"K_V": 84.66952810966484, "T_C": 7.429386965808134, "T_DL": 20.70394130250798,
           "T_S": 10.536900128567353, "sigma": 961.3276441197568, "R_M": 100.0, "L_M": 0.1,
           "K_BEMF": 0.028020326833766675, "K_T": 9.64923902465599, "J_A": 1188.4353133216352,
           "Kp": 7430.0, "Ki": 250.0, "Kd": 17530.0, "K_s": -271192.69952005486, "n_D": 2.0}
GRAZING_OPTIONS = {"derivative": "error", "stick_band_rad_s": 1e-3, "v_limit_V": float("inf"),
                   "i_limit_A": float("inf"), "derivative_filter_N": float("inf")}


@pytest.mark.slow
def test_error_control_converges_to_the_reference_and_gets_the_grazing_stick_right():
    """Against the reference (Radau, rtol 1e-10): fixed steps miscount the sticks, the
    default tolerance counts them right, and each tenfold tighter rtol brings the stuck time
    and the 2 % settling time closer. Measured errors (stuck time, 2 % settling, overshoot):
    fixed 2.36 s, 6.3e-4 s, 7.9e-5 pp; rtol 1e-4: 1.7e-3 s, 3.3e-5 s, 8.0e-5 pp; 1e-5: 2.5e-4 s,
    7.5e-6 s, 1.6e-5 pp; 1e-6: 4.7e-6 s, 1.0e-6 s, 1.4e-6 pp."""
    p = load_preset().replace(**GRAZING)
    ref = reference_run(p, make_options(**GRAZING_OPTIONS)).metrics
    assert ref["stick_count"] == 5

    def run(rtol):
        return engine.simulate(None, preset=p, rtol=rtol, **GRAZING_OPTIONS).iloc[0]

    fixed, default, tight = run(float("inf")), run(make_options().rtol), run(1e-6)
    assert fixed.stick_count == 6, "the case no longer exercises the grazing stick"
    assert default.stick_count == tight.stick_count == 5
    stuck_err = [abs(m.time_stuck_s - ref["time_stuck_s"]) for m in (fixed, default, tight)]
    assert stuck_err[0] > 1.0 and stuck_err[1] < 1e-2 and stuck_err[2] < stuck_err[1] / 10
    assert abs(tight.settling_time_2pct_s - ref["settling_time_2pct_s"]) <= 5e-6
    assert abs(tight.overshoot_pct - ref["overshoot_pct"]) <= 1e-5


@pytest.mark.parametrize("name,bad", [("rtol", 0.0), ("rtol", -1e-4), ("rtol", float("nan")), ("rtol", 1e-13),
                                      ("atol", 0.0), ("atol", float("inf")), ("atol", float("nan"))])
def test_a_bad_tolerance_names_the_field(name, bad):
    from gimbal_mc.engine.params import ParameterError
    with pytest.raises(ParameterError, match=name):
        make_options(**{name: bad})


# --------------------------------------------------------------- dense output

def test_dense_output_on_a_grid_that_is_not_a_multiple_of_the_step():
    """dt_out_s = 0.03 s with dt_s = 0.05 s (it used to be refused): between the steps the
    state is the step's cubic Hermite interpolant, or the exact flow while stuck. It equals
    the grid record where the grids meet, and the reference model's trajectory on the same
    grid everywhere else (the default preset over 40 s: sticks and breaks away)."""
    p = load_preset()
    kw = dict(t_end_s=40.0)
    dense = engine.trajectory(p, dt_out_s=0.03, **kw)
    assert len(dense) == 1334 and dense.t_s.iloc[1] == 0.03 and dense.t_s.iloc[-1] <= 40.0
    assert (dense.beta_dot_rad_s == 0.0).any() and (dense.beta_dot_rad_s != 0.0).any()
    grid = engine.trajectory(p, dt_out_s=0.15, **kw)
    cols = ["I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]
    shared = dense.iloc[::5].reset_index(drop=True)
    np.testing.assert_allclose(shared.t_s.to_numpy(), grid.t_s.to_numpy()[:len(shared)], rtol=1e-12)
    after = shared.t_s.to_numpy() >= 1.0
    for c in cols:
        a, b = shared[c].to_numpy()[after], grid[c].to_numpy()[:len(shared)][after]
        assert np.abs(a - b).max() <= 1e-9 * (np.abs(b).max() + 1.0), c
    ref = engine.trajectory(p, reference=True, dt_out_s=0.03, **kw)
    assert len(ref) == len(dense)
    assert np.abs(dense.beta_rad - ref.beta_rad).max() <= 1e-4
    assert np.abs(dense.beta_dot_rad_s - ref.beta_dot_rad_s).max() <= 1e-3


def test_dense_output_of_the_jets_equals_the_float_engine_and_its_differences():
    from gimbal_mc.engine.closed_loop import closed_loop_trajectory

    p = load_preset()
    opts = make_options(t_end_s=40.0)
    fast = engine.trajectory(p, dt_out_s=0.03, t_end_s=40.0)
    jet = closed_loop_trajectory(p, opts, dt_out_s=0.03, params=("K_V", "T_C"), order=1)
    # one coding of the model (engine.model) and the same interpolant: the same bits
    for c in ["t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]:
        np.testing.assert_array_equal(fast[c].to_numpy(), jet[c].to_numpy(), err_msg=c)
    h = 1e-4 * p.T_C
    fd = (engine.trajectory(p.replace(T_C=p.T_C + h), dt_out_s=0.03, t_end_s=40.0).beta_rad.to_numpy()
          - engine.trajectory(p.replace(T_C=p.T_C - h), dt_out_s=0.03, t_end_s=40.0).beta_rad.to_numpy()) / (2 * h)
    sens = jet.dbeta_dT_C.to_numpy()
    assert np.abs(fd - sens).max() <= 1e-3 * np.abs(sens).max()


def test_a_bad_output_step_names_the_field():
    from gimbal_mc.engine.params import ParameterError
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ParameterError, match="dt_out_s"):
            engine.trajectory(load_preset(), dt_out_s=bad, t_end_s=1.0)


@pytest.mark.parametrize("gain", [0.0, None])
def test_recorded_plant_sensitivities_do_not_change_the_response(gain):
    """The plant-form filters that are only recorded (sensitivity="plant": all three) are
    outputs: the error control must not look at them. It did at first, and the response with
    them recorded moved by up to 0.1 A from the one without."""
    p = load_preset()
    kw = dict(gain=gain, dt_out_s=0.05, t_end_s=60.0)
    recorded = engine.trajectory(p, sensitivity="plant", **kw)
    bare = engine.trajectory(p, sensitivity=None, **kw)
    for c in ["I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]:
        np.testing.assert_array_equal(recorded[c].to_numpy(), bare[c].to_numpy(), err_msg=c)


@pytest.mark.parametrize("gain", [0.0, None])
def test_the_lean_stuck_step_is_the_general_one_bit_for_bit(gain):
    """Most stuck grid steps take a lean path in simulate_sample (no event, no limits, no
    dense output) that must do exactly what the general path does. A voltage limit that is
    never reached sends every step down the general path, with no other effect on a run
    whose derivative acts on the rate (on the error, a limit clips the t = 0 impulse). So
    the two must agree to the bit, on samples that stick several times. Checked to fail
    with the lean path's metrics update fed the step's start instead of its end voltage.
    The lean path's leaps (engine.stuck_leaps) are off here: they agree with it to
    round-off only (tests/engine/test_stuck_leaps.py)."""
    s = samples(24, seed=5, level=0.25)
    kw = dict(gain=gain, t_end_s=150.0, derivative="rate")
    lean = engine.simulate(s, stuck_leaps=False, **kw)
    general = engine.simulate(s, v_limit_V=1e12, **kw)
    assert lean.stick_count.sum() >= 2 * len(s), "the samples must stick for the stuck path to be exercised"
    assert lean.peak_voltage_V.max() < 1e11
    a, sa = as_array(lean)
    b, sb = as_array(general)
    assert np.array_equal(a, b, equal_nan=True) and (sa == sb).all()


def test_the_stage_matrix_stack_slots_do_not_overlap():
    """The grid matrices per mode, PARTIAL, the error-controlled levels, the graded sub-steps
    and the double grid steps per mode each own their slots of simulate_sample's one stack:
    a shared slot would silently step with another size's matrix."""
    from gimbal_mc.engine import integrate as it

    slots = [m for m in range(it.N_MODES)] + [it.PARTIAL]
    slots += [it.level_slot.py_func(m, lv) for m in range(it.N_MODES) for lv in range(1, it.ERR_CACHED_LEVELS + 1)]
    slots += [it.graded_slot.py_func(m, i) for m in range(it.N_MODES) for i in range(it.GRADED_SUBSTEPS)]
    slots += [it.double_slot.py_func(m) for m in range(it.N_MODES)]
    assert sorted(slots) == list(range(it.N_STAGE_SLOTS))


@pytest.mark.parametrize("preset", ["paper-fit", "ssf"])
@pytest.mark.parametrize("gain", [0.0, None])
def test_the_size_specialised_compilations_equal_the_general_one_bit_for_bit(preset, gain):
    # run_batch calls simulate_sample compiled for a constant state size where it can;
    # the general compilation (size only known at run time) must give the same bits
    from gimbal_mc.engine.integrate import SIZE_A, SIZE_B, SIZE_C, SIZE_D, SPECIALISED_SIZES, simulate_sample, state_size
    from gimbal_mc.engine.kernel_inputs import filter_codes, pack_options
    from gimbal_mc.engine.params import PARAMETER_NAMES, parameter_table, preset_options

    base = load_preset(preset)
    opts = make_options(**preset_options(preset))
    table = parameter_table(samples(6, seed=11, level=0.25), base)
    if gain is not None:
        table[:, PARAMETER_NAMES.index("K_s")] = gain
    codes, fb_rel = filter_codes(opts)
    cfg = pack_options(opts)
    nf = len(codes) if base.K_s != 0.0 and gain is None else 0
    sizes = {len(t): t for t in (SIZE_A, SIZE_B, SIZE_C, SIZE_D)}
    assert sorted(sizes) == sorted(SPECIALISED_SIZES)
    size = sizes[state_size(cfg, nf)]
    rec = np.zeros((0, 0))
    for p in table:
        rows = []
        for tag in (size, ()):
            m = np.empty(engine.integrate.N_METRICS)
            st, ev = simulate_sample(p, cfg, opts.derivative == "error", fb_rel if nf > 0 else -1, codes, nf,
                                     opts.n_steps, opts.dt_s, opts.t_end_s, opts.max_events, rec, 1, opts.dt_s, m,
                                     tag)
            rows.append((st, ev, m))
        (st1, ev1, m1), (st2, ev2, m2) = rows
        assert st1 == st2 and ev1 == ev2 and ev1 > 0
        assert np.array_equal(m1.view(np.int64), m2.view(np.int64))


@pytest.mark.parametrize("gain", [0.0, None])
def test_the_start_at_ten_times_the_tolerances_still_follows_the_reference(gain):
    """The first grid step is error-controlled at START_TOLERANCE_FACTOR times the
    tolerances (the t = 0 current impulse). Over the first second, against the reference
    model on a 5 ms grid, as fractions of each state's peak: measured 1.4e-6 (beta), 5.2e-6
    (beta_dot) and 6.5e-5 (T_D) at K_s = 0, against 1.4e-6, 7.3e-7 and 2.1e-5 at the factor
    1. At a factor of 100 beta_dot was off by 3.8e-5, which fails its bar."""
    from gimbal_mc.engine import integrate

    assert integrate.START_TOLERANCE_FACTOR == 10.0
    p = load_preset()
    if gain is not None:
        p = p.replace(K_s=gain)
    kw = dict(t_end_s=1.0, dt_out_s=0.005)
    fast = engine.trajectory(p, **kw)
    ref = engine.trajectory(p, reference=True, **kw)
    for col, bar in (("beta_rad", 1e-5), ("beta_dot_rad_s", 2e-5), ("T_D_inlbf", 2e-4)):
        a, b = fast[col].to_numpy(), ref[col].to_numpy()
        assert np.abs(a - b).max() <= bar * np.abs(b).max(), (col, np.abs(a - b).max() / np.abs(b).max())


def test_the_step_size_control_shortcuts_give_the_formula_bit_for_bit():
    """next_step_cap skips err^(-1/3) below two thresholds where the clamped factor is
    known; its caps must be those of the formula it stands for, at errors on either side of
    each threshold (a few ulps off, and the thresholds' exact values), at whole and at
    partial steps."""
    import math

    from gimbal_mc.engine import integrate as it

    def formula(h, err, dt):
        f = it.ERR_GROW_MAX if err == 0.0 else min(it.ERR_GROW_MAX,
                                                   max(it.ERR_SHRINK_MIN, it.ERR_SAFETY * err ** (-1.0 / 3.0)))
        want = h * f
        if want >= dt:
            return math.inf, 0
        level = min(it.ERR_MAX_LEVEL, int(math.ceil(math.log2(dt / want))))
        return math.ldexp(dt, -level), level

    dt = 0.05
    exact = [(it.ERR_SAFETY / it.ERR_GROW_MAX) ** 3, it.ERR_SAFETY ** 3]
    errs = [0.0, 1e-300, 1e-9, 0.3, 0.9, 1.0, 4.0, 1e3]
    for t in exact + [it.ERR_GROW_BELOW, it.ERR_KEEP_BELOW]:
        errs += [t * (1 + k * 1e-15) for k in range(-4, 5)] + [t * 0.98, t * 1.02]
    for h in (dt, dt / 2, dt / 3, dt / 1024, 0.9 * dt):
        for err in errs:
            assert it.next_step_cap(h, err, dt) == formula(h, err, dt), (h, err)
    # a non-finite error still gives the smallest step
    assert it.next_step_cap(dt, math.nan, dt) == (math.ldexp(dt, -it.ERR_MAX_LEVEL), it.ERR_MAX_LEVEL)


def test_a_reversal_is_located_at_the_root_of_the_step_map(default_loop):
    """integrate.locate_switch on the default preset's slipping loop (with its fed-back
    filter, or K_s = 0), from a state decelerating through beta_dot = 0 inside the grid
    step: the returned size is on the switched side, its state is partial_step's there, and
    it is the root of the margin along partial_step itself (brentq on the same map: this
    checks the search, not the map) to 1e-11 of the step. The margin's round-off moves the
    root by 1e-13 to 1e-12 of the step (integrate.ROOT_BRACKET_TOL)."""
    from scipy.optimize import brentq

    from gimbal_mc.engine import _layout, integrate
    opts, p, cfg, codes, nf, fb, ny, pe = default_loop

    s = 1.0
    u = np.zeros(ny)
    u[_layout.BETA] = 1.1 * opts.step_rad
    u[_layout.BETA_DOT] = 0.004  # rad/s, falling at about 0.18 rad/s^2: zero at ~0.022 s
    u[_layout.T_D] = 0.5 * p.T_DL
    u[_layout.I_M] = -200.0 / p.K_T
    u[_layout.Z] = (p.R_M * u[_layout.I_M] + p.Kp * (u[_layout.BETA] - opts.step_rad)
                    + p.Kd * u[_layout.BETA_DOT]) / p.Ki  # the command's steady current
    dt = opts.dt_s
    mode, _ = integrate.step_mode(u, pe, s, cfg, fb)
    jac = np.zeros((ny, ny))
    integrate.linear_part(pe, cfg, mode, fb, codes, nf, jac)
    minvs = np.zeros((integrate.PARTIAL + 1, ny, ny))
    mwork = np.zeros((ny, ny))
    work = np.zeros((4, ny))
    scratch = [np.zeros(ny) for _ in range(4)]

    def state(t):
        out = np.zeros(ny)
        integrate.partial_step(u, t, jac, minvs, mwork, pe, s, cfg, fb, codes, nf, work, *scratch[:3], out)
        return out

    def margin(y):
        return integrate.event_margin(y, pe, s, 0.0, cfg, fb, integrate.MOTION)

    y_end = state(dt)
    assert margin(u) > 0.0 and integrate.event_switched(y_end, pe, s, 0.0, cfg, fb, integrate.MOTION)
    out = y_end.copy()
    h = integrate.locate_switch(u, dt, margin(y_end), pe, s, 0.0, cfg, fb, codes, nf, jac, minvs, mwork, work,
                                *scratch[:3], out, integrate.MOTION, np.zeros(ny), np.zeros(ny), np.zeros(ny),
                                scratch[3])
    assert 0.05 * dt < h < 0.95 * dt, "the case must reverse inside the step"
    assert integrate.event_switched(out, pe, s, 0.0, cfg, fb, integrate.MOTION)
    np.testing.assert_array_equal(out, state(h))
    root = brentq(lambda t: margin(state(t)), 1e-9 * dt, dt, xtol=1e-18, rtol=4 * np.finfo(float).eps)
    assert abs(h - root) <= 1e-11 * dt, (h, root, (h - root) / dt)


#: a ±25 % bench sample (gimbal-mc bench, seed 0, sample 4040) at the preset's K_s whose rate,
#: 3 s into its third slip, rises to 1.0019 times the velocity band and falls back into it
#: within one grid step (0.05 s)
BAND_GRAZE = {"K_V": 62.76680853580245, "T_C": 5.20948937418904, "T_DL": 27.787712015818535,
              "T_S": 9.248647753184214, "sigma": 966.6510324020792}


@pytest.mark.slow
def test_a_rate_that_leaves_the_band_and_falls_back_inside_one_step_sticks_as_on_the_reference():
    """The stick test is on the margin's sign at a step's end, so a rate that leaves the
    velocity band and falls back in within one step was not stuck: this run had 9 sticks at
    the default tolerance where the reference (Radau, rtol 1e-10) has 5, the sequences
    parting at its fourth stick (37.35 s against 36.85 s). integrate.graze_cut finds the
    excursion on the step's Hermite interpolant; the run now has the reference's 5 sticks,
    each within 5e-3 s of the reference's instant (the 0.5 ms output grid, and 4 ms at the
    fifth, after 27 s stuck)."""
    p = load_preset().replace(**BAND_GRAZE)
    opts = make_options()
    ref = reference_run(p, opts)
    ref_sticks = np.array([t for t, kind in ref.events if kind == "stick"])
    assert len(ref_sticks) == 5
    tr = engine.trajectory(p, dt_out_s=0.0005)
    w, t = np.abs(tr.beta_dot_rad_s.to_numpy()), tr.t_s.to_numpy()
    stuck = w == 0.0
    sticks = t[1:][stuck[1:] & ~stuck[:-1]]
    # the case still exercises the graze: just out of the band, for less than a grid step
    slip = (t > ref_sticks[2] + 1.0) & (t < ref_sticks[3])
    above = slip & (w > opts.stick_band_rad_s)
    assert 1.0 < w[slip].max() / opts.stick_band_rad_s < 1.01
    assert 0.0 < t[above].max() - t[above].min() < opts.dt_s
    assert len(sticks) == 5
    np.testing.assert_allclose(sticks, ref_sticks, rtol=0.0, atol=5e-3)
    assert engine.simulate(None, preset=p).stick_count.iloc[0] == 5
    # at fixed steps too (integrate.judge_fixed_step): 9 sticks without the test
    assert engine.simulate(None, preset=p, rtol=math.inf).stick_count.iloc[0] == 5
    # the jets take the same cut on their values: the same bits through the graze
    from gimbal_mc.engine.closed_loop import closed_loop_trajectory
    fast = engine.trajectory(p, dt_out_s=0.01, t_end_s=40.0)
    jet = closed_loop_trajectory(p, make_options(t_end_s=40.0), dt_out_s=0.01, params=("K_V",), order=1)
    for c in ["t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]:
        np.testing.assert_array_equal(fast[c].to_numpy(), jet[c].to_numpy(), err_msg=c)
    assert (fast.beta_dot_rad_s.to_numpy()[(fast.t_s > 36.9).to_numpy()] == 0.0).all()
    # ... and at fixed steps (integrate.judge_fixed_step)
    fast = engine.trajectory(p, dt_out_s=0.01, t_end_s=40.0, rtol=math.inf)
    jet = closed_loop_trajectory(p, make_options(t_end_s=40.0, rtol=math.inf), dt_out_s=0.01, params=("K_V",), order=1)
    for c in ["t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]:
        np.testing.assert_array_equal(fast[c].to_numpy(), jet[c].to_numpy(), err_msg=c)


#: sample 5928 of the main job (examples/dispersion-25pct.toml) at its W gain: held from
#: 6.07 s, the drive torque (the filter ringing) rises past the holding limit at 10.511 s
#: and, stuck on, would fall back inside it before the grid point at 10.55 s
STUCK_GRAZE = {"K_V": 71.86105410992448, "T_C": 5.839157669333721, "T_DL": 27.855613601326034,
               "T_S": 13.342292682987395, "sigma": 1035.2289110247748, "K_s": -2.712e5}


@pytest.mark.slow
def test_a_drive_torque_that_passes_the_holding_limit_and_falls_back_inside_one_step_breaks_away():
    """A stuck step's breakaway test read the margin at the step's end only. At rtol 1e-6
    this run's torque was past the limit for 37 ms of the step from 10.50 s and back inside
    at 10.55 s, so it stayed stuck and broke away at 15.18 s instead of the reference's
    10.511 s (2 % settling 20.85 s against 27.66 s). integrate.stuck_graze_step finds the
    swing on the step's Hermite interpolant and the breakaway on the exact flow: at rtol
    1e-6 and at the defaults the runs have the reference's events to 16 s (within 5 ms; the
    defaults' breakaway is 3 ms early: the torque crosses the limit at a slant), the
    metrics (simulate: the lean stuck step, with and without leaps) have the reference's 2 %
    settling and stick count, and the jets take the same breakaway, bit for bit."""
    p = load_preset().replace(**STUCK_GRAZE)
    full = reference_run(p, make_options())
    ref_settling, ref_sticks = full.metrics["settling_time_2pct_s"], full.metrics["stick_count"]
    assert ref_settling == pytest.approx(27.656, abs=1e-3)
    ref = reference_run(p, make_options(t_end_s=16.0))
    ref_t = np.array([t for t, kind in ref.events if kind in ("stick", "breakaway")])[1:]  # (not t = 0's)
    assert len(ref_t) == 3 and ref_t[1] == pytest.approx(10.511, abs=1e-3)
    for settings in ({"rtol": 1e-6}, {}):
        tr = engine.trajectory(p, dt_out_s=0.0005, t_end_s=16.0, **settings)
        stuck = tr.beta_dot_rad_s.to_numpy() == 0.0
        t = tr.t_s.to_numpy()
        switches = t[1:][stuck[1:] != stuck[:-1]][1:]
        np.testing.assert_allclose(switches, ref_t, rtol=0.0, atol=5e-3, err_msg=str(settings))
    # the metrics' path (no recording: the lean stuck step and the leaps), with and without leaps
    for leaps in (True, False):
        m = engine.simulate(None, preset=p, rtol=1e-6, stuck_leaps=leaps).iloc[0]
        assert m.settling_time_2pct_s == pytest.approx(ref_settling, abs=0.01), leaps
        assert m.stick_count == ref_sticks
    from gimbal_mc.engine.closed_loop import closed_loop_trajectory
    fast = engine.trajectory(p, dt_out_s=0.01, t_end_s=16.0, rtol=1e-6)
    jet = closed_loop_trajectory(p, make_options(t_end_s=16.0, rtol=1e-6), dt_out_s=0.01, params=("K_V",), order=1)
    for c in ["t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]:
        np.testing.assert_array_equal(fast[c].to_numpy(), jet[c].to_numpy(), err_msg=c)


def test_the_stuck_graze_test_finds_a_torque_swing_past_either_limit_on_the_steps_interpolant(default_loop):
    """integrate.stuck_graze_time on held states built to given holding torques N and rates
    (the rate row reads a free state here, so each end's rate is set at will): a torque that
    swings past +T_S_eff or -T_S_eff and back inside the step gives the time of the
    interpolant's extremum (scipy's CubicHermiteSpline); gentler swings, and a ramp that
    ends just inside, give 0.0."""
    import scipy.interpolate

    from gimbal_mc.engine import _layout, integrate
    opts, p, cfg, codes, nf, fb, ny, pe = default_loop
    h, lim = opts.dt_s, integrate.holding_limit(pe)
    trow = np.zeros(ny + 1)
    trow[_layout.Z] = 1.0

    def state(n, rate):
        y = np.zeros(ny)
        y[_layout.T_D] = 0.3 * p.T_DL
        y[_layout.I_M] = (n + y[_layout.T_D]) / p.K_T
        y[_layout.Z] = rate
        assert integrate.holding_torque(y, pe) == pytest.approx(n, rel=1e-12)
        return y

    def graze(n0, n1, r0, r1):
        return integrate.stuck_graze_time(state(n0, r0), state(n1, r1), pe, trow, h)

    for sgn in (1.0, -1.0):
        n0, n1, r0, r1 = sgn * 0.98 * lim, sgn * 0.99 * lim, sgn * 30.0, -sgn * 30.0
        cubic = scipy.interpolate.CubicHermiteSpline([0.0, h], [n0, n1], [r0, r1])
        x = cubic.derivative().roots(extrapolate=False)
        x = x[np.argmax(sgn * cubic(x))]
        assert sgn * cubic(x) > lim
        assert graze(n0, n1, r0, r1) == pytest.approx(x, abs=1e-9 * h)
        assert graze(n0, n1, 0.3 * r0, 0.3 * r1) == 0.0  # the swing peaks inside the limit
        assert graze(sgn * 0.9 * lim, sgn * 0.999 * lim, sgn * 0.099 * lim / h, sgn * 0.099 * lim / h) == 0.0


def slipping_state(loop, w, accel):
    """A state of ``loop`` slipping forward at beta_dot = w (rad/s) with d(beta_dot)/dt =
    accel (rad/s^2): T_D at 0.3 T_DL, I_M set to give the acceleration."""
    from gimbal_mc.engine import _layout
    p = loop.p
    y = np.zeros(loop.ny)
    y[_layout.BETA_DOT] = w
    y[_layout.T_D] = 0.3 * p.T_DL
    y[_layout.I_M] = (accel * p.J_A + p.K_V * w + p.T_C + y[_layout.T_D]) / p.K_T
    return y


def test_the_graze_test_finds_an_excursion_on_the_steps_interpolant(default_loop):
    """integrate.graze_cut on states built to given rates and accelerations: a rate that
    leaves the velocity band and returns within the step, or dips through zero and back up,
    gives the step up to the interpolant's extremum; rates that stay on one side, and a rate
    starting at rest on the surface (a breakaway, a reversal), give 0.0."""
    import scipy.interpolate

    from gimbal_mc.engine import integrate
    opts, p, cfg, codes, nf, fb, ny, pe = default_loop
    band, h, s = opts.stick_band_rad_s, opts.dt_s, 1.0

    def state(w, accel):
        y = slipping_state(default_loop, w, accel)
        assert integrate.rate_acceleration(y, pe, s) == pytest.approx(accel, rel=1e-9)
        return y

    def cubic_extremum(w0, w1, a0, a1, lowest):
        cubic = scipy.interpolate.CubicHermiteSpline([0.0, h], [w0, w1], [a0, a1])
        x = cubic.derivative().roots(extrapolate=False)
        c = cubic(x)
        k = np.argmin(c) if lowest else np.argmax(c)
        return x[k], c[k]

    # out of the band and back (the band unarmed at the start): cut at the highest point
    w0, w1, a0, a1 = 0.98 * band, 0.99 * band, 0.002, -0.002
    x, top = cubic_extremum(w0, w1, a0, a1, False)
    assert top > band and 0.0 < x < h
    assert integrate.graze_cut(state(w0, a0), state(w1, a1), pe, s, band, 0.0, h) == pytest.approx(x, abs=1e-6 * h)
    # ... the same ends with gentler accelerations stay in the band
    assert cubic_extremum(w0, w1, 2e-4, -2e-4, False)[1] < band
    assert integrate.graze_cut(state(w0, 2e-4), state(w1, -2e-4), pe, s, band, 0.0, h) == 0.0
    # into the armed band and back out: cut at the lowest point
    w0, w1, a0, a1 = 1.01 * band, 1.02 * band, -0.003, 0.003
    x, low = cubic_extremum(w0, w1, a0, a1, True)
    assert low < band
    assert integrate.graze_cut(state(w0, a0), state(w1, a1), pe, s, band, band, h) == pytest.approx(x, abs=1e-6 * h)
    # through zero and back up (no band): a missed reversal
    w0, w1, a0, a1 = 2e-4, 3e-4, -0.03, 0.03
    x, low = cubic_extremum(w0, w1, a0, a1, True)
    assert low < 0.0
    assert integrate.graze_cut(state(w0, a0), state(w1, a1), pe, s, 0.0, 0.0, h) == pytest.approx(x, abs=1e-6 * h)
    # ... and ends and accelerations the slope bound cannot clear, with the top still inside
    w0, w1, a0, a1 = 0.98 * band, 0.99 * band, 8e-4, -8e-4
    assert max(w0, w1) + integrate.HERMITE_SLOPE_BOUND * h * (abs(a0) + abs(a1)) > band
    assert cubic_extremum(w0, w1, a0, a1, False)[1] < band
    assert integrate.graze_cut(state(w0, a0), state(w1, a1), pe, s, band, 0.0, h) == 0.0
    # an exact parabola's dip (the interpolant's cubic term is round-off: the root formula
    # must not cancel), bottom at 0.4 h below zero
    k, bottom = 0.2, -1e-5
    w0, w1, a0, a1 = bottom + k * (0.4 * h) ** 2, bottom + k * (0.6 * h) ** 2, -2 * k * 0.4 * h, 2 * k * 0.6 * h
    assert integrate.graze_cut(state(w0, a0), state(w1, a1), pe, s, 0.0, 0.0, h) == pytest.approx(0.4 * h, abs=1e-9 * h)
    # far from both surfaces; and from rest on the surface, whatever the interpolant does
    assert integrate.graze_cut(state(0.5 * band, 0.0), state(0.6 * band, 0.0), pe, s, band, 0.0, h) == 0.0
    assert integrate.graze_cut(state(0.0, -0.01), state(1e-5, 0.03), pe, s, 0.0, 0.0, h) == 0.0


def test_a_grazing_step_is_retaken_once_up_to_the_graze(default_loop):
    """integrate.judge_step on a step whose rate leaves the velocity band and returns inside
    it: refused with the cut as the next size (err_level GRAZE_LEVEL), kept when retaken at
    that size (once: the retake is not cut again), refused as a double step; kept without
    the graze."""
    from gimbal_mc.engine import _layout, integrate
    opts, p, cfg, codes, nf, fb, ny, pe = default_loop
    band, dt, s = opts.stick_band_rad_s, opts.dt_s, 1.0

    def state(w, accel):
        return slipping_state(default_loop, w, accel)

    y0, y1 = state(0.98 * band, 0.002), state(0.99 * band, -0.002)
    cut = integrate.graze_cut(y0, y1, pe, s, band, 0.0, dt)
    assert 0.0 < cut < dt

    def judge(doubled, h, err_cap, err_level):
        return integrate.judge_step(0.01, doubled, y0, y1, pe, s, band, 0.0, False, cfg, fb, 0, h, dt, err_cap,
                                    err_level)

    verdict, double_ok, err_cap, err_level = judge(False, dt, math.inf, 0)
    assert (verdict, double_ok, err_cap, err_level) == (integrate.STEP_REFUSED, False, cut, integrate.GRAZE_LEVEL)
    # the retake (the same ends stand in for its own: it must not be cut again)
    assert judge(False, cut, cut, integrate.GRAZE_LEVEL)[0] == integrate.STEP_KEPT
    assert judge(True, 2.0 * dt, math.inf, 0)[0] == integrate.DOUBLE_REFUSED
    # without the graze the same step is kept
    y1[_layout.I_M] = state(0.99 * band, -2e-4)[_layout.I_M]
    assert integrate.graze_cut(y0, y1, pe, s, band, 0.0, dt) == 0.0
    assert judge(False, dt, math.inf, 0)[0] == integrate.STEP_KEPT


def test_a_grazing_fixed_step_is_retaken_once_up_to_the_graze(default_loop):
    """integrate.judge_fixed_step, the graze test at fixed steps (rtol = inf), on the same
    grazing step: refused with the cut as the next size; its retake is kept and lifts the
    cap (with fixed steps nothing else sets it), as is a step without the graze."""
    from gimbal_mc.engine import _layout, integrate
    opts, p, cfg, codes, nf, fb, ny, pe = default_loop
    band, dt, s = opts.stick_band_rad_s, opts.dt_s, 1.0
    y0, y1 = slipping_state(default_loop, 0.98 * band, 0.002), slipping_state(default_loop, 0.99 * band, -0.002)
    cut = integrate.graze_cut(y0, y1, pe, s, band, 0.0, dt)
    assert 0.0 < cut < dt
    assert integrate.judge_fixed_step(y0, y1, pe, s, band, 0.0, dt, dt, 0) == (integrate.STEP_REFUSED, cut,
                                                                             integrate.GRAZE_LEVEL)
    assert integrate.judge_fixed_step(y0, y1, pe, s, band, 0.0, cut, dt, integrate.GRAZE_LEVEL) == (
        integrate.STEP_KEPT, math.inf, 0)
    y1[_layout.I_M] = slipping_state(default_loop, 0.99 * band, -2e-4)[_layout.I_M]
    assert integrate.judge_fixed_step(y0, y1, pe, s, band, 0.0, dt, dt, 0) == (integrate.STEP_KEPT, math.inf, 0)
