"""``optcal plan PROBLEM --design FILE --out FILE``: the measuring order of a design, exported for a technician."""

from __future__ import annotations

import math
import sys

import numpy as np

from .. import _checks
from ..errors import OptcalError
from ..io import joint_columns, read_configurations, to_json, write_outputs
from ._common import (SEED, add_json_argument, add_measurement_argument, add_problem_argument, number, output_format,
                      outputs, plot_output, problem_from_args, table)

_DEFAULT_SPEED_DEG = 30.0


def register(sub):
    p = sub.add_parser("plan", help="order a design's configurations for short joint travel and export the plan "
                                    "(CSV, JSON, URScript)")
    add_problem_argument(p)
    add_measurement_argument(p)  # as every command that takes PROBLEM: a design is read with its own model
    p.add_argument("--design", required=True, metavar="FILE",
                   help="a design JSON (optcal design --out) or a CSV of configurations in degrees")
    p.add_argument("--out", required=True, metavar="FILE", help="write the ordered plan here (atomically)")
    p.add_argument("--format", metavar="csv|json|urscript",
                   help="export format (default from the --out suffix: .csv, .json, .script)")
    p.add_argument("--start", metavar="q1_deg,...|home",
                   help="where the robot stands before the first measurement: joint values, comma separated, in "
                        "the units of the configuration CSV columns (degrees; metres for a prismatic joint; "
                        "--start=-10,-90,... when the first is negative), or 'home' (the middle of every "
                        "joint range); default: anywhere")
    p.add_argument("--return", dest="return_to_start", action="store_true",
                   help="end the plan back at --start")
    p.add_argument("--metric", default="time", type=str.lower, choices=("time", "distance"),
                   help="what the order keeps short: synchronous move time, max_j |dq_j| / v (default), or "
                        "the summed joint motion")
    p.add_argument("--speed", type=number(positive=True), default=None, metavar="DEG_S",
                   help=f"joint speed [deg/s] for the move times and URScript's movej v (default "
                        f"{_DEFAULT_SPEED_DEG:g})")
    p.add_argument("--acceleration", type=number(positive=True), default=None, metavar="DEG_S2",
                   help="URScript movej joint acceleration a [deg/s^2] (default 60)")
    p.add_argument("--dwell", type=number(minimum=0), default=None, metavar="S",
                   help="URScript: seconds to stand still at each configuration for the reading (default 2)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the random restarts (default 0)")
    p.add_argument("--plot", metavar="FILE.png", help="figure: joint angles along the sequence before and after "
                                                      "ordering, and the cumulative travel")
    add_json_argument(p)
    p.set_defaults(func=run)


def _start(text, problem):
    """The --start configuration in SI, or "home", or None."""
    if text is None:
        return None
    if text.strip().lower() == "home":
        return "home"
    units = ", ".join(joint_columns(problem))
    try:
        values = [float(c.strip()) for c in text.split(",")]
    except ValueError:
        raise OptcalError(f"--start must be 'home' or {problem.n_joints} comma-separated joint values ({units}), "
                          f"got {text!r}") from None
    if len(values) != problem.n_joints or not all(math.isfinite(v) for v in values):
        raise OptcalError(f"--start must be 'home' or {problem.n_joints} comma-separated finite joint values "
                          f"({units}), got {len(values)} value(s): {text!r}")
    prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
    return np.where(prismatic, values, np.radians(values))


def _format(args):
    from ..export import EXPORTERS, SUFFIXES

    return output_format(args.format, args.out, EXPORTERS, SUFFIXES)


def _figure(plan, path):
    from ..plots import figure_bytes, image_format, plot_plan

    return figure_bytes(plot_plan(plan), image_format(path), dpi=110)


def run(args):
    from ..export import export_plan, plan_dict
    from ..plan import METRICS, joint_speeds, order_plan

    metric = _checks.choice(args.metric, METRICS, "--metric")
    fmt = _format(args)
    speed = math.radians(args.speed or _DEFAULT_SPEED_DEG)
    if fmt != "urscript" and (args.dwell is not None or args.acceleration is not None):
        raise OptcalError("--dwell and --acceleration apply to --format urscript only")
    if args.return_to_start and args.start is None:
        raise OptcalError("--return needs --start")
    if fmt == "urscript":  # what the controller accepts, before any work
        from ..export import urscript_options

        urscript_options(speed, None if args.acceleration is None else math.radians(args.acceleration), args.dwell)
    plot_output(args.plot)  # before any work: a bad target fails now
    outputs(**{"--out": args.out, "--plot": args.plot})
    problem = problem_from_args(args)
    start = _start(args.start, problem)
    Q = read_configurations(args.design, problem)
    plan = order_plan(problem, Q, start=start, return_to_start=args.return_to_start, metric=metric,
                      speeds=joint_speeds(problem, speed), rng=args.seed, source=str(args.design))
    options = {}
    if fmt == "urscript":
        options = {"speed": speed, "dwell": args.dwell,
                   "acceleration": None if args.acceleration is None else math.radians(args.acceleration)}
    files = {args.out: export_plan(problem, plan, fmt, **options)}  # everything is built before anything is written
    if args.plot:
        files[args.plot] = _figure(plan, args.plot)
    write_outputs(files)  # all or nothing
    if args.json:
        sys.stdout.write(to_json(plan_dict(problem, plan)))
        return 0
    sys.stdout.write(summary(problem, plan, speed, args, fmt) + "\n")
    return 0


def summary(problem, plan, speed, args, fmt):
    """The plan in words: travel before / after per joint and in total, n and n_distinct."""
    deg = np.degrees
    rows = [[f"move time [s at {math.degrees(speed):g} deg/s]", f"{plan.time_before:.1f}", f"{plan.time_after:.1f}",
             _pct(plan.time_before, plan.time_after)],
            ["joint travel, all joints [deg]", f"{deg(plan.distance_before):.0f}", f"{deg(plan.distance_after):.0f}",
             _pct(plan.distance_before, plan.distance_after)]]
    for j, name in enumerate(problem.joint_names):
        prismatic = problem.robot.joints[j].kind == "prismatic"
        scale, unit = (1000.0, "mm") if prismatic else (180.0 / math.pi, "deg")
        b, a = plan.joint_travel_before[j], plan.joint_travel_after[j]
        rows.append([f"  {name} [{unit}]", f"{b * scale:.0f}", f"{a * scale:.0f}", _pct(b, a)])
    start = "" if plan.start is None else (", from the start configuration" +
                                           (" and back" if plan.return_to_start else ""))
    head = (f"{_checks.printable(problem.name)}: {plan.n} configurations ({plan.n_distinct} distinct) from "
            f"{_checks.printable(args.design)}, ordered by "
            f"{plan.metric}{start} (seed {args.seed})")
    order = "order (design rows): " + " ".join(str(i + 1) for i in plan.order)
    wrote = f"wrote {args.out} ({fmt})" + (f" and {args.plot}" if args.plot else "")
    return "\n".join([head, table(rows, ["", "design order", "planned order", "change"]), order,
                      _checks.printable(wrote)])


def _pct(before, after):
    return f"{100.0 * (after / before - 1):+.0f} %" if before > 0 else "-"
