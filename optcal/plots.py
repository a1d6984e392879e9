"""Figures (matplotlib, no display needed). Each function takes results and returns a Figure.

Nothing here shows a window: figures are built on ``matplotlib.figure.Figure`` directly (no pyplot
state), so they work under any backend, in notebooks and in worker processes; save them with
:func:`save_figure` (atomic) or ``fig.savefig(path)``. They are :class:`OptcalFigure` (a ``Figure``
with ``_repr_png_``), so a figure that ends a Jupyter cell is shown without ``%matplotlib inline``.

=====================================  ==================================================================
function                               shows (paper figure)
=====================================  ==================================================================
:func:`plot_size_curves`               O1 and O3 of random sets against their size h, n and O1ˢ marked (4–6)
:func:`plot_spread`                    O1 and O3 of random sets sorted by O1, with V_P (eq. 33) (7–9)
:func:`plot_design_indices`            O1 / O3 of several designs side by side, quoted values as markers
:func:`plot_pareto`                    the O1–O3 trade-off of n-point designs, designs marked
:func:`plot_design_robot`              the robot drawn in each configuration of a design (3-D)
:func:`plot_sweep`                     δ_D and P_Ω of random designs against n (11–12)
:func:`plot_study_typical`             one run's δ_D per validation configuration and P_Ω per parameter (13–14)
:func:`plot_study_distributions`       the per-run means and variances over all runs (15–16)
:func:`plot_study`                     13–16 in one figure
:func:`plot_accuracy_study`            mean δ_D of designs relative to a reference, per study, with errors
:func:`plot_plan`                      a measurement plan: joint angles along the sequence before / after
                                       ordering, and the cumulative travel (:func:`optcal.order_plan`)
:func:`plot_validation`                position errors on validation configurations before / after
                                       calibration, mean and max marked (:func:`optcal.validate`)
=====================================  ==================================================================

Lines and markers carry labels (``"O1 mean"``, ``"n"``, ``"O1_min"``, a design's name, …) so that a
figure can be checked programmatically (the tests do).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from ._files import atomic_write_bytes
from .errors import OptcalError

__all__ = ["OptcalFigure", "plot_size_curves", "plot_spread", "plot_design_indices", "plot_pareto", "plot_design_robot",
           "plot_sweep", "plot_study_typical", "plot_study_distributions", "plot_study", "plot_accuracy_study",
           "plot_plan", "plot_validation", "save_figure", "figure_png"]

class OptcalFigure(Figure):
    """A matplotlib Figure that shows itself in Jupyter (``_repr_png_``) without a pyplot backend."""

    def _repr_png_(self):
        return figure_png(self, dpi=100)


_METRIC_LABELS = {"delta_mean": "mean δ_D [mm]", "delta_var": "var δ_D [mm²]",
                  "p_mean": "mean P_Ω [%]", "p_var": "var P_Ω [%²]"}
_MARK = dict(color="tab:red", ls=":", lw=1.5)


# ----------------------------------------------------------------------------------------------
# size selection and V_P (Figures 4–9)


def _size_arrays(size):
    """(sizes, o1_mean, o3_mean, o1 (H,K) or None, o3 or None, n, o1_min) of a SizeResult or its dict."""
    if isinstance(size, dict):
        get = size.get
        sizes = np.asarray(get("sizes"), dtype=float)
        o1m, o3m = np.asarray(get("O1_mean"), dtype=float), np.asarray(get("O3_mean"), dtype=float)
        return sizes, o1m, o3m, None, None, get("n"), get("O1_min")
    return (np.asarray(size.sizes, dtype=float), np.asarray(size.o1_mean), np.asarray(size.o3_mean),
            np.asarray(size.o1), np.asarray(size.o3), size.n, size.o1_min)


def plot_size_curves(size, *, title=None, show_sets=True, o1_min=None, n=None):
    """O1 and O3 of random configuration sets against the set size h (paper Figures 4–6).

    Parameters
    ----------
    size : SizeResult or dict
        :func:`optcal.doe.select_size` result, or its ``to_dict()`` (``sizes``, ``O1_mean``,
        ``O3_mean``, ``n``, ``O1_min``).
    title : str, optional
    show_sets : bool
        Also draw every random set's value (grey dots) when there is more than one set per size.
    o1_min, n : float, int, optional
        Override the marked O1ˢ and n (e.g. the paper's O1ˢ = 0.934 for a chosen n).

    Returns
    -------
    Figure
        Two axes sharing h: O1 (top) with lines ``"O1 mean"``, ``"n"`` (vertical) and ``"O1_min"``
        (horizontal), O3 (bottom) with ``"O3 mean"`` and ``"n"``.
    """
    sizes, o1m, o3m, o1, o3, n_sel, o1s = _size_arrays(size)
    n_sel = n_sel if n is None else n
    o1s = o1s if o1_min is None else o1_min
    fig = OptcalFigure(figsize=(7.5, 6), layout="constrained")
    ax1, ax3 = fig.subplots(2, 1, sharex=True)
    for ax, mean, every, name, colour in ((ax1, o1m, o1, "O1", "tab:blue"), (ax3, o3m, o3, "O3", "tab:green")):
        if show_sets and every is not None and every.ndim == 2 and every.shape[1] > 1:
            ax.plot(np.repeat(sizes, every.shape[1]), every.ravel(), ".", color="0.7", ms=2,
                    label=f"{name} of each set ({every.shape[1]} per size)", zorder=1)
        ax.plot(sizes, mean, ".-", color=colour, lw=1.5, label=f"{name} mean" if every is None or every.shape[1] > 1
                else f"{name} mean", zorder=3)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        if n_sel is not None:
            ax.axvline(n_sel, label="n", **_MARK)
    if o1s is not None:
        ax1.axhline(o1s, label="O1_min", **_MARK)
    marks = []
    if n_sel is not None:
        marks.append(f"n = {int(n_sel)}")
    if o1s is not None:
        marks.append(f"O1ˢ = {o1s:.4f}")
    ax1.set_title(("" if title is None else f"{title}: ") + ", ".join(marks), fontsize=10)
    ax1.legend(fontsize=7, loc="lower right")
    ax3.set_xlabel("size of the configuration set h")
    ax3.legend(fontsize=7, loc="lower right")
    return fig


def plot_spread(spread, *, title=None):
    """O1 and O3 of random sets of fixed sizes, sorted by O1, with V_P (eq. 33) (paper Figures 7–9).

    Parameters
    ----------
    spread : dict
        ``{h: {"O1": [...], "O3": [...], "V_P_O1": %, "V_P_O3": %}}`` as returned by
        :func:`optcal.doe.size_spread` (samples sorted by O1).

    Returns
    -------
    Figure
        One column per size. Top: O1 (left axis, line ``"O1"``) and O3 (right axis, line ``"O3"``)
        against the sample rank. Bottom: O3 against O1 of the same sets (line ``"sets"``), with the
        correlation coefficient.
    """
    sizes = sorted(spread)
    fig = OptcalFigure(figsize=(4.2 * len(sizes), 6.5), layout="constrained")
    axes = fig.subplots(2, len(sizes), squeeze=False)
    for k, h in enumerate(sizes):
        s = spread[h]
        o1, o3 = np.asarray(s["O1"], dtype=float), np.asarray(s["O3"], dtype=float)
        rank = np.arange(1, o1.size + 1)
        ax = axes[0, k]
        ax.plot(rank, o1, ".-", color="tab:blue", label="O1")
        ax.set_ylabel("O1", color="tab:blue")
        ax.set_xlabel("configuration set (sorted by O1)")
        tw = ax.twinx()
        tw.plot(rank, o3, ".-", color="tab:green", label="O3")
        tw.set_ylabel("O3", color="tab:green")
        ax.set_title(f"n = {h}: V_P(O1) = {s['V_P_O1']:.1f} %, V_P(O3) = {s['V_P_O3']:.1f} %", fontsize=9)
        ax = axes[1, k]
        ax.plot(o1, o3, "o", ms=3, color="tab:purple", label="sets")
        r = float(np.corrcoef(o1, o3)[0, 1]) if o1.size > 2 and o1.std() > 0 and o3.std() > 0 else float("nan")
        ax.set(xlabel="O1", ylabel="O3", title=f"same sets: correlation r = {r:.2f}")
        ax.title.set_fontsize(9)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


# ----------------------------------------------------------------------------------------------
# designs


def _index_dict(obj):
    """O1…O5 of a DesignResult / DesignStudy (``.indices``), a design JSON dict or an indices dict."""
    if hasattr(obj, "indices") and isinstance(obj.indices, dict):
        return obj.indices
    if isinstance(obj, dict):
        return obj["indices"] if "indices" in obj else obj
    o1, o3 = obj
    return {"O1": float(o1), "O3": float(o3)}


def plot_design_indices(designs, *, reference=None, indices=("O1", "O3"), title=None):
    """Observability indices of several designs side by side, quoted values as markers.

    Parameters
    ----------
    designs : dict {name: DesignResult | design dict | {"O1": .., "O3": ..} | (O1, O3)}
    reference : dict {name: {"O1": .., "O3": ..}}, optional
        Values to compare with (e.g. the paper's quoted indices), drawn as black bars ``"reference"``
        over the matching design's bar.
    indices : sequence of str
        Which indices, one axes each.

    Returns
    -------
    Figure
        One axes per index; bar ``k`` of each axes (label = design name) has height = that index.
    """
    names = list(designs)
    vals = {name: _index_dict(designs[name]) for name in names}
    fig = OptcalFigure(figsize=(3.2 * len(indices) + 1.5, 4.2), layout="constrained")
    axes = fig.subplots(1, len(indices), squeeze=False)[0]
    colours = [f"C{k}" for k in range(len(names))]
    x = np.arange(len(names))
    for ax, key in zip(axes, indices):
        top = 0.0
        for k, name in enumerate(names):
            v = float(vals[name][key])
            top = max(top, v)
            ax.bar(x[k], v, color=colours[k], width=0.6, label=name)
            ax.text(x[k], 0.5 * v, f"{v:.4f}", ha="center", va="center", fontsize=7, color="white",
                    rotation=90, fontweight="bold")
        if reference:
            pairs = [(x[k], float(reference[name][key])) for k, name in enumerate(names)
                     if name in reference and key in reference[name]]
            if pairs:
                rx, ry = zip(*pairs)
                top = max(top, *ry)
                ax.plot(rx, ry, "_", color="k", ms=30, mew=2.5, label="reference", linestyle="none")
        ax.set_ylim(0, 1.12 * top if top > 0 else 1)
        ax.set_xticks(x, names, rotation=20, ha="right", fontsize=8)
        ax.set_title(key)
        ax.grid(axis="y", alpha=0.3)
    if reference:
        ref = [ln for ln in axes[0].get_lines() if ln.get_label() == "reference"]
        if ref:
            fig.legend(ref, ["quoted (reference) value"], fontsize=7, loc="outside lower center")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_pareto(front, *, designs=None, o1_min=None, title=None):
    """The O1–O3 trade-off of n-point designs (:func:`optcal.doe.pareto_front`), designs marked.

    Parameters
    ----------
    front : list of dict with "O1", "O3"
        Non-dominated points (sorted by O1 or not).
    designs : dict {name: DesignResult | indices dict | (O1, O3)}, optional
        Drawn as single markers labelled with the name.
    o1_min : float, optional
        O1ˢ, drawn as a vertical line ``"O1_min"``.

    Returns
    -------
    Figure
        One axes; the front is the line ``"Pareto front"`` (O1 on x, O3 on y, sorted by O1).
    """
    pts = sorted(((float(p["O1"]), float(p["O3"])) for p in front))
    fig = OptcalFigure(figsize=(6.5, 4.5), layout="constrained")
    ax = fig.subplots()
    if pts:
        P = np.array(pts)
        ax.plot(P[:, 0], P[:, 1], "o-", color="0.3", ms=4, label="Pareto front")
    markers = "s^vDP*X"
    for k, (name, d) in enumerate((designs or {}).items()):
        v = _index_dict(d)
        ax.plot([float(v["O1"])], [float(v["O3"])], markers[k % len(markers)], ms=9, color=f"C{k}", label=name,
                linestyle="none")
    if o1_min is not None:
        ax.axvline(o1_min, label="O1_min", **_MARK)
    ax.set(xlabel="O1 (D-optimality)", ylabel="O3 = σ_min (E-optimality)")
    ax.set_title(title or "O1–O3 trade-off", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def plot_design_robot(problem, q, p=None, *, columns=5, title=None):
    """The robot as a stick figure in each configuration of a design (one 3-D axes each).

    Parameters
    ----------
    problem : Problem
    q : array-like, shape (n, d)
        Configurations [rad].
    p : array-like, shape (n_all,), optional
        Full parameter vector (default nominal).
    columns : int
        Axes per row.

    Returns
    -------
    Figure
        Axes k: the first line runs through the frame origins (base to end effector), a red square
        marks the end effector, short red/green/blue lines its frame axes.
    """
    q = problem.check_configurations(np.atleast_2d(q))
    model = problem.model
    p = model.nominal if p is None else np.asarray(p, dtype=float)
    origins = [np.array(model.origins(qi, p)) for qi in q]
    # axes centred on the drawn points (a robot far from the measurement frame's origin, e.g. seen from a
    # tracker 2.5 m away, would otherwise be a speck), the same cube for every configuration
    points = np.concatenate([o.reshape(3, -1) for o in origins], axis=1)
    centre = 0.5 * (points.max(axis=1) + points.min(axis=1))
    reach = max(0.55 * float((points.max(axis=1) - points.min(axis=1)).max()), 1e-3)
    n = len(q)
    cols = min(columns, n)
    rows = -(-n // cols)
    fig = OptcalFigure(figsize=(2.6 * cols, 2.6 * rows + 0.4), layout="constrained")
    for k, (qi, P) in enumerate(zip(q, origins)):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        ax.plot(P[0], P[1], P[2], "-o", color="tab:blue", lw=2, ms=3)
        ax.plot([P[0, -1]], [P[1, -1]], [P[2, -1]], "s", color="tab:red", ms=5)
        T = np.array(model.fk(qi, p))
        for axis, colour in zip(range(3), ("r", "g", "b")):  # the end-effector frame
            end = T[:3, 3] + 0.25 * reach * T[:3, axis]
            ax.plot([T[0, 3], end[0]], [T[1, 3], end[1]], [T[2, 3], end[2]], color=colour, lw=1)
        ax.set_xlim(centre[0] - reach, centre[0] + reach)
        ax.set_ylim(centre[1] - reach, centre[1] + reach)
        ax.set_zlim(centre[2] - reach, centre[2] + reach)
        ax.set_box_aspect((1, 1, 1))
        ax.tick_params(labelsize=5)
        unit = "°" if all(j.kind == "revolute" for j in problem.robot.joints) else ""
        ax.set_title(f"{k + 1}: (" + ", ".join(f"{v:.0f}" for v in _joint_display(problem, qi)) + f"){unit}",
                     fontsize=7)
    fig.suptitle(title or f"{problem.name}: {n} measurement configurations", fontsize=10)
    return fig


def _joint_display(problem, qi):
    """Joint values for a title: degrees for revolute joints, millimetres for prismatic ones."""
    out = []
    for joint, v in zip(problem.robot.joints, qi):
        out.append(v * 1000.0 if joint.kind == "prismatic" else np.degrees(v))
    return out


# ----------------------------------------------------------------------------------------------
# the calibration study (Figures 11–16)


def plot_sweep(result, *, title=None):
    """δ_D and P_Ω of random designs against their size n (paper Figures 11–12).

    Parameters
    ----------
    result : SweepResult
        :func:`optcal.size_sweep` result.

    Returns
    -------
    Figure
        Two axes (δ_D, P_Ω), each with lines ``"median"``, ``"mean"`` over the runs and a 5–95 % band.
    """
    fig = OptcalFigure(figsize=(12, 4.5), layout="constrained")
    axes = fig.subplots(1, 2)
    n = np.array([s.n for s in result.studies])
    for ax, key in zip(axes, ["delta_mean", "p_mean"]):
        sm = [s.summary()[key] for s in result.studies]
        ax.fill_between(n, [x["p5"] for x in sm], [x["p95"] for x in sm], alpha=0.25, label="5–95 %")
        ax.plot(n, [x["median"] for x in sm], label="median")
        ax.plot(n, [x["mean"] for x in sm], ls="--", label="mean")
        ax.set(xlabel="configurations n", ylabel=_METRIC_LABELS[key], yscale="log",
               title=f"{_METRIC_LABELS[key]} vs n")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(title or f"{result.problem}: random designs, {result.runs} runs per size")
    return fig


def _draw_typical_delta(ax, result):
    for d in result.designs:
        if d.typical_delta is not None:
            ax.plot(np.arange(1, d.typical_delta.size + 1), d.typical_delta, marker=".", lw=0.8, label=d.name)
    ax.set(title="run 1: position error per validation configuration", xlabel="validation configuration",
           ylabel="δ_D [mm]")
    ax.legend(fontsize=8)


def _draw_typical_p(ax, result):
    m = len(result.parameters)
    width = 0.8 / max(1, len(result.designs))
    for k, d in enumerate(result.designs):
        if d.typical_p is not None:
            ax.bar(np.arange(m) + k * width, d.typical_p, width=width, label=d.name)
    ax.set_xticks(np.arange(m) + 0.4 - width / 2, result.parameters, rotation=90, fontsize=7)
    ax.set(title="run 1: identification accuracy per parameter", ylabel="P_Ω [%]")
    ax.legend(fontsize=8)


def _draw_distribution(ax, result, key):
    names = [d.name for d in result.designs]
    data = [getattr(d, key)[np.isfinite(getattr(d, key))] for d in result.designs]
    ax.boxplot(data, whis=(5, 95), showfliers=False)
    ax.set_xticks(np.arange(1, len(names) + 1), names, fontsize=8)
    ax.set(title=f"{_METRIC_LABELS[key]} over {result.runs} runs (whiskers 5–95 %)", ylabel=_METRIC_LABELS[key])
    ax.title.set_fontsize(9)


def plot_study_typical(result, *, title=None):
    """One run of the study (run 1): δ_D per validation configuration and P_Ω per parameter (Figures 13–14).

    Returns
    -------
    Figure
        Axes 0: one line per design (label = name) through δ_D [mm] of the validation configurations;
        axes 1: grouped bars of P_Ω [%] per declared parameter.
    """
    fig = OptcalFigure(figsize=(12, 4.5), layout="constrained")
    a, b = fig.subplots(1, 2)
    _draw_typical_delta(a, result)
    _draw_typical_p(b, result)
    fig.suptitle(title or f"{result.problem}: a typical calibration (run 1)")
    return fig


def plot_study_distributions(result, *, title=None):
    """Distribution over all runs of the per-run mean and variance of δ_D and P_Ω (Figures 15–16).

    Returns
    -------
    Figure
        2×2 box plots (whiskers 5–95 %): mean δ_D, var δ_D (top), mean P_Ω, var P_Ω (bottom); one box per
        design.
    """
    fig = OptcalFigure(figsize=(11, 8), layout="constrained")
    axes = fig.subplots(2, 2)
    for ax, key in zip(axes.ravel(), ["delta_mean", "delta_var", "p_mean", "p_var"]):
        _draw_distribution(ax, result, key)
    fig.suptitle(title or f"{result.problem}: {result.runs} calibration runs per design")
    return fig


def plot_study(result, *, title=None):
    """Figures 13–16 in one figure: run 1 (left column) and the distributions over the runs.

    Returns
    -------
    Figure
        2×3 axes: [0,0] δ_D of run 1, [1,0] P_Ω of run 1, then box plots of mean δ_D, var δ_D (top) and
        mean P_Ω, var P_Ω (bottom).
    """
    fig = OptcalFigure(figsize=(15, 8.5), layout="constrained")
    axes = fig.subplots(2, 3)
    _draw_typical_delta(axes[0, 0], result)
    _draw_typical_p(axes[1, 0], result)
    for ax, key in zip([axes[0, 1], axes[0, 2], axes[1, 1], axes[1, 2]], ["delta_mean", "delta_var", "p_mean", "p_var"]):
        _draw_distribution(ax, result, key)
    fig.suptitle(title or f"{result.problem}: calibration study, {result.runs} runs, "
                 f"{result.q_validation.shape[0]} validation configurations")
    return fig


def plot_accuracy_study(results, *, reference=None, title=None):
    """Mean position error of several designs, relative to a reference design, per study (criteria × problems
    × noise readings).

    Parameters
    ----------
    results : StudyResult or dict {label: StudyResult}
        One panel per study (e.g. ``{"paper_4dof, paper noise": study, ...}``), all with the same designs
        or not.
    reference : str, optional
        The design the others are divided by (default: each study's first design).

    Returns
    -------
    Figure
        One axes per study: one point per design (label = its name) at mean δ_D / the reference's mean
        (1 = as good) with error bars ±1.96 standard errors of the paired difference, green / red when
        significantly better / worse; a ``"p95"`` marker at the 95th percentile of the per-run mean δ_D
        (relative to the reference's mean); a log scale when the values spread over more than 5×; the
        absolute reference value in the title. :meth:`optcal.simulation.StudyResult.comparison` gives the numbers.
    """
    items = list(results.items()) if isinstance(results, dict) else [(None, results)]
    if not items:
        raise OptcalError("no studies to plot")
    cols = min(2, len(items))
    rows = -(-len(items) // cols)
    fig = OptcalFigure(figsize=(6.5 * cols, 0.5 + 2.6 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, (label, study) in zip(axes, items):
        comp = study.comparison(reference)
        ref = next(r for r in comp if r["name"] == r["reference"])
        names = [r["name"] for r in comp]
        y = np.arange(len(comp))[::-1]
        ratio = np.array([r["ratio"] for r in comp])
        err = np.array([1.96 * r["diff_se"] / ref["delta_mean"] if np.isfinite(r["diff_se"]) else 0.0 for r in comp])
        colors = ["tab:gray" if r["name"] == ref["name"] else ("tab:green" if r["ratio"] < 1 and r["significant"]
                                                                  else "tab:red" if r["significant"] else "tab:blue")
                  for r in comp]
        p95 = np.array([r["delta_p95"] / ref["delta_mean"] for r in comp])
        for yi, ri, ei, ci, name in zip(y, ratio, err, colors, names):
            ax.errorbar(ri, yi, xerr=ei, fmt="o", color=ci, ms=6, capsize=3, label=name)
        ax.plot(p95, y, "k|", markersize=12, label="p95")
        ax.axvline(1.0, color="k", lw=0.8)
        finite = np.concatenate([ratio, p95])[np.isfinite(np.concatenate([ratio, p95]))]
        if finite.size and finite.max() / max(finite.min(), 1e-300) > 5:
            ax.set_xscale("log")
        ax.set_yticks(y, names, fontsize=8)
        ax.grid(axis="x", alpha=0.3, which="both")
        ax.set_xlabel(f"mean δ_D / {ref['name']}'s   (o ±1.96 SE; | : 95th percentile over runs)")
        head = f"{label}: " if label else ""
        ax.set_title(f"{head}{ref['name']} {ref['delta_mean']:.3g} mm, {ref['runs']} runs", fontsize=9)
    for ax in axes[len(items):]:
        ax.set_visible(False)
    fig.suptitle(title or "position error after calibration, relative to the reference design "
                          "(green/red: significantly better/worse, |z| > 1.96)", fontsize=10)
    return fig


# ----------------------------------------------------------------------------------------------
# measurement plans


def plot_plan(plan, *, title=None):
    """A measurement plan before and after ordering (:func:`optcal.order_plan`).

    Parameters
    ----------
    plan : PlanResult

    Returns
    -------
    Figure
        Axes 0 and 1: every joint's value along the sequence (step 0 is the start configuration when the
        plan has one) in the design's order and in the planned order, one line per joint labelled ``"q1"``
        … (degrees; millimetres for prismatic joints); axes 2: the cumulative travel in the plan's metric
        against the step, lines ``"design order"`` and ``"planned order"``, totals in the legend.
    """
    prismatic = np.array([kind == "prismatic" for kind in plan.joint_kinds], dtype=bool)
    scale = np.where(prismatic, 1000.0, 180.0 / np.pi)
    fig = OptcalFigure(figsize=(12, 7.5), layout="constrained")
    grid = fig.add_gridspec(2, 2)
    ax_b = fig.add_subplot(grid[0, 0])
    ax_a = fig.add_subplot(grid[0, 1], sharey=ax_b)
    ax_c = fig.add_subplot(grid[1, :])
    names = plan.joint_names or tuple(f"q{j + 1}" for j in range(len(prismatic)))
    for ax, ordered, label in ((ax_b, False, "design order"), (ax_a, True, "planned order")):
        W = plan.waypoints(ordered)
        steps = np.arange(len(W)) + (0 if plan.start is not None else 1)
        for j, name in enumerate(names):
            ax.plot(steps, W[:, j] * scale[j], ".-", lw=1, ms=3, label=name)
        ax.set(xlabel="step (measurement number" + ("; 0 = start)" if plan.start is not None else ")"),
               ylabel="joint value [deg" + (", mm" if prismatic.any() else "") + "]")
        total = plan.travel_before if not ordered else plan.travel_after
        ax.set_title(f"{label}: travel {total:.4g} {plan.unit}", fontsize=10)
        ax.grid(alpha=0.3)
    ax_a.legend(fontsize=7, loc="upper right", ncol=2)
    for ordered, label, style in ((False, "design order", dict(color="tab:gray", ls="--")),
                                  (True, "planned order", dict(color="tab:blue", ls="-"))):
        cum = np.concatenate([[0.0], np.cumsum(plan.step_travel(ordered))])
        ax_c.plot(np.arange(len(cum)) + (0 if plan.start is not None else 1), cum, marker=".", label=label, **style)
    ax_c.set(xlabel="step", ylabel=f"cumulative travel [{plan.unit}]",
             title=f"cumulative travel ({plan.metric}): {plan.travel_before:.4g} → {plan.travel_after:.4g} "
                   f"{plan.unit} ({plan.saving_percent:.0f} % shorter)")
    ax_c.title.set_fontsize(10)
    ax_c.grid(alpha=0.3)
    ax_c.legend(fontsize=8)
    fig.suptitle(title or f"{plan.problem}: measurement plan, {plan.n} configurations ({plan.n_distinct} distinct)")
    return fig


# ----------------------------------------------------------------------------------------------
# validation


def plot_validation(result, *, title=None):
    """Position errors on validation configurations before and after calibration (:func:`optcal.validate`).

    Parameters
    ----------
    result : ValidationResult

    Returns
    -------
    Figure
        Axes 0: histograms of the errors before (label ``"before"``) and after (``"after"``) calibration on
        log-spaced bins (log error axis [mm]), with vertical lines at each one's mean (``"before mean"``,
        ``"after mean"``, dashed) and max (``"before max"``, ``"after max"``, dotted). Axes 1: the errors
        sorted, against the share of configurations with a smaller error (%), log error axis, the mean and
        max marked as horizontal lines with the same labels.
    """
    before = np.asarray(result.error_before_mm, dtype=float)
    after = np.asarray(result.error_after_mm, dtype=float)
    positive = np.concatenate([before[before > 0], after[after > 0]])
    lo = float(positive.min()) if positive.size else 1e-6
    hi = float(positive.max()) if positive.size else 1.0
    lo, hi = lo / 1.5, max(hi * 1.5, lo * 10)
    bins = np.geomspace(lo, hi, 50)
    fig = OptcalFigure(figsize=(12, 4.6), layout="constrained")
    ax_h, ax_s = fig.subplots(1, 2)
    share = (np.arange(1, before.size + 1) - 0.5) / before.size * 100
    for errors, label, color in ((before, "before", "tab:red"), (after, "after", "tab:blue")):
        summary = result.before if label == "before" else result.after
        ax_h.hist(np.clip(errors, lo, hi), bins=bins, color=color, alpha=0.55, label=label)
        ax_h.axvline(summary["mean"], color=color, ls="--", lw=1.5, label=f"{label} mean")
        ax_h.axvline(summary["max"], color=color, ls=":", lw=1.5, label=f"{label} max")
        ax_s.plot(share[:errors.size], np.sort(errors), color=color, lw=1.5, label=label)
        ax_s.axhline(summary["mean"], color=color, ls="--", lw=1, label=f"{label} mean")
        ax_s.axhline(summary["max"], color=color, ls=":", lw=1, label=f"{label} max")
    ax_h.set_xscale("log")
    ax_h.set(xlabel="position error [mm]", ylabel="configurations")
    ax_h.set_title(f"mean {result.before['mean']:.3g} → {result.after['mean']:.3g} mm, "
                   f"max {result.before['max']:.3g} → {result.after['max']:.3g} mm", fontsize=10)
    ax_h.legend(fontsize=7)
    ax_h.grid(alpha=0.3, which="both")
    ax_s.set_yscale("log")
    ax_s.set(xlabel="configurations with a smaller error [%]", ylabel="position error [mm] (sorted)",
             xlim=(0, 100))
    ax_s.legend(fontsize=7, loc="upper left")
    ax_s.grid(alpha=0.3, which="both")
    against = "measured" if result.source == "measurements" else "true"
    fig.suptitle(title or f"{result.problem}: position error on {result.n} validation configurations "
                          f"(predicted vs {against}), before and after calibration")
    return fig


# ----------------------------------------------------------------------------------------------
# output


def figure_png(fig, dpi=120):
    """The figure as PNG bytes."""
    return figure_bytes(fig, "png", dpi=dpi)


def figure_bytes(fig, fmt="png", dpi=120):
    """The figure as a file's bytes in format ``fmt`` (``png``, ``pdf``, ``svg``, …; see :func:`image_format`)."""
    import io as _io

    buf = _io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi)
    return buf.getvalue()


def image_format(path):
    """The image format named by ``path``'s suffix (png without one); an unknown suffix is an OptcalError."""
    from pathlib import Path

    from matplotlib.backend_bases import FigureCanvasBase

    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    supported = FigureCanvasBase.get_supported_filetypes()
    if fmt not in supported:
        raise OptcalError(f"{path}: unknown image format {fmt!r}; use one of {', '.join(sorted(supported))}")
    return fmt


def save_figure(fig, path, dpi=120):
    """Save a figure atomically (a failed save never leaves a partial image); format from the suffix."""
    atomic_write_bytes(path, figure_bytes(fig, image_format(path), dpi=dpi))
