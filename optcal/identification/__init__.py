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

One module per job: :mod:`.result` (:class:`IdentificationResult`), :mod:`.lls` (residuals, losses, the
chunked QR factorisation and the LLS solver), :mod:`.ipopt` (the IPOPT solver and its chunked callbacks),
:mod:`.diagnostics` (the result at the solution: covariance, stationarity, the χ² and outlier checks); this
module checks the input and runs them (:func:`identify`).
"""

from __future__ import annotations

import numpy as np

from .. import _checks, _ipopt
from ..conventions import HESSIANS, IDENTIFICATION_METHODS, LOSSES
from ..errors import OptcalError, SolverError
from ..problem import Problem
from ..rotations import quaternion_to_matrix
from .diagnostics import _diagnostics, _finish
from .ipopt import _solve_ipopt
from .lls import _factor, _residuals, _solve_lls
from .result import IdentificationResult
# the submodules' other names, importable from here as before the split (tests and callers use them)
from .diagnostics import _CHI2_ALPHA, _MEDIAN_CHI3, _STATIONARY_STEP, _chi2_cdf_sf  # noqa: F401
from .ipopt import (_BLOCK, _CACHE_SIZE, _IPOPT_ACCEPTABLE, _IPOPT_CHUNK, _IPOPT_TOL, _TERMS, _TERMS_LOCK,  # noqa: F401
                    _ChunkedSum, _Data, _ipopt_runs, _ipopt_solver, _local, _mapped_sum, _measurement_terms,
                    _padded_size, _whitening)
from .lls import CHUNK_MEASUREMENTS, _chunks, _cost, _pinv_solve, _rank, _rho, _weighted_jacobian  # noqa: F401
from .result import _json_matrix  # noqa: F401

__all__ = ["identify", "IdentificationResult", "LOSSES", "min_measurements"]

METHODS = IDENTIFICATION_METHODS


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
# public entry point


def _noise_sigmas(noise, sigma_pos, sigma_rot, sigma_pos_ppm=None):
    """The weighting σ: ``(sigma_pos [m], sigma_rot [rad], sigma_pos_ppm [ppm])``, the preset's values unless
    overridden (σ must be positive, the ppm non-negative)."""
    from ..noise import NOISE_PRESETS, noise_levels, noise_ppm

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
    from ..noise import position_sigma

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
