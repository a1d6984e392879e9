"""``optcal info PROBLEM``: robot, joints, declared parameters, measurement model, pool size."""

from __future__ import annotations

import math

from .._checks import printable as _p
from ._common import add_json_argument, add_measurement_argument, add_problem_argument, emit, problem_from_args, table


def register(sub):
    p = sub.add_parser("info", help="describe a problem")
    add_problem_argument(p)
    add_measurement_argument(p)
    add_json_argument(p)
    p.set_defaults(func=run)


def problem_summary(problem):
    robot = problem.robot
    units = {name: unit for name, _, unit in robot.parameters}
    nominal = dict(zip(robot.parameter_names, robot.nominal))
    return {
        "problem": problem.name,
        "robot": robot.name,
        "joints": [{"name": n, "label": label, "convention": j.convention, "kind": j.kind,
                    "limits": list(j.limits), "limits_deg": [math.degrees(v) for v in j.limits]
                    if j.kind == "revolute" else None, "full_turn": j.full_turn, "grid_size": len(g),
                    **({"xyz": list(j.xyz), "rpy": list(j.rpy), "axis": list(j.axis)} if j.convention == "urdf" else {})}
                   for n, label, j, g in zip(problem.joint_names, robot.labels, robot.joints, problem.joint_grids())],
        "base_frame": robot.base is not None,
        "tool_frame": robot.tool is not None,
        "frames": {w: {"xyz": list(f.xyz), "rpy": list(f.rpy)} for w, f in (("base", robot.base), ("tool", robot.tool))
                   if f is not None},
        "source_path": robot.source_path,
        "chain_links": list(robot.chain_links) if robot.chain_links is not None else None,
        "collision_links": list(robot.collision_links),
        "measurement": problem.measurement,
        "rows_per_configuration": problem.n_rows,
        "m": problem.n_params,
        "parameters": [{"name": n, "nominal": nominal[n], "unit": units[n]} for n in problem.parameters],
        "fixed_parameters": [n for n in robot.parameter_names if n not in problem.parameters],
        "grid_step_deg": [math.degrees(s) for s in problem.steps],
        "pool_size": problem.pool_size,
        "n_min": problem.n_min,
        "n_max": problem.n_max,
        "source": problem.source.splitlines()[0] if problem.source else "",
        "cell": problem.cell.to_dict(problem) if problem.cell is not None else None,
        "self_collision": _collision(problem),
    }


def _collision(problem):
    from ..collision import collision_status

    return collision_status(problem)


def _fmt(values, deg=False):
    return "(" + ", ".join(f"{math.degrees(v) if deg else v:.6g}" for v in values) + ")"


def _cell_lines(problem):
    from ..cell import DEFAULT_MIN_SEPARATION
    from ..collision import collision_status, status_line

    cell = problem.cell
    sep = cell.min_separation if cell is not None and cell.min_separation is not None else DEFAULT_MIN_SEPARATION
    text = f"cell         {_p(cell.describe(problem))}\n" if cell is not None else ""
    return (text + f"separation   designs keep configurations >= {math.degrees(sep):g}° apart in joint space\n"
            f"collision    {_p(status_line(collision_status(problem)))}\n")


def run(args):
    problem = problem_from_args(args)
    s = problem_summary(problem)
    labelled = any(j["label"] != j["name"] for j in s["joints"])
    joints = table([[j["name"]] + ([j["label"]] if labelled else []) + [j["convention"], j["kind"],
                     f"{'(' if j['full_turn'] else '['}{j['limits_deg'][0]:g}°, {j['limits_deg'][1]:g}°]"
                     if j["limits_deg"] else f"[{j['limits'][0]:g} m, {j['limits'][1]:g} m]",
                     j["grid_size"]] for j in s["joints"]],
                   ["joint"] + (["label"] if labelled else []) + ["convention", "kind", "limits", "grid"])
    frames = "".join(f"{w} frame   origin xyz {_fmt(f['xyz'])} m, rpy {_fmt(f['rpy'], deg=True)}°\n"
                     for w, f in s["frames"].items())
    urdf = (f"URDF         {_p(s['source_path'])}: links {' -> '.join(_p(x) for x in s['chain_links'])}"
            f" ({len(s['collision_links'])} with collision geometry)\n") if s["source_path"] else ""
    params = table([[p["name"], f"{p['nominal']:.6g}" + (f"  ({math.degrees(p['nominal']):.6g}°)" if p["unit"] == "rad" else ""),
                     p["unit"]] for p in s["parameters"]], ["parameter", "nominal", "unit"])
    text = (f"problem      {_p(s['problem'])}  ({_p(s['source'])})\n"
            f"robot        {_p(s['robot'])}, {len(s['joints'])} joints"
            f"{', base frame' if s['base_frame'] else ''}{', tool frame' if s['tool_frame'] else ''}\n"
            f"{urdf}{frames}"
            f"measurement  {s['measurement']} ({s['rows_per_configuration']} rows per configuration)\n"
            f"m            {s['m']} declared identifiable parameters\n"
            f"pool         {s['pool_size']} candidate configurations "
            f"(grid step {', '.join(f'{v:g}°' for v in s['grid_step_deg'])})"
            f"{' before the cell and self-collision filter' if s['cell'] or s['self_collision']['checked'] else ''}\n"
            f"sizes        n_min = {s['n_min']}, n_max = {s['n_max']}\n"
            f"{_cell_lines(problem)}\n{joints}\n\n{params}\n"
            f"\nfixed at nominal: {', '.join(_p(x) for x in s['fixed_parameters']) or 'none'}")
    emit(args, s, text)
    return 0
