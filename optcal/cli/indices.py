"""``optcal indices PROBLEM --configs FILE``: observability indices O1–O5 of a configuration set."""

from __future__ import annotations

from ..io import read_configurations
from ._common import add_json_argument, add_problem_argument, emit, problem_from_args


def register(sub):
    p = sub.add_parser("indices", help="observability indices O1-O5 of a configuration set")
    add_problem_argument(p)
    p.add_argument("--configs", required=True, metavar="FILE",
                   help="CSV of joint angles in degrees (one configuration per row) or a design JSON")
    add_json_argument(p)
    p.set_defaults(func=run)


def run(args):
    from ..indices import format_direction, observability_indices, weakest_direction

    problem = problem_from_args(args)
    q = read_configurations(args.configs, problem)
    J = problem.model.jacobian_batch(q)
    idx = observability_indices(J)
    weak = weakest_direction(J, problem.parameters)
    text = "\n".join([f"n = {idx['n']} configurations, m = {idx['m']} parameters"] +
                     [f"{k} = {idx[k]:.6g}" for k in ("O1", "O2", "O3", "O4", "O5")] +
                     [f"weakest direction (column-scaled): {format_direction(weak)}"])
    emit(args, {**idx, "weakest_direction": weak}, text)
    return 0
