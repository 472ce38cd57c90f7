"""The beta gimbal plant, paper eq. 1, with exact stick-slip (docs/MODEL.md).

Numba functions of one sample, composed by engine.model; written on numbers that may be
floats (the fast engine) or jets (engine.jets: the sensitivity engine), so a branch returns
the same kind of number on every path. ``s`` is the direction of motion (+1.0 or -1.0
while slipping, 0.0 while stuck).
"""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import inline
from gimbal_mc.engine.jets import like, value
from gimbal_mc.engine._layout import (BETA, BETA_DOT, I_M, INV_J_A, INV_L_M, INV_T_DL, K_BEMF, K_T, K_V, N_D, R_M, SIGMA, T_C,
                            T_D, T_S)


@inline
def dahl_shape(a, n):
    """D(a) = |a|^n sgn(a), the Dahl law's shape (n = 2 as printed)."""
    if n == 2.0:
        return a * abs(a)
    if a == 0.0:
        # 0.0 exactly on floats; on jets the slope D'(0) (1 at n = 1) carries a's derivatives
        return like(0.0, a) + dahl_shape_slope(a, n) * (a - value(a))
    return math.copysign(abs(a) ** n, a)


@inline
def dahl_shape_slope(a, n):
    """D'(a) = n |a|^(n-1)."""
    if n == 2.0:
        return 2.0 * abs(a)
    return n * abs(a) ** (n - 1.0)


@inline
def holding_torque(y, p):
    """Net torque static friction must hold at rest: K_T*I_M - T_D, in-lbf."""
    return p[K_T] * y[I_M] - y[T_D]


@inline
def holding_limit(p):
    """T_S_eff = max(T_S, T_C), in-lbf (Coulomb friction holds |N| <= T_C at rest)."""
    return max(p[T_S], p[T_C])


@inline
def rate_acceleration(y, p, s):
    """d(beta_dot)/dt while slipping in direction s (+-1.0), rad/s^2."""
    return (p[K_T] * y[I_M] - p[K_V] * y[BETA_DOT] - p[T_C] * s - y[T_D]) * p[INV_J_A]


@inline
def plant_rhs(y, p, s, v, out):
    """Write d/dt of [I_M, beta, beta_dot, T_D] into out[0:4] (applied voltage v).

    ``p``: extended parameters (kernel_inputs.extend_parameters).
    """
    w = y[BETA_DOT]
    out[I_M] = (v - p[K_BEMF] * w - p[R_M] * y[I_M]) * p[INV_L_M]
    if s == 0.0:
        out[BETA] = 0.0
        out[BETA_DOT] = 0.0
        out[T_D] = 0.0
        return
    out[BETA] = w
    out[BETA_DOT] = rate_acceleration(y, p, s)
    a = 1.0 - y[T_D] * s * p[INV_T_DL]
    out[T_D] = p[SIGMA] * dahl_shape(a, value(p[N_D])) * w
