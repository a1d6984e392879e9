"""Export an ordered measurement plan (:func:`optcal.order_plan`) for people and robot controllers.

Each exporter is a function ``fn(problem, plan, **options) -> str`` returning the whole file's text; the
registry :data:`EXPORTERS` maps a format name to it and :func:`export_plan` looks the name up:

==============  ==================================================================================
format          text
==============  ==================================================================================
``csv``         one row per measurement in measuring order: ``step`` (1…n), ``design_row`` (the row of
                the design, 1-based as ``optcal design`` prints it), then ``q1_deg … qd_deg`` (the
                columns of :func:`optcal.write_configurations_csv`; a configuration CSV itself)
``json``        the plan: problem, source design, metric, order, configurations in degrees and radians,
                start, travel before / after (total and per joint), n and n_distinct
``urscript``    a URScript program for Universal Robots arms (see :func:`urscript`)
==============  ==================================================================================

Adding a controller
-------------------
Write a function that turns the plan into the controller's program text and register it::

    def krl(problem, plan, *, velocity=10, dwell=2.0):
        lines = ["DEF optcal_plan()", "BAS(#INITMOV, 0)", f"$VEL_AXIS[1] = {velocity}", ...]
        for k, q in enumerate(np.degrees(plan.Q), 1):      # KUKA KRL takes degrees
            lines.append(f"PTP {{AXIS: A1 {q[0]:.6f}, A2 {q[1]:.6f}, ..., A6 {q[5]:.6f}}}")
            lines.append(f"WAIT SEC {dwell}   ; configuration {k}: read the tracker")
        lines.append("END")
        return "\\n".join(lines) + "\\n"

    oc.register_exporter("krl", krl)

and ``export_plan(problem, plan, "krl")`` (or ``optcal plan … --format krl`` once the registering module is
imported, e.g. from the problem file) writes it. What to take care of:

- **Units and zero positions.** ``plan.Q`` holds the model's joint variables in radians (metres for
  prismatic joints). They are the controller's joint angles only when the model's joint zeros and
  directions are the controller's: true for the UR problems in ``problems/`` (vendor DH, θ offsets 0;
  the ``ur_description`` URDF). A table with θ offsets needs ``q + θ`` or a sign change per axis.
- **KUKA KRL** (``.src``): ``PTP {AXIS: A1 …, A6 …}`` in degrees, ``WAIT SEC s``, a ``DEF … END`` program;
  speeds as ``$VEL_AXIS[i]`` in % of the axis maximum.
- **ABB RAPID** (``.mod``): ``MoveAbsJ [[j1, …, j6], [9E9, …]] \\NoEOffs, v100, fine, tool0;`` in degrees
  (the second bracket: external axes, 9E9 = none), ``WaitTime s;``, inside ``MODULE … PROC main() … ENDPROC
  ENDMODULE``; use ``fine`` zones so that the robot stops exactly at each configuration.
- Check the angles against the problem's limits (``problem.check_configurations``) and the controller's
  own ranges, and refuse a robot the format is not for with :class:`optcal.OptcalError` (one line).
"""

from __future__ import annotations

import math
import re

import numpy as np

from . import _checks
from .errors import OptcalError
from ._files import to_json
from .columns import _fmt, _joints_to_columns, joint_columns

__all__ = ["EXPORTERS", "register_exporter", "export_plan", "plan_csv", "plan_json", "plan_dict", "PLAN_COLUMNS", "urscript", "is_universal_robot",
           "URSCRIPT_DEFAULTS", "UR_BOUNDS", "UR_LINEAR_BOUNDS", "urscript_options",
           "urscript_linear_options"]

URSCRIPT_DEFAULTS = {"speed": math.radians(30.0), "acceleration": math.radians(60.0), "dwell": 2.0}
"""URScript defaults: joint speed 30°/s and acceleration 60°/s² (slow, for a cell with an instrument in it;
the controller's own ``movej`` defaults are 1.05 rad/s and 1.4 rad/s²) and a 2 s dwell per configuration."""

UR_BOUNDS = {"speed": (math.radians(0.1), math.radians(180.0)), "acceleration": (math.radians(0.1), 5.0),
             "dwell": (0.002, 3600.0)}
"""What a URScript plan may ask of a UR controller: ``movej`` joint speed ``v`` 0.1–180 °/s (180 °/s is the
largest joint speed in UR's data sheets: every joint of a UR3/UR5 and the wrists of a UR10, CB3 and e-Series;
a UR10's base, shoulder and elbow turn at 120 °/s and the controller scales the move down), joint acceleration
``a`` 0.1 °/s² to 5 rad/s² (286 °/s²: UR gives no acceleration limit, only torques; 5 rad/s² is the
conservative value of UR's own MoveIt configuration, Universal_Robots_ROS2_Driver
``ur_moveit_config/config/joint_limits.yaml``; its ``ur_description`` gives π rad/s for every UR5e joint) and ``sleep`` 0 or 2 ms (one 500 Hz controller cycle)
to one hour per configuration. Speeds and accelerations are in rad/s and rad/s², the dwell in s."""

UR_LINEAR_BOUNDS = {"speed": (0.001, 1.0), "acceleration": (0.001, 1.2)}
"""What a ``movel`` of optcal's may ask of a UR controller: tool speed 1 mm/s to 1 m/s (the typical TCP speed
of UR's data sheets) and tool acceleration 1 mm/s² to 1.2 m/s² (URScript's own ``movel`` default, never
exceeded by a program for a cell with an instrument in it); in m/s and m/s²."""

_UR_LIMIT = 2 * math.pi  # a UR joint turns ±360°
_UR_NAME = re.compile(r"(^|[^a-z0-9])ur\d+e?($|[^a-z0-9])", re.IGNORECASE)


def _rows(plan):
    return [(k, int(i) + 1, q) for k, (i, q) in enumerate(zip(plan.order, plan.Q), 1)]


PLAN_COLUMNS = ("step", "design_row")
"""The columns a plan CSV has before the joint columns (:func:`optcal.read_configurations` skips them)."""


def plan_csv(problem, plan):
    """The plan as CSV: ``step,design_row,q1_deg,…`` (the joint columns of a configuration CSV: degrees,
    ``qj_m`` in metres for a prismatic joint; design rows 1-based)."""
    lines = [",".join(list(PLAN_COLUMNS) + joint_columns(problem))]
    values = _joints_to_columns(problem, plan.Q)
    lines += [",".join([str(k), str(row)] + [_fmt(v) for v in q]) for (k, row, _), q in zip(_rows(plan), values)]
    return "\n".join(lines) + "\n"


def plan_json(problem, plan):
    """The plan as JSON (configurations in degrees and radians; travel in the plan's units)."""
    return to_json(plan_dict(problem, plan))


def plan_dict(problem, plan):
    """The JSON document of :func:`plan_json` as a dict."""
    from . import __version__

    deg = lambda a: None if a is None else [float(v) for v in _joints_to_columns(problem, a)]  # noqa: E731
    data = {
        "problem": problem.name,
        "source_design": plan.source,
        "metric": plan.metric,
        "unit": plan.unit,
        "n": plan.n,
        "n_distinct": plan.n_distinct,
        "joint_names": list(problem.joint_names),
        "order": [int(i) + 1 for i in plan.order],
        "order_note": "design rows (1-based) in measuring order",
        "configurations_deg": [deg(q) for q in plan.Q],
        "configurations_rad": [[float(v) for v in q] for q in plan.Q],
        "units": "configurations_deg, start_deg: degrees (metres for prismatic joints); configurations_rad: "
                 "radians (metres)",
        "start_deg": deg(plan.start),
        "return_to_start": plan.return_to_start,
        "speeds": [float(v) for v in plan.speeds],
        "travel": {
            "before": plan.travel_before, "after": plan.travel_after, "saving_percent": plan.saving_percent,
            "time_before": plan.time_before, "time_after": plan.time_after,
            "distance_before_rad": plan.distance_before, "distance_after_rad": plan.distance_after,
            "joint_travel_before": [float(v) for v in plan.joint_travel_before],
            "joint_travel_after": [float(v) for v in plan.joint_travel_after],
            "joint_travel_unit": "rad (m for prismatic joints)",
        },
        "seed": plan.seed,
        "success": plan.success,
        "message": plan.message,
        "optcal_version": __version__,
    }
    return data


def is_universal_robot(problem):
    """True for a Universal Robots arm: six revolute joints and a robot or problem name with ``urN``/``urNe``."""
    robot = problem.robot
    named = bool(_UR_NAME.search(robot.name) or _UR_NAME.search(problem.name))
    return named and robot.n_joints == 6 and robot.n_revolute == 6


def _urnum(value):
    """A URScript float literal to 1e-12 (always with a decimal point)."""
    text = f"{float(value):.12f}".rstrip("0")
    text = text + "0" if text.endswith(".") else text
    return "0.0" if text == "-0.0" else text


def urscript(problem, plan, *, speed=None, acceleration=None, dwell=None, name="optcal_plan"):
    """A URScript program that visits the plan's configurations and waits at each for the tracker reading.

    ``def NAME():`` then, per configuration, a comment and ``textmsg`` naming it, ``movej([q1, …, q6],
    a=…, v=…)`` (joint angles in radians) and ``sleep(dwell)``; with a start configuration the program
    first moves there (and back at the end with ``return_to_start``), without a dwell. Load the file on the
    teach pendant (a Script node) or send it to the controller's secondary interface (port 30002).

    Parameters
    ----------
    speed : float, optional
        Joint speed ``v`` [rad/s] (default 30°/s = 0.5236 rad/s).
    acceleration : float, optional
        Joint acceleration ``a`` [rad/s²] (default 60°/s² = 1.0472 rad/s²).
    dwell : float, optional
        Seconds to stand still at each configuration for the measurement (default 2).
    name : str
        The program's name (a URScript identifier).

    Raises
    ------
    OptcalError
        Not a Universal Robots arm (:func:`is_universal_robot`), angles outside the problem's limits or
        the ±360° range of a UR joint, a speed, acceleration or dwell outside :data:`UR_BOUNDS`, bad numbers.
    """
    if not is_universal_robot(problem):
        kinds = "revolute" if problem.robot.n_prismatic == 0 else "revolute/prismatic"
        raise OptcalError(f"URScript is for Universal Robots arms (6 revolute joints, a problem or robot named "
                          f"urN/urNe); {problem.name!r} is a {problem.n_joints}-joint {kinds} robot "
                          f"named {problem.robot.name!r}")
    v, a, t = urscript_options(speed, acceleration, dwell)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise OptcalError(f"URScript program name must be an identifier, got {name!r}")
    Q = problem.check_configurations(plan.Q, what="plan configuration")
    points = [Q] + ([plan.start[None]] if plan.start is not None else [])
    for P in points:
        if np.any(np.abs(P) > _UR_LIMIT + 1e-12):
            raise OptcalError("a plan angle exceeds the ±360° range of a UR joint")
    if plan.start is not None:
        problem.check_configurations(plan.start[None], what="start configuration")

    def move(q):
        return f"  movej([{', '.join(_urnum(x) for x in q)}], a={_urnum(a)}, v={_urnum(v)})"

    n = len(Q)
    lines = [f"def {name}():",
             f"  # optcal measurement plan for {_comment(problem.name)}: {n} configurations ({plan.n_distinct} distinct)",
             f"  # from {_comment(plan.source or 'a design')}; order by {plan.metric}: travel {plan.travel_before:.6g} -> "
             f"{plan.travel_after:.6g} {plan.unit}",
             f"  # joint angles in rad; movej a = {math.degrees(a):.6g} deg/s^2, v = {math.degrees(v):.6g} deg/s; "
             f"dwell {t:g} s at each configuration for the tracker reading"]
    if plan.start is not None:
        lines += ["  # start", '  textmsg("optcal: moving to the start configuration")', move(plan.start)]
    for k, row, q in _rows(plan):
        lines += [f"  # configuration {k} of {n} (design row {row})", move(q),
                  f'  textmsg("optcal: configuration {k} of {n} (design row {row}): measure now")', f"  sleep({_urnum(t)})"]
    if plan.start is not None and plan.return_to_start:
        lines += ["  # return to the start", move(plan.start)]
    lines += ['  textmsg("optcal: plan finished")', "end", ""]
    return "\n".join(lines)


def urscript_options(speed=None, acceleration=None, dwell=None):
    """``(v [rad/s], a [rad/s²], dwell [s])`` with the defaults filled in, each within :data:`UR_BOUNDS`.

    Raises
    ------
    OptcalError
        One line naming the number, its value and the range a UR controller accepts.
    """
    v = _ur_bound(URSCRIPT_DEFAULTS["speed"] if speed is None else speed, "speed", "URScript joint speed", "°/s")
    a = _ur_bound(URSCRIPT_DEFAULTS["acceleration"] if acceleration is None else acceleration, "acceleration",
                  "URScript joint acceleration", "°/s²")
    t = _checks.non_negative(URSCRIPT_DEFAULTS["dwell"] if dwell is None else dwell, "dwell [s]")
    if t != 0:
        t = _ur_bound(t, "dwell", "URScript dwell", "s")
    return v, a, t


def urscript_linear_options(speed, acceleration):
    """``(v [m/s], a [m/s²])`` of a ``movel``, each within :data:`UR_LINEAR_BOUNDS` (one OptcalError line)."""
    return (_ur_bound(speed, "speed", "URScript tool speed", "m/s", UR_LINEAR_BOUNDS),
            _ur_bound(acceleration, "acceleration", "URScript tool acceleration", "m/s²", UR_LINEAR_BOUNDS))


def _ur_bound(value, key, what, unit, bounds=UR_BOUNDS):
    """``value`` within ``bounds[key]`` (angles shown in degrees), else one OptcalError line."""
    value = _checks.finite(value, what)
    lo, hi = bounds[key]
    scale = 180.0 / math.pi if unit.startswith("°") else 1.0
    if not lo <= value <= hi:
        zero = " (or 0)" if key == "dwell" else ""
        raise OptcalError(f"{what} {value * scale:.6g} {unit} is outside what a UR controller accepts: "
                          f"{lo * scale:.6g}{zero} to {hi * scale:.6g} {unit}")
    return value


def _comment(text):
    """Text safe inside a one-line program comment (no line breaks or control characters)."""
    return _checks.printable(text, limit=200)


EXPORTERS = {"csv": plan_csv, "json": plan_json, "urscript": urscript}
"""Format name → ``fn(problem, plan, **options) -> str`` (see the module docstring to add one)."""

SUFFIXES = {".csv": "csv", ".json": "json", ".script": "urscript", ".urscript": "urscript"}


def register_exporter(name, fn):
    """Add (or replace) an export format: ``fn(problem, plan, **options)`` returns the file's text."""
    return _register(EXPORTERS, name, fn)


def _register(registry, name, fn):
    """``registry[name] = fn`` for a lower-case format name and a callable (else one OptcalError line)."""
    if not isinstance(name, str) or not re.fullmatch(r"[a-z][a-z0-9_-]*", name):
        raise OptcalError(f"an exporter name must be lower-case letters, digits, '-' or '_', got {name!r}")
    if not callable(fn):
        raise OptcalError(f"exporter {name!r} must be callable, got {type(fn).__name__}")
    registry[name] = fn
    return fn


def export_plan(problem, plan, fmt, **options):
    """The text of ``plan`` in format ``fmt`` (a key of :data:`EXPORTERS`)."""
    fn = EXPORTERS.get(fmt) if isinstance(fmt, str) else None
    if fn is None:
        raise OptcalError(f"unknown plan format {fmt!r}; expected one of {', '.join(sorted(EXPORTERS))}")
    if plan.problem is not None and plan.problem != problem.name:
        raise OptcalError(f"the plan was made for problem {plan.problem!r}, not {problem.name!r}")
    try:
        return fn(problem, plan, **options)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise OptcalError(f"plan format {fmt!r}: {exc}") from None
        raise
