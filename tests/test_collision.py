"""Self-collision on URDF collision meshes (pinocchio + coal, optional) and the "not checked" path.

The reference is a second checker written here from pinocchio's API, with the link adjacency read from the
URDF's XML (parent and child links of each joint) rather than from optcal's rule on pinocchio joints, plus
a geometric fact from the plain-numpy forward kinematics for a known folded configuration.
"""

import dataclasses
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import optcal as oc
import optcal.collision as oc_collision
import reference as ref
import urdf_reference as uref
from optcal.cli import main

try:
    import pinocchio as pin
except ImportError:
    pin = None

needs_pin = pytest.mark.skipif(pin is None, reason="pinocchio is not installed (pip install 'optcal[collision]'); "
                                                   "self-collision checks are optional")
needs_meshes = pytest.mark.skipif(uref.ERD is None, reason="example-robot-data (the UR5 meshes) is not installed")

deg = math.pi / 180
URDF_LIMITS = [(-2 * math.pi, 2 * math.pi)] * 2 + [(-math.pi, math.pi)] + [(-2 * math.pi, 2 * math.pi)] * 3
FOLDED = np.radians([0, -90, 160, 0, 0, 0])     # elbow folded: the wrist lies against the upper arm
UPRIGHT = np.radians([0, -90, 0, 0, 0, 0])      # arm straight up
SMALL = ["base_x", "base_y", "base_z", "base_rx", "base_ry", "base_rz", "tool_x", "tool_y", "tool_z"]


class ReferenceChecker:
    """pinocchio collision check, pairs of links that no URDF joint connects."""

    def __init__(self, urdf):
        self.model = pin.buildModelFromUrdf(str(urdf))
        self.geom = pin.buildGeomFromUrdf(self.model, str(urdf), pin.GeometryType.COLLISION,
                                          package_dirs=[str(uref.ERD.parent.parent)])
        root = ET.parse(urdf).getroot()
        joints = [(j.get("type"), j.find("parent").get("link"), j.find("child").get("link")) for j in root.findall("joint")]
        # links joined by a fixed joint are one body: merge each into its parent
        fixed = {child: parent for kind, parent, child in joints if kind == "fixed"}

        def body(link):
            while link in fixed:
                link = fixed[link]
            return link

        joined = {frozenset((body(parent), body(child))) for kind, parent, child in joints if kind != "fixed"}

        links = [self.model.frames[g.parentFrame].name for g in self.geom.geometryObjects]
        for a in range(len(links)):
            for b in range(a + 1, len(links)):
                la, lb = body(links[a]), body(links[b])
                if la == lb or frozenset((la, lb)) in joined:
                    continue
                self.geom.addCollisionPair(pin.CollisionPair(a, b))
        self.data, self.gdata = self.model.createData(), pin.GeometryData(self.geom)

    def colliding(self, q):
        return pin.computeCollisions(self.model, self.data, self.geom, self.gdata, np.asarray(q, dtype=float), False)


@pytest.fixture(scope="module")
def reference_checker():
    return ReferenceChecker(oc.load_problem("ur5_urdf").robot.source_path)


@needs_pin
@needs_meshes
def test_ur5_pool_and_random_collision_fractions(reference_checker):
    problem = oc.load_problem("ur5_urdf")
    status = oc_collision.collision_status(problem)
    assert status["checked"] and status["pairs"] == len(reference_checker.geom.collisionPairs) == 20
    pool = oc.Pool(problem)
    removed = pool.filtering["removed"]["self-collision"]
    assert 0.15 < removed / pool.filtering["candidates"] < 0.45          # measured 0.296 on the 32 400 grid
    rng = np.random.default_rng(0)
    lims = np.array(URDF_LIMITS)
    Q = rng.uniform(lims[:, 0], lims[:, 1], size=(1500, 6))
    free = oc_collision.collision_free(problem, Q)
    assert np.array_equal(~free, [reference_checker.colliding(q) for q in Q])
    assert 0.15 < np.mean(~free) < 0.35                                   # "about a quarter": measured 0.233


@needs_pin
@needs_meshes
def test_a_folded_configuration_collides_and_an_upright_one_does_not(reference_checker):
    problem = oc.load_problem("ur5_urdf")
    free = oc_collision.collision_free(problem, np.array([FOLDED, UPRIGHT, np.zeros(6)]))
    assert free.tolist() == [False, True, True]
    assert reference_checker.colliding(FOLDED) and not reference_checker.colliding(UPRIGHT)
    pairs = oc_collision.colliding_pairs(problem, FOLDED)
    assert ("upper_arm_link_0", "wrist_3_link_0") in pairs
    # the geometry says so too: folded, the wrist-3 frame origin lies 5 cm from the upper arm's axis (its tube is
    # about 6 cm in radius); upright, every wrist origin is 40 cm away from it
    robot = problem.robot

    def origins(q):
        out = []
        for k in range(1, robot.n_joints + 1):
            sub = dataclasses.replace(robot, joints=robot.joints[:k], tool=None, joint_labels=None, base=None)
            out.append(ref.fk(sub, q[:k], sub.nominal)[:3, 3])
        return np.array(out)

    def to_segment(p, a, b):
        t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
        return np.linalg.norm(p - (a + t * (b - a)))

    P = origins(FOLDED)
    assert to_segment(P[5], P[1], P[2]) < 0.055
    P = origins(UPRIGHT)
    assert min(to_segment(P[k], P[1], P[2]) for k in (4, 5)) > 0.35


@needs_pin
@needs_meshes
@pytest.mark.parametrize("name", ["ur5_urdf", "ur5"])
def test_designs_contain_no_colliding_configuration(name, reference_checker, capsys, tmp_path):
    problem = oc.load_problem(name, measurement="position", parameters=SMALL)
    # the criterion does not matter here: O3 (the default before V) keeps this test's time; the next test runs V
    result = oc.design(problem, n_poses=10, rng=0, n_tries=2, o1_min=0, certificate="none", criterion="O3")
    assert result.stages["pool"]["removed"]["self-collision"] > 5000
    assert not any(reference_checker.colliding(q) for q in result.Q)
    assert result.collision["checked"] and result.n_distinct == 10
    data = result.to_dict()
    assert data["self_collision"]["checked"] is True


@needs_pin
@needs_meshes
def test_collision_is_rechecked_after_shrink_and_polish(monkeypatch):
    """Besides the pool, the check runs on shrink's chosen replacements, the polish result and the final design."""
    problem = oc.load_problem("ur5_urdf", measurement="position", parameters=SMALL)
    calls = []
    original = oc_collision.collision_free

    def spy(p, Q):
        calls.append(len(Q))
        return original(p, Q)

    monkeypatch.setattr(oc_collision, "collision_free", spy)
    oc.design(problem, n_poses=8, rng=0, n_tries=1, o1_min=0, certificate="none")
    assert calls[0] > 20000                     # the pool
    assert len(calls) > 3                       # shrink's chosen replacements, the polish result, the final design


def test_without_pinocchio_the_output_says_not_checked(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(oc_collision, "_pinocchio", lambda: None)
    problem = oc.load_problem("ur5_urdf", measurement="position", parameters=SMALL)
    status = oc_collision.collision_status(problem)
    assert status["checked"] is False and "pinocchio is not installed" in status["reason"]
    assert oc_collision.collision_free(problem, np.zeros((2, 6))) is None
    from optcal.cli.design import summary

    result = oc.design(problem, n_poses=12, o1_min=0, n_tries=1, shrink=False, polish=False, certificate="none")
    assert "self-collision not checked: pinocchio is not installed" in summary(result)
    data = json.loads(json.dumps(result.to_dict()))
    assert data["self_collision"]["checked"] is False and "self-collision" not in data["stages"]["pool"]["removed"]
    code = main(["info", "ur5_urdf"])
    assert "self-collision not checked: pinocchio is not installed" in capsys.readouterr().out


def test_problems_without_geometry_say_why():
    for name, words in (("paper_3dof", "no collision geometry"), ("ur5e_cell", "no collision geometry")):
        status = oc_collision.collision_status(oc.load_problem(name))
        assert status["checked"] is False and words in status["reason"]
    off = oc.load_problem("ur5_urdf", cell=oc.Cell(check_collisions=False))
    assert "switched off" in oc_collision.collision_status(off)["reason"]


# ------------------------------------------------------------------------ geometry files from outside

def _stl(path, bad=None):
    """A binary STL tetrahedron (10 cm), one vertex replaced by ``bad`` (NaN, inf) when given."""
    import struct

    tris = [((0, 0, 0), (0.1, 0, 0), (0, 0.1, 0)), ((0, 0, 0), (0, 0.1, 0), (0, 0, 0.1)),
            ((0, 0, 0), (0, 0, 0.1), (0.1, 0, 0)), ((0.1, 0, 0), (0, 0.1, 0), (0, 0, 0.1))]
    if bad is not None:
        tris[1] = ((0, 0, 0), (bad, 0.1, 0), (0, 0, 0.1))
    with open(path, "wb") as fh:
        fh.write(b"\0" * 80 + struct.pack("<I", len(tris)))
        for t in tris:
            fh.write(struct.pack("<3f", 0, 0, 0) + b"".join(struct.pack("<3f", *v) for v in t) + b"\0\0")


def _arm(tmp_path, geometry='<sphere radius="0.02"/>', limit='effort="1" velocity="1"', origin="", inertial=""):
    """A three-link arm (two revolute joints), each link with ``geometry`` as its collision element."""
    coll = f"{inertial}<collision>{origin}<geometry>{geometry}</geometry></collision>"
    text = (f'<?xml version="1.0"?>\n<robot name="arm"><link name="a">{coll}</link><link name="b">{coll}</link>'
            f'<link name="c">{coll}</link>')
    for j, (p, c) in enumerate((("a", "b"), ("b", "c")), 1):
        text += (f'<joint name="j{j}" type="revolute"><parent link="{p}"/><child link="{c}"/><origin xyz="0.3 0 0"/>'
                 f'<axis xyz="0 0 1"/><limit lower="-1" upper="1" {limit}/></joint>')
    path = tmp_path / "arm.urdf"
    path.write_text(text + "</robot>\n")
    return path


def _refused(capfd, argv, words, tmp_path):
    """The command exits 2 with exactly one stderr line holding ``words`` (C++ output included: capfd reads
    file descriptor 2), nothing on stdout, nothing written."""
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(argv) == 2
    out, err = capfd.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith(f"optcal {argv[0]}: error: "), err
    assert words in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@needs_pin
def test_a_good_small_arm_is_checked(tmp_path, capfd):
    """The reference case of the refusals below: spheres on three links, one non-adjacent pair checked."""
    _stl(tmp_path / "tet.stl")
    for geometry in ('<sphere radius="0.02"/>', '<mesh filename="tet.stl"/>'):
        path = _arm(tmp_path, geometry)
        status = oc_collision.collision_status(oc.load_problem(str(path)))
        assert status["checked"] is True and status["pairs"] == 1, status
    assert capfd.readouterr().err == ""


@needs_pin
@pytest.mark.parametrize("bad", [float("nan"), float("inf")], ids=["nan", "inf"])
def test_a_mesh_with_a_non_finite_vertex_is_refused(tmp_path, capfd, bad):
    """coal would find such a mesh in collision with nothing: refused, one line, not "checked"."""
    _stl(tmp_path / "tet.stl", bad=bad)
    path = _arm(tmp_path, '<mesh filename="tet.stl"/>')
    with pytest.raises(oc.OptcalError, match=r"collision geometry 'a_0' \(.*tet.stl\) has a vertex, scale or "
                                             r"placement that is not a finite number"):
        oc_collision.collision_status(oc.load_problem(str(path)))
    capfd.readouterr()
    _refused(capfd, ["info", str(path)], "is not a finite number (NaN or inf)", tmp_path)


@needs_pin
def test_a_malformed_srdf_is_bad_input(tmp_path, capfd):
    """An SRDF next to the URDF that is not XML: exit 2 with one line naming it (was exit 3)."""
    path = _arm(tmp_path)
    (tmp_path / "arm.srdf").write_text('<robot name="arm"><disable_collisions link1="a" ')
    _refused(capfd, ["info", str(path)], f"{tmp_path / 'arm.srdf'}: cannot read this SRDF (next to arm.urdf)", tmp_path)


@needs_pin
@pytest.mark.parametrize("kw, words", [
    ({"inertial": '<inertial><mass value="x"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>'},
     "Inertial: mass [x] is not a float"),
    ({"origin": '<origin xyz="0.1_0 0 0"/>'}, "Unable to parse component [0.1_0] to a double"),
], ids=["inertial-mass", "collision-origin"])
def test_a_urdf_pinocchio_refuses_is_refused_with_its_message_on_one_line(tmp_path, capfd, kw, words):
    """optcal reads the kinematics, urdfdom reads the file with errors (dropping an inertial or a collision
    element): never kinematics from it with self-collision quietly off; urdfdom's multi-line C++ message lands
    in the one line."""
    path = _arm(tmp_path, **kw)
    _refused(capfd, ["info", str(path)], words, tmp_path)
    _refused(capfd, ["info", str(path)], "pinocchio cannot read this URDF", tmp_path)
