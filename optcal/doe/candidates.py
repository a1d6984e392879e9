"""Candidate pools: the grid, seeded samples of the joint space, and user files of configurations.

    import optcal as oc
    problem = oc.load_problem("ur5e")
    pool = oc.candidate_pool(problem, "sobol:1000000", rng=0)   # 2^20 scrambled Sobol points
    pool.describe()      # 'Sobol sample of 1 048 576 configurations (scrambled, ..., seed 0); ...'
    result = oc.design(problem, pool=pool)

Sources (the same strings as the command line's ``--pool``):

- ``grid``: every combination of the problem's per-joint grid (``grid_step``), joint 1 varying slowest;
- ``sample:N``: N configurations drawn uniformly within the joint limits (seeded: same ``rng``, same pool);
- ``sobol:N``: a scrambled Sobol sequence (:class:`scipy.stats.qmc.Sobol`, seeded) scaled to the joint
  limits; N is rounded up to a power of two (the sequence's balance properties hold for 2^k points), and
  :meth:`~optcal.doe.Pool.describe` says so;
- ``FILE.csv``: a configuration CSV (``q1_deg, q2_deg, …`` matched by name, as
  :func:`optcal.read_configurations` reads it), for example poses recorded with the teach pendant; a row
  outside the joint limits is refused with one line naming it.

Every pool can be designed from (``oc.design(problem, pool=pool)``, ``optcal design --pool``). The
certificate's bounds then cover n-point designs *from that pool*: for a sample, designs drawn from that
sample only, not every configuration within the joint limits (``Pool.scope``).
"""

from __future__ import annotations

import math

import numpy as np

from .. import _checks
from .._checks import POOL_SPECS, SAMPLE_MAX, pool_spec as parse_pool_spec
from ..errors import OptcalError
from ._pool import Pool, plan_storage

__all__ = ["candidate_pool", "parse_pool_spec", "sample_configurations", "POOL_SPECS", "SAMPLE_MAX"]

def _seed_text(rng):
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return f"seed {int(rng)}"
    return "seeded from a Generator" if rng is not None else "unseeded"


def _group(n):
    return f"{n:,}".replace(",", " ")


def sample_configurations(problem, n, method="uniform", rng=0):
    """``n`` configurations within the joint limits, shape (n, d) [rad, m]: ``"uniform"`` random or a
    scrambled ``"sobol"`` sequence (n must then be a power of two); same ``rng``, same configurations.

    A joint whose range exceeds one turn (e.g. ±360°) gets each angle's one representative per pose
    (:meth:`optcal.Robot.wrap`: the angle nearest the middle of its limits), so that q and q + 2π never
    both appear."""
    n = _checks.whole(n, "the number of sampled configurations", minimum=1)
    lims = np.asarray(problem.robot.limits, dtype=float)
    lo, width = lims[:, 0], lims[:, 1] - lims[:, 0]
    d = problem.n_joints
    gen = _checks.generator(rng)
    if method == "uniform":
        U = gen.random((n, d))
    elif method == "sobol":
        if n & (n - 1):
            raise OptcalError(f"a Sobol sample needs a power of two configurations, got {n}")
        from scipy.stats import qmc

        try:
            engine = qmc.Sobol(d, scramble=True, rng=gen)
        except TypeError:  # SciPy < 1.15
            engine = qmc.Sobol(d, scramble=True, seed=gen)
        U = engine.random_base2(int(round(math.log2(n))))
    else:
        raise OptcalError(f"unknown sampling method {method!r}; expected uniform or sobol")
    return problem.robot.wrap(lo + width * U)


def candidate_pool(problem, source="grid", *, rng=0, storage="auto"):
    """The candidate pool of ``problem`` from ``source``: a :class:`~optcal.doe.Pool`.

    Parameters
    ----------
    problem : optcal.Problem
    source : str or Path
        ``"grid"`` (the problem's grid), ``"sample:N"`` (N uniform random configurations within the joint
        limits), ``"sobol:N"`` (a scrambled Sobol sample; N rounded up to a power of two) or the path of
        a configuration CSV (``q1_deg, …`` columns, degrees; metres for a prismatic joint's ``_m`` column).
    rng : int, Generator or None
        Seed of a sampled pool (same seed, same pool); unused for the grid and for files.
    storage : {"auto", "float64", "float32", "recompute"}
        How the Jacobian blocks are kept (:class:`~optcal.doe.Pool`; ``auto`` by size and memory budget).

    Returns
    -------
    Pool
        ``describe()`` says what it is ("Sobol sample of 1 048 576 configurations ...", "user pool from
        FILE (N configurations)").

    Raises
    ------
    OptcalError
        A bad source (one line), a CSV row outside the joint limits, or a pool too large for the memory
        budget (the message says how large and what to do).
    """
    kind, value = parse_pool_spec(source)
    _checks.seed(rng)
    if kind == "grid":
        return Pool(problem, storage=storage)
    if kind == "csv":
        from ..columns import read_configurations

        Q = read_configurations(value, problem)
        return Pool(problem, Q=Q, storage=storage, kind="user",
                    label=f"user pool from {value} ({_group(Q.shape[0])} configurations)")
    n = value if kind == "sample" else 1 << max(0, (value - 1).bit_length())
    plan_storage(n, problem.n_rows, problem.n_params, problem.n_joints, storage,
                 what=f"the sampled candidate pool of {problem.name!r}")  # refuse before sampling
    if kind == "sample":
        Q = sample_configurations(problem, value, "uniform", rng)
        label = (f"random sample of {_group(value)} configurations (uniform within the joint limits, "
                 f"{_seed_text(rng)})")
        return Pool(problem, Q=Q, storage=storage, kind="sample", label=label)
    Q = sample_configurations(problem, n, "sobol", rng)
    rounded = f"; {_group(value)} requested, rounded up to 2^{n.bit_length() - 1}" if n != value else ""
    label = (f"Sobol sample of {_group(n)} configurations (scrambled, within the joint limits, "
             f"{_seed_text(rng)}{rounded})")
    return Pool(problem, Q=Q, storage=storage, kind="sobol", label=label)
