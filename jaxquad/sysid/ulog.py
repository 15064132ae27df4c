"""PX4 flight logs (ULog, ``.ulg``) in jaxquad's frames and columns.

PX4 logs its estimates in NED world and FRD body frames; jaxquad's are ENU and FLU::

    x_enu = y_ned,  y_enu = x_ned,  z_enu = -z_ned      (positions and velocities)
    R_FLU->ENU = T R_FRD->NED F,  T = [[0,1,0],[1,0,0],[0,0,-1]],  F = diag(1,-1,-1)
    (p, q, r)_FLU = (p, -q, -r)_FRD, and so the specific force.

One time base, seconds since the log's start timestamp: the samples of the attitude
(`vehicle_attitude`), with the other topics taken at those times (linear interpolation of
rates, positions, velocities and accelerometer; the motor signals held from their last
sample, as the rotors act on a command until the next). The rotors: ESC telemetry
(`esc_status.esc[i].esc_rpm`, ESC i mapped to its motor by `actuator_function` 101..112
where the log has it) as ``w1..wR`` in rad/s, otherwise normalised commands ``u1..uR`` in
[0, 1] (`actuator_motors.control[]`, or for older firmware the PWM of `actuator_outputs`
scaled by `PWM_MAIN_MIN`/`PWM_MAIN_MAX`, 1000-2000 us where unset). PX4's Motor i is rotor i
unless a motor map says otherwise. Both today's topics and those of older logs (rates in
`vehicle_attitude.rollspeed`, ...) are read.

Reading needs `pyulog` (the `ulog` extra: ``pip install 'jaxquad[ulog]'``).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxquad import _np_quat
from jaxquad.errors import UserError

__all__ = [
    "ULogFlight",
    "read_ulog",
    "ulog_info",
    "write_flight",
    "write_ulog",
    "write_topics",
    "require_pyulog",
]

# NED -> ENU (T) and FLU -> FRD (F) as quaternions (x, y, z, w): half turns about (1, 1, 0)
# and about x.
_Q_T = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0])
_Q_F = np.array([1.0, 0.0, 0.0, 0.0])
_RPM = 2.0 * math.pi / 60.0
_PWM_RANGE = (1000.0, 2000.0)  # PX4's defaults where PWM_MAIN_MIN / MAX are unset
_MAX_ROTORS = 12


def require_pyulog(what: str) -> None:
    """Refuse now, before any work, when pyulog (the `ulog` extra) is missing."""
    try:
        import pyulog  # noqa: F401
    except ImportError:
        raise UserError(f"{what} needs pyulog: pip install 'jaxquad[ulog]'") from None


@dataclasses.dataclass(frozen=True)
class ULogFlight:
    """A converted log: the table and what it came from.

    Attributes:
      columns: column names (``t``, then those of the trajectory and log formats present).
      table: (N, C) float64 values.
      rotors: "w" (rotor speeds, rad/s) or "u" (normalised commands).
      sources: for each group of columns, the topic it was read from.
      gaps: (start, duration) s of each stretch without attitude samples longer than five
        times their median period, and of each logger dropout.
      segment: (t0, t1) s, the part of the log kept.
    """

    columns: tuple[str, ...]
    table: np.ndarray
    rotors: str
    sources: dict[str, str]
    gaps: tuple[tuple[float, float], ...]
    segment: tuple[float, float]

    def column(self, name: str) -> np.ndarray:
        return self.table[:, self.columns.index(name)]


def _check_framing(path: Path) -> None:
    """Refuse a file whose last message runs past its end (a log cut short)."""
    data = path.read_bytes()
    if len(data) < 16 or data[:7] != b"ULog\x01\x12\x35":
        raise UserError(f"{path}: not a PX4 ULog file (no ULog header)")
    offset = 16
    while offset + 3 <= len(data):
        (size,) = struct.unpack_from("<H", data, offset)
        offset += 3 + size
    if offset != len(data):
        raise UserError(
            f"{path}: truncated ULog (the last message runs past the end of the file at byte "
            f"{len(data)})"
        )


def _open(path: str | Path) -> Any:
    require_pyulog("reading a ULog")
    from pyulog import ULog
    from pyulog.core import ULogException

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    _check_framing(path)
    try:
        return ULog(str(path))
    except (ULogException, struct.error, ValueError, IndexError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: corrupt ULog ({exc})") from None


def _topic(ulog: Any, name: str, instance: int = 0) -> dict[str, np.ndarray] | None:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == instance:
            return d.data
    return None


def _times(ulog: Any, data: dict[str, np.ndarray]) -> np.ndarray:
    """Seconds since the log's start; samples before it (unset timestamps) are NaN."""
    stamp = data["timestamp"].astype(np.int64)
    t = (stamp - int(ulog.start_timestamp)) * 1e-6
    return np.where(stamp >= int(ulog.start_timestamp), t, np.nan)


def _fields(data: dict[str, np.ndarray], names: Sequence[str]) -> np.ndarray | None:
    if not all(n in data for n in names):
        return None
    return np.column_stack([np.asarray(data[n], np.float64) for n in names])


def _series(ulog, topic, names):
    """(t, values) of a topic's fields, samples with unset timestamps dropped; None if absent."""
    data = _topic(ulog, topic)
    if data is None:
        return None
    values = _fields(data, names)
    if values is None:
        return None
    t = _times(ulog, data)
    keep = np.isfinite(t)
    return t[keep], values[keep]


def _frd_to_flu(v: np.ndarray) -> np.ndarray:
    return v * np.array([1.0, -1.0, -1.0])


def _ned_to_enu(v: np.ndarray) -> np.ndarray:
    return np.column_stack([v[:, 1], v[:, 0], -v[:, 2]])


def attitude_to_enu_flu(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) PX4 quaternions (w, x, y, z; FRD body -> NED world) as jaxquad's (x, y, z, w;
    FLU body -> ENU world)."""
    q = np.asarray(q_wxyz, np.float64)
    q = np.column_stack([q[:, 1], q[:, 2], q[:, 3], q[:, 0]])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out = _np_quat.multiply(_np_quat.multiply(np.broadcast_to(_Q_T, q.shape), q), _Q_F)
    return out * np.where(out[:, 3:] < 0, -1.0, 1.0)  # scalar part >= 0


def _rotor_signal(ulog: Any, rotors: int | None) -> tuple[str, str, np.ndarray, np.ndarray]:
    """(kind "w" | "u", topic, t, (M, motors) values in PX4 motor order)."""
    esc = _topic(ulog, "esc_status")
    if esc is not None and "esc[0].esc_rpm" in esc:
        count = int(np.max(esc.get("esc_count", [0]))) or sum(
            f"esc[{i}].esc_rpm" in esc for i in range(_MAX_ROTORS)
        )
        motors = {}
        for i in range(count):
            function = esc.get(f"esc[{i}].actuator_function")
            motor = int(np.max(function)) - 101 if function is not None else i
            if 0 <= motor < _MAX_ROTORS:
                motors[motor] = np.asarray(esc[f"esc[{i}].esc_rpm"], np.float64) * _RPM
        if motors:
            n = max(motors) + 1
            missing = np.full(len(esc["timestamp"]), np.nan)
            values = np.column_stack([motors.get(i, missing) for i in range(n)])
            t = _times(ulog, esc)
            return "w", "esc_status", t, values
    motors = _topic(ulog, "actuator_motors")
    if motors is not None and "control[0]" in motors:
        n = sum(f"control[{i}]" in motors for i in range(_MAX_ROTORS))
        values = _fields(motors, [f"control[{i}]" for i in range(n)])
        return "u", "actuator_motors", _times(ulog, motors), np.clip(values, 0.0, 1.0)
    outputs = _topic(ulog, "actuator_outputs")
    if outputs is not None and "output[0]" in outputs:
        n = rotors or 4
        values = _fields(outputs, [f"output[{i}]" for i in range(n)])
        params = ulog.initial_parameters
        lo = np.array([_pwm(params, "MIN", i, _PWM_RANGE[0]) for i in range(n)])
        hi = np.array([_pwm(params, "MAX", i, _PWM_RANGE[1]) for i in range(n)])
        u = np.clip((values - lo) / (hi - lo), 0.0, 1.0)
        return "u", "actuator_outputs", _times(ulog, outputs), u
    raise UserError("no motor signal (esc_status, actuator_motors or actuator_outputs)")


def _pwm(params: dict, which: str, i: int, default: float) -> float:
    """PWM_MAIN_MIN/MAX of channel i: the per-channel value, else the global one, else PX4's
    default (a value of -1 means unset)."""
    for key in (f"PWM_MAIN_{which}{i + 1}", f"PWM_MAIN_{which}"):
        value = params.get(key)
        if value is not None and value >= 0:
            return float(value)
    return default


def _armed(ulog: Any) -> tuple[float, float] | None:
    """(first armed, last armed) s, from actuator_armed or vehicle_status; None if never."""
    data = _topic(ulog, "actuator_armed")
    if data is not None and "armed" in data:
        flag = np.asarray(data["armed"]) > 0
    else:
        data = _topic(ulog, "vehicle_status")
        if data is None or "arming_state" not in data:
            return None
        flag = np.asarray(data["arming_state"]) == 2
    t = _times(ulog, data)
    on = flag & np.isfinite(t)
    if not on.any():
        return None
    first = float(t[on][0])
    after = np.nonzero(np.isfinite(t) & ~flag & (t > first))[0]
    last = float(t[after[0]]) if len(after) else math.inf
    return first, last


def _hold(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """values sampled at t_src, held from each sample to the next, read at t."""
    index = np.searchsorted(t_src, t, side="right") - 1
    return values[np.clip(index, 0, len(t_src) - 1)]


def _interp(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, t_src, values[:, j]) for j in range(values.shape[1])])


def read_ulog(
    path: str | Path,
    *,
    motor_map: Sequence[int] | None = None,
    segment: tuple[float, float] | None = None,
    rotors: int | None = None,
) -> ULogFlight:
    """Read a PX4 ULog in jaxquad's frames and columns (see the module docstring).

    Args:
      path: the ``.ulg`` file.
      motor_map: rotor i (1-based) is PX4 Motor ``motor_map[i - 1]`` (a permutation of 1..R);
        default rotor i = Motor i.
      segment: (t0, t1) s since the log's start: keep that part (default: the armed part, or
        the whole log if it never arms).
      rotors: the rotor count R (default: the length of motor_map, the `CA_ROTOR_COUNT`
        parameter, the ESC count, or 4).
    """
    path = Path(path)
    ulog = _open(path)
    where = str(path)
    attitude = _series(ulog, "vehicle_attitude", ["q[0]", "q[1]", "q[2]", "q[3]"])
    if attitude is None or len(attitude[0]) < 2:
        raise UserError(f"{where}: no attitude (vehicle_attitude.q)")
    t_att, q = attitude
    order = np.argsort(t_att, kind="stable")
    t_att, q = t_att[order], q[order]
    keep = np.concatenate([[True], np.diff(t_att) > 0])
    t_att, q = t_att[keep], q[keep]

    count = rotors
    if count is None and motor_map is not None:
        count = len(motor_map)
    if count is None and "CA_ROTOR_COUNT" in ulog.initial_parameters:
        count = int(ulog.initial_parameters["CA_ROTOR_COUNT"]) or None
    try:
        kind, motor_topic, t_mot, motors = _rotor_signal(ulog, count)
    except UserError as exc:
        raise UserError(f"{where}: {exc}") from None
    good = np.isfinite(t_mot)
    t_mot, motors = t_mot[good], motors[good]
    if count is None:
        count = min(motors.shape[1], 4) if kind == "u" else motors.shape[1]
    if motors.shape[1] < count:
        raise UserError(f"{where}: {motor_topic} has {motors.shape[1]} motors, not {count}")
    if motor_map is None:
        motor_map = list(range(1, count + 1))
    if sorted(motor_map) != list(range(1, count + 1)):
        raise UserError(
            f"{where}: --motor-map {','.join(map(str, motor_map))} is not a permutation of "
            f"the {count} rotors' motors 1..{count}"
        )
    motors = motors[:, [m - 1 for m in motor_map]]

    duration = (int(ulog.last_timestamp) - int(ulog.start_timestamp)) * 1e-6
    if segment is None:
        armed = _armed(ulog)
        segment = (0.0, duration) if armed is None else (armed[0], min(armed[1], duration))
    else:
        t0, t1 = segment
        if not (0.0 <= t0 < t1 <= duration):
            raise UserError(
                f"{where}: --segment {t0:g},{t1:g} is not within the log's 0 .. {duration:.3f} s"
            )

    rates = _series(ulog, "vehicle_angular_velocity", ["xyz[0]", "xyz[1]", "xyz[2]"])
    rate_topic = "vehicle_angular_velocity"
    if rates is None:  # older logs: the rates beside the attitude
        rates = _series(ulog, "vehicle_attitude", ["rollspeed", "pitchspeed", "yawspeed"])
        rate_topic = "vehicle_attitude"
    local = _series(ulog, "vehicle_local_position", ["x", "y", "z", "vx", "vy", "vz"])
    accel = _series(
        ulog,
        "sensor_combined",
        ["accelerometer_m_s2[0]", "accelerometer_m_s2[1]", "accelerometer_m_s2[2]"],
    )

    # The grid: attitude samples inside the segment and inside every signal's span.
    lo, hi = max(segment[0], t_mot[0]), segment[1]
    for series in (rates, local, accel):
        if series is not None and len(series[0]):
            lo, hi = max(lo, series[0][0]), min(hi, series[0][-1])
    inside = (t_att >= lo) & (t_att <= hi)
    if inside.sum() < 2:
        raise UserError(
            f"{where}: fewer than two attitude samples in {segment[0]:.3f} .. {segment[1]:.3f} s "
            "where every signal is logged"
        )
    t, q = t_att[inside], q[inside]
    columns, parts, sources = ["t"], [t[:, None]], {}
    if local is not None:
        columns += ["x", "y", "z", "vx", "vy", "vz"]
        values = _interp(local[0], local[1], t)
        parts += [_ned_to_enu(values[:, :3]), _ned_to_enu(values[:, 3:])]
        sources["x y z vx vy vz"] = "vehicle_local_position"
    quat = attitude_to_enu_flu(q)
    columns += ["qx", "qy", "qz", "qw"]
    parts.append(quat)
    sources["qx qy qz qw"] = "vehicle_attitude"
    if rates is not None:
        columns += ["p", "q", "r"]
        parts.append(_frd_to_flu(_interp(rates[0], rates[1], t)))
        sources["p q r"] = rate_topic
    columns += [f"{kind}{i + 1}" for i in range(count)]
    parts.append(_hold(t_mot, motors, t))
    sources[f"{kind}1..{kind}{count}"] = motor_topic
    columns += ["roll", "pitch", "yaw"]
    parts.append(_np_quat.to_euler(quat))
    if accel is not None:
        columns += ["ax", "ay", "az"]
        parts.append(_frd_to_flu(_interp(accel[0], accel[1], t)))
        sources["ax ay az"] = "sensor_combined"
    table = np.column_stack(parts)
    period = float(np.median(np.diff(t)))
    step = np.diff(t)
    gaps = [(float(t[i]), float(step[i])) for i in np.nonzero(step > 5 * period)[0]]
    for dropout in ulog.dropouts:
        start = (int(dropout.timestamp) - int(ulog.start_timestamp)) * 1e-6
        if t[0] <= start <= t[-1]:
            gaps.append((start, dropout.duration * 1e-3))
    return ULogFlight(
        columns=tuple(columns),
        table=table,
        rotors=kind,
        sources=sources,
        gaps=tuple(sorted(gaps)),
        segment=(float(t[0]), float(t[-1])),
    )


def ulog_info(path: str | Path) -> dict[str, Any]:
    """What a ULog holds: its duration, firmware and hardware, its topics with their sample
    counts and rates, the armed part, the rotor signal and what identification could use."""
    path = Path(path)
    ulog = _open(path)
    duration = (int(ulog.last_timestamp) - int(ulog.start_timestamp)) * 1e-6
    topics = {}
    for d in sorted(ulog.data_list, key=lambda d: (d.name, d.multi_id)):
        t = _times(ulog, d.data)
        t = t[np.isfinite(t)]
        span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
        name = d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"
        topics[name] = {"samples": int(len(t)), "rate_hz": (len(t) - 1) / span if span else 0.0}
    try:
        kind, motor_topic, _, motors = _rotor_signal(ulog, None)
        rotor = {"kind": "rotor speeds (rpm)" if kind == "w" else "normalised commands",
                 "topic": motor_topic, "motors": int(motors.shape[1])}  # fmt: skip
    except UserError:
        rotor = None
    armed = _armed(ulog)
    usable = []
    if "vehicle_attitude" in topics:
        usable.append("attitude")
    if "vehicle_angular_velocity" in topics or "vehicle_attitude" in topics:
        usable.append("body rates")
    if "vehicle_local_position" in topics:
        usable.append("positions and velocities")
    if "sensor_combined" in topics:
        usable.append("accelerometer")
    if rotor is not None:
        usable.append("rotor speeds" if rotor["kind"].startswith("rotor") else "motor commands")
    return {
        "file": str(path),
        "duration_s": duration,
        "firmware": ulog.msg_info_dict.get("ver_sw", ""),
        "hardware": ulog.msg_info_dict.get("ver_hw", ""),
        "armed_s": None if armed is None else [armed[0], min(armed[1], duration)],
        "rotor_signal": rotor,
        "dropouts": [
            [(int(d.timestamp) - int(ulog.start_timestamp)) * 1e-6, d.duration * 1e-3]
            for d in ulog.dropouts
        ],
        "usable": usable,
        "topics": topics,
    }


def write_flight(path: str | Path, flight: ULogFlight) -> None:
    """Write a converted log as CSV or NPZ (by the suffix), readable by the user's group."""
    from jaxquad.io import write_table

    write_table(path, flight.columns, flight.table)


# Writing: jaxquad flights as PX4 logs (for PX4's tools: Flight Review, PlotJuggler, pyulog).

_TYPES = {
    "uint64_t": "Q",
    "int64_t": "q",
    "uint32_t": "I",
    "int32_t": "i",
    "uint16_t": "H",
    "uint8_t": "B",
    "float": "f",
    "double": "d",
    "bool": "?",
}


def _message(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def write_topics(path: Path, topics: dict, *, start_us: int = 1_000_000, params=None) -> None:
    """Write `topics` as a ULog file (the format's header, flag bits, one info message, the
    parameters, the formats, the subscriptions and the data in time order).

    topics: name -> (fields, rows): fields a list of (type, name, count) after the timestamp
    (nested types as ("struct:NAME", name, count) with NAME defined in topics under
    "struct:NAME" as (fields, None)); rows a dict of arrays: "timestamp" (us) and each field
    ((K,) or (K, count)).
    """
    out = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", start_us))
    out += _message(b"B", bytes(40))  # flag bits: no compat, incompat or appended data
    out += _message(b"I", _info("char[7] sys_name", b"jaxquad"))
    for key, value in (params or {}).items():
        kind = "float" if isinstance(value, float) else "int32_t"
        out += _message(b"P", _info(f"{kind} {key}", struct.pack("<" + _TYPES[kind], value)))
    layouts = {}
    for name, (fields, _) in topics.items():
        fmt = ["uint64_t timestamp"] if not name.startswith("struct:") else []
        for kind, field, count in fields:
            kind = kind.removeprefix("struct:")
            fmt.append(f"{kind}[{count}] {field}" if count > 1 else f"{kind} {field}")
        out += _message(b"F", f"{name.removeprefix('struct:')}:{';'.join(fmt)};".encode())
        layouts[name] = fields
    msg_id = 0
    rows_out = []
    for name, (fields, rows) in topics.items():
        if name.startswith("struct:"):
            continue
        out += _message(b"A", struct.pack("<BH", 0, msg_id) + name.encode())
        columns = {f: np.asarray(v) for f, v in rows.items()}  # once, not once per row
        for k in range(len(columns["timestamp"])):
            payload = struct.pack("<Q", int(columns["timestamp"][k]))
            payload += _pack(fields, {f: v[k] for f, v in columns.items()}, layouts)
            rows_out.append((int(columns["timestamp"][k]), msg_id, payload))
        msg_id += 1
    for _, mid, payload in sorted(rows_out, key=lambda r: r[0]):
        out += _message(b"D", struct.pack("<H", mid) + payload)
    path.write_bytes(bytes(out))


def _info(key: str, value: bytes) -> bytes:
    return struct.pack("<B", len(key)) + key.encode() + value


def _pack(fields, values, layouts) -> bytes:
    out = b""
    for kind, field, count in fields:
        value = np.broadcast_to(np.asarray(values[field]), (count,) if count > 1 else ())
        items = value.reshape(-1)
        if kind.startswith("struct:"):
            inner = layouts[kind]
            for item in items:  # one dict of the nested fields per element
                out += _pack(inner, item, layouts)
        else:
            out += struct.pack("<" + _TYPES[kind] * len(items), *items.tolist())
    return out


def write_ulog(
    path: str | Path,
    log: Any,
    *,
    esc_order: Sequence[int] | None = None,
    start_us: int = 0,
) -> None:
    """Write a flight (a `jaxquad.FlightLog`, or saved states with `t`) as a PX4 ULog, in
    PX4's frames and topics, at the log's samples: `vehicle_attitude`,
    `vehicle_angular_velocity`, `vehicle_local_position`, `sensor_combined` (where the log
    has an accelerometer), `esc_status` (rotor speeds in whole rpm, as ESCs report them; ESC
    i drives rotor ``esc_order[i]``, 0-based, told by its `actuator_function`) and
    `actuator_armed` (armed from the first sample to the last). `read_ulog` reads it back.
    """
    log_t = np.asarray(log.t, np.float64)
    n = len(log_t)
    us = np.rint(log_t * 1e6).astype(np.int64) + int(start_us)
    rotors = np.asarray(log.rotor_speed, np.float64)
    count = rotors.shape[1]
    esc_order = list(range(count)) if esc_order is None else list(esc_order)
    if sorted(esc_order) != list(range(count)):
        raise ValueError(f"esc_order must be a permutation of 0..{count - 1}, got {esc_order}")
    # The inverses of the reader's conversions (T, F and the half turns are their own inverses).
    flip = np.array([1.0, -1.0, -1.0])
    quat = _np_quat.multiply(_np_quat.multiply(np.broadcast_to(_Q_T, (n, 4)), log.quat), _Q_F)
    topics: dict[str, Any] = {
        "vehicle_attitude": (
            [("float", "q", 4)],
            {"timestamp": us, "q": quat[:, [3, 0, 1, 2]]},
        ),
        "vehicle_local_position": (
            [("float", c, 1) for c in ("x", "y", "z", "vx", "vy", "vz")],
            dict(
                timestamp=us,
                **dict(zip(("x", "y", "z"), _ned_to_enu(np.asarray(log.pos)).T, strict=True)),
                **dict(zip(("vx", "vy", "vz"), _ned_to_enu(np.asarray(log.vel)).T, strict=True)),
            ),
        ),
        "actuator_armed": ([("uint8_t", "armed", 1)], {"timestamp": us[[0, -1]], "armed": [1, 0]}),
    }
    if getattr(log, "omega", None) is not None:
        topics["vehicle_angular_velocity"] = (
            [("float", "xyz", 3)],
            {"timestamp": us, "xyz": np.asarray(log.omega) * flip},
        )
    if getattr(log, "accel", None) is not None:
        topics["sensor_combined"] = (
            [("float", "accelerometer_m_s2", 3)],
            {"timestamp": us, "accelerometer_m_s2": np.asarray(log.accel) * flip},
        )
    rpm = np.rint(rotors / _RPM).astype(np.int64)
    reports = [
        [{"esc_rpm": int(rpm[k, m]), "actuator_function": 101 + m} for m in esc_order]
        for k in range(n)
    ]
    topics["struct:esc_report"] = (
        [("int32_t", "esc_rpm", 1), ("uint8_t", "actuator_function", 1)],
        None,
    )
    topics["esc_status"] = (
        [("uint8_t", "esc_count", 1), ("struct:esc_report", "esc", count)],
        {"timestamp": us, "esc_count": np.full(n, count), "esc": reports},
    )
    write_topics(Path(path), topics, start_us=int(start_us))
