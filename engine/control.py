"""PID + sensitivity feedback control law (sign convention in params.SimOptions)."""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import borrow, inline
from gimbal_mc.engine._layout import (AW_GAIN, BETA, BETA_DOT, CFG_DERR, CFG_DN, CFG_STEP, CFG_VLIM, K_S, KD, KI, KP,
                                      L_M, Z)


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


@inline
def limit_voltage(v_cmd, cfg):
    lim = cfg[CFG_VLIM]
    if v_cmd > lim:
        return lim
    if v_cmd < -lim:
        return -lim
    return v_cmd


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
    Kd*step*delta(t), which charges the inductance at once; a voltage limit clips it, and
    a derivative filter makes it a finite voltage step Kd*N*step instead."""
    if derivative_on_error and not math.isfinite(cfg[CFG_VLIM]) and not math.isfinite(cfg[CFG_DN]):
        return p[KD] * cfg[CFG_STEP] / p[L_M]
    return 0.0
