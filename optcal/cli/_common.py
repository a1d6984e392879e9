"""Helpers shared by the sub-commands: problem arguments, printing, JSON output."""

from __future__ import annotations

import sys

from ..io import load_problem, to_json


def add_problem_argument(parser):
    parser.add_argument("problem", metavar="PROBLEM",
                        help="a problem name (a file in problems/) or a path to a problem file")


def add_json_argument(parser):
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")


def add_measurement_argument(parser):
    """``--measurement pose|position``: load the problem's variant for that measurement model."""
    parser.add_argument("--measurement", choices=["pose", "position"],
                        help="measurement model: load the problem's variant for it (default: the problem's own)")
    parser.set_defaults(load_measurement=True)


def problem_from_args(args, **overrides):
    if getattr(args, "load_measurement", False) and getattr(args, "measurement", None):
        overrides.setdefault("measurement", args.measurement)
    return load_problem(args.problem, **overrides)


def emit(args, data, text):
    """Print ``data`` as JSON with ``--json``, else the human-readable ``text``."""
    sys.stdout.write(to_json(data) if getattr(args, "json", False) else text.rstrip("\n") + "\n")


def table(rows, header):
    """A plain aligned text table."""
    rows = [[str(c) for c in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip()]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)
