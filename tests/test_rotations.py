"""optcal.rotations against closed forms and each other (numpy and CasADi paths)."""

import casadi as ca
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from optcal.rotations import (angular_jacobian, expmap, matrix_to_quaternion, origin_from_matrix, origin_matrix,
                              quaternion_to_matrix, rotation_vector, rotation_vector_sx, rpy_from_matrix, rpy_matrix,
                              vee)


@pytest.fixture(scope="module")
def rotations():
    return Rotation.random(200, random_state=0)


def test_log_and_exp_maps_match_scipy(rotations):
    R = rotations.as_matrix()
    np.testing.assert_allclose(rotation_vector(R), rotations.as_rotvec(), atol=1e-9)
    np.testing.assert_allclose(expmap(rotations.as_rotvec()), R, atol=1e-12)
    near_pi = Rotation.from_rotvec([[np.pi - 1e-9, 0, 0], [0, 0.6 * (np.pi - 1e-7), 0.8 * (np.pi - 1e-7)]])
    np.testing.assert_allclose(rotation_vector(near_pi.as_matrix()), near_pi.as_rotvec(), atol=1e-6)


def test_quaternions_scalar_first_round_trip(rotations):
    q = matrix_to_quaternion(rotations.as_matrix())
    xyzw = rotations.as_quat()  # scipy: scalar last
    ref = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    ref *= np.sign(ref[:, :1])
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(-q), rotations.as_matrix(), atol=1e-12)


def test_rpy_is_fixed_axis_roll_pitch_yaw(rotations):
    R = rotations.as_matrix()
    for k in range(20):
        rpy = rpy_from_matrix(R[k])
        np.testing.assert_allclose(rpy_matrix(rpy), R[k], atol=1e-12)
        np.testing.assert_allclose(rpy_matrix(rpy), Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)
    xyz, rpy = origin_from_matrix(origin_matrix((1.0, -2.0, 0.5), (0.1, np.pi / 2, -0.3)))
    np.testing.assert_allclose(origin_matrix(xyz, rpy), origin_matrix((1.0, -2.0, 0.5), (0.1, np.pi / 2, -0.3)),
                               atol=1e-12)


def test_casadi_and_numpy_paths_agree(rotations):
    A = ca.SX.sym("A", 3, 3)
    f = ca.Function("f", [A], [vee(A), rotation_vector_sx(A)], ["A"], ["v", "w"])
    for R in rotations.as_matrix()[:20]:
        v, w = (np.array(x).ravel() for x in f(R))
        np.testing.assert_allclose(v, vee(R), atol=1e-15)
        np.testing.assert_allclose(w, rotation_vector(R), atol=1e-12)


def test_angular_jacobian_is_the_small_rotation_of_a_perturbation():
    x = ca.SX.sym("x", 3)
    R = ca.SX(Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix())
    Rx = ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, ca.cos(x[0]), -ca.sin(x[0])),
                    ca.horzcat(0, ca.sin(x[0]), ca.cos(x[0])))
    Rz = ca.vertcat(ca.horzcat(ca.cos(x[2]), -ca.sin(x[2]), 0), ca.horzcat(ca.sin(x[2]), ca.cos(x[2]), 0),
                    ca.horzcat(0, 0, 1))
    M = Rx @ R @ Rz * 1.0
    J = ca.Function("J", [x], [angular_jacobian(M, x), M], ["x"], ["J", "M"])
    x0, dx = np.array([0.2, 0.0, -0.4]), np.array([1e-6, 2e-6, -1e-6])
    Ja, M0 = (np.array(v) for v in J(x0))
    M1 = np.array(J(x0 + dx)[1])
    np.testing.assert_allclose(rotation_vector(M1 @ M0.T), Ja @ dx, atol=1e-11)
