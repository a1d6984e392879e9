"""Offline compensation: correct a robot program's targets so that the real (calibrated) robot reaches them.

    fit = oc.identify(problem, meas)                          # the calibrated parameters fit.p
    res = oc.compensate(problem, fit.p, q_program)            # joint targets (n, d) [rad]
    res = oc.compensate(problem, fit.p, poses, seeds=q_seed)  # pose targets (n, 7): x, y, z, qw, qx, qy, qz
    res.q                                                     # compensated joints, NaN where a target failed

The controller keeps its nominal model; every target is replaced by the joints ``q'`` at which the
*calibrated* model reaches the pose the program meant:

- **joint targets** ``q`` (the program's points as the nominal controller reaches them): ``q'`` with
  ``FK_calibrated(q') = FK_nominal(q)``;
- **pose targets** (position [m] and unit quaternion ``qw, qx, qy, qz`` in the problem's base frame):
  first the nominal inverse kinematics from a seed (the ``seeds`` given, else a default seed and a few
  deterministic restarts), i.e. the joints the nominal controller would use, then as for joint targets.

Poses are those of the model's end-effector frame (the tool frame: the reflector for a tracker problem).

The frame of the targets
------------------------
``frame="base"`` (the default): the robot's own base frame, the controller's, in which a robot program's
targets are given. For a problem with a tracker frame (``ur5e``, ``ur5_cell``: the chain starts at the
tracker, ``B(p)`` the tracker-to-base transform), each side's own tracker-to-base transform is removed:
``B(p_cal)⁻¹ FK_cal(q') = B(p_nom)⁻¹ FK_nom(q)``, so that where the tracker stood during the calibration
changes nothing. ``frame="measurement"`` matches ``FK_cal(q') = FK_nom(q)`` in the tracker (measurement)
frame with its nominal placement instead (pose targets given in that frame): the compensated robot then also
"corrects" the tracker's placement, which is right only when the program's targets were themselves
measured in that frame (a fixture located with the tracker). Without a tracker frame the two are the same.

The gauge: which base frame is "calibrated". A tracker sees the tool in its own frame only, so the base
frame's error parameters and the first joint's cannot all be told apart: a rotation about joint 1's axis
(its zero offset) and a shift along it (d1) move the tool exactly as the same rotation and shift of the
tracker-to-base transform do. Identification therefore keeps one of each pair at its nominal value (the
identified parameter subset: ``ur5e`` identifies ``base_rz``, ``base_z`` and keeps ``theta1``, ``d1``): the
calibrated base frame is the one in which joint 1's zero and d1 are exactly nominal. For a user: a real
zero offset of joint 1 or a height error of the first link is attributed to the tracker's placement and
*not* compensated in the base frame; everything the arm's other parameters and the tool explain is.
Targets taught or measured in the cell (relative to the tracker's frame) do not have that blind spot:
compensate them with ``frame="measurement"``.

The task (what is matched)
--------------------------
- **6 joints or more**: the full pose, position [m] and orientation [rad], 6 equations; a redundant arm
  (7 joints) takes the minimal-norm joint correction.
- **fewer than 6 joints**: the position only (the orientation of such an arm cannot be set independently),
  with the minimal-norm joint correction; the orientation follows.
- **Position-only calibrations** (measurement ``position``, a tracker with one reflector): the tool's
  orientation parameters are not identified and keep their nominal values in the calibrated model. With 6
  joints or more the target orientation is the nominal one (the program's), matched in the calibrated
  model: the position is compensated to the calibration's accuracy, the orientation is kept where the
  nominal controller would have put it, and corrected only through the identified parameters that move
  both (joint offsets, link twists); orientation errors a single reflector cannot see (``tool_rx, ry,
  rz``) are not compensated. A position-only solve with the minimal-norm correction would instead tilt
  the tool by the correction's own angle: on ``ur5e`` (a truth of 2 mm and 0.05° on each pose parameter,
  500 targets inside the workspace; ``benchmarks/bench_compensate.py``) by 1.12° on average, 4.69° at
  most, where keeping the nominal orientation leaves the true tool 0.087° off (0.203° uncompensated; the
  rest is the tool's own rotation error, which one reflector cannot see).

The solver
----------
Damped Gauss–Newton (Levenberg–Marquardt) on the CasADi model with its exact Jacobian with respect to the
joints, batched over all targets (one compiled evaluation of the pose and the joint Jacobian per
iteration, :mod:`optcal._compile`), to :data:`TOL_POS` [m] and :data:`TOL_ROT` [rad]. The orientation
error is the rotation vector of ``R_target · R(q)ᵀ`` in the base frame, whose joint Jacobian is the
spatial angular Jacobian. A step is ``Jᵀ (J Jᵀ + μ I)⁻¹ e`` (minimal norm), accepted when it lowers the
error; μ shrinks after a good step and grows after a bad one.

Each target gets a status (:data:`STATUSES`): ``ok``, or a failure with a reason naming the row:
``outside_limits`` (the solution leaves a joint's limits), ``large_correction`` (a joint moves more than
``max_correction_deg`` / ``max_correction_mm``: a target near a singularity), ``singular`` (no solution
or a solution where σmin/σmax of the task Jacobian is below 1e-3), ``unreachable`` (no solution: the
closest pose found is given), and
for pose targets ``unreachable_nominal`` (the nominal model does not reach the pose from the seeds). A
failed target's joints are NaN: never a silently wrong row.
"""

from __future__ import annotations

import dataclasses
import math
import re
import weakref

import numpy as np

FRAMES = ("base", "measurement")
"""The frames a program's targets may be given in (module docstring: the robot's base frame, or the
tracker's measurement frame)."""

from . import _checks
from .errors import OptcalError
from .problem import Problem
from .results import Result
from .rotations import angular_jacobian, quaternion_to_matrix, rotation_vector
from ._files import read_csv_rows, read_csv_table, read_json, to_json
from .columns import (_fmt, _joints_from_columns, _joints_to_columns, compensated_columns, joint_columns,
                      read_configurations, read_parameter_file)
from .export import (_UR_LIMIT, _comment, _register, _urnum, is_universal_robot, urscript_linear_options,
                     urscript_options)
from .model_export import model_transforms
from .validation import _full_vector, error_summary

__all__ = ["CompensationResult", "compensate", "compensation_errors", "measured_errors", "read_targets",
           "read_params", "STATUSES", "FRAMES", "TOL_POS", "TOL_ROT", "EXPORTERS", "export_compensation",
           "register_exporter"]

TOL_POS = 1e-9
"""Convergence tolerance of the position [m]."""

TOL_ROT = 1e-9
"""Convergence tolerance of the orientation [rad]."""

MAX_ITER = 100
_QUAT_TOL = 1e-5      # |‖quaternion‖ − 1| above this is refused
_NEAR_SINGULAR = 1e-3  # σ_min / σ_max of the task Jacobian below this: singular (with or without a solution)
_N_RESTARTS = 15      # extra seeds tried for pose targets without given seeds
_MAX_STEP = 0.25      # largest joint step of one iteration [rad, m] (a trust region)

STATUSES = ("ok", "outside_limits", "large_correction", "singular", "unreachable", "unreachable_nominal")
"""Per-target status: ``ok`` or the failure (module docstring)."""

POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
"""Columns of a pose-target CSV: position [m] and unit quaternion (scalar first), in the compensation's
frame (the robot's base frame by default; the names of the measurement CSV). Joint columns (``q1_deg, …``)
in the same file are the seeds."""

_KERNELS = weakref.WeakKeyDictionary()  # KinematicModel -> compiled batch of (T, J_q)


def _kernel(model):
    """The batched ``(q, p) -> (T [4x4], J [6 x d])`` of ``model``: pose and exact joint Jacobian (position
    rows, then the spatial angular Jacobian), through the compiled map of :mod:`optcal.kinematics`."""
    kernel = _KERNELS.get(model)
    if kernel is None:
        import casadi as ca

        from .kinematics import _Batch

        q, p = model._sym_q, model._sym_p
        T = model.fk(q, p)
        J = ca.vertcat(ca.jacobian(T[:3, 3], q), angular_jacobian(T[:3, :3], q))
        f = ca.Function("fk_qjac", [q, p], [T, ca.densify(J)], ["q", "p"], ["T", "J"])
        kernel = _KERNELS[model] = _Batch(f)
    return kernel


def _errors(T, target, pose):
    """Task errors (n, 6) or (n, 3): target position − position, rotation vector of R_t Rᵀ."""
    e_pos = target[:, :3, 3] - T[:, :3, 3]
    if not pose:
        return e_pos
    e_rot = rotation_vector(target[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2))
    return np.concatenate([e_pos, e_rot], axis=1)


def _step(J, e, mu):
    """Minimal-norm damped step ``Jᵀ (J Jᵀ + μ I)⁻¹ e`` (``(JᵀJ + μ I)⁻¹ Jᵀ e`` when rows > joints)."""
    m, d = J.shape[1], J.shape[2]
    mu = np.maximum(mu, 1e-300)[:, None, None]
    if m <= d:
        return np.einsum("nmd,nm->nd", J, _solve_stack(J @ np.swapaxes(J, 1, 2) + mu * np.eye(m), e))
    return _solve_stack(np.swapaxes(J, 1, 2) @ J + mu * np.eye(d), np.einsum("nmd,nm->nd", J, e))


def _solve_stack(A, b):
    """``A⁻¹ b`` for a stack of small symmetric matrices; the pseudo-inverse where one is singular."""
    try:
        return np.linalg.solve(A, b[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        return np.einsum("nij,nj->ni", np.linalg.pinv(A, hermitian=True), b)


def _converged(e, pose):
    ok = np.linalg.norm(e[:, :3], axis=1) <= TOL_POS
    if pose:
        ok &= np.linalg.norm(e[:, 3:], axis=1) <= TOL_ROT
    return ok


def _solve(problem, p, q0, target, pose, max_iter=MAX_ITER, max_move=None):
    """Damped Gauss–Newton for every target at once.

    ``max_move`` (d,), optional: a target whose joints move further than this from ``q0`` is given up (it
    will fail its correction limit anyway). Returns ``q`` (n, d), ``e`` (n, m) the final errors,
    ``converged`` (n,), ``conditioning`` (n,) the σ_min / σ_max of the task Jacobian at the final iterate,
    and the iterations done.
    """
    kernel = _kernel(problem.model)
    rows = slice(0, 6 if pose else 3)
    q = np.array(q0, dtype=float)
    T, J = kernel(q, p)
    J = J[:, rows]
    e = _errors(T, target, pose)
    cost = np.einsum("nm,nm->n", e, e)
    done = _converged(e, pose)
    stalled = np.zeros(len(q), dtype=bool)
    lam = np.full(len(q), 1e-6)
    nit = 0
    with np.errstate(invalid="ignore", over="ignore"):
        for nit in range(1, max_iter + 1):
            idx = np.flatnonzero(~done & ~stalled)
            if idx.size == 0:
                nit -= 1
                break
            Ja = J[idx]
            scale = np.einsum("nmd,nmd->n", Ja, Ja) / Ja.shape[1] + 1e-300
            dq = _step(Ja, e[idx], lam[idx] * scale)
            norm = np.linalg.norm(dq, axis=1)
            dq *= np.minimum(1.0, _MAX_STEP / np.maximum(norm, 1e-300))[:, None]  # stay on the seed's branch
            q_try = q[idx] + dq
            finite = np.all(np.isfinite(q_try), axis=1)
            q_try[~finite] = q[idx][~finite]
            T_t, J_t = kernel(q_try, p)
            e_t = _errors(T_t, target[idx], pose)
            cost_t = np.einsum("nm,nm->n", e_t, e_t)
            good = finite & np.isfinite(cost_t) & ((cost_t < cost[idx]) | _converged(e_t, pose))
            acc = idx[good]
            q[acc], J[acc], e[acc], cost[acc] = q_try[good], J_t[good][:, rows], e_t[good], cost_t[good]
            lam[acc] = np.maximum(lam[acc] * 0.1, 1e-15)
            rej = idx[~good]
            lam[rej] *= 10.0
            done[acc] = _converged(e[acc], pose)
            small = np.linalg.norm(dq, axis=1) <= 1e-15 * (1.0 + np.linalg.norm(q[idx], axis=1))
            stalled[idx[small & ~done[idx]]] = True
            stalled[rej[lam[rej] > 1e10]] = True
            if max_move is not None:
                stalled[acc[np.any(np.abs(q[acc] - q0[acc]) > max_move, axis=1) & ~done[acc]]] = True
    s = np.linalg.svd(J, compute_uv=False) if len(q) else np.zeros((0, 1))
    cond = s[:, -1] / np.maximum(s[:, 0], 1e-300) if s.size else np.zeros(0)
    return q, e, done, cond, nit


def _targets_as_transforms(targets):
    """Pose targets (n, 7) ``x, y, z, qw, qx, qy, qz`` or (n, 4, 4) as transforms; OptcalError if not unit."""
    X = np.asarray(targets, dtype=float)
    if X.ndim == 3 and X.shape[1:] == (4, 4):
        if not np.all(np.isfinite(X)):
            raise OptcalError(f"pose target {_first(~np.isfinite(X).all(axis=(1, 2)))} is not finite")
        R = X[:, :3, :3]
        err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
        bad = (err > 1e-9) | (np.linalg.det(R) < 0)
        if bad.any():
            raise OptcalError(f"pose target {_first(bad)}: the rotation is not a rotation matrix (RRᵀ ≠ I)")
        bottom = np.any(X[:, 3] != (0.0, 0.0, 0.0, 1.0), axis=1)
        if bottom.any():
            raise OptcalError(f"pose target {_first(bottom)}: the last row of a transform must be 0, 0, 0, 1")
        return X
    if X.ndim != 2 or X.shape[1] != 7:
        raise OptcalError(f"pose targets must have 7 values each (x, y, z [m], qw, qx, qy, qz), got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise OptcalError(f"pose target {_first(~np.isfinite(X).all(axis=1))} is not finite")
    norm = np.linalg.norm(X[:, 3:], axis=1)
    bad = np.abs(norm - 1.0) > _QUAT_TOL
    if bad.any():
        k = _first(bad)
        raise OptcalError(f"pose target {k}: the quaternion (qw, qx, qy, qz) has norm {norm[k - 1]:.9g}, not 1 "
                          f"(within {_QUAT_TOL:g})")
    T = np.tile(np.eye(4), (len(X), 1, 1))
    T[:, :3, :3] = quaternion_to_matrix(X[:, 3:])
    T[:, :3, 3] = X[:, :3]
    return T


def _first(mask):
    """1-based index of the first True entry."""
    return int(np.flatnonzero(mask)[0]) + 1


@dataclasses.dataclass(kw_only=True, repr=False)
class CompensationResult(Result):
    """Result of :func:`compensate`.

    Attributes
    ----------
    problem, measurement : str
    kind : {"joints", "poses"}
        What the targets were.
    frame : {"base", "measurement"}
        The frame of the targets and of ``intended`` (module docstring).
    task : {"pose", "position"}
        What was matched (module docstring).
    orientation : str
        What the compensation assumes about the tool's orientation, in words.
    intended : ndarray, shape (n, 4, 4)
        The pose each target means, in ``frame``: ``FK_nominal(q_program)`` (with the nominal
        tracker-to-base transform removed in the base frame), or the pose target itself.
    q_program : ndarray, shape (n, d)
        The program's joints: the joint targets, or the nominal inverse kinematics of the pose targets
        (NaN where the nominal model does not reach the pose) [rad, m].
    q : ndarray, shape (n, d)
        The compensated joints [rad, m]; NaN where the target failed.
    correction : ndarray, shape (n, d)
        ``q − q_program`` [rad, m]; NaN where the target failed.
    residual_pos : ndarray, shape (n,)
        Position error of the calibrated model at the final iterate against the intended position [m].
    residual_rot : ndarray, shape (n,)
        Orientation error likewise [rad] (NaN for the ``position`` task).
    target_status : list of str
        One of :data:`STATUSES` per target.
    reasons : list of str
        Per target: "" for ``ok``, else why it failed (one line).
    labels : list of str
        How each target is named in messages (``target 3`` or ``target 3 (line 4)``).
    """

    problem: str
    measurement: str
    kind: str
    frame: str
    task: str
    orientation: str
    intended: np.ndarray
    q_program: np.ndarray
    q: np.ndarray
    correction: np.ndarray
    residual_pos: np.ndarray
    residual_rot: np.ndarray
    target_status: list
    reasons: list
    labels: list

    def __repr__(self):
        return f"CompensationResult(n={self.n}, failed={self.n_failed}, max residual {self.residual_pos.max():.3g} m)"

    @property
    def n(self):
        return int(self.q.shape[0])

    @property
    def ok(self):
        """Boolean mask of the compensated targets, shape (n,)."""
        return np.array([s == "ok" for s in self.target_status], dtype=bool)

    @property
    def n_failed(self):
        return int(self.n - self.ok.sum())

    def failures(self, limit=None):
        """``[(label, status, reason), …]`` of the failed targets (the first ``limit``)."""
        out = [(lab, s, r) for lab, s, r in zip(self.labels, self.target_status, self.reasons) if s != "ok"]
        return out if limit is None else out[:limit]

    def failure_line(self, limit=3):
        """One line naming the first failures (for an error message)."""
        shown = "; ".join(f"{lab}: {s}: {r}" for lab, s, r in self.failures(limit))
        more = f"; and {self.n_failed - limit} more" if self.n_failed > limit else ""
        return f"{self.n_failed} of {self.n} targets cannot be compensated: {shown}{more}"


def _base(problem, p):
    """The tracker-to-base transform (4, 4) of the full parameter vector ``p`` (identity without a
    tracker frame)."""
    if problem.robot.base is None:
        return np.eye(4)

    return model_transforms(problem, p)["base"]


def _inverse(T):
    """Inverse of a rigid transform (4, 4)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _in_frame(problem, T, p, frame):
    """Poses ``T`` (n, 4, 4) of the model's frame (the tracker's with a tracker frame) in ``frame``: the
    base frame removes the tracker-to-base transform of ``p``."""
    return T if frame == "measurement" else _inverse(_base(problem, p)) @ T


def _orientation_note(problem, task):
    if task == "position":
        return (f"position only: a {problem.n_joints}-joint arm cannot set its orientation independently; the joint "
                "correction is the smallest that moves the end-effector point, the orientation follows it")
    if problem.measurement == "position":
        return ("nominal orientation kept: a position-only calibration does not identify the tool's orientation; the "
                "target orientation (the program's nominal one) is matched in the calibrated model, so orientation "
                "errors a single reflector cannot see are not compensated")
    return "full pose compensated (position and orientation)"


def compensate(problem: Problem, p_calibrated, targets, *, kind=None, frame="base", seeds=None, p_nominal=None,
               max_correction_deg=10.0, max_correction_mm=10.0, labels=None, max_iter=MAX_ITER):
    """Compensate a robot program's targets for the calibrated model (module docstring).

    Parameters
    ----------
    problem : Problem
    p_calibrated : array-like, shape (n_all,), or IdentificationResult
        The calibrated full parameter vector.
    targets : array-like
        Joint targets, shape (n, d) [rad, m], inside the joint limits; or pose targets in ``frame``,
        shape (n, 7) ``x, y, z [m], qw, qx, qy, qz`` (unit quaternion) or (n, 4, 4) transforms.
    kind : {"joints", "poses"}, optional
        What ``targets`` holds (default: from its shape; needed for a 7-joint robot's (n, 7) array).
    frame : {"base", "measurement"}
        Where the targets' poses are matched (module docstring): the robot's base frame (default: each
        model's own tracker-to-base transform removed) or the tracker's measurement frame.
    seeds : array-like, shape (d,) or (n, d), optional
        Pose targets: the configuration(s) the nominal inverse kinematics starts from (the program's
        branch). Default: the middle of the joint ranges, nudged off its singularities, then up to
        15 deterministic restarts for the poses it does not reach.
    p_nominal : array-like, shape (n_all,), optional
        The controller's model (default: the problem's nominal parameters).
    max_correction_deg, max_correction_mm : float
        A correction larger than this on a revolute [deg] or prismatic [mm] joint fails the target
        (``large_correction``: a target close to a singularity, where the small calibration changes call for
        large joint motions).
    labels : sequence of str, optional
        How to name each target in messages (default ``target k``).
    max_iter : int

    Returns
    -------
    CompensationResult
        ``success`` is False when any target failed (``status`` -3, the failures in ``message``); the
        failed targets' joints are NaN.

    Raises
    ------
    OptcalError
        Bad input: parameter vectors of the wrong size, joint targets or seeds outside the limits, non-unit
        quaternions, non-finite values.
    """
    if not isinstance(problem, Problem):
        raise OptcalError(f"expected an optcal.Problem, got {type(problem).__name__}")
    model = problem.model
    p_cal = _full_vector(problem, p_calibrated, "the calibrated parameters")
    p_nom = model.nominal if p_nominal is None else _full_vector(problem, p_nominal, "the nominal parameters")
    frame = _checks.choice(frame, FRAMES, "frame")
    max_dq_rad = math.radians(_checks.positive(max_correction_deg, "max_correction_deg"))
    max_dq_m = _checks.positive(max_correction_mm, "max_correction_mm") * 1e-3
    max_iter = _checks.whole(max_iter, "max_iter", minimum=1, maximum=10_000)
    d = problem.n_joints
    task = "pose" if d >= 6 else "position"
    pose = task == "pose"
    try:
        X = np.asarray(targets, dtype=float)
    except (TypeError, ValueError):
        raise OptcalError(f"targets must be a numeric array, got {type(targets).__name__}") from None
    kind = _kind(X, d, kind)
    if kind == "joints":
        if seeds is not None:
            raise OptcalError("seeds go with pose targets: joint targets are their own seeds")
        Q = problem.check_configurations(X, what="target")
        if len(Q) == 0:
            raise OptcalError("no targets")
        intended = _in_frame(problem, model.fk_batch(Q, p_nom), p_nom, frame)
        status = np.array(["ok"] * len(Q), dtype=object)
        reasons = [""] * len(Q)
    else:
        kind = "poses"
        intended = _targets_as_transforms(X)
        if len(intended) == 0:
            raise OptcalError("no targets")
        goal_nom = intended if frame == "measurement" else _base(problem, p_nom) @ intended
        Q, status, reasons = _nominal_ik(problem, p_nom, goal_nom, seeds, pose, max_iter)
    # what the calibrated model must reach, in its own tracker frame
    goal = intended if frame == "measurement" else _base(problem, p_cal) @ intended
    n = len(goal)
    labels = [f"target {k}" for k in range(1, n + 1)] if labels is None else [str(s) for s in labels]
    if len(labels) != n:
        raise OptcalError(f"{len(labels)} labels for {n} targets")
    reach = status == "ok"
    q = np.full((n, d), np.nan)
    e = np.full((n, 6 if pose else 3), np.nan)
    nit = 0
    if reach.any():
        prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
        limit = np.where(prismatic, max_dq_m, max_dq_rad)
        q_r, e_r, conv, cond, nit = _solve(problem, p_cal, Q[reach], goal[reach], pose, max_iter, 2 * limit)
        q[reach], e[reach] = q_r, e_r
        idx = np.flatnonzero(reach)
        for k, i in enumerate(idx):
            if not conv[k]:
                status[i], reasons[i] = _why_not(e_r[k], cond[k], pose)
                far = np.abs(q_r[k] - Q[i]) > 2 * limit
                if far.any():
                    j = int(np.flatnonzero(far)[0])
                    status[i] = "large_correction"
                    reasons[i] = (f"no solution within {2 * max_correction_deg:g}° / {2 * max_correction_mm:g} mm of "
                                  f"the program's joints (the search moved q{j + 1} beyond it; σmin/σmax "
                                  f"{cond[k]:.2g}): "
                                  "near a singularity")
            elif cond[k] < _NEAR_SINGULAR:
                status[i] = "singular"
                reasons[i] = (f"the solution is at a singularity (σmin/σmax of the task Jacobian {cond[k]:.2g}, "
                              "below "
                              f"{_NEAR_SINGULAR:g}): the correction is ill-determined")
    # limits and the size of the correction, for the converged ones
    lims = problem.robot.limits
    prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
    dq = q - Q
    for i in np.flatnonzero(status == "ok"):
        out = (q[i] < lims[:, 0] - 1e-9) | (q[i] > lims[:, 1] + 1e-9)
        if out.any():
            j = int(np.flatnonzero(out)[0])
            status[i], reasons[i] = "outside_limits", _limit_reason(problem, j, q[i, j], lims[j])
            continue
        big = np.abs(dq[i]) > np.where(prismatic, max_dq_m, max_dq_rad)
        if big.any():
            j = int(np.argmax(np.abs(dq[i]) / np.where(prismatic, max_dq_m, max_dq_rad)))
            size = f"{dq[i, j] * 1e3:+.4g} mm" if prismatic[j] else f"{math.degrees(dq[i, j]):+.4g}°"
            limit = f"{max_correction_mm:g} mm" if prismatic[j] else f"{max_correction_deg:g}°"
            status[i] = "large_correction"
            reasons[i] = (f"joint q{j + 1} would move {size}, more than {limit} (near a singularity; raise "
                          "max_correction if intended)")
    failed = status != "ok"
    q[failed] = np.nan
    dq[failed] = np.nan
    res_pos = np.linalg.norm(e[:, :3], axis=1)
    res_rot = np.linalg.norm(e[:, 3:], axis=1) if pose else np.full(n, np.nan)
    result = CompensationResult(
        success=not failed.any(), status=-3 if failed.any() else 0, nit=nit, message="", problem=problem.name,
        measurement=problem.measurement, kind=kind, frame=frame, task=task,
        orientation=_orientation_note(problem, task), intended=intended, q_program=Q, q=q, correction=dq,
        residual_pos=res_pos, residual_rot=res_rot,
        target_status=[str(s) for s in status], reasons=list(reasons), labels=labels)
    if failed.any():
        result.message = result.failure_line()
    else:
        worst = f"{res_pos.max():.2g} m" + (f", {res_rot.max():.2g} rad" if pose else "")
        result.message = f"{n} targets compensated (largest residual {worst})"
    return result


def _kind(X, d, kind):
    """``"joints"`` or ``"poses"``: as given, else from the shape of the targets."""
    if kind is not None:
        return _checks.choice(kind, ("joints", "poses"), "kind")
    if X.ndim == 3:
        return "poses"
    if X.ndim == 2 and X.shape[1] == 7 and d == 7:
        raise OptcalError("targets of 7 values each are joint targets or poses for a 7-joint robot: give kind='joints' "
                          "or kind='poses'")
    if X.ndim == 2 and X.shape[1] == 7:
        return "poses"
    return "joints"


def _why_not(e, cond, pose):
    pos_mm = float(np.linalg.norm(e[:3])) * 1e3
    rot = f", {math.degrees(float(np.linalg.norm(e[3:]))):.3g}° in orientation" if pose else ""
    if not np.all(np.isfinite(e)):
        return "unreachable", "the model's pose is not finite there"
    if cond < _NEAR_SINGULAR:
        return "singular", (f"no solution, the task Jacobian is (nearly) singular (σmin/σmax = {cond:.2g}); the "
                            "closest pose found is "
                            f"{pos_mm:.3g} mm{rot} away")
    return "unreachable", f"the closest pose found is {pos_mm:.3g} mm{rot} away"


def _limit_reason(problem, j, value, lim):
    if problem.robot.joints[j].kind == "revolute":
        v, lo, hi = np.degrees([value, lim[0], lim[1]])
        turn = value - math.copysign(2 * math.pi, value)
        hint = (f" (the same pose at {math.degrees(turn):.6g}° is a full turn away: widen the problem's limits to the "
                "controller's if the program may turn it)") if lim[0] <= turn <= lim[1] else ""
        return f"the solution has joint q{j + 1} = {v:.6g}°, outside its limits [{lo:.6g}°, {hi:.6g}°]{hint}"
    return f"the solution has joint q{j + 1} = {value:.6g} m, outside its limits [{lim[0]:.6g} m, {lim[1]:.6g} m]"


def _default_seeds(problem):
    """The middle of the joint ranges (nudged by 10 % of each range off the straight-arm / aligned-wrist
    singularities of the middle), then 15 deterministic configurations within the limits."""
    lims = problem.robot.limits
    mid = 0.5 * (lims[:, 0] + lims[:, 1])
    width = lims[:, 1] - lims[:, 0]
    first = mid + 0.1 * width * np.where(np.arange(problem.n_joints) % 2 == 0, 1.0, -1.0)
    gen = np.random.default_rng(0)
    rest = lims[:, 0] + width * (0.1 + 0.8 * gen.random((_N_RESTARTS, problem.n_joints)))
    return np.vstack([first, rest])


def _nominal_ik(problem, p_nom, goal, seeds, pose, max_iter):
    """The nominal model's inverse kinematics of the pose targets: joints (n, d), status, reasons."""
    n, d = len(goal), problem.n_joints
    lims = problem.robot.limits
    if seeds is not None:
        S = np.asarray(seeds, dtype=float)
        S = np.tile(S, (n, 1)) if S.ndim == 1 else S
        if S.shape != (n, d):
            raise OptcalError(f"seeds must be one configuration ({d} values) or one per target ({n}, {d}), got "
                              f"shape {np.shape(seeds)}")
        tries = [problem.check_configurations(S, what="seed")]
    else:
        tries = [np.tile(s, (n, 1)) for s in _default_seeds(problem)]
    Q = np.full((n, d), np.nan)
    found = np.zeros(n, dtype=bool)
    last_e = np.full((n, 6 if pose else 3), np.nan)
    cond = np.ones(n)
    for S in tries:
        todo = np.flatnonzero(~found)
        if todo.size == 0:
            break
        q, e, conv, c, _ = _solve(problem, p_nom, S[todo], goal[todo], pose, max_iter)
        inside = np.all((q >= lims[:, 0] - 1e-9) & (q <= lims[:, 1] + 1e-9), axis=1)
        ok = conv & inside
        Q[todo[ok]] = q[ok]
        found[todo[ok]] = True
        last_e[todo[~ok]], cond[todo[~ok]] = e[~ok], c[~ok]
    status = np.array(["ok"] * n, dtype=object)
    reasons = [""] * n
    where = "from the given seed" if seeds is not None else f"from {len(tries)} seeds"
    for i in np.flatnonzero(~found):
        status[i] = "unreachable_nominal"
        pos_mm = float(np.linalg.norm(last_e[i, :3])) * 1e3
        reasons[i] = (f"the nominal model does not reach this pose within the joint limits {where} (closest "
                      f"{pos_mm:.3g} mm away); give a seed configuration near the program's")
    return Q, status, reasons


# --- validation in simulation ------------------------------------------------------------------------

def compensation_errors(problem: Problem, result: CompensationResult, p_calibrated, truth):
    """The true robot's error at the program's targets, uncompensated and compensated (simulation).

    For every compensated target, in the result's frame (:attr:`CompensationResult.frame`; in the base
    frame the *true* tracker-to-base transform is removed from the true robot's pose, the calibrated one
    from the calibrated model's): the intended pose (:attr:`CompensationResult.intended`), the true
    robot's pose at the program's joints (``uncompensated``) and at the compensated joints
    (``compensated``), and the calibrated model's own error there (``model``: true against calibrated at
    the compensated joints, the after-calibration model error that compensation cannot beat).

    Returns
    -------
    dict
        ``n``, ``frame`` and, for each of ``uncompensated``, ``compensated``, ``model``: ``position_mm`` and
        ``rotation_deg``, each :func:`optcal.validation.error_summary` (mean, rms, p95, max), and the
        per-target position errors ``*_position_mm`` arrays (NaN-free, compensated targets only).
    """
    model = problem.model
    p_cal = _full_vector(problem, p_calibrated, "the calibrated parameters")
    p_true = _full_vector(problem, truth, "the true parameters")
    ok = result.ok
    if not ok.any():
        raise OptcalError("no compensated target to validate")
    Q0, Q1 = result.q_program[ok], result.q[ok]
    goal = result.intended[ok]
    frame = result.frame
    T0 = _in_frame(problem, model.fk_batch(Q0, p_true), p_true, frame)
    T1 = _in_frame(problem, model.fk_batch(Q1, p_true), p_true, frame)
    Tc = _in_frame(problem, model.fk_batch(Q1, p_cal), p_cal, frame)
    out = {"n": int(ok.sum()), "frame": _frame_words(problem, frame)}
    for name, A, B in (("uncompensated", T0, goal), ("compensated", T1, goal), ("model", T1, Tc)):
        _summarise(out, name, A[:, :3, 3], B, rotation=A[:, :3, :3])
    return out


def _frame_words(problem, frame):
    if problem.robot.base is None:
        return "the robot's base frame (the problem has no tracker frame)"
    if frame == "base":
        return "the robot's base frame (each model's tracker-to-base transform removed)"
    return "the tracker's measurement frame (nominal placement)"


def _summarise(out, name, pos, goal, rotation=None):
    """``out[name]`` = error summaries of positions (n, 3) [m] (and rotations) against ``goal`` (n, 4, 4)."""
    e_pos = np.linalg.norm(pos - goal[:, :3, 3], axis=1) * 1e3
    out[name] = {"position_mm": error_summary(e_pos)}
    if rotation is not None:
        rv = rotation_vector(rotation @ np.swapaxes(goal[:, :3, :3], 1, 2))
        out[name]["rotation_deg"] = error_summary(np.degrees(np.linalg.norm(rv, axis=1)))
    out[f"{name}_position_mm"] = e_pos


MATCH_DEG = 0.01
"""A measured row's joints must lie within this [deg] of the program's (1e-6 m for a prismatic joint): the
rows are the program's targets, in order."""


def measured_errors(problem: Problem, result: CompensationResult, p_calibrated, compensated=None, program=None):
    """The robot's measured error at the program's targets, with real measurements .

    The user runs the compensated program (and, to compare, the original one) on the robot and measures
    the reached poses with the instrument: :class:`optcal.measurements.Measurements` (``optcal measure``'s
    CSV), one row per target (or per compensated target: the program without its failed targets), in the
    program's order, each row's joints those of the program run (the compensated joints, resp. the
    program's, within :data:`MATCH_DEG`). Only the compensated targets are compared. The measurements are
    in the tracker's frame; in the base frame they are taken into the robot's base frame through the
    *calibrated* tracker-to-base transform (the only estimate of it), in the measurement frame they are
    compared as they are. Orientation is compared when the measurements have it.

    Returns
    -------
    dict
        ``n``, ``frame`` and ``compensated`` and/or ``uncompensated``: ``position_mm`` (and
        ``rotation_deg``), each :func:`optcal.validation.error_summary`, plus ``*_position_mm`` arrays.
    """
    if compensated is None and program is None:
        raise OptcalError("give the measurements of the compensated program, of the original one, or both")
    p_cal = _full_vector(problem, p_calibrated, "the calibrated parameters")
    ok = result.ok
    if not ok.any():
        raise OptcalError("no compensated target to compare")
    out = {"n": int(ok.sum()), "frame": _frame_words(problem, result.frame)}
    B_inv = _inverse(_base(problem, p_cal)) if result.frame == "base" else np.eye(4)
    for name, meas, Q, what in (("compensated", compensated, result.q, "the compensated program's"),
                                ("uncompensated", program, result.q_program, "the original program's")):
        if meas is None:
            continue
        if len(meas) == result.n:
            rows = np.flatnonzero(ok)       # a row per target: the failed targets' rows are skipped
        elif len(meas) == int(ok.sum()):
            rows = np.arange(len(meas))     # a row per compensated target (the program without its failures)
        else:
            raise OptcalError(f"{len(meas)} measured rows for {what} {result.n} targets ({int(ok.sum())} "
                              "compensated): one row per target, or per compensated target, in order")
        prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
        tol = np.where(prismatic, 1e-4 * MATCH_DEG, math.radians(MATCH_DEG))
        far = np.any(np.abs(meas.q[rows] - Q[ok]) > tol, axis=1)
        if far.any():
            i = int(np.flatnonzero(far)[0])
            k = int(np.flatnonzero(ok)[i])
            raise OptcalError(f"measured row {rows[i] + 1}: its joints are not {what} {result.labels[k]} (more "
                              f"than {MATCH_DEG:g}° apart): measure the program's targets in order")
        pos = meas.position[rows] @ B_inv[:3, :3].T + B_inv[:3, 3]
        rot = None if meas.rotation is None else B_inv[:3, :3] @ meas.rotation[rows]
        _summarise(out, name, pos, result.intended[ok], rotation=rot)
    return out


# --- files ---------------------------------------------------------------------------------------------

def read_params(path, problem: Problem):
    """The calibrated full parameter vector from params.json (:func:`optcal.io.read_parameter_file`),
    refused when it identifies parameters the problem does not declare (another measurement model) or when
    its ``nominal`` values are not the problem's: parameters identified on another model; a file must name
    its problem (``"problem"``)."""
    p = read_parameter_file(path, problem, what="params", require_problem=True)
    data = read_json(path, "params")
    given = data.get("parameters") if isinstance(data, dict) else None
    extra = [name for name in (given or {}) if name not in problem.parameters]
    if extra:
        shown = ", ".join(extra[:6]) + (", ..." if len(extra) > 6 else "")
        raise OptcalError(f"{path}: identifies {shown}, which problem {problem.name!r} ({problem.measurement} "
                          f"measurement) does not declare: parameters of another model (another --measurement?)")
    nominal = data.get("nominal") if isinstance(data, dict) else None
    if isinstance(nominal, dict):
        names = problem.robot.parameter_names
        ref = problem.robot.nominal
        for name, value in nominal.items():
            if name not in names or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            mine = float(ref[names.index(name)])
            if not abs(float(value) - mine) <= 1e-9 * max(1.0, abs(mine)):
                raise OptcalError(f"{path}: identified on another model of {problem.name!r}: nominal {name} is "
                                  f"{float(value):.12g} in the file, {mine:.12g} in the problem")
    return p


def read_targets(path, problem: Problem):
    """Targets from a file: ``(kind, targets, seeds, labels)``.

    A CSV whose header has ``x`` holds pose targets (:data:`POSE_COLUMNS`; the joint columns ``q1_deg,
    …``, if all present, are the seeds); any other CSV or a design JSON holds joint targets
    (:func:`optcal.io.read_configurations`: degrees, inside the limits). Labels name the file's line.
    """
    from pathlib import Path

    path = Path(path)
    if path.suffix.lower() != ".json":
        rows = read_csv_rows(path, "targets")
        header = [c.strip() for c in rows[0][1]] if rows else []
        if "x" in header:
            joints = joint_columns(problem)
            has_seeds = any(c in header for c in joints)
            columns = list(POSE_COLUMNS) + (joints if has_seeds else [])
            values, lines = read_csv_table(path, columns, optional=("target", "step"), what="target")
            labels = [f"target {k} (line {line})" for k, line in enumerate(lines, 1)]
            X = values[:, :7]
            norm = np.linalg.norm(X[:, 3:], axis=1)
            bad = np.abs(norm - 1.0) > _QUAT_TOL
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise OptcalError(f"{path}: line {lines[k]}: the quaternion (qw, qx, qy, qz) has norm {norm[k]:.9g}, "
                                  f"not 1 (within {_QUAT_TOL:g})")
            seeds = None
            if has_seeds:
                seeds = problem.check_configurations(_joints_from_columns(problem, values[:, 7:]),
                                                     what=f"{path}: seed configuration")
            return "poses", X, seeds, labels
        Q = read_configurations(path, problem)
        lines = [line for line, _ in rows[1:]]
        return "joints", Q, None, [f"target {k} (line {line})" for k, line in enumerate(lines, 1)]
    Q = read_configurations(path, problem)
    return "joints", Q, None, [f"target {k}" for k in range(1, len(Q) + 1)]


# --- exporters -----------------------------------------------------------------------------------------

def compensation_csv(problem, result, **_):
    """CSV: ``target, status``, compensated joints (``q1_deg, …``), corrections (``dq1_deg, …``; ``_mm`` for a
    prismatic joint), ``residual_mm``, ``residual_deg``, ``reason``. Failed targets have empty joints. The file
    is a configuration CSV too (:func:`optcal.io.read_configurations` skips the extra columns): ``optcal plan
    --design compensated.csv``."""
    cols = joint_columns(problem)
    dcols = list(compensated_columns(problem)[2:2 + len(cols)])
    prismatic = np.array([j.kind == "prismatic" for j in problem.robot.joints])
    head = ["target", "status"] + cols + dcols + ["residual_mm", "residual_deg", "reason"]
    lines = [",".join(head)]
    qv = _joints_to_columns(problem, np.nan_to_num(result.q))
    dv = np.where(prismatic, 1e3 * np.nan_to_num(result.correction), np.degrees(np.nan_to_num(result.correction)))
    for k, (ok, s) in enumerate(zip(result.ok, result.target_status)):
        joints = [_fmt(v) for v in qv[k]] + [_fmt(v) for v in dv[k]] if ok else [""] * (2 * len(cols))
        rot = "" if math.isnan(result.residual_rot[k]) else f"{math.degrees(result.residual_rot[k]):.3g}"
        pos = "" if math.isnan(result.residual_pos[k]) else f"{1e3 * result.residual_pos[k]:.3g}"
        reason = '"' + result.reasons[k].replace('"', "'") + '"' if result.reasons[k] else ""
        lines.append(",".join([str(k + 1), s] + joints + [pos, rot, reason]))
    return "\n".join(lines) + "\n"


def compensation_dict(problem, result, truth_errors=None, measured=None):
    """The JSON document: problem, task, orientation assumption, per-target joints (deg), corrections,
    residuals, statuses, and with a truth the validation errors."""
    from . import __version__

    deg = lambda a: [None if not np.isfinite(v) else float(v) for v in _joints_to_columns(problem, a)]  # noqa: E731
    data = {"problem": problem.name, "measurement": result.measurement, "kind": result.kind, "frame": result.frame,
            "task": result.task,
            "orientation": result.orientation, "n": result.n, "n_failed": result.n_failed,
            "success": result.success, "message": result.message, "joint_names": list(problem.joint_names),
            "units": "joints in degrees (metres for prismatic joints); residual_pos_m [m], residual_rot_rad [rad]",
            "tolerance": {"position_m": TOL_POS, "rotation_rad": TOL_ROT},
            "targets": [{"target": k + 1, "label": result.labels[k], "status": result.target_status[k],
                         "reason": result.reasons[k], "q_program_deg": deg(result.q_program[k]),
                         "q_deg": deg(result.q[k]), "correction_deg": deg(result.correction[k]),
                         "residual_pos_m": _number(result.residual_pos[k]),
                         "residual_rot_rad": _number(result.residual_rot[k])}
                        for k in range(result.n)],
            "optcal_version": __version__}
    if truth_errors is not None:
        data["validation"] = {k: v for k, v in truth_errors.items() if not k.endswith("_position_mm")}
    if measured is not None:
        data["measured"] = {k: v for k, v in measured.items() if not k.endswith("_position_mm")}
    return data


def _number(value):
    return None if math.isnan(value) else float(value)


def compensation_json(problem, result, truth_errors=None, measured=None, **_):
    return to_json(compensation_dict(problem, result, truth_errors, measured))


MOVEL_DEFAULTS = {"speed": 0.05, "acceleration": 0.5}
"""URScript ``movel`` defaults: tool speed 0.05 m/s and acceleration 0.5 m/s² (slow)."""


def compensation_urscript(problem, result, *, move="movej", speed=None, acceleration=None, name="optcal_compensated",
                          **_):
    """A URScript program visiting the compensated targets in order with ``movej`` (joint angles [rad]) or
    ``movel`` (the compensated pose ``p[x, y, z, rx, ry, rz]`` as the *nominal* controller computes it at
    the compensated joints, in the robot's base frame: the problem's nominal base frame removed, the TCP
    being the problem's tool frame, which must be the controller's active TCP).

    Refused when any target failed (a program with a point missing is not the program), for a robot that
    is not a Universal Robots arm (:func:`optcal.export.is_universal_robot`), or for angles beyond ±360°.
    """
    if not is_universal_robot(problem):
        raise OptcalError("URScript is for Universal Robots arms (6 revolute joints, a problem or robot named "
                          "urN/urNe); "
                          f"{problem.name!r} is not")
    if result.n_failed:
        raise OptcalError(f"a URScript program needs every target: {result.failure_line()}")
    if move not in ("movej", "movel"):
        raise OptcalError(f"move must be 'movej' or 'movel', got {move!r}")
    joint = move == "movej"
    if joint:   # every robot-facing number within what the controller accepts (optcal.export.UR_BOUNDS)
        v, a, _ = urscript_options(speed, acceleration, 0.0)
    else:
        v, a = urscript_linear_options(MOVEL_DEFAULTS["speed"] if speed is None else speed,
                                       MOVEL_DEFAULTS["acceleration"] if acceleration is None else acceleration)
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", str(name)):
        raise OptcalError(f"URScript program name must be an identifier, got {name!r}")
    Q = result.q
    if np.any(np.abs(Q) > _UR_LIMIT + 1e-12):
        raise OptcalError("a compensated angle exceeds the ±360° range of a UR joint")
    lines = [f"def {name}():",
             f"  # optcal compensated program for {_comment(problem.name)}: {result.n} targets ({result.kind}), "
             f"task {result.task}",
             f"  # orientation: {_comment(result.orientation)}"]
    if joint:
        lines.append(f"  # joint angles in rad; movej a = {math.degrees(a):.6g} deg/s^2, "
                     f"v = {math.degrees(v):.6g} deg/s")
        for k, q in enumerate(Q, 1):
            lines += [f"  # target {k}", f"  movej([{', '.join(_urnum(x) for x in q)}], a={_urnum(a)}, v={_urnum(v)})"]
    else:
        T = _robot_frame_poses(problem, Q)
        rv = rotation_vector(T[:, :3, :3])
        lines.append(f"  # poses p[x, y, z, rx, ry, rz] in m and rad (robot base frame, TCP = the problem's tool "
                     f"frame); movel a = {a:g} m/s^2, v = {v:g} m/s")
        for k, (t, r) in enumerate(zip(T, rv), 1):
            pose = ", ".join(_urnum(x) for x in (*t[:3, 3], *r))
            lines += [f"  # target {k}", f"  movel(p[{pose}], a={_urnum(a)}, v={_urnum(v)})"]
    lines += ['  textmsg("optcal: compensated program finished")', "end", ""]
    return "\n".join(lines)


def _robot_frame_poses(problem, Q):
    """The nominal end-effector transforms (n, 4, 4) at ``Q`` in the robot's own base frame (the problem's
    base frame, e.g. the tracker's, removed): what the nominal controller computes."""
    if problem.robot.base is None:
        return problem.model.fk_batch(Q)
    from .kinematics import KinematicModel

    robot = dataclasses.replace(problem.robot, base=None)
    return KinematicModel(robot, measurement="position").fk_batch(Q)


EXPORTERS = {"csv": compensation_csv, "json": compensation_json, "urscript": compensation_urscript}
"""Format name → ``fn(problem, result, **options) -> str``, as :data:`optcal.export.EXPORTERS` for plans."""

SUFFIXES = {".csv": "csv", ".json": "json", ".script": "urscript", ".urscript": "urscript"}


def register_exporter(name, fn):
    """Add (or replace) a compensated-program format: ``fn(problem, result, **options)`` returns the text."""
    return _register(EXPORTERS, name, fn)


def export_compensation(problem, result, fmt, **options):
    """The text of a compensation ``result`` in format ``fmt`` (a key of :data:`EXPORTERS`)."""
    fn = EXPORTERS.get(fmt) if isinstance(fmt, str) else None
    if fn is None:
        raise OptcalError(f"unknown compensation format {fmt!r}; expected one of {', '.join(sorted(EXPORTERS))}")
    if result.problem != problem.name:
        raise OptcalError(f"the compensation was made for problem {result.problem!r}, not {problem.name!r}")
    return fn(problem, result, **options)
