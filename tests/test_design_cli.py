"""``optcal size`` and ``optcal design``: outputs, determinism, bad input (exit 2, nothing written)."""

import json

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main

FAST = ["--n-poses", "5", "--o1-min", "0.9", "--tries", "2", "--quiet"]


def test_design_json_csv_and_indices_roundtrip(tmp_path, capsys):
    out, csv = tmp_path / "d.json", tmp_path / "d.csv"
    assert main(["design", "paper_3dof", *FAST, "--out", str(out), "--csv", str(csv)]) == 0
    text = capsys.readouterr().out
    assert "certificate" in text and "O3 =" in text
    d = json.loads(out.read_text())
    for key in ("problem", "method", "seed", "n", "joint_names", "configurations_deg", "indices", "O1_min",
                "certificate", "status", "timings", "optcal_version"):
        assert key in d
    assert set(d["indices"]) == {"O1", "O2", "O3", "O4", "O5"}
    assert {"O3_upper", "O1_upper", "O3_gap_percent", "pool"} <= set(d["certificate"])
    assert d["n"] == 5 and len(d["configurations_deg"]) == 5 and d["indices"]["O1"] >= 0.9
    problem = oc.load_problem("paper_3dof")
    q = oc.read_configurations(csv, problem)
    np.testing.assert_allclose(np.degrees(q), d["configurations_deg"], atol=1e-8)
    assert csv.read_text().splitlines()[0] == "q1_deg,q2_deg,q3_deg"
    assert main(["indices", "paper_3dof", "--configs", str(out), "--json"]) == 0
    idx = json.loads(capsys.readouterr().out)
    assert idx["O3"] == pytest.approx(d["indices"]["O3"], rel=1e-9)


def test_same_seed_same_json_apart_from_timings(tmp_path):
    texts = []
    for k in range(2):
        path = tmp_path / f"d{k}.json"
        assert main(["design", "paper_3dof", *FAST, "--seed", "3", "--out", str(path)]) == 0
        d = json.loads(path.read_text())
        assert d.pop("timings")
        texts.append(json.dumps(d, sort_keys=True))
    assert texts[0] == texts[1]


def test_design_json_on_stdout_and_methods(capsys):
    for method in ("detmax-o1", "random"):
        assert main(["design", "paper_3dof", "--n-poses", "5", "--method", method, "--json", "--quiet"]) == 0
        d = json.loads(capsys.readouterr().out)
        assert d["method"] == method and d["O1_min"] is None


@pytest.mark.parametrize("args, message", [
    (["--n-poses", "1"], "below n_L = 2"),
    (["--n-poses", "-4"], "positive number"),
    (["--n-poses", "2.5"], "whole number"),
    (["--n-poses", "5", "--method", "greedy"], "argument --method: invalid choice: 'greedy'"),
    (["--n-poses", "5", "--o1-min", "3"], "cannot be met with n = 5"),
    (["--n-poses", "5", "--o1-min", "abc"], "--o1-min must be a number"),
])
def test_bad_input_one_line_exit_2_no_file(tmp_path, capsys, args, message):
    out, csv = tmp_path / "d.json", tmp_path / "d.csv"
    code = main(["design", "paper_3dof", *args, "--tries", "1", "--quiet", "--out", str(out), "--csv", str(csv)])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and not csv.exists()
    assert list(tmp_path.iterdir()) == []


def test_size_command_json_and_plot(tmp_path, capsys):
    png = tmp_path / "size.png"
    assert main(["size", "paper_3dof", "--sets", "3", "--json", "--plot", str(png)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["problem"] == "paper_3dof" and d["sizes"][0] == 2 and d["sizes"][-1] == 50
    assert d["n"] in d["sizes"] and 0 < d["O1_min"] < 2 and "5 %" in d["rule"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(d["V_P"]) == {"5", "10", "20"} and all(v["O3_percent"] > 0 for v in d["V_P"].values())
    assert main(["size", "paper_3dof", "--sets", "0"]) == 2
    assert main(["size", "paper_3dof", "--vp-sizes", "1"]) == 2


def test_pareto_flag_json(tmp_path, capsys):
    out = tmp_path / "front.json"
    assert main(["design", "paper_3dof", "--n-poses", "4", "--pareto", "3", "--tries", "2", "--json",
                 "--out", str(out)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d == json.loads(out.read_text())
    o1 = [p["O1"] for p in d["front"]]
    o3 = [p["O3"] for p in d["front"]]
    assert o1 == sorted(o1) and o3 == sorted(o3, reverse=True)
    problem = oc.load_problem("paper_3dof")
    for p in d["front"]:
        idx = oc.observability_indices(problem.model.jacobian_batch(np.radians(p["configurations_deg"])))
        assert idx["O3"] == pytest.approx(p["O3"], rel=1e-9)
    assert d["max_O1_at_best_O3"]["O3"] >= max(o3) * (1 - 1e-9)


@pytest.mark.parametrize("option, bad, listed", [("--method", "lls", "proposed, detmax-o1, random"),
                                                 ("--noise", "loud", "paper, paper-variance, tracker, none"),
                                                 ("--criterion", "E", "O3, D, A, V, O1"),
                                                 ("--weighting", "both", "sigma, unweighted"),
                                                 ("--certificate", "fast", "full, quick, none")])
def test_design_options_with_fixed_values_list_them(option, bad, listed, capsys):
    from optcal.cli import main

    assert main(["design", "paper_3dof", option, bad]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"argument {option}: invalid choice: {bad!r}" in err
    assert all(f"'{v}'" in err for v in listed.split(", "))


def test_design_option_values_are_the_library_ones():
    from optcal import doe
    from optcal.cli import design as cli_design

    assert cli_design.METHODS == doe.METHODS and cli_design.CRITERIA == doe.CRITERIA
    assert cli_design.WEIGHTINGS == doe.WEIGHTINGS and cli_design.CERTIFICATE_MODES == doe.CERTIFICATE_MODES


@pytest.mark.parametrize("argv, dest, value", [
    (["design", "paper_3dof", "--method", "DETMAX-O1"], "method", "detmax-o1"),
    (["design", "paper_3dof", "--criterion", "v"], "criterion", "V"),
    (["design", "paper_3dof", "--noise", "Tracker"], "noise", "tracker"),
    (["identify", "paper_4dof", "--measurements", "m.csv", "--method", "LLS"], "method", "lls"),
    (["identify", "paper_4dof", "--measurements", "m.csv", "--loss", "Huber"], "loss", "huber"),
    (["simulate", "paper_4dof", "--method", "IPOPT"], "method", "ipopt"),
    (["design", "paper_3dof", "--measurement", "POSITION"], "measurement", "position"),
])
def test_cli_names_are_matched_in_any_case_like_the_library(argv, dest, value):
    from optcal.cli import build_parser

    assert getattr(build_parser().parse_args(argv), dest) == value


TINY = ["--o1-min", "0", "--tries", "1", "--no-shrink", "--no-polish", "--certificate", "none", "--n-validation",
        "20", "--pool", "sample:1500", "--json"]


def test_design_default_criterion_follows_the_problem_and_criterion_wins(capsys):
    from pathlib import Path

    urdf = Path(__file__).resolve().parents[1] / "problems" / "urdf" / "ur5.urdf"
    # a URDF on the command line: V, sigma-weighted with the paper preset (1e-6 m, 1e-3 rad, no ppm)
    cases = [(["ur5e"], ("V", "sigma", 2e-5, 5.0)), ([f"{urdf}:base_link:tool0"], ("V", "sigma", 1e-6, 0.0)),
             (["paper_4dof"], ("O3", "unweighted", None, None)),
             (["ur5e", "--criterion", "o3"], ("O3", "unweighted", None, None)),
             (["ur5e", "--noise", "paper"], ("V", "sigma", 1e-6, 0.0))]
    for args, (name, weighting, s_pos, ppm) in cases:
        assert main(["design", *args, "--n-poses", "12", *TINY]) == 0
        c = json.loads(capsys.readouterr().out)["criterion"]
        got = (c["name"], c["weighting"], c.get("sigma_pos"), c.get("sigma_pos_ppm"))
        assert got == (name, weighting, s_pos, ppm), args
    assert main(["design", "--help"]) == 0
    text = "".join(capsys.readouterr().out.split())   # argparse wraps lines (and at hyphens)
    assert "Defaultcriterion(methodproposed):V" in text and "keepthepaper'smax-O3" in text
    assert "1.10-1.20xV's" in text
