"""Plant-form sensitivity filters: paper eq. 3 with the 1/J_A correction.

dP/dt = (df/dX) P + df/dalpha along the closed-loop trajectory, for alpha in
{K_V, T_C, T_DL}; this is the filter the controller runs and feeds back. The exact
closed-loop sensitivities (which also differentiate the controller and the events)
are in engine/closed_loop.py.
"""

from __future__ import annotations

import numpy as np

from gimbal_mc.engine._jit import inline
from gimbal_mc.engine._layout import (ALPHA_K_V, ALPHA_T_C, BETA_DOT, INV_J_A, INV_L_M, INV_T_DL, K_BEMF, K_T, K_V, N_D,
                            R_M, SIGMA, T_D)
from gimbal_mc.engine._layout import N_CFG
from gimbal_mc.engine.jets import value
from gimbal_mc.engine.kernel_inputs import extend_parameters
from gimbal_mc.engine.plant import dahl_shape, dahl_shape_slope


@inline
def dahl_taus(y, p, s):
    """(tau1, tau2) of eq. 3 at state y with sgn(x3) = s."""
    a = 1.0 - y[T_D] * s * p[INV_T_DL]
    n = value(p[N_D])
    tau1 = p[SIGMA] * dahl_shape(a, n)
    tau2 = -p[SIGMA] * dahl_shape_slope(a, n) * s * y[BETA_DOT] * p[INV_T_DL]
    return tau1, tau2


@inline
def filter_rhs(y, p, s, alpha, k, out):
    """d/dt of the filter at y[k:k+4] for parameter code ``alpha`` into out[k:k+4]."""
    tau1, tau2 = dahl_taus(y, p, s)
    pi, pw, pt = y[k], y[k + 2], y[k + 3]
    out[k] = -(p[K_BEMF] * pw + p[R_M] * pi) * p[INV_L_M]
    out[k + 1] = pw
    dw = (p[K_T] * pi - p[K_V] * pw - pt) * p[INV_J_A]
    dt = tau1 * pw + tau2 * pt
    if alpha == ALPHA_K_V:
        dw -= y[BETA_DOT] * p[INV_J_A]
    elif alpha == ALPHA_T_C:
        dw -= s * p[INV_J_A]
    else:
        dt -= tau2 * y[T_D] * p[INV_T_DL]
    out[k + 2] = dw
    out[k + 3] = dt


def plant_jacobian(x: np.ndarray, p: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """(df/dX (4x4), df/dalpha (4x3)) of the plant-form filter at x = [I_M, beta, beta_dot, T_D].

    Reads the filter's own equations back by probing ``filter_rhs`` with unit vectors,
    so it tests what the kernel integrates, not a second transcription of eq. 3.
    ``p``: the N_PARAMS parameter row.
    """
    p = extend_parameters(np.asarray(p, dtype=np.float64), np.ones(N_CFG))
    y = np.zeros(4 + 4)
    y[:4] = x
    out = np.zeros(8)
    jac = np.empty((4, 4))
    forcing = np.empty((4, 3))
    for alpha in range(3):
        y[4:] = 0.0
        filter_rhs(y, p, s, alpha, 4, out)
        forcing[:, alpha] = out[4:]
    for j in range(4):
        y[4:] = 0.0
        y[4 + j] = 1.0
        filter_rhs(y, p, s, ALPHA_K_V, 4, out)
        jac[:, j] = out[4:] - forcing[:, ALPHA_K_V]
    return jac, forcing
