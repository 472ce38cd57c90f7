"""The fast batch integrator: a linearly implicit Rosenbrock-W method, events inside steps.

Per sample, the augmented state y = [I_M, beta, beta_dot, T_D, z, filters...] is
advanced on a fixed grid of step h = dt_s by ROS34PW2, whose stage matrix
(I - gamma*h*A)^-1 is built once per sample and mode from the closed loop's linear
part A: the stiff electrical pole -R_M/L_M and its 1/L_M coupling to the controller
are treated implicitly, so h is set by the mechanics, not by L_M/R_M. When a step crosses a switching surface
(beta_dot = 0 while slipping; |K_T*I_M - T_D| = T_S_eff while stuck) the crossing is
located by Illinois regula falsi on the integrator's own step map, the step is split
there, the mode changes, and the rest of the step is taken in the new mode: the grid
stays aligned and no switching instant is rounded to it.

The batch kernel runs samples in a ``prange``; each sample is independent, so the
result of a sample does not depend on batch size, chunking or thread count.
"""

from __future__ import annotations

import math

import numpy as np

from engine._jit import njit, pjit, prange
from engine._layout import (ALPHA_K_V, BETA, BETA_DOT, CFG_AW, CFG_DIV, CFG_Q, CFG_R, CFG_STEP, CFG_VLIM,
                            FILTER_STRIDE, I_M, J_A, K_BEMF, K_S, K_T, K_V, KD, KI, KP, L_M, N_BASE, N_METRICS,
                            R_M, ST_DIVERGED, ST_EVENT_LIMIT, ST_NONFINITE, T_D, Z)
from engine.control import command_voltage, initial_current, integrator_rate, limit_voltage
from engine.metrics import ACC_SIZE, metrics_finish, metrics_start, metrics_stick, metrics_update
from engine.plant import holding_limit, holding_torque, plant_rhs
from engine.sensitivity import filter_rhs

# trajectory record columns before the filter states
REC_BASE = ("t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V")

# ROS34PW2 (Rang & Angermann 2005): a 4-stage, third-order, L-stable, stiffly accurate
# Rosenbrock-W method. "W": it keeps its order with any matrix in place of the
# Jacobian, so the matrix can be the constant linear part of the closed loop
# (precomputed once per sample and mode) while the Dahl terms stay explicit.
ROS_GAMMA = 0.435866521508459
ROS_A21 = 0.871733043016918
ROS_A31 = 0.844570600153694
ROS_A32 = -0.11299064236397981
ROS_G21 = -0.871733043016918
ROS_G31 = -0.903380570130441
ROS_G32 = 0.054180672388095
ROS_G41 = 0.242123807060953
ROS_G42 = -1.223250583904515
ROS_G43 = 0.545260255335102
ROS_B1 = 0.242123807060953
ROS_B2 = -1.223250583904515
ROS_B3 = 1.545260255335102
ROS_B4 = 0.435866521508459

# linear-part modes: slipping or stuck, voltage free or limited
MODE_SLIP, MODE_STICK, MODE_SLIP_SAT, MODE_STICK_SAT = range(4)
N_MODES = 4


@njit
def closed_loop_rhs(y, p, s, cfg, fb, filters, nf, out):
    """d/dt y into out; returns the applied voltage V_M."""
    v_cmd = command_voltage(y, p, cfg, fb)
    v = limit_voltage(v_cmd, cfg)
    plant_rhs(y, p, s, v, out)
    out[Z] = integrator_rate(y, p, cfg, v, v_cmd)
    for k in range(nf):
        filter_rhs(y, p, s, filters[k], N_BASE + FILTER_STRIDE * k, out)
    return v


@njit
def applied_voltage(y, p, cfg, fb):
    return limit_voltage(command_voltage(y, p, cfg, fb), cfg)


@njit
def linear_part(p, cfg, mode, fb, filters, nf, out):
    """The closed loop's linear terms as a matrix (the W-method's "Jacobian").

    Everything but the Dahl law and the filters' Dahl rows, which depend on the state
    and stay explicit: the stiff electrical pole and its coupling to the controller
    (the 1/L_M terms) are all here, which is what lets the step ignore L_M/R_M.
    """
    out[:, :] = 0.0
    inv_l = 1.0 / p[L_M]
    stuck = mode == MODE_STICK or mode == MODE_STICK_SAT
    saturated = mode == MODE_SLIP_SAT or mode == MODE_STICK_SAT
    out[I_M, I_M] = -p[R_M] * inv_l
    out[I_M, BETA_DOT] = -p[K_BEMF] * inv_l
    # dV_cmd/dy
    dv_b = -p[KP]
    dv_w = -p[KD]
    dv_z = p[KI]
    if not saturated:
        out[I_M, BETA] += dv_b * inv_l
        out[I_M, BETA_DOT] += dv_w * inv_l
        out[I_M, Z] += dv_z * inv_l
        if fb >= 0:
            out[I_M, fb] -= p[K_S] * inv_l
    out[Z, BETA] = -1.0
    if saturated and p[KI] > 0.0:
        # back-calculation: dz/dt gains -(dV_cmd/dy)/(Ki*T_t)
        c = -1.0 / (p[KI] * cfg[CFG_AW])
        out[Z, BETA] += c * dv_b
        out[Z, BETA_DOT] += c * dv_w
        out[Z, Z] += c * dv_z
        if fb >= 0:
            out[Z, fb] -= c * p[K_S]
    if not stuck:
        out[BETA, BETA_DOT] = 1.0
        out[BETA_DOT, I_M] = p[K_T] / p[J_A]
        out[BETA_DOT, BETA_DOT] = -p[K_V] / p[J_A]
        out[BETA_DOT, T_D] = -1.0 / p[J_A]
    for k in range(nf):
        b = N_BASE + FILTER_STRIDE * k
        out[b, b] = -p[R_M] * inv_l
        out[b, b + 2] = -p[K_BEMF] * inv_l
        out[b + 1, b + 2] = 1.0
        out[b + 2, b] = p[K_T] / p[J_A]
        out[b + 2, b + 2] = -p[K_V] / p[J_A]
        out[b + 2, b + 3] = -1.0 / p[J_A]
        if filters[k] == ALPHA_K_V and not stuck:
            out[b + 2, BETA_DOT] = -1.0 / p[J_A]


@njit
def invert_stage_matrix(jac, h, work, out):
    """out = (I - gamma*h*jac)^-1 by Gauss-Jordan with partial pivoting; work: (n, n)."""
    n = jac.shape[0]
    gh = ROS_GAMMA * h
    for i in range(n):
        for j in range(n):
            work[i, j] = -gh * jac[i, j]
            out[i, j] = 0.0
        work[i, i] += 1.0
        out[i, i] = 1.0
    for col in range(n):
        piv = col
        best = abs(work[col, col])
        for r in range(col + 1, n):
            if abs(work[r, col]) > best:
                best = abs(work[r, col])
                piv = r
        if piv != col:
            for j in range(n):
                work[col, j], work[piv, j] = work[piv, j], work[col, j]
                out[col, j], out[piv, j] = out[piv, j], out[col, j]
        d = 1.0 / work[col, col]
        for j in range(n):
            work[col, j] *= d
            out[col, j] *= d
        for r in range(n):
            if r != col:
                f = work[r, col]
                if f != 0.0:
                    for j in range(n):
                        work[r, j] -= f * work[col, j]
                        out[r, j] -= f * out[col, j]


@njit
def _solve_stage(minv, jac, h, f, g, rhs, out):
    """out = minv @ (h*f + h*jac@g), the W-method's stage solve."""
    n = f.shape[0]
    for i in range(n):
        acc = f[i]
        for j in range(n):
            acc += jac[i, j] * g[j]
        rhs[i] = h * acc
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += minv[i, j] * rhs[j]
        out[i] = acc


@njit
def ros_step(u, h, minv, jac, p, s, cfg, fb, filters, nf, work, out):
    """One ROS34PW2 step of size h from u into out. ``work``: (9, len(u)) scratch, rows 0-7 used."""
    n = u.shape[0]
    k1, k2, k3, k4, ys, g, f, rhs = work[0], work[1], work[2], work[3], work[4], work[5], work[6], work[7]
    closed_loop_rhs(u, p, s, cfg, fb, filters, nf, f)
    for j in range(n):
        g[j] = 0.0
    _solve_stage(minv, jac, h, f, g, rhs, k1)
    for j in range(n):
        ys[j] = u[j] + ROS_A21 * k1[j]
        g[j] = ROS_G21 * k1[j]
    closed_loop_rhs(ys, p, s, cfg, fb, filters, nf, f)
    _solve_stage(minv, jac, h, f, g, rhs, k2)
    for j in range(n):
        ys[j] = u[j] + ROS_A31 * k1[j] + ROS_A32 * k2[j]
        g[j] = ROS_G31 * k1[j] + ROS_G32 * k2[j]
    closed_loop_rhs(ys, p, s, cfg, fb, filters, nf, f)
    _solve_stage(minv, jac, h, f, g, rhs, k3)
    for j in range(n):
        ys[j] = u[j] + k3[j]
        g[j] = ROS_G41 * k1[j] + ROS_G42 * k2[j] + ROS_G43 * k3[j]
    closed_loop_rhs(ys, p, s, cfg, fb, filters, nf, f)
    _solve_stage(minv, jac, h, f, g, rhs, k4)
    for j in range(n):
        out[j] = u[j] + ROS_B1 * k1[j] + ROS_B2 * k2[j] + ROS_B3 * k3[j] + ROS_B4 * k4[j]


#: A partial step next to a switch is taken as this many equal sub-steps: the switch
#: time depends on the parameters, and sub-steps shrink the local error of the two
#: partial steps around it (this matters for the sensitivities across the switch).
SUBSTEPS = 4


@njit
def partial_step(u, h, jac, minv, mwork, p, s, cfg, fb, filters, nf, work, out):
    """A step of length h (not the grid step) taken as SUBSTEPS sub-steps."""
    hs = h / SUBSTEPS
    invert_stage_matrix(jac, hs, mwork, minv)
    buf = work[8]
    ros_step(u, hs, minv, jac, p, s, cfg, fb, filters, nf, work, out)
    for _ in range(SUBSTEPS - 1):
        buf[:] = out
        ros_step(buf, hs, minv, jac, p, s, cfg, fb, filters, nf, work, out)


#: After a switch, the rest of the step and the whole next step are taken in this many
#: geometrically growing sub-steps (ratio 2, the first 1/255 of the segment): the
#: electrical transient that a switch starts (time constant L_M/R_M, far below the
#: step) is then resolved instead of only damped, so the sensitivities of the current
#: are right just after the switch too. The sizes are smooth in the switch time.
GRADED_SUBSTEPS = 8


@njit
def graded_size(grade_h, grade_i, h_left):
    """Size of graded sub-step ``grade_i`` of a segment of length grade_h (the last ends it)."""
    if grade_i >= GRADED_SUBSTEPS - 1:
        return h_left
    h = grade_h * (2.0 ** grade_i) / (2.0 ** GRADED_SUBSTEPS - 1.0)
    return h if h < h_left else h_left


@njit
def step_mode(y, p, s, cfg, fb):
    """Which linear part applies from state y: stuck or slipping, voltage limited or not."""
    sat = abs(command_voltage(y, p, cfg, fb)) > cfg[CFG_VLIM]
    if s == 0.0:
        return MODE_STICK_SAT if sat else MODE_STICK
    return MODE_SLIP_SAT if sat else MODE_SLIP


@njit
def switching_margin(y, p, s):
    """>= 0 inside the current mode, < 0 (stuck) or <= 0 (slipping) once it must switch."""
    if s != 0.0:
        return s * y[BETA_DOT]
    return holding_limit(p) - abs(holding_torque(y, p))


@njit
def switched(y, p, s):
    g = switching_margin(y, p, s)
    return g <= 0.0 if s != 0.0 else g < 0.0


@njit
def locate_switch(u, h, g_hi, p, s, cfg, fb, filters, nf, jac, minv, mwork, work, out):
    """Step size in (0, h] at which the step map from u crosses the switching surface.

    Illinois regula falsi on g(step(u, t)); leaves the state at the returned step in out,
    taken on the switched side of the surface so the event cannot be found twice.
    """
    lo = 0.0
    g_lo = switching_margin(u, p, s)
    hi = h
    side = 0
    scale = max(abs(g_lo), abs(g_hi))
    for _ in range(80):
        if g_hi == g_lo:
            t = 0.5 * (lo + hi)
        else:
            t = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
            if not (lo < t < hi):
                t = 0.5 * (lo + hi)
        partial_step(u, t, jac, minv, mwork, p, s, cfg, fb, filters, nf, work, out)
        g = switching_margin(out, p, s)
        if switched(out, p, s):
            hi = t
            g_hi = g
            if side == -1:
                g_lo *= 0.5
            side = -1
        else:
            lo = t
            g_lo = g
            if side == 1:
                g_hi *= 0.5
            side = 1
        if abs(g) <= 1e-14 * scale or hi - lo <= 1e-15 * h + 1e-300:
            break
    if hi != t:
        partial_step(u, hi, jac, minv, mwork, p, s, cfg, fb, filters, nf, work, out)
    return hi


@njit
def sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit
def simulate_sample(p, cfg, derivative_on_error, fb_rel, filters, nf, n_steps, dt, t_end, max_events,
                    rec, out_every, metrics_row):
    """Integrate one sample; write its metrics; return (status code or -1, event count).

    ``fb_rel``: index of the fed-back filter state relative to N_BASE (< 0: none).
    ``rec``: (n_out, n_cols) trajectory record or a (0, 0) array for none.
    """
    fb = N_BASE + fb_rel if (fb_rel >= 0 and p[K_S] != 0.0) else -1
    ny = N_BASE + FILTER_STRIDE * nf
    y = np.zeros(ny)
    y_new = np.zeros(ny)
    work = np.zeros((9, ny))
    acc = np.zeros(ACC_SIZE)
    n_modes = N_MODES if math.isfinite(cfg[CFG_VLIM]) else 2
    jacs = np.zeros((N_MODES, ny, ny))
    minvs = np.zeros((N_MODES, ny, ny))
    mwork = np.zeros((ny, ny))
    minv_part = np.zeros((ny, ny))
    for mode in range(n_modes):
        linear_part(p, cfg, mode, fb, filters, nf, jacs[mode])
        invert_stage_matrix(jacs[mode], dt, mwork, minvs[mode])
    y[I_M] = initial_current(p, cfg, derivative_on_error)
    r = cfg[CFG_STEP]
    q = cfg[CFG_Q]
    rw = cfg[CFG_R]
    s = 0.0
    n_torque = holding_torque(y, p)
    if abs(n_torque) > holding_limit(p):
        s = sign(n_torque)
    v_prev = applied_voltage(y, p, cfg, fb)
    metrics_start(acc, y[BETA], v_prev, y[I_M])
    recording = rec.shape[0] > 0
    if recording:
        _record(rec, 0, 0.0, y, v_prev, nf)
    events = 0
    status = -1
    t = 0.0
    grade_h = 0.0  # > 0: the segment being taken in graded sub-steps after a switch
    grade_i = 0
    grade_next = False
    for k in range(n_steps):
        h_left = dt if k < n_steps - 1 else t_end - (n_steps - 1) * dt
        if grade_next:
            grade_h = h_left
            grade_i = 0
            grade_next = False
        while h_left > 0.0:
            mode = step_mode(y, p, s, cfg, fb)
            if grade_h > 0.0:
                h_try = graded_size(grade_h, grade_i, h_left)
                invert_stage_matrix(jacs[mode], h_try, mwork, minv_part)
                ros_step(y, h_try, minv_part, jacs[mode], p, s, cfg, fb, filters, nf, work, y_new)
            elif h_left == dt:
                h_try = dt
                ros_step(y, dt, minvs[mode], jacs[mode], p, s, cfg, fb, filters, nf, work, y_new)
            else:
                h_try = h_left
                partial_step(y, h_left, jacs[mode], minv_part, mwork, p, s, cfg, fb, filters, nf, work, y_new)
            if not switched(y_new, p, s):
                h = h_try
                h_left = h_left - h if h < h_left else 0.0
                event = False
                if grade_h > 0.0:
                    grade_i += 1
                    if h_left == 0.0:
                        grade_h = 0.0
            else:
                h = locate_switch(y, h_try, switching_margin(y_new, p, s), p, s, cfg, fb, filters, nf,
                                  jacs[mode], minv_part, mwork, work, y_new)
                h_left = h_left - h if h < h_left else 0.0
                event = True
                grade_h = h_left
                grade_i = 0
                grade_next = True
            v_new = applied_voltage(y_new, p, cfg, fb)
            metrics_update(acc, t, h, y[BETA], y_new[BETA], y[BETA_DOT], y_new[BETA_DOT], v_prev, v_new,
                           y_new[I_M], r, q, rw, s == 0.0)
            t += h
            v_prev = v_new
            for j in range(ny):
                y[j] = y_new[j]
            if event:
                events += 1
                if s != 0.0:
                    y[BETA_DOT] = 0.0
                    n_torque = holding_torque(y, p)
                    if abs(n_torque) <= holding_limit(p):
                        s = 0.0
                        metrics_stick(acc)
                    else:
                        s = sign(n_torque)
                else:
                    s = sign(holding_torque(y, p))
                v_prev = applied_voltage(y, p, cfg, fb)
                if events >= max_events:
                    status = ST_EVENT_LIMIT
                    break
        if status >= 0:
            break
        finite = True
        for j in range(ny):
            if not math.isfinite(y[j]):
                finite = False
        if not finite:
            status = ST_NONFINITE
            break
        if abs(y[BETA]) > cfg[CFG_DIV]:
            status = ST_DIVERGED
            break
        if recording and (k + 1) % out_every == 0:
            _record(rec, (k + 1) // out_every, t, y, v_prev, nf)
    if status >= 0:
        for j in range(N_METRICS):
            metrics_row[j] = math.nan
        if recording:
            row = (k + 1) // out_every + 1
            for i in range(row, rec.shape[0]):
                for j in range(rec.shape[1]):
                    rec[i, j] = math.nan
        return status, events
    return metrics_finish(acc, y[BETA], r, metrics_row), events


@njit
def _record(rec, row, t, y, v, nf):
    if row >= rec.shape[0]:
        return
    rec[row, 0] = t
    for j in range(4):
        rec[row, 1 + j] = y[j]
    rec[row, 5] = v
    for j in range(rec.shape[1] - 6):
        rec[row, 6 + j] = y[N_BASE + j] if j < FILTER_STRIDE * nf else math.nan


@pjit
def run_batch(table, cfg, derivative_on_error, fb_rel, filters, always_filters, n_steps, dt, t_end, max_events,
              rec_slot, records, out_every, metrics, status, events):
    """Integrate every row of ``table`` (n, N_PARAMS) in parallel.

    Writes ``metrics`` (n, N_METRICS), ``status`` (n,) int8 and ``events`` (n,) int64.
    ``rec_slot[i]`` >= 0 records sample i's trajectory into ``records[rec_slot[i]]``.
    """
    n = table.shape[0]
    nf_all = filters.shape[0]
    empty = np.zeros((0, 0))
    for i in prange(n):
        p = table[i]
        nf = nf_all if (always_filters or p[K_S] != 0.0) else 0
        rec = records[rec_slot[i]] if rec_slot[i] >= 0 else empty
        st, ev = simulate_sample(p, cfg, derivative_on_error, fb_rel if nf > 0 else -1, filters, nf, n_steps, dt,
                                 t_end, max_events, rec, out_every, metrics[i])
        status[i] = st
        events[i] = ev
