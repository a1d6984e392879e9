"""Helpers shared by the sub-commands: problem arguments, number options, outputs, printing, JSON."""

from __future__ import annotations

import argparse
import sys

from .. import _checks
from ..errors import OptcalError
from ..io import check_outputs, load_problem, to_json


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
