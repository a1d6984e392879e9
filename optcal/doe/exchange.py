"""Initial sets and the modified DETMAX exchange on a candidate pool (paper Section 4, steps (2)–(3)).

Problem (28): maximise O3 of an n-point design from the pool subject to O1 ≥ O1ˢ. The exchange
alternates

- PoseAdded: the candidate outside the set that maximises O3 of the (n+1)-set with O1(n+1) ≥ O1ˢ;
- PoseRemoved: the member of the (n+1)-set whose removal leaves the largest O3 with O1(n) ≥ O1ˢ
  (ties go to the configuration just added, so every completed exchange strictly raises O3);

until the removed configuration is the one just added. While the current set is below O1ˢ (a poor
initial set) the exchange maximises O1 instead (a feasibility phase). ``criterion="O1"`` gives the
classical DETMAX maximising det M (the paper's control group).

Scoring is fast and exact:

- O1 of an addition by the determinant lemma, det(M + J_cᵀJ_c) = det M · det(I_q + J_c M⁻¹ J_cᵀ),
  i.e. one q×q determinant per candidate, batched (the whole pool for O1 steps; for O3 steps only the
  candidates that reach the exact evaluation);
- O3 of additions: the Rayleigh–Ritz bound λmin(M + B_c) ≤ λmin(V_pᵀ(M + B_c)V_p) on the p lowest
  eigenvectors of M sorts the candidates; an exact inertia test with q×q matrices
  (:func:`optcal.doe._pool.beats`) removes those that cannot reach the best value found so far;
  exact batched ``eigvalsh`` is evaluated in bound order only until the bound drops below the best
  exact value. Ties are broken by the smallest pool index, so the choice is exactly the brute-force
  choice (``prune=False`` gives brute force).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import OptcalError
from ..results import Result
from ._pool import (add_lmin_exact, beats, add_logdet_lemma, information, logdet_threshold,
                    o1_from_logdet, rayleigh_ritz_upper, remove_scores, slogdet_pd)

__all__ = ["ExchangeResult", "best_addition", "best_removal", "initial_incremental", "initial_decreasing",
           "detmax", "exchange_design", "random_subset"]

_BIG = 1 << 15  # candidates per chunk for the q×q scoring over the whole pool


@dataclass(kw_only=True)
class ExchangeResult(Result):
    """An n-point design from the pool (a :class:`~optcal.results.Result`; ``nit`` counts completed exchanges,
    over all tries for :func:`exchange_design`; ``success`` is False when O1 ≥ O1ˢ is not met, status -3).

    Attributes
    ----------
    indices : ndarray of int, shape (n,)   pool indices, sorted
    lmin : float                           λmin(M) = O3²
    logdet : float                         log det M
    o1, o3 : float
    feasible : bool                        O1 ≥ O1ˢ
    evaluated : int                        exact eigenvalue evaluations of additions
    scored : int                           candidates scored by bounds / the determinant lemma
    init : str                             initial-set method of the kept try
    tries : list of dict                   per-try summary
    """

    indices: np.ndarray
    lmin: float
    logdet: float
    o1: float
    o3: float
    feasible: bool
    evaluated: int = 0
    scored: int = 0
    init: str = ""
    tries: list = field(default_factory=list)


def _tol(M):
    return 1e-10 * max(float(np.trace(M)) / M.shape[0], 1e-300)


def _chunked(fn, M, J, **kw):
    """Apply a per-candidate scoring function over the whole pool in chunks (bounded temporaries)."""
    N = J.shape[0]
    if N <= _BIG:
        return fn(M, J, **kw)
    return np.concatenate([fn(M, J[s:s + _BIG], **kw) for s in range(0, N, _BIG)])


def _pool_logdets(M, J):
    """log det(M + B_c) for every candidate (determinant lemma; a ridge when M is singular)."""
    ld = float(slogdet_pd(M))
    if not np.isfinite(ld):  # rank-deficient start: score against a tiny ridge instead
        eps = 1e-9 * max(float(np.trace(M)) / M.shape[0], 1e-12)
        M = M + eps * np.eye(M.shape[0])
        ld = float(slogdet_pd(M))
    return _chunked(lambda M_, J_: add_logdet_lemma(M_, J_, logdet_M=ld), M, J)


def best_addition(J, S, M, criterion="O3", logdet_min=-math.inf, *, prune=True, p=1, stats=None):
    """The best candidate to add to the set ``S``.

    Parameters
    ----------
    J : ndarray, shape (N, q, m)       pool Jacobian blocks
    S : array of int                   current set (pool indices)
    M : ndarray, shape (m, m)          its information matrix
    criterion : {"O3", "O1"}           maximise λmin or log det of M + B_c
    logdet_min : float                 O1 constraint on the enlarged set, as a log det threshold
    prune : bool                       use the Rayleigh–Ritz bounds (False: exact λmin of every candidate)
    p : int                            Rayleigh–Ritz subspace dimension
    stats : dict, optional             counters ``evaluated`` and ``scored`` are added to it

    Returns
    -------
    (index, value) : the chosen pool index and its λmin (O3) or log det (O1); (None, -inf) when no
    candidate meets the constraint. Ties go to the smallest pool index.
    """
    N = J.shape[0]
    mask = np.ones(N, dtype=bool)
    mask[np.asarray(S, dtype=int)] = False
    stats = {} if stats is None else stats
    constrained = np.isfinite(logdet_min)
    if criterion == "O1" or (constrained and not prune):
        ld = _pool_logdets(M, J)
        stats["scored"] = stats.get("scored", 0) + N
        if criterion == "O1":
            ld_m = np.where(mask, ld, -np.inf)
            i = int(np.argmax(ld_m))
            return (i, float(ld_m[i])) if np.isfinite(ld_m[i]) else (None, -math.inf)
        mask &= ld >= logdet_min
    cand = np.flatnonzero(mask)
    if cand.size == 0:
        return None, -math.inf
    if not prune:
        vals = add_lmin_exact(M, J[cand])
        stats["evaluated"] = stats.get("evaluated", 0) + cand.size
        k = int(np.argmax(vals))  # first maximum = smallest index (cand is sorted)
        return int(cand[k]), float(vals[k])
    # Pruned search. The O1 constraint is checked lazily (determinant lemma) only for the candidates
    # that reach the exact evaluation; infeasible ones are skipped, so the result is the brute-force one.
    ld_M = float(slogdet_pd(M))
    if constrained and not np.isfinite(ld_M):
        ld_all = _pool_logdets(M, J)
        feasible_of = lambda idx: ld_all[idx] >= logdet_min  # noqa: E731
    elif constrained:
        feasible_of = lambda idx: add_logdet_lemma(M, J[idx], logdet_M=ld_M) >= logdet_min  # noqa: E731
    else:
        feasible_of = None
    ub = _chunked(rayleigh_ritz_upper, M, J, p=p)
    stats["scored"] = stats.get("scored", 0) + N
    order = cand[np.argsort(-ub[cand], kind="stable")]
    tol = _tol(M)
    best_i, best_v = None, -math.inf
    pos, batch = 0, 16
    eig = np.linalg.eigh(M)
    filtered_at = None
    while pos < order.size and ub[order[pos]] >= best_v - tol:
        rest = order[pos:]
        if best_i is not None and rest.size > 2048 and filtered_at != best_v:
            filtered_at = best_v
            # Many survivors of the bound: keep only those that provably reach best_v − δ (inertia
            # test, q×q), so ties with best_v are still evaluated exactly below.
            rest = rest[ub[rest] >= best_v - tol]
            beta = best_v - max(1e-7 * abs(best_v), tol)
            if not np.any(np.isclose(eig[0], beta, rtol=1e-9, atol=0)):
                keep = np.concatenate([beats(M, J[rest[s:s + _BIG]], beta, eig) for s in range(0, rest.size, _BIG)])
                stats["scored"] = stats.get("scored", 0) + rest.size
                order = np.concatenate([order[:pos], rest[keep]])
                continue
        chunk = order[pos:pos + batch]
        pos += batch
        batch = min(2 * batch, 4096)
        if feasible_of is not None:
            chunk = chunk[feasible_of(chunk)]
            if chunk.size == 0:
                continue
        vals = add_lmin_exact(M, J[chunk])
        stats["evaluated"] = stats.get("evaluated", 0) + chunk.size
        for i, v in zip(chunk.tolist(), vals.tolist()):
            if v > best_v or (v == best_v and i < best_i):
                best_i, best_v = i, v
    return best_i, best_v


def best_removal(J, S1, M1, criterion="O3", logdet_min=-math.inf, prefer=None):
    """The member of ``S1`` whose removal leaves the best set.

    Returns ``(index, lmin, logdet)`` of the set after removal. Among equal scores the configuration
    ``prefer`` (the one just added) is removed first, then the smallest index. Members whose removal
    would violate ``logdet_min`` are skipped; None when every removal does.
    """
    S1 = np.asarray(S1, dtype=int)
    lm, ld = remove_scores(M1, J[S1])
    score = (lm if criterion == "O3" else ld).copy()
    score[ld < logdet_min] = -np.inf
    best = score.max()
    if not np.isfinite(best):
        return None, -math.inf, -math.inf
    ties = S1[score == best]
    i = int(prefer) if prefer is not None and prefer in ties else int(ties.min())
    k = int(np.flatnonzero(S1 == i)[0])
    return i, float(lm[k]), float(ld[k])


def initial_incremental(J, n, rng, n_start):
    """The incremental method: ``n_start`` random candidates, then greedily the one maximising O1, up to n."""
    N = J.shape[0]
    S = list(rng.choice(N, size=min(n_start, n), replace=False))
    M = information(J[S])
    while len(S) < n:
        i, _ = best_addition(J, S, M, "O1")
        S.append(i)
        M = M + J[i].T @ J[i]
    return np.sort(np.array(S, dtype=int))


def initial_decreasing(J, n, rng, n_start):
    """The decreasing method: ``n_start`` random candidates, then remove the one costing least O1, down to n."""
    N = J.shape[0]
    S = np.sort(rng.choice(N, size=min(max(n_start, n), N), replace=False))
    while S.size > n:
        M = information(J[S])
        i, _, _ = best_removal(J, S, M, "O1")
        if i is None:  # singular big set: drop the last one
            i = int(S[-1])
        S = S[S != i]
    return S


def _summary(J, S, logdet_n):
    M = information(J[S])
    lm = float(np.linalg.eigvalsh(M)[0])
    ld = float(slogdet_pd(M))
    n, m = len(S), J.shape[2]
    return M, lm, ld, o1_from_logdet(ld, n, m), math.sqrt(max(lm, 0.0)), ld >= logdet_n


def detmax(J, S0, o1_min=None, criterion="O3", *, prune=True, p=1, max_iter=1000):
    """Run the exchange from the initial set ``S0`` (pool indices) to convergence.

    Returns an :class:`ExchangeResult`. See the module docstring for the rules.
    """
    S = np.sort(np.asarray(S0, dtype=int))
    n, m = S.size, J.shape[2]
    thr_n, thr_n1 = logdet_threshold(o1_min, n, m), logdet_threshold(o1_min, n + 1, m)
    stats = {"evaluated": 0, "scored": 0}
    iterations = 0
    M = information(J[S])
    for _ in range(max_iter):
        feasible = float(slogdet_pd(M)) >= thr_n
        crit = criterion if feasible else "O1"
        a, _ = best_addition(J, S, M, crit, thr_n1 if crit == "O3" else -math.inf,
                             prune=prune, p=p, stats=stats)
        if a is None:
            break
        S1 = np.sort(np.append(S, a))
        M1 = M + J[a].T @ J[a]
        r, _, _ = best_removal(J, S1, M1, crit, thr_n if crit == "O3" else -math.inf, prefer=a)
        if r is None or r == a:
            if crit == criterion:
                break
            break  # feasibility phase stalled: O1ˢ not reached from this start
        S = S1[S1 != r]
        M = information(J[S])
        iterations += 1
    _, lm, ld, o1, o3, ok = _summary(J, S, thr_n)
    return _result(S, lm, ld, o1, o3, ok, nit=iterations, evaluated=stats["evaluated"], scored=stats["scored"])


def _result(S, lm, ld, o1, o3, feasible, **extra):
    feasible = bool(feasible)
    message = "O1 >= O1_min met" if feasible else "O1_min not met"
    return ExchangeResult(indices=S, lmin=lm, logdet=ld, o1=o1, o3=o3, feasible=feasible, success=feasible,
                          status=0 if feasible else -3, message=message, **extra)


def _better(a, b, criterion):
    if b is None:
        return True
    if a.feasible != b.feasible:
        return a.feasible
    if not a.feasible:
        return a.logdet > b.logdet
    key_a = (a.lmin, a.logdet) if criterion == "O3" else (a.logdet, a.lmin)
    key_b = (b.lmin, b.logdet) if criterion == "O3" else (b.logdet, b.lmin)
    return key_a > key_b


def exchange_design(J, n, o1_min=None, criterion="O3", *, n_tries=6, init=("incremental", "decreasing"),
                    n_start=None, n_start_decreasing=None, rng=None, prune=True, p=1, progress=None):
    """Several tries of initial set + exchange; the best result is kept.

    Parameters
    ----------
    J : ndarray, shape (N, q, m)        pool Jacobian blocks
    n : int                             design size
    o1_min : float or None              O1ˢ (criterion "O3" only)
    criterion : {"O3", "O1"}
    n_tries : int                       tries; they cycle through ``init``
    init : sequence of {"incremental", "decreasing", "random"}
    n_start : int                       random start of the incremental method (default: rows ≥ m)
    n_start_decreasing : int            random start of the decreasing method (default max(3n, 50))
    rng : int, Generator or None
    progress : callable, optional       called once per try
    """
    N, q, m = J.shape
    if n > N:
        raise OptcalError(f"n = {n} is larger than the candidate pool ({N} configurations)")
    rng = np.random.default_rng(rng)
    n_start = n_start or max(1, math.ceil(m / q))
    n_start_decreasing = n_start_decreasing or max(3 * n, 50)
    best, tries, total = None, [], {"nit": 0, "evaluated": 0, "scored": 0}
    for t in range(n_tries):
        method = init[t % len(init)]
        if method == "incremental":
            S0 = initial_incremental(J, n, rng, n_start)
        elif method == "decreasing":
            S0 = initial_decreasing(J, n, rng, n_start_decreasing)
        elif method == "random":
            S0 = np.sort(rng.choice(N, size=n, replace=False))
        else:
            raise OptcalError(f"unknown initial-set method {method!r}")
        res = detmax(J, S0, o1_min if criterion == "O3" else None, criterion, prune=prune, p=p)
        res.init = method
        for k in total:
            total[k] += getattr(res, k)
        tries.append({"init": method, "O1": res.o1, "O3": res.o3, "feasible": res.feasible,
                      "iterations": res.nit})
        if _better(res, best, criterion):
            best = res
        if progress is not None:
            progress()
    best.tries = tries
    best.nit, best.evaluated, best.scored = total["nit"], total["evaluated"], total["scored"]
    return best


def random_subset(J, n, o1_min=None, rng=None):
    """A random n-point design from the pool (the paper's random control group)."""
    N, _, m = J.shape
    rng = np.random.default_rng(rng)
    S = np.sort(rng.choice(N, size=n, replace=False))
    _, lm, ld, o1, o3, ok = _summary(J, S, logdet_threshold(o1_min, n, m))
    return _result(S, lm, ld, o1, o3, ok, init="random")
