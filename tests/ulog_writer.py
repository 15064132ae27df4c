"""A minimal ULog writer for the tests: logs with known contents, written byte by byte from
the file format's specification (header, definitions, subscriptions, data)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # NED <-> ENU
F = np.diag([1.0, -1.0, -1.0])  # FRD <-> FLU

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


def write_ulog(path: Path, topics: dict, *, start_us: int = 1_000_000, params=None) -> None:
    """Write `topics` as a ULog.

    topics: name -> (fields, rows): fields a list of (type, name, count) after the timestamp
    (nested types as ("struct:NAME", name, count) with NAME defined in topics under
    "struct:NAME" as (fields, None)); rows a dict of arrays: "timestamp" (us) and each field
    ((K,) or (K, count)).
    """
    out = bytearray(b"ULog\x01\x12\x35\x01" + struct.pack("<Q", start_us))
    out += _message(b"B", bytes(40))  # flag bits: no compat, incompat or appended data
    out += _message(b"I", _info("char[6] sys_name", b"jaxquad"[:6]))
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
        for k in range(len(rows["timestamp"])):
            payload = struct.pack("<Q", int(rows["timestamp"][k]))
            payload += _pack(fields, {f: np.asarray(v)[k] for f, v in rows.items()}, layouts)
            rows_out.append((int(rows["timestamp"][k]), msg_id, payload))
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


def flight_topics(
    states, force, dt, esc_order, rotor="rpm", every=None, start_us=2_000_000, armed=(10, -1)
):
    """Topics of a flight (states saved every dt, with rotor speeds, and the specific force)
    as PX4 logs them: NED/FRD; attitude, rates and accelerometer, position, motors every
    `every` samples (default all), the motors 0.5 ms after the others (or with them when
    every motor sample is taken); ESC i drives motor esc_order[i] (its actuator_function);
    rotor "rpm" (esc_status) or "commands" (actuator_motors, w / 3000); armed between the
    samples `armed` (None: no actuator_armed)."""
    n = len(states.pos)
    us = np.rint(np.arange(n) * dt * 1e6).astype(np.int64) + start_us
    every = every or {"att": 1, "rate": 1, "pos": 1, "mot": 1}
    r_ned = T @ Rotation.from_quat(states.quat).as_matrix() @ F
    q_ned = Rotation.from_matrix(r_ned).as_quat()[:, [3, 0, 1, 2]]
    topics = {
        "vehicle_attitude": (
            [("float", "q", 4)],
            {"timestamp": us[:: every["att"]], "q": q_ned[:: every["att"]]},
        ),
        "vehicle_angular_velocity": (
            [("float", "xyz", 3)],
            {"timestamp": us[:: every["rate"]], "xyz": states.omega[:: every["rate"]] @ F},
        ),
        "vehicle_local_position": (
            [("float", n, 1) for n in ("x", "y", "z", "vx", "vy", "vz")],
            dict(
                timestamp=us[:: every["pos"]],
                **dict(zip(("x", "y", "z"), (states.pos @ T.T).T[:, :: every["pos"]], strict=True)),
                **dict(
                    zip(("vx", "vy", "vz"), (states.vel @ T.T).T[:, :: every["pos"]], strict=True)
                ),
            ),
        ),
        "sensor_combined": (
            [("float", "accelerometer_m_s2", 3)],
            {"timestamp": us[:: every["rate"]], "accelerometer_m_s2": force[:: every["rate"]] @ F},
        ),
    }
    if armed is not None:
        stamps = us[list(armed)]
        topics["actuator_armed"] = (
            [("uint8_t", "armed", 1)],
            {"timestamp": stamps, "armed": [1, 0]},
        )
    w = states.rotor_speed[:: every["mot"]]
    stamps = us[:: every["mot"]] + (500 if every["mot"] > 1 else 0)
    if rotor == "rpm":
        reports = [
            [
                {"esc_rpm": int(round(w[k, m] * 60 / (2 * math.pi))), "actuator_function": 101 + m}
                for m in esc_order
            ]
            for k in range(len(w))
        ]
        report = [("int32_t", "esc_rpm", 1), ("uint8_t", "actuator_function", 1)]
        topics["struct:esc_report"] = (report, None)
        topics["esc_status"] = (
            [("uint8_t", "esc_count", 1), ("struct:esc_report", "esc", 4)],
            {"timestamp": stamps, "esc_count": np.full(len(w), 4), "esc": reports},
        )
    else:
        topics["actuator_motors"] = (
            [("float", "control", 4)],
            {"timestamp": stamps, "control": (w / 3000.0)},
        )
    return topics
