"""The candidate pool and the numerical kernels shared by the design stages.

A :class:`Pool` holds the candidate configurations Q (N, d) [rad] and their identification Jacobian
blocks J_c (N, q, m), computed once through the compiled batched Jacobian. The m×m blocks B_c = J_cᵀJ_c
are never stored for the whole pool (248 832 × 20 × 20 doubles would be 800 MB); they are formed in
chunks only for the candidates that are evaluated exactly.

Conventions used by every stage: for an n-configuration set with information matrix M,

- O1 = det(M)^(1/2m) / √n, so ``O1 ≥ O1ˢ`` ⇔ ``log det M ≥ 2m·log(O1ˢ·√n)`` (:func:`logdet_threshold`);
- O3 = √λmin(M).

Storage of the blocks (:class:`Pool`, ``storage="auto"``). Up to :data:`FLOAT64_MAX_BYTES` (256 MiB) the
blocks are stored in float64, as computed. Larger pools store them in float32 (N·q·m·4 bytes: 720 MB for a
million 6×30 blocks) when that fits the memory budget (:func:`memory_budget`), else not at all: every pass
recomputes them chunk by chunk through the compiled model (slow: about 10 µs per 6-axis configuration and
pass). The arithmetic is float64 throughout: stored float32 chunks are converted chunk by chunk. Scores
computed from rounded blocks are used only with rigorous rounding margins (bounds, pruning, candidate
ranking); every value that decides a design (exact λmin, log det, traces of the candidates that can win)
comes from float64 blocks recomputed through the compiled model, which returns the same numbers as the
float64 store would hold. A pool that does not fit the budget even without stored blocks is refused with
one line that says how large it is and what to do.

Small symmetric q×q matrices (q = 3 or 6: one measurement's rows) appear once per candidate in every
rank-q update. They are processed as stacks: the entries of all k matrices as arrays of shape (k,)
(contiguous), factored by one unrolled LDLᵀ written in numpy (:func:`ldl_entries`), instead of k separate
LAPACK calls. :func:`reference_kernels` switches back to the per-matrix LAPACK kernels (for comparisons
and benchmarks).
"""

from __future__ import annotations

import contextlib
import math
import os
from typing import NamedTuple

import numpy as np

from .. import _checks
from .._checks import MEMORY_SHARE
from ..errors import OptcalError

_CHUNK = 4096  # candidates per chunk in the batched kernels (a 6×30 float64 chunk is 5.9 MB)

FLOAT64_MAX_BYTES = 256 * 2 ** 20
"""Pools whose float64 Jacobian blocks take at most this many bytes store them in float64 (``storage="auto"``)."""

MEMORY_ENV = "OPTCAL_POOL_MEMORY"
"""Environment variable overriding the pool memory budget: bytes, or a number with K, M, G or T (``2G``)."""

_WORK_BYTES = 96  # per candidate: scores, bounds, orderings and masks the stages keep for the whole pool

STORAGES = ("auto", "float64", "float32", "recompute")

_UNIT_F32 = 2.0 ** -24  # unit roundoff of float32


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
    """M = Σ J_iᵀJ_i of blocks (k, q, m), shape (m, m), symmetrised (float64 arithmetic)."""
    J = np.asarray(J_blocks, dtype=float)
    M = np.einsum("kri,krj->ij", J, J)
    return 0.5 * (M + M.T)


def _f64(a):
    return a if a.dtype == np.float64 else a.astype(np.float64)


# ----------------------------------------------------------------------------------------------------------
# Stacks of small symmetric matrices as entry arrays

_REFERENCE = False  # True inside reference_kernels(): the per-matrix LAPACK kernels


@contextlib.contextmanager
def reference_kernels():
    """Within this context the q×q kernels use per-matrix LAPACK calls (``slogdet``, ``eigvalsh``, ``solve``)
    on chunks of 8192 candidates, as before the batched kernels: for comparisons and benchmarks."""
    global _REFERENCE, _CHUNK
    saved = _REFERENCE, _CHUNK
    _REFERENCE, _CHUNK = True, 8192
    try:
        yield
    finally:
        _REFERENCE, _CHUNK = saved


def stack_entries(A):
    """The entries of a stack of matrices A (k, q, q) as one array (q, q, k), contiguous along k."""
    A = np.asarray(A, dtype=float)
    return np.ascontiguousarray(np.moveaxis(A, 0, -1))


def gram_entries(Y, scale=None):
    """Entries (q, q, k) of G_c = Y_c diag(scale) Y_cᵀ for blocks Y (k, q, r) (``scale`` (r,) or None)."""
    Z = Y if scale is None else Y * scale
    return np.einsum("kir,kjr->ijk", Z, Y, optimize=True)


def ldl_entries(A):
    """Unpivoted LDLᵀ factorisation of k symmetric q×q matrices given by their entries A (q, q, k).

    Only the lower triangle of A is read. Returns ``L`` (q, q, k) (unit lower triangular: the entries
    below the diagonal are meaningful, the rest are not) and the pivots ``d`` (q, k), so that
    A_c = L_c diag(d_c) L_cᵀ for every c with nonzero pivots. All operations are on arrays of shape (k,);
    a zero pivot gives inf/nan in the later entries of that matrix (the callers test the pivots).
    By Sylvester's law of inertia the signs of the pivots are the signs of the eigenvalues.
    """
    q, _, k = A.shape
    d = np.empty((q, k))
    L = np.empty((q, q, k))
    Wt = np.empty((q, q, k))  # Wt[i, j] = L[i, j]·d[j]
    tmp = np.empty(k)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for j in range(q):
            dj = d[j]
            dj[:] = A[j, j]
            for t in range(j):
                np.multiply(L[j, t], Wt[j, t], out=tmp)
                dj -= tmp
            inv = 1.0 / dj
            for i in range(j + 1, q):
                s = Wt[i, j]
                s[:] = A[i, j]
                for t in range(j):
                    np.multiply(L[i, t], Wt[j, t], out=tmp)
                    s -= tmp
                np.multiply(s, inv, out=L[i, j])
    return L, d


def logdet_pd_entries(A):
    """log det of symmetric q×q matrices given by entries A (q, q, k): shape (k,), −inf where not positive
    definite (a pivot of the LDLᵀ factorisation ≤ 0 or not finite, which is Cholesky's test)."""
    _, d = ldl_entries(A)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.all(d > 0, axis=0) & np.all(np.isfinite(d), axis=0)
        return np.where(ok, np.sum(np.log(np.where(ok, d, 1.0)), axis=0), -np.inf)


def negative_count_entries(A, G=None):
    """Number of negative eigenvalues of symmetric q×q matrices given by entries A (q, q, k): int array (k,).

    From the signs of the LDLᵀ pivots (Sylvester's law of inertia). Where the factorisation is not
    trustworthy — a pivot tiny against the matrix (|d| ≤ 1e-9·max|A|), or element growth (Σ_j l_ij²|d_j|
    above 1e4·max|A|), which happens only near singular matrices — the count comes from ``eigvalsh`` of
    those matrices (``G`` (k, q, q) if given, else rebuilt from A).
    """
    q, _, k = A.shape
    L, d = ldl_entries(A)
    scale = np.max(np.abs(A.reshape(q * q, k)), axis=0)
    with np.errstate(invalid="ignore", over="ignore"):
        growth = np.zeros(k)
        for i in range(q):
            g = np.abs(d[i]).copy()
            for j in range(i):
                g += L[i, j] ** 2 * np.abs(d[j])
            np.maximum(growth, g, out=growth)
        bad = ~(np.all(np.abs(d) > 1e-9 * scale, axis=0) & (growth <= 1e4 * scale))
    count = np.sum(d < 0, axis=0)
    if np.any(bad):
        idx = np.flatnonzero(bad)
        Gb = np.moveaxis(A[:, :, idx], -1, 0) if G is None else G[idx]
        Gb = np.tril(Gb) + np.swapaxes(np.tril(Gb, -1), 1, 2)
        count[idx] = np.sum(np.linalg.eigvalsh(Gb) < 0, axis=1)
    return count


def slogdet_pd(M):
    """log det of symmetric matrices (..., m, m); −inf where not positive definite.

    Stacks of small matrices (m ≤ 8, at least 32 of them) go through the batched LDLᵀ
    (:func:`logdet_pd_entries`); others through LAPACK's ``slogdet`` (−inf where its sign is not positive).
    """
    M = np.asarray(M, dtype=float)
    if not _REFERENCE and M.ndim == 3 and M.shape[-1] <= 8 and M.shape[0] >= 32:
        return logdet_pd_entries(stack_entries(M))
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
        Jc = _f64(J_sub[s:s + _CHUNK])
        A = M[None, :, :] + np.matmul(np.swapaxes(Jc, 1, 2), Jc)
        out[s:s + _CHUNK] = lmin(A)
    return out


def add_logdet_exact(M, J_sub):
    """log det(M + J_cᵀJ_c) by direct m×m determinants, in chunks: shape (k,) (the slow reference)."""
    k = J_sub.shape[0]
    out = np.empty(k)
    for s in range(0, k, _CHUNK):
        Jc = _f64(J_sub[s:s + _CHUNK])
        sign, value = np.linalg.slogdet(M[None, :, :] + np.matmul(np.swapaxes(Jc, 1, 2), Jc))
        out[s:s + _CHUNK] = np.where(sign > 0, value, -np.inf)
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


def _update_terms_lapack(F, J_sub, sign=1.0, C=None):
    """:func:`update_terms` with one LAPACK ``slogdet`` and ``solve`` per candidate (the reference)."""
    k, q, m = J_sub.shape
    Y = (_f64(J_sub).reshape(k * q, m) @ F.Linv.T).reshape(k, q, m)
    G = np.matmul(Y, np.swapaxes(Y, 1, 2))
    if sign < 0:
        G = -G
    G += np.eye(q)[None]
    sgn, ld = np.linalg.slogdet(G)
    ok = sgn > 0
    logdet = np.where(ok, F.logdet + ld, -np.inf)
    yy = np.einsum("kqm,kqm->k", Y, Y)
    if C is None:
        return logdet, None, yy
    r = C.shape[1]
    T = (Y.reshape(k * q, m) @ C).reshape(k, q, r)
    if not np.all(ok):
        G[~ok] = np.eye(q)
    X = np.linalg.solve(G, T)
    dtrace = -sign * np.einsum("kqr,kqr->k", T, X)
    dtrace[~ok] = np.inf
    return logdet, dtrace, yy


def _update_terms(F, J_sub, sign=1.0, C=None):
    """:func:`update_terms` and ‖Y_c‖²_F (for rounding margins): (logdet, dtrace or None, yy), each (k,)."""
    if _REFERENCE:
        return _update_terms_lapack(F, J_sub, sign, C)
    k, q, m = J_sub.shape
    # L⁻ᵀ as a C-contiguous copy: the same products (bit for bit), a GEMM without the transposed operand
    # (a quarter less CPU with threaded OpenBLAS on a loaded machine)
    Y = (_f64(J_sub).reshape(k * q, m) @ np.ascontiguousarray(F.Linv.T)).reshape(k, q, m)
    A = gram_entries(Y)
    yy = np.trace(A).copy()  # Σ_i (Y Yᵀ)_ii = ‖Y_c‖²_F
    if sign < 0:
        A = -A
    A[np.arange(q), np.arange(q)] += 1.0
    L, d = ldl_entries(A)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.all(d > 0, axis=0) & np.all(np.isfinite(d), axis=0)
        logdet = np.where(ok, F.logdet + np.sum(np.log(np.where(ok, d, 1.0)), axis=0), -np.inf)
    if C is None:
        return logdet, None, yy
    # tr(Tᵀ G⁻¹ T) = Σ_i ‖z_i‖²/d_i with z = L⁻¹T (forward substitution, rows of T as (k, r) arrays)
    quad = np.zeros(k)
    z = []
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for i in range(q):
            zi = Y[:, i, :] @ C
            for t in range(i):
                zi -= L[i, t][:, None] * z[t]
            z.append(zi)
            quad += np.einsum("kr,kr->k", zi, zi) / np.where(ok, d[i], 1.0)
    dtrace = np.where(ok, -sign * quad, np.inf)
    return logdet, dtrace, yy


def update_terms(F, J_sub, sign=1.0, C=None):
    """Rank-q updates of M = L Lᵀ (a :class:`Factor`) by the blocks J_c (k, q, m), with q×q matrices only.

    With Y_c = J_c L⁻ᵀ and G_c = I_q + s·Y_c Y_cᵀ (s = ``sign``: +1 adds J_cᵀJ_c, −1 removes it):

    - log det(M + s·J_cᵀJ_c) = log det M + log det G_c (determinant lemma);
    - with C = L⁻¹R (m, r) for a weight W = R Rᵀ, Sherman–Morrison–Woodbury gives
      tr(W (M + s·J_cᵀJ_c)⁻¹) = tr(W M⁻¹) − s·tr(T_cᵀ G_c⁻¹ T_c), T_c = Y_c C: one q×q solve per candidate.

    The k matrices G_c are factored together (:func:`ldl_entries`); M + s·J_cᵀJ_c is positive definite
    exactly when every pivot of G_c is positive.

    Returns
    -------
    logdet : ndarray, shape (k,)    −inf where the updated matrix is not positive definite
    dtrace : ndarray, shape (k,) or None
        The change of tr(W M⁻¹) (+inf where not positive definite); None when ``C`` is None.
    """
    logdet, dtrace, _ = _update_terms(F, J_sub, sign, C)
    return logdet, dtrace


def whitened(M, J_sub):
    """Y_c = J_c L⁻ᵀ for M = L Lᵀ, shape (k, q, m); None when M is not positive definite."""
    F = pd_factor(M, ridge=False)
    if F is None:
        return None
    k, q, m = J_sub.shape
    return (_f64(J_sub).reshape(k * q, m) @ F.Linv.T).reshape(k, q, m)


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
    if _REFERENCE:
        G = np.matmul(Y, np.swapaxes(Y, 1, 2))
        G += np.eye(q)[None]
        sign, value = np.linalg.slogdet(G)
        return logdet_M + np.where(sign > 0, value, -np.inf)
    out = np.empty(Y.shape[0])
    for s in range(0, Y.shape[0], _CHUNK):
        A = gram_entries(Y[s:s + _CHUNK])
        A[np.arange(q), np.arange(q)] += 1.0
        out[s:s + _CHUNK] = logdet_M + logdet_pd_entries(A)
    return out


def remove_scores(M, J_set):
    """λmin and log det of M − J_iᵀJ_i for each member i of a set with blocks J_set (k, q, m)."""
    J_set = _f64(np.asarray(J_set))
    A = M[None, :, :] - np.matmul(np.swapaxes(J_set, 1, 2), J_set)
    A = 0.5 * (A + np.swapaxes(A, 1, 2))
    return lmin(A), slogdet_pd(A)


def rayleigh_ritz_upper(M, J_sub, p=3, eig=None):
    """Upper bounds on λmin(M + J_cᵀJ_c), shape (k,).

    With V_p the p lowest eigenvectors of M (eigenvalues Λ_p), the Rayleigh–Ritz value
    λmin(Λ_p + (J_c V_p)ᵀ(J_c V_p)) is the smallest eigenvalue of M + B_c restricted to span V_p, hence
    ≥ the true smallest eigenvalue (Courant–Fischer). p = 1 gives the Rayleigh bound λ1 + ‖J_c v1‖².
    ``eig`` is ``np.linalg.eigh(M)`` when already known.
    """
    w, V = np.linalg.eigh(M) if eig is None else eig
    p = max(1, min(p, M.shape[0]))
    k, q, m = J_sub.shape
    if p == 1:
        y = _f64(J_sub).reshape(k * q, m) @ np.ascontiguousarray(V[:, 0])
        y *= y
        return w[0] + y.reshape(k, q).sum(axis=1)
    Vp = np.ascontiguousarray(V[:, :p])
    K = (_f64(J_sub).reshape(k * q, m) @ Vp).reshape(k, q, p)
    P = np.matmul(np.swapaxes(K, 1, 2), K)
    P[:, np.arange(p), np.arange(p)] += w[:p]
    return lmin(P)


def beats(M, J_sub, beta, eig=None):
    """Exact test λmin(M + J_cᵀJ_c) > β for every block, with q×q matrices only: bool array (k,).

    In the eigenbasis of M (eigenvalues Λ, none equal to β), D = Λ − βI and K_c = J_c V. Haynsworth's
    inertia formula on [[D, K_cᵀ], [K_c, −I]] gives #neg(D + K_cᵀK_c) = #neg(D) − #neg(G_c) with
    G_c = I_q + K_c D⁻¹ K_cᵀ, so M + B_c − βI ≻ 0 exactly when G_c has #neg(D) negative eigenvalues.
    The k matrices G_c are factored together (:func:`negative_count_entries`) instead of one q×q
    eigenvalue problem per candidate.
    """
    w, V = np.linalg.eigh(M) if eig is None else eig
    dinv = 1.0 / (w - beta)
    n_neg = int(np.sum(w < beta))
    k, q, m = J_sub.shape
    if n_neg == 0:
        return np.ones(k, dtype=bool)
    K = (_f64(J_sub).reshape(k * q, m) @ V).reshape(k, q, m)
    if _REFERENCE:
        G = np.matmul(K * dinv[None, None, :], np.swapaxes(K, 1, 2))
        G += np.eye(q)[None]
        if n_neg == 1:  # exactly one negative eigenvalue of G <=> det G < 0 (G has at most one)
            sign, _ = np.linalg.slogdet(G)
            return sign < 0
        return np.sum(np.linalg.eigvalsh(G) < 0, axis=1) == n_neg
    A = gram_entries(K, dinv)
    A[np.arange(q), np.arange(q)] += 1.0
    return negative_count_entries(A) == n_neg


# ----------------------------------------------------------------------------------------------------------
# Memory budget

def _parse_bytes(text):
    text = str(text).strip().upper().removesuffix("B")
    factor = 1
    for suffix, f in (("K", 2 ** 10), ("M", 2 ** 20), ("G", 2 ** 30), ("T", 2 ** 40)):
        if text.endswith(suffix):
            text, factor = text[:-1], f
            break
    try:
        value = float(text) * factor
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value <= 0:
        raise OptcalError(f"{MEMORY_ENV} must be a positive number of bytes (e.g. 2G or 512M), got {text!r}")
    return int(value)


def memory_budget():
    """Bytes a candidate pool may use: ``$OPTCAL_POOL_MEMORY`` if set (``2G``, ``512M``, bytes), else
    ``optcal._checks.MEMORY_SHARE`` (half) of the memory available (``MemAvailable`` of /proc/meminfo,
    lowered by a cgroup limit; 8 GiB when that is unknown)."""
    env = os.environ.get(MEMORY_ENV)
    if env:
        return _parse_bytes(env)
    avail = _checks.available_memory()
    return int(MEMORY_SHARE * (avail if avail is not None else 16 * 2 ** 30))


def _group(n):
    return f"{int(n):,}".replace(",", " ")


def _size_text(nbytes):
    for unit, f in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= f:
            return f"{nbytes / f:.3g} {unit}"
    return f"{nbytes:.0f} bytes"


def plan_storage(N, q, m, d, storage="auto", budget=None, what="the candidate pool"):
    """The block storage of a pool of N candidates: ``"float64"``, ``"float32"`` or ``"recompute"``.

    ``auto``: float64 up to :data:`FLOAT64_MAX_BYTES`, float32 when its N·q·m·4 bytes fit the budget
    (with the configurations and per-candidate work arrays), else recompute. An explicit choice is
    checked against the budget the same way.

    Raises
    ------
    OptcalError
        One line with the pool's size, the memory it needs and the budget, and what to do instead, when
        even the configurations and the per-candidate work arrays do not fit (or the explicit choice
        does not).
    """
    if storage not in STORAGES:
        raise OptcalError(f"unknown pool storage {storage!r}; expected one of {', '.join(STORAGES)}")
    budget = memory_budget() if budget is None else budget
    base = N * (d * 8 + _WORK_BYTES)
    need = {"float64": base + N * q * m * 8, "float32": base + N * q * m * 4, "recompute": base}
    if storage == "auto":
        if N * q * m * 8 <= FLOAT64_MAX_BYTES and need["float64"] <= budget:
            return "float64"
        for choice in ("float32", "recompute"):
            if need[choice] <= budget:
                return choice
        storage = "recompute"
    if need[storage] > budget:
        how = {"float64": "with float64 Jacobian blocks", "float32": "with float32 Jacobian blocks",
               "recompute": "even with the Jacobian blocks recomputed on every pass"}[storage]
        fits = max(1, int(budget // (need[storage] / N)))
        if os.environ.get(MEMORY_ENV):
            room = f"more than the memory budget of {_size_text(budget)} (${MEMORY_ENV})"
        else:
            avail = _checks.available_memory()
            room = (f"more than {MEMORY_SHARE:.0%} of the {_size_text(avail)} of memory available"
                    if avail is not None else f"more than the memory budget of {_size_text(budget)}")
        raise OptcalError(
            f"{what} ({_group(N)} configurations x {q} rows x {m} parameters) would take "
            f"{_size_text(need[storage])} {how}, {room}; use a coarser grid_step or a sampled pool "
            f"(--pool sample:N with N up to about {_group(fits)}; ${MEMORY_ENV} sets the budget)")
    return storage


# ----------------------------------------------------------------------------------------------------------
# Block sources: uniform read access to the Jacobian blocks for the design kernels

class Blocks:
    """Read access to the Jacobian blocks (N, q, m) of a pool, whatever their storage (private protocol).

    Attributes
    ----------
    size, n_rows, m : int   N, q, m
    rounding : float        relative rounding of :meth:`stored` values (0: they are exact)
    norm2 : ndarray (N,)    ‖J_c‖²_F of the exact blocks (for rounding margins), or None when exact
    """

    size = n_rows = m = 0
    rounding = 0.0
    norm2 = None

    @property
    def shape(self):
        return (self.size, self.n_rows, self.m)

    def exact(self, idx):
        """Exact float64 blocks of the candidates ``idx``, shape (k, q, m)."""
        raise NotImplementedError

    def stored(self, idx):
        """Blocks of ``idx`` as stored (float32 or float64; exact when ``rounding`` is 0)."""
        raise NotImplementedError

    def chunks(self, step=None):
        """Iterate ``(start, stop, blocks)`` over the pool in order; blocks as stored (float32 or float64)."""
        step = step or _CHUNK
        for s in range(0, self.size, step):
            e = min(self.size, s + step)
            yield s, e, self.stored(slice(s, e))

    def margins(self, scale=1.0):
        """``scale``·2.1·u·‖J_c‖²_F (N,): a bound on |tr(E·(B_c − B̃_c))| for ‖E‖₂ ≤ ``scale`` (0 when exact)."""
        if not self.rounding:
            return 0.0
        return (2.1 * self.rounding * scale) * self.norm2

    def subset(self, idx):
        """The blocks of the candidates ``idx`` as a new source (exact float64 when they fit
        :data:`FLOAT64_MAX_BYTES`)."""
        idx = np.asarray(idx, dtype=int)
        if idx.size * self.n_rows * self.m * 8 <= FLOAT64_MAX_BYTES:
            out = np.empty((idx.size, self.n_rows, self.m))
            for s in range(0, idx.size, 8192):
                out[s:s + 8192] = self.exact(idx[s:s + 8192])
            return ArrayBlocks(out)
        return _SubBlocks(self, idx)


class ArrayBlocks(Blocks):
    """Blocks held in an array (N, q, m) (float64 or float32, taken as exact)."""

    def __init__(self, J):
        J = np.asarray(J)
        if J.ndim != 3:
            raise OptcalError(f"pool Jacobian blocks must have shape (N, q, m), got {J.shape}")
        if J.dtype not in (np.float64, np.float32):
            try:
                J = J.astype(np.float64)
            except (TypeError, ValueError):
                raise OptcalError("pool Jacobian blocks must be numeric") from None
        self.array = J
        self.size, self.n_rows, self.m = J.shape

    def exact(self, idx):
        return _f64(self.array[idx])

    def stored(self, idx):
        return self.array[idx]


def _recompute(model, Q, q, m):
    """Exact float64 blocks (k, q, m) of the configurations Q (k, d) or (d,), through the compiled model."""
    if Q.ndim == 1:
        Q = Q[None]
    if Q.shape[0] == 0:
        return np.empty((0, q, m))
    return model.jacobian_batch(Q)


class _CompactBlocks(Blocks):
    """float32 blocks with the configurations: exact blocks recomputed through the compiled model."""

    def __init__(self, array, Q, model, norm2):
        self.array, self.Q, self.model, self.norm2 = array, Q, model, norm2
        self.size, self.n_rows, self.m = array.shape
        self.rounding = _UNIT_F32

    def exact(self, idx):
        return _recompute(self.model, self.Q[idx], self.n_rows, self.m)

    def stored(self, idx):
        return self.array[idx]


class _RecomputedBlocks(Blocks):
    """No stored blocks: every access recomputes them through the compiled model (exact)."""

    def __init__(self, Q, model, q, m):
        self.Q, self.model = Q, model
        self.size, self.n_rows, self.m = Q.shape[0], q, m

    def exact(self, idx):
        return _recompute(self.model, self.Q[idx], self.n_rows, self.m)

    stored = exact

    def chunks(self, step=None):
        return super().chunks(max(step or 0, 8192))


class _SubBlocks(Blocks):
    """A subset of another source, without copying exact blocks."""

    def __init__(self, parent, idx):
        self.parent, self.idx = parent, idx
        self.size, self.n_rows, self.m = idx.size, parent.n_rows, parent.m
        self.rounding = parent.rounding
        self.norm2 = None if parent.norm2 is None else parent.norm2[idx]

    def exact(self, idx):
        return self.parent.exact(self.idx[idx])

    def stored(self, idx):
        return self.parent.stored(self.idx[idx])


class _WeightedBlocks(Blocks):
    """Another source with every block's rows scaled: by ``w`` (q,), the same for every block, or by
    ``w`` (N, q), each candidate's own (a distance-dependent σ): the σ-weighted blocks of a criterion.

    The stored blocks are scaled in float64 (a float32 chunk is converted first), so the weighted stored
    blocks have exactly the parent's relative rounding u; ``norm2`` (for the rounding margins, where an
    upper bound is what is needed) bounds ‖w·J_c‖²_F by ‖w·J̃_c‖²_F/(1 − u)² from one pass over the
    stored blocks J̃_c.
    """

    def __init__(self, parent, w):
        self.parent = parent
        self.size, self.n_rows, self.m = parent.shape
        w = np.asarray(w, dtype=float)
        self.per_candidate = w.ndim == 2
        self.w = w[:, :, None] if self.per_candidate else w.reshape(-1, 1)
        self.rounding = parent.rounding
        self.norm2 = None
        if parent.norm2 is not None:
            w2 = np.square(w)
            norm2 = np.empty(self.size)
            for s, e, Jc in parent.chunks():
                ww = w2[s:e] if self.per_candidate else w2[None]
                norm2[s:e] = np.einsum("kqm,kq->k", np.square(Jc, dtype=float), np.broadcast_to(ww, Jc.shape[:2]))
            self.norm2 = norm2 / (1.0 - 2.0 * self.rounding) ** 2 * (1 + 1e-12)

    def _w(self, idx):
        return self.w[idx] if self.per_candidate else self.w

    def exact(self, idx):
        return self.parent.exact(idx) * self._w(idx)

    def stored(self, idx):
        return _f64(self.parent.stored(idx)) * self._w(idx)

    def chunks(self, step=None):
        for s, e, Jc in self.parent.chunks(step):
            yield s, e, _f64(Jc) * self._w(slice(s, e))


def weighted_blocks(J, w):
    """The blocks of ``J`` (array, Pool or source) with their rows scaled by ``w``: (q,) the same for every
    block, or (N, q) per block (a distance-dependent σ, :meth:`optcal.doe.RowWeights.at` of the pool's
    configurations). An exact float64 array source when the blocks are one, else a source that scales
    them as they are read."""
    src = as_blocks(J)
    w = np.asarray(w, dtype=float)
    if w.shape not in ((src.n_rows,), (src.size, src.n_rows)):
        raise OptcalError(f"row weights must have shape ({src.n_rows},) or ({src.size}, {src.n_rows}), got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise OptcalError("row weights must be positive finite numbers (1/sigma)")
    if isinstance(src, ArrayBlocks) and src.array.dtype == np.float64:
        return ArrayBlocks(src.array * (w[:, :, None] if w.ndim == 2 else w[:, None]))
    return _WeightedBlocks(src, w)


def as_blocks(J):
    """A :class:`Blocks` source from a :class:`Pool`, a source, or an array of blocks (N, q, m)."""
    if isinstance(J, Blocks):
        return J
    if isinstance(J, Pool):
        return J.source
    return ArrayBlocks(J)


# ----------------------------------------------------------------------------------------------------------
# The pool

class Pool:
    """Candidate configurations and their Jacobian blocks.

    Use :func:`optcal.candidate_pool` for the grid, a seeded random or Sobol sample, or a user CSV.

    Parameters
    ----------
    problem : optcal.Problem
    Q : array-like, shape (N, d), optional
        Candidate configurations [rad] (default: ``problem.candidates()``, the grid).
    J : array-like, shape (N, q, m), optional
        Their Jacobian blocks (default: computed with ``problem.model.jacobian_batch``); stored as given.
    storage : {"auto", "float64", "float32", "recompute"}
        How computed blocks are kept (see the module docstring; ``auto`` decides by size and the memory
        budget :func:`memory_budget`).
    label : str, optional
        What the pool is, for :meth:`describe` (default: the grid, or "user pool" for a given Q).
    kind : {"grid", "sample", "sobol", "user"}, optional
        Where the configurations come from (default: "grid" without Q, else "user"); :meth:`scope`.
    constrained : bool
        Keep only the candidates that meet the problem's cell and are free of self-collision
        (:func:`optcal.cell.filter_pool`; ``filtering`` records what each constraint removed). Default True.

    Attributes
    ----------
    Q : ndarray (N, d)      configurations [rad] (those the cell kept)
    size, n_rows, m : int   N, q, m
    storage : str           "float64", "float32", "recompute" (or "given" for J passed in)
    source : Blocks         read access for the design kernels (exact float64 blocks: :meth:`blocks`)
    filtering : dict        what the cell and the self-collision check removed (None: not filtered)

    Raises
    ------
    OptcalError
        When the pool does not fit the memory budget (the message gives its size and what to do), or the
        cell leaves no candidate.
    """

    def __init__(self, problem, Q=None, J=None, *, storage="auto", label=None, kind=None, constrained=True):
        self.problem = problem
        self.kind = kind or ("grid" if Q is None else "user")
        q, m, d = problem.n_rows, problem.n_params, problem.n_joints
        self._grid = Q is None
        if Q is None:
            N = problem.pool_size
            grid = ", ".join(dict.fromkeys(_steps(problem)))
            what = f"the candidate pool of {problem.name!r} (grid step {grid})"
            if J is None:  # refuse before the grid is built when even its configurations do not fit
                plan_storage(N, q, m, d, "recompute" if storage == "auto" else storage, what=what)
            Q = problem.candidates()
        else:
            Q = np.asarray(Q, dtype=float)
            if Q.ndim != 2 or Q.shape[1] != d:
                raise OptcalError(f"pool configurations must have shape (N, {d}), got {Q.shape}")
            what = f"the candidate pool of {problem.name!r}"
        if J is not None:
            J = np.asarray(J, dtype=float)
            if J.shape[0] != Q.shape[0]:
                raise OptcalError(f"{J.shape[0]} Jacobian blocks for {Q.shape[0]} configurations")
        self.filtering = None
        if constrained:
            from ..cell import filter_pool

            keep, self.filtering = filter_pool(problem, Q)
            if not keep.all():
                Q = Q[keep]
                J = None if J is None else J[keep]
        self.Q = np.ascontiguousarray(Q, dtype=float)
        self._label = label
        N = self.Q.shape[0]
        if N == 0:
            raise OptcalError("the candidate pool is empty")
        chosen = plan_storage(N, q, m, d, storage, what=what) if J is None else "given"
        self.storage = chosen
        if J is not None:
            self.source = ArrayBlocks(np.ascontiguousarray(J, dtype=float))
        elif chosen == "recompute":
            self.source = _RecomputedBlocks(self.Q, problem.model, q, m)
        else:
            dtype = np.float64 if chosen == "float64" else np.float32
            store = np.empty((N, q, m), dtype=dtype)
            norm2 = None if dtype == np.float64 else np.empty(N)
            step = 65536
            for s in range(0, N, step):
                Jc = problem.model.jacobian_batch(self.Q[s:s + step])
                store[s:s + step] = Jc
                if norm2 is not None:
                    norm2[s:s + step] = np.einsum("kqm,kqm->k", Jc, Jc)
            self.source = ArrayBlocks(store) if norm2 is None else _CompactBlocks(store, self.Q, problem.model,
                                                                                  norm2)
        self.size, self.n_rows, self.m = self.source.shape

    @property
    def J(self):
        """The stored blocks (N, q, m): float64, or float32 for a compact pool (exact ones: :meth:`blocks`)."""
        if isinstance(self.source, _RecomputedBlocks):
            raise OptcalError(f"this pool ({self.size:,} configurations) keeps no Jacobian blocks in memory "
                              "(storage 'recompute'); use Pool.blocks(idx)")
        return self.source.array

    def blocks(self, idx):
        """Exact float64 Jacobian blocks of the candidates ``idx``, shape (k, q, m)."""
        return self.source.exact(idx)

    def M(self, idx):
        """Information matrix of the candidates ``idx`` (computed afresh, in sorted order)."""
        return information(self.blocks(np.sort(np.asarray(idx, dtype=int))))

    def describe(self):
        """What the pool is, in words (its source, size, what the cell removed and, for compact storage, how
        the blocks are kept)."""
        if self._label is not None:
            text = self._label
        elif self._is_grid():
            text = f"grid pool of {self.size} candidate configurations (grid step {', '.join(dict.fromkeys(_steps(self.problem)))})"
        else:
            text = f"user pool of {self.size} candidate configurations"
        f = self.filtering
        if f is not None and f["kept"] < f["candidates"]:
            by = " and ".join(w for w, on in (("the cell", any(k != "self-collision" and v for k, v in f["removed"].items())),
                                              ("the self-collision check", f["removed"].get("self-collision"))) if on)
            text += f"; {f['kept']} of {f['candidates']} left by {by}"
        if self.storage == "float32":
            text += "; Jacobian blocks stored in float32"
        return text

    def _is_grid(self):
        return self._grid

    def scope(self):
        """What a bound over this pool covers, in words (for the certificate)."""
        if self.kind in ("sample", "sobol"):
            return ("the pool is a sample of the joint space: the bounds cover designs drawn from this sample "
                    "only, not every configuration within the joint limits")
        if self.kind == "user":
            return "the pool is a user list of configurations: the bounds cover designs from that list only"
        return "the bounds cover designs from the grid only"


def _steps(problem):
    return [f"{s * 1000:g} mm" if j.kind == "prismatic" else f"{math.degrees(s):g}°"
            for j, s in zip(problem.robot.joints, problem.steps)]
