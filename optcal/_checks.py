"""Input checks shared by every module: numbers, whole numbers, choices, seeds, tables, memory.

Each returns the checked value in its canonical type or raises :class:`~optcal.errors.OptcalError` with a
message that names the input (``what``) and the bad value.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .errors import OptcalError

__all__ = ["printable", "finite", "positive", "non_negative", "whole", "choice", "seed", "generator", "vector3", "real_array",
           "finite_values", "available_memory", "memory_fits", "MEMORY_SHARE", "executor", "pool_spec",
           "POOL_SPECS", "SAMPLE_MAX"]


def printable(text, limit=None):
    """``text`` (a name from a URDF or problem file) safe to print on one line: newlines, tabs, escape sequences
    and other control or invisible characters written as ``\\n``, ``\\x1b``, ``\\u200b``; at most ``limit``
    characters when given. Every name optcal prints goes through here, so a name cannot forge a line."""
    text = str(text)
    if not text.isprintable():
        text = "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)
    if limit is not None and len(text) > limit:
        text = text[:max(limit - 3, 0)] + "..."
    return text


def finite(value, what):
    """A finite float (bools and strings are refused)."""
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise OptcalError(f"{what} must be a number, got {value!r}")
    try:
        value = float(value)
    except OverflowError:  # an int beyond the float range
        raise OptcalError(f"{what} must be finite, got an integer of {len(str(value))} digits") from None
    except (TypeError, ValueError):
        raise OptcalError(f"{what} must be a number, got {_short(value)}") from None
    if not math.isfinite(value):
        raise OptcalError(f"{what} must be finite, got {value}")
    return value


def vector3(value, what):
    """Three finite floats, as a tuple."""
    try:
        values = tuple(value)
    except TypeError:
        raise OptcalError(f"{what} must be three numbers, got {value!r}") from None
    if len(values) != 3:
        raise OptcalError(f"{what} must be three numbers, got {len(values)}")
    return tuple(finite(v, what) for v in values)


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


def real_array(value, what, ndim=1):
    """A float ndarray from nested lists of real numbers (decoded JSON), every entry checked.

    ``np.array(value, dtype=float)`` alone would turn ``"1.5"`` into 1.5 and ``True`` into 1.0; here every
    entry must be an int or a float (not a bool, a string or null), finite, and the nesting must be a
    regular ``ndim``-dimensional table. The message names the first bad entry (``what[i][j]``).
    """
    def walk(v, depth, where):
        if depth == ndim:
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise OptcalError(f"{what}{where} must be a number, got {_short(v)}")
            return finite(v, f"{what}{where}")
        if not isinstance(v, (list, tuple)):
            level = "a list of numbers" if depth == ndim - 1 else "a list of rows (lists of numbers)"
            raise OptcalError(f"{what}{where} must be {level}, got {_short(v)}")
        return [walk(x, depth + 1, f"{where}[{i}]") for i, x in enumerate(v)]

    rows = walk(value, 0, "")
    if ndim == 2:
        widths = {len(r) for r in rows}
        if len(widths) > 1:
            first = len(rows[0])
            bad = next(i for i, r in enumerate(rows) if len(r) != first)
            raise OptcalError(f"{what}[{bad}] has {len(rows[bad])} entries, {what}[0] has {first}")
    arr = np.array(rows, dtype=float)
    return arr.reshape(0, 0) if arr.ndim < ndim else arr


def _short(v):
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def finite_values(array, what, names=None):
    """Raise when ``array`` (..., k) holds a non-finite value; ``names`` (k,) name the last axis.

    Returns the array unchanged. The message names the first column (``names``) with a non-finite value.
    """
    array = np.asarray(array)
    bad = ~np.isfinite(array)
    if bad.any():
        if names is not None and array.ndim >= 1 and array.shape[-1] == len(names):
            cols = np.flatnonzero(bad.reshape(-1, array.shape[-1]).any(axis=0))
            listed = ", ".join(names[c] for c in cols[:6]) + (", ..." if cols.size > 6 else "")
            raise OptcalError(f"{what} are not finite (for {listed})")
        raise OptcalError(f"{what} are not finite")
    return array


MEMORY_SHARE = 0.5
"""The largest share of the available memory that one array of a computation may claim (:func:`memory_fits`).
The other half leaves room for the working copies the stages make and for other processes."""


def available_memory():
    """Bytes of memory this process can still get: ``MemAvailable`` (``/proc/meminfo``), lowered by a cgroup
    limit (``memory.max`` − ``memory.current``); ``os.sysconf`` elsewhere; None when unknown."""
    avail = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    try:
        with open("/sys/fs/cgroup/memory.max") as fh:
            limit = fh.read().strip()
        if limit != "max":
            with open("/sys/fs/cgroup/memory.current") as fh:
                used = int(fh.read().strip())
            room = max(0, int(limit) - used)
            avail = room if avail is None else min(avail, room)
    except (OSError, ValueError):
        pass
    return avail


def _bytes(n):
    for unit in ("bytes", "KB", "MB", "GB", "TB", "PB"):
        if n < 1024 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} EB"


def memory_fits(nbytes, what, advice):
    """Refuse to allocate ``nbytes`` for ``what`` when it exceeds :data:`MEMORY_SHARE` of :func:`available_memory`.

    The message says how large the allocation would be, how much memory there is, and ``advice``.
    """
    avail = available_memory()
    if avail is not None and nbytes > MEMORY_SHARE * avail:
        raise OptcalError(f"{what} would take {_bytes(nbytes)}, more than {MEMORY_SHARE:.0%} of the "
                          f"{_bytes(avail)} of memory available; {advice}")
    return nbytes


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


POOL_SPECS = "grid, sample:N, sobol:N or FILE.csv"
"""The candidate-pool sources, as the command line's ``--pool`` spells them (:func:`optcal.candidate_pool`)."""

SAMPLE_MAX = 10 ** 9
"""The largest sample size accepted (the pool must still fit the memory budget)."""


def _pool_count(text, spec):
    text = text.strip().replace("_", "")
    try:
        value = int(text)
    except ValueError:
        try:
            value = float(text)  # 1e6
        except ValueError:
            raise OptcalError(f"pool {spec!r}: N must be a whole number of configurations, got {text!r}") from None
        if not math.isfinite(value) or not value.is_integer():
            raise OptcalError(f"pool {spec!r}: N must be a whole number of configurations, got {text!r}")
        value = int(value)
    if not 1 <= value <= SAMPLE_MAX:
        raise OptcalError(f"pool {spec!r}: N must be between 1 and {SAMPLE_MAX:.0e} configurations, got {value}")
    return value


def pool_spec(spec):
    """``(kind, value)`` of a candidate-pool source: ``("grid", None)``, ``("sample", N)``, ``("sobol", N)``
    or ``("csv", Path)`` (the file must exist).

    Raises
    ------
    OptcalError
        One line for anything else: an unknown source, a bad N (``sample:0``, ``sample:abc``), a CSV file
        that does not exist.
    """
    if isinstance(spec, Path):
        spec = str(spec)
    if not isinstance(spec, str) or not spec.strip():
        raise OptcalError(f"a candidate pool is {POOL_SPECS}; got {spec!r}")
    text = spec.strip()
    head, sep, tail = text.partition(":")
    kind = head.strip().lower()
    if not sep and kind == "grid":
        return "grid", None
    if sep and kind in ("sample", "random", "sobol"):
        return ("sobol" if kind == "sobol" else "sample"), _pool_count(tail, spec)
    if text.lower().endswith(".csv"):
        path = Path(text)
        if not path.is_file():
            raise OptcalError(f"pool file not found: {path}" if not path.exists() else f"pool {path} is not a file")
        return "csv", path
    raise OptcalError(f"unknown candidate pool {spec!r}; expected {POOL_SPECS}")
