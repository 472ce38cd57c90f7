"""The fast batch integrator: a linearly implicit Rosenbrock-W method, events inside steps.

Per sample, the augmented state y = [I_M, beta, beta_dot, T_D, z, filters...] is
advanced on a grid of step dt_s; while slipping by ROS34PW2 steps of at most dt_s, whose
size the embedded error estimate controls (step_error: steps of dt_s/2^level), with a stage matrix
(I - gamma*h*A)^-1 is built once per sample and mode from the closed loop's linear
part A: the stiff electrical pole -R_M/L_M and its 1/L_M coupling to the controller
are treated implicitly, so h is set by the mechanics, not by L_M/R_M. While stuck the loop
is linear with constant coefficients, and it is not stepped but propagated exactly
(stuck_generator, engine.linear_flow), with the breakaway located on that exact flow
(locate_stuck_event). When a slipping step crosses a switching surface
(beta_dot = 0, or the velocity band's stick test, while slipping; |K_T*I_M - T_D| = T_S_eff while stuck) the crossing is
located on the integrator's own step map (locate_switch: a Hermite root, then Newton
and secants), the step is split there, the mode changes, and the rest of the step is taken in the new mode: the grid
stays aligned and no switching instant is rounded to it.

The batch kernel runs samples in a ``prange``; each sample is independent, so the
result of a sample does not depend on batch size, chunking or thread count.
"""

from __future__ import annotations

import math

import numpy as np

from gimbal_mc.engine._jit import borrow, inline, njit, pjit, prange
from gimbal_mc.engine._layout import (ALPHA_K_V, BETA, BETA_DOT, CFG_AW, CFG_BAND, CFG_DIV, CFG_DN, CFG_Q, CFG_R, CFG_STEP, CFG_VLIM, CFG_ILIM, CFG_LEAPS, CFG_DOUBLE,
                            CFG_ATOL, CFG_RTOL,
                            FILTER_STRIDE, I_M, J_A, K_BEMF, K_S, K_T, K_V, KD, KI, KP, L_M, N_BASE, N_METRICS,
                            R_M, ST_DIVERGED, ST_EVENT_LIMIT, ST_NONFINITE, T_D, Z, AW_GAIN, INV_J_A, INV_L_M,
                            INV_T_DL, N_D, N_EXTENDED, N_PARAMS, SIGMA, T_DL)
from gimbal_mc.engine.control import (LIMIT_BUS, LIMIT_CURRENT, command_voltage, initial_current, limit_margin,
                                      limit_state)
from gimbal_mc.engine.metrics import (ACC_SIZE, hermite_peak, metrics_finish, metrics_leap, metrics_peaks, metrics_start,
                                      metrics_stick, metrics_update)
from gimbal_mc.engine.plant import dahl_shape, dahl_shape_slope, holding_limit, holding_torque, rate_acceleration
from gimbal_mc.engine.kernel_inputs import extend_parameters
from gimbal_mc.engine.model import applied_voltage, closed_loop_rhs
from gimbal_mc.engine.linear_flow import MAX_LEVELS, build_ladder, flow, rate
from gimbal_mc.engine.stuck_leaps import (F_CURRENT, F_TORQUE, F_TORQUE_RATE, F_VOLTAGE, LEAP_LEVELS, LEAP_SLACK, N_FUNCTIONALS,
                                          build_leap_tables, chord_bound, leap_energy_sum, leap_state)

# trajectory record columns before the filter states
REC_BASE = ("t_s", "I_M_A", "beta_rad", "beta_dot_rad_s", "T_D_inlbf", "V_M_V")

# ROS34PW2 (Rang & Angermann 2005): a 4-stage, third-order, L-stable, stiffly accurate
# Rosenbrock-W method. "W": it keeps its order with any matrix in place of the
# Jacobian, so the matrix can be the constant linear part of the closed loop
# (precomputed once per sample and mode) while the Dahl terms stay explicit.
# Tableau (alpha, gamma_ij, b) as published; it is run in the transformed form of
# Hairer & Wanner (IV.7.24), which needs no Jacobian product per stage:
#   (1/(gamma h) I - A) u_i = f(y + sum a_ij u_j) + sum (c_ij/h) u_j,  y1 = y + sum m_i u_i.
def _transformed_tableau():
    gamma = 0.435866521508459
    alpha = np.zeros((4, 4))
    alpha[1, 0] = 0.871733043016918
    alpha[2, 0] = 0.844570600153694
    alpha[2, 1] = -0.11299064236397981
    alpha[3, 2] = 1.0
    big_gamma = np.diag([gamma] * 4)
    big_gamma[1, 0] = -0.871733043016918
    big_gamma[2, 0] = -0.903380570130441
    big_gamma[2, 1] = 0.054180672388095
    big_gamma[3, 0] = 0.242123807060953
    big_gamma[3, 1] = -1.223250583904515
    big_gamma[3, 2] = 0.545260255335102
    b = np.array([0.242123807060953, -1.223250583904515, 1.545260255335102, 0.435866521508459])
    inv = np.linalg.inv(big_gamma)
    return gamma, alpha @ inv, np.diag(1.0 / np.diag(big_gamma)) - inv, b @ inv


_G, _A, _C, _M = _transformed_tableau()
# the embedded second-order solution's weights b_hat, as published (Rang & Angermann 2005),
# transformed like b: the error estimate is sum (m_i - m_hat_i) u_i
_B_HAT = np.array([0.37810903145819369, -0.096042292212423178, 0.5, 0.2179332607542295])
_E = _M - _B_HAT @ np.linalg.inv(np.array([[0.435866521508459, 0, 0, 0],
                                           [-0.871733043016918, 0.435866521508459, 0, 0],
                                           [-0.903380570130441, 0.054180672388095, 0.435866521508459, 0],
                                           [0.242123807060953, -1.223250583904515, 0.545260255335102,
                                            0.435866521508459]]))
ROS_E1, ROS_E2, ROS_E3, ROS_E4 = (float(v) for v in _E)
del _E, _B_HAT
ROS_GAMMA = float(_G)
ROS_A21, ROS_A31, ROS_A32, ROS_A41, ROS_A42, ROS_A43 = (float(_A[1, 0]), float(_A[2, 0]), float(_A[2, 1]),
                                                          float(_A[3, 0]), float(_A[3, 1]), float(_A[3, 2]))
ROS_C21, ROS_C31, ROS_C32, ROS_C41, ROS_C42, ROS_C43 = (float(_C[1, 0]), float(_C[2, 0]), float(_C[2, 1]),
                                                          float(_C[3, 0]), float(_C[3, 1]), float(_C[3, 2]))
ROS_M1, ROS_M2, ROS_M3, ROS_M4 = (float(v) for v in _M)
del _G, _A, _C, _M

# linear-part modes: slipping or stuck; voltage free, at the bus limit (V_M constant) or at
# the current limit (V_M = K_BEMF*beta_dot +- R_M*i_limit_A, control.voltage_bounds)
MODE_SLIP, MODE_STICK, MODE_SLIP_SAT, MODE_STICK_SAT, MODE_SLIP_ILIM, MODE_STICK_ILIM = range(6)
N_MODES = 6
#: slot of the stage-matrix stack after the N_MODES grid-step matrices: the matrix of a
#: step of another length (graded, partial or last step), rebuilt when needed
PARTIAL = N_MODES


@borrow
def linear_part(p, cfg, mode, fb, filters, nf, out):
    """The closed loop's linear terms as a matrix (the W-method's "Jacobian").

    Everything but the Dahl law and the filters' Dahl rows, which depend on the state
    and stay explicit: the stiff electrical pole and its coupling to the controller
    (the 1/L_M terms) are all here, which is what lets the step ignore L_M/R_M.
    """
    out[:, :] = 0.0
    inv_l = 1.0 / p[L_M]
    stuck = mode == MODE_STICK or mode == MODE_STICK_SAT or mode == MODE_STICK_ILIM
    current_limited = mode == MODE_SLIP_ILIM or mode == MODE_STICK_ILIM
    saturated = mode == MODE_SLIP_SAT or mode == MODE_STICK_SAT or current_limited
    out[I_M, I_M] = -p[R_M] * inv_l
    # at the current limit V_M = K_BEMF*beta_dot + const cancels the back-EMF term
    out[I_M, BETA_DOT] = 0.0 if current_limited else -p[K_BEMF] * inv_l
    # dV_cmd/dy
    n_d = cfg[CFG_DN]
    filtered = n_d < math.inf
    xd = out.shape[0] - 1  # the derivative filter's state, when there is one
    dv_b = -p[KP]
    dv_w = -p[KD]
    dv_z = p[KI]
    dv_x = 0.0
    if filtered:
        # Kd*N*(d - x_D) with d/dbeta d = -1, and no beta_dot term
        dv_b = -p[KP] - p[KD] * n_d
        dv_w = 0.0
        dv_x = -p[KD] * n_d
    if not saturated:
        out[I_M, BETA] += dv_b * inv_l
        out[I_M, BETA_DOT] += dv_w * inv_l
        out[I_M, Z] += dv_z * inv_l
        if filtered:
            out[I_M, xd] += dv_x * inv_l
        if fb >= 0:
            out[I_M, fb] -= p[K_S] * inv_l
    out[Z, BETA] = -1.0
    if saturated and p[KI] > 0.0:
        # back-calculation: dz/dt gains -(dV_cmd/dy)/(Ki*T_t)
        c = -1.0 / (p[KI] * cfg[CFG_AW])
        out[Z, BETA] += c * dv_b
        out[Z, BETA_DOT] += c * dv_w
        out[Z, Z] += c * dv_z
        if filtered:
            out[Z, xd] += c * dv_x
        if fb >= 0:
            out[Z, fb] -= c * p[K_S]
        if current_limited:
            out[Z, BETA_DOT] -= c * p[K_BEMF]  # dV_M/dbeta_dot = K_BEMF
    if filtered:
        # dx_D/dt = N*(d - x_D): stiff for a large N, so it belongs in the implicit part
        out[xd, BETA] = -n_d
        out[xd, xd] = -n_d
    if not stuck:
        out[BETA, BETA_DOT] = 1.0
        out[BETA_DOT, I_M] = p[K_T] / p[J_A]
        out[BETA_DOT, BETA_DOT] = -p[K_V] / p[J_A]
        out[BETA_DOT, T_D] = -1.0 / p[J_A]
    for k in range(nf):
        b = N_BASE + FILTER_STRIDE * k
        out[b, b] = -p[R_M] * inv_l
        out[b, b + 2] = -p[K_BEMF] * inv_l
        out[b + 1, b + 2] = 1.0
        out[b + 2, b] = p[K_T] / p[J_A]
        out[b + 2, b + 2] = -p[K_V] / p[J_A]
        out[b + 2, b + 3] = -1.0 / p[J_A]
        if filters[k] == ALPHA_K_V:  # -beta_dot/J_A: stays in the right-hand side while stuck (beta_dot = 0)
            out[b + 2, BETA_DOT] = -1.0 / p[J_A]
        if stuck:
            # the filter's Dahl row tau1*dbeta_dot/dalpha + tau2*dT_D/dalpha: at rest a = 1 and
            # tau2 = 0, so it is linear, and with it the stuck loop is exactly linear (stuck_generator)
            out[b + 3, b + 2] = p[SIGMA] * dahl_shape(1.0, p[N_D])


@inline
def invert_stage_matrix_inline(jac, h, work, out):
    """out = ((I/(gamma*h) - jac)^-1)^T by Gauss-Jordan with partial pivoting; work: (n, n).

    Transposed, for the column-by-column product in _stage. Inlined at its one site in
    simulate_sample's stepping loop, where the state size is a compile-time constant
    (run_batch), it is unrolled: 1.35-2x faster (benchmarks/step_cost.py). Elsewhere (a
    run's start, partial steps, the jets) :func:`invert_stage_matrix` calls it.
    """
    n = jac.shape[0]
    gh = ROS_GAMMA * h
    for i in range(n):
        for j in range(n):
            work[i, j] = -gh * jac[i, j]
            out[i, j] = 0.0
        work[i, i] += 1.0
        out[i, i] = gh
    for col in range(n):
        piv = col
        best = abs(work[col, col])
        for r in range(col + 1, n):
            if abs(work[r, col]) > best:
                best = abs(work[r, col])
                piv = r
        if piv != col:
            for j in range(n):
                work[col, j], work[piv, j] = work[piv, j], work[col, j]
                out[col, j], out[piv, j] = out[piv, j], out[col, j]
        d = 1.0 / work[col, col]
        for j in range(n):
            work[col, j] *= d
            out[col, j] *= d
        for r in range(n):
            if r != col:
                f = work[r, col]
                if f != 0.0:
                    for j in range(n):
                        work[r, j] -= f * work[col, j]
                        out[r, j] -= f * out[col, j]
    for i in range(n):
        for j in range(i + 1, n):
            out[i, j], out[j, i] = out[j, i], out[i, j]


@borrow
def invert_stage_matrix(jac, h, work, out):
    """:func:`invert_stage_matrix_inline` as a call (one compiled copy, sizes at run time)."""
    invert_stage_matrix_inline(jac, h, work, out)


@inline
def _stage(minv_t, mi, inv_h, work, k, n, f, c1, c2, c3):
    """work[k] = minv @ (f + (c1*u1 + c2*u2 + c3*u3)/h), u_i in rows 0-2 of ``work``; f is overwritten.

    ``minv_t[mi]`` is the stage matrix transposed. Each row of the product is summed in
    a local, not in ``work``: a sum kept in an array goes through memory at every term
    (the compiler cannot prove the arrays do not overlap), which put a store-to-load
    round trip on the step's critical path; the order of the additions is unchanged.
    """
    for j in range(n):
        f[j] += (c1 * work[0, j] + c2 * work[1, j] + c3 * work[2, j]) * inv_h
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += minv_t[mi, j, i] * f[j]
        work[k, i] = acc


@inline
def ros_step(u, h, minv_t, mi, p, s, cfg, fb, filters, nf, work, ys, f, out):
    """One ROS34PW2 step of size h from u into out.

    ``minv_t[mi]``: (I/(gamma h) - A)^-1 transposed (invert_stage_matrix), A the
    linear part. ``p``: extended parameters. ``work``: (4, n) stage increments
    u1..u4; ``ys``, ``f``: (n,) stage state and right-hand side (then the stage's
    right-hand vector, see _stage).
    """
    n = u.shape[0]
    inv_h = 1.0 / h
    for j in range(n):
        work[0, j] = 0.0
        work[1, j] = 0.0
        work[2, j] = 0.0
    closed_loop_rhs(u, p, s, cfg, fb, filters, nf, f)
    _stage(minv_t, mi, inv_h, work, 0, n, f, 0.0, 0.0, 0.0)
    for j in range(n):
        ys[j] = u[j] + ROS_A21 * work[0, j]
    closed_loop_rhs(ys, p, s, cfg, fb, filters, nf, f)
    _stage(minv_t, mi, inv_h, work, 1, n, f, ROS_C21, 0.0, 0.0)
    for j in range(n):
        ys[j] = u[j] + ROS_A31 * work[0, j] + ROS_A32 * work[1, j]
    closed_loop_rhs(ys, p, s, cfg, fb, filters, nf, f)
    _stage(minv_t, mi, inv_h, work, 2, n, f, ROS_C31, ROS_C32, 0.0)
    for j in range(n):
        ys[j] = u[j] + ROS_A41 * work[0, j] + ROS_A42 * work[1, j] + ROS_A43 * work[2, j]
    closed_loop_rhs(ys, p, s, cfg, fb, filters, nf, f)
    _stage(minv_t, mi, inv_h, work, 3, n, f, ROS_C41, ROS_C42, ROS_C43)
    for j in range(n):
        out[j] = ys[j] + work[3, j]  # stiffly accurate: m = (a_4., 1)


@inline
def step_error(work, minv_t, h, y, y1, cfg, fb, comb, start):
    """The step's local error estimate, scaled: max over states of |err_j| / (atol + rtol*max(|y_j|, |y1_j|));
    <= 1 accepts the step.

    err = sum (m_i - m_hat_i) u_i, the difference of the step and its embedded second-order
    solution (u_i in rows 0-3 of ``work`` after ros_step), filtered through (I - gamma h A)^-1
    = minv/(gamma h) (``minv_t``: the step's stage matrix, transposed). The embedded method is not L-stable (its stability function tends to
    -0.48 where the main method's tends to 0), so unfiltered, the stiff electrical mode
    alone would reject every step longer than L_M/R_M; the filter damps it as the step does
    (Shampine's remedy, as in ode23s and RADAU5).

    ``comb``: (n,) scratch for err, formed once: written inside the product, it was formed
    again for every row (n times the work; 7 % of a run at the preset's K_s, state size 9,
    none measurable at size 5: benchmarks/engine_ab.py), with the same bits.
    ``start``: the step is in the first grid step, controlled at START_TOLERANCE_FACTOR
    times the tolerances.
    """
    n = y.shape[0]
    rtol = cfg[CFG_RTOL]
    atol = cfg[CFG_ATOL]
    scale = 1.0 / (ROS_GAMMA * h)
    worst = 0.0
    # only the states that act on the loop are controlled: the plant, the integrator, the
    # fed-back filter and the derivative filter. The other plant-form filters are outputs
    # (trajectory(sensitivity="plant")); controlling them too made the response depend on
    # whether they were recorded. They enter no row of the loop's (block-triangular) stage
    # matrix, so the controlled rows' estimates do not see them either.
    filters_end = n - 1 if cfg[CFG_DN] < math.inf else n
    fb_lo = N_BASE + ((fb - N_BASE) // FILTER_STRIDE) * FILTER_STRIDE if fb >= 0 else n
    for j in range(n):
        comb[j] = ROS_E1 * work[0, j] + ROS_E2 * work[1, j] + ROS_E3 * work[2, j] + ROS_E4 * work[3, j]
    for i in range(n):
        if N_BASE <= i < filters_end and not (fb_lo <= i < fb_lo + FILTER_STRIDE):
            continue
        acc = 0.0
        for j in range(n):
            acc += minv_t[j, i] * comb[j]
        w = atol + rtol * max(abs(y[i]), abs(y1[i]))
        r = abs(acc) * scale / w
        if not r <= worst:  # NaN too
            worst = r
    if start:
        return worst / START_TOLERANCE_FACTOR
    return worst


#: The first grid step is error-controlled at this many times the tolerances. It holds
#: the start's transient: with the ideal derivative on the error, the current impulse
#: Kd*step/L_M (1.75e5 A for the calibrated preset, an artifact of the ideal derivative,
#: docs/MODEL.md) decaying on L_M/R_M = 1 ms. At rtol 1e-4 the control tracked it to the
#: end in 160-170 steps of about 0.05 L_M/R_M, a tenth of a run's CPU, and the metrics
#: did not need it: at ten times the tolerances benchmarks/accuracy.py gives 8.8e-5 pp of
#: overshoot against 9.1e-5 (BENCHMARKS.md, 2026-12-24).
START_TOLERANCE_FACTOR = 10.0

#: step-size control: h_new = h * clamp(SAFETY * err^(-1/3), SHRINK_MIN, GROW_MAX)
ERR_SAFETY = 0.9
ERR_SHRINK_MIN = 0.2
ERR_GROW_MAX = 5.0
#: Below these errors the clamped factor is known without err^(-1/3), a pow that cost more
#: than the rest of the control (most steps have errors far below both): under the first
#: the factor is ERR_GROW_MAX, under the second it is >= 1, so a step of dt_s stays
#: uncapped. Each is 0.99 of the exact threshold, so round-off in the pow near it cannot
#: change a result: the bits are those of the formula.
ERR_GROW_BELOW = 0.99 * (ERR_SAFETY / ERR_GROW_MAX) ** 3
ERR_KEEP_BELOW = 0.99 * ERR_SAFETY ** 3


#: error-controlled steps are dt_s/2^level, level <= ERR_MAX_LEVEL: piecewise constant in the
#: parameters, so finite differences of a run see the steps the run took (which the jets hold
#: fixed), and their stage matrices can be kept, by mode and level (the first ERR_CACHED_LEVELS)
ERR_MAX_LEVEL = 20
ERR_CACHED_LEVELS = 12


@inline
def next_step_cap(h, err, dt):
    """The step-size cap after a step of h with scaled error err (a third-order method),
    rounded down to dt/2^level: (cap, level)."""
    if err < ERR_KEEP_BELOW and h >= dt:
        return math.inf, 0
    if err < ERR_GROW_BELOW:  # err == 0.0 too
        f = ERR_GROW_MAX
    elif err > 0.0:
        f = min(ERR_GROW_MAX, max(ERR_SHRINK_MIN, ERR_SAFETY * err ** (-1.0 / 3.0)))
    else:
        return math.ldexp(dt, -ERR_MAX_LEVEL), ERR_MAX_LEVEL  # not finite: the finite check stops the run
    want = h * f
    if want >= dt:
        return math.inf, 0
    level = min(ERR_MAX_LEVEL, int(math.ceil(math.log2(dt / want))))
    return math.ldexp(dt, -level), level


@inline
def level_slot(mode, level):
    """The stage-matrix stack's slot of an error-controlled step (after the grid and PARTIAL slots)."""
    return PARTIAL + 1 + mode * ERR_CACHED_LEVELS + level - 1


@inline
def graded_slot(mode, i):
    """The stage-matrix stack's slot of graded sub-step i of a whole grid step (after the
    error-controlled levels): the step after a switch is graded in sizes that depend on
    dt_s alone, so their matrices are kept, by mode and sub-step."""
    return PARTIAL + 1 + N_MODES * ERR_CACHED_LEVELS + mode * GRADED_SUBSTEPS + i


@inline
def copy_state(src, dst):
    """dst[:] = src, element by element (a slice assignment may allocate a temporary)."""
    for j in range(src.shape[0]):
        dst[j] = src[j]


#: A partial step next to a switch is taken as this many equal sub-steps: the switch
#: time depends on the parameters, and sub-steps shrink the local error of the two
#: partial steps around it (this matters for the sensitivities across the switch).
SUBSTEPS = 4


@borrow
def partial_step(u, h, jac, minvs, mwork, p, s, cfg, fb, filters, nf, work, ys, f, buf, out):
    """A step of length h (not the grid step) taken as SUBSTEPS sub-steps; builds minvs[PARTIAL]."""
    hs = h / SUBSTEPS
    invert_stage_matrix(jac, hs, mwork, minvs[PARTIAL])
    copy_state(u, out)
    for _ in range(SUBSTEPS):
        copy_state(out, buf)
        ros_step(buf, hs, minvs, PARTIAL, p, s, cfg, fb, filters, nf, work, ys, f, out)


#: After a switch, the rest of the step and the whole next step are taken in graded,
#: geometrically growing sub-steps (ratio 2, the first 1/(2^n - 1) of the segment): the
#: electrical transient that a switch starts (time constant L_M/R_M, far below the
#: step) is then resolved instead of only damped, so the sensitivities of the current
#: are right just after the switch too. The sizes are smooth in the switch time.
#: GRADED_SUBSTEPS of them at the start (the t = 0 current impulse, whose voltage peak
#: they sample) and after a saturation transition, whose jets are only first-order
#: accurate (four left 7.9 % of peak in
#: test_jets_across_saturation_transitions_are_first_order_accurate_only, against 1 %) ...
GRADED_SUBSTEPS = 8
#: ... and four after a stick or a breakaway (MOTION events): 4-6 % less CPU a run than
#: eight (benchmarks/engine_ab.py), with the accuracy and the sensitivities within their
#: bars (BENCHMARKS.md, 2026-12-24)
GRADED_SUBSTEPS_MOTION = 4

#: slots of the stage-matrix stack: the grid step per mode, PARTIAL, the error-controlled
#: levels per mode (level_slot), the graded sub-steps per mode (graded_slot), the double
#: grid steps per mode (double_slot)
N_STAGE_SLOTS = N_MODES + 1 + N_MODES * (ERR_CACHED_LEVELS + GRADED_SUBSTEPS + 1)

#: Double grid steps. Most slipping grid steps meet the tolerance many times over (median
#: scaled error 0.026 over 6 bench samples, benchmarks/double_steps.py), so two grid steps are taken as one step of
#: 2 dt_s where that step's own estimate is at most DOUBLE_ERR_MAX, and tried where the
#: last whole grid step's was below DOUBLE_BELOW (the same step doubled: a third-order
#: method's error times 8). Not at the full tolerance: with double steps accepted up to an
#: error of 1, the overshoot's error against the reference grew from 8.8e-5 to 4.5e-4 pp
#: (benchmarks/accuracy.py; bar 2e-4): the metrics' accuracy at rtol 1e-4 comes from
#: the grid's steps being well inside the tolerance, so a double step is kept as far inside
#: it as a typical grid step (BENCHMARKS.md, 2026-12-25). An event in the double step (a
#: switch at its end) or a larger error drops it: the grid step is then taken as before.
DOUBLE_ERR_MAX = 1.0 / 32.0
DOUBLE_BELOW = DOUBLE_ERR_MAX / 8.0


@inline
def double_slot(mode):
    """The stage-matrix stack's slot of a double grid step (after the graded sub-steps)."""
    return PARTIAL + 1 + N_MODES * (ERR_CACHED_LEVELS + GRADED_SUBSTEPS) + mode


@inline
def double_step_due(double_ok, double_on, s, h_left, grade_h, k, n_steps, y, p, dt):
    """Whether grid steps k and k+1 are tried as one step of 2 dt: slipping, both whole grid
    steps (not the horizon's last, shorter one), no graded segment, and the Dahl cap clear
    of 2 dt (dahl_step_cap)."""
    return (double_ok and double_on and s != 0.0 and h_left == dt and grade_h == 0.0 and k + 2 < n_steps
            and dahl_step_cap(y, p, s, 2.0 * dt) == math.inf)


@inline
def start_double(double_ok, double_on, s, h_left, grade_h, k, n_steps, y, p, cfg, fb, dt):
    """At the start of grid step k: whether it and step k+1 are tried as one double step
    (double_step_due, in a mode that allows one); returns (doubled, double_ok, h_left), the
    trigger spent once tried."""
    if double_step_due(double_ok, double_on, s, h_left, grade_h, k, n_steps, y, p, dt):
        if double_mode_ok(step_mode(y, p, s, cfg, fb)[0]):
            return True, False, 2.0 * dt
        return False, False, h_left
    return False, double_ok, h_left


@inline
def double_mode_ok(mode):
    """A double grid step is taken in the modes whose step is a plain ROS34PW2 step: not at
    the current limit, where I_M is set to its exact solution after the step."""
    return mode < MODE_SLIP_ILIM


#: judge_step's verdicts on a controlled slipping step
STEP_KEPT, DOUBLE_REFUSED, STEP_REFUSED = 0, 1, 2


@inline
def judge_step(err, doubled, y, y_new, p, s, band, band_now, limits_on, cfg, fb, side0, h_try, dt, err_cap,
               err_level):
    """The error control's verdict on a slipping step from y to y_new with scaled error
    ``err``, shared by simulate_sample and the jets (engine.closed_loop, on the values):
    (verdict, double_ok, err_cap, err_level).

    A double step is kept where err <= DOUBLE_ERR_MAX and it ends without a switch (with
    limits, no saturation transition either) and no grazed one (graze_cut); else
    DOUBLE_REFUSED: grid step k is taken as it would have been. Any other step updates the
    next step's cap and is STEP_REFUSED (retaken smaller) where err > 1, down to
    ERR_STEP_FLOOR, or where it grazed a surface: it is then retaken up to the graze
    (err_cap = the cut, err_level = GRAZE_LEVEL), once.
    """
    if doubled:
        if (err > DOUBLE_ERR_MAX or switched(y_new, p, s, band_now)
                or (limits_on and event_switched(y_new, p, s, band_now, cfg, fb, side0))
                or graze_cut(y, y_new, p, s, band, band_now, h_try) > 0.0):
            return DOUBLE_REFUSED, False, err_cap, err_level
        return STEP_KEPT, err < DOUBLE_ERR_MAX, err_cap, err_level
    cut = err_level != GRAZE_LEVEL or h_try != err_cap  # this step is no graze's retake
    err_cap, err_level = next_step_cap(h_try, err, dt)
    double_ok = h_try == dt and err < DOUBLE_BELOW
    if err > 1.0 and h_try > ERR_STEP_FLOOR * dt:
        return STEP_REFUSED, double_ok, err_cap, err_level
    if cut:
        h_cut = graze_retake(y, y_new, p, s, band, band_now, h_try, dt)
        if h_cut > 0.0:
            return STEP_REFUSED, False, h_cut, GRAZE_LEVEL
    return STEP_KEPT, double_ok, err_cap, err_level


@inline
def judge_fixed_step(y, y_new, p, s, band, band_now, h_try, dt, err_level):
    """judge_step's graze test for fixed steps (rtol = inf), shared by simulate_sample and
    the jets (on the values): (verdict, err_cap, err_level). A slipping step to retake up to
    a graze (graze_retake) is STEP_REFUSED with err_cap = the cut and err_level =
    GRAZE_LEVEL; its retake, and any other step, is kept, and the cap is lifted (err_cap =
    inf): with fixed steps it holds for the one retake only."""
    if err_level != GRAZE_LEVEL:
        h_cut = graze_retake(y, y_new, p, s, band, band_now, h_try, dt)
        if h_cut > 0.0:
            return STEP_REFUSED, h_cut, GRAZE_LEVEL
    return STEP_KEPT, math.inf, 0


@inline
def graze_retake(y, y_new, p, s, band, band_now, h_try, dt):
    """The size to retake a slipping step of h_try that ends unswitched at, up to a graze
    inside it (graze_cut), or 0.0: no graze, or a cut within step_plan's 1e-9 dt sliver of
    the step, which would be the step again, refused again."""
    if switched(y_new, p, s, band_now):
        return 0.0
    h_cut = graze_cut(y, y_new, p, s, band, band_now, h_try)
    return h_cut if h_cut > 0.0 and h_try - h_cut > 1e-9 * dt else 0.0


#: err_level of a step retaken up to a graze (judge_step): no cached level's matrix
GRAZE_LEVEL = -1
#: |h00..h11| of the cubic Hermite basis on [0, 1]: the end slopes' terms are at most 4/27
#: of the slope each, so a margin further from the surface than this bound at both ends
#: cannot reach it inside the step
HERMITE_SLOPE_BOUND = 4.0 / 27.0


@inline
def graze_cut(y, y_new, p, s, band, band_now, h):
    """Where a slipping step from y to y_new (no switch at its end) crossed a motion surface
    twice inside: the step's size up to the interpolant's extremum past the surface, s, or
    0.0 where it did not.

    A switch is found from the margin's sign at the step's end, which misses a rate that
    dips through the surface and back within one step (a reversal, or a fall into the
    armed velocity band), or one that rises out of the band and falls back in (stick_band_rad_s:
    a rate that left the band is stuck again where it falls back in). The rate along the
    step is its cubic Hermite interpolant (the end values and accelerations;
    metrics.hermite_peak, which the prediction's peaks use too); where its interior extremum
    is past the surface, the step is retaken up to the extremum, whose end then has crossed
    (the search locates the crossing) or is armed.
    """
    if s == 0.0:
        return 0.0
    m0 = s * y[BETA_DOT]
    m1 = s * y_new[BETA_DOT]
    w0 = s * rate_acceleration(y, p, s)
    w1 = s * rate_acceleration(y_new, p, s)
    reach = HERMITE_SLOPE_BOUND * h * (abs(w0) + abs(w1))
    # both ends are on the inside, so an extremum past the surface is interior
    if m0 > band_now and min(m0, m1) - band_now < reach:  # (a step from the surface leaves it)
        t, v = hermite_peak(0.0, h, m0, m1, w0, w1, -1.0)
        if v <= band_now:
            return t
    if band > 0.0 and band_now == 0.0 and m1 <= band and max(m0, m1) + reach > band:
        t, v = hermite_peak(0.0, h, m0, m1, w0, w1, 1.0)
        if v > band:
            return t
    return 0.0


@inline
def graded_size(grade_h, grade_i, grade_n, h_left):
    """Size of graded sub-step ``grade_i`` of ``grade_n`` of a segment of length grade_h (the last ends it)."""
    if grade_i >= grade_n - 1:
        return h_left
    h = grade_h * (2.0 ** grade_i) / (2.0 ** grade_n - 1.0)
    return h if h < h_left else h_left


@inline
def grid_step_start(k, n_steps, dt, t_end, grade_h, grade_i, grade_next):
    """Start of grid step k: its length, and the graded segment a switch asked for.
    Returns (h_left, grade_h, grade_i, grade_next)."""
    h_left = dt if k < n_steps - 1 else t_end - (n_steps - 1) * dt
    if grade_next:
        return h_left, h_left, 0, False
    return h_left, grade_h, grade_i, False


#: The Dahl law is the one stiff term left explicit (its rate depends on the state, so it
#: cannot sit in the stored stage matrix). Its stiffness while slipping is
#: lambda_D = sigma*D'(a)*|beta_dot|/T_DL; a (sub-)step is capped at DAHL_STEP/lambda_D.
#: During the fast first second of a step response (|beta_dot| ~ 1 rad/s, lambda_D up to
#: ~200 1/s) a 0.05 s step has h*lambda_D ~ 3: the explicit Dahl state then lagged by
#: ~0.3 in-lbf, a torque bias that left the angle ~2e-5 rad off the reference at the first
#: peak and at every later stick (the T_C+20 % W/O case sticks 6e-6 rad inside its 2 %
#: band). With the cap at 0.25 the error is ~2e-7 rad, for ~20 extra sub-steps per run.
#: The cap is a continuous function of the state, so it adds no discontinuity.
DAHL_STEP = 0.25
#: ... floored at this fraction of dt_s, which bounds the cost of a pathological run
DAHL_STEP_FLOOR = 1e-3
#: a step this small (a fraction of dt_s) is accepted whatever its error estimate, which
#: bounds the cost of a run the tolerances cannot be met on (it counts its rejections too)
ERR_STEP_FLOOR = 1e-6


@inline
def dahl_step_cap(y, p, s, dt):
    """Largest (sub-)step from y that keeps h*lambda_D <= DAHL_STEP (s; inf while stuck)."""
    if s == 0.0:
        return math.inf
    a = 1.0 - y[T_D] * s * p[INV_T_DL]
    lam = p[SIGMA] * dahl_shape_slope(a, p[N_D]) * abs(y[BETA_DOT]) * p[INV_T_DL]
    if lam * dt <= DAHL_STEP:
        return math.inf
    return max(DAHL_STEP / lam, DAHL_STEP_FLOOR * dt)


@inline
def step_plan(cap, grade_h, grade_i, grade_n, h_left, dt):
    """(size of the next (sub-)step, whether it is a full grid step with its stored matrix,
    whether it is the whole planned (graded) sub-step rather than a piece cut by ``cap``)."""
    if grade_h > 0.0:
        h = graded_size(grade_h, grade_i, grade_n, h_left)
    elif h_left != dt:
        h = h_left  # the horizon's last, shorter step, or the rest of a cut grid step
    else:
        h = dt
    if cap < h and h - cap > 1e-9 * dt:  # (a cap within round-off of the rest takes the rest: no sliver step)
        return cap, False, False
    return h, h == dt and grade_h == 0.0, True


@inline
def after_accept(h, whole, h_left, grade_h, grade_i):
    """Step bookkeeping after a (sub-)step of size h without a switch: (h_left, grade_h, grade_i).
    A graded sub-step cut into pieces by the Dahl cap moves on to the next size only
    once it is ``whole``."""
    h_left = h_left - h if h < h_left else 0.0
    if grade_h > 0.0:
        if whole:
            grade_i += 1
        if h_left == 0.0:
            grade_h = 0.0
    return h_left, grade_h, grade_i


@inline
def after_switch(h, h_left, lside):
    """After a switch h into the step (``lside``: event_margin's), the rest of the step is
    graded, and so is the next one. Returns (h_left, grade_h, grade_i, grade_next, grade_n)."""
    h_left = h_left - h if h < h_left else 0.0
    return h_left, h_left, 0, True, GRADED_SUBSTEPS_MOTION if lside == MOTION else GRADED_SUBSTEPS


@inline
def mode_after_switch(s, net_torque, limit):
    """The motion mode after a switch from mode s, given the torque static friction must hold."""
    if s != 0.0 and abs(net_torque) <= limit:
        return 0.0  # slip -> stick
    return sign(net_torque)  # reversal, or breakaway from stick


@inline
def initial_direction(y, p):
    """The direction of motion at t = 0+ from the state y: slipping (+-1.0) where the start's
    torque exceeds what static friction holds, else 0.0 (stuck)."""
    n_torque = holding_torque(y, p)
    return sign(n_torque) if abs(n_torque) > holding_limit(p) else 0.0


@inline
def step_end_switch(y_new, p, s, band_now, limits_on, cfg, fb, side0):
    """Whether a step ending at y_new crossed a switching surface, and which: (event, lside).
    event: the motion mode's surface (switched); lside: MOTION, or with limits and no motion
    event the clamp's side at the step's start (side0) where the clamp changed within the
    step (event_switched). Either asks for the crossing to be located."""
    event = switched(y_new, p, s, band_now)
    lside = MOTION
    if limits_on and not event:
        lside = side0
        if not event_switched(y_new, p, s, band_now, cfg, fb, lside):
            lside = MOTION
    return event, lside


@inline
def held_in_band(event, band_now, y, p):
    """Whether a located motion event at y switches the mode: a rate falling into the armed
    velocity band (band_now > 0) is a stick only where static friction holds the torque;
    else the gimbal slips on to beta_dot = 0."""
    return event and not (band_now > 0.0 and abs(holding_torque(y, p)) > holding_limit(p))


@inline
def step_mode(y, p, s, cfg, fb):
    """(mode, side) from state y: which linear part applies (stuck or slipping, voltage free,
    at the bus or at the current limit) and the clamp's side (control.limit_state), which
    the step's saturation event and the exact current at the limit start from."""
    side, kind = limit_state(command_voltage(y, p, cfg, fb), y, p, cfg)
    if kind == LIMIT_BUS:
        return (MODE_STICK_SAT if s == 0.0 else MODE_SLIP_SAT), side
    if kind == LIMIT_CURRENT:
        return (MODE_STICK_ILIM if s == 0.0 else MODE_SLIP_ILIM), side
    return (MODE_STICK if s == 0.0 else MODE_SLIP), side


@inline
def current_at_limit(i0, h, p, cfg, side):
    """I_M after h seconds at the current limit, A: there V_M = K_BEMF*beta_dot +
    side*R_M*i_limit_A, so dI_M/dt = R_M*(side*i_limit_A - I_M)/L_M whatever the rest of
    the state does, and this is its exact solution. It replaces the W-method's value, whose
    stability function is negative for some h*R_M/L_M and overshot the limit by 0.1 %."""
    target = side * cfg[CFG_ILIM]
    return target + (i0 - target) * math.exp(-p[R_M] * h * p[INV_L_M])


@inline
def switching_margin(y, p, s, band):
    """>= 0 inside the current mode, < 0 (stuck) or <= 0 (slipping) once it must switch.

    Slipping, the surface is s*beta_dot = band: the rate reaching zero (band = 0: reversal
    or stick) or, with an armed velocity band (:func:`armed_band`), falling into it.
    """
    if s != 0.0:
        return s * y[BETA_DOT] - band
    return holding_limit(p) - abs(holding_torque(y, p))


@inline
def armed_band(y, s, band):
    """The velocity band that applies to a step starting at y: the band while slipping
    faster than it, else 0. Only a rate falling INTO the band is tested, so a breakaway,
    which starts at rest inside the band, is not stuck again on its way out."""
    return band if (band > 0.0 and s != 0.0 and s * y[BETA_DOT] > band) else 0.0


@inline
def switched(y, p, s, band):
    g = switching_margin(y, p, s, band)
    return g <= 0.0 if s != 0.0 else g < 0.0


#: ``lside`` of a motion event (event_margin): the surfaces of switching_margin
MOTION = 2


@inline
def event_margin(y, p, s, band, cfg, fb, lside):
    """The switching function being located: the motion mode's (lside == MOTION) or the
    voltage clamp's (lside = the clamp's side at the step's start, step_mode). A saturation
    transition changes no state and the right-hand side is continuous across it, but its
    kink inside a step costs the W-method its order (the current overshot its limit by 1 %
    at a bang-bang reversal), so it is located like a stick or a breakaway."""
    if lside == MOTION:
        return switching_margin(y, p, s, band)
    return limit_margin(command_voltage(y, p, cfg, fb), y, p, cfg, lside)


@inline
def event_switched(y, p, s, band, cfg, fb, lside):
    g = event_margin(y, p, s, band, cfg, fb, lside)
    if lside == MOTION:
        return g <= 0.0 if s != 0.0 else g < 0.0
    return g < 0.0


@inline
def illinois_point(lo, hi, g_lo, g_hi):
    """Next trial step size of the Illinois regula falsi (bisection if the secant leaves the bracket)."""
    if g_hi == g_lo:
        return 0.5 * (lo + hi)
    t = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
    return t if lo < t < hi else 0.5 * (lo + hi)


@inline
def illinois_update(t, g, crossed, lo, hi, g_lo, g_hi, side):
    """Shrink the bracket to t; halve the stale end's value when one end is kept twice."""
    if crossed:
        if side == -1:
            g_lo *= 0.5
        return lo, t, g_lo, g, -1
    if side == 1:
        g_hi *= 0.5
    return t, hi, g, g_hi, 1


@inline
def tangent_slope(y, g, rate, h, p, s, band, cfg, fb, lside, probe):
    """d/dt of the event margin at y (margin g) moving at ``rate``: its difference over the
    tangent step h, exact for the affine margins of event_margin, so no second
    transcription of their gradients is needed."""
    for j in range(y.shape[0]):
        probe[j] = y[j] + h * rate[j]
    return (event_margin(probe, p, s, band, cfg, fb, lside) - g) / h


#: Hermite-interpolant iterations before the first step is taken (locate_switch)
HERMITE_ITERATIONS = 40
#: a located event is within this fraction of the step of the root of its margin (5e-15 s
#: at a 0.05 s step, a few ulps of t at t ~ 10 s): the margin's own round-off
ROOT_TIME_TOL = 1e-13
#: both event searches stop once their bracket is this fraction of the step wide (4e-13
#: of a 0.05 s step: 2e-14 s, 1.4 ulps of t at t = 100 s). A margin near its root is the
#: difference of much larger terms: the breakaway's, the holding limit (12 in-lbf in the
#: preset) less a holding torque that changes by only 0.01-0.03 in-lbf over the step; a
#: reversal's, beta_dot, whose value near 0 carries the round-off of the step's increments
#: (on the bench samples, 1e-18 rad/s at the last trials, where the bracket's ends were
#: 1e-6 rad/s). That round-off moves the root by 1e-13 to 1e-12 of the step, and the
#: corrections land on either side of it. Bisecting it down to 1e-15 of the step (the
#: earlier stop) took 11.7 flows a breakaway on the bench samples (10-24 in half of them;
#: 3.6 with this stop) and 2.71 partial steps a slipping event (2.60 with it).
ROOT_BRACKET_TOL = 4.0 * ROOT_TIME_TOL


@inline
def newton_aim(t, g, gd, crossed, h, push):
    """Both event searches' Newton correction from trial t (margin g, its rate gd, whether
    it crossed) in a step of h: (whether t is the event, the next trial, push).

    A crossed trial within ROOT_TIME_TOL of a step of the root is the event. Otherwise the
    next trial is aimed ROOT_TIME_TOL/2 of a step past the root, so the iteration ends on a
    crossed point instead of creeping up to the root from the unswitched side; where it has
    converged from that side anyway (the root within ROOT_TIME_TOL), it steps over the root
    by ``push``: ROOT_TIME_TOL of a step, doubled at each such trial. The next trial may
    leave the bracket (a zero or NaN slope gives NaN): the caller falls back then.
    """
    to_root = -g / gd if gd != 0.0 else math.nan
    if abs(to_root) <= ROOT_TIME_TOL * h:
        if crossed:
            return True, t, push  # on the switched side, within round-off of the root
        push = max(2.0 * push, ROOT_TIME_TOL * h)
        return False, t + push, push
    return False, t + (to_root + 0.5 * ROOT_TIME_TOL * h), push


@borrow
def locate_switch(u, h, g_hi, p, s, band, cfg, fb, filters, nf, jac, minvs, mwork, work, ys, f, buf, out, lside,
                  f0, f1, yt, probe):
    """Step size in (0, h] at which the step map from u crosses the switching surface
    (:func:`event_margin` with ``lside``); ``out`` holds the step's end at h on entry and
    the state at the returned size on exit, taken on the switched side of the surface so
    the event cannot be found twice.

    The first trial is the root of the margin along the step's cubic Hermite interpolant
    (rates at both ends, no step taken). From there Newton's method on the step map itself
    (partial_step), its slope the margin's rate at the trial point, then secants through
    the last two trials (:func:`newton_aim`): 2.6 partial steps an event on the bench
    samples, where Illinois regula falsi took about eight. Kept inside the bracket
    (bisection when a trial leaves it), so the event never lands on the step's end instead
    of its instant (issue 11 item 5's T_C = 7.2 against 7.199999999999999). It stops on a
    crossed point with |margin| <= 1e-14 of the bracket's or within ROOT_TIME_TOL of a step
    of the root, or once the bracket is ROOT_BRACKET_TOL of the step wide.
    """
    g_lo = event_margin(u, p, s, band, cfg, fb, lside)
    scale = max(abs(g_lo), abs(g_hi))
    # a crossed point with |margin| <= tol is the event, and so is one whose root is within
    # ROOT_TIME_TOL of a step away (the margin's round-off exceeds tol where it is the
    # difference of larger terms)
    tol = 1e-14 * scale
    # the first trial: the root of the margin on the interpolant
    closed_loop_rhs(u, p, s, cfg, fb, filters, nf, f0)
    closed_loop_rhs(out, p, s, cfg, fb, filters, nf, f1)
    lo = 0.0
    hi = h
    glo = g_lo
    ghi = g_hi
    side = 0
    t = hi
    for _ in range(HERMITE_ITERATIONS):
        t = illinois_point(lo, hi, glo, ghi)
        dense_state(u, out, f0, f1, t, h, yt)
        g = event_margin(yt, p, s, band, cfg, fb, lside)
        lo, hi, glo, ghi, side = illinois_update(t, g, event_switched(yt, p, s, band, cfg, fb, lside), lo, hi, glo,
                                                 ghi, side)
        if abs(g) <= 1e-15 * scale or hi - lo <= 1e-15 * h:
            break
    # Newton, then secants, on the step map
    lo = 0.0
    hi = h
    at_hi = False  # whether out holds a partial step's state at hi
    push = 0.0
    t_prev = 0.0
    g_prev = g_lo
    for it in range(60):
        partial_step(u, t, jac, minvs, mwork, p, s, cfg, fb, filters, nf, work, ys, f, buf, yt)
        g = event_margin(yt, p, s, band, cfg, fb, lside)
        crossed = event_switched(yt, p, s, band, cfg, fb, lside)
        if crossed:
            hi = t
            copy_state(yt, out)
            at_hi = True
        else:
            lo = t
        if hi - lo <= ROOT_BRACKET_TOL * h + 1e-300:
            break
        if it == 0 or t == t_prev or g == g_prev:
            closed_loop_rhs(yt, p, s, cfg, fb, filters, nf, f0)
            gd = tangent_slope(yt, g, f0, h, p, s, band, cfg, fb, lside, probe)
        else:
            gd = (g - g_prev) / (t - t_prev)
        t_prev = t
        g_prev = g
        if crossed and abs(g) <= tol:
            break
        done, tn, push = newton_aim(t, g, gd, crossed, h, push)
        if done:
            break
        if not (lo < tn < hi):
            tn = 0.5 * (lo + hi)
        t = tn
    if not at_hi:
        partial_step(u, hi, jac, minvs, mwork, p, s, cfg, fb, filters, nf, work, ys, f, buf, out)
    return hi


#: ladder slots of the stuck modes (stuck_slot): the forcing at a limit depends on its side
N_STUCK_SLOTS = 5
#: ``levels`` of a slot whose ladder is not built yet
UNBUILT = -2


@inline
def stuck_slot(mode, side):
    """Ladder slot of a stuck mode and clamp side (step_mode)."""
    if mode == MODE_STICK:
        return 0
    if mode == MODE_STICK_SAT:
        return 1 if side > 0 else 2
    return 3 if side > 0 else 4


@borrow
def stuck_generator(jac, y, p, cfg, fb, filters, nf, f, gen):
    """The stuck loop as a linear system: gen = [[A, b], [0, 0]] ((n+1, n+1)).

    While stuck, beta, beta_dot and T_D are frozen, the Dahl and Coulomb terms vanish and
    the filters' Dahl rows are linear, so the closed loop is affine in y with A = ``jac``,
    the stuck mode's linear_part (tests/engine/test_model_guards.py checks it against the
    probed Jacobian, entry by entry), and b = f(y) - A y, read off closed_loop_rhs at a
    state y in that mode: the forcing is not written a second time.
    """
    n = y.shape[0]
    closed_loop_rhs(y, p, 0.0, cfg, fb, filters, nf, f)
    for i in range(n):
        acc = f[i]
        for j in range(n):
            gen[i, j] = jac[i, j]
            acc -= jac[i, j] * y[j]
        gen[i, n] = acc
        gen[n, i] = 0.0
    gen[n, n] = 0.0


@borrow
def build_stuck_flow(slot, jac, y, p, cfg, fb, filters, nf, dt, f, gens, lads, levels, lwork, trows):
    """Build slot's generator, ladder and holding torque's rate row (torque_rate_row, in
    trows[slot]) from a state y in its mode, once (levels[slot] stays UNBUILT until then; -1
    after: not finite). Returns whether it was built now."""
    if levels[slot] != UNBUILT:
        return False
    stuck_generator(jac, y, p, cfg, fb, filters, nf, f, gens[slot])
    levels[slot] = build_ladder(gens[slot], dt, lads[slot], lwork)
    torque_rate_row(gens[slot], p, f, trows[slot])
    return True


@borrow
def torque_rate_row(gen, p, probe, out):
    """out ((n+1,)): the row r with dN/dt = r . [y, 1] along the stuck flow of generator gen
    ((n+1, n+1)), N = plant.holding_torque, which is linear in y: its row is probed at unit
    states (probe: (n,) scratch), so the model is not written a second time."""
    n = probe.shape[0]
    for j in range(n):
        probe[j] = 0.0
    for j in range(n + 1):
        out[j] = 0.0
    base = holding_torque(probe, p)
    for i in range(n):
        probe[i] = 1.0
        w = holding_torque(probe, p) - base
        probe[i] = 0.0
        if w != 0.0:
            for j in range(n + 1):
                out[j] += w * gen[i, j]


@inline
def affine_row(row, y):
    """row . [y, 1] for an augmented row ((n+1,)) and a state y ((n,))."""
    n = y.shape[0]
    acc = row[n]
    for j in range(n):
        acc += row[j] * y[j]
    return acc


@inline
def stuck_graze_time(y, y_new, p, trow, h):
    """Where a stuck step from y to y_new over h (both held: no breakaway at its end) may have
    broken away inside: the time of the holding torque's interior extremum past the holding
    limit, or 0.0.

    The breakaway test reads the margin at the step's end, which misses a drive torque that
    rises past the limit and falls back within one step: at the preset's K_s the plant-form
    filter rings while the gimbal is held, and the torque's swing can peak between two grid
    points. (Main-job sample 5928 at rtol 1e-6: past the limit for 37 ms of a 50 ms step, by
    6e-4 in-lbf; it broke away 4.7 s late.) The torque along the step is its cubic Hermite
    interpolant from the end values and rates (trow, torque_rate_row; metrics.hermite_peak,
    as integrate.graze_cut does for a slipping rate); the 4/27 bound clears most steps.
    """
    lim = holding_limit(p)
    n0 = holding_torque(y, p)
    n1 = holding_torque(y_new, p)
    r0 = affine_row(trow, y)
    r1 = affine_row(trow, y_new)
    reach = HERMITE_SLOPE_BOUND * h * (abs(r0) + abs(r1))
    if max(n0, n1) + reach > lim:
        t, v = hermite_peak(0.0, h, n0, n1, r0, r1, 1.0)
        if v > lim:
            return t
    if min(n0, n1) - reach < -lim:
        t, v = hermite_peak(0.0, h, n0, n1, r0, r1, -1.0)
        if v < -lim:
            return t
    return 0.0


@borrow
def stuck_graze_step(y, h, p, lad, levels, gen, trow, dt, fw, yt, y_new):
    """The size of a stuck step from y over h, ending held at y_new, once a breakaway inside
    it is accounted for (stuck_graze_time): the interpolant's extremum, or one Newton step
    from it toward the exact flow's own, where the exact flow has broken away there (its
    state then in y_new, on the switched side, for locate_stuck_event), else h. Shared by
    simulate_sample and the jets (on the values); fw: (4, n+1), yt: (n,) scratch."""
    t = stuck_graze_time(y, y_new, p, trow, h)
    if t > 0.0:
        stuck_flow(lad, levels, gen, dt, y, t, fw, yt)
        if switched(yt, p, 0.0, 0.0):
            copy_state(yt, y_new)
            return t
        # the interpolant's peak time is not the flow's: one Newton step on the exact
        # torque's rate (dN/dt = r . x, d2N/dt2 = r . G x) toward the flow's own peak
        rate(gen, fw[1], fw[2])
        curv = 0.0
        for j in range(y.shape[0]):
            curv += trow[j] * fw[2, j]
        if curv != 0.0:
            t2 = t - affine_row(trow, yt) / curv
            if 0.0 < t2 < h:
                stuck_flow(lad, levels, gen, dt, y, t2, fw, yt)
                if switched(yt, p, 0.0, 0.0):
                    copy_state(yt, y_new)
                    return t2
    return h


@borrow
def breakaway_before_transition(y, h, p, cfg, fb, lad, levels, gen, trow, dt, fw, probe, yt, out):
    """A stuck step cut at a saturation transition (locate_stuck_event; its state at h in
    out) is a held step up to it: tested for a breakaway inside [0, h] (stuck_graze_step)
    and for one already past at h. (h, False), or the breakaway's step size, located on the
    exact flow, and True, with its state in out. Shared by simulate_sample and the jets."""
    crossed = switched(out, p, 0.0, 0.0)
    h_b = h
    if not crossed:
        h_b = stuck_graze_step(y, h, p, lad, levels, gen, trow, dt, fw, yt, out)
    if crossed or h_b < h:
        g = event_margin(out, p, 0.0, 0.0, cfg, fb, MOTION)
        return locate_stuck_event(y, h_b, g, p, 0.0, cfg, fb, MOTION, lad, levels, gen, dt, fw, probe, yt, out), True
    return h, False


@borrow
def stuck_flow(lad, levels, gen, dt, y, h, fw, out):
    """out = the exact stuck flow over h (0 <= h <= dt) from y; fw: (4, n+1) scratch."""
    n = y.shape[0]
    for j in range(n):
        fw[0, j] = y[j]
    fw[0, n] = 1.0
    flow(lad, levels, gen, dt, h, fw[0], fw[1], fw[2:4])
    for j in range(n):
        out[j] = fw[1, j]


@inline
def stuck_grid_step(lads, slot, y, out):
    """out = the exact stuck flow over a whole grid step from y: the ladder's top rung
    exp(G dt) times [y, 1], the product :func:`stuck_flow` takes at h = dt, term for term
    in the rows it computes (so bitwise the same, but for the sign of a frozen zero),
    inlined: most steps of a run are stuck ones, and the call with its array arguments and
    views cost more than the product (measured: an always-stuck run, 105 ns a step at n = 5)."""
    n = y.shape[0]
    for i in range(n):
        if i == BETA or i == BETA_DOT or i == T_D:
            # frozen while stuck: the generator's rows are zero, so these rows of exp(G dt)
            # are unit rows, and the product's sum is y[i] exactly (but for a zero's sign)
            out[i] = y[i]
            continue
        acc = 0.0
        for j in range(n):
            acc += lads[slot, 0, i, j] * y[j]
        acc += lads[slot, 0, i, n] * 1.0
        out[i] = acc


@inline
def margin_rate(y, g, h, p, band, cfg, fb, lside, fw, probe):
    """d/dt of the (affine, while stuck) event margin along the stuck flow at y, where the
    margin is g and the rate fw[1] (n entries): :func:`tangent_slope`."""
    return tangent_slope(y, g, fw[1], h, p, 0.0, band, cfg, fb, lside, probe)


@borrow
def locate_stuck_event(y, h, g_hi, p, band, cfg, fb, lside, lad, levels, gen, dt, fw, probe, yt, out):
    """Step size in (0, h] at which the exact stuck flow from y crosses the switching
    surface (event_margin with ``lside``: the breakaway, or a saturation transition while
    stuck); the state there in out, on the switched side. ``out`` holds the state at h.

    Newton's method on the exact flow (:func:`newton_aim`), kept inside the bracket: where a
    Newton step leaves it, Illinois regula falsi while the bracket is wider than 1e-3 of
    the step, bisection below that. The margin is a smooth sum of exponentials in t: 3.6
    flows an event on the bench samples, more (6-17) where the current's 1 ms transient
    curves it. It stops as :func:`locate_switch` does, on a crossed point with |margin| <=
    1e-14 of the bracket's or within ROOT_TIME_TOL of a step of the root, or once the
    bracket is ROOT_BRACKET_TOL of the step wide, so the event is never left at the step's
    end. The root is a smooth function of the parameters (issue 11 item 5's T_C = 7.2
    against 7.199999999999999).
    """
    n = y.shape[0]
    lo = 0.0
    hi = h
    g_lo = event_margin(y, p, 0.0, band, cfg, fb, lside)
    scale = max(abs(g_lo), abs(g_hi))
    t = illinois_point(lo, hi, g_lo, g_hi)
    push = 0.0
    side = 0
    for _ in range(60):
        stuck_flow(lad, levels, gen, dt, y, t, fw, yt)
        g = event_margin(yt, p, 0.0, band, cfg, fb, lside)
        crossed = event_switched(yt, p, 0.0, band, cfg, fb, lside)
        # the bracket's stale end is halved for the fallback's secant (Illinois): a plain
        # secant kept the start's end, and on a margin curved by the current's 1 ms
        # transient it crept to the root by 7 % of the bracket a try, and stopped at 60
        # tries 3.3 ms past it (tests/engine/test_linear_flow.py)
        lo, hi, g_lo, g_hi, side = illinois_update(t, g, crossed, lo, hi, g_lo, g_hi, side)
        if crossed:
            copy_state(yt, out)
        if (crossed and abs(g) <= 1e-14 * scale) or hi - lo <= ROOT_BRACKET_TOL * h + 1e-300:
            break
        for j in range(n):
            fw[0, j] = yt[j]
        fw[0, n] = 1.0
        rate(gen, fw[0], fw[1])
        gd = margin_rate(yt, g, h, p, band, cfg, fb, lside, fw, probe)
        done, tn, push = newton_aim(t, g, gd, crossed, h, push)
        if done:
            break
        if not (lo < tn < hi):
            tn = illinois_point(lo, hi, g_lo, g_hi) if hi - lo > 1e-3 * h else 0.5 * (lo + hi)
        t = tn
    return hi


@borrow
def leap_rows(p, cfg, fb, gen, probe, rows):
    """The functional rows of engine.stuck_leaps on the augmented state [y, 1] of the quiet
    stuck slot (no limits: all four are affine in y), probed from holding_torque and
    applied_voltage at unit states, so the model is not written a second time; the torque's
    rate from the slot's generator gen (torque_rate_row)."""
    n = probe.shape[0]
    for j in range(n):
        probe[j] = 0.0
    t_base = holding_torque(probe, p)
    v_base = applied_voltage(probe, p, cfg, fb)
    for j in range(n):
        probe[j] = 1.0
        rows[F_TORQUE, j] = holding_torque(probe, p) - t_base
        rows[F_CURRENT, j] = probe[I_M]
        rows[F_VOLTAGE, j] = applied_voltage(probe, p, cfg, fb) - v_base
        probe[j] = 0.0
    rows[F_TORQUE, n] = t_base
    rows[F_CURRENT, n] = 0.0
    rows[F_VOLTAGE, n] = v_base
    torque_rate_row(gen, p, probe, rows[F_TORQUE_RATE])


@inline
def _inside(a, b, spread, limit):
    """Whether a chord from a to b, widened by spread, stays strictly within +-limit."""
    return max(abs(a), abs(b)) + spread < limit


#: the most leap lengths tried with a product (the first is the longest the end values'
#: extrapolation allows)
LEAP_TRIES = 2
#: after a stuck grid step that could not leap, the next try waits this many grid steps,
#: twice as many after each further refusal in the same stuck interval (leaps between
#: refusals do not reset it), up to LEAP_WAIT_MAX. A run held stuck, its voltage setting
#: new peaks on a ringing filter's swings, paid a refused try every few steps otherwise.
LEAP_COOLDOWN = 8
LEAP_WAIT_MAX = 256
#: a sequence whose chord bound is below this fraction of its end values is affine but
#: for round-off (K_s = 0: the ramp of a held gimbal's winding-up integrator): its largest
#: value is at an end within this fraction, so a leap may set a new peak there
PEAK_SLACK = 1e-9


@inline
def _peak_ok(a, b, spread, peak):
    """Whether a leap's values from a to b (chord bound spread) keep the peak so far, or
    set a new one only at an end (affine to round-off)."""
    return _inside(a, b, spread, peak) or spread <= PEAK_SLACK * max(abs(a), abs(b))


@inline
def _leap_passes(bounds, q, y_prev, t0, t1, limit, r0, r1, dt, i0, i1, peak_i, v0, v1, peak_v):
    """Whether a leap of 2^q steps whose holding torque, its rate, I_M and V_M run from t0,
    r0, i0, v0 to t1, r1, i1, v1 stays stuck at every grid point, clears every grid step's
    test for a breakaway inside it (stuck_graze_time's slope bound, on the bounds of both)
    and sets no peak but at its end."""
    reach = 2.0 * HERMITE_SLOPE_BOUND * dt * (max(abs(r0), abs(r1)) + chord_bound(bounds, q, F_TORQUE_RATE, y_prev))
    return (_inside(t0, t1, chord_bound(bounds, q, F_TORQUE, y_prev) + reach, limit)
            and _peak_ok(i0, i1, chord_bound(bounds, q, F_CURRENT, y_prev), peak_i)
            and _peak_ok(v0, v1, chord_bound(bounds, q, F_VOLTAGE, y_prev), peak_v))


@borrow
def try_leap(y_prev, y, p, cfg, fb, v0, acc, room, dt, rows, powers, bounds, out):
    """The level q of the longest leap (2^q stuck grid steps, engine.stuck_leaps) from the
    grid state y that no switch can interrupt and that sets no new peak but at its end,
    with its end state in out and the end voltage; (0, 0.0): none. y_prev: the state a
    stuck grid step before y; v0: V_M at y; room: the most grid steps the leap may cover;
    rows: leap_rows'."""
    limit = holding_limit(p) * (1.0 - LEAP_SLACK)
    pv, pi = metrics_peaks(acc)
    pv *= 1.0 - LEAP_SLACK
    pi *= 1.0 - LEAP_SLACK
    t0 = holding_torque(y, p)
    r0 = affine_row(rows[F_TORQUE_RATE], y)
    i0 = y[I_M]
    d_t = t0 - holding_torque(y_prev, p)
    d_r = r0 - affine_row(rows[F_TORQUE_RATE], y_prev)
    d_i = i0 - y_prev[I_M]
    d_v = v0 - applied_voltage(y_prev, p, cfg, fb)
    q = LEAP_LEVELS
    while q >= 1 and 2 ** q > room:
        q -= 1
    # the longest leap whose end values, extrapolated from the last step, would pass
    while q >= 1:
        n_steps = 2.0 ** q
        if _leap_passes(bounds, q, y_prev, t0, t0 + n_steps * d_t, limit, r0, r0 + n_steps * d_r, dt, i0,
                        i0 + n_steps * d_i, pi, v0, v0 + n_steps * d_v, pv):
            break
        q -= 1
    tries = 0
    while q >= 1 and tries < LEAP_TRIES:
        leap_state(powers, q, y, out)
        v1 = applied_voltage(out, p, cfg, fb)
        if _leap_passes(bounds, q, y_prev, t0, holding_torque(out, p), limit, r0, affine_row(rows[F_TORQUE_RATE], out),
                        dt, i0, out[I_M], pi, v0, v1, pv):
            return q, v1
        q -= 1
        tries += 1
    return 0, 0.0


@inline
def sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


#: The state sizes simulate_sample is compiled for as constants: without the sensitivity
#: filter (K_s = 0) and with one first-order filter, each without and with the derivative
#: filter (paper-fit; ssf). A constant size lets LLVM unroll and keep in registers the
#: loops over the state and the stage matrices (measured: see BENCHMARKS.md, 2026-12-24);
#: any other size takes the general compilation. Each size is one more compilation of
#: simulate_sample (cold cache).
SPECIALISED_SIZES = (N_BASE, N_BASE + FILTER_STRIDE, N_BASE + 1, N_BASE + FILTER_STRIDE + 1)
SIZE_A = (0,) * SPECIALISED_SIZES[0]
SIZE_B = (0,) * SPECIALISED_SIZES[1]
SIZE_C = (0,) * SPECIALISED_SIZES[2]
SIZE_D = (0,) * SPECIALISED_SIZES[3]


@inline
def state_size(cfg, nf):
    """The state's length: the plant's N_BASE states, FILTER_STRIDE per sensitivity filter,
    and one for the derivative filter when it is on."""
    return N_BASE + FILTER_STRIDE * nf + (1 if cfg[CFG_DN] < math.inf else 0)


@njit
def simulate_sample(p, cfg, derivative_on_error, fb_rel, filters, nf, n_steps, dt, t_end, max_events,
                    rec, out_every, dt_out, metrics_row, size):
    """Integrate one sample; write its metrics; return (status code or -1, event count).

    ``fb_rel``: index of the fed-back filter state relative to N_BASE (< 0: none).
    ``rec``: (n_out, n_cols) trajectory record or a (0, 0) array for none: every
    ``out_every``-th grid point, or with out_every = 0 at t = j*dt_out (dense output,
    :func:`dense_state`).
    ``size``: a tuple as long as the state (:func:`state_size`), or () for a state size
    known only at run time; see :data:`SPECIALISED_SIZES`.
    """
    fb = N_BASE + fb_rel if (fb_rel >= 0 and p[K_S] != 0.0) else -1
    ny = state_size(cfg, nf)
    if len(size) > 0:
        ny = len(size)  # a constant of this compilation (see run_batch)
    p = extend_parameters(p, cfg)
    y = np.zeros(ny)
    y_new = np.zeros(ny)
    work = np.zeros((4, ny))
    ys = np.zeros(ny)
    f = np.zeros(ny)
    buf = np.zeros(ny)
    acc = np.zeros(ACC_SIZE)
    limits_on = math.isfinite(cfg[CFG_VLIM]) or math.isfinite(cfg[CFG_ILIM])
    n_modes = N_MODES if limits_on else 2
    lim_events = 0
    jacs = np.zeros((N_MODES, ny, ny))
    # one stack: choosing between two arrays costs reference counting. Slots: the grid step
    # per mode, PARTIAL, then the error-controlled levels per mode (level_slot) and the
    # graded sub-steps of a whole grid step per mode (graded_slot), built on use
    minvs = np.empty((N_STAGE_SLOTS, ny, ny))
    level_built = np.zeros(N_MODES * ERR_CACHED_LEVELS, dtype=np.bool_)
    # the step size each graded slot's matrix was built for (graded_slot; NaN: none yet)
    graded_h = np.full(N_MODES * GRADED_SUBSTEPS, math.nan)
    mwork = np.zeros((ny, ny))
    for mode in range(n_modes):
        linear_part(p, cfg, mode, fb, filters, nf, jacs[mode])
        invert_stage_matrix(jacs[mode], dt, mwork, minvs[mode])
    # the stuck modes' exact flows, built on first use (stuck_slot)
    gens = np.zeros((N_STUCK_SLOTS, ny + 1, ny + 1))
    lads = np.empty((N_STUCK_SLOTS, MAX_LEVELS, ny + 1, ny + 1))
    levels = np.full(N_STUCK_SLOTS, UNBUILT, dtype=np.int64)
    trows = np.zeros((N_STUCK_SLOTS, ny + 1))  # the holding torque's rate rows (torque_rate_row)
    lwork = np.zeros((2, ny + 1, ny + 1))
    fw = np.zeros((4, ny + 1))
    yt = np.zeros(ny)
    probe = np.zeros(ny)
    controlled = cfg[CFG_RTOL] < math.inf
    err_cap = math.inf  # the error control's step-size cap (step_error, next_step_cap)
    err_level = 0
    rejected = 0
    y[I_M] = initial_current(p, cfg, derivative_on_error)
    r = cfg[CFG_STEP]
    q = cfg[CFG_Q]
    rw = cfg[CFG_R]
    band = cfg[CFG_BAND]
    s = initial_direction(y, p)
    v_prev = applied_voltage(y, p, cfg, fb)
    metrics_start(acc, y[BETA], v_prev, y[I_M])
    recording = rec.shape[0] > 0
    dense = recording and out_every == 0
    j_out = 1  # the next dense output point
    f0 = np.zeros(ny)
    f1 = np.zeros(ny)
    if recording:
        _record(rec, 0, 0.0, y, v_prev, nf)
    events = 1 if s != 0.0 else 0  # a breakaway at t = 0 (the derivative impulse) is an event too
    status = -1
    t = 0.0
    grade_h = 0.0  # > 0: the segment being taken in graded sub-steps after a switch
    grade_i = 0
    grade_next = True  # the start is a switch too: the current rises with L_M/R_M
    grade_n = GRADED_SUBSTEPS
    quiet = stuck_slot(MODE_STICK, 0)  # the stuck slot without limits
    # leaps over stuck grid steps (engine.stuck_leaps): the quiet slot's tables, built on
    # first use (leap_built 1; -1: not finite), and the grid step before which none is tried
    leaps_on = cfg[CFG_LEAPS] != 0.0 and not recording
    leap_built = 0
    leap_next = 0
    leap_wait = LEAP_COOLDOWN
    n_aug = ny + 1 if leaps_on else 1
    lrows = np.zeros((N_FUNCTIONALS, n_aug))
    powers = np.empty((LEAP_LEVELS + 1, n_aug, n_aug))
    quad = np.empty((LEAP_LEVELS + 1, n_aug, n_aug))
    bounds = np.empty((LEAP_LEVELS + 1, N_FUNCTIONALS, n_aug))
    # double grid steps (DOUBLE_ERR_MAX): tried after a whole grid step below DOUBLE_BELOW
    double_on = controlled and cfg[CFG_DOUBLE] != 0.0
    double_ok = False
    double_built = np.zeros(N_MODES, dtype=np.bool_)
    k = 0
    while k < n_steps:
        leapt = 0
        h_left, grade_h, grade_i, grade_next = grid_step_start(k, n_steps, dt, t_end, grade_h, grade_i, grade_next)
        # grid steps k and k+1 taken as one step of 2 dt (DOUBLE_ERR_MAX)
        doubled, double_ok, h_left = start_double(double_ok, double_on, s, h_left, grade_h, k, n_steps, y, p, cfg, fb,
                                                  dt)
        if s == 0.0 and not limits_on and not dense and h_left == dt and levels[quiet] >= 0:
            # A stuck grid step (most steps of a run) without an event: the operations of
            # the general path below, in its order (so bitwise the same), less its
            # bookkeeping, which cost as much as the flow. With an event the general path
            # takes the step again.
            stuck_grid_step(lads, quiet, y, y_new)
            if not switched(y_new, p, 0.0, 0.0) and stuck_graze_time(y, y_new, p, trows[quiet], dt) == 0.0:
                v_new = applied_voltage(y_new, p, cfg, fb)
                metrics_update(acc, t, dt, y[BETA], y_new[BETA], y[BETA_DOT], y_new[BETA_DOT], v_prev, v_new,
                               y_new[I_M], r, q, rw, True)
                t += dt
                v_prev = v_new
                # room: the leap's grid steps k+1 .. k+2^q must all be whole ones
                if leaps_on and k >= leap_next and n_steps - 2 - k >= 2:
                    if leap_built == 0:
                        leap_rows(p, cfg, fb, gens[quiet], probe, lrows)
                        ok = build_leap_tables(lads[quiet, 0], lrows, powers, quad, bounds, lwork, fw[0:3])
                        leap_built = 1 if ok else -1
                    lq = 0
                    v_end = 0.0
                    if leap_built > 0:
                        lq, v_end = try_leap(y, y_new, p, cfg, fb, v_new, acc, n_steps - 2 - k, dt, lrows, powers,
                                             bounds, yt)
                    if lq > 0:
                        leapt = 2 ** lq
                        metrics_leap(acc, leapt, dt, y_new[BETA], v_new, v_end, yt[I_M],
                                     leap_energy_sum(quad, lq, y_new), r, q, rw)
                        t += leapt * dt
                        v_prev = v_end
                        copy_state(yt, y_new)
                    else:
                        leap_next = k + leap_wait
                        leap_wait = min(2 * leap_wait, LEAP_WAIT_MAX)
                copy_state(y_new, y)
                h_left, grade_h, grade_i = after_accept(dt, True, h_left, grade_h, grade_i)
        while h_left > 0.0:
            mode, side0 = step_mode(y, p, s, cfg, fb)
            band_now = armed_band(y, s, band)
            slot = -1
            if s == 0.0:
                # stuck: the rest of the grid step in one exact flow (no graded sub-steps needed)
                slot = stuck_slot(mode, side0)
                if levels[slot] == UNBUILT:
                    build_stuck_flow(slot, jacs[mode], y, p, cfg, fb, filters, nf, dt, f, gens, lads, levels, lwork,
                                     trows)
                if levels[slot] < 0:
                    status = ST_NONFINITE
                    break
                h_try = h_left
                whole = True
                if h_try == dt:
                    stuck_grid_step(lads, slot, y, y_new)
                else:
                    stuck_flow(lads[slot], levels[slot], gens[slot], dt, y, h_try, fw, y_new)
            elif doubled:
                # the same inlined step and error estimate as a grid step's: a path of its
                # own, with its own inlined copies, took the warm-up's compilation from 2:45
                # to 3:52 (min:s) for the same bits
                h_try = 2.0 * dt
                whole = True
                mi = double_slot(mode)
                if not double_built[mode]:
                    invert_stage_matrix_inline(jacs[mode], h_try, mwork, minvs[mi])
                    double_built[mode] = True
            else:
                h_try, on_grid, whole = step_plan(min(dahl_step_cap(y, p, s, dt), err_cap), grade_h, grade_i, grade_n,
                                                  h_left, dt)
                mi = mode
                if not on_grid:
                    mi = PARTIAL
                    build = True
                    if h_try == err_cap and 0 < err_level <= ERR_CACHED_LEVELS:
                        mi = level_slot(mode, err_level)
                        build = not level_built[mi - PARTIAL - 1]
                        level_built[mi - PARTIAL - 1] = True
                    elif grade_h == dt and whole:
                        # a graded sub-step of the grid step after a switch: its size is
                        # the same at every switch (but the last's, a remainder), so its
                        # matrix is reused when built for this very size
                        mi = graded_slot(mode, grade_i)
                        gi = mi - graded_slot(0, 0)
                        build = graded_h[gi] != h_try
                        graded_h[gi] = h_try
                    if build:
                        invert_stage_matrix_inline(jacs[mode], h_try, mwork, minvs[mi])
            if s != 0.0:
                ros_step(y, h_try, minvs, mi, p, s, cfg, fb, filters, nf, work, ys, f, y_new)
                if controlled:
                    err = step_error(work, minvs[mi], h_try, y, y_new, cfg, fb, ys, k == 0)
                    verdict, double_ok, err_cap, err_level = judge_step(err, doubled, y, y_new, p, s, band, band_now,
                                                                        limits_on, cfg, fb, side0, h_try, dt, err_cap,
                                                                        err_level)
                    if verdict == DOUBLE_REFUSED:
                        doubled = False
                        h_left = dt
                        continue
                else:
                    verdict, err_cap, err_level = judge_fixed_step(y, y_new, p, s, band, band_now, h_try, dt,
                                                                   err_level)
                if verdict == STEP_REFUSED:
                    rejected += 1
                    if rejected >= max_events:
                        status = ST_EVENT_LIMIT
                        break
                    continue  # retaken smaller, or up to a graze
            event, lside = step_end_switch(y_new, p, s, band_now, limits_on, cfg, fb, side0)
            if slot >= 0 and not event and lside == MOTION:
                h_graze = stuck_graze_step(y, h_try, p, lads[slot], levels[slot], gens[slot], trows[slot], dt, fw,
                                           yt, y_new)
                if h_graze < h_try:
                    h_try = h_graze  # a breakaway inside the step: located below, up to h_graze
                    event = True
            if not event and lside == MOTION:
                h = h_try
                h_left, grade_h, grade_i = after_accept(h, whole, h_left, grade_h, grade_i)
            else:
                g_end = event_margin(y_new, p, s, band_now, cfg, fb, lside)
                if slot >= 0:
                    h = locate_stuck_event(y, h_try, g_end, p, band_now, cfg, fb, lside, lads[slot], levels[slot],
                                           gens[slot], dt, fw, buf, yt, y_new)
                    if lside != MOTION:
                        h, broke = breakaway_before_transition(y, h, p, cfg, fb, lads[slot], levels[slot], gens[slot],
                                                               trows[slot], dt, fw, buf, yt, y_new)
                        if broke:
                            lside = MOTION
                            event = True
                else:
                    h = locate_switch(y, h_try, g_end, p, s, band_now, cfg, fb, filters, nf, jacs[mode], minvs, mwork,
                                      work, ys, f, buf, y_new, lside, f0, f1, yt, probe)
                h_left, grade_h, grade_i, grade_next, grade_n = after_switch(h, h_left, lside)
                if lside != MOTION:
                    lim_events += 1
                    if lim_events >= max_events:
                        status = ST_EVENT_LIMIT
            if mode >= MODE_SLIP_ILIM:
                y_new[I_M] = current_at_limit(y[I_M], h, p, cfg, side0)
            v_new = applied_voltage(y_new, p, cfg, fb)
            metrics_update(acc, t, h, y[BETA], y_new[BETA], y[BETA_DOT], y_new[BETA_DOT], v_prev, v_new,
                           y_new[I_M], r, q, rw, s == 0.0)
            if recording and doubled and not dense and (k + 1) % out_every == 0:
                # the grid point inside a double step, on its cubic Hermite interpolant
                closed_loop_rhs(y, p, s, cfg, fb, filters, nf, f0)
                closed_loop_rhs(y_new, p, s, cfg, fb, filters, nf, f1)
                dense_state(y, y_new, f0, f1, dt, h, yt)
                _record(rec, (k + 1) // out_every, (k + 1) * dt, yt, applied_voltage(yt, p, cfg, fb), nf)
            if dense:
                rates = False  # the step's end rates, evaluated once for all its output points
                while True:
                    tau = dense_point_in_step(j_out, rec.shape[0], dt_out, t, h, dt)
                    if tau < 0.0:
                        break
                    if slot >= 0:
                        stuck_flow(lads[slot], levels[slot], gens[slot], dt, y, tau, fw, yt)
                    else:
                        if not rates:
                            closed_loop_rhs(y, p, s, cfg, fb, filters, nf, f0)
                            closed_loop_rhs(y_new, p, s, cfg, fb, filters, nf, f1)
                            rates = True
                        dense_state(y, y_new, f0, f1, tau, h, yt)
                    _record(rec, j_out, j_out * dt_out, yt, applied_voltage(yt, p, cfg, fb), nf)
                    j_out += 1
            t += h
            v_prev = v_new
            for j in range(ny):
                y[j] = y_new[j]
            if status >= 0:
                break
            event = held_in_band(event, band_now, y, p)
            if event:
                events += 1
                if s != 0.0:
                    y[BETA_DOT] = 0.0
                s_new = mode_after_switch(s, holding_torque(y, p), holding_limit(p))
                if s != 0.0 and s_new == 0.0:
                    metrics_stick(acc)
                    leap_wait = LEAP_COOLDOWN  # a new stuck interval: leaps are tried again soon
                    leap_next = 0
                s = s_new
                v_prev = applied_voltage(y, p, cfg, fb)
                if events >= max_events:
                    status = ST_EVENT_LIMIT
                    break
        if status >= 0:
            break
        finite = True
        for j in range(ny):
            if not math.isfinite(y[j]):
                finite = False
        if not finite:
            status = ST_NONFINITE
            break
        if abs(y[BETA]) > cfg[CFG_DIV]:
            status = ST_DIVERGED
            break
        if doubled:
            leapt = 1
        if recording and not dense and (k + 1 + leapt) % out_every == 0:
            # the grid time itself, not the running sum of (sub-)steps, which drifts by ulps
            _record(rec, (k + 1 + leapt) // out_every, min((k + 1 + leapt) * dt, t_end), y, v_prev, nf)
        k += 1 + leapt
    if status >= 0:
        for j in range(N_METRICS):
            metrics_row[j] = math.nan
        if recording:
            row = j_out if dense else (k + 1) // out_every + 1
            for i in range(row, rec.shape[0]):
                for j in range(rec.shape[1]):
                    rec[i, j] = math.nan
        return status, events
    return metrics_finish(acc, y[BETA], r, metrics_row), events


@inline
def dense_point_in_step(j_out, n_out, dt_out, t, h, dt):
    """Where dense output point j_out (at j_out*dt_out, of n_out) falls in the step from t
    of h: its offset tau in [0, h], or -1.0 when it lies beyond the step (or j_out is past
    the last point). A point within 1e-9 dt_s past the step's end is taken at its end."""
    if j_out < n_out and j_out * dt_out <= t + h + 1e-9 * dt:
        return min(max(j_out * dt_out - t, 0.0), h)
    return -1.0


@inline
def dense_state(y0, y1, f0, f1, tau, h, out):
    """The state tau into a step of h from y0 to y1 (rates f0, f1 at its ends): the cubic
    Hermite interpolant, third-order like the step, exact at both ends. (Stuck steps are
    interpolated on their exact flow instead.)"""
    th = tau / h
    t2 = th * th
    t3 = t2 * th
    h00 = 2.0 * t3 - 3.0 * t2 + 1.0
    h10 = (t3 - 2.0 * t2 + th) * h
    h01 = -2.0 * t3 + 3.0 * t2
    h11 = (t3 - t2) * h
    for j in range(y0.shape[0]):
        out[j] = h00 * y0[j] + h10 * f0[j] + h01 * y1[j] + h11 * f1[j]


@borrow
def _record(rec, row, t, y, v, nf):
    if row >= rec.shape[0]:
        return
    rec[row, 0] = t
    for j in range(4):
        rec[row, 1 + j] = y[j]
    rec[row, 5] = v
    for j in range(rec.shape[1] - 6):
        rec[row, 6 + j] = y[N_BASE + j] if j < FILTER_STRIDE * nf else math.nan


@pjit
def run_batch(table, cfg, derivative_on_error, fb_rel, filters, always_filters, n_steps, dt, t_end, max_events,
              rec_slot, records, out_every, dt_out, metrics, status, events):
    """Integrate every row of ``table`` (n, N_PARAMS) in parallel.

    Writes ``metrics`` (n, N_METRICS), ``status`` (n,) int8 and ``events`` (n,) int64.
    ``rec_slot[i]`` >= 0 records sample i's trajectory into ``records[rec_slot[i]]``.
    """
    n = table.shape[0]
    nf_all = filters.shape[0]
    empty = np.zeros((0, 0))
    for i in prange(n):
        p = table[i]
        nf = nf_all if (always_filters or p[K_S] != 0.0) else 0
        rec = records[rec_slot[i]] if rec_slot[i] >= 0 else empty
        fb = fb_rel if nf > 0 else -1
        ny = state_size(cfg, nf)
        if ny == SPECIALISED_SIZES[0]:
            st, ev = simulate_sample(p, cfg, derivative_on_error, fb, filters, nf, n_steps, dt, t_end, max_events,
                                     rec, out_every, dt_out, metrics[i], SIZE_A)
        elif ny == SPECIALISED_SIZES[1]:
            st, ev = simulate_sample(p, cfg, derivative_on_error, fb, filters, nf, n_steps, dt, t_end, max_events,
                                     rec, out_every, dt_out, metrics[i], SIZE_B)
        elif ny == SPECIALISED_SIZES[2]:
            st, ev = simulate_sample(p, cfg, derivative_on_error, fb, filters, nf, n_steps, dt, t_end, max_events,
                                     rec, out_every, dt_out, metrics[i], SIZE_C)
        elif ny == SPECIALISED_SIZES[3]:
            st, ev = simulate_sample(p, cfg, derivative_on_error, fb, filters, nf, n_steps, dt, t_end, max_events,
                                     rec, out_every, dt_out, metrics[i], SIZE_D)
        else:
            st, ev = simulate_sample(p, cfg, derivative_on_error, fb, filters, nf, n_steps, dt, t_end, max_events,
                                     rec, out_every, dt_out, metrics[i], ())
        status[i] = st
        events[i] = ev
