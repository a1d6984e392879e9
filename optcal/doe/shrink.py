"""The set-shrinking method (paper Section 4.1 and step (4), eq. 30): off-grid refinement of a design.

Every joint angle θ_ij of the design gets a window
``[max(θ_j^min, θ_ij − Δθ/2^k), min(θ_j^max, θ_ij + Δθ/2^k)]`` with k = k_ij + 1 (Δθ the grid step of
joint j), rasterised in ten pieces (eleven values). Each round evaluates every angle with k_ij < K at
every value of its window and makes the single replacement that gives the best value of the design's
criterion (O3 in the paper; D, A or V, :mod:`optcal.doe.criteria`, on σ-weighted rows when asked) with
O1 ≥ O1ˢ (the paper's O1, of the unweighted rows); that angle's counter k_ij goes up by one. The
rounds stop when every k_ij has reached K. With a distance-dependent σ (:class:`optcal.doe.RowWeights`
with ``sigma_pos_ppm`` > 0) every trial configuration is weighted by its own σ, from its measured point.

One deviation from the paper, for speed, which does not change the result of any round: when no
angle's window holds a strict improvement, the replacements the paper would make are no-ops, so all
remaining counters are raised together instead of one per round. Joint limits (the robot's, narrowed by
the cell's) are respected by the windows, so the result is always inside the limits.

Constraints: a replacement is a candidate only when the changed configuration meets the problem's cell
(:meth:`optcal.Cell.feasible`) and stays at least ``min_separation`` from every other configuration of the
design; the chosen replacement is checked for self-collision (:mod:`optcal.collision`, where available)
and skipped for the next best when it collides. The start must meet them (an exchange design from the
filtered pool does), so the result does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..conventions import wrap_differences
from ..results import Result
from ._pool import information, logdet_threshold, o1_from_logdet, slogdet_pd
from .criteria import apply_row_weights, make_criterion, row_weights_at

__all__ = ["ShrinkResult", "shrink_design"]


@dataclass(kw_only=True, repr=False)
class ShrinkResult(Result):
    """Outcome of :func:`shrink_design` (a :class:`~optcal.results.Result`; ``nit`` = rounds):
    configurations Q (n, d) [rad], their λmin, log det, O1, O3 (of the unweighted rows), the number of
    replacements made, and the criterion's ``value`` (:meth:`optcal.doe.Criterion.value` of the
    criterion's, possibly weighted, information matrix; larger is better)."""

    Q: np.ndarray
    lmin: float
    logdet: float
    o1: float
    o3: float
    replacements: int
    criterion: str = "O3"
    value: float = float("nan")


def _gain_tol(crit, value, M):
    """Least increase of the criterion that counts as an improvement (beyond round-off)."""
    if not np.isfinite(value):
        return 0.0
    if crit.name == "O3":
        return 1e-12 * max(abs(value), float(np.trace(M)) / M.shape[0])
    if crit.name == "D":
        return 1e-12 * max(abs(value), 1.0)
    return 1e-12 * abs(value)


def shrink_design(problem, Q0, o1_min=None, *, K=4, pieces=10, delta=None, criterion="O3", W=None,
                  row_weights=None, min_separation=0.0, progress=None):
    """Refine the configurations ``Q0`` (n, d) [rad] by set shrinking; never returns a worse design
    (by its criterion, with O1 ≥ O1ˢ kept).

    Parameters
    ----------
    problem : optcal.Problem
    Q0 : array-like, shape (n, d)       starting design [rad]
    o1_min : float or None              O1ˢ
    K : int                             window halvings per joint angle
    pieces : int                        each window is rasterised into this many pieces
    delta : array-like, shape (d,)      window widths Δθ [rad] (default: the grid steps)
    criterion : str or Criterion        "O3" (default), "D", "A", "V" (any case)
    W : ndarray, shape (m, m)           the V criterion's validation weight
    row_weights : array-like, shape (q,), or RowWeights, optional
        Factors of the Jacobian rows for the criterion (1/σ per row for σ weighting; a
        :class:`optcal.doe.RowWeights` weights each configuration by its own σ, distance-dependent); the
        O1 constraint always uses the unweighted rows.
    min_separation : float              smallest joint-space distance between two configurations [rad, m]
    progress : callable, optional       called after every round with the number of window counters k_ij
                                        raised in it (n·d·K in all), e.g. a tqdm bar's ``update``
    """
    from ..cell import TOL
    from ..collision import collision_free

    crit = make_criterion(criterion, W)
    jac = problem.model.jacobian_batch
    Q = np.array(Q0, dtype=float)
    n, d = Q.shape
    cell = getattr(problem, "cell", None)
    lims = problem.robot.limits if cell is None else cell.joint_limits(problem)
    sep = float(min_separation) * (1 + 1e-9)
    revolute = problem.robot.revolute   # the separation takes revolute joints modulo a turn
    delta = problem.steps if delta is None else np.broadcast_to(np.asarray(delta, dtype=float), (d,))
    J = jac(Q)
    m = J.shape[2]
    thr = logdet_threshold(o1_min, n, m)
    wr = row_weights
    weighted = lambda X, Qx: apply_row_weights(X, row_weights_at(wr, problem.model, Qx))  # noqa: E731
    M = information(J)
    Mw = information(weighted(J, Q))
    val = float(crit.value(Mw))
    k = np.zeros((n, d), dtype=int)
    rounds = replacements = 0
    offsets = np.linspace(-1.0, 1.0, pieces + 1)
    while (k < K).any():
        rounds += 1
        active = np.argwhere(k < K)
        ii, jj = active[:, 0], active[:, 1]
        half = delta[jj] / 2.0 ** (k[ii, jj] + 1)
        lo = np.maximum(lims[jj, 0], Q[ii, jj] - half)
        hi = np.minimum(lims[jj, 1], Q[ii, jj] + half)
        values = lo[:, None] + (hi - lo)[:, None] * (offsets[None, :] + 1.0) / 2.0  # (A, pieces+1)
        P = values.shape[1]
        Qc = np.repeat(Q[ii], P, axis=0)
        Qc[np.arange(Qc.shape[0]), np.repeat(jj, P)] = values.ravel()
        Jc = jac(Qc)
        Aw = _replaced(Mw, weighted(J, Q), weighted(Jc, Qc), ii, P)
        score = np.asarray(crit.value(Aw), dtype=float).reshape(-1)
        if np.isfinite(thr):
            A = Aw if wr is None else _replaced(M, J, Jc, ii, P)
            score = np.where(slogdet_pd(A) >= thr, score, -np.inf)
        if cell is not None:
            score[~cell.feasible(problem, Qc, tol=TOL / 10)] = -np.inf
        if sep > 0 and n > 1:
            owner = np.repeat(ii, P)
            dist = np.linalg.norm(wrap_differences(Qc[:, None, :] - Q[None, :, :], revolute), axis=2)   # (A·P, n)
            dist[np.arange(Qc.shape[0]), owner] = np.inf
            score[dist.min(axis=1) < sep] = -np.inf
        gain = val + _gain_tol(crit, val, Mw)
        best = int(np.argmax(score))
        while score[best] > gain:  # the best replacement that is free of self-collision
            free = collision_free(problem, Qc[best:best + 1])
            if free is None or free[0]:
                break
            score[best] = -np.inf
            best = int(np.argmax(score))
        if score[best] > gain:
            a = best // P
            i, j = int(ii[a]), int(jj[a])
            Q[i, j] = values.ravel()[best]
            k[i, j] += 1
            replacements += 1
            raised = 1
            J = jac(Q)
            M = information(J)
            Mw = information(weighted(J, Q))
            val = float(crit.value(Mw))
        else:
            k[ii, jj] += 1
            raised = ii.size
        if progress is not None:
            progress(raised)
    lm = float(np.linalg.eigvalsh(M)[0])
    ld = float(slogdet_pd(M))
    return ShrinkResult(Q=Q, lmin=lm, logdet=ld, o1=o1_from_logdet(ld, n, m), o3=float(np.sqrt(max(lm, 0.0))),
                        nit=rounds, replacements=replacements, criterion=crit.name, value=val,
                        message=f"{replacements} replacements in {rounds} rounds (K = {K})")


def _replaced(M, J, Jc, ii, P):
    """M − B_i + B_c for every candidate replacement c of configuration ii[a // P], shape (A·P, m, m)."""
    Bi = np.matmul(np.swapaxes(J, 1, 2), J)  # (n, m, m), small
    A = M[None] - np.repeat(Bi[ii], P, axis=0) + np.matmul(np.swapaxes(Jc, 1, 2), Jc)
    return 0.5 * (A + np.swapaxes(A, 1, 2))
