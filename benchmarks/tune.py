"""Controller tuning on the default study (the Crazyflie preset, SE(3) at 1 kHz; 10 000 held-out
vehicles over 5 s): `jaxquad tune` with the default [tune] table and the CMA-ES baseline on the
same vehicle-steps, as a user runs it; the held-out comparison, the timings and the CPU as JSON.

    python benchmarks/tune.py [--out DIR] [--json benchmarks/results-tune.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from jaxquad.bench import machine_info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("tune-default"))
    parser.add_argument("--json", default=None)
    parser.add_argument("--eval-n", type=int, default=None)
    args = parser.parse_args(argv)
    from jaxquad.cli import main as cli

    argv = ["tune", "--out", str(args.out), "--baseline", "cma"]
    if args.eval_n:
        argv += ["--eval-n", str(args.eval_n)]
    start = time.perf_counter()
    rc = cli(argv)
    wall = time.perf_counter() - start
    if rc:
        return rc
    summary = json.loads((args.out / "summary.json").read_text())
    keep = ("recovered", "diverged", "settle_time", "position_error_integral", "objective")
    record = {
        "machine": machine_info(),
        "wall_s": wall,
        "compile_s": summary["compile_s"],
        "seconds_per_iteration": summary["seconds_per_iteration"],
        "iterations": summary["iterations"],
        "vehicle_steps": summary["vehicle_steps"],
        "eval_n": summary["eval_n"],
        "before": {k: summary["before"][k] for k in keep},
        "after": {k: summary["after"][k] for k in keep},
        "cma": {k: summary["baseline"]["heldout"][k] for k in keep},
        "cma_vehicle_steps": summary["baseline"]["vehicle_steps"],
        "cma_seconds": summary["baseline"]["seconds"],
        "gains_before": summary["gains_before"],
        "gains_after": summary["gains_after"],
    }
    print(json.dumps(record, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
