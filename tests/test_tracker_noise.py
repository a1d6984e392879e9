"""Distance-dependent (laser-tracker) position noise: simulation, per-measurement weights in identify, CLI.

References: the noise formula σ = a + b·1e-6·‖p‖ with ‖p‖ from the plain-numpy kinematics of
tests/reference.py; weighted least squares solved again by scipy.optimize.least_squares on that
kinematics; the Monte-Carlo spread of the estimates.
"""

import json

import numpy as np
import pytest
from scipy.optimize import least_squares

import optcal as oc
from optcal.cli import main
from optcal.doe import validation_configurations
from optcal.measurements import NOISE_PRESETS, noise_ppm, position_sigma, simulate_measurements
from optcal.simulation import random_configurations

import reference


@pytest.fixture(scope="module")
def p4pos():
    """The paper's 4-DOF robot, position only: the measured point 0 to 1.1 m from the base origin."""
    return oc.load_problem("paper_4dof", measurement="position")


def _distance(problem, q, p):
    return np.array([np.linalg.norm(reference.fk(problem.robot, qi, p)[:3, 3]) for qi in q])


def test_tracker_preset_numbers():
    t = NOISE_PRESETS["tracker"]
    assert t["sigma_pos"] == 2e-5 and t["sigma_pos_ppm"] == 5.0          # 0.02 mm + 5 ppm
    assert t["sigma_rot"] == pytest.approx(np.radians(0.01), rel=1e-15)  # 0.01 deg
    assert t["sigma_enc"] == 5e-6
    assert all(NOISE_PRESETS[k]["sigma_pos_ppm"] == 0 for k in ("paper", "paper-variance", "none"))
    assert noise_ppm("tracker") == 5.0 and noise_ppm("paper") == 0.0 and noise_ppm("paper", 7) == 7.0
    np.testing.assert_allclose(position_sigma(2e-5, 5.0, [[2.0, 0, 0], [0, 0, -1.0]]), [3e-5, 2.5e-5], rtol=1e-15)
    for bad, match in ((-1, "non-negative"), (2e4, "too large"), ("5", "must be a number")):
        with pytest.raises(oc.OptcalError, match=match):
            noise_ppm("tracker", bad)


def test_simulated_noise_std_follows_the_distance(p4pos):
    """Three configurations at different distances, 4000 draws each: std per coordinate = a + b·d.

    The standard error of a standard deviation from N = 4000 normal draws is σ/√(2N) = 1.1 % of σ; the
    tolerance is 5 % (4.5 standard errors)."""
    pool = random_configurations(p4pos, 200, rng=2)
    d_pool = _distance(p4pos, pool, p4pos.model.nominal)
    q3 = pool[np.argsort(d_pool)[[2, 100, 197]]]   # near, middle and far
    d = _distance(p4pos, q3, p4pos.model.nominal)
    assert d.max() > 3 * d.min()   # the distances differ enough for the ppm term to show
    a, b = 1e-6, 200.0             # 200 ppm: the distance term dominates
    reps = 4000
    q = np.repeat(q3, reps, axis=0)
    meas = simulate_measurements(p4pos, q, sigma_pos=a, sigma_pos_ppm=b, rng=3)
    err = meas.position - p4pos.model.fk_batch(q)[:, :3, 3]
    for k in range(3):
        block = err[k * reps:(k + 1) * reps]
        np.testing.assert_allclose(block.std(axis=0, ddof=1), a + b * 1e-6 * d[k], rtol=0.05)
        assert np.all(np.abs(block.mean(axis=0)) < 4.5 * (a + b * 1e-6 * d[k]) / np.sqrt(reps))
    # ppm = 0 draws exactly what the constant-sigma simulation draws (same streams)
    m0 = simulate_measurements(p4pos, q3, sigma_pos=a, rng=4)
    m1 = simulate_measurements(p4pos, q3, sigma_pos=a, sigma_pos_ppm=0.0, rng=4)
    np.testing.assert_array_equal(m0.position, m1.position)


def test_simulated_noise_from_a_preset(p4pos):
    q = random_configurations(p4pos, 5, rng=1)
    a = simulate_measurements(p4pos, q, noise="tracker", rng=2)
    b = simulate_measurements(p4pos, q, sigma_pos=2e-5, sigma_pos_ppm=5.0, sigma_enc=5e-6, rng=2)
    np.testing.assert_array_equal(a.position, b.position)
    c = simulate_measurements(p4pos, q, noise="tracker", sigma_pos_ppm=0.0, rng=2)   # an override
    np.testing.assert_array_equal(c.position, simulate_measurements(p4pos, q, sigma_pos=2e-5, sigma_enc=5e-6,
                                                                    rng=2).position)
    with pytest.raises(oc.OptcalError, match="unknown noise preset"):
        simulate_measurements(p4pos, q, noise="laser")


def test_simulated_noise_refuses_bad_ppm(p4pos):
    q = random_configurations(p4pos, 3, rng=0)
    with pytest.raises(oc.OptcalError, match="sigma_pos_ppm"):
        simulate_measurements(p4pos, q, sigma_pos_ppm=-1)
    with pytest.raises(oc.OptcalError, match="too large"):
        simulate_measurements(p4pos, q, sigma_pos_ppm=1e5)


def _truth(problem, seed):
    return problem.model.nominal + oc.parameter_errors(problem, angle=0.05 * oc.deg, length=5e-4, rng=seed)


def _scipy_weighted_fit(problem, q, measured, sigma):
    """Weighted nonlinear least squares on the plain-numpy kinematics: min Σ ‖(p_meas − p(q, x)) / σ_i‖²."""
    idx = problem.param_index
    p0 = problem.model.nominal.copy()

    def residual(x):
        p = p0.copy()
        p[idx] = x
        pred = np.array([reference.fk(problem.robot, qi, p)[:3, 3] for qi in q])
        return ((measured - pred) / sigma[:, None]).ravel()

    sol = least_squares(residual, p0[idx], xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    assert sol.success
    return sol.x


@pytest.mark.parametrize("method", ["lls", "ipopt"])
def test_identify_weights_each_measurement_by_its_own_sigma(p4pos, method):
    """The estimate is the σ_i-weighted least-squares solution (σ_i from the measured point's distance),
    the same as scipy finds on independent kinematics; constant weights give another estimate."""
    q = random_configurations(p4pos, 70, rng=5)   # 70 > 64: the IPOPT map's padding carries weights too
    a, b = 1e-6, 100.0
    p_true = _truth(p4pos, 6)
    meas = simulate_measurements(p4pos, q, p_true, sigma_pos=a, sigma_pos_ppm=b, rng=7)
    res = oc.identify(p4pos, q, meas, method=method, sigma_pos=a, sigma_pos_ppm=b)
    assert res.success, res.message
    sigma = a + b * 1e-6 * np.linalg.norm(meas.position, axis=1)
    np.testing.assert_allclose(res.sigma_position, sigma, rtol=1e-14)
    x_ref = _scipy_weighted_fit(p4pos, q, meas.position, sigma)
    assert np.all(np.abs(res.x - x_ref) < 1e-3 * res.x_std), np.max(np.abs(res.x - x_ref) / res.x_std)
    plain = oc.identify(p4pos, q, meas, method=method, sigma_pos=a + b * 1e-6 * 0.7)
    assert np.max(np.abs(plain.x - x_ref) / res.x_std) > 0.05   # the weights make a difference
    assert res.to_dict()["sigma_pos_ppm"] == b and len(res.to_dict()["sigma_position"]) == 70


def test_per_measurement_sigma_covariance_matches_monte_carlo(p4pos):
    """300 noisy runs with σ_i = 1 µm + 100 ppm: the spread of the estimates equals the reported std (15 %),
    s² ≈ 1, and the σ_i-weighted estimates scatter less than constant-weighted ones (Gauss–Markov)."""
    q = random_configurations(p4pos, 16, rng=8)
    a, b = 1e-6, 100.0
    p_true = _truth(p4pos, 9)
    idx = p4pos.param_index
    rng = np.random.default_rng(10)
    est, est_plain, stds, s2 = [], [], [], []
    for _ in range(300):
        meas = simulate_measurements(p4pos, q, p_true, sigma_pos=a, sigma_pos_ppm=b, rng=rng)
        res = oc.identify(p4pos, q, meas, method="lls", sigma_pos=a, sigma_pos_ppm=b)
        assert res.success
        est.append(res.x)
        stds.append(res.x_std)
        s2.append(res.s2)
        est_plain.append(oc.identify(p4pos, q, meas, method="lls", sigma_pos=6e-5).x)
    est, est_plain = np.array(est), np.array(est_plain)
    empirical = est.std(axis=0, ddof=1)
    np.testing.assert_allclose(empirical / np.sqrt(np.mean(np.square(stds), axis=0)), 1.0, atol=0.15)
    assert abs(np.mean(s2) - 1.0) < 0.06
    assert np.all(np.abs(est.mean(axis=0) - p_true[idx]) < 4 * empirical / np.sqrt(len(est)))
    assert np.sum(empirical**2 / est_plain.std(axis=0, ddof=1) ** 2) < 0.9 * len(idx)


def test_sigma_check_and_outliers_use_each_measurements_sigma(p4pos):
    q = random_configurations(p4pos, 40, rng=11)
    a, b = 1e-6, 200.0
    p_true = _truth(p4pos, 12)
    meas = simulate_measurements(p4pos, q, p_true, sigma_pos=a, sigma_pos_ppm=b, rng=13)
    good = oc.identify(p4pos, q, meas, method="lls", sigma_pos=a, sigma_pos_ppm=b)
    assert good.warnings == [] and good.outliers == []
    assert 1 / 1.5 < good.sigma_factor["position"] < 1.5
    # the same data weighted with the constant part only: the residuals are far larger than assumed
    small = oc.identify(p4pos, q, meas, method="lls", sigma_pos=a)
    assert small.sigma_factor["position"] > 3 and "sigma_pos" in small.warnings[0]
    # a 10-sigma error at a near point (0.3 m) is an outlier for its own sigma, invisible at the farthest's
    dist = np.linalg.norm(meas.position, axis=1)
    near = int(np.argsort(dist)[5])
    assert 0.25 < dist[near] < 0.35 and dist.max() > 1.0
    pos = meas.position.copy()
    pos[near] += 10 * (a + b * 1e-6 * dist[near]) * np.array([1.0, 0.0, 0.0])
    bad = oc.identify(p4pos, q, pos, method="lls", sigma_pos=a, sigma_pos_ppm=b)
    assert [o["measurement"] for o in bad.outliers] == [near + 1]
    assert oc.identify(p4pos, q, pos, method="lls", sigma_pos=a + b * 1e-6 * dist.max()).outliers == []
    # ppm in the σ check's message and suggestion
    off = oc.identify(p4pos, q, meas, method="lls", sigma_pos=a / 10, sigma_pos_ppm=b / 10)
    assert any("ppm" in w and "sigma_pos_ppm" in w for w in off.warnings), off.warnings


def test_exact_data_warn_instead_of_dividing_by_zero(p4pos):
    q = random_configurations(p4pos, 12, rng=16)
    res = oc.identify(p4pos, simulate_measurements(p4pos, q, rng=1), method="lls")   # nominal robot, no noise
    assert res.success and res.sigma_factor["position"] == 0
    assert any("residuals are zero" in w for w in res.warnings)


def test_identify_refuses_an_overflowing_distance_sigma(p4pos):
    q = random_configurations(p4pos, 12, rng=17)
    pos = p4pos.model.fk_batch(q)[:, :3, 3]
    pos[3] = 1e308
    with pytest.raises(oc.OptcalError, match="overflow"):
        oc.identify(p4pos, q, pos, method="lls", sigma_pos_ppm=5)


def test_cli_tracker_noise_measure_identify(tmp_path):
    design = tmp_path / "d.csv"
    problem = oc.load_problem("paper_4dof", measurement="position")
    oc.write_configurations_csv(design, problem, random_configurations(problem, 20, rng=14))
    out, truth = tmp_path / "m.csv", tmp_path / "t.json"
    assert main(["measure", "paper_4dof", "--measurement", "position", "--design", str(design), "--truth-errors",
                 "paper", "--angle-error", "0.05", "--length-error", "0.0005", "--error-distribution", "normal",
                 "--truth-out", str(truth), "--noise", "tracker", "--out", str(out)]) == 0
    params = tmp_path / "p.json"
    assert main(["identify", "paper_4dof", "--measurement", "position", "--measurements", str(out), "--noise",
                 "tracker", "--method", "lls", "--out", str(params)]) == 0
    data = json.loads(params.read_text())
    assert data["sigma_pos"] == 2e-5 and data["sigma_pos_ppm"] == 5.0
    meas = oc.read_measurements(out, problem)
    np.testing.assert_allclose(data["sigma_position"], 2e-5 + 5e-6 * np.linalg.norm(meas.position, axis=1),
                               rtol=1e-12)
    p_true = oc.measurements.read_truth(truth, problem)
    z = [(data["parameters"][n] - p_true[i]) / data["std"][n] for n, i in zip(problem.parameters, problem.param_index)]
    assert np.max(np.abs(z)) < 5
    # --sigma-ppm overrides the preset
    assert main(["identify", "paper_4dof", "--measurement", "position", "--measurements", str(out), "--noise",
                 "tracker", "--sigma-ppm", "0", "--method", "lls", "--out", str(params)]) == 0
    assert json.loads(params.read_text())["sigma_pos_ppm"] == 0.0


@pytest.mark.parametrize("argv", [
    ["identify", "paper_4dof", "--measurements", "M", "--sigma-ppm", "-1"],
    ["identify", "paper_4dof", "--measurements", "M", "--sigma-ppm", "1e9"],
    ["measure", "paper_4dof", "--design", "D", "--truth-errors", "paper", "--out", "o.csv", "--sigma-ppm", "nan"],
    ["simulate", "paper_4dof", "--random", "5", "--sigma-ppm", "abc"],
    ["design", "paper_4dof", "--criterion", "V", "--noise", "tracker", "--sigma-ppm", "-3"],
    ["design", "paper_4dof", "--criterion", "V", "--noise", "tracker", "--sigma-ppm", "1e5"],
])
def test_cli_bad_ppm_is_one_line_exit_2(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--sigma-ppm" in err


def test_study_with_tracker_noise(p4pos):
    """The study draws ppm noise and weights by it: a larger ppm, a larger position error after calibration."""
    q = random_configurations(p4pos, 15, rng=15)
    small = oc.simulate_study(p4pos, {"d": q}, runs=20, rng=0, noise="tracker", sigma_pos_ppm=0.0)
    large = oc.simulate_study(p4pos, {"d": q}, runs=20, rng=0, noise="tracker", sigma_pos_ppm=100.0)
    assert small.settings["sigma_pos_ppm"] == 0.0 and large.settings["weight_pos_ppm"] == 100.0
    assert large.designs[0].delta_mean.mean() > 1.5 * small.designs[0].delta_mean.mean()


def test_cli_simulate_with_sigma_ppm(capsys):
    assert main(["simulate", "paper_4dof", "--measurement", "position", "--random", "12", "--runs", "4",
                 "--n-validation", "20", "--noise", "tracker", "--sigma-ppm", "50", "--workers", "1", "--json"]) == 0
    settings = json.loads(capsys.readouterr().out)["study"]["settings"]
    assert settings["sigma_pos_ppm"] == 50.0 and settings["weight_pos_ppm"] == 50.0 and settings["sigma_pos"] == 2e-5
    assert main(["simulate", "paper_4dof", "--measurement", "position", "--random", "12", "--runs", "4",
                 "--n-validation", "20", "--noise", "tracker", "--workers", "1"]) == 0
    assert "sigma_pos 2e-05 m + 5 ppm" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------------------
# The design with distance-dependent noise: every configuration weighted by its own σ

def _fd_blocks(problem, Q):
    """Identification Jacobian blocks (n, q, m) by central differences of the plain-numpy kinematics."""
    p0 = problem.model.nominal
    return np.array([reference.jacobian_fd(problem.robot, q, p0, problem.param_index, problem.measurement)
                     for q in Q])


def _reference_prediction(problem, Q, Qv, a, b, s_rot=None):
    """√tr(W M⁻¹) [mm], M = Σ J_iᵀ diag(1/σ_i²) J_i, σ_i = a + b·1e-6·‖p_i‖, W from the validation
    configurations' position rows: all from the plain-numpy kinematics (no optcal code)."""
    J = _fd_blocks(problem, Q)
    d = _distance(problem, Q, problem.model.nominal)
    w = np.repeat((1.0 / (a + b * 1e-6 * d))[:, None], J.shape[1], axis=1)
    if J.shape[1] == 6:
        w[:, 3:] = 1.0 / s_rot
    Jw = J * w[:, :, None]
    M = np.einsum("kri,krj->ij", Jw, Jw)
    G = _fd_blocks(problem, Qv)[:, :3]
    W = np.einsum("kri,krj->ij", G, G) / G.shape[0]
    return 1e3 * np.sqrt(np.trace(W @ np.linalg.inv(M))), W, d


def _identification_prediction(problem, Q, W, ppm, seed):
    """√tr(W C) [mm] with C = (X_wᵀX_w)⁻¹ the covariance of an identification (lls, the same noise model)
    on measurements simulated at Q."""
    meas = simulate_measurements(problem, Q, _truth(problem, seed), noise="tracker", sigma_pos_ppm=ppm, rng=seed + 1)
    res = oc.identify(problem, Q, meas, method="lls", noise="tracker", sigma_pos_ppm=ppm)
    assert res.success, res.message
    return 1e3 * np.sqrt(np.trace(W @ res.cov_sigma))


@pytest.mark.parametrize("ppm", [None, 50.0])
def test_tracker_design_predicts_what_the_identification_covariance_predicts(p4pos, ppm):
    """A V design with --noise tracker (20 µm + 5 ppm; and 50 ppm): its predicted RMS position error is the
    one the identification's own covariance gives at the design (within 5 %; it was 15 % below with the
    constant 20 µm) and equals the σ_i-weighted trace from independent kinematics; the certificate's
    design trace is the same quantity."""
    Qv = validation_configurations(p4pos, 50, rng=1)
    kw = {} if ppm is None else {"sigma_pos_ppm": ppm}
    r = oc.design(p4pos, n_poses=8, o1_min=0, criterion="V", noise="tracker", validation=Qv, rng=0, n_tries=2, **kw)
    b = 5.0 if ppm is None else ppm
    pred = r.criterion["predicted_rms_position_mm"]
    ref, W, d = _reference_prediction(p4pos, r.Q, Qv, 2e-5, b)
    ident = _identification_prediction(p4pos, r.Q, W, b, seed=3)
    assert abs(pred / ident - 1) < 0.05, (pred, ident)
    assert pred == pytest.approx(ref, rel=1e-5)
    assert r.criterion["sigma_pos_ppm"] == b
    np.testing.assert_allclose(r.criterion["sigma_position_mm"], 1e3 * (2e-5 + b * 1e-6 * np.array([d.min(), d.max()])),
                               rtol=1e-9)
    assert r.certificate["V"]["design_trace"] == pytest.approx((1e-3 * pred) ** 2, rel=1e-9)
    assert f"+ {b:g} ppm of the distance" in r.certificate["V"]["weighting"]
    assert r.stages["polish"]["ipopt_status"] == "Solve_Succeeded"


@pytest.mark.slow
def test_tracker_design_of_the_ur5e_cell_predicts_the_identification_covariance():
    """The issue's case (slow, ~30 s on a loaded 2-core machine): a 6-axis arm 1.6-3.2 m from the tracker,
    --noise tracker, criterion V: predicted RMS = the identification covariance's (it was 0.022 mm
    predicted for 0.036 mm)."""
    problem = oc.load_problem("ur5e_cell", measurement="position")
    Qv = validation_configurations(problem, 60, rng=1)
    r = oc.design(problem, n_poses=20, criterion="V", noise="tracker", validation=Qv, rng=0, n_tries=2,
                  certificate="none")
    pred = r.criterion["predicted_rms_position_mm"]
    ref, W, d = _reference_prediction(problem, r.Q, Qv, 2e-5, 5.0)
    assert d.min() > 1.0   # the tracker is metres away: the ppm term is a third of σ or more
    assert abs(pred / _identification_prediction(problem, r.Q, W, 5.0, seed=5) - 1) < 0.05
    assert pred == pytest.approx(ref, rel=1e-4)


def test_design_without_a_distance_term_is_the_constant_sigma_design(p4pos):
    """ppm = 0 takes the constant weighting: the tracker preset with --sigma-ppm 0 gives exactly the
    design of a constant σ of 20 µm (the 'paper' preset with that σ)."""
    Qv = validation_configurations(p4pos, 30, rng=1)
    kw = dict(n_poses=7, o1_min=0, criterion="V", validation=Qv, rng=0, n_tries=1, certificate="quick")
    a = oc.design(p4pos, noise="tracker", sigma_pos_ppm=0.0, **kw)
    b = oc.design(p4pos, noise="paper", sigma_pos=2e-5, **kw)
    np.testing.assert_array_equal(a.Q, b.Q)
    assert a.criterion["value"] == b.criterion["value"] and a.criterion["sigma_pos_ppm"] == 0.0
    assert a.certificate["V"]["trace_lower"] == b.certificate["V"]["trace_lower"]
    assert "ppm" not in a.certificate["V"]["weighting"]
    ref, _, _ = _reference_prediction(p4pos, a.Q, Qv, 2e-5, 0.0)
    assert a.criterion["predicted_rms_position_mm"] == pytest.approx(ref, rel=1e-5)


def test_cli_design_with_tracker_noise(tmp_path, capsys):
    out = tmp_path / "d.json"
    argv = ["design", "paper_4dof", "--measurement", "position", "--n-poses", "6", "--o1-min", "0", "--criterion",
            "V", "--n-validation", "30", "--tries", "1", "--no-polish", "--no-shrink", "--certificate", "none",
            "--noise", "tracker", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    crit = json.loads(out.read_text())["criterion"]
    assert crit["sigma_pos_ppm"] == 5.0 and "+ 5 ppm (" in text
    assert main(argv + ["--sigma-ppm", "40"]) == 0
    crit40 = json.loads(out.read_text())["criterion"]
    assert crit40["sigma_pos_ppm"] == 40.0 and crit40["predicted_rms_position_mm"] > crit["predicted_rms_position_mm"]
    assert json.loads(out.read_text())["settings"]["sigma_pos_ppm"] == 40.0
