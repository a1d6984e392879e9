"""The full design pipeline: size selection, exchange, set shrinking, IPOPT polish, certificate.

``method="proposed"`` is the paper's modified DETMAX for problem (28) (maximise O3 s.t. O1 ≥ O1ˢ)
followed by set shrinking and the IPOPT polish; ``"detmax-o1"`` is DETMAX maximising O1 only and
``"random"`` a random n-point set (the paper's two control groups).

Criteria (``criterion``, :mod:`optcal.doe.criteria`): the proposed method maximises the problem's
``design_criterion`` by default (V, σ-weighted with the problem's ``design_noise`` preset; O3, the paper's
criterion, for the paper's problems), or the one given: O3, D, A (−tr M⁻¹) or V (−tr(W M⁻¹), the mean
predicted variance of the end-effector position over validation configurations), always subject to
O1 ≥ O1ˢ (``o1_min=0``: no constraint); every stage (exchange, set shrinking, polish) optimises the chosen
criterion. ``weighting="sigma"`` divides the criterion's Jacobian rows by the measurement standard
deviations (position [m], rotation [rad]; the ``noise`` preset's σ, by default the problem's
``design_noise``, unless ``sigma_pos``/``sigma_rot``/``sigma_pos_ppm`` are given), so M⁻¹ is the covariance of
the σ-weighted least-squares estimate; the O1 constraint and the reported O1–O5 always use the
unweighted rows (the paper's indices). Default: ``"unweighted"`` for O3 and D (the paper's indices),
``"sigma"`` for A and V (variances).

A distance-dependent position σ (the ``tracker`` preset's 5 ppm, or ``sigma_pos_ppm``) weights each
configuration's position rows by its own σ = sigma_pos + ppm·10⁻⁶·‖p‖, p its measured point in the
measurement frame (:class:`optcal.doe.RowWeights`), as identification weights them: in the exchange and
the certificate (every pool candidate's σ), in set shrinking (every trial configuration's) and in the
polish (a CasADi expression of q). So the V design's ``predicted_rms_position_mm`` = √tr(W M⁻¹) is the
prediction of the identification's own covariance at the design.

:func:`design` is a short sequence of stage calls (``_stage_*`` below), configured by one
:class:`DesignSettings`; each stage's summary goes into ``DesignResult.stages`` and its time into
``DesignResult.timings``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time
import warnings

import numpy as np

from .. import _checks
from ..conventions import wrap_differences
from ..errors import OptcalError
from ..indices import observability_indices, weakest_direction
from ._pool import Pool, information
from .certificate import certify as _certify, o1_upper_bound
from .exchange import exchange_design, random_subset
from .polish import polish_design
from .shrink import shrink_design
from .result import DISTINCT_TOL, DesignResult, design_for, distinct_count, read_design  # noqa: F401  (moved)
from .settings import (CERTIFICATE_MODES, DEFAULT_CERTIFICATE, DEFAULT_N_VALIDATION, MAX_SETS,  # noqa: F401
                       MAX_TRIES, METHODS, WEIGHTINGS, DesignSettings)
from .size import o1_min_for, select_size

__all__ = ["METHODS", "CERTIFICATE_MODES", "WEIGHTINGS", "DesignSettings", "DesignResult", "design", "check_size",
           "read_design", "design_for", "distinct_count", "DISTINCT_TOL", "validation_configurations",
           "DEFAULT_CERTIFICATE", "DEFAULT_N_VALIDATION"]


def check_size(problem, n, pool_size=None):
    """Validate a design size: a whole number with n ≥ n_L (enough rows for m parameters) and n ≤ pool."""
    n = _checks.whole(n, "n (the number of configurations)")
    if n < 1:
        raise OptcalError(f"n must be a positive number of configurations, got {n}")
    if n < problem.n_min:
        raise OptcalError(f"n = {n} is below n_L = {problem.n_min}, the fewest configurations that give "
                          f"{problem.n_params} parameters enough rows ({problem.n_rows} per configuration)")
    pool_size = problem.pool_size if pool_size is None else pool_size
    if n > pool_size:
        raise OptcalError(f"n = {n} exceeds the candidate pool ({pool_size} configurations)")
    return n


class _Stages:
    """Runs the stages in order: times each, shows a stage bar on stderr when asked."""

    def __init__(self, names, progress):
        self.timings = {}
        self.bar = None
        self.progress = progress
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=len(names), file=sys.stderr, leave=False, unit="stage", position=0)

    def run(self, name, fn, *args, **kwargs):
        if self.bar is not None:
            self.bar.set_description(name)
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        self.timings[name] = time.perf_counter() - t
        if self.bar is not None:
            self.bar.update(1)
        return out

    @contextlib.contextmanager
    def inner(self, total, desc):
        """A second-line bar for the iterations within a stage: yields its ``update(k=1)``, or None without
        progress; the bar is closed on exit."""
        if not self.progress:
            yield None
            return
        from tqdm import tqdm

        bar = tqdm(total=total, file=sys.stderr, leave=False, desc=desc, position=1)
        try:
            yield lambda k=1: bar.update(k)
        finally:
            bar.close()

    def close(self):
        if self.bar is not None:
            self.bar.close()


def design(problem, n_poses=None, o1_min=None, method=None, *, settings=None, rng=0, pool=None, executor=None,
           **options):
    """Design n measurement configurations for ``problem``.

    Parameters
    ----------
    problem : optcal.Problem
    n_poses, o1_min, method
        Shortcuts for the :class:`DesignSettings` fields of the same names.
    settings : DesignSettings, optional
        All settings (default ``DesignSettings()``); ``n_poses``, ``o1_min``, ``method`` and ``options``
        (any other :class:`DesignSettings` field, e.g. ``shrink=False``, ``n_tries=2``,
        ``criterion="V"``) override it.
    rng : int, Generator or None
        Seed of every random choice.
    pool : Pool or str, optional
        A candidate pool (:func:`optcal.candidate_pool`), or its source (``"grid"``, ``"sample:N"``,
        ``"sobol:N"``, a CSV path; sampled with ``rng``'s seed). Default: the problem's grid.
    executor : concurrent.futures.Executor or distributed.Client, optional
        Run the exchange's tries in parallel there (a process pool, a Dask client or its
        ``get_executor()``). Every try has its own seed spawned from ``rng``, so the design is the same
        with or without an executor. (Process pools need the ``if __name__ == "__main__":`` guard.)

    Returns
    -------
    DesignResult

    Raises
    ------
    OptcalError
        Bad settings or n; a declared parameter set that the pool cannot identify (the message names the
        redundant parameters); an O1ˢ that no design found meets (the message gives the best O1 reached and
        a certified upper bound on O1 for the pool); a validation file that does not fit the problem.
    """
    s = _settings(settings, n_poses=n_poses, o1_min=o1_min, method=method, **options).for_problem(problem)
    _checks.seed(rng)
    seed = int(rng) if isinstance(rng, (int, np.integer)) else None
    gen = np.random.default_rng(rng)
    proposed = s.method == "proposed"
    crit_name = s.resolved_criterion()
    need_size = s.n_poses is None or (proposed and s.o1_min is None)
    names = (["pool"] + (["size"] if need_size else []) + (["validation"] if crit_name == "V" else []) + ["exchange"]
             + (["shrink"] if proposed and s.shrink else []) + (["polish"] if proposed and s.polish else [])
             + (["certificate"] if s.certificate != "none" else []))
    given_validation = _given_validation(problem, s) if crit_name == "V" else None  # bad files fail first
    st = _Stages(names, s.progress)
    stages = {}
    delta = s.separation(problem)
    cert_timings = {}
    try:
        pool = st.run("pool", _stage_pool, problem, pool, s.n_poses, rng)
        stages["pool"] = _pool_summary(problem, pool)
        n, o1_min, size_info = s.n_poses, s.o1_min, None
        if need_size:
            # Same seed as ``optcal size --seed S``, so both commands select the same n and O1ˢ.
            size_rng = seed if seed is not None else np.random.default_rng(gen.integers(2 ** 63))
            n, o1_min, size_info = st.run("size", _stage_size, problem, pool, s, size_rng)
        _check_pool_size(problem, pool, n)
        n = check_size(problem, n, pool.size)
        o1_min = o1_min if proposed else None
        ex_rng = np.random.default_rng(gen.integers(2 ** 63))
        crit = _Setup(problem, pool, s)
        if crit_name == "V":
            st.run("validation", crit.validation, problem, s, given_validation,
                   np.random.default_rng(gen.integers(2 ** 63)))
        ex = st.run("exchange", _stage_exchange, problem, pool, s, n, o1_min, ex_rng, st, crit, executor)
        stages["exchange"] = {"O1": ex.o1, "O3": ex.o3, "iterations": ex.nit, "exact_evaluations": ex.evaluated,
                              "tries": ex.tries, "pool_indices": ex.indices.tolist()}
        if crit_name is not None:
            stages["exchange"]["value"] = ex.value
        if getattr(ex, "screening", None):
            stages["exchange"]["screening"] = ex.screening
        Q, value, off_grid = pool.Q[ex.indices], ex.value, False
        status, messages = 0, [f"exchange converged after {ex.nit} exchanges"]
        kw = dict(criterion=crit_name, W=crit.W, row_weights=crit.row_weights) if crit_name else {}
        if "shrink" in names:
            with st.inner(Q.size * s.K, "shrink windows") as update:
                sh = st.run("shrink", shrink_design, problem, Q, o1_min, K=s.K, min_separation=delta,
                            progress=update, **kw)
            broken = _fits(problem, sh.Q, delta)
            stages["shrink"] = {"O1": sh.o1, "O3": sh.o3, "value": sh.value, "rounds": sh.nit,
                                "replacements": sh.replacements, **({"rejected": broken} if broken else {})}
            if sh.value > value and not broken:
                Q, value, off_grid = sh.Q, sh.value, True
        if "polish" in names:
            io = s.ipopt_options or {}
            most = io.get("max_iter", io.get("ipopt.max_iter", 200))
            with st.inner(most, "polish: IPOPT iterations") as update:
                po = st.run("polish", polish_design, problem, Q, o1_min, ipopt_options=s.ipopt_options,
                            min_separation=delta, progress=update, **kw)
            stages["polish"] = {"O1": po.o1, "O3": po.o3, "value": po.value, "improved": po.improved,
                                "ipopt_status": po.ipopt_status, "ipopt_success": po.success, "iterations": po.nit,
                                "message": po.message}
            if po.improved:
                Q, value, off_grid = po.Q, po.value, True
            messages.append(po.message)
            if not po.success:
                status = 1
                messages.append("the polish stopped short of convergence" +
                                ("; the start was kept" if not po.improved else "; its best point was kept"))
        J_design = problem.model.jacobian_batch(Q)
        idx = observability_indices(J_design)
        criterion = crit.summary(J_design, Q) if crit_name is not None else None
        cert = None
        if "certificate" in names:
            cert = st.run("certificate", _stage_certificate, problem, pool, s, n, o1_min, ex, J_design, Q, idx,
                          off_grid, crit, cert_timings)
    finally:
        st.close()
    for k, v in cert_timings.items():  # the certificate's parts, e.g. "certificate: O3"
        if k != "total":
            st.timings[f"certificate: {k}"] = v
    success = True
    if o1_min is not None and idx["O1"] < o1_min * (1 - 1e-9):
        success, status = False, -3
        messages.append(f"O1 = {idx['O1']:.6g} is below O1_min = {o1_min:.6g}")
    broken = _fits(problem, Q, delta)
    if broken:  # cannot happen: every stage result is checked; never return such a design silently
        raise OptcalError(f"internal error: the design breaks its constraints ({'; '.join(broken)})")
    weakest = weakest_direction(J_design, problem.parameters)
    return DesignResult(problem=problem.name, method=s.method, seed=seed, n=n, joint_names=problem.joint_names,
                        Q=Q, indices=idx, o1_min=o1_min, certificate=cert, success=success, status=status,
                        message="; ".join(messages), nit=ex.nit, stages=stages, timings=st.timings,
                        size_selection=size_info, settings=s.to_dict(), measurement=problem.measurement,
                        min_separation=delta, collision=stages["pool"]["collision"], criterion=criterion,
                        weakest_direction=weakest, n_distinct=distinct_count(Q, revolute=problem.robot.revolute))


def validation_configurations(problem, n=DEFAULT_N_VALIDATION, rng=0):
    """``n`` seeded configurations drawn uniformly inside the joint limits (and the problem's cell, when
    it has one), shape (n, d) [rad]: the default task space of criterion V.

    A continuous sample, so it never coincides with grid configurations (the calibration study draws
    its validation configurations from the grid pool, a different sample).
    """
    n = _checks.whole(n, "n (validation configurations)", minimum=1)
    gen = _checks.generator(rng)
    cell = getattr(problem, "cell", None)
    lims = problem.robot.limits if cell is None else cell.joint_limits(problem)
    if cell is None:
        return gen.uniform(lims[:, 0], lims[:, 1], size=(n, problem.n_joints))
    kept, drawn = [], 0
    while sum(len(k) for k in kept) < n:
        Q = gen.uniform(lims[:, 0], lims[:, 1], size=(max(2 * n, 100), problem.n_joints))
        drawn += Q.shape[0]
        kept.append(Q[np.asarray(cell.feasible(problem, Q), dtype=bool)])
        if drawn > 1000 * n and sum(len(k) for k in kept) < n:
            raise OptcalError(f"problem {problem.name!r}: fewer than {n} of {drawn} random configurations inside "
                              f"the joint limits meet the cell; give validation configurations")
    return np.concatenate(kept)[:n]


def _given_validation(problem, s):
    """The validation configurations given in the settings (CSV path or array), checked; None if none."""
    v = s.validation
    if v is None:
        return None
    if isinstance(v, str):
        from ..columns import read_configurations

        try:
            return read_configurations(v, problem)
        except OptcalError as exc:
            raise OptcalError(f"validation configurations: {exc}") from None
    if v.shape[1] != problem.n_joints:
        raise OptcalError(f"validation configurations must have {problem.n_joints} joint values each, got shape {v.shape}")
    return problem.check_configurations(v, what="validation configuration")


class _Setup:
    """The criterion as the stages see it: name, V's weight W, the row weights and the weighted pool.

    ``row_weights`` is what shrinking and the polish get: None (unweighted), the constant weights (q,)
    when the σ has no distance term, else the :class:`optcal.doe.RowWeights` (each configuration its own
    σ); ``J`` is the pool as the exchange and the certificate read it (each candidate's rows weighted by
    its own σ)."""

    def __init__(self, problem, pool, s):
        self.name = s.resolved_criterion()
        self.weighting = s.resolved_weighting()
        self.model = problem.model
        self.W = None
        self.validation_info = None
        self.row_weights = None
        self.sigma = None
        self.weights = s.row_weights(problem)
        pool_w = None
        if self.weights is not None:
            self.sigma = s.sigma()
            if self.weights.constant:
                self.row_weights = pool_w = self.weights.rows()
            else:
                self.row_weights = self.weights
                pool_w = self.weights.at(problem.model, pool.Q)   # (N, q): every candidate's own σ
        from ._pool import as_blocks, weighted_blocks

        # the pool's blocks as the exchange reads them (any storage); weighted ones scale the rows as read
        self.J = as_blocks(pool) if pool_w is None else weighted_blocks(pool, pool_w)
        self.J_o1 = None if pool_w is None else as_blocks(pool)
        self.noise = s.noise

    def validation(self, problem, s, given, rng):
        from .criteria import validation_weight

        if given is None:
            Qv = validation_configurations(problem, s.n_validation, rng)
            info = {"source": "sample", "configurations": int(Qv.shape[0]),
                    "note": "uniform inside the joint limits" + (" and the cell" if getattr(problem, "cell", None)
                                                                 is not None else "") + ", seeded by the design's seed"}
        else:
            Qv = given
            info = {"source": s.validation if isinstance(s.validation, str) else "array",
                    "configurations": int(Qv.shape[0])}
        self.W = validation_weight(problem.model.jacobian_batch(Qv))
        self.validation_info = info

    def criterion(self):
        from .criteria import make_criterion

        return make_criterion(self.name, self.W)

    def weighted(self, J, Q):
        """The blocks J (n, q, m) of the configurations Q (n, d) as the criterion sees them."""
        from .criteria import apply_row_weights, row_weights_at

        return apply_row_weights(J, row_weights_at(self.row_weights, self.model, Q))

    def label(self):
        """How the criterion's rows are weighted, in words (for the certificate)."""
        if self.sigma is None:
            return "sigma-weighted rows"
        ppm = f" + {self.weights.sigma_pos_ppm:g} ppm of the distance" if not self.weights.constant else ""
        return f"sigma-weighted rows (sigma_pos {self.sigma[0]:g} m{ppm}, sigma_rot {self.sigma[1]:g} rad)"

    def summary(self, J_design, Q):
        """The ``criterion`` dict of the design JSON."""
        crit = self.criterion()
        M = information(self.weighted(J_design, Q))
        value = float(crit.value(M))
        out = {"name": self.name, "description": crit.description, "weighting": self.weighting, "value": value}
        if self.sigma is not None:
            sp = self.weights.position_sigma(self.weights.points(self.model, Q))
            out.update(sigma_pos=self.sigma[0], sigma_rot=self.sigma[1], sigma_pos_ppm=self.weights.sigma_pos_ppm,
                       sigma_position_mm=[1e3 * float(sp.min()), 1e3 * float(sp.max())],
                       sigma_source=f"noise preset {self.noise!r} with any sigma_pos/sigma_rot/sigma_pos_ppm "
                                    "overrides; position sigma = sigma_pos + sigma_pos_ppm * 1e-6 * the measured "
                                    "point's distance from the measurement frame's origin (sigma_position_mm: "
                                    "its range over the design)")
        unit = {"O3": "lambda_min(M)", "D": "log det M", "A": "-tr(M^-1)", "V": "-tr(W M^-1)"}[self.name]
        if self.weighting == "sigma":
            unit += {"O3": " [1/sigma^2 units]", "D": " [1/sigma^2 units]", "A": " [m^2 and rad^2 mixed]",
                     "V": " [m^2]"}[self.name]
        else:
            unit += " [rows in m and rad]" if self.name in ("O3", "D") else " [per unit measurement variance]"
        out["units"] = unit
        if self.name == "V":
            out["validation"] = self.validation_info
            if self.weighting == "sigma" and value <= 0:
                out["predicted_rms_position_mm"] = 1e3 * math.sqrt(-value)
        return out


def _settings(settings, **overrides):
    base = DesignSettings() if settings is None else settings
    if not isinstance(base, DesignSettings):
        raise OptcalError(f"settings must be an optcal.DesignSettings, got {type(base).__name__}")
    changes = {k: v for k, v in overrides.items() if v is not None or k not in ("n_poses", "o1_min", "method")}
    known = {f.name for f in dataclasses.fields(DesignSettings)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise OptcalError(f"unknown design setting(s) {', '.join(unknown)}; expected some of {', '.join(sorted(known))}")
    return base.replace(**changes) if changes else base


def _stage_pool(problem, pool, n=None, rng=0):
    if pool is None:
        pool = Pool(problem)
    elif not isinstance(pool, Pool):
        from .candidates import candidate_pool

        pool = candidate_pool(problem, pool, rng=rng)
    if pool.problem is not problem and (pool.problem.name, pool.problem.parameters, pool.problem.measurement) != (
            problem.name, problem.parameters, problem.measurement):
        raise OptcalError(f"the candidate pool was made for problem {pool.problem.name!r}, not {problem.name!r}")
    if n is not None:
        _check_pool_size(problem, pool, n)
    try:
        _check_identifiable(problem, pool)
    except OptcalError as exc:
        f = pool.filtering
        if f is None or f["kept"] == f["candidates"]:
            raise
        from ..cell import infeasible_message

        raise OptcalError(f"{exc}; the pool is what the cell left: {infeasible_message(f)}") from None
    return pool


def _check_pool_size(problem, pool, n):
    """An n larger than what the cell (and self-collision) left of the pool: say which constraint removed most."""
    f = pool.filtering
    if f is not None and f["kept"] < f["candidates"] and isinstance(n, (int, np.integer)) and n > pool.size:
        from ..cell import infeasible_message

        raise OptcalError(f"problem {problem.name!r}: {infeasible_message(f, n)}")


def _pool_summary(problem, pool):
    """``stages.pool``: the pool's size and what the cell and the self-collision check removed from it."""
    from ..collision import collision_status

    f = pool.filtering
    out = {"size": pool.size, "description": pool.describe(), "storage": pool.storage}
    if f is not None:
        out.update(candidates=f["candidates"], removed=f["removed"], worst_violation=f["worst"],
                   collision=f["collision"])
    else:
        out["collision"] = collision_status(problem)
        out["collision"]["note"] = "the pool was given unfiltered (Pool(constrained=False))"
    if getattr(problem, "cell", None) is not None:
        out["cell"] = problem.cell.to_dict(problem)
    return out


def _fits(problem, Q, delta):
    """The reasons why Q breaks the cell, the separation or self-collision ([] when it fits)."""
    from ..cell import admissible

    return admissible(problem, Q, delta)


def _check_identifiable(problem, pool, sample=400):
    """Refuse a declared parameter set that the pool cannot identify, naming the redundant parameters.

    The column-scaled information matrix of a seeded sample of the pool is tested first (cheap); only when it
    is rank deficient does the identifiability analysis run to name the parameters.
    """
    from ..identifiability import SUBSET_RTOL, _near_warning, analyse_identifiability

    N = pool.size
    idx = np.random.default_rng(0).choice(N, size=min(sample, N), replace=False)
    X = pool.blocks(np.sort(idx)).reshape(-1, pool.m)
    norms = np.linalg.norm(X, axis=0)
    if np.all(norms > 0):
        s = np.linalg.svd(X / norms, compute_uv=False)
        if s[-1] > 1e-8 * s[0]:
            if s[-1] < SUBSET_RTOL * s[0]:  # identifiable, but maybe only through a near-redundant direction
                res = analyse_identifiability(problem.robot, problem.parameters, problem.measurement)
                for line in _near_warning(res, f"the declared parameters of {problem.name!r}"):
                    warnings.warn(line, RuntimeWarning, stacklevel=4)
            return
    res = analyse_identifiability(problem.robot, problem.parameters, problem.measurement)
    redundant = ", ".join(res.redundant) if res.redundant else "none found by the analysis (check the pool)"
    raise OptcalError(f"the declared parameters of {problem.name!r} are not identifiable from this pool: rank "
                      f"{res.rank} of {res.count}; redundant: {redundant} (optcal identifiability {problem.name})")


def _stage_size(problem, pool, s, rng):
    size = select_size(pool, n_min=problem.n_min, n_max=problem.n_max, n_sets=s.n_sets, threshold=s.threshold,
                       rng=rng)
    n = check_size(problem, size.n, pool.size) if s.n_poses is None else s.n_poses
    o1_min = o1_min_for(size, n) if s.o1_min is None else s.o1_min
    return n, o1_min, {"n": size.n, "O1_min": o1_min_for(size, n), "rule": size.rule, "plateau": size.plateau}


def _separation(problem, pool, delta):
    """``(Q, delta, revolute)`` for the exchange when the pool has two candidates closer than delta, else None.

    Distances take revolute joints modulo a turn (``revolute = problem.robot.revolute``). Two points of a grid
    differ in some joint by at least that joint's smallest gap between grid values (around the circle for a
    revolute joint), so a grid pool needs nothing when the smallest gap is at least delta; other pools are
    checked by nearest neighbours (a periodic k-d tree).
    """
    if delta <= 0 or pool.size < 2:
        return None
    revolute = problem.robot.revolute
    gaps = [_grid_gap(g, r) for g, r in zip(problem.joint_grids(), revolute) if len(g) > 1]
    if gaps and min(gaps) >= delta * (1 - 1e-9) and _on_grid(pool.Q, problem):
        return None
    from scipy.spatial import cKDTree

    turn = 2 * math.pi
    box = np.where(revolute, turn, 0.0)  # 0: not periodic
    X = np.where(revolute, np.mod(pool.Q, turn), pool.Q)
    tree = cKDTree(np.where(X >= turn, 0.0, X), boxsize=box)
    for start in range(0, pool.size, 65536):  # stop at the first close pair (a large sample has one early)
        dist, _ = tree.query(tree.data[start:start + 65536], k=2, distance_upper_bound=delta)
        if dist[:, 1].min() < delta * (1 - 1e-9):
            return pool.Q, delta, revolute
    return None


def _grid_gap(values, revolute):
    """Smallest difference between two of a joint's grid values, modulo a turn for a revolute joint."""
    D = np.abs(wrap_differences((values[:, None] - values[None, :])[..., None], [revolute]))[..., 0]
    return float(np.min(D[~np.eye(len(values), dtype=bool)]))


def _on_grid(Q, problem):
    """Every row of Q is a point of the problem's grid (to 1e-9)."""
    grids = problem.joint_grids()
    for j, g in enumerate(grids):
        k = np.clip(np.searchsorted(g, Q[:, j]), 1, max(len(g) - 1, 1)) if len(g) > 1 else np.zeros(len(Q), int)
        near = np.minimum(np.abs(Q[:, j] - g[k]), np.abs(Q[:, j] - g[k - 1]) if len(g) > 1 else np.inf)
        if not np.all(near <= 1e-9):
            return False
    return True


def _stage_exchange(problem, pool, s, n, o1_min, rng, st, crit, executor=None):
    separation = _separation(problem, pool, s.separation(problem))
    if s.method == "random":
        return random_subset(pool, n, rng=rng, separation=separation)
    screen = s.screen_size if s.screen_above is not None and pool.size > s.screen_above else None
    with st.inner(s.n_tries, "exchange tries") as update:
        ex = exchange_design(crit.J, n, o1_min, crit.criterion(), n_tries=s.n_tries, n_start=problem.n_min, rng=rng,
                             progress=update, executor=executor, J_o1=crit.J_o1, separation=separation,
                             screen=screen)
    if s.method == "proposed" and not ex.feasible:
        ref = exchange_design(pool, n, None, "O1", n_tries=s.n_tries, n_start=problem.n_min,
                              rng=np.random.default_rng(0), executor=executor, screen=screen)
        bound = o1_upper_bound(pool, n, [pool.M(ref.indices), pool.M(ex.indices)])
        certain = " (so no n-point design from the pool can meet it)" if o1_min > bound else ""
        raise OptcalError(f"O1_min = {o1_min:g} cannot be met with n = {n}: the best design found reaches "
                          f"O1 = {ref.o1:.4f}; no design from the pool exceeds O1 = {bound:.4f}{certain}")
    return ex


def _stage_certificate(problem, pool, s, n, o1_min, ex, J_design, Q, idx, off_grid, crit, timings):
    """The certificate over the whole pool (its blocks streamed in chunks), started from the pool design the
    exchange found (a good, nonsingular start: the bounds after a fixed number of iterations are then
    tight), with the O3 bound under O1 ≥ O1ˢ.

    The O3, O1 and constrained O3 bounds are of the unweighted rows (comparable with the indices); the
    design's criterion's own bound (A, V; O3 or D when weighted) of its rows (each pool candidate's and
    each design configuration's rows weighted by its own σ when the σ depends on the distance).
    """
    name = crit.name or "O3"
    value = None
    if crit.name is not None and (crit.name in ("A", "V") or crit.row_weights is not None):
        v = float(crit.criterion().value(information(crit.weighted(J_design, Q))))
        value = -v if crit.name in ("A", "V") else v
    label = crit.label()
    return _certify(pool, n, information(J_design), idx["O3"], idx["O1"], mode=s.certificate,
                    o1_min=o1_min if o1_min else None, criterion=name, W=crit.W, start=ex.indices,
                    M_refs=[pool.M(ex.indices)], pool_label=pool.describe(), off_grid=off_grid, value=value,
                    J_weighted=crit.J if crit.row_weights is not None else None, weighting_label=label,
                    timings=timings, pool_scope=pool.scope())
