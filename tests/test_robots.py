"""Real arms: the vendor DH / MDH tables against third-party URDFs (FK, Jacobian span, rank), the
complete-rank formula, the parallel-axis diagnostic, and the automatic identifiable subsets."""

import dataclasses
import math

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.kinematics import KinematicModel
from optcal.rotations import rotation_vector

import urdf_reference as uref
from urdf_reference import needs_erd

ARMS = {  # problem: (revolute joints, pose rank, position rank)
    "ur5e": (6, 30, 27), "ur5": (6, 30, 27), "puma560": (6, 30, 27), "panda": (7, 34, 31), "ur5_urdf": (6, 30, 27),
}


def model_fk(robot, q):
    model = KinematicModel(robot, robot.parameter_names[:1], "pose")
    T = np.array(model.fk.map(len(q))(q.T, robot.nominal))
    return T.reshape(4, len(q), 4).transpose(1, 0, 2)


def stacked(robot, names, measurement, q):
    model = KinematicModel(robot, names, measurement)
    J = np.array(model.jacobian.map(len(q))(q.T, robot.nominal))
    return J.reshape(model.n_rows, len(q), len(names)).transpose(1, 0, 2).reshape(-1, len(names))


def random_q(robot, n, seed):
    lims = robot.limits
    return np.random.default_rng(seed).uniform(lims[:, 0], lims[:, 1], (n, robot.n_joints))


def pose_gap(Ta, Tb):
    """Largest position difference [m] and rotation angle [rad] between two stacks of transforms."""
    dp = np.linalg.norm(Ta[:, :3, 3] - Tb[:, :3, 3], axis=1).max()
    dr = np.linalg.norm(rotation_vector(Ta[:, :3, :3] @ np.swapaxes(Tb[:, :3, :3], 1, 2)), axis=1).max()
    return dp, dr


def bare(problem):
    """The problem's robot without the tracker and reflector (the tool frame's origin is kept)."""
    robot = problem.robot
    tool = oc.Frame(xyz=robot.tool.xyz, rpy=robot.tool.rpy) if robot.tool is not None else None
    return dataclasses.replace(robot, base=None, tool=tool)


def dh_vs_urdf(problem_name, relative, base_link, tip_link, base_offset):
    """FK of the vendor table and of the URDF chain with the constant offsets found once at q = 0.

    ``T_urdf(q) = B · T_table(q) · E``: B is the URDF's transform from its base link to the vendor's base
    frame (given), E is taken from q = 0.
    """
    table = bare(oc.load_problem(problem_name))
    urdf = oc.robot_from_urdf(uref.erd_urdf(relative), base_link, tip_link)
    q0 = np.zeros((1, table.n_joints))
    E = np.linalg.inv(base_offset @ model_fk(table, q0)[0]) @ model_fk(urdf, q0)[0]
    q = random_q(urdf, 100, 11)
    return E, pose_gap(model_fk(urdf, q), base_offset @ model_fk(table, q) @ E)


@needs_erd
def test_ur5_vendor_dh_equals_the_ur_description_urdf():
    path = uref.erd_urdf("ur_description/urdf/ur5_robot.urdf")
    # the URDF's base_link is turned by -180 deg about z from the controller's base frame, its link "base"
    B = uref.fixed_transform(path, "base_link", "base")
    E, (dp, dr) = dh_vs_urdf("ur5", "ur_description/urdf/ur5_robot.urdf", "base_link", "tool0", B)
    assert dp < 1e-9 and dr < 1e-9, (dp, dr)
    np.testing.assert_allclose(E, np.eye(4), atol=1e-10)  # tool0 is the DH flange frame


@needs_erd
def test_panda_vendor_mdh_equals_the_example_robot_data_urdf():
    E, (dp, dr) = dh_vs_urdf("panda", "panda_description/urdf/panda.urdf", "panda_link0", "panda_link8", np.eye(4))
    assert dp < 1e-9 and dr < 1e-9, (dp, dr)
    np.testing.assert_allclose(E, np.eye(4), atol=1e-12)  # same base, same flange


def _span_gap(A, B, rtol=1e-8):
    """Largest distance of B's (column-scaled) column space from A's: 0 when span B ⊆ span A."""
    def basis(X):
        norms = np.linalg.norm(X, axis=0)
        X = X[:, norms > 1e-12] / norms[norms > 1e-12]  # zero columns (unseen parameters) span nothing
        U, s, _ = np.linalg.svd(X, full_matrices=False)
        return U[:, s > rtol * s[0]]
    Ua, Ub = basis(A), basis(B)
    return np.linalg.norm(Ub - Ua @ (Ua.T @ Ub), 2), Ua.shape[1], Ub.shape[1]


@needs_erd
@pytest.mark.parametrize("measurement", ["pose", "position"])
@pytest.mark.parametrize("arm", ["ur5", "panda"])
def test_dh_and_urdf_paths_give_the_same_jacobian_span_and_rank(arm, measurement):
    """With the same tracker and reflector, the complete models from the vendor table and from the URDF
    describe the same small pose changes: equal ranks (the formula) and equal Jacobian column spaces."""
    problem = oc.load_problem(arm, measurement=measurement)
    table = problem.robot
    if arm == "ur5":
        path = uref.erd_urdf("ur_description/urdf/ur5_robot.urdf")
        links, B = ("base_link", "tool0"), uref.fixed_transform(path, "base_link", "base")
    else:
        path = uref.erd_urdf("panda_description/urdf/panda.urdf")
        links, B = ("panda_link0", "panda_link8"), np.eye(4)
    urdf = oc.robot_from_urdf(path, *links)
    # the same tracker: the table's base frame seen through the URDF's base link
    tracker = oc.Frame().after(table.base.origin @ np.linalg.inv(B))
    urdf = dataclasses.replace(urdf, base=tracker, tool=dataclasses.replace(urdf.tool, x=table.tool.x,
                                                                              y=table.tool.y, z=table.tool.z))
    q = random_q(table, 40, 5)
    dp, dr = pose_gap(model_fk(urdf, q), model_fk(table, q))
    assert dp < 1e-9 and dr < 1e-9
    Xt = stacked(table, table.parameter_names, measurement, q)
    Xu = stacked(urdf, urdf.parameter_names, measurement, q)
    rank = ARMS[arm][1 if measurement == "pose" else 2]
    gap_tu, rt, ru = _span_gap(Xt, Xu)
    gap_ut, _, _ = _span_gap(Xu, Xt)
    assert rt == ru == rank
    assert gap_tu < 1e-6 and gap_ut < 1e-6
    # and the library's analysis agrees on both paths
    assert oc.analyse_identifiability(urdf, None, measurement).rank == rank
    assert oc.analyse_identifiability(table, None, measurement).rank == rank


def test_ur5_file_and_ur5_urdf_file_describe_the_same_cell():
    dh, urdf = oc.load_problem("ur5"), oc.load_problem("ur5_urdf")
    q = random_q(dh.robot, 100, 2)
    dp, dr = pose_gap(model_fk(urdf.robot, q), model_fk(dh.robot, q))
    assert dp < 1e-9 and dr < 1e-9
    # both declared (auto) sets are complete, so they span the same first-order pose changes
    for measurement in ("pose", "position"):
        a, b = oc.load_problem("ur5", measurement=measurement), oc.load_problem("ur5_urdf", measurement=measurement)
        Xa = stacked(a.robot, a.parameters, measurement, q[:40])
        Xb = stacked(b.robot, b.parameters, measurement, q[:40])
        gap, ra, rb = _span_gap(Xa, Xb)
        assert ra == rb == a.n_params == b.n_params and gap < 1e-6


@pytest.mark.parametrize("name", sorted(ARMS))
def test_arm_problem_files(name):
    joints, pose_rank, position_rank = ARMS[name]
    for measurement, rank in (("pose", pose_rank), ("position", position_rank)):
        problem = oc.load_problem(name, measurement=measurement)
        assert problem.n_joints == joints and problem.pool_size <= 100_000
        assert problem.robot.base is not None and problem.robot.tool is not None
        assert problem.source.startswith(problem.source.splitlines()[0]) and "References" in problem.source
        r = oc.identifiability_report(problem)
        assert r["declared"]["full_rank"] and r["declared"]["rank"] == rank == problem.n_params
        assert r["full"]["rank"] == rank and r["complete"]["applies"] and r["complete"]["reached"]
        assert r["complete"]["rank"] == 4 * joints + (6 if measurement == "pose" else 3)
        if measurement == "position":  # the reflector's orientation is not measured
            assert not {"tool_rx", "tool_ry", "tool_rz"} & set(problem.parameters)
            assert {"tool_x", "tool_y", "tool_z"} <= set(problem.parameters)
        assert {f"base_{k}" for k in ("x", "y", "z", "rx", "ry", "rz")} <= set(problem.parameters)


def test_paper_files_keep_their_declared_sets(paper_problem):
    """The three paper files, now declarations on ProblemSpec: Table 1-3's sets, unchanged."""
    expected = {"paper_3dof": ("beta1", "beta2", "d3"), "paper_4dof": ("beta1", "d2", "d3", "d4"),
                "paper_5dof": ("beta1", "d2", "d3", "beta4", "beta5")}[paper_problem.name]
    names = paper_problem.robot.parameter_names
    assert paper_problem.parameters == tuple(n for n in names if n not in expected)
    assert paper_problem.param_index[:3].tolist() == [0, 1, 2] and paper_problem.grid_step == pytest.approx(math.pi / 6)
    assert paper_problem.robot.base is None and paper_problem.robot.tool is None


def _ur5_without_beta(measurement="pose"):
    names = oc.load_problem("ur5").robot.parameter_names
    return oc.load_problem("ur5", measurement=measurement, parameters=[n for n in names if not n.startswith("beta")])


def test_standard_dh_loses_two_parameters_on_the_ur_parallel_axes(capsys):
    problem = _ur5_without_beta()
    assert problem.n_params == 24 + 12
    r = oc.identifiability_report(problem)
    assert r["declared"]["rank"] == 28 and r["full"]["rank"] == 30
    pa = r["parallel_axes"]
    assert pa["pairs"] == [[2, 3], [3, 4]] and pa["groups"] == [[2, 3, 4]]
    assert pa["offer"] == ["beta2", "beta3"] and pa["declared_lost"] == 2
    assert pa["rank_without_beta"] == 28 and pa["rank_with_beta"] == 30
    assert pa["message"] == "standard DH loses 2 parameters on the parallel axes 2‖3‖4: declare beta2, beta3 (Hayati)"
    # with the offered beta the declared set reaches the complete rank
    with_beta = problem.replace(parameters=problem.parameters + ("beta2", "beta3"), n_min=None)
    assert oc.analyse_identifiability(with_beta.robot, with_beta.parameters).rank == 30
    # position-only: the same two are lost
    assert oc.identifiability_report(_ur5_without_beta("position"))["parallel_axes"]["offer"] == ["beta2", "beta3"]
    # and the command line says it
    import optcal.io

    path = optcal.io._REPO_PROBLEMS / "ur5.py"
    assert main(["identifiability", str(path)]) == 0  # the file's own (auto) set: nothing to offer
    assert "the declared set needs no more β" in capsys.readouterr().out


def test_puma_parallel_axes_and_panda_has_none():
    puma = oc.identifiability_report(oc.load_problem("puma560"))["parallel_axes"]
    assert puma["groups"] == [[2, 3]] and puma["beta"] == ["beta2"] and puma["rank_without_beta"] == 29
    panda = oc.identifiability_report(oc.load_problem("panda"))["parallel_axes"]
    assert panda["pairs"] == [] and panda["message"] == "no consecutive parallel joint axes"
    ur = oc.identifiability_report(oc.load_problem("ur5_urdf"))["parallel_axes"]
    assert ur["groups"] == [[2, 3, 4]] and ur["beta"] == [] and "urdf joints need no β" in ur["message"]


def test_reflector_on_the_last_axis_is_diagnosed():
    problem = oc.load_problem("ur5", measurement="position", reflector=(0.0, 0.0, 0.05))
    c = oc.identifiability_report(problem)["complete"]
    assert c["rank"] == 27 and not c["reached"] and "lies on the last joint's axis" in c["note"]


def test_auto_subset_is_deterministic_and_prefers_frames():
    robot = oc.load_problem("ur5").robot
    subsets = {oc.identifiable_parameters(robot, "pose", rng=seed) for seed in (0, 0, 1, 12345)}
    assert len(subsets) == 1
    subset = subsets.pop()
    assert len(subset) == 30 and list(subset) == [n for n in robot.parameter_names if n in subset]
    assert {f"base_{k}" for k in ("x", "y", "z", "rx", "ry", "rz")} <= set(subset)
    assert {"beta2", "beta3"} <= set(subset) and "theta1" not in subset  # theta1 duplicates base_rz
    excluded = oc.identifiable_parameters(robot, "pose", exclude=("base_rz",))
    assert "base_rz" not in excluded and "theta1" in excluded and len(excluded) == 30


def test_planted_identical_perturbations_drop_exactly_one():
    """Joint 1 turns about z and joint 2's origin is joint 1's frame: z1 and z2 (a shift along the
    axis before and after the rotation) have identical Jacobian columns, and so have rz1 and rz2."""
    table = [(0, 0, 0.3, 0, 0, 0, 0, 0, 1),            # joint 1 about z
             (0, 0, 0, 0, 0, 0, 0.0, 1, 0.2),          # joint 2: origin = joint 1's frame, a tilted axis
             (0.4, 0.1, 0.05, 0.3, -0.2, 0.1, 1, 0.5, -0.3)]
    robot = oc.robot_from_table("planted", table, convention="urdf", tool=oc.Frame(x=0.1, y=0.05, z=0.2))
    names = robot.parameter_names
    q = random_q(robot, 30, 0)
    X = stacked(robot, names, "pose", q)
    for a, b in (("z1", "z2"), ("rz1", "rz2")):
        np.testing.assert_allclose(X[:, names.index(a)], X[:, names.index(b)], atol=1e-14)
    subsets = {oc.identifiable_parameters(robot, "pose", rng=seed) for seed in (0, 3, 3, 99)}
    assert len(subsets) == 1
    subset = subsets.pop()
    assert {"z1", "rz1"} <= set(subset) and not {"z2", "rz2"} & set(subset)
    # declared with exactly one planted pair among independent parameters: exactly the later one is redundant
    r = oc.analyse_identifiability(robot, ["x2", "z1", "y2", "z2", "tool_x"], "pose")
    assert (r.rank, r.redundant) == (4, ("z2",))
    r = oc.analyse_identifiability(robot, ["x2", "z1", "y2", "z2", "tool_x"], "pose", prefer=["z2"])
    assert r.redundant == ("z1",)
