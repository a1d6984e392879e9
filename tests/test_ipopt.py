"""optcal._ipopt, the one IPOPT room: options, the status map, interrupts; and identification's tolerances.

The interrupt cases run the real command line in a subprocess through a small test hook (written below
into the test's directory): it wraps ``casadi.nlpsol`` so that the named solver carries an iteration
callback that marks the file system at its first iteration and sleeps a little per iteration (so the
solve outlasts the signal, on any machine load); the test waits for that mark, not for a time. The hook
knows nothing of optcal's internals, so the same tests run against code without optcal._ipopt.
"""

import math
import os
import signal
import subprocess
import sys
import threading
import time

import casadi as ca
import numpy as np
import pytest

import optcal as oc
from optcal import _ipopt
from optcal.measurements import simulate_measurements, true_parameters, write_measurements
from optcal.results import STATUS
from optcal.doe.polish import polish_design
from optcal.simulation import random_configurations

# ----------------------------------------------------------------------------------------------
# the status map


@pytest.mark.parametrize("ret, code", [("Solve_Succeeded", 0), ("Solved_To_Acceptable_Level", 1),
                                       ("Feasible_Point_Found", 1), ("Maximum_Iterations_Exceeded", -1),
                                       ("Maximum_WallTime_Exceeded", -1), ("Infeasible_Problem_Detected", -3),
                                       ("Search_Direction_Becomes_Too_Small", -2), ("User_Requested_Stop", -2),
                                       ("NonIpopt_Exception_Thrown", -2), ("Restoration_Failed", -2),
                                       ("something new", -2)])
def test_status_map(ret, code):
    assert _ipopt.status_code(ret) == code
    assert code in STATUS


@pytest.mark.parametrize("ret", ["Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small",
                                 "Maximum_Iterations_Exceeded", "Infeasible_Problem_Detected"])
def test_polish_and_identification_report_one_status_for_one_ipopt_status(monkeypatch, p4, ret):
    """Before: Search_Direction_Becomes_Too_Small was status 1 in identification and -2 in the polish."""
    real = _ipopt.Solver.solve

    def solve(self, progress=None, **args):
        sol, stats = real(self, progress, **args)
        return sol, dict(stats, return_status=ret)

    monkeypatch.setattr(_ipopt.Solver, "solve", solve)
    q = random_configurations(p4, 12, rng=3)
    meas = simulate_measurements(p4, q, true_parameters(p4, rng=4), noise="paper", rng=5)
    ident = oc.identify(p4, q, meas)
    polish = polish_design(p4, q[:8], None, max_iter=5)
    assert ident.status == polish.status == _ipopt.status_code(ret)
    assert ident.success == polish.success == (_ipopt.status_code(ret) >= 0)
    assert ret in ident.message and polish.ipopt_status == ret


# ----------------------------------------------------------------------------------------------
# options


def test_option_names_with_or_without_the_prefix():
    assert _ipopt.user_options({"max_iter": 5, "ipopt.tol": 1e-7, "mu_strategy": "adaptive"}) == {
        "ipopt.max_iter": 5, "ipopt.tol": 1e-7, "ipopt.mu_strategy": "adaptive"}
    assert _ipopt.user_options(None) == {}


@pytest.mark.parametrize("options, message", [
    ({"no_such_option": 1}, "'no_such_option' = 1 refused: no such IPOPT option"),
    ({"max_iter": "many"}, "'max_iter' = 'many' refused: IPOPT expects an integer"),
    ({"tol": "small"}, "'tol' = 'small' refused: IPOPT expects a number"),
    ({"mu_strategy": "nonsense"}, "'mu_strategy' = 'nonsense' refused: 'nonsense' is not a valid setting"),
    ({"max_iter": -3}, "'max_iter' = -3 refused: '-3' is not a valid setting"),
    ({"max_iter": True}, "'max_iter' must be a number or a string, got True"),
    ({"tol": float("nan")}, "'tol' must be finite"),
    ({"tol": None}, "'tol' must be a number or a string"),
    ({"bad name!": 1}, "'bad name!' is not an IPOPT option name"),
    ({"linear_solver": "custom"}, "'linear_solver' = 'custom' refused: IPOPT cannot load linear solver 'custom'"),
    ([("max_iter", 3)], "must be a dict"),
])
def test_a_bad_option_is_one_clear_error(capsys, options, message):
    with pytest.raises(oc.OptcalError) as info:
        _ipopt.user_options(options)
    assert message in str(info.value) and "\n" not in str(info.value)
    out, err = capsys.readouterr()
    assert out == "" and err == ""   # IPOPT's own multi-line explanation is not printed


def test_identify_passes_ipopt_options(p4):
    q = random_configurations(p4, 12, rng=1)
    meas = simulate_measurements(p4, q, true_parameters(p4, rng=2), noise="paper", rng=3)
    for key in ("max_iter", "ipopt.max_iter"):
        res = oc.identify(p4, q, meas, ipopt_options={key: 1})
        assert (res.status, res.nit, res.success) == (-1, 1, False)
        assert "Maximum_Iterations_Exceeded" in res.message
    assert oc.identify(p4, q, meas, ipopt_options={"mu_strategy": "adaptive"}).status == 0
    with pytest.raises(oc.OptcalError, match="ipopt_options: IPOPT option 'max_itr' = 3 refused"):
        oc.identify(p4, q, meas, ipopt_options={"max_itr": 3})
    with pytest.raises(oc.OptcalError, match="ipopt_options: IPOPT option 'max_itr'"):
        oc.identify(p4, q, meas, method="lls", ipopt_options={"max_itr": 3})


def test_polish_and_design_settings_refuse_a_bad_option_before_any_work(p4):
    q = random_configurations(p4, 8, rng=1)
    with pytest.raises(oc.OptcalError, match="IPOPT option 'max_itr' = 3 refused: no such IPOPT option"):
        polish_design(p4, q, None, ipopt_options={"max_itr": 3})
    with pytest.raises(oc.OptcalError, match="IPOPT option 'max_itr' = 3 refused"):
        oc.DesignSettings(n_poses=8, ipopt_options={"max_itr": 3})
    res = polish_design(p4, q, None, ipopt_options={"max_iter": 2})
    assert (res.status, res.nit, res.ipopt_status) == (-1, 2, "Maximum_Iterations_Exceeded")


# ----------------------------------------------------------------------------------------------
# interrupts, in this process


def _rosenbrock(n=2, slow=0):
    """A Rosenbrock problem (tens of iterations); ``slow`` > 0 adds a term weighted by the parameter p, of
    ``slow`` terms of 60 operations each, evaluated in CasADi's virtual machine (10 000: an evaluation takes
    some 30-200 ms, so a signal lands in C code)."""
    x = ca.MX.sym("x", n)
    f = sum(100 * (x[i + 1] - x[i] ** 2) ** 2 + (1 - x[i]) ** 2 for i in range(n - 1))
    p = ca.MX.sym("p")
    if slow:
        y, z = ca.SX.sym("y", n), ca.SX.sym("z")
        e = z
        for k in range(60):
            e = ca.sin(e * y[0] + y[-1] * k)
        many = ca.Function("term", [y, z], [e ** 2]).map("terms", "serial", int(slow), [0], [])
        f = f + p * ca.sum2(many(x, ca.DM(np.linspace(0, 1, int(slow))).T))
    return {"x": x, "p": p, "f": f}


def test_the_iteration_callback_stops_ipopt_and_the_call_raises():
    solver = _ipopt.Solver("optcal_test", _rosenbrock(6), {"ipopt.max_iter": 3000, "ipopt.tol": 1e-14})
    _, stats = solver.solve(x0=np.full(6, -1.2), p=0)
    assert stats["return_status"] == "Solve_Succeeded" and stats["iter_count"] > 10   # left alone it runs on
    calls = []

    def progress(k):
        calls.append(k)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        solver.solve(progress, x0=np.full(6, -1.2), p=0)
    assert len(calls) == 3                       # IPOPT stopped at that iteration's end
    assert solver.function.stats()["return_status"] == "User_Requested_Stop"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # handlers restored
    _, stats = solver.solve(x0=np.full(6, -1.2), p=0)                        # and the solver still works
    assert stats["return_status"] == "Solve_Succeeded"


def test_sigint_inside_an_evaluation_stops_ipopt_within_an_iteration(capfd):
    """The signal lands in CasADi's C code (evaluations take 30-200 ms): before, CasADi caught the
    KeyboardInterrupt, printed a raw warning and IPOPT returned NonIpopt_Exception_Thrown."""
    solver = _ipopt.Solver("optcal_test_slow", _rosenbrock(2, slow=10_000), {"ipopt.max_iter": 3000,
                                                                              "ipopt.tol": 1e-14})
    started, sent = threading.Event(), []

    def send():
        started.wait(60)
        time.sleep(0.05)
        sent.append(time.monotonic())
        os.kill(os.getpid(), signal.SIGINT)

    sender = threading.Thread(target=send)
    sender.start()
    calls = []
    try:
        with pytest.raises(KeyboardInterrupt):
            solver.solve(lambda k: (calls.append(k), started.set()), x0=[-1.2, 1.0], p=1e-12)
        stopped = time.monotonic()
    finally:
        started.set()
        sender.join()
    assert stopped - sent[0] < 3.0
    assert len(calls) < 10   # Rosenbrock from (-1.2, 1) needs more than 20 iterations
    assert solver.function.stats()["return_status"] == "User_Requested_Stop"
    out, err = capfd.readouterr()
    assert "CasADi" not in out + err and "KeyboardInterrupt" not in out + err


class _Terminated(KeyboardInterrupt):
    pass


def test_sigterm_goes_to_the_previous_handler_after_the_solve():
    def terminate(signum, frame):
        raise _Terminated()

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        solver = _ipopt.Solver("optcal_test", _rosenbrock(6), {"ipopt.max_iter": 3000})
        calls = []

        def progress(k):
            calls.append(k)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGTERM)

        with pytest.raises(_Terminated):
            solver.solve(progress, x0=np.full(6, -1.2), p=0)
        assert len(calls) == 2 and signal.getsignal(signal.SIGTERM) is terminate
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_a_handler_that_returns_gets_the_stopped_solve_back():
    seen = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))
    try:
        solver = _ipopt.Solver("optcal_test", _rosenbrock(6), {"ipopt.max_iter": 3000})
        _, stats = solver.solve(lambda k: os.kill(os.getpid(), signal.SIGINT) if k and not seen else None,
                                x0=np.full(6, -1.2), p=0)
        assert seen == [signal.SIGINT] and stats["return_status"] == "User_Requested_Stop"
        assert _ipopt.status_code(stats["return_status"]) == -2
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_solve_in_another_thread_leaves_the_handlers_alone():
    solver = _ipopt.Solver("optcal_test", _rosenbrock(3), {"ipopt.max_iter": 3000})
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    out = []
    thread = threading.Thread(target=lambda: out.append(solver.solve(x0=[-1.2, 1, 1], p=0)[1]["return_status"]))
    thread.start()
    thread.join()
    assert out == ["Solve_Succeeded"]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


# ----------------------------------------------------------------------------------------------
# identification: IPOPT's tolerances in standard errors


@pytest.mark.parametrize("noise", ["tracker", "paper"])
def test_identifications_at_the_noise_floor_end_solve_succeeded(noise):
    """20 seeded identifications of the UR5e (30 parameters, 30 random configurations, simulated noise):
    every one ends status 0, Solve_Succeeded (before: 8 of 20 with the tracker's noise, 5 with the paper's,
    ended status 1, Solved_To_Acceptable_Level), at the LLS solution (an independent solver) and with
    errors that the covariance explains."""
    problem = oc.load_problem("ur5e")
    m = problem.n_params
    chi2, status = [], []
    for seed in range(20):
        q = random_configurations(problem, 30, rng=seed)
        p_true = true_parameters(problem, rng=seed)
        meas = simulate_measurements(problem, q, p_true, noise=noise, rng=seed)
        res = oc.identify(problem, q, meas, noise=noise)
        status.append((res.status, res.message))
        lls = oc.identify(problem, q, meas, noise=noise, method="lls")
        assert np.all(np.abs(res.x - lls.x) < 1e-3 * lls.x_std)
        # what status 0 promises, checked in numpy: the Gauss-Newton step left at the result, in standard
        # errors (its Mahalanobis length ‖U_wᵀ r_w‖), is below √m · 1e-5
        r_w = (res.residuals / np.c_[np.repeat(res.sigma_position[:, None], 3, 1),
                                     np.full((30, 3), res.sigma_rot)]).ravel()
        U = np.linalg.svd(res.jac, full_matrices=False)[0]
        assert np.linalg.norm(U.T @ r_w) < math.sqrt(m) * 1e-5
        err = res.x - p_true[problem.param_index]
        chi2.append(float(err @ np.linalg.solve(res.cov_sigma, err)))
    assert status == [(0, "converged: IPOPT Solve_Succeeded")] * 20
    # Σ chi2 ~ χ²(20 m): its mean over m·20 has standard deviation √(2 / (20 m)) = 0.058
    assert abs(np.mean(chi2) / m - 1) < 4 * math.sqrt(2 / (20 * m))


def test_an_unconverged_identification_is_still_reported(p4):
    q = random_configurations(p4, 12, rng=1)
    meas = simulate_measurements(p4, q, true_parameters(p4, rng=2), noise="paper", rng=3)
    res = oc.identify(p4, q, meas, max_iter=2)
    assert (res.status, res.success) == (-1, False)


# ----------------------------------------------------------------------------------------------
# interrupts through the command line (subprocesses)

_HOOK = r'''
import os, sys, time
import casadi as ca

MARK, NAME, DELAY = os.environ["OPTCAL_TEST_MARK"], os.environ["OPTCAL_TEST_SOLVER"], float(os.environ["OPTCAL_TEST_DELAY"])


class Slow(ca.Callback):
    """Marks the first iteration, sleeps DELAY per iteration, then asks the solver's own callback, if any."""

    def __init__(self, inner, nx, ng):
        ca.Callback.__init__(self)
        self.inner, self.nx, self.ng = inner, nx, ng
        self.construct("optcal_test_slow", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        if not os.path.exists(MARK):
            open(MARK, "w").close()
        time.sleep(DELAY)
        return self.inner.call(arg) if self.inner is not None else [0]


_nlpsol, _keep = ca.nlpsol, []


def nlpsol(name, plugin, nlp, opts=None):
    opts = dict(opts or {})
    if name == NAME:
        ng = nlp["g"].numel() if "g" in nlp else 0
        slow = Slow(opts.get("iteration_callback"), nlp["x"].numel(), ng)
        _keep.append(slow)
        opts["iteration_callback"] = slow
    return _nlpsol(name, plugin, nlp, opts)


ca.nlpsol = nlpsol
from optcal.cli import main

sys.exit(main(sys.argv[1:]))
'''


def _interrupt(tmp_path, solver, delay, args, sig, outputs):
    """Run ``optcal ARGS`` through the hook, send ``sig`` once ``solver`` iterates: (code, stderr lines,
    seconds from the signal to the exit, {output: unchanged})."""
    hook, mark = tmp_path / "hook.py", tmp_path / "iterating"
    hook.write_text(_HOOK)
    for name in outputs:
        (tmp_path / name).write_text("the previous content\n")
    env = dict(os.environ, OPTCAL_TEST_MARK=str(mark), OPTCAL_TEST_SOLVER=solver, OPTCAL_TEST_DELAY=str(delay))
    proc = subprocess.Popen([sys.executable, str(hook), *args], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not mark.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "IPOPT did not start"
            time.sleep(0.01)
        sent = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        elapsed = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    same = {name: (tmp_path / name).read_text() == "the previous content\n" for name in outputs}
    return proc.returncode, err.splitlines(), elapsed, same


_SIGNALS = [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]


@pytest.mark.parametrize("sig, code, word", _SIGNALS)
def test_signal_during_the_polish_ends_design_and_writes_nothing(tmp_path, sig, code, word):
    """Before: exit 0 and both files replaced (the polish went on as if IPOPT had stopped short)."""
    args = ["design", "paper_4dof", "--n-poses", "10", "--o1-min", "0.934", "--certificate", "none",
            "--out", "d.json", "--csv", "d.csv"]
    rc, err, elapsed, same = _interrupt(tmp_path, "optcal_polish", 0.05, args, sig, ["d.json", "d.csv"])
    assert (rc, err) == (code, [f"optcal design: {word}"])
    assert same == {"d.json": True, "d.csv": True}
    assert elapsed < 5


@pytest.fixture(scope="module")
def large_measurements(tmp_path_factory):
    """20 000 simulated pose measurements of paper_4dof (random configurations over the joint ranges)."""
    problem = oc.load_problem("paper_4dof")
    lim = problem.robot.limits
    q = np.random.default_rng(0).uniform(lim[:, 0], lim[:, 1], size=(20_000, problem.n_joints))
    meas = simulate_measurements(problem, q, true_parameters(problem, rng=1), noise="paper", rng=2)
    path = tmp_path_factory.mktemp("measurements") / "large.csv"
    write_measurements(path, problem, meas)
    return path


@pytest.mark.parametrize("sig, code, word", _SIGNALS)
def test_signal_while_identify_iterates_ends_it_and_writes_nothing(tmp_path, large_measurements, sig, code, word):
    """Before: exit 1 'solver failed' (IPOPT NonIpopt_Exception_Thrown), after the whole diagnostics."""
    args = ["identify", "paper_4dof", "--measurements", str(large_measurements), "--out", "params.json"]
    rc, err, elapsed, same = _interrupt(tmp_path, "optcal_identify", 0.5, args, sig, ["params.json"])
    assert (rc, err) == (code, [f"optcal identify: {word}"])
    assert same == {"params.json": True}
    assert elapsed < 5
