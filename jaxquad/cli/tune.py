"""`jaxquad tune`: a study's controller gains tuned by gradient descent through Monte-Carlo
batches, and compared before and after on held-out vehicles."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from jaxquad.errors import UserError


def add_tune_parser(sub: Any) -> None:
    """Add the `tune` subcommand to an argparse subparsers object."""
    from jaxquad.cli.options import integer

    p = sub.add_parser(
        "tune",
        help="tune a controller's gains by gradient descent over Monte-Carlo vehicles",
        description="Tune the gains of a study's controller (its [tune] table: the gains, "
        "their bounds, the objective's weights, the batch and the optimiser) to minimise the "
        "mean over a batch of drawn vehicles of the integrated squared position error, tilt "
        "and rotor effort, with gradients from one reverse pass through the closed-loop "
        "rollout; then sweep the study's own vehicles (held out) with the default and the "
        "tuned gains. Writes DIR/gains.toml (for sweep/simulate --gains), DIR/study.toml, "
        "DIR/summary.json, DIR/history.csv and the plots loss.png and histograms.png, "
        "iteration by iteration (--resume continues a killed tune).",
    )
    p.add_argument("--config", metavar="STUDY.toml", type=Path, help="study (default: built in)")
    p.add_argument("--out", metavar="DIR", type=Path, required=True, help="output folder")
    p.add_argument(
        "--baseline",
        choices=["none", "random", "cma"],
        help="a gradient-free optimiser of the same objective on the same vehicle-steps "
        "(cma needs the cma package: pip install 'jaxquad[tune]'; default: the study's, none)",
    )
    p.add_argument("--iterations", metavar="N", type=integer(1), help="optimiser iterations")
    p.add_argument("--batch", metavar="N", type=integer(1), help="vehicles per iteration")
    p.add_argument("--eval-n", metavar="N", type=integer(1), help="held-out vehicles")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the unfinished tune in --out after its last iteration (same --config "
        "and options)",
    )
    p.add_argument("--x64", action="store_true", help="compute in float64")
    p.add_argument("--no-plots", action="store_true", help="do not write the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table")
    p.set_defaults(func=_cmd_tune)


def comparison_table(summary: dict[str, Any]) -> str:
    """Before / after on the held-out vehicles, as printed by `jaxquad tune`."""
    rows = [
        ("recovered", "recovered", "%"),
        ("diverged", "diverged", "%"),
        ("settle_time", "mean settle time", "s"),
        ("position_error_integral", "mean integral |e| dt", "m s"),
        ("altitude_lost", "mean altitude lost", "m"),
        ("final_error", "mean final error", "m"),
        ("objective", "objective", ""),
    ]
    before, after = summary["before"], summary["after"]
    base = (summary.get("baseline") or {}).get("heldout")
    head = (
        f"{'held out (' + str(summary['eval_n']) + ' vehicles)':<28} {'default':>10} {'tuned':>10}"
    )
    head += f" {'change':>8}" + (f" {summary['baseline']['method']:>10}" if base else "")
    lines = [head]

    def cell(x, unit):
        if x is None:
            return f"{'-':>10}"
        return f"{100 * x:>9.2f}%" if unit == "%" else f"{x:>10.4g}"

    for key, label, unit in rows:
        change = summary["change"].get(key)
        line = f"{label + (' [' + unit + ']' if unit and unit != '%' else ''):<28}"
        line += f" {cell(before.get(key), unit)} {cell(after.get(key), unit)}"
        line += f" {'' if change is None or unit == '%' else f'{100 * change:+.1f}%':>8}"
        if base:
            line += f" {cell(base.get(key), unit)}"
        lines.append(line)
    return "\n".join(lines)


def _cmd_tune(args: argparse.Namespace) -> int:
    import dataclasses

    from jaxquad.cli.sweep import _cpu_devices

    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out}: exists and is not a folder")
    args.cpu_devices = None
    _cpu_devices(args)  # the held-out sweeps run on every core
    import jax

    from jaxquad.sweep import default_study, load_study
    from jaxquad.tuning import read_tune_table, tune, tune_config

    if args.config is not None:
        study = load_study(args.config)
        table = read_tune_table(args.config)
    else:
        study, table = default_study(), {}
    if args.x64:
        study = study.replace(precision="float64")
    if study.precision == "float64":
        jax.config.update("jax_enable_x64", True)
    config = tune_config(table, study.controller, str(args.config) if args.config else None)
    changes = {
        k: getattr(args, a)
        for k, a in (("baseline", "baseline"), ("iterations", "iterations"), ("batch", "batch"))
        if getattr(args, a) is not None
    }
    if args.eval_n is not None:
        changes["eval_n"] = args.eval_n
    config = dataclasses.replace(config, **changes)
    result = tune(
        study,
        config,
        args.out,
        progress=not args.quiet,
        plots=not args.no_plots,
        resume=args.resume,
    )
    if not args.quiet:
        print(comparison_table(result.summary))
        print(f"jaxquad tune: tuned gains in {args.out / 'gains.toml'}", file=sys.stderr)
    return 0
