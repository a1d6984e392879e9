"""The CasADi Functions of a generated C package (all take the full parameter vector p)."""

from __future__ import annotations

import casadi as ca

from ..problem import Problem
from ..rotations import rotation_vector_sx

PIVOT_TOL = 1e-12  # relative Cholesky pivot below which gn_solve reports failure


def _cholesky_solve_sx(A, b):
    """Solve ``A x = b`` for symmetric positive definite SX ``A`` (lower triangle read); also count bad pivots."""
    m = A.size1()
    L = [[None] * m for _ in range(m)]
    bad = 0
    for j in range(m):
        s = A[j, j] - sum((L[j][k] ** 2 for k in range(j)), ca.SX(0))
        bad = bad + ca.if_else(s > PIVOT_TOL * ca.fabs(A[j, j]), 0, 1)
        L[j][j] = ca.sqrt(ca.fmax(s, 0))
        for i in range(j + 1, m):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0))) / L[j][j]
    z = [None] * m
    for i in range(m):
        z[i] = (b[i] - sum((L[i][k] * z[k] for k in range(i)), ca.SX(0))) / L[i][i]
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (z[i] - sum((L[k][i] * x[k] for k in range(i + 1, m)), ca.SX(0))) / L[i][i]
    return ca.vertcat(*x), bad


def functions(problem: Problem, prefix: str):
    """The named CasADi Functions of the package, keyed by short name."""
    model = problem.model
    d, n_all, m = model.n_joints, model.n_all, model.n_params
    n_y = model.predict.size1_out(0)
    q = ca.SX.sym("q", d)
    p = ca.SX.sym("p", n_all)
    y = ca.SX.sym("y", n_y)
    T = model.fk(q, p)
    y_pred = model.predict(q, p)
    J = model.jacobian(q, p)
    e = y[:3] - y_pred[:3]
    if model.measurement == "pose":
        R_meas = ca.reshape(y[3:12], 3, 3)
        R_pred = ca.reshape(y_pred[3:12], 3, 3)
        e = ca.vertcat(e, rotation_vector_sx(R_meas @ R_pred.T))
    JtJ = ca.SX.sym("JtJ", m, m)
    Jte = ca.SX.sym("Jte", m)
    lam = ca.SX.sym("lambda")
    dx, bad = _cholesky_solve_sx(JtJ + lam * ca.SX.eye(m), Jte)
    ok = bad == 0
    dx = ca.if_else(ok, dx, ca.DM.nan(m, 1))
    p_next = ca.SX(p)
    for k, i in enumerate(model.param_index):
        p_next[int(i)] = ca.if_else(ok, p[int(i)] + dx[k], p[int(i)])
    name = lambda short: f"{prefix}_{short}"  # noqa: E731
    return {
        "fk": ca.Function(name("fk"), [q, p], [T], ["q", "p"], ["T"]),
        "predict": ca.Function(name("predict"), [q, p], [y_pred], ["q", "p"], ["y"]),
        "jacobian": ca.Function(name("jacobian"), [q, p], [J], ["q", "p"], ["J"]),
        "residual": ca.Function(name("residual"), [q, y, p], [e], ["q", "y", "p"], ["e"]),
        "gn_terms": ca.Function(name("gn_terms"), [q, y, p], [ca.densify(J.T @ J), ca.densify(J.T @ e), e],
                                ["q", "y", "p"], ["JtJ", "Jte", "e"]),
        "gn_solve": ca.Function(name("gn_solve"), [JtJ, Jte, p, lam], [p_next, dx, bad],
                                ["JtJ", "Jte", "p", "lambda"], ["p_next", "dx", "info"]),
    }


