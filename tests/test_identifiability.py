"""Identifiability analysis: the paper's declared sets, the full model, planted redundancies."""

import math

import numpy as np

import optcal as oc
from optcal.kinematics import KinematicModel

DECLARED = {"paper_3dof": 12, "paper_4dof": 16, "paper_5dof": 20}


def test_declared_sets_are_full_rank(paper_problem):
    r = oc.analyse_identifiability(paper_problem.robot, paper_problem.parameters, "pose")
    assert r.count == DECLARED[paper_problem.name]
    assert r.full_rank and r.redundant == ()
    # an independent check: the unscaled stacked Jacobian's condition number is moderate
    q = paper_problem.candidates()[np.random.default_rng(0).choice(paper_problem.pool_size, 60, replace=False)]
    s = np.linalg.svd(paper_problem.model.stacked_jacobian(q), compute_uv=False)
    assert s[-1] / s[0] > 1e-4


def test_full_model_rank_and_redundancies(paper_problem):
    report = oc.identifiability_report(paper_problem)
    full = report["full"]
    d = paper_problem.n_joints
    assert full["count"] == 5 * d
    assert full["rank"] + len(full["redundant"]) == full["count"]
    # the declared set is preferred, so it is inside the identifiable subset
    assert set(paper_problem.parameters) <= set(full["identifiable"])
    # the identifiable subset really has that rank, and every redundant column lies in its span
    model = KinematicModel(paper_problem.robot, None, "pose")
    q = np.random.default_rng(9).uniform(-math.pi, math.pi, (150, d))
    X = model.stacked_jacobian(q)
    names = paper_problem.robot.parameter_names
    keep = [names.index(n) for n in full["identifiable"]]
    assert np.linalg.matrix_rank(X[:, keep] / np.linalg.norm(X[:, keep], axis=0), tol=1e-8) == full["rank"]
    for name in full["redundant"]:
        col = X[:, names.index(name)]
        coef, *_ = np.linalg.lstsq(X[:, keep], col, rcond=None)
        assert np.linalg.norm(X[:, keep] @ coef - col) <= 1e-9 * max(1.0, np.linalg.norm(col))


def test_parallel_axes_make_d_offsets_redundant():
    """Joints 2-4 of the 4-DOF robot are parallel: d2, d3, d4 move the tool along the same direction,
    so their Jacobian columns are equal and at most one of them is identifiable."""
    problem = oc.load_problem("paper_4dof")
    model = KinematicModel(problem.robot, ["d2", "d3", "d4"], "pose")
    q = np.random.default_rng(1).uniform(-math.pi, math.pi, (20, 4))
    J = model.jacobian_batch(q)
    np.testing.assert_allclose(J[:, :, 0], J[:, :, 1], atol=1e-14)
    np.testing.assert_allclose(J[:, :, 0], J[:, :, 2], atol=1e-14)
    r = oc.analyse_identifiability(problem.robot, ["d2", "d3", "d4"])
    assert r.rank == 1 and r.identifiable == ("d2",) and r.redundant == ("d3", "d4")


def test_planted_redundancy_and_tie_break():
    # a base rotation about z duplicates theta1 for a standard-DH first joint
    robot = oc.robot_from_table("planted", [(0, 0.2, 0.3, 0.5), (0, 0, 0.4, 0)], convention="dh", base=oc.Frame())
    r = oc.analyse_identifiability(robot, ["theta1", "base_rz", "a2"])
    assert (r.rank, r.identifiable, r.redundant) == (2, ("theta1", "a2"), ("base_rz",))
    r = oc.analyse_identifiability(robot, ["theta1", "base_rz", "a2"], prefer=["base_rz"])
    assert (r.identifiable, r.redundant) == (("base_rz", "a2"), ("theta1",))


def test_same_answer_every_run_and_every_seed():
    problem = oc.load_problem("paper_4dof")
    runs = [oc.identifiability_report(problem, rng=seed) for seed in (0, 0, 1, 12345)]
    assert all(r == runs[0] for r in runs[1:2])
    assert all(r["full"] == runs[0]["full"] and r["declared"] == runs[0]["declared"] for r in runs)


def test_position_measurement_loses_orientation_parameters(paper_problem):
    pose = oc.identifiability_report(paper_problem)
    position = oc.identifiability_report(paper_problem, "position")
    assert not position["declared"]["full_rank"]
    assert position["declared"]["rank"] < pose["declared"]["rank"]
    assert position["full"]["rank"] < pose["full"]["rank"]
    # the position variant of the problem file drops exactly those parameters, and is full rank
    variant = oc.load_problem(paper_problem.name, measurement="position")
    assert set(variant.parameters) == set(paper_problem.parameters) - set(position["declared"]["redundant"])
    assert oc.analyse_identifiability(variant.robot, variant.parameters, "position").full_rank
