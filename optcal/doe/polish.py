"""IPOPT polish of the continuous joint angles: maximise the design's criterion (O3 in the paper) subject
to O1 ≥ O1ˢ, the joint limits, the problem's cell and a minimum separation of the configurations.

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

The other criteria (:mod:`optcal.doe.criteria`) are smooth and written directly, with a Cholesky factor
Lc of M(q) = Lc·Lcᵀ as variables (diag Lc ≥ ε):

- D: maximise log det M = 2·Σ log diag Lc;
- A and V: minimise tr(W M⁻¹) = ‖Y‖² with the linear solve Lc·Y = R (W = R·Rᵀ; A: R = I) as
  constraints, Y variables: R is chosen lower triangular (a semidefinite Cholesky factor of W), so Y
  is lower triangular too and only the lower triangle of Lc·Y = R is a constraint;

each with the O1 row. With σ weighting (``row_weights``) M is built from the weighted rows and the O1
row from a second factor of the unweighted information matrix (the paper's O1). Better of start and
result by the criterion, as for O3.

A distance-dependent σ (:class:`optcal.doe.RowWeights` with ``sigma_pos_ppm`` > 0) changes as the
polish moves the configurations, so the weight is not a constant there but a CasADi expression of q:
``1 / (σ_pos + ppm·10⁻⁶·‖p(q)‖)`` with p(q) the model's forward-kinematics position in the measurement
(tracker) frame, inside the per-configuration J_wᵀJ_w Function (:meth:`RowWeights.casadi`). Its
derivatives in q then enter the exact constraint Jacobian and Hessian like the Jacobian's own, so
IPOPT optimises the criterion the design reports, and start and result are compared with the weights
evaluated afresh at each (:meth:`RowWeights.at`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .. import _ipopt
from ..conventions import wrap_differences
from ..errors import OptcalError
from ..results import Result
from ._pool import information, logdet_threshold, o1_from_logdet, pd_factor, slogdet_pd
from .criteria import RowWeights, apply_row_weights, make_criterion, row_weights_at

__all__ = ["PolishResult", "polish_design"]


@dataclass(kw_only=True, repr=False)
class PolishResult(Result):
    """Outcome of :func:`polish_design` (a :class:`~optcal.results.Result`: ``success``/``status`` say how
    IPOPT ended, 0 solved, 1 solved to an acceptable level, -1 iteration limit, -3 infeasible, -2 other
    failure, as everywhere (:data:`optcal._ipopt.STATUS_OF`); ``nit`` = IPOPT iterations).

    Attributes
    ----------
    Q : ndarray (n, d)      the kept configurations [rad]
    lmin, logdet, o1, o3 : float
    improved : bool         the IPOPT result was kept (better than the start)
    ipopt_status : str      IPOPT's return status
    criterion : str         the criterion maximised
    value : float           its value (:meth:`optcal.doe.Criterion.value`, larger is better) of the kept design
    """

    Q: np.ndarray
    lmin: float
    logdet: float
    o1: float
    o3: float
    improved: bool
    ipopt_status: str
    criterion: str = "O3"
    value: float = float("nan")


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


def _polish_nlp(model, n, tril, diag_idx, use_o1, criterion="O3", row_weights=None, R=None, separate_o1=False,
                cell_rows=None, pairs=()):
    """The polish NLP for n configurations and its derivative Functions (nlpsol options).

    Variables ``x = (q_1 … q_n, z)``. For O3, ``z = (t, L, L2)`` and ``g = (tril(M − tI − LLᵀ),
    tril(M − L2L2ᵀ) [, log det])``; for D, ``z = (Lc)``, ``g = (tril(M − LcLcᵀ) [, log det])`` and
    ``f = −2 Σ log diag Lc``; for A and V, ``z = (Lc, Y)``, ``g = (tril(M − LcLcᵀ), vec(Lc·Y − R)
    [, log det])`` and ``f = ‖Y‖²`` (= tr(R Rᵀ M⁻¹), W = R Rᵀ; A: R = I). ``M = Σ_i J_w(q_i)ᵀJ_w(q_i)``
    from the rows scaled by ``row_weights``; with ``separate_o1`` the log det row is of a further factor
    ``Lu`` with ``tril(Mu − LuLuᵀ) = 0``, Mu the information matrix of the unweighted rows (the paper's
    O1), else of L2 (O3) or Lc.

    Per configuration, SX Functions give the lower triangles of J_wᵀJ_w (and JᵀJ), their Jacobian in
    q_i, and the Hessian in q_i of ``μᵀ tril(·)``; mapped over the n configurations they give M, ∂M/∂q
    (blocks side by side) and the q-block of the Hessian of the Lagrangian, which is block diagonal (M
    enters g linearly, with multiplier ``μ`` = the sum of the multipliers of the rows holding M; z does
    not mix with q). So no expression is repeated n times and no derivative is taken through the map.

    ``cell_rows = (q, c)``: an SX column c(q) of cell constraints of one configuration, appended for every
    configuration (rows ``c(q_1), …, c(q_n)``); ``pairs``: (i, j) index pairs whose ``‖q_i − q_j‖²`` rows
    follow.
    """
    conv = _ipopt.nlpsol_convention()
    d, m, nL = model.n_joints, model.n_params, len(tril)
    p_nom = model.nominal
    name = criterion
    separate_o1 = bool(separate_o1 and use_o1)
    # one configuration
    qi = ca.SX.sym("q", d)
    Ji = model.jacobian(qi, p_nom)
    Jw = Ji if row_weights is None else ca.diag(_weight_expr(row_weights, model, qi)) @ Ji
    parts = [Jw.T @ Jw] + ([Ji.T @ Ji] if separate_o1 else [])
    k_parts = len(parts)
    jtj_expr = ca.vertcat(*[P[i, j] for P in parts for i, j in tril])
    mu = ca.SX.sym("mu", k_parts * nL)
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
    # g from the lower triangles of M (and Mu) and z, with its z-derivatives (M enters linearly)
    Mv = ca.SX.sym("M", k_parts * nL)

    def _full(offset):
        M_s = ca.SX.zeros(m, m)
        for k, (i, j) in enumerate(tril):
            M_s[i, j] = Mv[offset + k]
            if i != j:
                M_s[j, i] = Mv[offset + k]
        return M_s

    M_s = _full(0)
    Mu_s = _full(nL) if separate_o1 else M_s
    rows, refs, zs = [], [], []   # constraint row blocks, which part of M each holds (0, 1 or None), z pieces

    def _factor_rows(target, part, label):
        Lf, xf = _lower(label, m)
        R_ = target - Lf @ Lf.T
        rows.append(ca.vertcat(*[R_[i, j] for i, j in tril]))
        refs.append(part)
        zs.append(xf)
        return Lf, xf

    if name == "O3":
        t_s = ca.SX.sym("t")
        zs.append(t_s)
        _factor_rows(M_s - t_s * ca.SX.eye(m), 0, "L")
        L2, xL2 = _factor_rows(Mu_s, 1 if separate_o1 else 0, "L2")
        xo1 = xL2
        f_s = -t_s
    else:
        Lc, xLc = _factor_rows(M_s, 0, "Lc")
        xo1 = xLc
        if name == "D":
            f_s = -2 * ca.sum1(ca.vertcat(*[ca.log(xLc[k]) for k in diag_idx]))
        elif _is_lower(R):
            # Lc⁻¹R is lower triangular too: Y = L_Y (lower), and only the lower triangle of Lc·Y − R can
            # be non-zero, which halves Y and its rows and keeps IPOPT's KKT system sparse.
            Y, xY = _lower("Y", m)
            zs.append(xY)
            D_ = Lc @ Y - ca.DM(R)
            rows.append(ca.vertcat(*[D_[i, j] for i, j in tril]))
            refs.append(None)
            f_s = ca.sumsqr(xY)
        else:
            r = R.shape[1]
            Y = ca.SX.sym("Y", m, r)
            zs.append(ca.vec(Y))
            rows.append(ca.vec(Lc @ Y - ca.DM(R)))
            refs.append(None)
            f_s = ca.sumsqr(Y)
        if separate_o1 and use_o1:
            _, xo1 = _factor_rows(Mu_s, 1, "Lu")
    if use_o1:
        rows.append(2 * ca.sum1(ca.vertcat(*[ca.log(xo1[k]) for k in diag_idx])))
        refs.append(None)
    g_s = ca.vertcat(*rows)
    z = ca.vertcat(*zs)
    n_g = g_s.numel()
    lam = ca.SX.sym("lam", n_g)
    lam_fs = ca.SX.sym("lam_f")
    Hz = ca.hessian(lam_fs * f_s + ca.dot(lam, g_s), z)[0]
    cons = ca.Function("optcal_polish_constraints", [Mv, z, lam, lam_fs],
                       [g_s, ca.jacobian(g_s, z), ca.triu(Hz) if conv["triu"] else ca.tril(Hz), f_s],
                       ["M", "z", "lam", "lam_f"], ["g", "jac_z", "hess_z", "f"])
    # all n configurations, through maps
    n_z = z.numel()
    x = ca.MX.sym("x", n * d + n_z)
    p = ca.MX.sym("p", 0)
    Q = ca.reshape(x[:n * d], d, n)
    zx = x[n * d:]
    Msum = jtj.map("optcal_polish_jtj_sum", "serial", n, [], [0])(Q)
    g, g_z, _, f = cons(Msum, zx, ca.MX(n_g, 1), 0)
    dM = djtj.map("optcal_polish_djtj_map", "serial", n, [], [])(Q)          # (k·nL) × (n·d)
    blocks = [dM[part * nL:(part + 1) * nL, :] if part is not None else ca.MX(rw.numel(), n * d)
              for rw, part in zip(rows, refs)]
    jac = ca.horzcat(ca.vertcat(*blocks), g_z)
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
    offsets = np.cumsum([0] + [rw.numel() for rw in rows])
    mus = []
    for part in range(k_parts):
        held = [lam_g[int(offsets[b]):int(offsets[b + 1])] for b, ref in enumerate(refs) if ref == part]
        mus.append(sum(held[1:], held[0]))
    NU = ca.reshape(lam_g[n_g:n_g + kc * n], kc, n) if kc else ca.MX(0, n)
    Hq = hq.map("optcal_polish_hq_map", "serial", n, [1], [])(Q, ca.vertcat(*mus), NU)   # d × (n·d)
    _, _, H_rest, _ = cons(Msum, zx, lam_g[:n_g], lam_f)
    H = ca.diagcat(*ca.horzsplit(Hq, d), H_rest)
    if pairs:
        # Σ_p λ_p ‖q_i − q_j‖² has the constant Hessian 2·(D diag(λ) Dᵀ) ⊗ I_d in q
        A = 2 * (Dm @ ca.diag(lam_g[n_g + kc * n:]) @ Dm.T)
        Hs = ca.diagcat(ca.kron(A, ca.DM.eye(d)), ca.MX(n_z, n_z))
        H = H + (ca.triu(Hs) if conv["triu"] else ca.tril(Hs))
    hess_lag = ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                           ["hess_gamma_x_x"])
    return {"x": x, "p": p, "f": f, "g": g_all}, {"jac_g": jac_g, "hess_lag": hess_lag}


def _is_lower(R):
    return R is not None and R.shape[0] == R.shape[1] and not np.any(np.triu(R, 1))


def _lower_sqrt(W, rtol=1e-12):
    """A factor R with W = R·Rᵀ for a symmetric positive semidefinite W: lower triangular (a Cholesky
    factorisation that leaves the columns of zero pivots empty) when that reproduces W to ``rtol``, else
    U·√Λ from the eigen-decomposition (m×r)."""
    W = 0.5 * (np.asarray(W, dtype=float) + np.asarray(W, dtype=float).T)
    m = W.shape[0]
    L = np.zeros((m, m))
    tol = rtol * max(float(np.max(np.diag(W))), 1e-300)
    for j in range(m):
        dj = W[j, j] - L[j, :j] @ L[j, :j]
        if dj > tol:
            L[j, j] = math.sqrt(dj)
            L[j + 1:, j] = (W[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / L[j, j]
    if np.max(np.abs(L @ L.T - W)) <= 1e3 * tol:
        return L
    w, U = np.linalg.eigh(W)
    keep = w > 1e-14 * w[-1]
    return U[:, keep] * np.sqrt(w[keep])


def _weight_expr(row_weights, model, qi):
    """The row weights of one configuration as a CasADi column: constant (an array (q,)) or, for
    :class:`RowWeights`, an expression of the symbols ``qi`` (distance-dependent σ)."""
    if isinstance(row_weights, RowWeights):
        return row_weights.casadi(model, qi)
    return ca.DM(np.asarray(row_weights, dtype=float))


def _indices(Q, model, thr, crit=None, row_weights=None):
    """λmin, log det (unweighted rows), O1 ≥ O1ˢ, and the criterion's value of the (weighted) rows."""
    J = model.jacobian_batch(Q)
    M = information(J)
    lm = float(np.linalg.eigvalsh(M)[0])
    ld = float(slogdet_pd(M))
    if crit is None:
        return lm, ld, ld >= thr, lm
    Mw = M if row_weights is None else information(apply_row_weights(J, row_weights_at(row_weights, model, Q)))
    return lm, ld, ld >= thr, float(crit.value(Mw))


_CELL_MARGIN = 1e-7  # [m; on the cone's cosine; on the separation's root]: the result meets the constraints afresh


def _admissible(problem, Q, min_separation):
    """The design Q meets the cell, the separation and is free of self-collision (where checked)."""
    from ..cell import admissible

    return not admissible(problem, Q, min_separation)


def _rows_ok(problem, Q):
    """Per configuration (rows of Q): inside the cell (or the joint limits) and free of self-collision."""
    from ..cell import TOL
    from ..collision import collision_free

    cell = getattr(problem, "cell", None)
    if cell is not None:
        ok = cell.feasible(problem, Q)
    else:
        lims = problem.robot.limits
        ok = np.all((Q >= lims[:, 0] - TOL) & (Q <= lims[:, 1] + TOL), axis=1)
    free = collision_free(problem, Q)
    return ok if free is None else ok & free


def _repair(problem, Q0, Q1, min_separation):
    """Q1 with each inadmissible configuration moved back towards its start Q0 (the start if need be), and
    configurations that end up too close to another reverted to their (separated) starts."""
    from ..cell import separation_ok
    Q = Q1.copy()
    for i in np.flatnonzero(~_rows_ok(problem, Q1)):
        Q[i] = Q0[i]
        for alpha in (0.9, 0.75, 0.5, 0.25):
            row = Q0[i] + alpha * (Q1[i] - Q0[i])
            if _rows_ok(problem, row[None])[0]:
                Q[i] = row
                break
    moved = np.any(Q != Q0, axis=1)
    revolute = problem.robot.revolute
    while min_separation > 0 and not separation_ok(Q, min_separation, revolute=revolute):
        diff = wrap_differences(Q[:, None] - Q[None], revolute)
        d2 = np.einsum("ikj,ikj->ik", diff, diff)
        d2[np.diag_indices(len(Q))] = np.inf
        close = np.argwhere(d2 < min_separation ** 2 * (1 - 1e-9))
        i = next(int(k) for pair in close for k in pair if moved[k])  # a moved one: the starts are apart
        Q[i], moved[i] = Q0[i], False
    return Q


def polish_design(problem, Q0, o1_min=None, *, max_iter=200, tol=1e-8, margin=1e-6, ipopt_options=None,
                  criterion="O3", W=None, row_weights=None, min_separation=0.0, progress=None, fixed=None,
                  _retries=2):
    """Polish the configurations ``Q0`` (n, d) [rad] with IPOPT (see the module docstring).

    ``min_separation`` [rad, m] is the smallest joint-space distance kept between two configurations (0:
    none); the problem's cell (``problem.cell``) adds its rows and tighter joint limits. ``progress``
    (callable, e.g. a tqdm bar's ``update``) is called with 1 at every IPOPT iteration. ``fixed``: indices
    of configurations kept exactly as in ``Q0`` (the others move).

    Self-collision is not an IPOPT constraint: when the result has configurations in self-collision and
    neither moving those back towards their starts nor stepping back along the whole segment helps, the
    polish is run again with those configurations fixed at their starts (at most twice more; the message
    says so).

    ``margin`` tightens the O1 constraint in log det, so that the returned design meets O1 ≥ O1ˢ
    when evaluated afresh. ``ipopt_options`` (dict) are passed to IPOPT (``{"max_iter": 500}``; names with
    or without the ``ipopt.`` prefix; an option IPOPT refuses is an OptcalError, :func:`optcal._ipopt.user_options`).
    A rank-deficient start is allowed: IPOPT starts from an infeasible point. A SIGINT or SIGTERM stops
    IPOPT at the end of its iteration and is raised again (:class:`optcal._ipopt.Solver`).

    ``criterion`` ("O3", "D", "A", "V"; any case) is maximised, for "V" with the weight ``W`` (m, m);
    ``row_weights`` (q,) scale the Jacobian rows of the criterion's information matrix (1/σ per row for σ
    weighting; the matrix is rescaled internally to a unit mean diagonal, which changes no criterion's
    optimum); a :class:`optcal.doe.RowWeights` with a distance-dependent σ weights each configuration by
    its own σ(q), a CasADi expression inside the NLP (module docstring); the O1 constraint always uses
    the unweighted rows.
    """
    crit = make_criterion(criterion, W)
    model = problem.model
    Q0 = np.array(Q0, dtype=float)
    n, d = Q0.shape
    m = model.n_params
    thr = logdet_threshold(o1_min, n, m)
    lm0, ld0, ok0, v0 = _indices(Q0, model, thr, crit, row_weights)

    nL = m * (m + 1) // 2
    tril = [(i, j) for j in range(m) for i in range(j, m)]
    diag_idx = [k for k, (i, j) in enumerate(tril) if i == j]
    use_o1 = np.isfinite(thr)
    J0 = model.jacobian_batch(Q0)
    Mu0 = information(J0)
    weights = None
    if isinstance(row_weights, RowWeights) and not row_weights.constant:
        scale = math.sqrt(max(float(np.trace(information(apply_row_weights(J0, row_weights.at(model, Q0))))) / m,
                              1e-300))
        weights = row_weights.scaled(1.0 / scale)
        M0 = information(apply_row_weights(J0, weights.at(model, Q0)))
    else:
        if row_weights is not None:
            weights = np.asarray(row_weights_at(row_weights, model, Q0), dtype=float)
            weights = weights / math.sqrt(max(float(np.trace(information(J0 * weights[:, None]))) / m, 1e-300))
        M0 = Mu0 if weights is None else information(J0 * weights[:, None])
    separate = weights is not None and use_o1
    R = None
    if crit.name in ("A", "V"):
        R = np.eye(m) if crit.name == "A" else _lower_sqrt(crit.W)
        F0 = pd_factor(M0, ridge=True)
        f0 = float(np.sum((F0.Linv @ R) ** 2)) if F0 is not None else 1.0
        R = R / math.sqrt(max(f0, 1e-300))   # the objective starts near 1
    cell = getattr(problem, "cell", None)
    cell_rows, lbc, ubc = None, np.zeros(0), np.zeros(0)
    if cell is not None:
        q_sym = ca.SX.sym("q", d)
        c_expr, lbc, ubc = cell.casadi_constraints(problem, q_sym, margin=_CELL_MARGIN)
        cell_rows = (q_sym, c_expr) if c_expr.numel() else None
    delta = float(min_separation)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)] if delta > 0 else []
    nlp, derivatives = _polish_nlp(model, n, tril, diag_idx, use_o1, crit.name, weights, R, separate,
                                   cell_rows, pairs)
    x = nlp["x"]
    opts = {"ipopt.max_iter": max_iter, "ipopt.tol": tol, "ipopt.constr_viol_tol": 1e-10, "error_on_fail": False,
            **derivatives}
    solver = _ipopt.Solver("optcal_polish", nlp, opts, _ipopt.user_options(ipopt_options))

    # Start: Cholesky factors of M0 − t0 I (O3, t0 a little below λmin) and M0 (and Mu0), Y0 = Lc0⁻¹R.
    lims = problem.robot.limits if cell is None else cell.joint_limits(problem)
    lbx = np.full(x.numel(), -np.inf)
    ubx = np.full(x.numel(), np.inf)
    lbx[:n * d] = np.tile(lims[:, 0], n)
    ubx[:n * d] = np.tile(lims[:, 1], n)
    fixed = np.unique(np.asarray([] if fixed is None else fixed, dtype=int))
    if fixed.size and (fixed.min() < 0 or fixed.max() >= n):
        raise OptcalError(f"fixed configurations must be row indices 0..{n - 1}, got {fixed.tolist()}")
    for i in fixed:
        row = np.clip(Q0[i], lims[:, 0], lims[:, 1])
        lbx[i * d:(i + 1) * d] = ubx[i * d:(i + 1) * d] = row
    z0 = []
    off = n * d

    def _factor_start(A, floor):
        nonlocal off
        L0 = _cholesky(A)
        lbx[[off + k for k in diag_idx]] = floor
        z0.append(_lower_values(L0))
        off += nL
        return L0

    if crit.name == "O3":
        lw0 = float(np.linalg.eigvalsh(M0)[0])
        t0 = lw0 * (1 - 1e-3) if lw0 > 0 else lw0 - 1e-6
        z0.append([t0])
        off += 1
        _factor_start(M0 - t0 * np.eye(m), 0.0)
        _factor_start(Mu0 if separate else M0, 1e-8)
    else:
        Lc0 = _factor_start(M0, 1e-8)
        if R is not None:
            Y0 = np.linalg.solve(Lc0, R)
            z0.append(_lower_values(Y0) if _is_lower(R) else Y0.ravel(order="F"))
            off += nL if _is_lower(R) else R.size
        if separate:
            _factor_start(Mu0, 1e-8)
    x0 = np.concatenate([Q0.ravel(), *[np.asarray(v, dtype=float) for v in z0]])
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
    sol, stats = solver.solve(progress, x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    status = str(stats.get("return_status", "unknown"))
    code = _ipopt.status_code(status)
    success = code >= 0
    iterations = int(stats.get("iter_count", 0))
    Q1 = np.clip(np.array(sol["x"]).ravel()[:n * d].reshape(n, d), lims[:, 0], lims[:, 1])
    Q1[fixed] = Q0[fixed]
    Q_ipopt = Q1.copy()
    evaluate = lambda Q: _indices(Q, model, thr, crit, row_weights)  # noqa: E731
    lm1, ld1, ok1, v1 = evaluate(Q1)
    fits1 = _admissible(problem, Q1, delta)
    if ok1 and not fits1 and ok0:
        # Self-collision (not an IPOPT constraint) or a cell row met only to IPOPT's tolerance, usually in a
        # few configurations: move just those back towards their starts.
        Qr = _repair(problem, Q0, Q1, delta)
        lmr, ldr, okr, vr = evaluate(Qr)
        if okr and vr > v0 and _admissible(problem, Qr, delta):
            Q1, lm1, ld1, ok1, v1, fits1 = Qr, lmr, ldr, okr, vr, True
    if not (ok1 and fits1) and ok0:
        # A constraint met only to IPOPT's tolerance (or a collision): step back along the segment from the start.
        for alpha in (0.999, 0.99, 0.95, 0.9, 0.8, 0.6, 0.4, 0.2):
            Qa = Q0 + alpha * (Q1 - Q0)
            lma, lda, oka, va = evaluate(Qa)
            if oka and va > v0 and _admissible(problem, Qa, delta):
                Q1, lm1, ld1, ok1, v1, fits1 = Qa, lma, lda, oka, va, True
                break
    # Kept when it meets O1ˢ and beats the start, or when the start did not meet O1ˢ at all; and always
    # only when it meets the cell, the separation and is free of self-collision.
    improved = bool(np.isfinite(v1) and ok1 and fits1 and (v1 > v0 or not ok0))
    if not improved and _retries > 0 and ok0 and ok1:
        from ..collision import collision_free

        free = collision_free(problem, Q_ipopt)
        hit = np.setdiff1d(np.flatnonzero(~free) if free is not None else [], fixed)
        if hit.size:  # polish again with the colliding configurations kept at their (free) starts
            again = polish_design(problem, Q0, o1_min, max_iter=max_iter, tol=tol, margin=margin,
                                  ipopt_options=ipopt_options, criterion=criterion, W=W, row_weights=row_weights,
                                  min_separation=min_separation, progress=progress,
                                  fixed=np.union1d(fixed, hit), _retries=_retries - 1)
            again.nit += iterations
            note = (f"{hit.size} configuration(s) of the IPOPT result ({status}, {iterations} iterations) in "
                    "self-collision, polished again with them fixed at their starts; ")
            again.message = note + again.message
            return again
    label = "O3" if crit.name == "O3" and row_weights is None else f"the {crit.name} criterion"
    if improved:
        Q, lm, ld, value = Q1, lm1, ld1, v1
        if crit.name == "O3" and row_weights is None:
            change = f"O3 {math.sqrt(max(lm0, 0)):.6g} -> {math.sqrt(max(lm1, 0)):.6g}"
        else:
            change = f"{crit.name} value {v0:.6g} -> {v1:.6g}"
        message = f"IPOPT {status} after {iterations} iterations: {change}"
        if not ok0:
            message += " (the start did not meet O1_min)"
    else:
        Q, lm, ld, value = Q0, lm0, ld0, v0
        why = ("O1 constraint violated" if not ok1 else
               "cell, separation or self-collision violated" if not fits1 else f"no gain in {label}")
        message = f"IPOPT {status} after {iterations} iterations; start kept ({why})"
    return PolishResult(Q=Q, lmin=lm, logdet=ld, o1=o1_from_logdet(ld, n, m), o3=float(math.sqrt(max(lm, 0.0))),
                        improved=improved, success=success, status=code, ipopt_status=status, message=message,
                        nit=iterations, criterion=crit.name, value=value)
