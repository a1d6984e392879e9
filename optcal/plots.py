"""Figures (matplotlib, no display needed). Each function takes results and returns a Figure.

Nothing here shows a window: figures are built on ``matplotlib.figure.Figure`` directly, so they work
under any backend and in worker processes; save them with ``fig.savefig(path)``.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

__all__ = ["plot_design_robot", "save_figure"]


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
    """
    q = problem.check_configurations(np.atleast_2d(q))
    model = problem.model
    p = model.nominal if p is None else np.asarray(p, dtype=float)
    origins = [np.array(model.origins(qi, p)) for qi in q]
    reach = max(float(np.abs(np.concatenate([o.ravel() for o in origins])).max()), 1e-3)
    n = len(q)
    cols = min(columns, n)
    rows = -(-n // cols)
    fig = Figure(figsize=(2.6 * cols, 2.6 * rows + 0.4), layout="constrained")
    for k, (qi, P) in enumerate(zip(q, origins)):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        ax.plot(P[0], P[1], P[2], "-o", color="tab:blue", lw=2, ms=3)
        ax.plot([P[0, -1]], [P[1, -1]], [P[2, -1]], "s", color="tab:red", ms=5)
        T = np.array(model.fk(qi, p))
        for axis, colour in zip(range(3), ("r", "g", "b")):  # the end-effector frame
            end = T[:3, 3] + 0.25 * reach * T[:3, axis]
            ax.plot([T[0, 3], end[0]], [T[1, 3], end[1]], [T[2, 3], end[2]], color=colour, lw=1)
        ax.set_xlim(-reach, reach)
        ax.set_ylim(-reach, reach)
        ax.set_zlim(-reach, reach)
        ax.set_box_aspect((1, 1, 1))
        ax.tick_params(labelsize=5)
        ax.set_title(f"{k + 1}: (" + ", ".join(f"{v:.0f}" for v in np.degrees(qi)) + ")°", fontsize=7)
    fig.suptitle(title or f"{problem.name}: {n} measurement configurations", fontsize=10)
    return fig


def save_figure(fig, path):
    """Save a figure atomically (a failed save never leaves a partial image)."""
    import io as _io

    from .io import atomic_write_bytes

    buf = _io.BytesIO()
    suffix = str(path).rsplit(".", 1)[-1].lower() if "." in str(path) else "png"
    fig.savefig(buf, format=suffix, dpi=120)
    atomic_write_bytes(path, buf.getvalue())
