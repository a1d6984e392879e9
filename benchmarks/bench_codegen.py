"""Evaluations per second of the generated identification Jacobian, called from C, against the Python path.

    python benchmarks/bench_codegen.py [--problem paper_4dof] [--seconds 1.0]

Generates the C package for the problem, compiles a small C timing loop (``cc -std=c99 -O2``) that calls
``<prefix>_jacobian`` over the problem's candidate pool, and compares with, in the same process:

- ``model.jacobian(q, p)`` called once per configuration from Python (interpreted CasADi SX, DM result),
- the generated function loaded back with ``oc.compile_codegen`` and called once per configuration,
- ``model.jacobian_batch(Q, p)`` over the whole pool (compiled map through buffers, optcal's fast path).

Each result is the best of a few repeats; figures on a shared machine vary.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import optcal as oc
from optcal._compile import c_compiler

TIMING_C = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "bench.h"
#include "parameters.h"

static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double) t.tv_sec + 1e-9 * (double) t.tv_nsec;
}

int main(int argc, char** argv) {
  long n = atol(argv[1]), reps = atol(argv[2]), r, i, k;
  double* q = (double*) malloc((size_t) n * BENCH_N_Q * sizeof(double));
  double J[BENCH_N_ROWS * BENCH_N_PARAMS], checksum = 0, best = 1e300;
  const casadi_real* arg[bench_jacobian_SZ_ARG + 1];
  casadi_real* res[bench_jacobian_SZ_RES + 1];
  casadi_int iw[bench_jacobian_SZ_IW + 1];
  casadi_real w[bench_jacobian_SZ_W + 1];
  for (i = 0; i < n * BENCH_N_Q; ++i)
    if (scanf("%lf", &q[i]) != 1) return 1;
  arg[1] = bench_nominal;
  res[0] = J;
  for (r = 0; r < reps; ++r) {
    double t0 = now(), dt;
    for (i = 0; i < n; ++i) {
      arg[0] = q + i * BENCH_N_Q;
      bench_jacobian(arg, res, iw, w, 0);
      for (k = 0; k < BENCH_N_ROWS * BENCH_N_PARAMS; ++k) checksum += J[k];
    }
    dt = now() - t0;
    if (dt < best) best = dt;
  }
  printf("%.9g %.17g\n", best, checksum / (double) reps);
  return 0;
}
"""


def best_of(f, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="paper_4dof")
    ap.add_argument("--measurement", choices=["pose", "position"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--n-python", type=int, default=2000, help="configurations for the per-call Python loops")
    args = ap.parse_args(argv)

    cc = c_compiler()
    if cc is None:
        sys.exit("bench_codegen: no C compiler found")
    overrides = {"measurement": args.measurement} if args.measurement else {}
    problem = oc.load_problem(args.problem, **overrides)
    model = problem.model
    Q = problem.candidates()
    p = model.nominal
    n = len(Q)
    print(f"problem {problem.name} ({problem.measurement}): Jacobian {model.n_rows} x {model.n_params}, "
          f"pool of {n} configurations; best of {args.repeats}")

    with tempfile.TemporaryDirectory() as tmp:
        pkg = Path(tmp) / "pkg"
        oc.generate_c(problem, pkg, prefix="bench")
        (pkg / "timing.c").write_text(TIMING_C)
        exe = pkg / "timing"
        flags = ["-std=c99", "-O2"]
        subprocess.run([cc, *flags, "-o", str(exe), str(pkg / "timing.c"), str(pkg / "bench.c"), "-lm"],
                       check=True, capture_output=True)
        text = "\n".join(" ".join(repr(float(v)) for v in row) for row in Q) + "\n"
        out = subprocess.run([str(exe), str(n), str(args.repeats)], input=text, capture_output=True, text=True,
                             check=True).stdout.split()
        t_c, checksum = float(out[0]), float(out[1])
        lib = oc.compile_codegen(pkg)

        J_batch = model.jacobian_batch(Q, p)
        if not np.isclose(checksum, J_batch.sum(), rtol=1e-9, atol=1e-9):
            sys.exit(f"bench_codegen: C checksum {checksum} differs from the Python model's {J_batch.sum()}")
        t_batch = best_of(lambda: model.jacobian_batch(Q, p), args.repeats)

        Qs = Q[np.random.default_rng(0).choice(n, size=min(args.n_python, n), replace=False)]
        t_py = best_of(lambda: [model.jacobian(q, p) for q in Qs], args.repeats) / len(Qs)
        t_ext = best_of(lambda: [lib.jacobian(q, p) for q in Qs], args.repeats) / len(Qs)

    rate_c = n / t_c
    rows = [
        (f"generated C, C loop ({' '.join(flags)})", rate_c),
        ("model.jacobian_batch (compiled map, whole pool)", n / t_batch),
        ("generated C via oc.compile_codegen, per call from Python", 1 / t_ext),
        ("model.jacobian(q, p) per call from Python (SX, DM)", 1 / t_py),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"{'path':<{width}}  {'evals/s':>12}  {'C / path':>9}")
    for label, rate in rows:
        print(f"{label:<{width}}  {rate:12.4g}  {rate_c / rate:9.2f}")
    print(f"C: {1e9 * t_c / n:.0f} ns per Jacobian")


if __name__ == "__main__":
    main()
