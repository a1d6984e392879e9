"""Calibrated robot models out, factory kinematics in: URDF, the UR driver's kinematics YAML and JSON.

:func:`export_model` writes a problem's model at a calibrated parameter vector in a form robot software
reads:

- ``urdf``: for a robot read from a URDF file, that file's text with the ``xyz`` and ``rpy`` values of each
  moving chain joint's ``<origin>`` replaced by the calibrated ones and every other byte as it was (links,
  inertials, meshes, limits, other joints, comments, formatting); for a DH or MDH table, a URDF built from
  the calibrated table (one link per joint). Both get the base frame and the tool frame as named fixed joints (below).
- ``ur-yaml``: the six joint transforms of a Universal Robots arm in the kinematics file that the UR ROS
  driver takes (``kinematics_params_file``; ``ur_calibration`` writes the robot's factory one), composed as
  ``ur_description``'s ``ur_macro.xacro`` composes them (below).
- ``json``: a self-describing model: the problem, the convention, every parameter value and each joint's
  constant transforms.

:func:`read_ur_kinematics` reads such a YAML, and ``ProblemSpec(kinematics=FILE)`` (``load_problem("ur5e",
kinematics=FILE)``, ``--kinematics FILE`` on the command line) makes it the nominal model of a UR problem.

The model as exported
---------------------
Every joint ``i`` of a problem's robot is written as ``link_i(q) = pre_i · motion_i(q) · post_i`` with a
motion about (revolute) or along (prismatic) the joint axis (z for DH and MDH) and constant ``pre_i``,
``post_i`` (:func:`model_transforms`):

- DH ``Rz(θ+q)·Tz(d)·Tx(a)·Rx(α)·Ry(β)``: ``pre = Rz(θ)·Tz(d)``, ``post = Tx(a)·Rx(α)·Ry(β)`` (Hayati β
  included; for a prismatic joint q adds to d);
- MDH ``Rx(α)·Tx(a)·Rz(θ+q)·Tz(d)·Ry(β)``: ``pre = Rx(α)·Tx(a)·Rz(θ)·Tz(d)``, ``post = Ry(β)``;
- URDF ``origin·P(x … rz)·motion``: ``pre = origin·P``, ``post = I``.

The end-effector pose is ``base · Π link_i(q_i) · tool``. A URDF joint ``i`` gets the origin
``post_{i-1}·pre_i``; the frame after the last joint is ``post_d · tool``.

Frames in a URDF: the base frame (a laser tracker's frame: the transform from the measurement frame to the
robot's base link) becomes a fixed joint ``optcal_base_joint`` from the base link to a link
``optcal_base`` whose origin is the measurement frame seen from the base link (the inverse), so that the
robot's base link stays the root; the tool frame (flange to tool or reflector) becomes a fixed joint
``optcal_tool_joint`` from the tip link to a link ``optcal_tool``. The calibrated pose is then
``inverse(T_optcal_base)·T_optcal_tool`` in any URDF library.

In the user's own URDF, optcal folds fixed joints before a moving joint into that joint's origin
(:mod:`optcal.urdf`): the calibrated joint is ``F·origin·P`` for the fixed joints' product ``F``. The
correction goes into the moving joint's own origin (``origin·P``); the fixed joints are left as they are,
so ``F·(origin·P)`` is the calibrated transform exactly. Fixed joints after the last moving joint (a
``tool0`` link) are left too: the tool joint hangs below the tip link with ``F_tail⁻¹·tool``.

The UR kinematics file
----------------------
``ur_description`` composes ``base_link →(Rz π) base_link_inertia →[shoulder]·Rz(q1) shoulder_link →
[upper_arm]·Rz(q2) → … →[wrist_3]·Rz(q6) wrist_3_link``, each ``[name]`` a joint ``<origin xyz="x y z"
rpy="roll pitch yaw">``: ``trans(x, y, z)·Rz(yaw)·Ry(pitch)·Rx(roll)``, URDF's fixed-axis angles. The
frame ``base_link_inertia`` is the controller's ``base`` (optcal's DH frame 0) and ``wrist_3_link`` is
``tool0`` (the flange frame, DH frame 6 up to the last ``post``). The file's transforms are therefore
``shoulder = pre_1`` and ``[j] = post_{j-1}·pre_j``; this is ``ur_calibration``'s split too (``θ, d`` in a
joint's own transform, ``a, α`` in the next one's).

What the six transforms cannot hold is not in the file, and the export says so (a comment in the file and
the returned summary): the base frame (the measurement frame to the robot's base: the cell's, not the
robot's) and ``post_6·tool`` (the tool or reflector seen from ``tool0``: set it as the controller's TCP).

``ur_calibration`` computes its angles with Eigen's ``eulerAngles(0, 1, 2)`` (``R = Rx·Ry·Rz``) while the
description applies them as URDF ``rpy`` (``R = Rz·Ry·Rx``); the two agree when at most one angle is
non-zero or the rotations commute (a UR's nominal transforms), and differ to first order in the small
calibration angles otherwise. optcal writes and reads the angles as the description applies them (what ROS
builds from the file).

Refused, each with one line: a parameter vector of another length or not finite, a URDF whose joints no
longer match the problem's chain (edited since, or another file), a ``ur-yaml`` of a robot that is not six
revolute joints about z, a YAML with a missing or unknown joint or field, a number that is missing,
malformed or not finite, a tab, a bad indentation or a duplicate key.
"""

from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path
from xml.sax.saxutils import escape as xml_escape

import numpy as np

from .errors import OptcalError
from .rotations import origin_from_matrix, origin_matrix
from .ur_kinematics import (_UR_FIELDS, UR_JOINTS, UR_LABELS, URKinematics, _yaml_number,  # noqa: F401
                            read_simple_yaml, read_ur_kinematics, robot_from_ur_kinematics)
from ._files import check_output, read_text, to_json, write_outputs
from .columns import read_parameter_file
from .loading import load_problem
from .urdf import _chain, _read

__all__ = ["FORMATS", "UR_JOINTS", "export_model", "model_transforms", "read_ur_kinematics", "ur_kinematics_yaml",
           "robot_from_ur_kinematics", "read_simple_yaml"]

FORMATS = ("urdf", "ur-yaml", "json")
"""The export formats."""


_BASE_LINK, _BASE_JOINT, _TOOL_LINK, _TOOL_JOINT = "optcal_base", "optcal_base_joint", "optcal_tool", "optcal_tool_joint"


# --- transforms (numpy) --------------------------------------------------------------------------------

def _rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def _trans(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _perturbation(v):
    """``trans(x, y, z)·Rx(rx)·Ry(ry)·Rz(rz)`` (as :mod:`optcal.kinematics`)."""
    return _trans(v[0], v[1], v[2]) @ _rot("x", v[3]) @ _rot("y", v[4]) @ _rot("z", v[5])


def _frame_transform(frame, values):
    T = _perturbation(values)
    return frame.origin @ T if frame.has_origin else T


def _full_vector(problem, params):
    p = np.asarray(params, dtype=float)
    n = len(problem.robot.parameter_names)
    if p.shape != (n,):
        raise OptcalError(f"problem {problem.name!r}: expected the full parameter vector of {n} values, "
                          f"got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        name = problem.robot.parameter_names[int(np.flatnonzero(~np.isfinite(p))[0])]
        raise OptcalError(f"problem {problem.name!r}: parameter {name!r} is not finite")
    return p


def model_transforms(problem, params):
    """The constant transforms of a problem's model at the full parameter vector ``params`` (SI).

    Returns
    -------
    dict
        ``base``: (4, 4) or None; ``tool``: (4, 4) or None; ``joints``: one dict per joint with
        ``pre``, ``post`` (4, 4), ``axis`` (3,), ``kind``, ``limits``, ``label``, such that the pose is
        ``base · Π pre_i·motion_i(q_i)·post_i · tool`` (module docstring).
    """
    robot = problem.robot
    p = _full_vector(problem, params)
    names = robot.parameter_names
    value = {n: float(v) for n, v in zip(names, p)}
    joints = []
    for i, (joint, label) in enumerate(zip(robot.joints, robot.labels), 1):
        v = {k: value[f"{k}{i}"] for k in joint.parameter_kinds}
        if joint.convention == "urdf":
            pre = joint.origin @ _perturbation([v[k] for k in ("x", "y", "z", "rx", "ry", "rz")])
            post, axis = np.eye(4), np.array(joint.axis, dtype=float)
        elif joint.convention == "dh":
            pre = _rot("z", v["theta"]) @ _trans(0, 0, v["d"])
            post = _trans(v["a"], 0, 0) @ _rot("x", v["alpha"]) @ _rot("y", v["beta"])
            axis = np.array([0.0, 0.0, 1.0])
        else:  # mdh
            pre = _rot("x", v["alpha"]) @ _trans(v["a"], 0, 0) @ _rot("z", v["theta"]) @ _trans(0, 0, v["d"])
            post, axis = _rot("y", v["beta"]), np.array([0.0, 0.0, 1.0])
        joints.append({"pre": pre, "post": post, "axis": axis, "kind": joint.kind, "limits": joint.limits,
                       "label": label, "convention": joint.convention})
    frames = {}
    for which in ("base", "tool"):
        frame = getattr(robot, which)
        frames[which] = None if frame is None else _frame_transform(
            frame, [value[f"{which}_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])
    return {"base": frames["base"], "tool": frames["tool"], "joints": joints}


def _num(v):
    """A float as the shortest text that reads back to the same double (``-0.0`` as ``0.0``)."""
    v = float(v)
    return repr(v + 0.0) if v != 0 else "0.0"


def _xyz_rpy(T):
    xyz, rpy = origin_from_matrix(T)
    return " ".join(_num(v) for v in xyz), " ".join(_num(v) for v in rpy)


def _origin_dict(T):
    xyz, rpy = origin_from_matrix(T)
    return {"xyz": [float(v) for v in xyz], "rpy": [float(v) for v in rpy]}


# --- URDF -------------------------------------------------------------------------------------------------

def _masked(text):
    """``text`` with every comment, CDATA section and processing instruction blanked (same length)."""
    return re.sub(r"<!--.*?-->|<!\[CDATA\[.*?\]\]>|<\?.*?\?>", lambda m: " " * len(m.group(0)), text, flags=re.S)


def _attr_pattern(name):
    return re.compile(r"(\s" + name + r"\s*=\s*)(\"[^\"]*\"|'[^']*')")


def _replace_origin(text, masked, name, T, where):
    """``text`` with the ``<origin>`` of the joint ``name`` (the one with a ``type``) set to ``T``: only its
    ``xyz`` and ``rpy`` attribute values change (one is added when missing; an origin when there is none)."""
    starts = [m for m in re.finditer(r"<joint\b[^>]*>", masked)
              if re.search(r"\sname\s*=\s*([\"'])" + re.escape(name) + r"\1", m.group(0))
              and re.search(r"\stype\s*=", m.group(0))]
    if len(starts) != 1:
        raise OptcalError(f"{where}: cannot find the element of joint {name!r} in the file's text: cannot map the "
                          "model back to this URDF")
    head = starts[0]
    close = masked.find("</joint>", head.end())
    if head.group(0).endswith("/>") or close < 0:
        close = head.end()
    origin = re.compile(r"<origin\b[^>]*>").search(masked, head.end(), close)
    xyz, rpy = _xyz_rpy(T)
    if origin is None:
        return text[:head.end()] + f'<origin xyz="{xyz}" rpy="{rpy}"/>' + text[head.end():]
    tag = text[origin.start():origin.end()]
    for attr, value in (("xyz", xyz), ("rpy", rpy)):
        pattern = _attr_pattern(attr)
        if pattern.search(tag):
            tag = pattern.sub(lambda m: m.group(1) + m.group(2)[0] + value + m.group(2)[0], tag, count=1)
        else:
            tag = re.sub(r"^<origin\b", f'<origin {attr}="{value}"', tag)
    return text[:origin.start()] + tag + text[origin.end():]


def _fixed_joint(name, parent, child, T, indent="  "):
    xyz, rpy = _xyz_rpy(T)
    return (f'{indent}<joint name="{name}" type="fixed">\n{indent}  <parent link="{parent}"/>\n'
            f'{indent}  <child link="{child}"/>\n{indent}  <origin xyz="{xyz}" rpy="{rpy}"/>\n{indent}</joint>\n')


def _urdf_from_file(problem, tf):
    """The user's URDF with the calibrated origins (module docstring)."""
    robot = problem.robot
    path = robot.source_path
    if not Path(path).is_file():
        raise OptcalError(f"problem {problem.name!r}: its URDF {path} is gone: cannot write the calibrated copy")
    tree = _read(path)
    where = f"{path}"
    links = robot.chain_links
    try:
        _, _, chain = _chain(tree, links[0], links[-1])
    except OptcalError as exc:
        raise OptcalError(f"cannot map the model back to its URDF: {exc}") from None
    moving = [j for j in chain if j.type != "fixed"]
    if [j.name for j in moving] != list(robot.labels) or [links[0]] + [j.child for j in chain] != list(links):
        raise OptcalError(f"{where}: the chain {links[0]} -> {links[-1]} no longer has the problem's joints "
                          f"({', '.join(robot.labels)}): cannot map the model back to this URDF")
    new_origin, pending, k = {}, np.eye(4), 0
    for j in chain:
        T = pending @ origin_matrix(j.xyz, j.rpy)
        if j.type == "fixed":
            pending = T
            continue
        joint = robot.joints[k]
        if not np.allclose(T, joint.origin, rtol=0, atol=1e-12) or not np.allclose(j.axis / np.linalg.norm(j.axis),
                                                                                 joint.axis, atol=1e-12):
            raise OptcalError(f"{where}: joint {j.name!r} is not the problem's (its origin or axis differs): "
                              "cannot map the model back to this URDF")
        if np.array_equal(tf["joints"][k]["pre"], joint.origin):  # no perturbation: the file's text stays
            pending, k = np.eye(4), k + 1
            continue
        # The folded fixed joints F stay: F·(origin·P) is the calibrated F·origin·P.
        new_origin[j.name] = origin_matrix(j.xyz, j.rpy) @ np.linalg.solve(joint.origin, tf["joints"][k]["pre"])
        pending, k = np.eye(4), k + 1
    f_tail = pending
    for name in (_BASE_LINK, _TOOL_LINK):
        if name in tree.children:
            raise OptcalError(f"{where}: already has a link {name!r}: cannot add the calibrated frames")
    for name in (_BASE_JOINT, _TOOL_JOINT):
        if name in tree.joints:
            raise OptcalError(f"{where}: already has a joint {name!r}: cannot add the calibrated frames")

    text = read_text(path, "URDF")
    if text.startswith("\ufeff"):
        text = text[1:]
    for name, T in new_origin.items():  # each replacement keeps the text's length elsewhere: mask again
        text = _replace_origin(text, _masked(text), name, T, where)
    extra = ""
    if tf["base"] is not None:
        extra += f'  <link name="{_BASE_LINK}"/>\n' + _fixed_joint(_BASE_JOINT, links[0], _BASE_LINK,
                                                                   np.linalg.inv(tf["base"]))
    tool = tf["tool"] if tf["tool"] is not None else f_tail
    extra += f'  <link name="{_TOOL_LINK}"/>\n' + _fixed_joint(_TOOL_JOINT, links[-1], _TOOL_LINK,
                                                               np.linalg.solve(f_tail, tool))
    close = _masked(text).rfind("</robot>")
    if close < 0:
        raise OptcalError(f"{where}: no </robot> end tag: cannot add the calibrated frames")
    line_start = text.rfind("\n", 0, close) + 1
    at = line_start if not text[line_start:close].strip() else close
    comment = f"  <!-- calibrated by optcal (problem {_escape(problem.name)}): the chain's joint origins and these frames -->\n"
    return text[:at] + comment + extra + text[at:]


def _escape(text):
    """Text safe inside an XML attribute value in double quotes."""
    return xml_escape(str(text), {'"': "&quot;"})


def _urdf_from_table(problem, tf):
    """A URDF built from the calibrated transforms: one link per joint (module docstring)."""
    robot = problem.robot
    lines = ['<?xml version="1.0"?>', f'<robot name="{_escape(robot.name)}">',
             f"  <!-- calibrated model of problem {_escape(problem.name)}, written by optcal: "
             "link_i(q) = origin_i * motion(q) -->", '  <link name="base_link"/>']
    parent, post = "base_link", np.eye(4)
    labels = robot.labels
    for i, j in enumerate(tf["joints"], 1):
        child = f"link_{i}"
        xyz, rpy = _xyz_rpy(post @ j["pre"])
        lo, hi = j["limits"]
        jtype = "prismatic" if j["kind"] == "prismatic" else "revolute"
        lines += [f'  <link name="{child}"/>', f'  <joint name="{_escape(labels[i - 1])}" type="{jtype}">',
                  f'    <parent link="{parent}"/>', f'    <child link="{child}"/>',
                  f'    <origin xyz="{xyz}" rpy="{rpy}"/>',
                  f'    <axis xyz="{" ".join(_num(v) for v in j["axis"])}"/>',
                  f'    <limit lower="{_num(lo)}" upper="{_num(hi)}" effort="0" velocity="0"/>', "  </joint>"]
        parent, post = child, j["post"]
    text = "\n".join(lines) + "\n"
    if tf["base"] is not None:
        text += f'  <link name="{_BASE_LINK}"/>\n' + _fixed_joint(_BASE_JOINT, "base_link", _BASE_LINK,
                                                                  np.linalg.inv(tf["base"]))
    tool = post if tf["tool"] is None else post @ tf["tool"]
    text += f'  <link name="{_TOOL_LINK}"/>\n' + _fixed_joint(_TOOL_JOINT, parent, _TOOL_LINK, tool)
    return text + "</robot>\n"


def _urdf(problem, tf):
    if problem.robot.source_path is not None and all(j.convention == "urdf" for j in problem.robot.joints):
        return _urdf_from_file(problem, tf)
    return _urdf_from_table(problem, tf)


# --- the UR kinematics YAML ---------------------------------------------------------------------------

def ur_transforms(problem, tf):
    """The six UR transforms (module docstring), and what they cannot hold: ``(six, base, tail)``."""
    robot = problem.robot
    if robot.n_joints != 6 or any(j.kind != "revolute" for j in robot.joints):
        raise OptcalError(f"problem {problem.name!r}: the UR kinematics format is for six revolute joints, "
                          f"this robot has {robot.n_revolute} revolute and {robot.n_prismatic} prismatic")
    for i, j in enumerate(tf["joints"], 1):
        if not np.allclose(j["axis"], (0.0, 0.0, 1.0), atol=1e-12):
            raise OptcalError(f"problem {problem.name!r}: joint {i} ({j['label']}) turns about "
                              f"{tuple(float(v) for v in j['axis'])}, not z: the UR description turns every "
                              "joint about its z axis; export this robot as urdf")
    six, post = [], np.eye(4)
    for j in tf["joints"]:
        six.append(post @ j["pre"])
        post = j["post"]
    tail = post if tf["tool"] is None else post @ tf["tool"]
    return six, tf["base"], tail


def ur_kinematics_yaml(six, *, hash=None, notes=()):
    """The text of a UR kinematics file from six (4, 4) transforms; ``notes`` become comment lines."""
    lines = [f"# {n}" for n in notes] + ["kinematics:"]
    for name, T in zip(UR_JOINTS, six):
        xyz, rpy = origin_from_matrix(T)
        lines.append(f"  {name}:")
        lines += [f"    {k}: {_num(v)}" for k, v in zip(_UR_FIELDS, tuple(xyz) + tuple(rpy))]
    if hash is None:
        digest = hashlib.sha256("\n".join(lines[len(notes):]).encode()).hexdigest()[:16]
        hash = f"optcal_{digest}"
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", str(hash)):
        raise OptcalError(f"kinematics hash {hash!r}: letters, digits, '_', '.' and '-' only")
    lines.append(f"  hash: {hash}")
    return "\n".join(lines) + "\n"


# --- JSON ------------------------------------------------------------------------------------------------

def _json_model(problem, p, tf):
    robot = problem.robot
    names = robot.parameter_names
    joints = []
    post = np.eye(4)
    for j in tf["joints"]:
        joints.append({"label": j["label"], "convention": j["convention"], "kind": j["kind"],
                       "limits": [float(v) for v in j["limits"]], "axis": [float(v) for v in j["axis"]],
                       "pre": _origin_dict(j["pre"]), "post": _origin_dict(j["post"]),
                       "origin": _origin_dict(post @ j["pre"])})
        post = j["post"]
    return {"format": "optcal calibrated model", "version": 1, "problem": problem.name, "robot": robot.name,
            "measurement": problem.measurement,
            "conventions": sorted({j.convention for j in robot.joints}),
            "composition": "T(q) = base * prod_i(origin_i * motion_i(q_i)) * tool, origin_i = post_{i-1} * pre_i, "
                           "tool = post_d * tool frame; transforms are xyz [m] and URDF rpy [rad] "
                           "(trans(xyz) * Rz(yaw) * Ry(pitch) * Rx(roll)); motion: rotation about (revolute) "
                           "or translation along (prismatic) the unit axis",
            "parameters": {n: float(v) for n, v in zip(names, p)},
            "nominal": {n: float(v) for n, v in zip(names, robot.nominal)},
            "declared": list(problem.parameters),
            "joints": joints,
            "frames": {"base": None if tf["base"] is None else _origin_dict(tf["base"]),
                       "tool": _origin_dict(post if tf["tool"] is None else post @ tf["tool"])}}


# --- the entry point ------------------------------------------------------------------------------------

def export_model(problem, params, format="urdf", out=None, *, hash=None):
    """Write (or return) a problem's model at calibrated parameters as URDF, UR kinematics YAML or JSON.

    Parameters
    ----------
    problem : Problem or str
        The problem (or a spec for :func:`optcal.load_problem`).
    params : path or array-like
        A parameter file (``optcal identify --out``, ``{"problem": name, "parameters": {name: value}}``, SI,
        all or some parameters; the ``problem`` key is required) or the full parameter vector, shape (n_all,).
    format : {"urdf", "ur-yaml", "json"}
    out : path, optional
        Where to write (all or nothing, :func:`optcal.io.write_outputs`); None: only return the text.
    hash : str, optional
        ``ur-yaml``: the ``hash`` to write (your robot's, from its factory file, so the driver's check
        passes; the controller keeps its own calibration). Default: a digest of the numbers.

    Returns
    -------
    dict
        ``format``, ``text``, ``path`` (or None), ``problem`` and, for ``ur-yaml``, ``not_in_file``: the base
        and tool transforms the six cannot hold (xyz, rpy).
    """
    if format not in FORMATS:
        raise OptcalError(f"unknown export format {format!r}; expected one of {', '.join(FORMATS)}")
    if not hasattr(problem, "robot"):
        problem = load_problem(problem)
    if out is not None:
        check_output(out, "model")
    if isinstance(params, (str, Path)):
        p = read_parameter_file(params, problem, what="params", require_problem=True)
    else:
        p = _full_vector(problem, params)
    tf = model_transforms(problem, p)
    result = {"format": format, "problem": problem.name, "path": None if out is None else str(out)}
    if format == "urdf":
        text = _urdf(problem, tf)
    elif format == "json":
        text = to_json(_json_model(problem, p, tf))
    else:
        six, base, tail = ur_transforms(problem, tf)
        not_in = {"base": None if base is None else _origin_dict(base), "tool": _origin_dict(tail)}
        notes = [f"UR kinematics of problem {problem.name} at calibrated parameters, written by optcal export-model.",
                 "roll pitch yaw: URDF fixed-axis angles, trans(x y z) * Rz(yaw) * Ry(pitch) * Rx(roll), as",
                 "ur_description's ur_macro.xacro applies them to each joint origin.",
                 "Not in this file (the six transforms cannot hold them):"]
        if base is not None:
            xyz, rpy = _xyz_rpy(base)
            notes.append(f"  base frame (measurement frame to the robot's base): xyz {xyz} rpy {rpy}")
        xyz, rpy = _xyz_rpy(tail)
        notes.append(f"  tool0 to the tool / reflector frame (the controller's TCP): xyz {xyz} rpy {rpy}")
        text = ur_kinematics_yaml(six, hash=hash, notes=notes)
        result["not_in_file"] = not_in
    if out is not None:
        write_outputs({out: text})
    result["text"] = text
    return result
