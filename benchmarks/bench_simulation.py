"""Benchmark: the paper's calibration study, 500 runs x 3 designs on paper_4dof, 100 validation configurations.

Wall time with 1 worker (in-process) and with 2 worker processes (spawned; the time includes starting
them), printed with the ratio. Target: under 60 s with 2 workers. Also checks that both give identical
numbers. Run by hand: ``python benchmarks/bench_simulation.py [--runs 500] [--workers 2]``.

The designs: the paper's Table 5 (its proposed design) and two random 10-configuration designs.
"""

import argparse
import os
import time

import numpy as np

import optcal as oc
from optcal.simulation import random_configurations, simulate_study

TABLE5_DEG = [[143.4, 68, -122, 90], [96, -60, 169.5, -36], [-105, 150, 30, -30], [40, 90, 178, 70],
              [134.4, 180, -60, 180], [90, -60, 70, -144], [148.5, 152, 170, 180], [-92, -40, 165, 0],
              [-90, 180, 180, 180], [148.5, 0, -158, 30]]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--method", default="lls", choices=("lls", "ipopt"))
    args = ap.parse_args()
    problem = oc.load_problem("paper_4dof")
    designs = {"table5": np.radians(TABLE5_DEG), "random-a": random_configurations(problem, 10, rng=1),
               "random-b": random_configurations(problem, 10, rng=2)}
    # warm-up: compiled kernels are built/cached before any timing
    simulate_study(problem, designs, runs=2, rng=0, method=args.method)

    t0 = time.perf_counter()
    serial = simulate_study(problem, designs, runs=args.runs, rng=0, workers=1, method=args.method)
    t_serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    parallel = simulate_study(problem, designs, runs=args.runs, rng=0, workers=args.workers, method=args.method)
    t_parallel = time.perf_counter() - t0

    same = all(np.array_equal(a.delta_mean, b.delta_mean, equal_nan=True) and
               np.array_equal(a.p_mean, b.p_mean, equal_nan=True)
               for a, b in zip(serial.designs, parallel.designs))
    n_ident = args.runs * len(designs)
    print(f"paper_4dof study: {args.runs} runs x {len(designs)} designs, 100 validation configurations, "
          f"method {args.method}, {os.cpu_count()} cores")
    print(f"1 worker : {t_serial:7.2f} s  ({1e3 * t_serial / n_ident:.2f} ms per run)")
    print(f"{args.workers} workers: {t_parallel:7.2f} s  (incl. process start-up)")
    print(f"speed-up  : {t_serial / t_parallel:.2f}x   target < 60 s with 2 workers: "
          f"{'met' if t_parallel < 60 else 'NOT met'}   identical results: {same}")
    print()
    print(serial.table())


if __name__ == "__main__":
    main()
