"""The ``optcal`` command line. Numerics live in the library; this package only parses and prints.

Each sub-command is a module in this package with ``register(subparsers)``, which adds its parser and
sets ``func`` to a handler ``func(args) -> int``. Bad input raises :class:`optcal.OptcalError`, which
:func:`main` prints as one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import OptcalError, SolverError

# Sub-command modules, in the order ``optcal --help`` lists them.
COMMANDS = ["info", "identifiability", "indices"]
COMMANDS.append("codegen")  # optcal/cli/codegen.py
COMMANDS += ["identify", "measure", "simulate"]  # optcal/cli/{identify,measure,simulate}.py
COMMANDS += ["size", "design"]  # optcal/cli/{size,design}.py
COMMANDS.append("report")  # optcal/cli/report.py


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as for every other bad input
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser():
    from .. import __version__

    parser = _Parser(prog="optcal", description="Design robot-calibration measurement configurations "
                                                "and identify kinematic parameters.")
    parser.add_argument("--version", action="version", version=f"optcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f".{name}", __name__).register(sub)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except OptcalError as exc:
        print(f"optcal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except SolverError as exc:
        print(f"optcal {args.command}: solver failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"optcal {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
