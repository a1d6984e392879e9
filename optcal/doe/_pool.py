"""The candidate pool and the numerical kernels shared by the design stages.

A :class:`Pool` holds the candidate configurations (N, d) [rad] and their identification Jacobian
blocks J_c (N, q, m), computed once through the compiled batched Jacobian. The m×m blocks
B_c = J_cᵀJ_c are never stored for the whole pool (248 832 × 20 × 20 doubles would be 800 MB);
they are formed in chunks only for the candidates that are evaluated exactly.

Conventions used by every stage: for an n-configuration set with information matrix M,

- O1 = det(M)^(1/2m) / √n, so ``O1 ≥ O1ˢ`` ⇔ ``log det M ≥ 2m·log(O1ˢ·√n)`` (:func:`logdet_threshold`);
- O3 = √λmin(M).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .._checks import memory_fits

_CHUNK = 8192  # candidates per chunk when m×m matrices are formed


def logdet_threshold(o1_min, n, m):
    """The log det M that an n-configuration set needs for O1 ≥ ``o1_min`` (−inf for o1_min ≤ 0)."""
    if o1_min is None or o1_min <= 0:
        return -math.inf
    return 2.0 * m * math.log(o1_min * math.sqrt(n))


def o1_from_logdet(logdet, n, m):
    """O1 of an n-configuration set from log det M."""
    logdet = np.asarray(logdet, dtype=float)
    with np.errstate(over="ignore", under="ignore"):
        out = np.exp(logdet / (2.0 * m)) / np.sqrt(n)
    return float(out) if out.ndim == 0 else out


def information(J_blocks):
    """M = Σ J_iᵀJ_i of blocks (k, q, m), shape (m, m), symmetrised."""
    J = np.asarray(J_blocks, dtype=float)
    M = np.einsum("kri,krj->ij", J, J)
    return 0.5 * (M + M.T)


def slogdet_pd(M):
    """log det of symmetric matrices (..., m, m); −inf where not positive definite."""
    sign, value = np.linalg.slogdet(M)
    return np.where(sign > 0, value, -np.inf)


def lmin(M):
    """Smallest eigenvalue of symmetric matrices (..., m, m)."""
    return np.linalg.eigvalsh(M)[..., 0]


def add_lmin_exact(M, J_sub):
    """λmin(M + J_cᵀJ_c) for blocks J_sub (k, q, m), computed in chunks: shape (k,).

    This one function is used by the pruned search and by brute force, so both see identical values.
    """
    k = J_sub.shape[0]
    out = np.empty(k)
    for s in range(0, k, _CHUNK):
        Jc = J_sub[s:s + _CHUNK]
        A = M[None, :, :] + np.matmul(np.swapaxes(Jc, 1, 2), Jc)
        out[s:s + _CHUNK] = lmin(A)
    return out


def add_logdet_exact(M, J_sub):
    """log det(M + J_cᵀJ_c) by direct m×m determinants, in chunks: shape (k,) (the slow reference)."""
    k = J_sub.shape[0]
    out = np.empty(k)
    for s in range(0, k, _CHUNK):
        Jc = J_sub[s:s + _CHUNK]
        out[s:s + _CHUNK] = slogdet_pd(M[None, :, :] + np.matmul(np.swapaxes(Jc, 1, 2), Jc))
    return out


class Factor(NamedTuple):
    """Cholesky factorisation M (+ ridge·I) = L Lᵀ used by the rank-q kernels.

    Attributes
    ----------
    L, Linv : ndarray, shape (m, m)   lower-triangular factor and its inverse
    logdet : float                    log det of the factored matrix
    ridge : float                     ε added to the diagonal (0 when M itself was positive definite)
    """

    L: np.ndarray
    Linv: np.ndarray
    logdet: float
    ridge: float


def pd_factor(M, *, ridge=True):
    """Cholesky factor of a symmetric M, or of M + εI when M is not numerically positive definite.

    Whether M is positive definite is decided by whether ``np.linalg.cholesky`` succeeds, not by the
    sign of a determinant: a rank-deficient M often has a finite, positive log det from round-off.
    With ``ridge`` the ridge starts at ε = 1e-9·tr(M)/m and grows by 10³ until the factorisation
    succeeds; without it, None is returned for a matrix that is not positive definite.
    """
    M = np.asarray(M, dtype=float)
    m = M.shape[0]
    eps = 0.0
    scale = max(float(np.trace(M)) / m, 1e-12) if np.all(np.isfinite(M)) else math.nan
    for attempt in range(8):
        try:
            L = np.linalg.cholesky(M if eps == 0.0 else M + eps * np.eye(m))
        except np.linalg.LinAlgError:
            if not ridge or not math.isfinite(scale):
                return None
            eps = 1e-9 * scale if eps == 0.0 else 1e3 * eps
            continue
        d = np.diagonal(L)
        if not np.all(np.isfinite(L)) or np.any(d <= 0):
            return None
        Linv = np.linalg.inv(L)
        return Factor(L, Linv, float(2.0 * np.sum(np.log(d))), eps)
    return None


def update_terms(F, J_sub, sign=1.0, C=None):
    """Rank-q updates of M = L Lᵀ (a :class:`Factor`) by the blocks J_c (k, q, m), with q×q matrices only.

    With Y_c = J_c L⁻ᵀ and G_c = I_q + s·Y_c Y_cᵀ (s = ``sign``: +1 adds J_cᵀJ_c, −1 removes it):

    - log det(M + s·J_cᵀJ_c) = log det M + log det G_c (determinant lemma);
    - with C = L⁻¹R (m, r) for a weight W = R Rᵀ, Sherman–Morrison–Woodbury gives
      tr(W (M + s·J_cᵀJ_c)⁻¹) = tr(W M⁻¹) − s·tr(T_cᵀ G_c⁻¹ T_c), T_c = Y_c C: one q×q solve per candidate.

    Returns
    -------
    logdet : ndarray, shape (k,)    −inf where the updated matrix is not positive definite
    dtrace : ndarray, shape (k,) or None
        The change of tr(W M⁻¹) (+inf where not positive definite); None when ``C`` is None.
    """
    k, q, m = J_sub.shape
    Y = (J_sub.reshape(k * q, m) @ F.Linv.T).reshape(k, q, m)
    G = np.matmul(Y, np.swapaxes(Y, 1, 2))
    if sign < 0:
        G = -G
    G += np.eye(q)[None]
    sgn, ld = np.linalg.slogdet(G)
    ok = sgn > 0
    logdet = np.where(ok, F.logdet + ld, -np.inf)
    if C is None:
        return logdet, None
    r = C.shape[1]
    T = (Y.reshape(k * q, m) @ C).reshape(k, q, r)
    if not np.all(ok):
        G[~ok] = np.eye(q)
    X = np.linalg.solve(G, T)
    dtrace = -sign * np.einsum("kqr,kqr->k", T, X)
    dtrace[~ok] = np.inf
    return logdet, dtrace


def whitened(M, J_sub):
    """Y_c = J_c L⁻ᵀ for M = L Lᵀ, shape (k, q, m); None when M is not positive definite."""
    F = pd_factor(M, ridge=False)
    if F is None:
        return None
    k, q, m = J_sub.shape
    return (J_sub.reshape(k * q, m) @ F.Linv.T).reshape(k, q, m)


def add_logdet_lemma(M, J_sub, logdet_M=None, Y=None):
    """log det(M + J_cᵀJ_c) = log det M + log det(I_q + J_c M⁻¹ J_cᵀ): q×q determinants, shape (k,).

    Falls back to :func:`add_logdet_exact` when M is not positive definite (Cholesky fails).
    """
    if Y is None:
        Y = whitened(M, J_sub)
    if Y is None:
        return add_logdet_exact(M, J_sub)
    if logdet_M is None:
        logdet_M = float(slogdet_pd(M))
    q = Y.shape[1]
    G = np.matmul(Y, np.swapaxes(Y, 1, 2))
    G += np.eye(q)[None]
    return logdet_M + slogdet_pd(G)


def remove_scores(M, J_set):
    """λmin and log det of M − J_iᵀJ_i for each member i of a set with blocks J_set (k, q, m)."""
    A = M[None, :, :] - np.matmul(np.swapaxes(J_set, 1, 2), J_set)
    A = 0.5 * (A + np.swapaxes(A, 1, 2))
    return lmin(A), slogdet_pd(A)


def rayleigh_ritz_upper(M, J_sub, p=3):
    """Upper bounds on λmin(M + J_cᵀJ_c), shape (k,).

    With V_p the p lowest eigenvectors of M (eigenvalues Λ_p), the Rayleigh–Ritz value
    λmin(Λ_p + (J_c V_p)ᵀ(J_c V_p)) is the smallest eigenvalue of M + B_c restricted to span V_p, hence
    ≥ the true smallest eigenvalue (Courant–Fischer). p = 1 gives the Rayleigh bound λ1 + ‖J_c v1‖².
    """
    w, V = np.linalg.eigh(M)
    p = max(1, min(p, M.shape[0]))
    Vp = V[:, :p]
    k, q, m = J_sub.shape
    K = (J_sub.reshape(k * q, m) @ Vp).reshape(k, q, p)
    if p == 1:
        return w[0] + np.einsum("kr,kr->k", K[:, :, 0], K[:, :, 0])
    P = np.matmul(np.swapaxes(K, 1, 2), K)
    P[:, np.arange(p), np.arange(p)] += w[:p]
    return lmin(P)


def beats(M, J_sub, beta, eig=None):
    """Exact test λmin(M + J_cᵀJ_c) > β for every block, with q×q matrices only: bool array (k,).

    In the eigenbasis of M (eigenvalues Λ, none equal to β), D = Λ − βI and K_c = J_c V. Haynsworth's
    inertia formula on [[D, K_cᵀ], [K_c, −I]] gives #neg(D + K_cᵀK_c) = #neg(D) − #neg(G_c) with
    G_c = I_q + K_c D⁻¹ K_cᵀ, so M + B_c − βI ≻ 0 exactly when G_c has #neg(D) negative eigenvalues.
    One 6×6 symmetric eigenvalue problem per candidate instead of an m×m one.
    """
    w, V = np.linalg.eigh(M) if eig is None else eig
    dinv = 1.0 / (w - beta)
    n_neg = int(np.sum(w < beta))
    k, q, m = J_sub.shape
    K = (J_sub.reshape(k * q, m) @ V).reshape(k, q, m)
    G = np.matmul(K * dinv[None, None, :], np.swapaxes(K, 1, 2))
    G += np.eye(q)[None]
    if n_neg == 0:
        return np.ones(k, dtype=bool)
    if n_neg == 1:  # exactly one negative eigenvalue of G <=> det G < 0 (G has at most one)
        sign, _ = np.linalg.slogdet(G)
        return sign < 0
    return np.sum(np.linalg.eigvalsh(G) < 0, axis=1) == n_neg


class Pool:
    """Candidate configurations and their Jacobian blocks.

    Parameters
    ----------
    problem : optcal.Problem
    Q : array-like, shape (N, d), optional
        Candidate configurations [rad] (default: ``problem.candidates()``).
    J : array-like, shape (N, q, m), optional
        Their Jacobian blocks (default: computed with ``problem.model.jacobian_batch``).
    """

    def __init__(self, problem, Q=None, J=None):
        self.problem = problem
        if J is None:
            n = problem.pool_size if Q is None else len(Q)
            q, m = problem.n_rows, problem.n_params
            memory_fits(n * (q * m + problem.n_joints) * 8,
                        f"the Jacobian stack of the candidate pool of {problem.name!r} ({n:.6g} configurations x "
                        f"{q} rows x {m} parameters x 8 bytes)", "use a coarser grid_step or a sampled pool")
        self.Q = np.ascontiguousarray(problem.candidates() if Q is None else Q, dtype=float)
        if J is None:
            J = problem.model.jacobian_batch(self.Q)
        self.J = np.ascontiguousarray(J, dtype=float)
        self.size, self.n_rows, self.m = self.J.shape

    def M(self, idx):
        """Information matrix of the candidates ``idx`` (computed afresh, in sorted order)."""
        return information(self.J[np.sort(np.asarray(idx, dtype=int))])

    def describe(self):
        p = self.problem
        steps = [f"{s * 1000:g} mm" if j.kind == "prismatic" else f"{math.degrees(s):g}°"
                 for j, s in zip(p.robot.joints, p.steps)]
        return f"grid pool of {self.size} candidate configurations (grid step {', '.join(dict.fromkeys(steps))})"
