"""The plots of `jaxquad tune`: the objective against simulated vehicle-steps for each
optimiser, and the held-out metrics before and after."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def plot_loss(history: Sequence[Mapping[str, Any]], path: Path) -> None:
    """The tuning objective (on the tuning batches) against simulated vehicle-steps: each
    iteration of the gradient method, and the best so far of the baseline."""
    from jaxquad.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    for method in dict.fromkeys(row["method"] for row in history):
        rows = [r for r in history if r["method"] == method]
        x = np.array([r["vehicle_steps"] for r in rows], float)
        y = np.array([r["objective"] for r in rows], float)
        label = "gradient (Adam/L-BFGS)" if method == "gradient" else f"{method} (best so far)"
        ax.plot(x, y if method == "gradient" else np.minimum.accumulate(y), label=label)
    ax.set_xlabel("simulated vehicle-steps")
    ax.set_ylabel("objective (tuning batch)")
    ax.set_yscale("log")
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_histograms(before: Mapping[str, Any], after: Mapping[str, Any], path: Path) -> None:
    """Held-out settle time and integrated position error before and after tuning."""
    from jaxquad.plots import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for ax, (key, label) in zip(
        axes,
        (("settle_time", "settle time [s]"), ("position_error_integral", "integral |e| dt [m s]")),
        strict=True,
    ):
        values = [np.asarray(d[key], float) for d in (before, after)]
        values = [v[np.isfinite(v)] for v in values]
        both = np.concatenate(values) if any(len(v) for v in values) else np.zeros(1)
        bins = np.linspace(both.min(), np.percentile(both, 99.5), 60)
        for v, name, color in zip(
            values, ("default gains", "tuned"), ("tab:gray", "tab:blue"), strict=True
        ):
            mean = f"mean {np.mean(v):.3g}" if len(v) else "none"
            ax.hist(v, bins=bins, alpha=0.6, color=color, label=f"{name} ({mean})")
        ax.set_xlabel(label)
        ax.set_ylabel("vehicles")
        ax.legend()
    fig.suptitle("held-out vehicles")
    fig.savefig(path, dpi=110)
    plt.close(fig)
