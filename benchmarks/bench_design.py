"""Benchmark of the design pipeline (run by hand: ``python benchmarks/bench_design.py [--skip-5dof]``).

Prints, in one run:
- the full ``proposed`` pipeline (size selection, exchange, set shrinking, IPOPT polish, certificate) on
  paper_4dof (n = 10, O1ˢ from size selection) and paper_5dof (248 832 candidates, n and O1ˢ from size
  selection): wall time, O3, O1, certificate gap and the process's peak RSS (``resource.getrusage``);
- the same exchange with fast scoring (determinant lemma + Rayleigh bounds + pruning) and with naive
  scoring (exact eigvalsh of every feasible candidate, ``prune=False``), same initial sets, and the
  ratio. For paper_5dof the naive run uses one try (it takes minutes otherwise); both are timed with
  that one try.

Targets (2-core machine): paper_4dof pipeline < 5 s, paper_5dof < 60 s and < 2 GB.
"""

from __future__ import annotations

import argparse
import resource
import time

import optcal as oc
from optcal.doe import Pool, design, exchange_design


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def pipeline(name, n=None):
    problem = oc.load_problem(name)
    t = time.perf_counter()
    pool = Pool(problem)
    r = design(problem, n, None, rng=0, pool=pool)
    wall = time.perf_counter() - t
    c = r.certificate
    print(f"{name}: full pipeline {wall:.2f} s (pool Jacobian included), n = {r.n}, O1_min = {r.o1_min:.4f}")
    print(f"  O1 = {r.indices['O1']:.4f}  O3 = {r.indices['O3']:.5f}  (exchange O3 {r.stages['exchange']['O3']:.5f})"
          f"  certificate O3 <= {c['O3_upper']:.5f}, gap {c['O3_gap_percent']:.2f} %  status {r.status}")
    print("  stages: " + ", ".join(f"{k} {v:.2f} s" for k, v in r.timings.items()))
    print(f"  peak RSS of the process so far {_rss_mb():.0f} MB (resource.getrusage)")
    return problem, pool, r


def exchange_ratio(name, pool, n, o1_min, n_tries):
    times, res = {}, {}
    for prune in (True, False):
        t = time.perf_counter()
        res[prune] = exchange_design(pool.J, n, o1_min, "O3", n_tries=n_tries, n_start=pool.problem.n_min,
                                     rng=1, prune=prune)
        times[prune] = time.perf_counter() - t
    same = list(res[True].indices) == list(res[False].indices)
    print(f"{name}: exchange ({n_tries} tries) fast {times[True]:.2f} s ({res[True].evaluated} exact evaluations) "
          f"vs naive {times[False]:.2f} s ({res[False].evaluated}): ratio {times[False] / times[True]:.1f}x, "
          f"O3 {res[True].o3:.5f} vs {res[False].o3:.5f}, same design: {same}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-5dof", action="store_true")
    args = ap.parse_args()
    print("(timings on a shared 2-core machine; other processes may be running)")
    _, pool4, r4 = pipeline("paper_4dof", 10)
    exchange_ratio("paper_4dof", pool4, 10, r4.o1_min, 6)
    if not args.skip_5dof:
        del pool4
        _, pool5, r5 = pipeline("paper_5dof")
        exchange_ratio("paper_5dof", pool5, r5.n, r5.o1_min, 1)
    print(f"peak RSS of the whole run {_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
