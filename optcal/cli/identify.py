"""``optcal identify PROBLEM --measurements FILE.csv``: identify the kinematic parameters."""

from __future__ import annotations

import sys
import warnings

from ..errors import SolverError
from ..identification import DEFAULT_SIGMA_POS, DEFAULT_SIGMA_ROT, LOSSES, identify, min_measurements
from ..io import write_json
from ..measurements import read_measurements
from ._common import add_json_argument, add_problem_argument, emit, problem_from_args, table


def register(sub):
    p = sub.add_parser("identify", help="identify kinematic parameters from a measurement CSV")
    add_problem_argument(p)
    p.add_argument("--measurements", required=True, metavar="FILE.csv",
                   help="header q1_deg..qd_deg,x,y,z[,qw,qx,qy,qz] (degrees, metres, unit quaternion)")
    p.add_argument("--method", choices=("ipopt", "lls"), default="ipopt",
                   help="IPOPT nonlinear least squares (default) or the paper's iterated linearised LS")
    p.add_argument("--sigma-pos", type=float, default=DEFAULT_SIGMA_POS, metavar="M",
                   help=f"standard deviation of measured positions [m] (default {DEFAULT_SIGMA_POS:g})")
    p.add_argument("--sigma-rot", type=float, default=DEFAULT_SIGMA_ROT, metavar="RAD",
                   help=f"standard deviation of measured orientations [rad] (default {DEFAULT_SIGMA_ROT:g})")
    p.add_argument("--loss", choices=LOSSES, default="linear", help="robust loss (default linear)")
    p.add_argument("--f-scale", type=float, default=3.0, metavar="K",
                   help="robust-loss threshold in units of sigma (default 3)")
    p.add_argument("--allow-outside-limits", action="store_true",
                   help="warn about joint angles outside the limits instead of refusing them")
    p.add_argument("--out", metavar="params.json", help="write the identified parameters here")
    add_json_argument(p)
    p.set_defaults(func=run)


def run(args):
    problem = problem_from_args(args)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        meas = read_measurements(args.measurements, problem, allow_outside_limits=args.allow_outside_limits)
    for w in caught:
        print(f"optcal identify: warning: {w.message}", file=sys.stderr)
    res = identify(problem, meas.q, meas, method=args.method, sigma_pos=args.sigma_pos, sigma_rot=args.sigma_rot,
                   loss=args.loss, f_scale=args.f_scale, check_limits=not args.allow_outside_limits)
    if not res.success:
        raise SolverError(f"identification ({args.method}) did not converge: {res.message}; nothing written")
    data = res.to_json()
    if args.out:
        write_json(args.out, data)
    rows = [[n, f"{res.x_nominal[i]:.9g}", f"{res.x[i]:.9g}", f"{res.x_error[i]:+.4g}", f"{res.x_std[i]:.3g}"]
            for i, n in enumerate(res.names)]
    lines = [f"{problem.name}: {len(meas)} measurements ({min_measurements(problem)} needed), {len(res.names)} "
             f"parameters, method {res.method}, loss {res.loss}",
             f"status {res.status}: {res.message} ({res.nit} iterations)",
             f"rms residual: position {res.rms_position_mm:.4g} mm"
             + (f", rotation {res.rms_rotation_deg:.4g} deg" if res.residual_rotation_deg is not None else "")
             + f"; s^2 = {res.s2:.4g} (dof {res.dof})",
             "", table(rows, ["parameter", "nominal", "identified", "error", "std"]),
             "(SI units: m, rad)"]
    if args.out:
        lines.append(f"wrote {args.out}")
    emit(args, data, "\n".join(lines))
    return 0
