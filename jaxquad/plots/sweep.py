"""The sweep's plots: the altitude fan chart and the metrics against the drawn parameters."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from jaxquad.sweep.study import Study


def plot_sweep(
    study: Study, results: Mapping[str, np.ndarray], summary: Mapping[str, Any], out: Path
) -> list[Path]:
    """Histograms of the metrics, a fan chart of altitude against time, and each metric
    against its driver; PNGs in `out`. Returns the paths written."""
    from jaxquad.plots import _pyplot
    from jaxquad.sweep.engine import trace_times  # here: jaxquad.sweep imports this module
    from jaxquad.sweep.study import _FAN, METRICS

    plt = _pyplot()
    written = []
    n = len(results["index"])
    title = (
        f"{n} vehicles, seed {study.seed}: recovered {100 * summary['recovered']['fraction']:.1f} %"
        f", diverged {100 * summary['diverged']['fraction']:.1f} %"
    )

    fig, axes = plt.subplots(2, 3, figsize=(13, 7), layout="constrained")
    for ax, (name, unit) in zip(axes.flat, METRICS.items(), strict=False):
        x = np.asarray(results[name], float)
        x = x[np.isfinite(x)]
        ax.hist(x, bins=60, color="tab:blue") if len(x) else None
        ax.set_xlabel(f"{name.replace('_', ' ')} [{unit}]")
        ax.set_ylabel("vehicles")
        if name in ("altitude_lost", "saturation_time", "final_error"):
            ax.set_yscale("log")  # heavy tails
    ax = axes.flat[-1]
    counts = [
        int(np.sum(results["recovered"])),
        int(np.sum(~results["recovered"] & ~results["diverged"])),
        int(np.sum(results["diverged"])),
    ]
    ax.bar(
        ["recovered", "not settled", "diverged"],
        counts,
        color=["tab:green", "tab:orange", "tab:red"],
    )
    ax.set_ylabel("vehicles")
    fig.suptitle(title)
    written.append(out / "histograms.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    if "altitude" in results:
        t = trace_times(study)
        z = results["altitude"]  # (n, S), possibly memory-mapped
        keep = np.flatnonzero(~results["diverged"])
        fig, ax = plt.subplots(figsize=(9, 5), layout="constrained")
        if len(keep):
            q = np.concatenate(
                [
                    np.percentile(np.asarray(z[keep, a : a + 16], float), _FAN, axis=0)
                    for a in range(0, z.shape[1], 16)
                ],
                axis=1,
            )
            ax.fill_between(t, q[0], q[6], color="tab:blue", alpha=0.15, label="1-99 %")
            ax.fill_between(t, q[1], q[5], color="tab:blue", alpha=0.25, label="5-95 %")
            ax.fill_between(t, q[2], q[4], color="tab:blue", alpha=0.45, label="25-75 %")
            ax.plot(t, q[3], color="tab:blue", label="median")
            lost = np.nan_to_num(results["altitude_lost"][keep], nan=-np.inf)
            worst = keep[np.argsort(-lost, kind="stable")[:5]]
            for i, k in enumerate(worst):
                ax.plot(t, z[k], color="tab:red", lw=0.8, label="lowest 5" if i == 0 else None)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("altitude above the hover point [m]")
        ax.legend(loc="lower right")
        ax.set_title(f"altitude of the vehicles that did not diverge ({len(keep)})")
        written.append(out / "altitude.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)

    drivers = summary["drivers"]
    names = [m for m in METRICS if m in drivers]
    if names:
        cols = min(3, len(names))
        rows = -(-len(names) // cols)
        fig, axes = plt.subplots(
            rows, cols, figsize=(4.5 * cols, 3.8 * rows), layout="constrained", squeeze=False
        )
        for ax in axes.flat[len(names) :]:
            ax.set_visible(False)
        rng = np.random.default_rng(0)
        for ax, name in zip(axes.flat, names, strict=False):
            key = drivers[name]["driver"]
            y = np.asarray(results[name], float)
            x = np.asarray(results[key], float)
            ok = np.isfinite(y)
            x, y = x[ok], y[ok]
            show = rng.permutation(len(x))[:5000]
            ax.scatter(x[show], y[show], s=3, alpha=0.3, color="tab:blue")
            edges = np.quantile(x, np.linspace(0, 1, 21))
            which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 19)
            mid = [np.median(x[which == b]) for b in range(20) if np.any(which == b)]
            med = [np.median(y[which == b]) for b in range(20) if np.any(which == b)]
            ax.plot(mid, med, color="tab:red", label="binned median")
            ax.set_xlabel(key)
            ax.set_ylabel(f"{name.replace('_', ' ')} [{METRICS[name]}]")
            ax.set_title(f"spearman {drivers[name]['spearman'][key]:+.2f}")
            ax.legend(loc="best")
        written.append(out / "drivers.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written
