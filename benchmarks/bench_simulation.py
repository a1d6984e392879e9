"""Benchmark: worker choice for the Monte-Carlo study (paper_4dof, the paper's Table 5 design, LLS).

For a 200-run and a 2000-run study, one process runs each with ``workers=1`` (in-process), ``workers=2``
(spawned pool; the time includes starting it) and ``workers="auto"`` (what ``optcal simulate`` does by
default), and prints wall and CPU seconds (this process and its reaped children, i.e. the workers)
with the wall-time ratio against 1 worker. It also checks that all three give identical numbers and
prints the worker count that ``auto`` chose. Run by hand:
``python benchmarks/bench_simulation.py [--runs 200 2000] [--repeat 1]``.
The best of ``--repeat`` runs is printed (the machine may be shared).
"""

import argparse
import os
import resource
import time

import numpy as np

import optcal as oc
import optcal._workers as _workers
import optcal.simulation as sim

TABLE5_DEG = [[143.4, 68, -122, 90], [96, -60, 169.5, -36], [-105, 150, 30, -30], [40, 90, 178, 70],
              [134.4, 180, -60, 180], [90, -60, 70, -144], [148.5, 152, 170, 180], [-92, -40, 165, 0],
              [-90, 180, 180, 180], [148.5, 0, -158, 30]]


def _cpu():
    self_, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return self_.ru_utime + self_.ru_stime + children.ru_utime + children.ru_stime


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    problem = oc.load_problem("paper_4dof")
    designs = {"table5": np.radians(TABLE5_DEG)}
    sim.simulate_study(problem, designs, runs=4, rng=0)  # warm-up: compiled kernels built / loaded

    chosen = []
    choose = _workers._choose_workers   # patched where the engine reads it
    _workers._choose_workers = lambda *a: chosen.append(choose(*a)) or chosen[-1]

    print(f"paper_4dof, Table 5 design, LLS, 100 validation configurations, {sim._available_cpus()} CPUs available, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    print(f"{'runs':>6} {'workers':>8} {'wall [s]':>9} {'CPU [s]':>8} {'wall / 1 worker':>16}  notes")
    for runs in args.runs:
        results, walls = {}, {}
        for workers in (1, 2, "auto"):
            best = None
            for _ in range(args.repeat):
                chosen.clear()
                c0, t0 = _cpu(), time.perf_counter()
                res = sim.simulate_study(problem, designs, runs=runs, rng=0, workers=workers)
                wall, cpu = time.perf_counter() - t0, _cpu() - c0
                if best is None or wall < best[0]:
                    best = (wall, cpu, list(chosen))
            results[workers], walls[workers] = res, best[0]
            note = f"auto chose {best[2][0]} worker(s)" if workers == "auto" and best[2] else ""
            if workers == "auto" and not best[2]:
                note = "auto: every run done while timing"
            print(f"{runs:>6} {workers!s:>8} {best[0]:>9.2f} {best[1]:>8.2f} {best[0] / walls[1]:>16.2f}  {note}")
        same = all(np.array_equal(getattr(results[1].designs[0], k), getattr(results[w].designs[0], k), equal_nan=True)
                   for w in (2, "auto") for k in ("delta_mean", "delta_var", "p_mean", "p_var"))
        print(f"{'':>6} identical results for 1, 2 and auto: {same}")


if __name__ == "__main__":
    main()
