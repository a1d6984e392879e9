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
