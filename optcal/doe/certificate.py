"""Optimality certificates: upper bounds on O3 and O1 over every n-point design from a candidate pool.

E bound (O3). For any symmetric E ⪰ 0 with tr E = 1 and any design S of n distinct candidates,
λmin(M_S) ≤ tr(E M_S) = Σ_{c∈S} tr(E B_c) ≤ (sum of the n largest scores s_c = tr(E B_c) over the
pool) ≤ n · max_c s_c. So O3 ≤ √(top-n-sum of s(E)) for every such E. E is restricted to the span of
the p lowest eigenvectors V_p of a reference design's M, E = V_p W V_pᵀ with W ⪰ 0, tr W = 1, and the
(convex) top-n-sum is minimised over W by projected subgradient descent; whatever W the search ends
with, the bound is valid, because it is evaluated exactly for that W. A rank-one E = v vᵀ with v anywhere
in R^m is also searched (subgradient steps on the unit sphere from the lowest eigenvector); on
paper_4dof this is the one that certifies O3 = 1.08267 for n = 10 as optimal.

D bound (O1). log det is concave, so for the best design M* and any M ≻ 0 and c > 0,
log det M* ≤ log det(cM) + tr((cM)⁻¹M*) − m. With U = top-n-sum of tr(M⁻¹B_c) ≥ tr(M⁻¹M*) and the
best c = U/m: log det M* ≤ log det M + m·log(U/m). O1 ≤ exp(that / 2m) / √n.

Both bounds refer to designs made of n distinct configurations *of the pool*; an off-grid (shrunk or
polished) design is not covered and may exceed them.
"""

from __future__ import annotations

import math

import numpy as np

from ._pool import _CHUNK, o1_from_logdet, slogdet_pd

__all__ = ["o3_upper_bound", "o1_upper_bound", "certify"]


def _top_sum(s, n):
    n = min(n, s.size)
    return float(np.partition(s, s.size - n)[s.size - n:].sum())


def _projected(J, V):
    """P_c = (J_c V)ᵀ(J_c V) flattened, shape (N, p²)."""
    N, q, m = J.shape
    p = V.shape[1]
    out = np.empty((N, p * p))
    for s in range(0, N, 4 * _CHUNK):
        K = (J[s:s + 4 * _CHUNK].reshape(-1, m) @ V).reshape(-1, q, p)
        out[s:s + 4 * _CHUNK] = np.matmul(np.swapaxes(K, 1, 2), K).reshape(-1, p * p)
    return out


def _project_spectrahedron(W):
    """Euclidean projection onto {W ⪰ 0, tr W = 1}: eigenvalues projected onto the simplex."""
    w, U = np.linalg.eigh(0.5 * (W + W.T))
    u = np.sort(w)[::-1]
    css = np.cumsum(u) - 1.0
    r = np.nonzero(u - css / np.arange(1, u.size + 1) > 0)[0][-1]
    w = np.maximum(w - css[r] / (r + 1.0), 0.0)
    return (U * w) @ U.T


def _subgradient(P, n, W, p, iters=150, step=0.2, inner=10):
    """Best top-n-sum value found by projected subgradient descent (each value exact for its W).

    The steps are taken on a working set (the 100·n highest-scoring candidates at the last full
    evaluation, refreshed every ``inner`` steps); every value that can become the bound is a full-pool
    evaluation, so the working set only steers the search.
    """
    best = _top_sum(P @ W.ravel(), n)
    it = 0
    while it < iters:
        s = P @ W.ravel()
        k = min(s.size, 100 * n)
        work = P[np.argpartition(s, s.size - k)[s.size - k:]]
        W_best, v_best = W, math.inf
        for _ in range(inner):
            sw = work @ W.ravel()
            top = np.argpartition(sw, sw.size - n)[sw.size - n:]
            v = float(sw[top].sum())
            if v < v_best:
                W_best, v_best = W, v
            G = work[top].sum(axis=0).reshape(p, p)
            G = 0.5 * (G + G.T)
            G -= np.trace(G) / p * np.eye(p)  # tangent to tr W = 1
            norm = np.linalg.norm(G)
            it += 1
            if norm == 0:
                it = iters
                break
            W = _project_spectrahedron(W - step / np.sqrt(it) * G / norm)
        best = min(best, _top_sum(P @ W_best.ravel(), n), _top_sum(P @ W.ravel(), n))
    return best


def _rank_one_scores(J, v):
    """s_c = ‖J_c v‖² for every candidate (E = v vᵀ, ‖v‖ = 1), shape (N,)."""
    N, q, m = J.shape
    out = np.empty(N)
    for s in range(0, N, 4 * _CHUNK):
        y = (J[s:s + 4 * _CHUNK].reshape(-1, m) @ v).reshape(-1, q)
        out[s:s + 4 * _CHUNK] = np.einsum("kr,kr->k", y, y)
    return out


def _sphere_bound(J, n, v, iters=300, step=0.1, inner=10):
    """Best top-n-sum of ‖J_c v‖² over unit vectors v found by subgradient steps on the sphere.

    Rank-one E = v vᵀ in the full parameter space (not restricted to a subspace): a phase of ``iters``
    steps of length ``step``/√k, then a phase of ``iters // 2`` steps of a fifth of that length from the
    best v found. Steps use a working set refreshed every ``inner`` steps; every candidate bound is a
    full-pool evaluation.
    """
    N = J.shape[0]
    v = v / np.linalg.norm(v)
    best, best_v = math.inf, v
    for phase_iters, phase_step in ((iters, step), (iters // 2, step / 5.0)):
        v = best_v
        it = 0
        while it < phase_iters:
            s = _rank_one_scores(J, v)
            value = _top_sum(s, n)
            if value < best:
                best, best_v = value, v
            k = min(N, 100 * n)
            work = J[np.argpartition(s, N - k)[N - k:]]
            for _ in range(inner):
                y = np.einsum("krm,m->kr", work, v)
                sw = np.einsum("kr,kr->k", y, y)
                top = np.argpartition(sw, sw.size - n)[sw.size - n:]
                g = 2.0 * np.einsum("krm,kr->m", work[top], y[top])
                g -= (g @ v) * v
                ng = np.linalg.norm(g)
                it += 1
                if ng == 0:
                    it = phase_iters
                    break
                v = v - phase_step / np.sqrt(it) * g / ng
                v /= np.linalg.norm(v)
        value = _top_sum(_rank_one_scores(J, v), n)
        if value < best:
            best, best_v = value, v
    return best


def o3_upper_bound(J, n, M_ref, *, p=4, subgradient_iters=200):
    """Upper bound on O3 of any n-point design from the pool ``J`` (N, q, m).

    Returns a dict: ``O3_upper`` (top-n E bound, minimised over E), ``O3_upper_nmax`` (the n·max bound,
    minimised separately), ``lambda_upper`` (= O3_upper²), ``p``.
    """
    m = J.shape[2]
    p = max(1, min(p, m))
    w, V = np.linalg.eigh(M_ref)
    P = _projected(J, V[:, :p])
    # The top-n-sum is convex in W over {W ⪰ 0, tr W = 1}: projected subgradient descent from
    # W = v1 v1ᵀ and from W = I/p (each value is exact for its W, so the minimum found is a valid bound).
    W1 = np.zeros((p, p))
    W1[0, 0] = 1.0
    out = {"top": math.inf, "nmax": math.inf}
    for W0 in (W1, np.eye(p) / p):
        out["top"] = min(out["top"], _subgradient(P, n, W0, p, iters=subgradient_iters))
        out["nmax"] = min(out["nmax"], n * _subgradient(P, 1, W0, p, iters=subgradient_iters // 2))
    # Rank-one E = v vᵀ anywhere in R^m, from the lowest eigenvector of M_ref.
    inner = 1 if J.shape[0] <= 50000 else 4  # full-pool steps where affordable
    out["top"] = min(out["top"], _sphere_bound(J, n, V[:, 0], iters=subgradient_iters, step=0.05, inner=inner))
    out["top"] = min(out["top"], out["nmax"])
    return {"O3_upper": math.sqrt(max(out["top"], 0.0)), "O3_upper_nmax": math.sqrt(max(out["nmax"], 0.0)),
            "lambda_upper": out["top"], "p": p}


def o1_upper_bound(J, n, M_refs):
    """Upper bound on O1 of any n-point design from the pool (D bound), minimised over ``M_refs``."""
    N, q, m = J.shape
    best = math.inf
    for M in M_refs:
        ld = float(slogdet_pd(M))
        if not np.isfinite(ld):
            continue
        Linv_T = np.linalg.inv(np.linalg.cholesky(M)).T
        scores = np.empty(N)
        for s in range(0, N, 4 * _CHUNK):
            Y = J[s:s + 4 * _CHUNK].reshape(-1, m) @ Linv_T
            scores[s:s + 4 * _CHUNK] = np.einsum("ij,ij->i", Y, Y).reshape(-1, q).sum(axis=1)
        U = _top_sum(scores, n)
        best = min(best, ld + m * math.log(U / m))
    return o1_from_logdet(best, n, m) if np.isfinite(best) else math.inf


def certify(J, n, M_design, o3, o1=None, *, M_refs=(), E_refs=(), pool_label="candidate pool", off_grid=False,
                p=4):
    """O3 and O1 upper bounds with the design's gaps (percent of the bound).

    Parameters
    ----------
    J : ndarray (N, q, m)       pool Jacobian blocks
    n : int
    M_design : ndarray (m, m)   the design's information matrix (chooses E; any M gives a valid bound)
    o3, o1 : float              the design's indices
    M_refs : sequence           further matrices for the D bound (e.g. a high-O1 design)
    E_refs : sequence           further matrices whose low eigenvectors span E (e.g. a high-O3 design);
                                the smallest bound is kept (each is valid)
    """
    bounds = [o3_upper_bound(J, n, M, p=p) for M in (M_design, *E_refs)]
    e = {"O3_upper": min(b["O3_upper"] for b in bounds), "O3_upper_nmax": min(b["O3_upper_nmax"] for b in bounds),
         "p": p}
    o1_up = o1_upper_bound(J, n, [M_design, *M_refs])
    gap = 100.0 * (e["O3_upper"] - o3) / e["O3_upper"] if e["O3_upper"] > 0 else 0.0
    cert = {
        "O3_upper": e["O3_upper"],
        "O3_upper_nmax": e["O3_upper_nmax"],
        "O3_gap_percent": gap,
        "O1_upper": o1_up,
        "E_subspace_dim": e["p"],
        "pool": pool_label,
    }
    if o1 is not None:
        cert["O1_gap_percent"] = 100.0 * (o1_up - o1) / o1_up
    cert["note"] = ("bounds hold for every n-point design of distinct configurations from the pool; "
                    + ("this design is off-grid (shrunk/polished), so it is not covered and may exceed them"
                       if off_grid else "this design is from the pool"))
    return cert
