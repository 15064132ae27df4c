"""`jaxquad ground`: the planar single-track car on a turn, to a CSV (and a plot)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from jaxquad.cli.options import number
from jaxquad.cli.size import add_size_parser
from jaxquad.errors import UserError

__all__ = ["add_ground_parser", "add_size_parser"]

KMH = 1.0 / 3.6  # m/s per km/h
MAX_STEPS = 10_000_000
GROUND_COLUMNS = [
    "t",
    "x",
    "y",
    "yaw",
    "v",
    "yaw_rate",
    "steer",
    "F_traction",
    "F_front",
    "F_rear",
    "motor_torque",
]
# How each car field is named in messages.
_CAR_OPTIONS = {
    "mass": "--mass",
    "yaw_inertia": "--yaw-inertia",
    "wheelbase": "--wheelbase",
    "cg_to_rear": "--cg-to-rear",
    "wheel_radius": "--wheel-radius",
    "wheel_inertia": "--wheel-inertia",
}
# Relative mismatch allowed between --turn-radius and the radius implied by --steer-deg.
STEER_RADIUS_TOLERANCE = 5e-3


# --------------------------------------------------------------------------- ground


def add_ground_parser(sub: Any) -> None:
    """Add the `ground` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "ground",
        help="drive the single-track car on a curve and write speeds, forces and motor torque",
        description="Drive a rear-wheel-drive single-track car (no-slip kinematics) on a circle "
        "of the rear axle, at constant speed or accelerating, and write the CSV columns "
        + ", ".join(GROUND_COLUMNS)
        + " (SI: s, m, rad, m/s, rad/s, N, N m). Forces: F_traction along the car at the rear "
        "wheel, F_front perpendicular to the steered front wheel, F_rear sideways at the rear "
        "wheel (left positive); motor_torque at the driven wheels. The car turns left from the "
        "origin, heading along +x.",
    )
    car = p.add_argument_group("car (SI; required unless --preset gives them)")
    car.add_argument(
        "--preset",
        choices=["example", "lecture"],
        metavar="NAME",
        help="example: the example car of the course notes (lecture: its former name): "
        "m 1300 kg, yaw inertia 2500 kg m^2, wheelbase 2.5 m, "
        "cg-to-rear 1.3 m, wheel radius 0.3367 m (the options below override it)",
    )
    car.add_argument("--mass", metavar="KG", type=number(), help="mass, kg")
    car.add_argument(
        "--yaw-inertia",
        metavar="KG_M2",
        type=number(),
        help="moment of inertia about the vertical axis through the centre of mass, kg m^2",
    )
    car.add_argument("--wheelbase", metavar="M", type=number(), help="axle to axle, m")
    car.add_argument(
        "--cg-to-rear",
        metavar="M",
        type=number(),
        help="centre of mass ahead of the rear axle, m (0 < value < wheelbase)",
    )
    car.add_argument("--wheel-radius", metavar="M", type=number(), help="driven wheel radius, m")
    car.add_argument(
        "--wheel-inertia",
        metavar="KG_M2",
        type=number(),
        help="spin inertia of the driven axle, kg m^2 (default 0: neglected)",
    )
    drive = p.add_argument_group("drive")
    drive.add_argument(
        "--turn-radius",
        metavar="M",
        type=number("positive"),
        help="radius of the rear axle's circle, m: tan(steer) = wheelbase / radius",
    )
    drive.add_argument(
        "--steer-deg",
        metavar="DEG",
        type=number(),
        help="steering angle, degrees, 0 < steer < 90 (instead of --turn-radius; if both "
        f"are given they must agree within {100 * STEER_RADIUS_TOLERANCE:g} %%)",
    )
    drive.add_argument(
        "--speed-kmh",
        metavar="V",
        required=True,
        type=number("positive"),
        help="initial rear-axle speed, km/h",
    )
    drive.add_argument(
        "--accel",
        metavar="A",
        type=number(),
        help="acceleration along the car, m/s^2, non-zero (default: constant speed)",
    )
    drive.add_argument(
        "--until-kmh",
        metavar="V",
        type=number("positive"),
        help="stop accelerating at this speed, km/h, then hold it (needs --accel)",
    )
    drive.add_argument(
        "--duration",
        metavar="S",
        type=number("positive"),
        help="simulated time, s (default: the acceleration phase plus one lap at the final "
        "speed; required for --accel without --until-kmh)",
    )
    drive.add_argument(
        "--dt",
        metavar="S",
        type=number("positive"),
        default=0.01,
        help="RK4 step, s (default 0.01); the instant --until-kmh is reached is added as a sample",
    )
    p.add_argument("--out", metavar="FILE.csv", type=Path, required=True, help="output CSV")
    p.add_argument(
        "--plot", metavar="FILE.png", type=Path, help="also plot the path, speed and forces"
    )
    p.set_defaults(func=_cmd_ground)


def _car_values(args: argparse.Namespace) -> dict[str, float]:
    from jaxquad.extras.ground import EXAMPLE_CAR, validate_car

    values: dict[str, float] = dict(EXAMPLE_CAR) if args.preset in ("example", "lecture") else {}
    for field, option in _CAR_OPTIONS.items():
        given = getattr(args, field)
        if given is not None:
            values[field] = given
        elif field not in values and field != "wheel_inertia":
            raise UserError(f"{option}: required (or give --preset example)")
    values.setdefault("wheel_inertia", 0.0)
    validate_car(values, _CAR_OPTIONS)
    return values


def _steer(args: argparse.Namespace, wheelbase: float) -> tuple[float, float]:
    """(steer rad, rear-axle turn radius m) from --turn-radius and/or --steer-deg."""
    if args.steer_deg is not None and not 0.0 < args.steer_deg < 90.0:
        raise UserError(f"--steer-deg {args.steer_deg:g}: must lie between 0 and 90 degrees")
    if args.turn_radius is None and args.steer_deg is None:
        raise UserError("--turn-radius: required (or give --steer-deg)")
    if args.turn_radius is None:
        steer = math.radians(args.steer_deg)
        return steer, wheelbase / math.tan(steer)
    radius = args.turn_radius
    steer = math.atan2(wheelbase, radius)
    if args.steer_deg is not None:
        implied = wheelbase / math.tan(math.radians(args.steer_deg))
        if abs(implied - radius) > STEER_RADIUS_TOLERANCE * radius:
            raise UserError(
                f"--steer-deg {args.steer_deg:g}: puts the rear axle on a {implied:.4g} m circle "
                f"with wheelbase {wheelbase:g} m, not --turn-radius {radius:g} "
                f"(radius = wheelbase / tan(steer); {radius:g} m needs "
                f"{math.degrees(steer):.4f} deg)"
            )
    return steer, radius


def _speed_profile(args: argparse.Namespace, radius: float) -> tuple[float, float, Any, float]:
    """(speed m/s, accel m/s^2, until m/s or None, duration s) after checking the options."""
    speed = args.speed_kmh * KMH
    accel = args.accel
    until = None if args.until_kmh is None else args.until_kmh * KMH
    if until is not None and accel is None:
        raise UserError("--until-kmh: needs --accel (the acceleration that reaches it)")
    if accel is not None and accel == 0.0:
        raise UserError("--accel 0: must be non-zero (leave it out for constant speed)")
    ramp = 0.0
    if accel is None:
        accel = 0.0
        final = speed
    elif until is not None:
        if (until - speed) * accel <= 0:
            direction = "above" if accel > 0 else "below"
            raise UserError(
                f"--until-kmh {args.until_kmh:g}: must lie {direction} --speed-kmh "
                f"{args.speed_kmh:g} for --accel {accel:g}"
            )
        ramp = (until - speed) / accel
        final = until
    else:
        if args.duration is None:
            raise UserError("--duration: required with --accel but no --until-kmh")
        final = speed + accel * args.duration
        if final <= 0:
            raise UserError(
                f"--accel {accel:g}: the speed falls to zero within --duration "
                f"{args.duration:g} (give --until-kmh)"
            )
    duration = args.duration
    if duration is None:
        duration = ramp + 2.0 * math.pi * radius / final
    return speed, accel, until, duration


def _cmd_ground(args: argparse.Namespace) -> int:
    if args.out.suffix.lower() != ".csv":
        raise UserError(f"--out {args.out}: output must end in .csv")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UserError(f"--plot {args.plot}: plot file must end in .png")
    if args.plot is not None:
        from jaxquad.plots import require_matplotlib

        require_matplotlib("--plot")
    values = _car_values(args)
    steer, radius = _steer(args, values["wheelbase"])
    speed, accel, until, duration = _speed_profile(args, radius)
    if args.dt > duration:
        raise UserError(f"--dt {args.dt:g}: longer than --duration {duration:g}")
    if duration / args.dt > MAX_STEPS:
        raise UserError(
            f"--dt {args.dt:g}: {duration / args.dt:.3g} steps over {duration:g} s "
            f"(at most {MAX_STEPS:g}); take a longer step"
        )

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxquad.extras.ground import CarCommand, car_state, make_car, ramp_schedule, simulate_car
    from jaxquad.io import _atomic_write

    dts, accels = ramp_schedule(speed, accel, until, duration, args.dt)
    with jax.enable_x64(True):
        f64 = jnp.float64
        car = make_car(**values, dtype=f64)
        state0 = car_state(speed=speed, steer=steer, dtype=f64)
        commands = CarCommand(accel=jnp.asarray(accels, f64), steer_rate=jnp.zeros(len(dts), f64))
        run = simulate_car(car, state0, commands, jnp.asarray(dts, f64))
        s, f = run.state, run.forces
        yaw_rate = s.speed * jnp.tan(s.steer) / car.wheelbase
        table = np.column_stack(
            [
                np.asarray(x, dtype=np.float64)
                for x in (
                    run.t,
                    s.x,
                    s.y,
                    s.yaw,
                    s.speed,
                    yaw_rate,
                    s.steer,
                    f.traction,
                    f.front,
                    f.rear,
                    f.motor_torque,
                )
            ]
        )

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            fh.write(",".join(GROUND_COLUMNS) + "\n")
            np.savetxt(fh, table, delimiter=",", fmt="%.17g")

    try:
        _atomic_write(args.out, write)
    except OSError as exc:
        raise UserError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None
    title = (
        f"jaxquad ground: rear axle on R = {radius:.4g} m (steer {math.degrees(steer):.4g} deg), "
        f"{args.speed_kmh:g} km/h"
        + (f", {accel:g} m/s^2" if accel else "")
        + (f" until {args.until_kmh:g} km/h" if until is not None else "")
    )
    if args.plot is not None:
        try:
            _plot_ground(table, args.plot, title)
        except OSError as exc:
            raise UserError(f"--plot {args.plot}: cannot write ({exc.strerror or exc})") from None
    print(title)
    col = {name: table[:, i] for i, name in enumerate(GROUND_COLUMNS)}
    for label, k in (("start", 0), ("end", -1)):
        print(
            f"  {label}: t {col['t'][k]:.4g} s, v {col['v'][k] / KMH:.4g} km/h, "
            f"F_traction {col['F_traction'][k]:.6g} N, F_front {col['F_front'][k]:.6g} N, "
            f"F_rear {col['F_rear'][k]:.6g} N, motor_torque {col['motor_torque'][k]:.6g} N m"
        )
    return 0


def _plot_ground(table: Any, path: Path, title: str) -> None:
    import numpy as np

    from jaxquad.plots import _pyplot

    plt = _pyplot()
    col = {name: table[:, i] for i, name in enumerate(GROUND_COLUMNS)}
    t = col["t"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), layout="constrained")
    ax = axes[0, 0]
    ax.plot(col["x"], col["y"], color="C0")
    ax.scatter([col["x"][0]], [col["y"][0]], color="C2", label="start", zorder=3)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("rear axle path")
    ax.legend(loc="best", fontsize="small")
    ax = axes[0, 1]
    ax.plot(t, col["v"] * 3.6, label="v [km/h]")
    ax.plot(t, np.degrees(col["yaw_rate"]), label="yaw rate [deg/s]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="best", fontsize="small")
    ax = axes[1, 0]
    for name in ("F_traction", "F_front", "F_rear"):
        ax.plot(t, col[name] / 1e3, label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("force [kN]")
    ax.legend(loc="best", fontsize="small")
    ax = axes[1, 1]
    ax.plot(t, col["motor_torque"], color="C3")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("motor torque at the wheels [N m]")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
