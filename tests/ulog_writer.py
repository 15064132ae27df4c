"""A minimal ULog writer for the tests: logs with known contents, written byte by byte from
the file format's specification (header, definitions, subscriptions, data)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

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
