"""Input checks shared by every module: numbers, whole numbers, choices, seeds.

Each returns the checked value in its canonical type or raises :class:`~optcal.errors.OptcalError` with a
message that names the input (``what``) and the bad value.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import OptcalError

__all__ = ["finite", "positive", "non_negative", "whole", "choice", "seed", "generator", "executor"]


def finite(value, what):
    """A finite float (bools and strings are refused)."""
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise OptcalError(f"{what} must be a number, got {value!r}")
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise OptcalError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise OptcalError(f"{what} must be finite, got {value}")
    return value


def positive(value, what):
    """A finite float > 0."""
    value = finite(value, what)
    if value <= 0:
        raise OptcalError(f"{what} must be positive, got {value:g}")
    return value


def non_negative(value, what):
    """A finite float ≥ 0."""
    value = finite(value, what)
    if value < 0:
        raise OptcalError(f"{what} must be non-negative, got {value:g}")
    return value


def whole(value, what, minimum=None, maximum=None):
    """An int (integral floats are accepted, bools are not), optionally within [minimum, maximum]."""
    if isinstance(value, (bool, np.bool_)):
        raise OptcalError(f"{what} must be a whole number, got {value!r}")
    if isinstance(value, (int, np.integer)):
        value = int(value)
    elif isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        value = int(value)
    else:
        raise OptcalError(f"{what} must be a whole number, got {value!r}")
    if minimum is not None and value < minimum:
        raise OptcalError(f"{what} must be at least {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise OptcalError(f"{what} must be at most {maximum}, got {value}")
    return value


def choice(value, options, what):
    """One of ``options`` (strings), matched case-insensitively; returns the canonical spelling."""
    if isinstance(value, str):
        for option in options:
            if value.lower() == option.lower():
                return option
    raise OptcalError(f"unknown {what} {value!r}; expected one of {', '.join(options)}")


def seed(rng, what="seed"):
    """A valid random source: None, a non-negative int, a SeedSequence or a Generator (returned as given)."""
    if rng is None or isinstance(rng, (np.random.Generator, np.random.SeedSequence)):
        return rng
    if isinstance(rng, (bool, np.bool_)) or not isinstance(rng, (int, np.integer)):
        raise OptcalError(f"{what} must be a non-negative integer, a numpy Generator or None, got {rng!r}")
    if rng < 0:
        raise OptcalError(f"{what} must be a non-negative integer, got {rng}")
    return int(rng)


def generator(rng, what="seed"):
    """A numpy Generator from anything :func:`seed` accepts."""
    return np.random.default_rng(seed(rng, what))


def executor(value):
    """A ``concurrent.futures.Executor``: one as given, a Dask ``distributed.Client``'s ``get_executor()``, or None."""
    import concurrent.futures

    if value is None or isinstance(value, concurrent.futures.Executor):
        return value
    get = getattr(value, "get_executor", None)
    if callable(get):
        return get()
    raise OptcalError(f"executor must be a concurrent.futures.Executor or a Dask distributed.Client, "
                      f"got {type(value).__name__}")
