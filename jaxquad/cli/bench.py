"""`jaxquad bench`: how fast jaxquad's rollouts run on this machine (see `jaxquad.bench`)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from jaxquad import UserError
from jaxquad.cli.options import integer, name_list, number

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
    from jaxquad.bench import PEERS, QUICK, TERM_NAMES, BenchOptions

    d = BenchOptions()
    bench = sub.add_parser(
        "bench",
        help="measure jaxquad's rollout throughput against the number of vehicles",
        description="Time jaxquad.batch_rollout on this machine (jit with "
        "jaxquad.COMPILER_OPTIONS, final state only, compiled apart, the median of "
        f"{d.compile_repeats} compiles from empty caches; then the median of --repeats runs, "
        "block_until_ready, as vehicle-steps per second) on the seed004 quadcopter against the "
        "batch size N, with XLA's bytes per vehicle, and optionally the gradient. The process "
        "runs with jaxquad.XLA_FLAGS added to XLA_FLAGS unless JAXQUAD_XLA_FLAGS=0. Prints a "
        "table; --json and --plot write the results. The comparison with the peers (NumPy and "
        f"JAX hand-written RK4, scipy solve_ivp, crazyflow, RotorPy): {PEERS}.",
    )
    add = bench.add_argument
    sizes = f"batch sizes, comma or space separated (default {','.join(map(str, d.n))})"
    add("--n", metavar="N", nargs="+", type=_sizes, help=sizes)
    terms = f"{','.join(TERM_NAMES)}, or all or none (default motor_lag)"
    for flag, metavar, kind, text in (
        ("--steps", "T", integer(1), f"steps per rollout (default {d.steps})"),
        ("--dt", "S", number("positive"), f"step, s (default {d.dt:g})"),
        ("--repeats", "K", integer(1), f"timed runs, the median is reported (default {d.repeats})"),
        ("--terms", "LIST", name_list(TERM_NAMES), f"seed004's optional force terms: {terms}"),
        ("--grad-n", "N", integer(1), f"vehicles of the gradient run (default {d.grad_n})"),
        ("--grad-steps", "T", integer(1), f"steps of the gradient run (default {d.grad_steps})"),
        ("--json", "FILE", Path, "write the results as JSON"),
        ("--plot", "FILE.png", Path, "plot throughput against N (log-log)"),
    ):
        add(flag, metavar=metavar, type=kind, help=text)
    add("--method", choices=["rk4", "euler", "all"], help="integrator (default all)")
    add("--dtype", choices=["float32", "float64", "all"], help="precision (default all)")
    grad = "also time value_and_grad of a rollout loss with respect to the parameters"
    add("--grad", action="store_true", help=grad)
    quick = f"N {' and '.join(map(str, QUICK.n))}, {QUICK.steps} steps, RK4 float32, one compile"
    add("--quick", action="store_true", help=f"a tiny run ({quick}); other options override it")
    for moved in ("--baselines", "--devices"):  # refused with a pointer to the full benchmark
        add(moved, help=argparse.SUPPRESS)
    bench.set_defaults(func=_cmd_bench)


def _options(args: argparse.Namespace):
    from jaxquad.bench import PEERS, QUICK, BenchOptions

    for name in ("baselines", "devices"):
        if getattr(args, name) is not None:
            raise UserError(f"--{name}: the peer baselines and CPU devices are in {PEERS}")
    if (args.grad_n is not None or args.grad_steps is not None) and not args.grad:
        raise UserError("--grad-n/--grad-steps: only with --grad")
    changes = {}
    if args.n is not None:
        changes["n"] = tuple(dict.fromkeys(n for group in args.n for n in group))
    for name in ("steps", "dt", "repeats", "terms", "grad_n", "grad_steps"):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    if args.method is not None:
        changes["methods"] = ("rk4", "euler") if args.method == "all" else (args.method,)
    if args.dtype is not None:
        changes["dtypes"] = ("float32", "float64") if args.dtype == "all" else (args.dtype,)
    if args.grad:
        changes["grad"] = True
    return dataclasses.replace(QUICK if args.quick else BenchOptions(), **changes)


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
        try:  # refuse now, not after the run
            import matplotlib  # noqa: F401
        except ImportError:
            raise UserError("--plot needs matplotlib: pip install 'jaxquad[plot]'") from None

    from jaxquad.bench import format_table, plot_throughput, run_bench

    results = run_bench(opts)
    print(format_table(results))
    for option, path, write in (
        ("--json", args.json, lambda p: p.write_text(json.dumps(results, indent=2) + "\n")),
        ("--plot", args.plot, lambda p: plot_throughput(results, p)),
    ):
        if path is not None:
            try:
                write(path)
            except OSError as exc:
                raise UserError(f"{option} {path}: cannot write ({exc.strerror or exc})") from None
    return 0
