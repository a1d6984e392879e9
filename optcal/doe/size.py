"""Size selection (paper step (1), Figures 4–6) and the V_P spread of random sets (eq. 33, Figures 7–9).

For every size h = n_L … n_M, O1 and O3 of ``n_sets`` random h-configuration sets from the pool
(distinct configurations; ``n_sets=1`` is the paper's single draw). The O1 curve is the mean over the
sets of each size.

Convergence rule (the paper leaves it to the eye): the *plateau* is the mean of the O1 curve over the
upper half of the sizes, h ≥ (n_L + n_M)/2; n is the smallest size from which the curve stays within
``threshold`` (default 5 %) below the plateau, i.e. O1(h') ≥ (1 − threshold)·plateau for every h' ≥ n.
O1ˢ is the mean of the curve over n ≤ h ≤ n_M (paper step (1), Step 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import OptcalError
from ..indices import indices_from_singular_values
from ..problem import Problem
from ..results import Result

__all__ = ["SizeResult", "select_size", "random_set_indices", "size_spread", "o1_min_for"]

DEFAULT_THRESHOLD = 0.05
DEFAULT_SETS = 30


@dataclass(kw_only=True, repr=False)
class SizeResult(Result):
    """Outcome of :func:`select_size` (a :class:`~optcal.results.Result`; ``nit`` = random sets evaluated).

    Attributes
    ----------
    sizes : ndarray (H,)           h = n_L … n_M
    o1, o3 : ndarray (H, n_sets)   indices of every random set
    o1_mean, o3_mean : ndarray (H,)
    plateau : float                mean O1 over the upper half of the sizes
    threshold : float              relative convergence tolerance
    n : int                        the selected size
    o1_min : float                 O1ˢ, mean O1 over n ≤ h ≤ n_M
    rule : str                     the rule in words
    """

    sizes: np.ndarray
    o1: np.ndarray
    o3: np.ndarray
    o1_mean: np.ndarray
    o3_mean: np.ndarray
    plateau: float
    threshold: float
    n: int
    o1_min: float
    rule: str

    _KEYS = {"sizes": "sizes", "o1": "O1", "o3": "O3", "o1_mean": "O1_mean", "o3_mean": "O3_mean",
             "plateau": "plateau", "threshold": "threshold", "n": "n", "o1_min": "O1_min", "rule": "rule"}

    def to_dict(self):
        """The size file (``optcal size --json``, read by ``optcal report --size``): O1_mean, O3_mean, n,
        O1_min, ..., the per-set values O1 and O3 (sizes × sets), and the common result fields."""
        common = {k: getattr(self, k) for k in ("success", "status", "message", "nit")}
        out = {key: getattr(self, attr) for attr, key in self._KEYS.items()}
        out["n_sets"] = int(self.o1.shape[1])
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in {**out, **common}.items()}

    @classmethod
    def from_dict(cls, data):
        if not isinstance(data, dict):
            raise OptcalError(f"a size file must be a JSON object, got {type(data).__name__}")
        missing = [key for key in cls._KEYS.values() if key not in data]
        if missing:
            raise OptcalError(f"size file: missing field(s) {', '.join(missing)}")
        kwargs = {attr: data[key] for attr, key in cls._KEYS.items()}
        try:
            for attr in ("sizes", "o1", "o3", "o1_mean", "o3_mean"):
                kwargs[attr] = np.asarray(kwargs[attr], dtype=float)
        except (TypeError, ValueError):
            raise OptcalError("size file: sizes, O1, O3, O1_mean and O3_mean must be numeric lists") from None
        kwargs["sizes"] = kwargs["sizes"].astype(int)
        common = {k: data[k] for k in ("success", "status", "message", "nit") if k in data}
        return cls(**kwargs, **common)


def random_set_indices(N, h, rng):
    """``h`` distinct pool indices drawn at random."""
    return rng.choice(N, size=h, replace=False)


def _indices_of(src, S):
    s = np.linalg.svd(src.exact(S).reshape(-1, src.m), compute_uv=False)
    idx = indices_from_singular_values(s, len(S))
    return idx["O1"], idx["O3"]


def _source(source, n_min=None, n_max=None):
    """Block source (exact blocks through ``exact``) and size range of a Problem, a Pool or blocks (N, q, m)."""
    from ._pool import ArrayBlocks, Pool

    if isinstance(source, Problem):
        source = Pool(source)
    if isinstance(source, Pool):
        problem = source.problem
        src = source.source
        n_min = problem.n_min if n_min is None else n_min
        n_max = problem.n_max if n_max is None else n_max
    else:
        J = np.asarray(source, dtype=float)
        if J.ndim != 3:
            raise OptcalError(f"expected a Problem, a Pool or Jacobian blocks (N, q, m), got shape {J.shape}")
        src = ArrayBlocks(J)
    return src, n_min, n_max


def select_size(source, *, n_min=None, n_max=None, n_sets=DEFAULT_SETS, threshold=DEFAULT_THRESHOLD, rng=0):
    """Random-set O1/O3 curves over h = n_min … n_max and the selected n and O1ˢ.

    Parameters
    ----------
    source : Problem, Pool or ndarray (N, q, m)
        The candidate pool: a problem (its grid pool), a :class:`~optcal.doe.Pool`, or Jacobian blocks.
    n_min, n_max : int, optional      the paper's n_L and n_M (default: the problem's; required for arrays)
    n_sets : int                      random sets per size (1 = the paper's single draw)
    threshold : float                 relative tolerance of the convergence rule (0 < threshold < 1)
    rng : int, Generator or None
    """
    src, n_min, n_max = _source(source, n_min, n_max)
    if n_min is None or n_max is None:
        raise OptcalError("select_size on Jacobian blocks needs n_min and n_max")
    n_sets = DEFAULT_SETS if n_sets is None else n_sets
    threshold = DEFAULT_THRESHOLD if threshold is None else threshold
    N = src.size
    if isinstance(n_sets, bool) or not isinstance(n_sets, (int, np.integer)) or n_sets < 1:
        raise OptcalError(f"n_sets must be a positive integer, got {n_sets!r}")
    if n_sets > 10_000:
        raise OptcalError(f"n_sets must be at most 10000 random sets per size, got {n_sets}")
    if not 0 < threshold < 1:
        raise OptcalError(f"threshold must be between 0 and 1, got {threshold}")
    n_max = min(n_max, N)
    if n_max < n_min:
        raise OptcalError(f"n_max = {n_max} is below n_min = {n_min}")
    rng = np.random.default_rng(rng)
    sizes = np.arange(n_min, n_max + 1)
    o1 = np.empty((sizes.size, n_sets))
    o3 = np.empty((sizes.size, n_sets))
    for a, h in enumerate(sizes):
        for b in range(n_sets):
            o1[a, b], o3[a, b] = _indices_of(src, random_set_indices(N, int(h), rng))
    o1_mean, o3_mean = o1.mean(axis=1), o3.mean(axis=1)
    upper = sizes >= (sizes[0] + sizes[-1]) / 2.0
    plateau = float(o1_mean[upper].mean())
    ok = o1_mean >= (1.0 - threshold) * plateau
    # smallest k with ok[k:] all true
    bad = np.flatnonzero(~ok)
    k = int(bad[-1] + 1) if bad.size else 0
    k = min(k, sizes.size - 1)
    n = int(sizes[k])
    o1_min = float(o1_mean[k:].mean())
    rule = (f"n = smallest size from which the mean O1 of {n_sets} random sets stays within "
            f"{100 * threshold:g} % of the plateau (mean O1 over h >= {(sizes[0] + sizes[-1]) / 2:g}); "
            f"O1_min = mean O1 over n <= h <= {int(sizes[-1])}")
    return SizeResult(sizes=sizes, o1=o1, o3=o3, o1_mean=o1_mean, o3_mean=o3_mean, plateau=plateau,
                      threshold=float(threshold), n=n, o1_min=o1_min, rule=rule, nit=int(o1.size),
                      message=f"n = {n}, O1_min = {o1_min:.6g} from {o1.size} random sets")


def o1_min_for(size_result, n):
    """O1ˢ for a user-chosen size n: the mean of the O1 curve over n ≤ h ≤ n_M."""
    sel = size_result.sizes >= n
    if not sel.any():
        raise OptcalError(f"n = {n} is above the largest size studied ({int(size_result.sizes[-1])})")
    return float(size_result.o1_mean[sel].mean())


def size_spread(source, sizes=(5, 10, 20), *, n_sets=50, rng=0):
    """The paper's V_P (eq. 33) of O1 and O3 over ``n_sets`` random sets of each size.

    ``source`` is a Problem, a :class:`~optcal.doe.Pool` or Jacobian blocks (N, q, m).

    V_P = (max − min) / min · 100 %. Returns ``{h: {"V_P_O1": ..., "V_P_O3": ..., "O1": [...],
    "O3": [...]}}`` with the samples sorted by O1 (as in Figures 7–9).
    """
    src, _, _ = _source(source)
    rng = np.random.default_rng(rng)
    out = {}
    for h in sizes:
        h = int(h)
        vals = np.array([_indices_of(src, random_set_indices(src.size, h, rng)) for _ in range(n_sets)])
        order = np.argsort(vals[:, 0], kind="stable")
        vals = vals[order]
        v_p = lambda x: float((x.max() - x.min()) / x.min() * 100.0) if x.min() > 0 else float("inf")
        out[h] = {"V_P_O1": v_p(vals[:, 0]), "V_P_O3": v_p(vals[:, 1]),
                  "O1": vals[:, 0].tolist(), "O3": vals[:, 1].tolist()}
    return out
