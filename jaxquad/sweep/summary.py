"""The summary of a sweep: rates, percentiles of each metric and the rank correlations of the
metrics with the drawn parameters."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from jaxquad.sweep.engine import reported
from jaxquad.sweep.study import _PERCENTILES, METRICS, Study, study_to_toml

Array = jax.Array


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of x (1-based), ties given their average rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return (sums / counts)[inverse]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation of x and y (NaN if either is constant)."""
    rx, ry = _ranks(np.asarray(x, float)), _ranks(np.asarray(y, float))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float(np.sum(rx * rx) * np.sum(ry * ry)))
    return float(np.sum(rx * ry) / den) if den > 0 else math.nan


def _canonical(study: Study) -> dict[str, Any]:
    """The study as the tables of its TOML file (the same for a study and its reload)."""
    return tomllib.loads(study_to_toml(study))


def _json_safe(value: Any) -> Any:
    """Non-finite floats as the strings "inf", "-inf", "nan" (JSON has no such numbers)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def _g(x: float) -> float | None:
    """A float for JSON: 6 significant digits, None for NaN."""
    return None if not math.isfinite(x) else float(f"{x:.6g}")


def summarize(study: Study, results: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The summary of a sweep's per-vehicle results (what ``summary.json`` holds).

    ``n``, ``seed``, the ``study`` (flat field values), counts and fractions of recovered and
    diverged vehicles, for each metric its count of valid vehicles, mean, max and
    percentiles (settle time over recovered vehicles, the others over vehicles that did not
    diverge), and for each metric the sampled quantity with the largest rank correlation
    (its ``driver``, with every candidate's Spearman coefficient).
    """
    n = len(results["index"])
    summary: dict[str, Any] = {"n": n, "seed": study.seed, "study": _json_safe(_canonical(study))}
    for key in ("recovered", "diverged"):
        count = int(np.sum(results[key]))
        summary[key] = {"count": count, "fraction": _g(count / n)}
    metrics: dict[str, Any] = {}
    drivers: dict[str, Any] = {}
    for name, unit in METRICS.items():
        x = np.asarray(results[name], np.float64)
        valid = np.isfinite(x)
        entry: dict[str, Any] = {"unit": unit, "count": int(valid.sum())}
        if valid.any():
            v = x[valid]
            entry["mean"] = _g(float(np.mean(v)))
            for q, value in zip(_PERCENTILES, np.percentile(v, _PERCENTILES), strict=True):
                entry[f"p{q}"] = _g(float(value))
            entry["max"] = _g(float(np.max(v)))
        metrics[name] = entry
        if valid.sum() >= 3:
            rho = {k: spearman(results[k][valid], x[valid]) for k in reported(study)}
            rho = {k: r for k, r in rho.items() if math.isfinite(r)}
            if rho:
                best = max(rho, key=lambda k: abs(rho[k]))
                drivers[name] = {
                    "driver": best,
                    "spearman": {k: _g(r) for k, r in sorted(rho.items())},
                }
    summary["metrics"] = metrics
    summary["drivers"] = drivers
    return summary


def summary_table(summary: Mapping[str, Any]) -> str:
    """The summary as a text table (printed at the end of `jaxquad sweep`)."""
    n = summary["n"]
    rec, div = summary["recovered"], summary["diverged"]
    lines = [
        f"{n} vehicles, seed {summary['seed']}: recovered {rec['count']} "
        f"({100 * rec['fraction']:.2f} %), diverged {div['count']} "
        f"({100 * div['fraction']:.2f} %)",
        f"{'metric':<16} {'unit':>4} {'count':>8} {'p5':>10} {'p50':>10} {'p95':>10} "
        f"{'max':>10}  driver (spearman)",
    ]

    def cell(x):
        return f"{x:>10.4g}" if x is not None else f"{'-':>10}"

    for name, entry in summary["metrics"].items():
        row = f"{name:<16} {entry['unit']:>4} {entry['count']:>8}"
        row += " " + " ".join(cell(entry.get(k)) for k in ("p5", "p50", "p95", "max"))
        driver = summary["drivers"].get(name)
        if driver:
            key = driver["driver"]
            row += f"  {key} ({driver['spearman'][key]:+.2f})"
        lines.append(row)
    return "\n".join(lines)
