"""Exceptions raised by optcal.

Every error caused by bad input (a malformed problem, an unreadable file, an impossible request) is an
:class:`OptcalError`. The command line turns it into a one-line message and exit code 2.
"""


class OptcalError(ValueError):
    """Bad input or an impossible request; the message names what is wrong."""


class SolverError(RuntimeError):
    """A numerical solver failed; the message carries the solver's status."""


class WorkerError(RuntimeError):
    """A worker process died under optcal (killed from outside, e.g. by the out-of-memory killer): not
    bad input and not a bug; the message says how it ended."""
