"""Benchmark of designs on large sampled candidate pools (run by hand: ``python benchmarks/bench_pools.py``).

Cases, each in a fresh subprocess. The table gives the design's wall and CPU time (``time.process_time`` plus
its compiler children) and the peak RSS when the design is done (``ru_maxrss``); the progress lines give the
whole child's usage from ``os.wait4`` (``RUSAGE_CHILDREN`` of that one child), extra measurements included:

- ``ur5e`` (6 axes, m = 30) with 10⁵ and 10⁶ uniform random candidates (``sample:N``, seed 0);
- ``panda`` (7 axes, m = 34) with 10⁶ candidates;

each the full ``oc.design`` pipeline with default settings (size selection, 6 exchange tries, set
shrinking, IPOPT polish, the certificate over the whole pool: ``certify``'s quick mode, started from the
exchange's design); the full certificate mode with the O1 constraint is timed afterwards over the same pool. Above ``DesignSettings.screen_above``
(300 000) candidates the exchange is screened: its tries run on a seeded random sub-sample of 100 000
candidates, then one exchange runs over the whole pool from the best design found.

The 10⁵ case also times the exchange stage (6 tries, same pool, n, O1ˢ and seed) in the same process three
ways: as now; with the per-matrix LAPACK q×q kernels (``optcal.doe._pool.reference_kernels``); and with the
code before this change (commit ``BASELINE``, extracted from git and imported as ``optcal_base``: the
all-float64, unbatched path), and checks that they pick the same design. A kernel micro-benchmark gives µs
per candidate of each q×q kernel, batched and per-matrix, on the same random stacks (6×30 blocks).

``--blas 1`` runs every case with ``OPENBLAS_NUM_THREADS=1`` (``both``: both settings). On a shared
machine OpenBLAS's threads fight the other jobs for the cores, and mid-size products get several times
slower; single-threaded BLAS is then faster.

Targets: 10⁶ candidates (6 axes) under 3 minutes and under 2 GB on a 2-core machine.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BASELINE = "c1375fa"  # main before the batched kernels and compact pools: the per-matrix LAPACK exchange

CASES = [("ur5e", 100_000, True), ("ur5e", 1_000_000, False), ("panda", 1_000_000, False)]


def _load():
    try:
        with open("/proc/loadavg") as fh:
            return fh.read().split()[:3]
    except OSError:
        return ["?"] * 3


def run_case(name, N, compare):
    """In the child: the whole pipeline on ``sample:N``; prints one JSON line."""
    import numpy as np

    import optcal as oc
    from optcal.doe import _pool, exchange_design

    from optcal.doe import certify
    from optcal.doe._pool import information

    import resource

    problem = oc.load_problem(name)
    problem.model.jacobian_batch(np.zeros((1, problem.n_joints)))  # compile (or load) the model first
    usage = lambda: resource.getrusage(resource.RUSAGE_CHILDREN)  # noqa: E731  (compiler runs, if any)
    c0, k0 = time.process_time(), usage()
    t0 = time.perf_counter()
    pool = oc.candidate_pool(problem, f"sample:{N}", rng=0)
    t_pool = time.perf_counter() - t0
    r = oc.design(problem, pool=pool, rng=0)
    wall = time.perf_counter() - t0
    k1 = usage()
    cpu = time.process_time() - c0 + (k1.ru_utime + k1.ru_stime) - (k0.ru_utime + k0.ru_stime)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    timings = {"sample+Jacobians": t_pool, **r.timings}
    c = r.certificate or {}
    # the pipeline's certificate is certify's default mode (quick); the full mode with the O1 constraint over
    # the same pool, timed afterwards, for its cost
    t = time.perf_counter()
    S = r.stages["exchange"]["pool_indices"]
    full = certify(pool, r.n, information(problem.model.jacobian_batch(r.Q)), r.indices["O3"], r.indices["O1"],
                   mode="full", o1_min=r.o1_min, M_refs=[pool.M(S)], start=S, pool_label=pool.describe(),
                   off_grid=True, pool_scope=pool.scope())
    t_full = time.perf_counter() - t
    out = {"problem": name, "N": N, "wall_design": wall, "cpu_design": cpu, "peak_mb_design": rss, "timings": timings,
           "n": r.n, "O1_min": r.o1_min,
           "full_certificate": {"seconds": t_full, "O3_upper": full["O3_upper"],
                                "O3_gap_percent": full["O3_gap_percent"],
                                "O3_upper_constrained": full.get("O3_upper_constrained"),
                                "O3_constrained_gap_percent": full.get("O3_constrained_gap_percent")},
           "O3_upper_constrained": c.get("O3_upper_constrained"),
           "O1": r.indices["O1"], "O3": r.indices["O3"], "exchange_O3": r.stages["exchange"]["O3"],
           "O3_upper": c.get("O3_upper"), "O3_gap_percent": c.get("O3_gap_percent"),
           "pool": r.stages["pool"], "screening": r.stages["exchange"].get("screening"),
           "covers": (c.get("covers") or {}).get("O3_upper"), "note": c.get("note"), "status": r.status}
    if compare:
        kw = dict(n_tries=6, n_start=problem.n_min, rng=1)
        t = time.perf_counter()
        new = exchange_design(pool, r.n, r.o1_min, "O3", **kw)
        t_new = time.perf_counter() - t
        with _pool.reference_kernels():
            t = time.perf_counter()
            old = exchange_design(pool, r.n, r.o1_min, "O3", **kw)
            t_old = time.perf_counter() - t
        base = _baseline()
        t = time.perf_counter()
        before = base.exchange_design(pool.J, r.n, r.o1_min, "O3", **kw)
        t_base = time.perf_counter() - t
        out["compare"] = {"batched_s": t_new, "reference_s": t_old, "ratio": t_old / t_new, "baseline_s": t_base,
                          "baseline_ratio": t_base / t_new,
                          "same_design": new.indices.tolist() == old.indices.tolist() == before.indices.tolist(),
                          "O3": [new.o3, old.o3, before.o3]}
        out["kernels"] = kernels(np)
    print("RESULT " + json.dumps(out, default=float))


def _baseline():
    """``optcal.doe.exchange`` of commit BASELINE, imported as ``optcal_base`` (extracted with ``git archive``)."""
    tmp = tempfile.mkdtemp(prefix="optcal-base-")
    data = subprocess.run(["git", "-C", str(REPO), "archive", BASELINE, "optcal"], capture_output=True,
                          check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(tmp)
    os.rename(os.path.join(tmp, "optcal"), os.path.join(tmp, "optcal_base"))
    sys.path.insert(0, tmp)
    import optcal_base.doe.exchange as exchange

    return exchange


def kernels(np):
    """µs per candidate of each q×q kernel, batched vs per-matrix LAPACK, on the same 6×30 stacks."""
    from optcal.doe import _pool

    rng = np.random.default_rng(0)
    k, q, m = 32768, 6, 30
    J = rng.normal(size=(k, q, m)) * 0.3
    A = rng.normal(size=(3 * m, m))
    M = A.T @ A
    F = _pool.pd_factor(M)
    C = F.Linv
    eig = np.linalg.eigh(M)
    beta2 = float(0.5 * (eig[0][1] + eig[0][2]))  # two negative eigenvalues of M − βI: the eigvalsh branch
    beta1 = float(0.5 * (eig[0][0] + eig[0][1]))
    Y = (J.reshape(k * q, m) @ F.Linv.T).reshape(k, q, m)
    G = np.eye(q) + np.matmul(Y, np.swapaxes(Y, 1, 2))
    cases = {
        "log det, D scores (update_terms)": lambda: _chunks(lambda Jc: _pool.update_terms(F, Jc, 1.0), J),
        "trace, A scores (update_terms + solve)": lambda: _chunks(lambda Jc: _pool.update_terms(F, Jc, 1.0, C), J),
        "inertia test, 1 negative (beats)": lambda: _chunks(lambda Jc: _pool.beats(M, Jc, beta1, eig), J),
        "inertia test, 2 negative (beats)": lambda: _chunks(lambda Jc: _pool.beats(M, Jc, beta2, eig), J),
        "determinant lemma (add_logdet_lemma)": lambda: _chunks(lambda Jc: _pool.add_logdet_lemma(M, Jc), J),
        "6x6 log det only (slogdet vs LDLt)": lambda: _chunks(_logdet6, G),
        "6x6 inertia only (eigvalsh vs LDLt)": lambda: _chunks(_inertia6, G - 1.5 * np.eye(q)),
    }
    out = {}
    for label, fn in cases.items():
        best = {}
        for rep in range(3):
            for mode in ("batched", "reference"):
                if mode == "reference":
                    with _pool.reference_kernels():
                        t = time.perf_counter()
                        fn()
                        dt = time.perf_counter() - t
                else:
                    t = time.perf_counter()
                    fn()
                    dt = time.perf_counter() - t
                best[mode] = min(best.get(mode, dt), dt)
        out[label] = {mode: 1e6 * v / k for mode, v in best.items()}
    return out


def _logdet6(G):
    import numpy as np

    from optcal.doe import _pool

    if _pool._REFERENCE:
        return np.linalg.slogdet(G)
    return _pool.logdet_pd_entries(_pool.stack_entries(G))


def _inertia6(G):
    import numpy as np

    from optcal.doe import _pool

    if _pool._REFERENCE:
        return np.sum(np.linalg.eigvalsh(G) < 0, axis=1)
    return _pool.negative_count_entries(_pool.stack_entries(G))


def _chunks(fn, J):
    from optcal.doe import _pool

    step = _pool._CHUNK
    for s in range(0, J.shape[0], step):
        fn(J[s:s + step])


def spawn(name, N, compare, threads):
    env = dict(os.environ)
    if threads is not None:
        env["OPENBLAS_NUM_THREADS"] = str(threads)
        env["OMP_NUM_THREADS"] = str(threads)
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, __file__, "--case", name, str(N), str(int(compare))], env=env,
                            stdout=subprocess.PIPE, text=True)
    text = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    line = next((ln for ln in text.splitlines() if ln.startswith("RESULT ")), None)
    if status != 0 or line is None:
        return {"problem": name, "N": N, "error": f"exit status {status}", "wall": wall}
    out = json.loads(line[7:])
    out.update(wall=wall, cpu=usage.ru_utime + usage.ru_stime, peak_mb=usage.ru_maxrss / 1024.0,
               blas_threads=threads or "default")
    return out


def table(results):
    head = ["case", "BLAS", "design wall s", "design CPU s", "peak MB", "n", "O1", "O3", "O3 bound (gap)", "storage",
            "strategy", "stages (s)"]
    rows = []
    for r in results:
        if "error" in r:
            rows.append([f"{r['problem']} {r['N']:.0e}", "", f"{r['wall']:.0f}", "-", "-", r["error"]] + [""] * 6)
            continue
        sc = r["screening"]
        strategy = (f"screened: 6 tries on {sc['subsample']:,}, then {sc['full_pool_exchanges']} exchanges on all"
                    if sc else "6 tries on the whole pool")
        rows.append([f"{r['problem']} {r['N']:,}", str(r["blas_threads"]), f"{r['wall_design']:.0f}",
                     f"{r['cpu_design']:.0f}", f"{r['peak_mb_design']:.0f}", str(r["n"]), f"{r['O1']:.4f}", f"{r['O3']:.4f}",
                     f"{r['O3_upper']:.4f} ({r['O3_gap_percent']:.1f} %)", r["pool"]["storage"], strategy,
                     ", ".join(f"{k} {v:.0f}" for k, v in r["timings"].items())])
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--blas", choices=("default", "1", "both"), default="both",
                    help="BLAS threads of the cases: the default, one (OPENBLAS_NUM_THREADS=1), or both")
    ap.add_argument("--only", help="run only cases of this problem")
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every pool size (e.g. 0.01 for a smoke test)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args()
    if args.case:
        return run_case(args.case[0], int(args.case[1]), bool(int(args.case[2])))
    settings = {"default": [None], "1": [1], "both": [1, None]}[args.blas]
    print(f"load average before: {' '.join(_load())} (2-core machine, shared with other jobs)")
    results = []
    for threads in settings:
        for name, N, compare in CASES:
            if args.only and name != args.only:
                continue
            N = max(1000, int(N * args.scale))
            r = spawn(name, N, compare, threads)
            results.append(r)
            print(f"  {name} {N:,} (BLAS threads {threads or 'default'}): the whole child process (design, then the "
                  f"extra measurements) {r.get('wall', 0):.0f} s wall, {r.get('cpu', 0):.0f} s CPU, peak "
                  f"{r.get('peak_mb', 0):.0f} MB (os.wait4); load now {' '.join(_load())}", flush=True)
    print()
    print(table(results))
    for r in results:
        if "compare" in r:
            c = r["compare"]
            print(f"\n{r['problem']} {r['N']:,}, BLAS threads {r['blas_threads']}: exchange stage (6 tries, same pool, "
                  f"n, O1s and seed): now {c['batched_s']:.1f} s; with the per-matrix LAPACK kernels "
                  f"{c['reference_s']:.1f} s ({c['ratio']:.2f}x); the code before (commit {BASELINE}, all-float64, "
                  f"unbatched) {c['baseline_s']:.1f} s ({c['baseline_ratio']:.2f}x); same design: {c['same_design']}")
            print("  kernel (µs per candidate, 6x30 blocks): batched / per-matrix LAPACK")
            for label, v in r["kernels"].items():
                print(f"    {label}: {v['batched']:.2f} / {v['reference']:.2f} ({v['reference'] / v['batched']:.1f}x)")
    print("\ncertificates over the whole pool (the pipeline's: certify's quick mode; full mode with the O1 constraint "
          "timed afterwards):")
    for r in results:
        if "full_certificate" in r:
            q = r["full_certificate"]
            con = (f", O3 under O1 >= O1s <= {q['O3_upper_constrained']:.4f} ({q['O3_constrained_gap_percent']:.1f} %)"
                   if q.get("O3_constrained_gap_percent") is not None else "")
            print(f"  {r['problem']} {r['N']:,} (BLAS {r['blas_threads']}): quick {r['timings'].get('certificate', 0):.1f} s, "
                  f"O3 <= {r['O3_upper']:.4f} (gap {r['O3_gap_percent']:.1f} %); full {q['seconds']:.1f} s, "
                  f"O3 <= {q['O3_upper']:.4f} ({q['O3_gap_percent']:.1f} %){con}")
    for r in results:
        if "covers" in r and r.get("covers"):
            print(f"\ncertificate of {r['problem']} {r['N']:,} covers: {r['covers']}\n  note: {r['note']}")
            break
    print(f"\nload average after: {' '.join(_load())}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, default=float, indent=1)


if __name__ == "__main__":
    main()
