"""Exchange scoring against brute force, DETMAX against exhaustive search, certificates against both."""

import itertools
import math

import numpy as np
import pytest

import optcal as oc
from optcal.doe._pool import (Pool, add_lmin_exact, add_logdet_exact, add_logdet_lemma, information,
                                 logdet_threshold, o1_from_logdet, rayleigh_ritz_upper, slogdet_pd)
from optcal.doe.certificate import o1_upper_bound, o3_upper_bound
from optcal.doe.exchange import best_addition, best_removal, detmax, exchange_design


@pytest.fixture(scope="module")
def pool3():
    return Pool(oc.load_problem("paper_3dof"))  # 1728 candidates, m = 12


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
