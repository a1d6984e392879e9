"""Identification of kinematic parameters from measured poses or positions (paper Section 2).

Two solvers share one residual, one weighting and one covariance computation:

- ``method="lls"``: the paper's iterative linearised least squares (eqs. 4–5): at the current estimate
  the identification matrix X is evaluated again and the step is ``δΩ = X⁺ δΨ`` (the Moore–Penrose
  inverse of the weighted matrix, via an SVD), iterated until the step is negligible (a Gauss–Newton
  method). A step that would raise the cost is halved (at most 30 times), which the paper's plain
  iteration does not do; near the solution every step is a full step.
- ``method="ipopt"``: nonlinear least squares on the CasADi model with exact first and second
  derivatives (``ca.nlpsol(..., "ipopt")``). One solver object per thread and problem size (never
  shared between threads), cached.

Residuals per configuration (``pose``: 6 rows, ``position``: 3 rows):

- position: ``p_meas − p_pred(q, p)`` [m];
- rotation: the rotation vector of ``R_meas · R_pred(q, p)ᵀ`` [rad], the log map, well defined for
  every orientation (measured orientations near ±180° yaw are no special case: only the *difference*
  between measured and predicted rotation enters, and it is small). The IPOPT objective uses the
  smooth skew-part ``vee((R_m R_pᵀ − R_p R_mᵀ)/2)`` = ``sin(angle)·axis`` instead; the two agree to
  first order, and the reported residuals and covariance always use the rotation vector.

Weighting: each row is divided by its standard deviation, ``sigma_pos`` [m] for position rows and
``sigma_rot`` [rad] for rotation rows. Robust losses act on each weighted scalar residual ``z = (r/σ/f)²``
as in :func:`scipy.optimize.least_squares`: ``cost = ½ f² Σ ρ(z)`` with ``f = f_scale`` (in units of σ)
and ``ρ`` one of ``linear``, ``huber``, ``soft_l1``, ``cauchy``. The LLS solver handles robust losses
by iteratively reweighted least squares.

Only the problem's declared parameters (``problem.param_index``) are estimated; every other entry of the
full parameter vector stays at its value in ``p0`` (default: nominal).

Standard errors come from the final weighted Jacobian ``X_w``: ``cov = s² (X_wᵀ X_w)⁻¹`` with
``s² = (weighted RSS) / (N·rows − m)``. When the σ are the true noise levels, ``s² ≈ 1``;
``cov_sigma = (X_wᵀ X_w)⁻¹`` is the covariance assuming the σ are exact. For robust losses the
covariance uses the final IRLS weights and is approximate.
"""

from __future__ import annotations

import collections
import math
import threading

import casadi as ca
import numpy as np
from .errors import OptcalError, SolverError
from .kinematics import rotation_vector
from .problem import Problem

__all__ = ["identify", "IdentificationResult", "LOSSES", "min_measurements", "quaternion_to_matrix",
           "matrix_to_quaternion"]

LOSSES = ("linear", "huber", "soft_l1", "cauchy")
METHODS = ("lls", "ipopt")

DEFAULT_SIGMA_POS = 1e-4
"""Default standard deviation of measured positions [m] (0.1 mm)."""
DEFAULT_SIGMA_ROT = 1e-3
"""Default standard deviation of measured orientations [rad] (about 0.057°)."""


class IdentificationResult(dict):
    """Result of :func:`identify` (a dict with attribute access, like scipy's ``OptimizeResult``).

    Attributes
    ----------
    success : bool
        True only when the solver converged (LLS: negligible step; IPOPT: an accepted status and a
        verified stationary point).
    status : int
        0 converged; 1 IPOPT converged to an acceptable level; -1 iteration limit; -2 solver failure.
    message : str
    method, loss : str
    nit : int
        Iterations (Gauss–Newton steps for LLS, IPOPT iterations).
    names : tuple of str
        The identified parameters (``problem.parameters``).
    x : ndarray, shape (m,)
        Identified values, SI.
    p : ndarray, shape (n_all,)
        The full parameter vector with the identified values in place.
    parameters, errors, std : dict
        ``{name: value}``, ``{name: identified − nominal}``, ``{name: standard error}``.
    x_nominal, x_error, x_std : ndarray, shape (m,)
    cov : ndarray, shape (m, m)
        ``s² (X_wᵀ X_w)⁻¹``.
    cov_sigma : ndarray, shape (m, m)
        ``(X_wᵀ X_w)⁻¹`` (the covariance if ``sigma_pos``/``sigma_rot`` are the true noise levels).
    s2 : float
        Variance factor, weighted RSS / dof.
    dof : int
        ``N·rows − m``.
    cost : float
        ``½ Σ (weighted residual)²`` (robust: ``½ f² Σ ρ(z)``).
    residuals : ndarray, shape (N, rows)
        Unweighted residuals at the solution, SI (position [m], rotation vector [rad]).
    residual_position_mm, residual_rotation_deg : ndarray, shape (N,)
        Norm of each configuration's position / rotation residual.
    rms_position_mm, rms_rotation_deg : float
        Root mean square over configurations of those norms (rotation: NaN for position problems).
    jac : ndarray, shape (N·rows, m)
        Final weighted identification matrix X_w.
    rank : int
        Numerical rank of X_w at the solution.
    """

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    def __dir__(self):
        return list(self.keys())

    def __repr__(self):
        return (f"IdentificationResult(success={self.get('success')}, status={self.get('status')}, "
                f"message={self.get('message')!r}, nit={self.get('nit')}, "
                f"rms_position_mm={self.get('rms_position_mm', float('nan')):.4g})")

    def to_json(self):
        """A JSON-ready dict: the params.json layout written by ``optcal identify --out``."""
        names = list(self.names)
        return {
            "problem": self.problem,
            "method": self.method,
            "loss": self.loss,
            "success": bool(self.success),
            "status": int(self.status),
            "message": self.message,
            "nit": int(self.nit),
            "n_measurements": int(self.residuals.shape[0]),
            "sigma_pos": float(self.sigma_pos),
            "sigma_rot": float(self.sigma_rot),
            "parameters": {k: float(v) for k, v in self.parameters.items()},
            "nominal": {k: float(v) for k, v in zip(names, self.x_nominal)},
            "errors": {k: float(v) for k, v in self.errors.items()},
            "std": {k: float(v) for k, v in self.std.items()},
            "covariance": {"names": names, "matrix": self.cov.tolist()},
            "full_parameters": {k: float(v) for k, v in zip(self.all_names, self.p)},
            "s2": float(self.s2),
            "dof": int(self.dof),
            "cost": float(self.cost),
            "rms_position_mm": float(self.rms_position_mm),
            "rms_rotation_deg": None if math.isnan(self.rms_rotation_deg) else float(self.rms_rotation_deg),
            "residual_position_mm": self.residual_position_mm.tolist(),
            "residual_rotation_deg": (None if self.residual_rotation_deg is None
                                      else self.residual_rotation_deg.tolist()),
        }


# ----------------------------------------------------------------------------------------------
# rotations


def quaternion_to_matrix(quat):
    """Rotation matrices from unit quaternions ``(qw, qx, qy, qz)`` (scalar first), shape (..., 4) -> (..., 3, 3).

    ``q`` and ``−q`` give the same matrix. The input is normalised; check the norm before if needed.
    """
    quat = np.asarray(quat, dtype=float)
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(quat, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quaternion(R):
    """Unit quaternions ``(qw, qx, qy, qz)`` with ``qw ≥ 0`` from rotation matrices, shape (..., 3, 3) -> (..., 4).

    Shepperd's method (numerically safe for every rotation, including 180°).
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    out = np.empty((R.shape[0], 4))
    tr = np.trace(R, axis1=-2, axis2=-1)
    diag = np.diagonal(R, axis1=-2, axis2=-1)
    choice = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    for k, (Rk, c) in enumerate(zip(R, choice)):
        if c == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr[k], 0.0))
            q = [s / 4, (Rk[2, 1] - Rk[1, 2]) / s, (Rk[0, 2] - Rk[2, 0]) / s, (Rk[1, 0] - Rk[0, 1]) / s]
        else:
            i = c - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * math.sqrt(max(1.0 + Rk[i, i] - Rk[j, j] - Rk[l, l], 0.0))
            q = [0.0] * 4
            q[0] = (Rk[l, j] - Rk[j, l]) / s
            q[1 + i] = s / 4
            q[1 + j] = (Rk[j, i] + Rk[i, j]) / s
            q[1 + l] = (Rk[l, i] + Rk[i, l]) / s
        q = np.array(q)
        out[k] = q if q[0] >= 0 else -q
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.reshape(shape + (4,))


# ----------------------------------------------------------------------------------------------
# input handling


def min_measurements(problem: Problem) -> int:
    """Fewest configurations :func:`identify` accepts: ``N·rows > m`` (one degree of freedom for s²)."""
    return problem.n_params // problem.n_rows + 1


def _measured_arrays(problem, measured, n):
    """Split ``measured`` into positions (n, 3) and rotations (n, 3, 3) or None."""
    pose = problem.measurement == "pose"
    if hasattr(measured, "position") and hasattr(measured, "rotation"):  # a Measurements object
        pos, rot = np.asarray(measured.position, dtype=float), measured.rotation
        rot = None if rot is None else np.asarray(rot, dtype=float)
    else:
        arr = np.asarray(measured, dtype=float)
        if arr.ndim == 3 and arr.shape[1:] == (4, 4):
            pos, rot = arr[:, :3, 3], arr[:, :3, :3]
        elif arr.ndim == 2 and arr.shape[1] == 7:
            pos, rot = arr[:, :3], None
            quat = arr[:, 3:]
            norms = np.linalg.norm(quat, axis=1)
            bad = np.flatnonzero(~(np.abs(norms - 1.0) <= 1e-6))
            if bad.size:
                raise OptcalError(f"measurement {bad[0] + 1}: quaternion norm {norms[bad[0]]:.9g} is not 1")
            rot = quaternion_to_matrix(quat)
        elif arr.ndim == 2 and arr.shape[1] == 3:
            pos, rot = arr, None
        else:
            raise OptcalError("measured data must have shape (n, 3) positions, (n, 7) position + quaternion "
                              f"(qw, qx, qy, qz) or (n, 4, 4) transforms; got {arr.shape}")
    if pos.shape != (n, 3):
        raise OptcalError(f"expected {n} measured positions (shape ({n}, 3)), got shape {pos.shape}")
    if pose:
        if rot is None:
            raise OptcalError(f"problem {problem.name!r} measures the full pose: orientations are missing")
        if rot.shape != (n, 3, 3):
            raise OptcalError(f"expected {n} measured rotation matrices, got shape {rot.shape}")
    else:
        rot = None
    if not np.all(np.isfinite(pos)) or (rot is not None and not np.all(np.isfinite(rot))):
        bad = ~np.isfinite(pos).all(axis=1)
        if rot is not None:
            bad |= ~np.isfinite(rot).all(axis=(1, 2))
        raise OptcalError(f"measurement {int(np.flatnonzero(bad)[0]) + 1} contains a non-finite value")
    if rot is not None:
        orth = np.abs(rot @ np.swapaxes(rot, 1, 2) - np.eye(3)).max(axis=(1, 2))
        bad = np.flatnonzero((orth > 1e-6) | (np.linalg.det(rot) < 0))
        if bad.size:
            raise OptcalError(f"measurement {bad[0] + 1}: orientation is not a rotation matrix")
    return pos, rot


def _positive(value, what):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise OptcalError(f"{what} must be a number, got {value!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise OptcalError(f"{what} must be positive and finite, got {value}")
    return value


# ----------------------------------------------------------------------------------------------
# residuals and losses


def _residuals(model, q, pos, rot, p):
    """Unweighted residuals (n, rows): measured − predicted position, rotvec(R_m R_pᵀ)."""
    T = model.fk_batch(q, p)
    r_pos = pos - T[:, :3, 3]
    if rot is None:
        return r_pos
    r_rot = rotation_vector(rot @ np.swapaxes(T[:, :3, :3], 1, 2))
    return np.concatenate([r_pos, r_rot], axis=1)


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


def _svd_solve(A, b):
    """Minimum-norm least squares ``A⁺ b`` and the singular values of A."""
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    tol = max(A.shape) * np.finfo(float).eps * (s[0] if s.size else 0.0)
    inv = np.where(s > tol, 1.0 / np.where(s > tol, s, 1.0), 0.0)
    return Vt.T @ (inv * (U.T @ b)), s


def _rank(s, shape):
    if s.size == 0 or s[0] == 0:
        return 0
    return int(np.sum(s > max(shape) * np.finfo(float).eps * s[0] * 1e3))


# ----------------------------------------------------------------------------------------------
# solvers


def _solve_lls(model, q, pos, rot, p_start, w, loss, f_scale, max_iter, xtol):
    idx = model.param_index
    p = p_start.copy()
    r = _residuals(model, q, pos, rot, p)
    rw = (r * w).ravel()
    cost, drho = _cost(rw, loss, f_scale)
    nit, status, message = 0, -1, f"iteration limit ({max_iter}) reached before convergence"
    for nit in range(1, max_iter + 1):
        Jw = (model.jacobian_batch(q, p) * w[None, :, None]).reshape(-1, model.n_params)
        sw = np.sqrt(drho)
        dx, s = _svd_solve(Jw * sw[:, None], rw * sw)
        x = p[idx]
        step = 1.0
        for _ in range(31):
            p_new = p.copy()
            p_new[idx] = x + step * dx
            r_new = _residuals(model, q, pos, rot, p_new)
            rw_new = (r_new * w).ravel()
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


_local = threading.local()
_CACHE_SIZE = 8


def _ipopt_solver(model, n, loss, f_scale, max_iter):
    """An IPOPT solver for ``n`` configurations, cached per thread (nlpsol objects are not thread-safe)."""
    cache = getattr(_local, "solvers", None)
    if cache is None:
        cache = _local.solvers = collections.OrderedDict()
    key = (id(model), n, loss, float(f_scale), int(max_iter))
    entry = cache.get(key)
    if entry is not None and entry[0] is model:
        cache.move_to_end(key)
        return entry[1]
    d, rows, m, n_all = model.n_joints, model.n_rows, model.n_params, model.n_all
    idx = [int(i) for i in model.param_index]
    x = ca.SX.sym("x", m)
    Q = ca.SX.sym("Q", d, n)
    Y = ca.SX.sym("Y", 12 if rows == 6 else 3, n)   # measured position and R column-major
    W = ca.SX.sym("W", rows)
    base = ca.SX.sym("base", n_all)
    entries = [base[i] for i in range(n_all)]
    for k, i in enumerate(idx):
        entries[i] = x[k]
    p = ca.vertcat(*entries)
    terms = []
    for i in range(n):
        T = model.fk(Q[:, i], p)
        r = Y[:3, i] - T[:3, 3]
        if rows == 6:
            A = ca.reshape(Y[3:, i], 3, 3) @ T[:3, :3].T
            r = ca.vertcat(r, 0.5 * ca.vertcat(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]))
        rw = r * W / f_scale
        z = rw * rw
        if loss == "linear":
            rho = z
        elif loss == "huber":
            rho = ca.if_else(z <= 1, z, 2 * ca.sqrt(z) - 1)
        elif loss == "soft_l1":
            rho = 2 * (ca.sqrt(1 + z) - 1)
        else:
            rho = ca.log1p(z)
        terms.append(ca.sum1(rho))
    f = 0.5 * f_scale**2 * ca.sum1(ca.vertcat(*terms)) / n
    nlp = {"x": x, "p": ca.vertcat(ca.vec(Q), ca.vec(Y), W, base), "f": f}
    opts = {"ipopt.sb": "yes", "ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": int(max_iter),
            "ipopt.tol": 1e-11, "ipopt.acceptable_tol": 1e-9, "ipopt.acceptable_iter": 5}
    solver = ca.nlpsol("optcal_identify", "ipopt", nlp, opts)
    cache[key] = (model, solver)
    while len(cache) > _CACHE_SIZE:
        cache.popitem(last=False)
    return solver


def _solve_ipopt(model, q, pos, rot, p_start, w, loss, f_scale, max_iter):
    n = q.shape[0]
    solver = _ipopt_solver(model, n, loss, f_scale, max_iter)
    Y = pos.T if rot is None else np.vstack([pos.T, rot.transpose(0, 2, 1).reshape(n, 9).T])
    par = np.concatenate([q.T.ravel(order="F"), Y.ravel(order="F"), w, p_start])
    sol = solver(x0=p_start[model.param_index], p=par)
    stats = solver.stats()
    p = p_start.copy()
    p[model.param_index] = np.asarray(sol["x"]).ravel()
    ret = stats.get("return_status", "unknown")
    nit = int(stats.get("iter_count", 0))
    if ret == "Solve_Succeeded":
        status, message = 0, "converged: IPOPT Solve_Succeeded"
    elif ret in ("Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small"):
        status, message = 1, f"IPOPT {ret}"
    elif ret == "Maximum_Iterations_Exceeded":
        status, message = -1, f"IPOPT {ret} ({max_iter})"
    else:
        status, message = -2, f"IPOPT {ret}"
    return p, nit, status, message


# ----------------------------------------------------------------------------------------------
# public entry point


def identify(problem: Problem, q, measured=None, *, method="ipopt", sigma_pos=DEFAULT_SIGMA_POS,
             sigma_rot=DEFAULT_SIGMA_ROT, loss="linear", f_scale=3.0, p0=None, max_iter=None, xtol=1e-10,
             check_limits=True, raise_on_failure=False):
    """Identify the problem's declared kinematic parameters from measurements.

    Parameters
    ----------
    problem : Problem
    q : array-like, shape (n, d)
        Joint configurations [rad] (the encoder readings), or a
        :class:`optcal.measurements.Measurements` (then ``measured`` is omitted).
    measured : array-like
        ``pose`` problems: transforms, shape (n, 4, 4), or rows ``x, y, z, qw, qx, qy, qz`` [m, unit
        quaternion], shape (n, 7). ``position`` problems: positions [m], shape (n, 3) (or transforms).
        A :class:`~optcal.measurements.Measurements` object is accepted too.
    method : {"ipopt", "lls"}
    sigma_pos : float
        Standard deviation of a measured position coordinate [m].
    sigma_rot : float
        Standard deviation of a measured rotation component [rad].
    loss : {"linear", "huber", "soft_l1", "cauchy"}
    f_scale : float
        Robust-loss threshold, in units of σ (ignored for ``linear``).
    p0 : array-like, shape (n_all,), optional
        Full parameter vector to start from; its undeclared entries are kept fixed (default: nominal).
    max_iter : int, optional
        Iteration limit (default 50 for LLS, 200 for IPOPT).
    xtol : float
        LLS: stop when ``‖δx‖ ≤ xtol (xtol + ‖x‖)``.
    check_limits : bool
        Refuse configurations outside the joint limits (OptcalError); False skips that check.
    raise_on_failure : bool
        Raise :class:`optcal.SolverError` instead of returning a result with ``success=False``.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    OptcalError
        Bad input: shapes, non-finite values, non-unit quaternions, too few measurements
        (:func:`min_measurements`), configurations that do not identify the parameters (rank-deficient
        identification matrix at the start point).
    """
    if method not in METHODS:
        raise OptcalError(f"unknown identification method {method!r}; expected one of {METHODS}")
    if loss not in LOSSES:
        raise OptcalError(f"unknown loss {loss!r}; expected one of {LOSSES}")
    sigma_pos = _positive(sigma_pos, "sigma_pos")
    sigma_rot = _positive(sigma_rot, "sigma_rot")
    f_scale = _positive(f_scale, "f_scale")
    if measured is None and hasattr(q, "q"):
        q, measured = q.q, q
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != problem.n_joints:
        raise OptcalError(f"configurations must have {problem.n_joints} joint values each, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise OptcalError(f"configuration {int(np.argwhere(~np.isfinite(q))[0, 0]) + 1} contains a non-finite joint value")
    if check_limits:
        problem.check_configurations(q)
    n = q.shape[0]
    need = min_measurements(problem)
    if n < need:
        raise OptcalError(f"{n} measurements are too few to identify {problem.n_params} parameters with "
                          f"{problem.n_rows} rows each: at least {need} are needed")
    pos, rot = _measured_arrays(problem, measured, n)
    model = problem.model
    if p0 is None:
        p_start = model.nominal.copy()
    else:
        p_start = np.asarray(p0, dtype=float)
        if p_start.shape != (model.n_all,) or not np.all(np.isfinite(p_start)):
            raise OptcalError(f"p0 must be the full parameter vector of {model.n_all} finite values")
        p_start = p_start.copy()
    rows = model.n_rows
    w = np.array([1 / sigma_pos] * 3 + ([1 / sigma_rot] * 3 if rows == 6 else []))

    J0 = (model.jacobian_batch(q, p_start) * w[None, :, None]).reshape(-1, model.n_params)
    norms = np.linalg.norm(J0, axis=0)
    scale = np.where(norms > 1e-12 * max(norms.max(), 1e-300), norms, np.inf)  # a zero column stays zero
    s0 = np.linalg.svd(J0 / scale, compute_uv=False)
    rank0 = int(np.sum(s0 > 1e-9 * s0[0])) if s0[0] > 0 else 0
    if rank0 < model.n_params:
        raise OptcalError(f"these {n} configurations do not identify the {model.n_params} parameters: the "
                          f"identification matrix has rank {rank0} (choose other or more configurations)")

    if method == "lls":
        p, nit, status, message = _solve_lls(model, q, pos, rot, p_start, w, loss, f_scale,
                                             50 if max_iter is None else int(max_iter), xtol)
    else:
        p, nit, status, message = _solve_ipopt(model, q, pos, rot, p_start, w, loss, f_scale,
                                               200 if max_iter is None else int(max_iter))

    result = _finish(problem, q, pos, rot, p, w, loss, f_scale, method, nit, status, message, sigma_pos, sigma_rot)
    if raise_on_failure and not result.success:
        raise SolverError(f"identification ({method}) did not converge: {result.message}")
    return result


def _finish(problem, q, pos, rot, p, w, loss, f_scale, method, nit, status, message, sigma_pos, sigma_rot):
    model = problem.model
    n, rows, m = q.shape[0], model.n_rows, model.n_params
    names = tuple(model.parameters)
    finite = np.all(np.isfinite(p))
    if finite:
        r = _residuals(model, q, pos, rot, p)
        Jw = (model.jacobian_batch(q, p) * w[None, :, None]).reshape(-1, m)
    else:
        r = np.full((n, rows), np.nan)
        Jw = np.full((n * rows, m), np.nan)
    rw = (r * w).ravel()
    cost, drho = _cost(rw, loss, f_scale) if finite else (math.nan, np.ones(n * rows))
    dof = n * rows - m
    if finite:
        sw = np.sqrt(drho)
        Jr = Jw * sw[:, None]
        U, s, Vt = np.linalg.svd(Jr, full_matrices=False)
        rank = _rank(s, Jr.shape)
        with np.errstate(divide="ignore"):
            cov_sigma = (Vt.T / np.where(s > 0, s, np.nan) ** 2) @ Vt
        s2 = float(np.sum(drho * rw**2) / dof)
        # stationarity: component of the weighted residual in the column space of Jr
        g = U.T @ (rw * sw)
        norm_r = float(np.linalg.norm(rw * sw))
        # IPOPT minimises the sin(angle) form of the rotation residual, whose optimum differs from the
        # rotation-vector optimum by a relative O(angle²): allow for it.
        gtol = 1e-6 + (float(np.max(np.abs(r[:, 3:]))) ** 2 if rows == 6 else 0.0)
        stationary = norm_r < 1e-8 or float(np.linalg.norm(g)) <= gtol * norm_r
    else:
        rank, cov_sigma, s2, stationary = 0, np.full((m, m), np.nan), math.nan, False
    cov = s2 * cov_sigma
    if status >= 0 and not stationary:
        status, message = -2, f"{message}, but the result is not a stationary point of the cost"
    if status >= 0 and rank < m:
        status, message = -2, f"{message}, but the identification matrix is rank deficient ({rank} < {m})"
    success = status >= 0
    x = p[model.param_index]
    x_nom = model.nominal[model.param_index]
    std = np.sqrt(np.diag(cov)) if finite else np.full(m, np.nan)
    res_pos_mm = np.linalg.norm(r[:, :3], axis=1) * 1e3
    res_rot_deg = np.degrees(np.linalg.norm(r[:, 3:], axis=1)) if rows == 6 else None
    return IdentificationResult(
        success=bool(success), status=int(status), message=message, method=method, loss=loss, nit=int(nit),
        problem=problem.name, names=names, all_names=tuple(model.all_names), x=x, p=p,
        parameters=dict(zip(names, x.tolist())), errors=dict(zip(names, (x - x_nom).tolist())),
        std=dict(zip(names, std.tolist())), x_nominal=x_nom, x_error=x - x_nom, x_std=std, cov=cov,
        cov_sigma=cov_sigma, s2=s2, dof=int(dof), cost=cost, residuals=r, residual_position_mm=res_pos_mm,
        residual_rotation_deg=res_rot_deg, rms_position_mm=float(np.sqrt(np.mean(res_pos_mm**2))),
        rms_rotation_deg=float(np.sqrt(np.mean(res_rot_deg**2))) if res_rot_deg is not None else math.nan,
        jac=Jw, rank=int(rank), sigma_pos=sigma_pos, sigma_rot=sigma_rot)
