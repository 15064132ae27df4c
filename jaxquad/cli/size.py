"""`jaxquad size`: momentum-theory sizing of a multirotor's rotors, motors and battery."""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from jaxquad.cli.options import integer, number
from jaxquad.errors import UserError

# --------------------------------------------------------------------------- size


def add_size_parser(sub: Any) -> None:
    """Add the `size` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "size",
        help="momentum-theory sizing: hover induced velocity and power, climb and forward speed",
        description="Size a multirotor with momentum theory: per-rotor hover induced velocity "
        "v_h = sqrt(T / (2 rho A)) with T = m g / N and A = pi R^2, the vehicle's ideal hover "
        "power N T v_h (and N T v_h / FM), hover throttle 1/TR of the maximum thrust, maximum "
        "climb rate sqrt(2 (TR - 1) m g / (rho C_d A_top)) and maximum forward speed "
        "sqrt(2 m g sqrt(TR^2 - 1) / (rho C_d A_top)). SI units.",
    )
    p.add_argument("--mass", metavar="KG", required=True, type=number("positive"), help="kg")
    p.add_argument("--rotors", metavar="N", required=True, type=integer(1), help="number of rotors")
    p.add_argument("--rotor-radius", metavar="M", required=True, type=number("positive"), help="m")
    p.add_argument(
        "--thrust-ratio",
        metavar="TR",
        required=True,
        type=number("positive"),
        help="maximum thrust over weight, > 1",
    )
    p.add_argument(
        "--top-area",
        metavar="M2",
        required=True,
        type=number("positive"),
        help="the vehicle's top (plan-view) area for the drag, m^2",
    )
    p.add_argument(
        "--rho", metavar="KG_M3", type=number("positive"), default=1.2, help="default 1.2"
    )
    p.add_argument(
        "--cd",
        metavar="CD",
        type=number("positive"),
        default=1.3,
        help="drag coefficient of the top area (default 1.3)",
    )
    p.add_argument(
        "--gravity", metavar="G", type=number("positive"), default=9.81, help="default 9.81"
    )
    p.add_argument(
        "--figure-of-merit",
        metavar="FM",
        type=number("positive"),
        default=1.0,
        help="rotor figure of merit, 0 < FM <= 1, for the hover power (default 1: ideal)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object (SI units)")
    p.set_defaults(func=_cmd_size)


def _cmd_size(args: argparse.Namespace) -> int:
    if not args.thrust_ratio > 1.0:
        raise UserError(
            f"--thrust-ratio {args.thrust_ratio:g}: must exceed 1 (the rotors must lift more "
            "than the weight)"
        )
    if not args.figure_of_merit <= 1.0:
        raise UserError(f"--figure-of-merit {args.figure_of_merit:g}: must not exceed 1")

    import dataclasses

    import jax

    from jaxquad.extras.sizing import size_multirotor

    with jax.enable_x64(True):
        sizing = size_multirotor(
            args.mass,
            args.rotors,
            args.rotor_radius,
            args.thrust_ratio,
            args.top_area,
            rho=args.rho,
            cd=args.cd,
            gravity=args.gravity,
            figure_of_merit=args.figure_of_merit,
        )
        out = {f.name: float(getattr(sizing, f.name)) for f in dataclasses.fields(sizing)}
    out["figure_of_merit"] = args.figure_of_merit
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"jaxquad size: {args.mass:g} kg, {args.rotors} rotors of radius {args.rotor_radius:g} m, "
        f"thrust ratio {args.thrust_ratio:g}, top area {args.top_area:g} m^2, "
        f"rho {args.rho:g} kg/m^3, C_d {args.cd:g}"
    )
    rows = [
        ("hover thrust per rotor", out["hover_thrust_per_rotor"], "N"),
        ("rotor disk area", out["disk_area"], "m^2"),
        ("hover induced velocity", out["hover_induced_velocity"], "m/s"),
        ("ideal hover power, per rotor", out["hover_power_ideal_per_rotor"], "W"),
        ("ideal hover power, vehicle", out["hover_power_ideal"], "W"),
    ]
    if args.figure_of_merit != 1.0:
        rows.append((f"hover power at FM {args.figure_of_merit:g}", out["hover_power"], "W"))
    rows += [
        ("hover throttle (of max thrust)", out["hover_throttle"], ""),
        ("hover rotor speed (of max)", out["hover_speed_fraction"], ""),
        ("max climb rate", out["max_climb_rate"], "m/s"),
        ("max forward speed", out["max_forward_speed"], "m/s"),
        ("  at a tilt of", math.degrees(out["max_forward_tilt"]), "deg"),
    ]
    for label, value, unit in rows:
        print(f"  {label:<32} {value:>12.6g} {unit}")
    return 0
