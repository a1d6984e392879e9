"""Identification: synthetic truth, covariance against Monte-Carlo spread, wrap-around, failures."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import optcal as oc
import optcal.identification as ident
from optcal.identification import identify, min_measurements
from optcal.rotations import matrix_to_quaternion, quaternion_to_matrix
from optcal.measurements import Measurements, parameter_errors, simulate_measurements
from optcal.simulation import random_configurations

from reference import TABLE5_DEG


@pytest.fixture(scope="module")
def table5():
    return np.radians(TABLE5_DEG)


def _truth(problem, scale, seed):
    return problem.model.nominal + scale * parameter_errors(problem, rng=seed)


@pytest.mark.parametrize("method", ["lls", "ipopt"])
@pytest.mark.parametrize("scale", [1, 10])
def test_noise_free_truth_is_recovered(p4, table5, method, scale):
    p_true = _truth(p4, scale, seed=scale)
    T = p4.model.fk_batch(table5, p_true)
    res = identify(p4, table5, T, method=method)
    assert res.success, res.message
    idx = p4.param_index
    np.testing.assert_allclose(res.x, p_true[idx], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.p, p_true, rtol=0, atol=1e-9)  # undeclared parameters stay nominal
    np.testing.assert_allclose(res.x_error, p_true[idx] - p4.model.nominal[idx], atol=1e-9)
    assert res.rms_position_mm < 1e-9 and res.rms_rotation_deg < 1e-9
    assert set(res.parameters) == set(p4.parameters)


@pytest.mark.parametrize("method", ["lls", "ipopt"])
def test_noise_free_position_only(method):
    # Position measurement: alpha4, theta4, beta4 only rotate the end effector (README), so drop them.
    base = oc.load_problem("paper_4dof")
    params = [p for p in base.parameters if p not in ("alpha4", "theta4", "beta4")]
    problem = oc.load_problem("paper_4dof", measurement="position", parameters=params, n_min=5)
    q = random_configurations(problem, 12, rng=3)
    p_true = problem.model.nominal + parameter_errors(problem, rng=4)
    meas = simulate_measurements(problem, q, p_true)
    res = identify(problem, q, meas, method=method)
    assert res.success and res.residuals.shape == (12, 3)
    np.testing.assert_allclose(res.x, p_true[problem.param_index], atol=1e-9)


def test_position_problem_with_unidentifiable_parameters_is_refused(p4):
    problem = oc.load_problem("paper_4dof", measurement="position", parameters=p4.parameters, n_min=6)
    assert problem.n_params == 16
    q = random_configurations(problem, 20, rng=0)
    with pytest.raises(oc.OptcalError, match="rank 13"):
        identify(problem, q, problem.model.fk_batch(q)[:, :3, 3])


def test_measured_formats_agree(p4, table5):
    p_true = _truth(p4, 1, seed=5)
    T = p4.model.fk_batch(table5, p_true)
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]  # scipy is scalar-last
    quat[::2] *= -1  # q and -q are the same rotation
    rows = np.hstack([T[:, :3, 3], quat])
    a = identify(p4, table5, T, method="lls")
    b = identify(p4, table5, rows, method="lls")
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)


def test_quaternion_conversions_against_scipy():
    rng = np.random.default_rng(0)
    R = Rotation.random(200, random_state=1).as_matrix()
    R[0] = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()          # 180° rotations
    R[1] = Rotation.from_rotvec([0, np.pi, 0]).as_matrix()
    R[2] = Rotation.from_rotvec(np.pi * np.array([1, 1, 0]) / np.sqrt(2)).as_matrix()
    quat = matrix_to_quaternion(R)
    ref = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    ref *= np.where(ref[:, :1] < 0, -1, 1)
    sign = np.sign(np.sum(quat * ref, axis=1))[:, None]   # qw = 0 leaves the sign free
    np.testing.assert_allclose(quat, sign * ref, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(quat), R, atol=1e-12)
    q = rng.standard_normal((50, 4))
    np.testing.assert_allclose(quaternion_to_matrix(q), Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), atol=1e-12)


def test_covariance_matches_monte_carlo_spread(p4, table5):
    """Spread of LLS estimates over 400 noisy runs equals the reported standard errors (within 15 %)."""
    sigma_pos, sigma_rot = 1e-5, 1e-3
    p_true = _truth(p4, 1, seed=11)
    idx = p4.param_index
    estimates, stds, s2 = [], [], []
    rng = np.random.default_rng(12)
    for _ in range(400):
        meas = simulate_measurements(p4, table5, p_true, sigma_pos=sigma_pos, sigma_rot=sigma_rot, rng=rng)
        res = identify(p4, table5, meas, method="lls", sigma_pos=sigma_pos, sigma_rot=sigma_rot)
        assert res.success
        estimates.append(res.x)
        stds.append(res.x_std)
        s2.append(res.s2)
    estimates = np.array(estimates)
    empirical = estimates.std(axis=0, ddof=1)
    reported = np.sqrt(np.mean(np.square(stds), axis=0))
    np.testing.assert_allclose(empirical / reported, 1.0, atol=0.15)
    # cov_sigma (σ known exactly) is the covariance itself; s² is chi²/dof with mean 1
    np.testing.assert_allclose(empirical / np.sqrt(np.diag(res.cov_sigma)), 1.0, atol=0.15)
    assert abs(np.mean(s2) - 1.0) < 0.05
    # unbiased: the mean estimate lies within 4 standard errors of the mean of the truth
    assert np.all(np.abs(estimates.mean(axis=0) - p_true[idx]) < 4 * empirical / np.sqrt(len(estimates)))


@pytest.mark.parametrize("noise", [(1e-5, 1e-3, 1e-5, 1e-3), (1e-6, 1e-3, 1e-4, 1e-3), (3e-5, 0.03, 3e-5, 0.03)])
def test_ipopt_and_lls_agree_with_noise(p4, table5, noise):
    sigma_pos, sigma_rot, w_pos, w_rot = noise  # data noise, and the weights used (not always the same)
    for seed in range(10):
        p_true = _truth(p4, 1, seed=21 + seed)
        meas = simulate_measurements(p4, table5, p_true, sigma_pos=sigma_pos, sigma_rot=sigma_rot, rng=seed)
        a = identify(p4, table5, meas, method="lls", sigma_pos=w_pos, sigma_rot=w_rot)
        b = identify(p4, table5, meas, method="ipopt", sigma_pos=w_pos, sigma_rot=w_rot)
        assert a.success and b.success, (a.message, b.message)
        # the smooth (sin-angle) rotation residual and the rotation vector agree to first order
        assert np.all(np.abs(a.x - b.x) < 0.05 * a.x_std)
        np.testing.assert_allclose(a.x_std, b.x_std, rtol=0.02)


def _yaw_deg(T):
    return np.degrees(np.arctan2(T[..., 1, 0], T[..., 0, 0]))


@pytest.mark.parametrize("method", ["lls", "ipopt"])
def test_orientations_near_180_degrees_yaw(p4, method):
    """Measured yaw on both sides of ±180°: no wrap-around trouble.

    With yaw = atan2(R10, R00) (Z-Y-X), 1440 of the 4-DOF grid configurations lie within 0.5° of ±180° yaw:
    many measured orientations sit on the wrap-around.
    """
    pool = p4.candidates()
    T_nom = p4.model.fk_batch(pool)
    yaw = _yaw_deg(T_nom)
    near = np.flatnonzero(np.abs(np.abs(yaw) - 180) < 0.5)
    assert len(near) > 100
    rng = np.random.default_rng(31)
    q = pool[rng.choice(near, 16, replace=False)]
    p_true = _truth(p4, 1, seed=32)
    meas = simulate_measurements(p4, q, p_true, sigma_pos=1e-6, sigma_rot=1e-3, rng=33)
    measured_yaw = _yaw_deg(meas.rotation)
    predicted_yaw = _yaw_deg(p4.model.fk_batch(q))
    # the data really straddle the cut: measured and nominal yaw differ by ~360° for some configurations
    assert np.any(np.abs(measured_yaw - predicted_yaw) > 300)
    assert (measured_yaw > 179).any() and (measured_yaw < -179).any()
    res = identify(p4, q, meas, method=method, sigma_pos=1e-6, sigma_rot=1e-3)
    assert res.success, res.message
    assert res.rms_rotation_deg < 0.5  # residuals are small rotations, not 360° jumps
    z = (res.x - p_true[p4.param_index]) / res.x_std
    assert np.all(np.abs(z) < 5)


def test_robust_loss_resists_an_outlier(p4, table5):
    q = np.vstack([table5, random_configurations(p4, 10, rng=41)])
    p_true = _truth(p4, 1, seed=42)
    meas = simulate_measurements(p4, q, p_true, sigma_pos=1e-5, sigma_rot=1e-4, rng=43)
    pos = meas.position.copy()
    pos[3] += [0.005, -0.004, 0.003]  # one bad measurement: ~7 mm off
    bad = Measurements(q=meas.q, position=pos, rotation=meas.rotation)
    lin = identify(p4, q, bad, method="lls", sigma_pos=1e-5, sigma_rot=1e-4)
    for method in ("lls", "ipopt"):
        hub = identify(p4, q, bad, method=method, sigma_pos=1e-5, sigma_rot=1e-4, loss="huber")
        assert hub.success
        err_lin = np.abs(lin.x - p_true[p4.param_index]).max()
        err_hub = np.abs(hub.x - p_true[p4.param_index]).max()
        assert err_hub < 0.1 * err_lin
        assert np.argmax(hub.residual_position_mm) == 3


def test_non_convergence_is_reported(p4, table5):
    p_true = _truth(p4, 10, seed=51)
    T = p4.model.fk_batch(table5, p_true)
    for method in ("lls", "ipopt"):
        res = identify(p4, table5, T, method=method, max_iter=1)
        assert not res.success and res.status == -1
        with pytest.raises(oc.SolverError, match="did not converge"):
            identify(p4, table5, T, method=method, max_iter=1, raise_on_failure=True)


def test_bad_input(p4, table5):
    T = p4.model.fk_batch(table5)
    need = min_measurements(p4)
    assert need == 3  # 3 poses give 18 > 16 rows
    with pytest.raises(oc.OptcalError, match="at least 3 are needed"):
        identify(p4, table5[:2], T[:2])
    with pytest.raises(oc.OptcalError, match="orientations are missing"):
        identify(p4, table5, T[:, :3, 3])
    with pytest.raises(oc.OptcalError, match="expected 10 measured positions"):
        identify(p4, table5, T[:9])
    rows = np.hstack([T[:, :3, 3], np.tile([1.0, 0.1, 0, 0], (10, 1))])
    with pytest.raises(oc.OptcalError, match="quaternion norm"):
        identify(p4, table5, rows)
    T_nan = T.copy()
    T_nan[4, 0, 3] = np.nan
    with pytest.raises(oc.OptcalError, match="measurement 5 contains a non-finite"):
        identify(p4, table5, T_nan)
    with pytest.raises(oc.OptcalError, match="outside its limits"):
        identify(p4, table5 + np.radians([0, 0, 0, 200]), T)
    with pytest.raises(oc.OptcalError, match="unknown identification method"):
        identify(p4, table5, T, method="newton")
    with pytest.raises(oc.OptcalError, match="sigma_pos"):
        identify(p4, table5, T, sigma_pos=0)
    same = np.tile(table5[:1], (10, 1))
    with pytest.raises(oc.OptcalError, match="do not identify"):
        identify(p4, same, p4.model.fk_batch(same))


@pytest.mark.slow
@pytest.mark.parametrize("method", ["lls", "ipopt"])
def test_covariance_thorough(p4, method):
    """2000 runs on a random 12-configuration design: spread vs reported std within 6 % (both solvers)."""
    q = random_configurations(p4, 12, rng=61)
    sigma_pos, sigma_rot = 1e-5, 2e-3
    p_true = _truth(p4, 1, seed=62)
    rng = np.random.default_rng(63)
    est, var = [], []
    for _ in range(2000):
        meas = simulate_measurements(p4, q, p_true, sigma_pos=sigma_pos, sigma_rot=sigma_rot, rng=rng)
        res = identify(p4, q, meas, method=method, sigma_pos=sigma_pos, sigma_rot=sigma_rot)
        assert res.success
        est.append(res.x)
        var.append(np.diag(res.cov))
    ratio = np.array(est).std(axis=0, ddof=1) / np.sqrt(np.mean(var, axis=0))
    np.testing.assert_allclose(ratio, 1.0, atol=0.06)


# ------------------------------------------------------------------------------------ exact data (issue 14)


def _full_range(problem, n, seed):
    """Configurations drawn uniformly over the robot's whole joint range."""
    lims = problem.robot.limits
    return np.random.default_rng(seed).uniform(lims[:, 0], lims[:, 1], (n, problem.n_joints))


@pytest.mark.parametrize("method", ["lls", "ipopt"])
@pytest.mark.parametrize("name", ["paper_4dof", "paper_5dof"])
def test_exact_data_is_a_stationary_point(name, method):
    """Noise-free measurements leave residuals at the rounding floor (1e-15 m); with sigma_pos = 1e-7 m the
    weighted residual norm exceeds the old absolute floor 1e-8 and the gradient, also at the rounding floor,
    was compared with it: 'not a stationary point'. Judged against the noise scale, it is a success, and the
    estimate is the synthetic truth."""
    problem = oc.load_problem(name)
    q = _full_range(problem, 300, seed=7)
    p_true = _truth(problem, 1, seed=8)
    T = problem.model.fk_batch(q, p_true)
    res = identify(problem, q, T, method=method, sigma_pos=1e-7)
    assert res.success and res.status >= 0, res.message
    assert np.max(np.linalg.norm(res.residuals[:, :3], axis=1)) < 1e-12   # the data are exact
    np.testing.assert_allclose(res.x, p_true[problem.param_index], rtol=0, atol=1e-11)


@pytest.mark.parametrize("name", ["paper_4dof", "paper_5dof"])
def test_an_unconverged_fit_is_not_a_stationary_point(name):
    """One Gauss-Newton step from a start 10x the usual errors away is no solution: the iteration limit says so,
    and the stationarity test alone (the result checked as if the solver had claimed convergence) too."""
    problem = oc.load_problem(name)
    q = _full_range(problem, 60, seed=9)
    p_true = _truth(problem, 10, seed=10)
    T = problem.model.fk_batch(q, p_true)
    for method in ("lls", "ipopt"):
        res = identify(problem, q, T, method=method, max_iter=1)
        assert not res.success and res.status == -1
    one_step = identify(problem, q, T, method="lls", max_iter=1)
    W = np.empty((len(q), 6))
    W[:, :3], W[:, 3:] = 1 / one_step.sigma_pos, 1 / one_step.sigma_rot
    checked, _ = ident._finish(problem, q, T[:, :3, 3], T[:, :3, :3], one_step.p, W, "linear", 3.0, "lls", 1, 0,
                               "converged", one_step.sigma_pos, one_step.sigma_rot)
    assert not checked.success and "not a stationary point" in checked.message
    # the converged fit of the same data passes the same test
    done = identify(problem, q, T, method="lls")
    assert done.success
    np.testing.assert_allclose(done.x, p_true[problem.param_index], rtol=0, atol=1e-10)


# ------------------------------------------------------------------------------------ chunked factorisation (issue 14)


def _chunk_by(monkeypatch, n):
    """Chunks of ``n`` measurements, where they are read: the LLS factorisation and the result's (kept or not) X_w."""
    for module in (ident.lls, ident.diagnostics):
        monkeypatch.setattr(module, "CHUNK_MEASUREMENTS", n)


@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_chunked_factorisation_matches_the_stacked_matrix(p4, monkeypatch, loss):
    """Chunks of 7 measurements (the last one partial) give what the stacked weighted identification matrix gives
    in plain numpy: the covariance (XᵀX)⁻¹, the leverages behind the per-block σ factors, the estimate."""
    q = random_configurations(p4, 53, rng=21)
    meas = simulate_measurements(p4, q, _truth(p4, 1, seed=22), rng=23, noise="tracker")
    meas.position[4] += 2e-4   # an outlier, so that the huber weights differ from 1
    whole = identify(p4, q, meas, method="lls", noise="tracker", loss=loss)
    _chunk_by(monkeypatch, 7)
    res = identify(p4, q, meas, method="lls", noise="tracker", loss=loss)
    assert res.success and whole.success and res.jac is None and whole.jac is not None
    np.testing.assert_allclose(res.x, whole.x, rtol=0, atol=1e-9 * np.max(whole.x_std))
    # the reference: the stacked matrix at the solution, IRLS-weighted as the fit is
    W = np.empty((53, 6))
    W[:, :3], W[:, 3:] = (1 / res.sigma_position)[:, None], 1 / res.sigma_rot
    X = (p4.model.jacobian_batch(q, res.p) * W[:, :, None]).reshape(-1, p4.n_params)
    rw = (res.residuals * W).ravel()
    z = (rw / res.f_scale) ** 2
    drho = np.ones_like(z) if loss == "linear" else np.where(z <= 1, 1.0, 1 / np.sqrt(np.maximum(z, 1)))
    Xr = X * np.sqrt(drho)[:, None]
    np.testing.assert_allclose(res.cov_sigma, np.linalg.inv(Xr.T @ Xr), rtol=1e-8, atol=0)
    Q, _ = np.linalg.qr(Xr)
    share = (1 - np.sum(Q**2, axis=1)).reshape(53, 6)
    inlier = np.ones(53, dtype=bool)
    inlier[[o["measurement"] - 1 for o in res.outliers]] = False
    wrss = (drho * rw**2).reshape(53, 6)
    for block, sl in (("position", slice(0, 3)), ("rotation", slice(3, 6))):
        ref = np.sqrt(wrss[inlier, sl].sum() / share[inlier, sl].sum())
        assert res.sigma_factor[block] == pytest.approx(ref, rel=1e-9)
        assert whole.sigma_factor[block] == pytest.approx(ref, rel=1e-9)


def test_lls_never_holds_the_stacked_matrix(monkeypatch):
    """5 000 pose measurements of the 5-DOF robot: the stacked weighted identification matrix alone is 4.8 MB (the
    old code held it, a copy and its SVD's U: a peak of 31 MB); chunked by 250 measurements the whole
    identification allocates less than that one matrix (its O(N·rows) vectors stay)."""
    import tracemalloc

    p5 = oc.load_problem("paper_5dof")
    n = 5_000
    q = _full_range(p5, n, seed=31)
    meas = simulate_measurements(p5, q, _truth(p5, 1, seed=32), rng=33, noise="paper")
    identify(p5, q[:50], p5.model.fk_batch(q[:50]), method="lls")   # compile and cache outside the measured run
    _chunk_by(monkeypatch, 250)
    stacked = n * 6 * p5.n_params * 8
    tracemalloc.start()
    try:
        res = identify(p5, q, meas, method="lls")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert res.success
    assert peak < stacked, f"peak {peak / 1e6:.1f} MB, the stacked matrix {stacked / 1e6:.1f} MB"


def test_cli_identifies_exact_measurements(tmp_path, capsys):
    """A noise-free rehearsal through the files: `optcal measure --noise none`, then `optcal identify` with both
    methods exits 0 and writes the truth (the old stationarity test failed IPOPT here: exit 1, nothing written)."""
    import json

    from optcal.cli import main

    q = np.random.default_rng(3).uniform(-150, 150, (400, 5))
    design = tmp_path / "design.csv"
    design.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg\n" + "".join(",".join(f"{v:.6f}" for v in row) + "\n"
                                                                       for row in q))
    meas, truth = tmp_path / "exact.csv", tmp_path / "truth.json"
    assert main(["measure", "paper_5dof", "--design", str(design), "--truth-errors", "paper", "--noise", "none",
                 "--seed", "1", "--truth-out", str(truth), "--out", str(meas)]) == 0
    p_true = json.loads(truth.read_text())["parameters"]
    for method in ("lls", "ipopt"):
        out = tmp_path / f"params_{method}.json"
        assert main(["identify", "paper_5dof", "--measurements", str(meas), "--method", method,
                     "--out", str(out)]) == 0, capsys.readouterr().err
        got = json.loads(out.read_text())
        assert got["success"]
        for name, value in got["parameters"].items():
            assert value == pytest.approx(p_true.get(name, got["nominal"][name]), abs=1e-9), name


# --- one validation dialect: identify and DesignSettings accept and refuse the same things -------------

# (keyword, value, what the message says): refused by both identify and DesignSettings
_SHARED_BAD = [("sigma_pos", "1e-5", "sigma_pos must be a number"),
               ("sigma_rot", True, "sigma_rot must be a number"),
               ("sigma_pos_ppm", "5", "sigma_pos_ppm must be a number"),
               ("noise", "bogus", "unknown noise preset 'bogus'"),
               ("noise", 3, "unknown noise preset 3"),
               ("method", "bogus", "unknown .*method 'bogus'"),
               ("method", None, "unknown .*method None")]


@pytest.fixture(scope="module")
def p4_measured(p4):
    q = random_configurations(p4, 12, rng=5)
    return q, simulate_measurements(p4, q, p4.model.nominal, sigma_pos=1e-6, sigma_rot=1e-3, rng=6)


@pytest.mark.parametrize("key, value, match", _SHARED_BAD, ids=[f"{k}={v!r}" for k, v, _ in _SHARED_BAD])
def test_identify_and_design_settings_refuse_the_same_input(p4, p4_measured, key, value, match):
    from optcal.doe import DesignSettings

    q, meas = p4_measured
    with pytest.raises(oc.OptcalError, match=match):
        identify(p4, q, meas, **{key: value})
    with pytest.raises(oc.OptcalError, match=match):
        DesignSettings(**{key: value})


@pytest.mark.parametrize("key, value", [("f_scale", "3"), ("chi2_factor", "3"), ("xtol", "1e-10"), ("max_iter", "5"),
                                        ("max_iter", 2.5), ("loss", "bogus"), ("hessian", None),
                                        ("raise_on_failure", "yes")])
def test_identify_refuses_strings_for_numbers_and_flags(p4, p4_measured, key, value):
    q, meas = p4_measured
    with pytest.raises(oc.OptcalError, match=key if key not in ("loss", "hessian") else f"unknown {key}"):
        identify(p4, q, meas, **{key: value})


def test_names_are_case_insensitive_in_identify_and_design_settings(p4, p4_measured):
    from optcal.doe import DesignSettings

    q, meas = p4_measured
    upper = identify(p4, q, meas, method="LLS", loss="Linear", noise="PAPER")
    lower = identify(p4, q, meas, method="lls", loss="linear", noise="paper")
    assert upper.method == "lls" and upper.loss == "linear" and np.array_equal(upper.x, lower.x)
    s = DesignSettings(method="PROPOSED", noise="Tracker", certificate="QUICK")
    assert (s.method, s.noise, s.certificate) == ("proposed", "tracker", "quick")
