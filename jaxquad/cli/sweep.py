"""`jaxquad sweep`: a Monte-Carlo study of many vehicles recovering to hover (`jaxquad.sweep`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from jaxquad.cli.options import integer, number
from jaxquad.errors import UserError

__all__ = ["add_sweep_parser"]


def add_sweep_parser(sub) -> None:
    """Add the `sweep` command to the `jaxquad` subparsers."""
    from jaxquad.control import CONTROLLERS

    sweep = sub.add_parser(
        "sweep",
        help="Monte-Carlo study: N vehicles drawn around a nominal one recover to hover",
        description="Fly N vehicles whose mass, inertia, thrust and torque coefficients, arm "
        "length and rotor lag are drawn around a nominal vehicle, each from a disturbed "
        "attitude, body rates and velocity, recovering to hover with a controller built for "
        "the nominal vehicle. Writes summary.json, vehicles.npz, study.toml (reproduces the "
        "study) and plots into --out, chunk by chunk (--resume finishes a killed sweep). "
        "Without --config the embedded default study runs (see docs/sweeps.md). The process runs "
        "with jaxquad.XLA_FLAGS added to XLA_FLAGS (unless JAXQUAD_XLA_FLAGS=0).",
    )
    group = sweep.add_mutually_exclusive_group()
    group.add_argument(
        "--preset", metavar="NAME", help="nominal vehicle: a preset (replaces the study's)"
    )
    group.add_argument(
        "--params",
        metavar="FILE",
        type=Path,
        help="nominal vehicle: a parameter file (replaces the study's)",
    )
    sweep.add_argument(
        "--config", metavar="STUDY.toml", type=Path, help="study file (default: the built-in)"
    )
    sweep.add_argument("--n", metavar="N", type=integer(1), help="vehicles (default 10000)")
    sweep.add_argument("--duration", metavar="S", type=number("positive"), help="flight time, s")
    sweep.add_argument("--dt", metavar="S", type=number("positive"), help="step, s")
    sweep.add_argument("--seed", metavar="K", type=integer(0), help="random seed (default 0)")
    sweep.add_argument("--controller", choices=CONTROLLERS, help="controller (default se3)")
    sweep.add_argument("--x64", action="store_true", help="compute in float64")
    sweep.add_argument(
        "--gains",
        metavar="FILE",
        type=Path,
        help="the controller's gains from a TOML file's [controller] gains = {...} (as "
        "jaxquad tune writes them), replacing the study's",
    )
    sweep.add_argument("--out", metavar="DIR", type=Path, required=True, help="output folder")
    sweep.add_argument(
        "--chunk",
        metavar="M",
        type=integer(1),
        help="vehicles per chunk written (default 8192)",
    )
    sweep.add_argument("--resume", action="store_true", help="finish the sweep already in --out")
    sweep.add_argument(
        "--cpu-devices",
        metavar="D",
        type=integer(1),
        help="split the host CPU into D devices (default: one per core, unless XLA_FLAGS "
        "already sets --xla_force_host_platform_device_count); results do not depend on D",
    )
    sweep.add_argument("--no-plots", action="store_true", help="do not write the PNG plots")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar or table")
    dist = sweep.add_argument_group(
        "multi-host (jax.distributed; every process writes into the same --out)"
    )
    dist.add_argument(
        "--coordinator", metavar="HOST:PORT", help="address of process 0's coordinator"
    )
    dist.add_argument(
        "--num-processes", metavar="P", type=integer(1), help="number of processes (hosts)"
    )
    dist.add_argument("--process-id", metavar="I", type=integer(0), help="this process, 0 to P - 1")
    dist.add_argument(
        "--distributed",
        action="store_true",
        help="jax.distributed.initialize() with the cluster's auto-detected settings "
        "(SLURM, Open MPI, ...)",
    )
    sweep.set_defaults(func=_cmd_sweep)


def _initialize_distributed(args: argparse.Namespace) -> None:
    explicit = [args.coordinator, args.num_processes, args.process_id]
    if not args.distributed and all(v is None for v in explicit):
        return
    if not args.distributed and any(v is None for v in explicit):
        raise UserError(
            "--coordinator, --num-processes and --process-id go together (or use --distributed)"
        )
    if args.process_id is not None and args.process_id >= args.num_processes:
        raise UserError(
            f"--process-id {args.process_id}: must be below --num-processes {args.num_processes}"
        )
    import jax

    try:
        if args.distributed:
            jax.distributed.initialize()
        else:
            jax.distributed.initialize(
                coordinator_address=args.coordinator,
                num_processes=args.num_processes,
                process_id=args.process_id,
            )
    except (RuntimeError, ValueError) as exc:
        raise UserError(f"--coordinator: cannot start jax.distributed ({exc})") from None


def _study(args: argparse.Namespace):
    from jaxquad.multirotor.params import PRESETS
    from jaxquad.sweep import default_study, load_study

    stored = args.out / "study.toml"
    if args.config is not None:
        study = load_study(args.config)
    elif args.resume and stored.exists():
        study = load_study(stored)
    else:
        study = default_study()
    changes = {}
    for key in ("n", "duration", "dt", "seed", "controller"):
        value = getattr(args, key)
        if value is not None:
            changes[key] = value
    if args.preset is not None:
        if args.preset not in PRESETS:
            raise UserError(
                f"--preset {args.preset}: unknown preset (available: {', '.join(PRESETS)})"
            )
        changes["vehicle"] = {"preset": args.preset}
    if args.params is not None:
        if not args.params.exists():
            raise UserError(f"--params {args.params}: no such parameter file")
        changes["vehicle"] = {"params": str(args.params.resolve())}
    if args.x64:
        changes["precision"] = "float64"
    if args.gains is not None:
        from jaxquad.sweep.study import read_gains_file

        controller = changes.get("controller", study.controller)
        changes["gains"] = read_gains_file(args.gains, controller)
    elif "controller" in changes and changes["controller"] != study.controller:
        changes["gains"] = {}  # the study's gains are another controller's
    if "duration" in changes and study.hold >= changes["duration"]:
        raise UserError(
            f"--duration {changes['duration']:g}: must exceed the study's hold time "
            f"({study.hold:g} s; set [criteria] hold in a --config study)"
        )
    return study.replace(**changes) if changes else study


def _cpu_devices(args: argparse.Namespace) -> None:
    """One CPU device per core: XLA runs one device's kernels one after another, so on a
    CPU a sweep over D devices (one block each, in parallel) is up to D times faster. Must
    run before JAX starts its backends; a device count already in XLA_FLAGS is kept unless
    --cpu-devices is given."""
    flag = "--xla_force_host_platform_device_count"
    flags = os.environ.get("XLA_FLAGS", "")
    if args.cpu_devices is None and flag in flags:
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    count = args.cpu_devices or cores or 1
    kept = " ".join(f for f in flags.split() if not f.startswith(flag))
    os.environ["XLA_FLAGS"] = f"{kept} {flag}={count}".strip()


def _cmd_sweep(args: argparse.Namespace) -> int:
    if not args.no_plots:
        from jaxquad.plots import require_matplotlib

        require_matplotlib("the sweep's plots (--no-plots skips them)")
    _cpu_devices(args)  # jaxquad.XLA_FLAGS are already arranged by `import jaxquad`
    _initialize_distributed(args)
    import jax

    from jaxquad.sweep import run_sweep, summary_table

    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out}: exists and is not a folder")
    study = _study(args)
    if study.precision == "float64":
        jax.config.update("jax_enable_x64", True)
    summary = run_sweep(
        study,
        args.out,
        chunk=args.chunk,
        resume=args.resume,
        plots=not args.no_plots,
        progress=not args.quiet,
    )
    if summary is None:  # another process merges
        if not args.quiet:
            print(f"jaxquad sweep: process {jax.process_index()} finished its chunks")
        return 0
    if not args.quiet:
        print(summary_table(summary))
        files = ", ".join(
            p.name for p in sorted(args.out.iterdir()) if p.is_file() and p.name != "sweep.json"
        )
        print(f"wrote {args.out}/: {files}", file=sys.stdout)
    return 0
