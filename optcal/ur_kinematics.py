"""Factory kinematics in: the UR driver's kinematics YAML (re-exported by :mod:`optcal.model_export`).

:func:`read_ur_kinematics` reads such a YAML, and ``ProblemSpec(kinematics=FILE)`` (``load_problem("ur5e",
kinematics=FILE)``, ``--kinematics FILE`` on the command line) makes it the nominal model of a UR problem
(:func:`robot_from_ur_kinematics`). The format and its angles: :mod:`optcal.model_export`.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from .errors import OptcalError
from .rotations import origin_from_matrix, origin_matrix
from ._files import read_text
from .problem import Joint, Robot

__all__ = ["UR_JOINTS", "UR_LABELS", "URKinematics", "read_ur_kinematics", "robot_from_ur_kinematics",
           "read_simple_yaml"]


UR_JOINTS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
"""The six transforms of a UR kinematics file, base to wrist 3."""


UR_LABELS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
             "wrist_3_joint")
"""Their joints' names in ``ur_description``."""


_UR_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")


def read_simple_yaml(text, where):
    """A nested mapping from the YAML subset of kinematics files: ``key: value`` and ``key:`` lines.

    Block mappings only, indented by spaces; full-line and trailing `` #`` comments; an optional ``---``;
    scalar values are strings (quotes removed), a ``key:`` without children is None. A tab, a line that is
    not ``key: value``, an indentation that matches no open mapping and a duplicate key are one OptcalError
    line naming ``where`` and the line number.
    """
    root = {}
    stack = [[None, root]]   # [indent of this mapping's keys (None: not seen yet), mapping]
    opened = None            # (indent, mapping, key) of a "key:" line whose children may follow
    for number, raw in enumerate(text.splitlines(), 1):
        body = raw.lstrip(" ")
        if body.startswith("\t") or "\t" in raw[:len(raw) - len(raw.lstrip())]:
            raise OptcalError(f"{where}: line {number}: a tab in the indentation (YAML indents with spaces)")
        if body.startswith("#"):
            continue
        line = re.split(r"\s#", raw, maxsplit=1)[0].rstrip()
        if not line.strip() or line.strip() in ("---", "..."):
            continue
        indent = len(line) - len(line.lstrip(" "))
        match = re.fullmatch(r"([A-Za-z0-9_.-]+|\"[^\"]*\"|'[^']*')[ ]*:(?:[ ]+(.*))?", line.strip())
        if match is None:
            raise OptcalError(f"{where}: line {number}: {line.strip()[:60]!r} is not 'key: value'")
        key, value = match.group(1).strip("'\""), match.group(2)
        if opened is not None:
            if indent > opened[0]:
                stack.append([indent, opened[1][opened[2]]])
            else:
                opened[1][opened[2]] = None
            opened = None
        while len(stack) > 1 and indent < stack[-1][0]:
            stack.pop()
        if stack[-1][0] is None:
            stack[-1][0] = indent
        if indent != stack[-1][0]:
            raise OptcalError(f"{where}: line {number}: the indentation matches no mapping above")
        mapping = stack[-1][1]
        if key in mapping:
            raise OptcalError(f"{where}: line {number}: duplicate key {key!r}")
        if value is None or not value.strip():
            mapping[key] = {}
            opened = (indent, mapping, key)
        else:
            value = value.strip()
            if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
                value = value[1:-1]
            mapping[key] = value
    if opened is not None:
        opened[1][opened[2]] = None
    return root


def _yaml_number(text, what, where):
    if isinstance(text, dict) or text is None:
        raise OptcalError(f"{where}: {what} must be a number, got {'a mapping' if text else 'nothing'}")
    if text.strip().lower().lstrip("+-") in (".nan", ".inf", "nan", "inf", "infinity"):
        raise OptcalError(f"{where}: {what} = {text!r} is not a finite number")
    try:
        value = float(text)
    except ValueError:
        raise OptcalError(f"{where}: {what} = {text[:40]!r} is not a number") from None
    if not math.isfinite(value):
        raise OptcalError(f"{where}: {what} = {text[:40]!r} is not a finite number")
    return value


class URKinematics:
    """A UR kinematics file: ``transforms`` (six (4, 4), :data:`UR_JOINTS` order) and ``hash`` (str or None)."""

    def __init__(self, path, transforms, hash):
        self.path, self.transforms, self.hash = str(path), transforms, hash

    @property
    def origins(self):
        """``((xyz, rpy), ...)`` of the six transforms, as in the file."""
        return tuple(origin_from_matrix(T) for T in self.transforms)


def read_ur_kinematics(path) -> URKinematics:
    """Read a UR kinematics YAML (``ur_calibration``'s output, ``ur_description``'s ``default_kinematics.yaml``).

    Every one of :data:`UR_JOINTS` must be there with the six fields ``x y z roll pitch yaw`` (m, rad),
    finite numbers; ``hash`` is optional. The angles are URDF roll-pitch-yaw, as the description applies
    them (module docstring).
    """
    path = Path(path)
    data = read_simple_yaml(read_text(path, "kinematics"), path)
    kin = data.get("kinematics")
    if not isinstance(kin, dict):
        raise OptcalError(f"{path}: a UR kinematics file needs a 'kinematics:' mapping")
    unknown = [k for k in data if k != "kinematics"] + [k for k in kin if k not in UR_JOINTS + ("hash",)]
    if unknown:
        raise OptcalError(f"{path}: unknown entr{'y' if len(unknown) == 1 else 'ies'} {', '.join(unknown)} "
                          f"(expected kinematics: {', '.join(UR_JOINTS)}, hash)")
    missing = [k for k in UR_JOINTS if k not in kin]
    if missing:
        raise OptcalError(f"{path}: missing joint(s) {', '.join(missing)} under kinematics "
                          f"(expected {', '.join(UR_JOINTS)})")
    transforms = []
    for name in UR_JOINTS:
        entry = kin[name]
        if not isinstance(entry, dict):
            raise OptcalError(f"{path}: kinematics.{name} must be a mapping of {', '.join(_UR_FIELDS)}")
        bad = [k for k in entry if k not in _UR_FIELDS]
        gone = [k for k in _UR_FIELDS if k not in entry]
        if bad or gone:
            raise OptcalError(f"{path}: kinematics.{name}: " + (f"unknown field(s) {', '.join(bad)}" if bad else
                              f"missing field(s) {', '.join(gone)}") + f" (expected {', '.join(_UR_FIELDS)})")
        v = [_yaml_number(entry[k], f"kinematics.{name}.{k}", path) for k in _UR_FIELDS]
        transforms.append(origin_matrix(v[:3], v[3:]))
    h = kin.get("hash")
    if isinstance(h, dict):
        raise OptcalError(f"{path}: kinematics.hash must be a string, got a mapping")
    return URKinematics(path, transforms, h)


def robot_from_ur_kinematics(path, *, name, limits=None, base=None, tool=None):
    """A six-joint :class:`~optcal.Robot` (``urdf`` joints about z) from a UR kinematics file.

    Joint ``j``'s origin is the file's transform ``j`` (``ur_description``'s joint origins), so the
    robot's frames are the description's: DH frame 0 (the controller's ``base``) to ``tool0``.
    """
    kin = read_ur_kinematics(path)
    limits = [(-2 * math.pi, 2 * math.pi)] * 6 if limits is None else limits
    joints = tuple(Joint(convention="urdf", xyz=xyz, rpy=rpy, axis=(0.0, 0.0, 1.0), limits=tuple(lim))
                   for (xyz, rpy), lim in zip(kin.origins, limits))
    return Robot(name=name, joints=joints, base=base, tool=tool, joint_labels=UR_LABELS)
