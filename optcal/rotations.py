"""Rotations, in one place: the vee map, rotation vectors (log map), the exp map, unit quaternions,
URDF roll-pitch-yaw angles and pose errors.

Conventions (used everywhere in optcal):

- A rotation matrix R takes coordinates in the rotated frame to the reference (base) frame.
- The *vee* of a 3×3 matrix A is ``½ (A21 − A12, A02 − A20, A10 − A01)``: the axial vector of A's skew part.
  For a small rotation ``R_a = exp([w]×)·R_b`` it gives ``w`` to first order from ``R_a·R_bᵀ``, and the
  identification Jacobian's rotation rows are ``vee(∂R/∂p_k · Rᵀ)`` (:func:`angular_jacobian`).
- The rotation vector (axis · angle, angle in [0, π]) is the log map; :func:`expmap` is its inverse.
- Quaternions are unit, scalar first (``qw, qx, qy, qz``), Hamilton; ``q`` and ``−q`` are one rotation.
- URDF ``rpy`` = (roll, pitch, yaw) about fixed axes: ``R = Rz(yaw)·Ry(pitch)·Rx(roll)``.

Functions work on numpy arrays; those ending in ``_sx`` (and :func:`vee`, :func:`angular_jacobian` given
CasADi matrices) build CasADi expressions.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["vee", "angular_jacobian", "rotation_vector", "rotation_vector_sx", "expmap", "quaternion_to_matrix",
           "matrix_to_quaternion", "rpy_matrix", "rpy_from_matrix", "origin_matrix", "origin_from_matrix",
           "pose_error"]


def vee(A):
    """The axial vector of the skew part of A: ``½ (A21 − A12, A02 − A20, A10 − A01)``.

    ``A`` is a numpy array of shape (..., 3, 3) (result (..., 3)) or a CasADi 3×3 matrix (result 3×1).
    """
    if type(A).__module__.startswith("casadi"):  # CasADi is imported only where its expressions are built
        import casadi as ca

        return 0.5 * ca.vertcat(A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1])
    A = np.asarray(A, dtype=float)
    return 0.5 * np.stack([A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]], -1)


def angular_jacobian(R, x):
    """Rotation rows of a Jacobian: column k is ``vee(∂R/∂x_k · Rᵀ)``, shape 3 × len(x) (CasADi).

    For a change dx the rotation changes as ``R(x + dx) ≈ exp([J dx]×)·R(x)`` (a small rotation in the
    reference frame).
    """
    import casadi as ca

    dR = ca.jacobian(ca.vec(R), x)
    return ca.horzcat(*[vee(ca.reshape(dR[:, k], 3, 3) @ R.T) for k in range(x.numel())])


def rotation_vector(R):
    """Rotation vector (axis · angle, angle in [0, π]) of rotation matrices, shape (..., 3, 3) -> (..., 3)."""
    R = np.asarray(R, dtype=float)
    w = vee(R)
    s = np.linalg.norm(w, axis=-1)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arctan2(s, c)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 1.0 + s**2 / 6.0)
    out = w * scale[..., None]
    # Near π the skew part vanishes: take the axis from the symmetric part.
    near_pi = (c < -0.999) & (angle > 3.0)
    if np.any(near_pi):
        Rp = R[near_pi]
        B = (Rp + np.swapaxes(Rp, -1, -2)) / 2.0 - np.eye(3) * ((np.trace(Rp, axis1=-2, axis2=-1) - 1) / 2)[:, None, None]
        for k, (Bk, wk, ak) in enumerate(zip(B, w[near_pi], angle[near_pi])):
            col = Bk[np.argmax(np.diag(Bk))]
            axis = col / np.linalg.norm(col)
            if axis @ wk < 0:
                axis = -axis
            idx = np.flatnonzero(near_pi.ravel())[k]
            out.reshape(-1, 3)[idx] = axis * ak
    return out



def rotation_vector_sx(A):
    """Rotation vector of a 3×3 SX rotation matrix (valid for angles below ≈ 170°)."""
    import casadi as ca

    w = vee(A)
    s = ca.norm_2(w)
    c = 0.5 * (A[0, 0] + A[1, 1] + A[2, 2] - 1.0)
    angle = ca.atan2(s, c)
    scale = ca.if_else(s > 1e-12, angle / ca.fmax(s, 1e-12), 1.0 + s**2 / 6.0)
    return w * scale



def expmap(w):
    """Rotation matrices from rotation vectors (Rodrigues), shape (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    with np.errstate(invalid="ignore", divide="ignore"):
        small = theta < 1e-8
        a = np.where(small, 1.0 - theta**2 / 6, np.sin(theta) / np.where(small, 1.0, theta))
        b = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(theta)) / np.where(small, 1.0, theta) ** 2)
    return np.eye(3) + a * K + b * (K @ K)



def quaternion_to_matrix(quat):
    """Rotation matrices from unit quaternions ``(qw, qx, qy, qz)`` (scalar first), shape (..., 4) -> (..., 3, 3).

    ``q`` and ``−q`` give the same matrix. The input is normalised; check the norm before if needed.
    """
    quat = np.asarray(quat, dtype=float)
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(quat, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)



def matrix_to_quaternion(R):
    """Unit quaternions ``(qw, qx, qy, qz)`` with ``qw ≥ 0`` from rotation matrices, shape (..., 3, 3) -> (..., 4).

    Shepperd's method (numerically safe for every rotation, including 180°).
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    out = np.empty((R.shape[0], 4))
    tr = np.trace(R, axis1=-2, axis2=-1)
    diag = np.diagonal(R, axis1=-2, axis2=-1)
    choice = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    for k, (Rk, c) in enumerate(zip(R, choice)):
        if c == 0:
            s = 2.0 * math.sqrt(max(1.0 + tr[k], 0.0))
            q = [s / 4, (Rk[2, 1] - Rk[1, 2]) / s, (Rk[0, 2] - Rk[2, 0]) / s, (Rk[1, 0] - Rk[0, 1]) / s]
        else:
            i = c - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * math.sqrt(max(1.0 + Rk[i, i] - Rk[j, j] - Rk[l, l], 0.0))
            q = [0.0] * 4
            q[0] = (Rk[l, j] - Rk[j, l]) / s
            q[1 + i] = s / 4
            q[1 + j] = (Rk[j, i] + Rk[i, j]) / s
            q[1 + l] = (Rk[l, i] + Rk[i, l]) / s
        q = np.array(q)
        out[k] = q if q[0] >= 0 else -q
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.reshape(shape + (4,))



def rpy_matrix(rpy):
    """Rotation matrix of URDF roll-pitch-yaw angles: ``Rz(yaw)·Ry(pitch)·Rx(roll)``, shape (3, 3)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])



def rpy_from_matrix(R):
    """URDF roll-pitch-yaw angles of a rotation matrix (inverse of :func:`rpy_matrix`), [rad].

    The yaw is taken first, then roll and pitch from ``Rz(-yaw)·R = Ry(pitch)·Rx(roll)``, whose
    entries are O(1) even at pitch ±90°, so that ``rpy_matrix(rpy_from_matrix(R))`` reproduces ``R``
    to rounding error everywhere (independent ``atan2`` of the three angles loses ~1e-5 near ±90°).
    """
    R = np.asarray(R, dtype=float)
    yaw = math.atan2(R[1, 0], R[0, 0]) if abs(R[1, 0]) + abs(R[0, 0]) > 0 else 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    M = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    pitch = math.atan2(-M[2, 0], M[0, 0])
    roll = math.atan2(-M[1, 2], M[1, 1])
    return (roll, pitch, yaw)



def origin_matrix(xyz, rpy):
    """Homogeneous transform of a URDF ``<origin xyz rpy>``: ``trans(xyz)·Rz(yaw)·Ry(pitch)·Rx(roll)``, (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(rpy)
    T[:3, 3] = xyz
    return T



def origin_from_matrix(T):
    """``(xyz, rpy)`` of a homogeneous transform (rigid, shape (4, 4))."""
    T = np.asarray(T, dtype=float)
    return tuple(float(v) for v in T[:3, 3]), tuple(float(v) for v in rpy_from_matrix(T[:3, :3]))



def pose_error(T_a, T_b):
    """Pose error of ``T_a`` relative to ``T_b``: position difference [m] and rotation vector of ``R_a R_bᵀ``.

    Shapes (..., 4, 4) -> (..., 6).
    """
    T_a, T_b = np.asarray(T_a, dtype=float), np.asarray(T_b, dtype=float)
    dp = T_a[..., :3, 3] - T_b[..., :3, 3]
    dr = rotation_vector(T_a[..., :3, :3] @ np.swapaxes(T_b[..., :3, :3], -1, -2))
    return np.concatenate([dp, dr], axis=-1)

