"""Problem declaration: robots, joints, frames, measurement models and calibration problems.

Everything here is SI: metres and radians. The classes are frozen dataclasses that validate on
construction and do no numerical work; the CasADi model is built lazily by :attr:`Problem.model`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from . import _checks
from .conventions import (CONVENTIONS, FRAME_PARAMS, JOINT_PARAMS, MEASUREMENTS, TABLE_PARAMS, UNITS, deg,
                          wrap_differences)
from .errors import OptcalError
from .rotations import origin_from_matrix, origin_matrix
from ._checks import memory_fits

__all__ = ["Joint", "Frame", "Robot", "Problem", "robot_from_table", "wrap_differences", "MEASUREMENTS", "CONVENTIONS",
           "deg"]

_FULL_TURN = 2.0 * math.pi
_JOINT_PARAMS, _TABLE_PARAMS, _FRAME_PARAMS, _UNITS = JOINT_PARAMS, TABLE_PARAMS, FRAME_PARAMS, UNITS
_finite = _checks.finite


DESIGN_CRITERIA = ("O3", "D", "A", "V")
"""The criteria a problem may ask ``optcal.design`` for by default (those of :data:`optcal.doe.criteria.CRITERIA`)."""

MAX_GRID_VALUES = 1_000_000
"""Most candidate values one joint's grid may have (:meth:`Joint.grid`)."""

_IDENTITY3 = (0.0, 0.0, 0.0)
_DEFAULT_AXIS = (1.0, 0.0, 0.0)  # URDF's default joint axis


def _one_per_turn(values, tol=1e-9):
    """Sorted angles in one turn with those within ``tol`` of a kept one (around the circle) dropped."""
    kept = []
    for v in sorted(float(v) for v in values):
        if not kept or v - kept[-1] > tol:
            kept.append(v)
    if len(kept) > 1 and kept[0] + _FULL_TURN - kept[-1] <= tol:
        kept.pop()
    return kept


@dataclass(frozen=True)
class Joint:
    """One joint and the link that follows it.

    Parameters
    ----------
    alpha, a, theta, d, beta : float
        Link parameters [rad, m, rad, m, rad] of the ``mdh`` and ``dh`` conventions.
    convention : {"mdh", "dh", "urdf"}
        ``mdh``: ``rotx(alpha)·transx(a)·rotz(theta+q)·transz(d)·roty(beta)`` (paper eq. 31);
        ``dh``: ``rotz(theta+q)·transz(d)·transx(a)·rotx(alpha)·roty(beta)`` (standard DH with Hayati's
        ``beta``, nominal 0: it is what makes parallel consecutive axes complete);
        ``urdf``: ``T_origin·trans(x, y, z)·rotx(rx)·roty(ry)·rotz(rz)·motion(axis, q)``, where
        ``T_origin`` is the constant ``xyz``/``rpy`` origin and ``x … rz`` (nominal 0) are the error
        parameters, a small perturbation of the origin.
    kind : {"revolute", "prismatic"}
        The joint variable q is added to ``theta`` (revolute, rad) or to ``d`` (prismatic, m); for
        ``urdf`` it is a rotation about ``axis`` (Rodrigues) or a translation along it.
    limits : (float, float)
        ``(q_min, q_max)`` [rad or m]. A revolute joint whose range spans a full turn is read as
        ``(q_min, q_max]`` so that the candidate grid does not count the same angle twice.
    xyz : (float, float, float)
        ``urdf`` only: origin translation [m] in the parent frame.
    rpy : (float, float, float)
        ``urdf`` only: origin rotation, URDF fixed-axis roll, pitch, yaw [rad]:
        ``R = Rz(yaw)·Ry(pitch)·Rx(roll)``.
    axis : (float, float, float)
        ``urdf`` only: joint axis in the joint frame (normalised; URDF's default ``(1, 0, 0)``).
    """

    alpha: float = 0.0
    a: float = 0.0
    theta: float = 0.0
    d: float = 0.0
    beta: float = 0.0
    convention: str = "mdh"
    kind: str = "revolute"
    limits: tuple = (-math.pi, math.pi)
    xyz: tuple = _IDENTITY3
    rpy: tuple = _IDENTITY3
    axis: tuple = _DEFAULT_AXIS

    def __post_init__(self):
        if self.convention not in CONVENTIONS:
            raise OptcalError(f"unknown joint convention {self.convention!r}; expected one of {CONVENTIONS}")
        if self.kind not in ("revolute", "prismatic"):
            raise OptcalError(f"unknown joint kind {self.kind!r}; expected 'revolute' or 'prismatic'")
        for name in _TABLE_PARAMS:
            object.__setattr__(self, name, _finite(getattr(self, name), f"joint parameter {name}"))
        for name in ("xyz", "rpy", "axis"):
            object.__setattr__(self, name, _checks.vector3(getattr(self, name), f"joint {name}"))
        if self.convention == "urdf":
            if any(getattr(self, name) != 0.0 for name in _TABLE_PARAMS):
                raise OptcalError("urdf joints have no alpha, a, theta, d, beta: give xyz, rpy and axis")
            norm = math.sqrt(sum(v * v for v in self.axis))
            if norm < 1e-12:
                raise OptcalError(f"joint axis must not be zero, got {self.axis}")
            object.__setattr__(self, "axis", tuple(v / norm for v in self.axis))
        elif (self.xyz, self.rpy, self.axis) != (_IDENTITY3, _IDENTITY3, _DEFAULT_AXIS):
            raise OptcalError(f"xyz, rpy and axis belong to convention='urdf' joints, not {self.convention!r}")
        try:
            lo, hi = self.limits
        except (TypeError, ValueError):
            raise OptcalError(f"joint limits must be a pair (q_min, q_max), got {self.limits!r}") from None
        lo, hi = _finite(lo, "joint limit q_min"), _finite(hi, "joint limit q_max")
        if not lo < hi:
            raise OptcalError(f"joint limits need q_min < q_max, got ({lo}, {hi})")
        object.__setattr__(self, "limits", (lo, hi))

    @property
    def parameter_kinds(self):
        """Names of this joint's link parameters, without the joint index."""
        return _JOINT_PARAMS[self.convention]

    @property
    def nominal_values(self):
        """Nominal values of :attr:`parameter_kinds` (the ``urdf`` perturbations are 0)."""
        if self.convention == "urdf":
            return (0.0,) * 6
        return tuple(getattr(self, kind) for kind in self.parameter_kinds)

    @property
    def origin(self):
        """``urdf`` only: the constant origin transform, shape (4, 4)."""
        return origin_matrix(self.xyz, self.rpy)

    @property
    def full_turn(self):
        """True for a revolute joint whose range covers a whole revolution."""
        lo, hi = self.limits
        return self.kind == "revolute" and hi - lo >= _FULL_TURN - 1e-9

    @property
    def wraps(self):
        """True for a revolute joint whose range exceeds one turn: two angles of it can be the same pose."""
        lo, hi = self.limits
        return self.kind == "revolute" and hi - lo > _FULL_TURN + 1e-9

    def wrap(self, q):
        """Angles ``q`` moved by whole turns to the one nearest the middle of the limits, in
        ``(mid - π, mid + π]`` (inside the limits): one angle per pose. Unchanged unless :attr:`wraps`."""
        q = np.asarray(q, dtype=float)
        if not self.wraps:
            return q
        top = 0.5 * sum(self.limits) + math.pi
        below = np.mod(top - q, _FULL_TURN)
        return top - np.where(below > _FULL_TURN - 1e-9, 0.0, below)  # a rounding below a whole turn is none

    def grid(self, step):
        """Candidate values of this joint at spacing ``step`` inside its limits, ascending."""
        step = _finite(step, "grid step")
        lo, hi = self.limits
        if step <= 0:
            raise OptcalError(f"grid step must be positive, got {step}")
        count = math.floor((hi - lo) / step + 1e-9)
        if count > MAX_GRID_VALUES:
            unit = f"{step:g} m" if self.kind == "prismatic" else f"{math.degrees(step):g}°"
            raise OptcalError(f"grid step {unit} gives {count + 1:.3g} values for one joint, more than "
                              f"{MAX_GRID_VALUES}: use a coarser grid_step")
        if self.full_turn:
            # (lo, hi]: hi, hi - step, ... down to just above lo.
            values = [hi - k * step for k in range(count) if hi - k * step > lo + 1e-12]
            if self.wraps:  # more than a turn: one angle per pose (q and q + 2π are one configuration)
                values = _one_per_turn(self.wrap(values))
            return np.array(sorted(values))
        return np.array([lo + k * step for k in range(count + 1)])


@dataclass(frozen=True)
class Frame:
    """A base or tool frame: a constant origin and six error parameters, a small motion of it.

    ``T = T_origin·trans(x, y, z)·rotx(rx)·roty(ry)·rotz(rz)`` with ``T_origin = trans(xyz)·R(rpy)``
    (URDF roll-pitch-yaw, ``R = Rz(yaw)·Ry(pitch)·Rx(roll)``). With the default identity origin the
    parameters ``x … rz`` [m, rad] are the frame itself.

    A laser-tracker cell uses the base frame as the tracker-to-robot-base transform (origin: a rough
    set-up measurement, parameters identified) and the tool frame's translation as the reflector
    offset in the flange frame.
    """

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    rx: float = 0.0
    ry: float = 0.0
    rz: float = 0.0
    xyz: tuple = _IDENTITY3
    rpy: tuple = _IDENTITY3

    def __post_init__(self):
        for name in _FRAME_PARAMS:
            object.__setattr__(self, name, _finite(getattr(self, name), f"frame parameter {name}"))
        for name in ("xyz", "rpy"):
            object.__setattr__(self, name, _checks.vector3(getattr(self, name), f"frame origin {name}"))

    @property
    def has_origin(self):
        """True unless the constant origin is the identity."""
        return (self.xyz, self.rpy) != (_IDENTITY3, _IDENTITY3)

    @property
    def origin(self):
        """The constant origin transform, shape (4, 4)."""
        return origin_matrix(self.xyz, self.rpy)

    def after(self, T):
        """This frame with its origin preceded by the constant transform ``T`` (4, 4): origin ``T·T_origin``."""
        xyz, rpy = origin_from_matrix(np.asarray(T, dtype=float) @ self.origin)
        return dataclasses.replace(self, xyz=xyz, rpy=rpy)


@dataclass(frozen=True)
class Robot:
    """A serial chain: joints in order from the base, with optional base and tool frames.

    The kinematic parameters are named ``alpha1, a1, theta1, d1, beta1, ...`` per joint (standard DH:
    ``theta1, d1, a1, alpha1, beta1``; urdf: ``x1, y1, z1, rx1, ry1, rz1``), then ``base_x ... base_rz``
    and ``tool_x ... tool_rz`` when those frames are present. Frame parameters are fixed at nominal
    unless a problem declares them.

    Parameters
    ----------
    name : str
    joints : tuple of Joint
    base, tool : Frame, optional
    joint_labels : tuple of str, optional
        Display names of the joints (a URDF's joint names); CSV columns stay ``q1 … qd``.
    source_path : str, optional
        The description file the robot came from (a URDF), for tools that need its geometry.
    chain_links : tuple of str, optional
        URDF link names along the chain, base link to tip link (fixed-joint links included).
    collision_links : tuple of str
        Those of ``chain_links`` that have ``<collision>`` geometry.
    """

    name: str
    joints: tuple
    base: Frame | None = None
    tool: Frame | None = None
    joint_labels: tuple | None = None
    source_path: str | None = None
    chain_links: tuple | None = None
    collision_links: tuple = ()

    def __post_init__(self):
        joints = tuple(self.joints)
        if not joints:
            raise OptcalError("a robot needs at least one joint")
        for i, joint in enumerate(joints, 1):
            if not isinstance(joint, Joint):
                raise OptcalError(f"joint {i} must be an optcal.Joint, got {type(joint).__name__}")
        for which in ("base", "tool"):
            frame = getattr(self, which)
            if frame is not None and not isinstance(frame, Frame):
                raise OptcalError(f"{which} must be an optcal.Frame or None, got {type(frame).__name__}")
        object.__setattr__(self, "joints", joints)
        if self.joint_labels is not None:
            labels = tuple(str(v) for v in self.joint_labels)
            if len(labels) != len(joints):
                raise OptcalError(f"robot {self.name!r}: {len(labels)} joint labels for {len(joints)} joints")
            object.__setattr__(self, "joint_labels", labels)
        if self.chain_links is not None:
            object.__setattr__(self, "chain_links", tuple(str(v) for v in self.chain_links))
        object.__setattr__(self, "collision_links", tuple(str(v) for v in self.collision_links))
        if self.source_path is not None:
            object.__setattr__(self, "source_path", str(self.source_path))

    @property
    def n_joints(self):
        return len(self.joints)

    @property
    def joint_names(self):
        return tuple(f"q{i}" for i in range(1, self.n_joints + 1))

    @property
    def labels(self):
        """Joint labels: :attr:`joint_labels` if given, else :attr:`joint_names`."""
        return self.joint_labels if self.joint_labels is not None else self.joint_names

    @property
    def n_revolute(self):
        return sum(j.kind == "revolute" for j in self.joints)

    @property
    def n_prismatic(self):
        return sum(j.kind == "prismatic" for j in self.joints)

    @property
    def limits(self):
        """Joint limits, shape (d, 2)."""
        return np.array([j.limits for j in self.joints])

    @property
    def revolute(self):
        """Which joints are revolute: bool (d,) (their angles count modulo a turn, :func:`wrap_differences`)."""
        return np.array([j.kind == "revolute" for j in self.joints], dtype=bool)

    def wrap(self, Q):
        """Configurations Q (n, d) with each joint of a range beyond one turn at its one angle per pose
        (:meth:`Joint.wrap`); the other joints unchanged [rad, m]."""
        Q = np.array(Q, dtype=float)
        for k, joint in enumerate(self.joints):
            if joint.wraps:
                Q[..., k] = joint.wrap(Q[..., k])
        return Q

    @functools.cached_property
    def parameters(self):
        """All kinematic parameters as ``((name, nominal, unit), ...)`` in model order."""
        out = []
        for i, joint in enumerate(self.joints, 1):
            for kind, value in zip(joint.parameter_kinds, joint.nominal_values):
                out.append((f"{kind}{i}", value, _UNITS[kind]))
        for which in ("base", "tool"):
            frame = getattr(self, which)
            if frame is not None:
                for kind in _FRAME_PARAMS:
                    out.append((f"{which}_{kind}", getattr(frame, kind), _UNITS[kind]))
        return tuple(out)

    @property
    def parameter_names(self):
        return tuple(p[0] for p in self.parameters)

    @property
    def nominal(self):
        """Nominal values of all parameters, shape (n_all,), SI."""
        return np.array([p[1] for p in self.parameters], dtype=float)


@dataclass(frozen=True)
class Problem:
    """A calibration problem: robot, measurement model, identified parameters, design settings.

    Parameters
    ----------
    name : str
    robot : Robot
    parameters : tuple of str
        The declared identifiable parameters (a subset of ``robot.parameter_names``).
    measurement : {"pose", "position"}
        ``pose``: 6 rows per configuration (position [m], small-rotation vector [rad]);
        ``position``: 3 rows (a laser tracker with one reflector).
    grid_step : float or tuple of float
        Spacing of the candidate grid [rad or m], one value or one per joint.
    n_min, n_max : int
        Smallest and largest configuration-set sizes studied (the paper's n_L and n_M).
    source : str
        Where the numbers come from.
    cell : optcal.Cell, optional
        The measurement cell (tracker range, floor, acceptance cone, cell joint limits, configuration
        separation, collision geometry; see :mod:`optcal.cell`): the candidate pool and every design stage
        respect it. None: only the joint limits.
    design_criterion : {"V", "O3", "D", "A"}
        The criterion ``optcal.design`` maximises when none is given (method "proposed"): ``"V"`` (the
        default: the mean predicted position variance, the most accurate calibrated robot) or ``"O3"``
        for a problem that reproduces the paper's max-O3 method (``problems/paper_*.py``).
    design_noise : str
        The noise preset (:data:`optcal.measurements.NOISE_PRESETS`) whose σ weights the default
        design's criterion (σ weighting of V and A): ``"paper"`` (default) or e.g. ``"tracker"``
        (0.02 mm + 5 ppm, 0.01°) for a laser-tracker cell.
    """

    name: str
    robot: Robot
    parameters: tuple
    measurement: str = "pose"
    grid_step: float | tuple = 30 * deg
    n_min: int | None = None
    n_max: int = 50
    source: str = ""
    cell: object = None
    design_criterion: str = "V"
    design_noise: str = "paper"

    def __post_init__(self):
        if not isinstance(self.robot, Robot):
            raise OptcalError(f"problem robot must be an optcal.Robot, got {type(self.robot).__name__}")
        if self.measurement not in MEASUREMENTS:
            raise OptcalError(f"unknown measurement model {self.measurement!r}; expected one of {tuple(MEASUREMENTS)}")
        params = tuple(self.parameters)
        known = set(self.robot.parameter_names)
        for name in params:
            if name not in known:
                raise OptcalError(f"declared parameter {name!r} does not exist in robot {self.robot.name!r}")
        if len(set(params)) != len(params):
            raise OptcalError("declared parameters contain duplicates")
        if not params:
            raise OptcalError("a problem needs at least one declared parameter")
        object.__setattr__(self, "parameters", params)
        steps = self.grid_step
        if np.ndim(steps) == 0:
            steps = (steps,) * self.robot.n_joints
        steps = tuple(_finite(s, "grid step") for s in steps)
        if len(steps) != self.robot.n_joints:
            raise OptcalError(f"grid_step has {len(steps)} entries for {self.robot.n_joints} joints")
        if any(s <= 0 for s in steps):
            raise OptcalError(f"grid step must be positive, got {steps}")
        object.__setattr__(self, "grid_step", steps if len(set(steps)) > 1 else steps[0])
        n_min = self.n_min if self.n_min is not None else math.ceil(len(params) / self.n_rows)
        for what, value in (("n_min", n_min), ("n_max", self.n_max)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise OptcalError(f"{what} must be a positive integer, got {value!r}")
        if n_min * self.n_rows < len(params):
            raise OptcalError(f"n_min = {n_min} gives {n_min * self.n_rows} rows for {len(params)} parameters")
        if self.n_max < n_min:
            raise OptcalError(f"n_max = {self.n_max} is below n_min = {n_min}")
        object.__setattr__(self, "n_min", int(n_min))
        object.__setattr__(self, "n_max", int(self.n_max))
        if self.cell is not None:
            from .cell import Cell

            if not isinstance(self.cell, Cell):
                raise OptcalError(f"problem cell must be an optcal.Cell or None, got {type(self.cell).__name__}")
            self.cell.validate(self)
        crit = self.design_criterion.upper() if isinstance(self.design_criterion, str) else None
        crit = {"O1": "D"}.get(crit, crit)
        if crit not in DESIGN_CRITERIA:
            raise OptcalError(f"design_criterion must be one of {', '.join(DESIGN_CRITERIA)}, got "
                              f"{self.design_criterion!r}")
        object.__setattr__(self, "design_criterion", crit)
        if not isinstance(self.design_noise, str) or not self.design_noise:
            raise OptcalError(f"design_noise must be the name of a noise preset, got {self.design_noise!r}")

    def replace(self, **changes):
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def n_rows(self):
        """Measurement rows per configuration (6 for pose, 3 for position)."""
        return MEASUREMENTS[self.measurement]

    @property
    def n_params(self):
        """Number of declared identifiable parameters (the paper's m)."""
        return len(self.parameters)

    @property
    def n_joints(self):
        return self.robot.n_joints

    @property
    def joint_names(self):
        return self.robot.joint_names

    @property
    def param_index(self):
        """Positions of the declared parameters in the robot's full parameter vector."""
        names = self.robot.parameter_names
        return np.array([names.index(p) for p in self.parameters], dtype=int)

    @property
    def steps(self):
        """Grid step per joint, shape (d,)."""
        step = self.grid_step
        return np.array(step if isinstance(step, tuple) else (step,) * self.n_joints, dtype=float)

    def joint_grids(self):
        """Candidate values per joint: a list of d ascending arrays."""
        return [joint.grid(step) for joint, step in zip(self.robot.joints, self.steps)]

    @property
    def pool_size(self):
        return math.prod(len(g) for g in self.joint_grids())

    def candidates(self):
        """The candidate pool: every grid combination, shape (N, d), joint 1 varying slowest.

        Raises OptcalError, saying how large the pool is, when its array would not fit in memory
        (:func:`optcal._checks.memory_fits`).
        """
        grids = self.joint_grids()
        n = math.prod(len(g) for g in grids)
        memory_fits(n * self.n_joints * 8, f"the candidate pool of {self.name!r} ({n:.6g} configurations of "
                    f"{self.n_joints} joints)", "use a coarser grid_step or a sampled pool")
        out = np.empty((n, self.n_joints))
        inner = n
        for j, g in enumerate(grids):  # joint j's value repeats for every combination of the later joints
            inner //= len(g)
            out[:, j] = np.tile(np.repeat(np.asarray(g, dtype=float), inner), n // (len(g) * inner) if n else 0)
        return out

    @functools.cached_property
    def model(self):
        """The CasADi kinematic model for this problem's robot, parameters and measurement."""
        from .kinematics import KinematicModel

        return KinematicModel(self.robot, self.parameters, self.measurement)

    def check_configurations(self, q, *, what="configuration"):
        """Validate joint configurations, shape (n, d) in SI; raise OptcalError naming the first bad one."""
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise OptcalError(f"{what}s must have {self.n_joints} joint values each, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            row = int(np.argwhere(~np.isfinite(q))[0, 0])
            raise OptcalError(f"{what} {row + 1} contains a non-finite joint value")
        lims = self.robot.limits
        tol = 1e-9
        bad = (q < lims[:, 0] - tol) | (q > lims[:, 1] + tol)
        if bad.any():
            row, col = (int(v) for v in np.argwhere(bad)[0])
            if self.robot.joints[col].kind == "revolute":
                value, lo, hi = np.degrees([q[row, col], lims[col, 0], lims[col, 1]])
                raise OptcalError(f"{what} {row + 1}: joint q{col + 1} = {value:.6g}° is outside its limits "
                                  f"[{lo:.6g}°, {hi:.6g}°]")
            raise OptcalError(f"{what} {row + 1}: joint q{col + 1} = {q[row, col]:.6g} m is outside its limits "
                              f"[{lims[col, 0]:.6g} m, {lims[col, 1]:.6g} m]")
        return q


_TABLE_COLUMNS = {"mdh": (("alpha", "a", "theta", "d", "beta"),),
                  "dh": (("theta", "d", "a", "alpha"), ("theta", "d", "a", "alpha", "beta")),
                  "urdf": (("x", "y", "z", "roll", "pitch", "yaw", "axis_x", "axis_y", "axis_z"),)}


def robot_from_table(name, table, *, convention="mdh", limits=(-math.pi, math.pi), kinds=None,
                     base=None, tool=None, joint_labels=None):
    """A :class:`Robot` from a parameter table, one row per joint.

    Parameters
    ----------
    name : str
    table : array-like, shape (d, k)
        SI units. ``mdh``: k = 5 (alpha, a, theta, d, beta); ``dh``: k = 4 (theta, d, a, alpha) or
        5 (theta, d, a, alpha, beta), β nominal 0 when not given; ``urdf``: k = 9 (origin x, y, z,
        roll, pitch, yaw, then the axis).
    convention : {"mdh", "dh", "urdf"}
    limits : (q_min, q_max) for every joint, or a sequence of d such pairs.
    kinds : sequence of {"revolute", "prismatic"}, optional (default: all revolute).
    base, tool : Frame, optional
    joint_labels : sequence of str, optional
    """
    if convention not in CONVENTIONS:
        raise OptcalError(f"unknown joint convention {convention!r}; expected one of {CONVENTIONS}")
    layouts = _TABLE_COLUMNS[convention]
    try:
        rows = [tuple(float(v) for v in row) for row in table]
    except (TypeError, ValueError):
        raise OptcalError(f"robot {name!r}: the parameter table must be numeric rows") from None
    widths = {len(c): c for c in layouts}
    if not rows or len({len(r) for r in rows}) != 1 or len(rows[0]) not in widths:
        shape = np.shape(table) if rows and len({len(r) for r in rows}) == 1 else "ragged"
        need = " or ".join(f"{len(c)} columns {c}" for c in layouts)
        raise OptcalError(f"robot {name!r}: a {convention} table needs {need} per joint, got shape {shape}")
    columns = widths[len(rows[0])]
    lim = np.asarray(limits, dtype=float)
    if lim.shape == (2,):
        lim = np.tile(lim, (len(rows), 1))
    if lim.shape != (len(rows), 2):
        raise OptcalError(f"robot {name!r}: limits must be one (q_min, q_max) pair or one per joint, got shape {lim.shape}")
    kinds = ("revolute",) * len(rows) if kinds is None else tuple(kinds)
    if len(kinds) != len(rows):
        raise OptcalError(f"robot {name!r}: {len(kinds)} joint kinds for {len(rows)} joints")
    joints = []
    for i, (row, (lo, hi), kind) in enumerate(zip(rows, lim, kinds), 1):
        if convention == "urdf":
            values = dict(xyz=row[:3], rpy=row[3:6], axis=row[6:9])
        else:
            values = dict(zip(columns, row))
        try:
            joints.append(Joint(convention=convention, kind=kind, limits=(lo, hi), **values))
        except OptcalError as exc:
            raise OptcalError(f"robot {name!r}, joint {i}: {exc}") from None
    return Robot(name=name, joints=tuple(joints), base=base, tool=tool, joint_labels=joint_labels)
