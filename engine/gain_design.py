"""Linear-quadratic design of the sensitivity-feedback gain (the paper's stated method).

The plant is linearized in steady sliding (beta_dot > 0, Dahl torque saturated at T_DL):
Coulomb and Dahl torques are then constant and the PID integrator rejects them, so they
leave the linear model (keeping T_D would add an uncontrollable integrator, T_D - sigma*beta
constant near a reversal, and no stabilizing solution would exist). State, 6 entries:

    x = [I_M, beta, beta_dot, z, P_I, P_beta_dot]

with z the integral of the tracking error e = -beta (deviation from the target) and
P = d[I_M, beta_dot]/dK_V the plant-form sensitivity filter (paper eq. 3 with the 1/J_A of
docs/MODEL.md), driven along the motion by -beta_dot/J_A:

    d[I_M, beta, beta_dot]/dt = A x_p + B u,  dz/dt = -beta,  dP/dt = a P + E x_p
    A = [[-R_M/L_M, 0, -K_BEMF/L_M], [0, 0, 1], [K_T/J_A, 0, -K_V/J_A]],  B = [1/L_M, 0, 0]
    a = A without the beta row and column,  E x_p = [0, -beta_dot/J_A]

The position sensitivity P_beta is left out: nothing depends on it (A's beta column is
zero), and P_beta - H(0)*beta (H the filter's DC gain) is an uncontrollable integrator,
so with it no stabilizing solution exists. The paper also found it "offered little impact".

The cost penalizes tracking error, its integral, motor energy and the sensitivity:
integral of q_beta*beta^2 + q_z*z^2 + q_s*P_beta_dot^2 + r*V_M^2. u = -K x; the entry of K
on P_beta_dot is the sensitivity-feedback gain, in the engine's convention
(V_cmd = ... - K_s*S) and the paper's units (V-in-lbf-s^2/rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gimbal_mc.engine.params import ParameterError, Parameters

STATE_NAMES: tuple[str, ...] = ("I_M", "beta", "beta_dot", "z", "P_I", "P_beta_dot")


@dataclass(frozen=True)
class LQDesign:
    """Result of :func:`lq_design`. Shapes: A (6, 6), B (6, 1), K (1, 6), eigenvalues (6,)."""

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray
    X: np.ndarray  # (6, 6) the Riccati solution: the cost-to-go is x' X x
    eigenvalues: np.ndarray  # of A - B K, 1/s

    @property
    def sensitivity_gain(self) -> float:
        """K on P_beta_dot = d(beta_dot)/dK_V: the gain the paper feeds back."""
        return float(self.K[0, STATE_NAMES.index("P_beta_dot")])

    @property
    def stable(self) -> bool:
        return bool(np.all(self.eigenvalues.real < 0.0))

    def gains(self) -> dict[str, float]:
        return {name: float(k) for name, k in zip(STATE_NAMES, self.K[0])}


def augmented_plant(p: Parameters) -> tuple[np.ndarray, np.ndarray]:
    """(A (6, 6), B (6, 1)) of the linearized plant with integrator and K_V sensitivity."""
    a3 = np.array([[-p.R_M / p.L_M, 0.0, -p.K_BEMF / p.L_M],
                   [0.0, 0.0, 1.0],
                   [p.K_T / p.J_A, 0.0, -p.K_V / p.J_A]])
    A = np.zeros((6, 6))
    A[0:3, 0:3] = a3
    A[3, 1] = -1.0  # dz/dt = e = -beta
    A[4:6, 4:6] = a3[np.ix_([0, 2], [0, 2])]
    A[5, 2] = -1.0 / p.J_A  # df/dK_V = -beta_dot/J_A
    B = np.zeros((6, 1))
    B[0, 0] = 1.0 / p.L_M
    return A, B


def lq_design(p: Parameters, *, q_beta: float = 1.0, q_z: float = 1e-3, q_s: float | None = None,
              r: float = 1e-8, q_other: float = 0.0) -> LQDesign:
    """Solve the continuous algebraic Riccati equation for the augmented plant.

    Weights: ``q_beta`` on beta^2 (rad^2), ``q_z`` on z^2 (rad^2 s^2), ``q_s`` on
    P_beta_dot^2 (default ``q_beta*K_V^2``: the rate deviation a 100% change of K_V would
    cause, weighted like the angle error), ``r`` on V_M^2 (1/V^2); ``q_other`` on the
    remaining states (I_M, beta_dot, P_I) keeps Q positive definite if wanted. Raises ParameterError
    naming the weight when a weight is out of range or no stabilizing solution exists.
    """
    from scipy.linalg import solve_continuous_are

    if q_s is None:
        q_s = q_beta * p.K_V ** 2

    for name, v, strict in (("q_beta", q_beta, True), ("q_z", q_z, False), ("q_s", q_s, False), ("r", r, True),
                            ("q_other", q_other, False)):
        if not np.isfinite(v) or (v <= 0 if strict else v < 0):
            raise ParameterError(name, f"got {v!r}", "> 0" if strict else ">= 0")
    A, B = augmented_plant(p)
    Q = np.diag([q_other, q_beta, q_other, q_z, q_other, q_s])
    R = np.array([[r]])
    try:
        X = solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ParameterError("weights", f"no stabilizing Riccati solution ({exc})", "q_beta, r > 0") from None
    K = np.linalg.solve(R, B.T @ X)
    eig = np.linalg.eigvals(A - B @ K)
    return LQDesign(A=A, B=B, Q=Q, R=R, K=K, X=X, eigenvalues=eig)
