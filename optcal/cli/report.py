"""``optcal report PROBLEM --design FILE``: one self-contained HTML page about a design."""

from __future__ import annotations

from ._common import add_measurement_argument, add_problem_argument, outputs, problem_from_args


def register(sub):
    p = sub.add_parser("report", help="an HTML page with a design's indices, certificate, configurations and figures")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--design", required=True, metavar="FILE",
                   help="a design JSON (optcal design --out) or a CSV of configurations in degrees")
    p.add_argument("--out", default="report.html", metavar="FILE.html", help="output page (default report.html)")
    p.add_argument("--size", metavar="SIZE.json", help="size-selection curves to include (optcal size PROBLEM --json > SIZE.json)")
    p.add_argument("--title", default=None, help="page title")
    p.set_defaults(func=run)


def run(args):
    from ..report import write_report

    outputs(**{"--out": args.out})  # before any work: a bad target fails now
    problem = problem_from_args(args)
    text = write_report(args.out, problem, args.design, title=args.title, size=args.size)
    print(f"wrote {args.out} ({len(text.encode()) // 1024} KB)")
    return 0
