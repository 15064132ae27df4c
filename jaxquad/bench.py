"""How fast `jaxquad.batch_rollout` runs on this machine: the measurements of `jaxquad bench`.

``jax.jit(batch_rollout, compiler_options=COMPILER_OPTIONS)`` on N vehicles for T steps, final
state only, is compiled apart (``lower().compile()`` from empty caches, the median of
`compile_repeats` compiles), run once, then called `repeats` times with `block_until_ready`;
the median is reported as vehicle-steps per second (N T / s), with XLA's count of the program's
bytes per vehicle; with `grad`, the same for `value_and_grad` of a loss over the parameters.
The vehicle is seed004 with the chosen optional force terms (default: motor lag), its commands
uniform in hover +- `COMMAND_SPREAD` rad/s, new every step. benchmarks/bench.py (in a source
checkout) flies the same problem against the peers: NumPy, JAX, solve_ivp, crazyflow, RotorPy.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxquad as jq
from jaxquad.fast import forward_chunk

__all__ = [
    "BenchOptions",
    "COMMAND_SPREAD",
    "QUICK",
    "TERM_NAMES",
    "TERM_VALUES",
    "bench_commands",
    "bench_state",
    "bench_vehicle",
    "format_table",
    "machine_info",
    "measure",
    "plot_throughput",
    "run_bench",
]

# The force terms of the benchmark vehicle (the ground effect, which depends on the height,
# is not one: the hand-written baselines do not model it).
TERM_NAMES = tuple(f.name for f in dataclasses.fields(jq.Terms) if f.name != "ground_effect")
# Values that switch each optional term on for the seed004 airframe (the cost of a term does
# not depend on its value). Saturation: the bounds bracket the commands used here.
TERM_VALUES: dict[str, dict[str, Any]] = {
    "motor_lag": {"motor_tau": 0.03},
    "drag": {"drag": [0.25, 0.25, 0.25]},
    "rotor_drag": {"rotor_drag": [1.0e-5, 1.0e-5, 7.5e-6]},
    "gyroscopic": {"rotor_inertia": 3.357e-5},
    "saturation": {"rotor_speed_min": 50.0, "rotor_speed_max": 1000.0},
}
COMMAND_SPREAD = 20.0  # rad/s: commands are uniform in hover +- this, drawn per step.
BUDGET_S = 120.0  # no new timed run starts once this much went into one measurement
PEERS = "python benchmarks/bench.py (in a source checkout; pip install 'jaxquad[bench]')"


@dataclasses.dataclass(frozen=True)
class BenchOptions:
    """What `run_bench` measures. See `jaxquad bench --help` for each field."""

    n: tuple[int, ...] = (1, 10, 100, 1000, 10_000, 100_000)
    steps: int = 1000
    dt: float = 1e-3
    repeats: int = 5
    methods: tuple[str, ...] = ("rk4", "euler")
    dtypes: tuple[str, ...] = ("float32", "float64")
    terms: tuple[str, ...] = ("motor_lag",)
    grad: bool = False
    grad_n: int = 1000
    grad_steps: int = 500
    compile_repeats: int = 3  # one compile's time varies by up to a half between minutes
    chunk: int | str | None = "auto"
    seed: int = 0


# A configuration that runs in seconds (`jaxquad bench --quick`, the tests).
QUICK = BenchOptions(
    n=(2, 8),
    steps=20,
    repeats=2,
    methods=("rk4",),
    dtypes=("float32",),
    grad_n=8,
    grad_steps=10,
    compile_repeats=1,
)


def bench_vehicle(terms: Sequence[str] = ("motor_lag",), dtype: Any = None) -> jq.Params:
    """The seed004 quadcopter with exactly the named optional force terms switched on."""
    with jax.enable_x64(True):  # the preset's values as written
        values = jq.params_to_dict(jq.preset("seed004", dtype="float64"))
    for name in terms:
        values.update(TERM_VALUES[name])
    switches = jq.Terms(**{name: name in terms for name in TERM_NAMES})
    return jq.params_from_dict(values, source="bench vehicle", dtype=dtype, terms=switches)


def bench_commands(params: jq.Params, n: int, steps: int, seed: int = 0) -> np.ndarray:
    """(n, steps, R) float32 rotor speed commands, uniform in hover +- COMMAND_SPREAD."""
    rng = np.random.default_rng(seed)
    out = rng.random((n, steps, params.num_rotors), dtype=np.float32)
    out *= np.float32(2 * COMMAND_SPREAD)
    out += np.float32(float(jq.hover_speed(params)) - COMMAND_SPREAD)
    return out


def bench_state(params: jq.Params, n: int) -> jq.State:
    """N vehicles at hover at the origin (leaves with a leading batch axis)."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), jq.hover_state(params))


def median_time(fn: Callable[[], Any], repeats: int, budget_s: float = BUDGET_S) -> list[float]:
    """Wall times of up to `repeats` calls; no new call starts once `budget_s` is spent."""
    times: list[float] = []
    while len(times) < repeats and sum(times) < budget_s:
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def memory_bytes(compiled) -> int | None:
    """XLA's account of a compiled program's bytes: arguments, outputs and temporaries less
    aliased bytes (None where the backend gives none)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001  (not every backend reports it)
        return None
    if m is None:
        return None
    return int(
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )


def measure(fn, args, n: int, steps: int, repeats: int, compile_repeats: int = 1, **labels):
    """Compile ``jax.jit(fn, compiler_options=jaxquad.COMPILER_OPTIONS)`` for `args` from empty
    caches `compile_repeats` times, warm up, time up to `repeats` calls; a JSON-ready row."""
    compile_times = []
    for _ in range(compile_repeats):
        jax.clear_caches()
        start = time.perf_counter()
        compiled = jax.jit(fn, compiler_options=jq.COMPILER_OPTIONS).lower(*args).compile()
        compile_times.append(time.perf_counter() - start)
    jax.block_until_ready(compiled(*args))
    times = median_time(lambda: jax.block_until_ready(compiled(*args)), repeats)
    size = memory_bytes(compiled)
    median = statistics.median(times)
    row = dict(labels, n=n, steps=steps, repeats=len(times), times_s=times, median_s=median)
    row.update(vehicle_steps_per_s=n * steps / median, compile_s=statistics.median(compile_times))
    row.update(
        compile_times_s=compile_times, memory_bytes_per_vehicle=None if size is None else size / n
    )
    return row


def machine_info(chunk: int | str | None = "auto") -> dict:
    """Versions, machine, XLA flags and options, and the block size `chunk` comes to."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "jaxquad": jq.__version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "device": jax.devices()[0].device_kind,
        "cpu": cpu,
        "cores": os.cpu_count(),
        "compiler_options": dict(jq.COMPILER_OPTIONS),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "chunk": forward_chunk(chunk),
    }


def _log(message: str) -> None:
    print(f"jaxquad bench: {message}", file=sys.stderr, flush=True)


def run_bench(opts: BenchOptions, log: Callable[[str], None] = _log) -> dict:
    """Every measurement that `opts` asks for, and the machine's description (JSON-ready)."""
    load_before = os.getloadavg()
    results: list[dict] = []
    grads: list[dict] = []
    for dtype in opts.dtypes:
        with jax.enable_x64(dtype == "float64"):
            params = bench_vehicle(opts.terms, dtype=dtype)
            for n in opts.n:
                commands = jnp.asarray(bench_commands(params, n, opts.steps, opts.seed), dtype)
                state0 = bench_state(params, n)
                for method in opts.methods:
                    log(f"{method} {dtype} N={n}")

                    def fwd(s, c, method=method, params=params):
                        return jq.batch_rollout(
                            params, s, c, opts.dt, method=method, save="final", chunk=opts.chunk
                        )

                    args = (fwd, (state0, commands), n, opts.steps, opts.repeats)
                    results.append(measure(*args, opts.compile_repeats, method=method, dtype=dtype))
                del commands
            for method in opts.methods if opts.grad else ():
                n, steps = opts.grad_n, opts.grad_steps
                log(f"{method} {dtype} gradient N={n}, {steps} steps")
                commands = jnp.asarray(bench_commands(params, n, steps, opts.seed), dtype)

                def loss(p, s, c, method=method):
                    f = jq.batch_rollout(
                        p, s, c, opts.dt, method=method, save="final", chunk=opts.chunk
                    )
                    return jnp.mean(jnp.sum(f.pos**2, -1) + jnp.sum(f.omega**2, -1))

                args = (jax.value_and_grad(loss), (params, bench_state(params, n), commands))
                args += (n, steps, opts.repeats, opts.compile_repeats)
                grads.append(measure(*args, method=method, dtype=dtype))
    return {
        **machine_info(opts.chunk),
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "vehicle": {
            "preset": "seed004",
            "terms": list(opts.terms),
            "values": {k: v for t in opts.terms for k, v in TERM_VALUES[t].items()},
            "commands": f"uniform in hover +- {COMMAND_SPREAD:g} rad/s, new every step",
        },
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(opts).items()},
        "results": results,
        "grad": grads,
    }


def format_table(res: dict) -> str:
    """The results as a plain-text table (throughput in M vehicle-steps/s)."""
    opts = res["options"]
    lines = [
        f"jaxquad bench: seed004 with {'+'.join(res['vehicle']['terms']) or 'no optional terms'}"
        f", {opts['steps']} steps of {opts['dt']:g} s, final state only",
        f"{res['cpu']}, {res['cores']} cores, jax {res['jax']} on {res['device']}; load average "
        f"{res['load_average_before'][0]:.2f} before, {res['load_average_after'][0]:.2f} after",
        f"XLA_FLAGS={res['xla_flags'] or '(none)'}; blocks of {res['chunk'] or 'N'} vehicles",
        f"median of {opts['repeats']} runs; compile s: jit(..., compiler_options=jaxquad."
        f"COMPILER_OPTIONS).lower().compile(), median of {opts['compile_repeats']} from empty "
        "caches; B/vehicle: XLA's memory_analysis() / N; gradient: value_and_grad of "
        "mean(|pos_T|^2 + |omega_T|^2) with respect to every parameter",
        "",
        f"{'method':>6} {'dtype':>8} {'program':>8} {'N':>7} {'steps':>5} {'compile s':>9} "
        f"{'B/vehicle':>9} {'M vehicle-steps/s':>17}",
    ]
    for what, rows in (("forward", res["results"]), ("gradient", res["grad"])):
        for r in rows:
            mem = r["memory_bytes_per_vehicle"]
            lines.append(
                f"{r['method']:>6} {r['dtype']:>8} {what:>8} {r['n']:>7} {r['steps']:>5} "
                f"{r['compile_s']:>9.2f} {'-' if mem is None else f'{mem:.0f}':>9} "
                f"{r['vehicle_steps_per_s'] / 1e6:>17.3g}"
            )
    return "\n".join([*lines, "", f"peers (NumPy, JAX, solve_ivp, crazyflow, RotorPy): {PEERS}"])


def plot_throughput(res: dict, path) -> None:
    """Log-log plot of throughput against N, one line per (method, dtype), as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    opts = res["options"]
    fig, ax = plt.subplots(figsize=(6.5, 4.6), layout="constrained")
    for method in opts["methods"]:
        for dtype in opts["dtypes"]:
            rows = [r for r in res["results"] if (r["method"], r["dtype"]) == (method, dtype)]
            xs, ys = [r["n"] for r in rows], [r["vehicle_steps_per_s"] for r in rows]
            ax.plot(xs, ys, marker="o", label=f"{method.upper()}, {dtype}")
    ax.set(xscale="log", yscale="log", xlabel="vehicles N", ylabel="vehicle-steps per second")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(
        f"jaxquad bench: seed004 + {'+'.join(res['vehicle']['terms']) or 'rigid rotors'}, "
        f"{opts['steps']} steps of {opts['dt']:g} s\n{res['cpu']}, {res['cores']} cores",
        fontsize=9,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
