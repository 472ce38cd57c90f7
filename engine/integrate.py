"""The fast batch integrator: ETDRK4 with the electrical part exact, events inside steps.

Per sample, the augmented state y = [I_M, beta, beta_dot, T_D, z, filters...] is
advanced on a fixed grid of step h = dt_s by Cox-Matthews ETDRK4: the stiff linear
terms -R_M/L_M*I_M (and the same term of each filter's dI_M) are integrated exactly,
so h is set by the mechanics, not by L_M/R_M. When a step crosses a switching surface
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
from engine._layout import (BETA, BETA_DOT, CFG_DIV, CFG_Q, CFG_R, CFG_STEP, FILTER_STRIDE, I_M, K_S, L_M,
                            N_BASE, N_METRICS, R_M, ST_DIVERGED, ST_EVENT_LIMIT, ST_NONFINITE, Z)
from engine.control import command_voltage, initial_current, integrator_rate, limit_voltage
from engine.metrics import ACC_SIZE, metrics_finish, metrics_start, metrics_stick, metrics_update
from engine.plant import holding_limit, holding_torque, plant_rhs
from engine.sensitivity import filter_rhs

# ETD coefficient slots
C_E, C_E2, C_Q, C_F1, C_F2, C_F3 = range(6)
N_COEF = 6
# trajectory record columns before the filter states
REC_BASE = ("t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V")


@njit
def phi_functions(z):
    """(e^z, phi1, phi2, phi3) of z <= 0; series near 0, where the closed forms cancel."""
    if abs(z) < 1.0:
        p1 = 0.0
        p2 = 0.0
        p3 = 0.0
        term = 1.0  # z^j / j!
        for j in range(25):
            p1 += term / (j + 1)
            p2 += term / ((j + 1) * (j + 2))
            p3 += term / ((j + 1) * (j + 2) * (j + 3))
            term *= z / (j + 1)
        return math.exp(z), p1, p2, p3
    e = math.exp(z)
    p1 = (e - 1.0) / z
    p2 = (p1 - 1.0) / z
    p3 = (p2 - 0.5) / z
    return e, p1, p2, p3


@njit
def etd_coefficients(lam, h, c):
    """ETDRK4 weights for a component with linear rate ``lam`` (1/s) and step h (s)."""
    e, p1, p2, p3 = phi_functions(lam * h)
    e2, q1, _, _ = phi_functions(0.5 * lam * h)
    c[C_E] = e
    c[C_E2] = e2
    c[C_Q] = 0.5 * h * q1
    c[C_F1] = h * (p1 - 3.0 * p2 + 4.0 * p3)
    c[C_F2] = 2.0 * h * (p2 - 2.0 * p3)
    c[C_F3] = h * (4.0 * p3 - p2)


@njit
def is_stiff(j):
    return j == I_M or (j >= N_BASE and (j - N_BASE) % FILTER_STRIDE == 0)


@njit
def closed_loop_rhs(y, p, s, cfg, fb, filters, nf, out):
    """Non-stiff part of d/dt y into out; returns the applied voltage V_M."""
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
def etd_step(u, c, h, p, s, cfg, fb, filters, nf, work, out):
    """One ETDRK4 step of size h from u into out. ``work`` is (8, len(u)) scratch (rows 0-6 used)."""
    n = u.shape[0]
    nu, na, nb, nc, a, b, cc = work[0], work[1], work[2], work[3], work[4], work[5], work[6]
    hh = 0.5 * h
    closed_loop_rhs(u, p, s, cfg, fb, filters, nf, nu)
    for j in range(n):
        if is_stiff(j):
            a[j] = c[C_E2] * u[j] + c[C_Q] * nu[j]
        else:
            a[j] = u[j] + hh * nu[j]
    closed_loop_rhs(a, p, s, cfg, fb, filters, nf, na)
    for j in range(n):
        if is_stiff(j):
            b[j] = c[C_E2] * u[j] + c[C_Q] * na[j]
        else:
            b[j] = u[j] + hh * na[j]
    closed_loop_rhs(b, p, s, cfg, fb, filters, nf, nb)
    for j in range(n):
        if is_stiff(j):
            cc[j] = c[C_E2] * a[j] + c[C_Q] * (2.0 * nb[j] - nu[j])
        else:
            cc[j] = u[j] + h * nb[j]
    closed_loop_rhs(cc, p, s, cfg, fb, filters, nf, nc)
    h6 = h / 6.0
    h3 = h / 3.0
    for j in range(n):
        if is_stiff(j):
            out[j] = c[C_E] * u[j] + c[C_F1] * nu[j] + c[C_F2] * (na[j] + nb[j]) + c[C_F3] * nc[j]
        else:
            out[j] = u[j] + h6 * (nu[j] + nc[j]) + h3 * (na[j] + nb[j])


#: A partial step next to a switch is taken as this many equal sub-steps. The switch
#: time depends on the parameters, and the step map's derivative with respect to its
#: own length is only second-order accurate in the stiff current (ETDRK4's stiff order
#: reduction); sub-steps make that error 4^2 smaller at the cost of a few steps per event.
SUBSTEPS = 4


@njit
def partial_step(u, h, lam, c, p, s, cfg, fb, filters, nf, work, out):
    """A step of length h (not the grid step) taken as SUBSTEPS ETDRK4 sub-steps."""
    hs = h / SUBSTEPS
    etd_coefficients(lam, hs, c)
    buf = work[7]
    etd_step(u, c, hs, p, s, cfg, fb, filters, nf, work, out)
    for _ in range(SUBSTEPS - 1):
        buf[:] = out
        etd_step(buf, c, hs, p, s, cfg, fb, filters, nf, work, out)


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
def locate_switch(u, h, g_hi, p, s, cfg, fb, filters, nf, lam, c, work, out):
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
        partial_step(u, t, lam, c, p, s, cfg, fb, filters, nf, work, out)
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
        partial_step(u, hi, lam, c, p, s, cfg, fb, filters, nf, work, out)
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
    work = np.zeros((8, ny))
    c_full = np.zeros(N_COEF)
    c_part = np.zeros(N_COEF)
    acc = np.zeros(ACC_SIZE)
    lam = -p[R_M] / p[L_M]
    etd_coefficients(lam, dt, c_full)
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
    for k in range(n_steps):
        h_left = dt if k < n_steps - 1 else t_end - (n_steps - 1) * dt
        while h_left > 0.0:
            if h_left == dt:
                etd_step(y, c_full, h_left, p, s, cfg, fb, filters, nf, work, y_new)
            else:
                partial_step(y, h_left, lam, c_part, p, s, cfg, fb, filters, nf, work, y_new)
            if not switched(y_new, p, s):
                h = h_left
                h_left = 0.0
                event = False
            else:
                h = locate_switch(y, h_left, switching_margin(y_new, p, s), p, s, cfg, fb, filters, nf,
                                  lam, c_part, work, y_new)
                h_left = h_left - h if h < h_left else 0.0
                event = True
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
