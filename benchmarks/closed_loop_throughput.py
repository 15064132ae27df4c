"""Closed-loop throughput of `jaxquad.batch_rollout` with the controllers of `jaxquad.control`.

The crazyflie preset (motor lag, rotor drag, saturation), float32, RK4, dt 1 ms, final state
only; the vehicles' masses spread by 10 % and their body rates disturbed, so each flies its own
recovery. Each controller runs at every integrator stage ("stage") and sampled once per step
at 1 kHz (`control.sample_and_hold`, "held"). Compiled apart from the timed runs
(`lower().compile()`), `block_until_ready`, the median of several runs, interleaved:

    python benchmarks/closed_loop_throughput.py --n 1024 --steps 1000 --repeats 5 \
        [--chunk 1024] [--controllers se3 cascaded lqr pd]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import time

import jax
import jax.numpy as jnp
from measure import scan_body_fusions

import jaxquad as jq
from jaxquad import control


def _problem(n: int):
    p = jq.preset("crazyflie", dtype=jnp.float32)
    spread = 1.0 + 0.1 * jax.random.normal(jax.random.key(0), (n,), jnp.float32)
    batch = p.replace(mass=p.mass * spread)
    s0 = jq.hover_state(batch)
    omega = 2.0 * jax.random.normal(jax.random.key(2), (n, 3), jnp.float32)
    return p, batch, s0.replace(omega=omega)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--chunk", type=int, default=None, help="default: batch_rollout's")
    parser.add_argument("--controllers", nargs="+", default=list(control.CONTROLLERS))
    args = parser.parse_args(argv)
    p, batch, s0 = _problem(args.n)
    chunk = {} if args.chunk is None else {"chunk": args.chunk}
    runs = {}
    for name in args.controllers:
        inner = control.make_controller(name, p)
        for mode, policy in (("stage", inner), ("held", control.sample_and_hold(inner, 1000.0))):

            def fly(b, s, policy=policy):
                return jq.batch_rollout(b, s, policy, 1e-3, steps=args.steps, save="final", **chunk)

            start = time.perf_counter()
            compiled = jax.jit(fly).lower(batch, s0).compile()
            compile_s = time.perf_counter() - start
            jax.block_until_ready(compiled(batch, s0))
            runs[(name, mode)] = (compiled, compile_s, [])
    for r in range(args.repeats):
        order = list(runs) if r % 2 == 0 else list(runs)[::-1]
        for key in order:
            compiled, _, times = runs[key]
            start = time.perf_counter()
            jax.block_until_ready(compiled(batch, s0))
            times.append(time.perf_counter() - start)
    print(f"crazyflie, float32, RK4, dt 1 ms, N = {args.n}, {args.steps} steps, {jax.devices()[0]}")
    print(f"{'controller':10s} {'policy at':9s} {'M steps/s':>9s} {'compile s':>9s} kernels/step")
    for (name, mode), (compiled, compile_s, times) in runs.items():
        rate = args.n * args.steps / statistics.median(times) / 1e6
        hlo = compiled.as_text()
        kernels = scan_body_fusions(hlo, args.steps)
        dots = len(re.findall(r"= \S+ dot\(", hlo))
        print(f"{name:10s} {mode:9s} {rate:9.2f} {compile_s:9.2f} {kernels} (dots: {dots})")
    print("load:", os.getloadavg())


if __name__ == "__main__":
    main()
