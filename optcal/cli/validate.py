"""``optcal validate PROBLEM --params params.json (--measurements val.csv | --truth truth.json)``: the position
error before and after calibration on validation configurations."""

from __future__ import annotations

import warnings

from ..errors import OptcalError
from . import _say
from ._common import (SEED, add_json_argument, add_measurement_argument, add_problem_argument, emit, integer,
                      plot_output, problem_from_args)


def register(sub):
    from ..validation import MAX_VALIDATION

    p = sub.add_parser("validate", help="position error before and after calibration on validation configurations "
                                        "(measured, or against a known truth in simulation)")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--params", required=True, metavar="params.json",
                   help="the calibrated parameters (optcal identify --out; 'parameters' {name: value SI})")
    data = p.add_mutually_exclusive_group(required=True)
    data.add_argument("--measurements", metavar="FILE.csv",
                      help="measured validation configurations (the measurement CSV of optcal identify), not used "
                           "to identify --params: errors are measured against predicted positions")
    data.add_argument("--truth", metavar="truth.json",
                      help="in simulation: the true parameters (optcal measure --truth-out): errors are true against "
                           "predicted positions, at --n drawn configurations or at --configs")
    p.add_argument("--n", type=integer(minimum=1, maximum=MAX_VALIDATION), default=None, metavar="N",
                   help="with --truth: draw N configurations uniformly within the joint limits, admissible in the "
                        "cell and free of self-collision (default 1000)")
    p.add_argument("--configs", metavar="FILE",
                   help="with --truth: the validation configurations (a configuration CSV in degrees or a design JSON) "
                        "instead of drawn ones")
    p.add_argument("--allow-outside-limits", action="store_true",
                   help="with --measurements: warn about joint angles outside the limits instead of refusing them")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the drawn configurations (default 0)")
    p.add_argument("--plot", metavar="FILE.png",
                   help="figure: the errors before and after (histograms and sorted), mean and max marked")
    add_json_argument(p)
    p.set_defaults(func=run)


def run(args):
    from ..io import read_configurations, read_parameter_file, write_outputs
    from ..measurements import read_measurements, read_truth
    from ..validation import validate

    if args.measurements and (args.n is not None or args.configs):
        raise OptcalError(f"{'--n' if args.n is not None else '--configs'} goes with --truth: measured validation "
                          "data bring their own configurations")
    if args.n is not None and args.configs:
        raise OptcalError("give --n (drawn configurations) or --configs (a file of them), not both")
    if args.allow_outside_limits and not args.measurements:
        raise OptcalError("--allow-outside-limits goes with --measurements")
    plot = plot_output(args.plot)  # before any work: a bad target fails now
    problem = problem_from_args(args)
    p_cal = read_parameter_file(args.params, problem, what="params")
    if args.measurements:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            meas = read_measurements(args.measurements, problem, allow_outside_limits=args.allow_outside_limits)
        for w in caught:
            _say(f"optcal validate: warning: {w.message}")
        result = validate(problem, p_cal, measurements=meas, check_limits=not args.allow_outside_limits)
    else:
        p_true = read_truth(args.truth, problem)
        q = read_configurations(args.configs, problem) if args.configs else None
        result = validate(problem, p_cal, truth=p_true, q=q, n=1000 if args.n is None else args.n, rng=args.seed)
    if plot is not None:
        from ..plots import figure_bytes, image_format, plot_validation

        write_outputs({plot: figure_bytes(plot_validation(result), image_format(plot), dpi=110)})
    lines = [result.describe(), f"parameters: {args.params}"
             + (f"; truth: {args.truth}" if args.truth else f"; measurements: {args.measurements}"), "",
             result.table()]
    if args.plot:
        lines.append(f"wrote {args.plot}")
    emit(args, result.to_dict(), "\n".join(lines))
    return 0

