"""Joint columns and units: configuration CSVs, compensated-program columns, parameter files.

Degrees appear only here, at the edges: configuration CSV files hold joint angles in degrees (columns
``q1_deg, q2_deg, …``; a prismatic joint's column is ``qj_m``, in metres), and design JSON files hold
``configurations_deg`` (read by :func:`optcal.doe.read_design`). Re-exported by :mod:`optcal.io`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import _checks
from ._files import _clip, atomic_write, read_csv_table, read_json
from .errors import OptcalError
from .problem import Problem

__all__ = ["joint_columns", "compensated_columns", "read_configurations", "configurations_csv",
           "write_configurations_csv", "read_parameter_file"]


def joint_columns(problem: Problem):
    """The joint columns of configuration and measurement CSVs: ``qj_deg`` (degrees) for a revolute joint,
    ``qj_m`` (metres) for a prismatic one."""
    return [f"{name}_m" if joint.kind == "prismatic" else f"{name}_deg"
            for name, joint in zip(problem.joint_names, problem.robot.joints)]


def _joints_from_columns(problem: Problem, values):
    """Joint values (n, d) in SI from the :func:`joint_columns` units (degrees, metres)."""
    prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
    return np.where(prismatic, values, np.radians(values))


def _joints_to_columns(problem: Problem, q):
    prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
    return np.where(prismatic, q, np.degrees(q))


def _unit_hints(problem):
    """Messages for a joint column in the wrong unit (``q3_deg`` for a prismatic joint, ``q1_m`` for a revolute)."""
    hints = {}
    for name, joint in zip(problem.joint_names, problem.robot.joints):
        if joint.kind == "prismatic":
            hints[f"{name}_deg"] = f"{name} is a prismatic joint: its column is {name}_m, in metres"
        else:
            hints[f"{name}_m"] = f"{name} is a revolute joint: its column is {name}_deg, in degrees"
    return hints


def read_configurations(path, problem: Problem):
    """Joint configurations in SI (radians, metres), shape (n, d), from a configuration CSV or a design JSON.

    CSV: a header row naming the joints (:func:`joint_columns`: ``q1_deg, q2_deg, …`` in degrees, ``qj_m``
    in metres for a prismatic joint), in any order, then one configuration per row; the ``step`` and
    ``design_row`` columns of a measurement plan (``optcal plan --format csv``) and the extra columns of a
    compensated program (``optcal compensate``: :func:`compensated_columns`) are allowed and skipped.
    Missing, unknown or duplicate columns, empty, non-numeric or non-finite cells and joint values outside
    the limits are errors naming the line and column. JSON (suffix ``.json``): a design file with
    ``configurations_deg``.
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        from .doe.result import read_design

        return read_design(path, problem).Q
    columns = joint_columns(problem)
    values, _ = read_csv_table(path, columns, optional=("step", "design_row") + compensated_columns(problem),
                               what="configuration", hints=_unit_hints(problem))
    return problem.check_configurations(_joints_from_columns(problem, values), what=f"{path}: configuration")


def compensated_columns(problem: Problem):
    """The columns of a compensated-program CSV besides the joints (``optcal compensate``): ``target``,
    ``status``, the corrections ``dq1_deg, …`` (``dqj_mm`` for a prismatic joint), ``residual_mm``,
    ``residual_deg``, ``reason``."""
    dq = tuple("d" + c[:-2] + "mm" if c.endswith("_m") else "d" + c for c in joint_columns(problem))
    return ("target", "status") + dq + ("residual_mm", "residual_deg", "reason")


def read_parameter_file(path, problem: Problem, *, what="parameter", require_problem=False):
    """The full parameter vector (shape (n_all,), SI) from a JSON file with ``parameters`` {name: value}.

    Written by ``optcal identify --out`` (params.json) and ``optcal measure --truth-out`` (truth.json).
    All parameters or only some may be given: the others keep their nominal values. Unknown names,
    non-finite values, ``"success": false`` and a ``"problem"`` other than ``problem.name`` are errors;
    with ``require_problem`` (export-model, compensate: a robot gets these numbers) so is a file without
    ``"problem"`` (another robot's names may exist in this one: all but two of panda's identified ones do in ur5e).
    """
    path = Path(path)
    data = read_json(path, what)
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
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise OptcalError(f"{path}: parameter {name!r} must be a finite number, got {_clip(repr(value), 40)}")
        p[names.index(name)] = _checks.finite(value, f"{path}: parameter {name!r}")
    if require_problem and not isinstance(data.get("problem"), str):
        raise OptcalError(f"{path}: the file does not name its problem (no \"problem\" key): refusing parameters that "
                          f"may be another robot's; add \"problem\": \"{problem.name}\" if they are this one's")
    return p


def configurations_csv(problem: Problem, q):
    """The text of a configuration CSV: a :func:`joint_columns` header (``q1_deg,…``), degrees (metres
    for prismatic joints), one configuration (SI, rows of ``q`` (n, d)) per row."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != problem.n_joints:
        raise OptcalError(f"configurations must have {problem.n_joints} joint values each, got shape {q.shape}")
    lines = [",".join(joint_columns(problem))]
    lines += [",".join(_fmt(v) for v in row) for row in _joints_to_columns(problem, q)]
    return "\n".join(lines) + "\n"


def write_configurations_csv(path, problem: Problem, q):
    """Write :func:`configurations_csv` atomically."""
    atomic_write(path, configurations_csv(problem, q))


def _fmt(value):
    value = float(value)
    rounded = round(value, 9)
    return repr(0.0 if rounded == 0 else rounded) if math.isfinite(value) else "nan"
