"""``optcal indices PROBLEM --configs FILE``: observability indices O1–O5 of a configuration set."""

from __future__ import annotations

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
    from ..indices import observability_indices

    problem = problem_from_args(args)
    q = read_configurations(args.configs, problem)
    idx = observability_indices(problem.model.jacobian_batch(q))
    text = "\n".join([f"n = {idx['n']} configurations, m = {idx['m']} parameters"] +
                     [f"{k} = {idx[k]:.6g}" for k in ("O1", "O2", "O3", "O4", "O5")])
    emit(args, idx, text)
    return 0
