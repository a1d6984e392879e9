"""``optcal identify PROBLEM --measurements FILE.csv``: identify the kinematic parameters."""

from __future__ import annotations

import warnings

from ..errors import SolverError
from . import _say
from ..conventions import HESSIANS, LOSSES
from ..io import write_json
from ..measurements import MAX_PPM, NOISE_PRESETS, read_measurements
from .. import _checks
from ._common import (add_json_argument, add_measurement_argument, add_problem_argument, emit, number, outputs,
                      problem_from_args, table)


def register(sub):
    p = sub.add_parser("identify", help="identify kinematic parameters from a measurement CSV")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--measurements", required=True, metavar="FILE.csv",
                   help="header q1_deg..qd_deg,x,y,z[,qw,qx,qy,qz] (degrees, metres, unit quaternion)")
    p.add_argument("--method", type=str.lower, choices=("ipopt", "lls"), default="ipopt",
                   help="IPOPT nonlinear least squares (default) or the paper's iterated linearised LS")
    paper = NOISE_PRESETS["paper"]
    p.add_argument("--noise", type=str.lower, choices=tuple(k for k, v in NOISE_PRESETS.items() if v["sigma_pos"] > 0),
                   default="paper",
                   help=f"noise preset giving the default sigmas, as in 'optcal measure' (default paper: "
                        f"{paper['sigma_pos']:g} m, {paper['sigma_rot']:g} rad)")
    p.add_argument("--sigma-pos", type=number(positive=True), metavar="M",
                   help="standard deviation of measured positions [m] (default: the --noise preset's)")
    p.add_argument("--sigma-ppm", type=number(minimum=0, maximum=MAX_PPM[0], why=MAX_PPM[1]), metavar="PPM",
                   help="distance-dependent part of the position sigma [ppm of the measured point's distance from "
                        "the tracker frame's origin]: each measurement is weighted by 1 / (--sigma-pos + PPM * 1e-6 "
                        "* distance) (default: the --noise preset's, 0 except 'tracker': 5)")
    p.add_argument("--sigma-rot", type=number(positive=True), metavar="RAD",
                   help="standard deviation of measured orientations [rad] (default: the --noise preset's)")
    p.add_argument("--loss", type=str.lower, choices=LOSSES, default="linear", help="robust loss (default linear)")
    p.add_argument("--f-scale", type=number(positive=True), default=3.0, metavar="K",
                   help="robust-loss threshold in units of sigma (default 3)")
    p.add_argument("--hessian", type=str.lower, choices=HESSIANS, default="gauss-newton",
                   help="IPOPT: Gauss-Newton (default) or exact Hessian")
    p.add_argument("--sigma-factor", type=number(minimum=1), default=3.0, metavar="K",
                   help="warn when the residuals say the sigmas are off by more than this factor (default 3)")
    p.add_argument("--outlier-threshold", type=number(positive=True), default=5.0, metavar="Z",
                   help="report measurements whose standardised residual exceeds Z (default 5)")
    p.add_argument("--rho-threshold", type=number(positive=True, maximum=1), default=0.95, metavar="R",
                   help="report parameter pairs whose correlation exceeds R in magnitude (default 0.95)")
    p.add_argument("--allow-outside-limits", action="store_true",
                   help="warn about joint angles outside the limits instead of refusing them")
    p.add_argument("--out", metavar="params.json", help="write the identified parameters here")
    add_json_argument(p)
    p.set_defaults(func=run)


def _diagnostics_text(res):
    """The short block about correlated pairs and weak estimates."""
    lines = []
    pairs = res.correlated_pairs
    if pairs:
        lines.append(f"correlated pairs (|rho| > {res.rho_threshold:g}): "
                     + ", ".join(f"{a}/{b} {c['rho']:+.4f}" for c in pairs for a, b in [c["parameters"]]))
    else:
        lines.append(f"no parameter pair correlated beyond |rho| {res.rho_threshold:g}")
    weak = res.weak_estimates
    if weak:
        lines.append("weak estimates (std > |identified - nominal|): "
                     + ", ".join(f"{e['parameter']} (error {e['error']:+.3g}, std {e['std']:.3g})" for e in weak))
    else:
        lines.append("every identified error exceeds its std")
    return lines


def run(args):
    from ..identification import identify, min_measurements

    outputs(**{"--out": args.out})  # before any work: a bad target fails now
    problem = problem_from_args(args)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        meas = read_measurements(args.measurements, problem, allow_outside_limits=args.allow_outside_limits)
    for w in caught:
        _say(f"optcal identify: warning: {w.message}")
    res = identify(problem, meas.q, meas, method=args.method, noise=args.noise, sigma_pos=args.sigma_pos,
                   sigma_rot=args.sigma_rot, sigma_pos_ppm=args.sigma_ppm, loss=args.loss, f_scale=args.f_scale, hessian=args.hessian,
                   chi2_factor=args.sigma_factor, outlier_threshold=args.outlier_threshold,
                   rho_threshold=args.rho_threshold, check_limits=not args.allow_outside_limits)
    if not res.success:
        raise SolverError(f"identification ({args.method}) did not converge: {res.message}; nothing written")
    data = res.to_dict()
    if args.out:
        write_json(args.out, data)
    for message in res.warnings:
        _say(f"optcal identify: warning: {message}")
    rows = [[n, f"{res.x_nominal[i]:.9g}", f"{res.x[i]:.9g}", f"{res.x_error[i]:+.4g}", f"{res.x_std[i]:.3g}"]
            for i, n in enumerate(res.names)]
    lines = [f"{_checks.printable(problem.name)}: {len(meas)} measurements ({min_measurements(problem)} needed), {len(res.names)} "
             f"parameters, method {res.method}, loss {res.loss}",
             f"assumed noise: sigma_pos {res.sigma_pos:g} m"
             + (f" + {res.sigma_pos_ppm:g} ppm of the distance ({res.sigma_position.min() * 1e3:.4g}-"
                f"{res.sigma_position.max() * 1e3:.4g} mm)" if res.sigma_pos_ppm else "")
             + (f", sigma_rot {res.sigma_rot:g} rad" if res.residual_rotation_deg is not None else ""),
             f"status {res.status}: {res.message} ({res.nit} iterations)"
             + (f"; {len(res.warnings)} warning(s) on stderr" if res.warnings else ""),
             f"rms residual: position {res.rms_position_mm:.4g} mm"
             + (f", rotation {res.rms_rotation_deg:.4g} deg" if res.residual_rotation_deg is not None else "")
             + f"; s^2 = {res.s2:.4g} (dof {res.dof})",
             "sigma check (residuals / assumed sigma, 1 when the sigmas are right): "
             + ", ".join(f"{k} {v:.3g}" for k, v in res.sigma_factor.items()),
             "", table(rows, ["parameter", "nominal", "identified", "error", "std"]),
             "(SI units: m, rad)", "", *_diagnostics_text(res)]
    if args.out:
        lines.append(f"wrote {args.out}")
    emit(args, data, "\n".join(lines))
    return 0
