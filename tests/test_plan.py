"""Measurement plans: the order against brute force and closed forms, the exports parsed back, the CLI."""

import csv
import io
import itertools
import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import optcal as oc
from optcal.cli import main
from optcal.export import EXPORTERS, export_plan, is_universal_robot, plan_csv, plan_json, urscript
from optcal.plan import home_configuration, joint_speeds, order_plan
from optcal.simulation import random_configurations

deg = math.pi / 180


@pytest.fixture(scope="module")
def ur5e():
    return oc.load_problem("ur5e")


@pytest.fixture(scope="module")
def slider():
    """A 3-joint arm with a prismatic middle joint (stroke 0.4 m), to check the unit handling."""
    robot = oc.robot_from_table("slider", [(0, 0.3, 0, 0, 0), (90 * deg, 0.1, 0, 0.2, 0), (0, 0.2, 0, 0, 0)],
                                kinds=("revolute", "prismatic", "revolute"),
                                limits=[(-math.pi, math.pi), (0.0, 0.4), (-math.pi, math.pi)])
    return oc.Problem(name="slider", robot=robot, parameters=("a1", "a2"), measurement="position")


def _uniform(problem, n, rng):
    lims = problem.robot.limits
    return rng.uniform(lims[:, 0], lims[:, 1], size=(n, problem.n_joints))


# ---------------------------------------------------------------------------------------------
# an independent reference: plain numpy edge costs and every permutation


def _edges(A, B, metric, speeds, weights):
    diff = np.abs(A - B)
    return (diff / speeds).max(axis=-1) if metric == "time" else (diff * weights).sum(axis=-1)


def _brute_force(Q, start, back, metric, speeds, weights):
    n = len(Q)
    perms = np.array(list(itertools.permutations(range(n))))
    P = Q[perms]  # (n!, n, d)
    cost = _edges(P[:, 1:], P[:, :-1], metric, speeds, weights).sum(axis=1)
    if start is not None:
        cost = cost + _edges(P[:, 0], start, metric, speeds, weights)
        if back:
            cost = cost + _edges(P[:, -1], start, metric, speeds, weights)
    return float(cost.min())


def _cost(Q, start, back, metric, speeds, weights):
    ends = [] if start is None else [np.asarray(start)[None]]
    W = np.concatenate(ends + [Q] + (ends if back else []))
    return float(_edges(W[1:], W[:-1], metric, speeds, weights).sum())


def test_small_plans_reach_the_brute_force_optimum(ur5e, slider):
    """120 random instances of 3-8 configurations, both metrics, free / fixed start, with / without return,
    revolute and prismatic joints, equal and unequal speeds: the plan's travel is the brute-force optimum
    (to 1e-12 relative); none is longer than the design's order. (100 restarts instead of the default 1000
    to keep the test short; without any restart 1 of 150 8-configuration instances missed by 0.7 %.)"""
    rng = np.random.default_rng(2024)
    worst = 0.0
    for k in range(120):
        problem = (ur5e, slider)[k % 2]
        n = int(rng.integers(3, 9))
        Q = _uniform(problem, n, rng)
        metric = ("time", "distance")[(k // 2) % 2]
        mode = (k // 4) % 3  # free start, fixed start, fixed start and back
        start = None if mode == 0 else (home_configuration(problem) if k % 3 else _uniform(problem, 1, rng)[0])
        speeds = None if k % 5 else rng.uniform(0.5, 2.0, problem.n_joints)
        plan = order_plan(problem, Q, start=start, return_to_start=mode == 2, metric=metric, speeds=speeds, rng=k,
                          kicks=100)
        v = plan.speeds
        w = np.array([1.0 if j.kind == "revolute" else math.pi / (j.limits[1] - j.limits[0])
                      for j in problem.robot.joints])
        best = _brute_force(Q, start, mode == 2, metric, v, w)
        got = _cost(Q[list(plan.order)], start, mode == 2, metric, v, w)
        assert got == pytest.approx(plan.travel_after, rel=1e-12)
        assert plan.travel_before == pytest.approx(_cost(Q, start, mode == 2, metric, v, w), rel=1e-12)
        assert sorted(plan.order) == list(range(n))
        np.testing.assert_array_equal(plan.Q, Q[list(plan.order)])
        worst = max(worst, got / best - 1)
        assert plan.travel_after <= plan.travel_before * (1 + 1e-12)
    assert worst <= 1e-12


def _milp_optimum(C):
    """Exact shortest Hamiltonian cycle of the cost matrix C (N, N) through node 0, by integer programming
    (scipy's HiGHS): x_ij ∈ {0, 1}, one edge out of and into every node, Miller-Tucker-Zemlin ordering
    u_i − u_j + (N − 1) x_ij ≤ N − 2 against subtours. An open path is a cycle through a node 0 whose edges
    cost nothing (free ends) or whose incoming edges cost nothing (a fixed start without return)."""
    import scipy.sparse as sp
    from scipy.optimize import Bounds, LinearConstraint, milp

    N = len(C)
    nx = N * N
    A = sp.lil_matrix((2 * N + (N - 1) ** 2, nx + N))
    lo, hi, k = [], [], 0
    for i in range(N):
        for j in range(N):
            if i != j:
                A[k, i * N + j] = 1
                A[k + 1, j * N + i] = 1
        lo += [1, 1]
        hi += [1, 1]
        k += 2
    for i in range(1, N):
        for j in range(1, N):
            if i != j:
                A[k, nx + i], A[k, nx + j], A[k, i * N + j] = 1, -1, N - 1
            lo.append(-np.inf)
            hi.append(N - 2 if i != j else np.inf)
            k += 1
    ub = np.concatenate([1.0 - np.eye(N).ravel(), np.full(N, N - 1.0)])
    lb = np.concatenate([np.zeros(nx), [0.0], np.ones(N - 1)])
    res = milp(np.concatenate([C.ravel(), np.zeros(N)]), constraints=LinearConstraint(A.tocsr(), lo, hi),
               integrality=np.r_[np.ones(nx), np.zeros(N)], bounds=Bounds(lb, ub),
               options={"time_limit": 60, "mip_rel_gap": 0})
    assert res.status == 0, res.message
    return res.fun


@pytest.mark.parametrize("metric, mode", [("distance", 0), ("time", 1), ("time", 2)])
def test_twenty_configurations_reach_the_integer_programming_optimum(ur5e, metric, mode):
    """Beyond brute force: n = 20 against the exact optimum of an integer program. (Measured on 24 random UR5e
    instances of 20-60 configurations, both metrics and all start modes: 14 of 23 proven optima reached
    exactly, the others within 0.21 %.)"""
    rng = np.random.default_rng(100 + mode)
    Q = _uniform(ur5e, 20, rng)
    h = home_configuration(ur5e)
    P = np.vstack([h, Q])
    C = _edges(P[:, None], P[None], metric, np.ones(6), np.ones(6))
    if mode == 0:
        C[0, :] = C[:, 0] = 0.0
    elif mode == 1:
        C[:, 0] = 0.0
    best = _milp_optimum(C)
    plan = order_plan(ur5e, Q, metric=metric, start=None if mode == 0 else h, return_to_start=mode == 2)
    assert plan.travel_after == pytest.approx(best, rel=1e-6)


def test_default_speeds_and_weights(slider):
    """Equal speeds: the time metric is the largest joint difference [rad]; a prismatic joint's stroke (0.4 m)
    counts as π rad in both metrics."""
    Q = np.array([[0.0, 0.0, 0.0], [0.3, 0.1, -0.2]])
    plan = order_plan(slider, Q)
    np.testing.assert_allclose(plan.weights, [1.0, math.pi / 0.4, 1.0])
    np.testing.assert_allclose(plan.speeds, [1.0, 0.4 / math.pi, 1.0])
    assert plan.time_after == pytest.approx(max(0.3, 0.1 * math.pi / 0.4, 0.2), rel=1e-15)
    assert plan.distance_after == pytest.approx(0.3 + 0.1 * math.pi / 0.4 + 0.2, rel=1e-15)
    np.testing.assert_allclose(plan.joint_travel_after, [0.3, 0.1, 0.2], rtol=1e-15)
    timed = order_plan(slider, Q, speeds=joint_speeds(slider, 0.5))  # 0.5 rad/s: seconds
    assert timed.unit == "s" and timed.time_after == pytest.approx(2 * plan.time_after, rel=1e-15)


def test_a_line_of_configurations_is_sorted(ur5e):
    """Closed form: configurations that differ in one joint only are visited in sorted order (either way),
    travel max − min; from a start at one end, towards the other; with return, twice the span."""
    values = np.radians([50.0, -120.0, 10.0, 170.0, -60.0, 90.0, -10.0, 130.0, -170.0, 30.0, 70.0, -90.0])
    Q = np.tile(np.radians([0.0, -90.0, 45.0, 0.0, 30.0, 0.0]), (len(values), 1))
    Q[:, 0] = values
    plan = order_plan(ur5e, Q, metric="distance")
    seq = plan.Q[:, 0]
    assert np.all(np.diff(seq) > 0) or np.all(np.diff(seq) < 0)
    assert plan.travel_after == pytest.approx(np.ptp(values), rel=1e-14)
    start = Q[0].copy()
    start[0] = np.radians(-180.0)
    from_end = order_plan(ur5e, Q, start=start, metric="time")
    assert np.all(np.diff(from_end.Q[:, 0]) > 0)
    assert from_end.travel_after == pytest.approx(values.max() - start[0], rel=1e-14)
    back = order_plan(ur5e, Q, start=start, return_to_start=True)
    assert back.travel_after == pytest.approx(2 * (values.max() - start[0]), rel=1e-14)


@settings(max_examples=25)
@given(n=st.integers(1, 40), seed=st.integers(0, 2**31 - 1), metric=st.sampled_from(["time", "distance"]),
       start=st.booleans())
def test_never_longer_than_the_design_order(ur5e, n, seed, metric, start):
    rng = np.random.default_rng(seed)
    Q = _uniform(ur5e, n, rng)
    plan = order_plan(ur5e, Q, metric=metric, start="home" if start else None, rng=seed, kicks=20)
    assert plan.travel_after <= plan.travel_before * (1 + 1e-12)
    assert sorted(plan.order) == list(range(n))
    assert plan.n == n and plan.n_distinct == n


def test_an_optimal_design_order_is_kept(ur5e):
    """A design already in the best order (a line, sorted) comes back no longer than it went in."""
    Q = np.tile(np.radians([0.0, -90.0, 45.0, 0.0, 30.0, 0.0]), (10, 1))
    Q[:, 3] = np.radians(np.linspace(-150, 150, 10))
    plan = order_plan(ur5e, Q)
    assert plan.travel_after == pytest.approx(plan.travel_before, rel=1e-14)
    assert plan.saving_percent == pytest.approx(0.0, abs=1e-10)


def test_same_seed_same_plan_and_repeats(ur5e):
    rng = np.random.default_rng(3)
    Q = _uniform(ur5e, 25, rng)
    Q = np.concatenate([Q, Q[[2, 7, 7]]])  # three repeats: 25 distinct of 28
    a = order_plan(ur5e, Q, rng=5, kicks=100)
    b = order_plan(ur5e, Q, rng=5, kicks=100)
    c = order_plan(ur5e, Q, rng=np.random.default_rng(5), kicks=100)
    assert a.order == b.order == c.order and a.travel_after == b.travel_after
    assert a.n == 28 and a.n_distinct == 25
    pos = {i: a.order.index(i) for i in range(28)}
    # a repeat costs nothing next to its twin, so the best path keeps twins together
    assert abs(pos[25] - pos[2]) == 1
    assert {abs(pos[26] - pos[7]), abs(pos[27] - pos[7]), abs(pos[26] - pos[27])} <= {1, 2}
    assert a.message.startswith("28 configurations (25 distinct)")
    assert "(25 distinct)" in urscript(ur5e, a)


def test_plan_from_a_design_result(ur5e, p4):
    Q = random_configurations(ur5e, 6, rng=0)
    design = oc.DesignResult(problem="ur5e", method="user", seed=None, n=6, joint_names=ur5e.joint_names, Q=Q,
                             indices={})
    plan = order_plan(ur5e, design)
    np.testing.assert_array_equal(plan.Q_design, Q)
    with pytest.raises(oc.OptcalError, match="made for problem 'ur5e', not 'paper_4dof'"):
        order_plan(p4, design)


@pytest.mark.parametrize("kwargs, message", [
    (dict(metric="length"), "unknown plan metric 'length'; expected one of time, distance"),
    (dict(start=[0.0] * 5), r"start must be 6 joint values \(SI\), got shape \(5,\)"),
    (dict(start="park"), "start must be a configuration .* or 'home'"),
    (dict(start=[0.0, 0.5, 0, 0, 0, 0]), "start configuration 1: joint q2 = 28.6479° is outside its limits"),
    (dict(return_to_start=True), "return_to_start needs a start configuration"),
    (dict(speeds=[1.0, -1, 1, 1, 1, 1]), "speeds must be one positive joint speed or 6 of them"),
    (dict(rng=-1), "seed must be a non-negative integer"),
    (dict(kicks=-2), r"kicks \(random restarts\) must be at least 0"),
])
def test_bad_input_is_one_clear_error(ur5e, kwargs, message):
    Q = random_configurations(ur5e, 5, rng=1)
    with pytest.raises(oc.OptcalError, match=message):
        order_plan(ur5e, Q, **kwargs)


def test_bad_configurations(ur5e):
    with pytest.raises(oc.OptcalError, match="outside its limits"):
        order_plan(ur5e, np.full((3, 6), -3.5))
    with pytest.raises(oc.OptcalError, match=r"non-empty table of shape \(n, 6\)"):
        order_plan(ur5e, np.zeros((0, 6)))


def test_plan_result_round_trip(ur5e):
    plan = order_plan(ur5e, random_configurations(ur5e, 9, rng=2), start="home", return_to_start=True)
    back = oc.PlanResult.from_dict(json.loads(oc.io.to_json(plan.to_dict())))
    assert back.order == plan.order and back.travel_after == plan.travel_after
    np.testing.assert_array_equal(back.Q, plan.Q)
    np.testing.assert_array_equal(back.start, plan.start)


# ---------------------------------------------------------------------------------------------
# exports, parsed back


@pytest.fixture(scope="module")
def ur_plan(ur5e):
    return order_plan(ur5e, random_configurations(ur5e, 12, rng=4), start="home", return_to_start=True, rng=0,
                      source="d.json")


_MOVEJ = re.compile(r"^\s*movej\(\[([^\]]*)\],\s*a=([-0-9.e]+),\s*v=([-0-9.e]+)\)\s*$")


def _parse_urscript(text):
    moves, sleeps, messages = [], [], []
    for line in text.splitlines():
        m = _MOVEJ.match(line)
        if m:
            moves.append(([float(x) for x in m.group(1).split(",")], float(m.group(2)), float(m.group(3))))
        elif (s := re.match(r"^\s*sleep\(([-0-9.e]+)\)\s*$", line)):
            sleeps.append(float(s.group(1)))
        elif (t := re.match(r'^\s*textmsg\("(.*)"\)\s*$', line)):
            messages.append(t.group(1))
    return moves, sleeps, messages


def test_urscript_angles_equal_the_plan(ur5e, ur_plan):
    text = urscript(ur5e, ur_plan, dwell=3.5, speed=0.25, acceleration=0.5)
    lines = text.strip().splitlines()
    assert lines[0] == "def optcal_plan():" and lines[-1] == "end"
    moves, sleeps, messages = _parse_urscript(text)
    assert len(moves) == 12 + 2  # to the start, the 12 configurations, back to the start
    got = np.array([m[0] for m in moves])
    np.testing.assert_allclose(got[0], ur_plan.start, atol=1e-9, rtol=0)
    np.testing.assert_allclose(got[-1], ur_plan.start, atol=1e-9, rtol=0)
    np.testing.assert_allclose(got[1:-1], ur_plan.Q, atol=1e-9, rtol=0)
    assert all(a == 0.5 and v == 0.25 for _, a, v in moves)
    assert sleeps == [3.5] * 12
    rows = [int(re.search(r"configuration (\d+) of 12 \(design row (\d+)\)", m).group(2))
            for m in messages if "measure now" in m]
    assert rows == [i + 1 for i in ur_plan.order]
    lims = ur5e.robot.limits
    assert np.all((got >= lims[:, 0] - 1e-12) & (got <= lims[:, 1] + 1e-12))
    # defaults: 30 deg/s, 60 deg/s^2, 2 s
    moves, sleeps, _ = _parse_urscript(urscript(ur5e, ur_plan))
    assert moves[0][2] == pytest.approx(30 * deg, abs=1e-12) and moves[0][1] == pytest.approx(60 * deg, abs=1e-12)
    assert sleeps == [2.0] * 12


def test_urscript_is_for_ur_arms_only(ur5e, p4):
    assert is_universal_robot(ur5e) and is_universal_robot(oc.load_problem("ur5_urdf"))
    assert not is_universal_robot(p4) and not is_universal_robot(oc.load_problem("puma560"))
    plan = order_plan(p4, p4.candidates()[[0, 100, 2000]])
    with pytest.raises(oc.OptcalError, match=r"URScript is for Universal Robots arms .*'paper_4dof' is a "
                                             r"4-joint revolute robot"):
        urscript(p4, plan)
    with pytest.raises(oc.OptcalError, match="dwell"):
        urscript(ur5e, order_plan(ur5e, random_configurations(ur5e, 3, rng=0)), dwell=-1)


def test_urscript_names_cannot_inject_lines(ur5e):
    plan = order_plan(ur5e, random_configurations(ur5e, 3, rng=0), source="d.json\n  movej([9, 9, 9, 9, 9, 9])")
    moves, _, _ = _parse_urscript(urscript(ur5e, plan))
    assert len(moves) == 3


def test_urscript_refuses_angles_outside_the_limits(ur5e, ur_plan):
    import dataclasses

    bad = dataclasses.replace(ur_plan, Q=ur_plan.Q.copy())
    bad.Q[3, 1] = 0.2  # the shoulder above 0 deg: outside ur5e's [-180, 0] deg
    with pytest.raises(oc.OptcalError, match="plan configuration 4: joint q2 = 11.4592° is outside its limits"):
        urscript(ur5e, bad)


def test_csv_export(ur5e, ur_plan):
    rows = list(csv.reader(io.StringIO(plan_csv(ur5e, ur_plan))))
    assert rows[0] == ["step", "design_row"] + [f"q{j}_deg" for j in range(1, 7)]
    body = np.array(rows[1:], dtype=float)
    np.testing.assert_array_equal(body[:, 0], np.arange(1, 13))
    np.testing.assert_array_equal(body[:, 1], np.array(ur_plan.order) + 1)
    np.testing.assert_allclose(np.radians(body[:, 2:]), ur_plan.Q, atol=1e-10, rtol=0)


def test_csv_export_reads_back_as_configurations(ur5e, ur_plan, slider, tmp_path):
    path = tmp_path / "plan.csv"
    path.write_text(plan_csv(ur5e, ur_plan))
    np.testing.assert_allclose(oc.read_configurations(path, ur5e), ur_plan.Q, atol=1e-10, rtol=0)
    Q = np.array([[0.1, 0.05, -0.2], [0.3, 0.35, 0.4], [-0.5, 0.2, 0.0]])
    plan = order_plan(slider, Q)
    text = plan_csv(slider, plan)
    assert text.splitlines()[0] == "step,design_row,q1_deg,q2_m,q3_deg"  # a prismatic joint in metres
    path.write_text(text)
    np.testing.assert_allclose(oc.read_configurations(path, slider), plan.Q, atol=1e-9, rtol=0)
    data = json.loads(plan_json(slider, plan))
    np.testing.assert_allclose(np.array(data["configurations_deg"])[:, 1], plan.Q[:, 1], rtol=1e-15)


def test_json_export(ur5e, ur_plan):
    data = json.loads(plan_json(ur5e, ur_plan))
    assert data["problem"] == "ur5e" and data["source_design"] == "d.json" and data["n_distinct"] == 12
    assert data["order"] == [i + 1 for i in ur_plan.order]
    np.testing.assert_array_equal(data["configurations_rad"], ur_plan.Q)
    np.testing.assert_allclose(np.radians(data["configurations_deg"]), ur_plan.Q, atol=1e-14)
    np.testing.assert_allclose(np.radians(data["start_deg"]), home_configuration(ur5e), atol=1e-14)
    t = data["travel"]
    assert t["before"] == ur_plan.travel_before and t["after"] == ur_plan.travel_after < t["before"]
    assert sum(t["joint_travel_after"]) * 1.0 == pytest.approx(ur_plan.distance_after, rel=1e-12)


def test_register_an_exporter(ur5e, ur_plan, tmp_path):
    def rapid(problem, plan, *, zone="fine"):
        moves = [f"    MoveAbsJ [[{', '.join(f'{v:.6f}' for v in np.degrees(q))}], [9E9,9E9,9E9,9E9,9E9,9E9]]"
                 f" \\NoEOffs, v100, {zone}, tool0;" for q in plan.Q]
        return "MODULE optcal\n  PROC main()\n" + "\n".join(moves) + "\n  ENDPROC\nENDMODULE\n"

    oc.register_exporter("rapid", rapid)
    try:
        text = export_plan(ur5e, ur_plan, "rapid", zone="z0")
        assert text.count("MoveAbsJ") == 12 and "z0" in text
        out = tmp_path / "plan.mod"
        design = tmp_path / "d.csv"
        oc.write_configurations_csv(design, ur5e, ur_plan.Q_design)
        assert main(["plan", "ur5e", "--design", str(design), "--format", "rapid", "--out", str(out)]) == 0
        assert out.read_text().count("MoveAbsJ") == 12
    finally:
        EXPORTERS.pop("rapid")
    with pytest.raises(oc.OptcalError, match="unknown plan format 'rapid'; expected one of csv, json, urscript"):
        export_plan(ur5e, ur_plan, "rapid")
    with pytest.raises(oc.OptcalError, match="exporter name"):
        oc.register_exporter("Bad Name", rapid)


# ---------------------------------------------------------------------------------------------
# the figure


def test_plot_plan_shows_the_sequences_and_the_cumulative_travel(ur_plan):
    from optcal.plots import plot_plan

    fig = plot_plan(ur_plan)
    before, after, cumulative = fig.get_axes()
    for ax, ordered in ((before, False), (after, True)):
        W = ur_plan.waypoints(ordered)
        for j in range(6):
            (line,) = [ln for ln in ax.get_lines() if ln.get_label() == f"q{j + 1}"]
            np.testing.assert_allclose(line.get_ydata(), np.degrees(W[:, j]), rtol=1e-14)
    ends = {ln.get_label(): ln.get_ydata()[-1] for ln in cumulative.get_lines()}
    assert ends["design order"] == pytest.approx(ur_plan.travel_before, rel=1e-12)
    assert ends["planned order"] == pytest.approx(ur_plan.travel_after, rel=1e-12)


# ---------------------------------------------------------------------------------------------
# the command line


@pytest.fixture()
def design_json(ur5e, tmp_path):
    Q = random_configurations(ur5e, 10, rng=8)
    design = oc.DesignResult(problem="ur5e", method="user", seed=None, n=10, joint_names=ur5e.joint_names, Q=Q,
                             indices={})
    path = tmp_path / "d.json"
    oc.write_json(path, design.to_dict())
    return path


def test_cli_plan_writes_every_format(ur5e, design_json, tmp_path, capsys):
    out = tmp_path / "plan.script"
    png = tmp_path / "plan.png"
    assert main(["plan", "ur5e", "--design", str(design_json), "--out", str(out), "--start", "home", "--return",
                 "--dwell", "1.5", "--speed", "20", "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "10 configurations (10 distinct)" in text and "move time [s at 20 deg/s]" in text
    Q = oc.read_configurations(design_json, ur5e)
    plan = order_plan(ur5e, Q, start="home", return_to_start=True, speeds=20 * deg, rng=0)
    moves, sleeps, _ = _parse_urscript(out.read_text())
    np.testing.assert_allclose([m[0] for m in moves[1:-1]], plan.Q, atol=1e-9, rtol=0)
    assert sleeps == [1.5] * 10 and moves[0][2] == pytest.approx(20 * deg, abs=1e-12)
    assert f"{plan.time_before:.1f}" in text and f"{plan.time_after:.1f}" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["plan", "ur5e", "--design", str(design_json), "--out", str(tmp_path / "p.csv"), "--metric",
                 "distance", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["metric"] == "distance" and data["n"] == 10
    rows = list(csv.reader((tmp_path / "p.csv").open()))
    assert [int(r[1]) for r in rows[1:]] == data["order"]
    assert main(["plan", "ur5e", "--design", str(design_json), "--out", str(tmp_path / "p.json")]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["problem"] == "ur5e"


@pytest.mark.parametrize("extra, message", [
    (["--format", "krl"], "unknown --format 'krl'; expected one of csv, json, urscript"),
    (["--out", "OUT/plan.txt"], "cannot tell the export format from"),
    (["--start", "0,-90,0"], r"--start must be 'home' or 6 comma-separated finite joint values \(q1_deg, .*got 3"),
    (["--start", "0,-90,0,0,0,x"], r"--start must be 'home' or 6 comma-separated joint values \(q1_deg"),
    (["--start", "0,45,0,0,0,0"], "start configuration 1: joint q2 = 45° is outside its limits"),
    (["--return"], "--return needs --start"),
    (["--metric", "fast"], r"argument --metric: invalid choice: 'fast' \(choose from 'time', 'distance'\)"),
    (["--speed", "0"], "argument --speed: value must be positive, got 0"),
    (["--dwell", "-1"], "argument --dwell: value must be at least 0"),
    (["--seed", "-3"], "argument --seed: value must be at least 0"),
    # what a UR controller accepts (optcal.export.UR_BOUNDS)
    (["--speed", "1e-300"], r"URScript joint speed 1e-300 °/s is outside what a UR controller accepts: 0.1 to 180 °/s"),
    (["--speed", "1e308"], r"URScript joint speed 1e\+308 °/s is outside .*: 0.1 to 180 °/s"),
    (["--speed", "181"], r"URScript joint speed 181 °/s is outside"),
    (["--acceleration", "1e308"], r"URScript joint acceleration 1e\+308 °/s² is outside .*: 0.1 to 286.479 °/s²"),
    (["--acceleration", "0.01"], r"URScript joint acceleration 0.01 °/s² is outside"),
    (["--dwell", "1e308"], r"URScript dwell 1e\+308 s is outside .*: 0.002 \(or 0\) to 3600 s"),
    (["--dwell", "1e-300"], r"URScript dwell 1e-300 s is outside"),
    (["--out", "OUT/plan.png", "--format", "csv", "--plot", "OUT/plan.png"], "--out and --plot name the same file"),
    (["--format", "csv", "--dwell", "2"], "--dwell and --acceleration apply to --format urscript only"),
    (["--out", "OUT/missing/plan.csv"], "directory .*missing does not exist"),
    (["--plot", "OUT/plan.xyz"], "unknown image format 'xyz'"),
])
def test_cli_bad_input_writes_nothing(design_json, tmp_path, capsys, extra, message):
    extra = [e.replace("OUT", str(tmp_path)) for e in extra]
    args = ["plan", "ur5e", "--design", str(design_json), "--out", str(tmp_path / "plan.script")]
    if "--out" in extra:
        args = args[:-2]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(args + extra) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("optcal plan: error: ") and re.search(message, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_cli_refuses_a_non_ur_robot_and_a_foreign_design(design_json, tmp_path, capsys, p4):
    d4 = tmp_path / "d4.csv"
    oc.write_configurations_csv(d4, p4, p4.candidates()[[0, 50, 900, 4000]])
    out = tmp_path / "plan.script"
    assert main(["plan", "paper_4dof", "--design", str(d4), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "URScript is for Universal Robots arms" in err and "4-joint" in err
    assert main(["plan", "ur5", "--design", str(design_json), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the design was made for problem 'ur5e', not 'ur5'" in err
    assert not out.exists()
    assert main(["plan", "paper_4dof", "--design", str(d4), "--out", str(tmp_path / "p4.csv")]) == 0


# ---------------------------------------------------------------------------------------------
# the local search ends in a local optimum of both neighbourhoods, checked by explicit enumeration


def _path_len(p, D):
    return sum(D[a, b] for a, b in zip(p[:-1], p[1:]))


def _every_neighbour(p):
    """Every 2-opt reversal and Or-opt move (runs of 1-3, either way round) of the interior, as new lists."""
    m = len(p)
    for i in range(1, m - 1):
        for j in range(i + 1, m - 1):
            yield p[:i] + p[i:j + 1][::-1] + p[j + 1:]
    for L in (1, 2, 3):
        for i in range(1, m - L):
            seg, rest = p[i:i + L], p[:i] + p[i + L:]
            for at in range(1, len(rest)):
                for s in (seg, seg[::-1]):
                    yield rest[:at] + s + rest[at:]


@pytest.mark.parametrize("fixed", [False, True])
def test_local_search_reaches_a_local_optimum(fixed):
    from optcal.plan import _local_search

    rng = np.random.default_rng(11 + fixed)
    n = 16
    for metric in ("time", "distance"):
        for _ in range(3):
            X = rng.uniform(-3, 3, size=(n + 1, 3))
            D = np.zeros((n + 2, n + 2))
            D[:n + 1, :n + 1] = _edges(X[:, None], X[None], metric, np.ones(3), np.ones(3))
            first, last = (n, n) if fixed else (n + 1, n + 1)  # start and back, or two free ends
            p0 = [first] + list(rng.permutation(n)) + [last]
            p, moves = _local_search(p0, D, 1e-12)
            p = [int(v) for v in p]
            assert p[0] == first and p[-1] == last and sorted(p[1:-1]) == list(range(n)) and moves > 0
            length = _path_len(p, D)
            assert length < _path_len(p0, D)
            assert min(_path_len(q, D) for q in _every_neighbour(p)) >= length - 1e-12


def test_urscript_numbers_within_the_controller_bounds(ur5e, ur_plan):
    """The bounds themselves are accepted and written exactly; a dwell of 0 is allowed (no sleep wait)."""
    from optcal.export import UR_BOUNDS

    lo, hi = UR_BOUNDS["speed"]
    assert math.isclose(math.degrees(lo), 0.1) and math.isclose(math.degrees(hi), 180.0)
    text = urscript(ur5e, ur_plan, speed=hi, acceleration=UR_BOUNDS["acceleration"][1], dwell=3600.0)
    assert "a=5.0, v=3.14159265359)" in text and "sleep(3600.0)" in text
    text = urscript(ur5e, ur_plan, speed=lo, dwell=0)
    assert "v=0.001745329252)" in text and "sleep(0.0)" in text
    for kw in (dict(speed=hi * 1.001), dict(acceleration=5.001), dict(dwell=3600.5), dict(dwell=0.001)):
        with pytest.raises(oc.OptcalError, match="is outside what a UR controller accepts"):
            urscript(ur5e, ur_plan, **kw)


# --------------------------------------------------------------------------------------------- large plans

def _nn_cost(Q, start, metric, speeds, weights):
    """Travel of the greedy nearest-neighbour path (written here with plain numpy), from ``start`` when given,
    else from the configuration with the smallest summed travel to all others (the heuristic's own start)."""
    D = _edges(Q[:, None], Q[None], metric, speeds, weights)
    n = len(Q)
    cur = int(np.argmin(_edges(Q, start, metric, speeds, weights))) if start is not None else int(np.argmin(D.sum(1)))
    left = np.ones(n, bool)
    left[cur] = False
    total = 0.0 if start is None else float(_edges(Q[cur], start, metric, speeds, weights))
    for _ in range(n - 1):
        nxt = int(np.argmin(np.where(left, D[cur], np.inf)))
        total += D[cur, nxt]
        left[nxt] = False
        cur = nxt
    return total


@pytest.mark.parametrize("start", [None, "home"])
def test_a_2000_configuration_plan_takes_seconds_and_beats_nearest_neighbour(ur5e, start):
    """Above LARGE_PLAN configurations: the heuristic's order is a permutation of the design rows, its travel
    (recomputed here) no longer than the nearest-neighbour path's, and it takes seconds (was > 600 s)."""
    import time

    from optcal.plan import LARGE_PLAN

    lims = ur5e.robot.limits
    Q = np.random.default_rng(7).uniform(lims[:, 0], lims[:, 1], (2000, 6))
    t = time.perf_counter()
    plan = order_plan(ur5e, Q, start=start, rng=0)
    assert time.perf_counter() - t < 60
    assert 2000 > LARGE_PLAN and sorted(plan.order) == list(range(2000))
    np.testing.assert_array_equal(plan.Q, Q[list(plan.order)])
    s = home_configuration(ur5e) if start else None
    ours = _cost(plan.Q, s, False, "time", plan.speeds, plan.weights)
    assert math.isclose(ours, plan.travel_after, rel_tol=1e-9)
    assert ours <= _nn_cost(Q, s, "time", plan.speeds, plan.weights) + 1e-9
    assert plan.travel_after < 0.5 * plan.travel_before
    again = order_plan(ur5e, Q, start=start, rng=0)
    assert again.order == plan.order  # deterministic


def test_small_plans_keep_the_exhaustive_search(ur5e, monkeypatch):
    """Up to LARGE_PLAN configurations the search with every nearest-neighbour start and restarts is used
    (the brute-force tests above hold for it); the large-plan heuristic is not called."""
    import optcal.plan as plan_mod

    def never(*args, **kwargs):
        raise AssertionError("the large-plan heuristic ran for a small plan")

    monkeypatch.setattr(plan_mod, "_large_search", never)
    lims = ur5e.robot.limits
    Q = np.random.default_rng(3).uniform(lims[:, 0], lims[:, 1], (40, 6))
    plan = order_plan(ur5e, Q, rng=0)
    assert sorted(plan.order) == list(range(40)) and plan.kicks == plan_mod.default_kicks(40)


def test_a_plan_too_large_for_memory_is_refused(ur5e, monkeypatch):
    """The travel table has n² entries: more than MAX_PLAN configurations, or more than the memory holds, is one
    line before any allocation."""
    import optcal.plan as plan_mod
    from optcal import _checks

    assert plan_mod.MAX_PLAN == 20_000
    Q = np.zeros((6, 6))
    monkeypatch.setattr(plan_mod, "MAX_PLAN", 5)
    with pytest.raises(oc.OptcalError, match="6 configurations: a plan orders at most 5"):
        order_plan(ur5e, Q)
    monkeypatch.setattr(plan_mod, "MAX_PLAN", 20_000)
    monkeypatch.setattr(_checks, "available_memory", lambda: 1000)
    with pytest.raises(oc.OptcalError, match="the travel table of 6 configurations would take .* split the design"):
        order_plan(ur5e, Q)


def test_plan_takes_the_measurement_option_like_every_problem_command(tmp_path, capsys):
    """One set of PROBLEM options for every command (README's recipe keeps them in one variable): ``plan``
    refused ``--measurement``; it takes it now, and the plan of a position design is the same either way."""
    d = tmp_path / "d.csv"
    d.write_text("q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg\n0,-90,90,0,90,0\n30,-60,60,10,80,5\n-40,-120,100,0,60,0\n")
    outs = []
    for extra in ([], ["--measurement", "position"]):
        out = tmp_path / f"p{len(outs)}.csv"
        assert main(["plan", "ur5e_cell", *extra, "--design", str(d), "--out", str(out)]) == 0
        outs.append(out.read_text())
    capsys.readouterr()
    assert outs[0] == outs[1]
