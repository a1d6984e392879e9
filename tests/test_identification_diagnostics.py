"""Identification diagnostics and the mapped IPOPT solver.

Independent references: the noise levels and outliers planted in synthetic data, a finite-difference
Jacobian from the plain-numpy kinematics in ``reference.py`` (correlations), the LLS solver (IPOPT
results), and the normal distribution (how often an unbiased estimate lies within one std).
"""

import json
import types

import casadi as ca
import numpy as np
import pytest

import optcal as oc
import optcal.identification as ident
from optcal.cli import main
from optcal.measurements import NOISE_PRESETS, Measurements, parameter_errors, simulate_measurements
from optcal.simulation import random_configurations

from reference import TABLE5_DEG, fk, jacobian_fd

PAPER = NOISE_PRESETS["paper"]


def _truth(problem, seed):
    return problem.model.nominal + parameter_errors(problem, rng=seed)


def _position_problem():
    base = oc.load_problem("paper_4dof")
    params = [p for p in base.parameters if p not in ("alpha4", "theta4", "beta4")]
    return oc.load_problem("paper_4dof", measurement="position", parameters=params, n_min=5)


# ------------------------------------------------------------------------------------ defaults


def test_default_sigmas_are_the_paper_noise_preset(p4):
    q = np.radians(TABLE5_DEG)
    meas = simulate_measurements(p4, q, _truth(p4, 1), rng=2, **PAPER)
    res = oc.identify(p4, q, meas)
    assert (res.sigma_pos, res.sigma_rot) == (PAPER["sigma_pos"], PAPER["sigma_rot"]) == (1e-6, 1e-3)
    assert res.warnings == [] and res.outliers == []
    variance = oc.identify(p4, q, meas, noise="paper-variance")
    assert variance.sigma_pos == pytest.approx(np.sqrt(1e-3) * 1e-3) and variance.sigma_rot == pytest.approx(np.sqrt(1e-3))
    assert oc.identify(p4, q, meas, noise="paper-variance", sigma_pos=2e-6).sigma_pos == 2e-6
    with pytest.raises(oc.OptcalError, match="noise preset 'none' has sigma_pos = 0"):
        oc.identify(p4, q, meas, noise="none")
    with pytest.raises(oc.OptcalError, match="unknown noise preset"):
        oc.identify(p4, q, meas, noise="loud")


# ------------------------------------------------------------------------------------ σ check


@pytest.fixture(scope="module")
def forty(p4):
    return random_configurations(p4, 40, rng=5)


def test_sigma_warning_names_the_factor(p4, forty):
    """Data with σ_pos = 1e-4 m identified assuming 1e-6 m: the warning says ~100x and suggests ~1e-4."""
    p_true = _truth(p4, 6)
    meas = simulate_measurements(p4, forty, p_true, sigma_pos=1e-4, sigma_rot=1e-3, rng=7)
    for method in ("ipopt", "lls"):
        res = oc.identify(p4, forty, meas, method=method, sigma_pos=1e-6, sigma_rot=1e-3)
        assert res.success
        assert 80 < res.sigma_factor["position"] < 125
        assert 0.7 < res.sigma_factor["rotation"] < 1.4
        assert len(res.warnings) == 1
        text = res.warnings[0]
        factor = res.sigma_factor["position"]
        assert f"position residuals are {factor:.3g}x the assumed sigma_pos = 1e-06 m" in text
        assert f"suggest sigma_pos ~ {1e-6 * factor:.2g} m" in text
        assert "rotation residuals" not in text
    # matching σ: no warning, both factors near 1
    res = oc.identify(p4, forty, meas, sigma_pos=1e-4, sigma_rot=1e-3)
    assert res.warnings == []
    assert 0.8 < res.sigma_factor["position"] < 1.2 and 0.8 < res.sigma_factor["rotation"] < 1.2
    # the user's factor: 2 flags a 4x error in sigma_rot that the default 3 does not
    loose = oc.identify(p4, forty, meas, sigma_pos=1e-4, sigma_rot=2.5e-4)
    assert 3.2 < loose.sigma_factor["rotation"] < 4.8
    assert any("rotation residuals" in w for w in loose.warnings)
    half = oc.identify(p4, forty, meas, sigma_pos=1e-4, sigma_rot=5e-4)
    assert 1.6 < half.sigma_factor["rotation"] < 2.4
    assert half.warnings == []
    assert any("factor 1.5" in w for w in oc.identify(p4, forty, meas, sigma_pos=1e-4, sigma_rot=5e-4,
                                                      chi2_factor=1.5).warnings)


def test_sigma_warning_when_sigma_is_too_large():
    problem = _position_problem()
    q = random_configurations(problem, 40, rng=8)
    meas = simulate_measurements(problem, q, _truth(problem, 9), sigma_pos=1e-6, rng=10)
    res = oc.identify(problem, q, meas, sigma_pos=1e-4)
    assert 0.008 < res.sigma_factor["position"] < 0.0125 and "rotation" not in res.sigma_factor
    assert len(res.warnings) == 1 and "x smaller" in res.warnings[0]
    assert oc.identify(problem, q, meas, sigma_pos=1e-6).warnings == []


def test_cli_prints_the_sigma_warning(tmp_path, capsys):
    design = tmp_path / "design.json"
    problem = oc.load_problem("paper_4dof")
    design.write_text(json.dumps({"configurations_deg": np.degrees(random_configurations(problem, 40, rng=5)).tolist()}))
    meas = tmp_path / "m.csv"
    assert main(["measure", "paper_4dof", "--design", str(design), "--truth-errors", "paper", "--sigma-pos", "1e-4",
                 "--seed", "3", "--out", str(meas)]) == 0
    capsys.readouterr()
    out = tmp_path / "params.json"
    assert main(["identify", "paper_4dof", "--measurements", str(meas), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("optcal identify: warning: the assumed noise levels look off")
    assert "sigma_pos = 1e-06 m" in lines[0]
    assert "1 warning(s) on stderr" in captured.out
    data = json.loads(out.read_text())
    assert data["warnings"] == [lines[0].removeprefix("optcal identify: warning: ")]
    assert 80 < data["sigma_factor"]["position"] < 125
    # the matching sigma on the command line: no warning; a factor of 200 tolerates the wrong one
    for extra in (["--sigma-pos", "1e-4"], ["--sigma-factor", "200"]):
        assert main(["identify", "paper_4dof", "--measurements", str(meas), "--json"] + extra) == 0
        captured = capsys.readouterr()
        assert captured.err == "" and json.loads(captured.out)["warnings"] == []
    assert main(["identify", "paper_4dof", "--measurements", str(meas), "--sigma-factor", "1"]) == 2
    assert "chi2_factor must be greater than 1" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ outliers


@pytest.fixture(scope="module")
def outlier_case(p4):
    q = random_configurations(p4, 30, rng=7)
    p_true = _truth(p4, 8)
    meas = simulate_measurements(p4, q, p_true, rng=9, **PAPER)
    pos = meas.position.copy()
    pos[6] += [0.06, -0.05, 0.06]     # measurement 7 is 9.8 cm off
    bad = Measurements(q=meas.q, position=pos, rotation=meas.rotation)
    q_valid = random_configurations(p4, 100, rng=10)
    return q, p_true, meas, bad, q_valid


def _validation_error_mm(problem, q_valid, p, p_true):
    fk_batch = problem.model.fk_batch
    return float(np.max(np.linalg.norm(fk_batch(q_valid, p)[:, :3, 3] - fk_batch(q_valid, p_true)[:, :3, 3], axis=1)) * 1e3)


@pytest.mark.parametrize("method", ["ipopt", "lls"])
def test_planted_outlier_is_flagged_and_huber_recovers(p4, outlier_case, method):
    q, p_true, meas, bad, q_valid = outlier_case
    clean = oc.identify(p4, q, meas, method=method)
    assert clean.success and clean.outliers == [] and clean.warnings == []
    err_clean = _validation_error_mm(p4, q_valid, clean.p, p_true)
    assert err_clean < 0.01

    lin = oc.identify(p4, q, bad, method=method)
    assert lin.success                                   # converged: still success, but it says so
    assert [o["measurement"] for o in lin.outliers] == [7]
    assert lin.outliers[0]["position"] > 5
    warn = [w for w in lin.warnings if "look like outliers" in w]
    assert len(warn) == 1 and "measurement 7" in warn[0] and "huber" in warn[0] and "soft_l1" in warn[0]
    err_lin = _validation_error_mm(p4, q_valid, lin.p, p_true)
    assert err_lin > 1.0                                 # the outlier ruins the linear fit (mm, not µm)

    hub = oc.identify(p4, q, bad, method=method, loss="huber")
    assert hub.success
    assert [o["measurement"] for o in hub.outliers] == [7]
    assert hub.outliers[0]["position"] > 1e4             # against σ itself: the other residuals are clean
    assert any("the huber loss down-weights them" in w for w in hub.warnings)
    assert not any("noise levels" in w for w in hub.warnings)   # the outlier is left out of the σ check
    err_hub = _validation_error_mm(p4, q_valid, hub.p, p_true)
    assert err_hub < 1.5 * err_clean


def test_cli_outlier_warning_and_robust_loss(p4, outlier_case, tmp_path, capsys):
    from optcal.measurements import write_measurements

    q, p_true, _, bad, _ = outlier_case
    path = tmp_path / "bad.csv"
    write_measurements(path, p4, bad)
    assert main(["identify", "paper_4dof", "--measurements", str(path), "--json"]) == 0
    captured = capsys.readouterr()
    assert any("look like outliers" in line and "--loss huber" in line for line in captured.err.splitlines())
    data = json.loads(captured.out)
    assert [o["measurement"] for o in data["outliers"]] == [7] and data["outlier_threshold"] == 5
    assert main(["identify", "paper_4dof", "--measurements", str(path), "--loss", "huber", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    errors = np.array([data["parameters"][n] for n in p4.parameters]) - p_true[p4.param_index]
    clean_std = oc.identify(p4, q, outlier_case[2]).x_std
    assert np.all(np.abs(errors) < 4 * clean_std)


# ------------------------------------------------------------------------------------ correlations


@pytest.fixture(scope="module")
def near_redundant():
    """A robot with a base frame whose z rotation nearly coincides with theta1 (alpha1 = 0.05 rad)."""
    robot = oc.robot_from_table("corr3", [(0.05, 0.0, 0.0, 0.3, 0.0), (np.pi / 2, 0.1, 0.0, 0.0, 0.0),
                                          (0.0, 0.4, 0.0, 0.0, 0.0)], base=oc.Frame(), tool=oc.Frame(x=0.1))
    params = ("base_rz", "theta1", "a2", "theta2", "d2", "a3", "theta3", "alpha3", "tool_x")
    problem = oc.Problem(name="corr3", robot=robot, parameters=params, measurement="pose")
    p_true = problem.model.nominal.copy()
    for name, error in {"a2": 0.01, "a3": -0.01, "theta2": 0.002, "d2": 0.005}.items():
        p_true[robot.parameter_names.index(name)] += error
    return problem, random_configurations(problem, 20, rng=1), p_true


def test_near_redundant_pair_is_flagged(near_redundant, tmp_path, capsys):
    problem, q, p_true = near_redundant
    meas = simulate_measurements(problem, q, p_true, sigma_pos=1e-6, sigma_rot=1e-3, rng=2)
    res = oc.identify(problem, q, meas)
    assert res.success
    # reference: (JᵀJ)⁻¹ of the σ-weighted finite-difference Jacobian of the plain-numpy kinematics
    w = np.array([1e6] * 3 + [1e3] * 3)
    J = np.vstack([jacobian_fd(problem.robot, qi, res.p, problem.param_index) * w[:, None] for qi in q])
    C = np.linalg.inv(J.T @ J)
    R = C / np.outer(np.sqrt(np.diag(C)), np.sqrt(np.diag(C)))
    np.testing.assert_allclose(res.correlation, R, atol=1e-5)
    i, j = problem.parameters.index("base_rz"), problem.parameters.index("theta1")
    assert abs(R[i, j]) > 0.95
    assert np.sum(np.abs(R[np.triu_indices(len(R), 1)]) > 0.95) == 1
    assert len(res.correlated_pairs) == 1
    pair = res.correlated_pairs[0]
    assert pair["parameters"] == ["base_rz", "theta1"] and pair["rho"] == pytest.approx(R[i, j], abs=1e-5)
    assert oc.identify(problem, q, meas, rho_threshold=0.999).correlated_pairs == []
    data = res.to_dict()
    assert data["correlated_pairs"] == res.correlated_pairs and data["rho_threshold"] == 0.95
    np.testing.assert_allclose(data["correlation"]["matrix"], res.correlation)
    # fk of the reference agrees with the model (so the reference Jacobian is the same model's)
    np.testing.assert_allclose(fk(problem.robot, q[0], res.p), problem.model.fk_batch(q[:1], res.p)[0], atol=1e-12)


def test_weak_estimates_are_the_errors_within_one_std(near_redundant):
    """Parameters with no planted error are 'weak' in about 68 % of runs (|N(0,1)| < 1); planted errors never."""
    problem, q, p_true = near_redundant
    rng = np.random.default_rng(3)
    zero = [n for n in problem.parameters if p_true[problem.robot.parameter_names.index(n)]
            == problem.model.nominal[problem.robot.parameter_names.index(n)]]
    assert len(zero) == 5
    counts, runs = dict.fromkeys(problem.parameters, 0), 60
    for _ in range(runs):
        meas = simulate_measurements(problem, q, p_true, sigma_pos=1e-6, sigma_rot=1e-3, rng=rng)
        res = oc.identify(problem, q, meas, method="lls")
        for e in res.weak_estimates:
            counts[e["parameter"]] += 1
            k = problem.parameters.index(e["parameter"])
            assert e["std"] == res.x_std[k] and e["error"] == res.x_error[k]
    assert all(counts[n] == 0 for n in problem.parameters if n not in zero)
    rate = sum(counts[n] for n in zero) / (runs * len(zero))
    assert 0.55 < rate < 0.81


def test_cli_reports_pairs_and_weak_estimates(near_redundant, tmp_path, capsys, monkeypatch):
    problem, q, p_true = near_redundant
    from optcal.measurements import write_measurements
    import optcal.cli.identify as cli_identify

    monkeypatch.setattr(cli_identify, "problem_from_args", lambda args: problem)
    path = tmp_path / "m.csv"
    write_measurements(path, problem, simulate_measurements(problem, q, p_true, sigma_pos=1e-6, sigma_rot=1e-3, rng=2))
    assert main(["identify", "corr3", "--measurements", str(path)]) == 0
    text = capsys.readouterr().out
    assert "correlated pairs (|rho| > 0.95): base_rz/theta1 -0.99" in text
    assert "weak estimates (std > |identified - nominal|): base_rz" in text
    assert main(["identify", "corr3", "--measurements", str(path), "--rho-threshold", "0.999"]) == 0
    assert "no parameter pair correlated beyond |rho| 0.999" in capsys.readouterr().out


# ------------------------------------------------------------------------------------ mapped IPOPT solver


@pytest.mark.parametrize("n", [100, 130])
def test_ipopt_padded_blocks_agree_with_lls(p4, n):
    """Sizes above one block are padded with inactive copies: same answer as LLS, both Hessians."""
    q = random_configurations(p4, n, rng=n)
    meas = simulate_measurements(p4, q, _truth(p4, n + 1), rng=n + 2, **PAPER)
    a = oc.identify(p4, q, meas, method="lls")
    for hessian in ("gauss-newton", "exact"):
        b = oc.identify(p4, q, meas, hessian=hessian)
        assert b.success, b.message
        assert np.all(np.abs(a.x - b.x) < 0.01 * a.x_std)
        np.testing.assert_allclose(a.x_std, b.x_std, rtol=1e-3)
        assert b.s2 == pytest.approx(a.s2, rel=1e-3)


def test_ipopt_solver_is_reused_and_has_a_fixed_size(p4):
    ident._local.solvers = None
    q = random_configurations(p4, 120, rng=1)
    meas = simulate_measurements(p4, q, _truth(p4, 2), rng=3, **PAPER)
    oc.identify(p4, q, meas)
    oc.identify(p4, q[:100], Measurements(q=q[:100], position=meas.position[:100], rotation=meas.rotation[:100]))
    assert len(ident._local.solvers) == 1          # 100 and 120 measurements share the 128-slot solver
    s1 = ident._ipopt_solver(p4.model, ident._padded_size(120), "linear", 200, "gauss-newton").function
    assert s1 is ident._ipopt_solver(p4.model, ident._padded_size(100), "linear", 200, "gauss-newton").function
    big = ident._ipopt_solver(p4.model, ident._padded_size(20000), "linear", 200, "gauss-newton").function
    for name in ("nlp_f", "nlp_grad_f", "nlp_hess_l"):
        assert big.get_function(name).n_nodes() == s1.get_function(name).n_nodes()   # graph size independent of N


_IPOPT_PEAK = """
import sys
import numpy as np
import optcal as oc
import optcal.identification as ident
from optcal.measurements import NOISE_PRESETS, simulate_measurements, parameter_errors

def kib(key):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key))

solve, grown = ident._solve_ipopt, []
def measured(*args, **kwargs):   # the peak RSS increase while IPOPT runs
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")             # VmHWM := VmRSS
    before = kib("VmRSS")
    out = solve(*args, **kwargs)
    grown.append(kib("VmHWM") - before)
    return out
ident._solve_ipopt = measured
p = oc.load_problem("paper_4dof")
n = int(sys.argv[1])
q = np.random.default_rng(5).uniform(-np.pi, np.pi, (n, 4))
meas = simulate_measurements(p, q, p.model.nominal + parameter_errors(p, rng=1), rng=3, **NOISE_PRESETS["paper"])
oc.identify(p, q[:200], type(meas)(q=q[:200], position=meas.position[:200],
            rotation=meas.rotation[:200]))   # builds (and compiles) the solver
res = oc.identify(p, q, meas)
print(res.status, grown[-1] * 1024)
"""


def test_ipopt_memory_is_bounded_by_a_chunk_not_the_measurements(p4):
    """Before: the measurements were IPOPT's parameter vector, sliced into n-sized work vectors in each of
    nlp_f, nlp_grad_f and nlp_hess_l: the solve's peak grew by about 3.3 kB per measurement (167 MB at
    50 000, 2.6 GB at 10⁶ measurements, 4.3 times the weighted identification matrix). Now the sums run
    chunk by chunk on the caller's arrays: the peak RSS increase while IPOPT runs (a fresh process,
    paper_4dof, 50 000 measurements, ~22 MB measured) stays below the size of that matrix (N·6·16 doubles,
    38 MB), which IPOPT never needs."""
    import os
    import subprocess
    import sys

    if not os.access("/proc/self/clear_refs", os.W_OK):
        pytest.skip("needs Linux's /proc/self/clear_refs to reset the peak RSS")
    n = 50_000
    out = subprocess.run([sys.executable, "-c", _IPOPT_PEAK, str(n)], capture_output=True, text=True,
                         check=True, timeout=300).stdout.split()
    assert int(out[0]) == 0
    assert int(out[1]) < n * p4.n_rows * p4.n_params * 8


def test_chunked_sums_equal_one_mapped_sum_over_all_measurements(p4):
    """The Callbacks' chunk-by-chunk sums (2.4 chunks, the last padded) against the mapped Function over
    all the measurements at once (the previous evaluation): cost, gradient and Gauss–Newton Hessian."""
    n = 2 * ident._IPOPT_CHUNK + 9_000 + 5
    rng = np.random.default_rng(4)
    q = rng.uniform(-np.pi, np.pi, (n, 4))
    meas = simulate_measurements(p4, q, _truth(p4, 2), rng=3, **PAPER)
    W = rng.uniform(0.5, 2.0, (n, p4.n_rows)) * 1e3
    data = ident._Data(q, meas.position, meas.rotation, W, p4.model.nominal, 1.0)
    assert len(data.slices) == 3
    holder = types.SimpleNamespace(data=data, iterations=types.SimpleNamespace(caught=()))
    x = ca.DM(_truth(p4, 2)[p4.model.param_index])
    n_pad = ident._padded_size(n)
    idx = np.r_[np.arange(n), np.zeros(n_pad - n, dtype=int)]
    Y = np.vstack([meas.position[idx].T, meas.rotation[idx].transpose(0, 2, 1).reshape(n_pad, 9).T])
    whole = [q[idx].T, Y, np.r_[np.ones(n), np.zeros(n_pad - n)][None, :], x, p4.model.nominal, W[idx].T, 1.0]
    for i, f in enumerate(ident._measurement_terms(p4.model, "linear", "gauss-newton")):
        chunked = ident._ChunkedSum(f"optcal_test_sum{i}", f, holder).call([x])
        for a, b in zip(chunked, ident._mapped_sum(f, n_pad).call(whole)):
            a, b = np.array(a), np.array(b)
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max())


class _Stop(Exception):
    pass


def test_a_signal_while_ipopt_sums_stops_it_within_one_chunk(p4, monkeypatch):
    """The chunked sums run Python inside CasADi. Checked: a SIGINT during the start point's whitening
    (first chunk) or inside IPOPT (fifth) reaches the signal handler after the solve, not as a CasADi
    RuntimeError (``optcal identify`` exit 3 'internal error' without the deferral), and no chunk is
    evaluated after it (IPOPT ran on to the end of its iteration: 6.5 s at 10⁶ measurements)."""
    import signal

    n = ident._IPOPT_CHUNK + 100
    q = np.random.default_rng(6).uniform(-np.pi, np.pi, (n, 4))
    meas = simulate_measurements(p4, q, _truth(p4, 2), rng=3, **PAPER)
    chunk = ident._Data._chunk

    def stop(signum, frame):
        raise _Stop

    for at in (1, 5):
        calls = []

        def counted(self, sl, calls=calls, at=at):
            calls.append(sl)
            if len(calls) == at:
                signal.raise_signal(signal.SIGINT)
            return chunk(self, sl)

        monkeypatch.setattr(ident._Data, "_chunk", counted)
        previous = signal.signal(signal.SIGINT, stop)
        try:
            with pytest.raises(_Stop):
                oc.identify(p4, q, meas)
        finally:
            signal.signal(signal.SIGINT, previous)
        assert len(calls) == at


def test_bad_diagnostic_options(p4):
    q = np.radians(TABLE5_DEG)
    T = p4.model.fk_batch(q)
    for kw, msg in [({"chi2_factor": 0.5}, "chi2_factor must be greater than 1"),
                    ({"rho_threshold": 1.0}, "rho_threshold must lie in"),
                    ({"outlier_threshold": -1}, "outlier_threshold must be positive"),
                    ({"hessian": "bfgs"}, "unknown hessian")]:
        with pytest.raises(oc.OptcalError, match=msg):
            oc.identify(p4, q, T, **kw)


def test_median_of_chi3_constant():
    from scipy.stats import chi

    assert ident._MEDIAN_CHI3 == pytest.approx(chi.median(3), rel=1e-14)


@pytest.mark.parametrize("k", [0.7, 1, 2, 3.5, 10, 44, 300])
def test_chi2_tails_against_scipy(k):
    from scipy.stats import chi2

    for x in chi2.ppf([1e-9, 1e-4, 1e-3, 0.1, 0.5, 0.9], k).tolist() + chi2.isf([1e-3, 1e-4, 1e-9], k).tolist():
        lo, hi = ident._chi2_cdf_sf(x, k)
        assert lo == pytest.approx(chi2.cdf(x, k), rel=1e-9)
        assert hi == pytest.approx(chi2.sf(x, k), rel=1e-9)
