"""Leaps over stuck grid steps (engine.stuck_leaps): the tables against numpy's matrix
powers and brute-force sums on the kernel's own stuck grid map, the chord bound against the
grid sequences it bounds, the leap against the grid steps it replaces, and whole runs with
leaps against the same runs stepped one by one."""

from typing import NamedTuple

import numpy as np
import pandas as pd
import pytest

from gimbal_mc import engine
from gimbal_mc.engine import _layout, integrate, metrics
from gimbal_mc.engine.kernel_inputs import extend_parameters, filter_codes, pack_options
from gimbal_mc.engine.linear_flow import MAX_LEVELS, build_ladder
from gimbal_mc.engine.model import closed_loop_rhs
from gimbal_mc.engine.params import FRICTION_NAMES, PARAMETER_NAMES, SimOptions, load_preset
from gimbal_mc.engine.stuck_leaps import (F_CURRENT, F_TORQUE, F_TORQUE_RATE, F_VOLTAGE, LEAP_LEVELS, N_FUNCTIONALS,
                                          build_leap_tables, chord_bound, leap_energy_sum, leap_state)

DT = 0.05


class Stuck:
    """The quiet stuck slot of the default preset at K_s = gain, as simulate_sample builds it."""

    def __init__(self, gain):
        self.opts = SimOptions(v_limit_V=np.inf, i_limit_A=np.inf)
        p = load_preset().replace(K_s=gain)
        self.cfg = pack_options(self.opts)
        self.codes, fb_rel = filter_codes(self.opts)
        self.nf = len(self.codes)
        self.fb = _layout.N_BASE + fb_rel if gain != 0.0 else -1
        self.ny = integrate.state_size(self.cfg, self.nf)
        self.pe = extend_parameters(np.array([getattr(p, n) for n in PARAMETER_NAMES], dtype=np.float64), self.cfg)
        # a state stuck well inside the holding limit, the filter ringing, the current at
        # the voltage's (the integrator then ramps the torque to the limit in ~15 s)
        y = np.zeros(self.ny)
        y[_layout.BETA] = 0.97 * self.opts.step_rad
        y[_layout.T_D] = 1.5
        y[_layout.Z] = -0.83
        y[_layout.N_BASE:_layout.N_BASE + 4] = [0.0, -4e-5, 2e-5, 5e-3]
        y[_layout.I_M] = integrate.applied_voltage(y, self.pe, self.cfg, self.fb) / self.pe[_layout.R_M]
        self.y0 = y
        assert integrate.step_mode(y, self.pe, 0.0, self.cfg, self.fb)[0] == integrate.MODE_STICK
        jac = np.zeros((self.ny, self.ny))
        integrate.linear_part(self.pe, self.cfg, integrate.MODE_STICK, self.fb, self.codes, self.nf, jac)
        gen = np.zeros((self.ny + 1, self.ny + 1))
        integrate.stuck_generator(jac, y, self.pe, self.cfg, self.fb, self.codes, self.nf, np.zeros(self.ny), gen)
        self.gen = gen
        self.lad = np.empty((MAX_LEVELS, self.ny + 1, self.ny + 1))
        self.levels = build_ladder(gen, DT, self.lad, np.zeros((2, self.ny + 1, self.ny + 1)))
        assert self.levels > 0
        self.e = self.lad[0].copy()
        m = self.ny + 1
        self.rows = np.zeros((N_FUNCTIONALS, m))
        integrate.leap_rows(self.pe, self.cfg, self.fb, gen, np.zeros(self.ny), self.rows)
        self.powers = np.empty((LEAP_LEVELS + 1, m, m))
        self.quad = np.empty((LEAP_LEVELS + 1, m, m))
        self.bounds = np.empty((LEAP_LEVELS + 1, N_FUNCTIONALS, m))
        assert build_leap_tables(self.e, self.rows, self.powers, self.quad, self.bounds, np.zeros((2, m, m)),
                                 np.zeros((3, m)))

    def grid(self, y, n):
        """The states of n stuck grid steps from y, one by one as the lean path takes them ((n+1, ny))."""
        out = [y.copy()]
        for _ in range(n):
            nxt = np.zeros(self.ny)
            integrate.stuck_grid_step(self.lad[None], 0, out[-1], nxt)
            out.append(nxt)
        return np.array(out)

    def functionals(self, states):
        """(holding torque, I_M, V_M, the holding torque's rate) at each state, from the model's
        own functions (the rate from closed_loop_rhs, not from the stuck generator)."""
        t = np.array([self.pe[_layout.K_T] * s[_layout.I_M] - s[_layout.T_D] for s in states])
        v = np.array([integrate.applied_voltage(s, self.pe, self.cfg, self.fb) for s in states])
        r = []
        for s in states:
            f = np.zeros(self.ny)
            closed_loop_rhs(s, self.pe, 0.0, self.cfg, self.fb, self.codes, self.nf, f)
            r.append(self.pe[_layout.K_T] * f[_layout.I_M] - f[_layout.T_D])
        return t, states[:, _layout.I_M], v, np.array(r)

    def leap(self, y_prev, y, pe, v0, acc, room, out):
        return integrate.try_leap(y_prev, y, pe, self.cfg, self.fb, v0, acc, room, DT, self.rows, self.powers,
                                  self.bounds, out)


@pytest.fixture(scope="module", params=[0.0, None], ids=["K_s=0", "preset K_s"])
def stuck(request):
    return Stuck(load_preset().K_s if request.param is None else request.param)


def test_the_functional_rows_are_the_model_functions(stuck):
    rng = np.random.default_rng(1)
    for _ in range(5):
        y = stuck.y0 * (1 + 0.3 * rng.standard_normal(stuck.ny))
        aug = np.append(y, 1.0)
        t, i, v, r = stuck.functionals(y[None])
        assert stuck.rows[F_TORQUE] @ aug == pytest.approx(t[0], rel=1e-12, abs=1e-12)
        assert stuck.rows[F_TORQUE_RATE] @ aug == pytest.approx(r[0], rel=1e-9, abs=1e-9 * abs(t[0]))
        assert stuck.rows[F_CURRENT] @ aug == pytest.approx(i[0], rel=1e-12, abs=1e-15)
        assert stuck.rows[F_VOLTAGE] @ aug == pytest.approx(v[0], rel=1e-11, abs=1e-9)


def test_the_tables_are_the_powers_sums_and_second_differences_they_claim(stuck):
    e = stuck.e
    m = e.shape[0]
    aug = np.append(stuck.y0, 1.0)
    c = stuck.rows[F_VOLTAGE]
    for q in range(LEAP_LEVELS + 1):
        want = np.linalg.matrix_power(e, 2 ** q)
        scale = np.abs(want).max()
        assert np.abs(stuck.powers[q] - want).max() <= 1e-12 * scale, q
        ek = [np.linalg.matrix_power(e, k) for k in range(2 ** q + 2)]
        energy = sum((c @ ek[k] @ aug) ** 2 for k in range(1, 2 ** q + 1))
        assert leap_energy_sum(stuck.quad, q, stuck.y0) == pytest.approx(energy, rel=1e-10)
        if q == 0:
            continue
        d2 = np.eye(m)
        d2 = (e - d2) @ (e - d2)
        for f in range(N_FUNCTIONALS):
            rho = np.array([stuck.rows[f] @ d2 @ ek[k] for k in range(1, 2 ** q)])
            want = np.abs(rho).max(axis=0)
            np.testing.assert_allclose(stuck.bounds[q, f], want, rtol=1e-8, atol=1e-12 * np.abs(stuck.rows[f]).max())


def test_the_chord_bound_holds_and_is_not_vacuous(stuck):
    """Every interior grid value of every functional lies within the chord bound of its
    chord, on the lean path's own grid states. At K_s = 0 (the filter runs but is not fed back) nothing bends the sequences (a
    ramp, the transient dead after a step): the bound is round-off. At the preset's K_s
    the ringing filter bends them, and the bound is within a small factor of the real
    departure, or leaps would seldom pass."""
    states = stuck.grid(stuck.y0, 2 ** LEAP_LEVELS + 1)
    seqs = stuck.functionals(states[1:])
    limit = integrate.holding_limit(stuck.pe)
    for q in range(1, LEAP_LEVELS + 1):
        n = 2 ** q
        for f, seq in zip((F_TORQUE, F_CURRENT, F_VOLTAGE, F_TORQUE_RATE), seqs):
            s = seq[:n + 1]
            chord = s[0] + (s[-1] - s[0]) * np.arange(n + 1) / n
            departure = np.abs(s - chord).max()
            bound = chord_bound(stuck.bounds, q, f, states[0])
            scale = np.abs(s).max()
            if f == F_TORQUE_RATE:
                # the rate's row sums terms of the stiff current's size (R_M/L_M), which cancel
                scale = np.abs(stuck.rows[f]) @ np.abs(np.append(states[0], 1.0))
            assert departure <= bound + 1e-11 * scale, (q, f, departure, bound)
            if stuck.fb < 0:
                assert bound <= 1e-11 * scale + 1e-12, (q, f, bound)
            elif q >= 2:
                assert bound <= 10.0 * departure + 1e-11 * scale, (q, f, departure, bound)
        if stuck.fb < 0:
            assert chord_bound(stuck.bounds, q, F_TORQUE, states[0]) <= 1e-9 * limit


def _acc(peak_v, peak_i):
    acc = np.zeros(metrics.ACC_SIZE)
    acc[metrics.A_PV] = peak_v
    acc[metrics.A_PI] = peak_i
    return acc


def test_a_leap_lands_where_the_grid_steps_it_replaces_land(stuck):
    states = stuck.grid(stuck.y0, 2 ** LEAP_LEVELS + 1)
    y_prev, y = states[0], states[1]
    v0 = integrate.applied_voltage(y, stuck.pe, stuck.cfg, stuck.fb)
    out = np.zeros(stuck.ny)
    q, v1 = stuck.leap(y_prev, y, stuck.pe, v0, _acc(1e9, 1e9), 10 ** 6, out)
    assert q >= (LEAP_LEVELS if stuck.fb < 0 else 3), q
    want = states[1 + 2 ** q]
    np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    assert v1 == pytest.approx(integrate.applied_voltage(want, stuck.pe, stuck.cfg, stuck.fb), rel=1e-12)
    # the room a run has left caps the leap
    q_room, _ = stuck.leap(y_prev, y, stuck.pe, v0, _acc(1e9, 1e9), 5, out)
    assert 1 <= q_room <= 2


def test_no_leap_passes_a_grid_point_that_switches_or_sets_a_peak(stuck):
    """Holding limits placed just above the grid states' largest torque at each leap
    length: a leap longer than the first grid point past the limit is never taken. A peak
    voltage below the states' voltages refuses the leap."""
    states = stuck.grid(stuck.y0, 2 ** LEAP_LEVELS + 1)
    t, _, v, _ = stuck.functionals(states)
    y_prev, y = states[0], states[1]
    v0 = v[1]
    out = np.zeros(stuck.ny)
    taken = set()
    for first in range(2, 2 ** LEAP_LEVELS + 2):
        # the limit between the largest |torque| before grid point `first` and the one at it
        lo = np.abs(t[1:first]).max()
        hi = abs(t[first])
        if hi <= lo:
            continue
        pe = stuck.pe.copy()
        pe[_layout.T_S] = pe[_layout.T_C] = 0.5 * (lo + hi)
        q, _ = stuck.leap(y_prev, y, pe, v0, _acc(1e9, 1e9), 10 ** 6, out)
        assert 1 + 2 ** q < first if q else True, (first, q)
        taken.add(q)
    assert max(taken) >= 1, "some limit must leave room for a leap"
    q, _ = stuck.leap(y_prev, y, stuck.pe, v0, _acc(0.5 * abs(v0), 1e9), 10 ** 6, out)
    if stuck.fb < 0:
        # the voltage is a ramp (affine to round-off): its new peak is the leap's end
        assert q >= 1 and abs(v[1 + 2 ** q]) == pytest.approx(np.abs(v[1:2 + 2 ** q]).max(), rel=1e-12)
    else:
        assert q == 0  # the ringing filter bends it: a peak could fall inside


class Swing(NamedTuple):
    st: Stuck
    states: np.ndarray  # the grid states of the ringing stuck interval
    t: np.ndarray  # holding torque at each
    v: np.ndarray  # V_M at each
    k: int  # the grid step holding a torque peak
    taus: np.ndarray  # a fine grid over step k
    torque: np.ndarray  # the exact flow's holding torque on it (scipy.linalg.expm)
    tau_peak: float
    peak: float
    ends: float  # the larger |torque| at the step's ends


@pytest.fixture(scope="module")
def swing():
    """At the preset's K_s the filter rings while the gimbal is held, and the holding torque
    swings (here with a period of about 7 s): the grid step that holds a swing's peak, and
    the exact flow over it from scipy.linalg.expm, independent of the ladder."""
    import scipy.linalg

    st = Stuck(load_preset().K_s)
    y = st.y0.copy()
    y[_layout.N_BASE:_layout.N_BASE + 4] *= 10.0  # a swing large enough to peak below the limit
    y[_layout.I_M] = integrate.applied_voltage(y, st.pe, st.cfg, st.fb) / st.pe[_layout.R_M]
    states = st.grid(y, 160)
    t, _, v, r = st.functionals(states)
    k = next(j for j in range(100, 159) if r[j] > 0.0 >= r[j + 1])  # a torque peak inside step j
    taus = np.linspace(0.0, DT, 4001)
    flow = np.array([scipy.linalg.expm(st.gen * tau) @ np.append(states[k], 1.0) for tau in taus])
    torque = st.pe[_layout.K_T] * flow[:, _layout.I_M] - flow[:, _layout.T_D]
    j = int(np.argmax(torque))
    ends = max(abs(t[k]), abs(t[k + 1]))
    assert 0.0 < taus[j] < DT and torque[j] > ends
    return Swing(st, states, t, v, k, taus, torque, taus[j], torque[j], ends)


def _scratch(st):
    return np.zeros((4, st.ny + 1)), np.zeros(st.ny), np.zeros(st.ny)


def test_a_torque_swing_past_the_limit_inside_a_grid_step_breaks_away_there_and_no_leap_passes_it(swing):
    """With the holding limit set between the torques at the ends of the grid step that
    holds a swing's peak and the peak itself, the ends are held and the exact flow is not:
    integrate.stuck_graze_time finds the peak on the step's Hermite interpolant (against
    the expm flow's peak on a fine grid), stuck_graze_step confirms the breakaway on the
    exact flow there, and no leap covers the step (here the torque's chord bound already
    stops them: test_every_grid_step_a_leap_covers... checks the rate's part). With the
    limit above the peak the step is kept whole."""
    st, states, k = swing.st, swing.states, swing.k
    trow = st.rows[F_TORQUE_RATE]
    fw, yt, y_new = _scratch(st)
    pe = st.pe.copy()
    pe[_layout.T_S] = pe[_layout.T_C] = swing.ends + 0.5 * (swing.peak - swing.ends)
    t_graze = integrate.stuck_graze_time(states[k], states[k + 1], pe, trow, DT)
    assert t_graze == pytest.approx(swing.tau_peak, abs=2.0 * DT / 4000)
    y_new[:] = states[k + 1]
    h = integrate.stuck_graze_step(states[k], DT, pe, st.lad, st.levels, st.gen, trow, DT, fw, yt, y_new)
    assert h == t_graze
    assert abs(integrate.holding_torque(y_new, pe)) > integrate.holding_limit(pe)  # broken away there
    taken = set()
    for i in range(k - 40, k + 1):
        q, _ = st.leap(states[i - 1], states[i], pe, swing.v[i], _acc(1e9, 1e9), 10 ** 6, yt)
        assert i + 2 ** q <= k if q else True, (i, q, k)
        taken.add(q)
    assert max(taken) >= 2, "some leap must end before the step"
    # the limit above the swing's peak: held through the step, on the exact flow
    pe[_layout.T_S] = pe[_layout.T_C] = swing.peak + 0.05 * (swing.peak - swing.ends)
    y_new[:] = states[k + 1]
    assert integrate.stuck_graze_step(states[k], DT, pe, st.lad, st.levels, st.gen, trow, DT, fw, yt, y_new) == DT
    np.testing.assert_array_equal(y_new, states[k + 1])


def test_an_interpolant_that_misplaces_the_swings_peak_is_corrected_on_the_exact_flow(swing):
    """stuck_graze_step confirms a swing on the exact flow at the interpolant's peak, and
    where the flow has not broken away there, takes one Newton step on the flow's own
    torque rate. Here the step's end state is perturbed in the integrator (which moves the
    end's torque rate, not its torque), so the interpolant's peak lies several per cent of
    the step before the flow's and above it; with the limit between the flow's torque there
    and the flow's peak, only the Newton step finds the breakaway."""
    st, states, k = swing.st, swing.states, swing.k
    trow = st.rows[F_TORQUE_RATE]
    fw, yt, y_new = _scratch(st)
    end = states[k + 1].copy()
    r_end = integrate.affine_row(trow, end)
    end[_layout.Z] += 2.0 * r_end / trow[_layout.Z]  # the end's torque rate tripled, the torque unchanged
    assert integrate.affine_row(trow, end) == pytest.approx(3.0 * r_end, rel=1e-6)
    assert integrate.holding_torque(end, st.pe) == integrate.holding_torque(states[k + 1], st.pe)
    pe = st.pe.copy()
    # the interpolant's peak time with a limit under its peak, then the flow's torque there
    pe[_layout.T_S] = pe[_layout.T_C] = swing.ends
    t_herm = integrate.stuck_graze_time(states[k], end, pe, trow, DT)
    assert 0.02 * DT < swing.tau_peak - t_herm < 0.2 * DT
    at_herm = float(np.interp(t_herm, swing.taus, swing.torque))
    limit = at_herm + 0.5 * (swing.peak - at_herm)
    pe[_layout.T_S] = pe[_layout.T_C] = limit
    assert integrate.stuck_graze_time(states[k], end, pe, trow, DT) == t_herm  # still flagged there
    y_new[:] = end
    h = integrate.stuck_graze_step(states[k], DT, pe, st.lad, st.levels, st.gen, trow, DT, fw, yt, y_new)
    assert h == pytest.approx(swing.tau_peak, abs=0.005 * DT)
    assert abs(integrate.holding_torque(y_new, pe)) > limit


def test_a_breakaway_before_a_saturation_transition_in_the_same_step_is_found(swing):
    """A stuck step cut at a saturation transition is a held step up to it
    (integrate.breakaway_before_transition): with the swing's peak inside [0, h] the
    breakaway is located there, at the exact flow's crossing (brentq on the expm flow); with
    the torque already past the limit at h, too; with the limit above the peak, (h, False)."""
    from scipy.optimize import brentq

    st, states, k = swing.st, swing.states, swing.k
    trow = st.rows[F_TORQUE_RATE]
    fw, yt, out = _scratch(st)
    probe = np.zeros(st.ny)
    j = int(np.searchsorted(swing.taus, swing.tau_peak))

    def crossing(limit):
        f = lambda tau: np.interp(tau, swing.taus, swing.torque) - limit  # noqa: E731
        return brentq(f, 0.0, swing.tau_peak)

    def run(limit, h):
        pe = st.pe.copy()
        pe[_layout.T_S] = pe[_layout.T_C] = limit
        integrate.stuck_flow(st.lad, st.levels, st.gen, DT, states[k], h, fw, out)
        return integrate.breakaway_before_transition(states[k], h, pe, st.cfg, st.fb, st.lad, st.levels, st.gen,
                                                     trow, DT, fw, probe, yt, out)

    limit = swing.ends + 0.5 * (swing.peak - swing.ends)
    h_end = 0.5 * (swing.tau_peak + DT)  # the transition after the peak: held again at it
    h, broke = run(limit, h_end)
    assert broke and h == pytest.approx(crossing(limit), abs=DT / 4000)
    h_mid = swing.taus[j + (len(swing.taus) - j) // 20]  # just past the peak, still over the limit
    assert np.interp(h_mid, swing.taus, swing.torque) > limit
    h, broke = run(limit, h_mid)
    assert broke and h == pytest.approx(crossing(limit), abs=DT / 4000)
    h, broke = run(swing.peak + 0.05 * (swing.peak - swing.ends), h_end)
    assert (h, broke) == (h_end, False)


def test_every_grid_step_a_leap_covers_clears_the_stuck_steps_test_for_a_breakaway_inside(stuck):
    """The stepper tests each held stuck step for a breakaway between its grid points
    (integrate.stuck_graze_time), and a leap must not cover a step it would have stopped at:
    with the holding limit placed at each grid point's torque in turn, every step a leap
    covers clears that test's 4/27 slope bound on the torques and rates from the model's own
    functions (at K_s = 0 a ramp, whose chord bound is round-off: the grid values alone
    would let a leap end a fraction of a step's rise below the limit)."""
    states = stuck.grid(stuck.y0, 2 ** LEAP_LEVELS + 1)
    t, _, v, r = stuck.functionals(states)
    out = np.zeros(stuck.ny)
    taken = set()
    for first in range(2, 2 ** LEAP_LEVELS + 2):
        pe = stuck.pe.copy()
        pe[_layout.T_S] = pe[_layout.T_C] = abs(t[first]) * (1.0 + 1e-6)
        limit = integrate.holding_limit(pe)
        q, _ = stuck.leap(states[0], states[1], pe, v[1], _acc(1e9, 1e9), 10 ** 6, out)
        for i in range(1, 1 + 2 ** q if q else 1):
            reach = integrate.HERMITE_SLOPE_BOUND * DT * (abs(r[i]) + abs(r[i + 1]))
            assert max(abs(t[i]), abs(t[i + 1])) + reach < limit, (first, q, i)
        taken.add(q)
    assert max(taken) >= 1, "some limit must leave room for a leap"


def _samples(n, seed, level=0.25):
    base = load_preset()
    rng = np.random.default_rng(seed)
    return pd.DataFrame({k: getattr(base, k) * rng.uniform(1 - level, 1 + level, n) for k in FRICTION_NAMES})


@pytest.mark.parametrize("held", [False, True], ids=["as sampled", "held stuck"])
@pytest.mark.parametrize("gain", [0.0, None], ids=["K_s=0", "preset K_s"])
def test_runs_with_leaps_are_the_runs_stepped_one_by_one(gain, held):
    """The same statuses, stick and event counts, and metrics to round-off (the leap's
    states and sums are formed in another order than the steps'). Held stuck (T_S and T_C
    x 1e4, as in benchmarks/stuck_cost.py), the integrator winds up for the whole run and
    the voltage and current peaks are set while stuck, at K_s = 0 at the ends of leaps."""
    s = _samples(40, seed=11)
    if held:
        s = s.iloc[:8].copy()
        s["T_S"] *= 1e4
        s["T_C"] *= 1e4
    leap = engine.simulate(s, gain=gain)
    step = engine.simulate(s, gain=gain, stuck_leaps=False)
    assert leap.time_stuck_s.mean() > 50.0, "the runs must spend long stuck for leaps to be exercised"
    assert (leap.status == step.status).all()
    for c in ("stick_count", "event_count"):
        np.testing.assert_array_equal(leap[c].to_numpy(), step[c].to_numpy(), err_msg=c)
    if held:
        assert (step.peak_voltage_V > 2 * engine.load_preset().Kp * abs(engine.make_options().step_rad)).all(), \
            "the held runs' voltage peaks must be set while stuck, above the start's Kp*step"
    for c in ("peak_voltage_V", "peak_current_A"):
        np.testing.assert_allclose(leap[c].to_numpy(), step[c].to_numpy(), rtol=1e-9, err_msg=c)
    for c in metrics.METRIC_NAMES:
        a, b = leap[c].to_numpy(), step[c].to_numpy()
        scale = np.nanmax(np.abs(b)) if np.isfinite(b).any() else 1.0
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * scale, equal_nan=True, err_msg=c)


def test_stuck_leaps_must_be_a_boolean():
    with pytest.raises(engine.ParameterError, match="stuck_leaps"):
        SimOptions(stuck_leaps=1)
