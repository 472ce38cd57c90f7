"""The fast engine against a compiled peer: the same hybrid model on numbalsoda's LSODA.

    python benchmarks/peer_numbalsoda.py [--samples 1000] [--accuracy-samples 20] [--threads 2]
                                         [--reps 3] [--seed 0] [--pct 25]

Issue 13 item 6. The peer is the model of docs/MODEL.md written once more, as a Numba
``cfunc`` right-hand side for ``numbalsoda.lsoda`` (LSODA; numbalsoda wraps a C++ port of
ODEPACK's Fortran LSODA and builds its other solver, dop853, with gfortran), integrated
piecewise between located events in a Numba ``prange`` over samples:

* state [I_M, beta, beta_dot, T_D, z], plus the 4 plant-form filter states of the fed-back
  parameter when K_s != 0 (V_cmd -= K_s*P[feedback_state]), the ideal derivative on the
  rate or on the error (then I_M(0+) = Kd*step/L_M), Dahl friction, Karnopp stick-slip with
  the velocity band ``stick_band_rad_s``;
* each mode's segment is integrated on a grid of ``dt_s`` output points (the reference
  model's ``max_step``), in chunks that start at 4 s after each event and double while no
  event comes (4 s, 8 s, 16 s, ...): every call is a fresh LSODA start, so the chunks
  trade the work integrated past an event against restarts (of 0.25 s to 16 s, 4 s and
  8 s measured fastest, within noise; 2.6x faster than one call to t_end per segment);
* an output point on the switched side (slipping: s*beta_dot <= 0, or <= band once the rate
  has been above the band; stuck: |K_T*I_M - T_D| > max(T_S, T_C)) brackets the event, which
  is located by safeguarded Newton on re-integrations from the bracket's start (the
  derivative of the switching function from the right-hand side), to 1e-10 s;
* overshoot from the segment ends (beta is monotone within a slip segment), the 2 %
  settling time from the last entry into the band (located the same way), the stick count
  (slip -> stick transitions), with the definitions of engine/metrics.py.

Tolerances: ``rtol`` 1e-6, and 1e-4 (the setting issue 13 calls "matched accuracy"), ``atol``
= 0.01*rtol on states scaled by the reference model's typical sizes (numbalsoda takes one
scalar atol, so the integration runs on scaled states; 0.01 is the reference's own
atol/rtol ratio). The options and parameters are read from the package when it runs
(``SimOptions()``, ``load_preset()``); a default with a voltage or current limit or a
derivative filter, which the peer does not implement, stops it with exit code 3.

Timing: CPU time (``time.process_time``, all threads) of each batch of paired runs (every
sample at K_s = 0 and at the preset's K_s), after a warm-up that compiles both sides,
interleaved engine / peer, ``--reps`` repetitions; the ratio is the median of the
per-repetition ratios. Accuracy: the first ``--accuracy-samples`` samples, both gains,
against ``engine.reference.reference_run`` (Radau, rtol 1e-10), for the engine and for each
peer setting. Exit code 2 when numbalsoda is not installed.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

#: the issue's bar: the peer at rtol 1e-6 costs at least this many times the engine's CPU
BAR_RATIO = 4.0
#: absolute tolerance per unit rtol, on states scaled by their typical sizes
ATOL_PER_RTOL = 0.01
#: first chunk after an event, s (each chunk without an event doubles the next one)
CHUNK0_S = 4.0
#: event and crossing times are located to this, s
XTOL_S = 1e-10
#: numbalsoda's per-output-interval step limit
MXSTEP = 100000
PEER_RTOLS = (1e-6, 1e-4)
COMPARED = ("overshoot_pct", "settling_time_2pct_s", "stick_count")
INSTALL_HINT = "numbalsoda is not installed: pip install '.[peers]' (it builds from source: needs apt-get install gfortran)"

# data vector of the right-hand side (the cfunc's last argument); parameter slots first
PEER_PARAMS = ("K_V", "T_C", "T_DL", "T_S", "sigma", "R_M", "L_M", "K_BEMF", "K_T", "J_A", "Kp", "Ki", "Kd",
               "K_s", "n_D")
(D_KV, D_TC, D_TDL, D_TS, D_SIGMA, D_RM, D_LM, D_KB, D_KT, D_JA, D_KP, D_KI, D_KD, D_KS, D_ND,
 D_S, D_R, D_FBP, D_FBS, D_HASP, D_INVL, D_INVJ, D_INVTDL) = range(23)
D_SC = 23  # 9 state scales
D_ISC = 32  # their inverses
D_SIZE = 41
# metric columns of the peer kernel's output
O_OVERSHOOT, O_TS2, O_STICKS, O_EVENTS = range(4)
N_OUT = 4
STATUS_NAMES = ("ok", "unsettled_2pct", "unsettled", "diverged", "nonfinite", "event_limit")


# ------------------------------------------------------------------ pure-Python helpers

def unsupported_options(opts) -> list[str]:
    """The options of ``opts`` that select model features the peer does not implement."""
    out = []
    for name in ("v_limit_V", "i_limit_A", "derivative_filter_N"):
        v = getattr(opts, name, math.inf)
        if math.isfinite(v):
            out.append(f"{name}={v:g}")
    if getattr(opts, "plant_sensitivities", ()):
        out.append(f"plant_sensitivities={opts.plant_sensitivities}")  # extra filters: not fed back, no metric
    return out


def abs_error(a: float, b: float) -> float:
    """|a - b|, 0 when both are NaN (both unsettled), inf when only one is."""
    if math.isnan(a) and math.isnan(b):
        return 0.0
    if math.isnan(a) or math.isnan(b):
        return math.inf
    return abs(a - b)


def accuracy_summary(candidate: list[dict], reference: list[dict]) -> dict:
    """Largest |overshoot error| (pp), largest |2 % settling error| (s), stick-count
    mismatches, of ``candidate`` runs against ``reference`` runs (the same order)."""
    if len(candidate) != len(reference):
        raise ValueError("candidate and reference differ in length")
    os_err = [abs_error(c["overshoot_pct"], r["overshoot_pct"]) for c, r in zip(candidate, reference)]
    ts_err = [abs_error(c["settling_time_2pct_s"], r["settling_time_2pct_s"]) for c, r in zip(candidate, reference)]
    sticks = sum(int(c["stick_count"]) != int(r["stick_count"]) for c, r in zip(candidate, reference))
    return {"max_overshoot_err_pp": max(os_err, default=0.0), "max_settling_err_s": max(ts_err, default=0.0),
            "stick_mismatches": sticks, "runs": len(candidate)}


def format_table(header: list[str], rows: list[list[str]]) -> str:
    """An aligned text table: first column left, the others right."""
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]

    def line(cells):
        return "  ".join(str(c).ljust(w) if j == 0 else str(c).rjust(w) for j, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


def state_scales(p: dict, r: float) -> np.ndarray:
    """Typical sizes of [I_M, beta, beta_dot, T_D, z, P_I, P_beta, P_beta_dot, P_T_D]
    (engine/reference.py's ``scale``): atol is relative to them."""
    r = abs(r)
    i_scale = max(r * p["Kp"] / p["R_M"], p["T_DL"] / p["K_T"], 1.0)
    return np.array([i_scale, r, r, p["T_DL"], r] + [r / p["J_A"]] * 4, dtype=np.float64)


# ------------------------------------------------------------------ the peer (numbalsoda)

def build_peer():
    """Compile the peer; returns run(table, opts, rtol) -> (out (n, N_OUT), status (n,)).

    Raises ImportError when numbalsoda is missing."""
    from numba import cfunc, njit, prange
    from numbalsoda import lsoda, lsoda_sig

    @njit(inline="always")
    def rhs_core(u, du, d):
        """d/dt of the scaled state u (y = u*scale) in mode s = d[D_S], into du."""
        s = d[D_S]
        I = u[0] * d[D_SC]
        b = u[1] * d[D_SC + 1]
        w = u[2] * d[D_SC + 2]
        TD = u[3] * d[D_SC + 3]
        z = u[4] * d[D_SC + 4]
        e = d[D_R] - b
        vc = d[D_KP] * e + d[D_KI] * z - d[D_KD] * w
        has_p = d[D_HASP] != 0.0
        if has_p:
            fbs = int(d[D_FBS])
            vc -= d[D_KS] * u[5 + fbs] * d[D_SC + 5 + fbs]
        du[0] = (vc - d[D_KB] * w - d[D_RM] * I) * d[D_INVL] * d[D_ISC]
        n_d = d[D_ND]
        if s != 0.0:
            a = 1.0 - TD * s * d[D_INVTDL]
            if n_d == 2.0:
                da = a * abs(a)
                dda = 2.0 * abs(a)
            else:
                da = math.copysign(abs(a) ** n_d, a) if a != 0.0 else 0.0
                dda = n_d * abs(a) ** (n_d - 1.0)
            du[1] = w * d[D_ISC + 1]
            du[2] = (d[D_KT] * I - d[D_KV] * w - d[D_TC] * s - TD) * d[D_INVJ] * d[D_ISC + 2]
            du[3] = d[D_SIGMA] * da * w * d[D_ISC + 3]
        else:
            da = 1.0  # a = 1 at s = 0; tau2 carries s anyway
            dda = 0.0
            du[1] = 0.0
            du[2] = 0.0
            du[3] = 0.0
        du[4] = e * d[D_ISC + 4]
        if has_p:
            pi = u[5] * d[D_SC + 5]
            pw = u[7] * d[D_SC + 7]
            pt = u[8] * d[D_SC + 8]
            tau1 = d[D_SIGMA] * da
            tau2 = -d[D_SIGMA] * dda * s * w * d[D_INVTDL]
            dw = (d[D_KT] * pi - d[D_KV] * pw - pt) * d[D_INVJ]
            dtd = tau1 * pw + tau2 * pt
            fbp = d[D_FBP]
            if fbp == 0.0:  # K_V
                dw -= w * d[D_INVJ]
            elif fbp == 1.0:  # T_C
                dw -= s * d[D_INVJ]
            else:  # T_DL
                dtd -= tau2 * TD * d[D_INVTDL]
            du[5] = -(d[D_KB] * pw + d[D_RM] * pi) * d[D_INVL] * d[D_ISC + 5]
            du[6] = pw * d[D_ISC + 6]
            du[7] = dw * d[D_ISC + 7]
            du[8] = dtd * d[D_ISC + 8]

    @cfunc(lsoda_sig)
    def rhs(t, u, du, d):
        rhs_core(u, du, d)

    @njit(inline="always")
    def switching(u, d, kind, level):
        """(g, dg/dt) of a switching function at scaled state u.

        kind 0 (slipping): s*beta_dot - level (level: 0 or the armed band);
        kind 1 (stuck): max(T_S, T_C) - |K_T*I_M - T_D|; kind 2: beta - level."""
        du = np.empty(u.shape[0])
        rhs_core(u, du, d)
        if kind == 0:
            s = d[D_S]
            return s * u[2] * d[D_SC + 2] - level, s * du[2] * d[D_SC + 2]
        if kind == 1:
            n = d[D_KT] * u[0] * d[D_SC] - u[3] * d[D_SC + 3]
            sg = 1.0 if n > 0.0 else (-1.0 if n < 0.0 else 0.0)
            return max(d[D_TS], d[D_TC]) - abs(n), -sg * d[D_KT] * du[0] * d[D_SC]
        return u[1] * d[D_SC + 1] - level, du[1] * d[D_SC + 1]

    @njit
    def advance(ptr, ua, ta, tb, d, rtol, atol):
        """The state at tb integrated from ua at ta (a fresh LSODA start)."""
        if tb <= ta:
            return ua.copy(), True
        te = np.empty(2)
        te[0] = ta
        te[1] = tb
        usol, ok = lsoda(ptr, ua, te, d, rtol, atol, MXSTEP)
        return usol[1].copy(), ok

    @njit
    def locate(ptr, ua, ta, tb, ga, gb, kind, level, d, rtol, atol):
        """(t, u, ok) where the switching function changes sign in (ta, tb], u on the switched
        side (g = 0 counts as switched): safeguarded Newton on re-integrations from (ta, ua);
        ga, gb: its values at ta and tb (gb on the switched side)."""
        lo, hi = ta, tb
        u_hi = ua.copy()
        have_hi = False
        pos_lo = ga > 0.0 if kind == 2 else True  # the unswitched side of kinds 0 and 1 is g > 0
        t = ta + (tb - ta) * ga / (ga - gb) if ga != gb else tb
        if not (lo < t <= hi):
            t = 0.5 * (lo + hi)
        for _ in range(100):
            u, ok = advance(ptr, ua, ta, t, d, rtol, atol)
            if not ok:
                return t, u, False
            g, gp = switching(u, d, kind, level)
            crossed = g == 0.0 or (g > 0.0) != pos_lo
            if crossed:
                hi = t
                u_hi = u
                have_hi = True
            else:
                lo = t
            if hi - lo <= XTOL_S:
                break
            t_new = t - g / gp if gp != 0.0 else 0.5 * (lo + hi)
            if crossed and abs(t_new - t) <= XTOL_S:
                break  # converged, on the switched side
            if not crossed and abs(t_new - t) <= XTOL_S:
                t_new = t + XTOL_S if t_new >= t else t - XTOL_S  # step just across the root
            if not (lo < t_new < hi):
                t_new = 0.5 * (lo + hi)
            t = t_new
        if not have_hi:
            u_hi, ok = advance(ptr, ua, ta, hi, d, rtol, atol)
            return hi, u_hi, ok
        return hi, u_hi, True

    @njit
    def settle_update(ptr, ua, ta, tb, b0, b1, r, d, rtol, atol, ts2):
        """The 2 % settling time after the slip interval [ta, tb] (beta from b0 to b1)."""
        out0 = abs(r - b0) > 0.02 * abs(r)
        out1 = abs(r - b1) > 0.02 * abs(r)
        if out1:
            return math.nan
        if not out0:
            return ts2
        level = r * 1.02 if b0 / r > 1.0 else r * 0.98
        t, _, ok = locate(ptr, ua, ta, tb, b0 - level, b1 - level, 2, level, d, rtol, atol)
        return t if ok else math.nan

    @njit
    def one(ptr, p, r, band, t_end, dt, on_error, fbp, fbs, max_events, div, rtol, atol, out):
        """One run; metrics into out; returns the status code."""
        d = np.zeros(D_SIZE)
        for j in range(15):
            d[j] = p[j]
        has_p = p[D_KS] != 0.0
        n = 9 if has_p else 5
        d[D_R] = r
        d[D_FBP] = fbp
        d[D_FBS] = fbs
        d[D_HASP] = 1.0 if has_p else 0.0
        d[D_INVL] = 1.0 / p[D_LM]
        d[D_INVJ] = 1.0 / p[D_JA]
        d[D_INVTDL] = 1.0 / p[D_TDL]
        ar = abs(r)
        d[D_SC] = max(ar * p[D_KP] / p[D_RM], p[D_TDL] / p[D_KT], 1.0)
        d[D_SC + 1] = ar
        d[D_SC + 2] = ar
        d[D_SC + 3] = p[D_TDL]
        d[D_SC + 4] = ar
        for j in range(5, 9):
            d[D_SC + j] = ar / p[D_JA]
        for j in range(9):
            d[D_ISC + j] = 1.0 / d[D_SC + j]
        t_eff = max(p[D_TS], p[D_TC])
        u = np.zeros(n)
        if on_error:
            u[0] = p[D_KD] * r / p[D_LM] * d[D_ISC]
        t = 0.0
        s = 0.0
        armed = False
        events = 0
        sticks = 0
        bmax = 0.0  # max of beta/r
        ts2 = math.nan
        status = -1
        chunk = CHUNK0_S
        stalls = 0
        eps = 1e-9 * dt
        while t < t_end - 1e-12 * t_end:
            if s == 0.0:  # breakaway at once (t = 0 with the impulse, or stuck on the limit)
                nt = p[D_KT] * u[0] * d[D_SC] - u[3] * d[D_SC + 3]
                if abs(nt) > t_eff:
                    s = 1.0 if nt > 0.0 else -1.0
                    u[2] = 0.0
                    armed = False
                    events += 1
                    chunk = CHUNK0_S
                    if events >= max_events:
                        status = 5
                        break
                    continue
            d[D_S] = s
            # the chunk's grid: t, then the multiples of dt after it, up to t + chunk or t_end
            t_stop = min(t + chunk, t_end)
            k0 = int(math.floor((t + eps) / dt)) + 1
            k1 = int(math.floor((t_stop + eps) / dt))
            m = max(k1 - k0 + 1, 0)
            last = k1 * dt if m > 0 else t
            extra = 1 if t_stop - last > eps else 0
            grid = np.empty(1 + m + extra)
            grid[0] = t
            for k in range(m):
                grid[1 + k] = (k0 + k) * dt
            if extra:
                grid[1 + m] = t_stop
            usol, ok = lsoda(ptr, u, grid, d, rtol, atol, MXSTEP)
            if not ok:
                status = 4
                break
            if s == 0.0:  # frozen while stuck, exactly
                for k in range(1, grid.shape[0]):
                    usol[k, 1] = u[1]
                    usol[k, 2] = u[2]
                    usol[k, 3] = u[3]
            event = False
            t_prev = t
            u_prev = u.copy()
            for k in range(1, grid.shape[0]):
                uk = usol[k]
                finite = True
                for j in range(n):
                    if not math.isfinite(uk[j]):
                        finite = False
                if not finite:
                    status = 4
                    break
                bk = uk[1] * d[D_SC + 1]
                b_prev = u_prev[1] * d[D_SC + 1]
                if s != 0.0:
                    level = band if armed else 0.0
                    g_prev = s * u_prev[2] * d[D_SC + 2] - level
                    g = s * uk[2] * d[D_SC + 2] - level
                    if g <= 0.0:
                        te, ue, ok = locate(ptr, u_prev, t_prev, grid[k], g_prev, g, 0, level, d, rtol, atol)
                        if not ok:
                            status = 4
                            break
                        be = ue[1] * d[D_SC + 1]
                        ts2 = settle_update(ptr, u_prev, t_prev, te, b_prev, be, r, d, rtol, atol, ts2)
                        bmax = max(bmax, be / r)
                        nt = p[D_KT] * ue[0] * d[D_SC] - ue[3] * d[D_SC + 3]
                        stalls = stalls + 1 if te <= t else 0
                        if level > 0.0 and abs(nt) > t_eff:
                            armed = False  # into the band but not held: slip on to beta_dot = 0
                        else:
                            ue[2] = 0.0
                            armed = False
                            events += 1
                            if abs(nt) <= t_eff:
                                s = 0.0
                                sticks += 1
                            else:
                                s = 1.0 if nt > 0.0 else -1.0  # reversal (or, spuriously, on)
                        t = te
                        u = ue
                        event = True
                        break
                else:
                    nt = p[D_KT] * uk[0] * d[D_SC] - uk[3] * d[D_SC + 3]
                    g = t_eff - abs(nt)
                    if g < 0.0:
                        nt_prev = p[D_KT] * u_prev[0] * d[D_SC] - u_prev[3] * d[D_SC + 3]
                        te, ue, ok = locate(ptr, u_prev, t_prev, grid[k], t_eff - abs(nt_prev), g, 1, 0.0, d,
                                            rtol, atol)
                        if not ok:
                            status = 4
                            break
                        for j in range(1, 4):
                            ue[j] = u_prev[j]
                        nt = p[D_KT] * ue[0] * d[D_SC] - ue[3] * d[D_SC + 3]
                        stalls = stalls + 1 if te <= t else 0
                        s = 1.0 if nt > 0.0 else -1.0
                        ue[2] = 0.0
                        armed = False
                        events += 1
                        t = te
                        u = ue
                        event = True
                        break
                # no event in (t_prev, grid[k]]
                if s != 0.0:
                    ts2 = settle_update(ptr, u_prev, t_prev, grid[k], b_prev, bk, r, d, rtol, atol, ts2)
                    bmax = max(bmax, bk / r)
                    if band > 0.0 and not armed and s * uk[2] * d[D_SC + 2] > band:
                        armed = True
                if abs(bk) > div:
                    status = 3
                    break
                t_prev = grid[k]
                u_prev = uk.copy()
            if status >= 0:
                break
            if event:
                chunk = CHUNK0_S
                if events >= max_events:
                    status = 5
                    break
                if stalls > 50:
                    status = 4
                    break
            else:
                t = grid[grid.shape[0] - 1]
                u = usol[grid.shape[0] - 1].copy()
                chunk *= 2.0
        if status >= 0:
            out[O_OVERSHOOT] = math.nan
            out[O_TS2] = math.nan
            out[O_STICKS] = sticks
            out[O_EVENTS] = events
            return status
        b_end = u[1] * d[D_SC + 1]
        out[O_OVERSHOOT] = max(0.0, 100.0 * (bmax - 1.0))
        out[O_TS2] = ts2
        out[O_STICKS] = sticks
        out[O_EVENTS] = events
        err = abs(r - b_end)
        if err > 0.05 * ar:
            return 2
        if err > 0.02 * ar:
            out[O_TS2] = math.nan
            return 1
        return 0

    @njit(parallel=True)
    def batch(ptr, table, r, band, t_end, dt, on_error, fbp, fbs, max_events, div, rtol, atol, out, status):
        for i in prange(table.shape[0]):
            status[i] = one(ptr, table[i], r, band, t_end, dt, on_error, fbp, fbs, max_events, div, rtol,
                            atol, out[i])

    ptr = rhs.address

    def run(table: np.ndarray, opts, rtol: float) -> tuple[np.ndarray, np.ndarray]:
        from gimbal_mc.engine.params import SENSITIVITY_PARAMS, STATE_NAMES

        n = table.shape[0]
        out = np.empty((n, N_OUT))
        status = np.empty(n, dtype=np.int64)
        batch(ptr, np.ascontiguousarray(table), float(opts.step_rad), float(opts.stick_band_rad_s),
              float(opts.t_end_s), float(opts.dt_s), opts.derivative == "error",
              float(SENSITIVITY_PARAMS.index(opts.feedback_param)), float(STATE_NAMES.index(opts.feedback_state)),
              int(opts.max_events), float(opts.divergence_rad), float(rtol), float(rtol) * ATOL_PER_RTOL, out, status)
        return out, status

    return run


def peer_rows(out: np.ndarray, status: np.ndarray) -> list[dict]:
    return [{"overshoot_pct": float(o[O_OVERSHOOT]), "settling_time_2pct_s": float(o[O_TS2]),
             "stick_count": int(o[O_STICKS]), "events": int(o[O_EVENTS]), "status": STATUS_NAMES[int(st)]}
            for o, st in zip(out, status)]


# ------------------------------------------------------------------ the benchmark

def _reference(values: dict) -> dict:
    from gimbal_mc.engine.params import SimOptions, load_preset
    from gimbal_mc.engine.reference import reference_run

    res = reference_run(load_preset().replace(**values), SimOptions())
    return {k: float(res.metrics[k]) for k in COMPARED} | {"status": str(res.status)}


def samples_frame(n: int, seed: int, pct: float):
    """``n`` samples uniform within +-pct % of the preset on the five friction parameters."""
    import pandas as pd

    from gimbal_mc.engine.params import FRICTION_NAMES, load_preset

    base = load_preset()
    rng = np.random.default_rng(seed)
    lo, hi = 1 - pct / 100, 1 + pct / 100
    return pd.DataFrame({k: getattr(base, k) * rng.uniform(lo, hi, size=n) for k in FRICTION_NAMES})


def peer_table(df, gain: float) -> np.ndarray:
    """The peer's parameter table (PEER_PARAMS columns) of ``df`` over the preset, at K_s = gain."""
    from gimbal_mc.engine.params import PARAMETER_NAMES, load_preset, parameter_table

    table = parameter_table(df, load_preset())
    table[:, PARAMETER_NAMES.index("K_s")] = gain
    return np.ascontiguousarray(table[:, [PARAMETER_NAMES.index(k) for k in PEER_PARAMS]])


def engine_rows(frame) -> list[dict]:
    return [{"overshoot_pct": float(r.overshoot_pct), "settling_time_2pct_s": float(r.settling_time_2pct_s),
             "stick_count": int(r.stick_count), "events": int(r.event_count), "status": str(r.status)}
            for r in frame.itertuples()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1000, help="samples timed (each at K_s = 0 and the preset's)")
    ap.add_argument("--accuracy-samples", type=int, default=20, help="first samples checked against the reference")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                    help="Numba threads for both, and reference processes")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pct", type=float, default=25.0)
    a = ap.parse_args(argv)

    try:
        import numbalsoda  # noqa: F401
    except ImportError:
        print(INSTALL_HINT, file=sys.stderr)
        return 2
    import numba

    from gimbal_mc import engine
    from gimbal_mc.engine import params as engine_params
    from gimbal_mc.engine.params import SimOptions, load_preset

    opts = SimOptions()
    preset_name = getattr(engine_params, "DEFAULT_PRESET", "paper")
    bad = unsupported_options(opts)
    if bad:
        print(f"the peer does not implement the default options {', '.join(bad)}", file=sys.stderr)
        return 3
    numba.set_num_threads(a.threads)
    base = load_preset()
    gains = (0.0, base.K_s)
    df = samples_frame(max(a.samples, a.accuracy_samples), a.seed, a.pct)
    timed = df.iloc[:a.samples]
    tables = {g: peer_table(timed, g) for g in gains}

    t0 = time.perf_counter()
    run_peer = build_peer()
    for g in gains:  # warm-up: compile (peer) or load (engine) every kernel
        engine.simulate(timed.iloc[:2], gain=g)
        run_peer(tables[g][:2], opts, PEER_RTOLS[0])
    compile_s = time.perf_counter() - t0

    def time_engine():
        c0 = time.process_time()
        res = [engine.simulate(timed, gain=g) for g in gains]
        return time.process_time() - c0, res

    def time_peer(rtol):
        c0 = time.process_time()
        res = [run_peer(tables[g], opts, rtol) for g in gains]
        return time.process_time() - c0, res

    cpu = {"engine": [], **{rt: [] for rt in PEER_RTOLS}}
    last = {}
    for _ in range(a.reps):  # interleaved, so that a change of machine load hits both
        c, last["engine"] = time_engine()
        cpu["engine"].append(c)
        for rt in PEER_RTOLS:
            c, last[rt] = time_peer(rt)
            cpu[rt].append(c)
    ratios = {rt: statistics.median(p / e for p, e in zip(cpu[rt], cpu["engine"])) for rt in PEER_RTOLS}

    # accuracy on the first samples, both gains, against the reference model
    acc_df = df.iloc[:a.accuracy_samples]
    runs = [{k: float(acc_df.iloc[i][k]) for k in acc_df.columns} | {"K_s": g}
            for g in gains for i in range(a.accuracy_samples)]
    eng_acc = [row for g in gains for row in engine_rows(engine.simulate(acc_df, gain=g))]
    peer_acc = {rt: [row for g in gains for row in peer_rows(*run_peer(peer_table(acc_df, g), opts, rt))]
                for rt in PEER_RTOLS}
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, a.threads)) as pool:
        refs = list(pool.map(_reference, runs))
    ref_s = time.perf_counter() - t0
    summary = {"engine": accuracy_summary(eng_acc, refs)}
    summary.update({rt: accuracy_summary(peer_acc[rt], refs) for rt in PEER_RTOLS})
    status_mismatch = {"engine": sum(e["status"] != r["status"] for e, r in zip(eng_acc, refs))}
    status_mismatch.update({rt: sum(e["status"] != r["status"] for e, r in zip(peer_acc[rt], refs))
                            for rt in PEER_RTOLS})

    # ------------------------------------------------------------------ report
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    from importlib.metadata import version

    print(f"machine: {platform.platform()}, {os.cpu_count()} CPUs, load average {load:.1f}; "
          f"python {platform.python_version()}, numba {numba.__version__}, numbalsoda {version('numbalsoda')}")
    print(f"model: SimOptions() defaults (derivative={opts.derivative}, stick_band_rad_s={opts.stick_band_rad_s:g}, "
          f"t_end_s={opts.t_end_s:g}, dt_s={opts.dt_s:g}), preset {preset_name!r}, K_s = 0 and {base.K_s:.6g}")
    print(f"samples: {a.samples} paired runs timed (+-{a.pct:g} % on K_V, T_C, T_DL, T_S, sigma, seed {a.seed}), "
          f"{a.threads} threads, {a.reps} interleaved repetitions, CPU time; warm-up {compile_s:.1f} s")
    print(f"peer: numbalsoda.lsoda, atol = {ATOL_PER_RTOL:g}*rtol on scaled states, events on the dt_s grid "
          f"located by Newton to {XTOL_S:g} s")
    print(f"accuracy: first {a.accuracy_samples} samples x 2 gains = {len(runs)} runs against "
          f"reference_run (Radau, rtol 1e-10; {ref_s:.0f} s on {a.threads} processes)")
    print()
    header = ["configuration", "CPU ms/paired run", "ratio to engine", "max |overshoot err| pp",
              "max |2% settling err| s", "stick mismatches", "status mismatches"]
    rows = []
    n_pairs = a.samples
    eng_ms = statistics.median(cpu["engine"]) / n_pairs * 1e3
    s = summary["engine"]
    rows.append(["engine (ROS34PW2, dt_s)", f"{eng_ms:.3f}", "1", f"{s['max_overshoot_err_pp']:.2e}",
                 f"{s['max_settling_err_s']:.2e}", f"{s['stick_mismatches']}/{s['runs']}",
                 f"{status_mismatch['engine']}/{s['runs']}"])
    for rt in PEER_RTOLS:
        s = summary[rt]
        ms = statistics.median(cpu[rt]) / n_pairs * 1e3
        rows.append([f"numbalsoda rtol {rt:g}", f"{ms:.3f}", f"{ratios[rt]:.2f}", f"{s['max_overshoot_err_pp']:.2e}",
                     f"{s['max_settling_err_s']:.2e}", f"{s['stick_mismatches']}/{s['runs']}",
                     f"{status_mismatch[rt]}/{s['runs']}"])
    print(format_table(header, rows))
    print()
    for name, key in (("engine", "engine"), *((f"numbalsoda rtol {rt:g}", rt) for rt in PEER_RTOLS)):
        reps = ", ".join(f"{c:.2f}" for c in cpu[key])
        print(f"CPU s per repetition, {name}: {reps}")
    ev_e = np.mean([r["events"] for r in engine_rows(last["engine"][0])] +
                   [r["events"] for r in engine_rows(last["engine"][1])])
    ev_p = np.mean([r["events"] for out, st in last[PEER_RTOLS[0]] for r in peer_rows(out, st)])
    print(f"events per run (mean): engine {ev_e:.1f}, numbalsoda rtol {PEER_RTOLS[0]:g} {ev_p:.1f}")
    e, p6 = summary["engine"], summary[PEER_RTOLS[0]]
    as_accurate = (e["max_overshoot_err_pp"] <= p6["max_overshoot_err_pp"]
                   and e["max_settling_err_s"] <= p6["max_settling_err_s"]
                   and e["stick_mismatches"] <= p6["stick_mismatches"])
    met = ratios[PEER_RTOLS[0]] >= BAR_RATIO and as_accurate
    print(f"bar (numbalsoda at rtol {PEER_RTOLS[0]:g} >= {BAR_RATIO:g}x the engine's CPU, engine at least as accurate): "
          f"{'met' if met else 'not met'} (ratio {ratios[PEER_RTOLS[0]]:.2f}, engine "
          f"{'at least as' if as_accurate else 'less'} accurate)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
