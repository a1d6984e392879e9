"""Problem declaration: validation, grids, candidate pools, loading."""

import math
from pathlib import Path

import numpy as np
import pytest

import optcal as oc
from optcal import deg


def test_paper_grids_and_pools(paper_problem):
    grids = paper_problem.joint_grids()
    for g in grids:  # (-180°, 180°] at 30°: 12 values, 180 in, -180 out
        np.testing.assert_allclose(np.degrees(g), np.arange(-150, 181, 30), atol=1e-9)
    d = paper_problem.n_joints
    assert paper_problem.pool_size == 12**d
    pool = paper_problem.candidates()
    assert pool.shape == (12**d, d)
    assert len(np.unique(np.round(pool, 9), axis=0)) == 12**d
    assert paper_problem.n_min == {3: 2, 4: 3, 5: 4}[d]  # Table 4's n_L
    assert paper_problem.n_max == 50


def test_variants_are_keyword_overrides():
    p = oc.load_problem("paper_4dof", grid_step=45 * deg, limits=(-90 * deg, 90 * deg))
    np.testing.assert_allclose(np.degrees(p.joint_grids()[0]), [-90, -45, 0, 45, 90], atol=1e-9)
    p = oc.load_problem("paper_4dof", measurement="position")
    assert p.measurement == "position" and p.n_rows == 3 and p.n_params == 13 and p.n_min == 5
    p = oc.load_problem("paper_4dof", limits=[(-math.pi, math.pi)] * 3 + [(0, math.pi / 2)])
    assert p.pool_size == 12**3 * 4


@pytest.mark.parametrize("make, message", [
    (lambda: oc.Joint(convention="cpc"), "unknown joint convention 'cpc'"),
    (lambda: oc.Joint(a=float("nan")), "joint parameter a must be finite"),
    (lambda: oc.Joint(limits=(1.0, 1.0)), "q_min < q_max"),
    (lambda: oc.Joint(limits=(2.0, -1.0)), "q_min < q_max"),
    (lambda: oc.Joint(kind="spherical"), "unknown joint kind"),
    (lambda: oc.robot_from_table("r", [(0, 0, 0, 0)]), "mdh table needs 5 columns"),
    (lambda: oc.robot_from_table("r", [(0, 0, 0, 0, 0), (0, 0, 0)]), "mdh table needs 5 columns"),
    (lambda: oc.robot_from_table("r", [(0, 0, 0, 0, "x")]), "must be numeric"),
    (lambda: oc.robot_from_table("r", [(0, 0, 0, 0, 0)], convention="foo"), "unknown joint convention"),
    (lambda: oc.robot_from_table("r", [(0, 0, 0, 0, 0)], limits=(0.5, 0.5)), "joint 1: joint limits need q_min < q_max"),
    (lambda: oc.load_problem("paper_4dof", parameters=["alpha1", "gamma7"]), "declared parameter 'gamma7' does not exist"),
    (lambda: oc.load_problem("paper_4dof", measurement="laser"), "unknown measurement model 'laser'"),
    (lambda: oc.load_problem("paper_4dof", grid_step=-1.0), "grid step must be positive"),
    (lambda: oc.load_problem("paper_4dof", n_min=0), "n_min must be a positive integer"),
    (lambda: oc.load_problem("paper_4dof", colour="red"), "unexpected keyword argument 'colour'"),
    (lambda: oc.load_problem("no_such_problem"), "unknown problem 'no_such_problem'"),
    (lambda: oc.load_problem("/tmp/does/not/exist.py"), "problem file not found"),
])
def test_malformed_input_is_named(make, message):
    with pytest.raises(oc.OptcalError, match=message):
        make()


def test_check_configurations_names_the_bad_value():
    p = oc.load_problem("paper_3dof", limits=(-90 * deg, 90 * deg))
    with pytest.raises(oc.OptcalError, match=r"configuration 2: joint q3 = 114\.592° is outside its limits \[-90°, 90°\]"):
        p.check_configurations([[0, 0, 0], [0, 0, 2.0]])
    with pytest.raises(oc.OptcalError, match="3 joint values each"):
        p.check_configurations([[0, 0]])
    with pytest.raises(oc.OptcalError, match="non-finite"):
        p.check_configurations([[0, np.nan, 0]])


def test_problem_file_by_path(tmp_path):
    path = tmp_path / "two_link.py"
    path.write_text(
        "import optcal as oc\n"
        "def make_problem(measurement='position'):\n"
        "    robot = oc.robot_from_table('2R', [(0, 0, 0.5, 0), (0, 0, 0.3, 0)], convention='dh')\n"
        "    return oc.Problem('two_link', robot, ('a1', 'a2', 'theta2'), measurement=measurement)\n")
    p = oc.load_problem(str(path))
    assert p.name == "two_link" and p.n_params == 3 and p.n_min == 1


def test_load_problem_reads_an_edited_file_again(tmp_path):
    source = (Path(__file__).resolve().parents[1] / "problems" / "paper_3dof.py").read_text()
    path = tmp_path / "arm.py"
    path.write_text(source)
    before = oc.load_problem(str(path))
    path.write_text(source.replace("0.5, 0 * deg", "0.7, 0 * deg"))
    after = oc.load_problem(str(path))
    assert before.robot.joints[2].a == 0.5 and after.robot.joints[2].a == 0.7


@pytest.mark.parametrize("text, message", [
    ("import sys\nsys.exit(0)\n", "failed to load: SystemExit: 0"),
    ("def make_problem(**kw):\n    return 1 / 0\n", "make_problem failed: ZeroDivisionError"),
    ("def make_problem(**kw):\n    raise ValueError('bad link')\n", "make_problem failed: ValueError: bad link"),
    ("x = (\n", "failed to load: SyntaxError"),
    ("MAKE = 1\n", "defines no make_problem"),
])
def test_broken_problem_files_give_one_clear_error(tmp_path, text, message):
    path = tmp_path / "broken.py"
    path.write_text(text)
    with pytest.raises(oc.OptcalError, match=message):
        oc.load_problem(str(path))


def test_a_path_that_is_not_a_python_file_is_refused(tmp_path):
    path = tmp_path / "passwd"
    path.write_text("root:x:0:0:root:/root:/bin/bash\n")
    with pytest.raises(oc.OptcalError, match="is not a problem file"):
        oc.load_problem(str(path))


def test_grid_description_gives_prismatic_steps_in_mm():
    robot = oc.robot_from_table("rp", [(0, 0, 0, 0.1, 0), (0, 0.3, 0, 0.0, 0)], kinds=("revolute", "prismatic"),
                                limits=[(-math.pi, math.pi), (0.0, 0.2)])
    problem = oc.Problem(name="rp", robot=robot, parameters=("a2", "theta1"), measurement="position",
                         grid_step=(30 * deg, 0.05))
    text = oc.Pool(problem).describe()
    assert "30°" in text and "50 mm" in text and "2.86" not in text  # 0.05 rad would print as 2.86°
