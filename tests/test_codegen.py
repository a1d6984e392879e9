"""Generated C package: the demo and the loaded library against the Python model and numpy.

Each package is generated and built once per module (compiling C is the slow part). The numbers are
checked against the Python model (to 1e-12), the independent numpy kinematics in ``reference.py``,
numpy's own linear algebra for the Gauss-Newton step, and synthetic truth.
"""

import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest

import optcal as oc
import reference as ref
from optcal._compile import c_compiler
from optcal.cli import main
from optcal.codegen import check_prefix, read_parameters_json

CC = c_compiler()
MAKE = shutil.which("make")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler found ($CC, cc, gcc, clang)")
needs_make = pytest.mark.skipif(CC is None or MAKE is None, reason="needs a C compiler and make")

# case id -> (problem name, overrides, prefix, with identified parameters)
CASES = {
    "paper_3dof": ("paper_3dof", {}, "r3", False),
    "paper_4dof": ("paper_4dof", {}, "r4", True),
    "paper_5dof": ("paper_5dof", {}, "r5", False),
    "paper_4dof_position": ("paper_4dof", {"measurement": "position"}, "r4p", False),
}


class Package:
    def __init__(self, problem, directory, p, make_log, lib):
        self.problem, self.directory, self.p, self.make_log, self.lib = problem, directory, p, make_log, lib

    def demo(self, *args):
        return subprocess.run([str(self.directory / "demo"), *map(str, args)], capture_output=True, text=True,
                              timeout=30)


def _identified_vector(problem, rng):
    p = problem.model.nominal.copy()
    p[problem.param_index] += rng.normal(0.0, 1e-3, problem.n_params)
    return p


@pytest.fixture(scope="module")
def packages(tmp_path_factory):
    if CC is None:
        pytest.skip("no C compiler found ($CC, cc, gcc, clang)")
    root = tmp_path_factory.mktemp("codegen")
    rng = np.random.default_rng(5)
    out = {}
    for case, (name, overrides, prefix, with_params) in CASES.items():
        problem = oc.load_problem(name, **overrides)
        directory = root / case
        p = problem.model.nominal
        args = ["codegen", name, "--out", str(directory), "--prefix", prefix]
        if overrides:
            args += ["--measurement", overrides["measurement"]]
        if with_params:
            p = _identified_vector(problem, rng)
            params = root / f"{case}_params.json"
            # a partial dict, as `optcal identify` writes: the identified parameters only
            params.write_text(json.dumps({"problem": name, "success": True, "parameters": {
                n: float(p[i]) for n, i in zip(problem.parameters, problem.param_index)}}))
            args += ["--params", str(params)]
        assert main(args) == 0
        make_log = None
        if MAKE is not None:
            r = subprocess.run([MAKE, "-C", str(directory)], capture_output=True, text=True, timeout=300)
            assert r.returncode == 0, r.stderr
            make_log = r.stdout + r.stderr
        out[case] = Package(problem, directory, p, make_log, oc.compile_codegen(directory))
    return out


@pytest.fixture(params=list(CASES))
def package(request, packages):
    return packages[request.param]


def _random_q(problem, n, seed):
    lo, hi = problem.robot.limits.T
    return np.random.default_rng(seed).uniform(lo, hi, (n, problem.n_joints))


def _parse(text):
    return np.array([[float(v) for v in line.split(" ")] for line in text.splitlines()])


@needs_make
def test_default_make_builds_demo_without_warnings(package):
    assert "-std=c99 -O2 -Wall" in package.make_log
    assert "warning" not in package.make_log.lower()
    assert (package.directory / "demo").is_file()


@needs_cc
def test_compiles_without_warnings_under_wextra(package):
    d = package.directory
    prefix = package.lib.manifest["prefix"]
    r = subprocess.run([CC, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-fsyntax-only",
                        str(d / "demo.c"), str(d / f"{prefix}.c")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""


@needs_make
def test_demo_jacobian_matches_model(package):
    problem = package.problem
    q_deg = np.degrees(_random_q(problem, 3, seed=1))
    for row in q_deg:
        r = package.demo("--jacobian", *(repr(float(v)) for v in row))
        assert r.returncode == 0 and r.stderr == ""
        lines = r.stdout.splitlines()
        assert len(lines) == problem.n_rows
        assert all(len(line.split(" ")) == problem.n_params for line in lines)
        J = _parse(r.stdout)
        expected = problem.model.jacobian_batch(np.radians(row)[None], package.p)[0]
        np.testing.assert_allclose(J, expected, rtol=0, atol=1e-12)
        # and, loosely, against independent central differences of the numpy kinematics
        fd = ref.jacobian_fd(problem.robot, np.radians(row), package.p, problem.param_index, problem.measurement)
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-7)


@needs_make
def test_demo_fk_matches_model_and_numpy_reference(package):
    problem = package.problem
    for row in np.degrees(_random_q(problem, 3, seed=2)):
        r = package.demo("--fk", *(repr(float(v)) for v in row))
        assert r.returncode == 0 and r.stderr == ""
        T = _parse(r.stdout)
        assert T.shape == (4, 4)
        np.testing.assert_allclose(T, problem.model.fk_batch(np.radians(row)[None], package.p)[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(T, ref.fk(problem.robot, np.radians(row), package.p), rtol=0, atol=1e-12)


@needs_make
@pytest.mark.parametrize("args, message", [
    ([], "missing arguments"),
    (["--fk", "10"], "one angle per joint"),
    (["--jacobian", "10", "abc", "0", "0", "0"], "not a finite number"),
    (["--jacobian", "nan", "0", "0", "0", "0"], "not a finite number"),
    (["--frobnicate", "0", "0", "0", "0", "0"], "unknown mode"),
])
def test_demo_bad_arguments(packages, args, message):
    pkg = packages["paper_5dof"]
    r = pkg.demo(*args)
    assert r.returncode != 0
    assert r.stdout == ""
    assert message in r.stderr


@needs_cc
def test_library_matches_model(package):
    problem, lib, p = package.problem, package.lib, package.p
    Q = _random_q(problem, 40, seed=3)
    np.testing.assert_allclose(lib.p_default, p, rtol=0, atol=0)
    T = np.array([np.array(lib.fk(q, p)) for q in Q])
    y = np.array([np.array(lib.predict(q, p)).ravel() for q in Q])
    J = np.array([np.array(lib.jacobian(q, p)) for q in Q])
    np.testing.assert_allclose(T, problem.model.fk_batch(Q, p), rtol=0, atol=1e-12)
    np.testing.assert_allclose(y, problem.model.predict_batch(Q, p), rtol=0, atol=1e-12)
    np.testing.assert_allclose(J, problem.model.jacobian_batch(Q, p), rtol=0, atol=1e-12)
    assert lib.jacobian.name() == f"{lib.manifest['prefix']}_jacobian"
    assert lib.jacobian.name_in() == ["q", "p"] and lib.jacobian.name_out() == ["J"]


def _numpy_residual(problem, Y, Q, p):
    """Measured minus predicted in the Jacobian's rows, from the Python model and optcal.pose_error."""
    if problem.measurement == "position":
        return Y - problem.model.predict_batch(Q, p)
    T_meas = np.tile(np.eye(4), (len(Y), 1, 1))
    T_meas[:, :3, 3] = Y[:, :3]
    T_meas[:, :3, :3] = Y[:, 3:].reshape(-1, 3, 3).transpose(0, 2, 1)  # column-major R
    return oc.pose_error(T_meas, problem.model.fk_batch(Q, p))


@needs_cc
def test_gauss_newton_pieces_match_numpy(package):
    problem, lib, p = package.problem, package.lib, package.p
    rng = np.random.default_rng(4)
    Q = _random_q(problem, 15, seed=4)
    p_true = p.copy()
    p_true[problem.param_index] += rng.normal(0.0, 2e-3, problem.n_params)
    Y = problem.model.predict_batch(Q, p_true)
    e_np = _numpy_residual(problem, Y, Q, p)
    J_np = problem.model.jacobian_batch(Q, p)
    A = np.zeros((problem.n_params,) * 2)
    b = np.zeros(problem.n_params)
    for q, y, e_ref, J_ref in zip(Q, Y, e_np, J_np):
        np.testing.assert_allclose(np.array(lib.residual(q, y, p)).ravel(), e_ref, rtol=0, atol=1e-13)
        JtJ, Jte, e = (np.array(v) for v in lib.gn_terms(q, y, p))
        np.testing.assert_allclose(e.ravel(), e_ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(JtJ, J_ref.T @ J_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Jte.ravel(), J_ref.T @ e_ref, rtol=0, atol=1e-13)
        A += JtJ
        b += Jte.ravel()
    for lam in (0.0, 1e-3):
        p_next, dx, info = (np.array(v).ravel() for v in lib.gn_solve(A, b, p, lam))
        dx_np = np.linalg.solve(A + lam * np.eye(len(b)), b)
        assert info[0] == 0
        np.testing.assert_allclose(dx, dx_np, rtol=1e-9, atol=1e-14)
        expected = p.copy()
        expected[problem.param_index] += dx
        np.testing.assert_allclose(p_next, expected, rtol=0, atol=1e-15)


@needs_cc
@pytest.mark.parametrize("case", ["paper_4dof", "paper_4dof_position"])
def test_gauss_newton_recovers_synthetic_truth(packages, case):
    pkg = packages[case]
    problem, lib = pkg.problem, pkg.lib
    rng = np.random.default_rng(6)
    p_true = problem.model.nominal.copy()
    p_true[problem.param_index] += rng.normal(0.0, 1e-3, problem.n_params)
    Q = _random_q(problem, 12, seed=6)
    Y = problem.model.predict_batch(Q, p_true)
    p = problem.model.nominal.copy()
    for _ in range(6):
        A = np.zeros((problem.n_params,) * 2)
        b = np.zeros(problem.n_params)
        for q, y in zip(Q, Y):
            JtJ, Jte, _ = lib.gn_terms(q, y, p)
            A += np.array(JtJ)
            b += np.array(Jte).ravel()
        p_next, dx, info = lib.gn_solve(A, b, p, 0.0)
        assert float(info) == 0
        p = np.array(p_next).ravel()
    np.testing.assert_allclose(p, p_true, rtol=0, atol=1e-11)


@needs_cc
def test_gauss_newton_solve_reports_undetermined_parameters(packages):
    pkg = packages["paper_4dof"]
    problem, lib, p = pkg.problem, pkg.lib, pkg.p
    q = _random_q(problem, 1, seed=7)[0]
    JtJ, Jte, _ = lib.gn_terms(q, np.array(lib.predict(q, p)).ravel() + 1e-3, p)  # one configuration: rank 6 < 16
    p_next, dx, info = (np.array(v).ravel() for v in lib.gn_solve(JtJ, Jte, p, 0.0))
    assert info[0] > 0
    assert np.all(np.isnan(dx))
    np.testing.assert_array_equal(p_next, p)


# ------------------------------------------------------------------------------------------------
# The package's files and bad input (no compiler needed)


def test_package_files_and_parameters_h(tmp_path):
    problem = oc.load_problem("paper_4dof")
    out = tmp_path / "pkg"
    p = problem.model.nominal.copy()
    p[problem.param_index[0]] = 0.0123
    r = oc.generate_c(problem, out, prefix="arm", params=p)
    assert sorted(x.name for x in out.iterdir()) == sorted(r["files"])
    assert set(r["files"]) == {"arm.c", "arm.h", "parameters.h", "demo.c", "Makefile", "README.md",
                               "optcal_codegen.json"}
    header = (out / "arm.h").read_text()
    for short in ("fk", "predict", "jacobian", "residual", "gn_terms", "gn_solve"):
        assert re.search(rf"^int arm_{short}\(const casadi_real\*\* arg", header, re.M)
        assert f"arm_{short}_work" in header and f"arm_{short}_incref" in header
    assert "COLUMN-MAJOR" in header
    params_h = (out / "parameters.h").read_text()

    def c_array(name):
        body = re.search(rf"{name}\[[A-Z_]+\] = \{{(.*?)\}};", params_h, re.S).group(1)
        return [v.strip().strip('"') for v in body.replace("\n", " ").split(",")]

    assert c_array("arm_parameter_names") == list(problem.robot.parameter_names)
    assert [int(v) for v in c_array("arm_identified_index")] == list(problem.param_index)
    np.testing.assert_array_equal([float(v) for v in c_array("arm_nominal")], problem.model.nominal)
    np.testing.assert_array_equal([float(v) for v in c_array("arm_identified")], p)
    assert "#define arm_p_default arm_identified" in params_h
    assert "#define ARM_N_PARAMS 16" in params_h
    assert "make" in (out / "README.md").read_text()
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]  # no temporary directory left


def test_read_parameters_json_partial_and_full(tmp_path):
    problem = oc.load_problem("paper_3dof")
    names = problem.robot.parameter_names
    path = tmp_path / "params.json"
    path.write_text(json.dumps({"parameters": {"a2": 0.25, "theta1": -0.01}}))
    p = read_parameters_json(path, problem)
    expected = problem.model.nominal.copy()
    expected[names.index("a2")], expected[names.index("theta1")] = 0.25, -0.01
    np.testing.assert_array_equal(p, expected)
    full = {n: 0.1 * i for i, n in enumerate(names)}
    path.write_text(json.dumps({"parameters": full}))
    np.testing.assert_array_equal(read_parameters_json(path, problem), 0.1 * np.arange(len(names)))


@pytest.mark.parametrize("prefix", ["3arm", "my-arm", "arm.x", "", "int", "static", "_arm", "casadi_x", "a b"])
def test_bad_prefix_refused_nothing_written(tmp_path, capsys, prefix):
    out = tmp_path / "pkg"
    assert main(["codegen", "paper_3dof", "--out", str(out), "--prefix", prefix]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("optcal codegen: error: prefix") and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def test_check_prefix_accepts_identifiers():
    for prefix in ("arm", "Robot_2", "ur5e_cal", "integer"):
        assert check_prefix(prefix) == prefix


def test_nonempty_output_refused_then_force(tmp_path, capsys):
    out = tmp_path / "pkg"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert main(["codegen", "paper_3dof", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "exists and is not empty" in err and "--force" in err and err.count("\n") == 1
    assert [x.name for x in out.iterdir()] == ["notes.txt"]
    assert main(["codegen", "paper_3dof", "--out", str(out), "--force", "--prefix", "arm"]) == 0
    assert (out / "notes.txt").read_text() == "keep me"
    assert (out / "arm.c").is_file() and (out / "parameters.h").is_file()
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]


def test_empty_existing_directory_is_used(tmp_path):
    out = tmp_path / "pkg"
    out.mkdir()
    assert main(["codegen", "paper_3dof", "--out", str(out)]) == 0
    assert (out / "optcal.c").is_file()


@pytest.mark.parametrize("make_out, message", [
    (lambda t: t / "missing" / "pkg", "does not exist"),
    (lambda t: t / "file.txt" / "pkg", "is not a directory"),
    (lambda t: t / "file.txt", "exists and is not a directory"),
])
def test_unusable_output_path(tmp_path, capsys, make_out, message):
    (tmp_path / "file.txt").write_text("x")
    assert main(["codegen", "paper_3dof", "--out", str(make_out(tmp_path))]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert sorted(x.name for x in tmp_path.iterdir()) == ["file.txt"]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_unwritable_output_path_proc(capsys):
    assert main(["codegen", "paper_3dof", "--out", "/proc/optcal_codegen_test"]) == 2
    err = capsys.readouterr().err
    assert "cannot create /proc/optcal_codegen_test" in err and err.count("\n") == 1


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root can write to read-only directories")
def test_unwritable_parent_directory(tmp_path, capsys):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        assert main(["codegen", "paper_3dof", "--out", str(parent / "pkg")]) == 2
        assert "not writable" in capsys.readouterr().err
        assert list(parent.iterdir()) == []
    finally:
        parent.chmod(0o700)


@pytest.mark.parametrize("content, message", [
    ({"parameters": {"a2": 0.3, "zeta9": 1.0}}, "unknown parameter(s) 'zeta9'"),
    ({"parameters": {"a2": "long"}}, "must be a finite number"),
    ({"parameters": [0.1, 0.2]}, "needs a 'parameters' object"),
    ({"values": {}}, "needs a 'parameters' object"),
    ({"success": False, "message": "diverged", "parameters": {"a2": 0.3}}, "did not succeed"),
    ({"problem": "paper_5dof", "parameters": {"a2": 0.3}}, "identified for problem 'paper_5dof'"),
])
def test_bad_params_json(tmp_path, capsys, content, message):
    params = tmp_path / "params.json"
    params.write_text(json.dumps(content))
    out = tmp_path / "pkg"
    assert main(["codegen", "paper_3dof", "--out", str(out), "--params", str(params)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_params_not_json_or_missing(tmp_path, capsys):
    bad = tmp_path / "params.json"
    bad.write_text("{not json")
    assert main(["codegen", "paper_3dof", "--out", str(tmp_path / "a"), "--params", str(bad)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert main(["codegen", "paper_3dof", "--out", str(tmp_path / "a"), "--params", str(tmp_path / "nope.json")]) == 2
    assert "parameter file not found" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def test_compile_codegen_refuses_non_package(tmp_path):
    with pytest.raises(oc.OptcalError, match="not an optcal codegen package"):
        oc.compile_codegen(tmp_path)


@needs_cc
@pytest.mark.parametrize("case", ["paper_4dof", "paper_4dof_position"])
def test_readme_controller_code_recalibrates_in_c(packages, case, tmp_path):
    """The package README's C snippets compile warning-free and recover synthetic truth, all in C."""
    pkg = packages[case]
    problem, directory = pkg.problem, pkg.directory
    P, U = pkg.lib.manifest["prefix"], pkg.lib.manifest["prefix"].upper()
    snippets = re.findall(r"```c\n(.*?)```", (directory / "README.md").read_text(), re.S)
    assert len(snippets) == 2
    main_c = f"""
#include <stdio.h>
int main(void) {{
  static casadi_real q[64][{U}_N_Q], y[64][{U}_N_Y];
  casadi_real p[{U}_N_ALL], T[16];
  int n, i, k, it;
  if (scanf("%d", &n) != 1 || n > 64) return 1;
  for (i = 0; i < n; ++i) {{
    for (k = 0; k < {U}_N_Q; ++k) if (scanf("%lf", &q[i][k]) != 1) return 1;
    for (k = 0; k < {U}_N_Y; ++k) if (scanf("%lf", &y[i][k]) != 1) return 1;
  }}
  memcpy(p, {P}_nominal, sizeof p);
  it = recalibrate(n, q, y, p);
  printf("%d\\n", it);
  for (k = 0; k < {U}_N_ALL; ++k) printf("%.17g\\n", p[k]);
  memcpy(p_cal, p, sizeof p);
  pose_of(q[0], T);
  for (k = 0; k < 16; ++k) printf("%.17g\\n", T[k]);
  return 0;
}}
"""
    source = tmp_path / "controller.c"
    source.write_text("\n".join(snippets) + main_c)
    exe = tmp_path / "controller"
    r = subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-I", str(directory), "-o", str(exe),
                        str(source), str(directory / f"{P}.c"), "-lm"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    rng = np.random.default_rng(8)
    p_true = problem.model.nominal.copy()
    p_true[problem.param_index] += rng.normal(0.0, 1e-3, problem.n_params)
    Q = _random_q(problem, 12, seed=8)
    Y = problem.model.predict_batch(Q, p_true)
    data = f"{len(Q)}\n" + "\n".join(" ".join(repr(float(v)) for v in np.r_[q, y]) for q, y in zip(Q, Y)) + "\n"
    r = subprocess.run([str(exe)], input=data, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    values = [float(v) for v in r.stdout.split()]
    iterations, p, T = int(values[0]), np.array(values[1:1 + len(p_true)]), np.array(values[1 + len(p_true):])
    assert 1 <= iterations <= 10
    np.testing.assert_allclose(p, p_true, rtol=0, atol=1e-11)
    np.testing.assert_allclose(T.reshape(4, 4).T, problem.model.fk_batch(Q[:1], p_true)[0], rtol=0, atol=1e-12)


def test_package_directory_follows_the_umask(tmp_path):
    import stat

    old = os.umask(0o022)
    try:
        oc.generate_c(oc.load_problem("paper_3dof"), tmp_path / "pkg", prefix="arm")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "pkg").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "pkg" / "arm.c").stat().st_mode) == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["pkg"]
