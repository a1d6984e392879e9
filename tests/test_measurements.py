"""Measurement files, truth files, simulated noise, and the identify / measure commands."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import optcal as oc
from optcal.cli import main
from optcal.rotations import expmap
from optcal.measurements import (NOISE_PRESETS, noise_levels, parameter_errors,
                                 read_measurements, read_truth, simulate_measurements, write_measurements,
                                 write_truth)
from optcal.simulation import random_configurations

from reference import TABLE5_DEG


@pytest.fixture()
def design(tmp_path):
    path = tmp_path / "table5.json"
    path.write_text(json.dumps({"configurations_deg": TABLE5_DEG}))
    return path


def test_expmap_against_scipy():
    w = np.random.default_rng(0).standard_normal((100, 3)) * 1.5
    w[0] = 0
    w[1] = [1e-10, 0, 0]
    np.testing.assert_allclose(expmap(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


def test_parameter_errors(p4):
    e = parameter_errors(p4, rng=1)
    units = dict((n, u) for n, _, u in p4.robot.parameters)
    idx = p4.param_index
    for name, i in zip(p4.parameters, idx):
        assert abs(e[i]) == pytest.approx(0.1 * oc.deg if units[name] == "rad" else 0.01, rel=1e-15)
    others = np.setdiff1d(np.arange(len(e)), idx)
    assert np.all(e[others] == 0)
    np.testing.assert_array_equal(e, parameter_errors(p4, rng=1))
    assert np.any(np.sign(e[idx]) > 0) and np.any(np.sign(e[idx]) < 0)
    g = parameter_errors(p4, distribution="normal", rng=2)
    assert len(set(np.abs(g[idx]).round(12))) == len(idx)


def test_simulated_noise_has_the_stated_sigma(p4):
    q = random_configurations(p4, 3000, rng=0)
    sigma_pos, sigma_rot = 2e-5, 3e-3
    meas = simulate_measurements(p4, q, sigma_pos=sigma_pos, sigma_rot=sigma_rot, rng=1)
    T = p4.model.fk_batch(q)
    dp = meas.position - T[:, :3, 3]
    dr = oc.rotation_vector(meas.rotation @ np.swapaxes(T[:, :3, :3], 1, 2))
    np.testing.assert_allclose(dp.std(axis=0), sigma_pos, rtol=0.05)
    np.testing.assert_allclose(dr.std(axis=0), sigma_rot, rtol=0.05)
    assert np.abs(dp.mean(axis=0)).max() < 4 * sigma_pos / np.sqrt(3000)
    # encoder noise: the pose moves by J_q δq; compare against a finite perturbation by hand
    m1 = simulate_measurements(p4, q[:50], sigma_enc=1e-3, rng=5)
    e = np.random.default_rng(5).standard_normal(q[:50].shape)  # the first stream drawn
    np.testing.assert_allclose(m1.position, p4.model.fk_batch(q[:50] + 1e-3 * e)[:, :3, 3], atol=1e-15)


def test_noise_presets():
    assert noise_levels("paper") == (1e-6, 1e-3, 1e-8)
    s = noise_levels("paper-variance")
    np.testing.assert_allclose(np.square(s), [1e-3 * 1e-6, 1e-3, 1e-8])  # variance 1e-3 mm², 1e-3 rad², 1e-8 rad²
    assert noise_levels("paper", sigma_pos=2e-6)[0] == 2e-6
    assert set(NOISE_PRESETS) == {"paper", "paper-variance", "tracker", "none"}
    assert noise_levels("tracker") == (2e-5, 0.01 * np.pi / 180, 5e-6)   # 0.02 mm, 0.01 deg, 5 µrad
    with pytest.raises(oc.OptcalError, match="sigma_rot"):
        noise_levels("paper", sigma_rot=-1)


def test_csv_round_trip_is_exact(p4, tmp_path):
    q = random_configurations(p4, 7, rng=3)
    meas = simulate_measurements(p4, q, sigma_pos=1e-5, sigma_rot=1e-3, rng=4)
    path = tmp_path / "m.csv"
    write_measurements(path, p4, meas)
    header = path.read_text().splitlines()[0]
    assert header == "q1_deg,q2_deg,q3_deg,q4_deg,x,y,z,qw,qx,qy,qz"
    back = read_measurements(path, p4)
    np.testing.assert_allclose(back.q, meas.q, atol=1e-13)
    np.testing.assert_array_equal(back.position, meas.position)
    np.testing.assert_allclose(back.rotation, meas.rotation, atol=1e-15)


def test_csv_columns_in_any_order_and_position_problems(p4, tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("x,y,z,q4_deg,q3_deg,q2_deg,q1_deg,qz,qy,qx,qw\n0.1,0.2,0.3,4,3,2,1,0,0,0,1\n"
                    "0.1,0.2,0.3,4,3,2,1,0,0,0,-1\n0.1,0.2,0.3,4,3,2,1,0,0,1,0\n")
    m = read_measurements(path, p4)
    np.testing.assert_allclose(np.degrees(m.q[0]), [1, 2, 3, 4])
    np.testing.assert_allclose(m.rotation[1], np.eye(3))
    np.testing.assert_allclose(m.rotation[2], np.diag([1.0, -1, -1]))  # qx = 1: 180° about x
    pos_problem = oc.load_problem("paper_4dof", measurement="position")
    assert read_measurements(path, pos_problem).rotation is None


def test_truth_files(p4, tmp_path):
    p_true = p4.model.nominal + parameter_errors(p4, rng=9)
    path = tmp_path / "truth.json"
    write_truth(path, p4, p_true)
    np.testing.assert_array_equal(read_truth(path, p4), p_true)
    path.write_text(json.dumps({"parameters": {"a3": 0.51}}))
    p = read_truth(path, p4)
    assert p[p4.robot.parameter_names.index("a3")] == 0.51
    assert np.count_nonzero(p != p4.model.nominal) == 1
    for bad, msg in [({"parameters": {"zz": 1}}, "unknown parameter\\(s\\) 'zz': they do not exist"), ({"parameters": {"a3": "x"}}, "finite number"),
                     ({"params": {}}, "needs a 'parameters'")]:
        path.write_text(json.dumps(bad))
        with pytest.raises(oc.OptcalError, match=msg):
            read_truth(path, p4)


# ------------------------------------------------------------------------------------------- CLI


def test_measure_then_identify_noise_free(design, tmp_path, capsys):
    meas, truth, params = tmp_path / "m.csv", tmp_path / "truth.json", tmp_path / "params.json"
    assert main(["measure", "paper_4dof", "--design", str(design), "--truth-errors", "paper", "--truth-out",
                 str(truth), "--noise", "none", "--seed", "5", "--out", str(meas)]) == 0
    for method in ("ipopt", "lls"):
        assert main(["identify", "paper_4dof", "--measurements", str(meas), "--method", method,
                     "--out", str(params)]) == 0
        out = json.loads(params.read_text())
        t = json.loads(truth.read_text())
        assert out["status"] in (0, 1) and out["success"]
        for key in ("parameters", "errors", "std"):
            assert set(out[key]) == set(t["errors"])
        for name, err in t["errors"].items():
            assert abs(out["errors"][name] - err) < 1e-9
            assert abs(out["parameters"][name] - t["parameters"][name]) < 1e-9
        assert out["rms_position_mm"] < 1e-9
    text = capsys.readouterr().out
    assert "wrote" in text and "alpha1" in text


def test_identify_json_with_noise(design, tmp_path, capsys):
    meas = tmp_path / "m.csv"
    assert main(["measure", "paper_4dof", "--design", str(design), "--truth-errors", "paper",
                 "--seed", "1", "--out", str(meas)]) == 0
    capsys.readouterr()
    assert main(["identify", "paper_4dof", "--measurements", str(meas), "--sigma-pos", "1e-6",
                 "--sigma-rot", "1e-3", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["dof"] == 10 * 6 - 16
    assert 0 < data["rms_position_mm"] < 0.01
    assert len(data["covariance"]["matrix"]) == 16


def test_measure_is_seeded(design, tmp_path):
    a, b, c = (tmp_path / f"{k}.csv" for k in "abc")
    args = ["measure", "paper_4dof", "--design", str(design), "--truth-errors", "paper"]
    assert main(args + ["--seed", "3", "--out", str(a)]) == 0
    assert main(args + ["--seed", "3", "--out", str(b)]) == 0
    assert main(args + ["--seed", "4", "--out", str(c)]) == 0
    assert a.read_text() == b.read_text() != c.read_text()


def _good_csv(tmp_path, design):
    path = tmp_path / "good.csv"
    assert main(["measure", "paper_4dof", "--design", str(design), "--truth-errors", "paper",
                 "--out", str(path)]) == 0
    return path.read_text().splitlines()


def _edit(lines, row, col, value):
    cells = lines[row].split(",")
    cells[col] = value
    out = list(lines)
    out[row] = ",".join(cells)
    return out


@pytest.mark.parametrize("case, expect", [
    ("missing_column", "missing column(s) qw, qx, qy, qz"),
    ("non_numeric", "line 3, column q2_deg: 'abc' is not a number"),
    ("nan", "line 4, column y: 'nan' is not a finite number"),
    ("empty_cell", "line 2, column x: '' is not a number"),
    ("non_unit_quaternion", "line 5: quaternion (qw,qx,qy,qz) has norm"),
    ("too_few", "2 measurements are too few to identify 16 parameters with 6 rows each: at least 3 are needed"),
    ("outside_limits", "line 2: joint q4 = 200 is outside its limits"),
    ("unknown_column", "unknown column(s) temp"),
    ("no_header", "the first row must be a header"),
    ("ragged", "line 3 has 10 cells, the header has 11"),
])
def test_identify_bad_input(case, expect, design, tmp_path, capsys):
    lines = _good_csv(tmp_path, design)
    if case == "missing_column":
        lines = [",".join(l.split(",")[:7]) for l in lines]
    elif case == "non_numeric":
        lines = _edit(lines, 2, 1, "abc")
    elif case == "nan":
        lines = _edit(lines, 3, 5, "nan")
    elif case == "empty_cell":
        lines = _edit(lines, 1, 4, "")
    elif case == "non_unit_quaternion":
        lines = _edit(lines, 4, 7, "0.9")
    elif case == "too_few":
        lines = lines[:3]
    elif case == "outside_limits":
        lines = _edit(lines, 1, 3, "200")
    elif case == "unknown_column":
        lines = [l + (",temp" if i == 0 else ",21.5") for i, l in enumerate(lines)]
    elif case == "no_header":
        lines = lines[1:]
    elif case == "ragged":
        lines = _edit(lines, 2, 10, "")
        lines[2] = lines[2][:-1]
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "params.json"
    capsys.readouterr()
    assert main(["identify", "paper_4dof", "--measurements", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("optcal identify: error:")
    assert expect in err
    assert not out.exists()
    assert not list(tmp_path.glob(".params.json*"))


def test_outside_limits_can_be_a_warning(design, tmp_path, capsys):
    lines = _good_csv(tmp_path, design)
    cells = lines[1].split(",")
    cells[3] = "180.0000001"  # just past the limit: measured, not commanded
    lines[1] = ",".join(cells)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "params.json"
    capsys.readouterr()
    assert main(["identify", "paper_4dof", "--measurements", str(bad), "--allow-outside-limits",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "outside its limits" in err
    assert out.exists()


def test_identify_failure_exits_1_and_writes_nothing(design, tmp_path, capsys, monkeypatch):
    meas = tmp_path / "m.csv"
    assert main(["measure", "paper_4dof", "--design", str(design), "--truth-errors", "paper",
                 "--length-error", "0.1", "--out", str(meas)]) == 0
    import optcal.identification as identification

    original = identification.identify  # the command imports it when it runs
    monkeypatch.setattr(identification, "identify", lambda *a, **k: original(*a, **{**k, "max_iter": 1}))
    out = tmp_path / "params.json"
    capsys.readouterr()
    assert main(["identify", "paper_4dof", "--measurements", str(meas), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "solver failed" in err and "did not converge" in err
    assert not out.exists()


def test_measure_bad_input(design, tmp_path, capsys):
    out = tmp_path / "m.csv"
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps({"parameters": {"nope": 1.0}}))
    cases = [
        (["--truth", str(truth)], "unknown parameter(s) 'nope': they do not exist"),
        (["--truth", str(tmp_path / "missing.json")], "truth file not found"),
        (["--truth-errors", "paper", "--sigma-pos", "-1"], "argument --sigma-pos: value must be at least 0, got -1"),
        (["--truth-errors", "paper", "--truth-out", str(out)], "name the same file"),
    ]
    for extra, expect in cases:
        capsys.readouterr()
        assert main(["measure", "paper_4dof", "--design", str(design), "--out", str(out)] + extra) == 2
        err = capsys.readouterr().err
        assert expect in err and err.count("\n") == 1
        assert not out.exists()
    bad_design = tmp_path / "d.json"
    bad_design.write_text(json.dumps({"configurations_deg": [[0, 0, 0, 400]]}))
    assert main(["measure", "paper_4dof", "--design", str(bad_design), "--truth-errors", "paper",
                 "--out", str(out)]) == 2
    assert not out.exists()


def test_prismatic_joint_columns_are_metres(tmp_path):
    robot = oc.robot_from_table("rp", [(0, 0.3, 0, 0.1, 0), (0, 0.2, 0, 0.0, 0)], kinds=("revolute", "prismatic"),
                                limits=[(-np.pi, np.pi), (0.0, 0.5)])
    problem = oc.Problem(name="rp", robot=robot, parameters=("a1", "d1", "a2"), measurement="position")
    q = np.array([[0.3, 0.25], [-1.0, 0.1], [2.0, 0.4]])
    meas = simulate_measurements(problem, q)
    path = tmp_path / "rp.csv"
    write_measurements(path, problem, meas)
    assert path.read_text().splitlines()[1].split(",")[1] == "0.25"
    back = read_measurements(path, problem)
    np.testing.assert_allclose(back.q, q, atol=1e-13)
