"""Exact closed-loop sensitivities, first and second order, of the whole response.

The closed loop (plant, PID integrator, voltage limit, and the plant-form filter that
is fed back) is integrated with the fast engine's scheme (ROS34PW2, the same step and
the same in-step event location, and the same exact flow while stuck, carried to the jets
by _jet_stuck_flow), but in truncated Taylor arithmetic ("jets", engine.jets): every
state carries its value, its gradient with respect to alpha = (K_V, T_C, T_DL) and its
Hessian. The right-hand side is engine.model's, the one the fast engine calls, run on jets
(jet_rhs), so the values are the fast engine's bit for bit. Differentiating the
discrete scheme this way gives the derivative of what the engine computes, except
that the W matrix stays at its nominal value (a W-method keeps its order with any
matrix, so this is the derivative of an equally accurate discretisation; the
difference is of the order of the integration error).

Where the right-hand side switches (reversal, sticking, breakaway, sticking inside a
velocity band, whose reset sets beta_dot and all its derivatives to 0) the event time
itself depends on alpha. There the jets are carried across with the second-order jump
conditions: with delta the (zero-valued) shift of the event time solved from
g(y + F- delta + 1/2 dF-/dt delta^2) = 0,

    y+(t_e) = Phi+_{-delta}( reset( Phi-_{delta}( y-(t_e) ) ) ),

each flow expanded to second order in delta, so the sensitivities equal finite
differences of the simulation across the switches (tests/engine/test_closed_loop.py).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from gimbal_mc.engine._jit import njit
from gimbal_mc.engine._layout import (ALPHA_K_V, ALPHA_T_C, ALPHA_T_DL, BETA, BETA_DOT, CFG_BAND, CFG_DN, CFG_DOUBLE,
                                      CFG_ILIM, CFG_RTOL, CFG_VLIM, FILTER_STRIDE, I_M, INV_T_DL, K_S, K_V,
                                      N_BASE, T_C, T_DL)
from gimbal_mc.engine.control import initial_current
from gimbal_mc.engine.kernel_inputs import filter_codes, output_grid, pack_options
from gimbal_mc.engine.integrate import (N_MODES, ROS_A21, ROS_A31, ROS_A32, ROS_A41, ROS_A42, ROS_A43, ROS_C21, ROS_C31,
                              ROS_C32, ROS_C41, ROS_C42, ROS_C43, SUBSTEPS, after_accept, after_switch, grid_step_start,
                              invert_stage_matrix, linear_part, locate_switch, event_margin,
                              PARTIAL,
                              armed_band, dahl_step_cap, extend_parameters, mode_after_switch, sign, step_mode, step_plan,
                              MODE_SLIP_ILIM, MOTION, current_at_limit, N_STUCK_SLOTS, UNBUILT, locate_stuck_event,
                              build_stuck_flow, stuck_graze_step, breakaway_before_transition, stuck_slot, step_error,
                              dense_state, dense_point_in_step, GRADED_SUBSTEPS, start_double, judge_step, DOUBLE_REFUSED,
                              STEP_REFUSED, initial_direction, step_end_switch, held_in_band, judge_fixed_step)
from gimbal_mc.engine.linear_flow import MAX_LEVELS, build_ladder, flow
from gimbal_mc.engine.params import SENSITIVITY_PARAMS, STATE_NAMES, Parameters, SimOptions
from gimbal_mc.engine.jets import M, N_COMPONENTS, PAIRS, jet_array, pair_index, value
from gimbal_mc.engine.model import closed_loop_rhs
from gimbal_mc.engine.plant import holding_limit, holding_torque

# ------------------------------------------------------------------ jet right-hand side

@njit
def jet_rhs(y, pjet, s, cfg, fb, filters, nf, f, vm):
    """engine.model.closed_loop_rhs on jets: d/dt of the jet state y into f, and the applied
    voltage's jet into vm[0]; returns its value.

    y, f: (ny, N_COMPONENTS); pjet: (N_EXTENDED, N_COMPONENTS), the extended parameters as
    jets (_parameter_jets); vm: (1, N_COMPONENTS).
    """
    v = closed_loop_rhs(jet_array(y), jet_array(pjet), s, cfg, fb, filters, nf, jet_array(f))
    out = jet_array(vm)
    out[0] = v
    return value(v)


@njit
def _parameter_jets(p_ext):
    """The extended parameters as jets: K_V, T_C and T_DL are the jets' three directions
    (engine.jets.M, in SENSITIVITY_PARAMS order), 1/T_DL follows T_DL's, the rest are
    constants."""
    pjet = np.zeros((p_ext.shape[0], N_COMPONENTS))
    for j in range(p_ext.shape[0]):
        pjet[j, 0] = p_ext[j]
    pjet[K_V, 1 + ALPHA_K_V] = 1.0
    pjet[T_C, 1 + ALPHA_T_C] = 1.0
    pjet[T_DL, 1 + ALPHA_T_DL] = 1.0
    pj = jet_array(pjet)
    pj[INV_T_DL] = 1.0 / pj[T_DL]  # the value is extend_parameters' 1.0 / T_DL
    return pjet


@njit
def _jet_stage(minv, h, work, k, c1, c2, c3):
    """engine.integrate._stage applied to every jet component."""
    n, kk = work.shape[1], work.shape[2]
    inv_h = 1.0 / h
    for j in range(n):
        for q in range(kk):
            work[7, j, q] = work[6, j, q] + (c1 * work[0, j, q] + c2 * work[1, j, q] + c3 * work[2, j, q]) * inv_h
    for i in range(n):
        for q in range(kk):
            acc = 0.0
            for j in range(n):
                acc += minv[j, i] * work[7, j, q]  # minv is stored transposed
            work[k, i, q] = acc


@njit
def jet_step(u, h, minv, pjet, s, cfg, fb, filters, nf, work, vm, out):
    """engine.integrate.ros_step on jets; the W matrix is the nominal linear part."""
    ys, f = work[4], work[6]
    jet_rhs(u, pjet, s, cfg, fb, filters, nf, f, vm)
    work[0:3] = 0.0
    _jet_stage(minv, h, work, 0, 0.0, 0.0, 0.0)
    for j in range(u.shape[0]):
        ys[j] = u[j] + ROS_A21 * work[0, j]
    jet_rhs(ys, pjet, s, cfg, fb, filters, nf, f, vm)
    _jet_stage(minv, h, work, 1, ROS_C21, 0.0, 0.0)
    for j in range(u.shape[0]):
        ys[j] = u[j] + ROS_A31 * work[0, j] + ROS_A32 * work[1, j]
    jet_rhs(ys, pjet, s, cfg, fb, filters, nf, f, vm)
    _jet_stage(minv, h, work, 2, ROS_C31, ROS_C32, 0.0)
    for j in range(u.shape[0]):
        ys[j] = u[j] + ROS_A41 * work[0, j] + ROS_A42 * work[1, j] + ROS_A43 * work[2, j]
    jet_rhs(ys, pjet, s, cfg, fb, filters, nf, f, vm)
    _jet_stage(minv, h, work, 3, ROS_C41, ROS_C42, ROS_C43)
    for j in range(u.shape[0]):
        out[j] = ys[j] + work[3, j]


# ------------------------------------------------------------------ switching

@njit
def _flow_rate_of_change(y, f, p_ext, s, cfg, fb, filters, nf):
    """Values of dF/dt = (dF/dy) F along mode s at the values y, f (n,), by a central
    difference in time. Only values are needed: they multiply delta^2, which is already
    second order."""
    n = y.shape[0]
    fmax = 0.0
    for j in range(n):
        fmax = max(fmax, abs(f[j]) / (abs(y[j]) + 1e-6))
    eps = 1e-6 / max(fmax, 1.0)
    yp = y + eps * f
    ym = y - eps * f
    fp = np.empty(n)
    fm = np.empty(n)
    closed_loop_rhs(yp, p_ext, s, cfg, fb, filters, nf, fp)
    closed_loop_rhs(ym, p_ext, s, cfg, fb, filters, nf, fm)
    return (fp - fm) / (2.0 * eps)


@njit
def _shift(y, f, fdot, delta, sign_, out):
    """out = y + sign_*f*delta + 1/2 fdot*delta^2 on vectors of jets (delta a zero-valued jet)."""
    d2 = delta * delta
    for j in range(y.shape[0]):
        out[j] = y[j] + sign_ * (f[j] * delta) + (0.5 * fdot[j]) * d2


@njit
def _jump(y, pjet, p_ext, s_old, s_new, s_n, cfg, fb, filters, nf, js, vm):
    """Carry the jets of y across a switch at the located time (in place)."""
    f, yt = js[0], js[1]
    jy, jp, jf, jyt = jet_array(y), jet_array(pjet), jet_array(f), jet_array(yt)
    jet_rhs(y, pjet, s_old, cfg, fb, filters, nf, f, vm)
    fdot = _flow_rate_of_change(y[:, 0].copy(), f[:, 0].copy(), p_ext, s_old, cfg, fb, filters, nf)
    # the switching function g (engine.integrate.switching_margin without the band) and its
    # first two rates: g is linear in y, so its rate is the same combination of f
    if s_old != 0.0:
        g = s_old * jy[BETA_DOT]
        g_rate = s_old * jf[BETA_DOT]
        g_acc = s_old * fdot[BETA_DOT]
    else:
        g = holding_limit(jp) - s_n * holding_torque(jy, jp)
        g_rate = -s_n * holding_torque(jf, jp)
        g_acc = -s_n * holding_torque(fdot, p_ext)
    g = g - value(g)  # the event is located at this instant
    # the event time's shift: delta = -g/g', then delta = -(g + 1/2 g'' delta^2)/g'
    delta = -(g / g_rate)
    delta = -((g + 0.5 * g_acc * (delta * delta)) / g_rate)
    delta = delta - value(delta)
    _shift(jy, jf, fdot, delta, 1.0, jyt)
    # reset map
    if s_new == 0.0:
        jyt[BETA_DOT] = 0.0
    else:
        yt[BETA_DOT, 0] = 0.0
    jet_rhs(yt, pjet, s_new, cfg, fb, filters, nf, f, vm)
    fdot = _flow_rate_of_change(yt[:, 0].copy(), f[:, 0].copy(), p_ext, s_new, cfg, fb, filters, nf)
    _shift(jyt, jf, fdot, delta, -1.0, jy)
    if s_new == 0.0:
        jy[BETA_DOT] = 0.0
    else:
        y[BETA_DOT, 0] = 0.0


@njit
def jet_partial_step(u, h, jac, minv, mwork, pjet, s, cfg, fb, filters, nf, work, vm, out):
    """engine.integrate.partial_step on jets."""
    hs = h / SUBSTEPS
    invert_stage_matrix(jac, hs, mwork, minv)
    buf = work[8]
    jet_step(u, hs, minv, pjet, s, cfg, fb, filters, nf, work, vm, out)
    for _ in range(SUBSTEPS - 1):
        buf[:, :] = out
        jet_step(buf, hs, minv, pjet, s, cfg, fb, filters, nf, work, vm, out)


# ------------------------------------------------------------------ exact stuck intervals

@njit
def _k_v_generator(p, cfg, mode, fb, filters, nf, gen_k):
    """d/dK_V of the stuck generator (engine.integrate.stuck_generator): only the filters'
    -K_V/J_A entries depend on K_V, linearly, so the difference of the linear part at
    K_V = 1 and K_V = 0 is exact. Returns whether it is non-zero."""
    n = gen_k.shape[0] - 1
    q = p.copy()
    a1 = np.zeros((n, n))
    a0 = np.zeros((n, n))
    q[K_V] = 1.0
    linear_part(q, cfg, mode, fb, filters, nf, a1)
    q[K_V] = 0.0
    linear_part(q, cfg, mode, fb, filters, nf, a0)
    gen_k[:, :] = 0.0
    nonzero = False
    for i in range(n):
        for j in range(n):
            gen_k[i, j] = a1[i, j] - a0[i, j]
            if gen_k[i, j] != 0.0:
                nonzero = True
    return nonzero


@njit
def _block_generator(gen, gen_k, out):
    """[[G, G_K, 0], [0, G, G_K], [0, 0, G]]: its exponential's blocks are exp(G t), the
    Frechet derivative L of exp(G t) in the direction G_K, and its second-order term, which
    carry the K_V jets across a stuck interval exactly (a stuck generator depends on no
    other alpha)."""
    n1 = gen.shape[0]
    out[:, :] = 0.0
    for b in range(3):
        for i in range(n1):
            for j in range(n1):
                out[b * n1 + i, b * n1 + j] = gen[i, j]
                if b < 2:
                    out[b * n1 + i, (b + 1) * n1 + j] = gen_k[i, j]


@njit
def _jet_stuck_flow(y, h, dt, lad, lev, gen, blad, blev, bgen, kdir, m, pi, pj, fw, bw, out):
    """The exact stuck flow over h on jets (out may not alias y).

    Values: engine.integrate.stuck_flow's arithmetic, so they equal the float engine's.
    Jets: exp(G t) on each component; where the K_V direction is differentiated (kdir >= 0,
    blev >= 0) the block flow adds the terms of G's K_V dependence:
    d/dK: Phi y_K + L y~; d2/dK2: Phi y_KK + 2 L y_K + 2 Q y~; d2/dK dj: Phi y_Kj + L y_j.
    """
    ny = y.shape[0]
    n1 = ny + 1
    kk = y.shape[1]
    for c in range(kk):
        # the sources of component c: (top, mid, bottom) for the block flow
        use_block = False
        mid = -1
        bot = -1
        mid_w = 1.0
        bot_w = 1.0
        if c >= 1 and blev >= 0:
            if c <= m:
                if c - 1 == kdir:
                    use_block = True
                    mid = 0
            else:
                a = pi[c - 1 - m]
                b = pj[c - 1 - m]
                if a == kdir and b == kdir:
                    use_block = True
                    mid = 1 + kdir
                    mid_w = 2.0
                    bot = 0
                    bot_w = 2.0
                elif a == kdir or b == kdir:
                    use_block = True
                    mid = 1 + (b if a == kdir else a)
        if not use_block:
            for j in range(ny):
                fw[0, j] = y[j, c]
            fw[0, ny] = 1.0 if c == 0 else 0.0
            flow(lad, lev, gen, dt, h, fw[0], fw[1], fw[2:4])
            for j in range(ny):
                out[j, c] = fw[1, j]
            continue
        bw[0, :] = 0.0
        for j in range(ny):
            bw[0, j] = y[j, c]
            if mid >= 0:
                bw[0, n1 + j] = mid_w * y[j, mid]
            if bot >= 0:
                bw[0, 2 * n1 + j] = bot_w * y[j, bot]
        if mid == 0:
            bw[0, n1 + ny] = 1.0
        if bot == 0:
            bw[0, 2 * n1 + ny] = bot_w
        flow(blad, blev, bgen, dt, h, bw[0], bw[1], bw[2:4])
        for j in range(ny):
            out[j, c] = bw[1, j]


@njit
def run_jets(p, cfg, derivative_on_error, fb_rel, filters, n_steps, dt, t_end, max_events, out_every, dt_out, rec):
    """Integrate one sample in jets of K_V, T_C and T_DL to second order; record [t, the jets
    of I_M, beta, beta_dot, T_D, V_M].

    rec: (n_out, 1 + 5*N_COMPONENTS) float array, every out_every-th grid point or, with
    out_every = 0, at t = j*dt_out (engine.integrate.dense_state on every jet component).
    Returns the number of events (or -1 when it stopped at max_events or a non-finite state).
    """
    m = M
    pi = np.array([i for i, _ in PAIRS], dtype=np.int64)
    pj = np.array([j for _, j in PAIRS], dtype=np.int64)
    kk = N_COMPONENTS
    nf = filters.shape[0]
    fb = N_BASE + fb_rel if (fb_rel >= 0 and p[K_S] != 0.0) else -1
    ny = N_BASE + FILTER_STRIDE * nf + (1 if cfg[CFG_DN] < math.inf else 0)  # + the derivative filter
    y = np.zeros((ny, kk))
    y_new = np.zeros((ny, kk))
    work = np.zeros((9, ny, kk))
    js = np.zeros((2, ny, kk))  # _jump's rates and shifted state
    limits_on = math.isfinite(cfg[CFG_VLIM]) or math.isfinite(cfg[CFG_ILIM])
    n_modes = N_MODES if limits_on else 2
    vals_new = np.zeros(ny)
    comb = np.zeros(ny)
    lim_events = 0
    jacs = np.zeros((N_MODES, ny, ny))
    minvs = np.zeros((N_MODES, ny, ny))
    mwork = np.zeros((ny, ny))
    minv_part = np.zeros((ny, ny))
    for mode in range(n_modes):
        linear_part(p, cfg, mode, fb, filters, nf, jacs[mode])
        invert_stage_matrix(jacs[mode], dt, mwork, minvs[mode])
    vals = np.zeros(ny)
    p_ext = extend_parameters(p, cfg)  # for the Dahl step cap, computed exactly as the float engine does
    pjet = _parameter_jets(p_ext)
    vm = np.zeros((1, kk))  # the applied voltage's jet, from the last jet_rhs
    # exact stuck intervals (engine.integrate.simulate_sample), with the K_V jets' block flow
    kdir = ALPHA_K_V  # the jets' direction of K_V
    n1 = ny + 1
    gens = np.zeros((N_STUCK_SLOTS, n1, n1))
    lads = np.empty((N_STUCK_SLOTS, MAX_LEVELS, n1, n1))
    levels = np.full(N_STUCK_SLOTS, UNBUILT, dtype=np.int64)
    trows = np.zeros((N_STUCK_SLOTS, n1))
    bgens = np.zeros((N_STUCK_SLOTS, 3 * n1, 3 * n1))
    blads = np.empty((N_STUCK_SLOTS, MAX_LEVELS, 3 * n1, 3 * n1))
    blevels = np.full(N_STUCK_SLOTS, -1, dtype=np.int64)
    gen_k = np.zeros((n1, n1))
    lwork = np.zeros((2, n1, n1))
    bwork = np.zeros((2, 3 * n1, 3 * n1))
    fw = np.zeros((4, n1))
    bw = np.zeros((4, 3 * n1))
    fscr = np.zeros(ny)
    yt = np.zeros(ny)
    probe = np.zeros(ny)
    # the float engine's event search, run on the values (engine.integrate.locate_switch)
    fminvs = np.zeros((PARTIAL + 1, ny, ny))
    fwork = np.zeros((4, ny))
    fys = np.zeros(ny)
    fbuf = np.zeros(ny)
    f0v = np.zeros(ny)
    f1v = np.zeros(ny)
    controlled = cfg[CFG_RTOL] < math.inf
    err_cap = math.inf
    err_level = 0
    rejected = 0
    y[I_M, 0] = initial_current(p, cfg, derivative_on_error)
    for j in range(ny):
        vals[j] = y[j, 0]
    s = initial_direction(vals, p_ext)
    f = js[0]
    jet_rhs(y, pjet, s, cfg, fb, filters, nf, f, vm)
    _record_jets(rec, 0, 0.0, y, vm[0], kk)
    dense = out_every == 0
    j_out = 1
    yd = np.zeros((ny, kk))
    f0 = np.zeros((ny, kk))
    f1 = np.zeros((ny, kk))
    events = 0
    t = 0.0
    grade_h = 0.0  # engine.integrate.simulate_sample's graded sub-steps after a switch
    grade_i = 0
    grade_next = True  # the start is a switch too: the current rises with L_M/R_M
    grade_n = GRADED_SUBSTEPS
    # engine.integrate.simulate_sample's double grid steps, decided on the values
    double_on = controlled and cfg[CFG_DOUBLE] != 0.0
    double_ok = False
    minv_double = np.zeros((N_MODES, ny, ny))
    double_built = np.zeros(N_MODES, dtype=np.bool_)
    k = 0
    while k < n_steps:
        h_left, grade_h, grade_i, grade_next = grid_step_start(k, n_steps, dt, t_end, grade_h, grade_i, grade_next)
        for j in range(ny):
            vals[j] = y[j, 0]
        # engine.integrate.simulate_sample's double grid step, decided on the values
        doubled, double_ok, h_left = start_double(double_ok, double_on, s, h_left, grade_h, k, n_steps, vals, p_ext,
                                                  cfg, fb, dt)
        while h_left > 0.0:
            for j in range(ny):
                vals[j] = y[j, 0]
            mode, side0 = step_mode(vals, p, s, cfg, fb)
            band_now = armed_band(vals, s, cfg[CFG_BAND])
            slot = -1
            if s == 0.0:
                slot = stuck_slot(mode, side0)
                if build_stuck_flow(slot, jacs[mode], vals, p_ext, cfg, fb, filters, nf, dt, fscr, gens, lads, levels,
                                    lwork, trows):
                    if _k_v_generator(p, cfg, mode, fb, filters, nf, gen_k):
                        _block_generator(gens[slot], gen_k, bgens[slot])
                        blevels[slot] = build_ladder(bgens[slot], dt, blads[slot], bwork)
                if levels[slot] < 0:
                    return -1
                h_try = h_left
                whole = True
                _jet_stuck_flow(y, h_try, dt, lads[slot], levels[slot], gens[slot], blads[slot], blevels[slot],
                                bgens[slot], kdir, m, pi, pj, fw, bw, y_new)
                for j in range(ny):
                    vals_new[j] = y_new[j, 0]
            else:
                if doubled:
                    h_try = 2.0 * dt
                    whole = True
                    if not double_built[mode]:
                        invert_stage_matrix(jacs[mode], h_try, mwork, minv_double[mode])
                        double_built[mode] = True
                    minv_used = minv_double[mode]
                else:
                    h_try, on_grid, whole = step_plan(min(dahl_step_cap(vals, p_ext, s, dt), err_cap), grade_h,
                                                      grade_i, grade_n, h_left, dt)
                    if on_grid:
                        minv_used = minvs[mode]
                    else:
                        invert_stage_matrix(jacs[mode], h_try, mwork, minv_part)
                        minv_used = minv_part
                jet_step(y, h_try, minv_used, pjet, s, cfg, fb, filters, nf, work, vm, y_new)
                for j in range(ny):
                    vals_new[j] = y_new[j, 0]
                if controlled:
                    # engine.integrate.simulate_sample's error control, on the values
                    err = step_error(work[:4, :, 0], minv_used, h_try, vals, vals_new, cfg, fb, comb, k == 0)
                    verdict, double_ok, err_cap, err_level = judge_step(err, doubled, vals, vals_new, p_ext, s,
                                                                        cfg[CFG_BAND], band_now, limits_on, cfg, fb,
                                                                        side0, h_try, dt, err_cap, err_level)
                    if verdict == DOUBLE_REFUSED:
                        doubled = False
                        h_left = dt
                        continue
                else:
                    # engine.integrate.simulate_sample's graze test at fixed steps, on the values
                    verdict, err_cap, err_level = judge_fixed_step(vals, vals_new, p_ext, s, cfg[CFG_BAND], band_now,
                                                                   h_try, dt, err_level)
                if verdict == STEP_REFUSED:
                    rejected += 1
                    if rejected >= max_events:
                        return -1
                    continue
            # engine.integrate.simulate_sample's event tests and searches, on the values
            event, lside = step_end_switch(vals_new, p_ext, s, band_now, limits_on, cfg, fb, side0)
            if slot >= 0 and not event and lside == MOTION:
                # engine.integrate.simulate_sample's breakaway inside a stuck step, on the values
                h_graze = stuck_graze_step(vals, h_try, p_ext, lads[slot], levels[slot], gens[slot], trows[slot], dt,
                                           fw, yt, vals_new)
                if h_graze < h_try:
                    h_try = h_graze
                    event = True
            if not event and lside == MOTION:
                h = h_try
                h_left, grade_h, grade_i = after_accept(h, whole, h_left, grade_h, grade_i)
            else:
                # located on the values with the float engine's search, then the jets carried there
                g_end = event_margin(vals_new, p_ext, s, band_now, cfg, fb, lside)
                if slot >= 0:
                    h = locate_stuck_event(vals, h_try, g_end, p_ext, band_now, cfg, fb, lside, lads[slot],
                                           levels[slot], gens[slot], dt, fw, probe, yt, vals_new)
                    if lside != MOTION:
                        h, broke = breakaway_before_transition(vals, h, p_ext, cfg, fb, lads[slot], levels[slot],
                                                               gens[slot], trows[slot], dt, fw, probe, yt, vals_new)
                        if broke:
                            lside = MOTION
                            event = True
                    _jet_stuck_flow(y, h, dt, lads[slot], levels[slot], gens[slot], blads[slot], blevels[slot],
                                    bgens[slot], kdir, m, pi, pj, fw, bw, y_new)
                else:
                    h = locate_switch(vals, h_try, g_end, p_ext, s, band_now, cfg, fb, filters, nf, jacs[mode], fminvs,
                                      mwork, fwork, fys, fscr, fbuf, vals_new, lside, f0v, f1v, yt, probe)
                    jet_partial_step(y, h, jacs[mode], minv_part, mwork, pjet, s, cfg, fb, filters, nf, work, vm,
                                     y_new)
                h_left, grade_h, grade_i, grade_next, grade_n = after_switch(h, h_left, lside)
                if lside != MOTION:
                    lim_events += 1
                    if lim_events >= max_events:
                        return -1
            if mode >= MODE_SLIP_ILIM:
                # engine.integrate.current_at_limit on the jets: I_M's exact solution at the
                # limit (which depends on no alpha), so its derivatives decay with it
                jet_array(y_new)[I_M] = current_at_limit(jet_array(y)[I_M], h, p_ext, cfg, side0)
            if doubled and not dense and (k + 1) % out_every == 0:
                # the grid point inside a double step, on its cubic Hermite interpolant
                jet_rhs(y, pjet, s, cfg, fb, filters, nf, f0, vm)
                jet_rhs(y_new, pjet, s, cfg, fb, filters, nf, f1, vm)
                for q in range(kk):
                    dense_state(y[:, q], y_new[:, q], f0[:, q], f1[:, q], dt, h, yd[:, q])
                jet_rhs(yd, pjet, s, cfg, fb, filters, nf, f, vm)  # V_M into vm
                _record_jets(rec, (k + 1) // out_every, (k + 1) * dt, yd, vm[0], kk)
            if dense:
                rates = False  # engine.integrate.simulate_sample's: once per step
                while True:
                    tau = dense_point_in_step(j_out, rec.shape[0], dt_out, t, h, dt)
                    if tau < 0.0:
                        break
                    if slot >= 0:
                        _jet_stuck_flow(y, tau, dt, lads[slot], levels[slot], gens[slot], blads[slot], blevels[slot],
                                        bgens[slot], kdir, m, pi, pj, fw, bw, yd)
                    else:
                        if not rates:
                            jet_rhs(y, pjet, s, cfg, fb, filters, nf, f0, vm)
                            jet_rhs(y_new, pjet, s, cfg, fb, filters, nf, f1, vm)
                            rates = True
                        for q in range(kk):
                            dense_state(y[:, q], y_new[:, q], f0[:, q], f1[:, q], tau, h, yd[:, q])
                    jet_rhs(yd, pjet, s, cfg, fb, filters, nf, f, vm)  # V_M into vm
                    _record_jets(rec, j_out, j_out * dt_out, yd, vm[0], kk)
                    j_out += 1
            t += h
            y[:, :] = y_new
            for j in range(ny):
                vals[j] = y[j, 0]
            event = held_in_band(event, band_now, vals, p_ext)
            if event:
                events += 1
                n_t = holding_torque(vals, p_ext)
                s_new = mode_after_switch(s, n_t, holding_limit(p_ext))
                _jump(y, pjet, p_ext, s, s_new, sign(n_t), cfg, fb, filters, nf, js, vm)
                s = s_new
                if events >= max_events:
                    return -1
        if not math.isfinite(y[BETA, 0]):
            return -1
        leapt = 1 if doubled else 0
        if not dense and (k + 1 + leapt) % out_every == 0:
            jet_rhs(y, pjet, s, cfg, fb, filters, nf, f, vm)  # leaves V_M in vm
            _record_jets(rec, (k + 1 + leapt) // out_every, min((k + 1 + leapt) * dt, t_end), y, vm[0], kk)
        k += 1 + leapt
    return events


@njit
def _record_jets(rec, row, t, y, vjet, kk):
    if row >= rec.shape[0]:
        return
    rec[row, 0] = t
    for st in range(4):
        for q in range(kk):
            rec[row, 1 + st * kk + q] = y[st, q]
    for q in range(kk):
        rec[row, 1 + 4 * kk + q] = vjet[q]


def closed_loop_trajectory(p: Parameters, opts: SimOptions, *, dt_out_s: float, params: tuple[str, ...],
                           order: int) -> pd.DataFrame:
    """Trajectory with exact closed-loop sensitivities (see engine.simulate.trajectory)."""
    from gimbal_mc.engine.params import PARAMETER_NAMES, ParameterError

    if not params:
        raise ParameterError("sensitivity_params", "empty", "a non-empty subset of " + ", ".join(SENSITIVITY_PARAMS))
    codes, fb_rel = filter_codes(opts)
    if p.K_s == 0.0:
        codes = codes[:0]
        fb_rel = -1
    codes_of = [SENSITIVITY_PARAMS.index(a) for a in params]
    out_every, n_out = output_grid(opts, dt_out_s)
    m = len(params)
    pairs = [(i, j) for i in range(m) for j in range(i, m)] if order == 2 else []
    rec = np.full((n_out, 1 + 5 * N_COMPONENTS), np.nan)
    table = np.array([getattr(p, n) for n in PARAMETER_NAMES], dtype=np.float64)
    run_jets(table, pack_options(opts), opts.derivative == "error", fb_rel, codes, opts.n_steps, opts.dt_s,
             opts.t_end_s, opts.max_events, out_every, float(dt_out_s), rec)
    value_cols = ["I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]
    states = list(STATE_NAMES) + ["V_M"]
    data = {"t_s": rec[:, 0]}
    for st_i, st in enumerate(states):
        data[value_cols[st_i]] = rec[:, 1 + st_i * N_COMPONENTS]
    for st_i, st in enumerate(states):
        base = 1 + st_i * N_COMPONENTS
        for i, a in enumerate(params):
            data[f"d{st}_d{a}"] = rec[:, base + 1 + codes_of[i]]
        for i, j in pairs:
            data[f"d2{st}_d{params[i]}_d{params[j]}"] = rec[:, base + pair_index(codes_of[i], codes_of[j])]
    return pd.DataFrame(data)
