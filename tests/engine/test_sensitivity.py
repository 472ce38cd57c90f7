"""The plant-form filter is the paper's eq. 3 (with the 1/J_A correction) and the
Jacobian of eq. 1's moving-case right-hand side."""

import numpy as np
import pytest

from gimbal_mc.engine._layout import N_CFG, N_PARAMS
from gimbal_mc.engine.integrate import extend_parameters
from gimbal_mc.engine.params import PARAMETER_NAMES, load_preset
from gimbal_mc.engine.plant import plant_rhs
from gimbal_mc.engine.sensitivity import plant_jacobian


def printed_eq3(x, prm):
    """Paper eq. 3 transcribed as printed, plus the 1/J_A of df/dalpha_1,2 (READING.md)."""
    R, L, KB, KT, J = prm["R_M"], prm["L_M"], prm["K_BEMF"], prm["K_T"], prm["J_A"]
    a1, a3, sig = prm["K_V"], prm["T_DL"], prm["sigma"]
    x3, x4 = x[2], x[3]
    inner = 1.0 - x4 / a3 * np.sign(x3)
    tau1 = sig * inner**2 * np.sign(inner)
    tau2 = -2.0 * sig * inner * np.sign(x3) / a3 * np.sign(inner) * x3
    dfdx = np.array([[-R / L, 0, -KB / L, 0], [0, 0, 1, 0], [KT / J, 0, -a1 / J, -1 / J], [0, 0, tau1, tau2]])
    dfda = np.array([[0, 0, -x3 / J, 0], [0, 0, -np.sign(x3) / J, 0], [0, 0, 0, -tau2 * x4 / a3]]).T
    return dfdx, dfda


def random_states(rng, prm, n):
    for _ in range(n):
        yield np.array([rng.uniform(-50, 50), rng.uniform(-2, 2), rng.uniform(-0.5, 0.5),
                        rng.uniform(-0.99, 0.99) * prm["T_DL"]])


def test_plant_form_jacobian_equals_printed_eq3():
    rng = np.random.default_rng(7)
    base = load_preset().as_dict()
    for trial in range(20):
        prm = {k: v * rng.uniform(0.7, 1.3) if k in ("K_V", "T_C", "T_DL", "sigma", "J_A", "K_T") else v
               for k, v in base.items()}
        p = np.array([prm[n] for n in PARAMETER_NAMES])
        for x in random_states(rng, prm, 5):
            jac, forcing = plant_jacobian(x, p, float(np.sign(x[2])))
            dfdx, dfda = printed_eq3(x, prm)
            np.testing.assert_allclose(jac, dfdx, rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose(forcing, dfda, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_eq3_is_the_jacobian_of_eq1(direction):
    """Central differences of the plant right-hand side reproduce the filter's matrices."""
    rng = np.random.default_rng(11)
    prm = load_preset().as_dict()
    p = np.array([prm[n] for n in PARAMETER_NAMES])
    assert p.shape == (N_PARAMS,)

    def f(x, pv):
        out = np.zeros(4)
        plant_rhs(x, extend_parameters(pv, np.ones(N_CFG)), direction, 0.0, out)
        return out

    for x in random_states(rng, prm, 10):
        x[2] = direction * abs(x[2])
        jac, forcing = plant_jacobian(x, p, direction)
        fd = np.empty((4, 4))
        for j in range(4):
            h = 1e-6 * max(1.0, abs(x[j]))
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            fd[:, j] = (f(xp, p) - f(xm, p)) / (2 * h)
        # atol: the current row holds R_M/L_M = 1000, whose roundoff in the difference is ~4e-6
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-5)
        for k, name in enumerate(("K_V", "T_C", "T_DL")):
            i = PARAMETER_NAMES.index(name)
            h = 1e-6 * p[i]
            pp, pm = p.copy(), p.copy()
            pp[i] += h
            pm[i] -= h
            np.testing.assert_allclose(forcing[:, k], (f(x, pp) - f(x, pm)) / (2 * h), rtol=1e-6, atol=1e-9)
