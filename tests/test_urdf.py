"""URDF robots: forward kinematics against an independent numpy URDF implementation, the parser's
folding of fixed joints, the Jacobian against finite differences, and every refused input."""

import math

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.kinematics import KinematicModel
from optcal.rotations import rpy_from_matrix, rpy_matrix

import reference as ref
import urdf_reference as uref
from urdf_reference import needs_erd

UR5 = ("ur_description/urdf/ur5_robot.urdf", "base_link", "tool0")
PANDA = ("panda_description/urdf/panda.urdf", "panda_link0", "panda_link8")


def model_fk(robot, q, p=None):
    """FK of the CasADi model (interpreted, no compiling) at configurations q (n, d): shape (n, 4, 4)."""
    model = KinematicModel(robot, robot.parameter_names[:1], "pose")
    q = np.atleast_2d(q)
    T = np.array(model.fk.map(len(q))(q.T, robot.nominal if p is None else p))
    return T.reshape(4, len(q), 4).transpose(1, 0, 2)


def random_q(robot, n, seed):
    lims = robot.limits
    return np.random.default_rng(seed).uniform(lims[:, 0], lims[:, 1], (n, robot.n_joints))


@needs_erd
@pytest.mark.parametrize("which", [UR5, PANDA], ids=["ur5", "panda"])
def test_fk_matches_independent_urdf_reference(which):
    relative, base, tip = which
    path = uref.erd_urdf(relative)
    robot = oc.robot_from_urdf(path, base, tip)
    q = random_q(robot, 50, 1)
    T = model_fk(robot, q)
    for k in range(len(q)):
        np.testing.assert_allclose(T[k], uref.fk(path, base, tip, q[k]), atol=1e-12)


@needs_erd
def test_ur5_and_panda_chains_as_read():
    ur5 = oc.robot_from_urdf(uref.erd_urdf(UR5[0]), "base_link", "tool0")
    assert ur5.name == "ur5" and ur5.n_joints == 6
    assert ur5.joint_labels == ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
                                "wrist_2_joint", "wrist_3_joint")
    assert ur5.joint_names == ("q1", "q2", "q3", "q4", "q5", "q6")  # CSV columns stay q1 ... qd
    assert ur5.chain_links[0] == "base_link" and ur5.chain_links[-1] == "tool0"
    assert "wrist_3_link" in ur5.collision_links and "tool0" not in ur5.collision_links
    np.testing.assert_allclose(ur5.limits[2], [-math.pi, math.pi], atol=1e-10)  # elbow +-pi in the file
    np.testing.assert_allclose(ur5.limits[0], [-2 * math.pi, 2 * math.pi], atol=1e-10)
    # the fixed wrist_3_link -> tool0 joint became the tool frame's origin
    np.testing.assert_allclose(ur5.tool.origin, uref.fixed_transform(uref.erd_urdf(UR5[0]), "wrist_3_link", "tool0"),
                               atol=1e-15)
    assert ur5.base is None and ur5.source_path.endswith("ur5_robot.urdf")
    # the Panda URDF has a mimic finger joint: off the arm chain it is no obstacle
    panda = oc.robot_from_urdf(uref.erd_urdf(PANDA[0]), "panda_link0", "panda_link8")
    assert panda.n_joints == 7 and panda.tool.xyz == (0.0, 0.0, 0.107)
    np.testing.assert_allclose(panda.limits[3], [-3.0718, -0.0698])
    with pytest.raises(oc.OptcalError, match="panda_finger_joint2': mimic joints are not supported"):
        oc.robot_from_urdf(uref.erd_urdf(PANDA[0]), "panda_link0", "panda_rightfinger")


@needs_erd
def test_vendored_ur5_urdf_is_the_unmodified_upstream_file():
    vendored = oc.io._REPO_PROBLEMS / "urdf" / "ur5.urdf"
    assert vendored.read_bytes() == uref.erd_urdf(UR5[0]).read_bytes()


@needs_erd
def test_perturbed_fk_and_jacobian_against_numpy_and_finite_differences():
    robot = oc.robot_from_urdf(uref.erd_urdf(UR5[0]), "base_link", "tool0", base=oc.Frame(xyz=(1, 2, 0.5), rpy=(0.1, 0, 3)),
                               tool=oc.Frame(z=0.05, x=0.02))
    rng = np.random.default_rng(3)
    p = robot.nominal + rng.normal(0, 0.01, robot.nominal.size)
    q = random_q(robot, 5, 4)
    T = model_fk(robot, q, p)
    for measurement in ("pose", "position"):
        model = KinematicModel(robot, None, measurement)
        for k in range(len(q)):
            np.testing.assert_allclose(T[k], ref.fk(robot, q[k], p), atol=1e-12)
            J = np.array(model.jacobian(q[k], p))
            np.testing.assert_allclose(J, ref.jacobian_fd(robot, q[k], p, range(len(p)), measurement), atol=1e-7)


def _urdf(joints, links=None, name="r"):
    """A URDF text: ``joints`` = [(name, type, parent, child, extra xml)], links default to those named."""
    if links is None:
        links = []
        for _, _, parent, child, _ in joints:
            links += [x for x in (parent, child) if x not in links]
    body = "".join(f'  <link name="{n}"><collision/></link>\n' for n in links)
    for jname, jtype, parent, child, extra in joints:
        body += (f'  <joint name="{jname}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>'
                 f'{extra}</joint>\n')
    return f'<?xml version="1.0"?>\n<robot name="{name}">\n{body}</robot>\n'


LIM = '<limit lower="-1.5" upper="2.0" effort="1" velocity="1"/>'


def test_fixed_joints_fold_into_the_next_origin_and_the_tool(tmp_path):
    path = tmp_path / "folded.urdf"
    path.write_text(_urdf([
        ("mount", "fixed", "world", "base", '<origin xyz="0.1 0 0.2" rpy="0 0.3 0"/>'),
        ("j1", "revolute", "base", "l1", f'<origin xyz="0 0 0.3" rpy="0.2 -0.1 0.5"/><axis xyz="0 0 1"/>{LIM}'),
        ("bracket", "fixed", "l1", "l1b", '<origin xyz="0.05 0.02 0" rpy="1.5707963267948966 0 0"/>'),
        ("bracket2", "fixed", "l1b", "l1c", '<origin xyz="0 0.1 0" rpy="0 1.5707963267948966 0.2"/>'),
        ("j2", "continuous", "l1c", "l2", '<origin xyz="0.4 0 0" rpy="0 0 0"/><axis xyz="0 0.6 0.8"/>'),
        ("j3", "prismatic", "l2", "l3", '<origin xyz="0 0 0.1"/><axis xyz="1 1 0"/>'
                                        '<limit lower="0" upper="0.3" effort="1" velocity="1"/>'),
        ("flange", "fixed", "l3", "l4", '<origin xyz="0 0 0.07" rpy="0 0 1"/>'),
        ("tcp", "fixed", "l4", "tip", '<origin xyz="0.01 0 0.02" rpy="0.3 0 0"/>'),
    ]))
    robot = oc.robot_from_urdf(path)  # root world, single leaf tip
    assert robot.n_joints == 3 and robot.joint_labels == ("j1", "j2", "j3")
    assert [j.kind for j in robot.joints] == ["revolute", "revolute", "prismatic"]
    assert robot.joints[1].limits == (-math.pi, math.pi)  # continuous: the documented default range
    np.testing.assert_allclose(robot.joints[1].axis, [0, 0.6, 0.8])
    np.testing.assert_allclose(robot.joints[2].axis, [2**-0.5, 2**-0.5, 0])
    assert robot.chain_links == ("world", "base", "l1", "l1b", "l1c", "l2", "l3", "l4", "tip")
    q = random_q(robot, 20, 7)
    T = model_fk(robot, q)
    for k in range(len(q)):
        np.testing.assert_allclose(T[k], uref.fk(path, "world", "tip", q[k]), atol=1e-12)
    wide = oc.robot_from_urdf(path, continuous_range=(-2 * math.pi, 2 * math.pi))
    assert wide.joints[1].limits == (-2 * math.pi, 2 * math.pi)
    # a sub-chain, and an extra tool frame after the tip
    sub = oc.robot_from_urdf(path, "l1b", "l3", tool=oc.Frame(xyz=(0, 0, 0.2)))
    assert sub.n_joints == 2
    Ts = model_fk(sub, q[:, 1:])
    for k in range(len(q)):
        np.testing.assert_allclose(Ts[k], uref.fk(path, "l1b", "l3", q[k, 1:]) @ ref.trans(0, 0, 0.2), atol=1e-12)


def test_rpy_round_trip_at_and_near_gimbal_lock():
    rng = np.random.default_rng(0)
    angles = [rng.uniform(-math.pi, math.pi, 3) for _ in range(200)]
    for pitch in (math.pi / 2, -math.pi / 2, 1.57079632679, math.pi / 2 - 1e-7, -math.pi / 2 + 1e-9):
        angles += [np.array([rng.uniform(-3, 3), pitch, rng.uniform(-3, 3)]) for _ in range(20)]
    for rpy in angles:
        R = ref.rpy(*rpy)[:3, :3]
        np.testing.assert_allclose(rpy_matrix(rpy), R, atol=1e-15)
        np.testing.assert_allclose(rpy_matrix(rpy_from_matrix(R)), R, atol=2e-15)


BAD = {
    "malformed": ('<robot name="r"><link name="a"></robot>', r"malformed XML: mismatched tag: line 1"),
    "no_robot": ('<model name="r"><link name="a"/></model>', r"no <robot> element"),
    "loop": (_urdf([("j1", "revolute", "a", "b", LIM), ("j2", "revolute", "b", "c", LIM),
                    ("j3", "revolute", "a", "c", LIM)]), r"link 'c' has two parent joints \('j2', 'j3'\)"),
    "cycle": (_urdf([("j0", "revolute", "r", "x", LIM), ("j1", "revolute", "a", "b", LIM),
                     ("j2", "revolute", "b", "a", LIM)]), r"links a, b are not connected to the root 'r'"),
    "missing_parent": (_urdf([("j1", "revolute", "ghost", "b", LIM)], links=["a", "b"]),
                       r"joint 'j1': parent link 'ghost' does not exist"),
    "missing_child": (_urdf([("j1", "revolute", "a", "ghost", LIM)], links=["a", "b"]),
                      r"joint 'j1': child link 'ghost' does not exist"),
    "two_roots": (_urdf([("j1", "revolute", "a", "b", LIM), ("j2", "revolute", "c", "d", LIM)]),
                  r"several root links \(a, c\)"),
    "unknown_type": (_urdf([("j1", "spherical", "a", "b", LIM)]), r"joint 'j1': unknown joint type 'spherical'"),
    "floating": (_urdf([("j1", "floating", "a", "b", ""), ("j2", "revolute", "b", "c", LIM)]),
                 r"joint 'j1': floating joints are not supported"),
    "planar": (_urdf([("j1", "planar", "a", "b", "")]), r"joint 'j1': planar joints are not supported"),
    "mimic": (_urdf([("j1", "revolute", "a", "b", LIM), ("j2", "revolute", "b", "c", LIM + '<mimic joint="j1"/>')]),
              r"joint 'j2': mimic joints are not supported"),
    "bad_xyz": (_urdf([("j1", "revolute", "a", "b", '<origin xyz="0 zero 0"/>' + LIM)]),
                r"joint 'j1': <origin xyz='0 zero 0' must be 3 finite numbers"),
    "short_rpy": (_urdf([("j1", "revolute", "a", "b", '<origin rpy="0 1"/>' + LIM)]),
                  r"joint 'j1': <origin rpy='0 1' must be 3 finite numbers"),
    "nan_axis": (_urdf([("j1", "revolute", "a", "b", '<axis xyz="0 nan 1"/>' + LIM)]),
                 r"joint 'j1': <axis xyz='0 nan 1' must be 3 finite numbers"),
    "zero_axis": (_urdf([("j1", "revolute", "a", "b", '<axis xyz="0 0 0"/>' + LIM)]), r"is the zero vector"),
    "bad_limit": (_urdf([("j1", "revolute", "a", "b", '<limit lower="-1" upper="one" effort="1" velocity="1"/>')]),
                  r"joint 'j1': <limit upper='one' is not a number"),
    "no_limit": (_urdf([("j1", "prismatic", "a", "b", "")]), r"joint 'j1': a prismatic joint needs <limit"),
    "empty_range": (_urdf([("j1", "revolute", "a", "b", '<limit lower="1" upper="1"/>')]), r"needs lower < upper"),
    "no_moving": (_urdf([("j1", "fixed", "a", "b", "")]), r"no moving joint between 'a' and 'b'"),
    "duplicate_link": (_urdf([("j1", "revolute", "a", "b", LIM)], links=["a", "b", "a"]), r"link 'a' is defined twice"),
    "no_parent_tag": ('<robot name="r"><link name="a"/><link name="b"/>'
                      '<joint name="j1" type="revolute"><child link="b"/></joint></robot>',
                      r"joint 'j1': no <parent link=...>"),
    # what urdfdom (pinocchio) refuses is refused here too: numbers are ASCII decimal, no DTD, bounded nesting
    "underscore": (_urdf([("j1", "revolute", "a", "b", '<origin xyz="0.1_0 0 0"/>' + LIM)]),
                   r"joint 'j1': <origin xyz='0.1_0 0 0' must be 3 finite numbers \(ASCII decimal"),
    "arabic_digits": (_urdf([("j1", "revolute", "a", "b", '<origin xyz="\u0660.\u0661 0 0"/>' + LIM)]),
                      r"must be 3 finite numbers \(ASCII decimal"),
    "inf_limit": (_urdf([("j1", "revolute", "a", "b", '<limit lower="-1" upper="inf"/>')]),
                  r"<limit upper='inf' is not a number \(a finite ASCII decimal"),
    "hex_limit": (_urdf([("j1", "revolute", "a", "b", '<limit lower="-1" upper="0x1p0"/>')]), r"is not a number"),
    "entity": ('<?xml version="1.0"?>\n<!DOCTYPE robot [<!ENTITY L "0.1">]>\n'
               + _urdf([("j1", "revolute", "a", "b", '<origin xyz="&L; 0 0"/>' + LIM)]).split("\n", 1)[1],
               r"a <!DOCTYPE> declaration \(DTD, entities\) is not part of URDF"),
    "deep": (_urdf([("j1", "revolute", "a", "b", LIM + "<x>" * 120 + "</x>" * 120)]),
             r"<x> is nested 101 elements deep, deeper than the 100 a URDF may be"),
    "no_effort": (_urdf([("j1", "revolute", "a", "b", '<limit lower="-1" upper="1" velocity="1"/>')]),
                  r"joint 'j1': <limit> has no effort=... \(URDF requires effort and velocity\)"),
    "no_velocity_fixed": (_urdf([("j0", "fixed", "a", "b", '<limit effort="1"/>'), ("j1", "revolute", "b", "c", LIM)]),
                          r"joint 'j0': <limit> has no velocity=..."),
    "negative_effort": (_urdf([("j1", "revolute", "a", "b", '<limit lower="-1" upper="1" effort="-1" velocity="1"/>')]),
                        r"joint 'j1': <limit effort='-1'> is negative"),
    "ambiguous_tip": (_urdf([("j1", "revolute", "a", "b", LIM), ("j2", "revolute", "a", "c", LIM)]),
                      r"several leaf links below 'a' \(b, c\): choose the tip link"),
}


def _write(tmp_path, kind):
    text, _ = BAD[kind]
    path = tmp_path / f"bad_{kind}.urdf"
    path.write_text(text)
    return path


@pytest.mark.parametrize("kind", sorted(BAD))
def test_bad_urdf_is_refused_with_one_line(tmp_path, kind):
    path = _write(tmp_path, kind)
    with pytest.raises(oc.OptcalError, match=BAD[kind][1]) as exc:
        oc.robot_from_urdf(path)
    message = str(exc.value)
    assert "\n" not in message and str(path) in message


@pytest.mark.parametrize("kind", ["malformed", "loop", "missing_parent", "two_roots", "unknown_type", "mimic"])
@pytest.mark.parametrize("command", ["info", "identifiability"])
def test_bad_urdf_on_the_command_line(tmp_path, capsys, kind, command):
    path = _write(tmp_path, kind)
    before = sorted(tmp_path.iterdir())
    assert main([command, str(path)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert err.startswith(f"optcal {command}: error: ") and str(path) in err
    assert sorted(tmp_path.iterdir()) == before  # nothing written


def test_base_and_tip_errors(tmp_path, capsys):
    path = tmp_path / "arm.urdf"
    path.write_text(_urdf([("j1", "revolute", "a", "b", LIM), ("j2", "revolute", "b", "c", LIM),
                           ("j3", "revolute", "a", "d", LIM)]))
    with pytest.raises(oc.OptcalError, match="tip link 'nowhere' is not in the tree"):
        oc.robot_from_urdf(path, tip_link="nowhere")
    with pytest.raises(oc.OptcalError, match="base link 'nowhere' is not in the tree"):
        oc.robot_from_urdf(path, base_link="nowhere", tip_link="c")
    with pytest.raises(oc.OptcalError, match="base link 'd' is not an ancestor of tip link 'c'"):
        oc.robot_from_urdf(path, base_link="d", tip_link="c")
    with pytest.raises(oc.OptcalError, match="URDF file not found"):
        oc.robot_from_urdf(tmp_path / "none.urdf")
    # on the command line: FILE.urdf:TIP and FILE.urdf:BASE:TIP choose the chain
    assert main(["info", f"{path}:nowhere"]) == 2
    assert "tip link 'nowhere' is not in the tree" in capsys.readouterr().err
    assert main(["info", f"{path}:c", "--json"]) == 0
    assert main(["info", f"{path}:b:c", "--json"]) == 0
    assert main(["info", f"{path}:a:b:c"]) == 2
    assert "expected FILE.urdf, FILE.urdf:TIP or FILE.urdf:BASE:TIP" in capsys.readouterr().err


def test_urdf_problem_defaults(tmp_path):
    path = tmp_path / "arm.urdf"
    path.write_text(_urdf([("j1", "revolute", "a", "b", '<axis xyz="0 0 1"/>' + LIM),
                           ("j2", "revolute", "b", "c", '<origin xyz="0.3 0 0.2" rpy="1.5707963267948966 0 0"/>'
                                                        '<axis xyz="0 0 1"/>' + LIM),
                           ("j3", "revolute", "c", "d", '<origin xyz="0.4 0.1 0"/><axis xyz="0 0 1"/>' + LIM),
                           ("tool", "fixed", "d", "e", '<origin xyz="0.1 0 0"/>')]))
    problem = oc.load_problem(str(path))
    assert problem.name == "arm" and problem.measurement == "pose" and problem.robot.base == oc.Frame()
    assert problem.pool_size <= 100_000
    report = oc.identifiability_report(problem)
    assert report["declared"]["full_rank"] and report["declared"]["rank"] == 4 * 3 + 6
    assert report["complete"] == {"formula": "4R + 2P + 6", "revolute": 3, "prismatic": 0, "rank": 18,
                                  "applies": True, "reached": True}
    position = oc.load_problem(str(path), measurement="position", reflector=(0.0, 0.05, 0.0))
    assert position.n_params == 4 * 3 + 3 and oc.analyse_identifiability(position.robot, position.parameters,
                                                                         "position").full_rank
    with pytest.raises(oc.OptcalError, match="unexpected keyword argument 'colour'"):
        oc.load_problem(str(path), colour="red")


def test_urdf_numbers_are_read_as_urdfdom_reads_them(tmp_path):
    """Each number accepted here is accepted by urdfdom (pinocchio's URDF reader) and each refused is refused
    there: the two readers never disagree on a file's kinematics (checked against pinocchio when installed)."""
    pin = pytest.importorskip("pinocchio")
    from optcal.collision import _native

    tokens = ["0.1", "+.5e1", "5.", ".5", "1e3", "-1.5E-3", "00.5", "1E+05", "0.1_0", "\u0660.\u0661", "\u0661",
              "1.0abc", "0x1p-3", "inf", "nan", "1e", "1e400", "0.1\u00a0", "1,5", "-", "+-1"]
    for k, token in enumerate(tokens):
        path = tmp_path / f"n{k}.urdf"
        text = _urdf([("j1", "revolute", "a", "b", f'<origin xyz="{token} 0 0"/>' + LIM)]).replace("<collision/>", "")
        path.write_text(text, encoding="utf-8")
        _, exc, said = _native(pin.buildModelFromUrdf, str(path))
        theirs = exc is None and "Error" not in said
        try:
            oc.robot_from_urdf(path)
            ours = True
        except oc.OptcalError:
            ours = False
        assert ours == theirs == (k < 8), (token, ours, theirs, said)  # the first eight are URDF numbers


def _chain_text(n):
    links = "".join(f'<link name="l{i}"/>' for i in range(n + 1))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i}"/><child link="l{i + 1}"/>{LIM}</joint>'
                     for i in range(n))
    return f'<robot name="r">{links}{joints}</robot>'


def test_urdf_reading_is_linear(tmp_path, monkeypatch):
    """30 000 links: read in well under 5 s CPU (the list look-up of old took 17 s for 40 000 links)."""
    import time

    from optcal import urdf

    monkeypatch.setattr(urdf, "MAX_URDF_ELEMENTS", 10**6, raising=False)
    path = tmp_path / "long.urdf"
    path.write_text(_chain_text(30_000))
    t = time.process_time()
    tree = urdf._read(path)
    assert time.process_time() - t < 5.0
    assert len(tree.links) == 30_001 and tree.root == "l0"


def test_urdf_size_limits_are_refused_up_front(tmp_path):
    """More links or joints than MAX_URDF_ELEMENTS, or a file over MAX_URDF_BYTES: one line, before any parse."""
    from optcal import urdf

    assert urdf.MAX_URDF_ELEMENTS == 10_000 and urdf.MAX_URDF_BYTES == 16 * 2**20
    path = tmp_path / "many.urdf"
    path.write_text(_chain_text(10_000))  # 10 001 links, 10 000 joints
    with pytest.raises(oc.OptcalError, match=r"many.urdf: 10001 <link> elements, more than the 10000 a URDF may have"):
        oc.robot_from_urdf(path)
    path.write_text(_chain_text(9_999))  # 10 000 links: accepted
    assert len(urdf._read(path).links) == 10_000
    big = tmp_path / "big.urdf"
    with open(big, "wb") as fh:  # 17 MiB, sparse: refused from its size, never read
        fh.truncate(17 * 2**20)
    with pytest.raises(oc.OptcalError, match=r"big.urdf is 17.0 MiB, larger than the 16 MiB a URDF file may have"):
        oc.robot_from_urdf(big)
