"""`jaxquad bench`: rollout throughput against N, compile time, memory, gradients, devices,
and the baselines, measured in one run (see `jaxquad.bench`)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from jaxquad.cli.options import integer, name_list, number
from jaxquad.errors import UserError

__all__ = ["add_bench_parser"]


def _sizes(text: str) -> list[int]:
    """One or more batch sizes, comma separated (several --n values are joined)."""
    parse = integer(1)
    parts = [p for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"expected batch sizes, got {text!r}")
    return [parse(p.strip()) for p in parts]


def add_bench_parser(sub) -> None:
    """Add the `bench` command to the `jaxquad` subparsers."""
    from jaxquad.bench import BASELINES, TERM_NAMES, BenchOptions

    d = BenchOptions()
    bench = sub.add_parser(
        "bench",
        help="measure rollout throughput against the number of vehicles, with baselines",
        description="Time jaxquad.batch_rollout (jit with jaxquad.COMPILER_OPTIONS, final "
        "state only; compiled apart, then the median of --repeats runs; the process runs with "
        "jaxquad.XLA_FLAGS added to XLA_FLAGS unless JAXQUAD_XLA_FLAGS=0, as do the baselines) "
        "on the seed004 "
        "quadcopter against the batch size N, "
        "with compile time and memory per vehicle, and the baselines in the same run: a "
        "hand-written batch-last RK4 in NumPy and in JAX, scipy solve_ivp per vehicle, and, "
        "when installed (pip install 'jaxquad[bench]'), crazyflow 0.4.0 and RotorPy 3.0.0. "
        "Prints a table; --json and --plot write the results.",
    )
    bench.add_argument(
        "--n",
        metavar="N",
        nargs="+",
        type=_sizes,
        help=f"batch sizes, space or comma separated (default {','.join(map(str, d.n))})",
    )
    bench.add_argument(
        "--steps",
        metavar="T",
        type=integer(1),
        help=f"steps per rollout (default {d.steps})",
    )
    bench.add_argument(
        "--dt", metavar="S", type=number("positive"), help=f"step, s (default {d.dt:g})"
    )
    bench.add_argument(
        "--repeats",
        metavar="K",
        type=integer(1),
        help=f"timed runs per measurement, the median is reported (default {d.repeats}; "
        "the slow baselines run at most 3; crazyflow's gradient is timed in turn with "
        "jaxquad's, K runs each)",
    )
    bench.add_argument("--method", choices=["rk4", "euler", "all"], help="integrator (default all)")
    bench.add_argument(
        "--dtype", choices=["float32", "float64", "all"], help="precision (default all)"
    )
    bench.add_argument(
        "--baselines",
        metavar="LIST",
        type=name_list(BASELINES),
        help=f"comma-separated from {','.join(BASELINES)}, or all (default) or none; "
        "baselines that are not installed are skipped with a note",
    )
    bench.add_argument(
        "--terms",
        metavar="LIST",
        type=name_list(TERM_NAMES),
        help="optional force terms switched on for the seed004 vehicle, comma-separated from "
        f"{','.join(TERM_NAMES)}, or all or none (default motor_lag)",
    )
    bench.add_argument(
        "--devices",
        metavar="D",
        type=integer(1),
        help="also time D CPU devices against 1 (a child process with "
        "XLA_FLAGS=--xla_force_host_platform_device_count=D; first method and dtype, "
        "N >= 1000); default 1: no sharded run",
    )
    bench.add_argument(
        "--grad",
        action="store_true",
        help="also time value_and_grad of a rollout loss with respect to the parameters",
    )
    bench.add_argument(
        "--grad-n",
        metavar="N",
        type=integer(1),
        help=f"vehicles of the gradient run (default {d.grad_n})",
    )
    bench.add_argument(
        "--grad-steps",
        metavar="T",
        type=integer(1),
        help=f"steps of the gradient run (default {d.grad_steps})",
    )
    bench.add_argument("--json", metavar="FILE", type=Path, help="write the results as JSON")
    bench.add_argument(
        "--plot", metavar="FILE.png", type=Path, help="plot throughput against N (log-log)"
    )
    bench.add_argument(
        "--quick",
        action="store_true",
        help="a tiny configuration that runs in seconds (N 2 and 8, 20 steps, RK4 float32, "
        "NumPy baseline); options given as well override it",
    )
    bench.set_defaults(func=_cmd_bench)


def _options(args: argparse.Namespace):
    from jaxquad.bench import QUICK, BenchOptions

    base = QUICK if args.quick else BenchOptions()
    changes = {}
    if args.n is not None:
        changes["n"] = tuple(dict.fromkeys(n for group in args.n for n in group))
    for name in ("steps", "dt", "repeats", "baselines", "terms", "devices", "grad_n"):
        value = getattr(args, name)
        if value is not None:
            changes[name] = value
    if args.grad_steps is not None:
        changes["grad_steps"] = args.grad_steps
    if args.method is not None:
        changes["methods"] = ("rk4", "euler") if args.method == "all" else (args.method,)
    if args.dtype is not None:
        changes["dtypes"] = ("float32", "float64") if args.dtype == "all" else (args.dtype,)
    if args.grad:
        changes["grad"] = True
    if (args.grad_n is not None or args.grad_steps is not None) and not args.grad:
        raise UserError("--grad-n/--grad-steps: only with --grad")
    return dataclasses.replace(base, **changes)


def _check_output(option: str, path: Path | None, suffix: str) -> None:
    if path is None:
        return
    if path.suffix.lower() != suffix:
        raise UserError(f"{option} {path}: file must end in {suffix}")
    if not path.parent.is_dir():
        raise UserError(f"{option} {path}: no such directory {str(path.parent)!r}")


def _cmd_bench(args: argparse.Namespace) -> int:
    _check_output("--json", args.json, ".json")
    _check_output("--plot", args.plot, ".png")
    opts = _options(args)
    if args.plot is not None:
        from jaxquad.plots import _pyplot

        _pyplot()  # refuse now, not after the run, when matplotlib is missing

    from jaxquad.bench import format_table, plot_throughput, run_bench

    results = run_bench(opts)
    print(format_table(results))
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            raise UserError(f"--json {args.json}: cannot write ({exc.strerror or exc})") from None
    if args.plot is not None:
        try:
            plot_throughput(results, args.plot)
        except OSError as exc:
            raise UserError(f"--plot {args.plot}: cannot write ({exc.strerror or exc})") from None
    return 0
