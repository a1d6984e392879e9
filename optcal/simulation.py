"""The paper's Monte-Carlo calibration study (Section 5.3, Figure 10; evaluation of Section 5.4).

One *run* for one design (a fixed set of measurement configurations):

1. actual parameters = nominal + errors (:func:`optcal.measurements.parameter_errors`; the paper's
   4-DOF study: 0.1° on angles, 0.01 m on lengths, here with a random sign per parameter by default);
2. measurements of the design's configurations with the actual parameters, encoder noise on the
   joints and measurement noise on positions and orientations
   (:func:`optcal.measurements.simulate_measurements`; noise presets and the reading of the paper's
   "N(0, 10⁻³)" in :mod:`optcal.measurements`);
3. identification from the nominal parameters (:func:`optcal.identify`, LLS by default), weighted by
   the measurement σ (for the ``paper`` preset this equals the paper's unweighted least squares in mm
   and rad, because σ_pos = 10⁻³ mm and σ_rot = 10⁻³ rad are equal in those units);
4. evaluation:
   - identification accuracy (eq. 34) ``P_Ω[i] = |Ω_c[i] − Ω_true[i]| / |δΩ[i]| · 100 %`` over the
     declared parameters; per run its mean and (population) variance over the parameters;
   - position error (eq. 35) ``δ_D = ‖p(q, Ω_c) − p(q, Ω_true)‖`` [mm] on the validation
     configurations (100 drawn once per study from the candidate pool, the same for every design and
     run); per run its mean and variance.

Randomness: one ``np.random.SeedSequence`` per study; the validation set and each run get their own
spawned child, so run ``r`` draws the same actual parameters (and, for designs of equal size, the same
noise) for every design (common random numbers), and no result depends on how runs are distributed over
workers. Runs go through any :class:`concurrent.futures.Executor` (``executor=``; e.g. a Dask client's
``get_executor()``) or a process pool of ``workers`` processes (spawned, with single-threaded BLAS;
``workers="auto"`` chooses the number from the measured cost of a run, see :func:`simulate_study`).
An error or interruption (KeyboardInterrupt, or SIGTERM under :func:`optcal.cli.main`) terminates the
pool's workers before it propagates (each wait bounded: a worker still starting up does not hang the
stop); a worker killed from outside (the out-of-memory killer, a user) ends the study with
:class:`optcal.errors.WorkerError` saying how it ended.

A run whose identification fails (rank-deficient design, no convergence) is recorded as failed (NaN
metrics) and counted; summaries use the successful runs.

Modules: this one (settings, seeds, results, :func:`simulate_study`, :func:`size_sweep`);
:mod:`optcal._study_run` (one run and chunks of runs: the task a worker process runs); :mod:`optcal._workers`
(the process-pool engine: worker start-up, the choice of workers and chunks, the chunked map over an executor,
the stop and the killed-worker report).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import _checks
from ._study_run import _METRICS
from ._workers import _execute
from .errors import OptcalError
from .identification import min_measurements
from .indices import observability_indices
from .measurements import PAPER_ERRORS
from .noise import NOISE_PRESETS, noise_levels, noise_ppm
from .problem import Problem
from .results import Result, _jsonable
# the engine's and the runs' names, importable from here as before the split (tests and callers use them)
from ._study_run import _WORKER_PROBLEMS, _local_problem, _one_run, _portable, _run_chunk  # noqa: F401
from ._workers import (_BLAS_ENV, _CALIBRATION_SECONDS, _KILLING_SIGNALS, _STOP_GRACE, _TASK_SECONDS,  # noqa: F401
                       _WORKER_START, _available_cpus, _calibrate, _choose_workers, _chunk_size, _cpu_times,
                       _executor_width, _exit_with_parent, _init_worker, _progress, _run_here, _single_thread_blas,
                       _stop_pool, _warning_setup, _worker_count, _worker_death, _worker_warnings)


__all__ = ["StudySettings", "DesignStudy", "StudyResult", "simulate_study", "size_sweep", "SweepResult",
           "random_configurations"]

MAX_RUNS = 1_000_000
"""Most Monte-Carlo runs per design or size."""
_LABELS = {"delta_mean": "mean δ_D [mm]", "delta_var": "var δ_D [mm²]",
           "p_mean": "mean P_Ω [%]", "p_var": "var P_Ω [%²]"}


# ----------------------------------------------------------------------------------------------
# settings and seeds


@dataclasses.dataclass(frozen=True)
class _Settings:
    sigma_pos: float
    sigma_rot: float
    sigma_enc: float
    angle_error: float
    length_error: float
    error_distribution: str
    method: str
    weight_pos: float
    weight_rot: float
    sigma_pos_ppm: float = 0.0
    weight_pos_ppm: float = 0.0

    def as_dict(self):
        return dataclasses.asdict(self)


def _settings(noise, sigma_pos, sigma_rot, sigma_enc, angle_error, length_error, error_distribution, method,
              weighting, sigma_pos_ppm=None):
    s_pos, s_rot, s_enc = noise_levels(noise, sigma_pos, sigma_rot, sigma_enc)
    ppm = noise_ppm(noise, sigma_pos_ppm)
    method = _checks.choice(method, ("lls", "ipopt"), "identification method")   # any case, as identify
    weighting = _checks.choice(weighting, ("sigma", "unweighted"), "weighting")
    error_distribution = _checks.choice(error_distribution, ("sign", "normal"), "error distribution")
    if weighting == "sigma":
        w_pos = s_pos if s_pos > 0 else 1e-6
        w_rot = s_rot if s_rot > 0 else 1e-3
        w_ppm = ppm
    elif weighting == "unweighted":
        w_pos, w_rot, w_ppm = 1.0, 1.0, 0.0
    for what, v in (("angle error", angle_error), ("length error", length_error)):
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise OptcalError(f"{what} must be a positive number, got {v!r}")
    return _Settings(s_pos, s_rot, s_enc, float(angle_error), float(length_error), error_distribution, method,
                     w_pos, w_rot, ppm, w_ppm)


def _seed_sequence(rng):
    if isinstance(rng, np.random.SeedSequence):
        return rng
    if isinstance(rng, np.random.Generator):
        return np.random.SeedSequence(int(rng.integers(2**63)))
    if rng is None:
        return np.random.SeedSequence()
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.SeedSequence(int(rng))
    raise OptcalError(f"seed must be a non-negative integer, a Generator or None, got {rng!r}")


def random_configurations(problem: Problem, n, rng=None, pool=None):
    """``n`` distinct configurations drawn uniformly from the candidate pool, shape (n, d) [rad].

    ``pool`` (N, d): the candidate configurations to draw from (default: the problem's grid).
    """
    pool = problem.candidates() if pool is None else np.asarray(pool, dtype=float)
    if not (isinstance(n, (int, np.integer)) and 1 <= n <= len(pool)):
        raise OptcalError(f"a random design needs 1 <= n <= {len(pool)} configurations, got {n!r}")
    rng = np.random.default_rng(rng)
    return pool[np.sort(rng.choice(len(pool), int(n), replace=False))]


# ----------------------------------------------------------------------------------------------
# results


def _summary(values):
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {k: math.nan for k in ("mean", "var", "p5", "p25", "median", "p75", "p95")}
    p = np.percentile(v, [5, 25, 50, 75, 95])
    return {"mean": float(v.mean()), "var": float(v.var()), "p5": float(p[0]), "p25": float(p[1]),
            "median": float(p[2]), "p75": float(p[3]), "p95": float(p[4])}


def _run_status(run_success):
    """Common result fields of a set of runs: status 0 all succeeded, 1 some failed, -2 all failed."""
    runs, ok = int(run_success.size), int(np.sum(run_success))
    status = 0 if ok == runs else (1 if ok else -2)
    return {"success": ok > 0, "status": status, "nit": runs,
            "message": f"{ok} of {runs} runs identified the parameters" + ("" if ok == runs else
                                                                           f" ({runs - ok} failed, left out)")}


@dataclasses.dataclass(kw_only=True, repr=False)
class DesignStudy(Result):
    """Per-run results for one design (a :class:`~optcal.results.Result`: ``nit`` = runs, status 1 when some
    runs failed, -2 when all did).

    Attributes
    ----------
    name : str
    q : ndarray, shape (n, d) or None
        The design [rad] (None for random designs drawn per run).
    n : int
    delta_mean, delta_var : ndarray, shape (R,)
        Mean [mm] and variance [mm²] of δ_D over the validation configurations, per run (NaN: failed).
    p_mean, p_var : ndarray, shape (R,)
        Mean [%] and variance [%²] of P_Ω over the parameters, per run.
    run_success : ndarray of bool, shape (R,)
    run_nit : ndarray of int, shape (R,)       identification iterations per run
    typical_delta : ndarray, shape (n_validation,)
        δ_D per validation configuration in run 0 (Figure 13 style).
    typical_p : ndarray, shape (m,)
        P_Ω per parameter in run 0 (Figure 14 style).
    indices : dict
        O1 … O5 of the design at the nominal parameters (fixed designs only).
    """

    name: str
    q: np.ndarray | None
    n: int
    delta_mean: np.ndarray
    delta_var: np.ndarray
    p_mean: np.ndarray
    p_var: np.ndarray
    run_success: np.ndarray
    run_nit: np.ndarray
    typical_delta: np.ndarray | None = None
    typical_p: np.ndarray | None = None
    indices: dict | None = None

    @property
    def failures(self):
        return int((~self.run_success).sum())

    def summary(self):
        """``{metric: {mean, var, p5, p25, median, p75, p95}}`` over the successful runs."""
        return {k: _summary(getattr(self, k)) for k in _METRICS}

    def to_dict(self, per_run=True):
        """A JSON-ready dict: the summary, and with ``per_run`` (the default; :meth:`from_dict` needs it) every
        run's metrics, success flag and iterations (NaN as null)."""
        data = {"name": self.name, "n": self.n, "runs": int(self.run_success.size), "failures": self.failures,
                "summary": self.summary(), "success": self.success, "status": self.status, "message": self.message,
                "nit": self.nit}
        if self.indices is not None:
            data["indices"] = {k: float(v) for k, v in self.indices.items()}
        if self.q is not None:
            data["configurations_deg"] = np.degrees(self.q).tolist()
        if per_run:
            data["per_run"] = {k: [None if not np.isfinite(v) else float(v) for v in getattr(self, k)]
                               for k in _METRICS}
            data["per_run"].update(success=[bool(v) for v in self.run_success], nit=[int(v) for v in self.run_nit])
        if self.typical_delta is not None:
            data["typical_run"] = {"delta_D_mm": self.typical_delta.tolist(),
                                   "P_percent": None if self.typical_p is None else self.typical_p.tolist()}
        return _jsonable(data)

    @classmethod
    def from_dict(cls, data):
        """A design's study back from :meth:`to_dict` (written with ``per_run``); malformed is an OptcalError."""
        if not isinstance(data, dict):
            raise OptcalError(f"DesignStudy: expected a JSON object, got {type(data).__name__}")
        runs = data.get("per_run")
        if not isinstance(runs, dict) or "success" not in runs:
            raise OptcalError(f"DesignStudy {data.get('name')!r}: no per-run results (written with per_run=False?)")
        try:
            typical = data.get("typical_run") or {}
            q = data.get("configurations_deg")
            arrays = {k: np.array(runs[k], dtype=float) for k in _METRICS}
            return cls(name=data["name"], n=data["n"], q=None if q is None else np.radians(np.array(q, dtype=float)),
                       run_success=np.array(runs["success"], dtype=bool), run_nit=np.array(runs["nit"], dtype=int),
                       typical_delta=(None if typical.get("delta_D_mm") is None
                                      else np.array(typical["delta_D_mm"], dtype=float)),
                       typical_p=None if typical.get("P_percent") is None else np.array(typical["P_percent"], dtype=float),
                       indices=data.get("indices"), success=data["success"], status=data["status"],
                       message=data["message"], nit=data["nit"], **arrays)
        except (KeyError, TypeError, ValueError) as exc:
            raise OptcalError(f"DesignStudy: missing or malformed field ({exc})") from None


def _collect(name, q, n, rows, indices):
    rows = list(rows)
    arr = {k: np.array([r[k] for r in rows], dtype=float) for k in _METRICS}
    first = rows[0] if rows else {}
    ok = np.array([r["success"] for r in rows], dtype=bool)
    return DesignStudy(name=name, q=q, n=n, run_success=ok, run_nit=np.array([r["nit"] for r in rows], dtype=int),
                       typical_delta=first.get("typical_delta"), typical_p=first.get("typical_p"), indices=indices,
                       **_run_status(ok), **arr)


@dataclasses.dataclass(kw_only=True, repr=False)
class StudyResult(Result):
    """Result of :func:`simulate_study`: one :class:`DesignStudy` per design, plus the settings (a
    :class:`~optcal.results.Result` over all runs of all designs)."""

    problem: str
    designs: list
    settings: dict
    runs: int
    q_validation: np.ndarray
    parameters: tuple

    def to_dict(self, per_run=True):
        """A JSON-ready dict (``per_run``: see :meth:`DesignStudy.to_dict`; :meth:`from_dict` needs it)."""
        return _jsonable({"problem": self.problem, "runs": self.runs, "n_validation": int(self.q_validation.shape[0]),
                          "q_validation": self.q_validation, "settings": self.settings,
                          "parameters": list(self.parameters), "designs": [d.to_dict(per_run) for d in self.designs],
                          "success": self.success, "status": self.status, "message": self.message, "nit": self.nit})

    @classmethod
    def from_dict(cls, data):
        """A study back from :meth:`to_dict`; malformed is an OptcalError."""
        if not isinstance(data, dict):
            raise OptcalError(f"StudyResult: expected a JSON object, got {type(data).__name__}")
        try:
            return cls(problem=data["problem"], runs=data["runs"], settings=dict(data["settings"]),
                       parameters=tuple(data["parameters"]), q_validation=np.array(data["q_validation"], dtype=float),
                       designs=[DesignStudy.from_dict(d) for d in data["designs"]], success=data["success"],
                       status=data["status"], message=data["message"], nit=data["nit"])
        except (KeyError, TypeError, ValueError) as exc:
            raise OptcalError(f"StudyResult: missing or malformed field ({exc})") from None

    def comparison(self, reference=None, *, z_significant=1.96):
        """Mean δ_D with its Monte-Carlo standard error, and paired differences against a reference design.

        Run r draws the same actual parameters for every design (and the same noise for designs of equal
        size), so differences are compared run by run: the standard error of a mean difference is
        std(δ_design,r − δ_reference,r)/√R over the runs where both succeeded, far smaller than that of
        either mean when the designs' errors are correlated.

        Parameters
        ----------
        reference : str, optional
            Name of the reference design (default: the first).
        z_significant : float
            |difference| / standard error above which a difference is called significant (1.96: 5 %
            two-sided).

        Returns
        -------
        list of dict, one per design, in order: ``name``, ``n``, ``runs`` (successful), ``delta_mean``
        (mean over runs of the per-run mean δ_D [mm]), ``delta_se``, ``delta_p95`` (95th percentile over
        runs of the per-run mean δ_D), ``delta_rms`` (√ of the mean over runs and validation
        configurations of δ_D² [mm]), ``p_mean`` [%], ``p_se``, and against the reference
        ``ratio`` (delta_mean / reference's), ``diff_mean``, ``diff_se``, ``z`` and ``significant``.
        """
        names = [d.name for d in self.designs]
        ref_name = names[0] if reference is None else reference
        if ref_name not in names:
            raise OptcalError(f"unknown reference design {ref_name!r}; the designs are {', '.join(names)}")
        ref = self.designs[names.index(ref_name)]
        out = []
        for d in self.designs:
            ok = d.run_success & np.isfinite(d.delta_mean)
            dm, dv, pm = d.delta_mean[ok], d.delta_var[ok], d.p_mean[ok]
            k = max(int(ok.sum()), 1)
            row = {"name": d.name, "n": d.n, "runs": int(ok.sum()),
                   "delta_mean": float(dm.mean()) if dm.size else math.nan,
                   "delta_se": float(dm.std(ddof=1) / math.sqrt(k)) if dm.size > 1 else math.nan,
                   "delta_p95": float(np.percentile(dm, 95)) if dm.size else math.nan,
                   "delta_rms": float(math.sqrt(np.mean(dm ** 2 + dv))) if dm.size else math.nan,
                   "p_mean": float(pm.mean()) if pm.size else math.nan,
                   "p_se": float(pm.std(ddof=1) / math.sqrt(k)) if pm.size > 1 else math.nan}
            both = ok & ref.run_success & np.isfinite(ref.delta_mean)
            diff = d.delta_mean[both] - ref.delta_mean[both]
            se = float(diff.std(ddof=1) / math.sqrt(diff.size)) if diff.size > 1 else math.nan
            mean = float(diff.mean()) if diff.size else math.nan
            row.update(reference=ref_name, ratio=row["delta_mean"] / float(ref.delta_mean[both].mean())
                       if diff.size else math.nan, diff_mean=mean, diff_se=se,
                       z=mean / se if se and math.isfinite(se) and se > 0 else (0.0 if mean == 0 else math.nan))
            row["significant"] = bool(math.isfinite(row["z"]) and abs(row["z"]) > z_significant)
            out.append(row)
        return out

    def comparison_table(self, reference=None):
        """:meth:`comparison` as a text table (δ_D in mm, P_Ω in %)."""
        rows = self.comparison(reference)
        ref = rows[0]["reference"] if rows else ""
        lines = [f"{'design':<26}{'n':>4}{'mean dD':>11}{'+-SE':>10}{'p95 dD':>11}{'mean P':>9}"
                 f"{'vs ' + ref[:12]:>18}{'z':>8}"]
        for r in rows:
            vs = "-" if r["name"] == ref else f"{100 * (r['ratio'] - 1):+.1f} %"
            z = "" if r["name"] == ref else f"{r['z']:.1f}" + ("*" if r["significant"] else "")
            lines.append(f"{r['name']:<26}{r['n']:>4}{r['delta_mean']:>11.4g}{r['delta_se']:>10.2g}"
                         f"{r['delta_p95']:>11.4g}{r['p_mean']:>9.3g}{vs:>18}{z:>8}")
        lines.append("mean dD, p95 dD: mean and 95th percentile over runs of the per-run mean position error [mm]; "
                     "P: mean P_Omega [%]; z: paired difference / its standard error (* |z| > 1.96)")
        return "\n".join(lines)

    def table(self):
        """Text tables: one block per design, metrics × (mean, var, percentiles) over the runs."""
        blocks = []
        for d in self.designs:
            head = f"{d.name}: n = {d.n}, runs = {d.run_success.size}, failed = {d.failures}"
            if d.indices is not None:
                head += f", O1 = {d.indices['O1']:.4f}, O3 = {d.indices['O3']:.4f}"
            lines = [head, f"  {'metric':<16}{'mean':>11}{'var':>11}{'p5':>11}{'median':>11}{'p95':>11}"]
            for k, s in d.summary().items():
                lines.append(f"  {_LABELS[k]:<16}" + "".join(f"{s[c]:>11.4g}" for c in ("mean", "var", "p5", "median", "p95")))
            blocks.append("\n".join(lines))
        return "\n\n".join(blocks)


@dataclasses.dataclass(kw_only=True, repr=False)
class SweepResult(Result):
    """Result of :func:`size_sweep`: random designs of each size (Figures 11–12; a
    :class:`~optcal.results.Result` over all runs)."""

    problem: str
    sizes: np.ndarray
    studies: list
    settings: dict
    runs: int

    def to_dict(self):
        """A JSON-ready dict: one entry of ``results`` per size (:meth:`DesignStudy.to_dict`, with its runs)."""
        return _jsonable({"problem": self.problem, "runs": self.runs, "settings": self.settings,
                          "sizes": [int(s) for s in self.sizes], "results": [s.to_dict() for s in self.studies],
                          "success": self.success, "status": self.status, "message": self.message, "nit": self.nit})

    @classmethod
    def from_dict(cls, data):
        """A sweep back from :meth:`to_dict`; malformed is an OptcalError."""
        if not isinstance(data, dict):
            raise OptcalError(f"SweepResult: expected a JSON object, got {type(data).__name__}")
        try:
            return cls(problem=data["problem"], runs=data["runs"], settings=dict(data["settings"]),
                       sizes=np.array(data["sizes"], dtype=int),
                       studies=[DesignStudy.from_dict(d) for d in data["results"]], success=data["success"],
                       status=data["status"], message=data["message"], nit=data["nit"])
        except (KeyError, TypeError, ValueError) as exc:
            raise OptcalError(f"SweepResult: missing or malformed field ({exc})") from None

    def table(self):
        lines = [f"random designs, {self.runs} runs per size (mean over runs; failed runs excluded)",
                 f"{'n':>4}{'mean δ_D mm':>14}{'p95 δ_D mm':>13}{'mean P_Ω %':>13}{'p95 P_Ω %':>12}{'failed':>8}"]
        for s in self.studies:
            sm = s.summary()
            lines.append(f"{s.n:>4}{sm['delta_mean']['mean']:>14.4g}{sm['delta_mean']['p95']:>13.4g}"
                         f"{sm['p_mean']['mean']:>13.4g}{sm['p_mean']['p95']:>12.4g}{s.failures:>8}")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# public entry points


@dataclasses.dataclass(frozen=True, kw_only=True)
class StudySettings:
    """What a Monte-Carlo study simulates (validated on construction; ``replace`` makes variants).

    Attributes
    ----------
    runs : int                          runs per design (or per size)
    n_validation : int                  validation configurations drawn from the candidate pool
    noise : {"paper", "paper-variance", "tracker", "none"}, sigma_pos, sigma_rot, sigma_enc
        Noise preset and overrides [m], [rad], [rad] (:func:`optcal.measurements.noise_levels`).
    sigma_pos_ppm : float or None       distance-dependent position noise [ppm] (default: the preset's;
                                        :func:`optcal.measurements.noise_ppm`), in the data and, with
                                        ``weighting="sigma"``, in the weights
    angle_error, length_error : float   parameter error sizes [rad], [m] (default 0.1°, 0.01 m)
    error_distribution : {"sign", "normal"}
    method : {"lls", "ipopt"}           identification method in each run
    weighting : {"sigma", "unweighted"} identification weights: the noise σ, or 1 m / 1 rad
    """

    runs: int = 500
    n_validation: int = 100
    noise: str = "paper"
    sigma_pos: float | None = None
    sigma_rot: float | None = None
    sigma_enc: float | None = None
    sigma_pos_ppm: float | None = None
    angle_error: float = PAPER_ERRORS["angle"]
    length_error: float = PAPER_ERRORS["length"]
    error_distribution: str = "sign"
    method: str = "lls"
    weighting: str = "sigma"

    def __post_init__(self):
        object.__setattr__(self, "runs", _checks.whole(self.runs, "runs", minimum=1, maximum=MAX_RUNS))
        object.__setattr__(self, "n_validation", _checks.whole(self.n_validation, "n_validation", minimum=1))
        r = self.resolved()  # validates noise, errors, method and weighting
        object.__setattr__(self, "method", r.method)   # the canonical spellings (names match in any case)
        object.__setattr__(self, "error_distribution", r.error_distribution)
        object.__setattr__(self, "weighting", _checks.choice(self.weighting, ("sigma", "unweighted"), "weighting"))
        object.__setattr__(self, "noise", _checks.choice(self.noise, tuple(NOISE_PRESETS), "noise preset"))

    def resolved(self):
        """The noise levels and identification weights the runs use (an internal, picklable record)."""
        return _settings(self.noise, self.sigma_pos, self.sigma_rot, self.sigma_enc, self.angle_error,
                         self.length_error, self.error_distribution, self.method, self.weighting,
                         self.sigma_pos_ppm)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def _study_settings(settings, overrides):
    base = StudySettings() if settings is None else settings
    if not isinstance(base, StudySettings):
        raise OptcalError(f"settings must be an optcal.StudySettings, got {type(base).__name__}")
    known = {f.name for f in dataclasses.fields(StudySettings)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise OptcalError(f"unknown study setting(s) {', '.join(unknown)}; expected some of {', '.join(sorted(known))}")
    return base.replace(**overrides) if overrides else base


def _common(problem, s, rng, workers):
    if not isinstance(problem, Problem):
        raise OptcalError(f"expected an optcal.Problem, got {type(problem).__name__}")
    if workers is not None and workers != "auto":
        _checks.whole(workers, "workers", minimum=1)
    root = _seed_sequence(rng)
    valid_ss, runs_ss = root.spawn(2)
    pool_size = problem.pool_size
    if s.n_validation > pool_size:
        raise OptcalError(f"n_validation must be between 1 and {pool_size}, got {s.n_validation}")
    q_valid = random_configurations(problem, s.n_validation, np.random.default_rng(valid_ss))
    seeds = runs_ss.spawn(s.runs)
    return s.resolved(), q_valid, seeds


def simulate_study(problem: Problem, designs, settings=None, *, rng=None, executor=None, workers=None, chunk=None,
                   progress=False, **overrides):
    """Monte-Carlo calibration study of fixed designs side by side (paper Section 5.3, Figures 13–16).

    Parameters
    ----------
    problem : Problem
    designs : dict {name: array (n, d) [rad]} or sequence of (name, array)
    settings : StudySettings, optional
        What is simulated (default ``StudySettings()``: the paper's 500 runs, 100 validation
        configurations, paper noise and errors, LLS weighted by σ); ``overrides`` (any StudySettings
        field, e.g. ``runs=50``) change single settings.
    rng : int, SeedSequence, Generator or None
    executor : concurrent.futures.Executor or distributed.Client, optional
        Where runs execute (any Executor: thread or process pool, a Dask client's ``get_executor()``, or
        the Dask client itself). The problem and settings are pickled to it; results are the same as
        serial, bit for bit (every run has its own seed).
    workers : int, "auto" or None
        Without ``executor``: number of spawned worker processes (1 or None: in this process),
        capped to the CPUs available (with a warning). ``"auto"`` chooses from the work size: the
        first runs are timed here (they count as results), and a pool is started only when its
        predicted saving, ``W - (S + W / w)`` for ``W`` seconds of remaining runs, ``w`` workers and
        ``S`` ≈ 1 s start-up per worker, is at least another ``S``; else every run stays in this
        process. ``w`` is at most the CPUs left idle by other programs while the runs were timed
        (plus this process's own). On 2 idle cores with 3-8 ms per run that means one process below
        roughly 500-1300 runs (summed over designs or sizes).
    chunk : int or None
        Runs per task sent to the executor or pool (does not change results). None: from the timed
        runs, at least 0.2 s of work per task, but no more than an equal share per worker.
    progress : bool
        Show a tqdm progress bar on stderr.

    Returns
    -------
    StudyResult
    """
    study = _study_settings(settings, overrides)
    settings, q_valid, seeds = _common(problem, study, rng, workers)
    items = list(designs.items()) if isinstance(designs, dict) else list(designs)
    if not items:
        raise OptcalError("no designs to study")
    prepared = []
    for name, q in items:
        q = problem.check_configurations(np.asarray(q, dtype=float), what=f"design {name!r}: configuration")
        prepared.append((str(name), q))
    results = _execute(problem, [(settings, q_valid, q, q.shape[0]) for _, q in prepared], seeds, executor,
                       workers, chunk, progress)
    studies = []
    for (name, q), rows in zip(prepared, results):
        idx = observability_indices(problem.model.jacobian_batch(q))
        studies.append(_collect(name, q, q.shape[0], rows, idx))
    return StudyResult(problem=problem.name, designs=studies, settings=_settings_json(settings, study),
                       runs=study.runs, q_validation=q_valid, parameters=tuple(problem.parameters),
                       **_run_status(np.concatenate([d.run_success for d in studies])))


def size_sweep(problem: Problem, sizes=None, settings=None, *, rng=None, executor=None, workers=None, chunk=None,
               progress=False, **overrides):
    """Random designs of each size (Figures 11–12): a fresh random design from the pool in every run.

    ``sizes`` defaults to ``problem.n_min … problem.n_max``; other parameters as :func:`simulate_study`
    (``settings`` default ``StudySettings(runs=100)``).
    Run ``r`` draws the same actual parameters at every size.

    Returns
    -------
    SweepResult
    """
    study = _study_settings(StudySettings(runs=100) if settings is None else settings, overrides)
    settings, q_valid, seeds = _common(problem, study, rng, workers)
    pool_size = problem.pool_size
    sizes = np.arange(problem.n_min, problem.n_max + 1) if sizes is None else np.asarray(sizes, dtype=int).ravel()
    need = min_measurements(problem)
    if sizes.size == 0 or sizes.min() < need or sizes.max() > pool_size:
        raise OptcalError(f"sizes must lie between {need} (the fewest configurations with more rows than the "
                          f"{problem.n_params} parameters) and the pool size {pool_size}")
    results = _execute(problem, [(settings, q_valid, None, int(n)) for n in sizes], seeds, executor, workers,
                       chunk, progress)
    studies = [_collect(f"random n={n}", None, int(n), rows, None) for n, rows in zip(sizes, results)]
    return SweepResult(problem=problem.name, sizes=sizes, studies=studies, settings=_settings_json(settings, study),
                       runs=study.runs, **_run_status(np.concatenate([s.run_success for s in studies])))


def _settings_json(settings, study):
    d = settings.as_dict()
    d.update(noise=study.noise, weighting=study.weighting)
    return d
