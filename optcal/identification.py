"""Identification of kinematic parameters from measured poses or positions (paper Section 2).

Two solvers share one residual, one weighting and one covariance computation:

- ``method="lls"``: the paper's iterative linearised least squares (eqs. 4–5): at the current estimate
  the identification matrix X is evaluated again and the step is ``δΩ = X⁺ δΨ`` (the Moore–Penrose
  inverse of the weighted matrix: X is factorised ``X = QR`` by Householder QR chunk by chunk, never
  stacked, and the SVD runs on the small R), iterated until the step is negligible (a Gauss–Newton
  method). A step that would raise the cost is halved (at most 30 times), which the paper's plain
  iteration does not do; near the solution every step is a full step.
- ``method="ipopt"``: nonlinear least squares on the CasADi model (``ca.nlpsol(..., "ipopt")``). One
  measurement's cost, its gradient and its Hessian block are SX Functions (compiled to C when a
  compiler is present, cached on disk), mapped over the measurements in blocks of 64 with the sums
  taken inside the map, and evaluated on 20 032 measurements at a time from the caller's arrays (a
  ``ca.Callback`` per sum, :class:`_ChunkedSum`): the expression graph has the same small size for 10
  or 10⁶ measurements and IPOPT's work memory is bounded by one chunk. IPOPT gets the exact gradient
  and, by default, the Gauss–Newton Hessian ``Σ ρ'(z) JᵀJ`` (``hessian="gauss-newton"``; ``"exact"``
  gives the exact second derivatives; both reach the same optimum, Gauss–Newton is cheaper per
  iteration). IPOPT's
  variables are the parameters in standard errors and its tolerances are in standard errors too
  (:func:`_solve_ipopt`), so a fit at the noise floor ends ``Solve_Succeeded``. One solver
  object per thread, problem, loss and options, whatever the number of measurements (a chunk is padded
  to a multiple of 64 with zero-weight slots), cached and reused.

Residuals per configuration (``pose``: 6 rows, ``position``: 3 rows):

- position: ``p_meas − p_pred(q, p)`` [m];
- rotation: the rotation vector of ``R_meas · R_pred(q, p)ᵀ`` [rad], the log map, well defined for
  every orientation (measured orientations near ±180° yaw are no special case: only the *difference*
  between measured and predicted rotation enters, and it is small). The IPOPT objective uses the
  smooth skew-part ``vee((R_m R_pᵀ − R_p R_mᵀ)/2)`` = ``sin(angle)·axis`` instead; the two agree to
  first order, and the reported residuals and covariance always use the rotation vector.

Weighting: each row is divided by its own standard deviation, for measurement i
``σ_i = sigma_pos + sigma_pos_ppm · 10⁻⁶ · ‖p_meas,i‖`` [m] for its position rows (a laser tracker's
distance-dependent noise: ``‖p_meas,i‖`` is the measured point's distance from the tracker frame's origin,
:func:`optcal.measurements.position_sigma`) and ``sigma_rot`` [rad] for its rotation rows. The defaults
come from the noise preset ``noise="paper"`` (:data:`optcal.measurements.NOISE_PRESETS`: 1e-6 m, 0 ppm,
1e-3 rad), the same default as ``optcal measure`` and ``optcal simulate``; ``noise="tracker"`` gives
0.02 mm + 5 ppm. Robust losses act on each weighted scalar residual ``z = (r/σ/f)²`` as in
:func:`scipy.optimize.least_squares`: ``cost = ½ f² Σ ρ(z)`` with ``f = f_scale`` (in units of σ) and
``ρ`` one of ``linear``, ``huber``, ``soft_l1``, ``cauchy``. The LLS solver handles robust losses by
iteratively reweighted least squares.

Only the problem's declared parameters (``problem.param_index``) are estimated; every other entry of the
full parameter vector stays at its value in ``p0`` (default: nominal).

Convergence is judged against the noise (:func:`_finish`): a result is a stationary point when one more
Gauss–Newton step would move it by at most 1e-3 standard errors, so exact data (residuals at the rounding
floor) converge and an unconverged fit does not.

Standard errors come from the final weighted Jacobian ``X_w``: ``cov = s² (X_wᵀ X_w)⁻¹`` with
``s² = (weighted RSS) / (N·rows − m)``. When the σ are the true noise levels, ``s² ≈ 1``;
``cov_sigma = (X_wᵀ X_w)⁻¹`` is the covariance assuming the σ are exact. For robust losses the
covariance uses the final IRLS weights and is approximate (an outlier still inflates s²).

Diagnostics (:func:`_diagnostics`; ``result.warnings``, printed by ``optcal identify`` on stderr; a
converged fit stays ``success=True``): assumed σ that the residuals contradict by more than
``chi2_factor``, outlying measurements (standardised residual above ``outlier_threshold``), the
correlation matrix with the pairs above ``rho_threshold``, and the estimates whose standard error
exceeds the identified error.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import types
import weakref

import casadi as ca
import numpy as np

from . import _checks, _ipopt, _signals
from ._compile import compile_function
from .conventions import HESSIANS, IDENTIFICATION_METHODS, LOSSES
from .errors import OptcalError, SolverError
from .problem import Problem
from .results import Result
from .rotations import quaternion_to_matrix, rotation_vector, vee

__all__ = ["identify", "IdentificationResult", "LOSSES", "min_measurements"]

METHODS = IDENTIFICATION_METHODS



@dataclasses.dataclass(kw_only=True, repr=False)
class IdentificationResult(Result):
    """Result of :func:`identify` (a :class:`~optcal.results.Result`, like scipy's ``OptimizeResult``).

    Attributes
    ----------
    success : bool
        True only when the solver converged (LLS: negligible step; IPOPT: an accepted status and a
        verified stationary point).
    status : int
        0 converged; 1 IPOPT converged to an acceptable level (within 1e-3 standard errors); -1 iteration
        limit; -2 solver failure (IPOPT's statuses map as everywhere, :data:`optcal._ipopt.STATUS_OF`).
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
    jac : ndarray, shape (N·rows, m), or None
        Final weighted identification matrix X_w; None above :data:`CHUNK_MEASUREMENTS` measurements (the
        covariance and the diagnostics are then computed chunk by chunk and X_w is never stored).
    rank : int
        Numerical rank of X_w at the solution.
    sigma_pos, sigma_pos_ppm, sigma_rot : float
        The assumed noise: position σ ``sigma_pos`` [m] + ``sigma_pos_ppm`` [ppm] of the distance, rotation σ [rad].
    sigma_position : ndarray, shape (N,)
        Each measurement's position σ [m] (the weights of its position rows are 1/σ).
    warnings : list of str
        Diagnostics worth reading even when ``success`` is True: assumed σ that the residuals
        contradict (by more than ``chi2_factor``), outliers (see :func:`_diagnostics`).
    sigma_factor : dict
        ``{"position": f, "rotation": f}``: √(reduced χ²) of each block of rows, the factor by which
        the residuals exceed the assumed σ (1 when the σ are right).
    outliers : list of dict
        ``{"measurement": k (1-based), "position": z, "rotation": z or None}``: measurements whose
        standardised residual exceeds ``outlier_threshold``.
    correlation : ndarray, shape (m, m)
        Correlation matrix of the estimates (from ``cov``).
    correlated_pairs : list of dict
        ``{"parameters": [a, b], "rho": ρ}`` with ``|ρ| > rho_threshold``, largest first.
    weak_estimates : list of dict
        ``{"parameter": name, "error": identified − nominal, "std": σ}`` where ``std > |error|``: the
        data cannot tell the parameter's error from zero.
    """

    method: str
    loss: str
    problem: str
    names: tuple
    all_names: tuple
    x: np.ndarray
    p: np.ndarray
    parameters: dict
    errors: dict
    std: dict
    x_nominal: np.ndarray
    x_error: np.ndarray
    x_std: np.ndarray
    cov: np.ndarray
    cov_sigma: np.ndarray
    s2: float
    dof: int
    cost: float
    residuals: np.ndarray | None
    residual_position_mm: np.ndarray
    residual_rotation_deg: np.ndarray | None
    rms_position_mm: float
    rms_rotation_deg: float
    jac: np.ndarray | None
    rank: int
    sigma_pos: float
    sigma_rot: float
    f_scale: float
    sigma_pos_ppm: float = 0.0
    sigma_position: np.ndarray | None = None
    warnings: list = dataclasses.field(default_factory=list)
    sigma_factor: dict = dataclasses.field(default_factory=dict)
    outliers: list = dataclasses.field(default_factory=list)
    outlier_threshold: float | None = None
    correlation: np.ndarray | None = None
    correlated_pairs: list = dataclasses.field(default_factory=list)
    rho_threshold: float | None = None
    weak_estimates: list = dataclasses.field(default_factory=list)

    def __repr__(self):
        return (f"IdentificationResult(success={self.success}, status={self.status}, message={self.message!r}, "
                f"nit={self.nit}, rms_position_mm={self.rms_position_mm:.4g})")

    def to_dict(self):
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
            "n_measurements": int(self.residual_position_mm.shape[0]),
            "sigma_pos": float(self.sigma_pos),
            "sigma_pos_ppm": float(self.sigma_pos_ppm),
            "sigma_rot": float(self.sigma_rot),
            "sigma_position": None if self.sigma_position is None else [float(v) for v in self.sigma_position],
            "f_scale": float(self.f_scale),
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
            "warnings": list(self.warnings),
            "sigma_factor": {k: float(v) for k, v in self.sigma_factor.items()},
            "outliers": [dict(o) for o in self.outliers],
            "outlier_threshold": self.outlier_threshold,
            "correlation": {"names": names, "matrix": _json_matrix(self.correlation)},
            "correlated_pairs": [dict(c) for c in self.correlated_pairs],
            "rho_threshold": self.rho_threshold,
            "weak_estimates": [dict(e) for e in self.weak_estimates],
        }

    @classmethod
    def from_dict(cls, data):
        """A result back from its params.json dict (:meth:`to_dict`). Residual vectors and the Jacobian are not
        stored there: ``residuals`` and ``jac`` come back as None."""
        if not isinstance(data, dict):
            raise OptcalError(f"a params.json must be a JSON object, got {type(data).__name__}")
        try:
            names = tuple(data["covariance"]["names"])
            x = np.array([data["parameters"][k] for k in names], dtype=float)
            x_nom = np.array([data["nominal"][k] for k in names], dtype=float)
            full = data["full_parameters"]
            std = np.array([data["std"][k] for k in names], dtype=float)
            cov = np.array(data["covariance"]["matrix"], dtype=float)
            rot = data.get("residual_rotation_deg")
            corr = (data.get("correlation") or {}).get("matrix")
            return cls(success=data["success"], status=data["status"], message=data["message"], nit=data["nit"],
                       method=data["method"], loss=data["loss"], problem=data["problem"], names=names,
                       all_names=tuple(full), x=x, p=np.array(list(full.values()), dtype=float),
                       parameters=dict(zip(names, x.tolist())), errors=dict(zip(names, (x - x_nom).tolist())),
                       std=dict(zip(names, std.tolist())), x_nominal=x_nom, x_error=x - x_nom, x_std=std, cov=cov,
                       cov_sigma=cov / data["s2"] if data["s2"] else np.full_like(cov, np.nan), s2=data["s2"],
                       dof=data["dof"], cost=data["cost"], residuals=None,
                       residual_position_mm=np.array(data["residual_position_mm"], dtype=float),
                       residual_rotation_deg=None if rot is None else np.array(rot, dtype=float),
                       rms_position_mm=data["rms_position_mm"],
                       rms_rotation_deg=math.nan if data["rms_rotation_deg"] is None else data["rms_rotation_deg"],
                       jac=None, rank=len(names), sigma_pos=data["sigma_pos"], sigma_rot=data["sigma_rot"],
                       sigma_pos_ppm=data.get("sigma_pos_ppm", 0.0),
                       sigma_position=(None if data.get("sigma_position") is None
                                       else np.array(data["sigma_position"], dtype=float)),
                       f_scale=data.get("f_scale", 3.0), warnings=list(data.get("warnings", [])),
                       sigma_factor=dict(data.get("sigma_factor", {})), outliers=list(data.get("outliers", [])),
                       outlier_threshold=data.get("outlier_threshold"),
                       correlation=None if corr is None else np.array(corr, dtype=float),
                       correlated_pairs=list(data.get("correlated_pairs", [])),
                       rho_threshold=data.get("rho_threshold"),
                       weak_estimates=list(data.get("weak_estimates", [])))
        except (KeyError, TypeError, ValueError) as exc:
            raise OptcalError(f"params.json: missing or malformed field ({exc})") from None


def _json_matrix(a):
    """A matrix as nested lists with NaN as None (JSON has no NaN)."""
    if a is None:
        return None
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in np.asarray(a, dtype=float)]


# ----------------------------------------------------------------------------------------------
# rotations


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
    value = _checks.finite(value, what)   # a real number: strings and booleans are refused, as in DesignSettings
    if not value > 0:
        raise OptcalError(f"{what} must be positive and finite, got {value}")
    return value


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

_STATIONARY_STEP = 1e-3
"""A result counts as a stationary point when one more Gauss–Newton step would move it by at most this many
standard errors (the step's Mahalanobis length, :func:`_finish`)."""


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


_local = threading.local()
_CACHE_SIZE = 8
_TERMS = weakref.WeakKeyDictionary()   # model -> {(loss, hessian): (cost, cost_grad, hess) Functions}
_TERMS_LOCK = threading.Lock()
def _measurement_terms(model, loss, hessian):
    """One measurement's share of the IPOPT objective, its gradient and its Hessian block.

    Three SX Functions of ``(q[d], y[12 or 3], a, x[m], base[n_all], w[rows], f_scale)``: ``cost``
    (``a · ½ f² Σ ρ(z)``, ``z = (r·w/f)²``, ``r`` the smooth residual of the module docstring),
    ``cost_grad`` (cost and its gradient in ``x``) and ``hess`` (the upper or lower triangle, as this
    CasADi wants it, of the exact Hessian or of the Gauss–Newton matrix
    ``a · Σ ρ'(z) (∂(r·w)/∂x)ᵀ (∂(r·w)/∂x)``). ``y`` is the measured position followed, for pose
    problems, by the measured rotation column-major; ``a`` is 1 for a measurement and 0 for padding; ``w``
    the measurement's row weights (1/σ).
    Compiled through :func:`optcal._compile.compile_function` (cached on disk) when a C compiler is
    present; cached per model, loss and Hessian kind.
    """
    key = (loss, hessian)
    with _TERMS_LOCK:
        per_model = _TERMS.setdefault(model, {})
        if key in per_model:
            return per_model[key]
        triu = _ipopt.nlpsol_convention()["triu"]
        d, rows, m, n_all = model.n_joints, model.n_rows, model.n_params, model.n_all
        q = ca.SX.sym("q", d)
        y = ca.SX.sym("y", 12 if rows == 6 else 3)
        a = ca.SX.sym("a")
        x = ca.SX.sym("x", m)
        base = ca.SX.sym("base", n_all)
        w = ca.SX.sym("w", rows)
        fs = ca.SX.sym("f_scale")
        entries = [base[i] for i in range(n_all)]
        for k, i in enumerate(model.param_index):
            entries[int(i)] = x[k]
        T = model.fk(q, ca.vertcat(*entries))
        r = y[:3] - T[:3, 3]
        if rows == 6:
            A = ca.reshape(y[3:], 3, 3) @ T[:3, :3].T
            r = ca.vertcat(r, vee(A))
        rw = r * w
        z = (rw / fs) ** 2
        if loss == "linear":
            rho, drho = z, ca.SX.ones(rows)
        elif loss == "huber":
            rho = ca.if_else(z <= 1, z, 2 * ca.sqrt(z) - 1)
            drho = ca.if_else(z <= 1, 1, 1 / ca.sqrt(z))
        elif loss == "soft_l1":
            rho, drho = 2 * (ca.sqrt(1 + z) - 1), 1 / ca.sqrt(1 + z)
        else:
            rho, drho = ca.log1p(z), 1 / (1 + z)
        cost = 0.5 * fs**2 * ca.sum1(rho)
        if hessian == "exact":
            H = ca.hessian(cost, x)[0]
        else:
            Jr = ca.jacobian(rw, x)
            H = Jr.T @ (Jr * ca.repmat(drho, 1, m))
        H = ca.densify(a * H)
        H = ca.triu(H) if triu else ca.tril(H)
        ins, names = [q, y, a, x, base, w, fs], ["q", "y", "a", "x", "base", "w", "f_scale"]
        tag = f"{loss}_{'gn' if hessian == 'gauss-newton' else 'exact'}"
        funcs = (ca.Function(f"optcal_ident_cost_{loss}", ins, [a * cost], names, ["cost"]),
                 ca.Function(f"optcal_ident_grad_{loss}", ins, [a * cost, a * ca.gradient(cost, x)], names,
                             ["cost", "grad"]),
                 ca.Function(f"optcal_ident_hess_{tag}", ins, [H], names, ["hess"]))
        funcs = tuple(compile_function(f) for f in funcs)
        per_model[key] = funcs
        return funcs


_BLOCK = 64


def _padded_size(n):
    """Measurements are mapped in blocks of ``_BLOCK``; sizes within one block share a mapped Function."""
    return n if n <= _BLOCK else -(-n // _BLOCK) * _BLOCK


def _mapped_sum(f, n):
    """``f`` evaluated for n measurements (inputs q, y, a, w mapped; the rest shared), outputs summed.

    Two levels (blocks of ``_BLOCK`` measurements, then the blocks), because a one-level map's
    construction time and sparsity patterns grow faster than n.
    """
    shared, outs = [3, 4, 6], list(range(f.n_out()))   # x, base, f_scale; q, y, a and w per measurement
    if n <= _BLOCK:
        return f.map(f"{f.name()}_map{n}", "serial", n, shared, outs)
    inner = f.map(f"{f.name()}_map{_BLOCK}", "serial", _BLOCK, shared, outs)
    return inner.map(f"{f.name()}_map{n}", "serial", n // _BLOCK, shared, outs)


_IPOPT_CHUNK = _padded_size(CHUNK_MEASUREMENTS)
"""Measurements per evaluation of the mapped per-measurement Functions (a multiple of ``_BLOCK``): the
IPOPT objective, its gradient and its Hessian are summed chunk by chunk (:class:`_ChunkedSum`), so their
work memory does not grow with the number of measurements."""


class _Data:
    """The measurements one IPOPT solve sums over (set by :func:`_solve_ipopt`, read by :class:`_ChunkedSum`).

    The arrays are the caller's (no copy); each chunk's inputs ``(Q, Y, a, W)`` of the mapped Functions
    (measurements as columns, padded to :func:`_padded_size` with the chunk's first measurement, ``a = 0``)
    are made when the chunk is evaluated (once, when there is only one chunk).
    """

    def __init__(self, q, pos, rot, W, base, f_scale):
        self.q, self.pos, self.rot, self.W = q, pos, rot, W
        self.base, self.f_scale = ca.DM(base), ca.DM(float(f_scale))
        n = q.shape[0]
        self.slices = [slice(a, min(n, a + _IPOPT_CHUNK)) for a in range(0, n, _IPOPT_CHUNK)]
        self._only = self._chunk(self.slices[0]) if len(self.slices) == 1 else None   # made once

    def chunk(self, sl):
        """``(n_pad, [Q, Y, a, W])`` (DM) for the measurements ``sl``."""
        return self._only if self._only is not None else self._chunk(sl)

    def _chunk(self, sl):
        k = sl.stop - sl.start
        n_pad = _padded_size(k)
        idx = np.r_[np.arange(sl.start, sl.stop), np.full(n_pad - k, sl.start)]
        Y = self.pos[idx].T
        if self.rot is not None:
            Y = np.vstack([Y, self.rot[idx].transpose(0, 2, 1).reshape(n_pad, 9).T])
        active = np.r_[np.ones(k), np.zeros(n_pad - k)][None, :]
        return n_pad, [ca.DM(a) for a in (self.q[idx].T, Y, active, self.W[idx].T)]


class _ChunkedSum(ca.Callback):
    """``x ↦ Σ_measurements f(q, y, a, x, base, w, f_scale)`` for one of :func:`_measurement_terms`'
    Functions ``f``: the mapped sum (:func:`_mapped_sum`) evaluated on one chunk of :data:`_IPOPT_CHUNK`
    measurements after the other and the chunks' outputs added. The measurements are ``holder.data``
    (a :class:`_Data`, set for the duration of a solve); a problem of at most one chunk is one evaluation
    of the same mapped Function the whole problem would use. Runs Python inside CasADi, so it is only
    evaluated with the signals deferred (an interrupt raised in it would come back as a RuntimeError);
    once one is held back (``holder.iterations.caught``, the solver's iteration callback's list), it
    returns NaN without evaluating the other chunks, so an interrupt ends IPOPT within one chunk, not one
    iteration (seconds at 10⁶ measurements), and is then raised by the deferral.
    """

    def __init__(self, name, f, holder):
        ca.Callback.__init__(self)
        self.f, self.holder, self.mapped = f, holder, collections.OrderedDict()
        self.construct(name, {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return self.f.n_out()

    def get_name_in(self, i):
        return "x"

    def get_name_out(self, i):
        return self.f.name_out(i)

    def get_sparsity_in(self, i):
        return self.f.sparsity_in(3)

    def get_sparsity_out(self, i):
        return self.f.sparsity_out(i)

    def _map(self, n_pad):
        g = self.mapped.get(n_pad)
        if g is None:
            g = self.mapped[n_pad] = _mapped_sum(self.f, n_pad)
            while len(self.mapped) > 4:
                self.mapped.popitem(last=False)
        return g

    def eval(self, arg):
        data, x = self.holder.data, arg[0]
        total = None
        for sl in data.slices:
            if self.holder.iterations.caught:   # a signal is held back (optcal._ipopt.Solver.solve): stop now
                return [ca.DM(self.f.sparsity_out(i), np.nan) for i in range(self.f.n_out())]
            n_pad, (Q, Y, A, W) = data.chunk(sl)
            out = self._map(n_pad).call([Q, Y, A, x, data.base, W, data.f_scale])
            total = out if total is None else [t + o for t, o in zip(total, out)]
        return total


def _ipopt_solver(model, n_pad, loss, max_iter, hessian, options=None):
    """An IPOPT solver (:class:`optcal._ipopt.Solver`) for the identification, cached per thread (nlpsol
    objects are not thread-safe) and per nlpsol ``options`` (the tolerances, the user's); the same solver
    serves every number of measurements (``n_pad`` is accepted for the callers' sake and not used).

    The objective is one measurement's cost summed over the measurements by a :class:`_ChunkedSum`
    (the per-measurement Function mapped over a chunk, with the sums taken inside the map), so the
    expression graph has a fixed small size and the work memory a fixed bound whatever their number is;
    the gradient and the Hessian of the Lagrangian (exact, or Gauss–Newton) are given to IPOPT as
    such sums too. The measurements are not in the nlpsol's parameter vector: :func:`_solve_ipopt` sets
    them on ``solver.data`` (``.data``, a :class:`_Data`) for the solve. IPOPT's variables are the
    parameters in standard errors: ``x = x_0 + T u`` with ``T`` whitening the cost's Hessian at ``x_0``
    (:func:`_whitening`; Gauss–Newton: ``J_w T`` has orthonormal columns), and the objective is the cost
    itself, ``½ Σ (weighted residual)²`` (robust: ``½ f² Σ ρ``), so its gradient in ``u`` is the
    Gauss–Newton step in standard errors (:func:`_solve_ipopt`). Parameter vector: ``x_0, vec(T)``.
    """
    cache = getattr(_local, "solvers", None)
    if cache is None:
        cache = _local.solvers = collections.OrderedDict()
    key = (id(model), loss, int(max_iter), hessian, tuple(sorted((options or {}).items())))
    entry = cache.get(key)
    if entry is not None and entry[0] is model:
        cache.move_to_end(key)
        return entry[1]
    conv = _ipopt.nlpsol_convention()
    # the solve's measurements (a _Data) go to holder.data; holder.iterations: the solver's iteration callback
    holder = types.SimpleNamespace(data=None, iterations=types.SimpleNamespace(caught=()))
    sums = tuple(_ChunkedSum(f"optcal_ident_sum{i}_{loss}", f, holder)
                 for i, f in enumerate(_measurement_terms(model, loss, hessian)))
    m = model.n_params
    u = ca.MX.sym("u", m)
    par = ca.MX.sym("p", m + m * m)
    x0, T = par[:m], ca.reshape(par[m:], m, m)
    x = x0 + T @ u
    f = sums[0](x)
    c, g = sums[1](x)
    grad_f = ca.Function("nlp_grad_f", [u, par], [c, T.T @ g] if conv["grad_f_with_f"] else [T.T @ g],
                         ["x", "p"], ["f", "grad_f_x"] if conv["grad_f_with_f"] else ["grad_f_x"])
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0)
    H = sums[2](x)   # one triangle of the Hessian in x
    H = H + H.T - ca.diag(ca.diag(H))
    Hu = T.T @ H @ T
    Hu = ca.triu(Hu) if conv["triu"] else ca.tril(Hu)
    hess_lag = ca.Function("nlp_hess_l", [u, par, lam_f, lam_g], [lam_f * Hu],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
    # The derivatives come from the Functions above; CasADi must not differentiate the (compiled) cost.
    opts = {"ipopt.max_iter": int(max_iter), "ipopt.nlp_scaling_method": "none",
            "grad_f": grad_f, "hess_lag": hess_lag, "no_nlp_grad": True, "calc_lam_p": False,
            "calc_lam_x": False, "calc_f": False, "calc_g": False,
            "show_eval_warnings": False}   # a NaN (an interrupt, or bad data) is IPOPT's status, not a raw line
    solver = _ipopt.Solver("optcal_identify", {"x": u, "p": par, "f": f}, opts, options)
    solver.data, solver.sums = holder, sums   # the callbacks live as long as the solver
    holder.iterations = solver.callback      # its .caught: the signals held back during a solve
    cache[key] = (model, solver)
    while len(cache) > _CACHE_SIZE:
        cache.popitem(last=False)
    return solver


def _whitening(H):
    """``S`` (m, m) with ``Sᵀ H S = I`` for a symmetric positive semi-definite ``H``: with ``x = x_0 + S v`` the
    Hessian ``H`` in x becomes the identity in v. From the eigen-decomposition of the diagonally scaled H;
    eigenvalues below 1e-14 of the largest are raised to it (the Newton step stays exact: IPOPT is given
    the Hessian in the new variables, only the meaning of its tolerance degrades)."""
    H = 0.5 * (H + H.T)
    s = np.sqrt(np.maximum(np.abs(np.diag(H)), 1e-300))
    w, V = np.linalg.eigh(H / np.outer(s, s))
    w = np.maximum(w, 1e-14 * max(float(w[-1]), 1e-300))
    return (V / np.sqrt(w)) / s[:, None]


_IPOPT_TOL = 1e-5         # IPOPT's tol: the Gauss–Newton step left at Solve_Succeeded, in standard errors
_IPOPT_ACCEPTABLE = 1e-3  # IPOPT's acceptable_tol: ... at Solved_To_Acceptable_Level (status 1)


def _solve_ipopt(model, q, pos, rot, p_start, W, loss, f_scale, max_iter, hessian, options=None):
    """IPOPT from ``p_start``: ``(p, nit, status, message)``.

    IPOPT's variables are the parameters in standard errors, ``x = x_0 + T u`` with ``Tᵀ H T = I`` for the
    Hessian H of the cost (Gauss–Newton: ``Σ ρ' J_wᵀJ_w``, the inverse covariance for the assumed σ), and
    its objective is the cost, so the gradient ``g`` in u is the Gauss–Newton step to the optimum, in
    standard errors along the principal directions of the covariance. IPOPT stops when ``‖g‖_∞ ≤ tol``:
    ``tol = 1e-5`` (:data:`_IPOPT_TOL`) leaves no direction more than 1e-5 standard errors from the optimum
    (status 0), whatever the noise level, the number of measurements, the parameters' units or the size
    of the cost (exact data included); ``acceptable_tol = 1e-3`` for 3 iterations is status 1. Smaller
    tolerances are not reliably reachable: the cost's rounding noise (``√(N·rows)`` weighted residuals each
    off by about ``1e-14 m / σ``) hides the decrease of steps below about 1e-3 standard errors from IPOPT's
    line search, so the last verifiable step must land within tol, and one Gauss–Newton step contracts the
    error by a factor that grows with σ_rot and the nonlinearity (1e-5 .. 1e-4 for the paper's noise).
    T is found from H at the start; H changes on the way to the optimum (much, for badly conditioned
    problems), so when IPOPT stops short of ``tol`` it is run once more from where it ended, with T found
    there: its first convergence test is then the Gauss–Newton step at that point. ``options``: the user's
    IPOPT options (checked), over these defaults.
    """
    n = q.shape[0]
    m = model.n_params
    n_pad = _padded_size(n)
    options = {"ipopt.tol": _IPOPT_TOL, "ipopt.acceptable_tol": _IPOPT_ACCEPTABLE,
               "ipopt.acceptable_iter": 3, **(options or {})}
    solver = _ipopt_solver(model, n_pad, loss, max_iter, hessian, options)
    hess = solver.function.get_function("nlp_hess_l")

    def par(x0, T):
        return np.concatenate([x0, T.ravel(order="F")])

    def whitened(x0, T):   # T' with T'ᵀ H(x0) T' = I, from the Hessian in the current variables
        caught = solver.callback.caught = []   # as in Solver.solve: the Callbacks stop when a signal came
        try:
            with _signals.deferred(pending=caught):
                Hu = np.array(hess(np.zeros(m), par(x0, T), 1.0, np.zeros(0)))
        finally:
            solver.callback.caught = ()
        Hu = Hu + Hu.T - np.diag(np.diag(Hu))
        return T @ _whitening(Hu)

    solver.data.data = _Data(q, pos, rot, W, p_start, f_scale)
    try:
        return _ipopt_runs(model, solver, whitened, par, p_start, max_iter)
    finally:
        solver.data.data = None   # the solver is cached: do not keep the measurements alive


def _ipopt_runs(model, solver, whitened, par, p_start, max_iter):
    """:func:`_solve_ipopt`'s one or two IPOPT runs: ``(p, nit, status, message)``."""
    m = model.n_params
    x0 = p_start[model.param_index]
    T = whitened(x0, np.eye(m))
    nit, runs = 0, 0
    while True:
        sol, stats = solver.solve(x0=np.zeros(m), p=par(x0, T))
        x1 = x0 + T @ np.asarray(sol["x"]).ravel()
        ret = str(stats.get("return_status", "unknown"))
        nit += int(stats.get("iter_count", 0))
        status = _ipopt.status_code(ret)
        runs += 1
        if status in (0, -1) or runs == 2 or not np.all(np.isfinite(x1)) or nit >= max_iter:
            break
        x0, T = x1, whitened(x1, T)
    p = p_start.copy()
    p[model.param_index] = x1
    if status == 0:
        message = f"converged: IPOPT {ret}"
    elif status == -1:
        message = f"IPOPT {ret} ({max_iter})"
    else:
        message = f"IPOPT {ret}"
    return p, nit, status, message


# ----------------------------------------------------------------------------------------------
# public entry point


def _noise_sigmas(noise, sigma_pos, sigma_rot, sigma_pos_ppm=None):
    """The weighting σ: ``(sigma_pos [m], sigma_rot [rad], sigma_pos_ppm [ppm])``, the preset's values unless
    overridden (σ must be positive, the ppm non-negative)."""
    from .noise import NOISE_PRESETS, noise_levels, noise_ppm

    s_pos, s_rot, _ = noise_levels(noise, sigma_pos, sigma_rot)
    ppm = noise_ppm(noise, sigma_pos_ppm)
    for what, value, given in (("sigma_pos", s_pos, sigma_pos), ("sigma_rot", s_rot, sigma_rot)):
        if given is None and not value > 0:
            raise OptcalError(f"noise preset {noise!r} has {what} = {value:g}: identification weights the "
                              f"residuals by 1/sigma, give {what} (one of {tuple(NOISE_PRESETS)} or a value)")
    return _positive(s_pos, "sigma_pos"), _positive(s_rot, "sigma_rot"), ppm


def identify(problem: Problem, q, measured=None, *, method="ipopt", sigma_pos=None, sigma_rot=None, noise="paper",
             sigma_pos_ppm=None, loss="linear", f_scale=3.0, p0=None, max_iter=None, xtol=1e-10, check_limits=True,
             raise_on_failure=False, hessian="gauss-newton", chi2_factor=3.0, outlier_threshold=5.0,
             rho_threshold=0.95, ipopt_options=None):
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
        Names here (``method``, ``loss``, ``hessian``, ``noise``) match in any case, as in
        :class:`~optcal.doe.DesignSettings`; numbers must be real numbers (``"3"`` is refused).
    sigma_pos : float, optional
        Standard deviation of a measured position coordinate [m] (default: the ``noise`` preset's), the
        distance-independent part.
    sigma_rot : float, optional
        Standard deviation of a measured rotation component [rad] (default: the ``noise`` preset's).
    noise : str
        A preset of :data:`optcal.measurements.NOISE_PRESETS` giving the default σ (``"paper"``:
        1e-6 m, 1e-3 rad, the same default as ``optcal measure`` and ``optcal simulate``; ``"tracker"``:
        2e-5 m + 5 ppm, 1.75e-4 rad).
    sigma_pos_ppm : float, optional
        Distance-dependent part of the position σ [ppm] (default: the preset's, 0 except ``tracker``):
        measurement i's position rows have ``σ_i = sigma_pos + sigma_pos_ppm · 10⁻⁶ · ‖p_meas,i‖``, with
        ``‖p_meas,i‖`` its distance from the tracker frame's origin (module docstring).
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
    hessian : {"gauss-newton", "exact"}
        IPOPT only: the Hessian given to IPOPT, ``Σ ρ' JᵀJ`` (default; cheaper per iteration and as
        accurate: the cost and its gradient are exact either way) or the exact second derivatives.
    chi2_factor : float
        ``k`` (> 1) of the σ check: a warning when the residuals say the assumed σ are off by more than
        a factor k (see :func:`_diagnostics`).
    outlier_threshold : float
        A measurement whose standardised position or rotation residual exceeds this is reported as an
        outlier (default 5: for a correct σ a 3-dof χ exceeds 5 with probability 1.4e-5).
    rho_threshold : float
        Parameter pairs whose correlation exceeds this in magnitude are reported (default 0.95).
    ipopt_options : dict, optional
        IPOPT only: extra IPOPT options (``{"max_iter": 500}``, names with or without the ``ipopt.``
        prefix), over optcal's defaults (``tol`` 1e-5, ``acceptable_tol`` 1e-3, both in standard errors of
        the estimate: :func:`_solve_ipopt`); ignored by LLS.
        An option IPOPT does not know or refuses is an OptcalError.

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
    # names case-insensitively and numbers as real numbers, as DesignSettings checks them (optcal._checks)
    method = _checks.choice(method, METHODS, "identification method")
    loss = _checks.choice(loss, LOSSES, "loss")
    hessian = _checks.choice(hessian, HESSIANS, "hessian")
    if max_iter is not None:
        max_iter = _checks.whole(max_iter, "max_iter", minimum=1)
    xtol = _positive(xtol, "xtol")
    for flag, value in (("check_limits", check_limits), ("raise_on_failure", raise_on_failure)):
        if not isinstance(value, (bool, np.bool_)):
            raise OptcalError(f"{flag} must be True or False, got {value!r}")
    ipopt_options = _ipopt.user_options(ipopt_options)
    sigma_pos, sigma_rot, sigma_pos_ppm = _noise_sigmas(noise, sigma_pos, sigma_rot, sigma_pos_ppm)
    f_scale = _positive(f_scale, "f_scale")
    if f_scale > 1e6:
        raise OptcalError(f"f_scale must be at most 1e6 (in units of sigma; beyond it every loss is the linear one), "
                          f"got {f_scale:g}")
    chi2_factor = _positive(chi2_factor, "chi2_factor")
    if chi2_factor <= 1:
        raise OptcalError(f"chi2_factor must be greater than 1, got {chi2_factor:g}")
    outlier_threshold = _positive(outlier_threshold, "outlier_threshold")
    rho_threshold = _positive(rho_threshold, "rho_threshold")
    if rho_threshold >= 1:
        raise OptcalError(f"rho_threshold must lie in (0, 1), got {rho_threshold:g}")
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
    from .noise import position_sigma

    sigma_i = position_sigma(sigma_pos, sigma_pos_ppm, pos)   # (n,) [m]
    if not np.all(np.isfinite(sigma_i)):
        raise OptcalError(f"the weighted residuals at the start point overflow (largest measured |position| "
                          f"{np.max(np.abs(pos)):g} m, its distance-dependent sigma is not finite): check the "
                          "measurements' units (metres) and sigma_pos_ppm")
    W = np.empty((n, rows))
    W[:, :3] = (1.0 / sigma_i)[:, None]
    W[:, 3:] = 1.0 / sigma_rot

    R0, _ = _factor(model, q, p_start, W, check=True)   # X_w = Q R0: the same column norms and dependencies
    norms = np.linalg.norm(R0, axis=0)
    scale = np.where(norms > 1e-12 * max(norms.max(), 1e-300), norms, np.inf)  # a zero column stays zero
    s0 = np.linalg.svd(R0 / scale, compute_uv=False)
    rank0 = int(np.sum(s0 > 1e-9 * s0[0])) if s0[0] > 0 else 0
    if rank0 < model.n_params:
        raise OptcalError(f"these {n} configurations do not identify the {model.n_params} parameters: the "
                          f"identification matrix has rank {rank0} (choose other or more configurations)")

    with np.errstate(over="ignore", invalid="ignore"):
        r0 = _residuals(model, q, pos, rot, p_start) * W
        finite0 = bool(np.all(np.isfinite(r0)) and np.isfinite(np.sum(r0**2)))
    if not finite0:
        raise OptcalError(f"the weighted residuals at the start point overflow (largest measured |position| "
                          f"{np.max(np.abs(pos)):g} m): check the measurements' units (metres) and sigma_pos / "
                          "sigma_rot")

    if method == "lls":
        p, nit, status, message = _solve_lls(model, q, pos, rot, p_start, W, loss, f_scale,
                                             50 if max_iter is None else int(max_iter), xtol)
    else:
        p, nit, status, message = _solve_ipopt(model, q, pos, rot, p_start, W, loss, f_scale,
                                               200 if max_iter is None else int(max_iter), hessian, ipopt_options)

    result, share = _finish(problem, q, pos, rot, p, W, loss, f_scale, method, nit, status, message, sigma_pos,
                            sigma_rot)
    result.sigma_pos_ppm, result.sigma_position = float(sigma_pos_ppm), sigma_i
    for key, value in _diagnostics(result, chi2_factor, outlier_threshold, rho_threshold, share).items():
        setattr(result, key, value)
    if raise_on_failure and not result.success:
        raise SolverError(f"identification ({method}) did not converge: {result.message}")
    return result


_MEDIAN_CHI3 = 1.5381722544550522   # median of a 3-dof χ, √(chi2.ppf(0.5, 3)) (tested)
_CHI2_ALPHA = 1e-3


def _chi2_cdf_sf(x, k):
    """``(P(X ≤ x), P(X > x))`` for X ~ χ²_k (k > 0 real), via the regularised incomplete gamma function.

    Series for ``x/2 < k/2 + 1``, Lentz's continued fraction otherwise (Numerical Recipes §6.2); both
    tails are computed directly, so small tail probabilities keep their relative accuracy. (Written out
    here so that identification does not import scipy.stats, which costs about half a second.)
    """
    a, y = 0.5 * k, 0.5 * x
    if y <= 0:
        return 0.0, 1.0
    log_front = a * math.log(y) - y - math.lgamma(a)
    if y < a + 1:
        term = total = 1.0 / a
        ap = a
        for _ in range(10000):
            ap += 1
            term *= y / ap
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        p = total * math.exp(log_front)
        return p, 1.0 - p
    tiny = 1e-300
    b = y + 1 - a
    c, d = 1 / tiny, 1 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-16:
            break
    q = math.exp(log_front) * h
    return 1.0 - q, q


def _diagnostics(res, chi2_factor, outlier_threshold, rho_threshold, share):
    """σ check, outliers, correlations and weak estimates of a finished identification.

    - **σ check.** With correct σ the reduced χ² ``s²`` (weighted RSS / dof, every row weighted by its
      own measurement's σ) is about 1. It is taken
      per block of rows (position rows, rotation rows): ``s²_block`` = the block's weighted RSS / its
      share of the dof, ``Σ (1 − h_ii)`` over its rows with ``h_ii`` the leverages of the weighted fit
      (the shares add up to ``N·rows − m``), and ``sigma_factor[block] = √s²_block`` says by what factor
      the residuals exceed the assumed σ. A warning is given when a factor lies outside ``[1/k, k]`` (``k = chi2_factor``)
      *and* the χ² test rejects the assumed σ at the 0.1 % level (with few degrees of freedom s²
      scatters widely), naming the factor and the σ the residuals suggest (``σ · factor``). Flagged
      outliers are left out of this check. When one block's σ is far off, the relative weighting of
      the blocks is off too and the other block's residuals include misfit: the suggested σ are a
      first estimate, to be checked by a second run.
    - **Outliers.** Per measurement, the norm of its position residual / its own σ_pos (with a
      distance-dependent σ, ``res.sigma_position``) and of its rotation residual / σ_rot; for a correct σ each is a 3-dof χ (slightly less: the fit absorbs part of the
      noise). The σ are first scaled up by the block's robust spread (median of those norms / the
      median of a 3-dof χ) when that exceeds 1, so that a σ which is simply too small is reported once
      by the σ check, not as n outliers. Measurements whose standardised position or rotation size
      exceeds ``outlier_threshold`` are listed (1-based numbers), with a warning suggesting a robust loss.
    - **Correlations** from ``cov``: ``correlation`` (m×m), pairs with ``|ρ| > rho_threshold``.
    - **Weak estimates**: parameters whose standard error exceeds the identified error
      ``|identified − nominal|`` (the estimate's magnitude as an error parameter: the data do not tell
      it from zero).
    """
    names, m = list(res.names), len(res.names)
    out = {"warnings": [], "outliers": [], "sigma_factor": {}, "correlation": np.full((m, m), np.nan),
           "correlated_pairs": [], "weak_estimates": [], "rho_threshold": float(rho_threshold),
           "outlier_threshold": float(outlier_threshold), "chi2_factor": float(chi2_factor)}
    r = res.residuals
    if not np.all(np.isfinite(r)) or not np.all(np.isfinite(res.cov)):
        return out
    n, rows = r.shape
    sigma_p = (np.full(n, float(res.sigma_pos)) if res.sigma_position is None
               else np.asarray(res.sigma_position, dtype=float))   # each measurement's position σ [m]
    ppm = float(res.sigma_pos_ppm or 0.0)
    sigmas = {"position": (sigma_p, "m", "sigma_pos"), "rotation": (np.full(n, float(res.sigma_rot)), "rad", "sigma_rot")}
    blocks = {"position": slice(0, 3)} if rows == 3 else {"position": slice(0, 3), "rotation": slice(3, 6)}
    # outliers
    z = {}
    for block, sl in blocks.items():
        raw = np.linalg.norm(r[:, sl], axis=1) / sigmas[block][0]
        srt = np.sort(raw)   # the median (np.median imports numpy.ma on first use: 40 ms)
        median = 0.5 * float(srt[(n - 1) // 2] + srt[n // 2])
        z[block] = raw / max(1.0, median / _MEDIAN_CHI3)
    flagged = np.flatnonzero(np.any([zb > outlier_threshold for zb in z.values()], axis=0))
    for i in flagged:
        out["outliers"].append({"measurement": int(i) + 1, "position": float(z["position"][i]),
                                "rotation": float(z["rotation"][i]) if "rotation" in z else None})
    if flagged.size:
        worst = sorted(out["outliers"], key=lambda o: -max(o["position"], o["rotation"] or 0.0))
        listed = ", ".join(f"{o['measurement']} (" + ", ".join(f"{b} {o[b]:.3g}" for b in blocks) + ")"
                           for o in worst[:10])
        more = f" and {len(worst) - 10} more" if len(worst) > 10 else ""
        head = (f"{flagged.size} of {n} measurements look like outliers (standardised residual above "
                f"{outlier_threshold:g}): measurement {listed}{more}")
        if res.loss == "linear":
            out["warnings"].append(head + "; with the linear loss they pull the whole fit: check them, or use a "
                                          "robust loss (loss 'huber' or 'soft_l1', CLI --loss huber)")
        else:
            out["warnings"].append(head + f"; the {res.loss} loss down-weights them: check them")
    # σ check, per block, on the measurements not flagged (robust losses: the IRLS-weighted RSS, as in s²)
    sig_rows = np.empty((n, rows))
    sig_rows[:, :3] = sigma_p[:, None]
    sig_rows[:, 3:] = res.sigma_rot
    rw = (r / sig_rows).ravel()
    _, drho = _cost(rw, res.loss, res.f_scale)
    wrss = (drho * rw**2).reshape(n, rows)
    # each block's share of the dof: Σ (1 − h_ii) over its rows (``share``: 1 − h_ii, h the leverages of the
    # IRLS-weighted fit, from :func:`_finish`)
    inlier = np.ones(n, dtype=bool)
    if 0 < flagged.size < n:
        inlier[flagged] = False
    off = []
    for block, sl in blocks.items():
        df = max(float(share[inlier, sl].sum()), 1e-3)
        stat = float(wrss[inlier, sl].sum())
        factor = math.sqrt(stat / df)
        out["sigma_factor"][block] = factor
        _, unit, key = sigmas[block]
        sigma = res.sigma_pos if block == "position" else res.sigma_rot
        if block == "position" and ppm > 0:
            assumed = f"{key} = {sigma:.3g} m + {ppm:.3g} ppm"
            suggested = f"{key} ~ {sigma * factor:.2g} m + {ppm * factor:.2g} ppm"
        else:
            assumed, suggested = f"{key} = {sigma:.3g} {unit}", f"{key} ~ {sigma * factor:.2g} {unit}"
        below, above = _chi2_cdf_sf(stat, df)
        if factor > chi2_factor and above < _CHI2_ALPHA:
            off.append(f"{block} residuals are {factor:.3g}x the assumed {assumed} "
                       f"(they suggest {suggested}, a first estimate: re-run with it)")
        elif factor == 0:   # exact data (simulated without noise): nothing to suggest, and no division by 0
            off.append(f"{block} residuals are zero: the data fit exactly (noise-free data?), far below the "
                       f"assumed {assumed}")
        elif factor < 1 / chi2_factor and below < _CHI2_ALPHA:
            off.append(f"{block} residuals are {factor:.3g}x the assumed {assumed}, "
                       f"{1 / factor:.3g}x smaller (they suggest {suggested}, a first estimate: re-run with it)")
    if off:
        out["warnings"].append(f"the assumed noise levels look off by more than a factor {chi2_factor:g} "
                               f"(reduced chi^2 s^2 = {res.s2:.3g}, dof {res.dof}"
                               + ("; outliers left out of this check" if not inlier.all() else "") + "): "
                               + "; ".join(off)
                               + "; give the instrument's noise levels (sigma_pos / sigma_pos_ppm / sigma_rot, CLI "
                               "--sigma-pos / --sigma-ppm / "
                               "--sigma-rot)")
    # correlations and weak estimates
    std = res.x_std
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = res.cov / np.outer(std, std)
    corr = np.clip(corr, -1.0, 1.0)
    np.fill_diagonal(corr, 1.0)
    out["correlation"] = corr
    pairs = [(abs(corr[i, j]), i, j) for i in range(m) for j in range(i + 1, m) if abs(corr[i, j]) > rho_threshold]
    out["correlated_pairs"] = [{"parameters": [names[i], names[j]], "rho": float(corr[i, j])}
                               for _, i, j in sorted(pairs, key=lambda t: (-t[0], t[1], t[2]))]
    out["weak_estimates"] = [{"parameter": names[k], "error": float(res.x_error[k]), "std": float(std[k])}
                             for k in range(m) if std[k] > abs(res.x_error[k])]
    return out


def _finish(problem, q, pos, rot, p, W, loss, f_scale, method, nit, status, message, sigma_pos, sigma_rot):
    """The result at ``p``: covariance, rank, the stationarity check; and each row's share of the dof.

    Stationarity is judged against the noise: ``decrease = ½ gᵀ (XᵀX)⁺ g`` (g the gradient of the weighted
    cost, X the IRLS-weighted identification matrix) is the cost decrease one more Gauss–Newton step would
    bring, and ``2·decrease`` the squared length of that step in standard errors when the σ are right
    (``s² = 1``). The point counts as stationary when that step is at most :data:`_STATIONARY_STEP`
    standard errors, ``decrease ≤ ½ · _STATIONARY_STEP² · max(s², 1)`` (the standard errors are those of
    the assumed σ when the residuals are smaller, e.g. exact data at the rounding floor, and the larger
    ones of ``s²`` otherwise). IPOPT minimises the sin(angle) form of the rotation residual, whose
    optimum differs from the rotation-vector optimum by a relative O(angle²): ``½ (θ_max²)² ‖r‖²`` is
    allowed on top for pose problems.

    Returns
    -------
    result : IdentificationResult
    share : ndarray (N, rows)
        ``1 − h_ii``, h the leverages of the IRLS-weighted fit (each row's share of the dof).
    """
    model = problem.model
    n, rows, m = q.shape[0], model.n_rows, model.n_params
    names = tuple(model.parameters)
    finite = np.all(np.isfinite(p))
    r = _residuals(model, q, pos, rot, p) if finite else np.full((n, rows), np.nan)
    rw = (r * W).ravel()
    cost, drho = _cost(rw, loss, f_scale) if finite else (math.nan, np.ones(n * rows))
    dof = n * rows - m
    jac, share = None, np.full((n, rows), np.nan)
    if finite and n <= CHUNK_MEASUREMENTS:   # small enough to keep X_w itself (result.jac)
        jac = _weighted_jacobian(model, q, p, W, slice(None))
    try:
        if not finite:
            raise np.linalg.LinAlgError("non-finite parameters")
        sw = np.sqrt(drho)
        R, z = _factor(model, q, p, W, sw, rw * sw)
        _, s, Vt = np.linalg.svd(R)
    except np.linalg.LinAlgError:
        rank, cov_sigma, s2, stationary = 0, np.full((m, m), np.nan), math.nan, False
    else:
        rank = _rank(s, (n * rows, m))
        with np.errstate(divide="ignore"):
            cov_sigma = (Vt.T / np.where(s > 0, s, np.nan) ** 2) @ Vt
        s2 = float(np.sum(drho * rw**2) / dof)
        decrease = 0.5 * float(z @ z)
        allowance = (0.5 * float(np.max(np.abs(r[:, 3:]))) ** 4 * float(np.sum(drho * rw**2))
                     if rows == 6 else 0.0)
        stationary = decrease <= 0.5 * _STATIONARY_STEP**2 * max(s2, 1.0) + allowance
        # leverages h = ‖row of X V S⁻¹‖² over the non-zero singular values
        tol = max(n * rows, m) * np.finfo(float).eps * s[0] * 1e3 if s.size and s[0] > 0 else math.inf
        keep = s > tol
        proj = Vt[keep].T / s[keep]
        for sl in _chunks(n):
            rsl = slice(sl.start * rows, sl.stop * rows)
            X = (jac[rsl] if jac is not None else _weighted_jacobian(model, q, p, W, sl)) * sw[rsl, None]
            share[sl] = (1.0 - np.sum((X @ proj) ** 2, axis=1)).reshape(-1, rows)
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
        jac=jac, rank=int(rank), sigma_pos=sigma_pos, sigma_rot=sigma_rot, f_scale=float(f_scale)), share
