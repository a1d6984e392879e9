"""Batched identification-Jacobian evaluation over the 4-DOF candidate pool (20 736 configurations).

Prints, in one run: compiled CasADi (generated C through buffers, optcal's default path), interpreted
CasADi (the same map through buffers, OPTCAL_NO_COMPILE), a Python loop over the CasADi Function,
and vectorised numpy central finite differences; with ratios against the compiled path and the
largest difference between the paths.

    python benchmarks/bench_jacobian.py [--problem paper_4dof] [--repeat 5]
"""

import argparse
import os
import time

import numpy as np

import optcal as oc
from optcal.kinematics import KinematicModel


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    n = np.broadcast(a).shape
    R = np.zeros(n + (4, 4))
    R[..., 3, 3] = 1
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    k = 3 - i - j
    R[..., k, k] = 1
    R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
    return R


def _trans(x, y, z, n):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = x, y, z
    return T


def numpy_fk(robot, q, p):
    """Vectorised modified-DH forward kinematics, shape (N, 4, 4)."""
    names = robot.parameter_names
    n = q.shape[0]
    T = np.tile(np.eye(4), (n, 1, 1))
    for i, joint in enumerate(robot.joints, 1):
        v = {k: p[names.index(f"{k}{i}")] for k in joint.parameter_kinds}
        A = (_rot("x", np.full(n, v["alpha"])) @ _trans(v["a"], 0, 0, n) @ _rot("z", v["theta"] + q[:, i - 1])
             @ _trans(0, 0, v["d"], n) @ _rot("y", np.full(n, v["beta"])))
        T = T @ A
    return T


def numpy_fd_jacobian(problem, q, h=1e-6):
    robot, p = problem.robot, problem.robot.nominal
    J = np.empty((q.shape[0], 6, problem.n_params))
    for c, k in enumerate(problem.param_index):
        dp = np.zeros_like(p)
        dp[k] = h
        Tp, Tm = numpy_fk(robot, q, p + dp), numpy_fk(robot, q, p - dp)
        J[:, :3, c] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        S = Tp[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2)
        J[:, 3:, c] = 0.5 * np.stack([S[:, 2, 1] - S[:, 1, 2], S[:, 0, 2] - S[:, 2, 0], S[:, 1, 0] - S[:, 0, 1]], 1) / (2 * h)
    return J


def best_of(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="paper_4dof")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    problem = oc.load_problem(args.problem)
    q = problem.candidates()
    n = len(q)
    compiled = problem.model
    compiled.jacobian_batch(q[:10])  # compile (or load from cache) outside the timing
    os.environ["OPTCAL_NO_COMPILE"] = "1"
    interpreted = KinematicModel(problem.robot, problem.parameters, problem.measurement)
    interpreted.jacobian_batch(q[:10])
    del os.environ["OPTCAL_NO_COMPILE"]
    p = problem.robot.nominal

    rows = []
    t_c, J_c = best_of(lambda: compiled.jacobian_batch(q), args.repeat)
    rows.append(("compiled CasADi (C, buffers)", t_c, J_c))
    t_i, J_i = best_of(lambda: interpreted.jacobian_batch(q), args.repeat)
    rows.append(("interpreted CasADi (map, buffers)", t_i, J_i))
    sub = q[:2000]
    t_l, _ = best_of(lambda: [np.array(compiled.jacobian(qq, p)) for qq in sub], 1)
    t_l *= n / len(sub)
    rows.append(("Python loop over ca.Function (extrapolated)", t_l, None))
    t_f, J_f = best_of(lambda: numpy_fd_jacobian(problem, q), max(1, args.repeat // 2))
    rows.append(("numpy central differences (vectorised)", t_f, J_f))

    print(f"{args.problem}: {n} configurations x {problem.n_rows} rows x {problem.n_params} parameters")
    print(f"{'path':46s} {'time [ms]':>10s} {'ratio':>8s} {'max |J - J_compiled|':>22s}")
    for name, t, J in rows:
        diff = "" if J is None else f"{np.abs(J - J_c).max():.2e}"
        print(f"{name:46s} {1e3 * t:10.2f} {t / t_c:8.1f} {diff:>22s}")


if __name__ == "__main__":
    main()
