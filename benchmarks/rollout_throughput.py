"""Forward rollout throughput of `jaxquad.batch_rollout` against the hand-written NumPy RK4.

Kept for its command line; the measurement is benchmarks/bench.py's (benchmarks/harness.py),
restricted to RK4 and the NumPy baseline, on the seed004 quadcopter with instant rotors (the
vehicle this script always used):

    python benchmarks/rollout_throughput.py --n 1 100 1000 --steps 1000 --repeats 5 [--x64]
"""

from __future__ import annotations

import argparse
import sys

from bench import main


def _args(argv: list[str]) -> list[str]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", nargs="+", default=["1", "100", "1000"])
    parser.add_argument("--steps", default="1000")
    parser.add_argument("--dt", default="1e-3")
    parser.add_argument("--repeats", default="5")
    parser.add_argument("--x64", action="store_true", help="float64 (default float32)")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args(argv)
    out = ["--n", *args.n, "--steps", args.steps, "--dt", args.dt]
    out += ["--repeats", args.repeats, "--method", "rk4", "--baselines", "numpy"]
    out += ["--terms", "none", "--dtype", "float64" if args.x64 else "float32"]
    if args.json:
        out += ["--json", args.json]
    return out


if __name__ == "__main__":
    sys.exit(main(_args(sys.argv[1:])))
