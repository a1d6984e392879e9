"""``optcal simulate PROBLEM --designs A.json [B.json ...]``: the paper's Monte-Carlo calibration study."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..errors import OptcalError
from ..io import read_configurations, to_json, write_outputs
from ..problem import deg
from .. import _checks
from ._common import (SEED, add_json_argument, add_measurement_argument, add_pool_argument, add_problem_argument,
                      integer, plot_output, pool_from_args, problem_from_args)
from .measure import add_error_arguments, add_noise_arguments


def register(sub):
    p = sub.add_parser("simulate", help="Monte-Carlo calibration study of designs (paper Figures 10-16)")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--designs", nargs="+", default=[], metavar="FILE",
                   help="design JSON files (configurations_deg) or CSVs of joint angles in degrees")
    p.add_argument("--random", nargs="+", type=integer(minimum=1), default=[], metavar="N",
                   help="add random designs of N configurations from the candidate pool (drawn with --seed)")
    p.add_argument("--sweep", action="store_true",
                   help="also run the size sweep (random designs of each size, Figures 11-12)")
    p.add_argument("--sizes", metavar="A:B[:STEP]", help="sweep sizes (default n_min:n_max of the problem)")
    p.add_argument("--runs", type=integer(minimum=1), default=500, help="runs per design / size (default 500)")
    p.add_argument("--n-validation", type=integer(minimum=1), default=100, metavar="N",
                   help="validation configurations from the pool (default 100)")
    p.add_argument("--validation", dest="n_validation", type=integer(minimum=1), action=_DeprecatedValidation,
                   help=argparse.SUPPRESS)   # the old spelling ('design --validation' is a file)
    p.add_argument("--seed", type=SEED, default=0, help="random seed (default 0)")
    p.add_argument("--workers", type=_workers, default="auto", metavar="N|auto",
                   help="worker processes, at most the CPUs available (default auto: one process unless the "
                        "study is long enough for a pool to pay for its ~1 s start-up per worker)")
    add_noise_arguments(p)
    add_error_arguments(p)
    p.add_argument("--method", type=str.lower, choices=("lls", "ipopt"), default="lls",
                   help="identification method in each run (default lls)")
    p.add_argument("--weighting", type=str.lower, choices=("sigma", "unweighted"), default="sigma",
                   help="identification weights: the noise sigmas (default) or 1 m / 1 rad")
    p.add_argument("--plot", metavar="FILE.png", help="write Figures 13-16 style plots (sweep: FILE_sweep.png)")
    add_pool_argument(p, "the candidate pool the --random designs are drawn from (validation configurations and "
                         "the sweep still come from the grid)")
    add_json_argument(p)
    p.set_defaults(func=run)


class _DeprecatedValidation(argparse.Action):
    """``simulate --validation N``: the old spelling of ``--n-validation N``; works, and says so in one line."""

    def __call__(self, parser, namespace, values, option_string=None):
        print("optcal simulate: --validation N is deprecated, use --n-validation N ('design --validation' is a file)",
              file=sys.stderr)
        setattr(namespace, self.dest, values)


def _workers(text):
    if text == "auto":
        return text
    try:
        int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'auto', got {text!r}") from None
    return integer(minimum=1)(text)


def _sizes(text, problem):
    if text is None:
        return np.arange(problem.n_min, problem.n_max + 1)
    try:
        parts = [int(v) for v in text.split(":")]
    except ValueError:
        raise OptcalError(f"--sizes must look like A:B or A:B:STEP (integers), got {text!r}") from None
    if len(parts) not in (2, 3) or parts[0] < 1 or parts[1] < parts[0] or (len(parts) == 3 and parts[2] < 1):
        raise OptcalError(f"--sizes must look like A:B or A:B:STEP with 1 <= A <= B, STEP >= 1, got {text!r}")
    return np.arange(parts[0], parts[1] + 1, parts[2] if len(parts) == 3 else 1)


def run(args):
    from ..simulation import random_configurations, simulate_study, size_sweep

    if not (args.designs or args.random or args.sweep):
        raise OptcalError("nothing to simulate: give --designs, --random N or --sweep")
    plot = plot_output(args.plot)  # before any work: a bad target fails now
    sweep_plot = None
    if plot is not None and args.sweep and (args.designs or args.random):
        sweep_plot = plot_output(str(plot.with_name(f"{plot.stem}_sweep{plot.suffix or '.png'}")), "--plot (sweep)")
        if sweep_plot == plot:
            raise OptcalError(f"--plot {args.plot}: the sweep figure would overwrite the study figure")
    problem = problem_from_args(args)
    designs, seen = [], set()
    for path in args.designs:
        q = read_configurations(path, problem)
        name = Path(path).stem
        while name in seen:
            name += "'"
        seen.add(name)
        designs.append((name, q))
    pool_Q = None if args.pool == "grid" or not args.random else pool_from_args(args, problem, storage="recompute").Q
    for k, n in enumerate(args.random):
        rng = np.random.default_rng(np.random.SeedSequence(args.seed, spawn_key=(1000 + k,)))
        name = f"random-{n}" + ("'" * sum(1 for x in seen if x.startswith(f"random-{n}")))
        seen.add(name)
        designs.append((name, random_configurations(problem, n, rng, pool=pool_Q)))
    sizes = _sizes(args.sizes, problem) if args.sweep else None
    common = dict(runs=args.runs, n_validation=args.n_validation, rng=args.seed, workers=args.workers,
                  noise=args.noise, sigma_pos=args.sigma_pos, sigma_rot=args.sigma_rot, sigma_enc=args.sigma_enc,
                  sigma_pos_ppm=args.sigma_ppm,
                  angle_error=args.angle_error * deg, length_error=args.length_error,
                  error_distribution=args.error_distribution, method=args.method, weighting=args.weighting,
                  progress=sys.stderr.isatty() and not args.json)
    study = simulate_study(problem, designs, **common) if designs else None
    sweep = size_sweep(problem, sizes, **common) if args.sweep else None
    if plot is not None:
        from ..plots import figure_bytes, image_format, plot_study, plot_sweep

        files = {}
        if study is not None:
            files[plot] = figure_bytes(plot_study(study), image_format(plot), dpi=110)
        if sweep is not None:
            target = plot if study is None else sweep_plot
            files[target] = figure_bytes(plot_sweep(sweep), image_format(target), dpi=110)
        write_outputs(files)  # all or nothing
    if args.json:
        data = {}
        if study is not None:
            data["study"] = study.to_dict()
        if sweep is not None:
            data["sweep"] = sweep.to_dict()
        sys.stdout.write(to_json(data))
        return 0
    out = []
    if study is not None:
        s = study.settings
        out.append(f"{_checks.printable(problem.name)}: {args.runs} runs, {args.n_validation} validation configurations, noise "
                   f"sigma_pos {s['sigma_pos']:g} m" + (f" + {s['sigma_pos_ppm']:g} ppm" if s['sigma_pos_ppm'] else "")
                   + f", sigma_rot {s['sigma_rot']:g} rad, sigma_enc {s['sigma_enc']:g} rad, "
                   f"errors {args.angle_error:g} deg / {args.length_error:g} m ({args.error_distribution}), "
                   f"{args.method}, weighting {args.weighting}, seed {args.seed}")
        out.append(study.table())
    if sweep is not None:
        out.append(sweep.table())
    if args.plot:
        out.append(f"wrote {args.plot}" + (" and its _sweep figure" if study is not None and sweep is not None else ""))
    print("\n\n".join(out))
    return 0
