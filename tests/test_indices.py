"""Observability indices against a direct SVD computation, and their invariants."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import optcal as oc

import reference as ref


@pytest.fixture(scope="module")
def pool4():
    problem = oc.load_problem("paper_4dof")
    q = problem.candidates()
    return problem, q, problem.model.jacobian_batch(q)


def _direct(X, n):
    """The definitions in README.md ("Conventions"), written out on numpy's SVD of the stacked matrix."""
    s = np.linalg.svd(X, compute_uv=False)
    m = len(s)
    return {"O1": np.prod(s) ** (1.0 / m) / math.sqrt(n), "O2": s[-1] / s[0], "O3": s[-1],
            "O4": s[-1] ** 2 / s[0], "O5": 1.0 / np.sum(1.0 / s)}


def test_indices_equal_direct_svd(pool4):
    problem, q, J = pool4
    rng = np.random.default_rng(0)
    for n in (3, 10, 25):
        idx = rng.choice(len(q), n, replace=False)
        got = oc.observability_indices(J[idx])
        want = _direct(np.vstack(list(J[idx])), n)
        assert got["n"] == n and got["m"] == 16
        for key, value in want.items():
            assert got[key] == pytest.approx(value, rel=1e-12), key


def test_information_matrix_helpers(pool4):
    _, q, J = pool4
    sub = J[np.random.default_rng(3).choice(len(q), 12, replace=False)]
    X = sub.reshape(-1, sub.shape[2])
    M = oc.information_matrix(sub)
    np.testing.assert_allclose(M, X.T @ X, rtol=1e-13, atol=1e-13)
    s = np.linalg.svd(X, compute_uv=False)
    assert oc.lambda_min(M) == pytest.approx(s[-1] ** 2, rel=1e-9)
    assert oc.log_det(M) == pytest.approx(2 * np.sum(np.log(s)), rel=1e-12)
    assert oc.log_det(np.zeros((3, 3))) == -np.inf


def test_rank_deficient_set_gives_zero_indices(pool4):
    _, _, J = pool4
    idx = oc.observability_indices(J[:1].repeat(3, axis=0))  # 18 rows, rank <= 6 < 16
    assert idx["O3"] == pytest.approx(0, abs=1e-12) or idx["O3"] < 1e-10
    with pytest.raises(oc.OptcalError, match="fewer than the 16 parameters"):
        oc.observability_indices(J[:2])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(3, 15))
def test_order_does_not_matter_and_adding_never_lowers(pool4, seed, n):
    _, q, J = pool4
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(q), n + 1, replace=False)
    base, extra = idx[:n], idx[n]
    a = oc.observability_indices(J[base])
    b = oc.observability_indices(J[rng.permutation(base)])
    assume(a["O2"] > 1e-8)  # numerically singular sets have a noise-level smallest singular value
    for key in ("O1", "O2", "O3", "O4", "O5"):
        assert a[key] == pytest.approx(b[key], rel=1e-10)
    M = oc.information_matrix(J[base])
    M_more = oc.information_matrix(J[np.append(base, extra)])
    assert oc.lambda_min(M_more) >= oc.lambda_min(M) - 1e-12 * max(1.0, abs(oc.lambda_min(M)))
    assert oc.log_det(M_more) >= oc.log_det(M) - 1e-9


def test_o1_of_random_ten_sets_is_of_the_papers_order(pool4):
    _, q, J = pool4
    rng = np.random.default_rng(1)
    o1 = np.array([oc.observability_indices(J[rng.choice(len(q), 10, replace=False)])["O1"] for _ in range(200)])
    # The paper's Figure 5 and O1s = 0.934: random 10-sets lie around 0.8-0.95.
    assert 0.8 <= o1.mean() <= 0.95
    assert 0.7 <= o1.min() and o1.max() <= 1.0
    o1_50 = np.mean([oc.observability_indices(J[rng.choice(len(q), 50, replace=False)])["O1"] for _ in range(20)])
    assert o1_50 > o1.mean()  # O1 rises with n and levels off (Figure 5)


def _euler_zyx(R):
    yaw = math.atan2(R[1, 0], R[0, 0])
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    return np.array([yaw, pitch, roll])


def _euler_jacobian(problem, q, h=1e-6):
    robot, p = problem.robot, problem.robot.nominal
    cols = []
    for k in problem.param_index:
        dp = np.zeros_like(p)
        dp[k] = h
        Tp, Tm = ref.fk(robot, q, p + dp), ref.fk(robot, q, p - dp)
        d_euler = _euler_zyx(Tp[:3, :3]) - _euler_zyx(Tm[:3, :3])
        d_euler = (d_euler + np.pi) % (2 * np.pi) - np.pi
        cols.append(np.concatenate([(Tp[:3, 3] - Tm[:3, 3]), d_euler]) / (2 * h))
    return np.array(cols).T


def test_why_euler_angles_are_not_the_default(pool4):
    """Z-Y-X Euler rows (the paper's wording) break on the 30° grid: many configurations sit at pitch ±90°
    (gimbal lock), where the Euler-angle derivatives are unbounded, and O1 of random sets explodes far
    beyond the paper's O1s = 0.934. The rotation-vector rows (our default) stay bounded."""
    problem, q, J = pool4
    T = problem.model.fk_batch(q)
    pitch = np.degrees(np.arcsin(np.clip(-T[:, 2, 0], -1, 1)))
    locked = np.abs(np.abs(pitch) - 90) < 1e-6
    assert locked.mean() > 0.1  # a large share of the pool is in gimbal lock
    rng = np.random.default_rng(2)
    o1_euler, o1_rotvec = [], []
    for _ in range(5):
        idx = rng.choice(len(q), 10, replace=False)
        Je = np.array([_euler_jacobian(problem, q[i]) for i in idx])
        o1_euler.append(oc.observability_indices(Je)["O1"])
        o1_rotvec.append(oc.observability_indices(J[idx])["O1"])
    print("O1 with Euler rows:", o1_euler, "with rotation-vector rows:", o1_rotvec)
    assert min(o1_euler) > 20 * max(o1_rotvec)  # tens to hundreds, growing as the step h shrinks
    assert max(o1_rotvec) < 1.0
