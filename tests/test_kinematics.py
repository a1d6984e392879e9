"""The CasADi model against an independent numpy implementation, finite differences and closed forms."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import optcal as oc
from optcal.kinematics import KinematicModel

import reference as ref


def _random_q(robot, n, rng):
    lims = robot.limits
    return rng.uniform(lims[:, 0], lims[:, 1], size=(n, robot.n_joints))


def test_fk_matches_numpy_reference(paper_problem):
    model, robot = paper_problem.model, paper_problem.robot
    rng = np.random.default_rng(1)
    q = _random_q(robot, 50, rng)
    p = robot.nominal + rng.normal(0, 0.01, robot.nominal.size)
    T = model.fk_batch(q, p)
    for k in range(len(q)):
        np.testing.assert_allclose(T[k], ref.fk(robot, q[k], p), atol=1e-13)


def test_jacobian_matches_finite_differences(paper_problem):
    model, robot = paper_problem.model, paper_problem.robot
    rng = np.random.default_rng(2)
    q = _random_q(robot, 20, rng)
    p = robot.nominal + rng.normal(0, 0.01, robot.nominal.size)
    J = model.jacobian_batch(q, p)
    assert J.shape == (20, 6, paper_problem.n_params)
    for k in range(len(q)):
        J_fd = ref.jacobian_fd(robot, q[k], p, paper_problem.param_index)
        np.testing.assert_allclose(J[k], J_fd, atol=1e-7)


def test_position_jacobian_is_the_position_rows():
    pose = oc.load_problem("paper_4dof")
    position = oc.load_problem("paper_4dof", measurement="position", parameters=pose.parameters)
    q = _random_q(pose.robot, 30, np.random.default_rng(3))
    np.testing.assert_allclose(position.model.jacobian_batch(q), pose.model.jacobian_batch(q)[:, :3, :], atol=1e-14)


@pytest.mark.parametrize("n", [1, 15, 17, 8192 + 37])
def test_batch_layout_equals_single_calls(n):
    problem = oc.load_problem("paper_4dof")
    model = problem.model
    rng = np.random.default_rng(n)
    q = _random_q(problem.robot, n, rng)
    p = problem.robot.nominal + rng.normal(0, 0.01, problem.robot.nominal.size)
    J = model.jacobian_batch(q, p)
    T = model.fk_batch(q, p)
    y = model.predict_batch(q, p)
    for k in sorted({0, n // 2, n - 1}):
        np.testing.assert_array_equal(J[k], np.array(model.jacobian(q[k], p)))
        np.testing.assert_array_equal(T[k], np.array(model.fk(q[k], p)))
        np.testing.assert_array_equal(y[k], np.array(model.predict(q[k], p)).ravel())
    np.testing.assert_allclose(y[:, :3], T[:, :3, 3], atol=0)
    np.testing.assert_allclose(y[:, 3:].reshape(n, 3, 3).transpose(0, 2, 1), T[:, :3, :3], atol=0)


def test_interpreted_fallback_equals_compiled(monkeypatch):
    problem = oc.load_problem("paper_3dof")
    q = _random_q(problem.robot, 40, np.random.default_rng(4))
    compiled = problem.model.jacobian_batch(q)
    monkeypatch.setenv("OPTCAL_NO_COMPILE", "1")
    interpreted = KinematicModel(problem.robot, problem.parameters, problem.measurement)
    assert interpreted._batch("jacobian").compiled.class_name() != "External"
    np.testing.assert_allclose(interpreted.jacobian_batch(q), compiled, atol=1e-14)


def test_planar_2r_closed_form():
    l1, l2 = 0.7, 0.4
    robot = oc.robot_from_table("2R", [(0, 0, l1, 0), (0, 0, l2, 0)], convention="dh")
    model = KinematicModel(robot, ["theta1", "a1", "theta2", "a2"], "pose")
    for q1, q2 in [(0.3, -1.1), (2.0, 0.5), (-2.9, 3.0)]:
        c1, s1, c12, s12 = math.cos(q1), math.sin(q1), math.cos(q1 + q2), math.sin(q1 + q2)
        T = np.array(model.fk([q1, q2], robot.nominal))
        np.testing.assert_allclose(T[:3, 3], [l1 * c1 + l2 * c12, l1 * s1 + l2 * s12, 0], atol=1e-15)
        expected = np.array([
            # theta1                       a1        theta2          a2
            [-l1 * s1 - l2 * s12, c1, -l2 * s12, c12],
            [l1 * c1 + l2 * c12, s1, l2 * c12, s12],
            [0, 0, 0, 0],
            [0, 0, 0, 0],
            [0, 0, 0, 0],
            [1, 0, 1, 0],
        ])
        np.testing.assert_allclose(np.array(model.jacobian([q1, q2], robot.nominal)), expected, atol=1e-14)


def test_prismatic_joint_moves_along_its_axis():
    robot = oc.robot_from_table("RP", [(0, 0, 0, 0, 0), (-math.pi / 2, 0.3, 0, 0.2, 0)],
                                kinds=["revolute", "prismatic"], limits=[(-math.pi, math.pi), (0.0, 1.0)])
    model = KinematicModel(robot, None, "position")
    T0 = np.array(model.fk([0.4, 0.0], robot.nominal))
    T1 = np.array(model.fk([0.4, 0.25], robot.nominal))
    np.testing.assert_allclose(T1[:3, 3] - T0[:3, 3], 0.25 * T0[:3, 2], atol=1e-15)
    np.testing.assert_allclose(T1, ref.fk(robot, [0.4, 0.25], robot.nominal), atol=1e-15)


_angle = st.floats(-math.pi, math.pi)
_length = st.floats(-1.0, 1.0)


_unit = st.floats(-1.0, 1.0)


@st.composite
def _axes(draw):
    axis = (draw(_unit), draw(_unit), draw(_unit))
    return axis if sum(v * v for v in axis) > 0.01 else (0.0, 0.0, 1.0)


@st.composite
def _robots(draw):
    n = draw(st.integers(1, 5))
    joints = []
    for _ in range(n):
        convention = draw(st.sampled_from(["mdh", "dh", "urdf"]))
        kind = draw(st.sampled_from(["revolute", "revolute", "prismatic"]))
        limits = (-math.pi, math.pi) if kind == "revolute" else (-0.5, 0.5)
        if convention == "urdf":  # random origin and axis
            values = dict(xyz=(draw(_length), draw(_length), draw(_length)),
                          rpy=(draw(_angle), draw(_angle), draw(_angle)), axis=draw(_axes()))
        else:
            values = dict(alpha=draw(_angle), a=draw(_length), theta=draw(_angle), d=draw(_length), beta=draw(_angle))
        joints.append(oc.Joint(convention=convention, kind=kind, limits=limits, **values))
    vec = st.tuples(_length, _length, _length)
    rpy = st.tuples(_angle, _angle, _angle)
    frame = st.builds(oc.Frame, _length, _length, _length, _angle, _angle, _angle,
                      xyz=st.just((0.0, 0.0, 0.0)) | vec, rpy=st.just((0.0, 0.0, 0.0)) | rpy)
    base = draw(st.none() | frame)
    tool = draw(st.none() | frame)
    return oc.Robot("random", tuple(joints), base=base, tool=tool)


@settings(max_examples=25, deadline=None)
@given(robot=_robots(), seed=st.integers(0, 2**31), measurement=st.sampled_from(["pose", "position"]))
def test_random_robot_jacobian_matches_finite_differences(robot, seed, measurement):
    rng = np.random.default_rng(seed)
    model = KinematicModel(robot, None, measurement)  # every parameter, redundant ones included
    q = _random_q(robot, 1, rng)[0]
    for p in (robot.nominal, robot.nominal + rng.normal(0, 0.05, robot.nominal.size)):  # urdf errors off zero too
        T = np.array(model.fk(q, p))
        np.testing.assert_allclose(T, ref.fk(robot, q, p), atol=1e-12)
        J = np.array(model.jacobian(q, p))
        J_fd = ref.jacobian_fd(robot, q, p, range(len(p)), measurement)
        np.testing.assert_allclose(J, J_fd, atol=1e-7)


def test_urdf_joint_closed_forms():
    """A urdf joint about z at the origin is rotz(q); a prismatic one moves along its unit axis; the
    perturbation x, y, z, rx, ry, rz acts after the origin and before the motion."""
    rev = oc.Robot("r", (oc.Joint(convention="urdf", axis=(0, 0, 2)),))
    assert rev.joints[0].axis == (0.0, 0.0, 1.0) and rev.parameter_names == ("x1", "y1", "z1", "rx1", "ry1", "rz1")
    model = KinematicModel(rev, None, "pose")
    np.testing.assert_allclose(np.array(model.fk([0.7], rev.nominal)), ref.rotz(0.7), atol=1e-15)
    # rz shifts the joint like an encoder offset; x translates before the rotation
    np.testing.assert_allclose(np.array(model.fk([0.7], [0.1, 0, 0, 0, 0, 0.2])), ref.trans(0.1, 0, 0) @ ref.rotz(0.9),
                               atol=1e-15)
    pri = oc.Robot("p", (oc.Joint(convention="urdf", kind="prismatic", xyz=(0, 0, 0.5), rpy=(0, math.pi / 2, 0),
                                  axis=(3, 0, 4), limits=(0, 1)),))
    T = np.array(KinematicModel(pri, None, "pose").fk([0.25], pri.nominal))
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.5] + ref.roty(math.pi / 2)[:3, :3] @ [0.15, 0, 0.2], atol=1e-15)
    with pytest.raises(oc.OptcalError, match="joint axis must not be zero"):
        oc.Joint(convention="urdf", axis=(0, 0, 0))
    with pytest.raises(oc.OptcalError, match="xyz, rpy and axis belong to convention='urdf' joints"):
        oc.Joint(convention="dh", xyz=(0, 0, 1))
    with pytest.raises(oc.OptcalError, match="urdf joints have no alpha"):
        oc.Joint(convention="urdf", a=0.3)


def test_frame_origin_precedes_the_parameters():
    frame = oc.Frame(x=0.1, rz=0.2, xyz=(1, 2, 3), rpy=(0.3, -0.2, 0.1))
    robot = oc.robot_from_table("f", [(0, 0.1, 0.2, 0)], convention="dh", base=frame)
    T = np.array(KinematicModel(robot, None, "pose").fk([0.0], robot.nominal))
    expected = ref.trans(1, 2, 3) @ ref.rotz(0.1) @ ref.roty(-0.2) @ ref.rotx(0.3) @ ref.trans(0.1, 0, 0) @ ref.rotz(0.2)
    np.testing.assert_allclose(T, expected @ ref.trans(0.2, 0, 0.1), atol=1e-15)
    # after(): the constant transform goes in front of the origin, the parameters stay
    moved = frame.after(ref.trans(0, 0, 1) @ ref.rotx(0.5))
    assert (moved.x, moved.rz) == (0.1, 0.2)
    np.testing.assert_allclose(moved.origin, ref.trans(0, 0, 1) @ ref.rotx(0.5) @ frame.origin, atol=1e-15)


def test_parameter_names_are_stable():
    robot = oc.robot_from_table("x", [(0, 0, 0, 0, 0), (0, 0, 0, 0)] and [(0, 0, 0, 0, 0)],
                                base=oc.Frame(), tool=oc.Frame(z=0.1))
    assert robot.parameter_names == ("alpha1", "a1", "theta1", "d1", "beta1",
                                     "base_x", "base_y", "base_z", "base_rx", "base_ry", "base_rz",
                                     "tool_x", "tool_y", "tool_z", "tool_rx", "tool_ry", "tool_rz")
    dh = oc.robot_from_table("y", [(0, 0.1, 0.2, 0)], convention="dh")
    assert dh.parameter_names == ("theta1", "d1", "a1", "alpha1", "beta1")
    assert dh.nominal.tolist() == [0, 0.1, 0.2, 0, 0]  # a 4-column DH table: Hayati's beta nominal 0
    dh5 = oc.robot_from_table("y", [(0, 0.1, 0.2, 0, 0.01)], convention="dh")
    assert dh5.nominal.tolist() == [0, 0.1, 0.2, 0, 0.01]


def test_rotation_vector_matches_scipy():
    rng = np.random.default_rng(5)
    vecs = Rotation.random(200, random_state=6).as_rotvec()
    # add rotations by nearly pi and exactly pi about random axes
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    vecs = np.vstack([vecs, axes * (math.pi - 1e-7), axes[:5] * math.pi, np.zeros((1, 3))])
    R = Rotation.from_rotvec(vecs).as_matrix()
    got = oc.rotation_vector(R)
    # a rotation by pi has two equal rotation vectors (v and -v): compare the rotations they give
    np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), R, atol=1e-9)
    small = np.linalg.norm(vecs, axis=1) < 3.0
    np.testing.assert_allclose(got[small], vecs[small], atol=1e-12)


def test_pose_error_of_identical_poses_is_zero_and_signed():
    problem = oc.load_problem("paper_4dof")
    q = _random_q(problem.robot, 5, np.random.default_rng(7))
    T = problem.model.fk_batch(q)
    np.testing.assert_allclose(oc.pose_error(T, T), 0, atol=1e-15)
    dR = Rotation.from_rotvec([0, 0, 1e-3]).as_matrix()
    Ta = T.copy()
    Ta[:, :3, :3] = dR @ T[:, :3, :3]
    Ta[:, :3, 3] += [1e-3, 0, 0]
    np.testing.assert_allclose(oc.pose_error(Ta, T), np.tile([1e-3, 0, 0, 0, 0, 1e-3], (5, 1)), atol=1e-15)


def test_origins_follow_the_chain():
    robot = oc.robot_from_table("t", [(0, 0, 0, 0.1, 0), (-math.pi / 2, 0.2, 0, 0, 0), (0, 0.5, 0, 0, 0.1)],
                                base=oc.Frame(z=0.3), tool=oc.Frame(x=0.05))
    model = KinematicModel(robot, None, "pose")
    q = np.array([0.3, -0.7, 1.2])
    P = np.array(model.origins(q, robot.nominal))
    assert P.shape == (3, 5)  # base, three links, tool
    np.testing.assert_allclose(P[:, 0], [0, 0, 0.3], atol=1e-15)
    np.testing.assert_allclose(P[:, -1], ref.fk(robot, q, robot.nominal)[:3, 3], atol=1e-14)


def test_model_nominal_is_read_only(p4):
    with pytest.raises(ValueError, match="read-only"):
        p4.model.nominal[0] = 1.0
    p = p4.model.full_parameters()
    p[0] = 1.0  # a copy is writable and leaves the model alone
    assert p4.model.nominal[0] == 0.0
