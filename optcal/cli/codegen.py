"""``optcal codegen PROBLEM --out DIR``: a self-contained C99 package of the kinematic model."""

from __future__ import annotations

from ._common import add_json_argument, add_problem_argument, emit, problem_from_args


def register(sub):
    p = sub.add_parser("codegen", help="generate C code of the model (pose, Jacobian, Gauss-Newton step)")
    add_problem_argument(p)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output directory (must not exist or be empty, unless --force; its parent must exist)")
    p.add_argument("--prefix", default="optcal", metavar="NAME",
                   help="C symbol prefix, a C identifier: functions are NAME_fk, NAME_jacobian, ... (default optcal)")
    p.add_argument("--params", metavar="FILE",
                   help='identification result JSON {"parameters": {name: value}} (SI, all or some '
                        "parameters): its vector goes into parameters.h and is what the demo uses")
    p.add_argument("--measurement", type=str.lower, choices=["pose", "position"],
                   help="measurement model (default: the problem's)")
    p.add_argument("--force", action="store_true",
                   help="write into an existing non-empty directory, replacing files of the same names")
    add_json_argument(p)
    p.set_defaults(func=run)


def run(args):
    from ..codegen import generate_c

    overrides = {"measurement": args.measurement} if args.measurement else {}
    problem = problem_from_args(args, **overrides)
    r = generate_c(problem, args.out, prefix=args.prefix, params=args.params, force=args.force)
    text = (f"wrote {r['directory']}: {', '.join(r['files'])}\n"
            f"functions: {', '.join(r['functions'])}\n"
            f"d = {r['d']} joints, {r['n_all']} parameters ({r['m']} identified), {r['n_rows']} rows per measurement\n"
            f"build: make -C {r['directory']}   (then {r['directory']}/demo --jacobian q1_deg ... q{r['d']}_deg)")
    emit(args, r, text)
    return 0
