"""The exact flow of a linear constant-coefficient system, y' = A y + b, on any interval.

While the gimbal is stuck (engine.integrate) the closed loop is such a system: beta,
beta_dot and T_D are frozen, and the current, the PID integrator, the derivative filter
and the sensitivity filters obey constant coefficients and a constant forcing. Its flow
over t is exp(G t) applied to the augmented state [y, 1], with the generator
G = [[A, b], [0, 0]] ((n+1, n+1)).

The exponential is built once per generator and grid step dt as a "ladder": by scaling
and squaring, E_S = exp(G dt/2^S) from a Taylor polynomial (||G dt/2^S||_1 <= 1, so
TAYLOR_TERMS terms reach round-off), then E_{k-1} = E_k^2 up to E_0 = exp(G dt), keeping
every rung. The flow over any t in (0, dt] is then the product of the rungs of the binary
digits of t/dt (exact in floating point: each digit taken off is a power of two) and a
Taylor series of the rest (< dt/2^S) applied to the vector, cut where its terms fall below
round-off: at most S + TAYLOR_TERMS matrix-vector products and no matrix product, so an
event can be located on the exact flow cheaply. A grid step is one product with E_0.
Accuracy: within a few times scipy.linalg.expm's (Pade 13) against 40-digit mpmath on the
stiff generators of tests/engine/test_linear_flow.py.

Pure loops over arrays the caller owns (engine._jit.borrow): no allocation per call.
"""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import borrow

#: the most ladder rungs (levels S + 1); a generator needing more is reported as a failure
MAX_LEVELS = 60
#: ||G * dt/2^S||_1 is brought below this before the Taylor polynomial. Each squaring
#: doubles the relative error of a rung (more for a non-normal G), so few squarings and a
#: long polynomial beat many squarings and a short one: at 2^-5 with 8 terms the flow was
#: 20-60 times less accurate than scipy.linalg.expm (Pade 13, scaled to ~5.4) on the tests'
#: stiff generators, at 1 with 18 terms it is within a few times of it.
SCALED_NORM = 1.0
#: Taylor terms at the scaled norm: 1/19! = 8e-18, below round-off
TAYLOR_TERMS = 18


@borrow
def build_ladder(gen, dt, ladder, work):
    """Fill ``ladder[0..S]`` with exp(gen * dt / 2^k), k = 0..S; return S (-1: not finite,
    or more than MAX_LEVELS rungs needed).

    gen: (n, n) generator; ladder: (>= MAX_LEVELS, n, n); work: (2, n, n) scratch.
    """
    n = gen.shape[0]
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(gen[i, j])
        if not math.isfinite(col):
            return -1
        norm = max(norm, col)
    norm *= dt
    s = 0
    scaled = norm
    while scaled > SCALED_NORM:
        scaled *= 0.5
        s += 1
        if s >= MAX_LEVELS - 1:
            return -1
    delta = dt * 0.5 ** s
    # Horner: T = I + X/K, then T = I + X T / j for j = K-1..1, X = gen*delta
    top = ladder[s]
    for i in range(n):
        for j in range(n):
            top[i, j] = gen[i, j] * delta / TAYLOR_TERMS
        top[i, i] += 1.0
    prod = work[0]
    for jj in range(TAYLOR_TERMS - 1, 0, -1):
        matmul(gen, top, prod)
        c = delta / jj
        for i in range(n):
            for j in range(n):
                top[i, j] = prod[i, j] * c
            top[i, i] += 1.0
    for k in range(s - 1, -1, -1):
        matmul(ladder[k + 1], ladder[k + 1], ladder[k])
    return s


@borrow
def matmul(a, b, out):
    """out = a @ b ((n, n); out may not alias a or b)."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for q in range(n):
                acc += a[i, q] * b[q, j]
            out[i, j] = acc


@borrow
def _matvec(a, x, out):
    n = a.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += a[i, j] * x[j]
        out[i] = acc


@borrow
def flow(ladder, levels, gen, dt, t, x, out, work):
    """out = exp(gen * t) @ x for t in [0, dt] (x, out: (n,), may not alias; work: (2, n)).

    ``ladder``/``levels`` from :func:`build_ladder` with the same gen and dt.
    """
    n = x.shape[0]
    if t == dt:
        _matvec(ladder[0], x, out)
        return
    cur = work[0]
    nxt = work[1]
    for i in range(n):
        cur[i] = x[i]
    frac = t / dt
    step = 1.0
    for k in range(1, levels + 1):
        step *= 0.5
        if frac >= step:
            _matvec(ladder[k], cur, nxt)
            for i in range(n):
                cur[i] = nxt[i]
            frac -= step
    # the rest, below dt/2^S: Taylor on the vector
    rest = frac * dt
    for i in range(n):
        out[i] = cur[i]
    if rest > 0.0:
        for jj in range(1, TAYLOR_TERMS + 1):
            _matvec(gen, cur, nxt)
            c = rest / jj
            size = 0.0
            total = 0.0
            for i in range(n):
                cur[i] = nxt[i] * c
                out[i] += cur[i]
                size = max(size, abs(cur[i]))
                total = max(total, abs(out[i]))
            if size <= 1e-18 * total:
                break  # the rest of the series is below round-off (its terms shrink: ||G rest|| <= 1)


@borrow
def rate(gen, x, out):
    """out = gen @ x: the rate of the augmented state x along the flow."""
    _matvec(gen, x, out)
