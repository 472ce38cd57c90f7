"""Leaps over stuck grid steps: 2^q grid steps of the exact stuck flow in one product, with
a guarantee that no grid point inside the leap would have switched.

While stuck (engine.integrate) the grid states follow z_{k+1} = E z_k, E = exp(G dt) on the
augmented state [y, 1] ((m,) = (n+1,)). The stepper only looks at grid points: the margin
(holding torque against the holding limit), the peaks of V_M and I_M, and the trapezoidal
energy of V_M. A leap of L = 2^q steps from z replaces L stuck grid steps by:

- the end state E^L z (``powers[q]``, one matrix-vector product);
- the energy sum_{k=1}^{L} V_k^2 as the quadratic form [z,1]^T Q_q [z,1], where
  Q_q = sum_{k=1}^{L} (E^k)^T c c^T E^k for the voltage row c (``quad``; doubling:
  Q_{q+1} = Q_q + (E^L)^T Q_q E^L);
- a bound on every interior grid value of each functional w (holding torque, I_M, V_M, and
  the holding torque's rate):
  a sequence whose second differences are at most B in size lies within B*k*(L-k)/2 <=
  B*L^2/8 of the chord between its end values. The second difference at interior point k
  of w^T E^k z, for z = E w_prev (the state a stuck grid step before), is
  rho_k^T w_prev with rho_k = w^T (E - I)^2 E^k, so
  B <= sum_i max_{1 <= k < L} |rho_k,i| |w_prev,i| (``bounds[q]``). The second difference
  annihilates the constant and ramp parts of a stuck interval (the frozen states and the
  integrator), which would make any bound on the values themselves useless, and the
  electrical transient is dead one grid step after a switch (exp(-R_M dt/L_M) ~ 1e-22).
  What is left is what really bends the sequence: the plant-form filters' slow
  oscillation while the gimbal is held.

A leap is taken only where the chord plus that bound stays inside the holding limit and
below the peaks so far, and where the torque's rate, bounded the same way, clears every
grid step of the stepper's test for a breakaway between grid points (its 4/27 slope bound,
engine.integrate.stuck_graze_time), so the grid point at which the stepper sees the
breakaway, and the peaks, are those of stepping one by one; the states and sums agree to round-off
(tests/engine/test_stuck_leaps.py).

Pure loops over arrays the caller owns: no allocation per call.
"""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import borrow, inline
from gimbal_mc.engine.linear_flow import matmul

#: leaps of 2, 4, ..., 2^LEAP_LEVELS grid steps (32: 1.6 s at the default dt_s). A longer
#: leap costs more table (3 row-matrix products per step of the longest leap, once per
#: run), and the chord bound, which grows as the square of the length, seldom allows it
#: at the preset's K_s
LEAP_LEVELS = 5
#: functional rows of the augmented state, in ``rows``: the holding torque, I_M, V_M, and
#: the holding torque's rate (the stuck steps' test for a breakaway between grid points,
#: engine.integrate.stuck_graze_time, reads it at the grid points)
F_TORQUE, F_CURRENT, F_VOLTAGE, F_TORQUE_RATE = 0, 1, 2, 3
N_FUNCTIONALS = 4
#: the chord test keeps this fraction of the holding limit (and of the peaks) in hand for
#: the round-off of the tables and of the end values
LEAP_SLACK = 1e-9


@borrow
def _row_times(v, e, out):
    """out = v^T e (v, out: (m,); e: (m, m))."""
    m = v.shape[0]
    for j in range(m):
        acc = 0.0
        for i in range(m):
            acc += v[i] * e[i, j]
        out[j] = acc


@borrow
def build_leap_tables(e, rows, powers, quad, bounds, work, vec):
    """Fill the leap tables of the stuck grid map e = exp(G dt) ((m, m)); return whether all
    are finite.

    rows: (N_FUNCTIONALS, m) functional rows; powers, quad: (LEAP_LEVELS + 1, m, m);
    bounds: (LEAP_LEVELS + 1, N_FUNCTIONALS, m) (level 0 unused); work: (2, m, m) and
    vec: (3, m) scratch.
    """
    m = e.shape[0]
    for i in range(m):
        for j in range(m):
            powers[0, i, j] = e[i, j]
    for q in range(1, LEAP_LEVELS + 1):
        matmul(powers[q - 1], powers[q - 1], powers[q])
    # Q_0 = (c^T E)^T (c^T E)
    u = vec[0]
    _row_times(rows[F_VOLTAGE], e, u)
    for i in range(m):
        for j in range(m):
            quad[0, i, j] = u[i] * u[j]
    for q in range(1, LEAP_LEVELS + 1):
        p = powers[q - 1]
        matmul(quad[q - 1], p, work[0])
        # work[1] = p^T work[0]
        for i in range(m):
            for j in range(m):
                acc = 0.0
                for r in range(m):
                    acc += p[r, i] * work[0, r, j]
                work[1, i, j] = acc
        for i in range(m):
            for j in range(m):
                quad[q, i, j] = quad[q - 1, i, j] + work[1, i, j]
    for f in range(N_FUNCTIONALS):
        for i in range(m):
            bounds[0, f, i] = 0.0
        # rho_0 = w^T (E - I)^2, then rho_k = rho_{k-1} E
        d = vec[0]
        rho = vec[1]
        _row_times(rows[f], e, d)
        for i in range(m):
            d[i] -= rows[f, i]
        _row_times(d, e, rho)
        for i in range(m):
            rho[i] -= d[i]
        # a running maximum over k = 1, 2, ..., written out as level q's at k = 2^q - 1
        top = vec[2]
        for i in range(m):
            top[i] = 0.0
        q = 1
        for k in range(1, 2 ** LEAP_LEVELS):
            _row_times(rho, e, d)
            for i in range(m):
                rho[i] = d[i]
                a = abs(d[i])
                if a > top[i]:
                    top[i] = a
            if k == 2 ** q - 1:
                for i in range(m):
                    bounds[q, f, i] = top[i]
                q += 1
    for q in range(LEAP_LEVELS + 1):
        for i in range(m):
            for j in range(m):
                if not (math.isfinite(powers[q, i, j]) and math.isfinite(quad[q, i, j])):
                    return False
            for f in range(N_FUNCTIONALS):
                if not math.isfinite(bounds[q, f, i]):
                    return False
    return True


@inline
def second_difference_bound(bounds, q, f, y_prev):
    """B of functional f for a leap of 2^q steps that starts a stuck grid step after y_prev
    ((n,) state; its augmented 1 last)."""
    n = y_prev.shape[0]
    acc = bounds[q, f, n]
    for i in range(n):
        acc += bounds[q, f, i] * abs(y_prev[i])
    return acc


@inline
def chord_bound(bounds, q, f, y_prev):
    """How far the interior grid values of functional f may leave their chord in a leap of
    2^q steps: B*L^2/8."""
    length = 2.0 ** q
    return second_difference_bound(bounds, q, f, y_prev) * length * length * 0.125


@inline
def leap_state(powers, q, y, out):
    """out = the first n entries of E^(2^q) [y, 1]."""
    n = y.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += powers[q, i, j] * y[j]
        acc += powers[q, i, n]
        out[i] = acc


@inline
def leap_energy_sum(quad, q, y):
    """sum_{k=1}^{2^q} V_k^2 along the leap from y: [y, 1]^T Q_q [y, 1]."""
    n = y.shape[0]
    total = 0.0
    for i in range(n + 1):
        yi = y[i] if i < n else 1.0
        acc = 0.0
        for j in range(n):
            acc += quad[q, i, j] * y[j]
        acc += quad[q, i, n]
        total += yi * acc
    return total
