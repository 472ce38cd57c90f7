"""PID + sensitivity feedback control law (sign convention in params.SimOptions)."""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import borrow, inline
from gimbal_mc.engine.jets import like
from gimbal_mc.engine._layout import (AW_GAIN, BETA, BETA_DOT, CFG_DERR, CFG_DN, CFG_ILIM, CFG_STEP, CFG_VLIM, K_BEMF,
                                      K_S, KD, KI, KP, L_M, R_M, Z)


@inline
def derivative_input(y, cfg):
    """The signal the filtered derivative differentiates: e (on the error) or -beta (on the
    measured angle), rad. Both have d/dbeta = -1."""
    if cfg[CFG_DERR] != 0.0:
        return cfg[CFG_STEP] - y[BETA]
    return -y[BETA]


@inline
def command_voltage(y, p, cfg, fb):
    """V_cmd = Kp*e + Ki*z + D - K_s*y[fb] (fb < 0: no feedback), volts.

    D = -Kd*beta_dot (ideal derivative; on the error the t = 0 impulse is applied by
    :func:`initial_current`), or with a filter N = cfg[CFG_DN] < inf
    D = Kd*N*(d - x_D), x_D the filter state (the last slot of y) and d = derivative_input.
    """
    e = cfg[CFG_STEP] - y[BETA]
    v = p[KP] * e + p[KI] * y[Z]
    n_d = cfg[CFG_DN]
    if n_d < math.inf:
        v += p[KD] * n_d * (derivative_input(y, cfg) - y[y.shape[0] - 1])
    else:
        v -= p[KD] * y[BETA_DOT]
    if fb >= 0:
        v -= p[K_S] * y[fb]
    return v


@inline
def derivative_filter_rate(y, cfg):
    """dx_D/dt = N*(d - x_D), rad/s (only with a finite filter N)."""
    n_d = cfg[CFG_DN]
    return n_d * (derivative_input(y, cfg) - y[y.shape[0] - 1])


#: which bound clamps the command (limit_state): none, the bus voltage, the current limit
LIMIT_NONE, LIMIT_BUS, LIMIT_CURRENT = 0, 1, 2


@inline
def voltage_bounds(w, p, cfg):
    """(lo, hi, lo_kind, hi_kind): the range of applied voltage, V, at the rate w (rad/s),
    and which limit sets each end (LIMIT_BUS or LIMIT_CURRENT). The float stepper and the
    jets (engine.closed_loop) both call it.

    The bus gives +-v_limit_V. The current limit is a clamp of the voltage to
    K_BEMF*beta_dot +- R_M*i_limit_A, the voltage that holds I_M at +-i_limit_A: then
    dI_M/dt <= R_M*(i_limit_A - I_M)/L_M, so |I_M| <= i_limit_A is invariant, and the
    current approaches its limit with the electrical time constant L_M/R_M. The clamp is
    a continuous function of the state (no jump, so no jump in the sensitivities either).
    The bus wins where the two conflict (a back-EMF beyond the bus). On jets (engine.jets)
    the branches are decided on the values: a bound at the bus is a constant, one at the
    current limit follows beta_dot's jet."""
    lim = cfg[CFG_VLIM]
    hi = like(lim, w)
    lo = like(-lim, w)
    hi_kind = LIMIT_BUS
    lo_kind = LIMIT_BUS
    ilim = cfg[CFG_ILIM]
    if ilim < math.inf:
        back = p[K_BEMF] * w
        ri = p[R_M] * ilim
        if back + ri < hi:
            hi = back + ri
            hi_kind = LIMIT_CURRENT
        if back - ri > lo:
            lo = back - ri
            lo_kind = LIMIT_CURRENT
        if lo > hi:
            lo = hi
    return lo, hi, lo_kind, hi_kind


@inline
def limit_voltage(v_cmd, y, p, cfg):
    """The applied voltage V_M: the command clamped to :func:`voltage_bounds`."""
    lo, hi, lo_kind, hi_kind = voltage_bounds(y[BETA_DOT], p, cfg)
    if v_cmd > hi:
        return hi
    if v_cmd < lo:
        return lo
    return v_cmd


@inline
def limit_state(v_cmd, y, p, cfg):
    """(side, kind) of the clamp: side 0 while the command is within :func:`voltage_bounds`,
    +1 clamped at the upper bound, -1 at the lower; kind LIMIT_NONE, LIMIT_BUS or
    LIMIT_CURRENT, the limit that sets that bound."""
    lo, hi, lo_kind, hi_kind = voltage_bounds(y[BETA_DOT], p, cfg)
    if v_cmd > hi:
        return 1, hi_kind
    if v_cmd < lo:
        return -1, lo_kind
    return 0, LIMIT_NONE


@inline
def integrator_rate(y, p, cfg, v, v_cmd):
    """dz/dt = e + back-calculation (V_M - V_cmd)/(Ki*T_t), rad (``p`` extended)."""
    e = cfg[CFG_STEP] - y[BETA]
    if v != v_cmd:
        e += (v - v_cmd) * p[AW_GAIN]
    return e


@borrow
def initial_current(p, cfg, derivative_on_error):
    """I_M(0+): the ideal derivative on the error turns the step into an impulse
    Kd*step*delta(t), which charges the inductance at once; a voltage or current limit clips it, and
    a derivative filter makes it a finite voltage step Kd*N*step instead."""
    if (derivative_on_error and not math.isfinite(cfg[CFG_VLIM]) and not math.isfinite(cfg[CFG_ILIM])
            and not math.isfinite(cfg[CFG_DN])):
        return p[KD] * cfg[CFG_STEP] / p[L_M]
    return 0.0


@inline
def limit_margin(v_cmd, y, p, cfg, side):
    """>= 0 while the clamp state ``side`` (limit_state's) holds, < 0 once it changes: the
    switching function of a saturation transition (the engine locates its root)."""
    lo, hi, lo_kind, hi_kind = voltage_bounds(y[BETA_DOT], p, cfg)
    if side > 0:
        return v_cmd - hi
    if side < 0:
        return lo - v_cmd
    return min(hi - v_cmd, v_cmd - lo)
