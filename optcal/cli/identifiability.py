"""``optcal identifiability PROBLEM``: rank, identifiable subset, complete rank and parallel axes."""

from __future__ import annotations

from ._common import SEED, add_json_argument, add_problem_argument, emit, problem_from_args


def register(sub):
    p = sub.add_parser("identifiability", help="find redundant kinematic parameters")
    add_problem_argument(p)
    p.add_argument("--measurement", type=str.lower, choices=["pose", "position"],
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
    near = d.get("near_redundant") or []
    if not d["full_rank"]:
        verdict = "RANK DEFICIENT, redundant: " + ", ".join(d["redundant"])
    elif near:
        verdict = (f"full rank only below the subset tolerance {d.get('subset_rtol', 1e-3):g}, near-redundant: "
                   + ", ".join(near))
    else:
        verdict = "full rank"
    lines = [f"problem {r['problem']}, {r['measurement']} measurement",
             f"declared: {d['count']} parameters, rank {d['rank']} -> {verdict}" + _condition(d)]
    lines += _directions(d)
    lines += [f"full model: {f['count']} parameters, rank {f['rank']}" + _condition(f),
              f"  identifiable: {', '.join(f['identifiable'])}",
              f"  redundant:    {', '.join(f['redundant']) or 'none'}"]
    if f.get("near_redundant"):
        lines.append(f"  near-redundant (below the subset tolerance): {', '.join(f['near_redundant'])}")
    lines += _directions(f)
    lines.append(complete)
    if c.get("note"):
        lines.append(f"  ({c['note']})")
    lines.append(pa["message"])
    lines += [f"warning: {w}" for w in d.get("warnings", []) + f.get("warnings", [])]
    return "\n".join(lines)


def _condition(part):
    if "singular_values" not in part:
        return ""
    s = part["singular_values"]
    cond = part["condition_number"]
    return (f"; column-scaled singular values {s[0]:.3g} ... {s[-1]:.3g}, condition number "
            + (f"{cond:.3g}" if cond is not None else "inf"))


def _directions(part):
    """Lines for the weak directions and the redundant groups of one analysis."""
    from ..indices import format_direction

    out = []
    for w in part.get("weak_directions", []):
        if w.get("redundant"):
            out.append(f"  redundant {w['parameter']}: " + format_direction(w).split(" (")[0])
        elif w["below_threshold"]:
            out.append(f"  near-redundant (below {part['threshold']:g}): {format_direction(w)}")
        else:
            out.append(f"  weakest direction: {format_direction(w)}")
    return out


def run(args):
    from ..identifiability import identifiability_report

    problem = problem_from_args(args, **({"measurement": args.measurement} if args.measurement else {}))
    r = identifiability_report(problem, rng=args.seed)
    emit(args, r, report_text(r))
    return 0
