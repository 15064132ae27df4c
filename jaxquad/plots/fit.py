"""The fit's plot: measured and predicted channels of each log."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from jaxquad import _np_quat
from jaxquad.errors import UserError
from jaxquad.sysid.logs import FlightLog
from jaxquad.sysid.result import FitResult

Array = jax.Array


def plot_fit(result: FitResult, logs: Sequence[FlightLog], path: str | Path) -> None:
    """Measured against predicted states of the first log, and the loss per iteration."""
    from jaxquad.plots import _pyplot

    plt = _pyplot()
    log, pred = logs[0], result.predictions[0]
    t = log.t
    panels = []
    if log.has_pose:
        panels.append(("position [m]", log.pos, pred["pos"], "xyz"))
        deg = 180.0 / np.pi
        e_pred = np.full_like(pred["pos"], np.nan)
        ok = np.all(np.isfinite(pred["quat"]), axis=1)
        e_pred[ok] = _np_quat.to_euler(pred["quat"][ok]) * deg
        euler = ("roll", "pitch", "yaw")
        panels.append(("roll, pitch, yaw [deg]", _np_quat.to_euler(log.quat) * deg, e_pred, euler))
        panels.append(("velocity [m/s]", log.vel, pred["vel"], ("vx", "vy", "vz")))
    panels.append(("body rates [rad/s]", log.omega, pred["omega"], "pqr"))
    if log.accel is not None:
        panels.append(("specific force [m/s^2]", log.accel, pred["accel"], ("ax", "ay", "az")))
    fig, axes = plt.subplots(len(panels) + 1, 1, figsize=(12, 2.6 * (len(panels) + 1)))
    fig.set_layout_engine("constrained")
    for ax, (label, meas, prd, comps) in zip(axes, panels, strict=False):
        for c in range(3):
            color = f"C{c}"
            if meas is not None:
                ax.plot(t, meas[:, c], ".", color=color, ms=1.5, alpha=0.35)
            ax.plot(t, prd[:, c], "-", color=color, lw=1.0, label=f"{comps[c]} predicted")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small", ncol=3)
    axes[len(panels) - 1].set_xlabel("t [s]  (dots: measured; lines: each window simulated)")
    ax = axes[-1]
    losses = np.array([h[1] for h in result.history])
    stages = [h[0] for h in result.history]
    if losses.size:
        idx = np.arange(1, losses.size + 1)
        for stage, color, label in (
            ("adam", "C1", "Adam (measured start states)"),
            ("gauss-newton", "C0", "Gauss-Newton (start states fitted)"),
        ):
            sel = np.array([s == stage for s in stages])
            if sel.any():
                ax.semilogy(idx[sel], losses[sel], "o-", color=color, ms=3, label=label)
        ax.legend(fontsize="small")
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean sq. normalised residual")
    ax.grid(True, alpha=0.3)
    parts = [f"{n} = {v:.5g}" for n, v in result.values.items()]
    fig.suptitle(f"jaxquad identify: {Path(log.source).name}\n" + ", ".join(parts), fontsize=9)
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise UserError(f"--plot {path}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
