"""Does ``import jaxquad`` (which adds `jaxquad.XLA_FLAGS` to the environment) slow other JAX
programs in the same process?

Each round starts two child processes one after the other, in alternating order: one imports
jaxquad as a user would (the flags arranged), one with ``JAXQUAD_XLA_FLAGS=0`` (XLA's
defaults). Each child imports jaxquad and then times, compiled apart and with
`block_until_ready`, the median of several runs of:

- crazyflow's `Sim.step` (attitude control, 1000 worlds, 100 steps per call);
- small optax training loops (Adam on a 2-layer MLP regression; batch x inputs x hidden
  256 x 8 x 64 and 128 x 784 x 512): a jitted update called from Python 200 times, and the
  same 200 updates inside one `lax.fori_loop`;
- `jaxquad.batch_rollout` of the crazyflie preset (1000 vehicles, 1000 steps), for scale.

    python benchmarks/xla_flags_side_effects.py --rounds 5 [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

_CHILD = r"""
import json, statistics, sys, time
import jaxquad as jq  # as a user's program would: before JAX starts
import jax, jax.numpy as jnp, optax

repeats = int(sys.argv[1])
out = {"xla_flags": __import__("os").environ.get("XLA_FLAGS", "")}


def median_time(fn, *args):
    jax.block_until_ready(fn(*args))  # warm
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


try:
    from crazyflow.control import Control
    from crazyflow.sim import Sim

    sim = Sim(n_worlds=1000, n_drones=1, control=Control.attitude, freq=500, device="cpu")
    sim.reset()
    cmd = jnp.zeros((1000, 1, 4)).at[..., 3].set(0.3)
    sim.attitude_control(cmd)

    def cf():
        sim.step(100)
        return sim.data.states.pos

    out["crazyflow_step_s"] = median_time(cf)
except ImportError as exc:
    out["crazyflow_step_s"] = None
    out["crazyflow_note"] = str(exc)

for batch, width, hidden in ((256, 8, 64), (128, 784, 512)):
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    params = {
        "w1": 0.1 * jax.random.normal(k1, (width, hidden)),
        "b1": jnp.zeros(hidden),
        "w2": 0.1 * jax.random.normal(k2, (hidden, 1)),
        "b2": jnp.zeros(1),
    }
    x = jax.random.normal(k3, (batch, width))
    y = jnp.sin(x.sum(axis=1, keepdims=True))
    opt = optax.adam(1e-3)

    def loss(p, x=x, y=y):
        h = jnp.tanh(x @ p["w1"] + p["b1"])
        return jnp.mean((h @ p["w2"] + p["b2"] - y) ** 2)

    @jax.jit
    def update(p, s, loss=loss, opt=opt):
        g = jax.grad(loss)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s

    def python_loop(p, update=update, opt=opt):
        s = opt.init(p)
        for _ in range(200):
            p, s = update(p, s)
        return p

    @jax.jit
    def scanned(p, update=update, opt=opt):
        return jax.lax.fori_loop(0, 200, lambda _, ps: update(*ps), (p, opt.init(p)))[0]

    size = f"{batch}x{width}x{hidden}"
    out[f"optax_python_loop_{size}_s"] = median_time(python_loop, params)
    out[f"optax_fori_loop_{size}_s"] = median_time(scanned, params)

p = jq.preset("crazyflie", dtype=jnp.float32)
s0 = jax.tree.map(lambda v: jnp.broadcast_to(v, (1000,) + v.shape), jq.hover_state(p))
w = jnp.full((1000, 1000, 4), float(jq.hover_speed(p)) * 1.01, jnp.float32)
roll = jax.jit(lambda c: jq.batch_rollout(p, s0, c, 2e-3, save="final"))
out["jaxquad_rollout_s"] = median_time(roll, w)
print(json.dumps(out))
"""

WORKLOADS = (
    "crazyflow_step_s",
    "optax_python_loop_256x8x64_s",
    "optax_fori_loop_256x8x64_s",
    "optax_python_loop_128x784x512_s",
    "optax_fori_loop_128x784x512_s",
    "jaxquad_rollout_s",
)


def _child(mode: str, repeats: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXQUAD_XLA_FLAGS")}
    if mode == "off":
        env["JAXQUAD_XLA_FLAGS"] = "0"
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(repeats)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    runs: dict[str, list[dict]] = {"on": [], "off": []}
    for r in range(args.rounds):
        order = ("on", "off") if r % 2 == 0 else ("off", "on")
        for mode in order:
            runs[mode].append(_child(mode, args.repeats))
            print(f"round {r + 1}/{args.rounds} {mode}: {runs[mode][-1]}", file=sys.stderr)
    rows = {}
    for name in WORKLOADS:
        on = [x[name] for x in runs["on"] if x.get(name) is not None]
        off = [x[name] for x in runs["off"] if x.get(name) is not None]
        if on and off:
            rows[name] = {
                "with_flags_s": statistics.median(on),
                "without_s": statistics.median(off),
                "ratio_without_over_with": statistics.median(off) / statistics.median(on),
            }
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        pass
    result = {"cpu": cpu, "rounds": args.rounds, "repeats": args.repeats, "rows": rows}
    print("| workload | with jaxquad's flags, s | JAXQUAD_XLA_FLAGS=0, s | without / with |")
    print("|---|---:|---:|---:|")
    for name, row in rows.items():
        print(
            f"| {name} | {row['with_flags_s']:.4g} | {row['without_s']:.4g} | "
            f"{row['ratio_without_over_with']:.2f} |"
        )
    print(f"CPU: {cpu}; {time.strftime('%Y-%m-%d')}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
