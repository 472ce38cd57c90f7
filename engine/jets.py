"""Jet arithmetic: truncated Taylor numbers for the closed-loop sensitivities
(engine.closed_loop).

A jet is a 1-D array [value, d/dalpha_i (m), d2/dalpha_i dalpha_j (pairs i <= j)] with
m = the number of differentiated parameters and the pairs listed by (pi, pj). Each
operation writes second order first, then first order, then the value, so the output may
alias an input. Shapes: every jet is (1 + m + len(pi),); ``tmp`` a scratch jet.
"""

from __future__ import annotations

from gimbal_mc.engine._jit import njit
from gimbal_mc.engine.plant import dahl_shape, dahl_shape_slope


@njit
def jconst(o, c):
    o[:] = 0.0
    o[0] = c


@njit
def jlin(o, ca, a, cb, b, c0):
    """o = ca*a + cb*b + c0."""
    for q in range(o.shape[0]):
        o[q] = ca * a[q] + cb * b[q]
    o[0] += c0


@njit
def jmul(o, a, b, m, pi, pj):
    a0 = a[0]
    b0 = b[0]
    for q in range(pi.shape[0]):
        i = 1 + pi[q]
        j = 1 + pj[q]
        o[1 + m + q] = a0 * b[1 + m + q] + b0 * a[1 + m + q] + a[i] * b[j] + a[j] * b[i]
    for i in range(1, m + 1):
        o[i] = a0 * b[i] + b0 * a[i]
    o[0] = a0 * b0


@njit
def jfun(o, a, f0, f1, f2, m, pi, pj):
    """o = f(a) given f, f', f'' at a's value."""
    for q in range(pi.shape[0]):
        o[1 + m + q] = f1 * a[1 + m + q] + f2 * a[1 + pi[q]] * a[1 + pj[q]]
    for i in range(1, m + 1):
        o[i] = f1 * a[i]
    o[0] = f0


@njit
def jdiv(o, a, b, m, pi, pj, tmp):
    """o = a / b (tmp: scratch jet)."""
    b0 = b[0]
    jfun(tmp, b, 1.0 / b0, -1.0 / (b0 * b0), 2.0 / (b0 * b0 * b0), m, pi, pj)
    jmul(o, a, tmp, m, pi, pj)


@njit
def dahl_derivs(a, n):
    """D, D', D'', D''' at a (D(a) = |a|^n sgn a)."""
    d0 = dahl_shape(a, n)
    d1 = dahl_shape_slope(a, n)
    sa = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
    aa = abs(a)
    d2 = n * (n - 1.0) * aa ** (n - 2.0) * sa if aa > 0.0 else 0.0
    d3 = n * (n - 1.0) * (n - 2.0) * aa ** (n - 3.0) if aa > 0.0 and n != 2.0 else 0.0
    return d0, d1, d2, d3
