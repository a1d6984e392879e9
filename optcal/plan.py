"""Measurement plans a technician can run: the order in which to visit a design's configurations.

A design (:func:`optcal.design`) is a *set* of configurations; the order in which the robot visits them
does not change what is identified, but it changes how long the measurement takes. :func:`order_plan`
chooses an order that keeps joint travel short and reports the travel before (the design's order) and
after, per joint and in total, together with the number of distinct configurations. The exporters in
:mod:`optcal.export` write the ordered plan for people (CSV, JSON) and for robot controllers (URScript).

Travel between two configurations ``a`` and ``b`` (``metric=``):

``"time"`` (default)
    The duration of a synchronous joint move, ``max_j |b_j − a_j| / v_j``: every joint starts and stops
    together, the slowest joint sets the time (acceleration is ignored). ``speeds`` gives ``v_j``
    [rad/s for revolute, m/s for prismatic joints]; without it every revolute joint has the same speed
    (1 rad/s, so the travel is the largest joint difference in radians) and a prismatic joint crosses its
    whole stroke in the time a revolute joint turns π rad.
``"distance"``
    The summed joint motion, ``Σ_j w_j |b_j − a_j|`` (wear, energy), in radians: ``w_j = 1`` for a revolute
    joint and ``w_j = π / stroke`` for a prismatic joint (its whole stroke counts as half a turn), so that
    metres and radians are not added as if they were the same unit. ``speeds`` does not enter.

The order is an open path through every configuration (a shortest-Hamiltonian-path problem), optionally
starting at a given ``start`` (home) configuration and returning to it. It is found by nearest-neighbour
construction from every configuration, then 2-opt (reverse a stretch of the path) and Or-opt (move a run
of one to three consecutive configurations elsewhere, either way round) until no move shortens the
path, then seeded random restarts (a "double-bridge" perturbation of the best path, improved again and
kept when shorter; :func:`default_kicks`). The design's own order is also improved and kept as a
candidate, so the plan is never longer than the design's order. Work is O(n²) per move with numpy, and the
nearest-neighbour starts alone are O(n³): about 0.5 s for 30 configurations, 5-10 s for 300.

Above :data:`LARGE_PLAN` (300) configurations that search would take minutes to hours, so a scalable
heuristic is used instead: the shortest of a few nearest-neighbour paths (from the start configuration;
with a free start from the most central, the most peripheral and 8 evenly spaced configurations), then
2-opt restricted to each configuration's 10 nearest neighbours, first improvement, at most 100 sweeps, no
random restarts (``kicks`` is ignored). It is never longer than those nearest-neighbour paths (nor than
the design's order), but carries no optimality claim: on two sets of 300 random UR5e configurations its
move time was 1.9 % and 2.5 % above the full search's, in under 5 % of the time. More than
:data:`MAX_PLAN` configurations (or a travel table that does not fit in memory) are refused.

How good it is (measured): on random instances of up to 8 configurations the result is the brute-force
optimum (every permutation; tested). Against the exact optimum of an integer program (scipy's HiGHS) on
23 random UR5e instances of 20-60 configurations, both metrics and every start mode, 14 were reached
exactly and the others within 0.21 %; a 30-configuration UR5e design (``optcal design ur5e --n-poses 30``)
was ordered optimally.

Angles here are SI (radians); degrees appear only in the exported files.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from . import _checks
from .errors import OptcalError
from .problem import Problem
from .results import Result

__all__ = ["PlanResult", "order_plan", "plan_travel", "home_configuration", "joint_speeds", "METRICS", "default_kicks",
           "LARGE_PLAN", "MAX_PLAN"]

METRICS = ("time", "distance")

_NN_IMPROVED = 8  # the local search improves this many of the shortest nearest-neighbour paths (and the design's order)


def default_kicks(n):
    """Seeded double-bridge restarts for n configurations: 1000 up to 50, then ``50 000 / n`` (at least 100)."""
    return int(min(1000, max(100, 50_000 // max(n, 1))))


@dataclass(kw_only=True, repr=False)
class PlanResult(Result):
    """An ordered measurement plan (a :class:`~optcal.results.Result`; ``nit`` counts the improving moves).

    Attributes
    ----------
    problem : str                            problem name
    metric : {"time", "distance"}            what the order minimises (see :mod:`optcal.plan`)
    unit : str                               unit of the travel values: "s" (time with ``speeds``) or "rad"
    order : tuple of int, length n           design rows (0-based) in measuring order
    Q : ndarray, shape (n, d)                configurations in measuring order [rad or m]
    Q_design : ndarray, shape (n, d)         configurations in the design's order [rad or m]
    start : ndarray, shape (d,) or None      start (home) configuration [rad or m]
    return_to_start : bool                   the path ends back at ``start``
    speeds : ndarray, shape (d,)             joint speeds of the time metric [rad/s or m/s]
    weights : ndarray, shape (d,)            distance weight per joint [rad per rad or m]
    travel_before, travel_after : float      total travel in the chosen metric [``unit``]
    time_before, time_after : float          synchronous move time [s at ``speeds``]
    distance_before, distance_after : float  summed weighted joint motion [rad]
    joint_travel_before, joint_travel_after : ndarray, shape (d,)
                                             motion of each joint along the path [rad or m]
    n : int                                  configurations
    n_distinct : int                         distinct configurations (repeats within 1e-6 count once)
    joint_names, joint_kinds : tuple of str  "q1" …; "revolute" / "prismatic"
    source : str or None                     the design file the plan came from
    seed : int or None                       the seed of the restarts (None for a Generator)
    kicks : int                              restarts made
    timings : dict                           seconds
    """

    problem: str | None
    metric: str
    unit: str
    order: tuple
    Q: np.ndarray
    Q_design: np.ndarray
    start: np.ndarray | None = None
    return_to_start: bool = False
    speeds: np.ndarray
    weights: np.ndarray
    travel_before: float
    travel_after: float
    time_before: float
    time_after: float
    distance_before: float
    distance_after: float
    joint_travel_before: np.ndarray
    joint_travel_after: np.ndarray
    n: int
    n_distinct: int
    joint_names: tuple = ()
    joint_kinds: tuple = ()
    source: str | None = None
    seed: int | None = None
    kicks: int = 0
    timings: dict = field(default_factory=dict)

    def __post_init__(self):
        super().__post_init__()
        self.order = tuple(int(i) for i in self.order)
        self.joint_names = tuple(self.joint_names)
        self.joint_kinds = tuple(self.joint_kinds)
        for name in ("Q", "Q_design", "speeds", "weights", "joint_travel_before", "joint_travel_after"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float))
        if self.start is not None:
            self.start = np.asarray(self.start, dtype=float)

    @property
    def saving_percent(self):
        """How much shorter the plan is than the design's order, in % of the latter (0 when both are 0)."""
        return 100.0 * (1.0 - self.travel_after / self.travel_before) if self.travel_before > 0 else 0.0

    def waypoints(self, ordered=True):
        """The configurations the robot visits, start and return included, shape (k, d) [rad or m]."""
        Q = self.Q if ordered else self.Q_design
        parts = ([self.start[None]] if self.start is not None else []) + [Q]
        if self.start is not None and self.return_to_start:
            parts.append(self.start[None])
        return np.concatenate(parts)

    def step_travel(self, ordered=True):
        """Travel of each move along :meth:`waypoints` in the plan's metric, shape (k − 1,) [``unit``]."""
        step = np.abs(np.diff(self.waypoints(ordered), axis=0))
        if self.metric == "time":
            return (step / self.speeds).max(axis=1)
        return (step * self.weights).sum(axis=1)


def home_configuration(problem: Problem):
    """A home configuration: the middle of every joint's range, shape (d,) [rad or m].

    For the UR problems in ``problems/`` this is (0, −90, 0, 0, 0, 0)°: the arm upright.
    """
    lims = problem.robot.limits
    return 0.5 * (lims[:, 0] + lims[:, 1])


def joint_speeds(problem: Problem, speed):
    """Speeds for the time metric from one revolute-joint speed ``speed`` [rad/s], shape (d,).

    Revolute joints get ``speed``; a prismatic joint crosses its whole stroke in the time a revolute joint
    turns π rad (``speed · stroke / π`` [m/s]).
    """
    return _checks.positive(speed, "joint speed [rad/s]") / _weights(problem)


def _weights(problem):
    """Distance weight per joint: 1 for revolute joints, π / stroke for prismatic ones."""
    w = np.ones(problem.n_joints)
    for j, joint in enumerate(problem.robot.joints):
        if joint.kind == "prismatic":
            lo, hi = joint.limits
            w[j] = math.pi / (hi - lo)
    return w


def _speeds(problem, speeds):
    """Joint speeds, shape (d,): the given ones (validated) or the equal default (1 / weight)."""
    d = problem.n_joints
    if speeds is None:
        return 1.0 / _weights(problem), "rad"
    v = np.asarray(speeds, dtype=float) if not isinstance(speeds, (str, bytes)) else None
    if v is not None and v.ndim == 0:
        v = np.full(d, float(v))
    if v is None or v.shape != (d,) or not np.all(np.isfinite(v)) or not np.all(v > 0):
        raise OptcalError(f"speeds must be one positive joint speed or {d} of them (rad/s, m/s for prismatic "
                          f"joints), got {speeds!r}")
    return v, "s"


def _distance_matrix(A, B, metric, speeds, weights, block=256):
    """Travel from every row of A (k, d) to every row of B (l, d), shape (k, l) (rows in blocks: bounded memory)."""
    out = np.empty((len(A), len(B)))
    for r in range(0, len(A), block):
        diff = np.abs(A[r:r + block, None, :] - B[None, :, :])
        out[r:r + block] = (diff / speeds).max(axis=2) if metric == "time" else (diff * weights).sum(axis=2)
    return out


def plan_travel(problem: Problem, Q, *, start=None, return_to_start=False, metric="time", speeds=None):
    """Travel of visiting the rows of ``Q`` in the given order (see :mod:`optcal.plan` for the metrics).

    Parameters
    ----------
    problem : Problem
    Q : array-like, shape (n, d)
        Configurations in visiting order [rad or m].
    start : array-like, shape (d,), optional
        Start (home) configuration; the path goes start → Q[0] → … and, with ``return_to_start``, back.
    metric : {"time", "distance"}
    speeds : float or array-like, shape (d,), optional
        Joint speeds for the time metric [rad/s, m/s].

    Returns
    -------
    total : float
        Travel in the metric [s with ``speeds``, else rad].
    per_joint : ndarray, shape (d,)
        Motion of each joint [rad or m].
    """
    metric = _checks.choice(metric, METRICS, "plan metric")
    v, _ = _speeds(problem, speeds)
    Q = np.asarray(Q, dtype=float)
    pts = [Q] if start is None else [np.asarray(start, dtype=float)[None], Q]
    if start is not None and return_to_start:
        pts.append(np.asarray(start, dtype=float)[None])
    W = np.concatenate(pts)
    step = np.abs(np.diff(W, axis=0))
    if metric == "time":
        total = float((step / v).max(axis=1).sum()) if len(step) else 0.0
    else:
        total = float((step * _weights(problem)).sum())
    return total, step.sum(axis=0)


# ----------------------------------------------------------------------------------------------
# the path search. A path is an int array p of node indices whose two ends are fixed; the interior
# p[1:-1] is a permutation of the configurations 0..n-1. Node n is the start configuration (when given)
# and node n + 1 a virtual node at zero distance from everything (a free end).


def _path_cost(p, D):
    return float(D[p[:-1], p[1:]].sum())


def _best_two_opt(p, D):
    """Best reversal p[i..j] (1 ≤ i < j ≤ m−2): (gain < 0 means shorter, i, j)."""
    m = len(p)
    if m < 4:
        return 0.0, 0, 0
    e = D[p[:-1], p[1:]]
    I = np.arange(1, m - 2)
    J = np.arange(2, m - 1)
    delta = (D[p[I - 1][:, None], p[J][None, :]] + D[p[I][:, None], p[J + 1][None, :]]
             - e[I - 1][:, None] - e[J][None, :])
    delta[J[None, :] <= I[:, None]] = np.inf
    k = int(np.argmin(delta))
    a, b = divmod(k, delta.shape[1])
    return float(delta[a, b]), int(I[a]), int(J[b])


def _best_or_opt(p, D, max_len=3):
    """Best move of a run p[i..i+L−1] (L ≤ 3) to another edge, either way round: (gain, i, L, k, reversed)."""
    m = len(p)
    e = D[p[:-1], p[1:]]
    best = (0.0, 0, 0, 0, False)
    K = np.arange(m - 1)  # edge k joins p[k] and p[k + 1]
    for L in range(1, max_len + 1):
        I = np.arange(1, m - L)  # the run's last position i + L − 1 ≤ m − 2
        if I.size == 0 or m - 2 < L:
            break
        s0, sL = p[I], p[I + L - 1]
        removal = e[I - 1] + e[I + L - 1] - D[p[I - 1], p[I + L]]
        fwd = D[p[K][None, :], s0[:, None]] + D[sL[:, None], p[K + 1][None, :]] - e[K][None, :]
        rev = D[p[K][None, :], sL[:, None]] + D[s0[:, None], p[K + 1][None, :]] - e[K][None, :]
        rev_better = rev < fwd
        delta = np.where(rev_better, rev, fwd) - removal[:, None]
        valid = (K[None, :] <= I[:, None] - 2) | (K[None, :] >= I[:, None] + L)
        delta[~valid] = np.inf
        idx = int(np.argmin(delta))
        a, b = divmod(idx, delta.shape[1])
        if delta[a, b] < best[0]:
            best = (float(delta[a, b]), int(I[a]), L, int(K[b]), bool(rev_better[a, b] and L > 1))
    return best


def _apply_or_opt(p, i, L, k, reverse):
    seg = p[i:i + L][::-1] if reverse else p[i:i + L]
    rest = np.concatenate([p[:i], p[i + L:]])
    at = k + 1 if k <= i - 2 else k - L + 1  # insert after the edge's first node, in ``rest``'s numbering
    return np.concatenate([rest[:at], seg, rest[at:]])


def _local_search(p, D, tol):
    """2-opt and Or-opt (best move first) until no move shortens the path by more than ``tol``."""
    p = np.array(p, dtype=int)
    moves = 0
    while True:
        gain, i, j = _best_two_opt(p, D)
        if gain < -tol:
            p[i:j + 1] = p[i:j + 1][::-1].copy()
            moves += 1
            continue
        gain, i, L, k, reverse = _best_or_opt(p, D)
        if gain < -tol:
            p = _apply_or_opt(p, i, L, k, reverse)
            moves += 1
            continue
        return p, moves


def _nearest_neighbour(first, D, n):
    """Configurations 0..n−1 in nearest-neighbour order from configuration ``first`` (ties: lowest index)."""
    seq = [first]
    left = np.ones(n, dtype=bool)
    left[first] = False
    cur = first
    for _ in range(n - 1):
        row = np.where(left, D[cur, :n], np.inf)
        cur = int(np.argmin(row))
        seq.append(cur)
        left[cur] = False
    return seq


def _double_bridge(p, rng):
    """Cut the interior into four runs A B C D and reconnect them as A C B D (a move 2-opt cannot undo)."""
    inner = p[1:-1]
    m = len(inner)
    a, b, c = np.sort(rng.choice(np.arange(1, m), size=3, replace=False))
    inner = np.concatenate([inner[:a], inner[b:c], inner[a:b], inner[c:]])
    return np.concatenate([p[:1], inner, p[-1:]])


LARGE_PLAN = 300
"""Above this many configurations :func:`order_plan` uses the scalable heuristic (:func:`_large_search`)."""

MAX_PLAN = 20_000
"""The most configurations a plan orders (the travel table: 8 n² bytes, 3.2 GB at 20 000)."""

_NEIGHBOURS = 10   # candidate list of the large-plan 2-opt: the nearest configurations of each
_MAX_SWEEPS = 100  # sweeps over the path of the large-plan 2-opt (a bound: same input, same work, same plan)


def _large_search(D, n, first, last):
    """The shortest of a few nearest-neighbour paths (from the start configuration; or, with a free start, from
    the most central, the most peripheral and 8 evenly spaced configurations), then 2-opt over the
    ``_NEIGHBOURS`` nearest of each node (first improvement, at most ``_MAX_SWEEPS`` sweeps): O(n²) memory for
    D, about n · _NEIGHBOURS work per sweep. Deterministic (no random restarts); never longer than those
    nearest-neighbour paths. (path, moves)."""
    if first == n:  # from the start configuration
        seqs = [_nearest_neighbour(int(np.argmin(D[n, :n])), D, n)]
    else:  # a free start: the most central and the most peripheral configuration, and 8 evenly spaced ones
        total = D[:n, :n].sum(axis=1)
        firsts = dict.fromkeys([int(np.argmin(total)), int(np.argmax(total)),
                                *(int(i) for i in np.linspace(0, n - 1, 8))])
        seqs = [_nearest_neighbour(c, D, n) for c in firsts]
    p = min((np.array([first, *seq, last], dtype=int) for seq in seqs), key=lambda q: (_path_cost(q, D), tuple(q)))
    m = len(p)
    pos = np.empty(len(D), dtype=int)
    pos[p] = np.arange(m)
    k = min(_NEIGHBOURS, n - 1)
    near = np.argpartition(D[:n, :n] + np.diag(np.full(n, np.inf)), k, axis=1)[:, :k] if k > 0 else np.zeros((n, 0), int)
    tol = max(1e-12 * float(D.max()), 1e-300)
    moves = 0
    for _ in range(_MAX_SWEEPS):
        improved = False
        for i in range(m - 1):
            a, b = p[i], p[i + 1]
            for c in near[a] if a < n else ():  # new edge (a, c): reverse p[i+1 .. pos c]
                j = pos[c]
                if i + 1 < j <= m - 2:
                    d = p[j + 1]
                    if D[a, c] + D[b, d] - D[a, b] - D[c, d] < -tol:
                        p[i + 1:j + 1] = p[i + 1:j + 1][::-1].copy()
                        pos[p[i + 1:j + 1]] = np.arange(i + 1, j + 1)
                        moves += 1
                        improved = True
                        a, b = p[i], p[i + 1]
            for c in near[b] if b < n else ():  # new edge (c, b): reverse p[pos c .. i]
                j = pos[c]
                if 1 <= j < i:
                    e = p[j - 1]
                    if D[e, a] + D[c, b] - D[e, c] - D[a, b] < -tol:
                        p[j:i + 1] = p[j:i + 1][::-1].copy()
                        pos[p[j:i + 1]] = np.arange(j, i + 1)
                        moves += 1
                        improved = True
                        a = p[i]
        if not improved:
            break
    return p, moves


def _search(D, n, first, last, kicks, rng):
    """Shortest path found from ``first`` through 0..n−1 to ``last`` (node indices in D); (path, moves)."""
    tol = max(1e-12 * float(D.max()), 1e-300)
    ends = lambda seq: np.array([first, *seq, last], dtype=int)  # noqa: E731
    design = ends(range(n))
    if n <= 2:
        cands = [design, ends(range(n)[::-1])]
        return min(cands, key=lambda p: _path_cost(p, D)), 0
    starts = [ends(_nearest_neighbour(c, D, n)) for c in range(n)]
    unique = {tuple(p): p for p in starts}
    ranked = sorted(unique.values(), key=lambda p: (_path_cost(p, D), tuple(p)))[:_NN_IMPROVED]
    best, best_cost, moves = None, math.inf, 0
    for p0 in [design] + ranked:
        p, k = _local_search(p0, D, tol)
        moves += k
        c = _path_cost(p, D)
        if c < best_cost - tol:
            best, best_cost = p, c
    if n >= 8:
        for _ in range(kicks):
            p, k = _local_search(_double_bridge(best, rng), D, tol)
            moves += k
            c = _path_cost(p, D)
            if c < best_cost - tol:
                best, best_cost = p, c
    return best, moves


def _check_start(problem, start):
    if start is None:
        return None
    if isinstance(start, str):
        if start != "home":
            raise OptcalError(f"start must be a configuration ({problem.n_joints} joint values, SI) or 'home', "
                              f"got {start!r}")
        return home_configuration(problem)
    try:
        q = np.asarray(start, dtype=float)
    except (TypeError, ValueError):
        raise OptcalError(f"start must be {problem.n_joints} joint values (SI), got {start!r}") from None
    if q.shape != (problem.n_joints,):
        raise OptcalError(f"start must be {problem.n_joints} joint values (SI), got shape {q.shape}")
    return problem.check_configurations(q[None], what="start configuration")[0]


def order_plan(problem: Problem, Q, *, start=None, return_to_start=False, metric="time", speeds=None, rng=0,
               kicks=None, source=None):
    """Order a design's configurations so that the robot's joint travel is short.

    Parameters
    ----------
    problem : Problem
    Q : array-like, shape (n, d), or DesignResult
        The design's configurations [rad or m] in the design's order (a :class:`DesignResult` gives its ``Q``).
    start : array-like, shape (d,), "home" or None
        Where the robot stands before the first measurement [rad or m] (``"home"``:
        :func:`home_configuration`); None: the path may begin anywhere.
    return_to_start : bool
        The path ends back at ``start`` (needs ``start``).
    metric : {"time", "distance"}
        Travel between configurations (module docstring).
    speeds : float or array-like, shape (d,), optional
        Joint speeds [rad/s, m/s] of the time metric; travel is then in seconds.
    rng : int, Generator or None
        Seed of the random restarts (same seed, same plan).
    kicks : int, optional
        Random restarts after the local search (≥ 0; they run for n ≥ 8). Default :func:`default_kicks`:
        1000 up to 50 configurations (under a second), fewer for larger plans (a few seconds at 300).
    source : str, optional
        Where the design came from (recorded in the result and the exports).

    Returns
    -------
    PlanResult
        The order, the ordered configurations, and travel before (the design's order, with the same start
        and return) and after, in total and per joint; ``n_distinct``.

    Raises
    ------
    OptcalError
        Configurations of the wrong shape or outside the joint limits, a bad start, speed, metric or seed;
        more than :data:`MAX_PLAN` configurations or a travel table that would not fit in memory.
    """
    t0 = time.perf_counter()
    if not isinstance(problem, Problem):
        raise OptcalError(f"expected an optcal.Problem, got {type(problem).__name__}")
    from .doe.result import DesignResult, distinct_count

    if isinstance(Q, DesignResult):
        if Q.problem is not None and Q.problem != problem.name:
            raise OptcalError(f"the design was made for problem {Q.problem!r}, not {problem.name!r}")
        Q = Q.Q
    try:
        Q = np.asarray(Q, dtype=float)
    except (TypeError, ValueError):
        raise OptcalError("configurations must be a numeric table, shape (n, d)") from None
    if Q.ndim != 2 or Q.shape[0] == 0:
        raise OptcalError(f"configurations must be a non-empty table of shape (n, {problem.n_joints}), got shape {Q.shape}")
    Q = problem.check_configurations(Q, what="design configuration")
    metric = _checks.choice(metric, METRICS, "plan metric")
    kicks = default_kicks(len(Q)) if kicks is None else _checks.whole(kicks, "kicks (random restarts)", minimum=0)
    _checks.seed(rng)
    seed = int(rng) if isinstance(rng, (int, np.integer)) else None
    gen = np.random.default_rng(rng)
    q_start = _check_start(problem, start)
    if not isinstance(return_to_start, (bool, np.bool_)):
        raise OptcalError(f"return_to_start must be True or False, got {return_to_start!r}")
    if return_to_start and q_start is None:
        raise OptcalError("return_to_start needs a start configuration")
    v, unit = _speeds(problem, speeds)
    w = _weights(problem)
    n, d = Q.shape
    if n > MAX_PLAN:
        raise OptcalError(f"{n} configurations: a plan orders at most {MAX_PLAN} (its travel table has n² entries); "
                          f"split the design")
    _checks.memory_fits(3 * 8 * (n + 2) ** 2, f"the travel table of {n} configurations",
                        "split the design into smaller plans")
    nodes = np.concatenate([Q, q_start[None] if q_start is not None else np.zeros((1, d))])
    D = np.zeros((n + 2, n + 2))
    D[:n + 1, :n + 1] = _distance_matrix(nodes, nodes, metric, v, w)
    if q_start is None:
        D[n, :] = D[:, n] = 0.0  # unused
    first = n if q_start is not None else n + 1
    last = n if return_to_start else n + 1
    path, moves = _search(D, n, first, last, kicks, gen) if n <= LARGE_PLAN else _large_search(D, n, first, last)
    order = [int(i) for i in path[1:-1]]
    Q_after = Q[order]
    kw = dict(start=q_start, return_to_start=bool(return_to_start), speeds=v)
    before = {m: plan_travel(problem, Q, metric=m, **kw) for m in METRICS}
    after = {m: plan_travel(problem, Q_after, metric=m, **kw) for m in METRICS}
    if after[metric][0] > before[metric][0]:  # cannot happen (the design order is a candidate); kept as a guard
        order, Q_after, after = list(range(n)), Q, before
    saving = 100.0 * (1 - after[metric][0] / before[metric][0]) if before[metric][0] > 0 else 0.0
    n_distinct = distinct_count(Q, revolute=problem.robot.revolute)  # q and q + 2π: one pose
    message = (f"{n} configurations ({n_distinct} distinct) ordered by {metric}: travel {before[metric][0]:.6g} → "
               f"{after[metric][0]:.6g} {unit} ({saving:.1f} % shorter)")
    return PlanResult(problem=problem.name, metric=metric, unit=unit if metric == "time" else "rad",
                      order=tuple(order), Q=Q_after, Q_design=Q, start=q_start, return_to_start=bool(return_to_start),
                      speeds=v, weights=w, travel_before=before[metric][0], travel_after=after[metric][0],
                      time_before=before["time"][0], time_after=after["time"][0],
                      distance_before=before["distance"][0], distance_after=after["distance"][0],
                      joint_travel_before=before[metric][1], joint_travel_after=after[metric][1], n=n,
                      n_distinct=n_distinct, joint_names=problem.joint_names,
                      joint_kinds=tuple(j.kind for j in problem.robot.joints), source=None if source is None else str(source),
                      seed=seed, kicks=kicks, message=message, nit=moves,
                      timings={"order": time.perf_counter() - t0})
