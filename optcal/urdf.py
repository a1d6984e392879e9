"""Robots from URDF files: the kinematic tree read with ``xml.etree``, no ROS needed.

Only the kinematics is read: each ``<joint>``'s ``<origin xyz rpy>``, ``<axis xyz>``, ``<limit lower
upper>`` and type, and which ``<link>`` elements carry ``<collision>`` geometry. Meshes, inertias,
transmissions and Gazebo tags are ignored.

The serial chain from ``base_link`` to ``tip_link`` becomes a :class:`~optcal.problem.Robot` of
``convention="urdf"`` joints (see :class:`~optcal.problem.Joint`):

- revolute and prismatic joints keep their limits; continuous joints get ``continuous_range``
  (default ``(-π, π)``, read as the full turn ``(-π, π]``);
- fixed joints before a moving joint are folded into that joint's constant origin, and fixed joints
  after the last moving joint into the tool frame's constant origin (so a ``tool0`` or flange link is
  the tool frame);
- every moving joint gets the six error parameters ``x, y, z, rx, ry, rz`` (nominal 0), a small
  perturbation of its origin; the tool frame has six more, and ``base=`` adds a base frame (a laser
  tracker's frame, say) before the base link.

Refused, each with one line naming the file and the element: malformed XML, a root element that is
not ``<robot>``, duplicate link or joint names, a joint without name, type, parent or child, a joint
whose parent or child link does not exist, a link with two parent joints or joints that form a loop,
several root links, an unknown joint type, a floating or planar joint or a mimic joint on the chain, a
base or tip link not in the tree, a base link that is not an ancestor of the tip link, an ambiguous
default tip link, a chain without moving joint, and numbers that are missing, malformed or not finite.
Every ``<limit>`` needs non-negative ``effort`` and ``velocity`` (URDF requires them; they are not used).
Numbers are read as urdfdom (pinocchio's reader) reads them: ASCII decimal (``0.1``, ``-1.5e-3``), so
``0.1_0``, non-ASCII digits, ``inf`` and hexadecimal are refused; so are a ``<!DOCTYPE>`` (DTD, internal
entities), a file over :data:`MAX_URDF_BYTES`, more than :data:`MAX_URDF_ELEMENTS` links or joints, and
nesting deeper than :data:`MAX_URDF_DEPTH`. Reading is linear in the file's size.
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
import xml.parsers.expat as expat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import OptcalError
from ._files import read_text
from .problem import Frame, Joint, Robot
from .rotations import origin_from_matrix, origin_matrix

__all__ = ["robot_from_urdf", "MAX_URDF_BYTES", "MAX_URDF_ELEMENTS", "MAX_URDF_DEPTH"]

_MOVING = ("revolute", "continuous", "prismatic")
_KNOWN = _MOVING + ("fixed", "floating", "planar")


@dataclass(frozen=True)
class _UrdfJoint:
    name: str
    type: str
    parent: str
    child: str
    xyz: tuple
    rpy: tuple
    axis: tuple
    limits: tuple | None
    mimic: bool


@dataclass(frozen=True)
class _UrdfTree:
    path: str
    name: str
    links: tuple               # link names in file order
    collision: frozenset       # links with <collision> geometry
    joints: dict               # joint name -> _UrdfJoint
    parent_joint: dict         # child link -> joint name
    children: dict             # link -> tuple of joint names, file order
    root: str


MAX_URDF_BYTES = 16 * 2**20
"""The largest URDF file read (16 MiB; a robot's URDF with inline geometry is well under 1 MiB)."""

MAX_URDF_ELEMENTS = 10_000
"""The most ``<link>`` and the most ``<joint>`` elements a URDF may have (each count on its own)."""

MAX_URDF_DEPTH = 100
"""The deepest element nesting accepted (URDF itself needs 5; urdfdom's XML parser stops near 500)."""

# A URDF number as urdfdom reads it: ASCII decimal, optional sign and exponent (no "_", no other digits,
# no hexadecimal, inf or nan); vectors are separated by ASCII blanks.
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_BLANKS = " \t\n\r"


def _decimal(text):
    """The float of an ASCII decimal number ``text``, or None."""
    if not isinstance(text, str) or not _NUMBER.fullmatch(text):
        return None
    value = float(text)
    return value if math.isfinite(value) else None


def _numbers(text, count, what, where):
    fields = re.split(r"[ \t\n\r]+", (text or "").strip(_BLANKS)) if (text or "").strip(_BLANKS) else []
    values = tuple(_decimal(v) for v in fields)
    if len(values) != count or any(v is None for v in values):
        raise OptcalError(f"{where}: {what}={text!r} must be {count} finite numbers (ASCII decimal, "
                          f"e.g. 0.1 or -1.5e-3)")
    return values


def _number(text, what, where):
    value = _decimal((text or "").strip(_BLANKS))
    if value is None:
        raise OptcalError(f"{where}: {what}={text!r} is not a number (a finite ASCII decimal, e.g. 0.1 or -1.5e-3)")
    return value


def _parse_joint(element, where_file):
    name = element.get("name")
    if not name:
        raise OptcalError(f"{where_file}: a <joint> has no name")
    where = f"{where_file}: joint {name!r}"
    jtype = element.get("type")
    if jtype is None:
        raise OptcalError(f"{where}: no type")
    if jtype not in _KNOWN:
        raise OptcalError(f"{where}: unknown joint type {jtype!r} (known: {', '.join(_KNOWN)})")
    links = {}
    for tag in ("parent", "child"):
        sub = element.find(tag)
        if sub is None or not sub.get("link"):
            raise OptcalError(f"{where}: no <{tag} link=...>")
        links[tag] = sub.get("link")
    origin = element.find("origin")
    xyz = rpy = (0.0, 0.0, 0.0)
    if origin is not None:
        if origin.get("xyz") is not None:
            xyz = _numbers(origin.get("xyz"), 3, "<origin xyz", where)
        if origin.get("rpy") is not None:
            rpy = _numbers(origin.get("rpy"), 3, "<origin rpy", where)
    axis = (1.0, 0.0, 0.0)
    axis_el = element.find("axis")
    if axis_el is not None and jtype != "fixed":
        axis = _numbers(axis_el.get("xyz"), 3, "<axis xyz", where)
        if math.sqrt(sum(v * v for v in axis)) < 1e-12:
            raise OptcalError(f"{where}: <axis xyz={axis_el.get('xyz')!r}> is the zero vector")
    limits = None
    limit_el = element.find("limit")
    if jtype in ("revolute", "prismatic"):
        if limit_el is None:
            raise OptcalError(f"{where}: a {jtype} joint needs <limit lower=... upper=...>")
        lo = _number(limit_el.get("lower", "0"), "<limit lower", where)
        hi = _number(limit_el.get("upper", "0"), "<limit upper", where)
        if not lo < hi:
            raise OptcalError(f"{where}: <limit lower={lo:g} upper={hi:g}> needs lower < upper")
        limits = (lo, hi)
    if limit_el is not None:  # URDF (and urdfdom) require both on every <limit>, whatever the joint type
        for key in ("effort", "velocity"):
            if limit_el.get(key) is None:
                raise OptcalError(f"{where}: <limit> has no {key}=... (URDF requires effort and velocity)")
            if _number(limit_el.get(key), f"<limit {key}", where) < 0:
                raise OptcalError(f"{where}: <limit {key}={limit_el.get(key)!r}> is negative")
    return _UrdfJoint(name, jtype, links["parent"], links["child"], xyz, rpy, axis, limits,
                      element.find("mimic") is not None)


def _names(names, shown=10):
    """Names for a message: the first ``shown``, then how many more."""
    names = list(names)
    more = f", ... ({len(names) - shown} more)" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more


class _Doctype(Exception):
    pass


class _Prolog(Exception):
    pass


def _no_doctype(text, where):
    """Refuse a document type declaration (URDF has none; its internal entities are not URDF): read the prolog
    only, up to the root element."""
    parser = expat.ParserCreate()

    def doctype(*_):
        raise _Doctype()

    def start(*_):
        raise _Prolog()

    parser.StartDoctypeDeclHandler = doctype
    parser.StartElementHandler = start
    try:
        parser.Parse(text, True)
    except _Doctype:
        raise OptcalError(f"{where}: a <!DOCTYPE> declaration (DTD, entities) is not part of URDF; remove it "
                          f"and write the values out") from None
    except (_Prolog, expat.ExpatError):  # the root element reached; malformed XML is reported by the parse
        pass


def _check_size(root, where):
    """Refuse more than :data:`MAX_URDF_ELEMENTS` links or joints and nesting deeper than :data:`MAX_URDF_DEPTH`."""
    for tag in ("link", "joint"):
        count = sum(1 for _ in root.iterfind(tag))
        if count > MAX_URDF_ELEMENTS:
            raise OptcalError(f"{where}: {count} <{tag}> elements, more than the {MAX_URDF_ELEMENTS} a URDF may have")
    stack = [(root, 1)]
    while stack:
        element, depth = stack.pop()
        if depth > MAX_URDF_DEPTH:
            raise OptcalError(f"{where}: <{element.tag}> is nested {depth} elements deep, deeper than the "
                              f"{MAX_URDF_DEPTH} a URDF may be")
        stack.extend((child, depth + 1) for child in element)


def _read(path) -> _UrdfTree:
    path = Path(path)
    where = str(path)
    try:
        size = os.stat(path).st_size
    except (OSError, ValueError):
        size = 0  # read_text says what is wrong
    if size > MAX_URDF_BYTES:
        raise OptcalError(f"{where} is {size / 2**20:.1f} MiB, larger than the {MAX_URDF_BYTES // 2**20} MiB a URDF "
                          f"file may have")
    text = read_text(path, "URDF")  # UTF-8 text (a directory, binary or unreadable file is one line)
    _no_doctype(text, where)
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise OptcalError(f"{where}: malformed XML: {exc}") from None
    if root.tag != "robot":
        raise OptcalError(f"{where}: no <robot> element (the root element is <{root.tag}>)")
    _check_size(root, where)
    links, seen, collision = [], set(), set()
    for element in root.findall("link"):
        name = element.get("name")
        if not name:
            raise OptcalError(f"{where}: a <link> has no name")
        if name in seen:
            raise OptcalError(f"{where}: link {name!r} is defined twice")
        links.append(name)
        seen.add(name)
        if element.find("collision/geometry") is not None:  # an empty <collision/> holds nothing to check
            collision.add(name)
    if not links:
        raise OptcalError(f"{where}: the <robot> has no <link>")
    known = seen
    joints, parent_joint, children = {}, {}, {name: [] for name in links}
    for element in root.findall("joint"):
        joint = _parse_joint(element, where)
        if joint.name in joints:
            raise OptcalError(f"{where}: joint {joint.name!r} is defined twice")
        for role, link in (("parent", joint.parent), ("child", joint.child)):
            if link not in known:
                raise OptcalError(f"{where}: joint {joint.name!r}: {role} link {link!r} does not exist")
        if joint.child in parent_joint:
            raise OptcalError(f"{where}: link {joint.child!r} has two parent joints ({parent_joint[joint.child]!r}, "
                              f"{joint.name!r}): the URDF has a loop, only trees are supported")
        joints[joint.name] = joint
        parent_joint[joint.child] = joint.name
        children[joint.parent].append(joint.name)
    roots = [name for name in links if name not in parent_joint]
    if not roots:
        raise OptcalError(f"{where}: no root link: the joints form a loop")
    if len(roots) > 1:
        raise OptcalError(f"{where}: several root links ({_names(roots)}): a URDF is one tree")
    reached, stack = {roots[0]}, [roots[0]]
    while stack:
        for jname in children[stack.pop()]:
            child = joints[jname].child
            reached.add(child)
            stack.append(child)
    if len(reached) != len(links):
        loop = [name for name in links if name not in reached]
        raise OptcalError(f"{where}: links {_names(loop)} are not connected to the root {roots[0]!r}: "
                          f"their joints form a loop")
    return _UrdfTree(where, root.get("name") or path.stem, tuple(links), frozenset(collision), joints,
                     parent_joint, {k: tuple(v) for k, v in children.items()}, roots[0])


def _leaves(tree, link):
    out, stack = [], [link]
    while stack:
        current = stack.pop()
        kids = [tree.joints[j].child for j in tree.children[current]]
        if not kids:
            out.append(current)
        stack.extend(reversed(kids))
    return out


def _chain(tree, base_link, tip_link):
    """The joints from ``base_link`` down to ``tip_link``, in order."""
    base_link = tree.root if base_link is None else str(base_link)
    if base_link not in tree.children:
        raise OptcalError(f"{tree.path}: base link {base_link!r} is not in the tree")
    if tip_link is None:
        leaves = _leaves(tree, base_link)
        if len(leaves) != 1:
            raise OptcalError(f"{tree.path}: several leaf links below {base_link!r} ({', '.join(leaves)}): "
                              f"choose the tip link (tip_link=..., or PROBLEM as FILE.urdf:TIP)")
        tip_link = leaves[0]
    tip_link = str(tip_link)
    if tip_link not in tree.children:
        raise OptcalError(f"{tree.path}: tip link {tip_link!r} is not in the tree")
    path, link = [], tip_link
    while link != base_link:
        jname = tree.parent_joint.get(link)
        if jname is None:
            raise OptcalError(f"{tree.path}: base link {base_link!r} is not an ancestor of tip link {tip_link!r}")
        path.append(tree.joints[jname])
        link = tree.joints[jname].parent
    return base_link, tip_link, path[::-1]


def robot_from_urdf(path, base_link=None, tip_link=None, *, name=None, continuous_range=(-math.pi, math.pi),
                    base=None, tool=None) -> Robot:
    """The serial chain of a URDF file as a :class:`~optcal.problem.Robot` (``convention="urdf"`` joints).

    Parameters
    ----------
    path : str or Path
        The URDF file (an expanded URDF, not a xacro file).
    base_link : str, optional
        The link the chain starts from (default: the tree's root link).
    tip_link : str, optional
        The link it ends at (default: the only leaf below ``base_link``; an error when there are
        several).
    name : str, optional
        Robot name (default: the ``<robot name>`` attribute).
    continuous_range : (float, float)
        Range [rad] given to continuous joints (default ``(-π, π)``: one full turn, read as ``(-π, π]``).
    base : Frame, optional
        A base frame before ``base_link`` (for instance the laser tracker's frame); none by default.
    tool : Frame, optional
        A frame after ``tip_link`` (a tool or reflector offset). The tool frame always exists: its
        origin is the fixed transform from the last moving joint's child link to ``tip_link``, followed
        by ``tool``'s own origin.

    Returns
    -------
    Robot
        Joint labels are the URDF names of the moving joints; ``source_path``, ``chain_links`` and
        ``collision_links`` record where the geometry is.
    """
    tree = _read(path)
    base_link, tip_link, chain = _chain(tree, base_link, tip_link)
    joints, labels, pending = [], [], np.eye(4)
    for joint in chain:
        where = f"{tree.path}: joint {joint.name!r}"
        if joint.type in ("floating", "planar"):
            raise OptcalError(f"{where}: {joint.type} joints are not supported on the chain")
        if joint.mimic:
            raise OptcalError(f"{where}: mimic joints are not supported on the chain")
        T = pending @ origin_matrix(joint.xyz, joint.rpy)
        if joint.type == "fixed":
            pending = T
            continue
        if np.array_equal(pending, np.eye(4)):
            xyz, rpy = joint.xyz, joint.rpy
        else:
            xyz, rpy = origin_from_matrix(T)
        limits = continuous_range if joint.type == "continuous" else joint.limits
        kind = "prismatic" if joint.type == "prismatic" else "revolute"
        try:
            joints.append(Joint(convention="urdf", kind=kind, limits=limits, xyz=xyz, rpy=rpy, axis=joint.axis))
        except OptcalError as exc:
            raise OptcalError(f"{where}: {exc}") from None
        labels.append(joint.name)
        pending = np.eye(4)
    if not joints:
        raise OptcalError(f"{tree.path}: no moving joint between {base_link!r} and {tip_link!r}")
    if tool is not None and not isinstance(tool, Frame):
        raise OptcalError(f"tool must be an optcal.Frame or None, got {type(tool).__name__}")
    tool = (tool or Frame())
    if not np.array_equal(pending, np.eye(4)):
        tool = tool.after(pending)
    links = [base_link] + [j.child for j in chain]
    return Robot(name=name or tree.name, joints=tuple(joints), base=base, tool=tool, joint_labels=tuple(labels),
                 source_path=str(Path(tree.path).resolve()), chain_links=tuple(links),
                 collision_links=tuple(link for link in links if link in tree.collision))
