"""`jaxquad track`: the reference states and feed-forward rotor speeds of a trajectory.

The output is the trajectory CSV (or NPZ) of the other commands: row i holds the reference
state at t_i = i dt (position, velocity, attitude, body rates, Euler angles) and, in w1..wR,
the rotor speed command to hold over [t_i, t_i+1) (zero-order hold; see
`jaxquad.feedforward_commands`), so that replaying the w columns open loop from the first
row's state flies the trajectory.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from jaxquad.cli.options import add_vehicle_options, load_vehicle, number, vector, whole_steps
from jaxquad.errors import UserError

__all__ = ["add_track_parser"]

KINDS = ("circle", "line", "lemniscate", "waypoints")

# Which geometry options each kind takes (anything else given is refused).
_OPTIONS = {
    "circle": {"radius", "height", "center"},
    "lemniscate": {"radius", "height", "center"},
    "line": {"start", "end"},
    "waypoints": set(),
}
_REQUIRED = {
    "circle": ("radius", "height"),
    "lemniscate": ("radius", "height"),
    "line": ("start", "end"),
    "waypoints": (),
}


def add_track_parser(sub: Any) -> None:
    """Add the `track` command to the `jaxquad` subparsers."""

    track = sub.add_parser(
        "track",
        help="reference states and feed-forward rotor speeds of a trajectory",
        description=(
            "Inverse dynamics (differential flatness) of a reference trajectory: write its "
            "reference states and the feed-forward rotor speeds that fly it open loop, as the "
            "trajectory CSV (t, x, y, z, vx, vy, vz, qx, qy, qz, qw, p, q, r, w1..wR, roll, "
            "pitch, yaw; or an NPZ with the same names), T/dt + 1 rows. Row i holds the "
            "reference state at t_i = i dt; its w1..wR are the rotor speed commands to hold "
            "over [t_i, t_i+1) (zero-order hold), chosen so that each step receives the "
            "reference's thrust and torque impulse (see jaxquad.feedforward_commands). "
            "Trajectories start and end at rest with the profile s(tau) = 35 tau^4 - 84 tau^5 "
            "+ 70 tau^6 - 20 tau^7, tau = t/T; yaw stays 0. Computed in float64."
        ),
        epilog=(
            "kinds: circle: one counter-clockwise lap (seen from above) of radius --radius at "
            "height --height around --center, starting at (cx + R, cy, H). lemniscate: one "
            "figure eight (lemniscate of Bernoulli) of half-width --radius at --height, "
            "starting at (cx + R, cy, H). line: from --start to --end. waypoints FILE: the "
            "minimum-snap trajectory through the rows of a CSV with columns t, x, y, z (t "
            "increasing, the first >= 0), at rest at the first and last point; --duration "
            "defaults to the last t and may extend it (hovering at the last point)."
        ),
    )
    add_vehicle_options(track)
    track.add_argument(
        "--trajectory",
        metavar=("KIND", "FILE"),
        nargs="+",
        required=True,
        help="circle, line, lemniscate, or waypoints FILE.csv (columns t, x, y, z)",
    )
    track.add_argument(
        "--radius",
        metavar="M",
        type=number("positive"),
        help="circle radius; lemniscate half-width (m)",
    )
    track.add_argument(
        "--height", metavar="M", type=number("any"), help="circle/lemniscate altitude z (m)"
    )
    track.add_argument(
        "--center",
        metavar="X,Y",
        type=vector(2),
        help="circle/lemniscate centre (m, default 0,0)",
    )
    track.add_argument("--start", metavar="X,Y,Z", type=vector(3), help="line start (m)")
    track.add_argument("--end", metavar="X,Y,Z", type=vector(3), help="line end (m)")
    track.add_argument(
        "--duration",
        metavar="S",
        type=number("positive"),
        help="duration T of the trajectory, s (required except for waypoints)",
    )
    track.add_argument(
        "--dt",
        metavar="S",
        required=True,
        type=number("positive"),
        help="sample and hold interval, s (the duration must be a whole number of them)",
    )
    track.add_argument(
        "--out", metavar="FILE", type=Path, required=True, help="output trajectory, .csv or .npz"
    )
    track.add_argument(
        "--plot",
        metavar="FILE.png",
        type=Path,
        help="also plot the reference states, feed-forward rotor speeds and 3D path",
    )
    track.set_defaults(func=_cmd_track)


def _read_waypoints(path: str) -> tuple[Any, Any]:
    """(t (K,), points (K, 3)) of a waypoint CSV with columns t, x, y, z."""
    import numpy as np

    from jaxquad.io import read_csv_table_lines

    option = "--trajectory waypoints"
    name = f"{option} {path}"
    header, data, lines = read_csv_table_lines(path, option)
    expected = ["t", "x", "y", "z"]
    missing = [c for c in expected if c not in header]
    if missing:
        raise UserError(f"{name}: line 1: missing column '{missing[0]}' (expected t, x, y, z)")
    extra = [c for c in header if c not in expected]
    if extra:
        raise UserError(f"{name}: line 1: unknown column '{extra[0]}' (expected t, x, y, z)")
    t = data[:, header.index("t")]
    points = data[:, [header.index(c) for c in "xyz"]]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        line = int(lines[bad[0] + 1])
        raise UserError(f"{name}: line {line}: time does not increase (t = {t[bad[0] + 1]:g})")
    if t[0] < 0:
        raise UserError(f"{name}: line {int(lines[0])}: the first time must be >= 0")
    if t.size < 2:
        raise UserError(f"{name}: needs at least two waypoints")
    return t, points


def build_trajectory(args: argparse.Namespace, kind: str):
    from jaxquad import trajectory as traj

    given = {
        k for k in ("radius", "height", "center", "start", "end") if getattr(args, k) is not None
    }
    for key in sorted(given - _OPTIONS[kind]):
        raise UserError(f"--{key}: not used by --trajectory {kind}")
    for key in _REQUIRED[kind]:
        if getattr(args, key) is None:
            raise UserError(f"--{key}: required for --trajectory {kind}")
    if kind == "waypoints":
        t, points = _read_waypoints(args.trajectory[1])
        if args.duration is not None and args.duration < t[-1]:
            raise UserError(
                f"--duration {args.duration:g}: shorter than the last waypoint time {t[-1]:g}"
            )
        return traj.min_snap(points, t), float(args.duration or t[-1])
    if args.duration is None:
        raise UserError(f"--duration: required for --trajectory {kind}")
    center = args.center or (0.0, 0.0)
    if kind == "circle":
        return traj.circle(args.radius, args.height, args.duration, center), args.duration
    if kind == "lemniscate":
        return traj.lemniscate(args.radius, args.height, args.duration, center), args.duration
    return traj.line(args.start, args.end, args.duration), args.duration


def check_kind(args: argparse.Namespace) -> str:
    kind, *rest = args.trajectory
    if kind not in KINDS:
        raise UserError(f"--trajectory {kind}: unknown kind (choose from {', '.join(KINDS)})")
    if kind == "waypoints" and len(rest) != 1:
        raise UserError("--trajectory waypoints: expected one waypoint file, FILE.csv")
    if kind != "waypoints" and rest:
        raise UserError(f"--trajectory {kind}: takes no file (got {rest[0]!r})")
    return kind


def _first_time(flags: Any, t: Any) -> float | None:
    import numpy as np

    flags = np.asarray(flags)
    return float(t[int(np.argmax(flags))]) if flags.any() else None


def _cmd_track(args: argparse.Namespace) -> int:

    if args.out.suffix.lower() not in (".csv", ".npz"):
        raise UserError(f"--out {args.out}: output must end in .csv or .npz")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UserError(f"--plot {args.plot}: plot file must end in .png")
    if args.plot is not None:
        from jaxquad.plots import require_matplotlib

        require_matplotlib("--plot")
    kind = check_kind(args)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from jaxquad.io import trajectory_columns, trajectory_table, write_trajectory
    from jaxquad.trajectory.flatness import feedforward_table

    params = load_vehicle(args, dtype=jnp.float64)
    trajectory, duration = build_trajectory(args, kind)
    steps = whole_steps(duration, args.dt)
    t = np.arange(steps + 1) * args.dt
    ff = feedforward_table(params, trajectory, args.dt, steps + 1)
    inv, commands = ff.inverse, ff.commands
    # The CSV's w columns are the commands (zero-order hold), not the rotor states.
    states = ff.states().replace(rotor_speed=commands)
    table = trajectory_table(t, states)
    if not np.all(np.isfinite(table)):
        raise UserError(
            f"--trajectory {kind}: the inverse dynamics is not finite "
            f"(from t = {_first_time(~np.isfinite(table).all(axis=1), t):g} s)"
        )
    write_trajectory(args.out, t, states)
    if args.plot is not None:
        from jaxquad.plots import plot_trajectory

        label = args.params.name if args.params is not None else (args.preset or "seed004")
        try:
            plot_trajectory(
                table,
                trajectory_columns(params.num_rotors),
                args.plot,
                title=f"jaxquad track: {kind}, {label}, dt {args.dt:g} s",
            )
        except OSError as exc:
            raise UserError(f"--plot {args.plot}: cannot write ({exc.strerror or exc})") from None

    clipped = _first_time(inv.clipped, t)
    if clipped is not None:
        print(
            f"jaxquad track: warning: infeasible for this vehicle: a rotor would need negative "
            f"thrust from t = {clipped:g} s (clipped to 0; written to {args.out})",
            file=sys.stderr,
        )
    if params.terms.saturation:
        w = np.asarray(commands)
        lo, hi = float(params.rotor_speed_min), float(params.rotor_speed_max)
        outside = _first_time(np.any((w < lo) | (w > hi), axis=1), t)
        if outside is not None:
            print(
                f"jaxquad track: warning: infeasible for this vehicle: rotor speeds outside "
                f"[{lo:g}, {hi:g}] rad/s from t = {outside:g} s (written to {args.out})",
                file=sys.stderr,
            )
    if params.terms.rotor_drag:
        print(
            "jaxquad track: warning: the feed-forward does not compensate this vehicle's rotor "
            "drag; an open-loop replay will drift",
            file=sys.stderr,
        )
    return 0
