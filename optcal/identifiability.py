"""Identifiability analysis: which kinematic parameters are redundant.

The identification Jacobian is stacked at many seeded random configurations inside the joint limits,
each column is scaled to unit norm (lengths and angles have different units, so scaling first makes
the tolerance meaningful), and the rank is found by QR with column pivoting, counting the diagonal
entries of R above ``rtol · |R₁₁|``. A maximal identifiable subset is then chosen greedily in a fixed
preference order (the problem's declared parameters first, then the model order): a parameter is
kept when it raises the rank of the kept columns. That order is the deterministic tie-break: between
parameters that are redundant with each other, the earlier one stays.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .errors import OptcalError
from .kinematics import KinematicModel

__all__ = ["IdentifiabilityResult", "analyse_identifiability", "identifiability_report"]


@dataclass(frozen=True)
class IdentifiabilityResult:
    """Outcome of an identifiability analysis.

    Attributes
    ----------
    parameters : tuple of str      the parameters analysed
    rank : int                     numerical rank of their stacked Jacobian
    identifiable : tuple of str    a maximal identifiable subset (``rank`` names)
    redundant : tuple of str       the rest
    singular_values : ndarray      of the column-scaled stacked Jacobian, descending
    """

    parameters: tuple
    rank: int
    identifiable: tuple
    redundant: tuple
    singular_values: np.ndarray

    @property
    def count(self):
        return len(self.parameters)

    @property
    def full_rank(self):
        return self.rank == len(self.parameters)


@functools.lru_cache(maxsize=32)
def _model(robot, names, measurement):
    return KinematicModel(robot, names, measurement)


def _random_configurations(robot, n, rng):
    lims = robot.limits
    return rng.uniform(lims[:, 0], lims[:, 1], size=(n, robot.n_joints))


def _rank(A, rtol):
    if A.shape[1] == 0:
        return 0
    R = scipy.linalg.qr(A, mode="r", pivoting=True)[0]
    diag = np.abs(np.diag(R))
    return int(np.sum(diag > rtol * diag[0])) if diag[0] > 0 else 0


def analyse_identifiability(robot, parameters=None, measurement="pose", *, prefer=(), n_configurations=200,
                            rtol=1e-8, rng=0):
    """Rank and redundant parameters of ``parameters`` (default: all of the robot's).

    Parameters
    ----------
    robot : Robot
    parameters : sequence of str, optional
    measurement : {"pose", "position"}
    prefer : sequence of str
        Parameters to keep first when choosing the identifiable subset.
    n_configurations : int
        Random configurations the Jacobian is stacked over.
    rtol : float
        Relative tolerance on the pivoted-QR diagonal of the column-scaled Jacobian.
    rng : int, numpy.random.Generator or None
        Seed of the random configurations (same seed, same answer).
    """
    names = robot.parameter_names if parameters is None else tuple(parameters)
    rng = np.random.default_rng(rng)
    model = _model(robot, names, measurement)
    q = _random_configurations(robot, n_configurations, rng)
    X = model.stacked_jacobian(q)
    norms = np.linalg.norm(X, axis=0)
    zero = norms <= 1e-12 * max(norms.max(), 1.0)
    Xs = X / np.where(zero, 1.0, norms)
    Xs[:, zero] = 0.0
    # Xs = Q·R with orthonormal Q: R has the same column dependencies and singular values, and is
    # small (m x m), so the rank tests below run on it.
    Xs = scipy.linalg.qr(Xs, mode="r")[0][: Xs.shape[1]]
    rank = _rank(Xs, rtol)
    order = [names.index(p) for p in prefer if p in names]
    order += [i for i in range(len(names)) if i not in order]
    kept = []
    for i in order:
        if zero[i]:
            continue
        if _rank(Xs[:, kept + [i]], rtol) == len(kept) + 1:
            kept.append(i)
        if len(kept) == rank:
            break
    if len(kept) != rank:  # only with an ill-chosen rtol: the greedy and the pivoted ranks disagree
        raise OptcalError(f"identifiability: pivoted QR gives rank {rank} but the greedy subset has "
                          f"{len(kept)} parameters; try another rtol")
    kept_set = set(kept)
    identifiable = tuple(names[i] for i in sorted(kept_set))
    redundant = tuple(names[i] for i in range(len(names)) if i not in kept_set)
    sigma = np.linalg.svd(Xs, compute_uv=False)
    return IdentifiabilityResult(names, rank, identifiable, redundant, sigma)


def identifiability_report(problem, measurement=None, *, rng=0):
    """The analysis of a problem: its declared set, and the full model starting from every parameter.

    Returns a JSON-ready dict with ``declared`` {count, rank, full_rank, redundant} and ``full``
    {count, rank, identifiable, redundant}.
    """
    measurement = measurement or problem.measurement
    declared = analyse_identifiability(problem.robot, problem.parameters, measurement, rng=rng)
    full = analyse_identifiability(problem.robot, None, measurement, prefer=problem.parameters, rng=rng)
    return {
        "problem": problem.name,
        "measurement": measurement,
        "declared": {"count": declared.count, "rank": declared.rank, "full_rank": declared.full_rank,
                     "parameters": list(declared.parameters), "redundant": list(declared.redundant)},
        "full": {"count": full.count, "rank": full.rank, "identifiable": list(full.identifiable),
                 "redundant": list(full.redundant)},
    }
