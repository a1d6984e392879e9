"""``optcal identifiability PROBLEM``: rank, identifiable subset, complete rank and parallel axes."""

from __future__ import annotations

from ._common import SEED, add_json_argument, add_problem_argument, emit, problem_from_args


def register(sub):
    p = sub.add_parser("identifiability", help="find redundant kinematic parameters")
    add_problem_argument(p)
    p.add_argument("--measurement", choices=["pose", "position"],
                   help="measurement model: loads the problem's variant for it, with its declared set (default: "
                        "the problem's own)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the random configurations (default 0)")
    add_json_argument(p)
    p.set_defaults(func=run)


def report_text(r):
    """The human-readable form of :func:`optcal.identifiability_report`'s dict."""
    d, f, c, pa = r["declared"], r["full"], r["complete"], r["parallel_axes"]
    if c["applies"]:
        complete = (f"complete rank {c['formula']} = {c['rank']} (R = {c['revolute']}, P = {c['prismatic']}): "
                    f"{'reached' if c['reached'] else 'NOT reached'}")
    else:
        complete = f"complete rank {c['formula']} = {c['rank']}: does not apply"
    lines = [f"problem {r['problem']}, {r['measurement']} measurement",
             f"declared: {d['count']} parameters, rank {d['rank']} -> "
             f"{'full rank' if d['full_rank'] else 'RANK DEFICIENT, redundant: ' + ', '.join(d['redundant'])}",
             f"full model: {f['count']} parameters, rank {f['rank']}",
             f"  identifiable: {', '.join(f['identifiable'])}",
             f"  redundant:    {', '.join(f['redundant']) or 'none'}",
             complete]
    if c.get("note"):
        lines.append(f"  ({c['note']})")
    lines.append(pa["message"])
    return "\n".join(lines)


def run(args):
    from ..identifiability import identifiability_report

    problem = problem_from_args(args, **({"measurement": args.measurement} if args.measurement else {}))
    r = identifiability_report(problem, rng=args.seed)
    emit(args, r, report_text(r))
    return 0
