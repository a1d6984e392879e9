"""The one place where optcal builds and runs IPOPT (``ca.nlpsol(..., "ipopt")``).

- **Quiet defaults** (:data:`QUIET`): no banner, no iteration log, no timing table.
- **Options passthrough**: :func:`user_options` takes IPOPT option names with or without the ``ipopt.``
  prefix (``{"max_iter": 500}``); values must be numbers or strings. Every user option is tried once on a
  tiny probe problem before the real solver is built, so an unknown name, a value of the wrong type or a
  value IPOPT refuses is one :class:`~optcal.errors.OptcalError` naming the option (IPOPT's own
  multi-line explanation is not printed).
- **One status map** (:data:`STATUS_OF`, :func:`status_code`): IPOPT's ``return_status`` to optcal's
  :data:`optcal.results.STATUS`. ``Solve_Succeeded`` is 0; ``Solved_To_Acceptable_Level`` (IPOPT's own
  acceptable-level test held for ``acceptable_iter`` iterations) and ``Feasible_Point_Found`` (square
  problems) are 1; the iteration, CPU-time and wall-time limits are -1; ``Infeasible_Problem_Detected``
  is -3; everything else is -2, ``Search_Direction_Becomes_Too_Small`` included: IPOPT stops there
  because its step fell below machine precision while its optimality test (neither the tolerance nor
  the acceptable level) did *not* hold, so it is no statement of convergence at any accuracy. Callers
  that set tolerances at the precision the problem allows (identification scales them to the noise)
  reach status 0 or 1 at a solution; a tiny step is then a failure worth reporting.
- **Interrupts**: while a solver runs in the main thread, SIGINT, SIGTERM and SIGHUP only set a flag
  (:func:`optcal._signals.deferred`, the same deferral the output renames use), and the
  iteration callback every solver carries asks IPOPT to stop at the end of the current iteration
  (``User_Requested_Stop``). After the solve the previous handlers are restored and the signal is
  delivered again to them (``signal.raise_signal``): a KeyboardInterrupt, or the command line's
  ``Terminated`` (exit 130 / 143); a handler that returns gets the solve back, ended with
  ``User_Requested_Stop`` (status -2). Without this, CasADi turns the Python
  KeyboardInterrupt raised inside IPOPT into a C++ exception, prints a raw warning line, IPOPT returns
  ``NonIpopt_Exception_Thrown`` and the interrupt is lost.
"""

from __future__ import annotations

import contextlib
import io
import math
import threading

import casadi as ca

from . import _signals
from .errors import OptcalError

__all__ = ["QUIET", "STATUS_OF", "status_code", "user_options", "Solver", "nlpsol_convention"]

QUIET = {"ipopt.sb": "yes", "ipopt.print_level": 0, "print_time": False}
"""nlpsol options that silence IPOPT and CasADi."""

STATUS_OF = {
    "Solve_Succeeded": 0,
    "Solved_To_Acceptable_Level": 1,
    "Feasible_Point_Found": 1,
    "Maximum_Iterations_Exceeded": -1,
    "Maximum_CpuTime_Exceeded": -1,
    "Maximum_WallTime_Exceeded": -1,
    "Infeasible_Problem_Detected": -3,
}
"""IPOPT ``return_status`` -> :data:`optcal.results.STATUS` code; any status not listed is -2 (a failure)."""


def status_code(return_status):
    """optcal's status code (:data:`optcal.results.STATUS`) of an IPOPT ``return_status`` string."""
    return STATUS_OF.get(str(return_status), -2)


# ----------------------------------------------------------------------------------------------
# options

_CHECKED = {}
_CHECKED_LOCK = threading.Lock()


def _probe_nlp():
    x = ca.MX.sym("x", 2)
    return {"x": x, "f": x[0] * x[1] + x[0] ** 2, "g": x[0] + x[1] ** 2}


def _build(name, nlp, opts):
    """``ca.nlpsol`` with IPOPT, its printed output captured: ``(solver, None)`` or ``(None, message)``."""
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            return ca.nlpsol(name, "ipopt", nlp, opts), None
    except RuntimeError as exc:
        said = [line.strip() for line in out.getvalue().splitlines() if line.strip()]
        return None, "\n".join(said[:1] + [str(exc).strip()])


def _reason(text):
    """A short reason, on one line, from IPOPT's printed words and CasADi's error about a refused option."""
    if "No such IPOPT option" in text:
        return "no such IPOPT option"
    if "is_int()" in text:
        return "IPOPT expects an integer"
    if "is_double()" in text:
        return "IPOPT expects a number"
    if "is_string()" in text:
        return "IPOPT expects a string"
    if text.startswith("Setting:"):   # 'Setting: "x" is not a valid setting for Option: y. Check ...'
        return text.split(" for Option:")[0].replace("Setting: ", "").replace('"', "'") + " (IPOPT)"
    return text.strip().splitlines()[-1] if text.strip() else "refused"


def _hsl_loads():
    """Whether the HSL library that IPOPT loads for the ma27 .. ma97 linear solvers is on this machine."""
    import ctypes

    for name in ("libhsl.so", "libcoinhsl.so", "libhsl.dylib", "libcoinhsl.dylib"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def _probe(key, value):
    """"" when IPOPT takes the option ``key = value`` (on a tiny problem), else its words.

    IPOPT loads its linear solver only when it starts, so ``linear_solver`` is also tried in a solve; an
    HSL solver without the HSL library is refused without that try (with ma97 IPOPT then crashes when the
    solver is freed)."""
    probe, said = _build("optcal_option_probe", _probe_nlp(), {**QUIET, key: value})
    if probe is None:
        return said
    if key == "ipopt.linear_solver":
        if str(value).startswith("ma") and not _hsl_loads():
            return f"the HSL library that linear solver {value!r} needs is not installed (use 'mumps')"
        probe(x0=[0.5, 0.5], lbg=0, ubg=0)
        if probe.stats().get("return_status") == "Invalid_Option":
            return f"IPOPT cannot load linear solver {value!r} (use 'mumps')"
    return ""


def user_options(options, what="ipopt_options"):
    """The user's IPOPT options as nlpsol options (``{"ipopt.NAME": value}``), each checked with IPOPT.

    Parameters
    ----------
    options : dict or None
        IPOPT option names (with or without the ``ipopt.`` prefix) to numbers or strings.
    what : str
        The argument's name, for the error message.

    Raises
    ------
    OptcalError
        Not a dict of names to numbers or strings, or an option IPOPT does not know or refuses.
    """
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise OptcalError(f"{what} must be a dict of IPOPT option names to values, got {type(options).__name__}")
    out = {}
    for key, value in options.items():
        if not isinstance(key, str) or not key.removeprefix("ipopt.").replace("_", "").isalnum():
            raise OptcalError(f"{what}: {key!r} is not an IPOPT option name")
        name = key.removeprefix("ipopt.")
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise OptcalError(f"{what}: IPOPT option {name!r} must be a number or a string, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise OptcalError(f"{what}: IPOPT option {name!r} must be finite, got {value!r}")
        out[f"ipopt.{name}"] = value
    for key, value in out.items():
        tag = (key, type(value).__name__, value)
        with _CHECKED_LOCK:
            known = _CHECKED.get(tag)
        if known is None:
            known = _probe(key, value)
            with _CHECKED_LOCK:
                _CHECKED[tag] = known
        if known:
            raise OptcalError(f"{what}: IPOPT option {key.removeprefix('ipopt.')!r} = {value!r} refused: "
                              f"{_reason(known)}")
    return out


# ----------------------------------------------------------------------------------------------
# the solver, its iteration callback and the interrupt handling


class _Iterations(ca.Callback):
    """IPOPT's iteration callback (nlpsol ``iteration_callback``): calls ``progress(1)`` once per iteration
    and asks IPOPT to stop (returns 1) once ``caught`` holds a signal."""

    def __init__(self, name, nx, ng):
        ca.Callback.__init__(self)
        self.nx, self.ng = nx, ng
        self.progress, self.caught = None, ()
        self.construct(name, {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        if self.progress is not None:
            self.progress(1)
        return [1 if self.caught else 0]


class Solver:
    """An IPOPT solver (``ca.nlpsol``) with optcal's quiet defaults, iteration callback and interrupts.

    Parameters
    ----------
    name : str
        The nlpsol's name.
    nlp : dict
        ``{"x": ..., "f": ..., "g": ..., "p": ...}`` as for ``ca.nlpsol``.
    options : dict, optional
        nlpsol options of the caller (``"ipopt.tol"``, derivative Functions, ...), over :data:`QUIET`.
    user : dict, optional
        Options already checked by :func:`user_options`; they override ``options``.
    """

    def __init__(self, name, nlp, options=None, user=None):
        ng = nlp["g"].numel() if "g" in nlp else 0
        self.callback = _Iterations(f"{name}_iterations", nlp["x"].numel(), ng)
        opts = {**QUIET, **(options or {}), **(user or {}), "iteration_callback": self.callback}
        solver, said = _build(name, nlp, opts)
        if solver is None:
            if not user:   # optcal's own problem or options: a bug
                raise RuntimeError(f"building IPOPT solver {name!r} failed: {_reason(said)}")
            # each of the user's options was checked alone: together (or with optcal's) they conflict
            raise OptcalError(f"IPOPT refused the options {sorted(k.removeprefix('ipopt.') for k in user)}: "
                              f"{_reason(said)}")
        self.function = solver

    def solve(self, progress=None, **args):
        """Run IPOPT: ``(solution dict, stats dict)``. ``progress`` is called with 1 at every iteration.

        A SIGINT or SIGTERM during the solve stops IPOPT at the end of its iteration and is re-raised
        afterwards (module docstring), so an interrupt never comes back as a result.
        """
        cb, caught = self.callback, []
        cb.progress, cb.caught = progress, caught
        try:
            with _signals.deferred(pending=caught):  # a caught signal is delivered again when the block ends
                sol = self.function(**args)
        finally:
            cb.progress, cb.caught = None, ()
        stats = self.function.stats()
        if stats.get("return_status") == "Invalid_Option":
            raise OptcalError("IPOPT refused its options when it started (Invalid_Option)")
        return sol, stats


# ----------------------------------------------------------------------------------------------

_CONVENTION = {}


def nlpsol_convention():
    """How this CasADi wants custom derivative Functions for nlpsol (found once from a tiny probe solver).

    Returns a dict: ``grad_f_with_f`` (``grad_f`` returns ``(f, grad)``, else only the gradient),
    ``jac_g_with_g`` (likewise for ``jac_g``), ``triu`` (``hess_lag`` returns the upper triangle, else
    the lower one).
    """
    if not _CONVENTION:
        probe, _ = _build("optcal_probe", _probe_nlp(), dict(QUIET))
        _CONVENTION.update(grad_f_with_f=probe.get_function("nlp_grad_f").n_out() == 2,
                           jac_g_with_g=probe.get_function("nlp_jac_g").n_out() == 2,
                           triu=probe.get_function("nlp_hess_l").sparsity_out(0).is_triu())
    return dict(_CONVENTION)
