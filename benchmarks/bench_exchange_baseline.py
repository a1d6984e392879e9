"""optcal's DETMAX exchange beside a plain numpy greedy D-optimal design, in one process, on one pool.

Run by hand: ``python benchmarks/bench_exchange_baseline.py [--n-pool 100000] [--out FILE]``.

The pool is ``ur5e`` ``sample:N`` (seed 0), built once. Then, each timed with wall (``perf_counter``) and CPU
(``time.process_time``) seconds and the peak RSS above the pool's (a sampling thread reading
``/proc/self/statm``):

- ``greedy``: a plain numpy greedy D-optimal design written here, independent of optcal's kernels. From
  M = εI (ε = 1e-6·tr(Σ_c J_cᵀJ_c)/(N m)), n steps; each step factors M = LLᵀ, whitens every block with ONE
  GEMM (Y = J L⁻ᵀ over the stacked (N q, m) rows), scores every candidate by the determinant lemma
  log det(I + Y_c Y_cᵀ) (batched q×q Gram and Cholesky) and adds the best candidate (ties: smallest index)
  that is at least the problem's minimum separation from those chosen (revolute joints modulo a turn);
- ``optcal design``: ``oc.design(problem, n_poses=17, method="detmax-o1", certificate="none", pool=pool)``
  (the CLI's ``optcal design ur5e --pool sample:100000 --method detmax-o1 --n-poses 17 --certificate
  none``: size selection skipped, 6 exchange tries, the separation check);
- ``optcal exchange``: the exchange alone (``exchange_design``, criterion D, 6 tries, same separation).

Each prints its final log det M (unweighted blocks, M of the design's configurations) and the CPU ratio to
the greedy baseline. Writes a JSON summary with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import threading
import time

import numpy as np


def _load():
    try:
        with open("/proc/loadavg") as fh:
            return [float(x) for x in fh.read().split()[:3]]
    except OSError:
        return None


class _PeakRSS:
    """Peak resident set size [MB] while the block runs, sampled every 5 ms (Linux ``/proc/self/statm``)."""

    def __enter__(self):
        self.page = os.sysconf("SC_PAGE_SIZE")
        self.start = self._rss()
        self.peak = self.start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _rss(self):
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self.page / 2**20

    def _run(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self._rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())


def _timed(fn):
    with _PeakRSS() as mem:
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        w, c = time.perf_counter() - w, time.process_time() - c
    return out, {"wall_s": round(w, 3), "cpu_s": round(c, 3), "peak_rss_above_start_MB": round(mem.peak - mem.start, 1),
                 "peak_rss_MB": round(mem.peak, 1)}


def greedy_d_optimal(J, n, Q=None, delta=0.0, revolute=None, chunk=16384):
    """Plain greedy D-optimal: n picks maximising log det(M + J_cᵀJ_c) from M = εI (see the module docstring).

    J (N, q, m) float64; returns the sorted pool indices."""
    N, q, m = J.shape
    trace = float(np.einsum("nqm,nqm->", J, J))
    M = (1e-6 * trace / (N * m)) * np.eye(m)
    rows = J.reshape(N * q, m)
    free = np.ones(N, dtype=bool)
    thr = delta * delta * (1 - 1e-9)
    chosen = []
    eye = np.eye(q)
    scores = np.empty(N)
    for _ in range(n):
        L = np.linalg.cholesky(M)
        Linv_T = np.linalg.inv(L).T
        for s in range(0, N, chunk):  # bounded temporaries; one GEMM per chunk of the stacked rows
            Y = (rows[s * q:(s + chunk) * q] @ Linv_T).reshape(-1, q, m)
            G = np.matmul(Y, np.swapaxes(Y, 1, 2)) + eye
            scores[s:s + chunk] = 2.0 * np.log(np.diagonal(np.linalg.cholesky(G), axis1=1, axis2=2)).sum(axis=1)
        scores[~free] = -np.inf
        i = int(np.argmax(scores))
        chosen.append(i)
        M = M + J[i].T @ J[i]
        free[i] = False
        if delta > 0 and Q is not None:
            D = Q - Q[i]
            if revolute is not None:
                r = np.asarray(revolute, dtype=bool)
                D[:, r] -= 2 * math.pi * np.round(D[:, r] / (2 * math.pi))
            free &= np.einsum("kj,kj->k", D, D) >= thr
    return np.sort(np.array(chosen))


def _logdet(J, idx):
    M = np.einsum("nqa,nqb->ab", J[idx], J[idx])
    sign, ld = np.linalg.slogdet(M)
    return float(ld) if sign > 0 else -math.inf


def _pool_rows(pool, Q):
    """Pool indices of the design's configurations (rows of the pool's Q, to 1e-12)."""
    out = []
    for qrow in np.atleast_2d(Q):
        k = np.flatnonzero(np.all(np.abs(pool.Q - qrow) <= 1e-12, axis=1))
        if k.size == 0:
            raise RuntimeError("a design configuration is not a pool row (the polish moved it?)")
        out.append(int(k[0]))
    return np.array(out)


def mask_microbenchmark(problem, N=1_000_000, n=17, repeat=5, seed=0):
    """ms per exchange of the minimum-separation mask: recomputed from the n members (:func:`separated`, as
    before) against kept up to date (one configuration in, one out: ``_SeparationMask``), on N random
    configurations within ``problem``'s joint limits; checks that both give the same mask."""
    from optcal.doe.exchange import _SeparationMask, separated
    from optcal.doe.settings import DesignSettings

    rng = np.random.default_rng(seed)
    lo, hi = problem.robot.limits.T
    Q = rng.uniform(lo, hi, (N, len(lo)))
    delta, revolute = DesignSettings().separation(problem), problem.robot.revolute
    S = list(rng.choice(N, n, replace=False))
    mask = _SeparationMask((Q, delta, revolute), S)
    t_old, t_new = [], []
    for _ in range(repeat):
        a = int(rng.integers(N))
        t = time.perf_counter()
        mask.add(a)
        mask.remove(S[0])
        allowed = mask.allowed
        t_new.append(time.perf_counter() - t)
        S = S[1:] + [a]
        t = time.perf_counter()
        expected = separated(Q, S, delta, revolute)
        t_old.append(time.perf_counter() - t)
        assert np.array_equal(allowed, expected)
    return {"N": N, "n": n, "recomputed_ms": round(1e3 * min(t_old), 1), "incremental_ms": round(1e3 * min(t_new), 1),
            "speedup": round(min(t_old) / min(t_new), 1), "identical": True}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-pool", type=int, default=100_000)
    ap.add_argument("--n-poses", type=int, default=17)
    ap.add_argument("--out", help="write the JSON summary here")
    ap.add_argument("--mask-only", action="store_true", help="the mask micro-benchmark only")
    ap.add_argument("--skip-design", action="store_true", help="time the exchange alone, not oc.design")
    args = ap.parse_args(argv)

    import optcal as oc
    from optcal.doe import pipeline
    from optcal.doe.exchange import exchange_design

    info = {"python": platform.python_version(), "numpy": np.__version__, "cpus": os.cpu_count(),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"), "load_before": _load(),
            "optcal": oc.__file__, "n_pool": args.n_pool, "n_poses": args.n_poses}
    problem = oc.load_problem("ur5e")
    pool, t_pool = _timed(lambda: oc.candidate_pool(problem, f"sample:{args.n_pool}", rng=0))
    info["pool"] = {"describe": pool.describe(), "storage": pool.storage, **t_pool}
    J = np.asarray(pool.J, dtype=float)
    settings = oc.DesignSettings(n_poses=args.n_poses, method="detmax-o1", certificate="none")
    delta = settings.separation(problem)
    separation = pipeline._separation(problem, pool, delta)
    info["min_separation_rad"] = delta
    info["separation_applies"] = separation is not None
    print(f"pool: {pool.describe()} ({pool.storage}); {t_pool['cpu_s']} s CPU; separation "
          f"{'on' if separation is not None else 'off'} ({math.degrees(delta):.3g} deg); load {info['load_before']}")

    info["mask"] = mask_microbenchmark(problem)
    print(f"separation mask, {info['mask']['N']} candidates, n = {info['mask']['n']}: recomputed "
          f"{info['mask']['recomputed_ms']} ms, incremental {info['mask']['incremental_ms']} ms per exchange")
    if args.mask_only:
        return

    runs = {}
    idx, t = _timed(lambda: greedy_d_optimal(J, args.n_poses, pool.Q, delta if separation is not None else 0.0,
                                             problem.robot.revolute))
    runs["greedy"] = {**t, "logdet": _logdet(J, idx), "indices": idx.tolist()}
    if not args.skip_design:
        res, t = _timed(lambda: oc.design(problem, n_poses=args.n_poses, method="detmax-o1", certificate="none",
                                          pool=pool))
        idx = np.sort(_pool_rows(pool, res.Q))
        runs["optcal design"] = {**t, "logdet": _logdet(J, idx), "indices": idx.tolist()}
    ex, t = _timed(lambda: exchange_design(pool, args.n_poses, None, "D", n_tries=settings.n_tries,
                                           n_start=problem.n_min, rng=0, separation=separation))
    runs["optcal exchange"] = {**t, "logdet": _logdet(J, ex.indices), "indices": ex.indices.tolist(),
                               "exchanges": ex.nit}
    base = runs["greedy"]
    print(f"{'run':<16} {'wall s':>8} {'CPU s':>8} {'peak+ MB':>9} {'log det M':>12} {'CPU/greedy':>10} "
          f"{'logdet - greedy':>15}")
    for name, r in runs.items():
        r["cpu_ratio_to_greedy"] = round(r["cpu_s"] / base["cpu_s"], 3)
        r["logdet_minus_greedy"] = r["logdet"] - base["logdet"]
        print(f"{name:<16} {r['wall_s']:>8.2f} {r['cpu_s']:>8.2f} {r['peak_rss_above_start_MB']:>9.1f} "
              f"{r['logdet']:>12.4f} {r['cpu_ratio_to_greedy']:>10.2f} {r['logdet_minus_greedy']:>15.4f}")
    info["load_after"] = _load()
    print(f"load after {info['load_after']}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"conditions": info, "runs": runs}, fh, indent=1)


if __name__ == "__main__":
    main()
