"""`jaxquad convert`: a PX4 flight log (ULog) in jaxquad's frames and columns."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from jaxquad.errors import UserError


def add_convert_parser(sub: Any) -> None:
    """Add the `convert` subcommand to an argparse subparsers object."""
    from jaxquad.cli.options import motor_map, vector

    p = sub.add_parser(
        "convert",
        help="a PX4 log (.ulg) as a jaxquad flight log (CSV or NPZ)",
        description="Convert a PX4 ULog to jaxquad's frames (ENU world, FLU body) and log "
        "columns: t (s since the log's start), x..z, vx..vz, qx..qw, p, q, r, w1..wR (rad/s, "
        "from ESC telemetry) or u1..uR (normalised motor commands in [0, 1]), roll, pitch, yaw, "
        "ax, ay, az (specific force), each where the log has it, at the attitude's samples of "
        "the armed part. Needs pyulog: pip install 'jaxquad[ulog]'.",
    )
    p.add_argument("log", metavar="LOG.ulg", type=Path, help="the PX4 log")
    p.add_argument("--out", metavar="FLIGHT", type=Path, help="output, .csv or .npz")
    p.add_argument(
        "--motor-map",
        metavar="M1,M2,...",
        type=motor_map,
        help="rotor i is PX4 Motor M_i (a permutation of 1..R; default rotor i = Motor i)",
    )
    p.add_argument(
        "--segment",
        metavar="T0,T1",
        type=vector(2),
        help="keep T0..T1 s since the log's start (default: the armed part)",
    )
    p.add_argument(
        "--info",
        action="store_true",
        help="list what the log holds and what identification can use",
    )
    p.add_argument("--json", action="store_true", help="with --info: print it as JSON")
    p.set_defaults(func=_cmd_convert)


def _cmd_convert(args: argparse.Namespace) -> int:
    from jaxquad.sysid.ulog import read_ulog, require_pyulog, ulog_info, write_flight

    require_pyulog("jaxquad convert")
    if not args.info and args.out is None:
        raise UserError("jaxquad convert: --out FLIGHT.csv|.npz is required (or --info)")
    if args.out is not None and args.out.suffix.lower() not in (".csv", ".npz"):
        raise UserError(f"--out {args.out}: output must end in .csv or .npz")
    if args.info:
        info = ulog_info(args.log)
        print(json.dumps(info, indent=2) if args.json else _describe(info))
        if args.out is None:
            return 0
    flight = read_ulog(args.log, motor_map=args.motor_map, segment=args.segment)
    write_flight(args.out, flight)
    t0, t1 = flight.segment
    rotors = "rotor speeds" if flight.rotors == "w" else "normalised motor commands"
    print(
        f"{args.out}: {len(flight.table)} samples, {t0:.3f} .. {t1:.3f} s, {rotors} "
        f"({', '.join(c for c in flight.columns if c != 't')})"
    )
    for start, length in flight.gaps:
        print(f"gap: {length:.3f} s without samples from {start:.3f} s")
    return 0


def _describe(info: dict[str, Any]) -> str:
    lines = [
        f"{info['file']}: {info['duration_s']:.1f} s, firmware {info['firmware'] or '?'}, "
        f"hardware {info['hardware'] or '?'}"
    ]
    armed = info["armed_s"]
    lines.append("armed: never" if armed is None else f"armed: {armed[0]:.3f} .. {armed[1]:.3f} s")
    rotor = info["rotor_signal"]
    lines.append(
        "rotor signal: none"
        if rotor is None
        else f"rotor signal: {rotor['kind']} from {rotor['topic']} ({rotor['motors']} motors)"
    )
    lines.append("identification can use: " + (", ".join(info["usable"]) or "nothing"))
    for start, length in info["dropouts"]:
        lines.append(f"logger dropout: {length:.3f} s at {start:.3f} s")
    lines.append(f"{'topic':<36} {'samples':>8} {'rate Hz':>9}")
    for name, topic in info["topics"].items():
        lines.append(f"{name:<36} {topic['samples']:>8} {topic['rate_hz']:>9.1f}")
    return "\n".join(lines)
