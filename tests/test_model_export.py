"""Model export (URDF, UR kinematics YAML, JSON), factory kinematics in, the cell from the command line.

Every exported file is read back by a path that is not optcal's: a URDF by a small numpy reader written here
(xml.etree, the URDF origin and axis rules) and by pinocchio; a UR YAML by a few lines of parsing here,
composed as ``ur_description``'s ``ur_macro.xacro`` composes it. Each gives the calibrated model's pose
(``problem.model.fk_batch`` at the calibrated parameters, a synthetic truth) to 1e-9 m and 1e-9 rad at 1000
configurations.
"""

import difflib
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.measurements import true_parameters, truth_dict
from optcal.model_export import export_model, read_ur_kinematics
from optcal.rotations import rpy_from_matrix

N = 1000
TOL = 1e-9

# UR's ur5e config/default_kinematics.yaml (Universal_Robots_ROS2_Description, BSD-3-Clause), verbatim.
UR5E_DEFAULT = """kinematics:
  shoulder:
    x: 0
    y: 0
    z: 0.1625
    roll: 0
    pitch: 0
    yaw: 0
  upper_arm:
    x: 0
    y: 0
    z: 0
    roll: 1.570796327
    pitch: 0
    yaw: 0
  forearm:
    x: -0.425
    y: 0
    z: 0
    roll: 0
    pitch: 0
    yaw: 0
  wrist_1:
    x: -0.3922
    y: 0
    z: 0.1333
    roll: 0
    pitch: 0
    yaw: 0
  wrist_2:
    x: 0
    y: -0.0997
    z: -2.044881182297852e-11
    roll: 1.570796327
    pitch: 0
    yaw: 0
  wrist_3:
    x: 0
    y: 0.09959999999999999
    z: -2.042830148012698e-11
    roll: 1.570796326589793
    pitch: 3.141592653589793
    yaw: 3.141592653589793
  hash: calib_12788084448423163542
"""


# --- an independent numpy composition ----------------------------------------------------------------

def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _h(R=np.eye(3), t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _origin(xyz, rpy):
    """URDF <origin>: translation, then the fixed-axis roll, pitch, yaw: Rz(yaw) Ry(pitch) Rx(roll)."""
    return _h(_rz(rpy[2]) @ _ry(rpy[1]) @ _rx(rpy[0]), xyz)


def _axis_angle(k, q):
    k = np.asarray(k, float) / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(q) * K + (1 - math.cos(q)) * K @ K


def _perturb(v):
    return _h(_rx(v[3]) @ _ry(v[4]) @ _rz(v[5]), v[:3])


def _floats(text, n=3):
    v = [float(x) for x in text.split()]
    assert len(v) == n
    return v


class UrdfReader:
    """A URDF's joints, and the pose of any link from the root for joint values given by name."""

    def __init__(self, text):
        root = ET.fromstring(text)
        self.joints = {}
        for j in root.findall("joint"):
            o = j.find("origin")
            xyz = _floats(o.get("xyz", "0 0 0")) if o is not None else [0, 0, 0]
            rpy = _floats(o.get("rpy", "0 0 0")) if o is not None else [0, 0, 0]
            axis = j.find("axis")
            self.joints[j.get("name")] = dict(type=j.get("type"), parent=j.find("parent").get("link"),
                                              child=j.find("child").get("link"), origin=_origin(xyz, rpy),
                                              axis=_floats(axis.get("xyz")) if axis is not None else [1, 0, 0])
        self.by_child = {j["child"]: n for n, j in self.joints.items()}

    def pose(self, link, q):
        T = np.eye(4)
        while link in self.by_child:
            name = self.by_child[link]
            j = self.joints[name]
            M = np.eye(4)
            if j["type"] in ("revolute", "continuous"):
                M = _h(_axis_angle(j["axis"], q[name]))
            elif j["type"] == "prismatic":
                M = _h(t=np.asarray(j["axis"]) / np.linalg.norm(j["axis"]) * q[name])
            T = j["origin"] @ M @ T
            link = j["parent"]
        return T


def _errors(T_a, T_b):
    """Worst position [m] and rotation [rad] differences of two stacks of transforms."""
    dp = np.linalg.norm(T_a[:, :3, 3] - T_b[:, :3, 3], axis=1).max()
    dR = T_a[:, :3, :3] @ np.swapaxes(T_b[:, :3, :3], 1, 2)
    w = 0.5 * np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], 1)
    return dp, np.linalg.norm(w, axis=1).max()


def _configs(problem, seed=0):
    lim = problem.robot.limits
    return np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], (N, problem.n_joints))


def _calibrated(problem, seed=3):
    return true_parameters(problem, rng=seed)


def _relative(reader, q_named):
    """The calibrated pose: tool frame seen from the base (measurement) frame, or from the base link."""
    base = "optcal_base" if "optcal_base_joint" in reader.joints else None
    T_tool = reader.pose("optcal_tool", q_named)
    if base is None:
        return T_tool
    return np.linalg.solve(reader.pose(base, q_named), T_tool)


def _urdf_names(problem):
    return list(problem.robot.labels)


# --- rotations ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rpy_round_trip_is_exact_near_the_singularity(pitch):
    rng = np.random.default_rng(7)
    worst = 0.0
    for delta in (0.0, 1e-15, -1e-15, 1e-12, -1e-12, 1e-9, -1e-9, 1e-6, -1e-6, 1e-3, -1e-3):
        for _ in range(50):
            roll, yaw = rng.uniform(-math.pi, math.pi, 2)
            R = _rz(yaw) @ _ry(pitch + delta) @ _rx(roll)  # the URDF convention, built here
            r, p, y = rpy_from_matrix(R)
            worst = max(worst, np.abs(_rz(y) @ _ry(p) @ _rx(r) - R).max())
    assert worst < 1e-12


# --- URDF --------------------------------------------------------------------------------------------

PROBLEMS = ["ur5_urdf", "ur5e", "panda", "paper_4dof"]


@pytest.mark.parametrize("name", PROBLEMS)
def test_urdf_export_read_back_by_numpy_gives_the_calibrated_fk(name, tmp_path):
    problem = oc.load_problem(name)
    p = _calibrated(problem)
    out = tmp_path / "model.urdf"
    export_model(problem, p, "urdf", out)
    reader = UrdfReader(out.read_text())
    q = _configs(problem)
    T_ref = problem.model.fk_batch(q, p)
    names = _urdf_names(problem)
    T = np.array([_relative(reader, dict(zip(names, row))) for row in q])
    dp, dr = _errors(T, T_ref)
    assert dp < TOL and dr < TOL, (dp, dr)
    assert not np.allclose(T_ref, problem.model.fk_batch(q))  # the calibration moved the model


@pytest.mark.parametrize("name", PROBLEMS)
def test_urdf_export_read_back_by_pinocchio_gives_the_calibrated_fk(name, tmp_path):
    pin = pytest.importorskip("pinocchio")
    problem = oc.load_problem(name)
    p = _calibrated(problem)
    text = export_model(problem, p, "urdf")["text"]
    model = pin.buildModelFromXML(text)
    data = model.createData()
    names = _urdf_names(problem)
    idx = [model.joints[model.getJointId(n)].idx_q for n in names]
    tool = model.getFrameId("optcal_tool")
    base = model.getFrameId("optcal_base") if model.existFrame("optcal_base") else None
    q = _configs(problem, seed=1)
    T = np.empty((N, 4, 4))
    for k, row in enumerate(q):
        qp = pin.neutral(model)
        qp[idx] = row
        pin.forwardKinematics(model, data, qp)
        pin.updateFramePlacements(model, data)
        M = data.oMf[tool] if base is None else data.oMf[base].inverse() * data.oMf[tool]
        T[k] = M.homogeneous
    dp, dr = _errors(T, problem.model.fk_batch(q, p))
    assert dp < TOL and dr < TOL, (dp, dr)


def test_urdf_export_keeps_the_rest_of_the_file(tmp_path):
    problem = oc.load_problem("ur5_urdf")
    src = open(problem.robot.source_path).read()
    out = export_model(problem, _calibrated(problem), "urdf")["text"]
    removed = [line for line in difflib.ndiff(src.splitlines(), out.splitlines()) if line.startswith("- ")]
    added = [line for line in difflib.ndiff(src.splitlines(), out.splitlines()) if line.startswith("+ ")]
    # the five perturbed joints' <origin> lines (joint 1 has no declared perturbation: left as it was) ...
    assert len(removed) == 5 and all(line[2:].strip().startswith("<origin") for line in removed)
    # ... their new values, a comment, and two links and two fixed joints for the base and tool frames
    assert len(added) == 5 + 1 + 2 * 6
    assert out.count("<!--") == src.count("<!--") + 1


FOLDED = """<?xml version="1.0"?>
<robot name="folded">
  <!-- a fixed joint between two moving ones: optcal folds it into the next origin -->
  <link name="l0"/><link name="l1"/><link name="lf"/><link name="l2"/><link name="l3"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="l0"/><child link="l1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0.2"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="fixed_mid" type="fixed"><parent link="l1"/><child link="lf"/>
    <origin xyz="0.1 0.02 0.05" rpy="0.3 -0.4 0.5"/></joint>
  <joint name="j2" type="revolute"><parent link="lf"/><child link="l2"/>
    <origin xyz="0.4 0 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="flange" type="fixed"><parent link="l3"/><child link="tip"/>
    <origin xyz="0 0 0.08" rpy="0 1.5707963267948966 0"/></joint>
</robot>
"""


def test_urdf_export_with_a_folded_fixed_joint_and_every_parameter_perturbed(tmp_path):
    path = tmp_path / "folded.urdf"
    path.write_text(FOLDED)
    problem = oc.load_problem(f"{path}:l0:tip", reflector=(0.01, 0.02, 0.03),
                              tracker=((1.0, 0.5, -0.2), (0.1, 0.2, 3.0)))
    p = problem.model.nominal + np.random.default_rng(5).normal(0, 0.01, problem.model.n_all)
    text = export_model(problem, p, "urdf")["text"]
    assert 'name="fixed_mid"' in text and 'xyz="0.1 0.02 0.05" rpy="0.3 -0.4 0.5"' in text  # left as it was
    reader = UrdfReader(text)
    q = _configs(problem)
    T = np.array([_relative(reader, dict(zip(["j1", "j2", "j3"], row))) for row in q])
    dp, dr = _errors(T, problem.model.fk_batch(q, p))
    assert dp < TOL and dr < TOL, (dp, dr)


def test_a_urdf_changed_since_the_problem_was_loaded_is_refused(tmp_path):
    path = tmp_path / "folded.urdf"
    path.write_text(FOLDED)
    problem = oc.load_problem(f"{path}:l0:tip")
    path.write_text(FOLDED.replace('xyz="0.4 0 0"', 'xyz="0.5 0 0"'))
    out = tmp_path / "out.urdf"
    with pytest.raises(oc.OptcalError, match="cannot map the model back"):
        export_model(problem, problem.model.nominal, "urdf", out)
    assert not out.exists()


# --- JSON --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", PROBLEMS)
def test_json_export_composes_to_the_calibrated_fk(name, tmp_path):
    problem = oc.load_problem(name)
    p = _calibrated(problem)
    out = tmp_path / "model.json"
    export_model(problem, p, "json", out)
    data = json.loads(out.read_text())
    assert data["problem"] == name and set(data["parameters"]) == set(problem.robot.parameter_names)
    frames = data["frames"]
    base = np.eye(4) if frames["base"] is None else _origin(frames["base"]["xyz"], frames["base"]["rpy"])
    tool = _origin(frames["tool"]["xyz"], frames["tool"]["rpy"])
    q = _configs(problem)
    T = np.empty((N, 4, 4))
    for k, row in enumerate(q):
        M = base.copy()
        for j, v in zip(data["joints"], row):
            motion = _h(_axis_angle(j["axis"], v)) if j["kind"] == "revolute" else _h(t=np.asarray(j["axis"]) * v)
            M = M @ _origin(j["origin"]["xyz"], j["origin"]["rpy"]) @ motion
        T[k] = M @ tool
    dp, dr = _errors(T, problem.model.fk_batch(q, p))
    assert dp < TOL and dr < TOL, (dp, dr)


# --- the UR kinematics YAML --------------------------------------------------------------------------

def _parse_ur_yaml(text):
    """Six (xyz, rpy) and the hash, by hand: two levels of 'key: value' under 'kinematics:'."""
    joints, hash_, current = {}, None, None
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#") or line.strip() == "kinematics:":
            continue
        key, _, value = line.strip().partition(":")
        if line.startswith("    "):
            joints[current][key] = float(value)
        elif key == "hash":
            hash_ = value.strip()
        else:
            current = key
            joints[key] = {}
    order = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
    return [((j["x"], j["y"], j["z"]), (j["roll"], j["pitch"], j["yaw"])) for j in (joints[n] for n in order)], hash_


def _macro_pose(six, q):
    """ur_macro.xacro: base_link -(rpy 0 0 pi)-> base_link_inertia -[shoulder] Rz(q1)-> ... -> wrist_3_link
    -(rpy 0 -pi/2 -pi/2)-> flange -(rpy pi/2 0 pi/2)-> tool0; returned from `base` (base_link rpy 0 0 pi)."""
    T = _origin((0, 0, 0), (0, 0, math.pi))
    for (xyz, rpy), v in zip(six, q):
        T = T @ _origin(xyz, rpy) @ _h(_rz(v))
    T = T @ _origin((0, 0, 0), (0, -math.pi / 2, -math.pi / 2)) @ _origin((0, 0, 0), (math.pi / 2, 0, math.pi / 2))
    return np.linalg.solve(_origin((0, 0, 0), (0, 0, math.pi)), T)


def _dh_tail_and_base(problem, p):
    """ur5e (DH): the base frame and tool0 -> tool (Tx(a6) Rx(alpha6) Ry(beta6) · tool frame), built here."""
    v = dict(zip(problem.robot.parameter_names, p))
    frame = lambda w, f: _origin(f.xyz, f.rpy) @ _perturb([v[f"{w}_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])
    tail = _h(_rx(v["alpha6"]) @ _ry(v["beta6"]), (v["a6"], 0, 0)) @ frame("tool", problem.robot.tool)
    return frame("base", problem.robot.base), tail


def test_ur_yaml_composed_as_the_description_does_gives_the_calibrated_fk(tmp_path):
    problem = oc.load_problem("ur5e")
    p = _calibrated(problem)
    out = tmp_path / "calibration.yaml"
    r = oc.export_model(problem, p, "ur-yaml", out, hash="calib_123")
    six, hash_ = _parse_ur_yaml(out.read_text())
    assert hash_ == "calib_123"
    base, tail = _dh_tail_and_base(problem, p)
    q = _configs(problem)
    T = np.array([base @ _macro_pose(six, row) @ tail for row in q])
    dp, dr = _errors(T, problem.model.fk_batch(q, p))
    assert dp < TOL and dr < TOL, (dp, dr)
    assert np.allclose(_origin(r["not_in_file"]["tool"]["xyz"], r["not_in_file"]["tool"]["rpy"]), tail, atol=1e-14)


def test_ur_yaml_with_every_dh_parameter_perturbed(tmp_path):
    problem = oc.load_problem("ur5e")
    p = problem.model.nominal + np.random.default_rng(2).normal(0, 0.01, problem.model.n_all)
    six, _ = _parse_ur_yaml(export_model(problem, p, "ur-yaml")["text"])
    base, tail = _dh_tail_and_base(problem, p)
    q = _configs(problem)
    T = np.array([base @ _macro_pose(six, row) @ tail for row in q])
    dp, dr = _errors(T, problem.model.fk_batch(q, p))
    assert dp < TOL and dr < TOL, (dp, dr)


def test_the_factory_default_kinematics_is_the_vendor_dh_model(tmp_path):
    path = tmp_path / "default_kinematics.yaml"
    path.write_text(UR5E_DEFAULT)
    dh, ur = oc.load_problem("ur5e"), oc.load_problem("ur5e", kinematics=path)
    assert read_ur_kinematics(path).hash == "calib_12788084448423163542"
    q = _configs(dh)
    # the file's pi/2 is 1.570796327 (3.3e-10 off): the poses agree to that
    dp, dr = _errors(ur.model.fk_batch(q), dh.model.fk_batch(q))
    assert dp < 1e-9 and dr < 2e-9, (dp, dr)


def test_ur_yaml_round_trip_as_the_nominal_of_a_new_problem(tmp_path):
    problem = oc.load_problem("ur5e")
    p = _calibrated(problem)
    path = tmp_path / "calibrated.yaml"
    export_model(problem, p, "ur-yaml", path)
    again = oc.load_problem("ur5e", kinematics=path)
    p_new = again.model.nominal.copy()
    names = again.robot.parameter_names
    for k, name in enumerate(problem.robot.parameter_names):  # the cell's frames are not in the file
        if name.startswith(("base_", "tool_")):
            p_new[names.index(name)] = p[k]
    q = _configs(problem)
    dp, dr = _errors(again.model.fk_batch(q, p_new), problem.model.fk_batch(q, p))
    assert dp < TOL and dr < TOL, (dp, dr)


def test_ur_yaml_of_a_robot_with_other_axes_is_refused(tmp_path):
    problem = oc.load_problem("ur5_urdf")
    with pytest.raises(oc.OptcalError, match="not z"):
        export_model(problem, problem.model.nominal, "ur-yaml", tmp_path / "x.yaml")
    assert not (tmp_path / "x.yaml").exists()


# --- the command line --------------------------------------------------------------------------------

def _run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_export_model_command_writes_each_format(tmp_path, capsys):
    problem = oc.load_problem("ur5e")
    params = tmp_path / "params.json"
    params.write_text(json.dumps(truth_dict(problem, _calibrated(problem))))
    for fmt, suffix in (("urdf", "urdf"), ("ur-yaml", "yaml"), ("json", "json")):
        out = tmp_path / f"model.{suffix}"
        code, text, err = _run(["export-model", "ur5e", "--params", params, "--format", fmt, "--out", out], capsys)
        assert code == 0 and err == "" and out.is_file() and f"wrote {out}" in text
    code, text, _ = _run(["export-model", "ur5e", "--params", params, "--format", "ur-yaml", "--out",
                          tmp_path / "m.yaml", "--json"], capsys)
    assert code == 0 and json.loads(text)["not_in_file"]["tool"]["xyz"]


def test_export_model_keeps_the_factory_hash(tmp_path, capsys):
    factory = tmp_path / "robot_calibration.yaml"
    factory.write_text(UR5E_DEFAULT)
    problem = oc.load_problem("ur5e", kinematics=factory)
    params = tmp_path / "params.json"
    params.write_text(json.dumps(truth_dict(problem, _calibrated(problem))))
    out = tmp_path / "calibrated.yaml"
    code, _, err = _run(["export-model", "ur5e", "--kinematics", factory, "--params", params, "--format", "ur-yaml",
                         "--out", out], capsys)
    assert code == 0, err
    assert _parse_ur_yaml(out.read_text())[1] == "calib_12788084448423163542"


URDF = oc.load_problem("ur5_urdf").robot.source_path


def test_tracker_and_reflector_on_the_command_line_equal_a_problem_file(tmp_path, capsys):
    spec = f"{URDF}:base_link:tool0"
    problem_file = tmp_path / "cell.py"
    problem_file.write_text(
        "import math\nimport optcal as oc\n"
        f"SPEC = oc.ProblemSpec.from_urdf({URDF!r}, base_link='base_link', tip_link='tool0', name='ur5',\n"
        "    measurement='position', tracker=((2.5, 0.3, -0.5), (0.0, math.radians(10.0), math.radians(180.0))),\n"
        "    reflector=(0.05, 0.0, 0.03), source='')\n"
        "make_problem = SPEC.make_problem\n")
    code, cli, err = _run(["info", spec, "--measurement", "position", "--tracker", "2.5,0.3,-0.5,0,10,180",
                           "--reflector", "0.05,0,0.03", "--json"], capsys)
    assert code == 0, err
    code, filed, err = _run(["info", problem_file, "--json"], capsys)
    assert code == 0, err
    a, b = json.loads(cli), json.loads(filed)
    a.pop("source"), b.pop("source")
    assert a == b
    assert a["measurement"] == "position" and a["base_frame"] and a["tool_frame"]
    # and the model itself: the same parameters, nominal and poses
    pa = oc.load_problem(spec, measurement="position", tracker=((2.5, 0.3, -0.5), (0.0, math.radians(10), math.pi)),
                         reflector=(0.05, 0.0, 0.03))
    pb = oc.load_problem(problem_file)
    q = _configs(pa)[:50]
    assert pa.parameters == pb.parameters and np.array_equal(pa.model.nominal, pb.model.nominal)
    assert np.allclose(pa.model.fk_batch(q), pb.model.fk_batch(q), rtol=0, atol=1e-15)
    nominal = dict(zip(pa.robot.parameter_names, pa.model.nominal))
    assert (nominal["tool_x"], nominal["tool_z"]) == (0.05, 0.03)


def test_negative_tracker_values_in_the_equals_form(tmp_path, capsys):
    code, out, err = _run(["info", "ur5e", "--tracker=-1.8,0.4,-0.6,0,0,90", "--reflector=-0.05,0,0.03", "--json"],
                          capsys)
    assert code == 0, err
    frames = json.loads(out)["frames"]
    assert frames["base"]["xyz"] == [-1.8, 0.4, -0.6] and abs(frames["base"]["rpy"][2] - math.pi / 2) < 1e-15
    nominal = {p["name"]: p["nominal"] for p in json.loads(out)["parameters"]}
    assert nominal["tool_x"] == -0.05


def test_tracker_help_states_the_units(capsys):
    code, out, _ = _run(["info", "--help"], capsys)
    assert code == 0 and "in m and URDF roll,pitch,yaw in degrees" in " ".join(out.split())


# --- bad input: one line, exit 2, nothing written ----------------------------------------------------

def _fails(argv, words, tmp_path, capsys):
    before = set(tmp_path.iterdir())
    code, out, err = _run(argv, capsys)
    assert code == 2, (code, err)
    assert out == "" and len(err.splitlines()) == 1 and "Traceback" not in err
    for w in words:
        assert w in err, err
    assert set(tmp_path.iterdir()) == before


def _params_file(tmp_path, problem, name="params.json"):
    path = tmp_path / name
    path.write_text(json.dumps(truth_dict(problem, _calibrated(problem))))
    return path


def test_bad_params_for_the_export(tmp_path, capsys):
    other = _params_file(tmp_path, oc.load_problem("panda"), "panda.json")
    _fails(["export-model", "ur5e", "--params", other, "--format", "urdf", "--out", tmp_path / "m.urdf"],
           ["identified for problem 'panda'"], tmp_path, capsys)
    # ur5e's DH parameters for the ur5e problem whose nominal is a UR kinematics file (another model)
    factory = tmp_path / "factory.yaml"
    factory.write_text(UR5E_DEFAULT)
    dh = _params_file(tmp_path, oc.load_problem("ur5e"), "dh.json")
    _fails(["export-model", "ur5e", "--kinematics", factory, "--params", dh, "--format", "ur-yaml", "--out",
            tmp_path / "m.yaml"], ["unknown parameter"], tmp_path, capsys)
    nan = tmp_path / "nan.json"
    nan.write_text('{"parameters": {"a1": NaN}}')
    _fails(["export-model", "ur5e", "--params", nan, "--format", "json", "--out", tmp_path / "m.json"],
           ["NaN"], tmp_path, capsys)


def test_bad_urdf_for_the_export(tmp_path, capsys):
    params = _params_file(tmp_path, oc.load_problem("ur5_urdf"))
    _fails(["export-model", "ur5_urdf", "--params", params, "--format", "ur-yaml", "--out", tmp_path / "m.yaml"],
           ["not z"], tmp_path, capsys)
    clash = tmp_path / "clash.urdf"
    clash.write_text(FOLDED.replace('<link name="tip"/>', '<link name="tip"/><link name="optcal_tool"/>')
                     .replace("</robot>", '<joint name="x" type="fixed"><parent link="tip"/><child link="optcal_tool"/>'
                                          "</joint></robot>"))
    p = oc.load_problem(f"{clash}:l0:tip")
    params2 = tmp_path / "p2.json"
    params2.write_text(json.dumps({"problem": p.name, "parameters": {"x2": 0.001}}))
    _fails(["export-model", f"{clash}:l0:tip", "--params", params2, "--format", "urdf", "--out", tmp_path / "m.urdf"],
           ["already has a link 'optcal_tool'"], tmp_path, capsys)
    assert p.n_joints == 3


YAML_CASES = {
    "missing_joint": (UR5E_DEFAULT.replace("  wrist_3:", "  wrist_9:"), "unknown entry wrist_9"),
    "no_wrist_3": (UR5E_DEFAULT[:UR5E_DEFAULT.index("  wrist_3:")] + "  hash: h\n", "missing joint(s) wrist_3"),
    "nan": (UR5E_DEFAULT.replace("z: 0.1625", "z: .nan"), "kinematics.shoulder.z = '.nan' is not a finite number"),
    "inf": (UR5E_DEFAULT.replace("x: -0.425", "x: -.inf"), "is not a finite number"),
    "text": (UR5E_DEFAULT.replace("yaw: 0\n  upper_arm", "yaw: zero\n  upper_arm"), "'zero' is not a number"),
    "field": (UR5E_DEFAULT.replace("    pitch: 0\n    yaw: 0\n  forearm", "    yaw: 0\n  forearm"),
              "kinematics.upper_arm: missing field(s) pitch"),
    "tab": (UR5E_DEFAULT.replace("    x: -0.425", "\tx: -0.425"), "a tab in the indentation"),
    "duplicate": (UR5E_DEFAULT.replace("    y: -0.0997", "    y: -0.0997\n    y: 1"), "duplicate key 'y'"),
    "indent": (UR5E_DEFAULT.replace("    z: 0.1333", "   z: 0.1333"), "indentation"),
    "empty": ("", "needs a 'kinematics:' mapping"),
}


@pytest.mark.parametrize("case", sorted(YAML_CASES))
def test_bad_kinematics_yaml_is_one_line_and_nothing_written(case, tmp_path, capsys):
    text, words = YAML_CASES[case]
    path = tmp_path / "k.yaml"
    path.write_text(text)
    params = tmp_path / "p.json"
    params.write_text('{"parameters": {}}')
    _fails(["export-model", "ur5e", "--kinematics", path, "--params", params, "--format", "ur-yaml", "--out",
            tmp_path / "m.yaml"], [words], tmp_path, capsys)


def test_bad_tracker_and_reflector_options(tmp_path, capsys):
    _fails(["info", "ur5e", "--tracker", "1,2,3"], ["6 comma-separated finite numbers"], tmp_path, capsys)
    _fails(["info", "ur5e", "--reflector", "0,0,nan"], ["3 comma-separated finite numbers"], tmp_path, capsys)
    _fails(["info", "paper_4dof", "--kinematics", "x.yaml"], ["six-joint"], tmp_path, capsys)
