"""Validation: the position error of a calibrated model on configurations that did not identify it.

    result = oc.validate(problem, fit.p, measurements=oc.read_measurements("val.csv", problem))
    result = oc.validate(problem, fit.p, truth=p_true, n=1000, rng=0)      # in simulation
    print(result.table())

Two sources of validation data:

- **measurements** (what an engineer has): configurations measured after the calibration, not used by
  it. The error per configuration is ``‖p_meas − p(q, p)‖``, the measured point against the model's
  prediction, with ``p`` the nominal parameters ("before") and the calibrated ones ("after"). It includes
  the instrument's noise, so "after" cannot fall below the noise level.
- **a known truth** (in simulation): the error is ``‖p(q, p_true) − p(q, p)‖``, noise-free, at given
  configurations ``q`` or at ``n`` configurations drawn uniformly within the joint limits (the cell's, if
  the problem has a cell) and kept only when they meet the cell's constraints and are free of
  self-collision (where that is checked): the robot's working space in that cell.

Positions are those of the measured point (the tool-frame origin: the reflector) in the measurement frame
(the tracker frame when the problem has one), in millimetres: the error "before" therefore includes the
error of the nominal tracker-to-base frame, which calibration identifies with the robot. Each summary has
the ``mean``, ``rms``, ``p95`` (95th percentile) and ``max`` over the configurations [mm].
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import _checks
from .errors import OptcalError
from .problem import Problem
from .results import Result

__all__ = ["ValidationResult", "validate", "sample_admissible", "error_summary", "MAX_VALIDATION", "MAX_DRAWS"]

MAX_VALIDATION = 1_000_000
"""Most validation configurations drawn (``n``)."""

MAX_DRAWS = 5_000_000
"""Most random configurations drawn to find ``n`` admissible ones (a cell that admits almost none is an error)."""

_BATCH = 4096
_STATS = ("mean", "rms", "p95", "max")


def error_summary(errors_mm):
    """``{"mean", "rms", "p95", "max"}`` of position errors [mm], shape (n,) → floats [mm]."""
    e = np.asarray(errors_mm, dtype=float)
    return {"mean": float(e.mean()), "rms": float(math.sqrt(np.mean(e**2))), "p95": float(np.percentile(e, 95)),
            "max": float(e.max())}


@dataclasses.dataclass(kw_only=True, repr=False)
class ValidationResult(Result):
    """Result of :func:`validate`.

    Attributes
    ----------
    problem, measurement : str
    source : {"measurements", "truth"}
        What the predictions were compared with.
    sampled : bool
        The configurations were drawn (``truth`` without ``q``).
    q : ndarray, shape (n, d)
        The validation configurations [rad, m].
    error_before_mm, error_after_mm : ndarray, shape (n,)
        Position error per configuration with the nominal and with the calibrated parameters [mm].
    before, after : dict
        :func:`error_summary` of each: ``mean``, ``rms``, ``p95``, ``max`` [mm].
    n_drawn : int
        Configurations drawn to find the admissible ones (0 when not sampled).
    seed : int or None
        The seed of the draw (an int ``rng``), else None.
    """

    problem: str
    measurement: str
    source: str
    sampled: bool
    q: np.ndarray
    error_before_mm: np.ndarray
    error_after_mm: np.ndarray
    before: dict
    after: dict
    n_drawn: int = 0
    seed: int | None = None

    def __repr__(self):
        return (f"ValidationResult(n={self.n}, source={self.source!r}, mean {self.before['mean']:.4g} -> "
                f"{self.after['mean']:.4g} mm, max {self.before['max']:.4g} -> {self.after['max']:.4g} mm)")

    @property
    def n(self):
        """Number of validation configurations."""
        return int(self.q.shape[0])

    @property
    def acceptance(self):
        """Share of the drawn configurations that were admissible (NaN when not sampled)."""
        return self.n / self.n_drawn if self.n_drawn else math.nan

    def describe(self):
        """One line: how many configurations, where from, compared with what."""
        if self.sampled:
            where = (f"{self.n} configurations drawn uniformly within the joint limits and the cell "
                     f"({self.n_drawn} drawn, {100 * self.acceptance:.3g} % admissible"
                     + (f", seed {self.seed}" if self.seed is not None else "") + ")")
        else:
            where = f"{self.n} {'measured ' if self.source == 'measurements' else ''}configurations"
        against = ("measured positions (noise included)" if self.source == "measurements"
                   else "the true robot's positions (noise-free)")
        return f"{_checks.printable(self.problem)}: position error on {where}, predictions against {against}"

    def table(self):
        """A text table: before / after × mean, RMS, p95, max [mm], and the ratios."""
        head = f"{'':<24}" + "".join(f"{k:>11}" for k in ("mean", "RMS", "p95", "max")) + "   [mm]"
        rows = [head]
        for label, s in (("before (nominal)", self.before), ("after (calibrated)", self.after)):
            rows.append(f"{label:<24}" + "".join(f"{s[k]:>11.4g}" for k in _STATS))
        ratio = [self.before[k] / self.after[k] if self.after[k] > 0 else math.inf for k in _STATS]
        rows.append(f"{'before / after':<24}" + "".join(f"{r:>11.3g}" for r in ratio))
        return "\n".join(rows)

    def to_dict(self):
        data = super().to_dict()
        data["n"] = self.n
        data["q_deg"] = np.degrees(self.q).tolist()
        return data

    @classmethod
    def from_dict(cls, data):
        if isinstance(data, dict):
            data = {k: v for k, v in data.items() if k not in ("n", "q_deg")}
        return super().from_dict(data)


def _full_vector(problem, p, what):
    """A full parameter vector (n_all,) from an array or an object with ``.p`` (an IdentificationResult)."""
    n_all = problem.model.n_all
    if hasattr(p, "p") and hasattr(p, "problem"):
        if isinstance(p.problem, str) and p.problem != problem.name:
            raise OptcalError(f"{what} were identified for problem {p.problem!r}, not {problem.name!r}")
        if getattr(p, "success", True) is False:
            raise OptcalError(f"{what}: the identification did not succeed ({getattr(p, 'message', '')}); refusing "
                              "to validate it")
        p = p.p
    try:
        arr = np.asarray(p, dtype=float)
    except (TypeError, ValueError):
        raise OptcalError(f"{what} must be the full parameter vector of {n_all} numbers, got {type(p).__name__}") from None
    if arr.shape != (n_all,):
        raise OptcalError(f"{what} must be the full parameter vector of problem {problem.name!r} ({n_all} values, "
                          f"robot.parameter_names order), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise OptcalError(f"{what} contain non-finite values")
    return arr


def sample_admissible(problem: Problem, n, rng=0, *, max_draws=MAX_DRAWS):
    """``n`` configurations drawn uniformly within the joint limits and admissible in the problem's cell.

    Configurations are drawn in batches, uniformly within the joint limits (intersected with the cell's),
    and kept when they meet every cell constraint (:meth:`optcal.Cell.feasible`) and are free of
    self-collision (:func:`optcal.collision.collision_free`, where it is checked); the first ``n`` kept
    are returned, in the order drawn.

    Parameters
    ----------
    problem : Problem
    n : int
    rng : int, Generator or None
    max_draws : int
        Give up (OptcalError) after this many draws.

    Returns
    -------
    q : ndarray, shape (n, d)
        [rad, m]
    n_drawn : int
        Configurations drawn (including the rejected ones, up to the batch that completed the set).
    """
    from .collision import collision_free, collision_status

    n = _checks.whole(n, "n (validation configurations)", minimum=1, maximum=MAX_VALIDATION)
    gen = _checks.generator(rng)
    cell = getattr(problem, "cell", None)
    lims = cell.joint_limits(problem) if cell is not None else problem.robot.limits
    lo, width = lims[:, 0], lims[:, 1] - lims[:, 0]
    kept, count, drawn = [], 0, 0
    while count < n:
        if drawn >= max_draws:
            what = "the cell" + (" and the self-collision check" if collision_status(problem)["checked"] else "")
            raise OptcalError(f"only {count} of {drawn} random configurations within the joint limits are admissible in "
                              f"{what} of problem {problem.name!r}, fewer than the {n} validation configurations "
                              f"asked for: ask for fewer, or give them (q=..., CLI --configs)")
        size = int(min(max(_BATCH, 2 * (n - count)), max_draws - drawn))
        Q = lo + width * gen.random((size, problem.n_joints))
        drawn += size
        ok = cell.feasible(problem, Q) if cell is not None else np.ones(size, dtype=bool)
        if ok.any():
            free = collision_free(problem, Q[ok])
            if free is not None:
                idx = np.flatnonzero(ok)
                ok[idx[~free]] = False
        Q = Q[ok]
        kept.append(Q[:n - count])
        count += min(Q.shape[0], n - count)
    return np.concatenate(kept, axis=0), drawn


_POSITION_LIMIT = 1e6
"""Largest |coordinate| [m] of a position validate works with (a robot is not 1000 km long: a unit error)."""


def validate(problem: Problem, p_calibrated, *, measurements=None, truth=None, q=None, n=1000, rng=0,
             p_nominal=None, check_limits=True):
    """The position error before (nominal parameters) and after calibration on validation configurations.

    Parameters
    ----------
    problem : Problem
    p_calibrated : array-like, shape (n_all,), or IdentificationResult
        The calibrated full parameter vector (``fit.p``), or the identification result itself.
    measurements : Measurements, optional
        Measured validation configurations (:func:`optcal.read_measurements`): errors are measured
        against predicted positions. Give this or ``truth``.
    truth : array-like, shape (n_all,), optional
        The true full parameter vector (simulation): errors are true against predicted positions.
    q : array-like, shape (k, d), optional
        With ``truth``: the validation configurations [rad, m] (inside the joint limits); default: ``n``
        configurations drawn by :func:`sample_admissible`.
    n : int
        With ``truth`` and no ``q``: how many configurations to draw (default 1000).
    rng : int, Generator or None
        Seed of the draw.
    p_nominal : array-like, shape (n_all,), optional
        The parameters "before" (default: the problem's nominal vector).
    check_limits : bool
        Refuse measured configurations outside the joint limits (default; False accepts them).

    Returns
    -------
    ValidationResult

    Raises
    ------
    OptcalError
        Neither or both of ``measurements`` and ``truth``; ``q`` with ``measurements``; vectors of the
        wrong length or with non-finite values; configurations outside the limits; a cell that admits too
        few of the drawn configurations.
    """
    if not isinstance(problem, Problem):
        raise OptcalError(f"expected an optcal.Problem, got {type(problem).__name__}")
    if (measurements is None) == (truth is None):
        raise OptcalError("validate needs either measurements (measured validation configurations) or truth (the "
                          "true parameter vector, in simulation), not both and not neither")
    model = problem.model
    p_cal = _full_vector(problem, p_calibrated, "the calibrated parameters")
    p_nom = model.nominal if p_nominal is None else _full_vector(problem, p_nominal, "the nominal parameters")
    sampled, n_drawn, seed = False, 0, None
    if measurements is not None:
        if q is not None:
            raise OptcalError("q goes with truth: measured validation data bring their own configurations")
        if not (hasattr(measurements, "q") and hasattr(measurements, "position")):
            raise OptcalError(f"measurements must be an optcal Measurements (optcal.read_measurements), got "
                              f"{type(measurements).__name__}")
        Q = np.asarray(measurements.q, dtype=float)
        if check_limits or Q.ndim != 2 or Q.shape[1] != problem.n_joints or not np.all(np.isfinite(Q)):
            Q = problem.check_configurations(Q, what="validation configuration")
        target = np.asarray(measurements.position, dtype=float)
        if target.shape != (Q.shape[0], 3) or not np.all(np.isfinite(target)):
            raise OptcalError(f"measurements need {Q.shape[0]} finite positions (shape ({Q.shape[0]}, 3)), got "
                              f"shape {target.shape}")
        source = "measurements"
    else:
        p_true = _full_vector(problem, truth, "the true parameters")
        if q is None:
            _checks.seed(rng)
            seed = int(rng) if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) else None
            Q, n_drawn = sample_admissible(problem, n, rng)
            sampled = True
        else:
            Q = problem.check_configurations(np.asarray(q, dtype=float), what="validation configuration")
        if Q.shape[0] == 0:
            raise OptcalError("no validation configurations")
        target = model.fk_batch(Q, p_true)[:, :3, 3]
        source = "truth"
    if Q.shape[0] == 0:
        raise OptcalError("no validation configurations")
    predicted = [model.fk_batch(Q, p)[:, :3, 3] for p in (p_nom, p_cal)]
    measured = measurements is not None
    for P, what in ((target, "the measured" if measured else "the true"), (predicted[0], "the nominal"),
                    (predicted[1], "the predicted")):
        # checked before any arithmetic: a position of 1e200 m would overflow in the norm (a numpy warning line)
        if not np.all(np.isfinite(P)) or np.abs(P).max(initial=0.0) > _POSITION_LIMIT:
            check = "the measurements" if measured and P is target else "the parameters"
            raise OptcalError(f"{what} positions are not finite or farther than {_POSITION_LIMIT:g} m from the base: "
                              f"check {check} (SI units)")
    before, after = (np.linalg.norm(target - P, axis=1) * 1e3 for P in predicted)
    sb, sa = error_summary(before), error_summary(after)
    message = (f"mean position error {sb['mean']:.4g} -> {sa['mean']:.4g} mm, max {sb['max']:.4g} -> "
               f"{sa['max']:.4g} mm over {Q.shape[0]} configurations")
    return ValidationResult(success=True, status=0, message=message, nit=0, problem=problem.name,
                            measurement=problem.measurement, source=source, sampled=sampled, q=Q,
                            error_before_mm=before, error_after_mm=after, before=sb, after=sa, n_drawn=int(n_drawn),
                            seed=seed)
