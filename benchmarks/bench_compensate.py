"""Benchmark: offline compensation of 10 000 targets (ur5e, full pose, joint targets).

The calibrated parameters come from a simulated calibration (a truth with 2 mm and 0.05° on every declared
parameter, 40 random configurations measured with tracker noise, LLS). Two sets of 10 000 joint targets:
``uniform`` (drawn uniformly within the joint limits: it includes targets near singularities and at the
±180° limits) and ``workspace`` (at least 15° inside every joint limit and away from singularities:
σmin/σmax of the task Jacobian above 0.03). For each: wall and CPU seconds of ``oc.compensate`` (the best
of ``--repeat`` runs; the first call, which compiles or loads the kernel, is timed separately), the
share of targets that fail and why, the largest residual, and the true robot's error uncompensated and
compensated. Then the position-only variant (``--measurement position``) on 500 workspace targets: the
true tool orientation error of the program, of the compensation (nominal orientation kept) and of a
minimal-norm position-only solve, the alternative it was chosen over.
Run by hand: ``python benchmarks/bench_compensate.py [--n 10000] [--repeat 3]``.
"""

import argparse
import collections
import math
import os
import resource
import time

import numpy as np

import optcal as oc
from optcal.compensation import _kernel, _solve, compensate, compensation_errors
from optcal.measurements import true_parameters
from optcal.rotations import rotation_vector
from optcal.validation import sample_admissible


def _cpu():
    self_, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return self_.ru_utime + self_.ru_stime + children.ru_utime + children.ru_stime


def _workspace(problem, n, rng):
    lims, margin = problem.robot.limits, math.radians(15.0)
    out, seed = [], rng
    while sum(len(q) for q in out) < n:
        Q, _ = sample_admissible(problem, 4 * n, rng=seed)
        Q = Q[np.all((Q > lims[:, 0] + margin) & (Q < lims[:, 1] - margin), axis=1)]
        _, J = _kernel(problem.model)(Q, problem.model.nominal)
        s = np.linalg.svd(J, compute_uv=False)
        out.append(Q[s[:, -1] / s[:, 0] > 0.03])
        seed += 1
    return np.concatenate(out)[:n]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    problem = oc.load_problem("ur5e")
    truth = true_parameters(problem, length=2e-3, angle=math.radians(0.05), rng=1)
    Q, _ = sample_admissible(problem, 40, rng=5)
    fit = oc.identify(problem, oc.simulate_measurements(problem, Q, truth, noise="tracker", rng=2), noise="tracker",
                      method="lls")
    c0, t0 = _cpu(), time.perf_counter()
    compensate(problem, fit.p, Q[:10])
    print(f"ur5e, {args.n} joint targets, full pose to 1e-9 m / 1e-9 rad; {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.2f} at start; first call (kernel compiled or loaded) {time.perf_counter() - t0:.2f} s "
          f"wall, {_cpu() - c0:.2f} s CPU")
    sets = {"uniform": sample_admissible(problem, args.n, rng=9)[0], "workspace": _workspace(problem, args.n, 9)}
    print("targets in the robot's base frame (compensate's default; true errors in that frame)")
    print(f"{'targets':>10} {'wall [s]':>9} {'CPU [s]':>8} {'iter':>5} {'failed':>8}  {'max residual':>22}  "
          f"{'true error: program -> compensated [mm, mean]':>46}  failures")
    for name, targets in sets.items():
        best = None
        for _ in range(args.repeat):
            c0, t0 = _cpu(), time.perf_counter()
            res = compensate(problem, fit.p, targets)
            wall, cpu = time.perf_counter() - t0, _cpu() - c0
            if best is None or wall < best[0]:
                best = (wall, cpu, res)
        wall, cpu, res = best
        ok = res.ok
        err = compensation_errors(problem, res, fit.p, truth)
        why = collections.Counter(s for s in res.target_status if s != "ok")
        resid = f"{res.residual_pos[ok].max():.1e} m {res.residual_rot[ok].max():.1e} rad"
        true = (f"{err['uncompensated']['position_mm']['mean']:.3f} -> {err['compensated']['position_mm']['mean']:.4f} "
                f"(model {err['model']['position_mm']['mean']:.4f})")
        print(f"{name:>10} {wall:>9.2f} {cpu:>8.2f} {res.nit:>5} {100 * res.n_failed / res.n:>7.2f}%  {resid:>22}  "
              f"{true:>46}  {dict(why) or '-'}")

    _position_only(truth)


def _position_only(truth, n=500):
    problem = oc.load_problem("ur5e", measurement="position")
    model = problem.model
    Q, _ = sample_admissible(problem, 40, rng=5)
    fit = oc.identify(problem, oc.simulate_measurements(problem, Q, truth, noise="tracker", rng=2), noise="tracker",
                      method="lls")
    targets = _workspace(problem, n, 3)
    goal = model.fk_batch(targets)
    kept = compensate(problem, fit.p, targets, frame="measurement")  # goal: the tracker-frame poses, as q_min's
    q_min, _, conv, _, _ = _solve(problem, fit.p, targets, goal, False)

    def errors(Qc):
        A = model.fk_batch(Qc, truth)
        rot = np.degrees(np.linalg.norm(rotation_vector(A[:, :3, :3] @ np.swapaxes(goal[:, :3, :3], 1, 2)), axis=1))
        return np.linalg.norm(A[:, :3, 3] - goal[:, :3, 3], axis=1).mean() * 1e3, rot.mean(), rot.max()

    print(f"position-only ur5e, {n} workspace targets ({kept.n_failed} failed, minimal-norm converged "
          f"{int(conv.sum())}): true error, position mean [mm], orientation mean / max [deg]")
    for label, Qc in (("program as is", targets), ("nominal orientation kept", kept.q), ("minimal-norm position", q_min)):
        pos, rot, worst = errors(Qc)
        print(f"  {label:<26} {pos:>9.4f} {rot:>9.4f} / {worst:.4f}")


if __name__ == "__main__":
    main()
