"""An independent plain-numpy implementation of the kinematics, for checking the CasADi model.

Nothing here imports optcal's kinematics: transforms are written out again from the conventions in
README.md ("Conventions"), and Jacobians are central finite differences.
"""

import numpy as np


def rotx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def roty(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def rotz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def trans(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def rpy(r, p, y):
    """URDF roll-pitch-yaw: Rz(y)·Ry(p)·Rx(r)."""
    return rotz(y) @ roty(p) @ rotx(r)


def axis_angle(k, q):
    """Rotation by q about the unit axis k, from scipy-free first principles: exp of the skew matrix."""
    k = np.asarray(k, dtype=float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(q) * K + (1 - np.cos(q)) * K @ K
    return T


def _frame(frame, v):
    T = trans(*frame.xyz) @ rpy(*frame.rpy)
    return T @ trans(*v[:3]) @ rotx(v[3]) @ roty(v[4]) @ rotz(v[5])


def fk(robot, q, p):
    """End-effector transform from the full parameter vector p (robot.parameter_names order)."""
    values = dict(zip(robot.parameter_names, p))
    T = np.eye(4)
    if robot.base is not None:
        T = _frame(robot.base, [values[f"base_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])
    for i, joint in enumerate(robot.joints, 1):
        v = {k: values[f"{k}{i}"] for k in joint.parameter_kinds}
        if joint.convention == "urdf":
            k = np.asarray(joint.axis)
            motion = axis_angle(k, q[i - 1]) if joint.kind == "revolute" else trans(*(k * q[i - 1]))
            A = (trans(*joint.xyz) @ rpy(*joint.rpy) @ trans(v["x"], v["y"], v["z"]) @ rotx(v["rx"])
                 @ roty(v["ry"]) @ rotz(v["rz"]) @ motion)
            T = T @ A
            continue
        theta, d = v["theta"], v["d"]
        if joint.kind == "revolute":
            theta += q[i - 1]
        else:
            d += q[i - 1]
        if joint.convention == "mdh":
            A = rotx(v["alpha"]) @ trans(v["a"], 0, 0) @ rotz(theta) @ trans(0, 0, d) @ roty(v["beta"])
        else:
            A = rotz(theta) @ trans(0, 0, d) @ trans(v["a"], 0, 0) @ rotx(v["alpha"]) @ roty(v["beta"])
        T = T @ A
    if robot.tool is not None:
        T = T @ _frame(robot.tool, [values[f"tool_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])
    return T


def _log_small(R):
    """Rotation vector of a rotation close to the identity (exact log map)."""
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(w)
    angle = np.arctan2(s, (np.trace(R) - 1) / 2)
    return w if s < 1e-15 else w * angle / s


def jacobian_fd(robot, q, p, index, measurement="pose", h=1e-6):
    """Identification Jacobian by central differences: position rows, then rotation-vector rows."""
    cols = []
    for k in index:
        dp = np.zeros_like(p)
        dp[k] = h
        Tp, Tm = fk(robot, q, p + dp), fk(robot, q, p - dp)
        col = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        if measurement == "pose":
            col = np.concatenate([col, _log_small(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h)])
        cols.append(col)
    return np.array(cols).T


# The paper's Table 5 (its proposed 4-DOF design), joint angles in degrees.
TABLE5_DEG = [[143.4, 68, -122, 90], [96, -60, 169.5, -36], [-105, 150, 30, -30], [40, 90, 178, 70],
              [134.4, 180, -60, 180], [90, -60, 70, -144], [148.5, 152, 170, 180], [-92, -40, 165, 0],
              [-90, 180, 180, 180], [148.5, 0, -158, 30]]


def criterion_value(name, M, W=None):
    """A design criterion's score of M by direct m×m computation (the brute-force reference for the rank-q
    updates): O3 = λmin, D = log det, A = −tr M⁻¹, V = −tr(W M⁻¹); −inf where M is not positive definite."""
    M = 0.5 * (M + M.T)
    if name == "O3":
        return np.linalg.eigvalsh(M)[0]
    sign, ld = np.linalg.slogdet(M)
    if name == "D":
        return ld if sign > 0 else -np.inf
    if np.linalg.eigvalsh(M)[0] <= 0:
        return -np.inf
    Minv = np.linalg.inv(M)
    return -np.trace(Minv) if name == "A" else -np.trace(W @ Minv)
