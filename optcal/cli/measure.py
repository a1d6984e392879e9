"""``optcal measure PROBLEM --design FILE --out FILE.csv``: simulate a measurement file."""

from __future__ import annotations

import os

from ..errors import OptcalError
from ..io import read_configurations
from ..measurements import (NOISE_PRESETS, PAPER_ERRORS, measurements_csv, noise_levels, read_truth,
                            simulate_measurements, true_parameters, write_truth)
from ..io import atomic_write
from ..problem import deg
from ._common import add_measurement_argument, add_problem_argument, problem_from_args

import numpy as np


def add_noise_arguments(p, default="paper"):
    p.add_argument("--noise", choices=tuple(NOISE_PRESETS), default=default,
                   help="noise preset: 'paper' = sigma 1e-6 m, 1e-3 rad, encoder 1e-8 rad (the paper's N(0, 1e-3) "
                        "read as a standard deviation); 'paper-variance' = read as a variance; 'none'")
    p.add_argument("--sigma-pos", type=float, metavar="M", help="position noise standard deviation [m]")
    p.add_argument("--sigma-rot", type=float, metavar="RAD", help="orientation noise standard deviation [rad]")
    p.add_argument("--sigma-enc", type=float, metavar="RAD", help="encoder noise standard deviation [rad]")


def add_error_arguments(p):
    p.add_argument("--angle-error", type=float, default=PAPER_ERRORS["angle"] / deg, metavar="DEG",
                   help="size of angular parameter errors [deg] (default 0.1)")
    p.add_argument("--length-error", type=float, default=PAPER_ERRORS["length"], metavar="M",
                   help="size of length parameter errors [m] (default 0.01)")
    p.add_argument("--error-distribution", choices=("sign", "normal"), default="sign",
                   help="'sign': exactly +-size with random sign (default); 'normal': N(0, size^2)")


def register(sub):
    p = sub.add_parser("measure", help="simulate a measurement CSV for a design (rehearse a calibration)")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--design", required=True, metavar="FILE",
                   help="design JSON with configurations_deg, or a CSV of joint angles in degrees")
    truth = p.add_mutually_exclusive_group(required=True)
    truth.add_argument("--truth", metavar="truth.json", help="JSON with 'parameters' {name: value SI}")
    truth.add_argument("--truth-errors", choices=("paper",),
                       help="draw the true parameters: nominal + errors of --angle-error / --length-error")
    add_error_arguments(p)
    p.add_argument("--truth-out", metavar="truth.json", help="with --truth-errors: write the drawn truth here")
    add_noise_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="measurement CSV to write")
    p.set_defaults(func=run)


def run(args):
    problem = problem_from_args(args)
    if args.seed < 0:
        raise OptcalError(f"--seed must be non-negative, got {args.seed}")
    q = read_configurations(args.design, problem)
    s_pos, s_rot, s_enc = noise_levels(args.noise, args.sigma_pos, args.sigma_rot, args.sigma_enc)
    truth_rng, noise_rng = np.random.SeedSequence(args.seed).spawn(2)
    if args.truth:
        if args.truth_out:
            raise OptcalError("--truth-out goes with --truth-errors (the truth is already in --truth)")
        p_true = read_truth(args.truth, problem)
    else:
        p_true = true_parameters(problem, angle=args.angle_error * deg, length=args.length_error,
                                 distribution=args.error_distribution, rng=np.random.default_rng(truth_rng))
    if args.truth_out and os.path.abspath(args.truth_out) == os.path.abspath(args.out):
        raise OptcalError("--truth-out and --out name the same file")
    meas = simulate_measurements(problem, q, p_true, sigma_pos=s_pos, sigma_rot=s_rot, sigma_enc=s_enc,
                                 rng=np.random.default_rng(noise_rng))
    text = measurements_csv(problem, meas)
    atomic_write(args.out, text)
    msg = (f"wrote {args.out}: {len(meas)} measurements, noise sigma_pos {s_pos:g} m, sigma_rot {s_rot:g} rad, "
           f"sigma_enc {s_enc:g} rad, seed {args.seed}")
    if args.truth_out:
        write_truth(args.truth_out, problem, p_true, seed=args.seed)
        msg += f"; truth in {args.truth_out}"
    print(msg)
    return 0
