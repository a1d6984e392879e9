"""One result convention for everything optcal computes.

Every result (a design, a size selection, a stage of the design, an identification, an identifiability
analysis, a Monte-Carlo study) carries the same four fields, in the spirit of ``scipy.optimize.OptimizeResult``:

``success`` : bool
    The computation did what was asked (a solver converged, a constraint is met).
``status`` : int
    One of :data:`STATUS` (0 and 1 are successes, negative values are failures).
``message`` : str
    What happened, in words.
``nit`` : int
    Iterations of the main loop (exchanges, solver iterations, runs); 0 where there is no loop.

and converts to and from a JSON-ready dict with :meth:`Result.to_dict` / :meth:`Result.from_dict`
(``from_dict(to_dict(r))`` gives an equal result). Subclasses are keyword-only dataclasses that add
their own fields; a subclass with its own file layout (the design JSON) overrides both methods.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .errors import OptcalError

__all__ = ["Result", "STATUS", "status_text"]

STATUS = {
    0: "success",
    1: "success at a reduced accuracy (an acceptable level, not full convergence)",
    -1: "iteration or work limit reached before convergence",
    -2: "solver failure",
    -3: "a constraint is not met",
}
"""The meaning of ``Result.status``: 0 and 1 are successes, negative values failures."""


def status_text(status):
    """The meaning of a status code (:data:`STATUS`)."""
    return STATUS.get(int(status), f"unknown status {status}")


def _jsonable(value):
    if isinstance(value, Result):
        return value.to_dict()
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())  # NaN entries as null too
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else value
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _array_fields(cls):
    """Names of the dataclass fields annotated as numpy arrays (annotations are strings here)."""
    out = set()
    for f in dataclasses.fields(cls):
        text = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if "ndarray" in text:
            out.add(f.name)
    return out


def _short(value):
    """A few characters standing for a field's value in a repr: scalars as they are, the rest by size."""
    if isinstance(value, np.ndarray):
        return f"array{value.shape}"
    if isinstance(value, Result):
        return type(value).__name__
    if isinstance(value, (dict, list, tuple)):
        return f"{type(value).__name__}({len(value)})"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclasses.dataclass(kw_only=True, repr=False)
class Result:
    """Base of optcal's results (see the module docstring for the four common fields)."""

    success: bool = True
    status: int = 0
    message: str = ""
    nit: int = 0

    def __post_init__(self):
        if int(self.status) not in STATUS:
            raise OptcalError(f"{type(self).__name__}: unknown status {self.status!r}; expected one of {sorted(STATUS)}")
        self.status = int(self.status)
        self.success = bool(self.success)
        self.nit = int(self.nit)

    def __repr__(self):
        """A few lines at most: the common fields, then the scalar fields; arrays and containers by size."""
        common = ("success", "status", "message", "nit")
        parts = [f"{k}={getattr(self, k)!r}" if k != "message" else f"message={_short(self.message)}" for k in common]
        rest = [f.name for f in dataclasses.fields(self) if f.name not in common and f.repr]
        parts += [f"{k}={_short(getattr(self, k))}" for k in rest]
        text = f"{type(self).__name__}({', '.join(parts)})"
        return text if len(text) <= 400 else text[:396] + "...)"

    @property
    def status_text(self):
        """The meaning of :attr:`status` (:data:`STATUS`)."""
        return status_text(self.status)

    def to_dict(self):
        """A JSON-ready dict of every field (arrays as nested lists, NaN as null)."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data):
        """The result back from :meth:`to_dict`'s dict; unknown keys are an error, missing ones take defaults."""
        if not isinstance(data, dict):
            raise OptcalError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise OptcalError(f"{cls.__name__}: unknown field(s) {', '.join(unknown)}")
        arrays = _array_fields(cls)
        kwargs = {k: (np.asarray(v, dtype=float) if k in arrays and v is not None else v) for k, v in data.items()}
        try:
            return cls(**kwargs)
        except TypeError as exc:
            raise OptcalError(f"{cls.__name__}: {exc}") from None
