"""Every file in problems/ loads, in both measurement models, and its declared parameters are identifiable."""

from pathlib import Path

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main

FILES = sorted(p.stem for p in (Path(__file__).resolve().parents[1] / "problems").glob("*.py")
               if not p.name.startswith("_"))


def test_the_paper_problems_are_there():
    assert {"paper_3dof", "paper_4dof", "paper_5dof"} <= set(FILES)


@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("measurement", ["pose", "position"])
def test_problem_file_loads_and_is_identifiable(name, measurement):
    problem = oc.load_problem(name, measurement=measurement)
    assert isinstance(problem, oc.Problem) and problem.measurement == measurement
    assert problem.source.strip(), f"{name} names no source"
    res = oc.analyse_identifiability(problem.robot, problem.parameters, measurement)
    assert res.full_rank, f"{name} ({measurement}): redundant {res.redundant}"
    q = np.random.default_rng(0).uniform(problem.robot.limits[:, 0], problem.robot.limits[:, 1],
                                         size=(3, problem.n_joints))
    J = problem.model.jacobian_batch(q)
    assert J.shape == (3, problem.n_rows, problem.n_params) and np.all(np.isfinite(J))


@pytest.mark.parametrize("name", FILES)
def test_optcal_info_describes_every_problem(name, capsys):
    assert main(["info", name]) == 0
    out = capsys.readouterr().out
    assert name in out and "measurement" in out
