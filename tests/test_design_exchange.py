"""Exchange scoring against brute force, DETMAX against exhaustive search, certificates against both."""

import itertools
import math

import numpy as np
import pytest

import optcal as oc
from reference import criterion_value
from optcal.doe._pool import (Pool, add_lmin_exact, add_logdet_exact, add_logdet_lemma, information, pd_factor,
                                 logdet_threshold, o1_from_logdet, rayleigh_ritz_upper, slogdet_pd)
from optcal.doe.certificate import o1_upper_bound, o3_upper_bound
from optcal.doe.exchange import best_addition, best_removal, detmax, exchange_design


@pytest.fixture(scope="module")
def pool4():
    return Pool(oc.load_problem("paper_4dof", grid_step=60 * oc.deg))  # 1296 candidates, m = 16


@pytest.fixture(scope="module")
def tiny():
    """64 candidates (90° grid, 3 joints): every 3-point design can be enumerated (41 664 of them)."""
    pool = Pool(oc.load_problem("paper_3dof", grid_step=90 * oc.deg))
    n = 3
    combos = np.array(list(itertools.combinations(range(pool.size), n)))
    B = np.matmul(np.swapaxes(pool.J, 1, 2), pool.J)
    Ms = B[combos].sum(axis=1)
    return pool, n, np.linalg.eigvalsh(Ms)[:, 0], slogdet_pd(Ms)


def _random_set(pool, n, seed):
    return np.sort(np.random.default_rng(seed).choice(pool.size, n, replace=False))


def test_determinant_lemma_matches_direct_determinants(pool4):
    S = _random_set(pool4, 5, 1)
    M = information(pool4.J[S])
    np.testing.assert_allclose(add_logdet_lemma(M, pool4.J), add_logdet_exact(M, pool4.J), rtol=0, atol=1e-9)


@pytest.mark.parametrize("p", [1, 2, 3, 6])
def test_rayleigh_ritz_bounds_are_upper_bounds(pool4, p):
    S = _random_set(pool4, 6, 2)
    M = information(pool4.J[S])
    exact = add_lmin_exact(M, pool4.J)
    ub = rayleigh_ritz_upper(M, pool4.J, p)
    assert np.all(ub >= exact - 1e-10 * np.trace(M))
    assert np.all(exact >= np.linalg.eigvalsh(M)[0] - 1e-10)  # additions never lower λmin


@pytest.mark.parametrize("which", ["pool3", "pool4"])
@pytest.mark.parametrize("o1s", [None, "tight"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pruned_addition_equals_brute_force(request, which, o1s, seed):
    pool = request.getfixturevalue(which)
    n = 8
    S = _random_set(pool, n, seed)
    M = information(pool.J[S])
    # "tight": the median O1 of the enlarged sets, so half the pool is infeasible
    ld = add_logdet_exact(M, pool.J)
    thr = -math.inf if o1s is None else float(np.median(ld)) + 1e-7  # no candidate within rounding of it
    stats = {}
    fast = best_addition(pool.J, S, M, "O3", thr, prune=True, p=3, stats=stats)
    brute = best_addition(pool.J, S, M, "O3", thr, prune=False)
    # independent brute force: exact λmin of every feasible candidate outside S, first maximum
    lm = add_lmin_exact(M, pool.J)
    ok = np.ones(pool.size, bool)
    ok[S] = False
    ok &= ld >= thr - 1e-9 if np.isfinite(thr) else ok
    ref = int(np.flatnonzero(ok)[np.argmax(lm[ok])])
    assert fast == brute
    assert fast[0] == ref
    assert stats["evaluated"] < pool.size  # the bounds pruned something


def test_o1_addition_and_removal_match_direct_evaluation(pool3):
    S = _random_set(pool3, 6, 3)
    M = information(pool3.J[S])
    i, v = best_addition(pool3.J, S, M, "O1")
    ld = add_logdet_exact(M, pool3.J)
    ld[S] = -np.inf
    assert i == int(np.argmax(ld))
    np.testing.assert_allclose(v, ld.max(), atol=1e-9)
    r, lm_r, ld_r = best_removal(pool3.J, S, M, "O3")
    direct = [np.linalg.eigvalsh(information(pool3.J[S[S != k]]))[0] for k in S]
    assert r == int(S[int(np.argmax(direct))])
    np.testing.assert_allclose(lm_r, max(direct), rtol=1e-10)


def test_detmax_compared_with_exhaustive_search(tiny):
    pool, n, lm, ld = tiny
    best = math.sqrt(lm.max())
    r = exchange_design(pool.J, n, None, "O3", n_tries=6, rng=0)
    assert r.o3 <= best + 1e-12
    assert r.o3 >= 0.98 * best  # measured: 0.5564 vs the optimum 0.5573 (99.8 %)
    r1 = exchange_design(pool.J, n, None, "O1", n_tries=6, rng=0)
    best_o1 = o1_from_logdet(ld.max(), n, pool.m)
    assert best_o1 * 0.98 <= r1.o1 <= best_o1 + 1e-12


def test_constrained_detmax_meets_o1_and_stays_below_the_constrained_optimum(tiny):
    pool, n, lm, ld = tiny
    o1s = float(o1_from_logdet(np.quantile(ld[np.isfinite(ld)], 0.99), n, pool.m))  # 1 % of designs qualify
    feasible = ld >= logdet_threshold(o1s, n, pool.m)
    r = exchange_design(pool.J, n, o1s, "O3", n_tries=6, rng=0)
    assert r.feasible and r.o1 >= o1s
    assert r.o3 <= math.sqrt(lm[feasible].max()) + 1e-12


def test_exchange_strictly_improves_from_its_start(pool3):
    S0 = _random_set(pool3, 7, 5)
    M0 = information(pool3.J[S0])
    r = detmax(pool3.J, S0, None, "O3")
    assert r.lmin >= np.linalg.eigvalsh(M0)[0]
    assert len(set(r.indices.tolist())) == 7
    np.testing.assert_allclose(r.o3, oc.observability_indices(pool3.J[r.indices])["O3"], rtol=1e-10)


def test_certificates_bound_every_design_of_the_tiny_pool(tiny):
    pool, n, lm, ld = tiny
    for seed in range(3):
        r = exchange_design(pool.J, n, None, "O3", n_tries=2, rng=seed)
        M = pool.M(r.indices)
        e = o3_upper_bound(pool.J, n, M)
        assert e["O3_upper"] >= math.sqrt(lm.max()) - 1e-12
        assert e["O3_upper_nmax"] >= e["O3_upper"] - 1e-12
        assert o1_upper_bound(pool.J, n, [M]) >= o1_from_logdet(ld.max(), n, pool.m) - 1e-12
    # any E gives a valid bound, even one from a random (poor) design
    M_rand = pool.M(_random_set(pool, n, 9))
    assert o3_upper_bound(pool.J, n, M_rand)["O3_upper"] >= math.sqrt(lm.max()) - 1e-12


# ---------------------------------------------------------------------------------------------------------
# Criteria O3, D, A, V in the exchange

from optcal.doe import _pool as pool_module  # noqa: E402
from optcal.doe.criteria import validation_weight  # noqa: E402


@pytest.fixture(scope="module")
def pool500(pool4):
    """500 candidates of the 60°-grid 4-DOF pool, and a validation weight from 40 other candidates."""
    rng = np.random.default_rng(7)
    idx = rng.permutation(pool4.size)
    return pool4.J[np.sort(idx[:500])], validation_weight(pool4.J[idx[500:540]])


def _exhaustive_addition(name, J, S, M, thr, W):
    vals = np.array([criterion_value(name, M + Jc.T @ Jc, W) for Jc in J])
    lds = np.array([np.linalg.slogdet(M + Jc.T @ Jc)[1] for Jc in J])
    ok = np.ones(len(J), bool)
    ok[S] = False
    ok &= lds >= thr
    vals = np.where(ok, vals, -np.inf)
    return vals


def _assert_same_pick(i, v, vals):
    order = np.argsort(-vals)
    best, second = vals[order[0]], vals[order[1]]
    np.testing.assert_allclose(v, best, rtol=1e-9)
    if best - second > 1e-9 * abs(best):  # a unique maximum: the same candidate
        assert i == int(order[0])
    else:
        assert vals[i] >= best - 1e-9 * abs(best)


@pytest.mark.parametrize("name", ["O3", "D", "A", "V"])
@pytest.mark.parametrize("constrained", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_every_criterion_picks_the_exhaustive_best_addition(pool500, name, constrained, seed):
    J, W = pool500
    S = np.sort(np.random.default_rng(seed).choice(len(J), 7, replace=False))
    M = information(J[S])
    lds = np.array([np.linalg.slogdet(M + Jc.T @ Jc)[1] for Jc in J])
    thr = float(np.median(lds)) + 1e-7 if constrained else -math.inf
    Wc = W if name == "V" else None
    vals = _exhaustive_addition(name, J, S, M, thr, Wc)
    i, v = best_addition(J, S, M, name, thr, W=Wc)
    _assert_same_pick(i, v, vals)


@pytest.mark.parametrize("name", ["O3", "D", "A", "V"])
@pytest.mark.parametrize("seed", [0, 1])
def test_every_criterion_picks_the_exhaustive_best_removal(pool500, name, seed):
    J, W = pool500
    S1 = np.sort(np.random.default_rng(seed + 10).choice(len(J), 9, replace=False))
    M1 = information(J[S1])
    Wc = W if name == "V" else None
    vals = np.array([criterion_value(name, M1 - J[k].T @ J[k], Wc) for k in S1])
    lds = np.array([np.linalg.slogdet(M1 - J[k].T @ J[k])[1] for k in S1])
    for thr in (-math.inf, float(np.median(lds)) + 1e-7):
        v = np.where(lds >= thr, vals, -np.inf)
        r, lm, ld = best_removal(J, S1, M1, name, thr, W=Wc)
        k = int(np.flatnonzero(S1 == r)[0])
        assert v[k] >= v.max() - 1e-9 * abs(v.max())
        np.testing.assert_allclose(ld, lds[k], rtol=1e-9)
        np.testing.assert_allclose(lm, np.linalg.eigvalsh(M1 - J[r].T @ J[r])[0], rtol=1e-9, atol=1e-12)


@pytest.fixture(scope="module")
def tiny40():
    """40 candidates of the 90°-grid 3-DOF pool (m = 12): all 9 880 designs of n = 3, every criterion."""
    pool = Pool(oc.load_problem("paper_3dof", grid_step=90 * oc.deg))
    rng = np.random.default_rng(3)
    J = pool.J[np.sort(rng.choice(pool.size, 40, replace=False))]
    W = validation_weight(pool.J[:20])
    combos = np.array(list(itertools.combinations(range(40), 3)))
    B = np.matmul(np.swapaxes(J, 1, 2), J)
    Ms = B[combos].sum(axis=1)
    lam, U = np.linalg.eigh(Ms)
    ok = lam[:, 0] > 1e-9 * lam[:, -1]  # numerically nonsingular designs
    ld = np.where(ok, np.sum(np.log(np.abs(lam)), axis=1), -np.inf)
    h = np.einsum("kji,jl,kli->ki", U, W, U)  # (UᵀWU)_ii
    with np.errstate(divide="ignore"):
        vals = {"O3": lam[:, 0], "D": ld,
                "A": np.where(ok, -np.sum(1.0 / np.abs(lam), axis=1), -np.inf),
                "V": np.where(ok, -np.sum(h / np.abs(lam), axis=1), -np.inf)}
    return J, W, combos, vals, ld


def _index(name, value, m=12):
    """The criterion's natural index (O3 = √λmin, O1 ∝ det^(1/2m), trace) for ratios."""
    return {"O3": math.sqrt(max(value, 0.0)), "D": math.exp(value / (2 * m)), "A": -value, "V": -value}[name]


@pytest.mark.parametrize("name", ["O3", "D", "A", "V"])
def test_detmax_reaches_the_exhaustive_optimum_on_a_tiny_pool(tiny40, name):
    J, W, combos, vals, ld = tiny40
    Wc = W if name == "V" else None
    r = exchange_design(J, 3, None, name, W=Wc, n_tries=20, rng=0)
    best = vals[name].max()
    np.testing.assert_allclose(r.value, criterion_value(name, information(J[r.indices]), Wc), rtol=1e-10)
    assert r.value <= best + 1e-9 * abs(best)
    ratio = _index(name, r.value) / _index(name, best)
    # measured (seed 0, 20 tries; DETMAX is a local search): O3 99.91 %, O1 100 %, tr M⁻¹ 100 %,
    # tr(W M⁻¹) 102.7 % (larger is worse) of the exhaustive optimum
    assert (ratio >= 0.99) if name in ("O3", "D") else (ratio <= 1.04)


@pytest.mark.parametrize("name", ["O3", "D", "A", "V"])
def test_constrained_detmax_on_a_tiny_pool(tiny40, name):
    J, W, combos, vals, ld = tiny40
    Wc = W if name == "V" else None
    o1s = float(o1_from_logdet(np.quantile(ld[np.isfinite(ld)], 0.9), 3, J.shape[2]))  # 10 % of designs qualify
    feasible = ld >= logdet_threshold(o1s, 3, J.shape[2])
    r = exchange_design(J, 3, o1s, name, W=Wc, n_tries=20, rng=0)
    assert r.feasible and r.o1 >= o1s
    best = vals[name][feasible].max()
    assert r.value <= best + 1e-9 * abs(best)
    ratio = _index(name, r.value) / _index(name, best)
    # measured (seed 0, 20 tries): O3 99.997 %, O1 100 %, tr M⁻¹ 100 %, tr(W M⁻¹) 100.09 % of the constrained optimum
    assert (ratio >= 0.99) if name in ("O3", "D") else (ratio <= 1.01)


def test_criterion_names_any_case_give_the_same_design(pool3):
    a = exchange_design(pool3.J, 6, None, "O3", n_tries=2, rng=1)
    b = exchange_design(pool3.J, 6, None, "o3", n_tries=2, rng=1)
    assert a.indices.tolist() == b.indices.tolist() and b.criterion == "O3"
    d = [exchange_design(pool3.J, 6, None, c, n_tries=2, rng=1) for c in ("D", "d", "O1", "o1")]
    assert all(x.indices.tolist() == d[0].indices.tolist() for x in d) and d[0].criterion == "D"
    assert d[0].logdet >= a.logdet - 1e-9 and a.lmin >= d[0].lmin - 1e-12  # each is best at its own criterion


@pytest.mark.parametrize("kwargs, match", [
    ({"criterion": "E"}, "unknown criterion"), ({"criterion": "o2"}, "expected one of O3, D, A, V"),
    ({"criterion": "V"}, "needs the validation weight"), ({"n_tries": 0}, "n_tries"),
    ({"n_tries": 2.5}, "n_tries"), ({"init": ("sideways",)}, "initial-set method"), ({"o1_min": -1.0}, "O1_min"),
    ({"o1_min": "high"}, "O1_min"), ({"criterion": "A", "W": np.eye(12)}, "only by criterion V")])
def test_exchange_design_bad_input_is_one_line_error(pool3, kwargs, match):
    with pytest.raises(oc.OptcalError, match=match) as e:
        exchange_design(pool3.J, 6, **kwargs)
    assert "\n" not in str(e.value)


def test_rank_deficient_start_uses_the_ridge_not_full_determinants(pool4, monkeypatch):
    """Two configurations (12 rows, 16 parameters): log det is finite from round-off but Cholesky fails."""
    S = np.sort(np.random.default_rng(0).choice(pool4.size, 2, replace=False))
    M = information(pool4.J[S])
    sign, _ = np.linalg.slogdet(M)
    assert sign > 0  # a finite log det from round-off (seed chosen so)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(M)
    calls = []
    real = pool_module.add_logdet_exact
    monkeypatch.setattr(pool_module, "add_logdet_exact", lambda *a, **k: calls.append(1) or real(*a, **k))
    i, v = best_addition(pool4.J, S, M, "D")
    best_addition(pool4.J, S, M, "O3", logdet_min=-50.0)
    best_addition(pool4.J, S, M, "A")
    r = detmax(pool4.J, np.append(S, [5, 100, 700]), None, "D")
    assert calls == []
    # the ridge choice ranks the candidates as log det(M + εI + B_c) does, computed directly
    F = pd_factor(M)
    assert F.ridge > 0
    direct = add_logdet_exact(M + F.ridge * np.eye(16), pool4.J)
    direct[S] = -np.inf
    assert i == int(np.argmax(direct))
    assert r.feasible and np.isfinite(r.logdet)


# --- the minimum-separation mask, kept up to date as configurations enter and leave -----------------------

from optcal.doe import exchange as exchange_module  # noqa: E402


def _brute_separated(Q, members, delta, revolute):
    """Reference: every pair by hand, a revolute joint's difference wrapped by the complex angle."""
    ok = np.ones(len(Q), dtype=bool)
    for k in range(len(Q)):
        for i in members:
            d = Q[k] - Q[i]
            d = np.where(revolute, np.angle(np.exp(1j * d)), d)
            if float(d @ d) < delta * delta * (1 - 1e-9):
                ok[k] = False
    return ok


def test_separation_mask_follows_additions_and_removals():
    rng = np.random.default_rng(3)
    Q = rng.uniform(-2 * np.pi, 2 * np.pi, (300, 4))
    Q[:, 3] = rng.uniform(0.0, 0.5, 300)  # a prismatic joint [m]
    revolute = np.array([True, True, True, False])
    delta = 1.5
    members = list(rng.choice(300, 3, replace=False))
    mask = exchange_module._SeparationMask((Q, delta, revolute), members)
    for step in range(12):  # exchanges: one in, one out
        if step % 3 == 2:
            out = members.pop(int(rng.integers(len(members))))
            mask.remove(out)
        else:
            i = int(rng.integers(300))
            members.append(i)
            mask.add(i)
        expected = _brute_separated(Q, members, delta, revolute)
        assert 0 < expected.sum() < 300  # the separation excludes some candidates, not all
        np.testing.assert_array_equal(mask.allowed, expected)
    assert exchange_module._SeparationMask(None).allowed is None


class _RecomputedMask:
    """The mask as it was: recomputed from every member at every call (:func:`separated`)."""

    def __init__(self, separation, S=()):
        self.separation, self.members = separation, [int(i) for i in np.asarray(S, dtype=int)]

    def add(self, i):
        if self.separation is not None:
            self.members.append(int(i))

    def remove(self, i):
        if self.separation is not None:
            self.members.remove(int(i))

    @property
    def allowed(self):
        if self.separation is None:
            return None
        Q, delta, revolute = exchange_module._unpack(self.separation)
        return exchange_module.separated(Q, self.members, delta, revolute)


@pytest.fixture(scope="module")
def sampled_ur5e():
    problem = oc.load_problem("ur5e")
    return problem, oc.candidate_pool(problem, "sample:1500", rng=2)


@pytest.mark.parametrize("criterion, delta, seed", [("D", 2.5, 0), ("D", 3.0, 2), ("O3", 2.0, 1)])
def test_exchange_with_separation_same_design_as_the_recomputed_mask(sampled_ur5e, monkeypatch, criterion, delta,
                                                                      seed):
    problem, pool = sampled_ur5e
    separation = (pool.Q, delta, problem.robot.revolute)
    kw = {"n_tries": 2, "init": ("incremental", "decreasing"), "rng": seed}
    free = exchange_design(pool, 12, None, criterion, **kw)
    new = exchange_design(pool, 12, None, criterion, separation=separation, **kw)
    monkeypatch.setattr(exchange_module, "_SeparationMask", _RecomputedMask)
    old = exchange_design(pool, 12, None, criterion, separation=separation, **kw)
    assert new.indices.tolist() == old.indices.tolist() and new.nit == old.nit
    assert free.indices.tolist() != new.indices.tolist()  # the separation changes the design here
    for a, b in itertools.combinations(new.indices, 2):  # and the design keeps it (reference distances)
        d = pool.Q[a] - pool.Q[b]
        d = np.where(problem.robot.revolute, np.angle(np.exp(1j * d)), d)
        assert d @ d >= delta * delta * (1 - 1e-9)


def _incremental_by_full_passes(J, n, start, separation=None):
    """Reference: the incremental initial set with a full best_addition pass (and a recomputed mask) per step."""
    S = [int(i) for i in start]
    while len(S) < n:
        allowed = None if separation is None else exchange_module.separated(separation[0], S, *separation[1:])
        i, _ = best_addition(J, S, information(J[np.array(S)]), "D", allowed=allowed)
        S.append(i)
    return np.sort(np.array(S))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lazy_incremental_start_equals_full_passes(seed):
    """The lazy greedy (stale gains as bounds) makes the choices of a full pass per step, ties included."""
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((3000, 3, 12))
    J[2000:2500] = J[100:600]  # exact duplicates: ties go to the smallest index
    Q = rng.uniform(-np.pi, np.pi, (3000, 3))
    start = rng.choice(3000, 2, replace=False)  # 6 rows < 12 parameters: the first steps need the ridge
    for separation in (None, (Q, 0.8, np.array([True, True, False]))):
        lazy = exchange_module._complete_incremental(J, 15, start, separation)
        assert lazy.tolist() == _incremental_by_full_passes(J, 15, start, separation).tolist()
