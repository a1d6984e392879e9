"""Measurement-configuration design (paper Sections 3–4, and beyond).

    import optcal as oc
    problem = oc.load_problem("paper_4dof")
    size = oc.select_size(problem)                  # n and O1ˢ from random-set O1 curves
    result = oc.design(problem, n_poses=10, o1_min=0.934, rng=0)
    result.Q, result.indices["O3"], result.certificate.O3_gap_percent

Stages, one module each: :mod:`.size` (size selection, V_P), :mod:`.exchange` (initial sets, modified
DETMAX with fast scoring), :mod:`.shrink` (set shrinking, eq. 30), :mod:`.polish` (IPOPT),
:mod:`.criteria` (O3, D, A, V scores with rank-q updates), :mod:`.certificate` (bounds, relaxed designs),
:mod:`.pareto` (O1–O3 trade-off), :mod:`.candidates` (grid, sampled and user pools),
:mod:`.pipeline` (all of it).
"""

from __future__ import annotations

from ._pool import Pool
from .candidates import POOL_SPECS, candidate_pool, parse_pool_spec, sample_configurations
from .certificate import (CERTIFICATE_MODES, Certificate, RelaxedDesign, certify, o1_upper_bound, o3_upper_bound,
                          relaxed_design)
from .criteria import (CRITERIA, Criterion, RowWeights, criterion_name, make_criterion, validation_weight,
                       weight_rows)
from .exchange import ExchangeResult, detmax, exchange_design, random_subset
from .pareto import max_o1_at_best_o3, pareto_front
from .pipeline import check_size, design, validation_configurations
from .polish import PolishResult, polish_design
from .result import DesignResult, read_design
from .settings import DesignSettings, METHODS, WEIGHTINGS
from .shrink import ShrinkResult, shrink_design
from .size import SizeResult, select_size, size_spread

__all__ = ["Pool", "candidate_pool", "parse_pool_spec", "sample_configurations", "POOL_SPECS", "certify", "Certificate", "o1_upper_bound", "o3_upper_bound", "relaxed_design", "RelaxedDesign",
           "CERTIFICATE_MODES", "CRITERIA", "Criterion", "RowWeights", "criterion_name", "make_criterion", "validation_weight",
           "weight_rows", "ExchangeResult", "detmax", "exchange_design", "random_subset", "max_o1_at_best_o3",
           "pareto_front", "METHODS", "WEIGHTINGS", "validation_configurations", "DesignResult", "DesignSettings", "check_size", "design", "read_design",
           "PolishResult", "polish_design", "ShrinkResult", "shrink_design", "SizeResult", "select_size",
           "size_spread"]
