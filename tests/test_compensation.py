"""Offline compensation (optcal.compensation, ``optcal compensate``): checked against a plain-numpy FK
(tests/reference.py), a closed-form planar inverse kinematics and a simulated truth."""

import json
import math

import numpy as np
import pytest

import optcal as oc
from optcal.cli import main
from optcal.compensation import compensate, compensation_errors
from optcal.io import write_configurations_csv, write_json
from optcal.measurements import true_parameters, write_truth
from optcal.validation import sample_admissible

from reference import _frame as ref_frame
from reference import fk as ref_fk
from reference import rpy, trans

TOL = 1e-9


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def ref_tracker(robot, p):
    """The tracker-to-base transform of ``p`` by the numpy reference (identity without a tracker frame)."""
    if robot.base is None:
        return np.eye(4)
    v = dict(zip(robot.parameter_names, p))
    return ref_frame(robot.base, [v[f"base_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])


def ref_fk_base(robot, q, p):
    """The numpy FK in the robot's base frame: the tracker-to-base transform of ``p`` removed."""
    return np.linalg.inv(ref_tracker(robot, p)) @ ref_fk(robot, q, p)


def _base_poses(problem, Q):
    """Nominal tool poses at ``Q`` in the robot's base frame, as (n, 7) x, y, z, qw, qx, qy, qz."""
    from optcal.rotations import matrix_to_quaternion

    T = np.array([ref_fk_base(problem.robot, q, problem.model.nominal) for q in Q])
    return np.hstack([T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3])])


def _skew_angle(Ra, Rb):
    """|rotation angle| of Ra Rbᵀ from its skew part (sin θ ≈ θ: accurate for the small angles checked)."""
    W = Ra @ Rb.T
    return 0.5 * np.linalg.norm([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


@pytest.fixture(scope="module")
def ur5e():
    return oc.load_problem("ur5e")


@pytest.fixture(scope="module")
def truth(ur5e):
    # a realistic robot: 2 mm and 0.05° on every declared parameter (about 7 mm of pose error)
    return true_parameters(ur5e, length=2e-3, angle=math.radians(0.05), rng=1)


@pytest.fixture(scope="module")
def calibrated(ur5e, truth):
    """A calibration from simulated tracker measurements of 40 random configurations."""
    Q, _ = sample_admissible(ur5e, 40, rng=5)
    meas = oc.simulate_measurements(ur5e, Q, truth, noise="tracker", rng=2)
    fit = oc.identify(ur5e, meas, noise="tracker", method="lls")
    assert fit.success
    return fit


def _well_inside(problem, n, rng, margin_deg=15.0, min_cond=0.03):
    """Configurations away from the joint limits and from singularities (numpy FK, finite differences)."""
    Q, _ = sample_admissible(problem, 4 * n, rng=rng)
    lims = problem.robot.limits
    m = math.radians(margin_deg)
    keep = np.all((Q > lims[:, 0] + m) & (Q < lims[:, 1] - m), axis=1)
    out = []
    for q in Q[keep]:
        Jq = _joint_jacobian_fd(problem, q)
        s = np.linalg.svd(Jq, compute_uv=False)
        if s[-1] / s[0] > min_cond:
            out.append(q)
        if len(out) == n:
            break
    return np.array(out)


def _joint_jacobian_fd(problem, q, h=1e-6):
    p = problem.model.nominal
    T = ref_fk(problem.robot, q, p)
    cols = []
    for j in range(problem.n_joints):
        dq = np.zeros(problem.n_joints)
        dq[j] = h
        A, B = ref_fk(problem.robot, q + dq, p), ref_fk(problem.robot, q - dq, p)
        W = (A[:3, :3] - B[:3, :3]) / (2 * h) @ T[:3, :3].T
        cols.append(np.r_[(A[:3, 3] - B[:3, 3]) / (2 * h), 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0],
                                                                           W[1, 0] - W[0, 1]])])
    return np.array(cols).T


@pytest.mark.parametrize("frame", ["base", "measurement"])
def test_joint_targets_reach_the_nominal_pose_numpy_fk(ur5e, calibrated, frame):
    """FK_calibrated(q') = FK_nominal(q) to 1e-9 m and 1e-9 rad, by an independent numpy FK: in the robot's
    base frame (each side's tracker-to-base transform removed) or in the tracker's frame."""
    Q = _well_inside(ur5e, 25, rng=11)
    res = compensate(ur5e, calibrated.p, Q, frame=frame)
    assert res.success and res.n_failed == 0 and res.frame == frame, res.message
    p_nom = ur5e.model.nominal
    fk = ref_fk_base if frame == "base" else ref_fk
    for q, qc in zip(Q, res.q):
        A, B = fk(ur5e.robot, qc, calibrated.p), fk(ur5e.robot, q, p_nom)
        assert np.linalg.norm(A[:3, 3] - B[:3, 3]) <= TOL + 1e-12
        assert _skew_angle(A[:3, :3], B[:3, :3]) <= TOL + 1e-12
    np.testing.assert_allclose(res.correction, res.q - Q, atol=0)
    assert np.all(res.residual_pos <= TOL) and np.all(res.residual_rot <= TOL)
    assert 0 < np.abs(res.correction).max() < math.radians(10)  # something was corrected


def test_uncalibrated_parameters_change_nothing(ur5e):
    Q = _well_inside(ur5e, 5, rng=12)
    res = compensate(ur5e, ur5e.model.nominal, Q)
    assert res.success
    np.testing.assert_allclose(res.q, Q, atol=1e-12)


def _planar(limits=((-math.pi, math.pi), (-math.pi, math.pi))):
    """A planar 2R arm (links 0.5 m and 0.3 m), position measurement, a2 and the tool's x identified."""
    robot = oc.robot_from_table("planar2r", [(0, 0, 0, 0, 0), (0, 0.5, 0, 0, 0)], convention="mdh", limits=limits,
                                tool=oc.Frame(x=0.3))
    return oc.Problem(name="planar2r", robot=robot, parameters=("a2", "tool_x"), measurement="position")


def _planar_ik(x, y, l1, l2, elbow_sign):
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = elbow_sign * math.acos(c2)
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return q1, q2


def test_planar_2r_matches_the_closed_form():
    problem = _planar()
    names = problem.robot.parameter_names
    p_cal = problem.model.nominal.copy()
    p_cal[names.index("a2")] = 0.51
    p_cal[names.index("tool_x")] = 0.295
    Q = np.array([[0.3, 1.2], [-2.0, -0.7], [1.0, 2.5], [2.9, -1.9]])
    res = compensate(problem, p_cal, Q)
    assert res.success and res.task == "position"
    for q, qc in zip(Q, res.q):
        x = 0.5 * math.cos(q[0]) + 0.3 * math.cos(q[0] + q[1])
        y = 0.5 * math.sin(q[0]) + 0.3 * math.sin(q[0] + q[1])
        q1, q2 = _planar_ik(x, y, 0.51, 0.295, np.sign(q[1]))
        assert abs(math.remainder(qc[0] - q1, 2 * math.pi)) < 1e-9
        assert abs(qc[1] - q2) < 1e-9


def test_a_solution_outside_the_limits_fails_the_target():
    """The elbow at its limit; longer calibrated links need it to bend further: outside the limits."""
    problem = _planar(limits=((-math.pi, math.pi), (-2.0, 2.0)))
    names = problem.robot.parameter_names
    p_cal = problem.model.nominal.copy()
    p_cal[names.index("a2")] = 0.52
    Q = np.array([[0.1, 2.0], [0.1, 1.0]])
    x = 0.5 * math.cos(0.1) + 0.3 * math.cos(2.1)
    y = 0.5 * math.sin(0.1) + 0.3 * math.sin(2.1)
    assert _planar_ik(x, y, 0.52, 0.3, 1)[1] > 2.0  # the closed form agrees that it must leave the limits
    res = compensate(problem, p_cal, Q)
    assert not res.success and res.target_status == ["outside_limits", "ok"]
    assert "q2" in res.reasons[0] and "outside its limits" in res.reasons[0]
    assert np.all(np.isnan(res.q[0])) and np.all(np.isfinite(res.q[1]))  # never a silently wrong row


def test_an_unreachable_target_is_named():
    """The arm stretched out: the shorter calibrated arm cannot reach the nominal point."""
    problem = _planar()
    names = problem.robot.parameter_names
    p_cal = problem.model.nominal.copy()
    p_cal[names.index("tool_x")] = 0.29
    res = compensate(problem, p_cal, np.array([[0.4, 0.0], [0.4, 1.0]]))
    assert res.target_status[0] in ("unreachable", "singular") and res.target_status[1] == "ok"
    assert "mm" in res.reasons[0] and "away" in res.reasons[0]
    assert res.failure_line().startswith("1 of 2 targets cannot be compensated: target 1:")


def test_pose_targets_use_the_nominal_inverse_kinematics(ur5e, calibrated):
    """Poses = FK_nominal(Q): the nominal IK from nearby seeds gives Q back, then the joint-target result."""
    from optcal.rotations import matrix_to_quaternion

    Q = _well_inside(ur5e, 10, rng=13)
    res = compensate(ur5e, calibrated.p, _base_poses(ur5e, Q), seeds=Q + 0.05)  # base frame (the default)
    assert res.success and res.kind == "poses" and res.frame == "base"
    np.testing.assert_allclose(res.q_program, Q, atol=1e-8)
    joint = compensate(ur5e, calibrated.p, Q)
    np.testing.assert_allclose(res.q, joint.q, atol=1e-8)
    # in the tracker's frame: the poses FK_nominal(Q) there
    T = ur5e.model.fk_batch(Q)
    X = np.hstack([T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3])])
    meas = compensate(ur5e, calibrated.p, X, seeds=Q + 0.05, frame="measurement")
    np.testing.assert_allclose(meas.q_program, Q, atol=1e-8)
    np.testing.assert_allclose(meas.q, compensate(ur5e, calibrated.p, Q, frame="measurement").q, atol=1e-8)


def test_an_unreachable_pose_is_named(ur5e, calibrated):
    X = np.array([[5.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])  # 3 m beyond the reach of the arm
    res = compensate(ur5e, calibrated.p, X)
    assert res.target_status == ["unreachable_nominal"] and "does not reach" in res.reasons[0]


def test_non_unit_quaternion_is_refused(ur5e, calibrated):
    with pytest.raises(oc.OptcalError, match="norm 1.2"):
        compensate(ur5e, calibrated.p, np.array([[0.5, 0.1, 0.2, 1.2, 0.0, 0.0, 0.0]]))


def test_position_only_calibration_keeps_the_nominal_orientation(truth):
    """Position measurement on a 6-joint arm: the full pose is solved with the nominal orientation target."""
    problem = oc.load_problem("ur5e", measurement="position")
    p_true = truth.copy()
    undeclared = np.setdiff1d(np.arange(problem.model.n_all), problem.param_index)
    p_true[undeclared] = problem.model.nominal[undeclared]  # a single reflector sees no tool rotation
    Q, _ = sample_admissible(problem, 40, rng=5)
    fit = oc.identify(problem, oc.simulate_measurements(problem, Q, p_true, noise="tracker", rng=2),
                      noise="tracker", method="lls")
    targets = _well_inside(problem, 20, rng=14)
    res = compensate(problem, fit.p, targets)
    assert res.success and res.task == "pose" and "nominal orientation kept" in res.orientation
    for q, qc in zip(targets, res.q):
        A, B = ref_fk_base(problem.robot, qc, fit.p), ref_fk_base(problem.robot, q, problem.model.nominal)
        assert np.linalg.norm(A[:3, 3] - B[:3, 3]) <= TOL + 1e-12
        assert _skew_angle(A[:3, :3], B[:3, :3]) <= TOL + 1e-12
    err = compensation_errors(problem, res, fit.p, p_true)
    assert err["compensated"]["position_mm"]["mean"] < 0.05 * err["uncompensated"]["position_mm"]["mean"]
    assert err["compensated"]["rotation_deg"]["mean"] < err["uncompensated"]["rotation_deg"]["mean"]


def test_position_only_nominal_orientation_beats_minimal_norm(truth):
    """The choice for position-only calibrations: a minimal-norm position-only solve reaches the same
    position but tilts the true tool far more than keeping the nominal orientation does."""
    from optcal.compensation import _solve

    problem = oc.load_problem("ur5e", measurement="position")
    Q, _ = sample_admissible(problem, 40, rng=5)
    fit = oc.identify(problem, oc.simulate_measurements(problem, Q, truth, noise="tracker", rng=2), noise="tracker",
                      method="lls")
    targets = _well_inside(problem, 20, rng=17)
    goal = problem.model.fk_batch(targets)
    kept = compensate(problem, fit.p, targets, frame="measurement")  # goal: the tracker-frame poses
    q_min, _, conv, _, _ = _solve(problem, fit.p, targets, goal, False)
    assert kept.success and conv.all()

    def true_errors(Qc):
        pos, rot = [], []
        for qc, G in zip(Qc, goal):
            A = ref_fk(problem.robot, qc, truth)
            pos.append(np.linalg.norm(A[:3, 3] - G[:3, 3]) * 1e3)
            rot.append(math.degrees(_skew_angle(A[:3, :3], G[:3, :3])))
        return np.mean(pos), np.mean(rot)

    pos_kept, rot_kept = true_errors(kept.q)
    pos_min, rot_min = true_errors(q_min)
    _, rot_program = true_errors(targets)
    assert abs(pos_kept - pos_min) < 0.1 * pos_kept  # the same position accuracy
    assert rot_kept < rot_program < rot_min  # the minimal-norm solve tilts the tool beyond the uncompensated error


def test_a_singular_target_is_named(ur5e, calibrated):
    """Wrist axes 4 and 6 aligned (q5 = 0): the correction is ill-determined; the target fails, named."""
    Q = np.radians([[20.0, -70.0, 60.0, -80.0, 0.0, 30.0], [20.0, -70.0, 60.0, -80.0, 60.0, 30.0]])
    res = compensate(ur5e, calibrated.p, Q)
    assert res.target_status[0] in ("singular", "large_correction") and res.target_status[1] == "ok"
    assert res.failure_line().startswith("1 of 2 targets cannot be compensated: target 1: ")
    assert np.all(np.isnan(res.q[0]))


def test_ur5e_truth_compensated_error_is_the_calibrated_model_error(ur5e, truth, calibrated):
    """Simulation, in the tracker's frame (where oc.validate measures): uncompensated ≈ before calibration,
    compensated within 5 % of the after-calibration error."""
    Q = _well_inside(ur5e, 50, rng=15)
    res = compensate(ur5e, calibrated.p, Q, frame="measurement")
    assert res.success
    val = oc.validate(ur5e, calibrated.p, truth=truth, q=Q)  # before / after calibration at the program's joints
    # the true robot's position at the compensated joints, by the numpy FK, against the intended position
    p_nom = ur5e.model.nominal
    after_comp = np.array([np.linalg.norm(ref_fk(ur5e.robot, qc, truth)[:3, 3] - ref_fk(ur5e.robot, q, p_nom)[:3, 3])
                           for q, qc in zip(Q, res.q)]) * 1e3
    before = np.array([np.linalg.norm(ref_fk(ur5e.robot, q, truth)[:3, 3] - ref_fk(ur5e.robot, q, p_nom)[:3, 3])
                       for q in Q]) * 1e3
    np.testing.assert_allclose(before.mean(), val.before["mean"], rtol=1e-9)
    assert abs(after_comp.mean() - val.after["mean"]) <= 0.05 * val.after["mean"]
    assert after_comp.mean() < 0.02 * before.mean()
    err = compensation_errors(ur5e, res, calibrated.p, truth)
    np.testing.assert_allclose(err["compensated_position_mm"], after_comp, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(err["uncompensated_position_mm"], before, rtol=1e-9)


# --- the command line --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def files(tmp_path_factory, ur5e, truth, calibrated):
    d = tmp_path_factory.mktemp("comp")
    write_json(d / "params.json", calibrated.to_dict())
    write_truth(d / "truth.json", ur5e, truth)
    Q = _well_inside(ur5e, 8, rng=16)
    write_configurations_csv(d / "program.csv", ur5e, Q)
    return d, Q


def test_cli_csv_json_and_truth(capsys, files, ur5e, calibrated):
    d, Q = files
    code, out, err = run(capsys, "compensate", "ur5e", "--params", str(d / "params.json"), "--targets",
                         str(d / "program.csv"), "--out", str(d / "c.csv"), "--truth", str(d / "truth.json"))
    assert code == 0, err
    assert "compensated" in out and "calibrated model vs true" in out
    rows = (d / "c.csv").read_text().splitlines()
    assert rows[0].startswith("target,status,q1_deg") and len(rows) == 1 + len(Q)
    head = rows[0].split(",")
    vals = np.array([[float(c) for c in r.split(",")[2:14]] for r in rows[1:]])
    qc = np.radians(vals[:, :6])
    np.testing.assert_allclose(np.radians(vals[:, 6:]), qc - Q, atol=1e-10)
    assert head[-3:] == ["residual_mm", "residual_deg", "reason"]
    for q, c in zip(Q, qc):  # the file's joints (rounded to 1e-9 deg) still reach the nominal pose (base frame)
        A, B = ref_fk_base(ur5e.robot, c, calibrated.p), ref_fk_base(ur5e.robot, q, ur5e.model.nominal)
        assert np.linalg.norm(A[:3, 3] - B[:3, 3]) < 1e-9
    code, out, err = run(capsys, "compensate", "ur5e", "--params", str(d / "params.json"), "--targets",
                         str(d / "program.csv"), "--out", str(d / "c.json"), "--truth", str(d / "truth.json"), "--json")
    assert code == 0, err
    data = json.loads((d / "c.json").read_text())
    assert data["n"] == len(Q) and data["n_failed"] == 0 and "validation" in data
    assert json.loads(out)["targets"][0]["status"] == "ok"


def test_cli_urscript_movej_and_movel(capsys, files, ur5e):
    d, Q = files
    code, _, err = run(capsys, "compensate", "ur5e", "--params", str(d / "params.json"), "--targets",
                       str(d / "program.csv"), "--out", str(d / "c.script"))
    assert code == 0, err
    text = (d / "c.script").read_text()
    assert text.startswith("def optcal_compensated():") and text.count("movej([") == len(Q)
    code, _, err = run(capsys, "compensate", "ur5e", "--params", str(d / "params.json"), "--targets",
                       str(d / "program.csv"), "--out", str(d / "l.script"), "--move", "movel")
    assert code == 0, err
    lines = [ln for ln in (d / "l.script").read_text().splitlines() if "movel(p[" in ln]
    assert len(lines) == len(Q)
    # the first pose: the nominal controller's FK at the compensated joints, in the robot's base frame
    joints = [float(v) for v in text.split("movej([")[1].split("]")[0].split(",")]
    robot = ur5e.robot
    T0 = trans(*robot.base.xyz) @ rpy(*robot.base.rpy)  # the nominal tracker-to-base frame (its errors are 0)
    T = np.linalg.inv(T0) @ ref_fk(robot, np.array(joints), ur5e.model.nominal)
    pose = [float(v) for v in lines[0].split("p[")[1].split("]")[0].split(",")]
    np.testing.assert_allclose(pose[:3], T[:3, 3], atol=1e-11)


def _exit2_nothing_written(capsys, tmp_path, argv, match):
    out = tmp_path / "out.csv"
    code, stdout, err = run(capsys, *argv, "--out", str(out))
    assert code == 2 and not out.exists() and stdout == ""
    assert len(err.strip().splitlines()) == 1 and match in err, err


def test_cli_bad_input_is_one_line_exit_2_nothing_written(capsys, tmp_path, files):
    d, Q = files
    params = str(d / "params.json")
    # targets outside the joint limits (q2 in [-180, 0])
    bad = tmp_path / "bad.csv"
    bad.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n0,10,20,0,0,0\n")
    _exit2_nothing_written(capsys, tmp_path, ["compensate", "ur5e", "--params", params, "--targets", str(bad)],
                           "q2 = 10° is outside its limits")
    # a non-unit quaternion
    poses = tmp_path / "poses.csv"
    poses.write_text("x,y,z,qw,qx,qy,qz\n0.4,0.1,0.3,1,0,0,0\n0.4,0.1,0.3,0.9,0,0,0\n")
    _exit2_nothing_written(capsys, tmp_path, ["compensate", "ur5e", "--params", params, "--targets", str(poses)],
                           "line 3: the quaternion (qw, qx, qy, qz) has norm 0.9")
    # a params file from another problem, and one identified on another nominal model
    other = json.loads((d / "params.json").read_text())
    other["problem"] = "ur5"
    (tmp_path / "other.json").write_text(json.dumps(other))
    _exit2_nothing_written(capsys, tmp_path, ["compensate", "ur5e", "--params", str(tmp_path / "other.json"),
                                              "--targets", str(d / "program.csv")], "not 'ur5e'")
    other["problem"] = "ur5e"
    other["nominal"]["a2"] = -0.6127
    (tmp_path / "other.json").write_text(json.dumps(other))
    _exit2_nothing_written(capsys, tmp_path, ["compensate", "ur5e", "--params", str(tmp_path / "other.json"),
                                              "--targets", str(d / "program.csv")], "another model")
    # a pose calibration's params with the position-only variant (tool rotations not declared there)
    _exit2_nothing_written(capsys, tmp_path, ["compensate", "ur5e", "--measurement", "position", "--params", params,
                                              "--targets", str(d / "program.csv")], "does not declare")
    # an unreachable pose target: exit 2 naming it, nothing written; --allow-failures writes it with its status
    far = tmp_path / "far.csv"
    far.write_text("x,y,z,qw,qx,qy,qz\n5,0,0,1,0,0,0\n")
    argv = ["compensate", "ur5e", "--params", params, "--targets", str(far)]
    _exit2_nothing_written(capsys, tmp_path, argv, "target 1 (line 2): unreachable_nominal")
    code, _, err = run(capsys, *argv, "--out", str(tmp_path / "w.csv"), "--allow-failures")
    assert code == 0 and "warning" in err
    row = (tmp_path / "w.csv").read_text().splitlines()[1].split(",")
    assert row[1] == "unreachable_nominal" and row[2] == ""


def test_seven_joint_arm_needs_kind_and_takes_a_small_correction():
    """panda (7 joints): (n, 7) is ambiguous; as joint targets the redundant solve still meets the nominal pose."""
    problem = oc.load_problem("panda")
    p_cal = true_parameters(problem, length=1e-3, angle=math.radians(0.02), rng=3)
    Q = _well_inside(problem, 5, rng=18, margin_deg=10.0, min_cond=0.02)
    with pytest.raises(oc.OptcalError, match="kind='joints'"):
        compensate(problem, p_cal, Q)
    res = compensate(problem, p_cal, Q, kind="joints")
    assert res.success and res.task == "pose"
    for q, qc in zip(Q, res.q):
        A, B = ref_fk_base(problem.robot, qc, p_cal), ref_fk_base(problem.robot, q, problem.model.nominal)
        assert np.linalg.norm(A[:3, 3] - B[:3, 3]) <= TOL + 1e-12
        assert _skew_angle(A[:3, :3], B[:3, :3]) <= TOL + 1e-12
    assert np.abs(res.correction).max() < math.radians(5)


def test_transform_targets_equal_quaternion_targets(ur5e, calibrated):
    from optcal.rotations import matrix_to_quaternion

    Q = _well_inside(ur5e, 4, rng=19)
    T = ur5e.model.fk_batch(Q)
    X = np.hstack([T[:, :3, 3], matrix_to_quaternion(T[:, :3, :3])])
    a = compensate(ur5e, calibrated.p, T, seeds=Q)
    b = compensate(ur5e, calibrated.p, X, seeds=Q)
    np.testing.assert_allclose(a.q, b.q, atol=1e-9)
    T_bad = T.copy()
    T_bad[2, 3, 3] = 2.0
    with pytest.raises(oc.OptcalError, match="pose target 3: the last row"):
        compensate(ur5e, calibrated.p, T_bad, seeds=Q)


def test_cli_pose_targets_with_seed_columns_and_seed_config(capsys, tmp_path, files, ur5e):
    d, Q = files
    X = _base_poses(ur5e, Q)
    seeds = np.degrees(Q) + 1.0
    head = "x,y,z,qw,qx,qy,qz," + ",".join(f"q{j}_deg" for j in range(1, 7))
    rows = [",".join(repr(float(v)) for v in np.r_[x, s]) for x, s in zip(X, seeds)]
    (tmp_path / "poses.csv").write_text(head + "\n" + "\n".join(rows) + "\n")
    argv = ["compensate", "ur5e", "--params", str(d / "params.json")]
    code, _, err = run(capsys, *argv, "--targets", str(tmp_path / "poses.csv"), "--out", str(tmp_path / "p.json"))
    assert code == 0, err
    code, _, err = run(capsys, *argv, "--targets", str(d / "program.csv"), "--out", str(tmp_path / "j.json"))
    assert code == 0, err
    p = json.loads((tmp_path / "p.json").read_text())
    j = json.loads((tmp_path / "j.json").read_text())
    assert p["kind"] == "poses" and j["kind"] == "joints"
    np.testing.assert_allclose([t["q_deg"] for t in p["targets"]], [t["q_deg"] for t in j["targets"]], atol=1e-7)
    np.testing.assert_allclose([t["q_program_deg"] for t in p["targets"]], np.degrees(Q), atol=1e-7)
    # one seed for all (the file without seed columns), and --seed-config with joint targets refused
    (tmp_path / "poses1.csv").write_text("x,y,z,qw,qx,qy,qz\n" + ",".join(repr(float(v)) for v in X[0]) + "\n")
    seed = ",".join(f"{v:.6f}" for v in seeds[0])
    code, _, err = run(capsys, *argv, "--targets", str(tmp_path / "poses1.csv"), "--out", str(tmp_path / "p1.json"),
                       f"--seed-config={seed}")
    assert code == 0, err
    np.testing.assert_allclose(json.loads((tmp_path / "p1.json").read_text())["targets"][0]["q_deg"],
                               j["targets"][0]["q_deg"], atol=1e-7)
    _exit2_nothing_written(capsys, tmp_path, [*argv, "--targets", str(d / "program.csv"), f"--seed-config={seed}"],
                           "--seed-config goes with pose targets")


# --- the frame of the targets, validation with measurements, read-back, params naming their problem ---------

def _with_only(problem, p_err, names):
    """The nominal vector with the entries of ``p_err`` whose names start with one of ``names``."""
    p = problem.model.nominal.copy()
    for i, n in enumerate(problem.robot.parameter_names):
        if n.startswith(names):
            p[i] = p_err[i]
    return p


def test_tracker_placement_errors_base_frame_changes_nothing(ur5e, truth):
    """A robot whose only errors are where the tracker stands: its arm is the nominal one, so a program in the
    robot's base frame needs no correction; in the tracker's frame the placement is 'corrected'."""
    p_place = _with_only(ur5e, truth, ("base_",))
    assert np.abs(p_place - ur5e.model.nominal).max() > 1e-3  # the tracker is 2 mm / 0.05° off
    Q = _well_inside(ur5e, 20, rng=21)
    base = compensate(ur5e, p_place, Q)  # the calibrated model = that robot exactly
    assert base.success and np.abs(base.correction).max() < 1e-9
    meas = compensate(ur5e, p_place, Q, frame="measurement")
    assert meas.success and np.abs(meas.correction).max() > 1e-4
    err = compensation_errors(ur5e, base, p_place, p_place)
    assert err["uncompensated"]["position_mm"]["max"] < 1e-6 and err["compensated"]["position_mm"]["max"] < 1e-6
    # in the tracker's frame the uncompensated program is off by the placement error (numpy FK)
    before = [np.linalg.norm(ref_fk(ur5e.robot, q, p_place)[:3, 3] - ref_fk(ur5e.robot, q, ur5e.model.nominal)[:3, 3])
              for q in Q]
    err_m = compensation_errors(ur5e, meas, p_place, p_place)
    np.testing.assert_allclose(err_m["uncompensated_position_mm"], np.array(before) * 1e3, rtol=1e-9)
    assert err_m["uncompensated"]["position_mm"]["mean"] > 1.0 and err_m["compensated"]["position_mm"]["max"] < 1e-6


@pytest.fixture(scope="module")
def arm_truth(ur5e, truth):
    """A robot with joint, link and tool errors but the tracker where nominal, and its calibration."""
    p_true = _with_only(ur5e, truth, tuple(n for n in ur5e.robot.parameter_names if not n.startswith("base_")))
    Q, _ = sample_admissible(ur5e, 40, rng=5)
    fit = oc.identify(ur5e, oc.simulate_measurements(ur5e, Q, p_true, noise="tracker", rng=3), noise="tracker",
                      method="lls")
    assert fit.success
    return p_true, fit


def test_base_frame_compensation_reaches_the_intended_base_poses_on_the_truth(ur5e, arm_truth):
    """Joint/link errors: at the compensated joints the true robot's base-frame pose is the intended one to the
    calibrated model's base-frame error (numpy FK, the true resp. calibrated tracker transform removed)."""
    p_true, fit = arm_truth
    Q = _well_inside(ur5e, 50, rng=22)
    res = compensate(ur5e, fit.p, Q)
    assert res.success
    rb = ur5e.robot
    goal = [ref_fk_base(rb, q, ur5e.model.nominal) for q in Q]
    before = np.array([np.linalg.norm(ref_fk_base(rb, q, p_true)[:3, 3] - G[:3, 3]) for q, G in zip(Q, goal)]) * 1e3
    after = np.array([np.linalg.norm(ref_fk_base(rb, c, p_true)[:3, 3] - G[:3, 3])
                      for c, G in zip(res.q, goal)]) * 1e3
    model = np.array([np.linalg.norm(ref_fk_base(rb, c, p_true)[:3, 3] - ref_fk_base(rb, c, fit.p)[:3, 3])
                      for c in res.q]) * 1e3
    assert after.mean() < 0.02 * before.mean()
    assert abs(after.mean() - model.mean()) <= 0.05 * model.mean()
    val = oc.validate(ur5e, fit.p, truth=p_true, q=Q)  # the tracker-frame after-calibration error, same order
    assert after.mean() < 3 * val.after["mean"]
    err = compensation_errors(ur5e, res, fit.p, p_true)
    np.testing.assert_allclose(err["uncompensated_position_mm"], before, rtol=1e-9)
    np.testing.assert_allclose(err["compensated_position_mm"], after, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(err["model_position_mm"], model, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("frame", ["base", "measurement"])
def test_measured_errors_from_simulated_measurements_of_the_truth(ur5e, truth, calibrated, frame):
    """Real-data validation: the programs run on the (simulated) true robot, measured by the tracker."""
    from optcal.compensation import measured_errors

    Q = _well_inside(ur5e, 20, rng=23)
    res = compensate(ur5e, calibrated.p, Q, frame=frame)
    after = oc.simulate_measurements(ur5e, res.q, truth, noise="none")
    before = oc.simulate_measurements(ur5e, Q, truth, noise="none")
    got = measured_errors(ur5e, res, calibrated.p, compensated=after, program=before)
    # independent: the measured point taken into the frame through the calibrated tracker transform (numpy)
    B = ref_tracker(ur5e.robot, calibrated.p) if frame == "base" else np.eye(4)
    fk = ref_fk_base if frame == "base" else ref_fk
    for name, meas, Qm in (("compensated", after, res.q), ("uncompensated", before, Q)):
        want = [np.linalg.norm((np.linalg.inv(B) @ np.r_[m, 1.0])[:3] - fk(ur5e.robot, q, ur5e.model.nominal)[:3, 3])
                for m, q in zip(meas.position, Q)]
        np.testing.assert_allclose(got[f"{name}_position_mm"], np.array(want) * 1e3, rtol=1e-7, atol=1e-9)
    assert got["compensated"]["position_mm"]["mean"] < 0.05 * got["uncompensated"]["position_mm"]["mean"]
    if frame == "measurement":  # noise-free measurements = the truth check
        truth_err = compensation_errors(ur5e, res, calibrated.p, truth)
        np.testing.assert_allclose(got["compensated_position_mm"], truth_err["compensated_position_mm"], atol=1e-9)
    with pytest.raises(oc.OptcalError, match="measured row 1: its joints are not the compensated program's"):
        measured_errors(ur5e, res, calibrated.p, compensated=before)
    with pytest.raises(oc.OptcalError, match="19 measured rows"):
        measured_errors(ur5e, res, calibrated.p, compensated=oc.simulate_measurements(ur5e, res.q[1:], truth))
    # a program with a failed target: measured without it (19 rows) or with every row (20), the same errors
    res.target_status[0] = "singular"
    full = measured_errors(ur5e, res, calibrated.p, compensated=after)
    short = measured_errors(ur5e, res, calibrated.p, compensated=oc.simulate_measurements(ur5e, res.q[1:], truth,
                                                                                          noise="none"))
    np.testing.assert_allclose(full["compensated_position_mm"], got["compensated_position_mm"][1:], rtol=1e-12)
    np.testing.assert_allclose(short["compensated_position_mm"], full["compensated_position_mm"], rtol=1e-9)


def test_cli_measurements_before_and_after(capsys, tmp_path, files, ur5e, truth):
    from optcal.measurements import write_measurements

    d, Q = files
    argv = ["compensate", "ur5e", "--params", str(d / "params.json"), "--targets", str(d / "program.csv")]
    code, _, err = run(capsys, *argv, "--out", str(tmp_path / "c.json"))
    assert code == 0, err
    qc = np.radians([t["q_deg"] for t in json.loads((tmp_path / "c.json").read_text())["targets"]])
    write_measurements(tmp_path / "reached.csv", ur5e, oc.simulate_measurements(ur5e, qc, truth, noise="tracker",
                                                                                 rng=4))
    write_measurements(tmp_path / "before.csv", ur5e, oc.simulate_measurements(ur5e, Q, truth, noise="tracker", rng=5))
    code, out, err = run(capsys, *argv, "--out", str(tmp_path / "c2.json"), "--measurements",
                         str(tmp_path / "reached.csv"), "--measurements-before", str(tmp_path / "before.csv"))
    assert code == 0, err
    assert "measured error at the 8 compensated targets (original " in out and "in the robot's base frame" in out
    m = json.loads((tmp_path / "c2.json").read_text())["measured"]
    assert m["compensated"]["position_mm"]["mean"] < 0.1 * m["uncompensated"]["position_mm"]["mean"]
    _exit2_nothing_written(capsys, tmp_path, [*argv, "--measurements", str(tmp_path / "before.csv")],
                           "its joints are not the compensated program's")


def test_compensated_csv_reads_back_as_configurations(capsys, tmp_path, files, ur5e):
    """The compensated program is a configuration CSV: read_configurations and optcal plan --design take it."""
    from optcal.io import read_configurations

    d, Q = files
    out = tmp_path / "compensated.csv"
    code, _, err = run(capsys, "compensate", "ur5e", "--params", str(d / "params.json"), "--targets",
                       str(d / "program.csv"), "--out", str(out))
    assert code == 0, err
    head = out.read_text().splitlines()[0].split(",")
    assert "status" in head and "dq1_deg" in head and "reason" in head
    q_file = read_configurations(out, ur5e)
    q_json = np.radians([t["q_deg"] for t in compensation_dict_from_cli(capsys, d)["targets"]])
    np.testing.assert_allclose(q_file, q_json, atol=1e-10)
    code, _, err = run(capsys, "plan", "ur5e", "--design", str(out), "--out", str(tmp_path / "plan.csv"))
    assert code == 0, err
    assert len((tmp_path / "plan.csv").read_text().splitlines()) == 1 + len(Q)


def compensation_dict_from_cli(capsys, d):
    code, out, err = run(capsys, "compensate", "ur5e", "--params", str(d / "params.json"), "--targets",
                         str(d / "program.csv"), "--out", str(d / "again.json"), "--json")
    assert code == 0, err
    return json.loads(out)


def test_params_without_problem_are_refused_by_export_and_compensate(capsys, tmp_path, files):
    """panda's identified parameters but two exist in ur5e: a file that does not name its problem is refused."""
    panda = oc.load_problem("panda")
    ur5e_names = oc.load_problem("ur5e").robot.parameter_names
    values = {n: float(v) for n, v in zip(panda.robot.parameter_names, panda.model.nominal)
              if n in panda.parameters and n in ur5e_names}
    assert len(values) == len(panda.parameters) - 2  # all of panda's identified ones but alpha7, a7
    (tmp_path / "anon.json").write_text(json.dumps({"parameters": values}))
    assert oc.io.read_parameter_file(tmp_path / "anon.json", oc.load_problem("ur5e")).shape  # accepted elsewhere
    d, _ = files
    _exit2_nothing_written(capsys, tmp_path, ["compensate", "ur5e", "--params", str(tmp_path / "anon.json"),
                                              "--targets", str(d / "program.csv")],
                           'does not name its problem (no "problem" key)')
    _exit2_nothing_written(capsys, tmp_path, ["export-model", "ur5e", "--params", str(tmp_path / "anon.json"),
                                              "--format", "urdf"],
                           'does not name its problem (no "problem" key)')


def test_the_gauge_joint_1_zero_and_d1_are_the_tracker_placement_in_the_base_frame(ur5e):
    """The documented blind spot: a real zero offset of joint 1 and a d1 error are identified as the tracker's
    placement (base_rz, base_z; theta1, d1 are not identified), so the base-frame compensation leaves them,
    and the measurement-frame one corrects them."""
    names = ur5e.robot.parameter_names
    p_true = ur5e.model.nominal.copy()
    p_true[names.index("theta1")] += math.radians(0.05)
    p_true[names.index("d1")] += 1e-3
    Q, _ = sample_admissible(ur5e, 40, rng=5)
    fit = oc.identify(ur5e, oc.simulate_measurements(ur5e, Q, p_true, noise="none"), method="lls")
    dp = fit.p - ur5e.model.nominal
    np.testing.assert_allclose(abs(dp[names.index("base_rz")]), math.radians(0.05), rtol=1e-6)
    np.testing.assert_allclose(abs(dp[names.index("base_z")]), 1e-3, rtol=1e-6)
    targets = _well_inside(ur5e, 10, rng=24)
    base = compensate(ur5e, fit.p, targets)
    assert base.success and np.abs(base.correction).max() < 1e-8
    err = compensation_errors(ur5e, base, fit.p, p_true)
    # independent: the true robot's base-frame error at the program, numpy FK
    rb, p_nom = ur5e.robot, ur5e.model.nominal
    want = [np.linalg.norm(ref_fk_base(rb, q, p_true)[:3, 3] - ref_fk_base(rb, q, p_nom)[:3, 3]) for q in targets]
    np.testing.assert_allclose(err["compensated_position_mm"], np.array(want) * 1e3, rtol=1e-6)
    assert min(want) > 0.9e-3  # at least the 1 mm of d1: not compensated
    meas = compensation_errors(ur5e, compensate(ur5e, fit.p, targets, frame="measurement"), fit.p, p_true)
    assert meas["compensated"]["position_mm"]["max"] < 1e-5


@pytest.mark.parametrize("extra, match", [
    (["--speed", "1e-300"], "URScript joint speed"),
    (["--speed", "1e308"], "URScript joint speed"),
    (["--acceleration", "1e308"], "URScript joint acceleration"),
    (["--move", "movel", "--speed", "1e308"], "URScript tool speed 1e+308 m/s is outside"),
    (["--move", "movel", "--speed", "1e-300"], "URScript tool speed"),
    (["--move", "movel", "--acceleration", "50"], "URScript tool acceleration 50 m/s² is outside"),
])
def test_cli_urscript_numbers_are_bounded_like_plans(capsys, tmp_path, files, extra, match):
    """Every robot-facing number of a compensated program lies within what the controller accepts (the bounds
    of optcal.export: joint speed/acceleration as for plans, tool speed/acceleration for movel): before, any
    positive float was written (v=0.0 for 1e-300, a 309-digit speed for 1e308)."""
    d, _ = files
    out = tmp_path / "c.script"
    code, stdout, err = run(capsys, "compensate", "ur5e", "--params", str(d / "params.json"), "--targets",
                            str(d / "program.csv"), "--out", str(out), *extra)
    assert code == 2 and not out.exists() and stdout == ""
    assert len(err.strip().splitlines()) == 1 and match in err, err
