"""Input and output: problem loading, configuration files, atomic writes.

Degrees appear only here, at the edges: configuration CSV files hold joint angles in degrees (columns
``q1_deg, q2_deg, …``), and design JSON files hold ``configurations_deg``.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from .errors import OptcalError
from .problem import Problem

__all__ = ["load_problem", "problem_dirs", "list_problems", "read_configurations", "write_configurations_csv",
           "read_parameter_file", "atomic_write", "atomic_write_bytes", "write_json", "to_json"]

_REPO_PROBLEMS = Path(__file__).resolve().parent.parent / "problems"


def problem_dirs():
    """Where problem names are looked up: ``$OPTCAL_PROBLEMS`` (path list), ./problems, the repository's."""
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


def _problem_path(spec):
    path = Path(spec)
    if path.suffix == ".py" or os.sep in spec or "/" in spec:
        if not path.is_file():
            raise OptcalError(f"problem file not found: {spec}")
        if path.suffix != ".py":
            raise OptcalError(f"{spec} is not a problem file (a Python file defining make_problem(**overrides))")
        return path
    for d in problem_dirs():
        candidate = d / f"{spec}.py"
        if candidate.is_file():
            return candidate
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
    """Load a problem by name (a file in ``problems/``) or by path, calling its ``make_problem(**overrides)``."""
    if isinstance(spec, Problem):
        return spec.replace(**overrides) if overrides else spec
    path = _problem_path(str(spec))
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


def read_configurations(path, problem: Problem):
    """Joint configurations in SI (radians), shape (n, d), from a CSV in degrees or a design JSON.

    CSV: one configuration per row, ``d`` numbers in degrees; a header row (``q1_deg,q2_deg,…``) is
    allowed. JSON: a design file with ``configurations_deg``.
    """
    path = Path(path)
    if not path.is_file():
        raise OptcalError(f"configuration file not found: {path}")
    d = problem.n_joints
    if path.suffix.lower() == ".json":
        from .doe.pipeline import read_design

        return read_design(path, problem).Q
    else:
        with path.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
        if rows and not any(_is_number(c) for c in rows[0]):  # a header row: no cell is a number
            header = [c.strip() for c in rows[0]]
            if len(header) != d:
                raise OptcalError(f"{path}: header has {len(header)} columns, the robot has {d} joints")
            rows = rows[1:]
        if not rows:
            raise OptcalError(f"{path}: no configurations")
        q_deg = np.empty((len(rows), d))
        for i, row in enumerate(rows, 1):
            if len(row) != d:
                raise OptcalError(f"{path}: row {i} has {len(row)} columns, expected {d} (one angle per joint, degrees)")
            for j, cell in enumerate(row):
                try:
                    q_deg[i - 1, j] = float(cell)
                except ValueError:
                    raise OptcalError(f"{path}: row {i}, column {j + 1}: {cell.strip()!r} is not a number") from None
    if q_deg.shape[0] == 0:
        raise OptcalError(f"{path}: no configurations")
    return problem.check_configurations(np.radians(q_deg), what=f"{path}: configuration")


def read_parameter_file(path, problem: Problem, *, what="parameter"):
    """The full parameter vector (shape (n_all,), SI) from a JSON file with ``parameters`` {name: value}.

    Written by ``optcal identify --out`` (params.json) and ``optcal measure --truth-out`` (truth.json).
    All parameters or only some may be given: the others keep their nominal values. Unknown names,
    non-finite values, ``"success": false`` and a ``"problem"`` other than ``problem.name`` are errors.
    """
    path = Path(path)
    if not path.is_file():
        raise OptcalError(f"{what} file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise OptcalError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise OptcalError(f"{path}: cannot read ({exc})") from None
    values = data.get("parameters") if isinstance(data, dict) else None
    if isinstance(data, dict) and data.get("success") is False:
        raise OptcalError(f"{path}: the identification did not succeed ({data.get('message', 'success is false')}); "
                          "refusing to use its parameters")
    if isinstance(data, dict) and isinstance(data.get("problem"), str) and data["problem"] != problem.name:
        raise OptcalError(f"{path}: parameters identified for problem {data['problem']!r}, not {problem.name!r}")
    if not isinstance(values, dict):
        raise OptcalError(f"{path}: a {what} file needs a 'parameters' object mapping parameter names to values (SI)")
    names = problem.robot.parameter_names
    unknown = [k for k in values if k not in names]
    if unknown:
        raise OptcalError(f"{path}: unknown parameter(s) {', '.join(map(repr, unknown))}: they do not exist in robot "
                          f"{problem.robot.name!r}, which has {', '.join(names)}")
    p = problem.robot.nominal.copy()
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise OptcalError(f"{path}: parameter {name!r} must be a finite number, got {value!r}")
        p[names.index(name)] = float(value)
    return p


def _is_number(cell):
    try:
        float(cell)
        return True
    except ValueError:
        return False


def atomic_write(path, text):
    """Write ``text`` to ``path`` through a temporary file and a rename: no half-written file, ever."""
    _atomic(path, text, "w")


def atomic_write_bytes(path, data):
    """Binary twin of :func:`atomic_write` (images, archives)."""
    _atomic(path, data, "wb")


def _atomic(path, content, mode):
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise OptcalError(f"cannot write {path}: directory {directory} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise OptcalError(f"cannot write {path}: {exc.strerror}") from None
    try:
        with os.fdopen(fd, mode, **({"newline": ""} if mode == "w" else {})) as fh:
            fh.write(content)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def to_json(obj):
    """JSON text with numpy scalars and arrays converted, NaN refused, stable key order."""
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"cannot serialise {type(o).__name__}")
    return json.dumps(obj, indent=2, default=default, allow_nan=False) + "\n"


def write_json(path, obj):
    atomic_write(path, to_json(obj))


def write_configurations_csv(path, problem: Problem, q):
    """Configurations (SI, shape (n, d)) as a CSV in degrees with a ``q1_deg,…`` header."""
    q_deg = np.degrees(np.asarray(q, dtype=float))
    lines = [",".join(f"{name}_deg" for name in problem.joint_names)]
    lines += [",".join(_fmt(v) for v in row) for row in q_deg]
    atomic_write(path, "\n".join(lines) + "\n")


def _fmt(value):
    value = float(value)
    rounded = round(value, 9)
    return repr(0.0 if rounded == 0 else rounded) if math.isfinite(value) else "nan"
