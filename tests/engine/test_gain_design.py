"""LQ design of the sensitivity gain: stabilizing, a true Riccati solution, and an
augmented plant whose sensitivity block is the derivative of the linear plant wrt K_V."""

from __future__ import annotations

import numpy as np
import pytest

from gimbal_mc import engine
from gimbal_mc.engine.gain_design import STATE_NAMES, augmented_plant, lq_design


@pytest.fixture(scope="module")
def preset():
    return engine.load_preset("paper")


@pytest.mark.parametrize("q_s", [None, 0.0, 1e9])
def test_lq_gain_stabilizes_the_linearized_plant(preset, q_s):
    d = lq_design(preset, q_s=q_s)
    assert d.K.shape == (1, len(STATE_NAMES))
    eig = np.linalg.eigvals(d.A - d.B @ d.K)
    # strictly inside the left half-plane, with a margin far above rounding
    assert np.max(eig.real) < -1e-4
    assert d.stable
    assert np.isfinite(d.sensitivity_gain)


def test_riccati_solution_satisfies_the_equation(preset):
    d = lq_design(preset, q_s=1e6)
    X = d.X
    res = d.A.T @ X + X @ d.A - X @ d.B @ np.linalg.solve(d.R, d.B.T @ X) + d.Q
    assert np.max(np.abs(res)) < 1e-6 * np.max(np.abs(X @ d.B @ np.linalg.solve(d.R, d.B.T @ X)))
    assert np.allclose(X, X.T, rtol=1e-8, atol=0)
    assert np.all(np.linalg.eigvalsh((X + X.T) / 2) > -1e-9 * np.abs(X).max())


def test_sensitivity_penalty_changes_the_sensitivity_gain(preset):
    low = lq_design(preset, q_s=0.0).sensitivity_gain
    high = lq_design(preset, q_s=1e9).sensitivity_gain
    assert abs(high) > 10 * max(abs(low), 1e-12)


def test_plant_eigenvalues_are_the_analytic_motor_poles(preset):
    p = preset
    A, _ = augmented_plant(p)
    # electromechanical poles: L J s^2 + (R J + L K_V) s + (R K_V + K_T K_BEMF) = 0, plus the angle's 0
    roots = np.roots([p.L_M * p.J_A, p.R_M * p.J_A + p.L_M * p.K_V, p.R_M * p.K_V + p.K_T * p.K_BEMF])
    plant = np.linalg.eigvals(A[0:3, 0:3])
    expect = np.concatenate([roots, [0.0]])
    scale = np.abs(expect).max()
    assert np.allclose(np.sort_complex(plant), np.sort_complex(expect), atol=1e-9 * scale)


def test_sensitivity_states_are_the_derivative_wrt_K_V(preset):
    """P from the augmented model equals a central difference of the linear plant in K_V
    under the same (constant) input, both computed exactly by matrix exponentials."""
    from scipy.linalg import expm

    p = preset
    times = np.linspace(0.5, 20.0, 40)

    def plant_run(kv):
        A, B = augmented_plant(p.replace(K_V=kv))
        M = np.zeros((7, 7))
        M[:6, :6] = A
        M[:6, 6] = B[:, 0] * 100.0  # a 100 V step, carried as a constant seventh state
        x0 = np.zeros(7)
        x0[6] = 1.0
        return np.stack([expm(M * t) @ x0 for t in times], axis=1)[:6]

    h = 1e-4 * p.K_V
    fd = (plant_run(p.K_V + h) - plant_run(p.K_V - h)) / (2 * h)
    y = plant_run(p.K_V)
    i_i, i_bd = STATE_NAMES.index("P_I"), STATE_NAMES.index("P_beta_dot")
    for state, sens in ((0, i_i), (2, i_bd)):
        peak = np.abs(fd[state]).max()
        assert peak > 0
        assert np.max(np.abs(y[sens] - fd[state])) < 1e-4 * peak  # a wrong sign or 1/J_A is O(1)


def test_bad_weight_names_the_field(preset):
    with pytest.raises(engine.ParameterError) as exc:
        lq_design(preset, r=0.0)
    assert exc.value.field == "r"
    with pytest.raises(engine.ParameterError) as exc:
        lq_design(preset, q_s=-1.0)
    assert exc.value.field == "q_s"
