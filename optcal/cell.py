"""The measurement cell: where the reflector can be seen and where the arm may go.

A :class:`Cell` is declared in the problem (``Problem.cell``, ``ProblemSpec(cell=...)``). All its geometry
is in the ROBOT BASE frame (the frame of the first joint, before any tracker-to-base transform), SI:

- the tracker position (default: the origin of the measurement frame, i.e. of the problem's tracker-to-base
  frame, seen from the robot base);
- the tracker's range: a sphere shell ``r_min ≤ ‖x − tracker‖ ≤ r_max`` and/or an axis-aligned box
  ``lo ≤ x ≤ hi`` for the reflector point x (the tool-frame origin, which is the reflector);
- a floor plane ``n·x ≥ floor`` for the reflector AND for every frame origin after the base (the link frames
  and the tool frame), so that the arm, not only the tool, stays above the table;
- an acceptance cone: the reflector normal (a unit vector in the tool frame) must point at the tracker
  within ``cone_half_angle``;
- optional cell joint limits, tighter than the robot's;
- ``min_separation``: the smallest Euclidean joint-space distance [rad, m] between two configurations of a
  design (default :data:`DEFAULT_MIN_SEPARATION`; ``DesignSettings(min_separation=...)`` overrides it).

These constraints filter the candidate pool (:func:`filter_pool`), and set shrinking and the IPOPT polish
respect them (:meth:`Cell.casadi_constraints`), so every configuration of a design satisfies them.
Self-collision, where the robot has collision geometry, is checked by :mod:`optcal.collision`.

The floor is checked at frame origins, which for a DH model lie on the joint axes: a link's surface is a few
centimetres further out, so a floor a few centimetres above the table top keeps that clearance.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import _checks
from .conventions import wrap_differences
from .errors import OptcalError

__all__ = ["Cell", "DEFAULT_MIN_SEPARATION", "filter_pool", "separation_ok", "min_distance", "admissible"]

DEFAULT_MIN_SEPARATION = 5.0 * math.pi / 180.0
"""Default smallest joint-space distance between two configurations of a design: 5° (0.0873 rad), the
Euclidean norm of the joint differences [rad, m]. 0 allows repeated configurations (replicates)."""

TOL = 1e-9
"""Violations smaller than this [m, rad] are rounding error (the polish keeps a margin of 1e-7)."""

_CHUNK = 8192


def _unit(value, what):
    v = np.array(_checks.vector3(value, what))
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise OptcalError(f"{what} must not be zero")
    return tuple(float(x) for x in v / norm)


@dataclass(frozen=True)
class Cell:
    """A laser-tracker cell: range, floor, acceptance cone, joint limits, configuration separation.

    Parameters
    ----------
    tracker_position : (x, y, z), optional
        The tracker [m] in the robot base frame. Default: the origin of the measurement frame (the problem's
        tracker-to-base frame, at its nominal values); needed for ``r_min``/``r_max`` and the cone.
    r_min, r_max : float, optional
        Range of the tracker [m]: ``r_min ≤ ‖reflector − tracker‖ ≤ r_max``.
    box : ((x_min, y_min, z_min), (x_max, y_max, z_max)), optional
        Axis-aligned box [m] in the robot base frame the reflector must stay in.
    floor : float, optional
        ``floor_normal · x ≥ floor`` [m] for the reflector and every frame origin after the base.
    floor_normal : (x, y, z)
        Unit normal of the floor plane, pointing into the free side (default +z: ``z ≥ floor``).
    cone_half_angle : float, optional
        Acceptance half-angle [rad] of the reflector: the angle between the reflector normal and the
        direction from the reflector to the tracker must not exceed it (e.g. 30° for a standard SMR).
    reflector_normal : (x, y, z)
        The reflector's axis in the tool frame (unit vector; default the tool z axis).
    limits : sequence of d pairs (q_min, q_max), optional
        Cell joint limits [rad or m]; intersected with the robot's.
    min_separation : float, optional
        Smallest joint-space distance [rad, m] between two configurations of a design (default
        :data:`DEFAULT_MIN_SEPARATION`; 0 allows replicates).
    collision_urdf : str, optional
        A URDF file with collision geometry for this robot (for a DH/MDH problem that has a URDF twin);
        joints are matched by URDF joint names (``Robot.joint_labels``) or else in chain order. Default:
        the robot's own URDF (``Robot.source_path``) when it has collision geometry.
    check_collisions : bool
        Check self-collision where geometry and pinocchio are available (default True).
    """

    tracker_position: tuple | None = None
    r_min: float | None = None
    r_max: float | None = None
    box: tuple | None = None
    floor: float | None = None
    floor_normal: tuple = (0.0, 0.0, 1.0)
    cone_half_angle: float | None = None
    reflector_normal: tuple = (0.0, 0.0, 1.0)
    limits: tuple | None = None
    min_separation: float | None = None
    collision_urdf: str | None = None
    check_collisions: bool = True

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        if self.tracker_position is not None:
            set_("tracker_position", _checks.vector3(self.tracker_position, "cell tracker_position"))
        for name in ("r_min", "r_max"):
            if getattr(self, name) is not None:
                set_(name, _checks.non_negative(getattr(self, name), f"cell {name} [m]"))
        if self.r_min is not None and self.r_max is not None and not self.r_min < self.r_max:
            raise OptcalError(f"cell range needs r_min < r_max, got {self.r_min:g} and {self.r_max:g} m")
        if self.box is not None:
            try:
                lo, hi = self.box
            except (TypeError, ValueError):
                raise OptcalError(f"cell box must be ((x_min, y_min, z_min), (x_max, y_max, z_max)), "
                                  f"got {self.box!r}") from None
            lo, hi = _checks.vector3(lo, "cell box corner"), _checks.vector3(hi, "cell box corner")
            if not all(a < b for a, b in zip(lo, hi)):
                raise OptcalError(f"cell box needs min < max on every axis, got {lo} and {hi}")
            set_("box", (lo, hi))
        if self.floor is not None:
            set_("floor", _checks.finite(self.floor, "cell floor [m]"))
        set_("floor_normal", _unit(self.floor_normal, "cell floor_normal"))
        if self.cone_half_angle is not None:
            a = _checks.finite(self.cone_half_angle, "cell cone_half_angle [rad]")
            if not 0 < a <= math.pi:
                raise OptcalError(f"cell cone_half_angle must be in (0, π] rad, got {a:g}")
            set_("cone_half_angle", a)
        set_("reflector_normal", _unit(self.reflector_normal, "cell reflector_normal"))
        if self.limits is not None:
            lim = np.asarray(self.limits, dtype=float) if _numeric(self.limits) else None
            if lim is None or lim.ndim != 2 or lim.shape[1] != 2 or not np.all(np.isfinite(lim)):
                raise OptcalError(f"cell limits must be one (q_min, q_max) pair per joint, got {self.limits!r}")
            if not np.all(lim[:, 0] < lim[:, 1]):
                raise OptcalError("cell limits need q_min < q_max for every joint")
            set_("limits", tuple((float(a), float(b)) for a, b in lim))
        if self.min_separation is not None:
            set_("min_separation", _checks.non_negative(self.min_separation, "cell min_separation [rad, m]"))
        if self.collision_urdf is not None:
            set_("collision_urdf", str(self.collision_urdf))
        if not isinstance(self.check_collisions, (bool, np.bool_)):
            raise OptcalError(f"cell check_collisions must be True or False, got {self.check_collisions!r}")

    def replace(self, **changes):
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    # -- the problem it belongs to -------------------------------------------------------------------

    def validate(self, problem):
        """Check that the cell fits ``problem`` (joint count, a tracker position where one is needed)."""
        if self.limits is not None and len(self.limits) != problem.n_joints:
            raise OptcalError(f"cell limits have {len(self.limits)} pairs for {problem.n_joints} joints")
        lims = self.joint_limits(problem)
        if np.any(lims[:, 0] > lims[:, 1]):
            j = int(np.flatnonzero(lims[:, 0] > lims[:, 1])[0])
            raise OptcalError(f"cell limits of joint q{j + 1} do not overlap the robot's limits")
        needs = [w for w, v in (("r_min", self.r_min), ("r_max", self.r_max), ("cone_half_angle", self.cone_half_angle))
                 if v is not None]
        if needs and self.tracker_position is None and problem.robot.base is None:
            raise OptcalError(f"the cell's {', '.join(needs)} need a tracker position: give "
                              f"Cell(tracker_position=...) or a tracker frame in the problem")

    def joint_limits(self, problem):
        """The robot's joint limits intersected with the cell's, shape (d, 2) [rad or m]."""
        lims = problem.robot.limits.copy()
        if self.limits is not None:
            cl = np.asarray(self.limits, dtype=float)
            lims[:, 0] = np.maximum(lims[:, 0], cl[:, 0])
            lims[:, 1] = np.minimum(lims[:, 1], cl[:, 1])
        return lims

    def tracker(self, problem):
        """The tracker position [m] in the robot base frame, shape (3,), or None."""
        if self.tracker_position is not None:
            return np.array(self.tracker_position)
        base = problem.robot.base
        if base is None:
            return None
        T = _nominal_base(problem)
        return -T[:3, :3].T @ T[:3, 3]

    # -- numbers ---------------------------------------------------------------------------------------

    def margins(self, problem, Q):
        """Per constraint, the margin of each configuration (≥ 0 where it is met).

        Parameters
        ----------
        problem : optcal.Problem
        Q : array-like, shape (N, d)  configurations [rad or m]

        Returns
        -------
        dict name -> ndarray (N,)
            ``joint limits`` [rad or m], ``floor`` [m] (smallest over the frame origins and the reflector),
            ``range`` [m], ``box`` [m], ``cone`` [rad] (half-angle minus the angle to the tracker); only the
            declared constraints appear.
        """
        Q = np.asarray(Q, dtype=float).reshape(-1, problem.n_joints)
        lims = self.joint_limits(problem)
        out = {"joint limits": np.minimum(Q - lims[:, 0], lims[:, 1] - Q).min(axis=1)}
        if not self._geometric():
            return out
        P, R = geometry(problem, Q)
        x = P[:, :, -1]                                  # reflector (tool-frame origin), (N, 3)
        t = self.tracker(problem)
        if self.floor is not None:
            n = np.array(self.floor_normal)
            out["floor"] = (np.einsum("i,kij->kj", n, P) - self.floor).min(axis=1)
        if self.r_min is not None or self.r_max is not None:
            r = np.linalg.norm(x - t, axis=1)
            lo = r - self.r_min if self.r_min is not None else np.inf
            hi = self.r_max - r if self.r_max is not None else np.inf
            out["range"] = np.minimum(lo, hi)
        if self.box is not None:
            lo, hi = (np.array(v) for v in self.box)
            out["box"] = np.minimum(x - lo, hi - x).min(axis=1)
        if self.cone_half_angle is not None:
            normal = R @ np.array(self.reflector_normal)           # (N, 3)
            u = t - x
            cos = np.einsum("ki,ki->k", normal, u) / np.maximum(np.linalg.norm(u, axis=1), 1e-300)
            out["cone"] = self.cone_half_angle - np.arccos(np.clip(cos, -1.0, 1.0))
        return out

    def feasible(self, problem, Q, tol=TOL):
        """True for each configuration (N, d) that meets every cell constraint (to ``tol``), shape (N,)."""
        Q = np.asarray(Q, dtype=float).reshape(-1, problem.n_joints)
        ok = np.ones(Q.shape[0], dtype=bool)
        for margin in self.margins(problem, Q).values():
            ok &= margin >= -tol
        return ok

    def report(self, problem, Q, tol=TOL):
        """Per constraint, how many configurations violate it and by how much.

        Returns
        -------
        dict name -> {"violations": int, "worst": float, "unit": str}
            ``worst`` is the largest violation (0 when none) in ``unit`` (m, rad; "rad or m" for joint limits).
        """
        units = {"joint limits": "rad or m", "floor": "m", "range": "m", "box": "m", "cone": "rad"}
        out = {}
        for name, margin in self.margins(problem, Q).items():
            bad = margin < -tol
            out[name] = {"violations": int(bad.sum()), "worst": float(-margin[bad].min()) if bad.any() else 0.0,
                         "unit": units[name]}
        return out

    def casadi_constraints(self, problem, q, margin=0.0):
        """Smooth inequalities ``lbg ≤ g(q) ≤ ubg`` of one configuration, for IPOPT.

        Parameters
        ----------
        problem : optcal.Problem
        q : casadi SX or MX, shape (d, 1)
        margin : float
            Tightening [m for positions and squared distances' roots; for the cone, of its cosine].

        Returns
        -------
        (g, lbg, ubg) : casadi expression (k, 1) and two numpy arrays (k,)
            Floor ``n·x_i ≥ floor`` per frame origin after the base and the reflector; squared range
            ``r_min² ≤ ‖x − t‖² ≤ r_max²``; box ``lo ≤ x ≤ hi``; cone ``n·(t − x) − cos α·‖t − x‖ ≥ 0``.
            The cell joint limits are bounds on q (:meth:`joint_limits`), not rows of g.
        """
        g, lb, ub = [], [], []
        if not self._geometric():
            return ca.DM(0, 1) if not isinstance(q, (ca.SX, ca.MX)) else type(q)(0, 1), np.zeros(0), np.zeros(0)
        f = _geometry_function(problem.model)
        P, R = f(q, problem.model.nominal)
        x = P[:, P.shape[1] - 1]
        t = self.tracker(problem)
        if self.floor is not None:
            n = ca.DM(self.floor_normal)
            for k in range(P.shape[1]):
                g.append(ca.dot(n, P[:, k]))
                lb.append(self.floor + margin)
                ub.append(np.inf)
        if self.r_min is not None or self.r_max is not None:
            d = x - ca.DM(t)
            g.append(ca.dot(d, d))
            lb.append((self.r_min + margin) ** 2 if self.r_min is not None else -np.inf)
            ub.append(max(self.r_max - margin, 0.0) ** 2 if self.r_max is not None else np.inf)
        if self.box is not None:
            for i in range(3):
                g.append(x[i])
                lb.append(self.box[0][i] + margin)
                ub.append(self.box[1][i] - margin)
        if self.cone_half_angle is not None:
            u = ca.DM(t) - x
            normal = R @ ca.DM(self.reflector_normal)
            g.append(ca.dot(normal, u) - (math.cos(self.cone_half_angle) + margin) * ca.sqrt(ca.dot(u, u)))
            lb.append(0.0)
            ub.append(np.inf)
        return ca.vertcat(*g), np.array(lb, dtype=float), np.array(ub, dtype=float)

    def describe(self, problem=None):
        """One line about the cell (in degrees and metres)."""
        parts = []
        t = self.tracker(problem) if problem is not None else (
            np.array(self.tracker_position) if self.tracker_position is not None else None)
        if t is not None:
            parts.append("tracker at (" + ", ".join(f"{v:.3g}" for v in t) + ") m")
        if self.r_min is not None or self.r_max is not None:
            parts.append(f"range {self.r_min or 0:g}–{self.r_max if self.r_max is not None else math.inf:g} m")
        if self.box is not None:
            parts.append(f"box {self.box[0]}–{self.box[1]} m")
        if self.floor is not None:
            n = self.floor_normal
            plane = "z" if n == (0.0, 0.0, 1.0) else f"({n[0]:.3g}, {n[1]:.3g}, {n[2]:.3g})·x"
            parts.append(f"floor {plane} >= {self.floor:g} m (reflector and frame origins)")
        if self.cone_half_angle is not None:
            parts.append(f"acceptance cone {math.degrees(self.cone_half_angle):g}° about "
                         f"({', '.join(f'{v:.3g}' for v in self.reflector_normal)}) in the tool frame")
        if self.limits is not None:
            parts.append("cell joint limits")
        return "; ".join(parts) if parts else "no geometric constraints"

    def to_dict(self, problem=None):
        data = dataclasses.asdict(self)
        if problem is not None:
            t = self.tracker(problem)
            data["tracker_position"] = None if t is None else [float(v) for v in t]
        return data

    def _geometric(self):
        return any(v is not None for v in (self.floor, self.r_min, self.r_max, self.box, self.cone_half_angle))


def _numeric(value):
    try:
        np.asarray(value, dtype=float)
        return True
    except (TypeError, ValueError):
        return False


def _nominal_base(problem):
    """The nominal tracker-to-base transform (4, 4) (identity without a base frame)."""
    robot = problem.robot
    if robot.base is None:
        return np.eye(4)
    names = robot.parameter_names
    p = dict(zip(names, robot.nominal))
    from .kinematics import _frame

    T = _frame(robot.base, [p[f"base_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])
    return np.array(ca.evalf(T), dtype=float)


def _geometry_function(model):
    """``cell_geometry(q, p) -> (P [3 × k], R [3 × 3])``: the frame origins after the base (links, then the
    tool frame: the last column is the reflector) and the tool rotation, in the robot base frame."""
    f = getattr(model, "_cell_geometry", None)
    if f is None:
        frames = []
        model._chain(model._sym_q, model._sym_p, frames)
        Rb, tb = frames[0][:3, :3], frames[0][:3, 3]
        P = ca.horzcat(*[Rb.T @ (F[:3, 3] - tb) for F in frames[1:]])
        R = Rb.T @ frames[-1][:3, :3]
        f = ca.Function("cell_geometry", [model._sym_q, model._sym_p], [P, R], ["q", "p"], ["P", "R"])
        model._cell_geometry = f
    return f


def geometry(problem, Q):
    """Frame origins after the base (N, 3, k) and tool rotations (N, 3, 3), robot base frame, nominal
    parameters, for configurations Q (N, d); batched through the compiled model."""
    from .kinematics import _Batch

    model = problem.model
    batch = getattr(model, "_cell_geometry_batch", None)
    if batch is None:
        batch = model._cell_geometry_batch = _Batch(_geometry_function(model))
    Q = np.ascontiguousarray(Q, dtype=float).reshape(-1, problem.n_joints)
    P, R = batch(Q, model.nominal)
    return P, R


# -- designs: separation and admissibility ------------------------------------------------------------


def min_distance(Q, revolute=None):
    """Smallest Euclidean distance between two rows of Q (n, d) [rad, m]; inf for fewer than two rows.

    The joints marked in ``revolute`` (bool (d,), e.g. ``problem.robot.revolute``) count modulo a turn."""
    Q = np.asarray(Q, dtype=float)
    if Q.shape[0] < 2:
        return math.inf
    diff = Q[:, None, :] - Q[None, :, :]
    D = np.linalg.norm(diff if revolute is None else wrap_differences(diff, revolute), axis=2)
    D[np.diag_indices(Q.shape[0])] = np.inf
    return float(D.min())


def separation_ok(Q, delta, rel=1e-9, revolute=None):
    """True when every two rows of Q are at least ``delta`` apart (up to a relative ``rel``; ``revolute``
    joints modulo a turn, :func:`min_distance`)."""
    return delta <= 0 or min_distance(Q, revolute) >= delta * (1 - rel)


def admissible(problem, Q, delta, collisions=True):
    """The reasons (strings) why a design Q (n, d) breaks the cell, the separation or self-collision; [] if none."""
    Q = np.asarray(Q, dtype=float)
    why = []
    cell = getattr(problem, "cell", None)
    if cell is not None:
        for name, r in cell.report(problem, Q).items():
            if r["violations"]:
                why.append(f"{r['violations']} configuration(s) violate the {name} (by up to {r['worst']:.3g} {r['unit']})")
    else:
        lims = problem.robot.limits
        if np.any((Q < lims[:, 0] - TOL) | (Q > lims[:, 1] + TOL)):
            why.append("configurations outside the joint limits")
    revolute = problem.robot.revolute
    if not separation_ok(Q, delta, revolute=revolute):
        why.append(f"two configurations are {min_distance(Q, revolute):.3g} apart, less than the minimum separation "
                   f"{delta:.3g}")
    if collisions:
        from .collision import collision_free

        free = collision_free(problem, Q)
        if free is not None and not free.all():
            why.append(f"{int((~free).sum())} configuration(s) in self-collision")
    return why


def filter_pool(problem, Q):
    """Keep the candidates (N, d) that meet the cell and are free of self-collision.

    Returns
    -------
    keep : ndarray of bool, shape (N,)
    info : dict
        ``candidates`` (N), ``kept``, ``removed`` {constraint: count, overlapping: a candidate violating two
        constraints counts for both; ``self-collision`` counts only among those the cell kept}, ``worst``
        {constraint: largest violation}, ``collision`` (see :func:`optcal.collision.collision_status`).

    Raises
    ------
    OptcalError
        When no candidate is left; the message names the constraint that removed the most.
    """
    from .collision import collision_free, collision_status

    Q = np.asarray(Q, dtype=float)
    N = Q.shape[0]
    keep = np.ones(N, dtype=bool)
    removed, worst = {}, {}
    cell = getattr(problem, "cell", None)
    if cell is not None:
        for s in range(0, N, _CHUNK):
            part = Q[s:s + _CHUNK]
            for name, margin in cell.margins(problem, part).items():
                bad = margin < -TOL
                removed[name] = removed.get(name, 0) + int(bad.sum())
                if bad.any():
                    worst[name] = max(worst.get(name, 0.0), float(-margin[bad].min()))
                keep[s:s + _CHUNK] &= ~bad
    status = collision_status(problem)
    if status["checked"] and keep.any():
        idx = np.flatnonzero(keep)
        free = collision_free(problem, Q[idx])
        removed["self-collision"] = int((~free).sum())
        keep[idx[~free]] = False
    info = {"candidates": int(N), "kept": int(keep.sum()), "removed": removed, "worst": worst, "collision": status}
    if not keep.any():
        raise OptcalError(f"problem {problem.name!r}: {infeasible_message(info)}")
    return keep, info


def infeasible_message(info, n=None):
    """The one-line explanation of a pool that the cell (and collisions) left too small."""
    removed = info["removed"]
    worst_name = max(removed, key=lambda k: removed[k]) if removed else None
    need = f", fewer than the n = {n} configurations asked for" if n is not None else ""
    text = (f"the cell leaves {info['kept']} of {info['candidates']} candidate configurations{need}")
    if worst_name is not None:
        unit = {"floor": "m", "range": "m", "box": "m", "cone": "rad", "joint limits": "rad or m"}.get(worst_name, "")
        by = f" (by up to {info['worst'][worst_name]:.3g} {unit})" if worst_name in info["worst"] else ""
        others = ", ".join(f"{k} {v}" for k, v in removed.items() if k != worst_name and v)
        text += f": the {worst_name} removes the most, {removed[worst_name]}{by}" + (f"; also {others}" if others else "")
    return text
