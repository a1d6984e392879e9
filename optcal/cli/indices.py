"""``optcal indices PROBLEM --configs FILE``: observability indices O1–O5 of a configuration set."""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import OptcalError
from ..io import read_configurations
from ._common import add_json_argument, add_measurement_argument, add_problem_argument, emit, problem_from_args


def register(sub):
    p = sub.add_parser("indices", help="observability indices O1-O5 of a configuration set")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--configs", required=True, metavar="FILE",
                   help="CSV of joint angles in degrees (one configuration per row) or a design JSON")
    add_json_argument(p)
    p.set_defaults(func=run)


def run(args):
    from ..doe.pipeline import distinct_count
    from ..indices import format_direction, indices_from_singular_values, singular_values, weakest_direction

    problem = problem_from_args(args)
    q = read_configurations(args.configs, problem)
    J = problem.model.jacobian_batch(q)
    if J.shape[0] * J.shape[1] < J.shape[2]:
        raise OptcalError(f"{args.configs}: {J.shape[0]} configurations give {J.shape[0] * J.shape[1]} rows, "
                          f"fewer than the {J.shape[2]} parameters (at least {problem.n_min} configurations)")
    sigma = singular_values(J)
    rank = int(np.sum(sigma > sigma[0] * max(J.shape[0] * J.shape[1], J.shape[2]) * np.finfo(float).eps)) \
        if sigma[0] > 0 else 0
    if rank < J.shape[2]:
        k = distinct_count(q, revolute=problem.robot.revolute)
        warnings.warn(f"the identification matrix has rank {rank} of {J.shape[2]} ({k} distinct configuration"
                      f"{'s' if k != 1 else ''} of {q.shape[0]}): the indices describe a singular matrix; these "
                      "configurations cannot identify all the parameters", RuntimeWarning)
    idx = indices_from_singular_values(sigma, J.shape[0])
    weak = weakest_direction(J, problem.parameters)
    text = "\n".join([f"n = {idx['n']} configurations, m = {idx['m']} parameters"] +
                     [f"{k} = {idx[k]:.6g}" for k in ("O1", "O2", "O3", "O4", "O5")] +
                     [f"weakest direction (column-scaled): {format_direction(weak)}"])
    emit(args, {**idx, "weakest_direction": weak}, text)
    return 0
