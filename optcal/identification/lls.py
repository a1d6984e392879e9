"""Residuals, robust losses, the weighted identification matrix factorised chunk by chunk (Householder QR), and
the paper's iterative linearised least squares (``method="lls"``; see :mod:`optcal.identification`)."""

from __future__ import annotations

import numpy as np

from ..conventions import LOSSES
from ..errors import OptcalError
from ..rotations import rotation_vector


# ----------------------------------------------------------------------------------------------
# residuals and losses


def _residuals(model, q, pos, rot, p):
    """Unweighted residuals (n, rows): measured − predicted position, rotvec(R_m R_pᵀ) (chunk by chunk)."""
    n = q.shape[0]
    out = np.empty((n, 3 if rot is None else 6))
    for sl in _chunks(n):
        T = model.fk_batch(q[sl], p)
        out[sl, :3] = pos[sl] - T[:, :3, 3]
        if rot is not None:
            out[sl, 3:] = rotation_vector(rot[sl] @ np.swapaxes(T[:, :3, :3], 1, 2))
    return out


def _rho(z, loss):
    """ρ(z) and ρ'(z) as in scipy.optimize.least_squares."""
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "huber":
        small = z <= 1
        sq = np.sqrt(np.where(small, 1.0, z))
        return np.where(small, z, 2 * sq - 1), np.where(small, 1.0, 1 / sq)
    if loss == "soft_l1":
        t = np.sqrt(1 + z)
        return 2 * (t - 1), 1 / t
    if loss == "cauchy":
        return np.log1p(z), 1 / (1 + z)
    raise OptcalError(f"unknown loss {loss!r}; expected one of {LOSSES}")


def _cost(rw, loss, f_scale):
    z = (rw / f_scale) ** 2
    rho, drho = _rho(z, loss)
    return 0.5 * f_scale**2 * float(rho.sum()), drho


CHUNK_MEASUREMENTS = 20_000
"""Measurements per chunk when the weighted identification matrix is factorised (:func:`_factor`): the
stacked matrix is never formed, so memory does not grow with N·rows·m."""


def _chunks(n):
    """Slices of at most :data:`CHUNK_MEASUREMENTS` measurements covering ``range(n)``."""
    return [slice(a, min(n, a + CHUNK_MEASUREMENTS)) for a in range(0, max(n, 1), CHUNK_MEASUREMENTS)]


def _weighted_jacobian(model, q, p, W, sl, check=False):
    """Measurements ``sl``'s rows of the weighted identification matrix X_w (rows · len, m)."""
    J = model.jacobian_batch(q[sl], p)
    if check:
        J = model.check_jacobian(J)
    return (J * W[sl, :, None]).reshape(-1, model.n_params)


def _factor(model, q, p, W, sw=None, rhs=None, check=False):
    """The triangular factor of the weighted identification matrix, accumulated chunk by chunk.

    ``X = diag(sw) · X_w`` (``sw``: per-row IRLS factors, default 1) is factorised ``X = Q R`` by
    Householder QR of ``[R; X_chunk]`` for one chunk of :data:`CHUNK_MEASUREMENTS` measurements after
    the other, with ``rhs`` as an extra column: ``R`` (m, m) has X's singular values and right singular
    vectors (QR does not square the condition number, as the normal equations would), and
    ``z = Qᵀ rhs`` (m,) gives the least-squares solution ``X⁺ rhs = R⁺ z`` and the squared norm of
    ``rhs``'s projection onto X's column space, ``‖z‖²``. ``check``: :meth:`KinematicModel.check_jacobian`
    on every chunk.

    Returns
    -------
    R : ndarray (m, m)
    z : ndarray (m,) or None
    """
    n, rows, m = q.shape[0], model.n_rows, model.n_params
    k = m + (rhs is not None)
    acc = np.zeros((0, k))
    for sl in _chunks(n):
        X = _weighted_jacobian(model, q, p, W, sl, check)
        rsl = slice(sl.start * rows, sl.stop * rows)
        if sw is not None:
            X = X * sw[rsl, None]
        if rhs is not None:
            X = np.hstack([X, rhs[rsl, None]])
        acc = np.linalg.qr(np.vstack([acc, X]), mode="r")
    full = np.zeros((k, k))
    full[:acc.shape[0]] = acc
    return full[:m, :m], (full[:m, m] if rhs is not None else None)


def _pinv_solve(R, z, n_rows):
    """Minimum-norm least squares ``X⁺ b`` from ``X = QR``, ``z = Qᵀ b`` (``n_rows``: X's row count, for the
    tolerance), and X's singular values."""
    U, s, Vt = np.linalg.svd(R)
    tol = max(n_rows, R.shape[1]) * np.finfo(float).eps * (s[0] if s.size else 0.0)
    inv = np.where(s > tol, 1.0 / np.where(s > tol, s, 1.0), 0.0)
    return Vt.T @ (inv * (U.T @ z)), s


def _rank(s, shape):
    if s.size == 0 or s[0] == 0:
        return 0
    return int(np.sum(s > max(shape) * np.finfo(float).eps * s[0] * 1e3))


# ----------------------------------------------------------------------------------------------
# solvers


def _solve_lls(model, q, pos, rot, p_start, W, loss, f_scale, max_iter, xtol):
    idx = model.param_index
    p = p_start.copy()
    r = _residuals(model, q, pos, rot, p)
    rw = (r * W).ravel()
    cost, drho = _cost(rw, loss, f_scale)
    nit, status, message = 0, -1, f"iteration limit ({max_iter}) reached before convergence"
    for nit in range(1, max_iter + 1):
        sw = np.sqrt(drho)
        try:
            dx, s = _pinv_solve(*_factor(model, q, p, W, sw, rw * sw), rw.size)
        except np.linalg.LinAlgError as exc:  # non-finite values on the way: a failure, reported
            status, message = -2, f"the linearised least-squares step failed ({exc})"
            break
        x = p[idx]
        step = 1.0
        for _ in range(31):
            p_new = p.copy()
            p_new[idx] = x + step * dx
            r_new = _residuals(model, q, pos, rot, p_new)
            rw_new = (r_new * W).ravel()
            cost_new, drho_new = _cost(rw_new, loss, f_scale)
            if cost_new <= cost * (1 + 1e-12) + 1e-300 or not np.isfinite(cost):
                break
            step *= 0.5
        else:
            status, message = -2, "no step reduces the cost (line search failed)"
            break
        p, r, rw, cost, drho = p_new, r_new, rw_new, cost_new, drho_new
        if np.linalg.norm(step * dx) <= xtol * (xtol + np.linalg.norm(x)):
            status, message = 0, "converged: the Gauss-Newton step is negligible"
            break
    return p, nit, status, message
