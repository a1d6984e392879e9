"""Initial sets and the modified DETMAX exchange on a candidate pool (paper Section 4, steps (2)–(3)).

Problem (28): maximise O3 of an n-point design from the pool subject to O1 ≥ O1ˢ. The exchange
alternates

- PoseAdded: the candidate outside the set that maximises the criterion of the (n+1)-set with
  O1(n+1) ≥ O1ˢ;
- PoseRemoved: the member of the (n+1)-set whose removal leaves the best criterion value with
  O1(n) ≥ O1ˢ (ties go to the configuration just added, so every completed exchange strictly improves
  the criterion);

until the removed configuration is the one just added. While the current set is below O1ˢ (a poor
initial set), or its information matrix is singular for the D, A and V criteria, the exchange maximises
log det M instead (a feasibility phase).

Criteria (:mod:`optcal.doe.criteria`, names in any case): ``"O3"`` (λmin, the paper), ``"D"`` (log det;
``"O1"`` is an alias: the classical DETMAX, the paper's control group), ``"A"`` (−tr M⁻¹) and ``"V"``
(−tr(W M⁻¹), the mean predicted end-effector position variance over validation configurations; needs
``W``). The O1 ≥ O1ˢ constraint is available with each.

Scoring is fast and exact:

- D, A, V over the whole pool, in chunks, by rank-q updates with q×q matrices only (determinant lemma,
  Sherman–Morrison–Woodbury: :func:`optcal.doe._pool.update_terms`); the same kernels give log det of
  every enlarged set for the O1 constraint. A singular M (a rank-deficient start; decided by whether its
  Cholesky factorisation succeeds) is scored against M + εI, ε = 1e-9·tr(M)/m;
- O3 of additions: the Rayleigh–Ritz bound λmin(M + B_c) ≤ λmin(V_pᵀ(M + B_c)V_p) on the p lowest
  eigenvectors of M sorts the candidates; an exact inertia test with q×q matrices
  (:func:`optcal.doe._pool.beats`) removes those that cannot reach the best value found so far;
  exact batched ``eigvalsh`` is evaluated in bound order only until the bound drops below the best
  exact value. Ties are broken by the smallest pool index, so the choice is exactly the brute-force
  choice (``prune=False`` gives brute force). The O1 constraint is checked (determinant lemma) only for
  the candidates that reach the exact evaluation.

Pools. ``J`` is an array of blocks (N, q, m) or a :class:`~optcal.doe.Pool`. A large pool may keep its
blocks in float32 (or recompute them on every pass; see :mod:`optcal.doe._pool`): every scan of the pool
then runs in float64 on converted chunks, the scores from rounded blocks are used with rigorous rounding
margins only (to rank and prune candidates), and every value that can decide a choice is computed from
exact float64 blocks recomputed through the compiled model. The choices are those of the float64 pool.

Screening (``screen``, for pools of 10⁵–10⁶ candidates and more): the tries run on a seeded random
sub-sample of ``screen`` candidates (its blocks exact float64 in memory); the best design found is then
the start of one exchange over the whole pool.

Separate constraint blocks. With ``J_o1`` the O1 ≥ O1ˢ constraint (and the feasibility phase) is evaluated
on those blocks instead of ``J``: a criterion on σ-weighted blocks (:func:`optcal.doe.weight_rows`) with
the paper's O1 of the unweighted ones. Without it both are the same blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import _checks
from ..conventions import wrap_differences
from ..errors import OptcalError
from ..results import Result
from . import _pool
from ._pool import (ArrayBlocks, _update_terms, add_lmin_exact, as_blocks, beats, information, logdet_threshold, o1_from_logdet,
                    pd_factor, rayleigh_ritz_upper, remove_scores, slogdet_pd)
from .criteria import make_criterion

__all__ = ["ExchangeResult", "best_addition", "best_removal", "initial_incremental", "initial_decreasing",
           "detmax", "exchange_design", "random_subset", "separated", "INIT_METHODS"]

INIT_METHODS = ("incremental", "decreasing", "random")

_REL_TIE = 1e-12  # D/A/V removal scores within this relative distance of the best count as ties (D: at least 1e-12)


@dataclass(kw_only=True, repr=False)
class ExchangeResult(Result):
    """An n-point design from the pool (a :class:`~optcal.results.Result`; ``nit`` counts completed exchanges,
    over all tries for :func:`exchange_design`; ``success`` is False when O1 ≥ O1ˢ is not met, status -3).

    Attributes
    ----------
    indices : ndarray of int, shape (n,)   pool indices, sorted
    lmin : float                           λmin(M) = O3²
    logdet : float                         log det M
    o1, o3 : float                         (these four of the O1 constraint's blocks ``J_o1`` when given)
    feasible : bool                        O1 ≥ O1ˢ
    evaluated : int                        exact eigenvalue evaluations of additions
    scored : int                           candidates scored by bounds / rank-q updates
    init : str                             initial-set method of the kept try
    tries : list of dict                   per-try summary
    criterion : str                        the criterion maximised ("O3", "D", "A", "V")
    value : float                          its score of M (λmin, log det, −tr M⁻¹ or −tr(W M⁻¹))
    screening : dict or None               with ``screen``: the sub-sample, its best design and the final
                                           exchange over the whole pool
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
    criterion: str = "O3"
    value: float = math.nan
    screening: dict | None = None


def _tol(M):
    return 1e-10 * max(float(np.trace(M)) / M.shape[0], 1e-300)


def _scan(src, fn, n_out=1):
    """Apply a per-candidate scoring function ``fn(start, stop, blocks)`` over the whole pool in chunks
    (bounded temporaries); concatenates its ``n_out`` outputs."""
    parts = [fn(s, e, Jc) for s, e, Jc in src.chunks()]
    if n_out == 1:
        return np.concatenate(parts) if parts else np.empty(0)
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(n_out))


def _factor(M):
    F = pd_factor(M, ridge=True)
    if F is None:
        raise OptcalError("the information matrix has non-finite entries")
    return F


def _logdets(F, J):
    """log det(M + B_c) for every candidate of ``J`` (array or pool) from a Factor of M (exact blocks)."""
    src = as_blocks(J)
    if src.rounding:
        return np.concatenate([_update_terms(F, src.exact(np.arange(s, min(s + 8192, src.size))), 1.0)[0]
                               for s in range(0, src.size, 8192)])
    return _scan(src, lambda s, e, Jc: _update_terms(F, Jc, 1.0)[0])


def _pool_logdets(M, J):
    """log det(M + B_c) for every candidate (determinant lemma; against M + εI when M is singular)."""
    return _logdets(_factor(M), J)


def _rounding_scale(src, F):
    """a_c / √‖J_c‖²_F: with ‖J_c − J̃_c‖_F ≤ u‖J_c‖_F, ‖Y_c − Ỹ_c‖_F ≤ u‖J_c‖_F‖L⁻¹‖ (plus float64 round-off)."""
    return (src.rounding + 1e-13) * float(np.linalg.norm(F.Linv))


def _largest(rest, bound, k):
    """Split the candidates ``rest`` into the ``k`` with the largest ``bound`` (any order) and the others."""
    if rest.size <= k:
        return rest, rest[:0]
    part = np.argpartition(-bound[rest], k - 1)
    return rest[part[:k]], rest[part[k:]]


def _logdet_upper(M, src):
    """Upper bounds on log det(M + B_c) for every candidate of a rounded source (rigorous margins)."""
    F = _factor(M)
    scale = _rounding_scale(src, F)
    d_crit = make_criterion("D")
    ld, _, mld, _ = _scan(src, lambda s, e, Jc: d_crit.add_scores_margin(M, Jc, scale * np.sqrt(src.norm2[s:e]),
                                                                         factor=F), 4)
    return ld + mld


def _best_scored(src, M, crit, mask, logdet_min, stats, feasible=None):
    """D, A, V: the best addition by rank-q scores over the pool (exact candidates decide, see module).

    ``feasible(idx)``, for rounded sources: a further exact test of the candidates evaluated exactly (the
    O1 constraint on separate blocks, whose rounded bounds already pruned ``mask``)."""
    F = _factor(M)
    N = src.size
    stats["scored"] = stats.get("scored", 0) + N
    constrained = np.isfinite(logdet_min)
    if not src.rounding:
        vals, ld = _scan(src, lambda s, e, Jc: crit.add_scores(M, Jc, factor=F), 2)
        ok = mask & np.isfinite(vals)
        if constrained:
            ok &= ld >= logdet_min
        if not np.any(ok):
            return None, -math.inf
        v = np.where(ok, vals, -np.inf)
        i = int(np.argmax(v))
        return i, float(v[i])
    scale = _rounding_scale(src, F)
    vals, ld, mv, mld = _scan(
        src, lambda s, e, Jc: crit.add_scores_margin(M, Jc, scale * np.sqrt(src.norm2[s:e]), factor=F), 4)
    ok = mask & np.isfinite(vals)
    if constrained:
        ok &= ld + mld >= logdet_min
    upper = vals + mv
    rest = np.flatnonzero(ok)
    best_i, best_v = None, -math.inf
    batch = 16
    while rest.size:
        if best_i is not None:
            rest = rest[upper[rest] >= best_v]
        chunk, rest = _largest(rest, upper, batch)
        batch = min(2 * batch, 4096)
        v, l = crit.add_scores(M, src.exact(chunk), factor=F)
        v = np.where(np.isfinite(v) & (l >= logdet_min), v, -np.inf)
        if feasible is not None:
            v = np.where(feasible(chunk), v, -np.inf)
        for i, x in zip(chunk.tolist(), v.tolist()):
            if x > best_v or (x == best_v and best_i is not None and i < best_i):
                best_i, best_v = i, x
    if best_i is None or not np.isfinite(best_v):
        return None, -math.inf
    return best_i, best_v


def best_addition(J, S, M, criterion="O3", logdet_min=-math.inf, *, W=None, prune=True, p=1, stats=None,
                  allowed=None, J_o1=None, M_o1=None):
    """The best candidate to add to the set ``S``.

    Parameters
    ----------
    J : ndarray (N, q, m) or Pool      pool Jacobian blocks
    S : array of int                   current set (pool indices)
    M : ndarray, shape (m, m)          its information matrix
    criterion : str or Criterion       ``"O3"``, ``"D"`` (alias ``"O1"``), ``"A"``, ``"V"`` (any case)
    logdet_min : float                 O1 constraint on the enlarged set, as a log det threshold
    W : ndarray, shape (m, m)          validation weight of criterion ``"V"``
    prune : bool                       O3 only: Rayleigh–Ritz bounds (False: exact λmin of every candidate)
    p : int                            Rayleigh–Ritz subspace dimension
    stats : dict, optional             counters ``evaluated`` and ``scored`` are added to it
    allowed : ndarray of bool (N,)     candidates that may be added (default all; e.g. those at least the
                                       minimum separation away from every member, :func:`separated`)
    J_o1, M_o1 : optional              blocks (N, q, m) (array or pool) and information matrix of ``S`` on
                                       which the O1 constraint is evaluated (default: ``J`` and ``M``)

    Returns
    -------
    (index, value) : the chosen pool index and the criterion's score of the enlarged set (λmin for O3,
    log det for D, −tr M⁻¹ for A, −tr(W M⁻¹) for V); (None, -inf) when no candidate meets the
    constraint. Ties go to the smallest pool index.
    """
    crit = make_criterion(criterion, W)
    src = as_blocks(J)
    N = src.size
    mask = np.ones(N, dtype=bool) if allowed is None else np.array(allowed, dtype=bool)
    mask[np.asarray(S, dtype=int)] = False
    stats = {} if stats is None else stats
    constrained = np.isfinite(logdet_min)
    if J_o1 is None:
        csrc, M_o1 = src, M
    else:
        csrc = as_blocks(J_o1)
        if M_o1 is None:
            M_o1 = information(csrc.exact(np.asarray(S, dtype=int)))
    separate = csrc is not src
    if crit.name != "O3":
        if separate and constrained:
            if src.rounding and csrc.rounding:
                # rounded O1 log dets with rigorous margins prune; the exactly evaluated candidates are
                # checked exactly (a float64 pool's choice, without recomputing every block)
                mask &= _logdet_upper(M_o1, csrc) >= logdet_min
                F_o1 = _factor(M_o1)
                exact_ok = lambda idx: _update_terms(F_o1, csrc.exact(idx), 1.0)[0] >= logdet_min  # noqa: E731
                return _best_scored(src, M, crit, mask, -math.inf, stats, feasible=exact_ok)
            mask &= _pool_logdets(M_o1, csrc) >= logdet_min
            return _best_scored(src, M, crit, mask, -math.inf, stats)
        return _best_scored(src, M, crit, mask, logdet_min, stats)
    if constrained and not prune:
        mask &= _pool_logdets(M_o1, csrc) >= logdet_min
        stats["scored"] = stats.get("scored", 0) + N
    cand = np.flatnonzero(mask)
    if cand.size == 0:
        return None, -math.inf
    if not prune:
        vals = np.concatenate([add_lmin_exact(M, src.exact(cand[s:s + 8192])) for s in range(0, cand.size, 8192)])
        stats["evaluated"] = stats.get("evaluated", 0) + cand.size
        k = int(np.argmax(vals))  # first maximum = smallest index (cand is sorted)
        return int(cand[k]), float(vals[k])
    # Pruned search. The O1 constraint is checked lazily (determinant lemma) only for the candidates
    # that reach the exact evaluation; infeasible ones are skipped, so the result is the brute-force one.
    if constrained:
        F = _factor(M_o1)
        feasible_of = lambda idx: _update_terms(F, csrc.exact(idx), 1.0)[0] >= logdet_min  # noqa: E731
    else:
        feasible_of = None
    eig = np.linalg.eigh(M)
    ub = _scan(src, lambda s, e, Jc: rayleigh_ritz_upper(M, Jc, p=p, eig=eig))
    if src.rounding:  # |λ(M + B_c) − λ(M + B̃_c)| ≤ ‖B_c − B̃_c‖₂: the bounds stay bounds
        ub += src.margins()
    stats["scored"] = stats.get("scored", 0) + N
    # Candidates are evaluated exactly in batches of the largest bounds (16, 32, ... 4096); after each
    # batch those whose bound is below the best exact value (less a tolerance) are dropped, and, when many
    # remain, those that the inertia test shows cannot reach it. The order of evaluation does not change
    # the result: every candidate that could beat or tie the best is evaluated.
    tol = _tol(M)
    best_i, best_v = None, -math.inf
    batch = 16
    filtered_at = None
    step = _pool._CHUNK
    rest = cand
    while rest.size:
        if best_i is not None:
            rest = rest[ub[rest] >= best_v - tol]
            if rest.size > 256 and filtered_at != best_v:
                filtered_at = best_v
                # Many survivors of the bound: keep only those that provably reach best_v − δ (inertia
                # test, q×q), so ties with best_v are still evaluated exactly below.
                beta = best_v - max(1e-7 * abs(best_v), tol)
                if src.rounding:  # rounded blocks: λ̃ > β − margin whenever λ > β
                    beta -= float(np.max(src.margins()[rest]))
                if not np.any(np.isclose(eig[0], beta, rtol=1e-9, atol=0)):
                    keep = np.concatenate([beats(M, src.stored(rest[s:s + step]), beta, eig)
                                           for s in range(0, rest.size, step)])
                    stats["scored"] = stats.get("scored", 0) + rest.size
                    rest = rest[keep]
                    continue
        chunk, rest = _largest(rest, ub, batch)
        batch = min(2 * batch, 4096)
        if feasible_of is not None:
            chunk = chunk[feasible_of(chunk)]
            if chunk.size == 0:
                continue
        vals = add_lmin_exact(M, src.exact(chunk))
        stats["evaluated"] = stats.get("evaluated", 0) + chunk.size
        for i, v in zip(chunk.tolist(), vals.tolist()):
            if v > best_v or (v == best_v and i < best_i):
                best_i, best_v = i, v
    return best_i, best_v


def _removal(J, S1, M1, crit, logdet_min, prefer, J_o1=None, M1_o1=None):
    src = as_blocks(J)
    S1 = np.asarray(S1, dtype=int)
    JS = src.exact(S1)
    if crit.name == "O3":
        lm, ld = remove_scores(M1, JS)
        score = lm.copy()
    else:
        score, ld = crit.remove_scores(M1, JS, factor=_factor(M1))
        score = score.copy()
        lm = None
    if J_o1 is not None and as_blocks(J_o1) is not src and np.isfinite(logdet_min):
        JS_o1 = as_blocks(J_o1).exact(S1)
        M1_o1 = information(JS_o1) if M1_o1 is None else M1_o1
        ld = remove_scores(M1_o1, JS_o1)[1]
    score[~np.isfinite(score)] = -np.inf
    score[ld < logdet_min] = -np.inf
    best = score.max()
    if not np.isfinite(best):
        return None, None, None, -math.inf, -math.inf
    if crit.name == "O3":
        ties = S1[score == best]
    else:  # scores from rank-q updates: equal within round-off counts as a tie (relative for the traces,
        # whose scale follows the rows' weighting; log det is additive, so at least 1e-12 absolute)
        scale = max(1.0, abs(best)) if crit.name == "D" else abs(best)
        ties = S1[score >= best - _REL_TIE * scale]
    i = int(prefer) if prefer is not None and prefer in ties else int(ties.min())
    k = int(np.flatnonzero(S1 == i)[0])
    if lm is None:
        A = M1 - JS[k].T @ JS[k]
        lm_k = float(np.linalg.eigvalsh(0.5 * (A + A.T))[0])
    else:
        lm_k = float(lm[k])
    return i, k, float(score[k]), lm_k, float(ld[k])


def best_removal(J, S1, M1, criterion="O3", logdet_min=-math.inf, prefer=None, *, W=None, J_o1=None):
    """The member of ``S1`` whose removal leaves the best set.

    Returns ``(index, lmin, logdet)`` of the set after removal. Among equal scores the configuration
    ``prefer`` (the one just added) is removed first, then the smallest index (for D, A and V, scores
    within a relative 1e-12 of the best count as equal). Members whose removal would violate
    ``logdet_min`` (evaluated on ``J_o1`` when given) are skipped; ``(None, -inf, -inf)`` when every
    removal does.
    """
    crit = make_criterion(criterion, W)
    i, _, _, lm, ld = _removal(J, S1, M1, crit, logdet_min, prefer, J_o1)
    return i, lm, ld


def _random_start(method, N, n, rng, n_start, n_start_decreasing):
    """The random part of a try's initial set (its only random draw): candidates drawn from the pool of N."""
    if method == "incremental":
        return rng.choice(N, size=min(n_start, n), replace=False)
    if method == "decreasing":
        return np.sort(rng.choice(N, size=min(max(n_start_decreasing, n), N), replace=False))
    return np.sort(rng.choice(N, size=n, replace=False))


def separated(Q, S, delta, revolute=None):
    """Candidates (rows of Q, (N, d)) at least ``delta`` [rad, m] from every member of ``S``: bool (N,).

    The joints marked in ``revolute`` (bool (d,)) count modulo a turn (q and q + 2π are one pose)."""
    ok = np.ones(Q.shape[0], dtype=bool)
    for i in np.asarray(S, dtype=int):
        D = _differences(Q, Q[i], revolute)
        ok &= np.einsum("kj,kj->k", D, D) >= delta * delta * (1 - 1e-9)
    return ok


def _differences(Q, q, revolute):
    """Q - q, with the ``revolute`` joints' differences modulo a turn, into [-π, π] (None: none)."""
    D = Q - q
    if revolute is None or not np.any(revolute):
        return D
    return wrap_differences(D, revolute)


class _SeparationMask:
    """The candidates at least delta from every member of a changing set (:func:`separated` of that set),
    kept up to date as configurations enter and leave it.

    Per candidate, the count of members closer than delta; a configuration entering the set adds one to the
    candidates near it (one distance pass over the pool), one leaving takes it off again (its near
    candidates are kept from its entry). The same distances and threshold as :func:`separated`, so the same
    mask, at one pass per change instead of one per member and call. ``separation`` None: every candidate.
    """

    def __init__(self, separation, S=()):
        self.off = separation is None
        if self.off:
            return
        self.Q, delta, self.revolute = _unpack(separation)
        self.revolute = None if self.revolute is None else np.asarray(self.revolute, dtype=bool)
        self.thr = delta * delta * (1 - 1e-9)
        self.count = np.zeros(self.Q.shape[0], dtype=np.int32)
        self._near = {}
        for i in np.asarray(S, dtype=int).tolist():
            self.add(i)

    def _nearby(self, i):
        # a candidate within delta is within delta in its first joint: that one column first, then the
        # distances of the few left exactly as :func:`separated` computes them
        q = self.Q[i]
        d0 = _differences(self.Q[:, :1], q[:1], None if self.revolute is None else self.revolute[:1])[:, 0]
        near = np.flatnonzero(~(d0 * d0 >= self.thr))
        D = _differences(self.Q[near], q, self.revolute)
        return near[~(np.einsum("kj,kj->k", D, D) >= self.thr)]

    def add(self, i):
        """Configuration ``i`` (pool index) enters the set."""
        if self.off:
            return
        near = self._near.get(i)
        if near is None:
            near = self._near[i] = self._nearby(i)
        self.count[near] += 1

    def remove(self, i):
        """Configuration ``i`` leaves the set (it was added before)."""
        if self.off:
            return
        self.count[self._near[i]] -= 1

    @property
    def allowed(self):
        """bool (N,): the candidates at least delta from every member (None without a separation)."""
        return None if self.off else self.count == 0


def _unpack(separation):
    """``(Q, delta, revolute)`` of a ``separation`` given as ``(Q, delta)`` or ``(Q, delta, revolute)``."""
    Q, delta, *rest = separation
    return Q, delta, (rest[0] if rest else None)


def _spread(J, S, n, separation):
    """The set S with members closer than the minimum separation replaced (greedy O1 additions), n kept.

    ``separation = (Q, delta)`` (pool configurations (N, d), minimum separation [rad, m]) or None (S as it is).
    """
    if separation is None:
        return S
    Q, delta, revolute = _unpack(separation)
    kept = []
    for i in np.asarray(S, dtype=int):   # keep the members that are far enough from those kept before them
        if all(np.sum(_differences(Q[i], Q[k], revolute) ** 2) >= delta * delta * (1 - 1e-9) for k in kept):
            kept.append(int(i))
    crit = make_criterion("D")
    mask = _SeparationMask(separation, kept)
    while len(kept) < n:
        i, _ = best_addition(J, kept, information(as_blocks(J).exact(np.array(kept, dtype=int))), crit,
                             allowed=mask.allowed)
        if i is None:
            raise OptcalError(f"no {n} candidates of the pool are {delta:.3g} apart (the minimum separation)")
        kept.append(i)
        mask.add(i)
    return np.sort(np.array(kept, dtype=int))


def _complete_incremental(J, n, start, separation=None):
    src = as_blocks(J)
    S = list(_spread(src, start, len(start), separation))
    M = information(src.exact(np.array(S, dtype=int)))
    crit = make_criterion("D")
    mask = _SeparationMask(separation, S)
    gains = None
    while len(S) < n:
        if src.rounding:
            i, _ = best_addition(src, S, M, crit, allowed=mask.allowed)
        else:
            i, gains = _greedy_addition(src, S, M, mask.allowed, gains)
        if i is None:
            raise OptcalError(f"no {n} candidates of the pool are {separation[1]:.3g} apart (the minimum separation)")
        S.append(i)
        mask.add(i)
        Ji = src.exact([i])[0]
        M = M + Ji.T @ Ji
    return np.sort(np.array(S, dtype=int))


def _greedy_addition(src, S, M, allowed, gains):
    """:func:`best_addition` of criterion D without constraint (float64 blocks), lazily: ``(index, gains)``.

    ``gains`` (N,): log det(M' + B_c) − log det M' of an earlier, smaller set M' ⪯ M of this greedy
    construction (None: none yet), computed without a ridge. log det is concave, so these stale gains bound
    the present ones from above: the candidates are evaluated exactly in decreasing stale gain, in growing
    batches, until the next bound is below the best value found (less a margin for round-off); a candidate
    that could tie or beat it is always evaluated. The scores are those of the full pass bit for bit (same
    kernel, per candidate), so the choice is :func:`best_addition`'s, smallest index among equal scores.
    Returns the updated gains (None when M needed a ridge: the next step then makes a full pass).
    """
    F = _factor(M)
    mask = np.ones(src.size, dtype=bool) if allowed is None else np.array(allowed, dtype=bool)
    mask[np.asarray(S, dtype=int)] = False
    if gains is None or F.ridge > 0:
        vals = _scan(src, lambda s, e, Jc: _update_terms(F, Jc, 1.0)[0])
        ok = mask & np.isfinite(vals)
        if not np.any(ok):
            return None, None
        i = int(np.argmax(np.where(ok, vals, -np.inf)))
        return i, (np.where(np.isfinite(vals), vals - F.logdet, np.inf) if F.ridge == 0 else None)
    cand = np.flatnonzero(mask)
    order = cand[np.argsort(-gains[cand], kind="stable")]
    best_i, best_v = None, -math.inf
    pos, batch = 0, 256
    while pos < order.size:
        if best_i is not None and gains[order[pos]] + F.logdet < best_v - 1e-9 * max(1.0, abs(best_v)):
            break
        chunk = np.sort(order[pos:pos + batch])
        pos, batch = pos + batch, min(2 * batch, 65536)
        v = np.concatenate([_update_terms(F, src.exact(chunk[k:k + _pool._CHUNK]), 1.0)[0]
                            for k in range(0, chunk.size, _pool._CHUNK)])
        gains[chunk] = np.where(np.isfinite(v), v - F.logdet, np.inf)
        for i, x in zip(chunk.tolist(), v.tolist()):
            if math.isfinite(x) and (x > best_v or (x == best_v and i < best_i)):
                best_i, best_v = i, x
    return best_i, gains


def initial_incremental(J, n, rng, n_start):
    """The incremental method: ``n_start`` random candidates, then greedily the one maximising O1, up to n."""
    return _complete_incremental(J, n, _random_start("incremental", as_blocks(J).size, n, rng, n_start, None))


def initial_decreasing(J, n, rng, n_start):
    """The decreasing method: ``n_start`` random candidates, then remove the one costing least O1, down to n."""
    return _complete_decreasing(J, n, _random_start("decreasing", as_blocks(J).size, n, rng, None, n_start))


def _complete_decreasing(J, n, S):
    src = as_blocks(J)
    crit = make_criterion("D")
    while S.size > n:
        M = information(src.exact(S))
        i, _, _ = best_removal(src, S, M, crit)
        if i is None:  # singular big set: drop the last one
            i = int(S[-1])
        S = S[S != i]
    return S


def _summary(J, S, logdet_n, crit=None, J_o1=None):
    """(M, λmin, log det, O1, O3, feasible, criterion value); the indices from ``J_o1`` when given."""
    src = as_blocks(J)
    S = np.asarray(S, dtype=int)
    M = information(src.exact(S))
    value = math.nan if crit is None else float(crit.value(M))
    if J_o1 is not None and as_blocks(J_o1) is not src:
        M = information(as_blocks(J_o1).exact(S))
    lm = float(np.linalg.eigvalsh(M)[0])
    ld = float(slogdet_pd(M))
    n, m = len(S), src.m
    return M, lm, ld, o1_from_logdet(ld, n, m), math.sqrt(max(lm, 0.0)), ld >= logdet_n, value


def _feasible(M, thr, crit, M_o1=None):
    """Is the set feasible for the criterion's phase: log det M_o1 ≥ thr (and M ≻ 0 for D, A, V)?"""
    sep = M_o1 is not None and M_o1 is not M
    if crit.name == "O3":
        return float(slogdet_pd(M_o1 if sep else M)) >= thr
    F = pd_factor(M, ridge=False)
    if F is None:
        return False
    if not sep:
        return F.logdet >= thr
    return not np.isfinite(thr) or float(slogdet_pd(M_o1)) >= thr


def detmax(J, S0, o1_min=None, criterion="O3", *, W=None, prune=True, p=1, max_iter=1000, J_o1=None,
           separation=None):
    """Run the exchange from the initial set ``S0`` (pool indices) to convergence.

    ``J`` is an array of blocks (N, q, m) or a Pool; ``criterion`` and ``W`` as in :func:`best_addition`;
    ``o1_min`` (O1ˢ, None or 0 for none) constrains every criterion, evaluated on ``J_o1`` (same kinds as
    ``J``) when given (else on ``J``), as is the feasibility phase; ``separation = (Q, delta)`` (pool
    configurations (N, d), minimum separation [rad, m]): a candidate closer than delta to a member is never
    added. Returns an :class:`ExchangeResult` (its O1, O3, λmin and log det from ``J_o1`` when given). See
    the module docstring for the rules.
    """
    crit = make_criterion(criterion, W)
    d_crit = make_criterion("D")
    src = as_blocks(J)
    S = np.sort(np.asarray(S0, dtype=int))
    n, m = S.size, src.m
    thr_n, thr_n1 = logdet_threshold(o1_min, n, m), logdet_threshold(o1_min, n + 1, m)
    csrc = src if J_o1 is None else as_blocks(J_o1)
    sep = csrc is not src
    stats = {"evaluated": 0, "scored": 0}
    iterations = 0
    M = information(src.exact(S))
    Mc = information(csrc.exact(S)) if sep else M
    mask = _SeparationMask(separation, S)
    for _ in range(max_iter):
        feasible = _feasible(M, thr_n, crit, Mc)
        allowed = mask.allowed
        if feasible:
            a, _ = best_addition(src, S, M, crit, thr_n1, prune=prune, p=p, stats=stats, allowed=allowed,
                                 J_o1=csrc if sep else None, M_o1=Mc if sep else None)
        else:  # feasibility phase: maximise log det of the constraint's blocks
            a, _ = best_addition(csrc, S, Mc, d_crit, -math.inf, prune=prune, p=p, stats=stats, allowed=allowed)
        if a is None:
            break
        S1 = np.sort(np.append(S, a))
        Ja = src.exact([a])[0]
        M1 = M + Ja.T @ Ja
        if sep:
            Jca = csrc.exact([a])[0]
            Mc1 = Mc + Jca.T @ Jca
        else:
            Mc1 = M1
        if feasible:
            r, _, _, _, _ = _removal(src, S1, M1, crit, thr_n, a, csrc if sep else None, Mc1 if sep else None)
        else:
            r, _, _, _, _ = _removal(csrc, S1, Mc1, d_crit, -math.inf, a)
        if r is None or r == a:
            break  # converged (or, in the feasibility phase, O1ˢ not reached from this start)
        S = S1[S1 != r]
        mask.add(a)
        mask.remove(r)
        M = information(src.exact(S))
        Mc = information(csrc.exact(S)) if sep else M
        iterations += 1
    _, lm, ld, o1, o3, ok, value = _summary(src, S, thr_n, crit, csrc if sep else None)
    return _result(S, lm, ld, o1, o3, ok, nit=iterations, evaluated=stats["evaluated"], scored=stats["scored"],
                   criterion=crit.name, value=value)


def _result(S, lm, ld, o1, o3, feasible, **extra):
    feasible = bool(feasible)
    message = "O1 >= O1_min met" if feasible else "O1_min not met"
    return ExchangeResult(indices=S, lmin=lm, logdet=ld, o1=o1, o3=o3, feasible=feasible, success=feasible,
                          status=0 if feasible else -3, message=message, **extra)


def _better(a, b):
    if b is None:
        return True
    if a.feasible != b.feasible:
        return a.feasible
    if not a.feasible:
        return a.logdet > b.logdet
    if a.criterion == "D":
        return (a.value, a.lmin) > (b.value, b.lmin)
    return (a.value, a.logdet) > (b.value, b.logdet)  # O3: value = λmin of the criterion's blocks


def _whole(value, what, lo=1):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise OptcalError(f"{what} must be a whole number, got {value!r}")
    if value < lo:
        raise OptcalError(f"{what} must be at least {lo}, got {value}")
    return int(value)


def check_o1_min(o1_min):
    """O1ˢ as a float (None stays None); OptcalError unless finite and ≥ 0."""
    if o1_min is None:
        return None
    try:
        value = float(o1_min)
    except (TypeError, ValueError):
        raise OptcalError(f"O1_min must be a number, got {o1_min!r}") from None
    if not math.isfinite(value) or value < 0:
        raise OptcalError(f"O1_min must be a finite number >= 0, got {o1_min!r}")
    return value


def _one_try(J, n, o1_min, criterion, W, method, start, prune, p, J_o1=None, separation=None):
    """One try (the unit sent to an executor): the initial set completed from its random ``start`` by
    ``method`` (on the O1 constraint's blocks ``J_o1`` when given), then the exchange. Deterministic: the
    try's random draw happened before (in try order). ``separation = (Q, delta)``: the initial set is
    spread and the exchange keeps members delta apart."""
    Jc = J if J_o1 is None else J_o1
    if method == "incremental":
        S0 = _complete_incremental(Jc, n, start, separation)
    elif method == "decreasing":
        S0 = _spread(Jc, _complete_decreasing(Jc, n, start), n, separation)
    else:
        S0 = _spread(Jc, start, n, separation)
    res = detmax(J, S0, o1_min, criterion, W=W, prune=prune, p=p, J_o1=J_o1, separation=separation)
    res.init = method
    return res


def _share(executor, J):
    """What to send with every try: J itself, or for a Dask executor a future of one copy scattered to every
    worker (Dask hands each task the worker's copy)."""
    client = getattr(executor, "_client", None)  # distributed.cfexecutor.ClientExecutor
    if client is None or not hasattr(client, "scatter"):
        return J, None
    future = client.scatter(J, broadcast=True, hash=False)
    return future, future


def exchange_design(J, n, o1_min=None, criterion="O3", *, W=None, n_tries=6, init=("incremental", "decreasing"),
                    n_start=None, n_start_decreasing=None, rng=None, prune=True, p=1, progress=None,
                    executor=None, J_o1=None, separation=None, screen=None):
    """Several tries of initial set + exchange; the best result is kept.

    A try's only random choice is the random start of its initial set; these are drawn here, in try
    order, from ``rng``, and the rest of each try (completing the initial set, the exchange) is
    deterministic, so the tries can run in parallel (``executor``) and give the result of this process.

    Parameters
    ----------
    J : ndarray (N, q, m) or Pool       pool Jacobian blocks (weighted by σ if the design is to be)
    n : int                             design size
    o1_min : float or None              O1ˢ: the constraint O1 ≥ O1ˢ (None or 0: none), with any criterion
    criterion : str                     ``"O3"`` (default), ``"D"`` (alias ``"O1"``), ``"A"``, ``"V"``; any case
    W : ndarray, shape (m, m)           validation weight for ``"V"`` (:func:`optcal.doe.validation_weight`)
    n_tries : int                       tries (≥ 1); they cycle through ``init``
    init : sequence of {"incremental", "decreasing", "random"}
    n_start : int                       random start of the incremental method (default: rows ≥ m)
    n_start_decreasing : int            random start of the decreasing method (default max(3n, 50))
    rng : int, Generator or None
    progress : callable, optional       called once per try (as each finishes)
    executor : concurrent.futures.Executor or distributed.Client, optional
        Run the tries there (a process pool, a Dask client or its ``get_executor()``); same result as
        serial. With Dask, ``J`` is scattered to every worker once; with other executors it is pickled
        with every try. The tries' blocks must be an array in memory (a float64 pool, or a screening
        sub-sample).
    J_o1 : like ``J``, optional         blocks on which O1 ≥ O1ˢ is evaluated (and the initial sets are
                                        built), e.g. the unweighted blocks of a σ-weighted criterion;
                                        default ``J``
    separation : (Q, delta[, revolute]), optional
                                        pool configurations (N, d) and the minimum separation [rad, m] of the
                                        design's configurations (None: distinct pool indices only); the
                                        joints marked in ``revolute`` (bool (d,)) count modulo a turn
    screen : int, optional              pools larger than this: the tries run on a seeded random sub-sample
                                        of ``screen`` candidates, then one exchange over the whole pool
                                        starts from the best design found (``result.screening`` says so)

    Raises
    ------
    OptcalError
        Unknown criterion (the message lists the valid names), ``"V"`` without ``W``, a bad n, n_tries,
        O1ˢ, ``screen`` or initial-set method.
    """
    crit = make_criterion(criterion, W)
    src = as_blocks(J)
    N, q, m = src.shape
    csrc = None
    if J_o1 is not None:
        csrc = as_blocks(J_o1)
        if csrc.shape != src.shape:
            raise OptcalError(f"the O1 constraint's blocks must have the shape of J {src.shape}, got {csrc.shape}")
    if crit.name == "V" and crit.W.shape != (m, m):
        raise OptcalError(f"the V criterion's weight W must have shape ({m}, {m}), got {crit.W.shape}")
    n = _whole(n, "n (the number of configurations)")
    if n > N:
        raise OptcalError(f"n = {n} is larger than the candidate pool ({N} configurations)")
    n_tries = _whole(n_tries, "n_tries (the number of initial sets)")
    o1_min = check_o1_min(o1_min)
    init = (init,) if isinstance(init, str) else tuple(init)
    if not init:
        raise OptcalError("init must name at least one initial-set method")
    for method in init:
        if method not in INIT_METHODS:
            raise OptcalError(f"unknown initial-set method {method!r}; expected one of {', '.join(INIT_METHODS)}")
    if screen is not None:
        screen = _whole(screen, "screen (the sub-sample size)")
        if screen < max(n, 2 * m):
            raise OptcalError(f"screen = {screen} is too small a sub-sample for n = {n} and m = {m}")
    rng = np.random.default_rng(rng)
    n_start = n_start or max(1, math.ceil(m / q))
    n_start_decreasing = n_start_decreasing or max(3 * n, 50)
    screening = None
    if screen is not None and screen < N:
        sub = np.sort(rng.choice(N, size=screen, replace=False))
        work = src.subset(sub)
        work_o1 = None if csrc is None else csrc.subset(sub)
        work_separation = None if separation is None else (np.asarray(separation[0])[sub], *separation[1:])
    else:
        sub, work, work_o1, work_separation = None, src, csrc, separation
    methods = [init[t % len(init)] for t in range(n_tries)]
    starts = [_random_start(method, work.size, n, rng, n_start, n_start_decreasing) for method in methods]
    executor = _checks.executor(executor)
    if executor is None:
        results = []
        for method, start in zip(methods, starts):
            results.append(_one_try(work, n, o1_min, crit, None, method, start, prune, p, work_o1, work_separation))
            if progress is not None:
                progress()
    else:
        import concurrent.futures

        if not isinstance(work, ArrayBlocks) or (work_o1 is not None and not isinstance(work_o1, ArrayBlocks)):
            raise OptcalError("parallel tries (executor) need the pool's Jacobian blocks in memory in float64; this "
                              f"pool of {N} candidates keeps them in {getattr(J, 'storage', 'another form')}: run "
                              "without an executor, or screen it (screen=...) so that the tries run on a sub-sample")
        shared, handle = _share(executor, work.array)
        shared_o1, handle_o1 = (None, None) if work_o1 is None else _share(executor, work_o1.array)
        W_arg = crit.W if crit.name == "V" else None
        futures = [executor.submit(_one_try, shared, n, o1_min, crit.name, W_arg, method, start, prune, p,
                                   shared_o1, work_separation)
                   for method, start in zip(methods, starts)]
        try:
            for _ in concurrent.futures.as_completed(futures):
                if progress is not None:
                    progress()
            results = [f.result() for f in futures]
        finally:
            for f in futures:
                f.cancel()
            for h in (handle, handle_o1):
                if h is not None:
                    h.release()
    best, tries, total = None, [], {"nit": 0, "evaluated": 0, "scored": 0}
    for method, res in zip(methods, results):
        for k in total:
            total[k] += getattr(res, k)
        tries.append({"init": method, "O1": res.o1, "O3": res.o3, "feasible": res.feasible,
                      "iterations": res.nit, "value": res.value})
        if _better(res, best):
            best = res
    if sub is not None:
        start = sub[best.indices]
        final = detmax(src, start, o1_min, crit, prune=prune, p=p, J_o1=csrc, separation=separation)
        final.init = best.init
        screening = {"pool": N, "subsample": int(screen), "tries_on_subsample": n_tries,
                     "subsample_best": {"O1": best.o1, "O3": best.o3, "value": best.value,
                                        "feasible": best.feasible, "pool_indices": start.tolist()},
                     "full_pool_exchanges": final.nit,
                     "rule": (f"{n_tries} tries on a seeded random sub-sample of {screen} of the {N} candidates, "
                              "then one exchange over the whole pool from the best design found")}
        for k in total:
            total[k] += getattr(final, k)
        best = final  # the exchange only improves its start
    best.tries = tries
    best.nit, best.evaluated, best.scored = total["nit"], total["evaluated"], total["scored"]
    best.screening = screening
    return best


def random_subset(J, n, o1_min=None, rng=None, separation=None):
    """A random n-point design from the pool (the paper's random control group); with ``separation = (Q, delta)``
    the candidates are drawn in random order and kept when at least delta from those kept."""
    src = as_blocks(J)
    N, _, m = src.shape
    rng = np.random.default_rng(rng)
    if separation is None:
        S = np.sort(rng.choice(N, size=n, replace=False))
    else:
        Q, delta, revolute = _unpack(separation)
        kept = []
        for i in rng.permutation(N):
            if all(np.sum(_differences(Q[i], Q[k], revolute) ** 2) >= delta * delta * (1 - 1e-9) for k in kept):
                kept.append(int(i))
                if len(kept) == n:
                    break
        if len(kept) < n:
            raise OptcalError(f"no {n} candidates of the pool are {delta:.3g} apart (the minimum separation)")
        S = np.sort(np.array(kept, dtype=int))
    _, lm, ld, o1, o3, ok, _ = _summary(src, S, logdet_threshold(o1_min, n, m))
    return _result(S, lm, ld, o1, o3, ok, init="random")
