"""Independent URDF forward kinematics in plain numpy, and where example-robot-data keeps its URDFs.

Nothing here uses optcal: the XML is read again, and every joint on the chain (fixed ones included)
contributes ``trans(xyz)·Rz(yaw)·Ry(pitch)·Rx(roll)·motion``, motion being the axis-angle rotation
(revolute, continuous) or the translation along the axis (prismatic), as the URDF specification says.
"""

import importlib.metadata
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest


def example_robot_data_dir():
    """The ``robots`` directory of the installed example-robot-data package, or None."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        return None
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith("robots/ur_description/urdf/ur5_robot.urdf"):
            return Path(dist.locate_file(f)).parents[2]
    return None


ERD = example_robot_data_dir()
needs_erd = pytest.mark.skipif(ERD is None, reason="example-robot-data is not installed (pip install -e '.[test]')")


def erd_urdf(relative):
    return ERD / relative


def _vec(text, default):
    return np.array([float(v) for v in text.split()]) if text is not None else np.array(default, dtype=float)


def _rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _axis_angle(k, q):
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(q) * K + (1 - np.cos(q)) * K @ K


def chain(path, base_link, tip_link):
    """The joint elements from base_link to tip_link: (type, origin 4x4, axis), in order."""
    root = ET.parse(path).getroot()
    by_child = {j.find("child").get("link"): j for j in root.findall("joint")}
    out, link = [], tip_link
    while link != base_link:
        j = by_child[link]
        o = j.find("origin")
        T = np.eye(4)
        if o is not None:
            T[:3, :3] = _rpy(*_vec(o.get("rpy"), (0, 0, 0)))
            T[:3, 3] = _vec(o.get("xyz"), (0, 0, 0))
        a = j.find("axis")
        out.append((j.get("type"), T, _vec(a.get("xyz") if a is not None else None, (1, 0, 0))))
        link = j.find("parent").get("link")
    return out[::-1]


def fixed_transform(path, parent, child):
    """The origin of the fixed joint from ``parent`` to ``child``, shape (4, 4)."""
    (jtype, T, _), = chain(path, parent, child)
    assert jtype == "fixed"
    return T


def fk(path, base_link, tip_link, q):
    """Transform of tip_link in base_link at joint values q (one per moving joint, in chain order)."""
    T, k = np.eye(4), 0
    for jtype, origin, axis in chain(path, base_link, tip_link):
        T = T @ origin
        if jtype == "fixed":
            continue
        M = np.eye(4)
        if jtype in ("revolute", "continuous"):
            M[:3, :3] = _axis_angle(axis, q[k])
        elif jtype == "prismatic":
            M[:3, 3] = axis / np.linalg.norm(axis) * q[k]
        else:
            raise ValueError(jtype)
        T = T @ M
        k += 1
    return T
