"""The full benchmark: `jaxquad.batch_rollout` against its peers, measured in one run.

What is timed is what users run: `jax.jit(batch_rollout)` on N vehicles for T steps, final
state only, compiled apart (`lower().compile()`, from empty caches, with
`jaxquad.COMPILER_OPTIONS`, the median of `compile_repeats` compiles; the compile time with
XLA's default options is recorded too), then called `repeats` times with `block_until_ready`;
the median is reported as vehicle-steps per second (N T / seconds). The JAX baselines compile
as written and shipped (XLA's default options); their speed with jaxquad's options is recorded
beside it, and jaxquad's with XLA's defaults. The baselines (benchmarks/peers.py) are measured
in the same run, on the same vehicle, initial states and commands as `jaxquad bench`
(`jaxquad.bench.bench_vehicle`, `bench_commands`, `bench_state`): the seed004 quadcopter with
the chosen optional force terms switched on (default: first-order motor lag).

Memory per vehicle is XLA's own account of the compiled rollout (benchmarks/measure.py); the
commands, (N, T, R) in the rollout's dtype, are most of it. The process's peak resident set
(``getrusage`` max RSS) is recorded once for the whole run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from measure import Compiled, also, interleaved_times, make_row, measure_jit, median_time
from peers import (
    BASELINES,
    available,
    batch_last_rollout,
    crazyflow_final,
    crazyflow_sim,
    jax_batch_last,
    rotorpy_rollout,
    scipy_rollout,
    state_diff,
)

from jaxquad import COMPILER_OPTIONS, State, batch_rollout, bench
from jaxquad.bench import (
    COMMAND_SPREAD,
    TERM_VALUES,
    bench_commands,
    bench_state,
    bench_vehicle,
    machine_info,
)

__all__ = ["BenchOptions", "QUICK", "devices_child", "run_bench"]

HERE = Path(__file__).resolve().parent
# Slow baselines run at small N only, and RotorPy over fewer steps: its cost is per step, so
# its throughput does not depend on the horizon (its speed: benchmarks/RESULTS.md).
BASELINE_MAX_N = {"scipy": 10, "rotorpy": 1000}
ROTORPY_MAX_STEPS = 100
BASELINE_MAX_REPEATS = 3  # numpy, scipy, crazyflow, rotorpy
BASELINE_BUDGET_S = 60.0


@dataclasses.dataclass(frozen=True)
class BenchOptions(bench.BenchOptions):
    """`jaxquad bench`'s options (`jaxquad.bench.BenchOptions`) and the peers': which
    baselines, and over how many CPU devices. See `python benchmarks/bench.py --help`."""

    baselines: tuple[str, ...] = BASELINES
    devices: int = 1


# A configuration that runs in seconds (used by the tests): jaxquad bench's, with NumPy.
QUICK = BenchOptions(**vars(bench.QUICK), baselines=("numpy",))


# --------------------------------------------------------------------------- the run


def _log(message: str) -> None:
    print(f"jaxquad bench: {message}", file=sys.stderr, flush=True)


def run_bench(opts: BenchOptions, log: Callable[[str], None] = _log) -> dict:
    """Run every measurement that `opts` asks for and return the results (JSON-ready): the
    machine (`jaxquad.bench.machine_info`), jaxquad's rows and each baseline's."""
    notes: list[str] = []
    baselines = []
    for name in opts.baselines:
        why = available(name)
        if why is None:
            baselines.append(name)
        else:
            notes.append(why)
            log(why)
    if "crazyflow" in baselines and abs(1.0 / opts.dt - round(1.0 / opts.dt)) > 1e-9:
        notes.append(f"crazyflow: skipped, its frequency must be whole (1/dt = {1 / opts.dt:g})")
        baselines.remove("crazyflow")
    if "rotorpy" in baselines and "motor_lag" not in opts.terms:
        notes.append("rotorpy: skipped, it has no instant-rotor model (use --terms with motor_lag)")
        baselines.remove("rotorpy")
    if "crazyflow" in baselines and "rotor_drag" in opts.terms:
        notes.append("crazyflow: its first-principles model has no rotor drag term")
    if "rotorpy" in baselines and "drag" in opts.terms:
        notes.append("rotorpy: its body drag is quadratic, not linear; run without it")

    load_before = os.getloadavg()
    results: list[dict] = []
    checks: list[dict] = []
    grads: list[dict] = []
    scipy_done: set[int] = set()
    rotorpy_done: set[int] = set()
    for dtype in opts.dtypes:
        with jax.enable_x64(dtype == "float64"):
            params = bench_vehicle(opts.terms, dtype=dtype)
            for n in opts.n:
                cmd32 = bench_commands(params, n, opts.steps, opts.seed)
                commands = jnp.asarray(cmd32, dtype)
                del cmd32
                state0 = bench_state(params, n)
                cmd_np = np.asarray(commands)  # a view of the same buffer on the CPU
                for method in opts.methods:
                    tag = f"{method} {dtype} N={n}"
                    log(f"{tag}: jaxquad")

                    def fwd(s, c, method=method, params=params):
                        return batch_rollout(
                            params, s, c, opts.dt, method=method, save="final", chunk=opts.chunk
                        )

                    args = ("jaxquad", fwd, (state0, commands), opts.repeats, method, dtype)
                    args += (n, opts.steps)
                    repeats = opts.compile_repeats
                    row, final = measure_jit(
                        *args, options=COMPILER_OPTIONS, compile_repeats=repeats
                    )
                    again = measure_jit(*args, compile_repeats=repeats)[0]
                    also(row, "xla_defaults", again)
                    results.append(row)
                    _run_baselines(
                        opts,
                        baselines,
                        params,
                        method,
                        dtype,
                        n,
                        state0,
                        commands,
                        cmd_np,
                        final,
                        results,
                        checks,
                        scipy_done,
                        rotorpy_done,
                        log,
                    )
                del commands, cmd_np
            if opts.grad:
                for method in opts.methods:
                    grads.extend(_measure_grads(opts, baselines, params, method, dtype, log))

    devices = []
    if opts.devices > 1:
        devices = _measure_devices(opts, notes, log)
    load_after = os.getloadavg()
    return {
        **machine_info(opts.chunk),
        "load_average_before": list(load_before),
        "load_average_after": list(load_after),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "vehicle": {
            "preset": "seed004",
            "terms": list(opts.terms),
            "values": {k: v for t in opts.terms for k, v in TERM_VALUES[t].items()},
            "commands": f"uniform in hover +- {COMMAND_SPREAD:g} rad/s, new every step",
        },
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(opts).items()},
        "results": results,
        "checks": checks,
        "grad": grads,
        "devices": devices,
        "notes": notes,
    }


def _run_baselines(
    opts,
    baselines,
    params,
    method,
    dtype,
    n,
    state0,
    commands,
    cmd_np,
    final,
    results,
    checks,
    scipy_done,
    rotorpy_done,
    log,
):
    tag = f"{method} {dtype} N={n}"
    base_repeats = min(opts.repeats, BASELINE_MAX_REPEATS)
    for name in baselines:
        if n > BASELINE_MAX_N.get(name, n):
            continue
        if name in ("scipy", "rotorpy"):  # float64 and method-independent: measured once
            if n in (scipy_done if name == "scipy" else rotorpy_done):
                continue
            if method != "rk4" and "rk4" in opts.methods:
                continue
            if dtype != "float64" and "float64" in opts.dtypes:
                continue
        log(f"{tag}: {name}")
        if name == "numpy":
            out: list[State] = []

            def run_np(out=out):
                out[:] = [
                    batch_last_rollout(
                        params, state0, cmd_np, opts.dt, method=method, dtype=np.dtype(dtype)
                    )
                ]

            times = median_time(run_np, base_repeats, BASELINE_BUDGET_S)
            results.append(
                make_row("numpy", method, dtype, n, opts.steps, times, **state_diff(out[0], final))
            )
        elif name == "jax":
            args = (
                "jax",
                jax_batch_last(params, opts.dt, method),
                (state0, commands),
                base_repeats,
                method,
                dtype,
                n,
                opts.steps,
                BASELINE_BUDGET_S,
            )
            row, out_jax = measure_jit(*args)  # as written: XLA's default options
            also(row, "jaxquad_options", measure_jit(*args, options=COMPILER_OPTIONS)[0])
            row.update(state_diff(out_jax, final))
            results.append(row)
        elif name == "scipy":
            # Adaptive and float64: measured once per N, against the float64 RK4 if it runs.
            scipy_done.add(n)
            out = []

            def run_sp(out=out):
                out[:] = [scipy_rollout(params, state0, cmd_np, opts.dt)]

            times = median_time(run_sp, base_repeats, BASELINE_BUDGET_S)
            results.append(
                make_row(
                    "scipy", "rk45", "float64", n, opts.steps, times, **state_diff(out[0], final)
                )
            )
        elif name == "crazyflow":
            results.append(
                _crazyflow_forward(
                    opts, params, method, dtype, n, state0, cmd_np, checks, base_repeats
                )
            )
        elif name == "rotorpy":
            if method != "rk4":
                continue
            rotorpy_done.add(n)
            steps = min(opts.steps, ROTORPY_MAX_STEPS)
            sub = np.asarray(cmd_np[:, :steps], np.float64)
            times, out = [], None
            while len(times) < base_repeats and sum(times) < BASELINE_BUDGET_S:
                out, seconds = rotorpy_rollout(params, state0, sub, opts.dt)
                times.append(seconds)
            extra = {}
            if steps == opts.steps:
                extra = state_diff(out, final)
            else:  # the same model over the same shorter horizon, by the NumPy baseline
                ref = batch_last_rollout(params, state0, sub, opts.dt, method="rk4")
                extra = state_diff(out, ref)
            results.append(make_row("rotorpy", "rk4", "float64", n, steps, times, **extra))


def _crazyflow_forward(opts, params, method, dtype, n, state0, cmd_np, checks, repeats):
    sim, rpm = crazyflow_sim(params, n, opts.dt, method, state0)
    held = np.asarray(cmd_np[:, 0], np.float64)  # (n, R): crazyflow holds one command
    sim.rotor_vel_control(jnp.asarray(held[:, None, :] * rpm, sim.data.states.pos.dtype))
    data = sim.data
    step = sim._step

    def timed(options):
        """Compile crazyflow's step from empty caches with XLA `options`, warm up, time."""
        jax.clear_caches()
        start = time.perf_counter()
        compiled = step.lower(data, n_steps=opts.steps).compile(compiler_options=options)
        seconds = time.perf_counter() - start
        out = jax.block_until_ready(compiled(data))
        run = lambda: jax.block_until_ready(compiled(data))  # noqa: E731
        return out, seconds, median_time(run, repeats, BASELINE_BUDGET_S)

    # As shipped (crazyflow's own jit, XLA's default options), and with jaxquad's.
    out, compile_s, times = timed(None)
    _, same_compile_s, same_times = timed(COMPILER_OPTIONS)
    # Same model, same held command: the NumPy baseline on a few of the vehicles.
    k = min(n, 16)
    sub_state = jax.tree.map(lambda x: np.asarray(x)[:k], state0)
    ref = batch_last_rollout(
        params,
        sub_state,
        np.broadcast_to(held[:k, None, :], (k, opts.steps, held.shape[1])),
        opts.dt,
        method=method,
        dtype=np.dtype(dtype),
    )
    got = jax.tree.map(lambda x: x[:k], crazyflow_final(sim, rpm, params.num_rotors, out))
    diff = state_diff(got, ref)
    checks.append(
        {"impl": "crazyflow", "method": method, "dtype": dtype, "n": n, "checked": k, **diff}
    )
    return make_row(
        "crazyflow",
        method,
        str(sim.data.states.pos.dtype),
        n,
        opts.steps,
        times,
        compile_s=compile_s,
        command="held over the rollout",
        jaxquad_options={
            "compile_s": same_compile_s,
            "vehicle_steps_per_s": n * opts.steps / statistics.median(same_times),
        },
        **diff,
    )


def _measure_grads(opts, baselines, params, method, dtype, log) -> list[dict]:
    """value_and_grad of a rollout loss with respect to every parameter leaf; with crazyflow
    installed, its gradient too, the timed runs of both interleaved."""
    n, steps = opts.grad_n, opts.grad_steps
    log(f"{method} {dtype} gradient N={n}, {steps} steps: jaxquad")
    commands = jnp.asarray(bench_commands(params, n, steps, opts.seed), dtype)
    state0 = bench_state(params, n)

    def loss(p, s, c):
        final = batch_rollout(p, s, c, opts.dt, method=method, save="final", chunk=opts.chunk)
        return jnp.mean(jnp.sum(final.pos**2, -1) + jnp.sum(final.omega**2, -1))

    ours = Compiled(jax.value_and_grad(loss), (params, state0, commands), steps, COMPILER_OPTIONS)
    theirs: list[Compiled] = []
    error_row = None
    if "crazyflow" in baselines:
        log(f"{method} {dtype} gradient N={n}, {steps} steps: crazyflow")
        sim, rpm = crazyflow_sim(params, n, opts.dt, method, state0)
        held = np.asarray(commands[:, 0], np.float64)
        sim.rotor_vel_control(jnp.asarray(held[:, None, :] * rpm, sim.data.states.pos.dtype))
        data = sim.data
        step = sim._step

        def cf_loss(p, data):
            out = step(data.replace(params=p), n_steps=steps)
            return jnp.mean(jnp.sum(out.states.pos**2, -1) + jnp.sum(out.states.ang_vel**2, -1))

        try:
            # As crazyflow's users compile it (XLA's defaults), and with jaxquad's options.
            cf_grad = jax.value_and_grad(cf_loss)
            theirs = [
                Compiled(cf_grad, (data.params, data), steps, options)
                for options in (None, COMPILER_OPTIONS)
            ]
        except Exception as exc:  # noqa: BLE001  (a baseline that cannot be differentiated)
            error_row = {
                "impl": "crazyflow",
                "method": method,
                "dtype": dtype,
                "n": n,
                "steps": steps,
                "error": f"{type(exc).__name__}: {exc}",
            }
    times = interleaved_times([c.run for c in [ours, *theirs]], opts.repeats)
    rows = [ours.row("jaxquad", method, dtype, n, times[0])]
    if theirs:
        cf_dtype = str(data.states.pos.dtype)
        cf_row = theirs[0].row("crazyflow", method, cf_dtype, n, times[1])
        other = theirs[1].row("crazyflow", method, cf_dtype, n, times[2])
        also(cf_row, "jaxquad_options", other)
        _, g = theirs[0].out
        cf_row["finite_gradient"] = all(
            bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(g)
        )
        cf_row["interleaved_with_jaxquad"] = True
        rows.append(cf_row)
    elif error_row is not None:
        rows.append(error_row)
    return rows


# --------------------------------------------------------------------------- devices


def _measure_devices(opts: BenchOptions, notes: list[str], log) -> list[dict]:
    """Throughput on 1 and on `opts.devices` CPU devices, in a child process (the number of
    CPU devices is fixed when JAX starts)."""
    sizes = [n for n in opts.n if n >= 1000 and n % opts.devices == 0] or [max(opts.n)]
    sizes = [n for n in sizes if n % opts.devices == 0]
    if not sizes:
        notes.append(f"devices: skipped, no N divisible by {opts.devices}")
        return []
    config = dataclasses.replace(
        opts, n=tuple(sizes), methods=opts.methods[:1], dtypes=opts.dtypes[:1]
    )
    env = dict(os.environ)
    flag = f"--xla_force_host_platform_device_count={opts.devices}"
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
    env["JAX_PLATFORMS"] = "cpu"
    log(f"{config.methods[0]} {config.dtypes[0]} on 1 and {opts.devices} CPU devices: N={sizes}")
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD.format(here=str(HERE))],
        input=json.dumps(vars(config)),
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        tail = " ".join(proc.stderr.strip().splitlines()[-1:])
        notes.append(f"devices: the child process failed ({tail})")
        return []
    return json.loads(proc.stdout)


_CHILD = (
    "import sys; sys.path.insert(0, {here!r}); import harness; sys.exit(harness.devices_child())"
)


def devices_child() -> int:
    """In a process started with several CPU devices: time 1 device against all of them
    (``batch_rollout(..., mesh=mesh)``, inputs placed over the mesh), the runs of the two
    interleaved."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    raw = json.loads(sys.stdin.read())
    raw = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
    opts = BenchOptions(**raw)
    method, dtype = opts.methods[0], opts.dtypes[0]
    count = len(jax.devices())
    mesh = Mesh(np.array(jax.devices()), ("vehicles",))
    spec = PartitionSpec("vehicles")
    rows = []
    with jax.enable_x64(dtype == "float64"):
        params = bench_vehicle(opts.terms, dtype=dtype)

        def fwd(s, c, mesh=None):
            return batch_rollout(
                params, s, c, opts.dt, method=method, save="final", chunk=opts.chunk, mesh=mesh
            )

        # batch_rollout(..., mesh=) runs a shard_map whose per-device program is fwd's; a
        # shard_map written around fwd would now be split again by batch_rollout inside it.
        sharded = functools.partial(fwd, mesh=mesh)
        for n in opts.n:
            commands = jnp.asarray(bench_commands(params, n, opts.steps, opts.seed), dtype)
            state0 = bench_state(params, n)
            place = NamedSharding(mesh, spec)
            s_sh = jax.device_put(state0, place)
            c_sh = jax.device_put(commands, place)
            # Timed in turn, so that both see the same machine.
            single = Compiled(fwd, (state0, commands), opts.steps, COMPILER_OPTIONS)
            split = Compiled(sharded, (s_sh, c_sh), opts.steps, COMPILER_OPTIONS)
            times = interleaved_times([single.run, split.run], opts.repeats)
            one = single.row("jaxquad", method, dtype, n, times[0], devices=1)
            many = split.row("jaxquad", method, dtype, n, times[1], devices=count)
            many["speedup"] = one["median_s"] / many["median_s"]
            many.update(state_diff(split.out, single.out))
            rows += [one, many]
            del commands, s_sh, c_sh
    print(json.dumps(rows))
    return 0
