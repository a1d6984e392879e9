"""Validation before/after calibration: errors against the plain-numpy kinematics (tests/reference.py),
drawn configurations inside the limits and the cell (checked on the numpy kinematics), the CLI, bad input."""

import json

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.measurements import simulate_measurements
from optcal.plots import plot_validation
from optcal.simulation import random_configurations
from optcal.validation import error_summary, sample_admissible

import reference


@pytest.fixture(scope="module")
def p4pos():
    return oc.load_problem("paper_4dof", measurement="position")


@pytest.fixture(scope="module")
def ur5cell():
    return oc.load_problem("ur5_cell")


def _truth(problem, seed, angle=0.05, length=5e-4):
    return problem.model.nominal + oc.parameter_errors(problem, angle=angle * oc.deg, length=length,
                                                       distribution="normal", rng=seed)


def _point(problem, q, p):
    return reference.fk(problem.robot, q, p)[:3, 3]


def test_error_summary_closed_form():
    s = error_summary(np.arange(1.0, 101.0))
    assert s["mean"] == 50.5 and s["max"] == 100.0
    assert s["rms"] == pytest.approx(np.sqrt(100 * 101 * 201 / 6 / 100), rel=1e-15)
    assert s["p95"] == pytest.approx(95.05, rel=1e-15)   # linear interpolation between the 95th and 96th


def test_errors_against_truth_match_numpy_kinematics(ur5cell):
    p_true, p_cal = _truth(ur5cell, 1), _truth(ur5cell, 2, angle=0.005, length=5e-5)
    r = oc.validate(ur5cell, p_cal, truth=p_true, n=40, rng=3)
    assert r.success and r.sampled and r.n == 40 and r.n_drawn >= 40 and r.source == "truth"
    nominal = ur5cell.model.nominal
    before = [np.linalg.norm(_point(ur5cell, q, p_true) - _point(ur5cell, q, nominal)) * 1e3 for q in r.q]
    after = [np.linalg.norm(_point(ur5cell, q, p_true) - _point(ur5cell, q, p_cal)) * 1e3 for q in r.q]
    np.testing.assert_allclose(r.error_before_mm, before, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(r.error_after_mm, after, rtol=1e-9, atol=1e-12)
    assert r.before["mean"] == pytest.approx(np.mean(before), rel=1e-9)
    assert r.after["max"] == pytest.approx(np.max(after), rel=1e-9)
    # same seed, same configurations; another seed, others
    np.testing.assert_array_equal(oc.validate(ur5cell, p_cal, truth=p_true, n=40, rng=3).q, r.q)
    assert not np.allclose(oc.validate(ur5cell, p_cal, truth=p_true, n=40, rng=4).q, r.q)
    # a result back from its dict
    back = oc.ValidationResult.from_dict(json.loads(json.dumps(r.to_dict())))
    np.testing.assert_allclose(back.error_after_mm, r.error_after_mm)
    assert back.before == r.before and back.n == 40


def test_drawn_configurations_are_inside_the_limits_and_the_cell(ur5cell):
    """Checked on the numpy kinematics: the reflector above the floor, within range, facing the tracker."""
    Q, drawn = sample_admissible(ur5cell, 200, rng=5)
    assert Q.shape == (200, 6) and drawn > 200
    lims = ur5cell.robot.limits
    assert np.all((Q >= lims[:, 0]) & (Q <= lims[:, 1]))
    cell = ur5cell.cell
    values = dict(zip(ur5cell.robot.parameter_names, ur5cell.model.nominal))
    base = reference._frame(ur5cell.robot.base, [values[f"base_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])
    tracker = np.linalg.inv(base)[:3, 3]                    # the tracker frame's origin in the robot base frame
    np.testing.assert_allclose(tracker, [2.5, 0.3, 0.5], atol=1e-12)
    for q in Q:
        T = np.linalg.inv(base) @ reference.fk(ur5cell.robot, q, ur5cell.model.nominal)   # robot base frame
        x = T[:3, 3]
        assert x[2] >= cell.floor - 1e-9
        u = tracker - x
        assert cell.r_min <= np.linalg.norm(u) <= cell.r_max
        angle = np.arccos(np.dot(T[:3, :3] @ np.array(cell.reflector_normal), u) / np.linalg.norm(u))
        assert angle <= cell.cone_half_angle + 1e-9
    # about 5 % of uniform draws face the tracker and clear the table: the sampler did reject
    assert drawn > 5 * 200


def test_errors_against_measurements_match_numpy_kinematics(p4pos):
    q = random_configurations(p4pos, 30, rng=6)
    p_true, p_cal = _truth(p4pos, 7), _truth(p4pos, 8, angle=0.001, length=1e-5)
    meas = simulate_measurements(p4pos, q, p_true, sigma_pos=2e-5, sigma_pos_ppm=5, rng=9)
    r = oc.validate(p4pos, p_cal, measurements=meas)
    assert r.source == "measurements" and not r.sampled and r.n_drawn == 0
    before = [np.linalg.norm(m - _point(p4pos, qi, p4pos.model.nominal)) * 1e3 for qi, m in zip(q, meas.position)]
    after = [np.linalg.norm(m - _point(p4pos, qi, p_cal)) * 1e3 for qi, m in zip(q, meas.position)]
    np.testing.assert_allclose(r.error_before_mm, before, rtol=1e-9)
    np.testing.assert_allclose(r.error_after_mm, after, rtol=1e-9)
    # the identification result itself is accepted in place of its vector
    fit = oc.identify(p4pos, meas, method="lls", noise="tracker")
    np.testing.assert_array_equal(oc.validate(p4pos, fit, measurements=meas).error_after_mm,
                                  oc.validate(p4pos, fit.p, measurements=meas).error_after_mm)
    # given configurations with a truth
    r2 = oc.validate(p4pos, p_cal, truth=p_true, q=q)
    assert not r2.sampled
    np.testing.assert_allclose(r2.error_before_mm, [np.linalg.norm(_point(p4pos, qi, p_true) - _point(
        p4pos, qi, p4pos.model.nominal)) * 1e3 for qi in q], rtol=1e-9)


def test_calibration_reduces_the_error_in_simulation(p4pos):
    """A rehearsed calibration: identified from 20 measurements, validated on 300 drawn configurations."""
    q = random_configurations(p4pos, 20, rng=10)
    p_true = _truth(p4pos, 11)
    meas = simulate_measurements(p4pos, q, p_true, sigma_pos=2e-5, sigma_pos_ppm=5, rng=12)
    fit = oc.identify(p4pos, meas, method="lls", noise="tracker")
    r = oc.validate(p4pos, fit, truth=p_true, n=300, rng=13)
    assert r.after["mean"] < 0.1 * r.before["mean"] and r.after["max"] < r.before["max"]
    assert r.after["mean"] < 0.05   # mm: of the order of the 0.02-0.025 mm tracker noise


def test_bad_input(p4pos, ur5cell):
    p = p4pos.model.nominal
    q = random_configurations(p4pos, 5, rng=0)
    meas = simulate_measurements(p4pos, q, rng=0)
    with pytest.raises(oc.OptcalError, match="either measurements"):
        oc.validate(p4pos, p)
    with pytest.raises(oc.OptcalError, match="either measurements"):
        oc.validate(p4pos, p, measurements=meas, truth=p)
    with pytest.raises(oc.OptcalError, match="q goes with truth"):
        oc.validate(p4pos, p, measurements=meas, q=q)
    with pytest.raises(oc.OptcalError, match="full parameter vector"):
        oc.validate(p4pos, p[:-1], truth=p, q=q)
    with pytest.raises(oc.OptcalError, match="non-finite"):
        oc.validate(p4pos, np.full_like(p, np.nan), truth=p, q=q)
    with pytest.raises(oc.OptcalError, match="outside its limits"):
        oc.validate(p4pos, p, truth=p, q=q + 4.0)
    with pytest.raises(oc.OptcalError, match="n \\(validation configurations\\)"):
        oc.validate(p4pos, p, truth=p, n=0)
    fit_other = oc.identify(p4pos, simulate_measurements(p4pos, random_configurations(p4pos, 12, rng=1), rng=1),
                            method="lls")
    with pytest.raises(oc.OptcalError, match="identified for problem 'paper_4dof', not 'ur5_cell'"):
        oc.validate(ur5cell, fit_other, truth=ur5cell.model.nominal, n=5)
    with pytest.raises(oc.OptcalError, match="only 0 of .* admissible"):
        sample_admissible(oc.load_problem("ur5_cell", cell=ur5cell.cell.replace(r_max=0.6)), 5, max_draws=5000)


def test_plot_validation_marks_mean_and_max(p4pos):
    q = random_configurations(p4pos, 20, rng=14)
    p_true = _truth(p4pos, 15)
    r = oc.validate(p4pos, _truth(p4pos, 16, angle=0.001, length=1e-5), truth=p_true, q=q)
    fig = plot_validation(r)
    ax_h, ax_s = fig.get_axes()
    for ax, coord in ((ax_h, 0), (ax_s, 1)):
        for which, summary in (("before", r.before), ("after", r.after)):
            for stat in ("mean", "max"):
                (line,) = [ln for ln in ax.get_lines() if ln.get_label() == f"{which} {stat}"]
                assert np.asarray(line.get_data()[coord])[0] == pytest.approx(summary[stat])
    legend = [t.get_text() for t in ax_h.get_legend().get_texts()]
    assert legend == ["before", "before mean", "before max", "after", "after mean", "after max"]
    (after_line,) = [ln for ln in ax_s.get_lines() if ln.get_label() == "after"]
    np.testing.assert_allclose(after_line.get_ydata(), np.sort(r.error_after_mm))


def test_cli_validate_end_to_end(tmp_path, capsys):
    problem = oc.load_problem("paper_4dof", measurement="position")
    design = tmp_path / "d.csv"
    oc.write_configurations_csv(design, problem, random_configurations(problem, 20, rng=17))
    meas, truth, params = tmp_path / "m.csv", tmp_path / "t.json", tmp_path / "p.json"
    common = ["--measurement", "position"]
    assert main(["measure", "paper_4dof", *common, "--design", str(design), "--truth-errors", "paper",
                 "--angle-error", "0.05", "--length-error", "0.0005", "--error-distribution", "normal", "--truth-out",
                 str(truth), "--noise", "tracker", "--out", str(meas)]) == 0
    assert main(["identify", "paper_4dof", *common, "--measurements", str(meas), "--noise", "tracker", "--method",
                 "lls", "--out", str(params)]) == 0
    capsys.readouterr()
    png = tmp_path / "v.png"
    assert main(["validate", "paper_4dof", *common, "--params", str(params), "--truth", str(truth), "--n", "200",
                 "--seed", "1", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "200 configurations drawn" in out and "before (nominal)" in out and f"wrote {png}" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["validate", "paper_4dof", *common, "--params", str(params), "--truth", str(truth), "--n", "200",
                 "--seed", "1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    p_true = oc.measurements.read_truth(truth, problem)
    p_cal = oc.io.read_parameter_file(params, problem)
    api = oc.validate(problem, p_cal, truth=p_true, n=200, rng=1)
    np.testing.assert_allclose(data["error_after_mm"], api.error_after_mm, rtol=1e-12)
    assert data["n"] == 200 and data["seed"] == 1
    # measured validation data: the measurement file itself (errors: noise + remaining model error)
    assert main(["validate", "paper_4dof", *common, "--params", str(params), "--measurements", str(meas),
                 "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["source"] == "measurements" and len(data["error_before_mm"]) == 20


def _one_line_exit_2(argv, capsys, match):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err


def test_cli_validate_bad_input(tmp_path, capsys):
    problem = oc.load_problem("paper_4dof", measurement="position")
    truth = tmp_path / "t.json"
    oc.measurements.write_truth(truth, problem, problem.model.nominal)
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"problem": "ur5_cell", "parameters": {}}))
    png = tmp_path / "v.png"
    base = ["validate", "paper_4dof", "--measurement", "position"]
    _one_line_exit_2(base + ["--params", str(other), "--truth", str(truth), "--plot", str(png)], capsys,
                     "identified for problem 'ur5_cell', not 'paper_4dof'")
    assert not png.exists()
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("q1_deg,q2_deg,q3_deg,q4_deg,x,y\n0,0,0,0,1,0\n")
    _one_line_exit_2(base + ["--params", str(truth), "--measurements", str(bad_csv)], capsys, "missing column")
    _one_line_exit_2(base + ["--params", str(truth), "--measurements", str(bad_csv), "--n", "10"], capsys,
                     "--n goes with --truth")
    _one_line_exit_2(base + ["--params", str(truth), "--truth", str(truth), "--n", "0"], capsys, "--n")
    _one_line_exit_2(base + ["--params", str(truth)], capsys, "one of the arguments --measurements --truth")
    _one_line_exit_2(base + ["--params", str(tmp_path / "missing.json"), "--truth", str(truth)], capsys, "not found")
    _one_line_exit_2(base + ["--params", str(truth), "--truth", str(truth), "--plot", str(tmp_path / "v.xyz")],
                     capsys, "unknown image format")
