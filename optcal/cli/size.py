"""``optcal size PROBLEM``: O1/O3 of random sets against their size, the selected n and O1s."""

from __future__ import annotations

from ..errors import OptcalError
from .. import _checks
from ._common import (SEED, add_json_argument, add_measurement_argument, add_pool_argument, add_problem_argument, emit,
                      integer, number, plot_output, pool_from_args, problem_from_args, table)


def register(sub):
    p = sub.add_parser("size", help="choose the number of configurations (O1 convergence of random sets)")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--sets", type=integer(minimum=1), default=None, metavar="K",
                   help="random sets per size (default 30; 1 = the paper's single draw)")
    p.add_argument("--threshold", type=number(), default=None, metavar="T",
                   help="relative convergence tolerance of the O1 curve (default 0.05)")
    p.add_argument("--seed", type=SEED, default=0, help="seed (default 0)")
    p.add_argument("--plot", metavar="FILE.png", help="save the O1/O3 curves as a PNG")
    p.add_argument("--vp-sizes", default="5,10,20", metavar="H,H,...",
                   help="sizes for the V_P spread of 50 random sets (paper eq. 33; default 5,10,20; '' for none)")
    add_pool_argument(p, "the candidate pool the random sets are drawn from")
    add_json_argument(p)
    p.set_defaults(func=run)


def plot(result, path, title=""):
    """The O1/O3 size curves (:func:`optcal.plots.plot_size_curves`) written atomically as PNG."""
    from ..plots import plot_size_curves, save_figure

    save_figure(plot_size_curves(result, title=title or None), path, dpi=100)


def run(args):
    from ..doe import select_size, size_spread

    if args.sets is not None and args.sets < 1:
        raise OptcalError(f"--sets must be a positive integer, got {args.sets}")
    if args.threshold is not None and not 0 < args.threshold < 1:
        raise OptcalError(f"--threshold must be between 0 and 1, got {args.threshold}")
    try:
        vp_sizes = [int(v) for v in args.vp_sizes.split(",") if v.strip()]
    except ValueError:
        raise OptcalError(f"--vp-sizes must be comma-separated whole numbers, got {args.vp_sizes!r}") from None
    plot_path = plot_output(args.plot)  # before any work: a bad target fails now
    problem = problem_from_args(args)
    # Only random sets are evaluated: their blocks are computed when drawn, the same numbers a stored pool holds.
    pool = pool_from_args(args, problem, storage="recompute")
    for h in vp_sizes:
        if not problem.n_min <= h <= pool.size:
            raise OptcalError(f"--vp-sizes: {h} is outside n_L = {problem.n_min} ... pool size {pool.size}")
    r = select_size(pool, n_sets=args.sets, threshold=args.threshold, rng=args.seed)
    if plot_path is not None:
        plot(r, plot_path, problem.name)
    vp = size_spread(pool, vp_sizes, n_sets=50, rng=args.seed) if vp_sizes else {}
    data = {"problem": problem.name, "measurement": problem.measurement, "m": problem.n_params,
            "pool": pool.describe(), **r.to_dict(),
            "V_P": {str(h): {"O1_percent": v["V_P_O1"], "O3_percent": v["V_P_O3"]} for h, v in vp.items()}}
    rows = [[int(h), f"{a:.4f}", f"{b:.4f}"] for h, a, b in zip(r.sizes, r.o1_mean, r.o3_mean)]
    text = (f"problem {_checks.printable(problem.name)} ({problem.measurement} measurement, m = {problem.n_params}): n = {r.n}, "
            f"O1_min = {r.o1_min:.4f} (plateau {r.plateau:.4f})\n"
            f"pool: {pool.describe()}\n"
            f"rule: {r.rule}\n\n" + table(rows, ["h", "O1 mean", "O3 mean"]))
    if vp:
        text += "\n\nV_P (eq. 33) over 50 random sets:\n" + table(
            [[h, f"{v['V_P_O1']:.1f} %", f"{v['V_P_O3']:.1f} %"] for h, v in vp.items()], ["h", "O1", "O3"])
    emit(args, data, text)
    return 0
