"""Helpers shared by the sub-commands: problem arguments, number options, outputs, printing, JSON."""

from __future__ import annotations

import argparse
import math
import sys

from .. import _checks
from ..errors import OptcalError
from ..io import check_outputs, load_problem, to_json


def add_problem_argument(parser):
    """PROBLEM and the options that change its cell or nominal model: ``--tracker``, ``--reflector``, ``--kinematics``."""
    parser.add_argument("problem", metavar="PROBLEM",
                        help="the robot and its cell, one of: a name in problems/ (e.g. paper_4dof, ur5e_cell; also "
                             "./problems and $OPTCAL_PROBLEMS); a path to a problem file (a Python file defining "
                             "make_problem, e.g. ./my_cell.py); a URDF file: arm.urdf (the root link to its only leaf), "
                             "arm.urdf:TIP or arm.urdf:BASE:TIP (the chain between those links; pose measurement by "
                             "default, --measurement position --tracker ... --reflector ... for a laser tracker)")
    cell = parser.add_argument_group("the cell and the nominal model (override the problem's)")
    cell.add_argument("--tracker", type=_numbers(6, "x,y,z,roll,pitch,yaw"), metavar="X,Y,Z,ROLL,PITCH,YAW",
                      help="the base frame: the robot's base seen from the measurement (laser-tracker) frame, "
                           "x,y,z in m and URDF roll,pitch,yaw in degrees (a rough set-up measurement; its six "
                           "corrections base_x ... base_rz are identified); a first value below zero needs "
                           "the = form: --tracker=-1.8,0.4,-0.6,0,0,180")
    cell.add_argument("--reflector", type=_numbers(3, "x,y,z"), metavar="X,Y,Z",
                      help="the reflector (SMR) offset in the tool (flange) frame, x,y,z in m: the nominal of "
                           "tool_x, tool_y, tool_z (--reflector=-0.05,0,0.03 for a first value below zero)")
    cell.add_argument("--kinematics", metavar="FILE.yaml",
                      help="a UR kinematics file (the robot's factory calibration, as ur_calibration writes it) as "
                           "the nominal model of a six-joint UR problem")


def _numbers(count, what):
    """An argparse ``type``: ``count`` comma-separated finite numbers."""
    def parse(text):
        fields = [f.strip() for f in text.split(",")]
        try:
            values = tuple(float(f) for f in fields)
        except ValueError:
            values = ()
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated finite numbers {what}, got {text!r}")
        return values

    return parse


def _cell_overrides(args):
    """``load_problem`` overrides of ``--tracker`` (degrees to radians), ``--reflector`` and ``--kinematics``."""
    out = {}
    if getattr(args, "tracker", None) is not None:
        t = args.tracker
        out["tracker"] = (t[:3], tuple(math.radians(v) for v in t[3:]))
    if getattr(args, "reflector", None) is not None:
        out["reflector"] = args.reflector
    if getattr(args, "kinematics", None) is not None:
        out["kinematics"] = args.kinematics
    return out


def add_json_argument(parser):
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")


def add_measurement_argument(parser):
    """``--measurement pose|position``: load the problem's variant for that measurement model."""
    parser.add_argument("--measurement", type=str.lower, choices=["pose", "position"],
                        help="measurement model: load the problem's variant for it (default: the problem's own)")
    parser.set_defaults(load_measurement=True)


def problem_from_args(args, **overrides):
    if getattr(args, "load_measurement", False) and getattr(args, "measurement", None):
        overrides.setdefault("measurement", args.measurement)
    for key, value in _cell_overrides(args).items():
        overrides.setdefault(key, value)
    return load_problem(args.problem, **overrides)


def add_pool_argument(parser, what="the candidate pool"):
    """``--pool grid|sample:N|sobol:N|FILE.csv`` (checked at parse time: a bad spec is one line, exit 2)."""
    parser.add_argument("--pool", type=pool_spec, default="grid", metavar="SPEC",
                        help=f"{what}: grid (the problem's grid, default), sample:N (N uniform random "
                             "configurations within the joint limits, seeded by --seed), sobol:N (a scrambled "
                             "Sobol sample, N rounded up to a power of two) or FILE.csv (configurations, "
                             "columns q1_deg ... by name)")


def pool_spec(text):
    """An argparse ``type`` for ``--pool``: the spec string, validated by :func:`optcal._checks.pool_spec`."""
    try:
        _checks.pool_spec(text)
    except OptcalError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def pool_from_args(args, problem, **kwargs):
    """The candidate pool of ``--pool`` (sampled with ``--seed``), an :class:`optcal.doe.Pool`."""
    from ..doe import candidate_pool

    return candidate_pool(problem, getattr(args, "pool", "grid") or "grid", rng=getattr(args, "seed", 0), **kwargs)


def integer(minimum=None, maximum=None):
    """An argparse ``type``: a whole number checked by :func:`optcal._checks.whole` (one-line error, exit 2)."""
    def whole_number(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        try:
            return _checks.whole(value, "value", minimum=minimum, maximum=maximum)
        except OptcalError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return whole_number


def number(minimum=None, maximum=None, *, positive=False, why=""):
    """An argparse ``type``: a finite real number (:func:`optcal._checks.finite`), optionally > 0 and within
    [minimum, maximum]; ``why`` is added to an out-of-range message."""
    def real_number(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        try:
            value = _checks.positive(value, "value") if positive else _checks.finite(value, "value")
        except OptcalError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        reason = f" ({why})" if why else ""
        if minimum is not None and value < minimum:
            raise argparse.ArgumentTypeError(f"value must be at least {minimum:g}, got {value:g}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"value must be at most {maximum:g}, got {value:g}{reason}")
        return value

    return real_number


SEED = integer(minimum=0)
"""The ``type`` of every ``--seed`` option: a non-negative whole number."""


def outputs(**named):
    """Check output options before any work (``outputs(**{"--out": args.out, ...})``; None skipped).

    Each must name a file we can write (not a directory, an existing writable parent directory), and no two
    may name the same file. Returns ``{option: path}`` (see :func:`optcal.io.check_outputs`).
    """
    return check_outputs(named)


def plot_output(path, option="--plot"):
    """Check a figure output (:func:`outputs`) and its image format (:func:`optcal.plots.image_format`)."""
    if path is None:
        return None
    from ..plots import image_format

    try:
        image_format(path)
    except OptcalError as exc:
        raise OptcalError(f"{option} {exc}") from None
    return outputs(**{option: path})[option]


def emit(args, data, text):
    """Print ``data`` as JSON with ``--json``, else the human-readable ``text``."""
    sys.stdout.write(to_json(data) if getattr(args, "json", False) else text.rstrip("\n") + "\n")


def table(rows, header):
    """A plain aligned text table."""
    rows = [[_checks.printable(c) for c in r] for r in rows]  # names from files cannot forge a line
    header = [_checks.printable(h) for h in header]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


def output_format(fmt, out, exporters, suffixes, what="export"):
    """``--format`` (any case), else the format ``--out``'s suffix names: a key of ``exporters`` or one line."""
    from pathlib import Path

    name = fmt if fmt is not None else suffixes.get(Path(out).suffix.lower())
    if name is None:
        raise OptcalError(f"cannot tell the {what} format from {out!r}: give --format "
                          f"({', '.join(sorted(exporters))}) or an .csv/.json/.script file")
    name = name.lower()
    if name not in exporters:
        raise OptcalError(f"unknown --format {fmt!r}; expected one of {', '.join(sorted(exporters))}")
    return name
