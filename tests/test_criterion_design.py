"""Design criteria through the pipeline and the CLI: wiring, values against direct formulas, stages that never
lose by their criterion, certificates that cover grid designs, bad input, the accuracy comparison."""

import json
import math

import casadi as ca
import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.doe import (Pool, design, exchange_design, polish_design, random_subset, shrink_design,
                        validation_configurations)
from optcal.doe._pool import information, logdet_threshold
from optcal.doe.exchange import best_addition
from optcal.doe.polish import _lower, _polish_nlp

SIGMA = (1e-6, 1e-3)  # the paper preset's sigma_pos [m], sigma_rot [rad]
ROWS = np.array([1 / SIGMA[0]] * 3 + [1 / SIGMA[1]] * 3)


def _fd_position_jacobian(problem, Q, h=1e-7):
    """∂p/∂(declared parameters) by central differences of the forward kinematics: (N, 3, m) [m per unit]."""
    model = problem.model
    p0 = model.nominal
    out = np.empty((Q.shape[0], 3, problem.n_params))
    for k, i in enumerate(problem.param_index):
        e = np.zeros_like(p0)
        e[i] = h
        out[:, :, k] = (model.fk_batch(Q, p0 + e)[:, :3, 3] - model.fk_batch(Q, p0 - e)[:, :3, 3]) / (2 * h)
    return out


def _direct(name, M, W=None):
    """The criterion's score of M by textbook formulas (no optcal code)."""
    if name == "O3":
        return float(np.linalg.eigvalsh(M)[0])
    if name == "D":
        return float(np.linalg.slogdet(M)[1])
    Minv = np.linalg.inv(M)
    return -float(np.trace(Minv if W is None else W @ Minv))


def test_v_value_of_a_design_equals_the_trace_computed_directly(p3, pool3):
    Qv = validation_configurations(p3, 40, rng=5)
    r = design(p3, 6, 0, criterion="V", validation=Qv, rng=0, pool=pool3, shrink=False, polish=False,
               certificate="none", n_tries=1)
    G = _fd_position_jacobian(p3, Qv)
    W = np.einsum("kri,krj->ij", G, G) / G.shape[0]
    J = np.stack([np.array(p3.model.jacobian(q, p3.model.nominal)) for q in r.Q])  # one by one, interpreted
    M = np.einsum("kri,krj->ij", J * ROWS[:, None], J * ROWS[:, None])
    want = -np.trace(W @ np.linalg.inv(M))
    assert r.criterion["name"] == "V" and r.criterion["weighting"] == "sigma"
    assert r.criterion["value"] == pytest.approx(want, rel=1e-6)
    assert r.criterion["predicted_rms_position_mm"] == pytest.approx(1e3 * math.sqrt(-want), rel=1e-6)
    assert r.criterion["validation"] == {"source": "array", "configurations": 40}
    assert (r.criterion["sigma_pos"], r.criterion["sigma_rot"]) == SIGMA


def test_criterion_defaults_and_names_in_any_case(p3, pool3):
    kw = dict(rng=0, pool=pool3, certificate="none", n_tries=1, shrink=False, polish=False)
    r = design(p3, 6, 0.0, **kw)
    assert (r.criterion["name"], r.criterion["weighting"]) == ("O3", "unweighted")
    assert r.criterion["value"] == pytest.approx(r.indices["O3"] ** 2, rel=1e-9)
    r = design(p3, 6, method="detmax-o1", **kw)
    assert (r.criterion["name"], r.criterion["weighting"]) == ("D", "unweighted")
    assert design(p3, 6, method="random", **{k: v for k, v in kw.items() if k != "n_tries"}).criterion is None
    r = design(p3, 6, 0.0, criterion="a", **kw)
    assert (r.criterion["name"], r.criterion["weighting"]) == ("A", "sigma")
    r = design(p3, 6, method="detmax-o1", criterion="o1", weighting="SIGMA", **kw)
    assert (r.criterion["name"], r.criterion["weighting"]) == ("D", "sigma")
    M = information(p3.model.jacobian_batch(r.Q) * ROWS[:, None])
    assert r.criterion["value"] == pytest.approx(_direct("D", M), rel=1e-12)
    r = design(p3, 6, 0.0, criterion="V", weighting="unweighted", noise="paper-variance", **kw)
    assert r.criterion["weighting"] == "unweighted" and "sigma_pos" not in r.criterion


@pytest.mark.parametrize("name, weighted, o1_min", [("D", False, None), ("D", True, 0.9), ("A", True, None),
                                                    ("V", True, 0.9), ("V", False, None), ("O3", True, None)])
def test_shrink_and_polish_never_return_a_worse_design_by_their_criterion(p3, pool3, name, weighted, o1_min):
    rows = ROWS if weighted else None
    W = None
    if name == "V":
        G = _fd_position_jacobian(p3, validation_configurations(p3, 30, rng=2))
        W = np.einsum("kri,krj->ij", G, G) / G.shape[0]
    J = pool3.J * (ROWS[:, None] if weighted else 1.0)
    ex = exchange_design(J, 6, o1_min, name, W=W, n_tries=1, rng=1, J_o1=pool3.J if weighted else None)
    Q0 = pool3.Q[ex.indices]

    def value(Q):
        Jq = p3.model.jacobian_batch(Q)
        return _direct(name, information(Jq * (ROWS[:, None] if weighted else 1.0)), W)

    v0 = value(Q0)
    assert v0 == pytest.approx(ex.value, rel=1e-9)
    sh = shrink_design(p3, Q0, o1_min, K=2, criterion=name, W=W, row_weights=rows)
    assert sh.value == pytest.approx(value(sh.Q), rel=1e-9, abs=1e-300)
    assert value(sh.Q) >= v0 - 1e-12 * abs(v0)
    po = polish_design(p3, sh.Q, o1_min, criterion=name, W=W, row_weights=rows)
    assert po.value == pytest.approx(value(po.Q), rel=1e-9)
    assert value(po.Q) >= value(sh.Q) - 1e-12 * abs(value(sh.Q))
    lims = p3.robot.limits
    assert np.all(po.Q >= lims[:, 0] - 1e-12) and np.all(po.Q <= lims[:, 1] + 1e-12)
    if o1_min:
        assert oc.observability_indices(p3.model.jacobian_batch(po.Q))["O1"] >= o1_min * (1 - 1e-9)
    if name in ("D", "A", "V") and weighted:
        assert po.ipopt_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _inlined_smooth(model, n, tril, diag_idx, rows, R, use_o1, lower=False):
    """The D/A/V polish NLP written out with n inlined Jacobians and CasADi's own derivatives (criterion V;
    ``lower``: R and Y lower triangular, only the lower triangle of Lc·Y − R constrained)."""
    d, m = model.n_joints, model.n_params
    q = ca.SX.sym("q", n * d)
    M = ca.SX.zeros(m, m)
    Mu = ca.SX.zeros(m, m)
    for i in range(n):
        Ji = model.jacobian(q[i * d:(i + 1) * d], model.nominal)
        Jw = ca.diag(ca.DM(rows)) @ Ji
        M = M + Jw.T @ Jw
        Mu = Mu + Ji.T @ Ji
    Lc, xLc = _lower("Lc", m)
    if lower:
        Y, xY = _lower("Y", m)
        D = Lc @ Y - ca.DM(R)
        solve_rows = ca.vertcat(*[D[i, j] for i, j in tril])
    else:
        Y = ca.SX.sym("Y", m, R.shape[1])
        xY = ca.vec(Y)
        solve_rows = ca.vec(Lc @ Y - ca.DM(R))
    Lu, xLu = _lower("Lu", m)
    Rc = M - Lc @ Lc.T
    Ru = Mu - Lu @ Lu.T
    g = ca.vertcat(*[Rc[i, j] for i, j in tril], solve_rows, *[Ru[i, j] for i, j in tril],
                   2 * ca.sum1(ca.vertcat(*[ca.log(xLu[k]) for k in diag_idx])))
    x = ca.vertcat(q, xLc, xY, xLu)
    f = ca.sumsqr(xY)
    lam = ca.SX.sym("lam", g.numel())
    lf = ca.SX.sym("lf")
    return ca.Function("ref", [x, lam, lf], [g, ca.jacobian(g, x), ca.hessian(lf * f + ca.dot(lam, g), x)[0], f])


@pytest.mark.parametrize("lower", [False, True])
def test_smooth_polish_derivatives_equal_the_inlined_ones(p3, lower):
    model = p3.model
    n, d, m = 4, model.n_joints, model.n_params
    tril = [(i, j) for j in range(m) for i in range(j, m)]
    diag_idx = [k for k, (i, j) in enumerate(tril) if i == j]
    nL = len(tril)
    rng = np.random.default_rng(0)
    rows = np.array([2.0, 2.0, 2.0, 0.5, 0.5, 0.5])
    R = np.tril(rng.standard_normal((m, m))) if lower else rng.standard_normal((m, 3))
    nlp, der = _polish_nlp(model, n, tril, diag_idx, True, "V", rows, R, True)
    Q = validation_configurations(p3, n, rng=1)
    y0 = rng.standard_normal(nL if lower else R.size)
    x0 = np.concatenate([Q.ravel(), rng.uniform(0.5, 1.5, nL), y0, rng.uniform(0.5, 1.5, nL)])
    lam = rng.standard_normal(nlp["g"].numel())
    ref = _inlined_smooth(model, n, tril, diag_idx, rows, R, True, lower)
    g_ref, J_ref, H_ref, f_ref = (np.array(v) for v in ref(x0, lam, 0.7))
    g, J = (np.array(v) for v in der["jac_g"](x0, np.zeros(0)))
    H = np.array(der["hess_lag"](x0, np.zeros(0), 0.7, lam))
    f = float(ca.Function("f", [nlp["x"]], [nlp["f"]])(x0))
    np.testing.assert_allclose(g.ravel(), g_ref.ravel(), rtol=0, atol=1e-12 * np.abs(g_ref).max())
    np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-12 * np.abs(J_ref).max())
    H_full = H + H.T - np.diag(np.diag(H))
    np.testing.assert_allclose(H_full, H_ref, rtol=0, atol=1e-11 * np.abs(H_ref).max())
    assert f == pytest.approx(f_ref.item(), rel=1e-12)


def test_exchange_with_separate_o1_blocks_picks_the_brute_force_addition(pool3):
    Jw = pool3.J * ROWS[:, None]
    S = np.sort(np.random.default_rng(4).choice(pool3.size, 5, replace=False))
    G = np.random.default_rng(5).standard_normal((30, 3, pool3.m))
    W = np.einsum("kri,krj->ij", G, G) / 30
    Mu = information(pool3.J[S])
    # a constraint that binds: the median log det of the enlarged unweighted sets
    B = np.matmul(np.swapaxes(pool3.J, 1, 2), pool3.J)
    ld = np.linalg.slogdet(Mu[None] + B)[1]
    thr = float(np.median(ld)) + 1e-7
    for name in ("V", "O3", "D"):
        i, v = best_addition(Jw, S, information(Jw[S]), name, thr, W=W if name == "V" else None, J_o1=pool3.J)
        Bw = np.matmul(np.swapaxes(Jw, 1, 2), Jw)
        Mw = information(Jw[S])
        vals = np.array([_direct(name, Mw + Bw[c], W) if c not in S and ld[c] >= thr else -np.inf
                         for c in range(pool3.size)])
        assert i == int(np.argmax(vals)) and v == pytest.approx(vals.max(), rel=1e-9)


def test_certificate_of_a_v_design_covers_grid_designs(p3, pool3):
    r = design(p3, 6, 0.9, criterion="V", rng=0, pool=pool3, certificate="quick", n_tries=2)
    c = r.certificate
    assert {"O3_upper", "O1_upper", "O3_upper_constrained", "V"} <= set(c["covers"])
    assert "sigma-weighted" in c["covers"]["V"] and "O1 >= 0.9" in c["covers"]["O3_upper_constrained"]
    assert c["V"]["design_trace"] == pytest.approx(-r.criterion["value"], rel=1e-12)
    # the V criterion's W, rebuilt from the same seed stream as design() draws it
    gen = np.random.default_rng(0)
    gen.integers(2 ** 63)
    Qv = validation_configurations(p3, 200, np.random.default_rng(gen.integers(2 ** 63)))
    G = _fd_position_jacobian(p3, Qv)
    W = np.einsum("kri,krj->ij", G, G) / G.shape[0]
    Jw = pool3.J * ROWS[:, None]
    thr = logdet_threshold(0.9, 6, pool3.m)
    for seed in range(40):
        S = random_subset(pool3.J, 6, rng=seed).indices
        M = information(Jw[S])
        if np.linalg.eigvalsh(M)[0] <= 0:
            continue
        assert -_direct("V", M, W) >= c["V"]["trace_lower"] * (1 - 1e-9)
        Mu = information(pool3.J[S])
        assert math.sqrt(max(np.linalg.eigvalsh(Mu)[0], 0)) <= c["O3_upper"] + 1e-12
        if np.linalg.slogdet(Mu)[1] >= thr:
            assert math.sqrt(np.linalg.eigvalsh(Mu)[0]) <= c["O3_upper_constrained"] + 1e-12


def test_design_json_records_criterion_weighting_validation_and_covers(tmp_path, capsys):
    out = tmp_path / "v.json"
    assert main(["design", "paper_3dof", "--n-poses", "6", "--criterion", "v", "--tries", "1", "--no-polish",
                 "--out", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data == json.loads(out.read_text())
    crit = data["criterion"]
    assert (crit["name"], crit["weighting"], crit["validation"]["configurations"]) == ("V", "sigma", 200)
    assert crit["sigma_pos"] == 1e-6 and "noise preset 'paper'" in crit["sigma_source"]
    assert data["certificate"]["mode"] == "quick"
    assert set(data["certificate"]["covers"]) >= {"O3_upper", "O1_upper", "V", "O3_upper_constrained"}
    assert data["weakest_direction"]["parameters"]
    assert data["stages"]["shrink"]["value"] >= data["stages"]["exchange"]["value"]
    back = oc.read_design(out)
    assert back.criterion == crit and back.weakest_direction == data["weakest_direction"]
    # text output names the criterion, the certificate bounds and the weakest direction
    assert main(["design", "paper_3dof", "--n-poses", "6", "--criterion", "A", "--tries", "1", "--no-polish",
                 "--no-shrink", "--certificate", "none", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "criterion A (sigma, sigma_pos 1e-06 m, sigma_rot 0.001 rad)" in text
    assert "weakest direction (column-scaled):" in text and "certificate" not in text


@pytest.mark.parametrize("args, message", [
    (["--criterion", "E"], "argument --criterion: invalid choice: 'E' (choose from 'O3', 'D', 'A', 'V', 'O1')"),
    (["--criterion", "o4"], "argument --criterion: invalid choice: 'O4'"),
    (["--method", "random", "--criterion", "V"], "method 'random' has no criterion"),
    (["--method", "random", "--criterion", "v"], "method 'random' has no criterion"),
    (["--method", "detmax-o1", "--criterion", "V"], "method 'detmax-o1' maximises O1 (criterion D), not V"),
    (["--criterion", "O3", "--validation", "VALID"], "validation configurations are used by criterion V only"),
    (["--criterion", "V", "--validation", "VALID"], "validation configurations: "),
    (["--weighting", "sigmas"], "argument --weighting: invalid choice: 'sigmas' (choose from 'sigma', 'unweighted')"),
    (["--certificate", "fast"], "argument --certificate: invalid choice: 'fast' (choose from 'full', 'quick', 'none')"),
    (["--criterion", "V", "--n-validation", "0"], "--n-validation: value must be at least 1"),
    (["--criterion", "A", "--sigma-pos", "-1"], "--sigma-pos"),
    (["--criterion", "A", "--noise", "none"], "sigma weighting needs positive standard deviations"),
])
def test_bad_criterion_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, args, message):
    bad = tmp_path / "wrong_columns.csv"
    bad.write_text("q1_deg,q2_deg\n10,20\n30,40\n")  # paper_3dof has 3 joints
    out = tmp_path / "d.json"
    args = [str(bad) if a == "VALID" else a for a in args]
    assert main(["design", "paper_3dof", "--n-poses", "6", "--out", str(out)] + args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert not out.exists()


def test_validation_csv_with_wrong_columns_names_the_file(tmp_path, p3):
    bad = tmp_path / "v.csv"
    bad.write_text("q1_deg,q2_deg,q3_deg,q4_deg\n1,2,3,4\n")
    with pytest.raises(oc.OptcalError, match=r"validation configurations: .*v\.csv"):
        design(p3, 6, criterion="V", validation=str(bad))
    with pytest.raises(oc.OptcalError, match="3 joint values"):
        design(p3, 6, criterion="V", validation=np.zeros((4, 2)))


def test_validation_sample_is_seeded_and_inside_the_limits():
    problem = oc.load_problem("paper_3dof", limits=[(-1.0, 1.0), (-0.5, 2.0), (0.0, 3.0)])
    a = validation_configurations(problem, 50, rng=3)
    assert np.array_equal(a, validation_configurations(problem, 50, rng=3))
    assert not np.array_equal(a, validation_configurations(problem, 50, rng=4))
    lims = problem.robot.limits
    assert a.shape == (50, 3) and np.all(a >= lims[:, 0]) and np.all(a <= lims[:, 1])


def test_comparison_gives_paired_standard_errors(p3):
    designs = {"a": random_subset(Pool(p3).J, 6, rng=1).indices, "b": random_subset(Pool(p3).J, 6, rng=2).indices}
    Q = p3.candidates()
    study = oc.simulate_study(p3, {k: Q[v] for k, v in designs.items()}, runs=12, rng=0)
    rows = study.comparison("a")
    da, db = (d.delta_mean for d in study.designs)
    diff = db - da
    assert rows[0]["diff_mean"] == 0 and not rows[0]["significant"]
    assert rows[1]["diff_mean"] == pytest.approx(diff.mean())
    assert rows[1]["diff_se"] == pytest.approx(diff.std(ddof=1) / math.sqrt(12))
    assert rows[1]["z"] == pytest.approx(diff.mean() / (diff.std(ddof=1) / math.sqrt(12)))
    assert rows[1]["delta_se"] == pytest.approx(db.std(ddof=1) / math.sqrt(12))
    assert rows[1]["delta_p95"] == pytest.approx(np.percentile(db, 95))
    d = study.designs[1]
    assert rows[1]["delta_rms"] == pytest.approx(math.sqrt(np.mean(d.delta_mean ** 2 + d.delta_var)))
    assert "a" in study.comparison_table("a")
    with pytest.raises(oc.OptcalError, match="unknown reference design"):
        study.comparison("c")
    from optcal.plots import plot_accuracy_study

    fig = plot_accuracy_study({"x": study, "y": study}, reference="a")
    labels = [c.get_label() for c in fig.axes[0].containers]
    assert labels == ["a", "b"] and len([ax for ax in fig.axes if ax.get_visible()]) == 2


def test_report_shows_criterion_weakest_direction_and_certificate_tables_without_raw_dicts(p3, pool3):
    from optcal.report import design_report

    r = design(p3, 6, 0.9, criterion="V", rng=0, pool=pool3, certificate="quick", n_tries=1, polish=False)
    page = design_report(p3, r, figures=False)
    assert "{&#x27;" not in page and "{'" not in page  # no nested dict printed as text
    assert "<h2>Criterion</h2>" in page and "<h2>Weakest direction</h2>" in page
    for key, text in r.certificate["covers"].items():
        assert text.replace("'", "&#x27;").replace(">", "&gt;").replace("<", "&lt;") in page, key
    assert "tr(W M⁻¹) ≥" in page and "O3 ≤ (with O1 ≥ O1ˢ)" in page
    assert page.count("<h3 class=\"muted\">") >= 3  # one small table per nested entry (relaxed designs, V)


def test_the_command_line_uses_one_blas_thread_unless_told_otherwise():
    import os
    import subprocess
    import sys

    code = ("import os, optcal.cli as c; c._single_thread_blas(); "
            "print(os.environ.get('OPENBLAS_NUM_THREADS'), os.environ.get('OMP_NUM_THREADS'))")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.split() == ["1", "1"]
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OPENBLAS_NUM_THREADS": "2"}, capture_output=True,
                         text=True, check=True).stdout
    assert out.split() == ["2", "1"]
    after_numpy = "import numpy, os, optcal.cli as c; c._single_thread_blas(); print(os.environ.get('OMP_NUM_THREADS'))"
    out = subprocess.run([sys.executable, "-c", after_numpy], env=env, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "None"  # too late to matter, so left alone


def _distance_weighted_v(problem, Q, W, a, b):
    """−tr(W M⁻¹) with each configuration's rows divided by σ = a + b·1e-6·‖p‖ (‖p‖ from the plain-numpy
    kinematics of tests/reference.py)."""
    import reference

    d = np.array([np.linalg.norm(reference.fk(problem.robot, q, problem.model.nominal)[:3, 3]) for q in Q])
    Jw = problem.model.jacobian_batch(Q) / (a + b * 1e-6 * d)[:, None, None]
    return _direct("V", information(Jw), W), d


def test_shrink_and_polish_optimise_the_distance_weighted_criterion():
    """σ = 20 µm + 50 ppm of the distance (paper_4dof, position): shrinking and the polish report the value of
    the distance-weighted criterion, never lose by it, and the polish ends at a stationary point of it (finite
    differences in every free joint angle of the configurations away from the tracker's kink at ‖p‖ = 0),
    where a polish with the constant 20 µm ends far from stationary."""
    from optcal.doe import RowWeights
    from optcal.doe._pool import weighted_blocks

    p = oc.load_problem("paper_4dof", measurement="position")
    a, b = 2e-5, 50.0
    rw = RowWeights(a, None, b, 3)
    pool = Pool(p)
    Qv = validation_configurations(p, 40, rng=1)
    W = oc.doe.validation_weight(p.model.jacobian_batch(Qv))
    ex = exchange_design(weighted_blocks(pool, rw.at(p.model, pool.Q)), 8, None, "V", W=W, n_tries=1, rng=1)
    Q0 = pool.Q[ex.indices]
    v0, _ = _distance_weighted_v(p, Q0, W, a, b)
    assert ex.value == pytest.approx(v0, rel=1e-9)
    sh = shrink_design(p, Q0, None, K=1, criterion="V", W=W, row_weights=rw)
    assert sh.value == pytest.approx(_distance_weighted_v(p, sh.Q, W, a, b)[0], rel=1e-9)
    assert sh.value >= v0
    lims = p.robot.limits

    def worst_gradient(Q, h=1e-6):
        v, d = _distance_weighted_v(p, Q, W, a, b)
        g = []
        for i in np.flatnonzero(d > 0.2):
            for j in range(Q.shape[1]):
                if lims[j, 0] + 1e-3 < Q[i, j] < lims[j, 1] - 1e-3:
                    E = np.zeros_like(Q)
                    E[i, j] = h
                    g.append((_distance_weighted_v(p, Q + E, W, a, b)[0] - _distance_weighted_v(p, Q - E, W, a, b)[0])
                             / (2 * h))
        return np.max(np.abs(g)) / abs(v)

    po = polish_design(p, sh.Q, None, criterion="V", W=W, row_weights=rw)
    assert po.ipopt_status == "Solve_Succeeded" and po.improved
    assert po.value == pytest.approx(_distance_weighted_v(p, po.Q, W, a, b)[0], rel=1e-9)
    assert po.value >= sh.value
    assert worst_gradient(po.Q) < 1e-2
    plain = polish_design(p, sh.Q, None, criterion="V", W=W, row_weights=np.full(3, 1 / a))
    assert worst_gradient(plain.Q) > 3e-2


def test_distance_weights_without_a_distance_term_change_nothing(p3, pool3):
    """RowWeights with ppm = 0 give exactly the results of the constant weights (q,)."""
    from optcal.doe import RowWeights

    rw = RowWeights(SIGMA[0], SIGMA[1], 0.0, 6)
    np.testing.assert_array_equal(rw.rows(), ROWS)
    np.testing.assert_array_equal(rw.at(p3.model, pool3.Q[:5]), np.tile(ROWS, (5, 1)))
    Q0 = pool3.Q[exchange_design(pool3.J * ROWS[:, None], 6, None, "A", n_tries=1, rng=1).indices]
    for fn, kw in ((shrink_design, {"K": 1}), (polish_design, {})):
        r1 = fn(p3, Q0, None, criterion="A", row_weights=rw, **kw)
        r2 = fn(p3, Q0, None, criterion="A", row_weights=ROWS, **kw)
        np.testing.assert_array_equal(r1.Q, r2.Q)
        assert r1.value == r2.value


_TINY = dict(o1_min=0.0, rng=0, n_tries=1, shrink=False, polish=False, certificate="none", n_validation=20)


@pytest.mark.parametrize("name, crit, s_pos, ppm", [("ur5e", "V", 2e-5, 5.0), ("ur5_urdf", "V", 2e-5, 5.0),
                                                    ("paper_4dof", "O3", None, None)])
def test_the_default_criterion_is_the_problems_v_weighted_by_its_noise_or_the_papers_o3(name, crit, s_pos, ppm):
    problem = oc.load_problem(name)
    pool = oc.candidate_pool(problem, "sample:1500", rng=1) if name != "paper_4dof" else None
    r = design(problem, problem.n_min + 2, pool=pool, **_TINY)
    assert r.criterion["name"] == crit and r.settings["criterion"] == crit
    if crit == "V":  # the tracker preset's 0.02 mm + 5 ppm, 0.01 deg
        assert r.criterion["weighting"] == "sigma" and r.settings["noise"] == "tracker"
        assert r.criterion["sigma_pos"] == pytest.approx(s_pos) and r.criterion["sigma_pos_ppm"] == pytest.approx(ppm)
        assert r.criterion["sigma_rot"] == pytest.approx(math.radians(0.01))
        explicit = design(problem, problem.n_min + 2, pool=pool, criterion="O3", noise="paper", **_TINY)
        assert (explicit.criterion["name"], explicit.criterion["weighting"]) == ("O3", "unweighted")
        assert explicit.settings["noise"] == "paper"
    else:
        assert r.criterion["weighting"] == "unweighted"
        with pytest.raises(oc.OptcalError, match="criterion V only, not by O3"):
            design(problem, 5, validation=np.zeros((3, 4)), **_TINY)


def test_every_paper_problem_keeps_o3_and_the_others_ask_for_v():
    for name in ("paper_3dof", "paper_4dof", "paper_5dof"):
        assert oc.load_problem(name).design_criterion == "O3"
        assert oc.load_problem(name, measurement="position").design_criterion == "O3"
    for name in ("ur5", "ur5e", "ur5_urdf", "ur5_cell", "ur5e_cell", "panda", "puma560"):
        problem = oc.load_problem(name)
        assert (problem.design_criterion, problem.design_noise) == ("V", "tracker")
    p3 = oc.load_problem("paper_3dof")
    assert p3.replace(design_criterion="o1").design_criterion == "D"
    with pytest.raises(oc.OptcalError, match="design_criterion must be one of O3, D, A, V, got 'E'"):
        p3.replace(design_criterion="E")
