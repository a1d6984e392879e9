"""Candidate pools that scale: sources, compact storage, batched q×q kernels, memory refusal, screening.

References: numpy/LAPACK per matrix (slogdet, eigvalsh, solve) for the batched kernels; the float64 pool for
the float32 and recomputed pools; exhaustive enumeration for the certificate of a float32 pool; the
stratification property of scrambled Sobol points; the CSV values themselves for user pools.
"""

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import optcal as oc
from optcal.cli import main
from optcal.doe import _pool, candidate_pool, certify, exchange_design, parse_pool_spec, select_size
from optcal.doe._pool import (ArrayBlocks, beats, information, ldl_entries, logdet_pd_entries, negative_count_entries,
                              pd_factor, plan_storage, reference_kernels, stack_entries, update_terms)
from optcal.doe.exchange import best_addition, best_removal


@pytest.fixture(scope="module")
def p4():
    return oc.load_problem("paper_4dof")


@pytest.fixture(scope="module")
def ur5e():
    return oc.load_problem("ur5e")


# ----------------------------------------------------------------------------------------------------------
# Sources

def test_uniform_sample_is_seeded_and_inside_the_limits(ur5e):
    a = candidate_pool(ur5e, "sample:3000", rng=7, storage="recompute")
    b = candidate_pool(ur5e, "sample:3000", rng=7, storage="recompute")
    c = candidate_pool(ur5e, "sample:3000", rng=8, storage="recompute")
    assert a.Q.shape == (3000, 6) and np.array_equal(a.Q, b.Q) and not np.array_equal(a.Q, c.Q)
    lims = ur5e.robot.limits
    assert np.all(a.Q >= lims[:, 0]) and np.all(a.Q <= lims[:, 1])
    # uniform: every joint's values spread over its whole range (each tenth holds 10 % ± 3 %)
    u = (a.Q - lims[:, 0]) / (lims[:, 1] - lims[:, 0])
    counts = np.stack([np.histogram(u[:, j], bins=10, range=(0, 1))[0] for j in range(6)])
    assert np.all(np.abs(counts - 300) < 90)
    assert a.describe() == ("random sample of 3 000 configurations (uniform within the joint limits, seed 7)")
    assert a.kind == "sample" and "sample" in a.scope()


def test_sobol_sample_rounds_up_to_a_power_of_two_and_is_stratified(ur5e):
    pool = candidate_pool(ur5e, "sobol:1000", rng=0, storage="recompute")
    assert pool.size == 1024
    assert pool.describe() == ("Sobol sample of 1 024 configurations (scrambled, within the joint limits, seed 0; "
                               "1 000 requested, rounded up to 2^10)")
    lims = ur5e.robot.limits
    u = (pool.Q - lims[:, 0]) / (lims[:, 1] - lims[:, 0])
    assert np.all((u >= 0) & (u < 1))
    # the first 2^k points of a (scrambled) Sobol sequence put exactly one point in each of 2^k equal slices
    # of every coordinate, and 4 in each of the 16×16 cells of the first two coordinates' 2-D projection
    for j in range(6):
        assert np.array_equal(np.bincount(np.floor(u[:, j] * 1024).astype(int), minlength=1024), np.ones(1024))
    cells = np.floor(u[:, 0] * 16).astype(int) * 16 + np.floor(u[:, 1] * 16).astype(int)
    assert np.array_equal(np.bincount(cells, minlength=256), np.full(256, 4))
    again = candidate_pool(ur5e, "sobol:1024", rng=0, storage="recompute")
    assert np.array_equal(again.Q, pool.Q) and "rounded" not in again.describe()
    assert not np.array_equal(candidate_pool(ur5e, "sobol:1024", rng=1, storage="recompute").Q, pool.Q)


def test_csv_pool_matches_columns_by_name(p4, tmp_path):
    rng = np.random.default_rng(0)
    q_deg = rng.uniform(-170, 170, size=(40, 4))
    path = tmp_path / "pendant.csv"
    order = [2, 0, 3, 1]  # columns in another order than q1..q4
    lines = [",".join(f"q{j + 1}_deg" for j in order)] + [",".join(f"{row[j]:.9f}" for j in order) for row in q_deg]
    path.write_text("\n".join(lines) + "\n")
    pool = candidate_pool(p4, path)
    np.testing.assert_allclose(np.degrees(pool.Q), q_deg, atol=1e-8)
    np.testing.assert_allclose(pool.J, p4.model.jacobian_batch(np.radians(q_deg)), rtol=0, atol=1e-9)
    assert pool.describe() == f"user pool from {path} (40 configurations)"
    assert pool.kind == "user" and "user list" in pool.scope()
    r = oc.design(p4, 8, 0.8, pool=pool, shrink=False, polish=False, n_tries=2, certificate="none")
    assert set(map(tuple, np.round(np.degrees(r.Q), 6))) <= set(map(tuple, np.round(q_deg, 6)))


def test_csv_pool_row_outside_the_limits_is_one_line(ur5e, tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n0,-90,0,0,0,0\n0,45,0,0,0,0\n")
    with pytest.raises(oc.OptcalError) as exc:
        candidate_pool(ur5e, str(path))
    msg = str(exc.value)
    assert "\n" not in msg and "configuration 2" in msg and "q2" in msg and "outside its limits" in msg


@pytest.mark.parametrize("spec, match", [
    ("sample:0", "between 1 and"), ("sample:abc", "whole number"), ("sample:1.5", "whole number"),
    ("sobol:-4", "between 1 and"), ("sample:", "whole number"), ("nowhere.csv", "pool file not found"),
    ("grid:5", "unknown candidate pool"), ("lattice", "unknown candidate pool"), ("", "a candidate pool is")])
def test_bad_pool_specs_are_one_line(spec, match):
    with pytest.raises(oc.OptcalError, match=match) as exc:
        parse_pool_spec(spec)
    assert "\n" not in str(exc.value)


def test_pool_spec_forms():
    assert parse_pool_spec("grid") == ("grid", None)
    assert parse_pool_spec(" Sample:1e5 ") == ("sample", 100000)
    assert parse_pool_spec("sobol:1_000") == ("sobol", 1000)


@pytest.mark.parametrize("command", ["design", "size", "simulate"])
@pytest.mark.parametrize("spec", ["sample:0", "sample:abc", "missing.csv"])
def test_cli_bad_pool_is_exit_2_one_line(command, spec, capsys, tmp_path):
    out = tmp_path / "out.json"
    extra = {"design": ["--out", str(out)], "size": [], "simulate": ["--random", "5"]}[command]
    assert main([command, "paper_3dof", "--pool", spec, *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--pool" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_design_and_size_on_a_sampled_pool(tmp_path, capsys):
    out = tmp_path / "d.json"
    args = ["design", "paper_3dof", "--pool", "sobol:2048", "--n-poses", "6", "--o1-min", "0.9", "--tries", "2",
            "--quiet", "--seed", "3", "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "pool: Sobol sample of 2 048 configurations" in text and "seed 3" in text
    d = oc.read_design(out)
    assert d.stages["pool"]["size"] == 2048 and d.certificate["pool"].startswith("Sobol sample of 2 048")
    assert "cover designs drawn from this sample only" in d.certificate["note"]
    assert main(args[:-2] + ["--json"]) == 0  # same seed, same pool, same design
    assert np.allclose(np.array(__import__("json").loads(capsys.readouterr().out)["configurations_deg"]),
                       d.q_deg, atol=1e-9)
    assert main(["size", "paper_3dof", "--pool", "sample:5000", "--sets", "2", "--vp-sizes", "", "--json"]) == 0
    s = __import__("json").loads(capsys.readouterr().out)
    assert s["pool"].startswith("random sample of 5 000 configurations")


# ----------------------------------------------------------------------------------------------------------
# Storage: float32 and recomputed blocks give the float64 pool's results

@pytest.fixture(scope="module")
def pools20k(ur5e):
    """The same 20 000 sampled ur5e configurations stored three ways."""
    return {s: candidate_pool(ur5e, "sample:20000", rng=3, storage=s) for s in ("float64", "float32", "recompute")}


def test_storage_kinds_and_recomputed_blocks_are_bitwise_equal(pools20k):
    p64, p32, prc = pools20k["float64"], pools20k["float32"], pools20k["recompute"]
    assert p64.J.dtype == np.float64 and p32.J.dtype == np.float32 and prc.storage == "recompute"
    with pytest.raises(oc.OptcalError, match="keeps no Jacobian blocks"):
        prc.J
    idx = np.array([19999, 0, 7, 12345, 7])
    assert np.array_equal(p32.blocks(idx), p64.J[idx]) and np.array_equal(prc.blocks(idx), p64.J[idx])
    np.testing.assert_allclose(p32.J, p64.J, rtol=2 ** -24, atol=0)
    np.testing.assert_allclose(p32.source.norm2, np.einsum("kqm,kqm->k", p64.J, p64.J), rtol=1e-13)
    assert "float32" in p32.describe() and "float32" not in p64.describe()


@pytest.mark.parametrize("name", ["O3", "D", "A", "V"])
def test_compact_pools_pick_the_float64_additions_and_removals(pools20k, name):
    p64 = pools20k["float64"]
    rng = np.random.default_rng({"O3": 0, "D": 1, "A": 2, "V": 3}[name])
    W = oc.doe.validation_weight(p64.J[:50]) if name == "V" else None
    for trial in range(2):
        S = np.sort(rng.choice(p64.size, 9, replace=False))
        M = p64.M(S)
        ld = np.sort(_pool.add_logdet_lemma(M, p64.J))
        for thr in (-math.inf, float(ld[len(ld) // 2]) + 1e-7):
            ref = best_addition(p64, S, M, name, thr, W=W)
            for storage in ("float32", "recompute"):
                got = best_addition(pools20k[storage], S, M, name, thr, W=W)
                assert got == ref, (storage, thr)
        S1 = np.append(S, ref[0])
        M1 = p64.M(S1)
        assert best_removal(pools20k["float32"], S1, M1, name, W=W) == best_removal(p64, S1, M1, name, W=W)


def test_compact_pools_give_the_float64_designs(ur5e, pools20k):
    """The whole exchange (size selection's n and O1s, O3 under O1 >= O1s, and D) on the three storages."""
    size = select_size(pools20k["float64"], rng=0, n_sets=5)
    assert select_size(pools20k["float32"], rng=0, n_sets=5).o1_min == size.o1_min
    for crit, o1, storages in (("O3", size.o1_min, ("float32", "recompute")), ("D", None, ("float32",))):
        ref = exchange_design(pools20k["float64"], size.n, o1, crit, n_tries=2, n_start=ur5e.n_min, rng=1)
        for storage in storages:
            got = exchange_design(pools20k[storage], size.n, o1, crit, n_tries=2, n_start=ur5e.n_min, rng=1)
            assert got.indices.tolist() == ref.indices.tolist() and got.value == ref.value, (crit, storage)
            assert got.lmin == ref.lmin and got.logdet == ref.logdet


def test_sigma_weighted_exchange_on_compact_pools_equals_weighting_the_float64_blocks(ur5e, pools20k):
    """A σ-weighted criterion with O1 of the unweighted rows (the pipeline's J / J_o1 pair): the weighted
    float32 and recomputed sources give the design of the explicitly weighted float64 array."""
    from optcal.doe._pool import weighted_blocks

    p64 = pools20k["float64"]
    w = np.array([1e6] * 3 + [1e3] * 3)            # 1/σ: 1 µm, 1 mrad
    Jw = p64.J * w[:, None]                        # the reference: weighted by hand
    assert np.array_equal(weighted_blocks(p64, w).array, Jw)
    assert np.array_equal(weighted_blocks(pools20k["float32"], w).exact(np.arange(5)), Jw[:5])
    W = oc.doe.validation_weight(p64.J[:50])
    size = select_size(p64, rng=0, n_sets=5)
    ref = exchange_design(Jw, size.n, size.o1_min, "V", W=W, n_tries=2, n_start=ur5e.n_min, rng=1, J_o1=p64.J)
    assert ref.feasible and ref.o1 >= size.o1_min
    for storage in ("float32", "recompute"):
        src = pools20k[storage]
        got = exchange_design(weighted_blocks(src, w), size.n, size.o1_min, "V", W=W, n_tries=2,
                              n_start=ur5e.n_min, rng=1, J_o1=src)
        assert got.indices.tolist() == ref.indices.tolist() and got.value == ref.value, storage
        assert got.o1 == ref.o1


def test_distance_weights_of_compact_pools_equal_the_float64_ones(ur5e, pools20k):
    """Per-candidate σ (20 µm + 5 ppm of each point's distance, plain-numpy kinematics): the weights of the
    float32 and recomputed pools equal the float64 pool's, their weighted exact blocks equal the float64
    weighted blocks, the float32 stored blocks are the rounded blocks times the same weights (so the
    rounding margins bound them), and the exchange picks the same design from the float32 pool."""
    import reference
    from optcal.doe import RowWeights
    from optcal.doe._pool import weighted_blocks

    rw = RowWeights(2e-5, 1.75e-4, 5.0, 6)
    p64 = pools20k["float64"]
    w64 = rw.at(ur5e.model, p64.Q)
    for storage in ("float32", "recompute"):
        np.testing.assert_array_equal(rw.at(ur5e.model, pools20k[storage].Q), w64)
    d = np.array([np.linalg.norm(reference.fk(ur5e.robot, q, ur5e.model.nominal)[:3, 3]) for q in p64.Q[:20]])
    np.testing.assert_allclose(w64[:20, 0], 1 / (2e-5 + 5e-6 * d), rtol=1e-12)
    assert w64[:, 0].max() > 1.05 * w64[:, 0].min()          # the weights differ between candidates
    Jw = p64.J * w64[:, :, None]                             # the reference: weighted by hand
    assert np.array_equal(weighted_blocks(p64, w64).array, Jw)
    idx = np.arange(0, p64.size, 997)
    src32 = weighted_blocks(pools20k["float32"], w64)
    for storage in ("float32", "recompute"):
        assert np.array_equal(weighted_blocks(pools20k[storage], w64).exact(idx), Jw[idx]), storage
    assert np.array_equal(src32.stored(idx), pools20k["float32"].J[idx].astype(float) * w64[idx][:, :, None])
    exact = np.einsum("kqm,kqm->k", Jw, Jw)
    assert np.all(src32.norm2 >= exact) and np.all(src32.norm2 <= exact * (1 + 1e-6))
    W = oc.doe.validation_weight(p64.J[:50])
    ref = exchange_design(Jw, 8, None, "V", W=W, n_tries=1, n_start=ur5e.n_min, rng=1)
    got = exchange_design(src32, 8, None, "V", W=W, n_tries=1, n_start=ur5e.n_min, rng=1)
    assert got.indices.tolist() == ref.indices.tolist() and got.value == ref.value   # (recomputed: exact, above)
    with pytest.raises(oc.OptcalError, match="row weights must have shape"):
        weighted_blocks(p64, w64[:10])
    with pytest.raises(oc.OptcalError, match="positive finite"):
        weighted_blocks(p64, -w64)


def test_certificate_of_a_float32_pool_bounds_every_design(tmp_path):
    """64 candidates stored in float32: the bounds with rounding margins exceed the exhaustive optima."""
    problem = oc.load_problem("paper_3dof", grid_step=90 * oc.deg)
    p64 = oc.Pool(problem)
    p32 = oc.Pool(problem, storage="float32")
    n = 3
    combos = np.array(list(itertools.combinations(range(p64.size), n)))
    B = np.matmul(np.swapaxes(p64.J, 1, 2), p64.J)
    Ms = B[combos].sum(axis=1)
    lam = np.linalg.eigvalsh(Ms)
    sign, ld = np.linalg.slogdet(Ms)
    best_o3 = math.sqrt(lam[:, 0].max())
    best_o1 = float(oc.doe._pool.o1_from_logdet(np.where(sign > 0, ld, -np.inf).max(), n, p64.m))
    k = int(np.argmax(lam[:, 0]))
    M = Ms[k]
    c32 = certify(p32, n, M, best_o3, mode="quick", pool_label=p32.describe(), pool_scope=p32.scope())
    c64 = certify(p64, n, M, best_o3, mode="quick", pool_label=p64.describe())
    assert c32["O3_upper"] >= best_o3 * (1 - 1e-12) and c32["O1_upper"] >= best_o1 * (1 - 1e-12)
    np.testing.assert_allclose(c32["O3_upper"], c64["O3_upper"], rtol=1e-4)
    assert c32["pool"].endswith("Jacobian blocks stored in float32") and "rigorous margin" in c32["note"]
    assert "rigorous margin" not in c64["note"] and "grid only" in c32["note"]



@pytest.mark.parametrize("name", ["A", "V"])
def test_weighted_trace_bounds_of_a_float32_pool_are_below_every_design(name):
    """σ-weighted A and V bounds from float32 blocks read through the weighting source: below the exhaustive
    minimum of tr(W M_w⁻¹) over every 3-configuration design of the 64 candidates."""
    from optcal.doe._pool import weighted_blocks

    problem = oc.load_problem("paper_3dof", grid_step=90 * oc.deg)
    p64 = oc.Pool(problem)
    p32 = oc.Pool(problem, storage="float32")
    n = 3
    w = np.array([1e6] * 3 + [1e3] * 3)
    W = oc.doe.validation_weight(p64.J[::7]) if name == "V" else np.eye(p64.m)
    Jw = p64.J * w[:, None]
    combos = np.array(list(itertools.combinations(range(p64.size), n)))
    Ms = np.matmul(np.swapaxes(Jw, 1, 2), Jw)[combos].sum(axis=1)
    lam = np.linalg.eigvalsh(Ms)
    ok = lam[:, 0] > 1e-9 * lam[:, -1]
    traces = np.einsum("ij,kji->k", W, np.linalg.inv(Ms[ok]))
    best = float(traces.min())
    k = np.flatnonzero(ok)[int(np.argmin(traces))]
    M = information(p64.J[combos[k]])
    o3 = math.sqrt(max(np.linalg.eigvalsh(M)[0], 0.0))
    kw = dict(mode="quick", criterion=name, W=W if name == "V" else None, value=best)
    cert = certify(p32, n, M, o3, J_weighted=weighted_blocks(p32, w), **kw)[name]
    ref = certify(p64, n, M, o3, J_weighted=weighted_blocks(p64, w), **kw)[name]
    assert cert["trace_lower"] <= best * (1 + 1e-12) and cert["design_gap_percent"] >= -1e-9
    assert ref["trace_lower"] <= best * (1 + 1e-12)
    assert 0 < cert["trace_lower"] <= cert["relaxed_trace"] * (1 + 1e-12)   # below the relaxed optimum reached


# ----------------------------------------------------------------------------------------------------------
# Batched q×q kernels against LAPACK, matrix by matrix

def _stack(seed, k, q, kind):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(k, q, q))
    if kind == "spd":
        A = np.matmul(X, np.swapaxes(X, 1, 2)) + 1e-3 * np.eye(q)
    elif kind == "near_singular":  # rank q-1 plus a tiny positive part: condition numbers 1e8 ... 1e14
        Y = X[:, :, : max(q - 1, 1)]
        A = np.matmul(Y, np.swapaxes(Y, 1, 2)) + np.exp(rng.uniform(np.log(1e-14), np.log(1e-8), (k, 1, 1))) * np.eye(q)
    else:  # indefinite: random symmetric, and eigenvalues chosen with both signs
        A = X + np.swapaxes(X, 1, 2)
    return 0.5 * (A + np.swapaxes(A, 1, 2))


@settings(max_examples=40)
@given(seed=st.integers(0, 2 ** 32 - 1), q=st.sampled_from([1, 2, 3, 6]), kind=st.sampled_from(["spd", "near_singular"]))
def test_batched_logdet_equals_slogdet(seed, q, kind):
    A = _stack(seed, 257, q, kind)
    got = logdet_pd_entries(stack_entries(A))
    sign, ref = np.linalg.slogdet(A)
    lam = np.linalg.eigvalsh(A)
    clear = lam[:, 0] > 1e-10 * np.abs(lam).max(axis=1)  # positive definite beyond doubt
    assert np.all(np.isfinite(got[clear]))
    # both are backward stable: they agree to 1e-12 relative, less the conditioning's share, ε·κ(A)
    kappa = lam[:, -1] / np.where(lam[:, 0] > 0, lam[:, 0], 1.0)
    tol = 1e-12 * np.maximum(np.abs(ref), 1.0) + 100 * np.finfo(float).eps * kappa
    assert np.all(np.abs(got - ref)[clear] <= tol[clear])
    neg = lam[:, 0] < -1e-10 * np.abs(lam).max(axis=1)
    assert np.all(got[neg] == -np.inf)


@settings(max_examples=40)
@given(seed=st.integers(0, 2 ** 32 - 1), q=st.sampled_from([1, 2, 3, 6]),
       kind=st.sampled_from(["indefinite", "spd", "near_singular"]))
def test_batched_inertia_equals_eigvalsh_counts(seed, q, kind):
    A = _stack(seed, 301, q, kind)
    if kind == "near_singular":  # shift to straddle zero: eigenvalues within 1e-14 … 1e-8 of it
        A = A - 0.5 * np.exp(np.random.default_rng(seed).uniform(np.log(1e-14), np.log(1e-8), (301, 1, 1))) * np.eye(q)
    got = negative_count_entries(stack_entries(A))
    ref = np.sum(np.linalg.eigvalsh(A) < 0, axis=1)
    assert np.array_equal(got, ref)


@settings(max_examples=30)
@given(seed=st.integers(0, 2 ** 32 - 1), q=st.sampled_from([1, 3, 6]))
def test_ldl_reconstructs_the_matrices(seed, q):
    A = _stack(seed, 64, q, "indefinite")
    L, d = ldl_entries(stack_entries(A))
    Lm = np.moveaxis(L, -1, 0) * np.tril(np.ones((q, q)), -1) + np.eye(q)
    R = np.matmul(Lm * np.moveaxis(d, -1, 0)[:, None, :], np.swapaxes(Lm, 1, 2))
    ok = np.all(np.abs(d) > 1e-6 * np.abs(A).max(axis=(1, 2))[None, :], axis=0)  # no tiny pivots
    np.testing.assert_allclose(R[ok], A[ok], atol=1e-9 * np.abs(A).max())


@settings(max_examples=40)
@given(seed=st.integers(0, 2 ** 32 - 1), m=st.integers(3, 12), q=st.sampled_from([1, 3, 6]),
       sign=st.sampled_from([1.0, -1.0]), weighted=st.booleans())
def test_batched_update_terms_equal_the_lapack_kernels(seed, m, q, sign, weighted):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m + 4, m))
    M = A.T @ A + 0.1 * np.eye(m)
    J = rng.normal(size=(200, q, m)) * rng.uniform(0.05, 1.5)
    if sign < 0:  # removals of members: M contains them (stays positive definite for most)
        M = M + np.einsum("kri,krj->ij", J[:3], J[:3])
    F = pd_factor(M)
    C = F.Linv @ rng.normal(size=(m, rng.integers(1, m + 1))) if weighted else None
    ld, dt = update_terms(F, J, sign, C)
    with reference_kernels():
        ld_ref, dt_ref = update_terms(F, J, sign, C)
    # where LAPACK's G_c is clearly positive definite both agree to 1e-12; where it is clearly not, both refuse
    Y = np.einsum("kqm,nm->kqn", J, F.Linv)
    G = np.eye(q) + sign * np.matmul(Y, np.swapaxes(Y, 1, 2))
    lam = np.linalg.eigvalsh(G)
    clear = lam[:, 0] > 1e-9 * np.abs(lam).max(axis=1)
    np.testing.assert_allclose(ld[clear], ld_ref[clear], rtol=1e-12, atol=1e-12 * np.abs(ld_ref[clear]).max())
    assert np.all(ld[lam[:, 0] < -1e-9 * np.abs(lam).max(axis=1)] == -np.inf)
    if C is not None:
        np.testing.assert_allclose(dt[clear], dt_ref[clear], rtol=1e-10, atol=1e-12 * np.abs(dt_ref[clear]).max())


@settings(max_examples=30)
@given(seed=st.integers(0, 2 ** 32 - 1), m=st.integers(3, 10), q=st.sampled_from([1, 3, 6]),
       where=st.floats(0.0, 1.0))
def test_batched_inertia_test_equals_direct_eigenvalues(seed, m, q, where):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m + 2, m))
    M = A.T @ A
    J = rng.normal(size=(300, q, m)) * 0.5
    lam = np.linalg.eigvalsh(M[None] + np.matmul(np.swapaxes(J, 1, 2), J))[:, 0]
    beta = float(np.quantile(lam, where))  # a β among the candidates' values: both answers occur
    eig = np.linalg.eigh(M)
    if np.any(np.isclose(eig[0], beta, rtol=1e-9)):
        return
    got = beats(M, J, beta, eig)
    with reference_kernels():
        ref = beats(M, J, beta, eig)
    clear = np.abs(lam - beta) > 1e-9 * max(abs(beta), 1.0)
    assert np.array_equal(got[clear], lam[clear] > beta) and np.array_equal(got[clear], ref[clear])


def test_exchange_with_batched_and_reference_kernels_gives_the_same_design():
    pool = oc.Pool(oc.load_problem("paper_4dof", grid_step=45 * oc.deg))
    for crit, o1 in (("O3", 0.9), ("A", None)):
        new = exchange_design(pool, 10, o1, crit, n_tries=3, rng=2)
        with reference_kernels():
            old = exchange_design(pool, 10, o1, crit, n_tries=3, rng=2)
        assert new.indices.tolist() == old.indices.tolist()
        np.testing.assert_allclose(new.value, old.value, rtol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# Memory budget

def test_storage_plan_by_size_and_budget(monkeypatch):
    N, q, m, d = 1_000_000, 6, 30, 6
    assert plan_storage(20000, q, m, d, budget=10 ** 10) == "float64"
    assert plan_storage(N, q, m, d, budget=10 ** 10) == "float32"  # float64 would exceed FLOAT64_MAX_BYTES
    assert plan_storage(N, q, m, d, budget=500 * 10 ** 6) == "recompute"
    with pytest.raises(oc.OptcalError) as exc:
        plan_storage(N, q, m, d, budget=50 * 10 ** 6, what="the candidate pool of 'x'")
    msg = str(exc.value)
    assert "\n" not in msg and "the candidate pool of 'x' (1 000 000 configurations x 6 rows x 30 parameters)" in msg
    assert "would take 144 MB even with the Jacobian blocks recomputed" in msg
    assert "use a coarser grid_step or a sampled pool (--pool sample:N with N up to about 347 222" in msg
    with pytest.raises(oc.OptcalError, match="with float64 Jacobian blocks"):
        plan_storage(N, q, m, d, "float64", budget=10 ** 9)
    monkeypatch.setenv("OPTCAL_POOL_MEMORY", "2G")
    assert _pool.memory_budget() == 2 * 2 ** 30
    monkeypatch.setenv("OPTCAL_POOL_MEMORY", "lots")
    with pytest.raises(oc.OptcalError, match="OPTCAL_POOL_MEMORY must be a positive number of bytes"):
        _pool.memory_budget()


def test_pool_too_large_is_refused_before_sampling(ur5e, monkeypatch, capsys):
    monkeypatch.setenv("OPTCAL_POOL_MEMORY", "10M")
    with pytest.raises(oc.OptcalError) as exc:
        candidate_pool(ur5e, "sample:1000000")
    assert "the sampled candidate pool of 'ur5e' (1 000 000 configurations" in str(exc.value)
    assert "more than the memory budget of 10.5 MB ($OPTCAL_POOL_MEMORY)" in str(exc.value)
    assert main(["design", "ur5e", "--pool", "sample:1000000", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "use a coarser grid_step or a sampled pool" in err


# ----------------------------------------------------------------------------------------------------------
# Screening and the pipeline

def test_screening_runs_the_tries_on_a_subsample_then_the_whole_pool(p4):
    pool = candidate_pool(p4, "sample:6000", rng=1)
    r = exchange_design(pool, 10, 0.9, "O3", n_tries=2, rng=0, screen=1500)
    sc = r.screening
    assert sc["pool"] == 6000 and sc["subsample"] == 1500 and sc["tries_on_subsample"] == 2
    assert r.lmin >= sc["subsample_best"]["O3"] ** 2 * (1 - 1e-12) and r.feasible
    np.testing.assert_allclose(r.lmin, np.linalg.eigvalsh(pool.M(r.indices))[0], rtol=1e-12)
    again = exchange_design(pool, 10, 0.9, "O3", n_tries=2, rng=0, screen=1500)
    assert again.indices.tolist() == r.indices.tolist()
    assert exchange_design(pool, 10, 0.9, "O3", n_tries=1, rng=0, screen=6000).screening is None
    d = oc.design(p4, 10, 0.9, pool=pool, n_tries=2, screen_above=5000, screen_size=1500, shrink=False,
                  polish=False, certificate="none")
    assert d.stages["exchange"]["screening"]["subsample"] == 1500 and d.stages["pool"]["storage"] == "float64"
    with pytest.raises(oc.OptcalError, match="screen_size"):
        oc.DesignSettings(screen_size=10)


def test_cli_screening_options_reach_the_settings(tmp_path, capsys):
    out = tmp_path / "d.json"
    base = ["design", "paper_3dof", "--pool", "sample:3000", "--n-poses", "6", "--o1-min", "0", "--tries", "2",
            "--no-shrink", "--no-polish", "--certificate", "none", "--quiet", "--out", str(out)]
    assert main(base + ["--screen-above", "1000", "--screen-size", "500"]) == 0
    assert "screening: 2 tries on a seeded random sub-sample of 500 of the 3000" in capsys.readouterr().out
    d = oc.read_design(out)
    assert d.stages["exchange"]["screening"]["subsample"] == 500 and d.settings["screen_above"] == 1000
    out.unlink()
    assert main(base + ["--screen-size", "99"]) == 2
    err = capsys.readouterr().err
    assert "--screen-size: value must be at least 100" in err and err.count("\n") == 1 and not out.exists()


def test_design_takes_a_pool_spec_and_refuses_another_problems_pool(p4):
    r = oc.design(p4, 8, 0.8, pool="sample:800", rng=4, shrink=False, polish=False, n_tries=1, certificate="none")
    assert r.stages["pool"]["description"].startswith("random sample of 800 configurations") and "seed 4" in \
        r.stages["pool"]["description"]
    other = oc.Pool(oc.load_problem("paper_3dof", grid_step=90 * oc.deg))
    with pytest.raises(oc.OptcalError, match="made for problem 'paper_3dof'"):
        oc.design(p4, 8, 0.8, pool=other)


def test_pool_with_given_blocks_still_works(p4):
    Q = p4.candidates()[::50]
    J = p4.model.jacobian_batch(Q)
    pool = oc.Pool(p4, Q=Q, J=J)
    assert pool.storage == "given" and np.array_equal(pool.J, J) and pool.describe().startswith("user pool of 415")
    assert isinstance(_pool.as_blocks(J), ArrayBlocks)
    np.testing.assert_allclose(pool.M([3, 1]), information(J[[1, 3]]))


# Full-turn joints: a range beyond one turn (±360°) holds every pose twice; pools, distinctness and the
# separation count q and q + 2π as one configuration.

TURN = 2 * math.pi


def _one_turn_keys(Q, revolute):
    """Rows of Q with the revolute joints reduced modulo a turn, rounded (an independent reduction)."""
    R = np.where(revolute, np.mod(np.asarray(Q, dtype=float), TURN), Q)
    R = np.where(np.isclose(R, TURN, atol=1e-9) & revolute, 0.0, R)
    return np.round(R, 9)


def test_a_full_turn_urdf_grid_holds_each_pose_once():
    urdf = oc.load_problem(str(Path(__file__).resolve().parents[1] / "problems" / "urdf" / "ur5.urdf")
                           + ":base_link:tool0")
    lims = urdf.robot.limits
    assert np.allclose(np.degrees(lims[:, 1]), [360, 360, 180, 360, 360, 360])   # the file's ±360° (elbow ±180°)
    for step, distinct_per_joint in ((120, 3), (None, 6)):   # the 120° grid; the automatic grid
        problem = urdf if step is None else urdf.replace(grid_step=math.radians(step))
        Q = problem.candidates()
        keys = _one_turn_keys(Q, problem.robot.revolute)
        assert len(np.unique(keys, axis=0)) == len(Q) == distinct_per_joint ** 6  # 729 (was 46 656) / 46 656
        assert np.all((Q > -math.pi + 1e-9) & (Q <= math.pi + 1e-9))  # the representatives nearest the middle
        assert np.all((Q >= lims[:, 0]) & (Q <= lims[:, 1]))
    pool = candidate_pool(urdf, "sample:3000", rng=2)
    assert np.all(np.abs(pool.Q) <= math.pi + 1e-12) and pool.size > 2000   # (self-collisions dropped)


def test_the_grids_of_the_shipped_one_turn_problems_are_unchanged():
    sizes = {"paper_3dof": 12 ** 3, "paper_4dof": 12 ** 4, "paper_5dof": 12 ** 5, "ur5": 32_400, "ur5e": 32_400,
             "ur5_urdf": 32_400, "panda": 62_208, "puma560": 18_000}   # the problem files' docstrings
    for name, size in sizes.items():
        assert oc.load_problem(name).pool_size == size, name
    p3 = oc.load_problem("paper_3dof")
    wide = oc.load_problem("paper_3dof", limits=(-TURN, TURN))
    np.testing.assert_allclose(wide.candidates(), p3.candidates(), atol=1e-12)   # ±360°: the (-180°, 180°] grid


def test_prismatic_joints_do_not_wrap():
    slide = oc.Joint(kind="prismatic", limits=(-10.0, 10.0))
    assert not slide.wraps and np.allclose(slide.grid(2.5), np.arange(-10.0, 10.01, 2.5))
    assert np.allclose(slide.wrap([9.0, -9.0]), [9.0, -9.0])
    spin = oc.Joint(limits=(-TURN, TURN))
    assert spin.wraps and np.allclose(spin.wrap([TURN, 1.5 * math.pi, -math.pi]), [0.0, -0.5 * math.pi, math.pi])
    from optcal.doe.pipeline import distinct_count

    Q = np.array([[0.3, 1.0], [0.3 + TURN, 1.0], [0.3, 1.0 + TURN]])
    assert distinct_count(Q, revolute=[True, False]) == 2      # the second row is the first one's pose
    assert distinct_count(Q, revolute=[False, False]) == 3
    assert distinct_count(Q, revolute=[True, True]) == 1


def test_q_and_q_plus_a_turn_are_one_configuration_for_the_separation():
    from optcal.cell import min_distance
    from optcal.doe.exchange import separated

    Q = np.array([[0.0, 0.0], [TURN + 0.01, 0.0], [math.pi, 0.5]])
    assert min_distance(Q[:2], [True, True]) == pytest.approx(0.01)
    assert min_distance(Q[:2]) == pytest.approx(TURN + 0.01)
    assert separated(Q, [0], math.radians(5), np.array([True, True])).tolist() == [False, False, True]
    assert separated(Q, [0], math.radians(5)).tolist() == [False, True, True]


def test_a_design_never_takes_q_and_q_plus_a_turn():
    problem = oc.load_problem("paper_3dof", limits=(-TURN, TURN))
    Q = problem.candidates()[np.random.default_rng(0).choice(12 ** 3, 8, replace=False)]
    twice = np.vstack([Q, Q + [TURN, 0.0, 0.0] * (Q[:, :1] <= 0) - [TURN, 0.0, 0.0] * (Q[:, :1] > 0)])
    pool = oc.Pool(problem, Q=twice, kind="user", label="8 configurations twice, a turn apart on joint 1")
    for method in ("detmax-o1", "random"):
        kw = dict(method=method, pool=pool, rng=0, certificate="none", **({} if method == "random" else {"n_tries": 2}))
        r = oc.design(problem, 8, **kw)
        keys = _one_turn_keys(r.Q, np.ones(3, dtype=bool))
        assert len(np.unique(keys, axis=0)) == 8 and r.n_distinct == 8, method   # each pose once
        D = np.abs(r.Q[:, None] - r.Q[None]) % TURN
        D = np.minimum(D, TURN - D)
        dist = np.sqrt((D ** 2).sum(axis=2)) + np.diag(np.full(8, np.inf))
        assert dist.min() >= math.radians(5) * (1 - 1e-9), method
        with pytest.raises(oc.OptcalError, match="no 9 candidates of the pool are 0.0873 apart"):
            oc.design(problem, 9, **kw)   # 16 candidates, 8 poses
        r9 = oc.design(problem, 9, replicates=True, **kw)   # replicates allowed: a pose twice is counted once
        assert r9.n_distinct == len(np.unique(_one_turn_keys(r9.Q, np.ones(3, dtype=bool)), axis=0)) < 9, method
