"""Identifiability analysis: the paper's declared sets, the full model, planted redundancies."""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

import optcal as oc
from optcal.cli.identifiability import report_text
from optcal.kinematics import KinematicModel

import urdf_reference as uref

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
    # the rank decisions do not depend on the seed (the singular values, of other random configurations, do)
    structural = ("count", "rank", "identifiable", "redundant", "parameters", "full_rank")
    for part in ("full", "declared"):
        keys = [k for k in structural if k in runs[0][part]]
        assert all({k: r[part][k] for k in keys} == {k: runs[0][part][k] for k in keys} for r in runs)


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


def _random_robot(rng, conventions, kinds):
    joints = []
    for convention, kind in zip(conventions, kinds):
        limits = (-math.pi, math.pi) if kind == "revolute" else (-0.5, 0.5)
        if convention == "urdf":
            values = dict(xyz=rng.uniform(-0.5, 0.5, 3), rpy=rng.uniform(-3, 3, 3), axis=rng.normal(size=3))
        else:
            values = dict(zip(("alpha", "a", "theta", "d"), rng.uniform(-1, 1, 4)))
        joints.append(oc.Joint(convention=convention, kind=kind, limits=limits, **values))
    base = oc.Frame(xyz=rng.uniform(-1, 1, 3), rpy=rng.uniform(-3, 3, 3))
    tool = oc.Frame(*rng.uniform(-0.2, 0.2, 3))  # a reflector off the last axis (almost surely)
    return oc.Robot("random", tuple(joints), base=base, tool=tool)


def test_complete_rank_of_random_robots():
    """Whatever the conventions, a serial arm with base and tool frames reaches 4R + 2P + 6 (pose) and
    4R + 2P + 3 (position): checked on seeded random robots, prismatic joints anywhere."""
    rng = np.random.default_rng(2024)
    for trial in range(12):
        d = int(rng.integers(1, 6))
        # mixed conventions, but standard DH only after standard DH (see the next test)
        conventions = sorted(rng.choice(["mdh", "dh", "urdf"], d), key=lambda c: c != "dh")
        kinds = rng.choice(["revolute", "revolute", "prismatic"], d)
        robot = _random_robot(rng, conventions, kinds)
        R, P = robot.n_revolute, robot.n_prismatic
        for measurement, extra in (("pose", 6), ("position", 3)):
            rank = oc.analyse_identifiability(robot, None, measurement).rank
            assert rank == 4 * R + 2 * P + extra, (trial, list(conventions), list(kinds), measurement, rank)
            problem = oc.Problem("r", robot, robot.parameter_names[:1], measurement=measurement)
            c = oc.identifiability_report(problem)["complete"]
            assert c["applies"] and c["reached"] and c["rank"] == rank and "note" not in c


def test_standard_dh_after_another_convention_is_flagged():
    """A standard DH link turns about the incoming z axis; after an mdh link that axis has only the
    mdh beta to tilt it, so the chain is not complete: the report says so instead of promising 4R + 6."""
    rng = np.random.default_rng(5)
    robot = _random_robot(rng, ["mdh", "dh"], ["revolute", "revolute"])
    rank = oc.analyse_identifiability(robot, None, "pose").rank
    assert rank < 14
    c = oc.identifiability_report(oc.Problem("r", robot, ("a1",)))["complete"]
    assert not c["applies"] and not c["reached"] and "standard DH joint 2 follows a joint of another" in c["note"]


def test_report_keeps_old_keys_and_explains_missing_frames(paper_problem):
    r = oc.identifiability_report(paper_problem)
    assert {"problem", "measurement", "declared", "full", "complete", "parallel_axes"} <= set(r)
    c = r["complete"]
    d = paper_problem.n_joints
    assert c["formula"] == "4R + 2P + 6" and c["rank"] == 4 * d + 6 and not c["applies"]
    assert "assumes a base and a tool frame" in c["note"]
    pa = r["parallel_axes"]
    assert pa["groups"] == {3: [[2, 3]], 4: [[2, 3, 4]], 5: [[2, 3]]}[d]
    # the 3-DOF paper set leaves out beta2, which its parallel axes 2 and 3 need: the report offers it
    assert pa["offer"] == (["beta2"] if d == 3 else [])


def test_dh_beta_makes_a_standard_dh_table_complete():
    """UR5 geometry in standard DH: 24 DH + 12 frame parameters reach rank 28, the Hayati β raise it to 30."""
    table = [(0, 0.089159, 0, math.pi / 2), (0, 0, -0.425, 0), (0, 0, -0.39225, 0),
             (0, 0.10915, 0, math.pi / 2), (0, 0.09465, 0, -math.pi / 2), (0, 0.0823, 0, 0)]
    robot = oc.robot_from_table("ur5", table, convention="dh", base=oc.Frame(), tool=oc.Frame(x=0.05, z=0.03))
    classic = [n for n in robot.parameter_names if not n.startswith("beta")]
    assert len(classic) == 36
    assert oc.analyse_identifiability(robot, classic).rank == 28
    assert oc.analyse_identifiability(robot, classic + ["beta2", "beta3"]).rank == 30
    assert oc.analyse_identifiability(robot, None).rank == 30
    # the beta of non-parallel axes adds nothing
    assert oc.analyse_identifiability(robot, classic + ["beta1", "beta4", "beta5"]).rank == 28


# ------------------------------------------------------------------------------------ rounded right angles (issue 14)

_UR5_URDF = Path(__file__).resolve().parents[1] / "problems" / "urdf" / "ur5.urdf"


def _ur5_from_urdf(path, parameters="auto"):
    spec = oc.ProblemSpec("ur5_file", urdf=path, base_link="base_link", tip_link="tool0",
                          tracker=((1.8, 0.4, -0.6), (0.0, 0.0, 0.0)), reflector=(0.05, 0.0, 0.03),
                          parameters=parameters, grid_step=1.0)
    return spec.make_problem()


@pytest.fixture(scope="module")
def ur5_files(tmp_path_factory):
    """The shipped UR5 URDF, and the same file with its right angles written rounded, rpy="1.5708" (3.7e-6 rad
    off pi/2, as some vendors' files have them)."""
    text = _UR5_URDF.read_text()
    assert "1.57079632679" in text
    rounded = tmp_path_factory.mktemp("urdf") / "ur5_rounded.urdf"
    rounded.write_text(text.replace("1.57079632679", "1.5708"))
    return _UR5_URDF, rounded


def _scaled_sigma_ratio(problem, seed=11, n=150):
    """σ_min/σ_max of the column-scaled stacked Jacobian of the declared set, on configurations other than the
    analysis' own (plain numpy SVD)."""
    lims = problem.robot.limits
    q = np.random.default_rng(seed).uniform(lims[:, 0], lims[:, 1], (n, problem.n_joints))
    X = KinematicModel(problem.robot, problem.parameters, problem.measurement).stacked_jacobian(q)
    s = np.linalg.svd(X / np.linalg.norm(X, axis=0), compute_uv=False)
    return s[-1] / s[0]


def test_rounded_right_angles_give_the_well_conditioned_subset(ur5_files):
    """With the angles rounded, the exact redundancies base_z ~ x2 become 1e-6 directions; the automatic subset
    kept x2 beside base_z (a 1e-6 direction) and left out z2. Chosen at the subset tolerance 1e-3 it is the
    exact file's subset, well conditioned, and the report warns about nothing."""
    exact, rounded = (_ur5_from_urdf(p) for p in ur5_files)
    assert len(exact.parameters) == 30
    assert rounded.parameters == exact.parameters
    assert _scaled_sigma_ratio(rounded) > 1e-1 and _scaled_sigma_ratio(exact) > 1e-1
    r = oc.identifiability_report(rounded)
    assert r["declared"]["full_rank"] and r["declared"]["near_redundant"] == [] and r["declared"]["warnings"] == []
    assert r["full"]["rank"] == 30 and r["full"]["near_redundant"] == [] and r["complete"]["reached"]


def test_declared_near_redundant_parameters_are_a_warning_naming_them(ur5_files):
    exact = _ur5_from_urdf(ur5_files[0])
    bad = tuple("x2" if p == "z2" else p for p in exact.parameters)   # the rounded file's old automatic pick
    problem = _ur5_from_urdf(ur5_files[1], parameters=bad)
    assert _scaled_sigma_ratio(problem) < 1e-4   # really a 1e-6 direction (independent check)
    r = oc.identifiability_report(problem)   # a warning, not an error
    d = r["declared"]
    assert d["full_rank"] and d["near_redundant"] == ["base_z"]   # x2 is declared first, so it stays
    assert "identifiable only below the subset tolerance 0.001" in d["warnings"][0]
    assert "drop base_z " in d["warnings"][0]
    text = report_text(r)
    assert "rank 30 -> full rank only below the subset tolerance 0.001, near-redundant: base_z" in text
    assert "rank 30 -> full rank;" not in text
    # dropping it leaves a well-conditioned set
    kept = [p for p in bad if p != "base_z"]
    assert _scaled_sigma_ratio(_ur5_from_urdf(ur5_files[1], parameters=kept)) > 1e-1


@uref.needs_erd
def test_rounded_panda_urdf_gets_the_exact_files_subset(tmp_path):
    """The 7-axis arm of the issue: example-robot-data's Panda URDF with its right angles written rpy="1.5708". The
    old automatic subset had 34 parameters with five 1e-6 directions; now it is the exact file's 34, well
    conditioned, and the report says nothing near-redundant."""
    text = uref.erd_urdf("panda_description/urdf/panda.urdf").read_text()
    assert "1.5707963267948966" in text
    path = tmp_path / "panda_rounded.urdf"
    path.write_text(text.replace("1.5707963267948966", "1.5708"))

    def problem(urdf):
        return oc.ProblemSpec("panda_file", urdf=urdf, base_link="panda_link0", tip_link="panda_link8",
                              tracker=((1.5, 0.5, -0.4), (0.0, 0.0, math.pi)), reflector=(0.04, 0.0, 0.02),
                              parameters="auto", grid_step=1.0).make_problem()

    exact, rounded = problem(uref.erd_urdf("panda_description/urdf/panda.urdf")), problem(path)
    assert len(rounded.parameters) == 34 and rounded.parameters == exact.parameters
    assert _scaled_sigma_ratio(rounded) > 1e-1
    r = oc.identifiability_report(rounded)
    assert r["declared"]["warnings"] == [] and r["full"]["near_redundant"] == [] and r["complete"]["reached"]


def test_design_warns_of_declared_near_redundant_parameters(ur5_files):
    """The design pipeline refused only rank-deficient declared sets: a near-redundant one (a 1e-6 direction)
    was designed silently. Now the pool check warns, naming the parameter to drop; the exact file's set and the
    automatic subset of the rounded file design without a warning."""
    from optcal.doe.pipeline import _check_identifiable

    exact = _ur5_from_urdf(ur5_files[0])
    bad = tuple("x2" if p == "z2" else p for p in exact.parameters)
    problem = _ur5_from_urdf(ur5_files[1], parameters=bad)
    pool = oc.candidate_pool(problem, "sample:600", rng=1)
    with pytest.warns(RuntimeWarning, match=r"drop base_z \(or declare parameters=\"auto\""):
        _check_identifiable(problem, pool)
    for good in (exact, _ur5_from_urdf(ur5_files[1])):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            _check_identifiable(good, oc.candidate_pool(good, "sample:600", rng=1))
