"""Step-response metrics, computed online from each accepted (sub)step.

Memory is O(1) per sample: an accumulator vector ``acc`` (ACC_SIZE floats) is updated
with the two ends of every step, so no trajectory is stored. Definitions are in
docs/MODEL.md; all are relative to the commanded step r.
"""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import borrow, inline
from gimbal_mc.engine._layout import (M_COST, M_ENERGY, M_IAE, M_ISE, M_OVERSHOOT, M_PEAK_I, M_PEAK_TIME, M_PEAK_V,
                            M_RISE, M_SSE, M_STICKS, M_STUCK_TIME, M_TS2, M_TS5, ST_OK, ST_UNSETTLED,
                            ST_UNSETTLED_2PCT)

METRIC_NAMES = (
    "overshoot_pct", "peak_time_s", "rise_time_s", "settling_time_2pct_s", "settling_time_5pct_s",
    "steady_state_error_rad", "iae", "ise", "control_energy_V2s", "quadratic_cost",
    "peak_voltage_V", "peak_current_A", "stick_count", "time_stuck_s",
)
STATUS_NAMES = ("ok", "unsettled_2pct", "unsettled", "diverged", "nonfinite", "event_limit")
BANDS = (0.02, 0.05)

# accumulator slots
A_MAX, A_TMAX, A_T10, A_T90, A_TS2, A_TS5, A_IAE, A_ISE, A_EN, A_COST, A_PV, A_PI, A_STICK, A_STUCK, A_MOVED = range(15)
ACC_SIZE = 15


@borrow
def metrics_start(acc, beta0, v0, i0):
    for j in range(ACC_SIZE):
        acc[j] = 0.0
    acc[A_MAX] = beta0
    acc[A_T10] = math.nan
    acc[A_T90] = math.nan
    acc[A_TS2] = math.nan
    acc[A_TS5] = math.nan
    acc[A_PV] = abs(v0)
    acc[A_PI] = abs(i0)


@borrow
def hermite_crossing(t0, h, b0, b1, w0, w1, level):
    """Instant in [t0, t0+h] where the cubic Hermite interpolant of beta crosses ``level``.

    b0 and b1 bracket ``level``; bisection on the interpolant (rare: a few per run).
    """
    lo, hi = 0.0, 1.0
    f_lo = b0 - level
    for _ in range(50):
        th = 0.5 * (lo + hi)
        t2 = th * th
        t3 = t2 * th
        val = ((2 * t3 - 3 * t2 + 1) * b0 + (t3 - 2 * t2 + th) * h * w0
               + (-2 * t3 + 3 * t2) * b1 + (t3 - t2) * h * w1) - level
        if (val > 0.0) == (f_lo > 0.0):
            lo = th
            f_lo = val
        else:
            hi = th
    return t0 + 0.5 * (lo + hi) * h


@borrow
def hermite_peak(t0, h, b0, b1, w0, w1, sgn):
    """(time, value) of the largest sgn*p on [t0, t0+h], p the cubic Hermite interpolant
    with values b0, b1 and rates w0, w1 at the ends (sgn = -1.0: the lowest point). The
    critical points come from the cancellation-free quadratic roots, which hold where p is
    nearly a parabola (the usual shape of a peak, and of a graze: engine.integrate.graze_cut)."""
    best_th = 0.0
    best = sgn * b0
    if sgn * b1 > best:
        best_th = 1.0
        best = sgn * b1
    # dp/dtheta = A th^2 + B th + C
    a = 6.0 * b0 + 3.0 * h * w0 - 6.0 * b1 + 3.0 * h * w1
    b = -6.0 * b0 - 4.0 * h * w0 + 6.0 * b1 - 2.0 * h * w1
    c = h * w0
    r1 = -1.0
    r2 = -1.0
    if abs(a) < 1e-300:
        if b != 0.0:
            r1 = -c / b
    else:
        disc = b * b - 4.0 * a * c
        if disc >= 0.0:
            sq = math.sqrt(disc)
            # the numerically stable pair of quadratic roots
            qq = -0.5 * (b + (sq if b >= 0.0 else -sq))
            if qq != 0.0:
                r1 = qq / a
                r2 = c / qq
    for th in (r1, r2):
        if 0.0 < th < 1.0:
            t2 = th * th
            t3 = t2 * th
            val = ((2 * t3 - 3 * t2 + 1) * b0 + (t3 - 2 * t2 + th) * h * w0
                   + (-2 * t3 + 3 * t2) * b1 + (t3 - t2) * h * w1)
            if sgn * val > best:
                best = sgn * val
                best_th = th
    return t0 + best_th * h, sgn * best


@inline
def _abs_integral(e0, e1, h):
    """Exact integral of |e| for e linear between e0 and e1 over h."""
    if e0 * e1 >= 0.0:
        return 0.5 * (abs(e0) + abs(e1)) * h
    return 0.5 * (e0 * e0 + e1 * e1) / abs(e0 - e1) * h


@inline
def _fold_peaks(acc, v1, i1):
    """The peaks of |V_M| and |I_M| with a step's end values folded in."""
    if abs(v1) > acc[A_PV]:
        acc[A_PV] = abs(v1)
    if abs(i1) > acc[A_PI]:
        acc[A_PI] = abs(i1)


@inline
def metrics_update(acc, t0, h, b0, b1, w0, w1, v0, v1, i1, r, q, rw, stuck):
    """Fold the step [t0, t0+h] (beta, beta_dot, V_M at both ends; I_M at the end) in."""
    t1 = t0 + h
    e0 = r - b0
    e1 = r - b1
    acc[A_IAE] += _abs_integral(e0, e1, h)
    dise = 0.5 * (e0 * e0 + e1 * e1) * h
    den = 0.5 * (v0 * v0 + v1 * v1) * h
    acc[A_ISE] += dise
    acc[A_EN] += den
    acc[A_COST] += q * dise + rw * den
    _fold_peaks(acc, v1, i1)
    if stuck:
        if acc[A_MOVED] > 0.0:
            acc[A_STUCK] += h
        return
    acc[A_MOVED] = 1.0
    # signed: a negative step is measured on -beta
    sb0 = b0 / r
    sb1 = b1 / r
    if (b1 - acc[A_MAX]) * r > 0.0:
        acc[A_MAX] = b1
        acc[A_TMAX] = t1
    if math.isnan(acc[A_T10]) and sb0 < 0.1 <= sb1:
        acc[A_T10] = hermite_crossing(t0, h, b0, b1, w0, w1, 0.1 * r)
    if math.isnan(acc[A_T90]) and sb0 < 0.9 <= sb1:
        acc[A_T90] = hermite_crossing(t0, h, b0, b1, w0, w1, 0.9 * r)
    for k in range(2):
        band = 0.02 if k == 0 else 0.05
        slot = A_TS2 if k == 0 else A_TS5
        out0 = abs(e0) > band * abs(r)
        out1 = abs(e1) > band * abs(r)
        if out1:
            acc[slot] = math.nan
        elif out0:
            # entering the band: from above or from below
            level = r * (1.0 + band) if sb0 > 1.0 else r * (1.0 - band)
            acc[slot] = hermite_crossing(t0, h, b0, b1, w0, w1, level)


@inline
def metrics_leap(acc, steps, h, b, v0, v1, i1, sum_v2, r, q, rw):
    """Fold ``steps`` stuck steps of h at the frozen angle b in, as :func:`metrics_update`
    would one by one: V_M is v0 at the start and v1 at the end (I_M i1), and sum_v2 is the
    sum of V_M^2 at the steps' ends (engine.stuck_leaps). The peaks take the end values
    only: a leap is taken where no grid point inside could set one."""
    e = r - b
    dise = 0.5 * (e * e + e * e) * h * steps
    # trapezoids: 0.5*V_0^2 + V_1^2 + ... + V_{L-1}^2 + 0.5*V_L^2
    den = (sum_v2 + 0.5 * (v0 * v0 - v1 * v1)) * h
    acc[A_IAE] += _abs_integral(e, e, h) * steps
    acc[A_ISE] += dise
    acc[A_EN] += den
    acc[A_COST] += q * dise + rw * den
    _fold_peaks(acc, v1, i1)
    if acc[A_MOVED] > 0.0:
        acc[A_STUCK] += h * steps


@inline
def metrics_peaks(acc):
    """(peak |V_M|, peak |I_M|) so far."""
    return acc[A_PV], acc[A_PI]


@inline
def metrics_stick(acc):
    acc[A_STICK] += 1.0


@borrow
def metrics_finish(acc, b_end, r, out):
    """Write the metric row into ``out`` (METRIC_NAMES order); return the status code."""
    out[M_OVERSHOOT] = max(0.0, 100.0 * (acc[A_MAX] - r) / r)
    out[M_PEAK_TIME] = acc[A_TMAX]
    out[M_RISE] = acc[A_T90] - acc[A_T10]
    out[M_TS2] = acc[A_TS2]
    out[M_TS5] = acc[A_TS5]
    out[M_SSE] = r - b_end
    out[M_IAE] = acc[A_IAE]
    out[M_ISE] = acc[A_ISE]
    out[M_ENERGY] = acc[A_EN]
    out[M_COST] = acc[A_COST]
    out[M_PEAK_V] = acc[A_PV]
    out[M_PEAK_I] = acc[A_PI]
    out[M_STICKS] = acc[A_STICK]
    out[M_STUCK_TIME] = acc[A_STUCK]
    if math.isnan(acc[A_TS5]):
        return ST_UNSETTLED
    if math.isnan(acc[A_TS2]):
        return ST_UNSETTLED_2PCT
    return ST_OK
