"""The full jaxquad benchmark: `jaxquad.batch_rollout` against its peers in one run.

    python benchmarks/bench.py --quick
    python benchmarks/bench.py --grad --devices 2 --json benchmarks/results.json \
        --plot docs/throughput.png

Times jaxquad.batch_rollout (jit with jaxquad.COMPILER_OPTIONS, final state only; compiled
apart, then the median of --repeats runs; the process runs with jaxquad.XLA_FLAGS added to
XLA_FLAGS unless JAXQUAD_XLA_FLAGS=0, as do the baselines) on the seed004 quadcopter against
the batch size N, with compile time and memory per vehicle, and the baselines in the same run
(benchmarks/peers.py): a hand-written batch-last RK4 in NumPy and in JAX, scipy solve_ivp per
vehicle, and, when installed (pip install 'jaxquad[bench]'), crazyflow 0.4.0 and RotorPy 3.0.0.
Prints a table; --json and --plot write the results. benchmarks/RESULTS.md has the numbers of
full runs and the commands that reproduce them. `jaxquad bench` times jaxquad alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

from harness import QUICK, BenchOptions, run_bench
from peers import BASELINES
from report import format_table, plot_throughput

from jaxquad import Terms

TERM_NAMES = tuple(f.name for f in dataclasses.fields(Terms) if f.name != "ground_effect")


def _whole(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _names(known: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        if text.strip() in ("all", "none"):
            return known if text.strip() == "all" else ()
        names = tuple(dict.fromkeys(p.strip() for p in text.split(",") if p.strip()))
        for name in names:
            if name not in known:
                raise argparse.ArgumentTypeError(
                    f"unknown name {name!r} (choose from {', '.join(known)}, all or none)"
                )
        return names

    return parse


def _sizes(text: str) -> list[int]:
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"expected batch sizes, got {text!r}")
    return [_whole(p) for p in parts]


def _parser() -> argparse.ArgumentParser:
    d = BenchOptions()
    parser = argparse.ArgumentParser(
        prog="benchmarks/bench.py",
        description=__doc__.split("\n\n")[2].replace("\n", " "),
    )
    add = parser.add_argument
    sizes = ",".join(map(str, d.n))
    add("--n", metavar="N", nargs="+", type=_sizes, help=f"batch sizes (default {sizes})")
    add("--steps", metavar="T", type=_whole, help=f"steps per rollout (default {d.steps})")
    add("--dt", metavar="S", type=_positive, help=f"step, s (default {d.dt:g})")
    add(
        "--repeats",
        metavar="K",
        type=_whole,
        help=f"timed runs per measurement, the median is reported (default {d.repeats}; the "
        "slow baselines run at most 3; crazyflow's gradient is timed in turn with jaxquad's, "
        "K runs each)",
    )
    add("--method", choices=["rk4", "euler", "all"], help="integrator (default all)")
    add("--dtype", choices=["float32", "float64", "all"], help="precision (default all)")
    add(
        "--baselines",
        metavar="LIST",
        type=_names(BASELINES),
        help=f"comma-separated from {','.join(BASELINES)}, or all (default) or none; "
        "baselines that are not installed are skipped with a note",
    )
    add(
        "--terms",
        metavar="LIST",
        type=_names(TERM_NAMES),
        help="optional force terms switched on for the seed004 vehicle, comma-separated from "
        f"{','.join(TERM_NAMES)}, or all or none (default motor_lag)",
    )
    add(
        "--devices",
        metavar="D",
        type=_whole,
        help="also time D CPU devices against 1 (a child process with "
        "XLA_FLAGS=--xla_force_host_platform_device_count=D; first method and dtype, "
        "N >= 1000); default 1: no sharded run",
    )
    add("--grad", action="store_true", help="also time value_and_grad of a rollout loss")
    add("--grad-n", metavar="N", type=_whole, help=f"gradient vehicles (default {d.grad_n})")
    add("--grad-steps", metavar="T", type=_whole, help=f"gradient steps (default {d.grad_steps})")
    add("--json", metavar="FILE", type=Path, help="write the results as JSON")
    add("--plot", metavar="FILE.png", type=Path, help="plot throughput against N (log-log)")
    add(
        "--quick",
        action="store_true",
        help="a tiny configuration that runs in seconds (N 2 and 8, 20 steps, RK4 float32, one "
        "compile, NumPy baseline); options given as well override it",
    )
    return parser


def options(argv: list[str]) -> tuple[BenchOptions, argparse.Namespace]:
    """The options of the command line `argv`; exits with status 2 on a bad one."""
    parser = _parser()
    args = parser.parse_args(argv)
    changes = {}
    if args.n is not None:
        changes["n"] = tuple(dict.fromkeys(n for group in args.n for n in group))
    for name in ("steps", "dt", "repeats", "baselines", "terms", "devices", "grad_n"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.grad_steps is not None:
        changes["grad_steps"] = args.grad_steps
    if args.method is not None:
        changes["methods"] = ("rk4", "euler") if args.method == "all" else (args.method,)
    if args.dtype is not None:
        changes["dtypes"] = ("float32", "float64") if args.dtype == "all" else (args.dtype,)
    if args.grad:
        changes["grad"] = True
    if (args.grad_n is not None or args.grad_steps is not None) and not args.grad:
        parser.error("--grad-n/--grad-steps: only with --grad")
    for option, path, suffix in (("--json", args.json, ".json"), ("--plot", args.plot, ".png")):
        if path is not None and path.suffix.lower() != suffix:
            parser.error(f"{option} {path}: file must end in {suffix}")
        if path is not None and not path.parent.is_dir():
            parser.error(f"{option} {path}: no such directory {str(path.parent)!r}")
    return dataclasses.replace(QUICK if args.quick else BenchOptions(), **changes), args


def main(argv: list[str] | None = None) -> int:
    opts, args = options(sys.argv[1:] if argv is None else argv)
    if args.plot is not None:
        import matplotlib  # noqa: F401  (refuse now, not after the run, when it is missing)
    results = run_bench(opts)
    print(format_table(results))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    if args.plot is not None:
        plot_throughput(results, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
