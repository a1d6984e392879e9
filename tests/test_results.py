"""The one result convention: common fields, status table, JSON round trips, read_design."""

import dataclasses
import json

import numpy as np
import pytest

import optcal as oc
from optcal.doe import ExchangeResult, PolishResult, ShrinkResult, SizeResult
from optcal.io import to_json
from optcal.results import STATUS, Result
from optcal.simulation import DesignStudy, StudyResult, SweepResult


@pytest.mark.parametrize("cls", [oc.DesignResult, SizeResult, ExchangeResult, ShrinkResult, PolishResult,
                                 DesignStudy, StudyResult, SweepResult])
def test_every_result_has_the_common_fields(cls):
    assert issubclass(cls, Result)
    names = {f.name for f in dataclasses.fields(cls)}
    assert {"success", "status", "message", "nit"} <= names


def test_status_table_is_validated():
    assert STATUS[0] == "success" and all(code in STATUS for code in (1, -1, -2, -3))
    with pytest.raises(oc.OptcalError, match="unknown status 7"):
        Result(status=7)
    r = Result(status=-3, success=False, message="O1 below O1_min")
    assert r.status_text == STATUS[-3]
    assert Result.from_dict(r.to_dict()) == r
    with pytest.raises(oc.OptcalError, match="unknown field"):
        Result.from_dict({"success": True, "bogus": 1})


@pytest.fixture(scope="module")
def design3():
    problem = oc.load_problem("paper_3dof")
    return problem, oc.design(problem, 6, 0.9, rng=0, n_tries=2, certificate="none")


def test_design_result_round_trip(design3, tmp_path):
    problem, r = design3
    assert r.success and r.status in (0, 1) and r.nit == r.stages["exchange"]["iterations"]
    assert r.n_distinct == 6 and r.settings["n_poses"] == 6 and r.settings["method"] == "proposed"
    path = tmp_path / "d.json"
    path.write_text(to_json(r.to_dict()))
    back = oc.read_design(path, problem)
    assert isinstance(back, oc.DesignResult)
    np.testing.assert_allclose(back.Q, r.Q, rtol=0, atol=1e-12)
    again, stored = back.to_dict(), json.loads(path.read_text())
    np.testing.assert_allclose(again.pop("configurations_deg"), stored.pop("configurations_deg"), rtol=1e-14)
    assert again == stored
    for key in ("success", "status", "message", "nit", "n_distinct", "stages", "settings"):
        assert getattr(back, key) == getattr(r, key), key
    assert back.indices == {k: r.indices[k] for k in ("O1", "O2", "O3", "O4", "O5")}


def test_read_design_refuses_another_problem_and_bad_fields(design3, tmp_path):
    problem, r = design3
    path = tmp_path / "d.json"
    path.write_text(to_json(r.to_dict()))
    with pytest.raises(oc.OptcalError, match="made for problem 'paper_3dof', not 'paper_4dof'"):
        oc.read_design(path, oc.load_problem("paper_4dof"))
    data = r.to_dict()
    data["status"] = "converged"
    path.write_text(to_json(data))
    with pytest.raises(oc.OptcalError, match="'status' must be an integer"):
        oc.read_design(path)
    with pytest.raises(oc.OptcalError, match="not found"):
        oc.read_design(tmp_path / "missing.json")


def test_repeated_configurations_are_counted():
    problem = oc.load_problem("paper_3dof")
    q = problem.candidates()[[3, 3, 100, 3, 100, 900]]
    r = oc.DesignResult(problem=problem.name, method="user", seed=None, n=6, joint_names=problem.joint_names, Q=q,
                        indices=oc.observability_indices(problem.model.jacobian_batch(q)))
    assert r.n_distinct == 3 and r.to_dict()["n_distinct"] == 3


def test_size_result_round_trip():
    size = oc.select_size(oc.load_problem("paper_3dof"), n_sets=2, rng=0)
    data = json.loads(to_json(size.to_dict()))
    assert {"O1_mean", "O3_mean", "n", "O1_min", "sizes", "n_sets"} <= set(data)  # the size-file layout
    back = SizeResult.from_dict(data)
    np.testing.assert_array_equal(back.o1, size.o1)
    assert back.n == size.n and back.o1_min == size.o1_min and back.nit == size.o1.size


def test_design_settings_validate_and_override():
    s = oc.DesignSettings(n_poses=10, o1_min=0.9)
    assert s.replace(method="DETMAX-O1").method == "detmax-o1"
    for bad, message in [({"n_tries": 0}, "n_tries .* at least 1"), ({"method": "greedy"}, "unknown method"),
                         ({"certificate": "maybe"}, "unknown certificate mode"), ({"K": 1.5}, "whole number"),
                         ({"o1_min": -1}, "non-negative"), ({"threshold": 2}, "between 0 and 1"),
                         ({"shrink": "no"}, "True or False"), ({"ipopt_options": [1]}, "ipopt_options")]:
        with pytest.raises(oc.OptcalError, match=message):
            oc.DesignSettings(**bad)
    with pytest.raises(oc.OptcalError, match="unknown design setting"):
        oc.design(oc.load_problem("paper_3dof"), 5, bogus=1)


def test_study_settings_validate():
    assert oc.StudySettings(runs=3).replace(method="ipopt").method == "ipopt"
    for bad, message in [({"runs": 0}, "runs must be at least 1"), ({"noise": "loud"}, "unknown noise preset"),
                         ({"weighting": "x"}, "unknown weighting"), ({"n_validation": True}, "whole number")]:
        with pytest.raises(oc.OptcalError, match=message):
            oc.StudySettings(**bad)
