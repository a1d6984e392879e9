"""Identifiability analysis: which kinematic parameters are redundant.

The identification Jacobian is stacked at many seeded random configurations inside the joint limits,
each column is scaled to unit norm (lengths and angles have different units, so scaling first makes
the tolerance meaningful), and the rank is found by QR with column pivoting, counting the diagonal
entries of R above ``rtol · |R₁₁|`` (``rtol`` = 1e-8: exact redundancy). A maximal identifiable subset is
then chosen greedily in a fixed preference order (the problem's declared parameters first, then the model
order), well conditioned by construction: a parameter is kept when the kept columns with it stay of full
rank at the relative tolerance :data:`SUBSET_RTOL` = 1e-3, i.e. every diagonal entry of their pivoted QR
factor R exceeds 1e-3 of the largest one. That order is the deterministic tie-break: between parameters
that are redundant with each other, the earlier one stays. Parameters that the exact rank would still
add beyond that subset (identifiable only at a level below 1e-3, e.g. an exact redundancy that right
angles written rounded, ``rpy="1.5708"``, turn into a 1e-6 one) are ``near_redundant``: estimating them
means estimating a direction the data barely see.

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
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from .errors import OptcalError
from .indices import WEAK_THRESHOLD, direction_members, directions_from_svd
from .kinematics import KinematicModel
from .rotations import angular_jacobian
from .results import Result

__all__ = ["IdentifiabilityResult", "analyse_identifiability", "identifiability_report", "identifiable_parameters",
           "preference_order", "SUBSET_RTOL"]

SUBSET_RTOL = 1e-3
"""Relative tolerance of the identifiable subset: every diagonal entry of the pivoted QR factor of its
column-scaled stacked Jacobian exceeds ``SUBSET_RTOL`` times the largest one (module docstring)."""


@dataclass(kw_only=True, repr=False)
class IdentifiabilityResult(Result):
    """Outcome of an identifiability analysis (a :class:`~optcal.results.Result`: ``success`` is the analysis
    ran, not that the parameters are all identifiable: :attr:`full_rank` says that; ``nit`` is 0).

    Attributes
    ----------
    parameters : tuple of str      the parameters analysed
    rank : int                     numerical rank of their stacked Jacobian (at ``rtol``)
    identifiable : tuple of str    a maximal well-conditioned identifiable subset (at ``subset_rtol``; ``rank``
                                   names unless some parameters are near-redundant)
    redundant : tuple of str       the parameters beyond the rank (``count − rank`` names)
    singular_values : ndarray      of the column-scaled stacked Jacobian, descending
    right_vectors : ndarray        its right singular vectors, one row per singular value (m, m)
    rtol : float                   the rank tolerance used
    near_redundant : tuple of str  identifiable at ``rtol`` but not at ``subset_rtol`` beside ``identifiable``
                                   (``rank − len(identifiable)`` names): drop them from an estimated set
    subset_rtol : float            the tolerance of the identifiable subset (:data:`SUBSET_RTOL`)
    """

    parameters: tuple
    rank: int
    identifiable: tuple
    redundant: tuple
    singular_values: np.ndarray
    right_vectors: np.ndarray | None = None
    rtol: float = 1e-8
    near_redundant: tuple = ()
    subset_rtol: float = SUBSET_RTOL

    def __post_init__(self):
        super().__post_init__()
        for name in ("parameters", "identifiable", "redundant", "near_redundant"):
            setattr(self, name, tuple(getattr(self, name)))
        self.rank = int(self.rank)
        self.singular_values = np.asarray(self.singular_values, dtype=float)
        if self.right_vectors is not None:
            self.right_vectors = np.asarray(self.right_vectors, dtype=float)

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


def _greedy(Xs, order, skip, rtol, kept, limit):
    """``kept`` extended in ``order``: a column is added when the kept columns with it have full rank at ``rtol``
    (pivoted QR, :func:`_rank`); at most ``limit`` columns."""
    kept = list(kept)
    for i in order:
        if len(kept) >= limit:
            break
        if skip[i] or i in kept:
            continue
        if _rank(Xs[:, kept + [i]], rtol) == len(kept) + 1:
            kept.append(i)
    return kept


def analyse_identifiability(robot, parameters=None, measurement="pose", *, prefer=(), n_configurations=200,
                            rtol=1e-8, subset_rtol=SUBSET_RTOL, rng=0):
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
        Relative tolerance on the pivoted-QR diagonal of the column-scaled Jacobian (the rank).
    subset_rtol : float
        The same for the identifiable subset (default :data:`SUBSET_RTOL` = 1e-3: well conditioned); the
        parameters that only ``rtol`` adds are ``near_redundant``.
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
    well = _greedy(Xs, order, zero, max(subset_rtol, rtol), [], rank)
    kept = _greedy(Xs, order, zero, rtol, well, rank)   # what the exact rank adds: near-redundant
    if len(kept) != rank:  # only with an ill-chosen rtol: the greedy and the pivoted ranks disagree
        raise OptcalError(f"identifiability: pivoted QR gives rank {rank} but the greedy subset has "
                          f"{len(kept)} parameters; try another rtol")
    identifiable = tuple(names[i] for i in sorted(well))
    near = tuple(names[i] for i in sorted(set(kept) - set(well)))
    redundant = tuple(names[i] for i in range(len(names)) if i not in set(kept))
    _, sigma, Vt = np.linalg.svd(Xs)
    return IdentifiabilityResult(parameters=names, rank=rank, identifiable=identifiable, redundant=redundant,
                                 singular_values=sigma, right_vectors=Vt, rtol=rtol, near_redundant=near,
                                 subset_rtol=float(subset_rtol),
                                 message=f"rank {rank} of {len(names)} parameters"
                                 + ("" if rank == len(names) else f"; redundant: {', '.join(redundant)}"))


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
    """A maximal well-conditioned identifiable subset of the robot's parameters, in model order.

    The full model's stacked Jacobian (seeded random configurations, see
    :func:`analyse_identifiability`) is reduced greedily in :func:`preference_order`: the same robot,
    measurement and seed give the same subset, and in practice every seed does. A parameter is kept
    only while the pivoted QR factor of the kept, column-scaled columns has every diagonal entry above
    :data:`SUBSET_RTOL` = 1e-3 of the largest: a parameter identifiable only at a lower level (e.g. an
    exact redundancy that a URDF's rounded right angle turns into a 1e-6 one) is left out.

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


def _complete_rank(robot, measurement, full_rank, near=()):
    n_r, n_p = robot.n_revolute, robot.n_prismatic
    extra = _COMPLETE[measurement]
    value = 4 * n_r + 2 * n_p + extra
    frames = robot.base is not None and robot.tool is not None
    # A standard DH link starts by turning about the incoming z axis: after an mdh or urdf link that z
    # axis is not free (only that link's beta or nothing tilts it), so the chain is not complete there.
    stuck = [i for i in range(2, robot.n_joints + 1)
             if robot.joints[i - 1].convention == "dh" and robot.joints[i - 2].convention != "dh"]
    out = {"formula": f"4R + 2P + {extra}", "revolute": n_r, "prismatic": n_p, "rank": value,
           "applies": frames and not stuck, "reached": full_rank == value and not near}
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
    elif near:
        out["note"] = (f"the full model reaches rank {full_rank} only with {len(near)} near-redundant parameter"
                       f"{'s' if len(near) > 1 else ''} (identifiable below the subset tolerance): a well-conditioned "
                       f"subset has {full_rank - len(near)}")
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


def _conditioning(res, threshold, what, warn_redundant=True):
    """Singular values, condition number, weak directions and warning lines of one analysis.

    The right singular vectors of a zero singular value (rank deficiency) are any basis of the null
    space; that basis is replaced by the sparse one with one vector per redundant parameter r (weight
    at r, zero at the other redundant parameters): r's dependence on the identifiable ones.
    """
    s = res.singular_values
    cond = float(s[0] / s[-1]) if s.size and s[-1] > 0 else None
    weak = directions_from_svd(s, res.right_vectors, res.parameters, threshold=threshold, smallest=1,
                               redundant_tol=res.rtol)
    k = res.count - res.rank
    if k > 0:
        null = res.right_vectors[res.rank:].T                       # (m, k), the smallest singular values
        red = [res.parameters.index(r) for r in res.redundant]
        try:
            basis = null @ np.linalg.inv(null[red, :])             # identity on the redundant parameters
        except np.linalg.LinAlgError:
            basis = None
        if basis is not None:
            exact = [w for w in weak if w["redundant"]]
            rest = [w for w in weak if not w["redundant"]]
            ordered = sorted(s[res.rank:])
            groups = []
            for j, r in enumerate(res.redundant):
                members = direction_members(basis[:, j], res.parameters)
                if r not in [m_["parameter"] for m_ in members]:   # the redundant parameter itself comes first
                    v = basis[:, j] / np.linalg.norm(basis[:, j])
                    v = v if members[0]["weight"] * v[res.parameters.index(members[0]["parameter"])] > 0 else -v
                    members.insert(0, {"parameter": r, "weight": float(v[res.parameters.index(r)])})
                groups.append({"singular_value": float(ordered[min(j, len(ordered) - 1)]),
                               "ratio": float(ordered[min(j, len(ordered) - 1)] / s[0]) if s[0] > 0 else 0.0,
                               "below_threshold": True, "redundant": True, "parameter": r,
                               "parameters": members})
            weak = groups + rest if len(exact) <= len(groups) else weak
    warnings = []
    for w in weak:
        if not w["below_threshold"] or (w["redundant"] and not warn_redundant):
            continue
        members = ", ".join(f"{p['parameter']} ({p['weight']:+.2f})" for p in w["parameters"])
        kind = "redundant (rank deficiency)" if w["redundant"] else "near-redundant"
        warnings.append(f"{what}: {kind} parameter group {members}: sigma/sigma_max = {w['ratio']:.2g} "
                        f"< {threshold:g}")
    return {"singular_values": [float(v) for v in s], "condition_number": cond, "threshold": threshold,
            "weak_directions": weak, "warnings": warnings}


def _near_warning(res, what):
    """The warning naming the near-redundant parameters to drop (none: no warning)."""
    if not res.near_redundant:
        return []
    s = res.singular_values
    ratio = float(s[res.rank - 1] / s[0]) if res.rank and s[0] > 0 else 0.0
    return [f"{what}: {len(res.near_redundant)} parameter{'s are' if len(res.near_redundant) > 1 else ' is'} "
            f"identifiable only below the subset tolerance {res.subset_rtol:g} (sigma/sigma_max down to {ratio:.2g}): "
            f"drop {', '.join(res.near_redundant)} (or declare parameters=\"auto\", a well-conditioned subset)"]


def identifiability_report(problem, measurement=None, *, rng=0, threshold=WEAK_THRESHOLD):
    """The analysis of a problem: its declared set, the full model, the complete rank, parallel axes.

    Returns a JSON-ready dict:

    - ``declared`` {count, rank, full_rank, parameters, redundant, near_redundant, subset_rtol, singular_values,
      condition_number, threshold, weak_directions, warnings}: the problem's declared set;
      ``near_redundant``: declared parameters identifiable only below :data:`SUBSET_RTOL` beside the
      others (the earlier declared parameter is kept), with a warning naming them to drop;
    - ``full`` {count, rank, identifiable, redundant, near_redundant, singular_values, …}: every parameter of
      the robot, the declared ones preferred; ``identifiable`` is the well-conditioned subset;
    - in both, the conditioning of the column-scaled stacked Jacobian (200 seeded random
      configurations): ``singular_values`` (descending), ``condition_number`` σ_max/σ_min (inf when
      rank deficient), and ``weak_directions``: for every singular value below ``threshold × σ_max``
      (default :data:`optcal.indices.WEAK_THRESHOLD` = 1e-3), and at least the smallest one, the
      parameters that dominate its right singular vector (largest |components| covering 90 % of its
      squared norm, with their signed weights; :func:`optcal.indices.directions_from_svd`), flagged
      ``redundant`` when the singular value is below the rank tolerance (a rank deficiency, not a
      weak direction; then one direction per redundant parameter, ``parameter``, with its
      dependence on the identifiable ones); ``warnings``: one line per direction below the threshold
      (for the full model only the near-redundant ones: its redundant parameters are listed already);
    - ``complete`` {formula, revolute, prismatic, rank, applies, reached, note?}: the rank of a
      complete, minimal model of this robot, 4R + 2P + 6 with pose and 4R + 2P + 3 with position
      measurement (R revolute, P prismatic joints), which the full model reaches when it has a base
      and a tool frame and no standard DH joint follows a joint of another convention (``applies``);
      ``reached`` says whether the full model's rank equals it with no near-redundant parameter; ``note``
      explains a shortfall;
    - ``parallel_axes`` {pairs, groups, beta, message, rank_without_beta?, rank_with_beta?,
      lost_without_beta?, declared_lost?, offer?}: consecutive joint axes of ``dh``/``mdh`` joints that
      are parallel at the nominal geometry (within 1e-6 rad), their Hayati β (``beta``: β_i for the
      pair i‖i+1, in both conventions), the full model's rank without those β, and the ones missing
      from the declared set that would raise its rank (``offer``, raising it by ``declared_lost``).
    """
    measurement = measurement or problem.measurement
    declared = analyse_identifiability(problem.robot, problem.parameters, measurement, rng=rng)
    full = analyse_identifiability(problem.robot, None, measurement, prefer=problem.parameters, rng=rng)
    dec = _conditioning(declared, threshold, "declared")
    dec["warnings"] = _near_warning(declared, "declared") + dec["warnings"]
    return {
        "problem": problem.name,
        "measurement": measurement,
        "declared": {"count": declared.count, "rank": declared.rank, "full_rank": declared.full_rank,
                     "parameters": list(declared.parameters), "redundant": list(declared.redundant),
                     "near_redundant": list(declared.near_redundant), "subset_rtol": declared.subset_rtol, **dec},
        "full": {"count": full.count, "rank": full.rank, "identifiable": list(full.identifiable),
                 "redundant": list(full.redundant), "near_redundant": list(full.near_redundant),
                 **_conditioning(full, threshold, "full model", warn_redundant=False)},
        "complete": _complete_rank(problem.robot, measurement, full.rank, full.near_redundant),
        "parallel_axes": _parallel_axes(problem, measurement, declared, full, rng),
    }
