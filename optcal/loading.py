"""Problem loading: problem names and files, URDF problems (re-exported by :mod:`optcal.io` and :mod:`optcal`).

:func:`load_problem` takes a name (a file in :func:`problem_dirs`), a path to a problem file (Python code
defining ``make_problem(**overrides)``) or a URDF file (``arm.urdf``, ``arm.urdf:TIP``,
``arm.urdf:BASE:TIP``: :meth:`optcal.ProblemSpec.from_urdf`).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

from ._files import _clip
from .errors import OptcalError
from .problem import Problem
from .problem_spec import ProblemSpec

__all__ = ["load_problem", "problem_dirs", "list_problems"]


_REPO_PROBLEMS = Path(__file__).resolve().parent.parent / "problems"


def problem_dirs():
    """Where problem names are looked up: ``$OPTCAL_PROBLEMS`` (path list), ./problems, the repository's.

    A name of a packaged problem (the repository's ``problems/``) found in another of these directories too is
    refused (:func:`load_problem`) unless the file there is a byte-identical copy: it would otherwise replace
    the packaged problem and run unnoticed.
    """
    dirs = [Path(p) for p in os.environ.get("OPTCAL_PROBLEMS", "").split(os.pathsep) if p]
    dirs += [Path.cwd() / "problems", _REPO_PROBLEMS]
    seen, out = set(), []
    for d in dirs:
        key = d.resolve()
        if key not in seen and d.is_dir():
            seen.add(key)
            out.append(d)
    return out


def list_problems():
    """Names of the problem files found in :func:`problem_dirs`."""
    names = set()
    for d in problem_dirs():
        names.update(p.stem for p in d.glob("*.py") if not p.name.startswith("_"))
    return sorted(names)


def _urdf_spec(spec):
    """``(path, base_link, tip_link)`` when ``spec`` names a URDF file, else None.

    ``FILE.urdf``, ``FILE.urdf:TIP`` (the chain from the root link to TIP) or ``FILE.urdf:BASE:TIP``.
    """
    i = spec.lower().rfind(".urdf")
    if i < 0:
        return None
    path, rest = spec[:i + 5], spec[i + 5:]
    if not rest:
        return path, None, None
    if not rest.startswith(":"):
        return None
    links = rest[1:].split(":")
    if len(links) > 2 or not all(links):
        raise OptcalError(f"URDF problem {spec!r}: expected FILE.urdf, FILE.urdf:TIP or FILE.urdf:BASE:TIP")
    return (path, None, links[0]) if len(links) == 1 else (path, links[0], links[1])


def _same_file(a, b):
    """True when ``a`` is ``b`` or a byte-identical copy (a checkout's own problems/: the same code runs)."""
    try:
        return a.resolve() == b.resolve() or (a.stat().st_size == b.stat().st_size and a.read_bytes() == b.read_bytes())
    except OSError:
        return False


def _problem_path(spec):
    path = Path(spec)
    if _urdf_spec(spec) is not None:
        path = Path(_urdf_spec(spec)[0])
        if not path.is_file():
            raise OptcalError(f"URDF file not found: {path}")
        return path
    if path.suffix == ".py" or os.sep in spec or "/" in spec:
        if path.is_dir():
            raise OptcalError(f"{spec} is a directory, not a problem file (a Python file defining make_problem(**overrides))")
        if not path.is_file():
            raise OptcalError(f"problem file not found: {spec}")
        if path.suffix != ".py":
            raise OptcalError(f"{spec} is not a problem file (a Python file defining make_problem(**overrides))")
        return path
    found = [d / f"{spec}.py" for d in problem_dirs() if (d / f"{spec}.py").is_file()]
    packaged = _REPO_PROBLEMS / f"{spec}.py"
    other = next((c for c in found if not _same_file(c, packaged)), None) if packaged.is_file() else None
    if other is not None:
        raise OptcalError(f"problem {spec!r}: {other} would shadow the packaged problem {packaged}; a problem file "
                          f"is Python code that runs with your rights, so a packaged name is never replaced "
                          f"(rename {other.name}, or give its path)")
    if found:
        return found[0]
    known = ", ".join(list_problems()) or "none"
    raise OptcalError(f"unknown problem {spec!r} (known: {known}; or give a path to a problem file)")


_MODULES = {}  # resolved path -> (mtime_ns, size, module): a file edited since is executed again


def _problem_module(path):
    key = str(path.resolve())
    try:
        st = path.stat()
    except OSError as exc:
        raise OptcalError(f"cannot read problem file {path}: {exc.strerror}") from None
    cached = _MODULES.get(key)
    if cached is not None and cached[:2] == (st.st_mtime_ns, st.st_size):
        return cached[2]
    module_name = f"optcal_problem_{path.stem}_{abs(hash(key))}"
    spec_ = importlib.util.spec_from_file_location(module_name, path)
    if spec_ is None or spec_.loader is None:
        raise OptcalError(f"{path} is not a problem file (a Python file defining make_problem(**overrides))")
    module = importlib.util.module_from_spec(spec_)
    sys.modules[module_name] = module  # classes defined in the file stay importable (pickling)
    try:
        spec_.loader.exec_module(module)
    except OptcalError as exc:
        del sys.modules[module_name]
        raise OptcalError(f"problem {path.name}: {exc}") from None
    except (Exception, SystemExit) as exc:  # a broken user file: name it, whatever it raised
        del sys.modules[module_name]
        raise OptcalError(f"problem {path.name} failed to load: {type(exc).__name__}: {exc}") from None
    if len(_MODULES) >= 64:
        _MODULES.clear()
    _MODULES[key] = (st.st_mtime_ns, st.st_size, module)
    return module


def load_problem(spec, **overrides) -> Problem:
    """Load a problem by name (a file in ``problems/``) or by path, calling its ``make_problem(**overrides)``.

    A URDF file (``arm.urdf``, ``arm.urdf:TIP`` or ``arm.urdf:BASE:TIP``, or ``base_link=`` and
    ``tip_link=`` overrides) gives :meth:`optcal.ProblemSpec.from_urdf`'s problem: pose measurement, a base
    frame at the identity, ``parameters="auto"`` and a candidate grid of at most 100 000 configurations;
    overrides change any :class:`~optcal.ProblemSpec` field.
    """
    if isinstance(spec, Problem):
        return spec.replace(**overrides) if overrides else spec
    try:
        path = _problem_path(str(spec))
    except (OSError, ValueError) as exc:  # a name too long for the file system, an embedded NUL
        if isinstance(exc, OptcalError):
            raise
        reason = exc.strerror.lower() if getattr(exc, "strerror", None) else str(exc)
        raise OptcalError(f"cannot read problem {_clip(str(spec))}: {reason}") from None
    urdf = _urdf_spec(str(spec))
    if urdf is not None:
        _, base_link, tip_link = urdf
        fields = {"base_link": base_link, "tip_link": tip_link}
        fields.update(overrides)
        try:
            return ProblemSpec.from_urdf(path, **fields).make_problem()
        except TypeError as exc:
            raise OptcalError(f"URDF problem {path.name}: {exc}") from None
    module = _problem_module(path)
    make = getattr(module, "make_problem", None)
    if not callable(make):
        raise OptcalError(f"problem {path.name} defines no make_problem(**overrides)")
    try:
        problem = make(**overrides)
    except OptcalError as exc:
        raise OptcalError(f"problem {path.name}: {exc}") from None
    except (Exception, SystemExit) as exc:  # a broken user file: name it, whatever it raised
        raise OptcalError(f"problem {path.name}: make_problem failed: {type(exc).__name__}: {exc}") from None
    if not isinstance(problem, Problem):
        raise OptcalError(f"problem {path.name}: make_problem returned {type(problem).__name__}, not an optcal.Problem")
    return problem
