"""Timing and compiled-program inspection for the benchmarks.

Every program is compiled apart from the timed runs (`jax.jit(fn).lower(*args).compile()`,
from empty caches, with the given XLA compiler options; None: XLA's defaults), run once to
warm up, then called with `block_until_ready`; rows report the median wall time as
vehicle-steps per second (N T / seconds). Memory per vehicle is XLA's own account of the
compiled program, ``compiled.memory_analysis()``: argument + output + temporary bytes, less
aliased bytes, divided by N.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax

# The timing loop and the memory account are jaxquad bench's, so both report alike.
from jaxquad.bench import BUDGET_S, median_time, memory_bytes

__all__ = [
    "ab_parser",
    "write_json",
    "BUDGET_S",
    "Compiled",
    "also",
    "print_ab_table",
    "interleaved_times",
    "measure_jit",
    "median_time",
    "memory_bytes",
    "make_row",
    "scan_body_fusions",
]


def make_row(
    impl: str, method: str, dtype: str, n: int, steps: int, times: list[float], **extra
) -> dict:
    """One measurement: its wall times, their median and vehicle-steps per second."""
    median = statistics.median(times)
    return {
        "impl": impl,
        "method": method,
        "dtype": dtype,
        "n": n,
        "steps": steps,
        "repeats": len(times),
        "times_s": times,
        "median_s": median,
        "vehicle_steps_per_s": n * steps / median,
        **extra,
    }


def scan_body_fusions(hlo: str, steps: int) -> int | None:
    """Kernels (fusions) in the body of the compiled while loop that runs `steps` times: the
    per-step kernel count of a rollout. None when no such loop is found."""
    bodies = re.findall(
        r"while\(.*?body=%?([\w.\-]+).*?\"known_trip_count\":\{\"n\":\"(\d+)\"", hlo
    )
    names = [body for body, trips in bodies if int(trips) == steps]
    if not names:
        return None
    block = re.search(rf"^%?{re.escape(names[0])} .*?^\}}", hlo, flags=re.M | re.S)
    return None if block is None else block.group(0).count(" fusion(")


def compile_program(fn, *args, options=None, repeats=1):
    """`jax.jit(fn).lower(*args).compile()` from empty caches (a first compile), with
    `options` (None: XLA's defaults), `repeats` times; the compiled program and the seconds
    each compile took."""
    seconds = []
    for _ in range(repeats):
        jax.clear_caches()
        start = time.perf_counter()
        compiled = jax.jit(fn, compiler_options=options).lower(*args).compile()
        seconds.append(time.perf_counter() - start)
    return compiled, seconds


def measure_jit(
    impl,
    fn,
    args,
    repeats,
    method,
    dtype,
    n,
    steps,
    budget_s=BUDGET_S,
    *,
    options=None,
    compile_repeats=1,
):
    """Compile (with XLA compiler `options`; None: XLA's defaults), warm up, time."""
    ready = Compiled(fn, args, steps, options, compile_repeats)
    row = ready.row(impl, method, dtype, n, median_time(ready.run, repeats, budget_s))
    return row, ready.out


class Compiled:
    """`fn` compiled for `args` (with XLA compiler `options`; None: XLA's defaults; the
    median of `compile_repeats` compiles) and run once (the warm-up, whose result is `out`);
    `run()` times nothing, it runs once more."""

    def __init__(self, fn, args, steps, options=None, compile_repeats=1):
        self.compiled, self.compile_times = compile_program(
            fn, *args, options=options, repeats=compile_repeats
        )
        self.compile_s = statistics.median(self.compile_times)
        self.args, self.steps = args, steps
        self.out = self.run()
        self.memory = memory_bytes(self.compiled)
        try:
            self.fusions = scan_body_fusions(self.compiled.as_text(), steps)
        except Exception:  # noqa: BLE001  (the count is informative only)
            self.fusions = None

    def run(self):
        return jax.block_until_ready(self.compiled(*self.args))

    def row(self, impl, method, dtype, n, times, **extra):
        return make_row(
            impl,
            method,
            dtype,
            n,
            self.steps,
            times,
            compile_s=self.compile_s,
            compile_times_s=self.compile_times,
            memory_bytes_per_vehicle=None if self.memory is None else self.memory / n,
            scan_body_fusions=self.fusions,
            **extra,
        )


def interleaved_times(
    runs: Sequence[Callable[[], Any]], repeats: int, budget_s: float = BUDGET_S
) -> list[list[float]]:
    """Wall times of each of `runs`, called in turn for up to `repeats` rounds, the order
    reversed every other round; no new round starts once `budget_s` is spent. Programs
    compared this way see the same machine: its speed drifts by tens of percent over
    minutes, which would otherwise fall on whichever was timed at the slower moment."""
    times: list[list[float]] = [[] for _ in runs]
    spent = 0.0
    for r in range(repeats):
        if r and spent >= budget_s:
            break
        order = range(len(runs)) if r % 2 == 0 else reversed(range(len(runs)))
        for i in order:
            start = time.perf_counter()
            runs[i]()
            times[i].append(time.perf_counter() - start)
            spent += times[i][-1]
    return times


def also(row: dict, key: str, other: dict) -> None:
    """Record under row[key] the compile time and speed of `other`: the same program,
    compiled with other XLA options."""
    row[key] = {k: other[k] for k in ("compile_s", "vehicle_steps_per_s")}


def print_ab_table(results: dict, a: str, b: str, seconds: str, what: str) -> None:
    """The Markdown table of an A/B: per case (results[case][variant] with "steps", the
    timed runs "s" and a list of seconds under `seconds`), each variant's M vehicle-steps/s
    (median of its timed runs) and median `seconds`, then variant b's ratios to a."""
    print(f"| case | {a} M/s ({what} s) | {b} M/s ({what} s) | speed | {what} |")
    print("|---|---:|---:|---:|---:|")
    for name, by in results.items():
        rate = {v: r["steps"] / statistics.median(r["s"]) / 1e6 for v, r in by.items()}
        secs = {v: statistics.median(r[seconds]) for v, r in by.items()}
        print(
            f"| {name} | {rate[a]:.2f} ({secs[a]:.2f}) | {rate[b]:.2f} ({secs[b]:.2f}) | "
            f"{rate[b] / rate[a]:.2f}x | {secs[b] / secs[a]:.2f}x |"
        )


def ab_parser(doc: str, rounds: int, repeats: int) -> argparse.ArgumentParser:
    """The options of a script that compares variants of each case in one process:
    --rounds (alternations), --repeats (timed runs per compile), --n, --json, --only."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    add = parser.add_argument
    add("--rounds", type=int, default=rounds, help=f"alternations (default {rounds})")
    add("--repeats", type=int, default=repeats, help="timed runs per compile")
    add("--n", type=int, default=1000)
    add("--json", default=None)
    add("--only", default="", help="run the cases whose name contains this")
    return parser


def write_json(path: str | None, data: Any) -> None:
    """`data` as indented JSON at `path` (nothing for None: no --json given)."""
    if path:
        with open(path, "w") as f:
            json.dump(data, f, indent=1)
