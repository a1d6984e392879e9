"""Benchmark: identification by LLS and IPOPT against the number of measurements (wall, CPU, peak memory).

Cases: ``paper_4dof`` (pose, 16 parameters) and a position-only ``paper_4dof`` (13 parameters:
alpha4, theta4, beta4 only rotate the end effector), N = 10, 100, 1000 (and 10 000 with ``--big``)
random configurations, true parameters nominal + the paper's errors, ``paper`` noise. Each case runs
in a fresh subprocess, so the time includes building the IPOPT solver (what one ``optcal identify``
pays) and the peak memory (``VmHWM``) is that case's alone. Timed: one :func:`optcal.identify` call
(``first``) and a second call on new data of the same size (``again``: the cached solver is reused); ``proc cpu`` is the whole
subprocess (Python start-up, imports, data simulation, both calls), as ``optcal identify`` would pay.
Memory: the peak resident set of the child after setup (problem, data, compiled kernels loaded) and
after the two calls. Compiled kernels (disk cache) are built once before timing.

``--polish`` times the design polish instead (``optcal.doe.polish_design`` from a random start, seed
0, O1 ≥ 0.98·O1(start): ``paper_4dof`` n = 10, ``paper_5dof`` n = 11): CPU of building the
expressions and the IPOPT solver, and of the solve.

Run by hand: ``python benchmarks/bench_identification.py [--sizes 10,100,1000] [--big] [--hessian exact]``
or ``python benchmarks/bench_identification.py --polish``.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _vmhwm_mb():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _problem(case):
    import optcal as oc

    if case == "pose":
        return oc.load_problem("paper_4dof")
    base = oc.load_problem("paper_4dof")
    params = [p for p in base.parameters if p not in ("alpha4", "theta4", "beta4")]
    return oc.load_problem("paper_4dof", measurement="position", parameters=params, n_min=5)


def child(case, method, n, hessian):
    """One case in this process; prints a JSON line."""
    import numpy as np

    import optcal as oc
    from optcal.measurements import NOISE_PRESETS, parameter_errors, simulate_measurements
    from optcal.simulation import random_configurations

    problem = _problem(case)
    sigma = NOISE_PRESETS["paper"]
    data = []
    for seed in (0, 1):
        q = random_configurations(problem, n, rng=100 + seed)
        p_true = problem.model.nominal + parameter_errors(problem, rng=200 + seed)
        meas = simulate_measurements(problem, q, p_true, sigma_pos=sigma["sigma_pos"], sigma_rot=sigma["sigma_rot"],
                                     sigma_enc=sigma["sigma_enc"], rng=300 + seed)
        data.append((q, meas, p_true))
    problem.model.jacobian_batch(data[0][0][:2])  # load the compiled kernels before timing
    mem_setup = _vmhwm_mb()
    kw = {} if method == "lls" or hessian is None else {"hessian": hessian}
    out = {"case": case, "method": method, "n": n, "mem_setup_mb": mem_setup}
    for label, (q, meas, p_true) in zip(("first", "again"), data):
        w0, c0 = time.perf_counter(), time.process_time()
        res = oc.identify(problem, q, meas, method=method, sigma_pos=sigma["sigma_pos"],
                          sigma_rot=sigma["sigma_rot"], **kw)
        out[f"wall_{label}"] = time.perf_counter() - w0
        out[f"cpu_{label}"] = time.process_time() - c0
        out[f"success_{label}"] = bool(res.success)
        out[f"nit_{label}"] = int(res.nit)
        out[f"max_err_{label}"] = float(np.max(np.abs(res.x - p_true[problem.param_index])))
    out["mem_peak_mb"] = _vmhwm_mb()
    print(json.dumps(out))


def polish_child(name, n):
    """Time the IPOPT polish (expression and solver build, then the solve) in this process; print JSON."""
    import casadi as ca
    import numpy as np

    import optcal as oc
    from optcal.doe import polish_design
    from optcal.indices import observability_indices
    from optcal.simulation import random_configurations

    problem = oc.load_problem(name)
    Q0 = random_configurations(problem, n, rng=0)
    o1_start = observability_indices(problem.model.jacobian_batch(Q0))["O1"]
    o1_min = 0.98 * o1_start
    marks = {}
    original = ca.nlpsol

    class Timed:
        def __init__(self, solver):
            self._solver = solver

        def __call__(self, **kw):
            marks["solve0"] = time.process_time()
            out = self._solver(**kw)
            marks["solve1"] = time.process_time()
            return out

        def __getattr__(self, name):
            return getattr(self._solver, name)

    def timed_nlpsol(name, *args, **kw):
        solver = original(name, *args, **kw)
        if name != "optcal_polish":
            return solver
        marks["built"] = time.process_time()
        return Timed(solver)

    ca.nlpsol = timed_nlpsol
    t0 = time.process_time()
    res = polish_design(problem, Q0, o1_min)
    t1 = time.process_time()
    print(json.dumps({"problem": name, "n": n, "build_cpu": marks["built"] - t0,
                      "solve_cpu": marks["solve1"] - marks["solve0"], "total_cpu": t1 - t0,
                      "mem_peak_mb": _vmhwm_mb(), "o3": res.o3, "o1": res.o1, "o1_min": o1_min,
                      "iterations": int(getattr(res, "nit", getattr(res, "iterations", -1))),
                      "status": str(getattr(res, "ipopt_status", res.status)), "improved": bool(res.improved),
                      "Q": np.asarray(res.Q).tolist()}))


def run_polish(name, n):
    proc = subprocess.run([sys.executable, __file__, "--polish-child", name, str(n)], capture_output=True, text=True)
    if proc.returncode != 0:
        return {"problem": name, "n": n, "error": proc.stderr.strip().splitlines()[-1:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def polish_main(out_json=None):
    print("IPOPT polish (random start, seed 0, O1 >= 0.98 O1(start)); CPU seconds, fresh process each")
    rows = []
    for name, n in (("paper_4dof", 10), ("paper_5dof", 11)):
        r = run_polish(name, n)
        rows.append(r)
        if "error" in r:
            print(f"{name} n={n}: failed {r['error']}")
            continue
        print(f"{name:11} n={n:3d}  build {r['build_cpu']:7.2f}  solve {r['solve_cpu']:7.2f}  total "
              f"{r['total_cpu']:7.2f}  peak {r['mem_peak_mb']:6.0f} MB  O3 {r['o3']:.10f}  O1 {r['o1']:.6f}  "
              f"it {r['iterations']}  {r['status']}")
    if out_json:
        with open(out_json, "w") as fh:
            json.dump(rows, fh)


def run_case(case, method, n, hessian):
    cmd = [sys.executable, __file__, "--child", case, method, str(n)]
    if hessian:
        cmd += ["--hessian", hessian]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
    wall = time.perf_counter() - w0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        return {"case": case, "method": method, "n": n, "error": f"exit {proc.returncode}: "
                                                                  f"{proc.stderr.strip().splitlines()[-1:]}"}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_cpu"] = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    out["process_wall"] = wall
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,100,1000")
    ap.add_argument("--big", action="store_true", help="also N = 10000")
    ap.add_argument("--cases", default="pose,position")
    ap.add_argument("--hessian", default=None, help="IPOPT Hessian option (default: the library's default)")
    ap.add_argument("--polish", action="store_true", help="time the design polish instead (4-DOF n=10, 5-DOF n=11)")
    ap.add_argument("--polish-json", metavar="FILE", help="with --polish: save the results (to compare designs)")
    ap.add_argument("--child", nargs=3, metavar=("CASE", "METHOD", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--polish-child", nargs=2, metavar=("PROBLEM", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]), args.hessian)
        return
    if args.polish_child:
        polish_child(args.polish_child[0], int(args.polish_child[1]))
        return
    if args.polish:
        polish_main(args.polish_json)
        return
    sizes = [int(s) for s in args.sizes.split(",")] + ([10000] if args.big else [])
    # build and cache the compiled kernels once, outside the timed children
    for case in args.cases.split(","):
        run_case(case, "ipopt", 10, args.hessian)
    print(f"identification benchmark, {os.cpu_count()} cores (shared with other jobs), one subprocess per case; "
          f"IPOPT hessian: {args.hessian or 'default'}")
    head = (f"{'case':8} {'N':>6} {'method':6} {'wall s':>8} {'cpu s':>8} {'again cpu':>9} {'proc cpu':>8} "
            f"{'nit':>4} {'peak MB':>8} {'+MB':>7} {'max|err|':>9}")
    print(head)
    print("-" * len(head))
    summary = []
    for case in args.cases.split(","):
        for n in sizes:
            rows = {}
            for method in ("lls", "ipopt"):
                r = run_case(case, method, n, args.hessian)
                rows[method] = r
                if "error" in r:
                    print(f"{case:8} {n:6d} {method:6} failed: {r['error']}")
                    continue
                ok = "" if r["success_first"] and r["success_again"] else "  (NOT converged)"
                print(f"{case:8} {n:6d} {method:6} {r['wall_first']:8.3f} {r['cpu_first']:8.3f} "
                      f"{r['cpu_again']:9.3f} {r['process_cpu']:8.2f} {r['nit_first']:4d} {r['mem_peak_mb']:8.0f} "
                      f"{r['mem_peak_mb'] - r['mem_setup_mb']:7.0f} {r['max_err_first']:9.2e}{ok}", flush=True)
            if all("error" not in r for r in rows.values()):
                a, b = rows["lls"], rows["ipopt"]
                summary.append(f"{case:8} {n:6d}  IPOPT/LLS: cpu {b['cpu_first'] / a['cpu_first']:6.2f}x "
                               f"(again {b['cpu_again'] / a['cpu_again']:5.2f}x, whole process "
                               f"{b['process_cpu'] / a['process_cpu']:5.2f}x), wall "
                               f"{b['wall_first'] / a['wall_first']:6.2f}x, peak memory "
                               f"{b['mem_peak_mb'] / a['mem_peak_mb']:5.2f}x, memory above setup "
                               f"{(b['mem_peak_mb'] - b['mem_setup_mb']):.0f} vs "
                               f"{(a['mem_peak_mb'] - a['mem_setup_mb']):.0f} MB")
    print()
    print("\n".join(summary))
    print("target: IPOPT within 3x of LLS CPU at N = 1000")


if __name__ == "__main__":
    main()
