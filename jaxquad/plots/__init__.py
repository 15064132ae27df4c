"""Plots of trajectories (matplotlib, an optional dependency: ``pip install jaxquad[plot]``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxquad.errors import UserError

__all__ = ["plot_trajectory", "require_matplotlib"]


class _Figures:
    """pyplot's `figure`, `subplots` and `close` without pyplot's global state: jaxquad's
    figures are written to files, so they neither switch a user's backend nor show up in a
    notebook."""

    def __init__(self, figure_class):
        self._figure = figure_class

    def figure(self, **kwargs):
        return self._figure(**kwargs)

    def subplots(self, nrows=1, ncols=1, *, figsize=None, layout=None, **kwargs):
        fig = self._figure(figsize=figsize, layout=layout)
        return fig, fig.subplots(nrows, ncols, **kwargs)

    def close(self, fig) -> None:
        """Nothing to release: the figure belongs to no pyplot figure manager."""


def require_matplotlib(what: str) -> None:
    """Refuse now, before any work, when matplotlib (the `plot` extra) is missing: `what`
    names the option that needs it."""
    _pyplot(what)


def _pyplot(what: str = "--plot") -> _Figures:
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise UserError(f"{what} needs matplotlib: pip install 'jaxquad[plot]'") from None
    return _Figures(Figure)


def plot_trajectory(
    table: np.ndarray, columns: list[str], path: str | Path, title: str = ""
) -> None:
    """States against time and the 3D path, from a trajectory table, written to a PNG."""
    plt = _pyplot()
    col = {name: table[:, i] for i, name in enumerate(columns)}
    t = col["t"]
    rotors = [c for c in columns if c.startswith("w") and c[1:].isdigit()]
    fig = plt.figure(figsize=(13, 8), layout="constrained")
    grid = fig.add_gridspec(3, 3)
    panels = [
        ("position [m]", ["x", "y", "z"], 1.0),
        ("velocity [m/s]", ["vx", "vy", "vz"], 1.0),
        ("roll, pitch, yaw [deg]", ["roll", "pitch", "yaw"], 180.0 / np.pi),
        ("body rates [rad/s]", ["p", "q", "r"], 1.0),
        ("rotor speed [rad/s]", rotors, 1.0),
    ]
    for i, (label, names, scale) in enumerate(panels):
        ax = fig.add_subplot(grid[i % 3, i // 3])
        for name in names:
            ax.plot(t, col[name] * scale, label=name)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small", ncol=2 if len(names) > 4 else 1)
    ax3 = fig.add_subplot(grid[:, 2], projection="3d")
    ax3.plot(col["x"], col["y"], col["z"], color="C0")
    ax3.scatter([col["x"][0]], [col["y"][0]], [col["z"][0]], color="C2", label="start")
    ax3.scatter([col["x"][-1]], [col["y"][-1]], [col["z"][-1]], color="C3", label="end")
    span = max(np.ptp(col["x"]), np.ptp(col["y"]), np.ptp(col["z"]), 1e-3)
    for setter, name in ((ax3.set_xlim, "x"), (ax3.set_ylim, "y"), (ax3.set_zlim, "z")):
        mid = 0.5 * (col[name].max() + col[name].min())
        setter(mid - 0.6 * span, mid + 0.6 * span)
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.set_title("path (world frame, z up)")
    ax3.legend(loc="upper left")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
