"""The core commands: info, identifiability, indices; bad input gives one line and exit code 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_info_json(capsys):
    code, out, err = run(capsys, "info", "paper_4dof", "--json")
    assert code == 0 and err == ""
    data = json.loads(out)
    assert data["m"] == 16 and data["pool_size"] == 20736 and data["measurement"] == "pose"
    assert [p["name"] for p in data["parameters"]][:4] == ["alpha1", "a1", "theta1", "d1"]
    assert data["parameters"][4] == {"name": "alpha2", "nominal": pytest.approx(-np.pi / 2), "unit": "rad"}


def test_info_text(capsys):
    code, out, _ = run(capsys, "info", "paper_3dof")
    assert code == 0 and "12 declared identifiable parameters" in out and "1728 candidate" in out


def test_identifiability_json(capsys):
    code, out, _ = run(capsys, "identifiability", "paper_4dof", "--json")
    data = json.loads(out)
    assert code == 0
    keys = ("count", "rank", "full_rank", "parameters", "redundant")
    assert {k: data["declared"][k] for k in keys} == {"count": 16, "rank": 16, "full_rank": True,
                                                     "parameters": list(oc.load_problem("paper_4dof").parameters),
                                                     "redundant": []}
    assert data["declared"]["warnings"] == [] and len(data["declared"]["singular_values"]) == 16
    assert data["full"]["count"] == 20 and data["full"]["rank"] == len(data["full"]["identifiable"])
    code, out, _ = run(capsys, "identifiability", "paper_4dof", "--measurement", "position", "--json")
    data = json.loads(out)  # the problem's position variant: the pose set minus REMOVED_POSITION, full rank
    assert data["measurement"] == "position" and data["declared"]["count"] == 13 and data["declared"]["full_rank"]
    # the pose set itself under position measurement loses three parameters (library call)
    pose_set = oc.identifiability_report(oc.load_problem("paper_4dof"), "position")
    assert pose_set["declared"]["rank"] == 13 and sorted(pose_set["declared"]["redundant"]) == ["alpha4", "beta4", "theta4"]


def test_indices_from_csv_matches_library(capsys, tmp_path):
    problem = oc.load_problem("paper_4dof")
    q_deg = np.degrees(problem.candidates()[[5, 900, 4000, 7000, 12000, 15000, 20000]])
    path = tmp_path / "c.csv"
    path.write_text("q1_deg,q2_deg,q3_deg,q4_deg\n" + "\n".join(",".join(f"{v:.12g}" for v in r) for r in q_deg))
    code, out, _ = run(capsys, "indices", "paper_4dof", "--configs", str(path), "--json")
    data = json.loads(out)
    want = oc.observability_indices(problem.model.jacobian_batch(np.radians(q_deg)))
    assert code == 0 and data["n"] == 7 and data["m"] == 16
    for k in ("O1", "O2", "O3", "O4", "O5"):
        assert data[k] == pytest.approx(want[k], rel=1e-12)
    # a design JSON gives the same answer
    design = tmp_path / "d.json"
    design.write_text(json.dumps({"configurations_deg": q_deg.tolist()}))
    code, out2, _ = run(capsys, "indices", "paper_4dof", "--configs", str(design), "--json")
    data2 = json.loads(out2)
    weak, weak2 = data.pop("weakest_direction"), data2.pop("weakest_direction")
    assert code == 0 and data2 == pytest.approx(data)
    assert [p["parameter"] for p in weak2["parameters"]] == [p["parameter"] for p in weak["parameters"]]


BAD_PROBLEMS = {
    "convention": ("import optcal as oc\ndef make_problem():\n"
                   "    j = oc.Joint(convention='hayati2')\n"
                   "    return oc.Problem('x', oc.Robot('x', (j,)), ('a1',))\n", "unknown joint convention 'hayati2'"),
    "shape": ("import optcal as oc\ndef make_problem():\n"
              "    r = oc.robot_from_table('x', [(0, 0, 0, 0)])\n"
              "    return oc.Problem('x', r, ('a1',))\n", "mdh table needs 5 columns"),
    "nan": ("import optcal as oc\ndef make_problem():\n"
            "    r = oc.robot_from_table('x', [(0, float('nan'), 0, 0, 0)])\n"
            "    return oc.Problem('x', r, ('a1',))\n", "must be finite"),
    "limits": ("import optcal as oc\ndef make_problem():\n"
               "    r = oc.robot_from_table('x', [(0, 0.1, 0, 0, 0)], limits=(1.0, -1.0))\n"
               "    return oc.Problem('x', r, ('a1',))\n", "q_min < q_max"),
    "param": ("import optcal as oc\ndef make_problem():\n"
              "    r = oc.robot_from_table('x', [(0, 0.1, 0, 0, 0)])\n"
              "    return oc.Problem('x', r, ('a1', 'tool_z'))\n", "declared parameter 'tool_z' does not exist"),
    "syntax": ("def make_problem(:\n", "failed to load: SyntaxError"),
    "nofactory": ("X = 1\n", "defines no make_problem"),
}


@pytest.mark.parametrize("kind", sorted(BAD_PROBLEMS))
def test_malformed_problem_file(capsys, tmp_path, kind):
    source, message = BAD_PROBLEMS[kind]
    path = tmp_path / f"bad_{kind}.py"
    path.write_text(source)
    code, out, err = run(capsys, "info", str(path))
    assert code == 2 and out == ""
    assert message in err and len(err.strip().splitlines()) == 1


H = "q1_deg,q2_deg,q3_deg,q4_deg\n"


@pytest.mark.parametrize("content, message", [
    ("q1_deg,q2_deg,q3_deg\n0,0,0\n", "missing column(s) q4_deg"),
    ("0,0,0,0\n1,2,3,4\n", "the first row must be a header"),
    (H + "0,0,0,0\n1,2,3\n", "line 3 has 3 cells, the header has 4"),
    (H + "0,0,abc,0\n", "line 2, column q3_deg: 'abc' is not a number"),
    (H + "0,0,nan,0\n", "'nan' is not a finite number"),
    (H + "0,0,0,200\n", "joint q4 = 200° is outside its limits"),
    (H, "no configurations after the header"),
])
def test_bad_configuration_csv(capsys, tmp_path, content, message):
    path = tmp_path / "c.csv"
    path.write_text(content)
    code, out, err = run(capsys, "indices", "paper_4dof", "--configs", str(path))
    assert code == 2 and out == "" and message in err and len(err.strip().splitlines()) == 1


def test_missing_file_and_bad_arguments(capsys, tmp_path):
    code, _, err = run(capsys, "indices", "paper_4dof", "--configs", str(tmp_path / "none.csv"))
    assert code == 2 and "configuration file not found" in err
    assert main(["identifiability", "paper_4dof", "--measurement", "sonar"]) == 2
    assert "invalid choice" in capsys.readouterr().err


def test_entry_point_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "optcal", "info", "nonexistent_problem"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_atomic_write_follows_the_umask(tmp_path):
    import os
    import stat

    from optcal.io import atomic_write

    old = os.umask(0o022)
    try:
        atomic_write(tmp_path / "x.txt", "hello\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "x.txt").stat().st_mode) == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]


def test_every_problem_command_lists_the_problem_forms():
    """`--help` of every command that takes PROBLEM names each way to give it (name, file, URDF chain)."""
    import argparse

    from optcal.cli import COMMANDS, build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(COMMANDS)
    forms = ["problems/", "problem file", "make_problem", "arm.urdf ", "arm.urdf:TIP", "arm.urdf:BASE:TIP"]
    with_problem = []
    for name in COMMANDS:
        text = " ".join(sub.choices[name].format_help().split())  # argparse wraps lines at spaces
        if "PROBLEM" not in text:
            continue
        with_problem.append(name)
        missing = [form for form in forms if form not in text]
        assert not missing, f"optcal {name} --help does not mention {missing}"
    assert set(with_problem) == set(COMMANDS)  # every command takes PROBLEM today
