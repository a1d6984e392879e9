"""Which design criterion gives the most accurate robot after calibration? (the paper's Figure 13 study, redone)

    python benchmarks/study_accuracy.py                                  # paper_4dof, paper_5dof, ur5e; 500 runs
    python benchmarks/study_accuracy.py --problems paper_4dof --runs 200 --out study.json --plot study.png

For each problem, designs of the same n (the size-selected one) are made with ``oc.design`` (seed 0):

- ``random``           a random n-point grid design (the paper's control group);
- ``DETMAX-O1``        DETMAX maximising O1 on the grid, no O1 constraint (the paper's control group);
- ``proposed (O3)``    the paper's method: O3 with O1 ≥ O1ˢ (size-selected), set shrinking, IPOPT polish;
- ``D``                log det, unconstrained, shrunk and polished (DETMAX-O1 taken off the grid);
- ``A``, ``A, O1>=O1s``  −tr(M⁻¹), σ-weighted, without / with the O1 constraint;
- ``V``, ``V, O1>=O1s``  −tr(W M⁻¹), the mean predicted position variance over 200 validation
                       configurations sampled inside the joint limits (the design's own seeded sample),
                       σ-weighted, without / with the O1 constraint.

Then the Monte-Carlo calibration study (``oc.simulate_study``, the same seed, hence the same actual
parameters per run and the same 100 validation configurations, drawn from the grid pool, for every
design: a different sample from the V criterion's) at both noise readings, ``paper`` (σ_pos = 1e-6 m,
σ_rot = 1e-3 rad, σ_enc = 1e-8 rad) and ``paper-variance`` (3.16e-5 m, 0.0316 rad, 1e-4 rad), with
σ-weighted LLS identification. Printed per problem and noise: mean δ_D ± its standard error, the 95th
percentile over runs of the per-run mean δ_D, mean P_Ω, and the paired difference to DETMAX-O1 and to the
proposed design (z = difference / standard error of the paired difference). Also the linearised
prediction √tr(W M_σ⁻¹) of the RMS position error on the study's validation configurations next to the
simulated RMS, which says how far the linearisation behind V holds.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import resource
import sys
import time

import numpy as np

import optcal as oc
from optcal.doe import validation_weight
from optcal.doe._pool import information
from optcal.measurements import noise_levels
from optcal.plots import plot_accuracy_study, save_figure

NOISES = ("paper", "paper-variance")


def _cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def make_designs(problem, seed, tries, log, only=None):
    """The designs of the study: {name: (Q, info)} (``only``: these names, plus DETMAX-O1 and the proposed one)."""
    pool = oc.Pool(problem)
    out = {}
    t, c = time.perf_counter(), _cpu()
    prop = oc.design(problem, rng=seed, pool=pool, certificate="none", n_tries=tries, criterion="O3")
    n, o1s = prop.n, prop.o1_min
    log(f"  proposed (O3): n = {n}, O1s = {o1s:.4f}, O1 = {prop.indices['O1']:.4f}, O3 = {prop.indices['O3']:.4f} "
        f"({time.perf_counter() - t:.1f} s wall, {_cpu() - c:.1f} s CPU, with size selection)")
    specs = [("random", dict(method="random")),
             ("DETMAX-O1", dict(method="detmax-o1")),
             ("proposed (O3)", None),
             ("D", dict(criterion="D", o1_min=0)),
             ("A", dict(criterion="A", o1_min=0, noise="paper")),   # the paper σ (ur5e's own preset is tracker)
             ("A, O1>=O1s", dict(criterion="A", o1_min=o1s, noise="paper")),
             ("V", dict(criterion="V", o1_min=0, noise="paper")),
             ("V, O1>=O1s", dict(criterion="V", o1_min=o1s, noise="paper"))]
    keep = None if not only else set(only) | {"DETMAX-O1", "proposed (O3)"}
    for name, kw in specs:
        if keep is not None and name not in keep:
            continue
        if kw is None:
            r, secs, cpu = prop, None, None
        else:
            t, c = time.perf_counter(), _cpu()
            r = oc.design(problem, n, rng=seed, pool=pool, certificate="none", n_tries=tries, **kw)
            secs, cpu = time.perf_counter() - t, _cpu() - c
            log(f"  {name}: O1 = {r.indices['O1']:.4f}, O3 = {r.indices['O3']:.4f}"
                + (f", {r.criterion['name']} = {r.criterion['value']:.5g}" if r.criterion else "")
                + f" ({secs:.1f} s wall, {cpu:.1f} s CPU)")
        out[name] = (r.Q, {"O1": r.indices["O1"], "O3": r.indices["O3"], "criterion": r.criterion,
                           "seconds": secs, "cpu_seconds": cpu, "success": r.success, "message": r.message,
                           "weakest_direction": r.weakest_direction,
                           "configurations_deg": np.degrees(r.Q).tolist()})
    if keep is not None and "V, encoder-aware (grid)" not in keep:
        return out, n, o1s
    t, c = time.perf_counter(), _cpu()
    Q = encoder_aware_v(problem, n, seed, tries, "paper-variance", seed + 1)
    idx = oc.observability_indices(problem.model.jacobian_batch(Q))
    log(f"  V, encoder-aware (grid, paper-variance noise): O1 = {idx['O1']:.4f}, O3 = {idx['O3']:.4f} "
        f"({time.perf_counter() - t:.1f} s wall, {_cpu() - c:.1f} s CPU)")
    out["V, encoder-aware (grid)"] = (Q, {"O1": idx["O1"], "O3": idx["O3"], "criterion": None,
                                         "seconds": time.perf_counter() - t, "cpu_seconds": _cpu() - c,
                                         "success": True, "message": "exchange on GLS-whitened blocks",
                                         "configurations_deg": np.degrees(Q).tolist()})
    return out, n, o1s


def _row_weights(problem, noise):
    s_pos, s_rot, s_enc = noise_levels(noise)
    return np.array([1 / s_pos] * 3 + ([1 / s_rot] * 3 if problem.n_rows == 6 else [])), s_enc


def joint_jacobian(problem, Q, h=1e-6):
    """∂(measurement rows)/∂q at nominal parameters by central differences, shape (n, rows, d): position
    rows ∂p/∂q_j [m/rad], rotation rows vee(∂R/∂q_j · Rᵀ) [rad/rad] (the identification rows' convention)."""
    model = problem.model
    Q = np.asarray(Q, dtype=float)
    R0 = model.fk_batch(Q)[:, :3, :3]
    out = np.empty((Q.shape[0], problem.n_rows, Q.shape[1]))
    for j in range(Q.shape[1]):
        e = np.zeros(Q.shape[1])
        e[j] = h
        Tp, Tm = model.fk_batch(Q + e), model.fk_batch(Q - e)
        out[:, :3, j] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        if problem.n_rows == 6:
            S = (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h) @ np.swapaxes(R0, 1, 2)
            A = 0.5 * (S - np.swapaxes(S, 1, 2))
            out[:, 3:, j] = np.stack([A[:, 2, 1], A[:, 0, 2], A[:, 1, 0]], axis=1)
    return out


def predicted_rms(problem, Q, Qv, noise, encoder=False):
    """The linearised RMS position error [mm] on configurations Qv after σ-weighted LLS.

    Without ``encoder``: √tr(W M⁻¹), M = Σ J_iᵀΩJ_i (Ω the σ weights), the V criterion. With it, the
    encoder noise σ_enc that the weights ignore is added: a joint error δq moves measurement i by
    Jq_i δq, so the estimate's covariance is the sandwich M⁻¹ + σ_enc² M⁻¹ (Σ K_iK_iᵀ) M⁻¹ with
    K_i = J_iᵀ Ω Jq_i.
    """
    w, s_enc = _row_weights(problem, noise)
    J = problem.model.jacobian_batch(Q)
    M = information(J * w[:, None])
    C = np.linalg.inv(M)
    if encoder and s_enc > 0:
        K = np.einsum("irm,r,ird->imd", J, w ** 2, joint_jacobian(problem, Q))
        N = np.einsum("imd,ind->mn", K, K)
        C = C + s_enc ** 2 * C @ N @ C
    W = validation_weight(problem.model.jacobian_batch(Qv))
    return 1e3 * math.sqrt(float(np.sum(W * C)))


def encoder_aware_v(problem, n, seed, tries, noise, W_rng):
    """A grid V design for the generalised-least-squares information with the encoder noise in the
    measurement covariance: blocks Σ_i^(-1/2) J_i, Σ_i = Ω⁻¹ + σ_enc² Jq_i Jq_iᵀ (no shrink or polish)."""
    from optcal.doe import exchange_design, validation_configurations

    pool = oc.Pool(problem)
    w, s_enc = _row_weights(problem, noise)
    Jq = joint_jacobian(problem, pool.Q)
    Sigma = np.diag(1 / w ** 2)[None] + s_enc ** 2 * np.einsum("ird,isd->irs", Jq, Jq)
    L = np.linalg.cholesky(Sigma)
    Jt = np.linalg.solve(L, pool.J)
    W = validation_weight(problem.model.jacobian_batch(validation_configurations(problem, 200, W_rng)))
    ex = exchange_design(Jt, n, None, "V", W=W, n_tries=tries, rng=seed, J_o1=pool.J)
    return pool.Q[ex.indices]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", nargs="+", default=["paper_4dof", "paper_5dof", "ur5e"])
    ap.add_argument("--runs", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tries", type=int, default=6, help="exchange tries per design (default 6)")
    ap.add_argument("--workers", default="auto")
    ap.add_argument("--out", help="write every number as JSON here")
    ap.add_argument("--plot", help="write the figure here (PNG)")
    ap.add_argument("--only", nargs="+", metavar="NAME",
                    help="only these designs (DETMAX-O1 and the proposed design are always made)")
    args = ap.parse_args(argv)
    workers = args.workers if args.workers == "auto" else int(args.workers)

    def log(text):
        print(text, flush=True)

    load = os.getloadavg()
    log(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {load[0]:.1f} / {load[1]:.1f} / "
        f"{load[2]:.1f} at the start (shared with other jobs); optcal {oc.__version__}")
    results, studies = {"runs": args.runs, "seed": args.seed, "problems": {}}, {}
    for name in args.problems:
        problem = oc.load_problem(name)
        log(f"\n== {name}: m = {problem.n_params}, pool {problem.pool_size} configurations")
        designs, n, o1s = make_designs(problem, args.seed, args.tries, log, args.only)
        entry = {"n": n, "O1_min": o1s, "designs": {k: v[1] for k, v in designs.items()}, "noise": {}}
        Qs = {k: v[0] for k, v in designs.items()}
        for noise in NOISES:
            t, c = time.perf_counter(), _cpu()
            study = oc.simulate_study(problem, Qs, runs=args.runs, rng=args.seed, noise=noise, workers=workers)
            secs, cpu = time.perf_counter() - t, _cpu() - c
            studies[f"{name}, {noise}"] = study
            log(f"\n{name}, noise {noise!r}: {args.runs} runs per design ({secs:.1f} s wall, {cpu:.1f} s CPU here)")
            log(study.comparison_table("DETMAX-O1"))
            vs_prop = {r["name"]: r for r in study.comparison("proposed (O3)")}
            rows = []
            for r in study.comparison("DETMAX-O1"):
                p = vs_prop[r["name"]]
                pred = predicted_rms(problem, Qs[r["name"]], study.q_validation, noise)
                pred_enc = predicted_rms(problem, Qs[r["name"]], study.q_validation, noise, encoder=True)
                rows.append({**r, "vs_proposed": {k: p[k] for k in ("ratio", "diff_mean", "diff_se", "z", "significant")},
                             "predicted_rms": pred, "predicted_rms_with_encoder": pred_enc})
            log(f"{'design':<26}{'vs proposed':>12}{'z':>7}{'sim. RMS dD':>13}{'lin. RMS':>10}{'+encoder':>10}"
                f"{'O1':>8}{'O3':>8}")
            for r in rows:
                info = designs[r["name"]][1]
                vp = r["vs_proposed"]
                log(f"{r['name']:<26}{100 * (vp['ratio'] - 1):>+11.1f}%{vp['z']:>7.1f}{r['delta_rms']:>13.4g}"
                    f"{r['predicted_rms']:>10.4g}{r['predicted_rms_with_encoder']:>10.4g}{info['O1']:>8.4f}"
                    f"{info['O3']:>8.4f}")
            entry["noise"][noise] = {"seconds": secs, "cpu_seconds": cpu, "rows": rows,
                                     "settings": study.settings,
                                     "per_run": {d.name: d.to_dict(per_run=True)["per_run"] for d in study.designs}}
        results["problems"][name] = entry
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    log(f"\npeak RSS {peak:.0f} MB")
    if args.out:
        oc.write_json(args.out, results)
    if args.plot:
        save_figure(plot_accuracy_study(studies, reference="DETMAX-O1"), args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
