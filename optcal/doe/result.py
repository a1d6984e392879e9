"""The design result: :class:`DesignResult`, its JSON (``optcal design --out``) and :func:`read_design`.

Re-exported by :mod:`optcal.doe.pipeline` and :mod:`optcal.doe`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import _checks
from ..conventions import wrap_differences
from ..errors import OptcalError
from .._files import read_json
from ..results import Result
from .certificate import Certificate

__all__ = ["DesignResult", "read_design", "design_for", "distinct_count", "DISTINCT_TOL"]


DISTINCT_TOL = 1e-6
"""Two configurations closer than this in every joint [rad or m] count as one (see :func:`distinct_count`)."""


def distinct_count(Q, tol=DISTINCT_TOL, revolute=None):
    """Number of distinct configurations among the rows of ``Q`` (n, d): rows within ``tol`` in every joint
    of an earlier row are repeats; the joints marked in ``revolute`` (bool (d,), e.g.
    ``problem.robot.revolute``) compare modulo a turn (q and q + 2π are one configuration)."""
    Q = np.asarray(Q, dtype=float)
    rev = np.zeros(Q.shape[-1], dtype=bool) if revolute is None else np.asarray(revolute, dtype=bool)
    kept = np.empty((0,) + Q.shape[1:])
    for row in Q:  # one vectorised comparison per row against the kept ones (was a Python loop per pair)
        if not len(kept) or not np.any(np.all(np.abs(wrap_differences(kept - row, rev)) <= tol, axis=-1)):
            kept = np.concatenate([kept, row[None]])
    return len(kept)


@dataclass(kw_only=True, repr=False)
class DesignResult(Result):
    """A measurement-configuration design (a :class:`~optcal.results.Result`).

    ``success`` is False only when the design misses O1ˢ (status -3). Status 1 means a stage stopped
    short of full convergence (e.g. IPOPT at its iteration limit) while the design is still valid: the
    message says which. ``nit`` counts the exchanges.

    Attributes
    ----------
    problem : str or None          problem name
    method : str                   "proposed" | "detmax-o1" | "random"
    seed : int or None
    n : int
    joint_names : tuple of str
    Q : ndarray, shape (n, d)      configurations [rad]
    indices : dict                 O1 … O5 of the design
    o1_min : float or None         O1ˢ used
    n_distinct : int               distinct configurations (repeats within :data:`DISTINCT_TOL` count once)
    certificate : Certificate or None  bounds over the pool (:class:`~optcal.doe.certificate.Certificate`)
    stages : dict                  per-stage indices and solver statuses
    timings : dict                 seconds per stage
    size_selection : dict or None  n / O1ˢ selection summary when it ran
    settings : dict                the :class:`DesignSettings` used
    measurement : str or None      the problem's measurement model
    min_separation : float or None the minimum joint-space separation kept [rad, m]
    collision : dict or None       whether self-collision was checked (:func:`optcal.collision.collision_status`)
    criterion : dict or None       the criterion maximised: ``name``, ``weighting`` (with ``sigma_pos``,
                                   ``sigma_rot``, ``sigma_pos_ppm``, the design's position σ range
                                   ``sigma_position_mm`` and which σ), ``value`` (its score of the design,
                                   larger is better), ``units``, ``validation`` (V: source and size), and
                                   for V with σ weighting ``predicted_rms_position_mm`` = √tr(W M⁻¹)
    weakest_direction : dict or None  the design's weakest direction (:func:`optcal.indices.weakest_direction`)
    """

    problem: str | None
    method: str
    seed: int | None
    n: int
    joint_names: tuple
    Q: np.ndarray
    indices: dict
    o1_min: float | None = None
    n_distinct: int | None = None
    certificate: Certificate | None = None
    stages: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    size_selection: dict | None = None
    settings: dict = field(default_factory=dict)
    measurement: str | None = None
    min_separation: float | None = None
    collision: dict | None = None
    criterion: dict | None = None
    weakest_direction: dict | None = None

    def __post_init__(self):
        super().__post_init__()
        self.Q = np.asarray(self.Q, dtype=float)
        self.joint_names = tuple(self.joint_names)
        if self.certificate is not None:
            self.certificate = Certificate.from_dict(self.certificate)
        if self.n_distinct is None:
            self.n_distinct = distinct_count(self.Q)

    def __repr__(self):
        crit = (self.criterion or {}).get("name")
        gap = "" if self.certificate is None or self.certificate.O3_gap_percent is None else \
            f", O3 gap {self.certificate.O3_gap_percent:.3g} %"
        o = ", ".join(f"{k}={self.indices[k]:.4g}" for k in ("O1", "O3") if k in self.indices)
        return (f"DesignResult(problem={self.problem!r}, method={self.method!r}" + (f", criterion={crit}" if crit else "")
                + f", n={self.n}, {o}{gap}, success={self.success}, status={self.status}, nit={self.nit})")

    @property
    def q_deg(self):
        return np.degrees(self.Q)

    def to_dict(self):
        """The design JSON (``configurations_deg`` in degrees; everything else SI or dimensionless)."""
        from .. import __version__

        return {
            "problem": self.problem,
            "measurement": self.measurement,
            "method": self.method,
            "seed": self.seed,
            "n": self.n,
            "n_distinct": int(self.n_distinct),
            "min_separation": self.min_separation,
            "self_collision": self.collision,
            "joint_names": list(self.joint_names),
            "configurations_deg": [[float(v) for v in row] for row in self.q_deg],
            "indices": {k: float(self.indices[k]) for k in ("O1", "O2", "O3", "O4", "O5") if k in self.indices},
            "O1_min": self.o1_min,
            "criterion": self.criterion,
            "weakest_direction": self.weakest_direction,
            "certificate": None if self.certificate is None else self.certificate.to_dict(),
            "success": self.success,
            "status": self.status,
            "message": self.message,
            "nit": self.nit,
            "stages": self.stages,
            "size_selection": self.size_selection,
            "timings": self.timings,
            "settings": self.settings,
            "optcal_version": __version__,
        }

    @classmethod
    def from_dict(cls, data):
        """A design back from its JSON dict (:meth:`to_dict`); malformed fields are an OptcalError.

        Every field is type-checked: ``configurations_deg`` must be a table of real numbers (strings such
        as ``"1.5"`` and booleans are refused, not converted), finite; numbers must be numbers, names
        strings, flags booleans.
        """
        if not isinstance(data, dict):
            raise OptcalError(f"a design JSON must be an object, got {type(data).__name__}")
        if "configurations_deg" not in data:
            raise OptcalError("design JSON: a 'configurations_deg' list is needed")
        q_deg = _checks.real_array(data["configurations_deg"], "design JSON: configurations_deg", ndim=2)
        if q_deg.shape[0] == 0 or q_deg.shape[1] == 0:
            raise OptcalError(f"design JSON: 'configurations_deg' must be a non-empty table of numbers, "
                              f"got shape {q_deg.shape}")
        for key in ("indices", "certificate", "stages", "size_selection", "timings", "settings", "criterion",
                    "weakest_direction"):
            if data.get(key) is not None and not isinstance(data[key], dict):
                raise OptcalError(f"design JSON: {key!r} must be an object, got {type(data[key]).__name__}")
        indices = dict(data.get("indices") or {})
        for k in ("O1", "O2", "O3", "O4", "O5"):
            v = indices.get(k, 0.0)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise OptcalError(f"design JSON: indices.{k} must be a number, got {v!r}")
        status = data.get("status", 0)
        if isinstance(status, bool) or not isinstance(status, int):
            raise OptcalError(f"design JSON: 'status' must be an integer, got {status!r}")
        for key in ("problem", "method", "message"):
            if data.get(key) is not None and not isinstance(data[key], str):
                raise OptcalError(f"design JSON: {key!r} must be a string, got {data[key]!r}")
        if not isinstance(data.get("success", True), bool):
            raise OptcalError(f"design JSON: 'success' must be true or false, got {data['success']!r}")
        seed = data.get("seed")
        if seed is not None:
            seed = _checks.whole(seed, "design JSON: 'seed'", minimum=0)
        nit = _checks.whole(data.get("nit", 0), "design JSON: 'nit'", minimum=0)
        o1_min = data.get("O1_min")
        if o1_min is not None:
            o1_min = _checks.non_negative(o1_min, "design JSON: 'O1_min'")
        names = data.get("joint_names")
        if names is None:
            names = tuple(f"q{i}" for i in range(1, q_deg.shape[1] + 1))
        elif (not isinstance(names, list) or len(names) != q_deg.shape[1]
              or not all(isinstance(v, str) for v in names)):
            raise OptcalError(f"design JSON: 'joint_names' must be a list of {q_deg.shape[1]} names (one per "
                              f"column of configurations_deg), got {names!r}"[:200])
        return cls(problem=data.get("problem"), method=data.get("method") or "", seed=seed,
                   n=int(q_deg.shape[0]), joint_names=tuple(names),
                   Q=np.radians(q_deg), indices=indices, o1_min=o1_min,
                   certificate=data.get("certificate"), success=data.get("success", True), status=status,
                   message=data.get("message") or "", nit=nit, stages=data.get("stages") or {},
                   timings=data.get("timings") or {}, size_selection=data.get("size_selection"),
                   settings=data.get("settings") or {}, measurement=data.get("measurement"),
                   min_separation=data.get("min_separation"),
                   collision=data.get("self_collision") if isinstance(data.get("self_collision"), dict) else None,
                   criterion=data.get("criterion"), weakest_direction=data.get("weakest_direction"))


def read_design(path, problem=None):
    """A :class:`DesignResult` from a design JSON file (``optcal design --out``).

    With ``problem``, the design must have been made for it (same name) and its configurations must fit
    it (number of joints, joint limits).
    """
    path = Path(path)
    data = read_json(path, "design")
    try:
        return design_for(problem, data)
    except OptcalError as exc:
        raise OptcalError(f"{path}: {exc}") from None


def design_for(problem, data):
    """A :class:`DesignResult` from a design dict (or a DesignResult) checked against ``problem`` (or None):
    the same problem name, ``d`` angles per configuration, inside the joint limits."""
    result = data if isinstance(data, DesignResult) else DesignResult.from_dict(data)
    if problem is not None:
        if result.problem is not None and result.problem != problem.name:
            raise OptcalError(f"the design was made for problem {result.problem!r}, not {problem.name!r}")
        if result.Q.shape[1] != problem.n_joints:
            raise OptcalError(f"'configurations_deg' must hold {problem.n_joints} angles per configuration, "
                              f"got shape {result.Q.shape}")
        problem.check_configurations(result.Q, what="design configuration")
    return result
