"""`jaxquad identify`: parameters from flight logs on the command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad._progress import Progress
from jaxquad.errors import UserError
from jaxquad.multirotor.params import params_to_dict, write_params_toml
from jaxquad.plots.fit import plot_fit
from jaxquad.sysid.fit import identify
from jaxquad.sysid.logs import ROTOR_UNITS, read_log, split_at_gaps
from jaxquad.sysid.parameters import FIT_GROUPS, fit_names
from jaxquad.sysid.result import write_fit_json

Array = jax.Array


class _Progress(Progress):
    """Progress on stderr: a tqdm bar on a terminal when tqdm is installed, else one line per
    stage."""

    def __init__(self, total: int, enabled: bool):
        super().__init__(total, enabled, terminal_only=True, desc="identify", leave=False)
        self.stage = None

    def __call__(self, stage: str, i: int, n: int, loss: float) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            if stage != "equation error" or i == 1:
                self.bar.update(1)
            self.bar.set_description(f"identify: {stage}")
            if math.isfinite(loss):
                self.bar.set_postfix_str(f"loss {loss:.6g}")
            return
        if stage != self.stage or i == n:
            self.stage = stage
            self.line(f"jaxquad identify: {stage} {i}/{n} loss {loss:.6g}")


def _motor_delay(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"--motor-delay {text}: a number of seconds or auto") from None
    if not math.isfinite(value):
        raise UserError(f"--motor-delay {text}: a number of seconds or auto")
    return value


def add_identify_parser(sub: Any) -> None:
    """Add the `identify` subcommand to an argparse subparsers object."""
    from jaxquad.cli.options import integer, motor_map, number

    p = sub.add_parser(
        "identify",
        help="fit k_thrust, k_torque, the inertia (...) to flight logs",
        description="Fit vehicle parameters to one or more flight logs (CSV or NPZ with the "
        "trajectory column names: t, w1..wR and x, y, z, qx, qy, qz, qw [vx, vy, vz, p, q, r] "
        "or the IMU columns ax, ay, az, p, q, r; rotor speeds held from each row to the next), "
        "or PX4 logs (.ulg, with ESC rotor speeds; see jaxquad convert) "
        "by equation error, then multiple-shooting output error through jaxquad's model, and "
        "report standard errors, correlations and which combinations the data identify. "
        "Computes in float64.",
    )
    p.add_argument(
        "logs", metavar="LOG", nargs="+", type=Path, help="flight log, .csv, .npz or .ulg"
    )
    group = p.add_mutually_exclusive_group()
    group.add_argument("--preset", metavar="NAME", help="prior vehicle: a preset (default seed004)")
    group.add_argument(
        "--params", metavar="FILE", type=Path, help="prior vehicle: a parameter file, TOML/JSON"
    )
    p.add_argument(
        "--fit",
        metavar="LIST",
        default="k_thrust,k_torque,inertia",
        help="comma-separated parameters to fit: " + ", ".join(FIT_GROUPS) + " (inertia is "
        "the diagonal, inertia_full all six entries; default k_thrust,k_torque,inertia); the "
        "others are known",
    )
    p.add_argument("--out", metavar="FIT.json", type=Path, required=True, help="fit JSON")
    p.add_argument(
        "--params-out", metavar="FILE.toml", type=Path, help="also write the fitted vehicle"
    )
    p.add_argument(
        "--plot", metavar="FIT.png", type=Path, help="plot measured vs predicted states and loss"
    )
    p.add_argument(
        "--rotor-units", choices=list(ROTOR_UNITS), default="rad/s", help="unit of w1..wR"
    )
    p.add_argument(
        "--rotor-timing",
        choices=["auto", "zoh", "state"],
        default="auto",
        help="zoh: row i holds on [t_i, t_i+1) (the log format); state: row i acted over "
        "[t_i-1, t_i) (a simulated trajectory); auto (default): the one that fits clearly "
        "better, else zoh",
    )
    p.add_argument(
        "--motor-delay",
        metavar="S|auto",
        default="0",
        help="s by which the rotor signal lags the other channels (ESC telemetry arrives "
        "late; at most 0.1 either way), or auto: found by the equation error (default 0)",
    )
    p.add_argument(
        "--motor-map",
        metavar="M1,M2,...",
        type=motor_map,
        help="PX4 logs (.ulg): rotor i is PX4 Motor M_i (a permutation of 1..R; default "
        "rotor i = Motor i)",
    )
    p.add_argument(
        "--imu-bias",
        action="store_true",
        help="also fit a constant accelerometer and gyroscope bias per log (needs positions "
        "and attitude in the logs; recommended for real IMUs)",
    )
    p.add_argument(
        "--loss",
        choices=["l2", "huber"],
        default="l2",
        help="l2 (default): least squares; huber: residuals beyond 1.345 noise levels count "
        "linearly, so that outliers (sensor glitches) do not pull the fit",
    )
    p.add_argument(
        "--window",
        metavar="S",
        type=number("positive"),
        default=0.4,
        help="multiple-shooting window length, s (default 0.4)",
    )
    p.add_argument(
        "--max-iterations",
        metavar="N",
        type=integer(0),
        default=30,
        help="Gauss-Newton iterations at most (default 30)",
    )
    p.add_argument(
        "--adam-steps",
        metavar="N",
        type=integer(0),
        default=10,
        help="Adam steps before Gauss-Newton (default 10)",
    )
    p.add_argument(
        "--max-rows",
        metavar="N",
        type=integer(0),
        default=12000,
        help="log rows the output-error fit uses at most, in windows spread over the logs "
        "(default 12000; 0: all)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=_cmd_identify)


def _cmd_identify(args: argparse.Namespace) -> int:
    if args.out.suffix.lower() != ".json":
        raise UserError(f"--out {args.out}: the fit must end in .json")
    if args.params_out is not None and args.params_out.suffix.lower() not in (".toml", ".json"):
        raise UserError(f"--params-out {args.params_out}: must end in .toml or .json")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UserError(f"--plot {args.plot}: plot file must end in .png")
    if args.plot is not None:
        from jaxquad.plots import require_matplotlib

        require_matplotlib("--plot")
    names = fit_names(args.fit)
    jax.config.update("jax_enable_x64", True)
    from jaxquad.multirotor.params import PRESETS, load_params, preset

    if args.params is not None:
        params = load_params(args.params, dtype=jnp.float64)
    else:
        name = args.preset or "seed004"
        if name not in PRESETS:
            raise UserError(f"--preset {name}: unknown preset (available: {', '.join(PRESETS)})")
        params = preset(name, dtype=jnp.float64)
    logs = []
    for path in args.logs:
        log = read_log(
            path, params.num_rotors, rotor_units=args.rotor_units, motor_map=args.motor_map
        )
        if path.suffix.lower() == ".ulg":  # a PX4 log's dropouts: fit the parts apart
            parts = split_at_gaps(log)
            if len(parts) != 1 and not args.quiet:
                print(f"{path}: cut at its gaps into {len(parts)} segments", file=sys.stderr)
            if not parts:
                raise UserError(f"{path}: no stretch of 20 samples without a gap")
            logs += parts
        else:
            logs.append(log)
    progress = _Progress(1 + args.adam_steps + args.max_iterations, not args.quiet)
    try:
        result = identify(
            params,
            logs,
            names,
            window=args.window,
            rotor_timing=args.rotor_timing,
            loss=args.loss,
            imu_bias=args.imu_bias,
            motor_delay=_motor_delay(args.motor_delay),
            adam_steps=args.adam_steps,
            max_iterations=args.max_iterations,
            max_rows=args.max_rows or None,
            progress=progress,
        )
    finally:
        progress.close()
    write_fit_json(result, args.out)
    if args.params_out is not None:
        try:
            if args.params_out.suffix.lower() == ".toml":
                write_params_toml(result.params, args.params_out)
            else:
                values = params_to_dict(result.params)
                if math.isinf(values["rotor_speed_max"]):
                    del values["rotor_speed_max"]  # unbounded, the default; JSON has no inf
                text = json.dumps(values, indent=2)
                args.params_out.write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            raise UserError(
                f"--params-out {args.params_out}: cannot write ({exc.strerror or exc})"
            ) from None
    if args.plot is not None:
        plot_fit(result, logs, args.plot)
    if not args.quiet:
        summary = ", ".join(
            f"{n} {v:.6g} +/- {result.stderr[n]:.2g}"
            if result.stderr[n] is not None
            else f"{n} {v:.6g}"
            for n, v in result.values.items()
        )
        print(f"jaxquad identify: {summary} ({result.seconds:.1f} s)", file=sys.stderr)
        for note in result.notes:
            print(f"jaxquad identify: note: {note}", file=sys.stderr)
    return 0
