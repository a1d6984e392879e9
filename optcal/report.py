"""A self-contained HTML page about one design, to share with a colleague (``optcal report``).

    import optcal as oc
    from optcal.report import design_report, write_report
    html = design_report(oc.load_problem("paper_4dof"), "design.json")
    write_report("report.html", oc.load_problem("paper_4dof"), "design.json")

The page holds: the problem (robot, measurement, declared parameters), the design's settings and status,
the observability indices O1–O5 recomputed from the configurations (next to the values stored in the
design file, when there are any), the certificate (upper bounds over the candidate pool), the
configuration table in degrees, the per-stage indices, and figures embedded as base64 PNG: the robot in
each configuration and, given size-selection curves (``optcal size --json`` output, or a design file
that carries them), O1/O3 against the set size.
No external file, script or style sheet is referenced, so the page opens anywhere.
"""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path

import numpy as np

from .errors import OptcalError
from .indices import observability_indices, weakest_direction
from . import _checks
from ._files import atomic_write, read_json
from .columns import read_configurations
from .doe.certificate import Certificate

__all__ = ["load_design", "load_size", "design_report", "write_report"]

_INDEX_NAMES = ("O1", "O2", "O3", "O4", "O5")
_INDEX_MEANING = {"O1": "D-optimality, (σ1⋯σm)^(1/m)/√n", "O2": "inverse condition number σm/σ1",
                  "O3": "smallest singular value σm (E-optimality)", "O4": "noise amplification σm²/σ1",
                  "O5": "1/Σ(1/σi)"}

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5em 0;font-size:.92em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f2f2f2}
td.l,th.l{text-align:left}.muted{color:#666;font-size:.9em}.bad{color:#b00;font-weight:bold}
.ok{color:#070;font-weight:bold}img{max-width:100%;border:1px solid #eee}
"""


def _fmt(value, digits=6):
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return f"{v:.{digits}g}" if math.isfinite(v) else str(v)
    return str(value)


def _esc(value, digits=6):
    return html.escape(_fmt(value, digits))


def _png_tag(fig, alt, dpi=100):
    from .plots import figure_png

    data = base64.b64encode(figure_png(fig, dpi=dpi)).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def load_design(problem, design):
    """The configurations and metadata of a design.

    Parameters
    ----------
    problem : Problem
    design : path-like, dict or DesignResult
        A design JSON file (``optcal design --out``), a CSV of configurations in degrees, the JSON's
        dict, or a :class:`optcal.doe.DesignResult`.

    Returns
    -------
    (Q, meta) : ndarray (n, d) [rad], dict
        ``meta`` is the design JSON's dict (empty for a CSV).

    Raises
    ------
    OptcalError
        Missing or malformed file, configurations that do not fit the problem, a design made for another
        problem, malformed ``indices`` / ``certificate`` / ``stages`` / ``size_selection`` fields.
    """
    from .doe.result import DesignResult, design_for

    if isinstance(design, DesignResult):
        return design_for(problem, design).Q, design.to_dict()
    if isinstance(design, dict):
        result = design_for(problem, design)  # validated; the page shows the keys the dict has
        return result.Q, design
    path = Path(design)
    if path.suffix.lower() == ".json":
        data = read_json(path, "design")
        try:
            result = design_for(problem, data)
        except OptcalError as exc:
            raise OptcalError(f"{path}: {exc}") from None
        return result.Q, data
    return read_configurations(path, problem), {}


def _table(header, rows, left=()):
    head = "".join(f'<th class="{"l" if i in left else ""}">{html.escape(h)}</th>' for i, h in enumerate(header))
    thead = f"<thead><tr>{head}</tr></thead>" if any(header) else ""
    body = "".join("<tr>" + "".join(f'<td class="{"l" if i in left else ""}">{c}</td>' for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return f"<table>{thead}<tbody>{body}</tbody></table>"


def load_size(problem, size):
    """Size-selection curves for the report: ``optcal size --json`` output (path) or its dict.

    Returns a dict with ``sizes``, ``O1_mean``, ``O3_mean`` (equal-length numeric lists), ``n``, ``O1_min``.
    """
    where = ""
    if not isinstance(size, dict):
        path = Path(size)
        where = f"{path}: "
        size = read_json(path, "size")
        if not isinstance(size, dict):
            raise OptcalError(f"{path}: a size file must be a JSON object (optcal size --json)")
    try:
        return _size_curves(problem, size)
    except OptcalError as exc:
        raise OptcalError(f"{where}{exc}") from None


def _size_curves(problem, size):
    name = size.get("problem")
    if name is not None and name != problem.name:
        raise OptcalError(f"the size curves were made for problem {name!r}, not {problem.name!r}")
    missing = [k for k in ("sizes", "O1_mean", "O3_mean") if k not in size]
    if missing:
        raise OptcalError(f"size curves need 'sizes', 'O1_mean' and 'O3_mean' (missing {', '.join(missing)})")
    arrays = [_checks.real_array(size[k], f"size curves: {k}") for k in ("sizes", "O1_mean", "O3_mean")]
    if len({a.size for a in arrays}) != 1 or arrays[0].size == 0:
        raise OptcalError("size curves: 'sizes', 'O1_mean' and 'O3_mean' must be lists of the same length")
    for k in ("n", "O1_min"):
        v = size.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise OptcalError(f"size curves: {k!r} must be a number, got {v!r}")
    return {"sizes": arrays[0], "O1_mean": arrays[1], "O3_mean": arrays[2], "n": size.get("n"),
            "O1_min": size.get("O1_min")}


def design_report(problem, design, *, title=None, figures=True, size=None):
    """The HTML page (a string) for ``design`` of ``problem``; see the module docstring.

    Parameters
    ----------
    problem : Problem
    design : path-like, dict or DesignResult
        As :func:`load_design`.
    title : str, optional
    figures : bool
        Embed the figures (stick figures, size curves).
    size : path-like or dict, optional
        Size-selection curves (``optcal size --json`` output) to draw; by default the design file's
        ``size_selection`` curves, when it has them.

    Returns
    -------
    str
        A complete HTML5 document. The configuration table has ``id="configurations"``, one row per
        configuration, angles in degrees (prismatic joints in mm).
    """
    Q, meta = load_design(problem, design)
    if size is not None:
        size = load_size(problem, size)
    else:
        sel = meta.get("size_selection") or {}
        size = load_size(problem, sel) if all(k in sel for k in ("sizes", "O1_mean", "O3_mean")) else None
    from . import __version__

    J = problem.model.jacobian_batch(Q)
    idx = observability_indices(J)
    stored = meta.get("indices") or {}
    n, d = Q.shape
    title = title or f"optcal design report: {problem.name}, n = {n}"
    parts = [f"<h1>{html.escape(title)}</h1>",
             f'<p class="muted">generated by optcal {html.escape(__version__)}; angles in degrees</p>']

    # --- summary
    robot = problem.robot
    conv = ", ".join(sorted({j.convention for j in robot.joints}))
    rows = [["problem", html.escape(_checks.printable(problem.name))],
            ["robot", html.escape(f"{_checks.printable(robot.name)}: {d} joints ({conv}), "
                                  + ", ".join(j.kind for j in robot.joints))],
            ["measurement", html.escape(f"{problem.measurement} ({problem.n_rows} rows per configuration)")],
            ["declared parameters", html.escape(f"{problem.n_params}: " + ", ".join(problem.parameters))],
            ["configurations n", str(n)]]
    for key, label in (("method", "method"), ("seed", "seed"), ("O1_min", "O1ˢ (lower limit on O1)"),
                       ("status", "status"), ("message", "message")):
        if key in meta:
            rows.append([label, _esc(meta[key])])
    if "success" in meta:
        ok = bool(meta["success"])
        rows.append(["success", f'<span class="{"ok" if ok else "bad"}">{"yes" if ok else "no"}</span>'])
    o1s = meta.get("O1_min")
    if isinstance(o1s, (int, float)) and not isinstance(o1s, bool):
        met = idx["O1"] >= float(o1s) * (1 - 1e-9)
        rows.append(["O1 ≥ O1ˢ", f'<span class="{"ok" if met else "bad"}">{"met" if met else "violated"}</span>'])
    parts += ["<h2>Design</h2>", _table(["", ""], rows, left=(0, 1))]

    # --- indices
    irows = []
    for k in _INDEX_NAMES:
        s = stored.get(k)
        agree = "" if s is None else ("✓" if math.isclose(float(s), idx[k], rel_tol=1e-6, abs_tol=1e-12)
                                      else '<span class="bad">differs</span>')
        irows.append([k, _esc(idx[k]), _esc(s), agree, html.escape(_INDEX_MEANING[k])])
    parts += ["<h2>Observability indices</h2>",
              f'<p class="muted">recomputed from the configurations with the nominal parameters '
              f'(m = {idx["m"]} parameters, n = {idx["n"]} configurations)</p>',
              _table(["index", "value", "in the design file", "", "meaning"], irows, left=(0, 4))]

    # --- criterion and weakest direction
    crit = meta.get("criterion")
    if isinstance(crit, dict) and crit:
        rows = [[html.escape(str(k)), html.escape(_fmt(v) if not isinstance(v, dict) else
                                                  ", ".join(f"{a}: {_fmt(b)}" for a, b in v.items()))]
                for k, v in crit.items()]
        parts += ["<h2>Criterion</h2>", _table(["", ""], rows, left=(0, 1))]

    weak = weakest_direction(J, problem.parameters)
    wrows = [[html.escape(p_["parameter"]), f"{p_['weight']:+.3f}"] for p_ in weak["parameters"]]
    parts += ["<h2>Weakest direction</h2>",
              f'<p class="muted">the eigenvector of the smallest eigenvalue of the column-scaled information '
              f'matrix (σ/σmax = {_esc(weak["ratio"], 3)}): the parameter combination these configurations '
              f'see least; its largest components</p>',
              _table(["parameter", "weight"], wrows, left=(0,))]

    # --- certificate
    cert = meta.get("certificate")
    parts.append("<h2>Certificate</h2>")
    if cert:
        parts += _certificate_html(Certificate.from_dict(cert), idx)
    else:
        parts.append('<p class="muted">no certificate in the design file</p>')

    # --- configurations
    units = ["mm" if j.kind == "prismatic" else "°" for j in robot.joints]
    shown = np.array([[v * 1000.0 if u == "mm" else np.degrees(v) for v, u in zip(row, units)] for row in Q])
    crow = [[str(i + 1)] + [f"{v:.3f}" for v in row] for i, row in enumerate(shown)]
    header = ["#"] + [f"{name} [{u}]" for name, u in zip(problem.joint_names, units)]
    parts += ["<h2>Configurations</h2>", _table(header, crow).replace("<table>", '<table id="configurations">', 1)]

    # --- stages
    stages = meta.get("stages") or {}
    srows = []
    for name, st in stages.items():
        if isinstance(st, dict) and ("O1" in st or "O3" in st):
            extra = ", ".join(f"{k} {_fmt(v)}" for k, v in st.items()
                              if k not in ("O1", "O3", "pool_indices", "tries", "message") and not isinstance(v, (list, dict)))
            srows.append([html.escape(name), _esc(st.get("O1")), _esc(st.get("O3")), html.escape(extra)])
    if srows:
        parts += ["<h2>Stages</h2>", _table(["stage", "O1", "O3", "details"], srows, left=(0, 3))]

    # --- figures
    if figures:
        from .plots import plot_design_robot, plot_size_curves

        parts += ["<h2>What will be measured</h2>",
                  '<p class="muted">the robot (nominal parameters) in each configuration; red square: end '
                  "effector, red/green/blue: its frame axes</p>",
                  _png_tag(plot_design_robot(problem, Q), "stick figures of the configurations")]
        if size is not None:
            parts += ["<h2>Size selection</h2>",
                      '<p class="muted">O1 and O3 of random configuration sets against their size (paper '
                      "Figures 4–6); red dotted: the selected n and O1ˢ</p>",
                      _png_tag(plot_size_curves(size, title=problem.name), "O1 and O3 against the set size")]

    body = "\n".join(parts)
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n")


_BOUNDS = (  # key, label, the design's value (from the indices or the entry), the gap key
    ("O3_upper", "O3 ≤", "O3", "O3_gap_percent"),
    ("O3_upper_constrained", "O3 ≤ (with O1 ≥ O1ˢ)", "O3", "O3_constrained_gap_percent"),
    ("O1_upper", "O1 ≤", "O1", "O1_gap_percent"),
)


def _certificate_html(cert, idx):
    """The certificate (a :class:`~optcal.doe.certificate.Certificate`) as tables: one row per bound (value,
    the design's value, gap, what it covers), then one small table per nested entry (relaxed designs, A/V
    bounds), then the remaining scalars."""
    covers = cert.covers
    rows, used = [], {"covers", "pool", "note"}
    for key, label, index, gap in _BOUNDS:
        if getattr(cert, key) is None:
            continue
        rows.append([html.escape(label), _esc(getattr(cert, key)), _esc(idx.get(index)), _esc(getattr(cert, gap), 3),
                     html.escape(str(covers.get(key, "")))])
        used |= {key, gap}
    for key, label, value_key, bound_key, gap_key in (("A", "tr(M⁻¹) ≥", "design_trace", "trace_lower",
                                                        "design_gap_percent"),
                                                       ("V", "tr(W M⁻¹) ≥", "design_trace", "trace_lower",
                                                        "design_gap_percent"),
                                                       ("O3_weighted", "λmin(M) ≤ (weighted rows)", "design_value",
                                                        "upper", None),
                                                       ("D_weighted", "log det M ≤ (weighted rows)", "design_value",
                                                        "upper", None)):
        e = getattr(cert, key)
        if isinstance(e, dict) and bound_key in e:
            rows.append([html.escape(label), _esc(e[bound_key]), _esc(e.get(value_key)),
                         _esc(e.get(gap_key), 3) if gap_key else "–", html.escape(str(covers.get(key, "")))])
    out = [_table(["bound", "value", "this design", "gap [%]", "covers"], rows, left=(0, 4))]
    for key, value in cert.entries():
        used.add(key)
        sub = [[html.escape(str(k)), _esc(v)] for k, v in value.items() if not isinstance(v, (dict, list))]
        if key in covers:
            sub.append(["covers", html.escape(str(covers[key]))])
        out += [f'<h3 class="muted">{html.escape(key)}</h3>', _table(["", ""], sub, left=(0, 1))]
    rest = [[html.escape(k), _esc(v)] for k, v in cert.to_dict().items()
            if k not in used and not isinstance(v, (dict, list))]
    if rest:
        out.append(_table(["", ""], rest, left=(0,)))
    for text in (cert.pool, cert.note):
        if text:
            out.append(f'<p class="muted">{html.escape(str(text))}</p>')
    return out


def write_report(path, problem, design, **kwargs):
    """Build the page (everything validated first) and write it atomically to ``path``; returns the HTML."""
    text = design_report(problem, design, **kwargs)
    atomic_write(path, text)
    return text
