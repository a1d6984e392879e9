"""Observability indices O1–O5 and information-matrix helpers (pure numpy).

All indices are functions of the singular values σ1 ≥ … ≥ σm of the stacked identification matrix X
(n configurations × rows, m parameters), never of the eigenvalues of XᵀX:

- O1 = (σ1 σ2 … σm)^(1/m) / √n   (Borm & Menq; D-optimality)
- O2 = σm / σ1                  (inverse condition number; Driels & Pathre)
- O3 = σm                       (Nahvi & Hollerbach; E-optimality)
- O4 = σm² / σ1                 (noise amplification index)
- O5 = 1 / Σ 1/σi               (Sun & Hollerbach)
"""

from __future__ import annotations

import numpy as np

from .errors import OptcalError

__all__ = ["observability_indices", "indices_from_singular_values", "information_matrix", "log_det",
           "lambda_min", "singular_values"]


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
