"""PID + sensitivity feedback control law (sign convention in params.SimOptions)."""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import borrow, inline
from gimbal_mc.engine._layout import AW_GAIN, BETA, BETA_DOT, CFG_STEP, CFG_VLIM, K_S, KD, KI, KP, L_M, Z


@inline
def command_voltage(y, p, cfg, fb):
    """V_cmd = Kp*e + Ki*z - Kd*beta_dot - K_s*y[fb] (fb < 0: no feedback), volts."""
    e = cfg[CFG_STEP] - y[BETA]
    v = p[KP] * e + p[KI] * y[Z] - p[KD] * y[BETA_DOT]
    if fb >= 0:
        v -= p[K_S] * y[fb]
    return v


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
    Kd*step*delta(t), which charges the inductance at once; a voltage limit clips it."""
    if derivative_on_error and not math.isfinite(cfg[CFG_VLIM]):
        return p[KD] * cfg[CFG_STEP] / p[L_M]
    return 0.0
