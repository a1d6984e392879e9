"""The ``optcal`` command line. Numerics live in the library; this package only parses and prints.

Each sub-command is a module in this package with ``register(subparsers)``, which adds its parser and
sets ``func`` to a handler ``func(args) -> int``. Bad input raises :class:`optcal.OptcalError`, which
:func:`main` prints as one line on stderr with exit code 2.

Signals: SIGINT (Ctrl-C) ends a command with exit code 130 and SIGTERM with 143, each with one line on
stderr. While :func:`main` runs, SIGTERM raises :class:`Terminated` (a ``KeyboardInterrupt``) in the
main thread, so every ``finally`` runs: worker processes are stopped, a compiler is killed and partial
files are removed (a repeated SIGTERM during that clean-up is ignored). Warnings are printed as one
line, ``optcal COMMAND: warning: ...``.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
import warnings

from ..errors import OptcalError, SolverError

# Sub-command modules, in the order ``optcal --help`` lists them.
COMMANDS = ["info", "identifiability", "indices"]
COMMANDS.append("codegen")  # optcal/cli/codegen.py
COMMANDS += ["identify", "measure", "simulate"]  # optcal/cli/{identify,measure,simulate}.py
COMMANDS += ["size", "design"]  # optcal/cli/{size,design}.py
COMMANDS.append("report")  # optcal/cli/report.py
COMMANDS.append("plan")  # optcal/cli/plan.py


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


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM while :func:`main` runs (so clean-up code runs)."""


def _catch_sigterm():
    """Install the SIGTERM handler; return a function restoring the previous one."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    fired = []

    def handler(signum, frame):
        if not fired:  # the first one ends the command; later ones must not interrupt the clean-up
            fired.append(signum)
            raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _one_line_warnings(command):
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"optcal {command}: warning: {message}", file=sys.stderr if file is None else file)

    return show


def main(argv=None):
    restore = _catch_sigterm()
    command = "optcal"
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        command = f"optcal {args.command}"
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warnings(args.command)
            return int(args.func(args) or 0)
    except OptcalError as exc:
        print(f"{command}: error: {exc}", file=sys.stderr)
        return 2
    except SolverError as exc:
        print(f"{command}: solver failed: {exc}", file=sys.stderr)
        return 1
    except Terminated:
        print(f"{command}: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"{command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    finally:
        restore()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
