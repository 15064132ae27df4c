"""`jaxquad simulate`: one vehicle, open loop (a scenario or a control file) or closed loop (a
controller), to a trajectory CSV or NPZ."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jaxquad.cli.options import (
    add_vehicle_options,
    integer,
    load_vehicle,
    number,
    vector,
    whole_steps,
)
from jaxquad.control.registry import CONTROLLERS
from jaxquad.errors import UserError

EXIT_DIVERGED = 3


def add_simulate_parser(sub) -> None:
    """Add the `simulate` command to the `jaxquad` subparsers."""
    sim = sub.add_parser(
        "simulate",
        help="simulate one vehicle, open or closed loop, and write its trajectory",
        description="Simulate one vehicle under a built-in scenario, a control file or a "
        "controller (closed loop, see --controller) and write the trajectory CSV (t, x, y, "
        "z, vx, vy, vz, qx, qy, qz, qw, p, q, r, w1..wR, roll, pitch, yaw) or an NPZ with the "
        "same names.",
    )
    add_vehicle_options(sim)
    source = sim.add_mutually_exclusive_group(required=True)
    source.add_argument("--scenario", metavar="NAME", help="built-in rotor speed profile: seed004")
    source.add_argument(
        "--controls",
        metavar="FILE",
        type=Path,
        help="CSV with columns t, w1..wR (rad/s), zero-order hold",
    )
    source.add_argument(
        "--controller",
        choices=CONTROLLERS,
        help="closed loop with jaxquad.control: pd (altitude and attitude), cascaded "
        "(position PID), se3 (geometric tracking), lqr (hover)",
    )
    _add_closed_loop_options(sim)
    _add_wind_options(sim)
    sim.add_argument(
        "--duration",
        metavar="S",
        required=True,
        type=number("positive"),
        help="simulated time, s",
    )
    sim.add_argument(
        "--dt", metavar="S", required=True, type=number("positive"), help="integrator step, s"
    )
    sim.add_argument(
        "--integrator",
        choices=["rk4", "euler"],
        default="rk4",
        help="fixed-step integrator (default rk4)",
    )
    sim.add_argument("--x64", action="store_true", help="compute in float64 (default float32)")
    sim.add_argument(
        "--init",
        metavar="FILE",
        type=Path,
        help="JSON with pos, vel, quat (x, y, z, w), omega, rotor_speed",
    )
    sim.add_argument(
        "--out", metavar="FILE", type=Path, required=True, help="output trajectory, .csv or .npz"
    )
    sim.add_argument(
        "--plot",
        metavar="FILE.png",
        type=Path,
        help="also plot the states against time and the 3D path",
    )
    sim.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    if args.out.suffix.lower() not in (".csv", ".npz"):
        raise UserError(f"--out {args.out}: output must end in .csv or .npz")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UserError(f"--plot {args.plot}: plot file must end in .png")
    if args.plot is not None:
        from jaxquad.plots import require_matplotlib

        require_matplotlib("--plot")
    steps = whole_steps(args.duration, args.dt)
    _check_wind_options(args)
    if args.controller is None:
        for name in _CLOSED_LOOP_OPTIONS:
            if getattr(args, name) is not None:
                raise UserError(f"--{name}: only with --controller")

    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from jaxquad.control.scenarios import scenario
    from jaxquad.integrate import is_finite, rollout
    from jaxquad.io import (
        controls_to_steps,
        read_controls,
        read_init,
        trajectory_columns,
        trajectory_table,
        write_trajectory,
    )
    from jaxquad.multirotor.dynamics import hover_state

    # float32 unless --x64, also where the calling process has enabled x64 itself.
    params = load_vehicle(args, dtype=jnp.float64 if args.x64 else jnp.float32)
    num_rotors = params.num_rotors
    reference, start = None, {}
    if args.controls is not None:
        t_rows, w_rows = read_controls(args.controls, num_rotors)
        commands = jnp.asarray(controls_to_steps(t_rows, w_rows, steps, args.dt))
        first = commands[0]
    elif args.scenario is not None:
        commands = scenario(args.scenario, params)
        first = commands.at(0.0)
    else:
        commands, reference, start = _closed_loop(args, params)
        first = hover_state(params).rotor_speed
    init = read_init(args.init, num_rotors) if args.init is not None else {}
    init = {**start, **init}
    dtype = params.mass.dtype
    base = hover_state(params)
    state0 = base.replace(
        pos=jnp.asarray(init.get("pos", np.zeros(3)), dtype),
        vel=jnp.asarray(init.get("vel", np.zeros(3)), dtype),
        quat=jnp.asarray(init.get("quat", np.array([0.0, 0.0, 0.0, 1.0])), dtype),
        omega=jnp.asarray(init.get("omega", np.zeros(3)), dtype),
        rotor_speed=jnp.asarray(init["rotor_speed"], dtype)
        if "rotor_speed" in init
        else jnp.asarray(first, dtype),
    )
    wind = _wind(args, dtype)
    if wind is not None and not (params.terms.drag or params.terms.rotor_drag):
        print(
            "jaxquad simulate: the vehicle has no drag or rotor_drag, so the wind does not act "
            "on it",
            file=sys.stderr,
        )
    states = rollout(
        params, state0, commands, args.dt, method=args.integrator, steps=steps, wind=wind
    )
    t = np.arange(steps + 1) * args.dt
    write_trajectory(args.out, t, states)
    if args.plot is not None:
        from jaxquad.plots import plot_trajectory

        label = args.params.name if args.params is not None else (args.preset or "seed004")
        try:
            plot_trajectory(
                trajectory_table(t, states),
                trajectory_columns(num_rotors),
                args.plot,
                title=f"jaxquad simulate: {label}, {args.integrator}, dt {args.dt:g} s",
            )
        except OSError as exc:
            raise UserError(f"--plot {args.plot}: cannot write ({exc.strerror or exc})") from None
    finite = np.asarray(is_finite(states))
    if not finite.all():
        k = int(np.argmin(finite))
        print(
            f"jaxquad simulate: the state became non-finite at t = {t[k]:g} s "
            f"(written to {args.out} as NaN)",
            file=sys.stderr,
        )
        return EXIT_DIVERGED
    if reference is not None:
        ref = np.asarray(jax.jit(jax.vmap(lambda tt: reference(tt).pos))(jnp.asarray(t, dtype)))
        error = np.linalg.norm(np.asarray(states.pos) - ref, axis=-1)
        print(
            f"jaxquad simulate: --controller {args.controller}: position error against the "
            f"reference: max {error.max():.4g} m, final {error[-1]:.4g} m"
        )
    return 0


# --------------------------------------------------------------------------- wind


def _add_wind_options(sim: argparse.ArgumentParser) -> None:
    group = sim.add_argument_group(
        "wind",
        "The velocity of the air, world frame (ENU), m/s: body and rotor drag act on the "
        "vehicle's velocity relative to it. The options add up.",
    )
    group.add_argument("--wind", metavar="VX,VY,VZ", type=vector(3), help="steady (mean) wind, m/s")
    group.add_argument(
        "--turbulence",
        choices=("light", "moderate", "severe"),
        help="Dryden turbulence about the mean wind (MIL-HDBK-1797 low-altitude levels: wind "
        "at 6 m of 15, 30, 45 kt)",
    )
    group.add_argument(
        "--gust",
        metavar="T0,DURATION,VX,VY,VZ",
        type=vector(5),
        help="a 1-cosine gust from T0 for DURATION s, peak VX,VY,VZ m/s",
    )
    group.add_argument(
        "--seed",
        metavar="K",
        type=integer(0),
        help="seed of the turbulence (default 0; the same seed gives the same field)",
    )


def _check_wind_options(args: argparse.Namespace) -> None:
    if args.gust is not None and not args.gust[1] > 0:
        raise UserError(f"--gust: DURATION must be positive, got {args.gust[1]:g}")
    if args.seed is not None and args.turbulence is None:
        raise UserError("--seed: only with --turbulence (nothing else is random)")


def _wind(args: argparse.Namespace, dtype):
    """The wind model of the options (None in calm air)."""
    import jax.numpy as jnp

    from jaxquad import wind as air

    parts = []
    mean = args.wind or (0.0, 0.0, 0.0)
    if args.turbulence is not None:
        parts.append(air.dryden(mean, turbulence=args.turbulence, key=args.seed or 0, dtype=dtype))
    elif args.wind is not None:
        parts.append(air.ConstantWind(jnp.asarray(mean, dtype)))
    if args.gust is not None:
        parts.append(air.Gust.from_values(args.gust, dtype))
    return air.combine(parts)


# --------------------------------------------------------------------------- closed loop

_CLOSED_LOOP_OPTIONS = (
    "trajectory",
    "radius",
    "height",
    "center",
    "start",
    "end",
    "rate",
    "gains",
)


def _add_closed_loop_options(sim: argparse.ArgumentParser) -> None:
    """`simulate` options of the closed loop; the trajectory options are those of `track`."""

    group = sim.add_argument_group(
        "closed loop (with --controller)",
        "The reference runs over --duration, as in `jaxquad track`: circle (one lap of "
        "--radius at --height around --center, from (cx + R, cy, H)), lemniscate, line "
        "(--start to --end), waypoints FILE.csv (columns t, x, y, z), or hover (default: "
        "rest at (cx, cy, --height), default the origin). The vehicle starts at rest at the "
        "reference's start unless --init says otherwise. pd and lqr hold a hover only.",
    )
    group.add_argument(
        "--trajectory",
        metavar=("KIND", "FILE"),
        nargs="+",
        help="hover (default), circle, line, lemniscate, or waypoints FILE.csv",
    )
    group.add_argument(
        "--radius",
        metavar="M",
        type=number("positive"),
        help="circle radius; lemniscate half-width (m)",
    )
    group.add_argument("--height", metavar="M", type=number("any"), help="altitude z (m)")
    group.add_argument(
        "--center", metavar="X,Y", type=vector(2), help="horizontal centre (m, default 0,0)"
    )
    group.add_argument("--start", metavar="X,Y,Z", type=vector(3), help="line start (m)")
    group.add_argument("--end", metavar="X,Y,Z", type=vector(3), help="line end (m)")
    group.add_argument(
        "--rate",
        metavar="HZ",
        type=number("positive"),
        help="discrete controller rate, sample and hold (default: at every integrator "
        "stage); 1/rate must be a whole number of --dt",
    )
    group.add_argument(
        "--gains",
        metavar="FILE",
        type=Path,
        help="the controller's gains from a TOML file's [controller] gains = {...} (as "
        "jaxquad tune writes them; default: gains from the vehicle)",
    )


def _closed_loop(args: argparse.Namespace, params):
    """(policy, reference, start) of `simulate --controller`: start holds the default initial
    pos and vel (the reference's at t = 0)."""
    import jax.numpy as jnp
    import numpy as np

    from jaxquad import trajectory as traj
    from jaxquad.control import make_controller, sample_and_hold

    dtype = params.mass.dtype
    kind = args.trajectory[0] if args.trajectory else "hover"
    if kind == "hover":
        if len(args.trajectory or ()) > 1:
            raise UserError(f"--trajectory hover: takes no file (got {args.trajectory[1]!r})")
        for key in ("radius", "start", "end"):
            if getattr(args, key) is not None:
                raise UserError(f"--{key}: not used by --trajectory hover")
        cx, cy = args.center or (0.0, 0.0)
        reference = traj.hover((cx, cy, args.height or 0.0), args.duration, dtype=dtype)
    else:
        from jaxquad.cli.track import build_trajectory, check_kind

        kind = check_kind(args)
        if args.controller in ("pd", "lqr"):
            raise UserError(
                f"--controller {args.controller}: holds a hover only (use --trajectory hover, "
                f"or --controller cascaded or se3 to track a {kind})"
            )
        try:
            reference, _ = build_trajectory(args, kind)
        except UserError:
            raise
        except ValueError as exc:
            raise UserError(f"--trajectory {kind}: {exc}") from None
    try:
        policy = make_controller(args.controller, params, reference)
    except ValueError as exc:
        raise UserError(f"--controller {args.controller}: {exc}") from None
    if args.gains is not None:
        from jaxquad.sweep.recorder import set_gains
        from jaxquad.sweep.study import read_gains_file

        gains = read_gains_file(args.gains, args.controller)
        policy = set_gains(policy, gains, dtype)
    if args.rate is not None:
        ratio = 1.0 / (args.rate * args.dt)
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio:
            raise UserError(
                f"--rate {args.rate:g}: the period 1/rate must be a whole number of "
                f"--dt {args.dt:g} steps"
            )
        policy = sample_and_hold(policy, args.rate, dtype)
    ref0 = reference(jnp.zeros((), dtype))
    start = {"pos": np.asarray(ref0.pos), "vel": np.asarray(ref0.vel)}
    return policy, reference, start
