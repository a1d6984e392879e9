"""``optcal identifiability PROBLEM``: rank, identifiable subset and redundant parameters."""

from __future__ import annotations

from ._common import add_json_argument, add_problem_argument, emit, problem_from_args


def register(sub):
    p = sub.add_parser("identifiability", help="find redundant kinematic parameters")
    add_problem_argument(p)
    p.add_argument("--measurement", choices=["pose", "position"],
                   help="measurement model (default: the problem's)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random configurations (default 0)")
    add_json_argument(p)
    p.set_defaults(func=run)


def run(args):
    from ..identifiability import identifiability_report

    problem = problem_from_args(args)
    r = identifiability_report(problem, args.measurement, rng=args.seed)
    d, f = r["declared"], r["full"]
    text = (f"problem {r['problem']}, {r['measurement']} measurement\n"
            f"declared: {d['count']} parameters, rank {d['rank']} -> "
            f"{'full rank' if d['full_rank'] else 'RANK DEFICIENT, redundant: ' + ', '.join(d['redundant'])}\n"
            f"full model: {f['count']} parameters, rank {f['rank']}\n"
            f"  identifiable: {', '.join(f['identifiable'])}\n"
            f"  redundant:    {', '.join(f['redundant']) or 'none'}")
    emit(args, r, text)
    return 0
