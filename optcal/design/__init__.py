"""Measurement-configuration design (paper Sections 3–4, and beyond).

    import optcal as oc
    problem = oc.load_problem("paper_4dof")
    size = oc.select_size(problem)                  # n and O1ˢ from random-set O1 curves
    result = oc.design(problem, n_poses=10, o1_min=0.934, rng=0)
    result.Q, result.indices["O3"], result.certificate["O3_gap_percent"]

Stages: :mod:`.size` (size selection, V_P), :mod:`.exchange` (initial sets, modified DETMAX with fast
scoring), :mod:`.shrink` (set shrinking, eq. 30), :mod:`.polish` (IPOPT), :mod:`.certificate` (upper
bounds), :mod:`.pareto` (O1–O3 trade-off), :mod:`.pipeline` (all of it).
"""

from __future__ import annotations

from ._pool import Pool
from .certificate import certificate, o1_upper_bound, o3_upper_bound
from .exchange import ExchangeResult, detmax, exchange_design, random_design
from .pareto import max_o1_at_best_o3, pareto_front
from .pipeline import METHODS, DesignResult, check_size, design
from .polish import PolishResult, polish
from .shrink import ShrinkResult, shrink
from .size import SizeResult, spread
from .size import select_size as _select_size_J

__all__ = ["Pool", "certificate", "o1_upper_bound", "o3_upper_bound", "ExchangeResult", "detmax",
           "exchange_design", "random_design", "max_o1_at_best_o3", "pareto_front", "METHODS", "DesignResult",
           "check_size", "design", "PolishResult", "polish", "ShrinkResult", "shrink", "SizeResult", "spread",
           "select_size", "size_spread"]


def _jacobians(problem_or_pool):
    if isinstance(problem_or_pool, Pool):
        return problem_or_pool.problem, problem_or_pool.J
    return problem_or_pool, Pool(problem_or_pool).J


def select_size(problem, *, n_sets=None, threshold=None, n_min=None, n_max=None, rng=0):
    """Size selection for a problem (or a :class:`Pool`): see :func:`optcal.design.size.select_size`."""
    from .size import DEFAULT_SETS, DEFAULT_THRESHOLD

    problem, J = _jacobians(problem)
    return _select_size_J(J, problem.n_min if n_min is None else n_min, problem.n_max if n_max is None else n_max,
                          n_sets=DEFAULT_SETS if n_sets is None else n_sets,
                          threshold=DEFAULT_THRESHOLD if threshold is None else threshold, rng=rng)


def size_spread(problem, sizes=(5, 10, 20), *, n_sets=50, rng=0):
    """The paper's V_P (eq. 33) of random sets of fixed sizes: see :func:`optcal.design.size.spread`."""
    _, J = _jacobians(problem)
    return spread(J, sizes, n_sets=n_sets, rng=rng)
