"""The arrays the kernels take, built once per batch at the Python boundary: the option
vector (engine._layout CFG_* slots), the sensitivity-filter codes, and the parameter row
extended with its derived constants. Both the float stepper (integrate) and the jet
stepper (closed_loop) import them from here, so neither imports the other's caller."""

from __future__ import annotations

import math

import numpy as np

from gimbal_mc.engine._jit import njit
from gimbal_mc.engine._layout import AW_GAIN, CFG_AW, INV_J_A, INV_L_M, INV_T_DL, J_A, KI, L_M, N_EXTENDED, N_PARAMS, T_DL
from gimbal_mc.engine.params import SENSITIVITY_PARAMS, STATE_NAMES, ParameterError, SimOptions


def pack_options(opts: SimOptions) -> np.ndarray:
    """The kernel's option vector (engine._layout CFG_* slots)."""
    return np.array([opts.step_rad, opts.v_limit_V, opts.anti_windup_time_s, opts.q_weight, opts.r_weight,
                     opts.divergence_rad, opts.stick_band_rad_s, opts.derivative_filter_N,
                     1.0 if opts.derivative == "error" else 0.0, opts.i_limit_A, opts.rtol, opts.atol,
                     1.0 if opts.stuck_leaps else 0.0, 1.0 if opts.double_steps else 0.0],
                    dtype=np.float64)


def filter_codes(opts: SimOptions) -> tuple[np.ndarray, int]:
    """(codes of the plant-form filters to run, (K,) int64; index of the fed-back filter state)."""
    filters = opts.filters()
    codes = np.array([SENSITIVITY_PARAMS.index(f) for f in filters], dtype=np.int64)
    fb_rel = 4 * filters.index(opts.feedback_param) + STATE_NAMES.index(opts.feedback_state)
    return codes, fb_rel


@njit
def extend_parameters(p, cfg):
    """The parameter row with the derived constants of engine._layout appended."""
    pe = np.empty(N_EXTENDED)
    for j in range(N_PARAMS):
        pe[j] = p[j]
    pe[INV_L_M] = 1.0 / p[L_M]
    pe[INV_J_A] = 1.0 / p[J_A]
    pe[INV_T_DL] = 1.0 / p[T_DL]
    pe[AW_GAIN] = 1.0 / (p[KI] * cfg[CFG_AW]) if p[KI] > 0.0 else 0.0
    return pe


def output_grid(opts: SimOptions, dt_out_s: float | None) -> tuple[int, int]:
    """(out_every, n_out) of an output grid of dt_out_s (None: every step): every out_every-th
    step when dt_out_s is a multiple of dt_s, else out_every = 0, the kernels' dense output
    at t = j*dt_out_s (j < n_out, t <= t_end_s)."""
    if dt_out_s is None:
        return 1, opts.n_steps + 1
    if not (isinstance(dt_out_s, (int, float)) and math.isfinite(dt_out_s) and dt_out_s > 0):
        raise ParameterError("dt_out_s", f"must be a finite number > 0, got {dt_out_s!r}", "> 0 s")
    every = int(round(dt_out_s / opts.dt_s))
    if every >= 1 and abs(every * opts.dt_s - dt_out_s) <= 1e-9 * dt_out_s:
        return every, opts.n_steps // every + 1
    return 0, int(math.floor(opts.t_end_s / dt_out_s * (1.0 + 1e-12))) + 1
