"""Observability indices O1–O5 and information-matrix helpers (pure numpy).

All indices are functions of the singular values σ1 ≥ … ≥ σm of the stacked identification matrix X
(n configurations × rows, m parameters), never of the eigenvalues of XᵀX:

- O1 = (σ1 σ2 … σm)^(1/m) / √n   (Borm & Menq; D-optimality)
- O2 = σm / σ1                  (inverse condition number; Driels & Pathre)
- O3 = σm                       (Nahvi & Hollerbach; E-optimality)
- O4 = σm² / σ1                 (noise amplification index)
- O5 = 1 / Σ 1/σi               (Sun & Hollerbach)

Weak directions (:func:`weak_directions`, :func:`weakest_direction`): the right singular vectors of the
column-scaled stacked matrix for its smallest singular values, and the parameters that dominate them.
"""

from __future__ import annotations

import numpy as np

from .errors import OptcalError

__all__ = ["observability_indices", "indices_from_singular_values", "information_matrix", "log_det",
           "lambda_min", "singular_values", "weak_directions", "weakest_direction", "direction_members",
           "directions_from_svd", "format_direction", "WEAK_THRESHOLD", "WEAK_COVERAGE"]


def _blocks(jacobians):
    J = np.asarray(jacobians, dtype=float)
    if J.ndim != 3:
        raise OptcalError(f"expected Jacobian blocks of shape (n, rows, m), got shape {J.shape}")
    return J


def singular_values(jacobians):
    """Singular values of the stacked matrix of blocks ``(n, rows, m)``, descending, shape (m,)."""
    J = _blocks(jacobians)
    return np.linalg.svd(J.reshape(-1, J.shape[2]), compute_uv=False)


def indices_from_singular_values(sigma, n):
    """O1–O5 from singular values ``sigma`` (any order) of an n-configuration identification matrix."""
    s = np.sort(np.asarray(sigma, dtype=float))[::-1]
    m = s.size
    with np.errstate(divide="ignore"):
        log_s = np.log(s)
    o1 = float(np.exp(log_s.mean()) / np.sqrt(n)) if s[-1] > 0 else 0.0
    return {
        "O1": o1,
        "O2": float(s[-1] / s[0]) if s[0] > 0 else 0.0,
        "O3": float(s[-1]),
        "O4": float(s[-1] ** 2 / s[0]) if s[0] > 0 else 0.0,
        "O5": float(1.0 / np.sum(1.0 / s)) if s[-1] > 0 else 0.0,
        "n": int(n),
        "m": int(m),
    }


def observability_indices(jacobians):
    """O1–O5 (and ``n``, ``m``) of identification Jacobian blocks, shape (n, rows, m).

    A rank-deficient matrix (σm = 0) gives O1 = O3 = O4 = O5 = 0.
    """
    J = _blocks(jacobians)
    if J.shape[0] * J.shape[1] < J.shape[2]:
        raise OptcalError(f"{J.shape[0]} configurations give {J.shape[0] * J.shape[1]} rows, "
                          f"fewer than the {J.shape[2]} parameters")
    return indices_from_singular_values(singular_values(J), J.shape[0])


def information_matrix(jacobians):
    """M = XᵀX = Σ_i J_iᵀ J_i, shape (m, m)."""
    J = _blocks(jacobians)
    return np.einsum("nri,nrj->ij", J, J)


def log_det(M):
    """log det M of a symmetric positive semi-definite matrix (-inf when singular)."""
    sign, value = np.linalg.slogdet(np.asarray(M, dtype=float))
    return float(value) if sign > 0 else -np.inf


def lambda_min(M):
    """Smallest eigenvalue of a symmetric matrix (O3² for M = XᵀX)."""
    return float(np.linalg.eigvalsh(np.asarray(M, dtype=float))[0])


# ----------------------------------------------------------------------------------------------------------
# Weak directions: which parameters the data cannot tell apart

WEAK_THRESHOLD = 1e-3
"""A singular value of the column-scaled stacked Jacobian below ``WEAK_THRESHOLD × σ_max`` marks a
near-redundant parameter group: a parameter change along its right singular vector, of unit size in
column-scaled units, moves the measurements 1000 times less than the best-observed combination."""

WEAK_COVERAGE = 0.9
"""A direction is described by its largest components (in absolute value) whose squares add up to at
least this share of its squared norm (1)."""


def _scaled_blocks(jacobians):
    """The stacked matrix with unit-norm columns (zero columns stay zero) and the column norms."""
    J = _blocks(jacobians)
    X = J.reshape(-1, J.shape[2])
    norms = np.linalg.norm(X, axis=0)
    zero = norms <= 1e-300
    Xs = X / np.where(zero, 1.0, norms)
    Xs[:, zero] = 0.0
    return Xs, norms


def direction_members(vector, names=None, coverage=WEAK_COVERAGE):
    """The parameters that dominate a direction: largest |components| covering ``coverage`` of ‖v‖².

    Parameters
    ----------
    vector : array-like, shape (m,)
        A direction in (column-scaled) parameter space; its sign is fixed so that the largest component
        is positive.
    names : sequence of str, optional
        Parameter names (default ``p1 … pm``).
    coverage : float
        Share of the squared norm to cover, 0 < coverage ≤ 1.

    Returns
    -------
    list of dict
        ``{"parameter": name, "weight": signed component of the unit vector}``, largest |weight| first.
    """
    v = np.asarray(vector, dtype=float).ravel()
    norm = float(np.linalg.norm(v))
    if v.size == 0 or norm == 0:
        raise OptcalError("a direction needs a non-zero vector")
    if not 0 < coverage <= 1:
        raise OptcalError(f"coverage must be in (0, 1], got {coverage!r}")
    names = [f"p{i + 1}" for i in range(v.size)] if names is None else list(names)
    if len(names) != v.size:
        raise OptcalError(f"{len(names)} names for a direction of {v.size} components")
    v = v / norm
    order = np.argsort(-np.abs(v), kind="stable")
    if v[order[0]] < 0:
        v = -v
    share = np.cumsum(v[order] ** 2)
    k = int(np.searchsorted(share, coverage - 1e-12)) + 1
    return [{"parameter": names[i], "weight": float(v[i])} for i in order[:min(k, v.size)]]


def directions_from_svd(sigma, Vt, names=None, *, threshold=WEAK_THRESHOLD, smallest=1, coverage=WEAK_COVERAGE,
                        redundant_tol=None):
    """Weak directions from singular values ``sigma`` (descending) and right singular vectors ``Vt`` (rows).

    Every singular value below ``threshold × σ_max``, and at least the ``smallest`` smallest ones, gives
    a dict: ``singular_value``, ``ratio`` (to σ_max), ``below_threshold``, ``redundant`` (ratio ≤
    ``redundant_tol``, when given: a rank deficiency rather than a weak direction) and ``parameters``
    (:func:`direction_members`). Smallest singular value first.
    """
    s = np.asarray(sigma, dtype=float)
    Vt = np.asarray(Vt, dtype=float)
    if s.size == 0:
        return []
    smax = float(s[0]) if s[0] > 0 else 1.0
    ratio = s / smax
    pick = [i for i in range(s.size) if ratio[i] < threshold]
    for i in range(s.size - 1, max(s.size - 1 - smallest, -1), -1):
        if i not in pick:
            pick.append(i)
    out = []
    for i in sorted(set(pick), key=lambda i: s[i]):
        entry = {"singular_value": float(s[i]), "ratio": float(ratio[i]), "below_threshold": bool(ratio[i] < threshold),
                 "parameters": direction_members(Vt[i], names, coverage)}
        if redundant_tol is not None:
            entry["redundant"] = bool(ratio[i] <= redundant_tol)
        out.append(entry)
    return out


def weak_directions(jacobians, names=None, *, threshold=WEAK_THRESHOLD, smallest=1, coverage=WEAK_COVERAGE):
    """Near-redundant parameter groups of identification Jacobian blocks ``(n, rows, m)``.

    The stacked matrix is column-scaled to unit column norms (parameters in metres and radians become
    comparable), and each singular value below ``threshold × σ_max`` (:data:`WEAK_THRESHOLD`), and at
    least the ``smallest`` smallest ones, is reported with the parameters that dominate its right
    singular vector (:func:`direction_members`): the parameter combination the measurements see least.
    See :func:`directions_from_svd` for the dicts.
    """
    Xs, _ = _scaled_blocks(jacobians)
    _, s, Vt = np.linalg.svd(Xs, full_matrices=False)
    return directions_from_svd(s, Vt, names, threshold=threshold, smallest=smallest, coverage=coverage)


def weakest_direction(jacobians, names=None, *, coverage=WEAK_COVERAGE):
    """The design's weakest direction: the eigenvector of the smallest eigenvalue of M = XₛᵀXₛ, Xₛ the
    column-scaled stacked Jacobian of the blocks ``(n, rows, m)``.

    Returns
    -------
    dict
        ``singular_value`` (√λmin of the column-scaled M), ``ratio`` (to the largest), ``parameters``
        (list of ``{"parameter", "weight"}``, the signed components of the unit eigenvector that cover
        ``coverage`` of its squared norm, largest first).
    """
    d = weak_directions(jacobians, names, threshold=0.0, smallest=1, coverage=coverage)[0]
    d.pop("below_threshold", None)
    return d


def format_direction(direction, digits=2):
    """One line: ``+0.71 d1 -0.70 d2 (σ/σ_max = 1.2e-05)``."""
    terms = " ".join(f"{p['weight']:+.{digits}f} {p['parameter']}" for p in direction["parameters"])
    return f"{terms} (sigma/sigma_max = {direction['ratio']:.2g})"
