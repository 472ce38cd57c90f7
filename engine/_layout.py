"""Column indices shared by the kernels (compile-time constants for Numba).

Parameter columns follow ``params.PARAMETER_NAMES``; state indices follow the
augmented closed-loop state [I_M, beta, beta_dot, T_D, z, filters...], where each
plant-form filter occupies 4 slots [dI_M, dbeta, dbeta_dot, dT_D] / d alpha.
"""

# parameters (params.PARAMETER_NAMES order)
K_V, T_C, T_DL, T_S, SIGMA, R_M, L_M, K_BEMF, K_T, J_A, KP, KI, KD, K_S, N_D = range(15)
N_PARAMS = 15
# derived constants appended by kernel_inputs.extend_parameters (divisions are slow on the
# hot path, so reciprocals are taken once per sample)
INV_L_M, INV_J_A, INV_T_DL, AW_GAIN = range(15, 19)
N_EXTENDED = 19

# augmented state
I_M, BETA, BETA_DOT, T_D, Z = range(5)
N_PLANT = 4
N_BASE = 5
FILTER_STRIDE = 4

# sensitivity parameter codes (params.SENSITIVITY_PARAMS order)
ALPHA_K_V, ALPHA_T_C, ALPHA_T_DL = range(3)

# options vector (cfg) slots, built by kernel_inputs.pack_options. CFG_DN: the derivative
# filter's N, 1/s (inf: the ideal derivative); CFG_DERR: 1.0 for the derivative on the
# error, 0.0 on the measured angle (the filtered derivative's input)
(CFG_STEP, CFG_VLIM, CFG_AW, CFG_Q, CFG_R, CFG_DIV, CFG_BAND, CFG_DN, CFG_DERR, CFG_ILIM, CFG_RTOL,
 CFG_ATOL, CFG_LEAPS, CFG_DOUBLE) = range(14)
N_CFG = 14
# CFG_ILIM: the drive's current limit, A (inf: none); see control.voltage_bounds
# CFG_RTOL, CFG_ATOL: the slipping steps' local error tolerances (integrate.step_error; rtol inf: off)
# CFG_LEAPS: 1.0 to leap over stuck grid steps (engine.stuck_leaps), 0.0 to take them one by one
# CFG_DOUBLE: 1.0 to take two slipping grid steps as one where the error allows (integrate.DOUBLE_ERR_MAX)
# With a finite derivative filter N the filter state x_D is the LAST slot of the augmented
# state (after the plant-form filters), so runs without it keep their layout and cost.

# metric columns, in metrics.METRIC_NAMES order
(M_OVERSHOOT, M_PEAK_TIME, M_RISE, M_TS2, M_TS5, M_SSE, M_IAE, M_ISE, M_ENERGY, M_COST,
 M_PEAK_V, M_PEAK_I, M_STICKS, M_STUCK_TIME) = range(14)
N_METRICS = 14

# status codes, in metrics.STATUS_NAMES order
ST_OK, ST_UNSETTLED_2PCT, ST_UNSETTLED, ST_DIVERGED, ST_NONFINITE, ST_EVENT_LIMIT = range(6)
