"""The [tune] table of a study: what to tune, the objective's weights, the batch and the
optimiser, every key validated with the file and key named."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from jaxquad.errors import UserError

OPTIMIZERS = ("adam", "lbfgs")
BASELINES = ("none", "random", "cma")
WEIGHTS = {"position": 10.0, "tilt": 0.1, "effort": 0.001}

_KEYS = (
    "parameters",
    "bounds",
    "weights",
    "envelope",
    "batch",
    "iterations",
    "optimizer",
    "learning_rate",
    "stochastic",
    "duration",
    "seed",
    "eval_n",
    "baseline",
    "population",
)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """How `jaxquad.tune` tunes a study's controller (the study file's [tune] table).

    Attributes:
      parameters: gain names to tune (default: every gain of the controller,
        `jaxquad.control.GAINS`); each axis of a gain is tuned on its own, in log space.
      bounds: name -> (low, high) for every axis of that gain (default: a tenth to ten times
        each axis's starting value).
      weights: the objective's weights ``position`` (1/m^2 s), ``tilt`` (1/s) and ``effort``
        (1/s): per vehicle, the time integral of position * e^2 (e the distance from the
        reference, softened beyond `envelope`), tilt * (1 - cos tilt) and effort * the mean
        over rotors of ((w - w_hover) / w_hover)^2.
      envelope: m, beyond it the position term grows as log(e^2) instead of e^2, so that a
        vehicle that leaves the envelope keeps a finite, bounded pull on the gradient.
      batch: vehicles per iteration.  iterations: optimiser iterations.
      optimizer: "adam" (cosine-decayed learning rate) or "lbfgs" (optax's L-BFGS directions
        with a fixed step).  learning_rate: step in log-gain units.
      stochastic: each iteration draws a fresh batch (else every iteration flies the same).
      duration: s of flight per tuning vehicle (default: the study's, at most 3 s).
      seed: seed of the tuning batches (default: the study's seed + 1, so that the held-out
        evaluation, the study's own vehicles, is another draw).
      eval_n: vehicles of the held-out evaluation (default: the study's n).
      baseline: "none", "random" (random search) or "cma" (CMA-ES, the `cma` package): a
        gradient-free optimiser of the same objective on the same vehicle-steps.
      population: candidates per generation of the baseline.
    """

    parameters: tuple[str, ...] = ()
    bounds: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    weights: Mapping[str, float] = dataclasses.field(default_factory=lambda: dict(WEIGHTS))
    envelope: float = 1.0
    batch: int = 256
    iterations: int = 30
    optimizer: str = "adam"
    learning_rate: float = 0.1
    stochastic: bool = False
    duration: float | None = None
    seed: int | None = None
    eval_n: int | None = None
    baseline: str = "none"
    population: int = 6


def _at(source: str | None, key: str) -> str:
    return f"{source}: key 'tune.{key}'" if source else f"tune key '{key}'"


def _positive_number(value: Any, key: str, source: str | None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{_at(source, key)}: expected a number, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise UserError(f"{_at(source, key)}: must be positive and finite, got {value!r}")
    return float(value)


def _positive_integer(value: Any, key: str, source: str | None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"{_at(source, key)}: expected a whole number, got {value!r}")
    if value <= 0:
        raise UserError(f"{_at(source, key)}: must be positive, got {value}")
    return value


def tune_config(
    values: Mapping[str, Any], controller: str, source: str | None = None
) -> TuneConfig:
    """Validate a [tune] table for a study of `controller`."""
    from jaxquad.control import GAINS

    if not isinstance(values, Mapping):
        raise UserError(f"{source or 'tune'}: [tune] must be a table")
    for key in values:
        if key not in _KEYS:
            raise UserError(f"{_at(source, key)}: unknown key (known: {', '.join(_KEYS)})")
    known = GAINS[controller]
    if not known:
        raise UserError(
            f"{source or 'study'}: controller {controller} has no gains to tune (its gain "
            "follows from its weights; tune se3, cascaded or pd)"
        )
    names = values.get("parameters", list(known))
    if isinstance(names, str) or not isinstance(names, (list, tuple)) or not names:
        raise UserError(f"{_at(source, 'parameters')}: expected a list of gain names")
    for name in names:
        if name not in known:
            raise UserError(
                f"{_at(source, 'parameters')}: {name!r} is not a gain of {controller} "
                f"(its gains: {', '.join(known)})"
            )
    if len(set(names)) != len(names):
        raise UserError(f"{_at(source, 'parameters')}: a gain is named twice")
    bounds_in = values.get("bounds", {})
    if not isinstance(bounds_in, Mapping):
        raise UserError(f"{_at(source, 'bounds')}: expected a table of [low, high]")
    bounds = {}
    for name, pair in bounds_in.items():
        key = f"bounds.{name}"
        if name not in names:
            raise UserError(f"{_at(source, key)}: not a tuned gain (tuned: {', '.join(names)})")
        ok = isinstance(pair, (list, tuple)) and len(pair) == 2
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pair)
        if not ok or not all(math.isfinite(v) for v in pair):
            raise UserError(f"{_at(source, key)}: expected [low, high] numbers, got {pair!r}")
        low, high = float(pair[0]), float(pair[1])
        if not 0 < low < high:
            raise UserError(f"{_at(source, key)}: need 0 < low < high, got [{low:g}, {high:g}]")
        bounds[name] = (low, high)
    weights_in = values.get("weights", {})
    if not isinstance(weights_in, Mapping):
        raise UserError(f"{_at(source, 'weights')}: expected a table")
    weights = dict(WEIGHTS)
    for name, w in weights_in.items():
        key = f"weights.{name}"
        if name not in WEIGHTS:
            raise UserError(f"{_at(source, key)}: unknown weight (known: {', '.join(WEIGHTS)})")
        if isinstance(w, bool) or not isinstance(w, (int, float)):
            raise UserError(f"{_at(source, key)}: expected a number, got {w!r}")
        if not math.isfinite(w) or w < 0:
            raise UserError(f"{_at(source, key)}: must be non-negative and finite, got {w!r}")
        weights[name] = float(w)
    if not any(weights.values()):
        raise UserError(f"{_at(source, 'weights')}: every weight is zero")
    optimizer = values.get("optimizer", "adam")
    if optimizer not in OPTIMIZERS:
        raise UserError(f"{_at(source, 'optimizer')}: expected one of {', '.join(OPTIMIZERS)}")
    baseline = values.get("baseline", "none")
    if baseline not in BASELINES:
        raise UserError(f"{_at(source, 'baseline')}: expected one of {', '.join(BASELINES)}")
    stochastic = values.get("stochastic", False)
    if not isinstance(stochastic, bool):
        raise UserError(f"{_at(source, 'stochastic')}: expected true or false")
    seed = values.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise UserError(f"{_at(source, 'seed')}: expected a non-negative whole number")
    duration = values.get("duration")
    return TuneConfig(
        parameters=tuple(names),
        bounds=bounds,
        weights=weights,
        envelope=_positive_number(values.get("envelope", 1.0), "envelope", source),
        batch=_positive_integer(values.get("batch", 256), "batch", source),
        iterations=_positive_integer(values.get("iterations", 30), "iterations", source),
        optimizer=optimizer,
        learning_rate=_positive_number(values.get("learning_rate", 0.1), "learning_rate", source),
        stochastic=stochastic,
        duration=None if duration is None else _positive_number(duration, "duration", source),
        seed=seed,
        eval_n=None
        if values.get("eval_n") is None
        else _positive_integer(values["eval_n"], "eval_n", source),
        baseline=baseline,
        population=_positive_integer(values.get("population", 6), "population", source),
    )


def read_tune_table(path: str | Path) -> dict[str, Any]:
    """The [tune] table of a study file ({} without one)."""
    from jaxquad.sweep.study import read_toml

    path = Path(path)
    table = read_toml(path).get("tune", {})
    if not isinstance(table, Mapping):
        raise UserError(f"{path}: key 'tune': expected a table")
    return dict(table)


def check_bounds(config: TuneConfig, start: dict[str, np.ndarray], source: str | None) -> dict:
    """Each tuned gain's (low, high) arrays; refuses bounds that exclude the start."""
    out = {}
    for name in config.parameters:
        x = np.asarray(start[name], np.float64).reshape(-1)
        if np.any(x <= 0):
            raise UserError(
                f"{_at(source, 'parameters')}: {name} starts at {x.tolist()}; a tuned gain "
                "must start positive (it is tuned in log space)"
            )
        if name in config.bounds:
            low, high = config.bounds[name]
            if np.any(x < low) or np.any(x > high):
                raise UserError(
                    f"{_at(source, 'bounds.' + name)}: [{low:g}, {high:g}] excludes the start "
                    f"{name} = {np.array2string(x, precision=4, separator=', ')}"
                )
            out[name] = (np.full_like(x, low), np.full_like(x, high))
        else:
            out[name] = (x / 10.0, x * 10.0)
    return out
