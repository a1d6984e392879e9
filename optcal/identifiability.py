"""Identifiability analysis: which kinematic parameters are redundant.

The identification Jacobian is stacked at many seeded random configurations inside the joint limits,
each column is scaled to unit norm (lengths and angles have different units, so scaling first makes
the tolerance meaningful), and the rank is found by QR with column pivoting, counting the diagonal
entries of R above ``rtol · |R₁₁|``. A maximal identifiable subset is then chosen greedily in a fixed
preference order (the problem's declared parameters first, then the model order): a parameter is
kept when it raises the rank of the kept columns. That order is the deterministic tie-break: between
parameters that are redundant with each other, the earlier one stays.

Complete models. Every joint convention carries a complete error set (``mdh`` and ``dh`` five
parameters with Hayati's β, ``urdf`` six), so with a base and a tool frame the full model of any serial
arm reaches the rank of a complete, minimal model: 4R + 2P + 6 with pose measurement and 4R + 2P + 3
with position-only measurement of a point off the last joint's axis (R revolute, P prismatic joints;
the tool frame's three rotations are invisible to a position measurement). The position number was
checked numerically here on random robots of 1-4 revolute and prismatic joints and on the UR, PUMA and
Panda arms. Standard DH without β cannot represent a misalignment between parallel consecutive axes
(a UR arm's 24 DH + 12 frame parameters reach rank 28 of 30); :func:`identifiability_report` names such
axes and the β that restore the rank.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from .errors import OptcalError
from .kinematics import KinematicModel
from .rotations import angular_jacobian

__all__ = ["IdentifiabilityResult", "analyse_identifiability", "identifiability_report", "identifiable_parameters",
           "preference_order"]


@dataclass(frozen=True)
class IdentifiabilityResult:
    """Outcome of an identifiability analysis.

    Attributes
    ----------
    parameters : tuple of str      the parameters analysed
    rank : int                     numerical rank of their stacked Jacobian
    identifiable : tuple of str    a maximal identifiable subset (``rank`` names)
    redundant : tuple of str       the rest
    singular_values : ndarray      of the column-scaled stacked Jacobian, descending
    """

    parameters: tuple
    rank: int
    identifiable: tuple
    redundant: tuple
    singular_values: np.ndarray

    @property
    def count(self):
        return len(self.parameters)

    @property
    def full_rank(self):
        return self.rank == len(self.parameters)


@functools.lru_cache(maxsize=32)
def _model(robot, names, measurement):
    return KinematicModel(robot, names, measurement)


def _random_configurations(robot, n, rng):
    lims = robot.limits
    return rng.uniform(lims[:, 0], lims[:, 1], size=(n, robot.n_joints))


def _stacked_jacobian(model, q):
    """The stacked Jacobian at the nominal parameters, evaluated by interpreted CasADi.

    A few hundred configurations take well under a second this way, while compiling a 6-7 axis
    robot's complete model takes seconds; the design code, which evaluates whole pools, compiles.
    """
    f = model.jacobian.map(len(q))
    J = np.array(f(q.T, model.nominal))  # (rows, N * m): the blocks side by side
    X = J.reshape(model.n_rows, len(q), model.n_params).transpose(1, 0, 2).reshape(-1, model.n_params)
    return model.check_jacobian(X)


def _rank(A, rtol):
    if A.shape[1] == 0:
        return 0
    R = scipy.linalg.qr(A, mode="r", pivoting=True)[0]
    diag = np.abs(np.diag(R))
    return int(np.sum(diag > rtol * diag[0])) if diag[0] > 0 else 0


def analyse_identifiability(robot, parameters=None, measurement="pose", *, prefer=(), n_configurations=200,
                            rtol=1e-8, rng=0):
    """Rank and redundant parameters of ``parameters`` (default: all of the robot's).

    Parameters
    ----------
    robot : Robot
    parameters : sequence of str, optional
    measurement : {"pose", "position"}
    prefer : sequence of str
        Parameters to keep first when choosing the identifiable subset.
    n_configurations : int
        Random configurations the Jacobian is stacked over.
    rtol : float
        Relative tolerance on the pivoted-QR diagonal of the column-scaled Jacobian.
    rng : int, numpy.random.Generator or None
        Seed of the random configurations (same seed, same answer).
    """
    names = robot.parameter_names if parameters is None else tuple(parameters)
    rng = np.random.default_rng(rng)
    model = _model(robot, names, measurement)
    q = _random_configurations(robot, n_configurations, rng)
    X = _stacked_jacobian(model, q)
    norms = np.linalg.norm(X, axis=0)
    zero = norms <= 1e-12 * max(norms.max(), 1.0)
    Xs = X / np.where(zero, 1.0, norms)
    Xs[:, zero] = 0.0
    # Xs = Q·R with orthonormal Q: R has the same column dependencies and singular values, and is
    # small (m x m), so the rank tests below run on it.
    Xs = scipy.linalg.qr(Xs, mode="r")[0][: Xs.shape[1]]
    rank = _rank(Xs, rtol)
    order = [names.index(p) for p in prefer if p in names]
    order += [i for i in range(len(names)) if i not in order]
    kept = []
    for i in order:
        if zero[i]:
            continue
        if _rank(Xs[:, kept + [i]], rtol) == len(kept) + 1:
            kept.append(i)
        if len(kept) == rank:
            break
    if len(kept) != rank:  # only with an ill-chosen rtol: the greedy and the pivoted ranks disagree
        raise OptcalError(f"identifiability: pivoted QR gives rank {rank} but the greedy subset has "
                          f"{len(kept)} parameters; try another rtol")
    kept_set = set(kept)
    identifiable = tuple(names[i] for i in sorted(kept_set))
    redundant = tuple(names[i] for i in range(len(names)) if i not in kept_set)
    sigma = np.linalg.svd(Xs, compute_uv=False)
    return IdentifiabilityResult(names, rank, identifiable, redundant, sigma)


def preference_order(robot):
    """The order in which :func:`identifiable_parameters` keeps parameters (earlier wins a tie).

    Frame parameters first (base ``x, y, z, rx, ry, rz``, then tool), then the ``mdh``/``dh`` table
    parameters in joint order (each joint in its convention's order, Hayati's β left out), then the β
    in joint order, then the ``urdf`` origin perturbations in joint order (``x, y, z, rx, ry, rz``).
    So measured set-up quantities (tracker frame, reflector) and table entries are preferred, and a
    perturbation is kept only where it adds something.
    """
    frames, table, betas, perturbations = [], [], [], []
    for name in robot.parameter_names:
        if name.startswith(("base_", "tool_")):
            frames.append(name)
    for i, joint in enumerate(robot.joints, 1):
        for kind in joint.parameter_kinds:
            name = f"{kind}{i}"
            if joint.convention == "urdf":
                perturbations.append(name)
            elif kind == "beta":
                betas.append(name)
            else:
                table.append(name)
    return tuple(frames + table + betas + perturbations)


def identifiable_parameters(robot, measurement="pose", *, exclude=(), rng=0):
    """A maximal identifiable subset of the robot's parameters, in model order.

    The full model's stacked Jacobian (seeded random configurations, see
    :func:`analyse_identifiability`) is reduced greedily in :func:`preference_order`: the same robot,
    measurement and seed give the same subset, and in practice every seed does.

    Parameters
    ----------
    robot : Robot
    measurement : {"pose", "position"}
    exclude : sequence of str
        Parameters never to choose (kept at nominal).
    rng : int, numpy.random.Generator or None
        Seed of the random configurations.

    Returns
    -------
    tuple of str
    """
    exclude = set(exclude)
    unknown = sorted(exclude - set(robot.parameter_names))
    if unknown:
        raise OptcalError(f"parameter {unknown[0]!r} does not exist in robot {robot.name!r}")
    names = tuple(n for n in robot.parameter_names if n not in exclude)
    order = [n for n in preference_order(robot) if n not in exclude]
    return analyse_identifiability(robot, names, measurement, prefer=order, rng=rng).identifiable


_COMPLETE = {"pose": 6, "position": 3}
_PARALLEL_TOL = 1e-6  # rad: consecutive axes closer than this count as parallel
_CONVENTION_NAMES = {"dh": "standard DH", "mdh": "modified DH"}


def _joint_axes(robot):
    """Joint axes and tip-point velocities at q = 0, nominal parameters, in the base frame.

    Read off the model itself, so it holds for every convention: a revolute joint's axis is its angular
    velocity ``vee(dR/dq_i·Rᵀ)``, a prismatic joint's the derivative of the tip position.

    Returns
    -------
    axes : ndarray, shape (d, 3)
        Unit axis directions.
    velocity : ndarray, shape (d, 3)
        Derivative of the tip position with respect to each joint variable [m/rad or m/m].
    """
    model = _model(robot, robot.parameter_names[:1], "pose")
    q, p = model._sym_q, model._sym_p
    T = model.fk(q, p)
    R, pos = T[:3, :3], T[:3, 3]
    omega = angular_jacobian(R, q)
    dpos = ca.jacobian(pos, q)
    cols = [omega[:, i] if joint.kind == "revolute" else dpos[:, i] for i, joint in enumerate(robot.joints)]
    f = ca.Function("axes", [q, p], [ca.horzcat(*cols), dpos], ["q", "p"], ["A", "V"])
    A, V = (np.array(v) for v in f(np.zeros(robot.n_joints), robot.nominal))
    return A.T / np.linalg.norm(A.T, axis=1, keepdims=True), V.T


def _groups(pairs):
    """Consecutive parallel pairs [(2, 3), (3, 4)] -> runs [[2, 3, 4]]."""
    runs = []
    for i, j in pairs:
        if runs and runs[-1][-1] == i:
            runs[-1].append(j)
        else:
            runs.append([i, j])
    return runs


def _complete_rank(robot, measurement, full_rank):
    n_r, n_p = robot.n_revolute, robot.n_prismatic
    extra = _COMPLETE[measurement]
    value = 4 * n_r + 2 * n_p + extra
    frames = robot.base is not None and robot.tool is not None
    # A standard DH link starts by turning about the incoming z axis: after an mdh or urdf link that z
    # axis is not free (only that link's beta or nothing tilts it), so the chain is not complete there.
    stuck = [i for i in range(2, robot.n_joints + 1)
             if robot.joints[i - 1].convention == "dh" and robot.joints[i - 2].convention != "dh"]
    out = {"formula": f"4R + 2P + {extra}", "revolute": n_r, "prismatic": n_p, "rank": value,
           "applies": frames and not stuck, "reached": full_rank == value}
    if stuck:
        out["note"] = (f"standard DH joint{'s' if len(stuck) > 1 else ''} {', '.join(map(str, stuck))} follow"
                       f"{'' if len(stuck) > 1 else 's'} a joint of another convention, whose last z axis "
                       f"{'they turn' if len(stuck) > 1 else 'it turns'} about: the model is not complete there, "
                       f"so its full rank need not reach {value} (use one convention, or mdh/urdf after dh)")
    elif not frames:
        missing = " and no ".join(f"{w} frame" for w in ("base", "tool") if getattr(robot, w) is None)
        out["note"] = (f"the complete rank 4R + 2P + {extra} assumes a base and a tool frame; this robot has "
                       f"no {missing}, so its full model need not reach {value}")
    elif full_rank < value:
        out["note"] = f"the full model reaches rank {full_rank}, below the complete rank {value}"
        if measurement == "position" and robot.joints[-1].kind == "revolute":
            if np.linalg.norm(_joint_axes(robot)[1][-1]) < 1e-9:
                out["note"] += ("; the measured point lies on the last joint's axis, so that joint moves nothing a "
                                "position measurement sees: put the reflector off the axis")
    elif full_rank > value:  # cannot happen for a correct model: say so rather than hide it
        out["note"] = f"the full model's rank {full_rank} exceeds the complete rank {value}: check the tolerance"
    return out


def _parallel_axes(problem, measurement, declared, full, rng):
    """Consecutive parallel joint axes, and the Hayati β that dh/mdh joints need there."""
    robot = problem.robot
    axes = _joint_axes(robot)[0]
    pairs = [(i + 1, i + 2) for i in range(robot.n_joints - 1)
             if np.linalg.norm(np.cross(axes[i], axes[i + 1])) < _PARALLEL_TOL]
    out = {"pairs": [list(p) for p in pairs], "groups": _groups(pairs),
           "beta": [f"beta{i}" for i, _ in pairs if robot.joints[i - 1].convention in ("dh", "mdh")]}
    where = ", ".join("‖".join(str(j) for j in g) for g in _groups(pairs))
    plural = "s" if len(out["groups"]) > 1 else ""
    if not pairs:
        out["message"] = "no consecutive parallel joint axes"
        return out
    if not out["beta"]:
        out["message"] = (f"parallel axes{plural} {where}: urdf joints need no β there (their six-parameter "
                          f"error set is complete)")
        return out
    without = [n for n in robot.parameter_names if n not in out["beta"]]
    rank_without = analyse_identifiability(robot, without, measurement, rng=rng).rank
    out["rank_without_beta"] = rank_without
    out["rank_with_beta"] = full.rank
    out["lost_without_beta"] = full.rank - rank_without
    missing = [b for b in out["beta"] if b not in declared.parameters]
    offer = []
    if missing:
        both = analyse_identifiability(robot, tuple(declared.parameters) + tuple(missing), measurement,
                                       prefer=declared.parameters, rng=rng)
        offer = [b for b in missing if b in both.identifiable]
        out["declared_lost"] = both.rank - declared.rank
    else:
        out["declared_lost"] = 0
    out["offer"] = offer
    conventions = sorted({_CONVENTION_NAMES[robot.joints[int(b[4:]) - 1].convention] for b in out["beta"]})
    if offer:
        out["message"] = (f"{' and '.join(conventions)} loses {out['declared_lost']} parameter"
                          f"{'s' if out['declared_lost'] != 1 else ''} on the parallel axes{plural} {where}: "
                          f"declare {', '.join(offer)} (Hayati)")
    else:
        out["message"] = (f"parallel axes{plural} {where}: without their Hayati β ({', '.join(out['beta'])}) the "
                          f"{' and '.join(conventions)} model reaches rank {rank_without} of {full.rank}; "
                          f"the declared set needs no more β")
    return out


def identifiability_report(problem, measurement=None, *, rng=0):
    """The analysis of a problem: its declared set, the full model, the complete rank, parallel axes.

    Returns a JSON-ready dict:

    - ``declared`` {count, rank, full_rank, parameters, redundant}: the problem's declared set;
    - ``full`` {count, rank, identifiable, redundant}: every parameter of the robot, the declared
      ones preferred;
    - ``complete`` {formula, revolute, prismatic, rank, applies, reached, note?}: the rank of a
      complete, minimal model of this robot, 4R + 2P + 6 with pose and 4R + 2P + 3 with position
      measurement (R revolute, P prismatic joints), which the full model reaches when it has a base
      and a tool frame and no standard DH joint follows a joint of another convention (``applies``);
      ``reached`` says whether the full model's rank equals it; ``note`` explains a shortfall;
    - ``parallel_axes`` {pairs, groups, beta, message, rank_without_beta?, rank_with_beta?,
      lost_without_beta?, declared_lost?, offer?}: consecutive joint axes of ``dh``/``mdh`` joints that
      are parallel at the nominal geometry (within 1e-6 rad), their Hayati β (``beta``: β_i for the
      pair i‖i+1, in both conventions), the full model's rank without those β, and the ones missing
      from the declared set that would raise its rank (``offer``, raising it by ``declared_lost``).
    """
    measurement = measurement or problem.measurement
    declared = analyse_identifiability(problem.robot, problem.parameters, measurement, rng=rng)
    full = analyse_identifiability(problem.robot, None, measurement, prefer=problem.parameters, rng=rng)
    return {
        "problem": problem.name,
        "measurement": measurement,
        "declared": {"count": declared.count, "rank": declared.rank, "full_rank": declared.full_rank,
                     "parameters": list(declared.parameters), "redundant": list(declared.redundant)},
        "full": {"count": full.count, "rank": full.rank, "identifiable": list(full.identifiable),
                 "redundant": list(full.redundant)},
        "complete": _complete_rank(problem.robot, measurement, full.rank),
        "parallel_axes": _parallel_axes(problem, measurement, declared, full, rng),
    }
