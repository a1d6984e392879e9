"""Figures render without a display and show what they claim."""

import numpy as np

import optcal as oc
from optcal.plots import plot_design_robot, save_figure


def test_design_stick_figure(tmp_path):
    problem = oc.load_problem("paper_4dof")
    q = problem.candidates()[[10, 5000, 12345]]
    fig = plot_design_robot(problem, q)
    axes = fig.get_axes()
    assert len(axes) == 3
    # the first line of each axes is the stick figure: its last point is the end-effector position
    T = problem.model.fk_batch(q)
    for ax, Tk in zip(axes, T):
        x, y, z = ax.get_lines()[0].get_data_3d()
        np.testing.assert_allclose([x[-1], y[-1], z[-1]], Tk[:3, 3], atol=1e-12)
    path = tmp_path / "design.png"
    save_figure(fig, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["design.png"]


# ---------------------------------------------------------------------------------------------
# every figure shows the numbers of the result it was given

import pytest
from matplotlib.figure import Figure

from optcal.doe import select_size, size_spread
from optcal.plots import (figure_png, plot_design_indices, plot_pareto, plot_size_curves, plot_spread,
                          plot_study, plot_study_distributions, plot_study_typical, plot_sweep)


def _line(ax, label):
    found = [ln for ln in ax.get_lines() if ln.get_label() == label]
    assert len(found) == 1, f"expected one line labelled {label!r}, got {[l.get_label() for l in ax.get_lines()]}"
    return found[0]


def _is_png(fig):
    return figure_png(fig, dpi=40)[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def size3(p3):
    return select_size(p3, n_sets=3, rng=1)


def test_size_curves_show_the_curves_and_marks(size3):
    fig = plot_size_curves(size3, title="3-DOF")
    assert isinstance(fig, Figure)
    ax1, ax3 = fig.get_axes()
    x, y = _line(ax1, "O1 mean").get_data()
    np.testing.assert_array_equal(x, size3.sizes)
    np.testing.assert_array_equal(y, size3.o1_mean)
    np.testing.assert_array_equal(_line(ax3, "O3 mean").get_ydata(), size3.o3_mean)
    # every set's value is shown too
    every = [ln for ln in ax1.get_lines() if ln.get_label().startswith("O1 of each set")][0]
    np.testing.assert_array_equal(np.sort(every.get_ydata()), np.sort(size3.o1.ravel()))
    # n: a vertical line on both axes; O1s: a horizontal line on the O1 axes
    for ax in (ax1, ax3):
        assert np.all(np.asarray(_line(ax, "n").get_xdata(), float) == size3.n)
    assert np.all(np.asarray(_line(ax1, "O1_min").get_ydata(), float) == size3.o1_min)
    assert f"n = {size3.n}" in ax1.get_title() and f"{size3.o1_min:.4f}" in ax1.get_title()
    assert _is_png(fig)


def test_size_curves_from_the_json_dict_and_overrides(size3):
    fig = plot_size_curves(size3.to_dict(), n=10, o1_min=0.934)
    ax1, _ = fig.get_axes()
    np.testing.assert_allclose(_line(ax1, "O1 mean").get_ydata(), size3.o1_mean)
    assert np.all(np.asarray(_line(ax1, "n").get_xdata(), float) == 10)
    assert np.all(np.asarray(_line(ax1, "O1_min").get_ydata(), float) == 0.934)


def test_spread_shows_sorted_sets_and_v_p(p3):
    spread = size_spread(p3, (5, 10), n_sets=8, rng=0)
    fig = plot_spread(spread)
    axes = fig.get_axes()
    top = [ax for ax in axes if ax.get_title().startswith("n = ")]
    assert len(top) == 2
    for ax, h in zip(top, (5, 10)):
        o1 = _line(ax, "O1").get_ydata()
        np.testing.assert_array_equal(o1, spread[h]["O1"])
        assert np.all(np.diff(o1) >= 0)  # sorted by O1
        # V_P in the title is eq. 33 of the plotted samples
        vp1 = (o1.max() - o1.min()) / o1.min() * 100
        o3 = np.asarray(spread[h]["O3"])
        vp3 = (o3.max() - o3.min()) / o3.min() * 100
        assert f"V_P(O1) = {vp1:.1f} %" in ax.get_title() and f"V_P(O3) = {vp3:.1f} %" in ax.get_title()
    twins = [ax for ax in axes if any(ln.get_label() == "O3" for ln in ax.get_lines())]
    np.testing.assert_array_equal(_line(twins[0], "O3").get_ydata(), spread[5]["O3"])
    scatter = [ax for ax in axes if ax.get_title().startswith("same sets")]
    x, y = _line(scatter[1], "sets").get_data()
    np.testing.assert_array_equal(x, spread[10]["O1"])
    np.testing.assert_array_equal(y, spread[10]["O3"])
    r = np.corrcoef(spread[10]["O1"], spread[10]["O3"])[0, 1]
    assert f"r = {r:.2f}" in scatter[1].get_title()


def test_design_indices_bars_and_reference():
    designs = {"proposed": {"indices": {"O1": 0.934, "O3": 1.06}}, "detmax-o1": {"O1": 0.958, "O3": 0.85},
               "random": (0.85, 0.66)}
    paper = {"proposed": {"O1": 0.9389, "O3": 1.0827}, "random": {"O1": 0.7270, "O3": 0.4051}}
    fig = plot_design_indices(designs, reference=paper)
    ax1, ax3 = fig.get_axes()
    for ax, key, expected in ((ax1, "O1", [0.934, 0.958, 0.85]), (ax3, "O3", [1.06, 0.85, 0.66])):
        assert ax.get_title() == key
        np.testing.assert_allclose([b.get_height() for b in ax.patches], expected)
        assert [t.get_text() for t in ax.get_xticklabels()] == list(designs)
        ref = _line(ax, "reference")
        np.testing.assert_allclose(ref.get_xdata(), [0, 2])  # over the proposed and random bars
        np.testing.assert_allclose(ref.get_ydata(), [paper["proposed"][key], paper["random"][key]])
    assert _is_png(fig)


def test_pareto_front_and_design_marks():
    front = [{"O1": 0.96, "O3": 0.85}, {"O1": 0.93, "O3": 1.08}, {"O1": 0.945, "O3": 1.0}]
    fig = plot_pareto(front, designs={"proposed": (0.934, 1.06), "table 5": {"O1": 0.909, "O3": 1.0827}},
                      o1_min=0.934)
    (ax,) = fig.get_axes()
    x, y = _line(ax, "Pareto front").get_data()
    np.testing.assert_array_equal(x, [0.93, 0.945, 0.96])  # sorted by O1
    np.testing.assert_array_equal(y, [1.08, 1.0, 0.85])
    assert tuple(_line(ax, "table 5").get_xydata()[0]) == (0.909, 1.0827)
    assert tuple(_line(ax, "proposed").get_xydata()[0]) == (0.934, 1.06)
    assert np.all(np.asarray(_line(ax, "O1_min").get_xdata(), float) == 0.934)


@pytest.fixture(scope="module")
def study3(p3):
    q = p3.candidates()[[3, 400, 900, 1300, 1700, 100, 1000, 1555]]
    return oc.simulate_study(p3, {"a": q[:5], "b": q}, runs=4, rng=0)


def test_study_figures_show_the_runs(study3):
    a, b = study3.designs
    fig = plot_study_typical(study3)
    ax_d, ax_p = fig.get_axes()
    np.testing.assert_array_equal(_line(ax_d, "a").get_ydata(), a.typical_delta)
    np.testing.assert_array_equal(_line(ax_d, "b").get_xdata(), np.arange(1, b.typical_delta.size + 1))
    heights = [bar.get_height() for bar in ax_p.patches]
    np.testing.assert_allclose(heights, np.concatenate([a.typical_p, b.typical_p]))
    assert [t.get_text() for t in ax_p.get_xticklabels()] == list(study3.parameters)

    fig = plot_study_distributions(study3)
    axes = fig.get_axes()
    assert len(axes) == 4
    for ax, key in zip(axes, ["delta_mean", "delta_var", "p_mean", "p_var"]):
        # a box plot's median line sits at the median of the runs
        medians = [ln for ln in ax.get_lines() if len(ln.get_ydata()) == 2 and ln.get_ydata()[0] == ln.get_ydata()[1]]
        for d in (a, b):
            assert any(np.isclose(ln.get_ydata()[0], np.median(getattr(d, key))) for ln in medians), key
    assert _is_png(fig)
    assert len(plot_study(study3).get_axes()) == 6


def test_sweep_figure_shows_the_summaries(p3):
    sweep = oc.size_sweep(p3, [3, 6], runs=3, rng=0)
    fig = plot_sweep(sweep)
    ax_d, ax_p = fig.get_axes()
    np.testing.assert_array_equal(_line(ax_d, "median").get_xdata(), [3, 6])
    np.testing.assert_allclose(_line(ax_d, "median").get_ydata(),
                               [s.summary()["delta_mean"]["median"] for s in sweep.studies])
    np.testing.assert_allclose(_line(ax_p, "mean").get_ydata(), [s.summary()["p_mean"]["mean"] for s in sweep.studies])
    assert ax_d.get_yscale() == "log"


def test_figures_show_themselves_in_jupyter():
    """IPython displays an object with _repr_png_; no pyplot backend is needed."""
    from optcal.plots import OptcalFigure

    fig = plot_pareto([{"O1": 0.9, "O3": 1.0}, {"O1": 0.95, "O3": 0.8}])
    assert isinstance(fig, OptcalFigure) and isinstance(fig, Figure)
    assert fig._repr_png_()[:8] == b"\x89PNG\r\n\x1a\n"
