"""The result of an identification (:class:`IdentificationResult`), its JSON form (``params.json``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import OptcalError
from ..results import Result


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
