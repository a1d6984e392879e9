"""``optcal design PROBLEM``: choose the configurations to measure (modified DETMAX and baselines)."""

from __future__ import annotations

import sys

import numpy as np

from .. import _checks
from ..errors import OptcalError
from ..io import configurations_csv, to_json, write_outputs
from ..measurements import MAX_PPM, NOISE_PRESETS
from ._common import (SEED, add_json_argument, add_measurement_argument, add_pool_argument, add_problem_argument,
                      integer, number, outputs, pool_from_args, problem_from_args, table)


def _count(text):
    try:
        value = int(text)
    except ValueError:
        raise OptcalError(f"--n-poses must be a whole number of configurations, got {text!r}") from None
    if value < 1:
        raise OptcalError(f"--n-poses must be a positive number of configurations, got {value}")
    return value


def _number(text):
    try:
        value = float(text)
    except ValueError:
        raise OptcalError(f"--o1-min must be a number, got {text!r}") from None
    return _checks.non_negative(value, "--o1-min")


def _degrees(text):
    try:
        value = float(text)
    except ValueError:
        raise OptcalError(f"--min-separation must be a number of degrees, got {text!r}") from None
    if not np.isfinite(value) or value < 0:
        raise OptcalError(f"--min-separation must be a non-negative number of degrees, got {text}")
    return value


# the fixed values of the options (optcal.doe's METHODS, CRITERIA, WEIGHTINGS, CERTIFICATE_MODES, spelled out so that
# building the parser loads no numerics library; tests/test_design_cli.py checks they match)
METHODS = ("proposed", "detmax-o1", "random")
CRITERIA = ("O3", "D", "A", "V")
WEIGHTINGS = ("sigma", "unweighted")
CERTIFICATE_MODES = ("full", "quick", "none")

DESCRIPTION = (
    "Choose the configurations to measure. Default criterion (method proposed): V, the mean predicted "
    "position variance, sigma-weighted with the problem's noise preset (a tracker cell's 20 um + 5 ppm), for "
    "every problem whose file does not ask for the paper's method; the paper's problems (paper_3dof, "
    "paper_4dof, paper_5dof) keep the paper's max-O3 so that its study stays reproducible. Why: on a UR5 "
    "in a tracker cell (one pool, 100 simulated robots, 1 000 held-out configurations) V gave the most "
    "accurate calibrated robot and the max-O3 design's position error was 1.10-1.20x V's. --criterion "
    "overrides the default.")


def register(sub):
    p = sub.add_parser("design", help="design the measurement configurations (modified DETMAX)",
                       description=DESCRIPTION)
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--n-poses", metavar="N", help="number of configurations (default: size selection)")
    p.add_argument("--o1-min", metavar="X", help="O1 lower limit O1s (default: size selection)")
    p.add_argument("--method", default="proposed", type=str.lower, choices=METHODS,
                   help="proposed (max the criterion s.t. O1 >= O1s, shrinking, IPOPT polish) | detmax-o1 | random")
    p.add_argument("--criterion", type=str.upper, choices=CRITERIA + ("O1",),
                   help="what the design maximises: V (-mean predicted end-effector position variance over "
                        "validation configurations; the default for proposed unless the problem asks for the "
                        "paper's method), O3 (the smallest singular value; the paper's problems' default), D "
                        "(log det; O1 is an alias; detmax-o1's), A (-trace of M^-1); any case")
    p.add_argument("--weighting", type=str.lower, choices=WEIGHTINGS,
                   help="sigma | unweighted: divide the criterion's rows by the measurement sigma (default: "
                        "unweighted for O3 and D, sigma for A and V); O1 and its constraint stay unweighted")
    p.add_argument("--noise", default=None, type=str.lower, choices=tuple(NOISE_PRESETS),
                   help="noise preset giving the sigma of --weighting sigma (default: the problem's: tracker for "
                        "the shipped tracker-cell problems, else paper): paper (1e-6 m, 1e-3 rad) | "
                        "paper-variance | tracker (20 um + 5 ppm of each configuration's distance from the "
                        "tracker frame's origin, 0.01 deg)")
    p.add_argument("--sigma-pos", type=number(positive=True), metavar="M",
                   help="sigma of a position coordinate [m] for --weighting sigma")
    p.add_argument("--sigma-rot", type=number(positive=True), metavar="RAD",
                   help="sigma of a rotation component [rad] for --weighting sigma")
    p.add_argument("--sigma-ppm", type=number(minimum=0, maximum=MAX_PPM[0], why=MAX_PPM[1]), metavar="PPM",
                   help="distance-dependent part of the position sigma for --weighting sigma [ppm of the "
                        "measured point's distance from the tracker frame's origin], as in 'optcal identify' "
                        "(default: the --noise preset's, 0 except 'tracker': 5)")
    p.add_argument("--validation", metavar="FILE.csv",
                   help="criterion V: the validation configurations (CSV in degrees, as --configs); default: a "
                        "seeded sample inside the joint limits")
    p.add_argument("--n-validation", type=integer(minimum=1), metavar="N",
                   help="criterion V: size of the default sample (default 200)")
    p.add_argument("--certificate", default=None, type=str.lower, choices=CERTIFICATE_MODES,
                   help="optimality certificate: quick (default) | full (long relaxed-design runs) | none")
    p.add_argument("--no-polish", action="store_true", help="skip the IPOPT polish")
    p.add_argument("--no-shrink", action="store_true", help="skip set shrinking")
    p.add_argument("--tries", type=integer(minimum=1), default=6, metavar="T", help="initial-set tries (default 6)")
    p.add_argument("--screen-above", type=integer(minimum=1), metavar="N",
                   help="screen pools of more than N candidates: the tries run on a sub-sample, then one exchange "
                        "over the whole pool (default 300000)")
    p.add_argument("--screen-size", type=integer(minimum=100), metavar="N",
                   help="the screening sub-sample size (default 100000)")
    p.add_argument("--min-separation", metavar="DEG",
                   help="smallest joint-space distance between two configurations, degrees (default: the cell's, "
                        "else 5; 0 allows repeated configurations)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of every random choice (default 0)")
    p.add_argument("--out", metavar="FILE.json", help="write the design JSON here")
    p.add_argument("--csv", metavar="FILE.csv", help="write the configurations (degrees, with header) here")
    p.add_argument("--pareto", type=integer(minimum=1), nargs="?", const=6, default=None, metavar="K",
                   help="instead of one design: the (O1, O3) Pareto front of grid designs, sweeping O1s over "
                        "K values (default 6), and the max-O1 design among the best-O3 ones")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_pool_argument(p, "the candidate pool designs are chosen from")
    add_json_argument(p)
    p.set_defaults(func=run)


def summary(result):
    from ..indices import format_direction

    d = result.to_dict()
    c = result.certificate
    crit = d.get("criterion")
    rows = [[str(i + 1)] + [f"{v:.2f}" for v in row] for i, row in enumerate(d["configurations_deg"])]
    lines = [f"problem {d['problem']}, method {d['method']}, n = {d['n']}, seed {d['seed']}"
             + (f", O1_min = {d['O1_min']:.4f}" if d["O1_min"] is not None else ""),
             table(rows, ["#"] + [f"{n}_deg" for n in d["joint_names"]]), "",
             "  ".join(f"{k} = {v:.6g}" for k, v in d["indices"].items())]
    if crit:
        line = f"criterion {crit['name']} ({crit['weighting']}"
        if "sigma_pos" in crit:
            line += f", sigma_pos {crit['sigma_pos']:g} m"
            if crit.get("sigma_pos_ppm"):
                lo, hi = crit["sigma_position_mm"]
                line += f" + {crit['sigma_pos_ppm']:g} ppm ({lo:.4g}-{hi:.4g} mm)"
            line += f", sigma_rot {crit['sigma_rot']:g} rad"
        line += f"): value {crit['value']:.6g} {crit['units']}"
        if crit.get("validation"):
            line += f"; {crit['validation']['configurations']} validation configurations ({crit['validation']['source']})"
        if "predicted_rms_position_mm" in crit:
            line += f"; predicted RMS position error {crit['predicted_rms_position_mm']:.3g} mm"
        lines.append(line)
    if d.get("weakest_direction"):
        lines.append(f"weakest direction (column-scaled): {format_direction(d['weakest_direction'])}")
    pool = d["stages"].get("pool") or {}
    if pool:
        removed = pool.get("removed") or {}
        lines.append(f"pool: {pool['description']}"
                     + ("; removed: " + ", ".join(f"{k} {v}" for k, v in removed.items()) if removed else ""))
    screening = d["stages"].get("exchange", {}).get("screening")
    if screening:
        lines.append(f"screening: {screening['rule']} ({screening['full_pool_exchanges']} exchanges over the whole "
                     "pool)")
    if c is not None:
        lines.append(f"certificate ({c.mode}, {c.pool}):")
        lines += ["  " + ln for ln in certificate_lines(c)]
        lines.append(f"  {c.note}")
    sep = d.get("min_separation")
    lines.append(f"distinct configurations: {d['n_distinct']} of {d['n']}"
                 + (f" (kept >= {np.degrees(sep):.3g}° apart)" if sep else " (replicates allowed)"))
    if d.get("self_collision") is not None:
        from ..collision import status_line

        lines.append(status_line(d["self_collision"]))
    lines.append(f"status: {d['status']}; {d['message']}")
    lines.append("timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in d["timings"].items()))
    return "\n".join(lines)


def certificate_lines(c):
    """One line per bound of a :class:`~optcal.doe.certificate.Certificate`: the bound, the design's gap, and
    what it covers."""
    covers = c.covers
    out = [f"O3 <= {c.O3_upper:.6g}" + (f" (gap {c.O3_gap_percent:.2f} %)" if c.O3_gap_percent is not None else "")]
    if c.O3_upper_constrained is not None and "O3_upper_constrained" in covers:
        gap = c.O3_constrained_gap_percent
        out.append(f"O3 <= {c.O3_upper_constrained:.6g} with the O1 constraint"
                   + (f" (gap {gap:.2f} %)" if gap is not None else " (no design meets O1_min)"))
    if c.O1_upper is not None:
        out.append(f"O1 <= {c.O1_upper:.6g}" + (f" (gap {c.O1_gap_percent:.2f} %)" if c.O1_gap_percent is not None
                                                else ""))
    for key, e in (("A", c.A), ("V", c.V)):
        if isinstance(e, dict):
            line = f"{'tr(M^-1)' if key == 'A' else 'tr(W M^-1)'} >= {e['trace_lower']:.6g}"
            if "design_gap_percent" in e:
                line += f" (design {e['design_trace']:.6g}, gap {e['design_gap_percent']:.2f} %)"
            out.append(line + (f" [{e['weighting']}]" if "weighting" in e else ""))
    for key, e in (("O3_weighted", c.O3_weighted), ("D_weighted", c.D_weighted)):
        if isinstance(e, dict):
            what = "lambda_min(M)" if key.startswith("O3") else "log det M"
            out.append(f"{what} <= {e['upper']:.6g}"
                       + (f" (design {e['design_value']:.6g})" if "design_value" in e else "") + f" [{e['weighting']}]")
    return out


def run(args):
    from ..doe import METHODS, Pool, check_size, design, max_o1_at_best_o3, pareto_front, select_size

    method = args.method
    if method not in METHODS:
        raise OptcalError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    n = _count(args.n_poses) if args.n_poses is not None else None
    o1_min = _number(args.o1_min) if args.o1_min is not None else None
    if args.pareto is not None and args.csv:
        raise OptcalError("--csv goes with a single design, not --pareto (use --out for the front)")
    outputs(**{"--out": args.out, "--csv": args.csv})  # before any work: a bad target fails now
    problem = problem_from_args(args)
    if args.pareto is not None:
        return run_pareto(args, problem, n)
    progress = not args.quiet and sys.stderr.isatty()
    extra = {k: getattr(args, k) for k in ("sigma_pos", "sigma_rot", "n_validation", "screen_above", "screen_size")
             if getattr(args, k) is not None}
    if args.sigma_ppm is not None:
        extra["sigma_pos_ppm"] = args.sigma_ppm
    if args.certificate is not None:
        extra["certificate"] = args.certificate
    if args.min_separation is not None:
        extra["min_separation"] = np.radians(_degrees(args.min_separation))
    pool = pool_from_args(args, problem)
    result = design(problem, n, o1_min, method, shrink=not args.no_shrink, polish=not args.no_polish,
                    n_tries=args.tries, rng=args.seed, progress=progress, pool=pool, criterion=args.criterion,
                    weighting=args.weighting, noise=args.noise, validation=args.validation, **extra)
    data = result.to_dict()
    text = to_json(data)  # validated (serialisable) before anything is written
    files = {args.out: text} if args.out else {}
    if args.csv:
        files[args.csv] = configurations_csv(problem, result.Q)
    write_outputs(files)  # all or nothing
    sys.stdout.write(text if args.json else summary(result) + "\n")
    return 0 if result.success else 1


def run_pareto(args, problem, n):
    from ..doe import METHODS, Pool, check_size, design, max_o1_at_best_o3, pareto_front, select_size

    if args.pareto < 1:
        raise OptcalError(f"--pareto needs a positive number of O1s values, got {args.pareto}")
    pool = pool_from_args(args, problem)
    n = select_size(pool, rng=args.seed).n if n is None else check_size(problem, n, pool.size)
    front = pareto_front(pool, n, n_points=args.pareto, rng=args.seed, n_tries=args.tries)
    best, _ = max_o1_at_best_o3(pool, n, rng=args.seed, n_tries=args.tries)
    for pt in front:
        pt["configurations_deg"] = [[float(v) for v in row] for row in
                                    np.degrees(pool.Q[pt.pop("indices")])]
    data = {"problem": problem.name, "n": n, "seed": args.seed, "pool": pool.describe(),
            "front": front, "max_O1_at_best_O3": {"O1": best.o1, "O3": best.o3, "configurations_deg":
                                                  [[float(v) for v in row] for row in np.degrees(pool.Q[best.indices])]}}
    text = to_json(data)
    write_outputs({args.out: text} if args.out else {})
    rows = [[f"{pt['O1_min']:.4f}" if pt["O1_min"] is not None else "-", f"{pt['O1']:.4f}", f"{pt['O3']:.5f}"]
            for pt in front]
    summary_text = (f"problem {_checks.printable(problem.name)}, n = {n}: (O1, O3) Pareto front of designs from the pool ({pool.describe()})\n"
                    + table(rows, ["O1_min", "O1", "O3"])
                    + f"\nmax O1 among designs with the best O3 found: O1 = {best.o1:.4f}, O3 = {best.o3:.5f}")
    sys.stdout.write(text if args.json else summary_text + "\n")
    return 0
