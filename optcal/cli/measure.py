"""``optcal measure PROBLEM --design FILE --out FILE.csv``: simulate a measurement file."""

from __future__ import annotations

from ..errors import OptcalError
from ..io import read_configurations, to_json, write_outputs
from ..measurements import (MAX_NOISE, MAX_PPM, NOISE_PRESETS, PAPER_ERRORS, MAX_ERRORS, measurements_csv, noise_levels,
                            noise_ppm, read_truth, simulate_measurements, true_parameters, truth_dict)
from ..problem import deg
from ._common import SEED, add_measurement_argument, add_problem_argument, number, outputs, problem_from_args

import numpy as np


def add_noise_arguments(p, default="paper"):
    p.add_argument("--noise", type=str.lower, choices=tuple(NOISE_PRESETS), default=default,
                   help="noise preset: 'paper' = sigma 1e-6 m, 1e-3 rad, encoder 1e-8 rad (the paper's N(0, 1e-3) "
                        "read as a standard deviation); 'paper-variance' = read as a variance; 'tracker' = a laser "
                        "tracker, 2e-5 m + 5 ppm of the distance, 0.01 deg, encoder 5e-6 rad; 'none'")
    for name, unit, what in (("pos", "M", "position"), ("rot", "RAD", "orientation"), ("enc", "RAD", "encoder")):
        limit, why = MAX_NOISE[f"sigma_{name}"]
        p.add_argument(f"--sigma-{name}", type=number(minimum=0, maximum=limit, why=why), metavar=unit,
                       help=f"{what} noise standard deviation [{unit.lower()}] (at most {limit:g})")
    p.add_argument("--sigma-ppm", type=number(minimum=0, maximum=MAX_PPM[0], why=MAX_PPM[1]), metavar="PPM",
                   help="distance-dependent position noise [ppm of the measured point's distance from the tracker "
                        "frame's origin]: sigma = --sigma-pos + PPM * 1e-6 * distance (default: the preset's, 0 "
                        "except 'tracker': 5)")


def add_error_arguments(p):
    p.add_argument("--angle-error", type=number(minimum=0, maximum=MAX_ERRORS["angle"][0] / deg, why=MAX_ERRORS["angle"][1]),
                   default=PAPER_ERRORS["angle"] / deg, metavar="DEG",
                   help="size of angular parameter errors [deg] (default 0.1)")
    p.add_argument("--length-error", type=number(minimum=0, maximum=MAX_ERRORS["length"][0], why=MAX_ERRORS["length"][1]),
                   default=PAPER_ERRORS["length"], metavar="M",
                   help="size of length parameter errors [m] (default 0.01)")
    p.add_argument("--error-distribution", type=str.lower, choices=("sign", "normal"), default="sign",
                   help="'sign': exactly +-size with random sign (default); 'normal': N(0, size^2)")


def register(sub):
    p = sub.add_parser("measure", help="simulate a measurement CSV for a design (rehearse a calibration)")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--design", required=True, metavar="FILE",
                   help="design JSON with configurations_deg, or a CSV of joint angles in degrees")
    truth = p.add_mutually_exclusive_group(required=True)
    truth.add_argument("--truth", metavar="truth.json", help="JSON with 'parameters' {name: value SI}")
    truth.add_argument("--truth-errors", type=str.lower, choices=("paper",),
                       help="draw the true parameters: nominal + errors of --angle-error / --length-error")
    add_error_arguments(p)
    p.add_argument("--truth-out", metavar="truth.json", help="with --truth-errors: write the drawn truth here")
    add_noise_arguments(p)
    p.add_argument("--seed", type=SEED, default=0, help="random seed (default 0)")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="measurement CSV to write")
    p.set_defaults(func=run)


def run(args):
    if args.truth and args.truth_out:
        raise OptcalError("--truth-out goes with --truth-errors (the truth is already in --truth)")
    outputs(**{"--out": args.out, "--truth-out": args.truth_out})  # before any work: a bad target fails now
    problem = problem_from_args(args)
    q = read_configurations(args.design, problem)
    s_pos, s_rot, s_enc = noise_levels(args.noise, args.sigma_pos, args.sigma_rot, args.sigma_enc)
    ppm = noise_ppm(args.noise, args.sigma_ppm)
    truth_rng, noise_rng = np.random.SeedSequence(args.seed).spawn(2)
    if args.truth:
        p_true = read_truth(args.truth, problem)
    else:
        p_true = true_parameters(problem, angle=args.angle_error * deg, length=args.length_error,
                                 distribution=args.error_distribution, rng=np.random.default_rng(truth_rng))
    meas = simulate_measurements(problem, q, p_true, sigma_pos=s_pos, sigma_rot=s_rot, sigma_enc=s_enc,
                                 sigma_pos_ppm=ppm, rng=np.random.default_rng(noise_rng))
    files = {args.out: measurements_csv(problem, meas)}  # refuses non-finite values
    if args.truth_out:
        files[args.truth_out] = to_json(truth_dict(problem, p_true, seed=args.seed))
    write_outputs(files)  # all or nothing
    pos_noise = f"{s_pos:g} m" + (f" + {ppm:g} ppm" if ppm else "")
    rot_noise = f", sigma_rot {s_rot:g} rad" if problem.measurement == "pose" else ""
    msg = (f"wrote {args.out}: {len(meas)} measurements, noise sigma_pos {pos_noise}{rot_noise}, "
           f"sigma_enc {s_enc:g} rad, seed {args.seed}")
    if args.truth_out:
        msg += f"; truth in {args.truth_out}"
    print(msg)
    return 0
