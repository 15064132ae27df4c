"""Option types and shared options of the `jaxquad` command line.

Each type is an argparse ``type=`` callable; argparse prefixes its message with the option
("argument --dt: must be a positive number, got 0"), and `jaxquad.cli.main` prints that one
line and exits with status 2.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jaxquad.errors import UserError

__all__ = [
    "number",
    "integer",
    "vector",
    "name_list",
    "add_vehicle_options",
    "load_vehicle",
    "whole_steps",
]


def number(kind: str = "any") -> Callable[[str], float]:
    """A finite float: any, "positive" (> 0) or "nonneg" (>= 0)."""
    if kind not in ("any", "positive", "nonneg"):
        raise ValueError(f"unknown kind {kind!r}")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
        if kind == "positive" and value <= 0:
            raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
        if kind == "nonneg" and value < 0:
            raise argparse.ArgumentTypeError(f"must be a non-negative number, got {text}")
        return value

    return parse


def integer(low: int = 0) -> Callable[[str], int]:
    """A whole number of at least `low`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {text}")
        return value

    return parse


def vector(n: int) -> Callable[[str], tuple[float, ...]]:
    """n finite numbers, comma separated (x,y or x,y,z)."""

    def parse(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) != n:
            raise argparse.ArgumentTypeError(
                f"expected {n} comma-separated numbers ({','.join('xyz'[:n])}), got {text!r}"
            )
        values = []
        for part in parts:
            try:
                value = float(part)
            except ValueError:
                raise argparse.ArgumentTypeError(f"not a number: {part.strip()!r}") from None
            if not math.isfinite(value):
                raise argparse.ArgumentTypeError(f"values must be finite, got {text!r}")
            values.append(value)
        return tuple(values)

    return parse


def name_list(known: tuple[str, ...]) -> Callable[[str], tuple[str, ...]]:
    """Comma-separated names from `known`, or "all", or "none"."""

    def parse(text: str) -> tuple[str, ...]:
        text = text.strip()
        if text == "all":
            return known
        if text == "none":
            return ()
        names = [p.strip() for p in text.split(",") if p.strip()]
        for name in names:
            if name not in known:
                raise argparse.ArgumentTypeError(
                    f"unknown name {name!r} (choose from {', '.join(known)}, all or none)"
                )
        return tuple(dict.fromkeys(names))

    return parse


def motor_map(text: str) -> tuple[int, ...]:
    """--motor-map M1,M2,...: PX4 motor numbers (checked as a permutation by the reader)."""
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated PX4 motor numbers (e.g. 3,1,4,2), got {text!r}"
        ) from None
    return values


def add_vehicle_options(parser: argparse.ArgumentParser) -> None:
    """--preset NAME | --params FILE."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--preset", metavar="NAME", help="preset vehicle (see `jaxquad presets`; default seed004)"
    )
    group.add_argument(
        "--params", metavar="FILE", type=Path, help="vehicle parameter file, TOML or JSON"
    )


def load_vehicle(args: argparse.Namespace, dtype: Any = None):
    """The vehicle of `add_vehicle_options` (default: the seed004 preset)."""
    from jaxquad.multirotor.params import PRESETS, load_params, preset

    if args.params is not None:
        return load_params(args.params, dtype=dtype)
    name = args.preset or "seed004"
    if name not in PRESETS:
        raise UserError(f"--preset {name}: unknown preset (available: {', '.join(PRESETS)})")
    return preset(name, dtype=dtype)


def whole_steps(duration: float, dt: float) -> int:
    """The number of steps of --dt in --duration (which must be a whole number of them)."""
    if dt > duration:
        raise UserError(f"--dt {dt:g}: longer than --duration {duration:g}")
    steps = round(duration / dt)
    if abs(steps * dt - duration) > 1e-9 * duration:
        raise UserError(f"--duration {duration:g}: not a whole number of steps of --dt {dt:g}")
    return steps
