"""The ``optcal`` command line. Numerics live in the library; this package only parses and prints.

Each sub-command is a module in this package with ``register(subparsers)``, which adds its parser and
sets ``func`` to a handler ``func(args) -> int``. Bad input raises :class:`optcal.OptcalError`, which
:func:`main` prints as one line on stderr with exit code 2.

Exit codes: 0 success, 1 a solver failed, a design missed its constraint or a worker process was killed
from outside (:class:`optcal.errors.WorkerError`), 2 bad input (one line on
stderr, nothing written), 3 an internal error: any other exception is still one line,
``optcal COMMAND: internal error: TypeName: message (please report)``; set ``OPTCAL_DEBUG=1`` in the
environment to get the Python traceback instead. Messages are printed on one line whatever they hold
(newlines and other control characters are escaped).

Signals: SIGINT (Ctrl-C) ends a command with exit code 130 and SIGTERM with 143, each with one line on
stderr. While :func:`main` runs, SIGTERM raises :class:`Terminated` (a ``KeyboardInterrupt``) in the
main thread, so every ``finally`` runs: worker processes are stopped, a compiler is killed and partial
files are removed (a repeated SIGTERM during that clean-up is ignored). Warnings are printed as one
line, ``optcal COMMAND: warning: ...``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
import warnings

from ..errors import OptcalError, SolverError, WorkerError

# Sub-command modules, in the order ``optcal --help`` lists them.
COMMANDS = ["info", "identifiability", "indices"]
COMMANDS.append("codegen")  # optcal/cli/codegen.py
COMMANDS += ["identify", "measure", "simulate"]  # optcal/cli/{identify,measure,simulate}.py
COMMANDS += ["size", "design"]  # optcal/cli/{size,design}.py
COMMANDS.append("report")  # optcal/cli/report.py
COMMANDS.append("plan")  # optcal/cli/plan.py
COMMANDS.append("validate")  # optcal/cli/validate.py
COMMANDS.append("export-model")  # optcal/cli/export_model.py
COMMANDS.append("compensate")  # optcal/cli/compensate.py


INTERNAL_ERROR = 3
"""Exit code of an unexpected exception (a bug: please report it)."""


def _one_line(text):
    """``text`` on one printable line: newlines, tabs and other control characters escaped."""
    text = str(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


def _say(line, file=None):
    """Print one line on stderr, whatever characters it holds (undecodable file names included)."""
    stream = sys.stderr if file is None else file
    line = _one_line(line)
    try:
        print(line, file=stream)
    except UnicodeEncodeError:
        print(line.encode("ascii", "backslashreplace").decode("ascii"), file=stream)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as for every other bad input
        _say(f"{self.prog}: error: {message}")
        self.exit(2)


def build_parser():
    from .. import __version__

    parser = _Parser(prog="optcal", description="Design robot-calibration measurement configurations "
                                                "and identify kinematic parameters.")
    parser.add_argument("--version", action="version", version=f"optcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f".{name.replace('-', '_')}", __name__).register(sub)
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
        _say(f"optcal {command}: warning: {message}", file)

    show.optcal_command = command  # worker processes print their warnings the same way
    return show


_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _single_thread_blas():
    """One BLAS thread unless the user chose otherwise, set before numpy is first imported (else no effect).

    optcal's numerics are many small matrix operations (6×m blocks, m×m stacks); OpenBLAS threads only add
    overhead there. Measured on a shared 2-core machine: ``optcal design paper_4dof`` 1.9 s with one thread
    against 3.4–4.2 s with two, ``paper_5dof`` 15.6 s against 41.3 s.
    """
    if "numpy" not in sys.modules:
        for key in _BLAS_THREADS:
            os.environ.setdefault(key, "1")


def main(argv=None):
    _single_thread_blas()
    restore = _catch_sigterm()
    command = "optcal"
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help, --version, or a usage error already printed as one line
            return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
        command = f"optcal {args.command}"
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warnings(args.command)
            return int(args.func(args) or 0)
    except OptcalError as exc:
        _say(f"{command}: error: {exc}")
        return 2
    except SolverError as exc:
        _say(f"{command}: solver failed: {exc}")
        return 1
    except WorkerError as exc:  # a worker killed from outside (the OOM killer, a user): not our bug
        _say(f"{command}: error: {exc}")
        return 1
    except Terminated:
        _say(f"{command}: terminated")
        return 143
    except KeyboardInterrupt:
        _say(f"{command}: interrupted")
        return 130
    except BrokenPipeError:
        return 0
    except MemoryError:
        if os.environ.get("OPTCAL_DEBUG"):
            raise
        _say(f"{command}: error: out of memory; ask for less (a coarser grid_step or a sampled pool, fewer "
             "configurations, runs or measurements)")
        return INTERNAL_ERROR
    except Exception as exc:  # the last line of defence: a bug, still one line
        if os.environ.get("OPTCAL_DEBUG"):
            raise
        _say(f"{command}: internal error: {type(exc).__name__}: {exc} (please report; OPTCAL_DEBUG=1 shows "
             "the traceback)")
        return INTERNAL_ERROR
    finally:
        restore()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
