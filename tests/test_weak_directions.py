"""Weak directions: planted near-redundant pairs are named, well-conditioned sets raise no warning."""

import json
import math

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.indices import (WEAK_THRESHOLD, direction_members, format_direction, weak_directions,
                            weakest_direction)


def _planted_blocks(eps, seed=0, n=15, q=6, m=7, a=1, b=4):
    """Random blocks whose column b is 2.5 × column a plus eps × a random column (per stacked row)."""
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((n, q, m))
    J[:, :, b] = 2.5 * J[:, :, a] + eps * rng.standard_normal((n, q))
    return J


@pytest.mark.parametrize("eps", [1e-6, 1e-4])
def test_a_planted_pair_in_constructed_blocks_is_named_with_weights_of_one_over_root_two(eps):
    names = [f"x{i}" for i in range(7)]
    J = _planted_blocks(eps)
    weak = weak_directions(J, names)
    below = [w for w in weak if w["below_threshold"]]
    assert len(below) == 1
    w = below[0]
    assert [p["parameter"] for p in w["parameters"]] == ["x1", "x4"] or [p["parameter"] for p in w["parameters"]] == ["x4", "x1"]
    weights = {p["parameter"]: p["weight"] for p in w["parameters"]}
    assert abs(weights["x1"]) == pytest.approx(1 / math.sqrt(2), abs=1e-3)
    assert weights["x1"] == pytest.approx(-weights["x4"], abs=2e-3)  # same sign in J, opposite in the null direction
    # independent reference: eigen-decomposition (not the SVD) of the column-scaled information matrix
    X = J.reshape(-1, 7)
    Xs = X / np.linalg.norm(X, axis=0)
    lam, V = np.linalg.eigh(Xs.T @ Xs)
    # (λ of XₛᵀXₛ carries round-off ~1e-16·‖XₛᵀXₛ‖, so √λ is good to ~1e-8 absolute only)
    assert w["singular_value"] == pytest.approx(math.sqrt(max(lam[0], 0.0)), abs=3e-8 * math.sqrt(lam[-1]))
    v = V[:, 0] * np.sign(V[np.argmax(np.abs(V[:, 0])), 0])
    assert weights["x1"] == pytest.approx(v[1], abs=1e-9) and weights["x4"] == pytest.approx(v[4], abs=1e-9)
    assert w["ratio"] < WEAK_THRESHOLD


def test_well_conditioned_blocks_report_only_their_weakest_direction():
    J = np.random.default_rng(3).standard_normal((20, 6, 8))
    weak = weak_directions(J)
    assert len(weak) == 1 and not weak[0]["below_threshold"]
    assert weak[0]["ratio"] > 0.1


def test_direction_members_cover_the_squared_norm_and_fix_the_sign():
    v = np.array([0.1, -0.7, 0.7, 0.1])
    out = direction_members(-v, ["a", "b", "c", "d"])  # the largest component (first of the ties: b) positive
    assert [p["parameter"] for p in out] == ["b", "c"]
    unit = v / np.linalg.norm(v)
    assert out[0]["weight"] == pytest.approx(-unit[1]) and out[1]["weight"] == pytest.approx(-unit[2])
    assert [p["parameter"] for p in direction_members(v, coverage=1.0)] == ["p2", "p3", "p1", "p4"]
    with pytest.raises(oc.OptcalError, match="non-zero"):
        direction_members(np.zeros(3))
    with pytest.raises(oc.OptcalError, match="coverage"):
        direction_members(v, coverage=0.0)
    with pytest.raises(oc.OptcalError, match="names"):
        direction_members(v, ["a"])
    assert format_direction({"parameters": out, "ratio": 0.5}).startswith("+0.70 b -0.70 c")


def test_weakest_direction_is_the_lowest_eigenvector_of_the_column_scaled_matrix():
    problem = oc.load_problem("paper_4dof")
    q = problem.candidates()[np.random.default_rng(1).choice(problem.pool_size, 10, replace=False)]
    J = problem.model.jacobian_batch(q)
    weak = weakest_direction(J, problem.parameters, coverage=1.0)
    X = J.reshape(-1, J.shape[2])
    Xs = X / np.linalg.norm(X, axis=0)
    lam, V = np.linalg.eigh(Xs.T @ Xs)
    v = V[:, 0] * np.sign(V[np.argmax(np.abs(V[:, 0])), 0])
    got = np.zeros(len(problem.parameters))
    for p in weak["parameters"]:
        got[problem.parameters.index(p["parameter"])] = p["weight"]
    np.testing.assert_allclose(got, v, atol=1e-9)
    assert weak["singular_value"] == pytest.approx(math.sqrt(lam[0]), rel=1e-9)
    assert weak["ratio"] == pytest.approx(math.sqrt(lam[0] / lam[-1]), rel=1e-9)


def _planted_robot(eps):
    """Three mdh joints; joint 2's axis tilted by eps from joint 1's, so d1 and d2 (translations along the two
    axes) have Jacobian columns at an angle eps: the column-scaled pair has singular value sqrt(1 - cos eps) ≈ eps/√2."""
    return oc.robot_from_table("planted", [(0, 0, 0, 0.3, 0), (eps, 0.4, 0, 0.2, 0), (np.pi / 2, 0.3, 0, 0.1, 0)],
                               convention="mdh")


def test_identifiability_names_a_planted_near_redundant_pair_and_warns():
    eps = 1e-4
    problem = oc.Problem("planted", _planted_robot(eps), ("a2", "theta2", "d1", "d2", "a3", "theta3", "alpha3"))
    r = oc.identifiability_report(problem)
    d = r["declared"]
    assert d["full_rank"]  # identifiable, but barely
    below = [w for w in d["weak_directions"] if w["below_threshold"]]
    assert len(below) == 1 and not below[0]["redundant"]
    weights = {p["parameter"]: p["weight"] for p in below[0]["parameters"]}
    assert set(weights) == {"d1", "d2"}
    assert abs(weights["d1"]) == pytest.approx(1 / math.sqrt(2), abs=1e-4)
    assert weights["d1"] == pytest.approx(-weights["d2"], abs=1e-4)
    assert below[0]["singular_value"] == pytest.approx(math.sqrt(1 - math.cos(eps)), rel=0.02)
    assert d["condition_number"] == pytest.approx(d["singular_values"][0] / d["singular_values"][-1])
    # one line names the parameter to drop (below the subset tolerance 1e-3; the earlier declared d1 stays),
    # one the near-redundant group
    assert d["near_redundant"] == ["d2"] and len(d["warnings"]) == 2
    assert "below the subset tolerance 0.001" in d["warnings"][0] and "drop d2 " in d["warnings"][0]
    assert "d1" in d["warnings"][1] and "d2" in d["warnings"][1] and "near-redundant" in d["warnings"][1]
    # a well-aligned version of the same robot: no warning
    ok = oc.Problem("planted", _planted_robot(0.5), problem.parameters)
    assert oc.identifiability_report(ok)["declared"]["warnings"] == []


def test_identifiability_cli_prints_directions_and_warnings(capsys, tmp_path):
    path = tmp_path / "planted.py"
    path.write_text("import numpy as np\nimport optcal as oc\n\ndef make_problem():\n"
                    "    robot = oc.robot_from_table('planted', [(0, 0, 0, 0.3, 0), (1e-4, 0.4, 0, 0.2, 0), "
                    "(np.pi / 2, 0.3, 0, 0.1, 0)], convention='mdh')\n"
                    "    return oc.Problem('planted', robot, ('a2', 'theta2', 'd1', 'd2', 'a3', 'theta3', 'alpha3'))\n")
    assert main(["identifiability", str(path)]) == 0
    out = capsys.readouterr().out
    assert "near-redundant (below 0.001): +0.71 d" in out
    assert any(line.startswith("warning: declared: near-redundant parameter group") for line in out.splitlines())
    assert main(["identifiability", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    for part in ("declared", "full"):
        assert {"singular_values", "condition_number", "threshold", "weak_directions", "warnings"} <= set(data[part])


def test_full_model_redundancies_are_one_group_per_redundant_parameter():
    problem = oc.load_problem("paper_4dof")
    r = oc.identifiability_report(problem)
    f = r["full"]
    groups = [w for w in f["weak_directions"] if w.get("redundant")]
    assert sorted(w["parameter"] for w in groups) == sorted(f["redundant"])
    names = list(oc.load_problem("paper_4dof").robot.parameter_names)
    # each group is a null direction of the column-scaled full Jacobian (checked on other configurations)
    from optcal.identifiability import _model, _random_configurations, _stacked_jacobian

    model = _model(problem.robot, tuple(names), "pose")
    X = _stacked_jacobian(model, _random_configurations(problem.robot, 60, np.random.default_rng(7)))
    Xs = X / np.linalg.norm(X, axis=0)
    for w in groups:
        v = np.zeros(len(names))
        for p in w["parameters"]:
            v[names.index(p["parameter"])] = p["weight"]
        if sum(p["weight"] ** 2 for p in w["parameters"]) > 0.999:  # the members carry the whole vector
            assert np.linalg.norm(Xs @ v) < 1e-6
    assert f["warnings"] == [] and r["declared"]["warnings"] == []
    pairs = {w["parameter"]: {p["parameter"] for p in w["parameters"]} for w in groups}
    assert pairs["d3"] == {"d2", "d3"} and pairs["d4"] == {"d2", "d4"}  # parallel axes 2 ‖ 3 ‖ 4


def test_industrial_arm_frames_are_named_with_their_joint_twins():
    r = oc.identifiability_report(oc.load_problem("ur5e"))
    groups = {w["parameter"]: {p["parameter"] for p in w["parameters"]} for w in r["full"]["weak_directions"]
              if w.get("redundant")}
    assert groups["d1"] == {"d1", "base_z"}        # a base translation along z is the first joint's offset
    assert groups["theta1"] == {"theta1", "base_rz"}
    assert r["declared"]["warnings"] == [] and r["declared"]["condition_number"] < 100
