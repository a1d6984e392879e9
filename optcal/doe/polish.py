"""IPOPT polish of the continuous joint angles: maximise O3 subject to O1 ≥ O1ˢ, the joint limits, the
problem's cell and a minimum separation of the configurations.

The max-min-eigenvalue problem is written in the smooth epigraph form (an eigenpair formulation M v = λ v
can report success while violating the O1 constraint; the epigraph form with Cholesky factors cannot)::

    maximise  t
    over      q (n·d joint angles), t, L, L2 (lower triangular m×m)
    s.t.      M(q) − t·I = L·Lᵀ,        diag L ≥ 0       (so t ≤ λmin M(q))
              M(q) = L2·L2ᵀ,             diag L2 ≥ ε
              2·Σ log diag L2 ≥ 2m·log(O1ˢ·√n)             (log det M(q): O1 ≥ O1ˢ)
              q_min ≤ q ≤ q_max                                     (robot and cell limits)
              lb_c ≤ c(q_i) ≤ ub_c          for every i           (the cell: floor, range, box, cone)
              ‖q_i − q_j‖² ≥ δ²             for every i < j       (minimum separation δ)

with M(q) = Σ_i J(q_i)ᵀJ(q_i) built from the model's exact identification Jacobian at the nominal
parameters: one configuration's JᵀJ as an SX Function, mapped over the n configurations
(``Function.map`` summing inside the map), and IPOPT gets the exact Jacobian of the constraints and
Hessian of the Lagrangian from mapped per-configuration Functions too (:func:`_polish_nlp`), so no
expression is repeated n times. L and L2 start from
Cholesky factors of M(q0) − t0·I and M(q0). The result is evaluated afresh; the polish keeps the
better of start and result (O3 higher and O1 ≥ O1ˢ), so it never returns a worse design. The cell rows
c(q_i) (:meth:`optcal.Cell.casadi_constraints`, tightened by a margin of 1e-7) are one more mapped
per-configuration Function, with their Jacobian blocks and Hessian terms; the separation rows are
quadratic in q. The result is checked afresh against the cell, the separation and self-collision
(:mod:`optcal.collision`); a result that breaks any of them is walked back towards the start, or
rejected (the start kept), so the polish never returns an infeasible design.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import OptcalError
from ..results import Result
from ._pool import information, logdet_threshold, o1_from_logdet, slogdet_pd

__all__ = ["PolishResult", "polish_design"]


@dataclass(kw_only=True)
class PolishResult(Result):
    """Outcome of :func:`polish_design` (a :class:`~optcal.results.Result`: ``success``/``status`` say how
    IPOPT ended, 0 solved, 1 solved to an acceptable level, -1 iteration limit, -2 other failure;
    ``nit`` = IPOPT iterations).

    Attributes
    ----------
    Q : ndarray (n, d)      the kept configurations [rad]
    lmin, logdet, o1, o3 : float
    improved : bool         the IPOPT result was kept (better than the start)
    ipopt_status : str      IPOPT's return status
    """

    Q: np.ndarray
    lmin: float
    logdet: float
    o1: float
    o3: float
    improved: bool
    ipopt_status: str


def _lower(name, m):
    """Symbolic lower-triangular m×m matrix and its free entries (column-major lower part)."""
    x = ca.SX.sym(name, m * (m + 1) // 2)
    L = ca.SX.zeros(m, m)
    k = 0
    for j in range(m):
        for i in range(j, m):
            L[i, j] = x[k]
            k += 1
    return L, x


def _lower_values(L):
    m = L.shape[0]
    return np.concatenate([L[j:, j] for j in range(m)])


def _cholesky(A):
    """Cholesky factor of A, or of A plus a small ridge when A is singular (an infeasible IPOPT start)."""
    try:
        return np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        ridge = 1e-8 * max(float(np.trace(A)) / A.shape[0], 1e-12)
        w, V = np.linalg.eigh(0.5 * (A + A.T))
        return np.linalg.cholesky((V * np.maximum(w, 0.0)) @ V.T + ridge * np.eye(A.shape[0]))


def _polish_nlp(model, n, tril, diag_idx, use_o1, cell_rows=None, pairs=()):
    """The polish NLP for n configurations and its derivative Functions (nlpsol options).

    Variables ``x = (q_1 … q_n, t, L, L2)``; constraints ``g = (tril(M − tI − LLᵀ), tril(M − L2L2ᵀ)
    [, log det])`` with ``M = Σ_i J(q_i)ᵀJ(q_i)``. Per configuration, SX Functions give the lower
    triangle of JᵀJ, its Jacobian in q_i, and the Hessian in q_i of ``μᵀ tril(JᵀJ)``; mapped over the n
    configurations they give M, ∂M/∂q (blocks side by side) and the q-block of the Hessian of the
    Lagrangian, which is block diagonal (M enters g linearly, with multiplier ``μ = λ_R1 + λ_R2``;
    t, L, L2 do not mix with q). So no expression is repeated n times and no derivative is taken
    through the map.

    ``cell_rows = (q, c)``: an SX column c(q) of cell constraints of one configuration, appended for every
    configuration (rows ``c(q_1), …, c(q_n)``); ``pairs``: (i, j) index pairs whose ``‖q_i − q_j‖²`` rows
    follow.
    """
    from ..identification import _nlpsol_convention

    conv = _nlpsol_convention()
    d, m, nL = model.n_joints, model.n_params, len(tril)
    p_nom = model.nominal
    # one configuration
    qi = ca.SX.sym("q", d)
    mu = ca.SX.sym("mu", nL)
    Ji = model.jacobian(qi, p_nom)
    JtJ = Ji.T @ Ji
    jtj_expr = ca.vertcat(*[JtJ[i, j] for i, j in tril])
    jtj = ca.Function("optcal_polish_jtj", [qi], [jtj_expr], ["q"], ["jtj"])
    djtj = ca.Function("optcal_polish_djtj", [qi], [ca.jacobian(jtj_expr, qi)], ["q"], ["djtj"])
    kc = 0 if cell_rows is None else cell_rows[1].numel()
    nu = ca.SX.sym("nu", kc)
    lag_i = ca.dot(mu, jtj_expr)
    if kc:
        c_q = ca.substitute(cell_rows[1], cell_rows[0], qi)
        cf = ca.Function("optcal_polish_cell", [qi], [c_q], ["q"], ["c"])
        dcf = ca.Function("optcal_polish_dcell", [qi], [ca.jacobian(c_q, qi)], ["q"], ["dc"])
        lag_i = lag_i + ca.dot(nu, c_q)
    Hi = ca.hessian(lag_i, qi)[0]
    hq = ca.Function("optcal_polish_hq", [qi, mu, nu], [ca.triu(Hi) if conv["triu"] else ca.tril(Hi)],
                     ["q", "mu", "nu"], ["h"])
    # g from the lower triangle of M and z = (t, L, L2), with its z-derivatives (M enters linearly)
    Mv = ca.SX.sym("M", nL)
    M_s = ca.SX.zeros(m, m)
    for k, (i, j) in enumerate(tril):
        M_s[i, j] = Mv[k]
        if i != j:
            M_s[j, i] = Mv[k]
    t_s = ca.SX.sym("t")
    L, xL = _lower("L", m)
    L2, xL2 = _lower("L2", m)
    R1 = M_s - t_s * ca.SX.eye(m) - L @ L.T
    R2 = M_s - L2 @ L2.T
    g_s = ca.vertcat(*[R1[i, j] for i, j in tril], *[R2[i, j] for i, j in tril])
    if use_o1:
        g_s = ca.vertcat(g_s, 2 * ca.sum1(ca.vertcat(*[ca.log(xL2[k]) for k in diag_idx])))
    z = ca.vertcat(t_s, xL, xL2)
    n_g = g_s.numel()
    lam = ca.SX.sym("lam", n_g)
    Hz = ca.hessian(ca.dot(lam, g_s), z)[0]
    cons = ca.Function("optcal_polish_constraints", [Mv, z, lam],
                       [g_s, ca.jacobian(g_s, z), ca.triu(Hz) if conv["triu"] else ca.tril(Hz)],
                       ["M", "z", "lam"], ["g", "jac_z", "hess_z"])
    # all n configurations, through maps
    x = ca.MX.sym("x", n * d + 1 + 2 * nL)
    p = ca.MX.sym("p", 0)
    Q = ca.reshape(x[:n * d], d, n)
    zx = x[n * d:]
    Msum = jtj.map("optcal_polish_jtj_sum", "serial", n, [], [0])(Q)
    g, g_z, _ = cons(Msum, zx, ca.MX(n_g, 1))
    extra = n_g - 2 * nL   # the log det row does not contain M
    dM = djtj.map("optcal_polish_djtj_map", "serial", n, [], [])(Q)          # nL × (n·d)
    jac = ca.horzcat(ca.vertcat(dM, dM, ca.MX(extra, n * d)), g_z)
    n_z = zx.numel()
    g_parts, jac_parts = [g], [jac]
    if kc:
        g_parts.append(ca.vec(cf.map("optcal_polish_cell_map", "serial", n, [], [])(Q)))      # kc·n
        dC = dcf.map("optcal_polish_dcell_map", "serial", n, [], [])(Q)                        # kc × (n·d)
        jac_parts.append(ca.horzcat(ca.diagcat(*ca.horzsplit(dC, d)), ca.MX(n * kc, n_z)))
    if pairs:
        D = np.zeros((n, len(pairs)))
        for k, (i, j) in enumerate(pairs):
            D[i, k], D[j, k] = 1.0, -1.0
        Dm = ca.sparsify(ca.DM(D))
        diff = Q @ Dm                                                                        # d × P
        g_parts.append(ca.sum1(diff * diff).T)
        # ∂‖q_i − q_j‖²/∂q_i = 2(q_i − q_j)ᵀ, ∂/∂q_j = −2(q_i − q_j)ᵀ: block i of the rows is diag(D[i, :])·diffᵀ
        jac_parts.append(ca.horzcat(*[2 * ca.diag(Dm[i, :].T) @ diff.T for i in range(n)], ca.MX(len(pairs), n_z)))
    g_all = ca.vertcat(*g_parts)
    jac = ca.vertcat(*jac_parts)
    n_all = g_all.numel()
    jac_g = ca.Function("nlp_jac_g", [x, p], [g_all, jac] if conv["jac_g_with_g"] else [jac], ["x", "p"],
                        ["g", "jac_g_x"] if conv["jac_g_with_g"] else ["jac_g_x"])
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_all)
    NU = ca.reshape(lam_g[n_g:n_g + kc * n], kc, n) if kc else ca.MX(0, n)
    Hq = hq.map("optcal_polish_hq_map", "serial", n, [1], [])(Q, lam_g[:nL] + lam_g[nL:2 * nL], NU)  # d × (n·d)
    _, _, H_rest = cons(Msum, zx, lam_g[:n_g])
    H = ca.diagcat(*ca.horzsplit(Hq, d), H_rest)
    if pairs:
        # Σ_p λ_p ‖q_i − q_j‖² has the constant Hessian 2·(D diag(λ) Dᵀ) ⊗ I_d in q
        A = 2 * (Dm @ ca.diag(lam_g[n_g + kc * n:]) @ Dm.T)
        Hs = ca.diagcat(ca.kron(A, ca.DM.eye(d)), ca.MX(n_z, n_z))
        H = H + (ca.triu(Hs) if conv["triu"] else ca.tril(Hs))
    hess_lag = ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                           ["hess_gamma_x_x"])
    return {"x": x, "p": p, "f": -x[n * d], "g": g_all}, {"jac_g": jac_g, "hess_lag": hess_lag}


def _indices(Q, jac, thr):
    J = jac(Q)
    M = information(J)
    lm = float(np.linalg.eigvalsh(M)[0])
    ld = float(slogdet_pd(M))
    return lm, ld, ld >= thr


_CELL_MARGIN = 1e-7  # [m; on the cone's cosine; on the separation's root]: the result meets the constraints afresh


def _admissible(problem, Q, min_separation):
    """The design Q meets the cell, the separation and is free of self-collision (where checked)."""
    from ..cell import admissible

    return not admissible(problem, Q, min_separation)


def polish_design(problem, Q0, o1_min=None, *, max_iter=200, tol=1e-8, margin=1e-6, ipopt_options=None,
                  min_separation=0.0):
    """Polish the configurations ``Q0`` (n, d) [rad] with IPOPT (see the module docstring).

    ``min_separation`` [rad, m] is the smallest joint-space distance kept between two configurations (0:
    none); the problem's cell (``problem.cell``) adds its rows and tighter joint limits.

    ``margin`` tightens the O1 constraint in log det, so that the returned design meets O1 ≥ O1ˢ
    when evaluated afresh. ``ipopt_options`` (dict) are passed to IPOPT (``{"max_iter": 500}``; names
    without the ``ipopt.`` prefix). A rank-deficient start is allowed: IPOPT starts from an infeasible point.
    """
    model = problem.model
    Q0 = np.array(Q0, dtype=float)
    n, d = Q0.shape
    m = model.n_params
    thr = logdet_threshold(o1_min, n, m)
    lm0, ld0, ok0 = _indices(Q0, model.jacobian_batch, thr)

    nL = m * (m + 1) // 2
    tril = [(i, j) for j in range(m) for i in range(j, m)]
    diag_idx = [k for k, (i, j) in enumerate(tril) if i == j]
    use_o1 = np.isfinite(thr)
    cell = getattr(problem, "cell", None)
    cell_rows, lbc, ubc = None, np.zeros(0), np.zeros(0)
    if cell is not None:
        q_sym = ca.SX.sym("q", d)
        c_expr, lbc, ubc = cell.casadi_constraints(problem, q_sym, margin=_CELL_MARGIN)
        cell_rows = (q_sym, c_expr) if c_expr.numel() else None
    delta = float(min_separation)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)] if delta > 0 else []
    nlp, derivatives = _polish_nlp(model, n, tril, diag_idx, use_o1, cell_rows, pairs)
    x = nlp["x"]
    opts = {"ipopt.sb": "yes", "ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": max_iter,
            "ipopt.tol": tol, "ipopt.constr_viol_tol": 1e-10, "error_on_fail": False}
    opts.update({k if k.startswith("ipopt.") else f"ipopt.{k}": v for k, v in (ipopt_options or {}).items()})
    opts.update(derivatives)
    solver = ca.nlpsol("optcal_polish", "ipopt", nlp, opts)

    # Start: t0 a little below λmin, Cholesky factors of M0 − t0 I and M0.
    M0 = information(model.jacobian_batch(Q0))
    t0 = lm0 * (1 - 1e-3) if lm0 > 0 else lm0 - 1e-6
    L0 = _cholesky(M0 - t0 * np.eye(m))
    L20 = _cholesky(M0)
    x0 = np.concatenate([Q0.ravel(), [t0], _lower_values(L0), _lower_values(L20)])
    lims = problem.robot.limits if cell is None else cell.joint_limits(problem)
    lbx = np.full(x.numel(), -np.inf)
    ubx = np.full(x.numel(), np.inf)
    lbx[:n * d] = np.tile(lims[:, 0], n)
    ubx[:n * d] = np.tile(lims[:, 1], n)
    off = n * d + 1
    lbx[[off + k for k in diag_idx]] = 0.0
    lbx[[off + nL + k for k in diag_idx]] = 1e-8
    n_g = nlp["g"].numel() - (len(lbc) * n if cell_rows is not None else 0) - len(pairs)
    lbg = np.zeros(n_g)
    ubg = np.zeros(n_g)
    if use_o1:
        lbg[-1], ubg[-1] = thr + margin, np.inf
    if cell_rows is not None:
        lbg, ubg = np.concatenate([lbg, np.tile(lbc, n)]), np.concatenate([ubg, np.tile(ubc, n)])
    if pairs:
        lbg = np.concatenate([lbg, np.full(len(pairs), (delta + _CELL_MARGIN) ** 2)])
        ubg = np.concatenate([ubg, np.full(len(pairs), np.inf)])
    x0 = np.clip(x0, lbx, ubx)
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    if status == "Invalid_Option":
        raise OptcalError(f"IPOPT refused an option among {sorted(ipopt_options or {})} (Invalid_Option)")
    success = bool(stats.get("success", False)) or status in ("Solved_To_Acceptable_Level",)
    iterations = int(stats.get("iter_count", 0))
    Q1 = np.clip(np.array(sol["x"]).ravel()[:n * d].reshape(n, d), lims[:, 0], lims[:, 1])
    lm1, ld1, ok1 = _indices(Q1, model.jacobian_batch, thr)
    fits1 = _admissible(problem, Q1, delta)
    if not (ok1 and fits1) and ok0:
        # A constraint met only to IPOPT's tolerance (or a collision): step back along the segment from the start.
        for alpha in (0.999, 0.99, 0.95, 0.9, 0.8, 0.6, 0.4, 0.2):
            Qa = Q0 + alpha * (Q1 - Q0)
            lma, lda, oka = _indices(Qa, model.jacobian_batch, thr)
            if oka and lma > lm0 and _admissible(problem, Qa, delta):
                Q1, lm1, ld1, ok1, fits1 = Qa, lma, lda, oka, True
                break
    # Kept when it meets O1ˢ and beats the start, or when the start did not meet O1ˢ at all; and always
    # only when it meets the cell, the separation and is free of self-collision.
    improved = bool(np.isfinite(lm1) and ok1 and fits1 and (lm1 > lm0 or not ok0))
    if improved:
        Q, lm, ld = Q1, lm1, ld1
        message = f"IPOPT {status} after {iterations} iterations: O3 {math.sqrt(max(lm0, 0)):.6g} -> {math.sqrt(lm1):.6g}"
        if not ok0:
            message += " (the start did not meet O1_min)"
    else:
        Q, lm, ld = Q0, lm0, ld0
        why = ("O1 constraint violated" if not ok1 else
               "cell, separation or self-collision violated" if not fits1 else "no O3 gain")
        message = f"IPOPT {status} after {iterations} iterations; start kept ({why})"
    code = 0 if status == "Solve_Succeeded" else 1 if success else -1 if status == "Maximum_Iterations_Exceeded" else -2
    return PolishResult(Q=Q, lmin=lm, logdet=ld, o1=o1_from_logdet(ld, n, m), o3=float(math.sqrt(max(lm, 0.0))),
                        improved=improved, success=success, status=code, ipopt_status=status, message=message,
                        nit=iterations)
