"""What RK4's stages as one scan gain in closed loops: each case compiled and run with the
packed step's stages unrolled and rolled (`jaxquad.fast.scan.ROLLED_CLOSED_LOOPS` False or
True) in one process, JAX's caches cleared before each compile, the two compiled programs'
timed runs interleaved. The held SE(3) controller computes one command per step, the others
one at every stage. Crazyflie preset, RK4, float32, dt 2 ms, N = 1000, 1000 steps, and the
README Quickstart's sweep program (one device's block of 1024 vehicles, SE(3) at 1 kHz,
5 s); compile s (tracing, lowering and XLA's compile, median over the rounds) and M
vehicle-steps/s (median of every timed run).

    python benchmarks/rolled_stages.py [--rounds 3] [--repeats 15] [--only NAME] [--json FILE.json]
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
from measure import ab_parser, interleaved_times, print_ab_table, write_json

import jaxquad as jq
from jaxquad.bench import machine_info
from jaxquad.fast import scan


def _cases(n: int) -> dict:
    """name -> a function that builds (the program, its arguments, vehicle-steps per call)."""
    cf = jq.preset("crazyflie", dtype=jnp.float32)
    s0 = jax.tree.map(lambda v: jnp.broadcast_to(v, (n,) + v.shape), jq.hover_state(cf))
    s0 = s0.replace(omega=0.5 * jax.random.normal(jax.random.key(2), (n, 3), jnp.float32))
    make = jq.control.make_controller

    def closed(policy):
        fly = lambda s: jq.batch_rollout(cf, s, policy, 2e-3, steps=1000, save="final")  # noqa: E731
        return lambda: (jax.jit(fly), (s0,), n * 1000)

    def sweep():
        from jaxquad.sweep.engine import _Engine
        from jaxquad.sweep.recorder import study_gains

        study = jq.sweep.default_study()
        engine = _Engine(study, jax.local_devices()[:1])
        sample = jq.sweep.sample_vehicles(study, 0, engine.per_call)
        args = (engine._inputs(sample, 0, engine.per_call)[0], engine._gains(study_gains(study))[0])
        return engine.fn, args, engine.block * study.steps

    return {
        "SE(3) at every stage": closed(make("se3", cf)),
        "cascaded at every stage": closed(make("cascaded", cf)),
        "PD hover": closed(jq.make_pd_hover(cf)),
        "LQR hover": closed(jq.make_lqr_hover(cf)),
        "SE(3) held at 500 Hz": closed(jq.control.sample_and_hold(make("se3", cf), 500.0)),
        "Quickstart sweep program (SE(3) held at 1 kHz)": sweep,
    }


def main(argv: list[str] | None = None) -> int:
    args = ab_parser(__doc__, rounds=3, repeats=15).parse_args(argv)
    cases = _cases(args.n)
    cases = {k: v for k, v in cases.items() if args.only in k}
    results: dict = {}
    for k in range(args.rounds):
        for name, fn in cases.items():
            # Both variants compiled, then their timed runs interleaved (`measure`).
            compiled = {}
            for variant in ("unrolled", "rolled"):
                scan.ROLLED_CLOSED_LOOPS = variant == "rolled"
                jax.clear_caches()
                f, inputs, steps = fn()
                t = time.perf_counter()
                # A compiled object: `jax.clear_caches` before the other variant would make
                # a jitted function trace again, with the other variant's setting.
                f = f.lower(*inputs).compile()
                compile_s = time.perf_counter() - t
                jax.block_until_ready(f(*inputs))
                compiled[variant] = f, inputs
                results.setdefault(name, {}).setdefault(
                    variant, {"compile_s": [], "s": [], "steps": steps}
                )
                results[name][variant]["compile_s"].append(compile_s)
            runs = [
                lambda f=f, inputs=inputs: jax.block_until_ready(f(*inputs))
                for f, inputs in compiled.values()
            ]
            for variant, times in zip(compiled, interleaved_times(runs, args.repeats), strict=True):
                results[name][variant]["s"].extend(times)
            print(
                k,
                name,
                {v: round(r["compile_s"][-1], 2) for v, r in results[name].items()},
                file=sys.stderr,
                flush=True,
            )
    scan.ROLLED_CLOSED_LOOPS = True
    out = {"machine": machine_info(), "n": args.n, "cases": {}}
    out["cases"] = results
    print_ab_table(results, "unrolled", "rolled", "compile_s", "compile")
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
