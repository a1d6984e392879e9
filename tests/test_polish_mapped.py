"""The polish's mapped M(q) and its derivatives against the inlined SX formulation and numpy."""

import casadi as ca
import numpy as np
import pytest

import optcal as oc
from optcal.doe.polish import _lower, _polish_nlp
from optcal.simulation import random_configurations


def _inlined(model, n, tril, diag_idx):
    """The straightforward formulation: n inlined Jacobians, CasADi's own SX derivatives."""
    d, m = model.n_joints, model.n_params
    q = ca.SX.sym("q", n * d)
    t = ca.SX.sym("t")
    M = ca.SX.zeros(m, m)
    for i in range(n):
        Ji = model.jacobian(q[i * d:(i + 1) * d], model.nominal)
        M = M + Ji.T @ Ji
    L, xL = _lower("L", m)
    L2, xL2 = _lower("L2", m)
    R1 = M - t * ca.SX.eye(m) - L @ L.T
    R2 = M - L2 @ L2.T
    g = ca.vertcat(*[R1[i, j] for i, j in tril], *[R2[i, j] for i, j in tril],
                   2 * ca.sum1(ca.vertcat(*[ca.log(xL2[k]) for k in diag_idx])))
    x = ca.vertcat(q, t, xL, xL2)
    lam = ca.SX.sym("lam", g.numel())
    return ca.Function("ref", [x, lam], [g, ca.jacobian(g, x), ca.hessian(ca.dot(lam, g), x)[0]])


@pytest.mark.parametrize("name, n", [("paper_3dof", 5), ("paper_4dof", 6)])
def test_mapped_derivatives_equal_the_inlined_ones(name, n):
    problem = oc.load_problem(name)
    model = problem.model
    d, m = model.n_joints, model.n_params
    nL = m * (m + 1) // 2
    tril = [(i, j) for j in range(m) for i in range(j, m)]
    diag_idx = [k for k, (i, j) in enumerate(tril) if i == j]
    nlp, der = _polish_nlp(model, n, tril, diag_idx, True)
    rng = np.random.default_rng(0)
    Q = random_configurations(problem, n, rng=1)
    x0 = np.concatenate([Q.ravel(), [0.3], rng.uniform(0.5, 1.5, 2 * nL)])
    lam = rng.standard_normal(2 * nL + 1)
    g_ref, J_ref, H_ref = (np.array(v) for v in _inlined(model, n, tril, diag_idx)(x0, lam))
    g, J = (np.array(v) for v in der["jac_g"](x0, np.zeros(0)))
    H = np.array(der["hess_lag"](x0, np.zeros(0), 1.0, lam))
    np.testing.assert_allclose(g.ravel(), g_ref.ravel(), rtol=0, atol=1e-12 * np.abs(g_ref).max())
    np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-12 * np.abs(J_ref).max())
    assert np.allclose(np.tril(H, -1), 0) or np.allclose(np.triu(H, 1), 0)   # one triangle, as IPOPT wants
    H_full = H + H.T - np.diag(np.diag(H))
    np.testing.assert_allclose(H_full, H_ref, rtol=0, atol=1e-11 * np.abs(H_ref).max())
    # and M itself from numpy: the first nL constraints are tril(M − tI − LLᵀ)
    Jb = model.jacobian_batch(Q)
    M = np.einsum("nri,nrj->ij", Jb, Jb)
    L = np.zeros((m, m))
    k = 0
    for j in range(m):
        for i in range(j, m):
            L[i, j] = x0[n * d + 1 + k]
            k += 1
    R1 = M - 0.3 * np.eye(m) - L @ L.T
    np.testing.assert_allclose(g.ravel()[:nL], [R1[i, j] for i, j in tril], rtol=0, atol=1e-10 * np.abs(M).max())
