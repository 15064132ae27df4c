"""Setup helpers called from eager code: one compiled program (`jaxquad._eager.one_program`,
the default) against op by op (each operation compiled and dispatched on its own, as before).

Each measurement is a fresh process (JAX caches each operation's compile per process), the
variants alternating; JAX is started and one small program compiled before the timed call,
so the first call's time is the helper's own. Medians of ``--repeats`` processes; a later
call's time is the median of 20 calls in each process.

    python benchmarks/eager_helpers.py [--repeats 3] [--json benchmarks/results-eager-helpers.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

from measure import write_json

_CHILD = r"""
import json, sys, time
import jax, jax.numpy as jnp
import jaxquad as jq

which, variant = sys.argv[1], sys.argv[2]
if variant == "op by op":
    # the helpers as they were: plain functions (make_mixer, linearize's and
    # feedforward_table's programs: a jit without compiler options)
    import importlib
    import pkgutil
    # (by module path: jaxquad.control.lqr is also the name of a function)
    modules = ("control.lqr", "control.mixer", "control.pd", "control.tracking")
    lqr, mixer, pd, tracking, flatness = (
        importlib.import_module(f"jaxquad.{m}") for m in (*modules, "trajectory.flatness")
    )

    swaps = {
        flatness.inverse_dynamics: flatness.inverse_dynamics.__wrapped__,
        pd.make_pd_hover: pd.make_pd_hover.__wrapped__,
        tracking.make_se3: tracking.make_se3.__wrapped__,
        tracking.make_cascaded: tracking.make_cascaded.__wrapped__,
        mixer.make_mixer: jax.jit(mixer.make_mixer.__wrapped__, static_argnames="lag_speedup"),
        lqr._linearize: jax.jit(lqr._linearize.__wrapped__),
        flatness._feedforward_table: jax.jit(
            flatness._feedforward_table.__wrapped__, static_argnames=("rows", "rule")
        ),
    }
    names = ["jaxquad"] + [m.name for m in pkgutil.walk_packages(jq.__path__, "jaxquad.")]
    names = [n for n in names if not n.endswith("__main__")]  # (that one runs the CLI)
    for name in names:
        try:
            module = importlib.import_module(name)
        except Exception:
            continue
        for attr, value in list(vars(module).items()):
            if callable(value) and any(value is k for k in swaps):
                setattr(module, attr, next(v for k, v in swaps.items() if k is value))
            elif isinstance(value, dict):  # registries such as CONTROLLERS
                for key, item in list(value.items()):
                    if callable(item) and any(item is k for k in swaps):
                        value[key] = next(v for k, v in swaps.items() if k is item)
p = jq.preset("crazyflie")
lap = jq.circle(2.0, 1.0, 6.0)
flat = lap(0.3)
cases = {
    "inverse_dynamics": lambda: jq.inverse_dynamics(p, flat),
    "make_controller se3": lambda: jq.make_controller("se3", p, lap),
    "make_controller cascaded": lambda: jq.make_controller("cascaded", p, lap),
    "make_pd_hover": lambda: jq.make_pd_hover(p),
    "make_lqr_hover": lambda: jq.make_lqr_hover(p),
    "make_mixer": lambda: jq.make_mixer(p),
    "feedforward_table": lambda: jq.feedforward_table(p, lap, 2e-3, 3001),
}
jax.block_until_ready(jax.jit(lambda x: x + 1.0)(jnp.zeros(3)))  # JAX started
call = cases[which]
start = time.perf_counter()
jax.block_until_ready(call())
first = time.perf_counter() - start
later = []
for _ in range(20):
    start = time.perf_counter()
    jax.block_until_ready(call())
    later.append(time.perf_counter() - start)
print("RESULT " + json.dumps({"first_s": first, "later_s": sorted(later)[10]}))
"""

CASES = (
    "inverse_dynamics",
    "make_controller se3",
    "make_controller cascaded",
    "make_pd_hover",
    "make_lqr_hover",
    "make_mixer",
    "feedforward_table",
)
VARIANTS = ("op by op", "one program")


def _child(which: str, variant: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, which, variant], capture_output=True, text=True, check=True
    )
    line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    from jaxquad.bench import machine_info

    info = machine_info()
    results: dict = {"machine": info, "date": time.strftime("%Y-%m-%d %H:%M"), "cases": {}}
    print(f"{'helper':26s} {'variant':12s} {'first call ms':>14s} {'later call ms':>14s}")
    for which in CASES:
        runs: dict[str, list[dict]] = {v: [] for v in VARIANTS}
        for _ in range(args.repeats):
            for variant in VARIANTS:  # the variants alternate
                runs[variant].append(_child(which, variant))
        for variant, rows in runs.items():
            med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
            results["cases"][f"{which}, {variant}"] = med
            print(
                f"{which:26s} {variant:12s} {1e3 * med['first_s']:14.1f} "
                f"{1e3 * med['later_s']:14.3f}",
                flush=True,
            )
    print(f"cpu: {info['cpu']}, {info['cores']} cores")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
