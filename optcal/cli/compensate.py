"""``optcal compensate PROBLEM --params params.json --targets FILE --out FILE``: a robot program's targets corrected
for the calibrated model (offline compensation), optionally checked against a known truth in simulation.

If any target cannot be compensated (unreachable, singular, outside the joint limits, a correction above
``--max-correction``), the command names the first failures on one line, exits 2 and writes nothing: a robot
program with a point silently missing or wrong is worse than none. ``--allow-failures`` writes the file
anyway (CSV and JSON only: failed targets keep their row, with the status and reason and empty joints) and
exits 0 with a warning line.

``--frame base`` (the default) takes the targets in the robot's base frame (the controller's; each model's
tracker-to-base transform removed), ``--frame measurement`` in the tracker's frame
(:mod:`optcal.compensation`). ``--truth`` checks in simulation; ``--measurements reached.csv`` (and
``--measurements-before``) with real data: the compensated (original) program run on the robot and measured
with the instrument, in ``optcal measure``'s CSV format, one row per target in order.
"""

from __future__ import annotations

import math
import sys

from ..errors import OptcalError
from . import _say
from ._common import (add_json_argument, add_measurement_argument, add_problem_argument, number, output_format,
                      outputs, problem_from_args)


def register(sub):
    p = sub.add_parser("compensate", help="correct a robot program's targets (joints or poses) for the calibrated "
                                          "model: CSV, JSON or URScript")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--params", required=True, metavar="params.json",
                   help="the calibrated parameters (optcal identify --out)")
    p.add_argument("--targets", required=True, metavar="FILE",
                   help="the program's targets: a configuration CSV (q1_deg, ...: the joints the nominal controller "
                        "uses) or a design JSON; or a pose CSV with columns x,y,z [m],qw,qx,qy,qz (in --frame; "
                        "optional q1_deg, ... columns are the seeds of the inverse kinematics)")
    p.add_argument("--frame", type=str.lower, choices=["base", "measurement"], default="base",
                   help="the frame of the targets: the robot's base frame (default; the controller's: where the "
                        "tracker stood changes nothing) or the tracker's measurement frame (the tracker's placement "
                        "is corrected too)")
    p.add_argument("--out", required=True, metavar="FILE", help="write the compensated targets here (atomically)")
    p.add_argument("--format", metavar="csv|json|urscript",
                   help="output format (default from the --out suffix: .csv, .json, .script)")
    p.add_argument("--move", type=str.lower, choices=["movej", "movel"], default="movej",
                   help="URScript: joint moves to the compensated joints (default) or linear moves to the compensated "
                        "poses (robot base frame, TCP = the problem's tool frame)")
    p.add_argument("--speed", type=number(positive=True), default=None, metavar="V",
                   help="URScript speed: deg/s for movej (default 30), m/s for movel (default 0.05)")
    p.add_argument("--acceleration", type=number(positive=True), default=None, metavar="A",
                   help="URScript acceleration: deg/s^2 for movej (default 60), m/s^2 for movel (default 0.5)")
    p.add_argument("--seed-config", metavar="q1_deg,...",
                   help="pose targets: one seed configuration for every target's inverse kinematics (degrees; metres "
                        "for a prismatic joint); default: seed columns in the file, else a default seed and restarts")
    p.add_argument("--max-correction", type=number(positive=True), default=10.0, metavar="DEG",
                   help="a target whose correction moves a revolute joint more than DEG (default 10) fails: it is near "
                        "a singularity")
    p.add_argument("--allow-failures", action="store_true",
                   help="write the output even if some targets fail (CSV/JSON: their rows carry the status and "
                        "reason, no joints); exit 0 with a warning")
    p.add_argument("--truth", metavar="truth.json",
                   help="in simulation: the true parameters (optcal measure --truth-out): print the true robot's error "
                        "at the targets, uncompensated and compensated, beside the calibrated model's own error")
    p.add_argument("--measurements", metavar="reached.csv",
                   help="real data: the compensated program run on the robot and measured (optcal measure's CSV, "
                        "one row per target, in order): print its error against the intended poses")
    p.add_argument("--measurements-before", metavar="program.csv",
                   help="likewise for the original (uncompensated) program, printed beside it")
    add_json_argument(p)
    p.set_defaults(func=run)


def _format(args):
    from ..compensation import EXPORTERS, SUFFIXES

    return output_format(args.format, args.out, EXPORTERS, SUFFIXES, what="output")


def _seed(text, problem):
    from .plan import _start

    if text.strip().lower() == "home":
        raise OptcalError("--seed-config takes joint values")
    return _start(text, problem)


def run(args):
    from ..compensation import (compensate, compensation_dict, compensation_errors, export_compensation,
                                measured_errors, read_params, read_targets)
    from ..io import to_json, write_outputs
    from ..measurements import read_measurements, read_truth

    fmt = _format(args)
    if fmt != "urscript" and (args.move != "movej" or args.speed is not None or args.acceleration is not None):
        raise OptcalError("--move, --speed and --acceleration apply to --format urscript only")
    if fmt == "urscript" and args.allow_failures:
        raise OptcalError("--allow-failures goes with CSV or JSON: a URScript program needs every target")
    outputs(**{"--out": args.out})  # before any work: a bad target fails now
    problem = problem_from_args(args)
    p_cal = read_params(args.params, problem)
    p_true = read_truth(args.truth, problem) if args.truth else None
    reached = read_measurements(args.measurements, problem) if args.measurements else None
    before = read_measurements(args.measurements_before, problem) if args.measurements_before else None
    kind, targets, seeds, labels = read_targets(args.targets, problem)
    if args.seed_config is not None:
        if kind != "poses":
            raise OptcalError("--seed-config goes with pose targets (columns x,y,z,qw,qx,qy,qz)")
        if seeds is not None:
            raise OptcalError(f"{args.targets} has seed columns already; drop --seed-config or the columns")
        seeds = problem.check_configurations(_seed(args.seed_config, problem)[None], what="--seed-config")[0]
    result = compensate(problem, p_cal, targets, kind=kind, frame=args.frame, seeds=seeds, labels=labels,
                        max_correction_deg=args.max_correction)
    if result.n_failed and not args.allow_failures:
        raise OptcalError(f"{result.failure_line()}; nothing written (--allow-failures writes the others)")
    errors = compensation_errors(problem, result, p_cal, p_true) if p_true is not None else None
    measured = None
    if reached is not None or before is not None:
        measured = measured_errors(problem, result, p_cal, compensated=reached, program=before)
    options = {}
    if fmt == "urscript":
        options = {"move": args.move}
        if args.move == "movej":
            options["speed"] = None if args.speed is None else math.radians(args.speed)
            options["acceleration"] = None if args.acceleration is None else math.radians(args.acceleration)
        else:
            options["speed"], options["acceleration"] = args.speed, args.acceleration
    elif fmt == "json":
        options = {"truth_errors": errors, "measured": measured}
    write_outputs({args.out: export_compensation(problem, result, fmt, **options)})  # all or nothing
    if result.n_failed:
        _say(f"optcal compensate: warning: {result.failure_line()}")
    if args.json:
        sys.stdout.write(to_json(compensation_dict(problem, result, errors, measured)))
        return 0
    sys.stdout.write(summary(problem, result, errors, args, fmt, measured) + "\n")
    return 0


def summary(problem, result, errors, args, fmt, measured=None):
    """The compensation in words: targets, largest correction and residual, the truth check."""
    import numpy as np

    ok = result.ok
    lines = [f"{problem.name}: {result.n} {result.kind[:-1]} targets from {args.targets}, {result.n - result.n_failed} "
             f"compensated ({result.task} task), {result.n_failed} failed",
             f"orientation: {result.orientation}"]
    if ok.any():
        prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
        dq = np.abs(result.correction[ok])
        if (~prismatic).any():
            lines.append(f"largest correction {math.degrees(dq[:, ~prismatic].max()):.4g} deg, mean "
                         f"{math.degrees(dq[:, ~prismatic].mean()):.4g} deg per revolute joint")
        res = f"largest residual {result.residual_pos[ok].max():.2g} m"
        if result.task == "pose":
            res += f", {result.residual_rot[ok].max():.2g} rad"
        lines.append(res)
    if errors is not None:
        lines += ["", f"true robot's error at the {errors['n']} compensated targets (truth: {args.truth}), in "
                      f"{errors['frame']}:"]
        lines += _table(errors, (("uncompensated", "uncompensated (program as is)"), ("compensated", "compensated"),
                                 ("model", "calibrated model vs true")), result.task == "pose")
    if measured is not None:
        files = ", ".join(f"{k} {v}" for k, v in (("original", args.measurements_before),
                                                    ("compensated", args.measurements)) if v)
        lines += ["", f"measured error at the {measured['n']} compensated targets ({files}), in {measured['frame']}:"]
        lines += _table(measured, (("uncompensated", "original program (as measured)"),
                                   ("compensated", "compensated program (as measured)")),
                        any("rotation_deg" in measured.get(k, {}) for k in ("compensated", "uncompensated")))
    lines.append(f"wrote {args.out} ({fmt})")
    return "\n".join(lines)


def _table(errors, rows, rotation):
    """Rows of mean / RMS / max position errors [mm] (and mean / max rotation errors [deg])."""
    lines = [f"{'':<34}{'mean':>10}{'RMS':>10}{'max':>10}   [mm]" + ("    mean / max [deg]" if rotation else "")]
    for key, label in rows:
        if key not in errors:
            continue
        s, r = errors[key]["position_mm"], errors[key].get("rotation_deg")
        row = f"{label:<34}{s['mean']:>10.4g}{s['rms']:>10.4g}{s['max']:>10.4g}"
        if rotation and r is not None:
            row += f"        {r['mean']:.3g} / {r['max']:.3g}"
        lines.append(row)
    return lines
