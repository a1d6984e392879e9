"""Design criteria: rank-q updates against direct m×m inverses and determinants, names, weighting, V's meaning."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import optcal as oc
from reference import criterion_value
from optcal.doe._pool import pd_factor, update_terms
from optcal.doe.criteria import CRITERIA, criterion_name, make_criterion, validation_weight, weight_rows


def _random_case(seed, m, q, k):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, m))
    M = A @ A.T + 0.3 * np.eye(m)
    J = rng.normal(size=(k, q, m)) * rng.uniform(0.1, 2.0)
    R = rng.normal(size=(m, rng.integers(1, m + 1)))
    return M, J, R @ R.T


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 32 - 1), m=st.integers(2, 9), q=st.sampled_from([1, 2, 3, 6]),
       k=st.integers(1, 6), name=st.sampled_from(CRITERIA))
def test_additions_equal_direct_evaluation(seed, m, q, k, name):
    M, J, W = _random_case(seed, m, q, k)
    crit = make_criterion(name, W if name == "V" else None)
    vals, lds = crit.add_scores(M, J)
    for c in range(k):
        M1 = M + J[c].T @ J[c]
        ref = criterion_value(name, M1, W)
        np.testing.assert_allclose(vals[c], ref, rtol=1e-9, atol=1e-12 * abs(ref))
        np.testing.assert_allclose(lds[c], np.linalg.slogdet(M1)[1], rtol=1e-9)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 32 - 1), m=st.integers(2, 9), q=st.sampled_from([1, 2, 3, 6]),
       k=st.integers(1, 6), name=st.sampled_from(CRITERIA))
def test_removals_equal_direct_evaluation(seed, m, q, k, name):
    M0, J, W = _random_case(seed, m, q, k)
    M = M0 + np.einsum("kri,krj->ij", J, J)  # the set's matrix: removing any member stays positive definite
    crit = make_criterion(name, W if name == "V" else None)
    vals, lds = crit.remove_scores(M, J)
    for c in range(k):
        M1 = M - J[c].T @ J[c]
        ref = criterion_value(name, M1, W)
        np.testing.assert_allclose(vals[c], ref, rtol=1e-9, atol=1e-12 * abs(ref))
        np.testing.assert_allclose(lds[c], np.linalg.slogdet(M1)[1], rtol=1e-9)


def test_removal_leaving_a_singular_matrix_scores_minus_infinity():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(3, 2, 4))  # 6 rows for 4 parameters
    # the set {0, 1} alone has rank 4; removing 1 leaves 2 rows: singular
    M = np.einsum("kri,krj->ij", J[:2], J[:2])
    ld_M = np.linalg.slogdet(M)[1]
    vals, lds = make_criterion("D").remove_scores(M, J[:2])
    assert np.all(lds < ld_M - 20) and np.all(vals == lds)  # det → 0 (−inf or round-off)
    vals, lds = make_criterion("A").remove_scores(M, J[:2])
    assert np.all(vals < -1e8)  # tr M⁻¹ → ∞ (−inf or round-off)


def test_value_of_stacks_equals_direct():
    rng = np.random.default_rng(1)
    Ms = []
    for _ in range(5):
        A = rng.normal(size=(6, 6))
        Ms.append(A @ A.T + 0.1 * np.eye(6))
    Ms = np.array(Ms)
    R = rng.normal(size=(6, 3))
    W = R @ R.T
    for name in CRITERIA:
        crit = make_criterion(name, W if name == "V" else None)
        np.testing.assert_allclose(crit.value(Ms), [criterion_value(name, M, W) for M in Ms], rtol=1e-10)
        np.testing.assert_allclose(crit.value(Ms[0]), criterion_value(name, Ms[0], W), rtol=1e-10)
    singular = np.diag([1.0, 2.0, 0.0, 3.0, 1.0, 1.0])
    assert make_criterion("A").value(singular) == -np.inf


@pytest.mark.parametrize("given_name, canonical", [("O3", "O3"), ("o3", "O3"), ("D", "D"), ("d", "D"), ("O1", "D"),
                                                    ("o1", "D"), ("a", "A"), ("V", "V"), ("v", "V")])
def test_criterion_names_in_any_case(given_name, canonical):
    assert criterion_name(given_name) == canonical


@pytest.mark.parametrize("bad", ["E", "O2", "", "O3 ", "det", None, 3, "VV"])
def test_unknown_criterion_is_one_line_error_listing_the_names(bad):
    with pytest.raises(oc.OptcalError) as e:
        criterion_name(bad)
    msg = str(e.value)
    assert "\n" not in msg and "unknown criterion" in msg
    for name in CRITERIA:
        assert name in msg


def test_weight_checks():
    with pytest.raises(oc.OptcalError, match="needs the validation weight"):
        make_criterion("V")
    with pytest.raises(oc.OptcalError, match="only by criterion V"):
        make_criterion("A", np.eye(3))
    with pytest.raises(oc.OptcalError, match="symmetric"):
        make_criterion("V", np.triu(np.ones((3, 3))))
    with pytest.raises(oc.OptcalError, match="semidefinite"):
        make_criterion("V", -np.eye(3))
    with pytest.raises(oc.OptcalError, match="shape"):
        make_criterion("V", np.ones(3))
    with pytest.raises(oc.OptcalError, match="non-finite"):
        make_criterion("V", np.full((2, 2), np.nan))


def test_weight_rows_scales_position_and_rotation_rows():
    rng = np.random.default_rng(2)
    J = rng.normal(size=(4, 6, 5))
    Jw = weight_rows(J, 1e-4, 1e-3)
    np.testing.assert_allclose(Jw[:, :3], J[:, :3] / 1e-4)
    np.testing.assert_allclose(Jw[:, 3:], J[:, 3:] / 1e-3)
    np.testing.assert_allclose(weight_rows(J[:, :3], 2e-6), J[:, :3] / 2e-6)  # position blocks: σ_rot not needed
    with pytest.raises(oc.OptcalError, match="sigma_rot"):
        weight_rows(J, 1e-4)
    with pytest.raises(oc.OptcalError, match="sigma_pos"):
        weight_rows(J, 0.0, 1e-3)
    with pytest.raises(oc.OptcalError, match="3 or 6 rows"):
        weight_rows(J[:, :4], 1.0, 1.0)


def test_validation_weight_is_the_mean_of_position_row_products():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(7, 6, 4))
    ref = sum(J[v, :3].T @ J[v, :3] for v in range(7)) / 7
    np.testing.assert_allclose(validation_weight(J), ref, rtol=1e-13)
    np.testing.assert_allclose(validation_weight(J[:, :3]), ref, rtol=1e-13)
    with pytest.raises(oc.OptcalError):
        validation_weight(J[0])


def test_v_is_the_expected_squared_position_error_of_weighted_least_squares():
    """Monte Carlo: σ-weighted LS on noisy data; mean ‖G_v δp‖² over validation configurations = tr(W M_w⁻¹)."""
    rng = np.random.default_rng(4)
    n, m = 8, 5
    J = rng.normal(size=(n, 6, m))  # design blocks, rows [m, m, m, rad, rad, rad]
    G = rng.normal(size=(20, 6, m))  # validation configurations (only their position rows matter)
    sigma_pos, sigma_rot = 2e-3, 5e-2
    Jw = weight_rows(J, sigma_pos, sigma_rot)
    M = np.einsum("kri,krj->ij", Jw, Jw)
    W = validation_weight(G)
    predicted = -make_criterion("V", W).value(M)
    X = J.reshape(-1, m)
    sig = np.tile([sigma_pos] * 3 + [sigma_rot] * 3, n)
    runs = 4000
    err2 = np.empty(runs)
    for r in range(runs):
        y = rng.normal(size=X.shape[0]) * sig  # measurement noise; true parameter error 0
        dp = np.linalg.lstsq(X / sig[:, None], y / sig, rcond=None)[0]
        err2[r] = np.mean(np.sum((G[:, :3] @ dp) ** 2, axis=1))
    se = err2.std() / np.sqrt(runs)
    assert abs(err2.mean() - predicted) < 4 * se
    assert abs(err2.mean() - predicted) < 0.06 * predicted


def test_pd_factor_decides_by_cholesky_and_ridges_rank_deficient_matrices():
    rng = np.random.default_rng(5)
    for _ in range(50):
        X = rng.normal(size=(5, 8))
        M = X.T @ X  # rank 5 of 8: singular in exact arithmetic
        F = pd_factor(M)
        assert F.ridge > 0 or np.linalg.eigvalsh(M)[0] > 0
        np.testing.assert_allclose(F.L @ F.L.T, M + F.ridge * np.eye(8), atol=1e-10 * np.trace(M))
        assert pd_factor(M, ridge=False) is None or F.ridge == 0
    A = rng.normal(size=(4, 4))
    F = pd_factor(A @ A.T + np.eye(4))
    assert F.ridge == 0
    np.testing.assert_allclose(F.logdet, np.linalg.slogdet(A @ A.T + np.eye(4))[1], rtol=1e-12)


def test_update_terms_sign_minus_marks_indefinite_results():
    M = np.eye(3)
    J = np.array([[[2.0, 0.0, 0.0]]])  # removing 4·e1e1ᵀ from I: not positive definite
    ld, dtr = update_terms(pd_factor(M), J, -1.0, np.eye(3))
    assert ld[0] == -np.inf and dtr[0] == np.inf


def test_weight_rows_with_a_distance_term_divides_each_block_by_its_own_sigma():
    rng = np.random.default_rng(5)
    J = rng.normal(size=(4, 6, 5))
    pts = rng.normal(size=(4, 3)) * 2.0
    Jw = weight_rows(J, 2e-5, 1e-3, sigma_pos_ppm=5.0, points=pts)
    sigma = 2e-5 + 5e-6 * np.sqrt(np.sum(pts ** 2, axis=1))
    np.testing.assert_allclose(Jw[:, :3], J[:, :3] / sigma[:, None, None], rtol=1e-15)
    np.testing.assert_allclose(Jw[:, 3:], J[:, 3:] / 1e-3, rtol=1e-15)
    np.testing.assert_array_equal(weight_rows(J, 2e-5, 1e-3, sigma_pos_ppm=0.0, points=pts), weight_rows(J, 2e-5, 1e-3))
    with pytest.raises(oc.OptcalError, match="points"):
        weight_rows(J, 2e-5, 1e-3, sigma_pos_ppm=5.0)
    with pytest.raises(oc.OptcalError, match="shape"):
        weight_rows(J, 2e-5, 1e-3, sigma_pos_ppm=5.0, points=pts[:3])


def test_row_weights_numbers_and_casadi_expression_agree_with_the_distance():
    """RowWeights.at: 1/(a + b·1e-6·‖p‖) with ‖p‖ from the plain-numpy kinematics (a tracker frame 2 m away);
    its CasADi expression has the same value (exact beyond 1 cm from the tracker) and a
    q-derivative equal to central differences of the numbers."""
    import casadi as ca

    import reference
    from optcal.doe import RowWeights

    p = oc.load_problem("ur5e_cell")
    rw = RowWeights(2e-5, 1.75e-4, 5.0, 6)
    Q = np.random.default_rng(6).uniform(-2, 2, size=(5, 6))
    d = np.array([np.linalg.norm(reference.fk(p.robot, q, p.model.nominal)[:3, 3]) for q in Q])
    assert d.min() > 1.0
    w = rw.at(p.model, Q)
    np.testing.assert_allclose(w[:, :3], np.repeat((1 / (2e-5 + 5e-6 * d))[:, None], 3, axis=1), rtol=1e-12)
    np.testing.assert_array_equal(w[:, 3:], np.full((5, 3), 1 / 1.75e-4))
    q = ca.SX.sym("q", 6)
    expr = rw.casadi(p.model, q)
    f = ca.Function("w", [q], [expr, ca.jacobian(expr, q)])
    h = 1e-6
    for k, qk in enumerate(Q):
        val, jac = (np.array(v) for v in f(qk))
        np.testing.assert_allclose(val.ravel(), w[k], rtol=1e-9)
        fd = np.column_stack([(rw.at(p.model, qk + h * e) - rw.at(p.model, qk - h * e))[0] / (2 * h) for e in np.eye(6)])
        np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    for bad, match in (({"sigma_pos": 0.0}, "sigma_pos"), ({"sigma_pos_ppm": -1.0}, "sigma_pos_ppm"),
                       ({"sigma_rot": None}, "sigma_rot"), ({"n_rows": 4}, "3 or 6 rows")):
        kw = dict(sigma_pos=2e-5, sigma_rot=1e-3, sigma_pos_ppm=5.0, n_rows=6) | bad
        with pytest.raises(oc.OptcalError, match=match):
            RowWeights(**kw)
    with pytest.raises(oc.OptcalError, match="differ between configurations"):
        rw.rows()
