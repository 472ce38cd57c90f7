"""The closed loop's right-hand side, written once for both arithmetics.

The plant (engine.plant: paper eq. 1 with exact stick-slip), the control law
(engine.control: PID, derivative filter, sensitivity feedback, voltage and current
limits, anti-windup) and the plant-form sensitivity filters (engine.sensitivity: eq. 3)
compose here into d/dt of the augmented state [I_M, beta, beta_dot, T_D, z, filters...,
x_D]. The fast engine (engine.integrate) calls these functions on float vectors; the
sensitivity engine (engine.closed_loop) calls the same functions on vectors of jets
(engine.jets), so its values are the fast engine's and its derivatives are those of the
same equations. A new term of the model is written in one place, in the subset of Python
that engine.jets lists. engine.reference stays a separate, independent coding on purpose.

The stepper's linear part (engine.integrate.linear_part, the W matrix) is a second coding
of the linear terms; tests/engine/test_model_guards.py checks it against a probed
Jacobian of closed_loop_rhs.
"""

from __future__ import annotations

import math

from gimbal_mc.engine._jit import inline
from gimbal_mc.engine._layout import CFG_DN, FILTER_STRIDE, N_BASE, Z
from gimbal_mc.engine.control import command_voltage, derivative_filter_rate, integrator_rate, limit_voltage
from gimbal_mc.engine.plant import plant_rhs
from gimbal_mc.engine.sensitivity import filter_rhs


@inline
def filters_rhs(y, p, s, filters, nf, out):
    """The plant-form filters' rates (none when nf == 0)."""
    for k in range(nf):
        filter_rhs(y, p, s, filters[k], N_BASE + FILTER_STRIDE * k, out)


@inline
def closed_loop_rhs(y, p, s, cfg, fb, filters, nf, out):
    """d/dt y into out; returns the applied voltage V_M, V.

    y, out: (n,) floats or n jets; p: the extended parameters (kernel_inputs.extend_parameters),
    floats or jets; s: the direction of motion (0.0 stuck); fb: the fed-back filter slot
    (< 0: none); filters: (nf,) parameter codes of the plant-form filters, or None.
    """
    v_cmd = command_voltage(y, p, cfg, fb)
    v = limit_voltage(v_cmd, y, p, cfg)
    plant_rhs(y, p, s, v, out)
    out[Z] = integrator_rate(y, p, cfg, v, v_cmd)
    if filters is not None:
        filters_rhs(y, p, s, filters, nf, out)
    if cfg[CFG_DN] < math.inf:
        out[out.shape[0] - 1] = derivative_filter_rate(y, cfg)
    return v


@inline
def applied_voltage(y, p, cfg, fb):
    """V_M at state y, V: the command clamped to the limits."""
    return limit_voltage(command_voltage(y, p, cfg, fb), y, p, cfg)
