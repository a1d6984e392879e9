"""A V design's predicted RMS position error against what the identification's covariance predicts at it.

    python benchmarks/tracker_prediction.py [--problem ur5e_cell] [--measurement position] [--n 20]
                                            [--noise tracker] [--validation 200] [--seed 0]

Designs n configurations with criterion V and σ weighting from the noise preset (``tracker``: 20 µm +
5 ppm of the distance), then simulates measurements at the design with the same noise (small parameter
errors: 0.01°, 0.1 mm), identifies (LLS, the same noise model) and prints √tr(W C) with C = (X_wᵀX_w)⁻¹,
the identification's covariance, next to the design's ``predicted_rms_position_mm`` (W from the same
validation configurations). The two agree when the design weights each configuration by its own σ.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import optcal as oc
from optcal.doe import validation_configurations, validation_weight
from optcal.measurements import simulate_measurements, true_parameters


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="ur5e_cell")
    ap.add_argument("--measurement", default=None)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--noise", default="tracker")
    ap.add_argument("--validation", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    kw = {} if args.measurement is None else {"measurement": args.measurement}
    problem = oc.load_problem(args.problem, **kw)
    Qv = validation_configurations(problem, args.validation, rng=args.seed + 1)
    t = time.perf_counter()
    res = oc.design(problem, n_poses=args.n, criterion="V", noise=args.noise, validation=Qv, certificate="none",
                    rng=args.seed)
    seconds = time.perf_counter() - t
    W = validation_weight(problem.model.jacobian_batch(Qv))
    p_true = true_parameters(problem, angle=0.01 * oc.deg, length=1e-4, rng=args.seed + 3)
    meas = simulate_measurements(problem, res.Q, p_true, noise=args.noise, rng=args.seed + 4)
    ident = oc.identify(problem, res.Q, meas, method="lls", noise=args.noise)
    cov = 1e3 * math.sqrt(np.trace(W @ ident.cov_sigma))
    pred = res.criterion["predicted_rms_position_mm"]
    dist = np.linalg.norm(problem.model.fk_batch(res.Q)[:, :3, 3], axis=1)
    print(f"{problem.name} ({problem.measurement}), n = {args.n}, noise {args.noise}: design {seconds:.1f} s "
          f"({res.message})")
    print(f"measured points {dist.min():.3f}-{dist.max():.3f} m from the tracker frame's origin")
    print(f"design's predicted RMS position error {pred:.5f} mm; identification covariance predicts {cov:.5f} mm; "
          f"ratio {pred / cov:.4f}")


if __name__ == "__main__":
    main()
