"""Certificates against brute force (every n-subset of small pools) and relaxed designs against a second algorithm."""

import itertools
import math

import numpy as np
import pytest

import optcal as oc
from optcal.doe._pool import Pool, information, logdet_threshold, o1_from_logdet
from optcal.doe.certificate import certify, relaxed_design, trace_lower_bound
from optcal.doe.criteria import validation_weight


def _enumerate(J, n, W):
    """λmin, log det, tr M⁻¹ and tr(W M⁻¹) of every n-subset, by eigen-decomposition (nonsingular ones)."""
    combos = np.array(list(itertools.combinations(range(len(J)), n)))
    B = np.matmul(np.swapaxes(J, 1, 2), J)
    Ms = B[combos].sum(axis=1)
    lam, U = np.linalg.eigh(Ms)
    ok = lam[:, 0] > 1e-9 * lam[:, -1]
    h = np.einsum("kji,jl,kli->ki", U, W, U)
    with np.errstate(divide="ignore", invalid="ignore"):
        return {"lmin": lam[:, 0], "logdet": np.where(ok, np.sum(np.log(np.abs(lam)), axis=1), -np.inf),
                "trA": np.where(ok, np.sum(1.0 / np.abs(lam), axis=1), np.inf),
                "trV": np.where(ok, np.sum(h / np.abs(lam), axis=1), np.inf)}


@pytest.fixture(scope="module")
def tiny():
    """64 candidates (90° grid, 3 joints, m = 12), n = 3: all 41 664 designs."""
    pool = Pool(oc.load_problem("paper_3dof", grid_step=90 * oc.deg))
    W = validation_weight(pool.J[::5])
    return pool.J, 3, W, _enumerate(pool.J, 3, W)


@pytest.fixture(scope="module")
def binding():
    """A synthetic pool (24 blocks of 2 rows, m = 3, n = 3) where the O1 constraint binds on the relaxation.

    The relaxed E-optimal design has O1 = 3.53 while integer designs reach 4.96; O1ˢ = 4.2449 leaves 22
    feasible designs.
    """
    rng = np.random.default_rng(18)
    N, q, m = 24, 2, 3
    J = rng.normal(size=(N, q, m)) * rng.lognormal(0, 0.6, size=(N, 1, 1)) * rng.lognormal(0, 0.5, size=(N, 1, m))
    return J, 3, 4.2449, _enumerate(J, 3, np.eye(m))


def test_bounds_cover_every_design_of_the_tiny_pool(tiny):
    J, n, W, e = tiny
    m = J.shape[2]
    start = np.argsort(-e["logdet"])[:1]
    S = np.array(list(itertools.combinations(range(len(J)), n)))[int(start[0])]
    c = certify(J, n, information(J[S]), 0.0, 0.0, mode="full", W=W, criterion="V", start=S)
    assert c["O3_upper"] >= math.sqrt(e["lmin"].max()) - 1e-12
    assert c["O3_upper_nmax"] >= c["O3_upper"] - 1e-12
    assert c["O1_upper"] >= o1_from_logdet(e["logdet"].max(), n, m) - 1e-12
    assert c["D_relaxed"]["logdet_upper"] >= e["logdet"].max() - 1e-9
    assert c["A"]["trace_lower"] <= e["trA"].min() * (1 + 1e-12)
    assert c["V"]["trace_lower"] <= e["trV"].min() * (1 + 1e-12)
    # the relaxed values bracket the relaxed optima: integer designs are relaxed designs
    assert c["D_relaxed"]["logdet_relaxed"] <= c["D_relaxed"]["logdet_upper"]
    assert c["A"]["relaxed_trace"] >= c["A"]["trace_lower"]
    for key in ("O3_upper", "O1_upper", "A", "V", "D_relaxed"):
        assert key in c["covers"]


@pytest.mark.parametrize("start", [None, "design"])
def test_relaxed_bounds_from_any_start_are_valid(tiny, start):
    J, n, W, e = tiny
    S = None if start is None else np.array([0, 21, 42])
    for name, ref in (("D", e["logdet"].max()), ("A", e["trA"].min()), ("V", e["trV"].min()), ("O3", e["lmin"].max())):
        r = relaxed_design(J, n, name, W=W if name == "V" else None, start=S, max_iter=60)
        if name in ("D", "O3"):
            assert r.bound >= ref - 1e-9 * abs(ref)
        else:
            assert r.bound <= ref * (1 + 1e-12)
        assert abs(r.weights.sum() - n) < 1e-9 and np.all(r.weights <= 1 + 1e-12) and np.all(r.weights > 0)
        np.testing.assert_allclose(r.M, information(J[r.indices] * np.sqrt(r.weights)[:, None, None]),
                                   rtol=1e-9, atol=1e-12)


def test_constrained_o3_bound_against_brute_force_where_the_constraint_binds(binding):
    """Numbers (measured): unconstrained optimum λmin 17.0498 ≤ bound 17.0508; with O1 ≥ 4.2449 the
    optimum over the 22 feasible designs is 13.8883 ≤ constrained bound 16.19 < 17.0508."""
    J, n, o1s, e = binding
    m = J.shape[2]
    feasible = e["logdet"] >= logdet_threshold(o1s, n, m)
    assert 0 < feasible.sum() < len(feasible)
    k = int(np.argmax(np.where(feasible, e["lmin"], -np.inf)))
    S = np.array(list(itertools.combinations(range(len(J)), n)))[k]
    for mode in ("quick", "full"):
        c = certify(J, n, information(J[S]), math.sqrt(e["lmin"][k]), None, mode=mode, o1_min=o1s, start=S)
        lam_free, lam_con = c["O3_upper"] ** 2, c["O3_upper_constrained"] ** 2
        assert lam_free >= e["lmin"].max() - 1e-9
        assert lam_con >= e["lmin"][feasible].max() - 1e-9  # never below the constrained optimum
        assert lam_con <= lam_free  # never above the unconstrained bound
        if mode == "full":
            assert lam_con < 0.97 * lam_free  # strictly below: the constraint binds (measured 16.19 vs 17.05)
            assert lam_free < 1.001 * e["lmin"].max()  # and the unconstrained bound is tight here
            assert f"O1 >= {o1s:.6g}" in c["covers"]["O3_upper_constrained"]


def test_constrained_bound_on_the_tiny_pool_is_valid_at_several_thresholds(tiny):
    J, n, W, e = tiny
    m = J.shape[2]
    o1 = o1_from_logdet(e["logdet"], n, m)
    for q in (0.5, 0.99, 0.999):
        o1s = float(np.quantile(o1[np.isfinite(o1)], q))
        feasible = o1 >= o1s
        k = int(np.argmax(np.where(feasible, e["lmin"], -np.inf)))
        S = np.array(list(itertools.combinations(range(len(J)), n)))[k]
        c = certify(J, n, information(J[S]), math.sqrt(e["lmin"][k]), o1[k], mode="quick", o1_min=o1s, start=S)
        assert c["O3_upper_constrained"] >= math.sqrt(e["lmin"][feasible].max()) - 1e-12
        assert c["O3_upper_constrained"] <= c["O3_upper"]


def test_unreachable_o1_min_is_certified_infeasible(tiny):
    J, n, W, e = tiny
    S = np.array([0, 21, 42])
    c = certify(J, n, information(J[S]), 0.1, None, mode="quick", start=S)
    c2 = certify(J, n, information(J[S]), 0.1, None, mode="quick", start=S, o1_min=1.2 * c["O1_upper"])
    assert c2["O3_upper_constrained"] == 0.0 and c2["O1_min_infeasible"]


def _multiplicative(J, n, kind, iters, W=None):
    """Capped multiplicative algorithm (an independent second method) for the relaxed D- or A/V-optimum.

    w ← min(1, τ·w·g^κ) with τ keeping Σw = n; g = tr(M⁻¹B_c) (D, κ = 1) or tr(M⁻¹WM⁻¹B_c) (A/V, κ = 1/2).
    Plain numpy, direct inverses. Returns the criterion value (log det or trace) of the last weights.
    """
    N = len(J)
    w = np.full(N, n / N)
    Wm = np.eye(J.shape[2]) if W is None else W
    for _ in range(iters):
        M = np.einsum("k,kri,krj->ij", w, J, J)
        Minv = np.linalg.inv(M)
        G = Minv if kind == "D" else Minv @ Wm @ Minv
        g = np.einsum("kri,ij,krj->k", J, G, J)
        v = w * (g if kind == "D" else np.sqrt(g))
        lo, hi = 0.0, 1.0
        while np.minimum(1, hi * v).sum() < n:
            hi *= 2
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.minimum(1, mid * v).sum() < n else (lo, mid)
        w = np.minimum(1, hi * v)
    M = np.einsum("k,kri,krj->ij", w, J, J)
    return np.linalg.slogdet(M)[1] if kind == "D" else float(np.trace(Wm @ np.linalg.inv(M)))


@pytest.fixture(scope="module")
def pool4():
    return Pool(oc.load_problem("paper_4dof", grid_step=60 * oc.deg))  # 1296 candidates, m = 16


def test_relaxed_d_bound_is_within_one_percent_of_the_relaxed_optimum(pool4):
    J, n, m = pool4.J, 10, pool4.m
    ref = _multiplicative(J, n, "D", 400)  # a feasible relaxed design: ≤ the relaxed optimum
    for tol in (1e-2, 1e-3):
        r = relaxed_design(J, n, "D", tol=tol)
        assert r.converged and r.gap <= tol
        assert r.bound >= ref - 1e-9  # the bound is above the relaxed optimum, so above ref
        assert math.exp((r.bound - ref) / (2 * m)) <= 1 + max(tol, 2e-3)  # O1(bound) within tol of O1(optimum)
    # and the bound covers the designs DETMAX finds
    ex = oc.doe.exchange_design(J, n, None, "D", n_tries=2, rng=0)
    assert r.bound >= ex.logdet


def test_relaxed_a_and_v_bounds_against_the_multiplicative_algorithm(pool4):
    J, n = pool4.J, 10
    W = validation_weight(J[::50])
    for name, Wx in (("A", None), ("V", W)):
        ref = _multiplicative(J, n, "A", 300, W=Wx)  # a feasible relaxed design: ≥ the relaxed minimum
        r = relaxed_design(J, n, name, W=Wx, tol=1e-3)
        assert r.converged
        assert r.bound <= ref * (1 + 1e-12)
        # the slower second method is within 0.5 % of the bound (measured: A 0.14 %, V 0.27 % after 300
        # multiplicative steps; the Frank–Wolfe bracket itself is 0.1 % wide)
        assert ref <= r.bound * (1 + 5e-3)
        assert r.value >= r.bound
        ex = oc.doe.exchange_design(J, n, None, name, W=Wx, n_tries=1, rng=0)
        assert -ex.value >= r.bound  # DETMAX's trace is never below the bound
    # the tangent bound at any matrix is valid too
    best_a = -oc.doe.exchange_design(J, n, None, "A", n_tries=1, rng=0).value
    assert trace_lower_bound(J, n, information(J[::30])) <= best_a


def test_relaxed_o3_meets_its_bound_on_the_4dof_pool(pool4):
    J, n = pool4.J, 10
    r = relaxed_design(J, n, "O3", tol=1e-4, max_iter=3000)
    ex = oc.doe.exchange_design(J, n, None, "O3", n_tries=2, rng=0)
    assert r.bound >= ex.lmin
    assert r.converged and math.sqrt(r.value / r.bound) >= 1 - 1e-4
    assert r.E is not None and abs(np.trace(r.E) - 1) < 1e-9 and np.linalg.eigvalsh(r.E)[0] >= -1e-12


def test_certificate_modes_and_bad_input(tiny):
    J, n, W, e = tiny
    S = np.array([0, 21, 42])
    M = information(J[S])
    assert certify(J, n, M, 0.1, mode="none") is None
    assert certify(J, n, M, 0.1, mode="QUICK").mode == "quick"
    for bad in ("fast", "", None):
        with pytest.raises(oc.OptcalError, match="certificate mode"):
            certify(J, n, M, 0.1, mode=bad)
    with pytest.raises(oc.OptcalError, match="unknown criterion"):
        certify(J, n, M, 0.1, criterion="E", mode="quick")
    with pytest.raises(oc.OptcalError, match="needs the validation weight"):
        certify(J, n, M, 0.1, criterion="V", mode="quick")
    with pytest.raises(oc.OptcalError, match="o1_min only with criterion O3"):
        relaxed_design(J, n, "D", o1_min=0.5)
    q = certify(J, n, M, 0.1, mode="quick", criterion="A", value=10.0)
    assert q.A is not None and q.V is None and q.A["design_gap_percent"] == pytest.approx(
        100 * (10.0 - q.A["trace_lower"]) / 10.0)
    f = certify(J, n, M, 0.1, mode="full", W=W)
    assert {"A", "V", "D_relaxed", "O3_relaxed"} <= set(f.to_dict()) and f.D_relaxed["gap_O1_percent"] <= 0.1


def test_on_the_fly_scores_equal_the_packed_ones(tiny, monkeypatch):
    """Large pools skip the packed B_c matrix; both paths give the same scores and relaxed designs."""
    from optcal.doe import certificate as cert_module

    J, n, W, e = tiny
    packed = cert_module._Scores(J)
    monkeypatch.setattr(cert_module, "_PACKED_MAX", 0)
    fly = cert_module._Scores(J)
    assert packed.Bp is not None and fly.Bp is None
    rng = np.random.default_rng(0)
    A = rng.normal(size=(12, 12))
    for E in (A @ A.T, A + A.T):  # PSD and indefinite
        direct = np.einsum("kri,ij,krj->k", J, E, J)
        np.testing.assert_allclose(packed.sym(E), direct, rtol=1e-10, atol=1e-10 * np.abs(direct).max())
        np.testing.assert_allclose(fly.sym(E), direct, rtol=1e-10, atol=1e-10 * np.abs(direct).max())
    w = rng.random(len(J))
    np.testing.assert_allclose(fly.info(slice(None), w), packed.info(slice(None), w), rtol=1e-12, atol=1e-12)
    idx = np.array([3, 10, 40])
    np.testing.assert_allclose(fly.info(idx, w[idx]), packed.info(idx, w[idx]), rtol=1e-12, atol=1e-12)
    S = np.array([0, 21, 42])
    for name, ref in (("D", e["logdet"].max()), ("O3", e["lmin"].max())):
        # (the two Frank–Wolfe paths part by round-off, so they are compared converged)
        a = relaxed_design(J, n, name, start=S, tol=1e-4, scores=packed)
        b = relaxed_design(J, n, name, start=S, tol=1e-4, scores=fly)
        assert a.converged and b.converged and min(a.bound, b.bound) >= ref - 1e-9
        np.testing.assert_allclose(b.bound, a.bound, rtol=5e-4)


@pytest.mark.parametrize("storage", ["float64", "float32"])
def test_distance_weighted_v_bound_is_below_every_design(storage):
    """Each candidate weighted by its own σ = 1 µm + 200 ppm of its distance (the distance term dominates):
    the certificate's V bound of the weighted pool lies below tr(W M_w⁻¹) of every 3-configuration design
    of the 64 candidates, enumerated with the weights computed by hand from the plain-numpy kinematics."""
    import reference
    from optcal.doe import RowWeights
    from optcal.doe._pool import weighted_blocks

    problem = oc.load_problem("paper_3dof", grid_step=90 * oc.deg)
    pool = Pool(problem, storage=storage)
    ref_pool = Pool(problem)
    d = np.array([np.linalg.norm(reference.fk(problem.robot, q, problem.model.nominal)[:3, 3]) for q in ref_pool.Q])
    w = np.column_stack([np.repeat((1 / (1e-6 + 200e-6 * d))[:, None], 3, axis=1), np.full((pool.size, 3), 1e3)])
    rw = RowWeights(1e-6, 1e-3, 200.0, 6)
    np.testing.assert_allclose(rw.at(problem.model, pool.Q), w, rtol=1e-12)
    n = 3
    W = validation_weight(ref_pool.J[::7])
    traces = _enumerate(ref_pool.J * w[:, :, None], n, W)["trV"]
    best = float(traces[np.isfinite(traces)].min())
    M = information(ref_pool.J[:n])
    cert = certify(pool, n, M, 0.0, mode="quick", criterion="V", W=W, value=best,
                   J_weighted=weighted_blocks(pool, rw.at(problem.model, pool.Q)))["V"]
    assert 0 < cert["trace_lower"] <= best * (1 + 1e-12) and cert["design_gap_percent"] >= -1e-9
    # with the constant σ of the nearest point the bound is another (wrong) number
    const = certify(pool, n, M, 0.0, mode="quick", criterion="V", W=W,
                    J_weighted=weighted_blocks(pool, w.max(axis=0)))["V"]
    assert const["trace_lower"] < 0.9 * cert["trace_lower"]


# a design file's certificate as versions before the Certificate class wrote it (a plain dict, every key)
_OLD_CERTIFICATE = {
    "O3_upper": 0.61, "O3_upper_nmax": 0.9, "O3_gap_percent": 1.5,
    "O3_relaxed": {"O3_relaxed": 0.6, "O3_upper": 0.61, "gap_O3_percent": 0.4, "iterations": 40, "converged": True},
    "O1_upper": 0.97, "O1_gap_percent": 0.8,
    "D_relaxed": {"O1_relaxed": 0.96, "O1_upper": 0.98, "logdet_relaxed": -3.0, "logdet_upper": -2.9,
                  "gap_O1_percent": 0.1, "iterations": 30, "support": 12, "converged": True},
    "O3_upper_constrained": 0.0, "O3_constrained_gap_percent": None, "O1_min_infeasible": True,
    "O3_relaxed_constrained": {"O3_relaxed": None, "O3_upper": 0.0, "gap_O3_percent": None, "iterations": 0,
                               "converged": False, "multiplier": 0.0},
    "V": {"trace_lower": 2e-9, "relaxed_trace": 2.1e-9, "gap_percent": 0.5, "iterations": 20, "converged": True,
          "weighting": "sigma", "design_trace": 2.2e-9, "design_gap_percent": 9.0},
    "pool": "grid of 4 096", "mode": "quick", "covers": {"O3_upper": "O3 over the pool", "V": "tr(W M^-1)"},
    "note": "bounds hold for every n-point design",
}


def test_certificate_reads_the_old_dict_and_writes_its_keys():
    from optcal.doe.certificate import Certificate

    c = Certificate.from_dict(_OLD_CERTIFICATE)
    assert (c.O3_upper, c.O1_gap_percent, c.O1_min_infeasible, c.mode) == (0.61, 0.8, True, "quick")
    assert c.V["design_gap_percent"] == 9.0 and c.A is None and c.pool == "grid of 4 096"
    out = c.to_dict()
    # the same keys and values, except a None gap, which is left out now
    assert out == {k: v for k, v in _OLD_CERTIFICATE.items() if v is not None}
    assert Certificate.from_dict(out) == c and c["O1_upper"] == 0.97 and "A" not in c
    assert len(repr(c)) < 200


def test_old_design_json_with_a_certificate_dict_reads(tmp_path):
    import json

    problem = oc.load_problem("paper_3dof")
    data = {"problem": "paper_3dof", "method": "proposed", "seed": 0, "n": 2, "joint_names": ["q1", "q2", "q3"],
            "configurations_deg": [[10.0, 20.0, 30.0], [-10.0, 5.0, 40.0]],
            "indices": {"O1": 0.5, "O2": 0.1, "O3": 0.6, "O4": 0.2, "O5": 0.3}, "certificate": _OLD_CERTIFICATE}
    path = tmp_path / "old.json"
    path.write_text(json.dumps(data))
    d = oc.read_design(path, problem)
    assert d.certificate.O3_upper == 0.61 and d.certificate.V["trace_lower"] == 2e-9
    assert json.loads(json.dumps(d.to_dict()))["certificate"] == {k: v for k, v in _OLD_CERTIFICATE.items()
                                                                   if v is not None}


@pytest.mark.parametrize("bad, match", [({"O1_upper": 1.0}, "'O3_upper' bound is needed"),
                                        ({"O3_upper": "0.5"}, "'O3_upper' must be a number"),
                                        ({"O3_upper": 0.5, "V": [1]}, "'V' must be an object"),
                                        ({"O3_upper": 0.5, "mode": 3}, "'mode' must be a string"),
                                        ([1, 2], "expected a JSON object")])
def test_malformed_certificate_is_one_clear_error(bad, match):
    from optcal.doe.certificate import Certificate

    with pytest.raises(oc.OptcalError, match=match):
        Certificate.from_dict(bad)


def test_a_full_turn_problem_is_certified_over_one_angle_per_pose(p3):
    """±360° on every joint: the grid, hence the pool the certificate bounds, is the ±180° one (1 728 poses),
    not 13 824 candidates of which each pose eight times; the bounds are the ±180° problem's."""
    wide = oc.load_problem("paper_3dof", limits=(-2 * np.pi, 2 * np.pi))
    kw = dict(rng=0, n_tries=1, shrink=False, polish=False)
    a, b = oc.design(p3, 6, 0.0, **kw), oc.design(wide, 6, 0.0, **kw)
    assert b.stages["pool"]["size"] == 12 ** 3 and "1728 candidate" in b.certificate["pool"]
    np.testing.assert_allclose(b.Q, a.Q, atol=1e-12)
    assert b.certificate["O3_upper"] == pytest.approx(a.certificate["O3_upper"], rel=1e-9)
