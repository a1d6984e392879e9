"""The set-shrinking method (paper Section 4.1 and step (4), eq. 30): off-grid refinement of a design.

Every joint angle θ_ij of the design gets a window
``[max(θ_j^min, θ_ij − Δθ/2^k), min(θ_j^max, θ_ij + Δθ/2^k)]`` with k = k_ij + 1 (Δθ the grid step of
joint j), rasterised in ten pieces (eleven values). Each round evaluates every angle with k_ij < K at
every value of its window and makes the single replacement that gives the highest O3 with O1 ≥ O1ˢ;
that angle's counter k_ij goes up by one. The rounds stop when every k_ij has reached K.

One deviation from the paper, for speed, which does not change the result of any round: when no
angle's window holds a strict improvement, the replacements the paper would make are no-ops, so all
remaining counters are raised together instead of one per round. Joint limits are respected by the
windows, so the result is always inside the limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..results import Result
from ._pool import information, logdet_threshold, o1_from_logdet, slogdet_pd

__all__ = ["ShrinkResult", "shrink_design"]


@dataclass(kw_only=True)
class ShrinkResult(Result):
    """Outcome of :func:`shrink_design` (a :class:`~optcal.results.Result`; ``nit`` = rounds):
    configurations Q (n, d) [rad], their λmin, log det, O1, O3, and the number of replacements made."""

    Q: np.ndarray
    lmin: float
    logdet: float
    o1: float
    o3: float
    replacements: int


def shrink_design(problem, Q0, o1_min=None, *, K=4, pieces=10, delta=None):
    """Refine the configurations ``Q0`` (n, d) [rad] by set shrinking; never returns a worse design.

    Parameters
    ----------
    problem : optcal.Problem
    Q0 : array-like, shape (n, d)       starting design [rad]
    o1_min : float or None              O1ˢ
    K : int                             window halvings per joint angle
    pieces : int                        each window is rasterised into this many pieces
    delta : array-like, shape (d,)      window widths Δθ [rad] (default: the grid steps)
    """
    jac = problem.model.jacobian_batch
    Q = np.array(Q0, dtype=float)
    n, d = Q.shape
    lims = problem.robot.limits
    delta = problem.steps if delta is None else np.broadcast_to(np.asarray(delta, dtype=float), (d,))
    J = jac(Q)
    m = J.shape[2]
    thr = logdet_threshold(o1_min, n, m)
    M = information(J)
    lm = float(np.linalg.eigvalsh(M)[0])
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
        Bi = np.matmul(np.swapaxes(J, 1, 2), J)  # (n, m, m), small
        base = M[None] - np.repeat(Bi[ii], P, axis=0)
        A = base + np.matmul(np.swapaxes(Jc, 1, 2), Jc)
        A = 0.5 * (A + np.swapaxes(A, 1, 2))
        lm_c = np.linalg.eigvalsh(A)[:, 0]
        ld_c = slogdet_pd(A)
        score = np.where(ld_c >= thr, lm_c, -np.inf)
        best = int(np.argmax(score))
        if score[best] > lm + 1e-12 * max(abs(lm), 1.0):
            a = best // P
            i, j = int(ii[a]), int(jj[a])
            Q[i, j] = values.ravel()[best]
            k[i, j] += 1
            replacements += 1
            J = jac(Q)
            M = information(J)
            lm = float(np.linalg.eigvalsh(M)[0])
        else:
            k[ii, jj] += 1
    ld = float(slogdet_pd(M))
    return ShrinkResult(Q=Q, lmin=lm, logdet=ld, o1=o1_from_logdet(ld, n, m), o3=float(np.sqrt(max(lm, 0.0))),
                        nit=rounds, replacements=replacements,
                        message=f"{replacements} replacements in {rounds} rounds (K = {K})")
