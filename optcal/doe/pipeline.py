"""The full design pipeline: size selection, exchange, set shrinking, IPOPT polish, certificate.

``method="proposed"`` is the paper's modified DETMAX for problem (28) (maximise O3 s.t. O1 ≥ O1ˢ)
followed by set shrinking and the IPOPT polish; ``"detmax-o1"`` is DETMAX maximising O1 only and
``"random"`` a random n-point set (the paper's two control groups).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import OptcalError
from ..indices import observability_indices
from ._pool import Pool, information
from .certificate import certify as _certify, o1_upper_bound
from .exchange import exchange_design, random_subset
from .polish import polish_design
from .shrink import shrink_design
from .size import DEFAULT_SETS, DEFAULT_THRESHOLD, o1_min_for, select_size

__all__ = ["METHODS", "DesignResult", "design", "check_size", "make_pool"]

METHODS = ("proposed", "detmax-o1", "random")


@dataclass
class DesignResult:
    """A measurement-configuration design.

    Attributes
    ----------
    problem : str                  problem name
    method : str                   "proposed" | "detmax-o1" | "random"
    seed : int or None
    n : int
    joint_names : tuple of str
    Q : ndarray, shape (n, d)      configurations [rad]
    indices : dict                 O1 … O5 of the design
    o1_min : float or None         O1ˢ used
    certificate : dict or None     bounds over the grid pool (see :mod:`optcal.doe.certificate`)
    success : bool
    status : str
    message : str
    stages : dict                  per-stage indices and solver statuses
    timings : dict                 seconds per stage
    size_selection : dict or None  n / O1ˢ selection summary when it ran
    """

    problem: str
    method: str
    seed: int | None
    n: int
    joint_names: tuple
    Q: np.ndarray
    indices: dict
    o1_min: float | None
    certificate: dict | None
    success: bool
    status: str
    message: str
    stages: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    size_selection: dict | None = None

    @property
    def q_deg(self):
        return np.degrees(self.Q)

    def to_dict(self):
        """The design JSON (``configurations_deg`` in degrees; everything else SI or dimensionless)."""
        from .. import __version__

        return {
            "problem": self.problem,
            "method": self.method,
            "seed": self.seed,
            "n": self.n,
            "joint_names": list(self.joint_names),
            "configurations_deg": [[float(v) for v in row] for row in self.q_deg],
            "indices": {k: float(self.indices[k]) for k in ("O1", "O2", "O3", "O4", "O5")},
            "O1_min": self.o1_min,
            "certificate": self.certificate,
            "success": self.success,
            "status": self.status,
            "message": self.message,
            "stages": self.stages,
            "size_selection": self.size_selection,
            "timings": self.timings,
            "optcal_version": __version__,
        }


def _int_arg(value, what):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise OptcalError(f"{what} must be a whole number, got {value!r}")
    return int(value)


def check_size(problem, n, pool_size=None):
    """Validate a design size: a whole number with n ≥ n_L (enough rows for m parameters) and n ≤ pool."""
    n = _int_arg(n, "n (the number of configurations)")
    if n < 1:
        raise OptcalError(f"n must be a positive number of configurations, got {n}")
    if n < problem.n_min:
        raise OptcalError(f"n = {n} is below n_L = {problem.n_min}, the fewest configurations that give "
                          f"{problem.n_params} parameters enough rows ({problem.n_rows} per configuration)")
    pool_size = problem.pool_size if pool_size is None else pool_size
    if n > pool_size:
        raise OptcalError(f"n = {n} exceeds the candidate pool ({pool_size} configurations)")
    return n


def make_pool(problem):
    """The problem's grid pool with its Jacobian blocks."""
    return Pool(problem)


class _Progress:
    def __init__(self, enabled, total):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, file=sys.stderr, leave=False, unit="stage")

    def stage(self, name):
        if self.bar is not None:
            self.bar.set_description(name)

    def step(self):
        if self.bar is not None:
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def design(problem, n_poses=None, o1_min=None, method="proposed", *, shrink=True, polish=True, K=4,
           n_tries=6, n_sets=DEFAULT_SETS, threshold=DEFAULT_THRESHOLD, rng=0, pool=None, certify=True,
           progress=False):
    """Design n measurement configurations for ``problem``.

    Parameters
    ----------
    problem : optcal.Problem
    n_poses : int, optional          design size n (default: size selection)
    o1_min : float, optional         O1ˢ (default: size selection; "proposed" only; 0 = no O1 constraint)
    method : {"proposed", "detmax-o1", "random"}
    shrink, polish : bool            the set-shrinking and IPOPT stages ("proposed" only)
    K : int                          window halvings per angle in set shrinking
    n_tries : int                    initial-set tries (alternating incremental / decreasing)
    n_sets, threshold                size-selection settings (:func:`optcal.doe.select_size`)
    rng : int, Generator or None     seed of every random choice
    pool : Pool, optional            a precomputed pool (default: the problem's grid)
    certify : bool                   compute the certificate
    progress : bool                  a tqdm bar on stderr

    Returns
    -------
    DesignResult

    Raises
    ------
    OptcalError
        Unknown method, bad n, an O1ˢ that no design found meets (the message gives the best O1 reached
        and a certified upper bound on O1 for the pool).
    """
    if method not in METHODS:
        raise OptcalError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if n_poses is not None:
        n_poses = check_size(problem, n_poses)
    if o1_min is not None:
        try:
            o1_min = float(o1_min)
        except (TypeError, ValueError):
            raise OptcalError(f"O1_min must be a number, got {o1_min!r}") from None
        if not math.isfinite(o1_min) or o1_min < 0:
            raise OptcalError(f"O1_min must be a finite number >= 0, got {o1_min}")
    seed = int(rng) if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) else None
    gen = np.random.default_rng(rng)
    timings, stages = {}, {}
    stage_names = ["pool"]
    need_size = n_poses is None or (method == "proposed" and o1_min is None)
    if need_size:
        stage_names.append("size")
    stage_names.append("exchange")
    if method == "proposed":
        stage_names += (["shrink"] if shrink else []) + (["polish"] if polish else [])
    if certify:
        stage_names.append("certificate")
    bar = _Progress(progress, len(stage_names))
    try:
        t = time.perf_counter()
        bar.stage("pool")
        pool = make_pool(problem) if pool is None else pool
        timings["pool"] = time.perf_counter() - t
        bar.step()
        J = pool.J
        size_info = None
        if need_size:
            t = time.perf_counter()
            bar.stage("size selection")
            # Same seed as ``optcal size --seed S``, so both commands select the same n and O1ˢ.
            size_rng = seed if seed is not None else np.random.default_rng(gen.integers(2 ** 63))
            size = select_size(J, n_min=problem.n_min, n_max=problem.n_max, n_sets=n_sets, threshold=threshold,
                               rng=size_rng)
            timings["size"] = time.perf_counter() - t
            bar.step()
            if n_poses is None:
                n_poses = check_size(problem, size.n, pool.size)
            if o1_min is None and method == "proposed":
                o1_min = o1_min_for(size, n_poses)
            size_info = {"n": size.n, "O1_min": o1_min_for(size, n_poses), "rule": size.rule,
                         "plateau": size.plateau}
        n = check_size(problem, n_poses, pool.size)
        if method != "proposed":
            o1_min_used = None
        else:
            o1_min_used = o1_min
        t = time.perf_counter()
        bar.stage("exchange")
        ex_rng = np.random.default_rng(gen.integers(2 ** 63))
        if method == "random":
            ex = random_subset(J, n, rng=ex_rng)
        else:
            crit = "O3" if method == "proposed" else "O1"
            ex = exchange_design(J, n, o1_min_used, crit, n_tries=n_tries, n_start=problem.n_min, rng=ex_rng)
        timings["exchange"] = time.perf_counter() - t
        bar.step()
        stages["exchange"] = {"O1": ex.o1, "O3": ex.o3, "iterations": ex.iterations,
                              "exact_evaluations": ex.evaluated, "tries": ex.tries,
                              "pool_indices": ex.indices.tolist()}
        if method == "proposed" and not ex.feasible:
            ref = exchange_design(J, n, None, "O1", n_tries=n_tries, n_start=problem.n_min,
                                  rng=np.random.default_rng(0))
            bound = o1_upper_bound(J, n, [pool.M(ref.indices), pool.M(ex.indices)])
            certain = " (so no n-point design from the pool can meet it)" if o1_min > bound else ""
            raise OptcalError(f"O1_min = {o1_min:g} cannot be met with n = {n}: the best design found reaches "
                              f"O1 = {ref.o1:.4f}; no design from the pool exceeds O1 = {bound:.4f}{certain}")
        Q = pool.Q[ex.indices]
        lm = ex.lmin
        off_grid = False
        status, success, message = "converged", True, f"exchange converged after {ex.iterations} exchanges"
        if method == "proposed" and shrink:
            t = time.perf_counter()
            bar.stage("set shrinking")
            sh = shrink_design(problem, Q, o1_min_used, K=K)
            timings["shrink"] = time.perf_counter() - t
            bar.step()
            stages["shrink"] = {"O1": sh.o1, "O3": sh.o3, "rounds": sh.rounds, "replacements": sh.replacements}
            if sh.lmin > lm:
                Q, lm, off_grid = sh.Q, sh.lmin, True
        if method == "proposed" and polish:
            t = time.perf_counter()
            bar.stage("IPOPT polish")
            po = polish_design(problem, Q, o1_min_used)
            timings["polish"] = time.perf_counter() - t
            bar.step()
            stages["polish"] = {"O1": po.o1, "O3": po.o3, "improved": po.improved, "ipopt_status": po.status,
                                "ipopt_success": po.success, "iterations": po.iterations, "message": po.message}
            if po.improved:
                Q, lm, off_grid = po.Q, po.lmin, True
            message += "; " + po.message
            if not po.success:
                status = f"polish: IPOPT {po.status} (start kept)" if not po.improved else f"polish: IPOPT {po.status}"
        J_design = problem.model.jacobian_batch(Q)
        idx = observability_indices(J_design)
        cert = None
        if certify:
            t = time.perf_counter()
            bar.stage("certificate")
            # E from the design itself and from a quick unconstrained-O3 grid design (every
            # choice gives a valid bound; the smallest is kept); D from the design and its grid exchange result.
            refs = [pool.M(ex.indices)]
            e_refs = []
            if method != "proposed" or (o1_min_used or 0) > 0:
                quick = exchange_design(J, n, None, "O3", n_tries=1 if pool.size > 50000 else 2,
                                        n_start=problem.n_min, rng=np.random.default_rng(12345))
                e_refs.append(pool.M(quick.indices))
            cert = _certify(J, n, information(J_design), idx["O3"], idx["O1"], M_refs=refs, E_refs=e_refs,
                            pool_label=pool.describe(), off_grid=off_grid)
            timings["certificate"] = time.perf_counter() - t
            bar.step()
    finally:
        bar.close()
    if method == "proposed" and o1_min_used is not None and idx["O1"] < o1_min_used * (1 - 1e-9):
        success, status = False, "O1 constraint violated"
    return DesignResult(problem=problem.name, method=method, seed=seed, n=n, joint_names=problem.joint_names,
                        Q=Q, indices=idx, o1_min=o1_min_used, certificate=cert, success=success, status=status,
                        message=message, stages=stages, timings=timings, size_selection=size_info)
