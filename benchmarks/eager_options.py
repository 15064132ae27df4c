"""What `jaxquad.COMPILER_OPTIONS` give a plain call: `batch_rollout` called outside any trace
compiles with them (its jit is then the program's outermost); the variant without is the
same call made to compile without them (as under a user's own `jax.jit`).
One process, JAX's caches cleared before each first call, the variants' order alternating
from round to round, then their timed plain calls interleaved. RK4, float32, N = 1000, 1000
steps; first call s (tracing, compile, one run; median over the
rounds) and M vehicle-steps/s (median of every timed call, dispatch included).

    python benchmarks/eager_options.py [--rounds 3] [--repeats 10] [--only NAME] [--json FILE.json]
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
from measure import ab_parser, interleaved_times, print_ab_table, write_json

import jaxquad as jq
from jaxquad import fast
from jaxquad.bench import machine_info


def _cases(n: int) -> dict:
    """name -> (a plain call, vehicle-steps per call)."""
    out = {}
    for name, dt in (("seed004", 1e-3), ("crazyflie", 2e-3), ("hexacopter", 2e-3)):
        p = jq.preset(name, dtype=jnp.float32)
        s0 = jax.tree.map(lambda v: jnp.broadcast_to(v, (n,) + v.shape), jq.hover_state(p))
        hover = jnp.asarray(jq.hover_speed(p), jnp.float32)
        w = jnp.broadcast_to(1.01 * hover, (n, 1000, p.rotor_positions.shape[0]))
        out[f"{name}, open loop"] = (
            lambda p=p, s0=s0, w=w, dt=dt: jq.batch_rollout(p, s0, w, dt, save="final"),
            n * 1000,
        )
    cf = jq.preset("crazyflie", dtype=jnp.float32)
    s0 = jax.tree.map(lambda v: jnp.broadcast_to(v, (n,) + v.shape), jq.hover_state(cf))
    se3 = jq.control.sample_and_hold(jq.control.make_controller("se3", cf), 500.0)
    out["crazyflie, SE(3) held at 500 Hz"] = (
        lambda: jq.batch_rollout(cf, s0, se3, 2e-3, steps=1000, save="final"),
        n * 1000,
    )
    return out


def main(argv: list[str] | None = None) -> int:
    args = ab_parser(__doc__, rounds=3, repeats=10).parse_args(argv)
    cases = {k: v for k, v in _cases(args.n).items() if args.only in k}
    outside = fast.outside_traces
    variants = {"without": lambda *a: False, "with": outside}
    results: dict = {}
    for k in range(args.rounds):
        for name, (call, steps) in cases.items():
            order = list(variants) if k % 2 == 0 else list(variants)[::-1]
            for variant in order:
                fast.outside_traces = variants[variant]
                jax.clear_caches()
                t = time.perf_counter()
                jax.block_until_ready(call())
                row = results.setdefault(name, {}).setdefault(
                    variant, {"first_call_s": [], "s": [], "steps": steps}
                )
                row["first_call_s"].append(time.perf_counter() - t)

            def timed(variant, call=call):
                fast.outside_traces = variants[variant]
                jax.block_until_ready(call())

            runs = [lambda v=v: timed(v) for v in variants]
            for run in runs:  # `jax.clear_caches` above made the first variant's jit trace again
                run()
            for variant, times in zip(variants, interleaved_times(runs, args.repeats), strict=True):
                results[name][variant]["s"].extend(times)
            print(k, name, file=sys.stderr, flush=True)
    fast.outside_traces = outside
    out = {"machine": machine_info(), "n": args.n, "cases": results}
    print_ab_table(results, "without", "with", "first_call_s", "first call")
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
