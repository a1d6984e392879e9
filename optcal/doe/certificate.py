"""Optimality certificates: bounds on every n-point design of distinct configurations from a candidate pool.

Notation: pool blocks J_c (q×m), B_c = J_cᵀJ_c, a design S of n distinct candidates, M_S = Σ_{c∈S} B_c,
"top-n-sum" of per-candidate scores = the sum of the n largest. Every bound is evaluated exactly over the
whole pool at whatever point an iterative search has reached, so it is valid however far the search got.

Relaxed designs. Weights 0 ≤ w_c ≤ 1 with Σ w_c = n contain every n-point design (the vertices of this
capped simplex); M(w) = Σ w_c B_c. :func:`relaxed_design` maximises a concave criterion of M(w) by
Frank–Wolfe with away steps (the linear oracle puts weight 1 on the n candidates with the largest
gradient) and turns each iterate into a certified bound; the gap between the relaxed value reached and
the bound brackets the relaxed optimum.

E bound (O3, no constraint). For any symmetric E ⪰ 0 with tr E = 1, λmin(M_S) ≤ tr(E M_S) =
Σ_{c∈S} tr(E B_c) ≤ top-n-sum of s_c = tr(E B_c) (≤ n·max_c s_c). The relaxed design maximises a
smoothed λmin, softmin_β(λ) = −(1/β)·log Σ exp(−β λ_i), whose gradient is tr(E_β B_c) with
E_β = Σ π_i u_i u_iᵀ, π = softmax(−βλ(M(w))): every iterate gives a valid E; at the relaxed optimum the
bound meets the relaxed value (min over E and max over w are equal: a bilinear saddle point).

O3 under O1 ≥ O1ˢ (Lagrangian dual). A feasible S has log det M_S ≥ c := 2m·log(O1ˢ√n). For any M0 ≻ 0,
AM–GM on the eigenvalues of M0⁻¹M_S gives tr(M0⁻¹M_S) ≥ m·det(M0⁻¹M_S)^(1/m) ≥ κ :=
m·exp((c − log det M0)/m), i.e. Σ_{c∈S} d_c ≥ κ with d_c = tr(M0⁻¹B_c). Hence for every ρ ≥ 0

    λmin(M_S) ≤ Σ_{c∈S} [s_c(E) + ρ d_c] − ρκ ≤ top-n-sum(s(E) + ρ d) − ρκ,

the Lagrangian bound λmin ≤ tr(E M_S) + μ(log det tM0 + tr((tM0)⁻¹M_S) − m − c) with the scale t of M0
minimised in closed form. ρ is minimised exactly (the bound is convex piecewise linear in ρ); E and M0
come from a relaxed design maximising softmin_β + μ·log det (μ by dual ascent on the constraint). ρ = 0
is the unconstrained bound, and the certificate keeps the smaller of the two. When κ exceeds the
top-n-sum of d, no n-point design of the pool meets O1ˢ.

D bound (O1). log det is concave: for every M ≻ 0 and every design S, log det M_S ≤ log det M +
m·log(U/m), U = top-n-sum of d_c = tr(M⁻¹B_c) (the tangent at the best scale of M). M is the relaxed
D-optimal design, where U = m (so the gap m·log(U/m) also measures how far the relaxed design is from the
relaxed optimum).

A and V bounds. tr(W X⁻¹) is convex in X ≻ 0; its tangent inequality at the best scale of M0 gives, for
every design, tr(W M_S⁻¹) ≥ 2·tr(W M0⁻¹)/t − Σ_{c∈S} a_c/t² ≥ tr(W M0⁻¹)²/U with a_c = tr(M0⁻¹WM0⁻¹B_c)
and U = top-n-sum of a_c (W = I for A). M0 is the relaxed A-/V-optimal design (U = tr(W M0⁻¹) there).

All bounds refer to designs made of n distinct configurations *of the pool*; an off-grid (shrunk or
polished) design is not covered and may exceed them. The certificate says which problem each bound covers
(``covers``). :func:`o3_upper_bound` is the earlier E search (subgradient steps on E in a low-eigenvector
subspace and on rank-one E = v vᵀ), kept as a second, independent implementation.
"""

from __future__ import annotations

import math
import time
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..errors import OptcalError
from . import _pool
from ._pool import as_blocks, logdet_threshold, o1_from_logdet, pd_factor
from .criteria import criterion_name, make_criterion

__all__ = ["o3_upper_bound", "o1_upper_bound", "relaxed_design", "RelaxedDesign", "trace_lower_bound", "certify",
           "Certificate", "CERTIFICATE_MODES"]

CERTIFICATE_MODES = ("full", "quick", "none")

_PACKED_MAX = 8_000_000  # entries of the packed B_c kept in memory (the 4-DOF pool: 20 736 × 136)
_STEP = 16384  # candidates per chunk of the array-based bounds


def _top_sum(s, n):
    n = min(n, s.size)
    return float(np.partition(s, s.size - n)[s.size - n:].sum())


def _top(s, n):
    n = min(n, s.size)
    return np.argpartition(s, s.size - n)[s.size - n:]


class _Scores:
    """tr(E B_c) for every pool candidate and symmetric E, through the packed upper triangles of B_c.

    When the packed matrix would be too large it is formed in chunks on the fly instead, streaming the
    pool's blocks (:meth:`optcal.doe._pool.Blocks.chunks`; float32 blocks are converted chunk by chunk).
    For a pool whose stored blocks are rounded (float32), every full-pool score gets the rounding margin
    2.1·u·‖E‖₂·‖J_c‖²_F ≥ |tr(E(B_c − B̃_c))| added, so every bound computed from them stays a bound.
    """

    def __init__(self, J):
        self.src = as_blocks(J)
        self.J = self.src
        self.N, self.q, self.m = self.src.shape
        self.iu = np.triu_indices(self.m)
        self.scale = np.where(self.iu[0] == self.iu[1], 1.0, 2.0)
        self.T = self.iu[0].size
        self.Bp = self._pack(slice(None)) if self.N * self.T <= _PACKED_MAX else None

    @staticmethod
    def _step():
        return 4 * _pool._CHUNK

    def _pack(self, idx):
        J = self.src.stored(idx).astype(float, copy=False)
        return np.concatenate([np.einsum("kr,krj->kj", J[:, :, i], J[:, :, i:]) for i in range(self.m)], axis=1)

    def packed_rows(self, idx):
        """Packed B_c of the candidates ``idx``, shape (k, T)."""
        return self.Bp[idx] if self.Bp is not None else self._pack(idx)

    def vec(self, E):
        return E[self.iu] * self.scale

    def unvec(self, v):
        E = np.zeros((self.m, self.m))
        E[self.iu] = v
        return E + np.triu(E, 1).T

    def _margin(self, norm):
        return self.src.margins(norm) if self.src.rounding else 0.0

    def sym(self, E):
        """tr(E B_c) for every candidate and a symmetric E (m, m), shape (N,) (plus the rounding margin)."""
        E = 0.5 * (E + E.T)
        if self.Bp is not None:
            out = self.Bp @ self.vec(E)
            if self.src.rounding:
                out = out + self._margin(float(np.max(np.abs(np.linalg.eigvalsh(E)))))
            return out
        # tr(E B_c) = ‖J_c R₊‖² − ‖J_c R₋‖² from the eigen-decomposition of E (small eigenvalues dropped)
        lam, U = np.linalg.eigh(E)
        big = np.abs(lam) > 1e-14 * max(float(np.abs(lam).max()), 1e-300)
        Rp = U[:, big & (lam > 0)] * np.sqrt(lam[big & (lam > 0)])
        Rn = U[:, big & (lam < 0)] * np.sqrt(-lam[big & (lam < 0)])
        out = np.empty(self.N)
        for s, e, Jc in self.src.chunks(self._step()):
            X = Jc.astype(float, copy=False).reshape(-1, self.m)
            v = np.zeros(X.shape[0])
            if Rp.shape[1]:
                Y = X @ Rp
                v += np.einsum("ij,ij->i", Y, Y)
            if Rn.shape[1]:
                Y = X @ Rn
                v -= np.einsum("ij,ij->i", Y, Y)
            out[s:e] = v.reshape(-1, self.q).sum(axis=1)
        if self.src.rounding:
            out += self._margin(float(np.max(np.abs(lam))))
        return out

    def rank_one(self, v):
        """‖J_c v‖² for every candidate, shape (N,) (plus the rounding margin)."""
        out = np.empty(self.N)
        for s, e, Jc in self.src.chunks(self._step()):
            y = (Jc.astype(float, copy=False).reshape(-1, self.m) @ v).reshape(-1, self.q)
            out[s:e] = np.einsum("kr,kr->k", y, y)
        if self.src.rounding:
            out += self._margin(float(v @ v))
        return out

    def info(self, idx, w):
        """Σ w_c B_c over the candidates ``idx``, shape (m, m)."""
        if self.Bp is not None:
            return self.unvec(self.packed_rows(idx).T @ w)
        idx = np.arange(self.N)[idx]
        M = np.zeros((self.m, self.m))
        step = self._step()
        for s in range(0, idx.size, step):
            J = self.src.stored(idx[s:s + step]).astype(float, copy=False)
            X = (J * np.sqrt(w[s:s + step])[:, None, None]).reshape(-1, self.m)
            M += X.T @ X
        return 0.5 * (M + M.T)


def _scores_for(J, scores):
    if scores is not None:
        return scores
    if isinstance(J, _Scores):
        return J
    return _Scores(J)


def _exact_array(J):
    """An exact float64 array of blocks (N, q, m) for the functions that index the pool directly."""
    src = as_blocks(J)
    if src.rounding or not hasattr(src, "array"):
        raise OptcalError("this bound needs the pool's exact blocks in memory (a float64 pool); use certify()")
    return src.array.astype(float, copy=False)


# ----------------------------------------------------------------------------------------------------------
# E bounds (O3), optionally with the O1 constraint through (d, κ)

def _projected(J, V):
    """P_c = (J_c V)ᵀ(J_c V) flattened, shape (N, p²)."""
    N, q, m = J.shape
    p = V.shape[1]
    out = np.empty((N, p * p))
    for s in range(0, N, _STEP):
        K = (J[s:s + _STEP].reshape(-1, m) @ V).reshape(-1, q, p)
        out[s:s + _STEP] = np.matmul(np.swapaxes(K, 1, 2), K).reshape(-1, p * p)
    return out


def _project_spectrahedron(W):
    """Euclidean projection onto {W ⪰ 0, tr W = 1}: eigenvalues projected onto the simplex."""
    w, U = np.linalg.eigh(0.5 * (W + W.T))
    u = np.sort(w)[::-1]
    css = np.cumsum(u) - 1.0
    r = np.nonzero(u - css / np.arange(1, u.size + 1) > 0)[0][-1]
    w = np.maximum(w - css[r] / (r + 1.0), 0.0)
    return (U * w) @ U.T


class _Constraint:
    """The O1 constraint as Σ_{c∈S} d_c ≥ κ, d_c = tr(M0⁻¹B_c), κ = m·exp((c − log det M0)/m)."""

    def __init__(self, scores, M0, logdet_min):
        F = pd_factor(M0, ridge=False)
        if F is None:
            raise OptcalError("the reference matrix of the O1 constraint is not positive definite")
        Minv = F.Linv.T @ F.Linv
        m = M0.shape[0]
        self.d = scores.sym(Minv)
        self.kappa = m * math.exp((logdet_min - F.logdet) / m)

    def rho_min(self, s, n):
        """min over ρ ≥ 0 of h(ρ) = top-n-sum(s + ρd) − ρκ: (value, ρ); (−inf, inf) when no n candidates reach κ.

        h is convex and piecewise linear; its slope at ρ is Σ_{top-n(ρ)} d − κ. After a bracket [0, b]
        is found on the whole pool, the bisection runs on the candidates that can be among the top n
        somewhere in the bracket: s_c + ρd_c ≥ min(ℓ_c(0), ℓ_c(b)) on [0, b], so the n-th largest value
        is at least the n-th largest of these minima, and a candidate with max(ℓ_c(0), ℓ_c(b)) below it
        is never in the top n.
        """
        d, kappa = self.d, self.kappa

        def slope(r, s_, d_):
            t = _top(s_ + r * d_, n)
            return float(d_[t].sum()) - kappa

        def h(r):
            return _top_sum(s + r * d, n) - r * kappa

        if slope(0.0, s, d) >= 0:
            return h(0.0), 0.0
        if _top_sum(d, n) < kappa:
            return -math.inf, math.inf
        hi = max(float(np.max(s)), 1e-300) / max(float(np.max(d)), 1e-300)
        while slope(hi, s, d) < 0:
            hi *= 2.0
        lo_v, hi_v = s, s + hi * d
        low = np.minimum(lo_v, hi_v)
        tau = np.partition(low, low.size - n)[low.size - n]
        keep = np.maximum(lo_v, hi_v) >= tau
        s_k, d_k = s[keep], d[keep]
        lo = 0.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if slope(mid, s_k, d_k) < 0:
                lo = mid
            else:
                hi = mid
        v_lo, v_hi = h(lo), h(hi)
        return (v_lo, lo) if v_lo <= v_hi else (v_hi, hi)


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
    for s in range(0, N, _STEP):
        y = (J[s:s + _STEP].reshape(-1, m) @ v).reshape(-1, q)
        out[s:s + _STEP] = np.einsum("kr,kr->k", y, y)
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
    J = _exact_array(J)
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


# ----------------------------------------------------------------------------------------------------------
# Relaxed designs on the capped simplex {0 ≤ w ≤ 1, Σ w = n}: one Frank–Wolfe engine, four objectives

@dataclass
class RelaxedDesign:
    """A relaxed (weighted) design over the pool and the certified bound it gives.

    Attributes
    ----------
    criterion : str            "D", "A", "V", "O3" (or "O3 | O1 >= x" with the O1 constraint)
    indices : ndarray of int   support of the last iterate (pool indices)
    weights : ndarray          their weights, 0 < w ≤ 1, summing to n
    M : ndarray (m, m)         M(w) = Σ w_c B_c of the last iterate
    value : float              the best relaxed value reached (a lower bound on the relaxed optimum; for
                               O3 under the constraint only iterates meeting it count, −inf if none):
                               D: log det; A, V: tr(W M⁻¹) (W = I for A; here smaller is better);
                               O3: λmin
    bound : float              certified bound over every n-point design of the pool (and the relaxed
                               optimum): D: upper bound on log det; A, V: lower bound on tr(W M_S⁻¹);
                               O3: upper bound on λmin
    gap : float                relative gap of the index between value and bound: D: O1, O3: O3 = √λ,
                               A, V: the trace
    iterations : int           Frank–Wolfe iterations
    converged : bool           gap ≤ tolerance
    seconds : float
    multiplier : float         O3 under the constraint: the last ρ of the Lagrangian bound
    E : ndarray (m, m) or None O3: the trace-one E ⪰ 0 of the best bound
    nmax_bound : float         O3 without constraint: n·max_c tr(E B_c) for that E (a looser bound)
    """

    criterion: str
    indices: np.ndarray
    weights: np.ndarray
    M: np.ndarray
    value: float
    bound: float
    gap: float
    iterations: int
    converged: bool
    seconds: float
    multiplier: float = 0.0
    E: np.ndarray | None = None
    nmax_bound: float = math.inf


def _cap(v, n):
    """min(1, τ v) with τ such that the sum is n (v ≥ 0 with at least n positive entries)."""
    lo, hi = 0.0, 1.0
    while np.minimum(1.0, hi * v).sum() < n:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.minimum(1.0, mid * v).sum() < n:
            lo = mid
        else:
            hi = mid
    return np.minimum(1.0, hi * v)


def _bisect_step(fp, gmax, iters=30, rtol=1e-6):
    """Maximiser over [0, gmax] of a concave 1-D function given its decreasing derivative ``fp``.

    The root of fp in the bracket [0, gmax], alternating regula-falsi (Illinois) and bisection steps (so
    the bracket halves at least every second step, even when fp is huge near a singular end point); at
    most ``iters`` evaluations after the end points, stopping at a bracket of relative width ``rtol``.
    Returns the lower end of the final bracket (where fp > 0: the step never overshoots).
    """
    f_hi = fp(gmax)
    if f_hi >= 0:
        return gmax
    lo, hi, f_lo = 0.0, gmax, fp(0.0)
    if not f_lo > 0:
        return 0.0
    side = 0
    for k in range(iters):
        t = 0.5 * (lo + hi)
        if k % 2 == 1 and math.isfinite(f_hi):
            s = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
            if lo < s < hi:
                t = s
        f_t = fp(t)
        if f_t > 0:
            lo, f_lo = t, f_t
            if side == 1 and math.isfinite(f_hi):
                f_hi *= 0.5
            side = 1
        else:
            hi, f_hi = t, f_t
            if side == -1:
                f_lo *= 0.5
            side = -1
        if hi - lo <= rtol * hi or f_t == 0:
            break
    return lo


class _LogDet:
    """f(w) = log det M(w); gradient d_c = tr(M⁻¹B_c); bound log det M + m·log(U/m)."""

    name = "D"

    def __init__(self, m):
        self.m = m

    def grad_matrix(self, M):
        F = pd_factor(M, ridge=False)
        if F is None:
            raise OptcalError("the relaxed design's information matrix is singular")
        self._Linv = F.Linv
        return F.Linv.T @ F.Linv

    def step(self, M, Dm, gmax):
        Linv = self._Linv
        Nm = Linv @ Dm @ Linv.T
        nu = np.linalg.eigvalsh(0.5 * (Nm + Nm.T))
        if np.any(nu < 0):
            gmax = min(gmax, (1.0 - 1e-12) / float(-nu.min()))
        return _bisect_step(lambda t: float(np.sum(nu / (1.0 + t * nu))), gmax, 40, rtol=1e-6)

    def refresh(self, M, scores, n):
        """(value, certified bound, gradient over the whole pool) at M."""
        g = scores.sym(self.grad_matrix(M))
        F = pd_factor(M, ridge=False)
        U = _top_sum(g, n)
        return F.logdet, F.logdet + self.m * math.log(max(U, 1e-300) / self.m), g

    def gap(self, value, bound):
        return math.exp((bound - value) / (2 * self.m)) - 1.0 if np.isfinite(value) else math.inf


class _NegTrace:
    """f(w) = −tr(W M(w)⁻¹) (W = R Rᵀ, R = None: W = I); gradient a_c = tr(M⁻¹WM⁻¹B_c); bound −φ²/U."""

    def __init__(self, R, name):
        self.R, self.name = R, name

    def _C(self, Linv):
        return Linv if self.R is None else Linv @ self.R  # L⁻¹R

    def grad_matrix(self, M):
        F = pd_factor(M, ridge=False)
        if F is None:
            raise OptcalError("the relaxed design's information matrix is singular")
        self._Linv = F.Linv
        T = F.Linv.T @ self._C(F.Linv)  # M⁻¹R
        return T @ T.T

    def step(self, M, Dm, gmax):
        Linv = self._Linv
        Nm = Linv @ Dm @ Linv.T
        nu, U = np.linalg.eigh(0.5 * (Nm + Nm.T))
        h = np.sum((U.T @ self._C(Linv)) ** 2, axis=1)  # tr(W (M + tΔ)⁻¹) = Σ h_i / (1 + t ν_i)
        if np.any(nu < 0):
            gmax = min(gmax, (1.0 - 1e-12) / float(-nu.min()))
        return _bisect_step(lambda t: float(np.sum(h * nu / (1.0 + t * nu) ** 2)), gmax, 40, rtol=1e-6)

    def refresh(self, M, scores, n):
        g = scores.sym(self.grad_matrix(M))
        phi = float(np.sum(self._C(self._Linv) ** 2))
        U = _top_sum(g, n)
        return -phi, -(phi * phi / U) if U > 0 else -0.0, g

    def gap(self, value, bound):
        return (bound - value) / -value if value < 0 else 0.0


class _SoftMin:
    """f(w) = softmin_β λ(M(w)) + μ·log det M(w), for the E bound (μ = 0) or O3 under O1 ≥ O1ˢ.

    softmin_β(λ) = −(1/β)·log Σ exp(−β λ_i) ∈ [λmin − log(m)/β, λmin]; its gradient is tr(E_β B_c) with
    E_β = Σ π_i u_i u_iᵀ (π = softmax(−βλ)): a trace-one E ⪰ 0, so every iterate gives an E bound. β
    doubles whenever the Frank–Wolfe gap falls below a quarter of the smoothing error log(m)/β. With
    the constraint (log det threshold ``c``), μ follows dual ascent μ ← μ·exp(log det threshold − log det M)
    and the bound is the Lagrangian one at E = E_β, M0 = M(w), ρ minimised exactly.
    """

    smoothing = 0.01  # initial smoothing error log(m)/β relative to λmin of the start
    ascent = 0.3  # dual-ascent rate of μ per iteration (constrained)

    def __init__(self, m, lam0, c=-math.inf):
        self.m, self.c = m, c
        self.constrained = np.isfinite(c)
        self.beta = math.log(m) / (self.smoothing * max(lam0, 1e-300))
        self.mu = 0.0
        self.rho = 0.0
        self.name = "O3"
        self.best_bound, self.best_E, self.best_nmax = math.inf, None, math.inf
        self.free_bound = math.inf

    def _E(self, M):
        lam, U = np.linalg.eigh(M)
        z = -self.beta * (lam - lam[0])
        p = np.exp(z)
        p /= p.sum()
        return (U * p) @ U.T, lam

    def grad_matrix(self, M):
        E, _ = self._E(M)
        if self.mu > 0:
            F = pd_factor(M, ridge=False)
            if F is not None:
                self.mu = min(self.mu * math.exp(self.ascent * (self.c - F.logdet)), 1e12)
                E = E + self.mu * (F.Linv.T @ F.Linv)
        return E

    def step(self, M, Dm, gmax):
        mu, beta = self.mu, self.beta

        def derivs(t):
            """First and second derivative of f(M + tΔ) from one eigen-decomposition."""
            lam, V = np.linalg.eigh(M + t * Dm)
            if mu > 0 and lam[0] <= 0:
                return -math.inf, -math.inf
            p = np.exp(-beta * (lam - lam[0]))
            p /= p.sum()
            Q = V.T @ Dm @ V
            d1 = np.diag(Q)  # λ_i'
            s1 = float(p @ d1)
            # Σ p_i λ_i'' = Σ_{i≠j} Q_ij² (p_i − p_j)/(λ_i − λ_j); the quotient tends to −β p_i for equal λ
            dl = lam[:, None] - lam[None, :]
            dp = p[:, None] - p[None, :]
            close = np.abs(dl) <= 1e-12 * max(abs(lam[-1]), 1e-300)
            ratio = np.where(close, -beta * 0.5 * (p[:, None] + p[None, :]), dp / np.where(close, 1.0, dl))
            np.fill_diagonal(ratio, 0.0)
            s2 = float(np.sum(Q * Q * ratio)) - beta * (float(p @ (d1 * d1)) - s1 * s1)
            if mu > 0:
                R = Q / np.sqrt(np.outer(lam, lam))
                s1 += mu * float(np.sum(d1 / lam))
                s2 -= mu * float(np.sum(R * R))
            return s1, s2

        # Newton's method on f' with a bracket [lo, hi] (f' > 0 at lo, < 0 at hi) and bisection fallback
        f_hi, _ = derivs(gmax)
        if f_hi >= 0:
            return gmax
        lo, hi = 0.0, gmax
        t = 0.0
        f1, f2 = derivs(0.0)
        if not f1 > 0:
            return 0.0
        for _ in range(12):
            step = -f1 / f2 if f2 < 0 else math.inf
            t_new = t + step
            if not lo < t_new < hi:
                t_new = 0.5 * (lo + hi)
            f1, f2 = derivs(t_new)
            if f1 > 0:
                lo = t_new
            else:
                hi = t_new
            converged = abs(t_new - t) <= 1e-3 * max(t_new, 1e-300)
            t = t_new
            if converged:
                return t  # Newton converged (from either side; a 0.1 % overshoot of a concave maximum is harmless)
            if hi - lo <= 1e-3 * hi:
                break
        return lo


    def _keep(self, bound, E, s):
        if bound < self.best_bound:
            self.best_bound, self.best_E, self.best_nmax = bound, E, float(np.max(s))

    def refresh(self, M, scores, n):
        E, lam = self._E(M)
        s = scores.sym(E)
        if not self.constrained:
            bound = _top_sum(s, n)
            self._keep(bound, E, s)
            return float(lam[0]), bound, s
        F = pd_factor(M, ridge=False)
        if F is None:
            return -math.inf, math.inf, s
        con = _Constraint(scores, M, self.c)
        bound, rho = con.rho_min(s, n)
        self._keep(bound, E, s)
        self.free_bound = min(self.free_bound, _top_sum(s, n))  # ρ = 0: valid without the constraint too
        self.rho = rho
        ld = F.logdet
        if self.mu == 0.0:
            self.mu = rho if np.isfinite(rho) and rho > 0 else 1e-3 * lam[0] / self.m
        return (float(lam[0]) if ld >= self.c else -math.inf), bound, s + self.mu * con.d

    def adapt(self, fw_gap):
        if fw_gap < 0.25 * math.log(self.m) / self.beta:
            self.beta *= 2.0

    def gap(self, value, bound):
        if not np.isfinite(value) or value <= 0:
            return math.inf
        return 1.0 - math.sqrt(value / bound) if bound > 0 else 0.0


def _start_weights(scores, n, start, work):
    N = scores.N
    if start is not None:
        S = np.unique(np.asarray(start, dtype=int))
        if (S.size == n and S.min() >= 0 and S.max() < N
                and pd_factor(scores.info(S, np.ones(n)), ridge=False) is not None):
            w = np.zeros(N)
            w[S] = 1.0
            return w
    if n == N:
        return np.ones(N)
    # Multiplicative D iterations from uniform weights, then the support is cut to the best candidates
    # by weight (capped-renormalised), so that away steps can act.
    w = np.full(N, n / N)
    obj = _LogDet(scores.m)
    for _ in range(10):
        g = scores.sym(obj.grad_matrix(scores.info(slice(None), w)))
        w = _cap(w * g, n)
    keep = _top(w, min(N, max(work, 2 * n)))
    out = np.zeros(N)
    out[keep] = _cap(w[keep], n)
    return out


def _capped_fw(scores, n, obj, w, *, tol, max_iter, time_limit, work, refresh):
    """Frank–Wolfe with away steps for max f(w) over {0 ≤ w ≤ 1, Σ w = n} (see :func:`relaxed_design`)."""
    t0 = time.perf_counter()
    N = scores.N
    best_value, best_bound = -math.inf, math.inf
    it = 0
    while True:
        support = np.flatnonzero(w > 0)
        M = scores.info(support, w[support])  # afresh: no drift
        value, bound, g = obj.refresh(M, scores, n)
        best_value, best_bound = max(best_value, value), min(best_bound, bound)
        gap = obj.gap(best_value, best_bound)
        if (gap <= tol or it >= max_iter
                or (time_limit is not None and time.perf_counter() - t0 > time_limit)):
            return w, M, best_value, best_bound, gap, it, gap <= tol, time.perf_counter() - t0
        if hasattr(obj, "adapt"):
            obj.adapt(_top_sum(g, n) - float(g @ w))
        cand = np.union1d(support, _top(g, min(N, work)))
        Bw = scores.packed_rows(cand)
        wc = w[cand]
        for _ in range(min(refresh, max_iter - it)):
            it += 1
            gw = Bw @ scores.vec(obj.grad_matrix(M))
            s = _top(gw, n)
            gap_fw = float(gw[s].sum() - gw @ wc)
            ones = wc >= 1.0 - 1e-12
            frac = np.flatnonzero((wc > 0) & ~ones)
            need = n - int(ones.sum())
            gap_aw = -1.0
            if frac.size > need > 0:
                fa = frac[np.argpartition(gw[frac], need - 1)[:need]]
                gap_aw = float(gw[frac] @ wc[frac] - gw[fa].sum())
            if max(gap_fw, gap_aw) <= 0:
                break
            if gap_fw >= gap_aw:  # towards the best vertex
                d = -wc.copy()
                d[s] += 1.0
                gmax = 1.0
            else:  # away from the worst vertex of the current face
                d = np.zeros_like(wc)
                d[frac] = wc[frac]
                d[fa] -= 1.0
                ww, dd = wc[frac], d[frac]
                with np.errstate(divide="ignore", invalid="ignore"):
                    gmax = float(min(np.min(np.where(dd < 0, ww / -dd, np.inf)),
                                     np.min(np.where(dd > 0, (1.0 - ww) / dd, np.inf))))
            nz = np.flatnonzero(d)
            Dm = scores.unvec(Bw[nz].T @ d[nz])
            gamma = obj.step(M, Dm, gmax)
            if gamma <= 0:
                break
            wc = np.clip(wc + gamma * d, 0.0, 1.0)
            wc[wc < 1e-13] = 0.0
            M = 0.5 * (M + gamma * Dm + (M + gamma * Dm).T)
        w = np.zeros(N)
        w[cand] = wc


def relaxed_design(J, n, criterion="D", *, W=None, o1_min=None, start=None, tol=1e-3, max_iter=3000,
                   time_limit=None, work=3000, refresh=25, scores=None):
    """The relaxed optimal design over the pool by Frank–Wolfe with away steps, and its certified bound.

    Weights 0 ≤ w_c ≤ 1 with Σ w_c = n (the n-point designs of distinct configurations are the
    vertices); M(w) = Σ w_c B_c. The linear oracle puts weight 1 on the n candidates with the largest
    gradient; away steps move weight off the worst fractional candidates; exact line searches. The
    iterations run on a working set (the support and the ``work`` best candidates of the whole pool),
    refreshed every ``refresh`` iterations, when the certified bound over the whole pool is evaluated.

    Objectives: D: log det M (gradient d_c = tr(M⁻¹B_c)); A, V: −tr(W M⁻¹) (a_c = tr(M⁻¹WM⁻¹B_c));
    O3: a smoothed λmin whose gradient is an E of the E bound (and, with ``o1_min``, the Lagrangian
    bound of O3 under O1 ≥ O1ˢ; see the module docstring).

    Parameters
    ----------
    J : ndarray (N, q, m)       pool Jacobian blocks
    n : int                     design size
    criterion : str             "D" (alias "O1"), "A", "V", "O3" (any case)
    W : ndarray (m, m)          validation weight for "V"
    o1_min : float              O3 only: the O1 ≥ O1ˢ constraint
    start : array of int        pool indices of an n-point design to start from (its M must be
                                positive definite); default: multiplicative iterations from uniform weights
    tol : float                 stop when the relative gap of the index (O1 for D, O3 for O3, the trace
                                for A, V) is at most ``tol``
    max_iter : int              Frank–Wolfe iterations at most
    time_limit : float          seconds at most (checked at each refresh)

    Returns
    -------
    RelaxedDesign
    """
    name = criterion_name(criterion)
    scores = _scores_for(J, scores)
    N, m = scores.N, scores.m
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= N:
        raise OptcalError(f"n = {n!r} must be a whole number between 1 and the pool size {N}")
    thr = logdet_threshold(o1_min, n, m)
    if np.isfinite(thr) and name != "O3":
        raise OptcalError("relaxed_design takes o1_min only with criterion O3")
    w = _start_weights(scores, n, start, work)
    if name == "D":
        obj = _LogDet(m)
    elif name == "O3":
        support = np.flatnonzero(w > 0)
        M0 = scores.info(support, w[support])
        lam = np.linalg.eigvalsh(M0)
        obj = _SoftMin(m, lam[0] if lam[0] > 0 else 1e-2 * float(np.trace(M0)) / m, thr)
    else:
        obj = _NegTrace(getattr(make_criterion(name, W), "R", None), name)
    w, M, value, bound, gap, it, ok, secs = _capped_fw(scores, n, obj, w, tol=tol, max_iter=max_iter,
                                                       time_limit=time_limit, work=work, refresh=refresh)
    if isinstance(obj, _NegTrace):
        value, bound = -value, -bound
    label = name if not np.isfinite(thr) else f"O3 | O1 >= {o1_min:.6g}"
    support = np.flatnonzero(w > 0)
    return RelaxedDesign(label, support, w[support], M, value, bound, gap, it, bool(ok), secs,
                         getattr(obj, "rho", 0.0), getattr(obj, "best_E", None),
                         n * getattr(obj, "best_nmax", math.inf))


def o1_upper_bound(J, n, M_refs):
    """Upper bound on O1 of any n-point design from the pool (D bound), minimised over ``M_refs``.

    The tangent bound at each reference matrix; see :func:`relaxed_design` for the tight bound.
    """
    scores = _scores_for(J, None) if not isinstance(J, _Scores) else J
    m = scores.m
    best = math.inf
    for M in M_refs:
        F = pd_factor(np.asarray(M, dtype=float), ridge=False)
        if F is None:
            continue
        U = _top_sum(scores.sym(F.Linv.T @ F.Linv), n)
        best = min(best, F.logdet + m * math.log(U / m))
    return o1_from_logdet(best, n, m) if np.isfinite(best) else math.inf


def trace_lower_bound(J, n, M0, W=None):
    """Lower bound on tr(W M_S⁻¹) (W = I: tr M_S⁻¹) of any n-point design S from the pool (tangent at M0)."""
    scores = _scores_for(J, None)
    F = pd_factor(np.asarray(M0, dtype=float), ridge=False)
    if F is None:
        raise OptcalError("the reference matrix of the trace bound is not positive definite")
    C = F.Linv if W is None else F.Linv @ make_criterion("V", W).R
    T = F.Linv.T @ C
    phi = float(np.sum(C * C))
    U = _top_sum(scores.sym(T @ T.T), n)
    return phi * phi / U if U > 0 else 0.0


# ----------------------------------------------------------------------------------------------------------
# The certificate

_CERT_NUMBERS = ("O3_upper", "O3_upper_nmax", "O3_gap_percent", "O1_upper", "O1_gap_percent", "O3_upper_constrained",
                 "O3_constrained_gap_percent")
_CERT_ENTRIES = ("O3_relaxed", "D_relaxed", "O3_relaxed_constrained", "A", "V", "O3_weighted", "D_weighted")


@dataclass(kw_only=True)
class Certificate:
    """Bounds over the pool for a design (:func:`certify`), written in the design JSON under ``certificate``.

    The attributes are the JSON keys (:meth:`to_dict` / :meth:`from_dict`; a design file written before
    this class existed reads the same). Bounds that were not computed are None and left out of the JSON.

    Attributes
    ----------
    O3_upper : float                  O3 over the pool's n-point designs, no O1 constraint
    O3_upper_nmax : float or None     the cruder n·λmax bound
    O3_gap_percent : float or None    the design's O3 below ``O3_upper`` [%]
    O1_upper, O1_gap_percent : float or None
    O3_upper_constrained, O3_constrained_gap_percent : float or None   with O1 ≥ O1ˢ
    O1_min_infeasible : bool          no design of the pool reaches O1ˢ
    O3_relaxed, D_relaxed, O3_relaxed_constrained : dict or None   the relaxed designs (values, gaps, iterations)
    A, V : dict or None               trace bounds (``trace_lower``, ``relaxed_trace``, ``design_trace``, …)
    O3_weighted, D_weighted : dict or None   the design's criterion on the σ-weighted rows (``upper``, …)
    covers : dict                     bound name → the problem it covers, in words
    mode : str                        "quick" | "full"
    pool : str                        the pool (``Pool.describe()``)
    note : str
    extra : dict                      keys of the JSON object this version does not know (kept, written back)
    """

    O3_upper: float
    O3_upper_nmax: float | None = None
    O3_gap_percent: float | None = None
    O1_upper: float | None = None
    O1_gap_percent: float | None = None
    O3_upper_constrained: float | None = None
    O3_constrained_gap_percent: float | None = None
    O1_min_infeasible: bool = False
    O3_relaxed: dict | None = None
    D_relaxed: dict | None = None
    O3_relaxed_constrained: dict | None = None
    A: dict | None = None
    V: dict | None = None
    O3_weighted: dict | None = None
    D_weighted: dict | None = None
    covers: dict = field(default_factory=dict)
    mode: str = "full"
    pool: str = ""
    note: str = ""
    extra: dict = field(default_factory=dict)

    def __repr__(self):
        gap = "" if self.O3_gap_percent is None else f", gap {self.O3_gap_percent:.3g} %"
        return f"Certificate(mode={self.mode!r}, O3_upper={self.O3_upper:.6g}{gap}, O1_upper={self.O1_upper})"

    def entries(self):
        """``(name, dict)`` of the nested entries present (relaxed designs, trace and weighted bounds)."""
        return [(k, getattr(self, k)) for k in _CERT_ENTRIES if getattr(self, k) is not None]

    def to_dict(self):
        """The design JSON's ``certificate`` object (keys as written since the first versions; None left out)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "extra" or value is None or (f.name == "O1_min_infeasible" and not value):
                continue
            out[f.name] = value
        out.update(self.extra)
        return out

    @classmethod
    def from_dict(cls, data):
        """A certificate from its JSON object (any version's); malformed fields are an OptcalError."""
        if isinstance(data, Certificate):
            return data
        if not isinstance(data, dict):
            raise OptcalError(f"certificate: expected a JSON object, got {type(data).__name__}")
        if "O3_upper" not in data:
            raise OptcalError("certificate: an 'O3_upper' bound is needed")
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        kwargs = {k: v for k, v in data.items() if k in names}
        for k in _CERT_NUMBERS:
            v = kwargs.get(k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise OptcalError(f"certificate: {k!r} must be a number, got {v!r}"[:200])
        for k in (*_CERT_ENTRIES, "covers"):
            if kwargs.get(k) is not None and not isinstance(kwargs[k], dict):
                raise OptcalError(f"certificate: {k!r} must be an object, got {type(kwargs[k]).__name__}")
        for k in ("mode", "pool", "note"):
            if kwargs.get(k) is not None and not isinstance(kwargs[k], str):
                raise OptcalError(f"certificate: {k!r} must be a string, got {kwargs[k]!r}"[:200])
        if not isinstance(kwargs.get("O1_min_infeasible", False), bool):
            raise OptcalError(f"certificate: 'O1_min_infeasible' must be true or false, got "
                              f"{kwargs['O1_min_infeasible']!r}")
        kwargs = {k: v for k, v in kwargs.items() if v is not None}
        return cls(**kwargs, extra={k: v for k, v in data.items() if k not in names})

    # read-only mapping access by JSON key, for code written when the certificate was a dict
    def __getitem__(self, key):
        data = self.to_dict()
        if key not in data:
            raise KeyError(key)
        return data[key]

    def get(self, key, default=None):
        return self.to_dict().get(key, default)

    def __contains__(self, key):
        return key in self.to_dict()


_SETTINGS = {
    # per bound: (relative tolerance, Frank–Wolfe iterations at most, working-set size)
    "quick": {"E": (1e-3, 80, 1500), "E_con": (1e-3, 80, 1500), "D": (1e-2, 100, 3000), "trace": (1e-2, 150, 3000)},
    "full": {"E": (1e-5, 600, 3000), "E_con": (1e-4, 800, 3000), "D": (1e-3, 3000, 3000),
             "trace": (2e-3, 1200, 3000)},
}


def certify(J, n, M_design, o3, o1=None, *, mode="quick", o1_min=None, criterion="O3", W=None, start=None,
            M_refs=(), E_refs=(), pool_label="candidate pool", off_grid=False, p=4, value=None, timings=None,
            J_weighted=None, weighting_label="sigma-weighted rows", pool_scope=None):
    """Bounds over every n-point design of distinct pool configurations, with the design's gaps.

    Parameters
    ----------
    J : ndarray (N, q, m) or Pool   pool Jacobian blocks (weighted as the design's were); every bound is
                                computed over this whole pool, streaming its blocks in chunks
    n : int
    M_design : ndarray (m, m)   the design's information matrix (its tangent D bound is also used)
    o3, o1 : float              the design's O3 and O1 (gaps in percent of the bounds)
    mode : {"quick", "full", "none"}
        ``quick`` (default): short Frank–Wolfe runs (80 iterations for O3 and for O3 under the
        constraint, the D bound to 1 % in O1; the A or V bound, to 1 %, only for that criterion);
        ``full``: long runs (O3 to 0.001 % or 600 iterations, O3 under the constraint 800 iterations, D
        to 0.1 %, A and V (with ``W``) to 0.2 % or 1200 iterations); ``none``: returns None. The
        iteration counts are fixed, so the result does not depend on the machine's speed.
    o1_min : float, optional    O1ˢ > 0 adds the bound on O3 under O1 ≥ O1ˢ
    criterion : str             the design's criterion (its bound is always included)
    W : ndarray (m, m)          validation weight (adds the V bound)
    start : array of int        pool indices of a good n-point design (starts every relaxed design;
                                default: the n candidates with the largest tr(M_design⁻¹B_c) if they
                                make a nonsingular design, else multiplicative iterations from uniform
                                weights)
    M_refs : sequence           further matrices for the tangent D bound
    E_refs : sequence           kept for compatibility (the E bound no longer needs reference designs)
    value : float               the design's criterion value for its gap: A: tr M⁻¹, V: tr(W M⁻¹) (of the
                                weighted rows with ``J_weighted``); with ``J_weighted`` and O3 or D:
                                λmin or log det of the weighted information matrix
    J_weighted : ndarray (N, q, m) or a block source, optional
        The pool's blocks as the design's criterion sees them (σ-weighted rows; with a distance-dependent
        σ each candidate's rows by its own, :func:`optcal.doe._pool.weighted_blocks`): the bound of the
        design's criterion is then computed on them (A, V: the entries ``A``/``V``; O3, D: an entry
        ``O3_weighted``/``D_weighted``), while the O3, O1 and constrained O3 bounds stay on ``J`` (the
        paper's indices, comparable with ``o3`` and ``o1``)
    weighting_label : str       how ``J_weighted`` is weighted (for ``covers``)
    p : int                     kept for compatibility
    timings : dict, optional    filled with the seconds spent on each bound (kept out of the result, so
                                that the same inputs give the same certificate)
    pool_label : str            what the pool is (``Pool.describe()``), quoted in ``pool`` and ``covers``
    pool_scope : str, optional  what the pool stands for (``Pool.scope()``: e.g. that a sampled pool's
                                bounds cover designs from that sample only), added to ``note``

    Returns
    -------
    Certificate or None
        ``O3_upper`` (no O1 constraint), ``O3_upper_nmax``, ``O3_gap_percent``, ``O1_upper``,
        ``O1_gap_percent``, ``O3_upper_constrained`` and ``O3_constrained_gap_percent`` (with ``o1_min``),
        ``O3_relaxed`` / ``O3_relaxed_constrained`` / ``D_relaxed`` / ``A`` / ``V`` (dicts with the relaxed
        values, gaps, iterations), ``covers`` (bound name → the problem it covers), ``mode``, ``pool``,
        ``note``.
    """
    if not isinstance(mode, str) or mode.lower() not in CERTIFICATE_MODES:
        raise OptcalError(f"unknown certificate mode {mode!r}; expected one of {', '.join(CERTIFICATE_MODES)}")
    mode = mode.lower()
    if mode == "none":
        return None
    t0 = time.perf_counter()
    timings = {} if timings is None else timings
    crit_name = criterion_name(criterion)
    if crit_name == "V" and W is None:
        raise OptcalError("the certificate of a V design needs the validation weight W")
    if W is not None:
        make_criterion("V", W)  # validates
    cfg = _SETTINGS[mode]
    scores = _scores_for(J, None)
    m = scores.m
    w_scores = None if J_weighted is None else _scores_for(J_weighted, None)
    if w_scores is not None and (w_scores.N, w_scores.q, w_scores.m) != (scores.N, scores.q, m):
        raise OptcalError(f"the weighted pool blocks must have the shape of J {(scores.N, scores.q, m)}")
    M_design = np.asarray(M_design, dtype=float)
    if start is None:
        F = pd_factor(M_design, ridge=False)
        if F is not None:
            start = _top(scores.sym(F.Linv.T @ F.Linv), n)
    where = f"n-point designs of distinct configurations from the {pool_label}"
    covers = {}

    def run(name, key, sc=None, label=None, **kw):
        tol, iters, work = cfg[key]
        sc = scores if sc is None else sc
        t = time.perf_counter()
        r = relaxed_design(sc.J, n, name, tol=tol, max_iter=iters, start=start, scores=sc, work=work, **kw)
        timings[label or (name if "o1_min" not in kw else "O3_constrained")] = time.perf_counter() - t
        return r

    # --- O3, no constraint: smoothed-λmin Frank–Wolfe, the E of every iterate gives a bound
    re_ = run("O3", "E")
    o3_up = math.sqrt(max(re_.bound, 0.0))
    cert = {"O3_upper": o3_up, "O3_upper_nmax": math.sqrt(max(re_.nmax_bound, 0.0)),
            "O3_gap_percent": 100.0 * (o3_up - o3) / o3_up if o3_up > 0 else 0.0,
            "O3_relaxed": {"O3_relaxed": math.sqrt(max(re_.value, 0.0)), "O3_upper": o3_up,
                           "gap_O3_percent": 100.0 * re_.gap, "iterations": re_.iterations,
                           "converged": re_.converged}}
    covers["O3_upper"] = f"O3 over {where} (no O1 constraint)"

    # --- D: the relaxed D-optimal design (and the tangent bounds at the given matrices)
    rd = run("D", "D")
    o1_fw = o1_from_logdet(rd.bound, n, m)
    o1_up = min(o1_fw, o1_upper_bound(scores, n, [M_design, *M_refs]))
    cert["O1_upper"] = o1_up
    if o1 is not None:
        cert["O1_gap_percent"] = 100.0 * (o1_up - o1) / o1_up
    cert["D_relaxed"] = {"O1_relaxed": o1_from_logdet(rd.value, n, m), "O1_upper": o1_fw,
                         "logdet_relaxed": rd.value, "logdet_upper": rd.bound, "gap_O1_percent": 100.0 * rd.gap,
                         "iterations": rd.iterations, "support": int(rd.indices.size), "converged": rd.converged}
    covers["O1_upper"] = f"O1 over {where}"
    covers["D_relaxed"] = ("the relaxed D-optimum (weights 0 <= w <= 1 summing to n): between O1_relaxed and "
                           "O1_upper")

    # --- O3 under O1 >= O1s: the Lagrangian bound along the constrained relaxed design
    thr = logdet_threshold(o1_min, n, m)
    if np.isfinite(thr) and o1_min > o1_up:  # the D bound already shows that no design reaches O1ˢ
        cert.update(O3_upper_constrained=0.0, O3_constrained_gap_percent=None, O1_min_infeasible=True)
        covers["O3_upper_constrained"] = f"O3 over {where} with O1 >= {o1_min:.6g}: no such design (O1 <= O1_upper)"
    elif np.isfinite(thr):
        rc = run("O3", "E_con", o1_min=o1_min)
        lam_c = min(rc.bound, re_.bound)
        if lam_c == -math.inf:
            cert.update(O3_upper_constrained=0.0, O3_constrained_gap_percent=None, O1_min_infeasible=True)
        else:
            o3c = math.sqrt(max(lam_c, 0.0))
            cert.update(O3_upper_constrained=o3c,
                        O3_constrained_gap_percent=100.0 * (o3c - o3) / o3c if o3c > 0 else 0.0)
        cert["O3_relaxed_constrained"] = {
            "O3_relaxed": math.sqrt(rc.value) if rc.value > 0 else None, "O3_upper": cert["O3_upper_constrained"],
            "gap_O3_percent": 100.0 * rc.gap if np.isfinite(rc.gap) else None, "iterations": rc.iterations,
            "converged": rc.converged, "multiplier": rc.multiplier}
        covers["O3_upper_constrained"] = f"O3 over {where} with O1 >= {o1_min:.6g}"

    # --- A and V (on the weighted rows when given: the design's criterion sees those)
    want = []
    if crit_name == "A" or mode == "full":
        want.append(("A", None))
    if W is not None and (crit_name == "V" or mode == "full"):
        want.append(("V", W))
    rows_text = f" of the {weighting_label}" if w_scores is not None else ""
    for name, Wx in want:
        ra = run(name, "trace", sc=w_scores, W=Wx)
        entry = {"trace_lower": ra.bound, "relaxed_trace": ra.value, "gap_percent": 100.0 * ra.gap,
                 "iterations": ra.iterations, "converged": ra.converged}
        if w_scores is not None:
            entry["weighting"] = weighting_label
        if name == crit_name and value is not None:
            entry["design_trace"] = float(value)
            entry["design_gap_percent"] = 100.0 * (value - ra.bound) / value if value > 0 else 0.0
        cert[name] = entry
        what = "tr(M^-1)" if name == "A" else "tr(W M^-1) (mean predicted position variance)"
        covers[name] = f"trace_lower: a lower bound on {what}{rows_text} over {where} (no O1 constraint)"
    # --- O3 or D of the weighted rows: the design's own criterion
    if w_scores is not None and crit_name in ("O3", "D"):
        rw = run(crit_name, "E" if crit_name == "O3" else "D", sc=w_scores, label=f"{crit_name}_weighted")
        entry = {"upper": rw.bound, "relaxed": rw.value, "gap_percent": 100.0 * rw.gap,
                 "iterations": rw.iterations, "converged": rw.converged, "weighting": weighting_label}
        if value is not None:
            entry["design_value"] = float(value)
        key = f"{crit_name}_weighted"
        cert[key] = entry
        what = "lambda_min(M)" if crit_name == "O3" else "log det M"
        covers[key] = f"upper: an upper bound on {what}{rows_text} over {where} (no O1 constraint)"
    cert.update({
        "pool": pool_label,
        "mode": mode,
        "covers": covers,
        "note": ("bounds hold for every n-point design of distinct configurations from the pool; "
                 + ("this design is off-grid (shrunk/polished), so it is not covered and may exceed them"
                    if off_grid else "this design is from the pool")
                 + (f"; {pool_scope}" if pool_scope else "")),
    })
    if scores.src.rounding:
        cert["note"] += ("; the pool's blocks are stored in float32 and every bound includes a rigorous margin "
                         "for that rounding")
    timings["total"] = time.perf_counter() - t0
    return Certificate.from_dict(cert)
