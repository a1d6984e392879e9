"""Design criteria: "larger is better" scores of an information matrix, with fast rank-q updates.

For a design S of configurations with identification Jacobian blocks J_c (q×m) the information matrix
is M = Σ_{c∈S} J_cᵀJ_c (m×m). The criteria, each a score to *maximise*:

========  =====================  ==================================================================
name      score of M             meaning
========  =====================  ==================================================================
``O3``    λmin(M)                the paper's criterion (O3 = √λmin, E-optimality)
``D``     log det M              D-optimality (O1 = det(M)^(1/2m)/√n); ``"O1"`` is an alias
``A``     −tr(M⁻¹)               A-optimality: the summed variance of the identified parameters
``V``     −tr(W M⁻¹)             the mean predicted variance of the end-effector position over a set of
                                 validation configurations, W = (1/N_v) Σ_v G_vᵀG_v with G_v (3×m)
                                 the position rows of the identification Jacobian at configuration v
========  =====================  ==================================================================

``V`` is the linearised expectation of δ_D² (squared end-effector position error after calibration,
averaged over the validation configurations): with identified-parameter covariance M⁻¹ the position
error at v has covariance G_v M⁻¹ G_vᵀ, whose trace averaged over v is tr(W M⁻¹).

Units. With the blocks weighted by the measurement standard deviations (:func:`weight_rows`: position
rows divided by σ_pos [m], rotation rows by σ_rot [rad]) M⁻¹ is the covariance of the identified
parameters (SI: m², rad²), tr(M⁻¹) mixes them, and tr(W M⁻¹) is in m² when W is built from
*unweighted* position rows (m per parameter unit), as :func:`validation_weight` does. Unweighted blocks
give the same quantities per unit measurement variance (σ = 1 m and 1 rad).

Distance-dependent noise (a laser tracker, ``sigma_pos_ppm`` > 0): each configuration's position rows
are divided by its own σ_p(q) = σ_pos + ppm·10⁻⁶·‖p(q)‖, with p(q) the measured point (the tool-frame
origin at the nominal parameters) in the measurement frame, i.e. its distance from the tracker frame's
origin: the σ that :func:`optcal.measurements.simulate_measurements` draws with and
:func:`optcal.identify` weights with (:func:`optcal.measurements.position_sigma`). :class:`RowWeights`
holds that weighting and gives the weights of any configurations (numbers, or a CasADi expression for
the polish); M⁻¹ is then again the covariance of the weighted least-squares estimate.

Fast updates (every criterion has batched addition and removal scores, equal to direct m×m
evaluation): D by the determinant lemma, A and V by Sherman–Morrison–Woodbury
(:func:`optcal.doe._pool.update_terms`: one q×q determinant and one q×q solve per candidate). For O3 the
exact λmin of each updated matrix needs an m×m eigenvalue problem; the exchange avoids most of them by
Rayleigh–Ritz bounds and pruning (:func:`optcal.doe.exchange.best_addition`).

Each score comes with log det of the same updated matrix, so the O1 ≥ O1ˢ constraint (a log det
threshold, :func:`optcal.doe._pool.logdet_threshold`) can be checked alongside any criterion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import OptcalError
from ..noise import position_sigma
from . import _pool
from ._pool import _update_terms, add_lmin_exact, lmin, pd_factor, remove_scores, slogdet_pd, update_terms

__all__ = ["CRITERIA", "Criterion", "criterion_name", "make_criterion", "weight_rows", "validation_weight",
           "RowWeights"]

CRITERIA = ("O3", "D", "A", "V")
"""Canonical criterion names."""

_ALIASES = {"O1": "D"}


def criterion_name(criterion):
    """The canonical name (``O3``, ``D``, ``A``, ``V``) of a criterion given in any case (``O1`` → ``D``).

    Raises
    ------
    OptcalError
        For anything else, listing the valid names.
    """
    if isinstance(criterion, Criterion):
        return criterion.name
    if isinstance(criterion, str):
        key = criterion.upper()
        key = _ALIASES.get(key, key)
        if key in CRITERIA:
            return key
    raise OptcalError(f"unknown criterion {criterion!r}; expected one of {', '.join(CRITERIA)} "
                      f"(any case; O1 is an alias of D)")


def _check_weight(W, m=None):
    try:
        W = np.array(W, dtype=float)
    except (TypeError, ValueError):
        raise OptcalError("the V criterion's weight W must be a numeric m×m matrix") from None
    if W.ndim != 2 or W.shape[0] != W.shape[1] or (m is not None and W.shape[0] != m):
        want = f"({m}, {m})" if m is not None else "(m, m)"
        raise OptcalError(f"the V criterion's weight W must have shape {want}, got {W.shape}")
    if not np.all(np.isfinite(W)):
        raise OptcalError("the V criterion's weight W has non-finite entries")
    scale = max(float(np.abs(W).max()), 1e-300)
    if np.abs(W - W.T).max() > 1e-10 * scale:
        raise OptcalError("the V criterion's weight W must be symmetric")
    W = 0.5 * (W + W.T)
    w = np.linalg.eigvalsh(W)
    if w[0] < -1e-10 * max(w[-1], 1e-300):
        raise OptcalError("the V criterion's weight W must be positive semidefinite")
    if w[-1] <= 0:
        raise OptcalError("the V criterion's weight W is zero")
    return W


def _sqrt_factor(W):
    """R (m, r) with W = R Rᵀ, from the eigen-decomposition (eigenvalues ≤ 1e-14·max dropped)."""
    w, U = np.linalg.eigh(W)
    keep = w > 1e-14 * w[-1]
    return U[:, keep] * np.sqrt(w[keep])


def _factor(M, factor):
    F = pd_factor(M) if factor is None else factor
    if F is None:
        raise OptcalError("the information matrix has non-finite entries")
    return F


def _chunked(fn, J_sub, axis=0, rows=None):
    """Concatenate ``fn`` over chunks of the candidate blocks (bounded temporaries)."""
    k = J_sub.shape[0]
    if k == 0:
        return np.empty((0,) if rows is None else (rows, 0))
    step = _pool._CHUNK
    if k <= step:
        return fn(J_sub)
    return np.concatenate([fn(J_sub[s:s + step]) for s in range(0, k, step)], axis=axis)


def _margin(a, yy, value):
    """Rounding margin of a log det (or, times tr(W M⁻¹), of a trace) of M + J̃_cᵀJ̃_c when the whitened
    blocks are off by ‖Y_c − Ỹ_c‖_F ≤ a: a·(2‖Ỹ_c‖_F + a) (see :meth:`Criterion.add_scores_margin`),
    with 1 % and 1e-12·|value| to spare for the float64 arithmetic."""
    return 1.01 * a * (2.0 * np.sqrt(np.maximum(yy, 0.0)) + a) + 1e-12 * (1.0 + np.abs(value))


class Criterion:
    """A design criterion: a score of the information matrix M, larger is better.

    Use :func:`make_criterion` to build one. Subclasses implement :meth:`value`, :meth:`add_scores` and
    :meth:`remove_scores`; all three agree with direct m×m evaluation.
    """

    name = ""
    description = ""

    def value(self, M):
        """Score of symmetric matrices M (..., m, m): float or array (...)."""
        raise NotImplementedError

    def add_scores(self, M, J_sub, factor=None):
        """Scores and log dets of M + J_cᵀJ_c for blocks J_sub (k, q, m): two arrays (k,)."""
        raise NotImplementedError

    def remove_scores(self, M, J_sub, factor=None):
        """Scores and log dets of M − J_cᵀJ_c for blocks J_sub (k, q, m) of members of the set: (k,), (k,).

        −inf where the reduced matrix is not positive definite (O3: its λmin, which may be ≤ 0).
        """
        raise NotImplementedError

    def add_scores_margin(self, M, J_sub, a, factor=None):
        """:meth:`add_scores` of rounded blocks J̃_c and margins: (scores, logdets, score margins, logdet
        margins), each (k,). D, A and V only.

        ``a`` (k,) bounds ‖(J_c − J̃_c) L⁻ᵀ‖_F for M = L Lᵀ. With Y = J L⁻ᵀ and E = ỸᵀỸ − YᵀY,
        ‖E‖_* and ‖E‖₂ are at most a·(2‖Ỹ‖_F + a); log det(I + YᵀY) moves by at most ‖E‖_* (its gradient
        (I + YᵀY)⁻¹ has norm ≤ 1), and tr(W(M + B_c)⁻¹) = tr(CᵀC) − tr(Cᵀ(I + YᵀY)⁻¹C) (C = L⁻¹R) by at
        most ‖C‖²_F·‖E‖₂ (resolvent identity). So the exact scores lie within the margins of the rounded ones.
        """
        raise NotImplementedError

    def __repr__(self):
        return f"<criterion {self.name}: {self.description}>"


class _O3(Criterion):
    name = "O3"
    description = "maximise lambda_min(M) (O3 = sqrt(lambda_min))"

    def value(self, M):
        out = lmin(np.asarray(M, dtype=float))
        return float(out) if np.ndim(out) == 0 else out

    def add_scores(self, M, J_sub, factor=None):
        F = _factor(M, factor)
        return add_lmin_exact(M, J_sub), _chunked(lambda Jc: update_terms(F, Jc, 1.0)[0], J_sub)

    def remove_scores(self, M, J_sub, factor=None):
        return remove_scores(M, J_sub)


class _RankQ(Criterion):
    """A criterion whose additions and removals are scored by rank-q updates, ``_scores(M, J_sub, factor, ±1)``."""

    def _scores(self, M, J_sub, factor, sign):
        raise NotImplementedError

    def add_scores(self, M, J_sub, factor=None):
        return self._scores(M, J_sub, factor, 1.0)

    def remove_scores(self, M, J_sub, factor=None):
        return self._scores(M, J_sub, factor, -1.0)


class _D(_RankQ):
    name = "D"
    description = "maximise log det M (O1 = det(M)^(1/2m)/sqrt(n))"

    def value(self, M):
        out = slogdet_pd(np.asarray(M, dtype=float))
        return float(out) if np.ndim(out) == 0 else out

    def _scores(self, M, J_sub, factor, sign):
        F = _factor(M, factor)
        ld = _chunked(lambda Jc: update_terms(F, Jc, sign)[0], J_sub)
        return ld, ld.copy()

    def add_scores_margin(self, M, J_sub, a, factor=None):
        F = _factor(M, factor)
        ld, _, yy = _update_terms(F, J_sub, 1.0)
        mld = _margin(a, yy, ld)
        return ld, ld.copy(), mld, mld.copy()


class _Trace(_RankQ):
    """−tr(W M⁻¹) for W = R Rᵀ (A: W = I)."""

    def __init__(self, W=None):
        self.W = None if W is None else np.array(W, dtype=float)
        self.R = None if W is None else _sqrt_factor(self.W)

    def _C(self, F):
        return F.Linv if self.R is None else F.Linv @ self.R

    def value(self, M):
        M = np.asarray(M, dtype=float)
        try:
            # tr(W M⁻¹) = ‖L⁻¹R‖² with M = L Lᵀ: one Cholesky factor and one triangular solve per matrix
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:  # some matrix of the stack is not positive definite
            return self._value_eig(M)
        R = np.eye(M.shape[-1]) if self.R is None else self.R
        X = np.linalg.solve(L, np.broadcast_to(R, M.shape[:-2] + R.shape))
        out = -np.sum(X * X, axis=(-2, -1))
        return float(out) if np.ndim(out) == 0 else out

    def _value_eig(self, M):
        w, U = np.linalg.eigh(M)
        # tr(W M⁻¹) = Σ_i (UᵀWU)_ii / λ_i
        h = np.ones(w.shape) if self.R is None else np.sum((np.swapaxes(U, -1, -2) @ self.R) ** 2, axis=-1)
        out = np.where(w[..., 0] > 0, -np.sum(h / np.where(w > 0, w, 1.0), axis=-1), -np.inf)
        return float(out) if np.ndim(out) == 0 else out

    def _scores(self, M, J_sub, factor, sign):
        F = _factor(M, factor)
        C = self._C(F)
        base = float(np.sum(C * C))  # tr(W M⁻¹) = ‖L⁻¹R‖²
        out = _chunked(lambda Jc: np.stack(update_terms(F, Jc, sign, C)), J_sub, axis=1, rows=2)
        return -(base + out[1]), out[0]

    def add_scores_margin(self, M, J_sub, a, factor=None):
        F = _factor(M, factor)
        C = self._C(F)
        base = float(np.sum(C * C))
        ld, dtr, yy = _update_terms(F, J_sub, 1.0, C)
        vals = -(base + dtr)
        mld = _margin(a, yy, ld)
        return vals, ld, base * (mld - 1e-12 * (1.0 + np.abs(ld))) + 1e-12 * (1.0 + np.abs(vals)), mld


class _A(_Trace):
    name = "A"
    description = "maximise -tr(M^-1) (A-optimality)"

    def __init__(self):
        super().__init__(None)


class _V(_Trace):
    name = "V"
    description = "maximise -tr(W M^-1): mean predicted end-effector position variance over validation configurations"


def make_criterion(criterion="O3", W=None):
    """A :class:`Criterion` from its name (any case; ``O1`` = ``D``) and, for ``V``, the weight W (m, m).

    A :class:`Criterion` instance is returned as it is (``W`` must then be None).

    Raises
    ------
    OptcalError
        Unknown name, ``V`` without W, W given for another criterion, or a W that is not a symmetric
        positive semidefinite matrix.
    """
    if isinstance(criterion, Criterion):
        if W is not None:
            raise OptcalError("W cannot be given together with a criterion object")
        return criterion
    name = criterion_name(criterion)
    if name == "V":
        if W is None:
            raise OptcalError("criterion V needs the validation weight W (see optcal.doe.validation_weight)")
        return _V(_check_weight(W))
    if W is not None:
        raise OptcalError(f"the weight W is used only by criterion V, not by {name}")
    return {"O3": _O3, "D": _D, "A": _A}[name]()


def _positive_sigma(v, what):
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise OptcalError(f"{what} must be a number, got {v!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise OptcalError(f"{what} must be a positive finite standard deviation, got {v}")
    return v


_FK_CHUNK = 65536  # configurations per forward-kinematics batch of RowWeights.at

SMOOTH_DISTANCE = 1e-2
"""ε [m]: within it of the tracker the polish's distance is smoothed (:meth:`RowWeights.casadi`)."""


@dataclass(frozen=True)
class RowWeights:
    """The σ weighting of one configuration's Jacobian rows: 1/σ per row, σ of the position rows
    depending on the distance (module docstring, "Distance-dependent noise").

    Position rows (the first 3): ``1 / (sigma_pos + sigma_pos_ppm · 10⁻⁶ · ‖p(q)‖)`` with p(q) the
    configuration's measured point in the measurement frame at the nominal parameters (the point's
    distance from the tracker frame's origin, as :func:`optcal.measurements.position_sigma`; for a
    problem without a base frame, from the robot base origin, as simulation and identification take
    it). Rotation rows (pose problems, ``n_rows`` 6): ``1 / sigma_rot``.

    Attributes
    ----------
    sigma_pos : float       distance-independent position σ [m], > 0
    sigma_rot : float       rotation σ [rad], > 0 (needed when ``n_rows`` is 6)
    sigma_pos_ppm : float   distance-dependent part [ppm = 1e-6 m per m], ≥ 0
    n_rows : int            rows per configuration: 3 (position) or 6 (position, rotation)
    """

    sigma_pos: float
    sigma_rot: float | None = None
    sigma_pos_ppm: float = 0.0
    n_rows: int = 3

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        if self.n_rows not in (3, 6) or isinstance(self.n_rows, bool):
            raise OptcalError(f"row weights are for 3 or 6 rows per configuration, got {self.n_rows!r}")
        set_("sigma_pos", _positive_sigma(self.sigma_pos, "sigma_pos [m]"))
        if self.n_rows == 6:
            if self.sigma_rot is None:
                raise OptcalError("sigma_rot [rad] is needed to weight the rotation rows of pose blocks")
            set_("sigma_rot", _positive_sigma(self.sigma_rot, "sigma_rot [rad]"))
        try:
            ppm = float(self.sigma_pos_ppm)
        except (TypeError, ValueError):
            raise OptcalError(f"sigma_pos_ppm must be a number, got {self.sigma_pos_ppm!r}") from None
        if not (math.isfinite(ppm) and ppm >= 0):
            raise OptcalError(f"sigma_pos_ppm must be finite and non-negative, got {ppm}")
        set_("sigma_pos_ppm", ppm)

    @property
    def constant(self):
        """True when every configuration has the same weights (no distance term)."""
        return self.sigma_pos_ppm == 0

    def rows(self):
        """The weights (q,) of a constant weighting (``sigma_pos_ppm`` 0)."""
        if not self.constant:
            raise OptcalError("distance-dependent row weights differ between configurations: use RowWeights.at")
        w = [1.0 / self.sigma_pos] * 3
        return np.array(w + [1.0 / self.sigma_rot] * 3 if self.n_rows == 6 else w)

    def scaled(self, factor):
        """The same weighting with every weight multiplied by ``factor`` > 0 (every σ divided by it)."""
        f = float(factor)
        return RowWeights(self.sigma_pos / f, None if self.sigma_rot is None else self.sigma_rot / f,
                          self.sigma_pos_ppm / f, self.n_rows)

    def position_sigma(self, points):
        """The position σ [m] (k,) of measured points (k, 3) in the measurement frame."""
        return position_sigma(self.sigma_pos, self.sigma_pos_ppm, points)

    def of_points(self, points):
        """The weights (k, q) of the configurations whose measured points are ``points`` (k, 3) [m]."""
        w_pos = 1.0 / self.position_sigma(points)
        out = np.empty((w_pos.size, self.n_rows))
        out[:, :3] = w_pos[:, None]
        if self.n_rows == 6:
            out[:, 3:] = 1.0 / self.sigma_rot
        return out

    def points(self, model, Q):
        """The measured points (k, 3) [m] of configurations Q (k, d) at the nominal parameters, in the
        measurement frame (the model's forward kinematics, in batches)."""
        Q = np.asarray(Q, dtype=float).reshape(-1, model.n_joints)
        out = np.empty((Q.shape[0], 3))
        for s in range(0, Q.shape[0], _FK_CHUNK):
            out[s:s + _FK_CHUNK] = model.fk_batch(Q[s:s + _FK_CHUNK])[:, :3, 3]
        return out

    def at(self, model, Q):
        """The weights (k, q) of configurations Q (k, d) [rad] (every row the same when :attr:`constant`)."""
        Q = np.asarray(Q, dtype=float).reshape(-1, model.n_joints)
        if self.constant:
            return np.broadcast_to(self.rows(), (Q.shape[0], self.n_rows)).copy()
        return self.of_points(self.points(model, Q))

    def casadi(self, model, q):
        """The weights of one configuration as a CasADi column (q, 1) in the symbols ``q`` (d,): the
        position weight ``1 / (sigma_pos + ppm·1e-6·‖p(q)‖)`` from the model's forward kinematics at the
        nominal parameters, for the polish.

        The distance is exact beyond ε = :data:`SMOOTH_DISTANCE` (1 cm) from the tracker and
        ``(‖p‖² + ε²) / 2ε`` within it (continuous with its derivative): ‖p‖ has a kink at the tracker, and
        a criterion that gains from small σ pulls points towards it (a problem whose measurement frame is
        the robot base), where IPOPT then stalls. Within 1 cm this changes σ by at most ppm·10⁻⁶·ε/2
        (0.025 µm at 5 ppm); every design is evaluated with the exact σ (:meth:`at`)."""
        import casadi as ca

        if self.constant:
            return ca.DM(self.rows())
        p = model.fk(q, model.nominal)[:3, 3]
        d2, eps = ca.dot(p, p), SMOOTH_DISTANCE
        dist = ca.if_else(d2 >= eps ** 2, ca.sqrt(ca.fmax(d2, eps ** 2)), (d2 + eps ** 2) / (2 * eps))
        w_pos = 1.0 / (self.sigma_pos + self.sigma_pos_ppm * 1e-6 * dist)
        rows = [w_pos] * 3 + ([ca.DM(1.0 / self.sigma_rot)] * 3 if self.n_rows == 6 else [])
        return ca.vertcat(*rows)

    def to_dict(self):
        return {"sigma_pos": self.sigma_pos, "sigma_rot": self.sigma_rot, "sigma_pos_ppm": self.sigma_pos_ppm}


def row_weights_at(row_weights, model, Q):
    """The weights of configurations Q (k, d): (q,) for a constant array (or a constant :class:`RowWeights`),
    (k, q) for distance-dependent ones; None for None."""
    if row_weights is None:
        return None
    if isinstance(row_weights, RowWeights):
        return row_weights.rows() if row_weights.constant else row_weights.at(model, Q)
    return np.asarray(row_weights, dtype=float)


def apply_row_weights(J, w):
    """Blocks J (k, q, m) with their rows scaled by ``w``: (q,) the same for every block, (k, q) per block,
    None: J as it is."""
    if w is None:
        return J
    w = np.asarray(w, dtype=float)
    return J * (w[:, None] if w.ndim == 1 else w[:, :, None])


def weight_rows(J, sigma_pos, sigma_rot=None, *, sigma_pos_ppm=0.0, points=None):
    """Jacobian blocks with each row divided by its measurement standard deviation.

    Parameters
    ----------
    J : array-like, shape (..., q, m)
        Identification Jacobian blocks, q = 3 (position [m]) or 6 (position [m], then rotation [rad]).
    sigma_pos : float
        Standard deviation of a position coordinate [m] (its distance-independent part).
    sigma_rot : float, optional
        Standard deviation of a rotation-vector component [rad] (needed when q = 6).
    sigma_pos_ppm : float, optional
        Distance-dependent part of the position σ [ppm]: block k's position σ is
        ``sigma_pos + sigma_pos_ppm · 10⁻⁶ · ‖points[k]‖`` (:func:`optcal.measurements.position_sigma`).
    points : array-like, shape (..., 3), optional
        Each block's measured point in the measurement frame [m] (needed when ``sigma_pos_ppm`` > 0).

    Returns
    -------
    ndarray, shape (..., q, m)
        Rows 0–2 divided by the position σ, rows 3–5 by ``sigma_rot``: the blocks of the σ-weighted
        least squares, so (Σ J_wᵀJ_w)⁻¹ is the covariance of the identified parameters.
    """
    J = np.asarray(J, dtype=float)
    if J.ndim < 2 or J.shape[-2] not in (3, 6):
        raise OptcalError(f"Jacobian blocks must have 3 or 6 rows per configuration, got shape {J.shape}")
    rw = RowWeights(sigma_pos, sigma_rot, sigma_pos_ppm, J.shape[-2])
    if rw.constant:
        return J * rw.rows()[:, None]
    if points is None:
        raise OptcalError("weights with sigma_pos_ppm > 0 need each block's measured point (points)")
    pts = np.asarray(points, dtype=float)
    if pts.shape != J.shape[:-2] + (3,):
        raise OptcalError(f"points must have shape {J.shape[:-2] + (3,)} (one per block), got {pts.shape}")
    w = rw.of_points(pts.reshape(-1, 3)).reshape(J.shape[:-1])
    return J * w[..., None]


def validation_weight(J_val):
    """W = (1/N_v) Σ_v G_vᵀG_v from identification Jacobian blocks at validation configurations.

    Parameters
    ----------
    J_val : array-like, shape (N_v, q, m)
        *Unweighted* identification Jacobian blocks at the validation configurations; G_v are their
        position rows (the first 3; all rows of a position problem) [m per parameter unit].

    Returns
    -------
    ndarray, shape (m, m)
        Symmetric positive semidefinite; tr(W M⁻¹) is the mean predicted position variance [m²] when
        M⁻¹ is the parameter covariance.
    """
    J_val = np.asarray(J_val, dtype=float)
    if J_val.ndim != 3 or J_val.shape[1] not in (3, 6) or J_val.shape[0] < 1:
        raise OptcalError(f"validation Jacobian blocks must have shape (N_v >= 1, 3 or 6, m), got {J_val.shape}")
    if not np.all(np.isfinite(J_val)):
        raise OptcalError("validation Jacobian blocks have non-finite entries")
    G = J_val[:, :3, :]
    W = np.einsum("kri,krj->ij", G, G) / G.shape[0]
    return 0.5 * (W + W.T)
