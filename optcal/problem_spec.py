"""Problem files as short declarations: :class:`ProblemSpec` and its ``make_problem(**overrides)``.

A problem file in ``problems/`` states the robot (a parameter table or a URDF file), its joint limits,
the measurement cell (laser-tracker frame, reflector or tool) and the design settings once::

    SPEC = oc.ProblemSpec("ur5e", TABLE, convention="dh", limits=LIMITS, tracker=TRACKER,
                          reflector=REFLECTOR, parameters="auto", grid_step=60 * deg, source=__doc__)
    make_problem = SPEC.make_problem

and every variant is a keyword override of a field: ``make_problem(measurement="position")``,
``make_problem(grid_step=30 * deg, limits=[...])``, ``make_problem(parameters=["a2", "d4"])``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import OptcalError
from .conventions import MEASUREMENTS
from .problem import Frame, Problem, Robot, robot_from_table
from .ur_kinematics import robot_from_ur_kinematics
from .urdf import robot_from_urdf

__all__ = ["ProblemSpec", "auto_grid_step", "MAX_POOL"]

MAX_POOL = 100_000
"""Largest candidate pool that ``grid_step="auto"`` gives (a full grid: the product of the joints' grid sizes)."""


def auto_grid_step(robot, max_pool=MAX_POOL):
    """Per-joint grid steps giving every joint the same number of values k, the largest k with k^d ≤ max_pool.

    A joint whose range is a full turn gets k values over ``(q_min, q_max]`` (step = range / k; a range beyond
    one turn, e.g. ±360°: step = 2π / k, as its grid holds one angle per pose), any other
    joint k values from ``q_min`` to ``q_max`` inclusive (step = range / (k - 1)); k ≥ 2.
    For d = 6 joints and the default 100 000 this is k = 6 (46 656 candidates), for d = 7 k = 5 (78 125).

    Returns
    -------
    tuple of float, shape (d,)
        Steps [rad or m].
    """
    d = robot.n_joints
    k = max(2, int(math.floor(max_pool ** (1.0 / d) + 1e-9)))
    while k > 2 and k**d > max_pool:
        k -= 1
    steps = []
    for joint in robot.joints:
        lo, hi = joint.limits
        span = min(hi - lo, 2 * math.pi) if joint.full_turn else hi - lo  # beyond a turn: the same poses again
        steps.append(span / (k if joint.full_turn else k - 1))
    return tuple(steps)


def _frame(value, what):
    """A Frame from None, a Frame, or an ``(xyz, rpy)`` pair (the frame's constant origin)."""
    if value is None or isinstance(value, Frame):
        return value
    try:
        xyz, rpy = value
        return Frame(xyz=tuple(xyz), rpy=tuple(rpy))
    except OptcalError as exc:
        raise OptcalError(f"{what}: {exc}") from None
    except (TypeError, ValueError):
        raise OptcalError(f"{what} must be an optcal.Frame or an (xyz, rpy) pair, got {value!r}") from None


def _per_joint_limits(limits, n):
    lim = np.asarray(limits, dtype=float)
    if lim.shape == (2,):
        lim = np.tile(lim, (n, 1))
    if lim.shape != (n, 2):
        raise OptcalError(f"limits must be one (q_min, q_max) pair or one per joint ({n}), got shape {lim.shape}")
    return [tuple(row) for row in lim]


@functools.lru_cache(maxsize=64)
def _auto_parameters(robot, measurement, exclude):
    from .identifiability import identifiable_parameters

    return identifiable_parameters(robot, measurement, exclude=exclude)


@dataclass(frozen=True)
class ProblemSpec:
    """The declaration of a calibration problem; :meth:`make_problem` builds the :class:`Problem`.

    Parameters
    ----------
    name : str
    table : sequence of rows, optional
        The robot's parameter table (see :func:`optcal.robot_from_table`); or give ``urdf``.
    convention : {"mdh", "dh", "urdf"}
        The table's convention.
    kinds : sequence of {"revolute", "prismatic"}, optional
        Joint kinds of the table (default all revolute).
    urdf : str or Path, optional
        A URDF file instead of a table (see :func:`optcal.robot_from_urdf`), with ``base_link``,
        ``tip_link`` and ``continuous_range``.
    limits : (q_min, q_max) or a sequence of d pairs, optional
        Joint limits [rad or m]; default ``(-π, π)`` for a table, the file's limits for a URDF.
    measurement : {"pose", "position"}
    tracker : Frame or (xyz, rpy), optional
        The base frame: the transform from the measurement (laser-tracker) frame to the robot base.
        An ``(xyz, rpy)`` pair is its constant origin (a rough set-up measurement, m and URDF
        roll-pitch-yaw rad); its six parameters ``base_x … base_rz`` (nominal 0) are the correction
        that calibration identifies. None: no base frame (measurements in the robot's base frame,
        which is then assumed exact).
    tool : Frame or (xyz, rpy), optional
        The constant origin of the tool frame in the flange frame (the last link's frame; for a URDF
        after its fixed tip transform): the measured frame for pose measurement.
    reflector : (x, y, z), optional
        The reflector (SMR) offset [m] in the tool frame: the nominal of ``tool_x, tool_y, tool_z``.
        Position measurement sees this point; pose measurement the tool frame moved to it. A tool
        frame exists when ``tool`` or ``reflector`` is given (a URDF robot always has one).
    parameters : None, "auto" or sequence of str
        The declared identified parameters. None: every parameter except ``removed`` (and, for
        position measurement, ``removed_position``); ``"auto"``: a maximal identifiable subset of
        every parameter except ``removed``, chosen by :func:`optcal.identifiable_parameters`
        (deterministic: frame, then table parameters, then Hayati β, then URDF perturbations).
    removed, removed_position : sequence of str
    grid_step : float, sequence of float, or "auto"
        Candidate-grid spacing [rad or m]; "auto": :func:`auto_grid_step` (pool ≤ ``max_pool``).
    max_pool : int
    n_min, n_max : int
        See :class:`Problem`.
    source : str
        Where the numbers come from (a problem file passes its ``__doc__``).
    cell : optcal.Cell, optional
        The measurement cell: tracker range, floor, acceptance cone, cell joint limits, minimum
        separation of configurations, collision URDF (see :class:`optcal.Cell`).
    kinematics : str or Path, optional
        A UR kinematics YAML (a robot's factory calibration as ``ur_calibration`` writes it; see
        :mod:`optcal.model_export`) as the nominal model in place of the table: six ``urdf`` joints about
        z, each the file's transform with a six-parameter perturbation, the table's limits, tracker, tool
        and reflector kept. Six-joint tables only.
    """

    name: str
    table: tuple | None = None
    convention: str = "mdh"
    kinds: tuple | None = None
    urdf: str | None = None
    base_link: str | None = None
    tip_link: str | None = None
    continuous_range: tuple = (-math.pi, math.pi)
    limits: tuple | None = None
    measurement: str = "pose"
    tracker: object = None
    tool: object = None
    reflector: tuple | None = None
    parameters: object = None
    removed: tuple = ()
    removed_position: tuple = ()
    grid_step: object = 30 * math.pi / 180
    max_pool: int = MAX_POOL
    n_min: int | None = None
    n_max: int = 50
    source: str = ""
    cell: object = None
    kinematics: str | None = None
    design_criterion: str = "V"
    design_noise: str = "paper"

    def __post_init__(self):
        if (self.table is None) == (self.urdf is None):
            raise OptcalError(f"problem {self.name!r}: give either a parameter table or a URDF file")
        for what in ("removed", "removed_position"):
            object.__setattr__(self, what, tuple(getattr(self, what)))

    @classmethod
    def from_urdf(cls, path, base_link=None, tip_link=None, **fields):
        """A specification for a URDF file with the defaults of ``load_problem("arm.urdf")``.

        Pose measurement in a base frame at the identity (six base parameters identified), the tool
        frame at the tip link, ``parameters="auto"``, ``grid_step="auto"`` (pool ≤ 100 000).
        """
        path = Path(path)
        defaults = dict(name=path.stem, urdf=str(path), base_link=base_link, tip_link=tip_link, tracker=Frame(),
                        parameters="auto", grid_step="auto",
                        source=f"URDF file {path.name}" + (f", chain {base_link or 'root'} to {tip_link}" if tip_link else ""))
        defaults.update(fields)
        return cls(**defaults)

    def robot(self) -> Robot:
        """The robot with its base (tracker) and tool frames."""
        base = _frame(self.tracker, "tracker")
        tool = _frame(self.tool, "tool")
        if self.reflector is not None:
            try:
                x, y, z = (float(v) for v in self.reflector)
            except (TypeError, ValueError):
                raise OptcalError(f"reflector must be three numbers (x, y, z) [m], got {self.reflector!r}") from None
            tool = dataclasses.replace(tool or Frame(), x=x, y=y, z=z)
        if self.urdf is not None:
            if self.kinematics is not None:
                raise OptcalError(f"problem {self.name!r}: kinematics= (a UR kinematics file) replaces a DH table's "
                                  "model; a URDF problem has its own")

            robot = robot_from_urdf(self.urdf, self.base_link, self.tip_link, name=self.name,
                                    continuous_range=self.continuous_range, base=base, tool=tool)
            if self.limits is not None:
                limits = _per_joint_limits(self.limits, robot.n_joints)
                joints = tuple(dataclasses.replace(j, limits=lim) for j, lim in zip(robot.joints, limits))
                robot = dataclasses.replace(robot, joints=joints)
            return robot
        limits = (-math.pi, math.pi) if self.limits is None else self.limits
        if self.kinematics is not None:
            return self._kinematics_robot(limits, base, tool)
        return robot_from_table(self.name, self.table, convention=self.convention, limits=limits,
                                kinds=self.kinds, base=base, tool=tool)

    def _kinematics_robot(self, limits, base, tool):
        if len(self.table) != 6:
            raise OptcalError(f"problem {self.name!r}: kinematics= (a UR kinematics file) needs a six-joint robot, "
                              f"this table has {len(self.table)} joints")
        if self.kinds is not None and any(k != "revolute" for k in self.kinds):
            raise OptcalError(f"problem {self.name!r}: kinematics= (a UR kinematics file) needs six revolute joints")
        return robot_from_ur_kinematics(self.kinematics, name=self.name, limits=_per_joint_limits(limits, 6),
                                        base=base, tool=tool)

    def declared(self, robot) -> tuple:
        """The declared parameters of ``robot`` under this specification's ``parameters`` rule."""
        known = set(robot.parameter_names)
        removed = self.removed + (self.removed_position if self.measurement == "position" else ())
        for name in removed:
            if name not in known:
                raise OptcalError(f"removed parameter {name!r} does not exist in robot {robot.name!r}")
        if self.parameters is None:
            return tuple(p for p in robot.parameter_names if p not in removed)
        if isinstance(self.parameters, str):
            if self.parameters != "auto":
                raise OptcalError(f"parameters must be None, 'auto' or a list of names, got {self.parameters!r}")
            if self.measurement not in MEASUREMENTS:
                raise OptcalError(f"unknown measurement model {self.measurement!r}; expected one of {tuple(MEASUREMENTS)}")
            return _auto_parameters(robot, self.measurement, tuple(self.removed))
        return tuple(self.parameters)

    def make_problem(self, **overrides) -> Problem:
        """The problem; keyword overrides of any field give variants (``measurement="position"``, …)."""
        spec = dataclasses.replace(self, **overrides) if overrides else self
        robot = spec.robot()
        step = auto_grid_step(robot, spec.max_pool) if isinstance(spec.grid_step, str) and spec.grid_step == "auto" \
            else spec.grid_step
        source = (spec.source or "").strip()
        if spec.kinematics is not None:
            source = f"nominal kinematics from {spec.kinematics} (UR kinematics file)" + (f"; {source}" if source else "")
        return Problem(name=spec.name, robot=robot, parameters=spec.declared(robot), measurement=spec.measurement,
                       grid_step=step, n_min=spec.n_min, n_max=spec.n_max, source=source,
                       cell=spec.cell, design_criterion=spec.design_criterion, design_noise=spec.design_noise)
