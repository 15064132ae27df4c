"""Where the compile time of jaxquad's own programs goes: tracing (``lower``), XLA's compile,
and within it the LLVM time of each kernel, for

- ``sweep``: the README Quickstart's flight, one device's block of 1024 vehicles
  (crazyflie preset, SE(3) at 1 kHz, RK4 float32, dt 1 ms, 5 s);
- ``tune``: the gradient that ``jaxquad tune`` compiles, as notebook 08 runs it in the suite
  (64 vehicles, 1.5 s at dt 2 ms, SE(3) held at 500 Hz);

each on the default path and with XLA's default loop flags (``JAXQUAD_XLA_FLAGS=0``: a loop
runs kernel by kernel). Every measurement is a fresh child process (compiled programs are
cached per process); the variants alternate, medians of ``--repeats``. XLA reports each
kernel's LLVM time at ``TF_CPP_VMODULE=ir_compiler=1``; the largest kernel is the step loop.
LLVM compiles kernels on several threads, so their sum may exceed the compile's wall time.

    python benchmarks/compile_time.py [--repeats 3] [--json benchmarks/results-compile.json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time

_CHILD = r"""
import json, sys, time
import jax, numpy as np
import jaxquad
from jaxquad import sweep

which = sys.argv[1]
study = sweep.default_study()
if which == "sweep":
    from jaxquad.sweep.engine import _Engine
    from jaxquad.sweep.recorder import study_gains

    engine = _Engine(study, jax.local_devices()[:1])
    sample = sweep.sample_vehicles(study, 0, engine.per_call)
    fn = engine.fn
    args = (engine._inputs(sample, 0, engine.per_call)[0], engine._gains(study_gains(study))[0])
    vehicle_steps = engine.block * study.steps
else:
    import dataclasses
    import jax.numpy as jnp
    from jaxquad.tuning import tune_config
    from jaxquad.tuning.objective import coordinates, make_objective, start_gains
    from jaxquad.tuning.run import BlockedGradient, _Batches

    study = study.replace(n=1000, duration=3.0, dt=0.002, controller_rate=500.0, hold=1.0)
    config = tune_config({"batch": 64, "iterations": 1, "duration": 1.5}, study.controller)
    config = dataclasses.replace(config, seed=1)
    steps = round(config.duration / study.dt)
    gradient = BlockedGradient(make_objective(study, config, steps), 64, 256)
    theta = jnp.asarray(coordinates(study, config).theta(start_gains(study)))
    block, weight = next(gradient._blocks(_Batches(study, config, 1)(0)))
    fn, args, vehicle_steps = gradient.fn, (theta, block, weight), 64 * steps
start = time.perf_counter()
lowered = fn.lower(*args)
lower_s = time.perf_counter() - start
print("COMPILE START", file=sys.stderr, flush=True)
start = time.perf_counter()
compiled = lowered.compile()
compile_s = time.perf_counter() - start
print("COMPILE END", file=sys.stderr, flush=True)
jax.block_until_ready(compiled(*args))
runs = []
for _ in range(3):
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    runs.append(time.perf_counter() - start)
runs.sort()
print("RESULT " + json.dumps({"lower_s": lower_s, "compile_s": compile_s,
                              "msteps_per_s": vehicle_steps / runs[1] / 1e6}))
"""

_KERNEL = re.compile(r"Compiled LLVM module: (\S+) time: ([0-9.]+) (us|ms|s) ")
_UNIT = {"us": 1e-6, "ms": 1e-3, "s": 1.0}


def _child(which: str, default_flags: bool) -> dict:
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="0", TF_CPP_VMODULE="ir_compiler=1")
    env.pop("XLA_FLAGS", None)
    if not default_flags:
        env["JAXQUAD_XLA_FLAGS"] = "0"
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, which], env=env, capture_output=True, text=True, check=True
    )
    line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT "))
    out = json.loads(line[len("RESULT ") :])
    # only the program's own kernels (not those of the setup's eager operations)
    log = done.stderr.split("COMPILE START", 1)[1].split("COMPILE END", 1)[0]
    kernels = [float(t) * _UNIT[u] for _, t, u in _KERNEL.findall(log)]
    out["llvm_s"] = sum(kernels)
    out["largest_kernel_s"] = max(kernels, default=0.0)
    out["kernels"] = len(kernels)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cases", default="sweep,tune")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    from jaxquad.bench import machine_info

    info = machine_info()
    results: dict = {"machine": info, "date": time.strftime("%Y-%m-%d %H:%M")}
    for which in args.cases.split(","):
        runs: dict[str, list[dict]] = {"default path": [], "JAXQUAD_XLA_FLAGS=0": []}
        for _ in range(args.repeats):  # the variants alternate
            runs["default path"].append(_child(which, True))
            runs["JAXQUAD_XLA_FLAGS=0"].append(_child(which, False))
        for variant, rows in runs.items():
            med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
            results[f"{which}, {variant}"] = med
            print(
                f"{which:5s} {variant:20s} lower {med['lower_s']:5.2f} s  compile "
                f"{med['compile_s']:5.2f} s (LLVM {med['llvm_s']:5.2f} s, largest kernel "
                f"{med['largest_kernel_s']:5.2f} s of {med['kernels']:.0f})  run "
                f"{med['msteps_per_s']:6.2f} M/s",
                flush=True,
            )
    print(f"cpu: {info['cpu']}, {info['cores']} cores")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
