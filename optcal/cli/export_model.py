"""``optcal export-model PROBLEM --params params.json --format urdf|ur-yaml|json --out FILE``: the calibrated
model as a URDF, a UR driver kinematics file or JSON."""

from __future__ import annotations

from ._common import add_json_argument, add_measurement_argument, add_problem_argument, emit, outputs, problem_from_args

FORMATS = ("urdf", "ur-yaml", "json")  # optcal.model_export.FORMATS (not imported here: the CLI loads lazily)


def register(sub):
    p = sub.add_parser("export-model", help="write the calibrated model as a URDF, a UR kinematics YAML or JSON")
    add_problem_argument(p)
    add_measurement_argument(p)
    p.add_argument("--params", required=True, metavar="params.json",
                   help="the calibrated parameters (optcal identify --out; 'parameters' {name: value SI}, all or "
                        "some: the others stay nominal)")
    p.add_argument("--format", required=True, type=str.lower, choices=FORMATS,
                   help="urdf: a URDF problem's own file with the calibrated joint origins (a DH/MDH problem: a "
                        "URDF built from the calibrated table), the base and tool frames as fixed joints "
                        "optcal_base_joint and optcal_tool_joint; ur-yaml: the six joint transforms in the UR ROS "
                        "driver's kinematics_params_file format; json: the whole calibrated model")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to write (all or nothing)")
    p.add_argument("--hash", metavar="TEXT",
                   help="ur-yaml: the kinematics hash to write (your robot's, from its factory file, so the "
                        "driver's calibration check passes); default: the --kinematics file's, else a digest")
    add_json_argument(p)
    p.set_defaults(func=run)


def run(args):
    from ..model_export import export_model, read_ur_kinematics

    out = outputs(**{"--out": args.out})["--out"]
    problem = problem_from_args(args)
    hash = args.hash
    if hash is None and args.format == "ur-yaml" and getattr(args, "kinematics", None):
        hash = read_ur_kinematics(args.kinematics).hash
    r = export_model(problem, args.params, args.format, out, hash=hash)
    lines = [f"wrote {r['path']}: the {problem.name} model at {args.params} as {r['format']}"]
    for which, what in (("base", "base frame (measurement frame to the robot's base)"),
                        ("tool", "tool0 to the tool / reflector frame (set it as the TCP)")):
        frame = r.get("not_in_file", {}).get(which)
        if frame is not None:
            lines.append(f"not in the file: {what}: xyz {' '.join(f'{v:.9g}' for v in frame['xyz'])} m, "
                         f"rpy {' '.join(f'{v:.9g}' for v in frame['rpy'])} rad")
    emit(args, {k: v for k, v in r.items() if k != "text"}, "\n".join(lines))
    return 0
