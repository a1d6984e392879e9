"""The measurement cell (range, floor, acceptance cone, limits, separation) and distinct configurations.

Every check of a design recomputes the geometry with the plain-numpy forward kinematics of
``tests/reference.py`` (frame origins from truncated chains), never with optcal's model.
"""

import dataclasses
import json
import math

import casadi as ca
import numpy as np
import pytest

import optcal as oc
import reference as ref
from optcal.cli import main
from optcal.doe.polish import _lower, _polish_nlp, polish_design

deg = math.pi / 180


# -- an independent evaluation of the cell --------------------------------------------------------------


def _base_inverse(robot):
    """Inverse of the nominal tracker-to-base transform, numpy."""
    if robot.base is None:
        return np.eye(4)
    values = dict(zip(robot.parameter_names, robot.nominal))
    T = ref._frame(robot.base, [values[f"base_{k}"] for k in ("x", "y", "z", "rx", "ry", "rz")])
    return np.linalg.inv(T)


def numpy_geometry(robot, q):
    """Frame origins after the base (links 1..d, then the tool frame) and the tool rotation, robot base frame."""
    Binv = _base_inverse(robot)
    points = []
    for k in range(1, robot.n_joints + 1):
        sub = dataclasses.replace(robot, joints=robot.joints[:k], tool=None, joint_labels=None)
        points.append((Binv @ ref.fk(sub, q[:k], sub.nominal))[:3, 3])
    T = Binv @ ref.fk(robot, q, robot.nominal)
    if robot.tool is not None:
        points.append(T[:3, 3])
    return np.array(points), T[:3, :3]


def violations(problem, Q, tol=1e-9):
    """Names of the cell constraints each configuration breaks (numpy FK), and the tracker used."""
    cell, robot = problem.cell, problem.robot
    tracker = (np.array(cell.tracker_position) if cell.tracker_position is not None
               else (_base_inverse(robot) @ np.array([0, 0, 0, 1.0]))[:3])
    lims = robot.limits.copy()
    if cell.limits is not None:
        lims[:, 0] = np.maximum(lims[:, 0], np.array(cell.limits)[:, 0])
        lims[:, 1] = np.minimum(lims[:, 1], np.array(cell.limits)[:, 1])
    out = []
    for q in np.asarray(Q):
        bad = set()
        if np.any(q < lims[:, 0] - tol) or np.any(q > lims[:, 1] + tol):
            bad.add("joint limits")
        P, R = numpy_geometry(robot, q)
        x = P[-1]
        if cell.floor is not None and np.min(P @ np.array(cell.floor_normal)) < cell.floor - tol:
            bad.add("floor")
        r = np.linalg.norm(x - tracker)
        if (cell.r_min is not None and r < cell.r_min - tol) or (cell.r_max is not None and r > cell.r_max + tol):
            bad.add("range")
        if cell.box is not None and (np.any(x < np.array(cell.box[0]) - tol) or np.any(x > np.array(cell.box[1]) + tol)):
            bad.add("box")
        if cell.cone_half_angle is not None:
            n = R @ np.array(cell.reflector_normal)
            angle = math.acos(np.clip(n @ (tracker - x) / np.linalg.norm(tracker - x), -1, 1))
            if angle > cell.cone_half_angle + tol:
                bad.add("cone")
        out.append(bad)
    return out, tracker


def pairwise_min(Q):
    Q = np.asarray(Q)
    return min(np.linalg.norm(Q[i] - Q[j]) for i in range(len(Q)) for j in range(i + 1, len(Q)))


# -- problems ------------------------------------------------------------------------------------------

SMALL = {"pose": ["a2", "a3", "d4", "base_x", "base_y", "base_z", "tool_x", "tool_y", "tool_z"],
         "position": ["a2", "a3", "d4", "base_x", "base_y", "base_z", "tool_x", "tool_y", "tool_z"]}


def cell_problem(measurement, **overrides):
    """ur5e_cell with a small declared set, so that a full design (shrink and polish) takes about a second."""
    return oc.load_problem("ur5e_cell", measurement=measurement, parameters=SMALL[measurement], **overrides)


def test_ur5e_cell_geometry_matches_numpy():
    problem = cell_problem("position")
    cell = problem.cell
    Q = oc.load_problem("ur5e").candidates()[::97]
    bad, tracker = violations(problem, Q)
    np.testing.assert_allclose(cell.tracker(problem), tracker, atol=1e-12)
    np.testing.assert_allclose(tracker, [2.5, 0.3, 0.5], atol=1e-12)   # the file's description of its cell
    ok = cell.feasible(problem, Q)
    assert np.array_equal(ok, [not b for b in bad])
    assert 0 < ok.sum() < len(Q)                       # the test sees both kinds
    report = cell.report(problem, Q)
    for name in ("floor", "cone"):
        assert report[name]["violations"] == sum(name in b for b in bad) > 0
    # margins: the floor margin is the lowest frame origin's height above the floor
    m = cell.margins(problem, Q[:5])
    for q, margin in zip(Q[:5], m["floor"]):
        P, _ = numpy_geometry(problem.robot, q)
        assert margin == pytest.approx(P[:, 2].min() - 0.05, abs=1e-12)


def test_ur5e_cell_pool_filtering_counts():
    problem = oc.load_problem("ur5e_cell")
    pool = oc.Pool(problem)
    f = pool.filtering
    Q = problem.candidates()
    assert f["candidates"] == len(Q) == 32400 and f["kept"] == pool.size
    bad, _ = violations(problem, Q[::50])            # a sample, by numpy: the share removed matches
    share = np.mean([bool(b) for b in bad])
    assert abs(share - (1 - pool.size / len(Q))) < 0.03
    assert f["removed"]["cone"] > f["removed"]["floor"] > 0 and f["removed"]["range"] == 0
    assert set(f["removed"]) == {"joint limits", "floor", "range", "cone"}
    assert f["collision"]["checked"] is False       # no UR5e collision URDF


@pytest.mark.parametrize("measurement", ["pose", "position"])
def test_designs_on_the_ur5e_cell_meet_every_constraint(measurement):
    problem = cell_problem(measurement)
    result = oc.design(problem, n_poses=problem.n_min + 3, rng=0, n_tries=2)
    assert "shrink" in result.stages and "polish" in result.stages
    bad, _ = violations(problem, result.Q)
    assert bad == [set()] * result.n
    assert pairwise_min(result.Q) >= 5 * deg * (1 - 1e-9)
    assert result.n_distinct == result.n and result.min_separation == pytest.approx(5 * deg)
    data = result.to_dict()
    assert data["measurement"] == measurement and data["stages"]["pool"]["removed"]["cone"] > 0
    # the shrunk design alone too (no polish)
    shrunk = oc.design(problem, n_poses=problem.n_min + 3, rng=1, n_tries=1, polish=False)
    assert violations(problem, shrunk.Q)[0] == [set()] * shrunk.n
    assert shrunk.stages["shrink"]["replacements"] > 0


def test_unconstrained_polish_leaves_the_cell_and_the_constrained_one_does_not():
    problem = cell_problem("position")
    start = oc.design(problem, n_poses=12, rng=0, n_tries=2, o1_min=0, polish=False, certificate="none").Q
    assert violations(problem, start)[0] == [set()] * 12
    free = polish_design(problem.replace(cell=None), start, 0.0)
    assert free.improved
    broken = [b for b in violations(problem, free.Q)[0] if b]
    assert any("floor" in b for b in broken)          # the polish that knows only the joint limits goes below the table
    kept = polish_design(problem, start, 0.0, min_separation=5 * deg)
    assert kept.improved and kept.o3 > oc.observability_indices(problem.model.jacobian_batch(start))["O3"]
    assert violations(problem, kept.Q)[0] == [set()] * 12
    assert pairwise_min(kept.Q) >= 5 * deg


def test_constrained_polish_derivatives_equal_casadi_ad():
    """The mapped cell rows and separation rows, their Jacobian and Hessian, against the inlined SX formulation."""
    problem = cell_problem("position")
    model, cell = problem.model, problem.cell
    n, d, m = 4, model.n_joints, model.n_params
    nL = m * (m + 1) // 2
    tril = [(i, j) for j in range(m) for i in range(j, m)]
    diag_idx = [k for k, (i, j) in enumerate(tril) if i == j]
    qs = ca.SX.sym("qs", d)
    c_expr, _, _ = cell.casadi_constraints(problem, qs)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    nlp, der = _polish_nlp(model, n, tril, diag_idx, True, cell_rows=(qs, c_expr), pairs=pairs)
    # inlined reference
    q = ca.SX.sym("q", n * d)
    t = ca.SX.sym("t")
    M = ca.SX.zeros(m, m)
    rows_c = []
    for i in range(n):
        qi = q[i * d:(i + 1) * d]
        Ji = model.jacobian(qi, model.nominal)
        M = M + Ji.T @ Ji
        rows_c.append(cell.casadi_constraints(problem, qi)[0])
    L, xL = _lower("L", m)
    L2, xL2 = _lower("L2", m)
    R1, R2 = M - t * ca.SX.eye(m) - L @ L.T, M - L2 @ L2.T
    sep = [ca.sumsqr(q[i * d:(i + 1) * d] - q[j * d:(j + 1) * d]) for i, j in pairs]
    g = ca.vertcat(*[R1[i, j] for i, j in tril], *[R2[i, j] for i, j in tril],
                   2 * ca.sum1(ca.vertcat(*[ca.log(xL2[k]) for k in diag_idx])), *rows_c, *sep)
    x = ca.vertcat(q, t, xL, xL2)
    lam = ca.SX.sym("lam", g.numel())
    f_ref = ca.Function("ref", [x, lam], [g, ca.jacobian(g, x), ca.hessian(ca.dot(lam, g), x)[0]])
    rng = np.random.default_rng(0)
    Q = oc.Pool(problem).Q[[3, 50, 200, 400]]
    x0 = np.concatenate([Q.ravel(), [0.3], rng.uniform(0.5, 1.5, 2 * nL)])
    lam0 = rng.standard_normal(g.numel())
    g_ref, J_ref, H_ref = (np.array(v) for v in f_ref(x0, lam0))
    out = der["jac_g"](x0, np.zeros(0))
    g0, J = (np.array(v) for v in out) if isinstance(out, (list, tuple)) else (None, np.array(out))
    H = np.array(der["hess_lag"](x0, np.zeros(0), 1.0, lam0))
    assert g_ref.size == 2 * nL + 1 + n * len(_rows(cell, problem)) + len(pairs)
    if g0 is not None:
        np.testing.assert_allclose(g0.ravel(), g_ref.ravel(), rtol=0, atol=1e-12 * np.abs(g_ref).max())
    np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-11 * np.abs(J_ref).max())
    H_full = H + H.T - np.diag(np.diag(H))
    np.testing.assert_allclose(H_full, H_ref, rtol=0, atol=1e-10 * np.abs(H_ref).max())


def _rows(cell, problem):
    return cell.casadi_constraints(problem, ca.SX.sym("q", problem.n_joints))[1]


def test_cell_rows_are_the_margins():
    """The smooth IPOPT rows have the sign of the exact margins (and the floor rows are the heights)."""
    problem = cell_problem("pose")
    cell = problem.cell
    qs = ca.SX.sym("q", problem.n_joints)
    g, lb, ub = cell.casadi_constraints(problem, qs)
    f = ca.Function("rows", [qs], [g])
    Q = oc.load_problem("ur5e").candidates()[::401]
    bad, tracker = violations(problem, Q)
    for q, b in zip(Q, bad):
        v = np.array(f(q)).ravel()
        inside = (v >= lb - 1e-12) & (v <= ub + 1e-12)
        P, _ = numpy_geometry(problem.robot, q)
        np.testing.assert_allclose(v[:len(P)], P[:, 2], atol=1e-12)        # floor rows: heights
        assert inside.all() == (not b)


# -- distinct configurations (issue 11) ------------------------------------------------------------------


def test_paper_3dof_n20_is_20_distinct_configurations_by_default():
    problem = oc.load_problem("paper_3dof")
    result = oc.design(problem, n_poses=20, rng=0, certificate="none")
    assert result.n_distinct == 20 == len(np.unique(np.round(result.Q, 6), axis=0))
    assert pairwise_min(result.Q) >= oc.cell.DEFAULT_MIN_SEPARATION * (1 - 1e-9)
    assert result.to_dict()["n_distinct"] == 20 and result.to_dict()["min_separation"] == pytest.approx(5 * deg)
    # replicates when asked: the polish collapses onto repeats again, and the count says so
    rep = oc.design(problem, n_poses=20, rng=0, replicates=True, certificate="none")
    distinct = len(np.unique(np.round(rep.Q, 4), axis=0))
    assert rep.n_distinct == distinct < 20 and rep.to_dict()["min_separation"] == 0


def test_min_separation_precedence():
    s = oc.DesignSettings()
    p3 = oc.load_problem("paper_3dof")
    assert s.separation(p3) == pytest.approx(5 * deg)
    assert s.replace(min_separation=0.2).separation(p3) == 0.2
    assert s.replace(replicates=True, min_separation=0.2).separation(p3) == 0.0
    cellp = p3.replace(cell=oc.Cell(min_separation=0.3))
    assert s.separation(cellp) == 0.3 and s.replace(min_separation=0.1).separation(cellp) == 0.1
    with pytest.raises(oc.OptcalError, match="min_separation"):
        oc.DesignSettings(min_separation=-1)


def test_design_text_reports_distinct_configurations(capsys):
    code = main(["design", "paper_3dof", "--n-poses", "20", "--quiet", "--min-separation", "0"])
    out = capsys.readouterr().out
    assert code == 0 and "distinct configurations: 4 of 20 (replicates allowed)" in out


# -- infeasible cells ------------------------------------------------------------------------------------


def test_floor_above_the_reach_is_a_clear_error():
    problem = oc.load_problem("ur5e_cell", cell=oc.Cell(floor=2.0))
    with pytest.raises(oc.OptcalError, match=r"leaves 0 of 32400 .*the floor removes the most, 32400"):
        oc.design(problem, n_poses=6, rng=0)


def test_too_few_feasible_candidates_names_the_constraint():
    # a narrow acceptance cone leaves few candidates
    problem = oc.load_problem("ur5e_cell", measurement="position", parameters=SMALL["position"],
                              cell=oc.Cell(cone_half_angle=10 * deg))
    pool = oc.Pool(problem)
    assert 0 < pool.size < 80
    with pytest.raises(oc.OptcalError, match=rf"leaves {pool.size} of 32400 candidate configurations, fewer than "
                                             r"the n = 80 .*cone removes the most"):
        oc.design(problem, n_poses=80, rng=0)


def test_infeasible_cell_through_the_cli(tmp_path, capsys):
    path = tmp_path / "high_floor.py"
    path.write_text("import optcal as oc\n\n"
                    "def make_problem(**overrides):\n"
                    "    overrides.setdefault('cell', oc.Cell(floor=2.0))\n"
                    "    return oc.load_problem('ur5e_cell', **overrides)\n")
    out_file = tmp_path / "d.json"
    code = main(["design", str(path), "--n-poses", "6", "--quiet", "--out", str(out_file)])
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and not out_file.exists()
    assert len(err.strip().splitlines()) == 1 and "floor removes the most" in err


@pytest.mark.parametrize("kwargs, message", [
    (dict(r_min=2.0, r_max=1.0), "r_min < r_max"),
    (dict(cone_half_angle=0.0), "cone_half_angle"),
    (dict(floor_normal=(0, 0, 0)), "floor_normal must not be zero"),
    (dict(box=((0, 0, 0), (1, -1, 1))), "min < max"),
    (dict(tracker_position=(1, 2)), "three numbers"),
    (dict(min_separation=-0.1), "min_separation"),
    (dict(limits=[(0, 1)] * 2), "pair per joint|2 pairs for 3 joints"),
])
def test_bad_cells_are_rejected(kwargs, message):
    with pytest.raises(oc.OptcalError, match=message):
        oc.load_problem("paper_3dof", cell=oc.Cell(**kwargs)) if "limits" in kwargs else oc.Cell(**kwargs)


def test_a_cone_needs_a_tracker():
    with pytest.raises(oc.OptcalError, match="need a tracker position"):
        oc.load_problem("paper_3dof", cell=oc.Cell(cone_half_angle=0.5))
    with pytest.raises(oc.OptcalError, match="must be an optcal.Cell"):
        oc.load_problem("paper_3dof", cell={"floor": 0})


def test_a_box_and_a_tilted_floor_hold_in_the_design():
    cell = oc.Cell(box=((0.2, -0.5, 0.2), (0.8, 0.5, 0.9)), floor=0.05, floor_normal=(0.0, 0.3, 1.0),
                   tracker_position=(2.0, 0.0, 0.5), cone_half_angle=40 * deg)
    problem = cell_problem("position", cell=cell)
    result = oc.design(problem, n_poses=8, rng=0, n_tries=1, certificate="none")
    assert result.stages["polish"]["improved"]
    bad, tracker = violations(problem, result.Q)
    assert bad == [set()] * 8 and np.allclose(tracker, (2.0, 0.0, 0.5))


def test_cell_limits_narrow_the_pool_and_the_design():
    lims = [(-90 * deg, 90 * deg), (-180 * deg, 180 * deg), (0.0, 120 * deg)]
    problem = oc.load_problem("paper_3dof", cell=oc.Cell(limits=lims))
    pool = oc.Pool(problem)
    full = problem.candidates()
    inside = np.all((full >= np.array(lims)[:, 0] - 1e-12) & (full <= np.array(lims)[:, 1] + 1e-12), axis=1)
    assert pool.size == inside.sum() < len(full)
    result = oc.design(problem, n_poses=8, rng=0, n_tries=2)
    assert np.all(result.Q >= np.array(lims)[:, 0] - 1e-9) and np.all(result.Q <= np.array(lims)[:, 1] + 1e-9)


# -- --measurement on the commands -------------------------------------------------------------------------


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


@pytest.mark.parametrize("measurement", ["pose", "position"])
def test_measurement_option_changes_the_loaded_model(capsys, tmp_path, measurement):
    name = "paper_3dof"
    pose, pos = oc.load_problem(name), oc.load_problem(name, measurement="position")
    assert (pose.n_rows, pos.n_rows) == (6, 3) and pose.n_params != pos.n_params
    for problem in [pose if measurement == "pose" else pos]:
        info = json.loads(_cli(capsys, "info", name, "--measurement", measurement, "--json"))
        assert (info["measurement"], info["rows_per_configuration"], info["m"]) == (measurement, problem.n_rows,
                                                                                   problem.n_params)
        text = _cli(capsys, "info", name, "--measurement", measurement)
        assert f"measurement  {measurement} ({problem.n_rows} rows per configuration)" in text
        size = json.loads(_cli(capsys, "size", name, "--measurement", measurement, "--sets", "2", "--vp-sizes", "",
                               "--json"))
        assert (size["measurement"], size["m"]) == (measurement, problem.n_params)
        design_json = tmp_path / f"{measurement}.json"
        _cli(capsys, "design", name, "--measurement", measurement, "--n-poses", "8", "--o1-min", "0", "--tries", "1",
             "--no-polish", "--quiet", "--out", str(design_json))
        design = json.loads(design_json.read_text())
        assert design["measurement"] == measurement
        Q = np.radians(design["configurations_deg"])
        indices = json.loads(_cli(capsys, "indices", name, "--measurement", measurement, "--configs",
                                  str(design_json), "--json"))
        assert indices["m"] == problem.n_params
        assert indices["O1"] == pytest.approx(oc.observability_indices(problem.model.jacobian_batch(Q))["O1"])
        meas_csv = tmp_path / f"{measurement}.csv"
        _cli(capsys, "measure", name, "--measurement", measurement, "--design", str(design_json),
             "--truth-errors", "paper", "--out", str(meas_csv))
        header = meas_csv.read_text().splitlines()[0].split(",")
        assert ("qw" in header) == (measurement == "pose")
        ident = json.loads(_cli(capsys, "identify", name, "--measurement", measurement, "--measurements",
                                str(meas_csv), "--method", "lls", "--json"))
        assert len(ident["parameters"]) == problem.n_params
        sim = json.loads(_cli(capsys, "simulate", name, "--measurement", measurement, "--designs", str(design_json),
                              "--runs", "2", "--n-validation", "5", "--workers", "1", "--json"))
        assert len(sim["study"]["parameters"]) == problem.n_params
        page = tmp_path / f"{measurement}.html"
        _cli(capsys, "report", name, "--measurement", measurement, "--design", str(design_json), "--out", str(page))
        assert f"{measurement} ({problem.n_rows} rows per configuration)" in page.read_text()


def test_exchange_never_adds_a_candidate_within_the_separation():
    """A pool of near-duplicates (clusters 0.5° wide): with replicates the exchange takes neighbours, by default
    never two candidates less than 5° apart (every method, every initial set)."""
    problem = oc.load_problem("paper_3dof")
    grid = problem.candidates()
    base = grid[np.random.default_rng(0).choice(len(grid), 40, replace=False)]
    Q = np.clip(np.vstack([base + np.radians([k * 0.5, 0, 0]) for k in range(5)]), *problem.robot.limits.T)
    pool = oc.Pool(problem, Q=Q)
    common = dict(n_poses=20, rng=0, pool=pool, shrink=False, polish=False, certificate="none")
    close = oc.design(problem, o1_min=0, replicates=True, n_tries=2, **common)
    assert pairwise_min(close.Q) < 1 * deg
    for method, tries in (("proposed", 3), ("detmax-o1", 2), ("random", 1)):
        r = oc.design(problem, method=method, o1_min=0 if method == "proposed" else None, n_tries=tries, **common)
        assert pairwise_min(r.Q) >= 5 * deg * (1 - 1e-9), method
    with pytest.raises(oc.OptcalError, match="apart"):
        oc.design(problem, n_poses=41, rng=0, pool=pool, shrink=False, polish=False, certificate="none",
                  method="random")


def test_separated_exchange_tries_give_the_same_design_on_an_executor():
    import concurrent.futures

    from optcal.doe.exchange import exchange_design

    problem = oc.load_problem("paper_3dof")
    grid = problem.candidates()
    base = grid[np.random.default_rng(1).choice(len(grid), 30, replace=False)]
    Q = np.clip(np.vstack([base + np.radians([k * 0.5, 0, 0]) for k in range(4)]), *problem.robot.limits.T)
    pool = oc.Pool(problem, Q=Q)
    kw = dict(n_tries=3, rng=0, separation=(pool.Q, 5 * deg))
    serial = exchange_design(pool.J, 15, None, "O3", **kw)
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        parallel = exchange_design(pool.J, 15, None, "O3", executor=ex, **kw)
    assert np.array_equal(serial.indices, parallel.indices)
    assert pairwise_min(pool.Q[serial.indices]) >= 5 * deg * (1 - 1e-9)


def test_polish_repair_moves_back_only_the_offending_configurations():
    from optcal.doe.polish import _repair

    problem = cell_problem("position")
    pool = oc.Pool(problem)
    Q0 = pool.Q[:: max(1, pool.size // 6)][:6]
    assert all(not v for v in violations(problem, Q0)[0])
    Q1 = Q0 + np.radians(2.0)  # a small move of every configuration ...
    Q1 = np.clip(Q1, problem.robot.limits[:, 0], problem.robot.limits[:, 1])
    Q1[2] = [0.0, -0.1, 0.0, 0.0, 0.0, 0.0]  # ... and one far outside the cell (the arm stretched along the floor)
    bad = violations(problem, Q1)[0]
    assert bad[2] and all(not bad[i] for i in (0, 1, 3, 4, 5)), bad
    Qr = _repair(problem, Q0, Q1, 0.0)
    assert all(not v for v in violations(problem, Qr)[0])
    np.testing.assert_array_equal(np.delete(Qr, 2, axis=0), np.delete(Q1, 2, axis=0))  # the others keep their move
    # a row moved next to another (kept) one is reverted to its start, which is far enough away
    Q2 = Q1.copy()
    Q2[2] = Q0[2]
    Q2[4] = Q2[3] + 1e-3
    Qs = _repair(problem, Q0, Q2, np.radians(5.0))
    assert pairwise_min(Qs) >= np.radians(5.0) * (1 - 1e-9)
    assert all(not v for v in violations(problem, Qs)[0])


def test_polish_keeps_fixed_configurations_exactly():
    from optcal.doe import design, polish_design

    problem = oc.load_problem("paper_3dof")
    Q0 = design(problem, 5, None, "detmax-o1", rng=0, certificate="none").Q
    r = polish_design(problem, Q0, None, fixed=[0, 3])
    assert np.array_equal(r.Q[[0, 3]], Q0[[0, 3]]) and r.improved
    assert not np.allclose(r.Q[[1, 2, 4]], Q0[[1, 2, 4]])
    with pytest.raises(oc.OptcalError, match="row indices 0..4"):
        polish_design(problem, Q0, None, fixed=[5])


def test_polish_repolishes_with_colliding_configurations_fixed(monkeypatch):
    """Self-collision is checked after IPOPT: when the result collides and neither the per-row repair nor the
    walk-back helps, the colliding configurations are fixed at their starts and the rest polished again."""
    import optcal.collision as collision
    import optcal.doe.polish as polish
    from optcal.doe import design

    problem = oc.load_problem("paper_3dof")
    Q0 = design(problem, 5, None, "detmax-o1", rng=0, certificate="none").Q

    def fake_free(p, Q):   # a "collision" region that row 0's unconstrained polish runs into (start outside)
        q = np.degrees(np.atleast_2d(Q))
        return ~((q[:, 0] > -140) & (q[:, 0] < -70) & (q[:, 1] > 95) & (q[:, 1] < 150))

    assert fake_free(problem, Q0).all()
    first = polish.polish_design(problem, Q0, None)                  # without the fake: row 0 ends inside
    assert not fake_free(problem, first.Q)[0] and fake_free(problem, first.Q)[1:].all()
    monkeypatch.setattr(collision, "collision_free", fake_free)
    monkeypatch.setattr(polish, "_repair", lambda p, Qs, Q1, d: Q1)   # the per-row repair cannot help here
    r = polish.polish_design(problem, Q0, None)
    assert "1 configuration(s) of the IPOPT result" in r.message and "fixed at their starts" in r.message
    assert r.improved and r.o3 > oc.observability_indices(problem.model.jacobian_batch(Q0))["O3"]
    assert np.array_equal(r.Q[0], Q0[0]) and fake_free(problem, r.Q).all()
    assert r.nit > first.nit                                          # both IPOPT runs counted
