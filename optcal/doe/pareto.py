"""Beyond the paper: the O1–O3 trade-off for a design size n.

:func:`pareto_front` sweeps O1ˢ from the O1 of the best unconstrained-O3 design up to the O1 of the
DETMAX-O1 design, solves problem (28) on the grid pool for each (exchange, optionally set shrinking),
and keeps the non-dominated (O1, O3) points. :func:`max_o1_at_best_o3` finds, among designs reaching
the best O3 found, the one with the largest O1 (an exchange maximising log det subject to
λmin ≥ (1 − rtol)·λmin*).
"""

from __future__ import annotations

import math

import numpy as np

from .. import _checks
from ..errors import OptcalError
from ..problem import Problem
from ._pool import Pool, as_blocks, information, o1_from_logdet, remove_scores, slogdet_pd
from .exchange import ExchangeResult, _pool_logdets, exchange_design
from .shrink import shrink_design

__all__ = ["pareto_front", "max_o1_at_best_o3", "non_dominated"]


def non_dominated(points):
    """Indices of the points (O1, O3) not dominated by another (larger or equal in both, larger in one)."""
    P = np.asarray(points, dtype=float)
    keep = []
    for i, p in enumerate(P):
        dominated = np.any(np.all(P >= p, axis=1) & np.any(P > p, axis=1))
        if not dominated:
            keep.append(i)
    return keep


def max_o1_at_best_o3(J, n, *, rtol=1e-9, rng=0, n_tries=6, start=None, max_iter=1000):
    """Among n-point designs from the pool with O3 at least the best O3 found, one with the largest O1.

    Starts from the best unconstrained-O3 exchange design (or ``start``, pool indices) and exchanges:
    add the candidate maximising log det (additions never lower λmin), remove the member whose removal
    keeps the largest log det with λmin ≥ (1 − rtol)·λmin*. Returns (ExchangeResult, λmin*).
    """
    src = as_blocks(J)
    if start is None:
        start = exchange_design(src, n, None, "O3", n_tries=n_tries, rng=rng).indices
    S = np.sort(np.asarray(start, dtype=int))
    m = src.m
    M = information(src.exact(S))
    lmin_star = float(np.linalg.eigvalsh(M)[0])
    floor = lmin_star * (1 - rtol)
    iterations = 0
    for _ in range(max_iter):
        ld_all = _pool_logdets(M, src)
        ld_all[S] = -np.inf
        a = int(np.argmax(ld_all))
        S1 = np.sort(np.append(S, a))
        Ja = src.exact([a])[0]
        M1 = M + Ja.T @ Ja
        lm, ld = remove_scores(M1, src.exact(S1))
        score = np.where(lm >= floor, ld, -np.inf)
        best = score.max()
        ties = S1[score == best]
        r = a if a in ties else int(ties.min())
        if r == a:
            break
        S = S1[S1 != r]
        M = information(src.exact(S))
        iterations += 1
    lm = float(np.linalg.eigvalsh(M)[0])
    ld = float(slogdet_pd(M))
    res = ExchangeResult(indices=S, lmin=lm, logdet=ld, o1=o1_from_logdet(ld, n, m), o3=math.sqrt(max(lm, 0.0)),
                         feasible=True, nit=iterations, init="best-O3",
                         message=f"largest O1 with lambda_min >= {floor:.6g} after {iterations} exchanges")
    return res, lmin_star


def pareto_front(source, n, *, n_points=8, rng=0, n_tries=4, shrink=False, K=3):
    """The (O1, O3) trade-off for n-point designs: a sweep of O1ˢ, non-dominated points kept.

    Parameters
    ----------
    source : Problem, Pool or ndarray (N, q, m)
        The candidate pool: a problem (its grid pool), a :class:`~optcal.doe.Pool`, or Jacobian blocks.
    n : int
    n_points : int             O1ˢ values swept (evenly between the two extremes)
    shrink : bool              refine each point by set shrinking (needs a Problem or a Pool, not bare
                               blocks; pool indices then refer to the exchange result before shrinking)

    Returns
    -------
    list of dict ``{"O1_min", "O1", "O3", "indices"}`` (plus ``"Q"`` [rad] with shrinking), sorted by O1,
    non-dominated only.
    """
    n_points = _checks.whole(n_points, "n_points (O1s values of the Pareto sweep)", minimum=1, maximum=1000)
    n_tries = _checks.whole(n_tries, "n_tries (initial-set tries)", minimum=1, maximum=1000)
    pool = Pool(source) if isinstance(source, Problem) else source
    if isinstance(pool, Pool):
        J = pool
    else:
        J = np.asarray(source, dtype=float)
        if shrink:
            raise OptcalError("pareto_front(shrink=True) needs the problem: pass a Problem or a Pool, "
                              "not bare Jacobian blocks")
    lo = exchange_design(J, n, None, "O3", n_tries=n_tries, rng=rng)
    best_lo, _ = max_o1_at_best_o3(J, n, start=lo.indices)
    hi = exchange_design(J, n, None, "O1", n_tries=n_tries, rng=rng)
    points = [{"O1_min": None, "O1": best_lo.o1, "O3": best_lo.o3, "indices": best_lo.indices.tolist()},
              {"O1_min": hi.o1, "O1": hi.o1, "O3": hi.o3, "indices": hi.indices.tolist()}]
    for o1s in np.linspace(best_lo.o1, hi.o1, n_points + 2)[1:-1]:
        r = exchange_design(J, n, float(o1s), "O3", n_tries=n_tries, rng=rng)
        if not r.feasible:
            continue
        pt = {"O1_min": float(o1s), "O1": r.o1, "O3": r.o3, "indices": r.indices.tolist()}
        points.append(pt)
    if shrink:
        for pt in points:
            sh = shrink_design(pool.problem, pool.Q[pt["indices"]], pt["O1_min"], K=K)
            if sh.lmin >= pt["O3"] ** 2:
                pt.update(O1=sh.o1, O3=sh.o3, Q=sh.Q.tolist())
    keep = non_dominated([(p["O1"], p["O3"]) for p in points])
    return sorted((points[i] for i in keep), key=lambda p: p["O1"])
