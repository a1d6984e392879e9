"""The design pipeline: constraint, monotone stages, joint limits, certificates, baselines, Pareto front."""

import numpy as np
import pytest

import optcal as oc
from optcal.doe import (Pool, design, max_o1_at_best_o3, pareto_front, polish_design, random_subset, select_size,
                        shrink_design, size_spread)
from optcal.doe._pool import information
from optcal.doe.pareto import non_dominated


def _check_certificate(result, pool):
    """The certificate bounds every on-grid design we know of: the exchange result and random sets."""
    c = result.certificate
    ex = result.stages["exchange"]
    assert c["O3_upper"] >= ex["O3"] - 1e-12
    assert c["O1_upper"] >= ex["O1"] - 1e-12
    for seed in range(20):
        r = random_subset(pool.J, result.n, rng=seed)
        assert c["O3_upper"] >= r.o3 and c["O1_upper"] >= r.o1
    gap = 100 * (c["O3_upper"] - result.indices["O3"]) / c["O3_upper"]
    assert c["O3_gap_percent"] == pytest.approx(gap)


def test_proposed_design_meets_o1_and_stages_never_lose(p3, pool3):
    r = design(p3, 6, 0.9, rng=0, pool=pool3)
    assert r.success
    idx = oc.observability_indices(p3.model.jacobian_batch(r.Q))
    assert idx["O1"] >= 0.9
    np.testing.assert_allclose(idx["O3"], r.indices["O3"], rtol=1e-12)
    s = r.stages
    assert s["shrink"]["O3"] >= s["exchange"]["O3"] - 1e-12
    assert s["polish"]["O3"] >= s["shrink"]["O3"] - 1e-12
    assert s["polish"]["ipopt_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded")
    assert r.status == (0 if s["polish"]["ipopt_success"] else 1)
    assert r.indices["O3"] == pytest.approx(s["polish"]["O3"])
    p3.check_configurations(r.Q)
    _check_certificate(r, pool3)


def test_baselines_and_certificates_on_small_problem(p3, pool3):
    for method in ("detmax-o1", "random"):
        r = design(p3, 6, method=method, rng=1, pool=pool3)
        assert r.o1_min is None and r.method == method
        _check_certificate(r, pool3)


def test_shrink_respects_joint_limits_and_never_loses():
    lim = [(-60 * oc.deg, 90 * oc.deg), (-120 * oc.deg, 30 * oc.deg), (-90 * oc.deg, 90 * oc.deg)]
    problem = oc.load_problem("paper_3dof", limits=lim)
    pool = Pool(problem)
    r = design(problem, 5, None, "detmax-o1", rng=0, pool=pool, certificate="none")
    Q0 = r.Q
    lm0 = np.linalg.eigvalsh(information(problem.model.jacobian_batch(Q0)))[0]
    sh = shrink_design(problem, Q0, None, K=3)
    lims = problem.robot.limits
    assert np.all(sh.Q >= lims[:, 0] - 1e-12) and np.all(sh.Q <= lims[:, 1] + 1e-12)
    assert sh.lmin >= lm0 - 1e-12
    po = polish_design(problem, sh.Q, None)
    assert np.all(po.Q >= lims[:, 0] - 1e-12) and np.all(po.Q <= lims[:, 1] + 1e-12)
    assert po.lmin >= sh.lmin - 1e-12


def test_shrink_progress_counts_every_window_once_and_changes_nothing(p3, pool3):
    r = design(p3, 5, None, "detmax-o1", rng=0, pool=pool3, certificate="none")
    counts = []
    with_bar = shrink_design(p3, r.Q, None, K=3, progress=counts.append)
    plain = shrink_design(p3, r.Q, None, K=3)
    assert sum(counts) == r.Q.size * 3            # n·d·K window counters in all
    assert len(counts) == with_bar.nit                      # one call per round
    assert 0 < with_bar.replacements <= counts.count(1)     # a replacement raises one counter
    assert np.array_equal(with_bar.Q, plain.Q)


def test_polish_progress_is_called_once_per_ipopt_iteration_and_changes_nothing(p3, pool3):
    r = design(p3, 5, None, "detmax-o1", rng=0, pool=pool3, certificate="none")
    calls = []
    with_bar = polish_design(p3, r.Q, None, progress=calls.append)
    plain = polish_design(p3, r.Q, None)
    assert calls == [1] * (with_bar.nit + 1)      # IPOPT reports iteration 0 (the start) too
    assert with_bar.nit > 0 and np.array_equal(with_bar.Q, plain.Q)


def test_polish_keeps_the_start_when_it_cannot_improve(p3, pool3):
    r = design(p3, 5, 0.9, rng=0, pool=pool3, certificate="none")  # already polished
    again = polish_design(p3, r.Q, 0.9)
    assert again.o3 >= r.indices["O3"] - 1e-12 and again.o1 >= 0.9


def test_polish_repairs_an_infeasible_start():
    problem = oc.load_problem("paper_4dof")
    pool = Pool(problem)
    r = design(problem, 10, 0.0, rng=0, pool=pool, shrink=False, polish=False, certificate="none", n_tries=2)
    assert r.indices["O1"] < 0.934  # the max-O3 grid design (O1 ≈ 0.91) misses the paper's O1s
    po = polish_design(problem, r.Q, 0.934)
    assert po.improved and po.o1 >= 0.934
    # IPOPT may stop at max_iter: that is reported, not hidden
    assert po.ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded")
    assert po.success == (po.status in (0, 1))


@pytest.mark.slow
def test_paper_5dof_pipeline_meets_o1_and_certificate():
    problem = oc.load_problem("paper_5dof")
    r = design(problem, rng=0)
    assert r.success and r.indices["O1"] >= r.o1_min
    assert r.certificate["O3_upper"] >= r.stages["exchange"]["O3"]
    assert r.certificate["O1_upper"] >= r.stages["exchange"]["O1"]


def test_infeasible_o1_min_names_the_best_reachable(p3, pool3):
    with pytest.raises(oc.OptcalError, match=r"cannot be met with n = 5.*best design found reaches O1 = "):
        design(p3, 5, 3.0, rng=0, pool=pool3)


@pytest.mark.parametrize("n, message", [(1, r"n = 1 is below n_L = 2"), (0, r"n_poses .* must be at least 1, got 0"),
                                        (-3, r"n_poses .* must be at least 1, got -3"),
                                        (2.5, r"n_poses .* must be a whole number, got 2.5"),
                                        ("4", r"n_poses .* must be a whole number, got '4'"),
                                        (10 ** 6, r"n = 1000000 exceeds the candidate pool \(1728")])
def test_bad_sizes_are_rejected(p3, pool3, n, message):
    with pytest.raises(oc.OptcalError, match=message):
        design(p3, n, 0.9, pool=pool3)


def test_unknown_method(p3):
    with pytest.raises(oc.OptcalError, match="unknown method 'greedy'"):
        design(p3, 5, method="greedy")


def test_paper_4dof_ordering_proposed_detmax_o1_random():
    problem = oc.load_problem("paper_4dof")
    pool = Pool(problem)
    prop = design(problem, 10, 0.934, rng=0, pool=pool, shrink=False, polish=False, certificate="none")
    o1 = [design(problem, 10, method="detmax-o1", rng=s, pool=pool, certificate="none").indices["O3"] for s in range(3)]
    rnd = [random_subset(pool.J, 10, rng=s).o3 for s in range(200)]
    assert prop.indices["O1"] >= 0.934
    assert prop.indices["O3"] > max(o1)
    assert np.mean(o1) > np.mean(rnd)


def test_size_selection_rule_and_o1_min(p3, pool3):
    s = select_size(pool3, n_sets=5, rng=0)
    assert s.sizes[0] == p3.n_min and s.sizes[-1] == p3.n_max
    k = int(np.flatnonzero(s.sizes == s.n)[0])
    limit = (1 - s.threshold) * s.plateau
    assert np.all(s.o1_mean[k:] >= limit)
    assert k == 0 or s.o1_mean[k - 1] < limit
    assert s.o1_min == pytest.approx(s.o1_mean[k:].mean())
    upper = s.sizes >= (s.sizes[0] + s.sizes[-1]) / 2
    assert s.plateau == pytest.approx(s.o1_mean[upper].mean())
    # the random sets' indices agree with the core indices (an independent SVD of the same sets)
    rng = np.random.default_rng(0)
    S = rng.choice(pool3.size, size=int(s.sizes[0]), replace=False)
    idx = oc.observability_indices(pool3.J[S])
    assert s.o1[0, 0] == pytest.approx(idx["O1"]) and s.o3[0, 0] == pytest.approx(idx["O3"])
    one = select_size(pool3, n_sets=1, rng=0)  # the paper's single draw per size
    assert one.o1.shape == (s.sizes.size, 1)


def test_spread_v_p(pool3):
    out = size_spread(pool3, sizes=(5, 10), n_sets=20, rng=0)
    for h, d in out.items():
        o1, o3 = np.array(d["O1"]), np.array(d["O3"])
        assert np.all(np.diff(o1) >= 0)  # sorted by O1 (Figures 7-9)
        assert d["V_P_O1"] == pytest.approx((o1.max() - o1.min()) / o1.min() * 100)
        assert d["V_P_O3"] == pytest.approx((o3.max() - o3.min()) / o3.min() * 100)


def test_pareto_front_and_max_o1_at_best_o3(pool3):
    n = 6
    front = pareto_front(pool3.J, n, n_points=4, rng=0, n_tries=2)
    pts = [(p["O1"], p["O3"]) for p in front]
    assert len(non_dominated(pts)) == len(pts)
    assert all(a[0] <= b[0] and a[1] >= b[1] for a, b in zip(pts, pts[1:]))  # trade-off: O1 up, O3 down
    for p in front:
        idx = oc.observability_indices(pool3.J[p["indices"]])
        assert idx["O1"] == pytest.approx(p["O1"]) and idx["O3"] == pytest.approx(p["O3"])
    best, lmin_star = max_o1_at_best_o3(pool3.J, n, rng=0, n_tries=2)
    start = oc.observability_indices(pool3.J[select_start(pool3.J, n)])
    assert best.lmin >= lmin_star * (1 - 1e-9)
    assert best.o1 >= start["O1"] - 1e-12


def test_pareto_front_with_shrinking_needs_the_problem(pool3):
    with pytest.raises(oc.OptcalError, match=r"shrink=True\) needs the problem"):
        pareto_front(pool3.J, 6, n_points=1, shrink=True)
    front = pareto_front(pool3, 6, n_points=1, rng=0, n_tries=1, shrink=True, K=1)
    for p in front:  # shrinking never loses O3, and each point's (O1, O3) are those of its configurations
        if "Q" in p:
            idx = oc.observability_indices(pool3.problem.model.jacobian_batch(np.asarray(p["Q"])))
            assert idx["O3"] == pytest.approx(p["O3"]) and idx["O1"] == pytest.approx(p["O1"])
    assert any("Q" in p for p in front)


def select_start(J, n):
    from optcal.doe import exchange_design

    return exchange_design(J, n, None, "O3", n_tries=2, rng=0).indices
