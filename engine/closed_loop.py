"""Exact closed-loop sensitivities, first and second order, of the whole response.

The closed loop (plant, PID integrator, voltage limit, and the plant-form filter that
is fed back) is integrated with the fast engine's scheme (ROS34PW2, the same step and
the same in-step event location, and the same exact flow while stuck, carried to the jets
by _jet_stuck_flow), but in truncated Taylor arithmetic ("jets"): every
state carries its value, its gradient with respect to the chosen subset of
alpha = (K_V, T_C, T_DL) and, for order 2, its Hessian. Differentiating the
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
from gimbal_mc.engine._layout import (ALPHA_K_V, ALPHA_T_C, ALPHA_T_DL, BETA, BETA_DOT, CFG_AW, CFG_DOUBLE, CFG_RTOL, CFG_BAND, CFG_DERR, CFG_DN, CFG_STEP, CFG_VLIM, CFG_ILIM, FILTER_STRIDE,
                            I_M, J_A, K_BEMF, K_S, K_T, K_V, KD, KI, KP, L_M, N_BASE, N_D, R_M, SIGMA, T_C, T_D,
                            T_DL, T_S, Z)
from gimbal_mc.engine.control import LIMIT_CURRENT, initial_current, voltage_bounds
from gimbal_mc.engine.kernel_inputs import filter_codes, output_grid, pack_options
from gimbal_mc.engine.integrate import (N_MODES, ROS_A21, ROS_A31, ROS_A32, ROS_A41, ROS_A42, ROS_A43, ROS_C21, ROS_C31,
                              ROS_C32, ROS_C41, ROS_C42, ROS_C43, SUBSTEPS, after_accept, after_switch, grid_step_start,
                              invert_stage_matrix, linear_part, locate_switch, event_margin, event_switched, switched,
                              PARTIAL,
                              armed_band, dahl_step_cap, extend_parameters, mode_after_switch, sign, step_mode, step_plan,
                              MODE_SLIP_ILIM, MOTION, current_at_limit, N_STUCK_SLOTS, UNBUILT, locate_stuck_event,
                              build_stuck_flow, stuck_slot, step_error, next_step_cap, ERR_STEP_FLOOR,
                              dense_state, GRADED_SUBSTEPS, DOUBLE_BELOW, DOUBLE_ERR_MAX, double_mode_ok, double_step_due)
from gimbal_mc.engine.linear_flow import MAX_LEVELS, build_ladder, flow
from gimbal_mc.engine.params import SENSITIVITY_PARAMS, STATE_NAMES, Parameters, SimOptions
from gimbal_mc.engine.jets import dahl_derivs, jconst, jdiv, jfun, jlin, jmul
from gimbal_mc.engine.plant import dahl_shape

N_TMP = 11  # slot 10: the applied voltage


# ------------------------------------------------------------------ jet right-hand side

@njit
def jet_rhs(y, p, pj_alpha, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f):
    """d/dt of the jet state y into f.

    pj_alpha: (3, K) jets of K_V, T_C, T_DL; inv_tdl: jet of 1/T_DL.
    Returns the value of the applied voltage.
    """
    e, vc, kvw, a, da, dpa, tau2, kvp, t1, t2 = (tmp[0], tmp[1], tmp[2], tmp[3], tmp[4], tmp[5], tmp[6],
                                                 tmp[7], tmp[8], tmp[9])
    kv, tc = pj_alpha[ALPHA_K_V], pj_alpha[ALPHA_T_C]
    jlin(e, -1.0, y[BETA], 0.0, y[BETA], cfg[CFG_STEP])
    jlin(vc, p[KP], e, p[KI], y[Z], 0.0)
    n_d = cfg[CFG_DN]
    if n_d < math.inf:
        # the filtered derivative Kd*N*(d - x_D), x_D the last state (engine.control.command_voltage)
        xd = y.shape[0] - 1
        if cfg[CFG_DERR] != 0.0:
            jlin(t1, 1.0, e, -1.0, y[xd], 0.0)
        else:
            jlin(t1, -1.0, y[BETA], -1.0, y[xd], 0.0)
        jlin(vc, 1.0, vc, p[KD] * n_d, t1, 0.0)
        jlin(f[xd], n_d, t1, 0.0, t1, 0.0)
    else:
        jlin(vc, 1.0, vc, -p[KD], y[BETA_DOT], 0.0)
    if fb >= 0:
        jlin(vc, 1.0, vc, -p[K_S], y[fb], 0.0)
    # the clamp of engine.control.voltage_bounds, decided on the values: at the bus V_M is a
    # constant, at the current limit K_BEMF*beta_dot +- R_M*i_limit_A (its jets follow beta_dot's)
    vm = tmp[10]
    lo, hi, lo_kind, hi_kind = voltage_bounds(y[BETA_DOT, 0], p, cfg)
    saturated = vc[0] > hi or vc[0] < lo
    if saturated:
        bound, kind, side = (hi, hi_kind, 1.0) if vc[0] > hi else (lo, lo_kind, -1.0)
        if kind == LIMIT_CURRENT:
            jlin(vm, p[K_BEMF], y[BETA_DOT], 0.0, y[BETA_DOT], side * p[R_M] * cfg[CFG_ILIM])
        else:
            jconst(vm, bound)
    else:
        vm[:] = vc
    jlin(f[I_M], 1.0 / p[L_M], vm, -p[K_BEMF] / p[L_M], y[BETA_DOT], 0.0)
    jlin(f[I_M], 1.0, f[I_M], -p[R_M] / p[L_M], y[I_M], 0.0)
    if saturated and p[KI] > 0.0:
        jlin(t2, 1.0, vm, -1.0, vc, 0.0)
        jlin(f[Z], 1.0, e, 1.0 / (p[KI] * cfg[CFG_AW]), t2, 0.0)
    else:
        f[Z][:] = e
    if s != 0.0:
        f[BETA][:] = y[BETA_DOT]
        jmul(kvw, kv, y[BETA_DOT], m, pi, pj)
        jlin(t2, p[K_T], y[I_M], -1.0, kvw, 0.0)
        jlin(t2, 1.0, t2, -s, tc, 0.0)
        jlin(f[BETA_DOT], 1.0 / p[J_A], t2, -1.0 / p[J_A], y[T_D], 0.0)
        jmul(a, y[T_D], inv_tdl, m, pi, pj)
        jlin(a, -s, a, 0.0, a, 1.0)
        d0, d1, d2, d3 = dahl_derivs(a[0], p[N_D])
        jfun(da, a, d0, d1, d2, m, pi, pj)
        jmul(t2, da, y[BETA_DOT], m, pi, pj)
        jlin(f[T_D], p[SIGMA], t2, 0.0, t2, 0.0)
        if nf > 0:
            # tau2 = -sigma*s*D'(a)*beta_dot/T_DL
            jfun(dpa, a, d1, d2, d3, m, pi, pj)
            jmul(tau2, dpa, y[BETA_DOT], m, pi, pj)
            jmul(tau2, tau2, inv_tdl, m, pi, pj)
            jlin(tau2, -p[SIGMA] * s, tau2, 0.0, tau2, 0.0)
            jlin(da, p[SIGMA], da, 0.0, da, 0.0)  # da now holds tau1
    else:
        jconst(f[BETA], 0.0)
        jconst(f[BETA_DOT], 0.0)
        jconst(f[T_D], 0.0)
        jconst(da, p[SIGMA] * dahl_shape(1.0, p[N_D]))  # tau1 at a = 1
        jconst(tau2, 0.0)
    for k in range(nf):
        b = N_BASE + FILTER_STRIDE * k
        jlin(f[b], -p[K_BEMF] / p[L_M], y[b + 2], -p[R_M] / p[L_M], y[b], 0.0)
        f[b + 1][:] = y[b + 2]
        jmul(kvp, kv, y[b + 2], m, pi, pj)
        jlin(t2, p[K_T], y[b], -1.0, kvp, 0.0)
        jlin(t2, 1.0, t2, -1.0, y[b + 3], 0.0)
        jlin(f[b + 2], 1.0 / p[J_A], t2, 0.0, t2, 0.0)
        jmul(t1, da, y[b + 2], m, pi, pj)
        jmul(t2, tau2, y[b + 3], m, pi, pj)
        jlin(f[b + 3], 1.0, t1, 1.0, t2, 0.0)
        code = filters[k]
        if code == ALPHA_K_V:
            jlin(f[b + 2], 1.0, f[b + 2], -1.0 / p[J_A], y[BETA_DOT], 0.0)
        elif code == ALPHA_T_C:
            f[b + 2][0] -= s / p[J_A]
        else:
            jmul(t1, tau2, y[T_D], m, pi, pj)
            jmul(t1, t1, inv_tdl, m, pi, pj)
            jlin(f[b + 3], 1.0, f[b + 3], -1.0, t1, 0.0)
    return vm[0]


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
def jet_step(u, h, minv, jac, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, work, out):
    """engine.integrate.ros_step on jets; the W matrix is the nominal linear part."""
    ys, f = work[4], work[6]
    jet_rhs(u, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)
    work[0:3] = 0.0
    _jet_stage(minv, h, work, 0, 0.0, 0.0, 0.0)
    for j in range(u.shape[0]):
        ys[j] = u[j] + ROS_A21 * work[0, j]
    jet_rhs(ys, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)
    _jet_stage(minv, h, work, 1, ROS_C21, 0.0, 0.0)
    for j in range(u.shape[0]):
        ys[j] = u[j] + ROS_A31 * work[0, j] + ROS_A32 * work[1, j]
    jet_rhs(ys, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)
    _jet_stage(minv, h, work, 2, ROS_C31, ROS_C32, 0.0)
    for j in range(u.shape[0]):
        ys[j] = u[j] + ROS_A41 * work[0, j] + ROS_A42 * work[1, j] + ROS_A43 * work[2, j]
    jet_rhs(ys, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)
    _jet_stage(minv, h, work, 3, ROS_C41, ROS_C42, ROS_C43)
    for j in range(u.shape[0]):
        out[j] = ys[j] + work[3, j]


# ------------------------------------------------------------------ switching

@njit
def _event_function(y, p, pja, s, s_n, out):
    """Jet of the switching function g: s*beta_dot (slipping) or T_S_eff - s_n*N (stuck)."""
    if s != 0.0:
        jlin(out, s, y[BETA_DOT], 0.0, y[BETA_DOT], 0.0)
        return
    jlin(out, -s_n * p[K_T], y[I_M], s_n, y[T_D], 0.0)
    if p[T_C] > p[T_S]:
        jlin(out, 1.0, out, 1.0, pja[ALPHA_T_C], 0.0)
    else:
        out[0] += p[T_S]


@njit
def _flow_rate_of_change(y, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f, scratch, fp, fm):
    """Values of dF/dt = (dF/dy) F along mode s, by a central difference in time.

    Only values are needed: they multiply delta^2, which is already second order.
    """
    n = y.shape[0]
    fmax = 0.0
    for j in range(n):
        fmax = max(fmax, abs(f[j, 0]) / (abs(y[j, 0]) + 1e-6))
    eps = 1e-6 / max(fmax, 1.0)
    for j in range(n):
        jconst(scratch[j], y[j, 0] + eps * f[j, 0])
    jet_rhs(scratch, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, fp)
    for j in range(n):
        jconst(scratch[j], y[j, 0] - eps * f[j, 0])
    jet_rhs(scratch, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, fm)
    out = np.empty(n)
    for j in range(n):
        out[j] = (fp[j, 0] - fm[j, 0]) / (2.0 * eps)
    return out


@njit
def _shift(y, f, fdot, delta, sign_, m, pi, pj, tmp, out):
    """out = y + sign_*f*delta + 1/2 fdot*delta^2 (delta a zero-valued jet)."""
    d2 = tmp[0]
    jmul(d2, delta, delta, m, pi, pj)
    for j in range(y.shape[0]):
        jmul(tmp[1], f[j], delta, m, pi, pj)
        jlin(out[j], 1.0, y[j], sign_, tmp[1], 0.0)
        jlin(out[j], 1.0, out[j], 0.5 * fdot[j], d2, 0.0)


@njit
def _jump(y, p, pja, inv_tdl, s_old, s_new, s_n, cfg, fb, filters, nf, m, pi, pj, tmp, js):
    """Carry the jets of y across a switch at the located time (in place)."""
    f, scratch, fp, fm, yt, g, gd, delta, t3 = js[0], js[1], js[2], js[3], js[4], js[5, 0], js[5, 1], js[5, 2], js[5, 3]
    jet_rhs(y, p, pja, inv_tdl, s_old, cfg, fb, filters, nf, m, pi, pj, tmp, f)
    fdot = _flow_rate_of_change(y, p, pja, inv_tdl, s_old, cfg, fb, filters, nf, m, pi, pj, tmp, f, scratch, fp, fm)
    _event_function(y, p, pja, s_old, s_n, g)
    g[0] = 0.0  # the event is located at this instant
    # g is linear in y, so its rate is the same combination of f
    _event_function(f, p, pja, s_old, s_n, gd)
    if s_old == 0.0:
        gd[0] -= (p[T_S] if p[T_C] <= p[T_S] else 0.0)
        if p[T_C] > p[T_S]:
            jlin(gd, 1.0, gd, -1.0, pja[ALPHA_T_C], 0.0)
    gdd = 0.0
    if s_old != 0.0:
        gdd = s_old * fdot[BETA_DOT]
    else:
        gdd = -s_n * (p[K_T] * fdot[I_M] - fdot[T_D])
    jdiv(delta, g, gd, m, pi, pj, t3)
    jlin(delta, -1.0, delta, 0.0, delta, 0.0)
    # second iteration: delta = -(g + 1/2 gdd delta^2)/gd
    jmul(t3, delta, delta, m, pi, pj)
    jlin(t3, 1.0, g, 0.5 * gdd, t3, 0.0)
    jdiv(delta, t3, gd, m, pi, pj, tmp[9])
    jlin(delta, -1.0, delta, 0.0, delta, 0.0)
    delta[0] = 0.0
    _shift(y, f, fdot, delta, 1.0, m, pi, pj, tmp, yt)
    # reset map
    if s_new == 0.0:
        jconst(yt[BETA_DOT], 0.0)
    else:
        yt[BETA_DOT, 0] = 0.0
    jet_rhs(yt, p, pja, inv_tdl, s_new, cfg, fb, filters, nf, m, pi, pj, tmp, f)
    fdot = _flow_rate_of_change(yt, p, pja, inv_tdl, s_new, cfg, fb, filters, nf, m, pi, pj, tmp, f, scratch, fp,
                                fm)
    _shift(yt, f, fdot, delta, -1.0, m, pi, pj, tmp, y)
    if s_new == 0.0:
        jconst(y[BETA_DOT], 0.0)
    else:
        y[BETA_DOT, 0] = 0.0


@njit
def jet_partial_step(u, h, jac, minv, mwork, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, work,
                     out):
    """engine.integrate.partial_step on jets."""
    hs = h / SUBSTEPS
    invert_stage_matrix(jac, hs, mwork, minv)
    buf = work[8]
    jet_step(u, hs, minv, jac, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, work, out)
    for _ in range(SUBSTEPS - 1):
        buf[:, :] = out
        jet_step(buf, hs, minv, jac, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, work, out)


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
def run_jets(p, alphas, cfg, derivative_on_error, fb_rel, filters, n_steps, dt, t_end, max_events, out_every, dt_out,
             order, rec):
    """Integrate one sample in jets; record [t, value and jets of I_M, beta, beta_dot, T_D, V_M].

    rec: (n_out, 1 + 5*K) float array, every out_every-th grid point or, with out_every = 0, at
    t = j*dt_out (engine.integrate.dense_state on every jet component). alphas: codes of the
    differentiated parameters.
    Returns the number of events (or -1 when it stopped at max_events or a non-finite state).
    """
    m = alphas.shape[0]
    npair = m * (m + 1) // 2 if order == 2 else 0
    pi = np.empty(npair, dtype=np.int64)
    pj = np.empty(npair, dtype=np.int64)
    q = 0
    for i in range(m):
        for j in range(i, m):
            if order == 2:
                pi[q] = i
                pj[q] = j
                q += 1
    kk = 1 + m + npair
    nf = filters.shape[0]
    fb = N_BASE + fb_rel if (fb_rel >= 0 and p[K_S] != 0.0) else -1
    ny = N_BASE + FILTER_STRIDE * nf + (1 if cfg[CFG_DN] < math.inf else 0)  # + the derivative filter
    pja = np.zeros((3, kk))
    pja[ALPHA_K_V, 0] = p[K_V]
    pja[ALPHA_T_C, 0] = p[T_C]
    pja[ALPHA_T_DL, 0] = p[T_DL]
    for i in range(m):
        pja[alphas[i], 1 + i] = 1.0
    tmp = np.zeros((N_TMP, kk))
    inv_tdl = np.zeros(kk)
    one = np.zeros(kk)
    one[0] = 1.0
    jdiv(inv_tdl, one, pja[ALPHA_T_DL], m, pi, pj, tmp[0])
    y = np.zeros((ny, kk))
    y_new = np.zeros((ny, kk))
    work = np.zeros((9, ny, kk))
    js = np.zeros((6, ny, kk))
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
    # exact stuck intervals (engine.integrate.simulate_sample), with the K_V jets' block flow
    kdir = -1
    for i in range(m):
        if alphas[i] == ALPHA_K_V:
            kdir = i
    n1 = ny + 1
    gens = np.zeros((N_STUCK_SLOTS, n1, n1))
    lads = np.empty((N_STUCK_SLOTS, MAX_LEVELS, n1, n1))
    levels = np.full(N_STUCK_SLOTS, UNBUILT, dtype=np.int64)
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
    rejected = 0
    y[I_M, 0] = initial_current(p, cfg, derivative_on_error)
    s = 0.0
    n0 = p[K_T] * y[I_M, 0] - y[T_D, 0]
    if abs(n0) > max(p[T_S], p[T_C]):
        s = sign(n0)
    f = js[0]
    jet_rhs(y, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)
    _record_jets(rec, 0, 0.0, y, tmp[10], kk)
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
        if double_step_due(double_ok, double_on, s, h_left, grade_h, k, n_steps, vals, p_ext, dt):
            double_ok = False
            mode, side0 = step_mode(vals, p, s, cfg, fb)
            band_now = armed_band(vals, s, cfg[CFG_BAND])
            if double_mode_ok(mode):
                if not double_built[mode]:
                    invert_stage_matrix(jacs[mode], 2.0 * dt, mwork, minv_double[mode])
                    double_built[mode] = True
                jet_step(y, 2.0 * dt, minv_double[mode], jacs[mode], p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj,
                         tmp, work, y_new)
                for j in range(ny):
                    vals_new[j] = y_new[j, 0]
                err = step_error(work[:4, :, 0], minv_double[mode], 2.0 * dt, vals, vals_new, cfg, fb, comb, False)
                if (err <= DOUBLE_ERR_MAX and not switched(vals_new, p_ext, s, band_now)
                        and not (limits_on and event_switched(vals_new, p_ext, s, band_now, cfg, fb, side0))):
                    double_ok = err < DOUBLE_ERR_MAX
                    err_cap = math.inf
                    if not math.isfinite(y_new[BETA, 0]):
                        return -1
                    jet_rhs(y, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f0)
                    jet_rhs(y_new, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f1)
                    j_hi = j_out
                    if dense:
                        while j_hi < rec.shape[0] and j_hi * dt_out <= t + 2.0 * dt + 1e-9 * dt:
                            j_hi += 1
                    elif (k + 1) % out_every == 0:
                        j_hi = j_out + 1  # the grid point inside the step
                    for jo in range(j_out, j_hi):
                        tau = min(max(jo * dt_out - t, 0.0), 2.0 * dt) if dense else dt
                        for q in range(kk):
                            dense_state(y[:, q], y_new[:, q], f0[:, q], f1[:, q], tau, 2.0 * dt, yd[:, q])
                        jet_rhs(yd, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)  # V_M into tmp[10]
                        if dense:
                            _record_jets(rec, jo, jo * dt_out, yd, tmp[10], kk)
                        else:
                            _record_jets(rec, (k + 1) // out_every, (k + 1) * dt, yd, tmp[10], kk)
                    if dense:
                        j_out = j_hi
                    t += 2.0 * dt
                    y[:, :] = y_new
                    if not dense and (k + 2) % out_every == 0:
                        jet_rhs(y, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)  # leaves V_M in tmp[10]
                        _record_jets(rec, (k + 2) // out_every, min((k + 2) * dt, t_end), y, tmp[10], kk)
                    k += 2
                    continue
        while h_left > 0.0:
            for j in range(ny):
                vals[j] = y[j, 0]
            mode, side0 = step_mode(vals, p, s, cfg, fb)
            band_now = armed_band(vals, s, cfg[CFG_BAND])
            slot = -1
            if s == 0.0:
                slot = stuck_slot(mode, side0)
                if build_stuck_flow(slot, jacs[mode], vals, p_ext, cfg, fb, filters, nf, dt, fscr, gens, lads, levels,
                                    lwork):
                    if kdir >= 0 and _k_v_generator(p, cfg, mode, fb, filters, nf, gen_k):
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
                h_try, on_grid, whole = step_plan(min(dahl_step_cap(vals, p_ext, s, dt), err_cap), grade_h, grade_i,
                                                  grade_n, h_left, dt)
                if on_grid:
                    minv_used = minvs[mode]
                else:
                    invert_stage_matrix(jacs[mode], h_try, mwork, minv_part)
                    minv_used = minv_part
                jet_step(y, h_try, minv_used, jacs[mode], p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp,
                         work, y_new)
                for j in range(ny):
                    vals_new[j] = y_new[j, 0]
                if controlled:
                    # engine.integrate.simulate_sample's error control, on the values
                    err = step_error(work[:4, :, 0], minv_used, h_try, vals, vals_new, cfg, fb, comb, k == 0)
                    err_cap, err_level = next_step_cap(h_try, err, dt)
                    double_ok = h_try == dt and err < DOUBLE_BELOW
                    if err > 1.0 and h_try > ERR_STEP_FLOOR * dt:
                        rejected += 1
                        if rejected >= max_events:
                            return -1
                        continue
            # engine.integrate.simulate_sample's event tests and searches, on the values
            event = switched(vals_new, p_ext, s, band_now)
            lside = MOTION
            if limits_on and not event:
                lside = side0
                if not event_switched(vals_new, p_ext, s, band_now, cfg, fb, lside):
                    lside = MOTION
            if not event and lside == MOTION:
                h = h_try
                h_left, grade_h, grade_i = after_accept(h, whole, h_left, grade_h, grade_i)
            elif slot >= 0:
                # located on the values with the float engine's search, then the jets carried there
                h = locate_stuck_event(vals, h_try, event_margin(vals_new, p_ext, s, band_now, cfg, fb, lside), p_ext,
                                       band_now, cfg, fb, lside, lads[slot], levels[slot], gens[slot], dt, fw, probe,
                                       yt, vals_new)
                _jet_stuck_flow(y, h, dt, lads[slot], levels[slot], gens[slot], blads[slot], blevels[slot],
                                bgens[slot], kdir, m, pi, pj, fw, bw, y_new)
                h_left, grade_h, grade_i, grade_next, grade_n = after_switch(h, h_left, lside)
                if lside != MOTION:
                    lim_events += 1
                    if lim_events >= max_events:
                        return -1
            else:
                # located on the values with the float engine's search, then the jets carried there
                h = locate_switch(vals, h_try, event_margin(vals_new, p_ext, s, band_now, cfg, fb, lside), p_ext, s,
                                  band_now, cfg, fb, filters, nf, jacs[mode], fminvs, mwork, fwork, fys, fscr, fbuf,
                                  vals_new, lside, f0v, f1v, yt, probe)
                jet_partial_step(y, h, jacs[mode], minv_part, mwork, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj,
                                 tmp, work, y_new)
                h_left, grade_h, grade_i, grade_next, grade_n = after_switch(h, h_left, lside)
                if lside != MOTION:
                    lim_events += 1
                    if lim_events >= max_events:
                        return -1
            if mode >= MODE_SLIP_ILIM:
                # engine.integrate.current_at_limit: I_M's exact solution at the limit; its
                # jets decay with it (the limit itself depends on no alpha)
                i_new = current_at_limit(vals[I_M], h, p_ext, cfg, side0)
                decay = math.exp(-p[R_M] * h / p[L_M])
                for q in range(kk):
                    y_new[I_M, q] = y[I_M, q] * decay
                y_new[I_M, 0] = i_new
            if dense:
                rates = False  # engine.integrate.simulate_sample's: once per step
                while j_out < rec.shape[0] and j_out * dt_out <= t + h + 1e-9 * dt:
                    tau = min(max(j_out * dt_out - t, 0.0), h)
                    if slot >= 0:
                        _jet_stuck_flow(y, tau, dt, lads[slot], levels[slot], gens[slot], blads[slot], blevels[slot],
                                        bgens[slot], kdir, m, pi, pj, fw, bw, yd)
                    else:
                        if not rates:
                            jet_rhs(y, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f0)
                            jet_rhs(y_new, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f1)
                            rates = True
                        for q in range(kk):
                            dense_state(y[:, q], y_new[:, q], f0[:, q], f1[:, q], tau, h, yd[:, q])
                    jet_rhs(yd, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)  # V_M into tmp[10]
                    _record_jets(rec, j_out, j_out * dt_out, yd, tmp[10], kk)
                    j_out += 1
            t += h
            y[:, :] = y_new
            if event and band_now > 0.0 and abs(p[K_T] * y[I_M, 0] - y[T_D, 0]) > max(p[T_S], p[T_C]):
                event = False  # into the band but not held: no switch, the flow goes on
            if event:
                events += 1
                n_t = p[K_T] * y[I_M, 0] - y[T_D, 0]
                s_new = mode_after_switch(s, n_t, max(p[T_S], p[T_C]))
                _jump(y, p, pja, inv_tdl, s, s_new, sign(n_t), cfg, fb, filters, nf, m, pi, pj, tmp, js)
                s = s_new
                if events >= max_events:
                    return -1
        if not math.isfinite(y[BETA, 0]):
            return -1
        if not dense and (k + 1) % out_every == 0:
            jet_rhs(y, p, pja, inv_tdl, s, cfg, fb, filters, nf, m, pi, pj, tmp, f)  # leaves V_M in tmp[10]
            _record_jets(rec, (k + 1) // out_every, min((k + 1) * dt, t_end), y, tmp[10], kk)
        k += 1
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
    alphas = np.array([SENSITIVITY_PARAMS.index(a) for a in params], dtype=np.int64)
    out_every, n_out = output_grid(opts, dt_out_s)
    m = len(params)
    pairs = [(i, j) for i in range(m) for j in range(i, m)] if order == 2 else []
    kk = 1 + m + len(pairs)
    rec = np.full((n_out, 1 + 5 * kk), np.nan)
    table = np.array([getattr(p, n) for n in PARAMETER_NAMES], dtype=np.float64)
    run_jets(table, alphas, pack_options(opts), opts.derivative == "error", fb_rel, codes, opts.n_steps, opts.dt_s,
             opts.t_end_s, opts.max_events, out_every, float(dt_out_s), order, rec)
    value_cols = ["I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V"]
    states = list(STATE_NAMES) + ["V_M"]
    data = {"t_s": rec[:, 0]}
    for st_i, st in enumerate(states):
        base = 1 + st_i * kk
        data[value_cols[st_i]] = rec[:, base]
    for st_i, st in enumerate(states):
        base = 1 + st_i * kk
        for i, a in enumerate(params):
            data[f"d{st}_d{a}"] = rec[:, base + 1 + i]
        for q, (i, j) in enumerate(pairs):
            data[f"d2{st}_d{params[i]}_d{params[j]}"] = rec[:, base + 1 + m + q]
    return pd.DataFrame(data)
