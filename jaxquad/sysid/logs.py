"""Flight logs for system identification: reading, validating and writing them.

A log is a table with one row per time sample, in the column names of the trajectory CSV
(see docs/identification.md): ``t`` and the rotor speeds ``w1..wR`` always; then positions and
attitude (``x, y, z`` with ``qx, qy, qz, qw``, or with ``roll, pitch, yaw`` when there is no
quaternion), velocities ``vx, vy, vz`` and body rates ``p, q, r`` where measured, and
accelerometer columns ``ax, ay, az`` (specific force, body frame, m/s^2) where logged. A log
needs either the pose columns or the IMU columns ``ax, ay, az, p, q, r``. Rotor speeds are a
zero-order hold: row i holds on ``[t_i, t_(i+1))``. Other columns are ignored.

Every refusal is a `UserError` naming the file and the line (CSV, the header is line 1) or
the row (NPZ) and the column at fault.
"""

from __future__ import annotations

import dataclasses
import math
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxquad import _np_quat
from jaxquad.errors import UserError
from jaxquad.io import read_csv_table_lines

__all__ = [
    "FlightLog",
    "read_log",
    "split_at_gaps",
    "write_log",
    "log_columns",
    "ROTOR_UNITS",
]

ROTOR_UNITS = {"rad/s": 1.0, "rpm": 2.0 * math.pi / 60.0}
_POS = ("x", "y", "z")
_VEL = ("vx", "vy", "vz")
_QUAT = ("qx", "qy", "qz", "qw")
_EULER = ("roll", "pitch", "yaw")
_RATES = ("p", "q", "r")
_ACCEL = ("ax", "ay", "az")
# A quaternion whose norm is further than this from 1 is refused (not silently normalised).
QUAT_NORM_TOLERANCE = 1e-2


@dataclasses.dataclass(frozen=True)
class FlightLog:
    """One flight: time samples and what was measured at them (NumPy float64 arrays).

    Attributes:
      t: (N,) strictly increasing time, s.
      rotor_speed: (N, R) rotor speeds, rad/s; row i holds on [t_i, t_(i+1)).
      pos: (N, 3) world-frame position, m, or None.
      quat: (N, 4) attitude body->world, scalar last, unit norm, or None (given with `pos`).
      vel: (N, 3) world-frame velocity, m/s, or None.
      omega: (N, 3) body rates p, q, r, rad/s, or None.
      accel: (N, 3) accelerometer: specific force (non-gravitational force / mass) in the body
        frame, m/s^2, or None.
      source: the file name, for messages.
      commands: `rotor_speed` holds normalised motor commands in [0, 1] (columns u1..uR: a
        log without rotor speeds; see `jaxquad.sysid.commands`), not rad/s.
    """

    t: np.ndarray
    rotor_speed: np.ndarray
    pos: np.ndarray | None = None
    quat: np.ndarray | None = None
    vel: np.ndarray | None = None
    omega: np.ndarray | None = None
    accel: np.ndarray | None = None
    source: str = "log"
    commands: bool = False

    def __post_init__(self) -> None:
        n = np.shape(self.t)[0]
        for name in ("rotor_speed", "pos", "quat", "vel", "omega", "accel"):
            value = getattr(self, name)
            if value is not None and np.shape(value)[0] != n:
                raise ValueError(f"FlightLog.{name} has {np.shape(value)[0]} rows, t has {n}")
        if (self.pos is None) != (self.quat is None):
            raise ValueError("FlightLog: pos and quat come together")

    @property
    def num_rotors(self) -> int:
        return int(np.shape(self.rotor_speed)[1])

    @property
    def num_samples(self) -> int:
        return int(np.shape(self.t)[0])

    @property
    def has_pose(self) -> bool:
        return self.pos is not None

    @property
    def has_imu(self) -> bool:
        return self.accel is not None and self.omega is not None

    def replace(self, **changes) -> FlightLog:
        return dataclasses.replace(self, **changes)

    def slice(self, start: int, stop: int) -> FlightLog:
        """Rows start..stop-1."""
        changes = {
            name: (None if getattr(self, name) is None else getattr(self, name)[start:stop])
            for name in ("t", "rotor_speed", "pos", "quat", "vel", "omega", "accel")
        }
        return self.replace(**changes)


def log_columns(log: FlightLog) -> list[str]:
    """Column names `write_log` writes for this log (trajectory order, then ax, ay, az)."""
    cols = ["t"]
    if log.pos is not None:
        cols += list(_POS)
    if log.vel is not None:
        cols += list(_VEL)
    if log.quat is not None:
        cols += list(_QUAT)
    if log.omega is not None:
        cols += list(_RATES)
    cols += [f"{'u' if log.commands else 'w'}{i + 1}" for i in range(log.num_rotors)]
    if log.quat is not None:
        cols += list(_EULER)
    if log.accel is not None:
        cols += list(_ACCEL)
    return cols


def _log_table(log: FlightLog) -> tuple[list[str], np.ndarray]:
    parts = [np.asarray(log.t, np.float64)[:, None]]
    if log.pos is not None:
        parts.append(log.pos)
    if log.vel is not None:
        parts.append(log.vel)
    if log.quat is not None:
        parts.append(log.quat)
    if log.omega is not None:
        parts.append(log.omega)
    parts.append(log.rotor_speed)
    if log.quat is not None:
        parts.append(_np_quat.to_euler(np.asarray(log.quat, np.float64)))
    if log.accel is not None:
        parts.append(log.accel)
    table = np.column_stack([np.asarray(p, np.float64) for p in parts])
    return log_columns(log), table


def write_log(path: str | Path, log: FlightLog) -> None:
    """Write a log as CSV or NPZ (by the suffix), in the columns `read_log` reads back."""
    path = Path(path)
    columns, table = _log_table(log)
    suffix = path.suffix.lower()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if suffix == ".csv":
            with open(path, "w", newline="", encoding="utf-8") as fh:
                fh.write(",".join(columns) + "\n")
                np.savetxt(fh, table, delimiter=",", fmt="%.17g")
        elif suffix == ".npz":
            np.savez(path, **{name: table[:, i] for i, name in enumerate(columns)})
        else:
            raise UserError(f"{path}: a log must end in .csv or .npz")
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({exc.strerror or exc})") from None


def _read_npz(path: Path, name: str) -> tuple[list[str], np.ndarray, list[str]]:
    """Columns of an NPZ log (one 1-D array per column name); 'where' labels rows."""
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise UserError(f"{name}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise UserError(f"{name}: not a readable NPZ archive ({exc})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise UserError(f"{name}: not an NPZ archive of named columns")
    with archive:
        header = list(archive.files)
        if not header:
            raise UserError(f"{name}: empty archive, expected one array per column")
        arrays = []
        for key in header:
            try:
                arr = archive[key]
            except ValueError as exc:
                raise UserError(f"{name}: array '{key}': unreadable ({exc})") from None
            if arr.ndim != 1:
                raise UserError(
                    f"{name}: array '{key}': expected a 1-D column, got shape {arr.shape}"
                )
            if arr.dtype.kind not in "fiu":
                raise UserError(f"{name}: array '{key}': expected numbers, got {arr.dtype}")
            arrays.append(arr.astype(np.float64))
    lengths = {len(a) for a in arrays}
    if len(lengths) != 1:
        first = len(arrays[0])
        bad = next(k for k, a in zip(header, arrays, strict=True) if len(a) != first)
        raise UserError(
            f"{name}: array '{bad}' has a different length from '{header[0]}' ({first} rows)"
        )
    data = np.column_stack(arrays)
    if data.shape[0] == 0:
        raise UserError(f"{name}: no rows")
    finite = np.isfinite(data)
    if not finite.all():
        row, col = np.argwhere(~finite)[0]
        raise UserError(f"{name}: row {row + 1}: non-finite value in column '{header[col]}'")
    return header, data, [f"row {i + 1}" for i in range(data.shape[0])]


def _read_ulog(
    path: Path, name: str, rotor_units: str, motor_map=None
) -> tuple[list[str], np.ndarray, list[str]]:
    """The columns of a PX4 log converted by `jaxquad.sysid.ulog.read_ulog` (the armed part,
    rotor i = PX4 Motor i; w1..wR from ESC telemetry, else u1..uR); 'where' labels samples by
    their time."""
    from jaxquad.sysid.ulog import read_ulog

    if rotor_units != "rad/s":
        raise UserError(f"{name}: --rotor-units: a ULog's ESC speeds are read in rpm already")
    flight = read_ulog(path, motor_map=motor_map)
    where = [f"t = {t:.6f} s" for t in flight.column("t")]
    return list(flight.columns), flight.table, where


def _group(
    header: list[str], names: Sequence[str], name: str, where_header: str
) -> list[str] | None:
    """The columns of a group if all are present, None if none is; refuse a partial group."""
    present = [c for c in names if c in header]
    if not present:
        return None
    missing = [c for c in names if c not in header]
    if missing:
        raise UserError(
            f"{name}: {where_header}missing column '{missing[0]}' "
            f"({', '.join(present)} given; the group is {', '.join(names)})"
        )
    return list(names)


def read_log(
    path: str | Path,
    num_rotors: int | None = None,
    *,
    rotor_units: str = "rad/s",
    option: str = "",
    motor_map: Sequence[int] | None = None,
) -> FlightLog:
    """Read and validate a flight log (CSV or NPZ with the column names of docs/identification.md).

    Args:
      path: the file; `.npz` is read as one 1-D array per column, `.ulg` as a PX4 log
        (`jaxquad.sysid.ulog.read_ulog`: its armed part in jaxquad's frames, with rotor
        speeds from ESC telemetry), anything else as CSV.
      num_rotors: the vehicle's rotor count: the log must have exactly w1..wR. None: count
        the w columns.
      rotor_units: "rad/s" or "rpm" (converted to rad/s).
      option: prefix of messages (e.g. the command-line option that named the file).
      motor_map: a PX4 log's rotor order: rotor i (1-based) is PX4 Motor ``motor_map[i - 1]``
        (`.ulg` only; default rotor i = Motor i).

    Raises:
      UserError: naming the file, the line (CSV; the header is line 1) or row (NPZ) and the
        column: a missing column, the wrong number of rotor columns, a non-finite value, time
        that does not increase, a negative rotor speed or a quaternion that is not of unit
        norm.
    """
    if rotor_units not in ROTOR_UNITS:
        raise UserError(
            f"--rotor-units {rotor_units}: unknown unit (choose from {', '.join(ROTOR_UNITS)})"
        )
    path = Path(path)
    name = f"{option} {path}" if option else str(path)
    if motor_map is not None and path.suffix.lower() != ".ulg":
        raise UserError(f"{name}: --motor-map applies to PX4 logs (.ulg); reorder w1..wR instead")
    if path.suffix.lower() == ".ulg":
        header, data, where = _read_ulog(path, name, rotor_units, motor_map)
        where_header = ""
    elif path.suffix.lower() == ".npz":
        header, data, where = _read_npz(path, name)
        where_header = ""
    else:
        header, data, lines = read_csv_table_lines(path, option)
        where = [f"line {int(line)}" for line in lines]
        where_header = "line 1: "
    col = {c: i for i, c in enumerate(header)}

    if "t" not in col:
        raise UserError(f"{name}: {where_header}missing column 't'")

    def numbered(prefix):
        return sorted(
            (c for c in header if c.startswith(prefix) and c[1:].isdigit()),
            key=lambda c: int(c[1:]),
        )

    rotor_cols = numbered("w")
    # Without rotor speeds, normalised motor commands u1..uR (see jaxquad.sysid.commands).
    commands = not rotor_cols and bool(numbered("u"))
    prefix = "u" if commands else "w"
    if commands:
        rotor_cols = numbered("u")
    if commands and rotor_units != "rad/s":
        raise UserError(
            f"{name}: --rotor-units {rotor_units}: the log has motor commands u1..uR, not speeds"
        )
    if num_rotors is None:
        num_rotors = len(rotor_cols)
        if num_rotors == 0:
            raise UserError(
                f"{name}: {where_header}missing rotor speed columns w1..wR (or motor commands "
                "u1..uR)"
            )
    expected = [f"{prefix}{i + 1}" for i in range(num_rotors)]
    missing = [c for c in expected if c not in col]
    if missing:
        raise UserError(
            f"{name}: {where_header}missing column '{missing[0]}' (the vehicle has "
            f"{num_rotors} rotors: expected {', '.join(expected)})"
        )
    extra = [c for c in rotor_cols if c not in expected]
    if extra:
        raise UserError(
            f"{name}: {where_header}column '{extra[0]}' but the vehicle has {num_rotors} rotors"
        )

    pos_cols = _group(header, _POS, name, where_header)
    quat_cols = _group(header, _QUAT, name, where_header)
    euler_cols = _group(header, _EULER, name, where_header) if quat_cols is None else None
    vel_cols = _group(header, _VEL, name, where_header)
    rate_cols = _group(header, _RATES, name, where_header)
    acc_cols = _group(header, _ACCEL, name, where_header)
    att_cols = quat_cols or euler_cols
    has_pose = pos_cols is not None and att_cols is not None
    has_imu = acc_cols is not None and rate_cols is not None
    # A partial pose is refused unless the IMU columns carry the log on their own.
    if pos_cols is not None and att_cols is None and not has_imu:
        raise UserError(
            f"{name}: {where_header}positions without attitude: missing column 'qx' "
            "(qx, qy, qz, qw, or roll, pitch, yaw)"
        )
    if att_cols is not None and pos_cols is None and not has_imu:
        raise UserError(f"{name}: {where_header}attitude without positions: missing column 'x'")
    if not has_pose and not has_imu:
        missing = "x" if acc_cols is None else "p"
        raise UserError(
            f"{name}: {where_header}missing column '{missing}': a log needs positions and "
            "attitude (x, y, z, qx, qy, qz, qw) or IMU columns (ax, ay, az, p, q, r)"
        )
    if vel_cols is not None and not has_pose and not has_imu:
        raise UserError(f"{name}: {where_header}velocities without positions: missing column 'x'")

    def take(cols: list[str] | None) -> np.ndarray | None:
        return None if cols is None else data[:, [col[c] for c in cols]]

    t = data[:, col["t"]]
    if t.shape[0] < 2:
        raise UserError(f"{name}: only {t.shape[0]} data row; a log needs at least two")
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        k = bad[0] + 1
        raise UserError(
            f"{name}: {where[k]}: time does not increase (t = {t[k]:.9g} after {t[k - 1]:.9g})"
        )
    w = take(expected) * (1.0 if commands else ROTOR_UNITS[rotor_units])
    outside = np.argwhere((w < 0) | (w > 1)) if commands else np.empty((0, 2), int)
    if outside.size:
        row, rotor = outside[0]
        raise UserError(
            f"{name}: {where[row]}: motor command {w[row, rotor]:.6g} in column 'u{rotor + 1}' "
            "is outside [0, 1]"
        )
    neg = np.argwhere(w < 0)
    if neg.size:
        row, rotor = neg[0]
        raise UserError(
            f"{name}: {where[row]}: negative rotor speed in column 'w{rotor + 1}' "
            "(rotor speeds are magnitudes; the spin sign is the vehicle's rotor_directions)"
        )

    quat = None
    if not has_pose:
        pass
    elif quat_cols is not None:
        quat = take(quat_cols)
        norm = np.linalg.norm(quat, axis=1)
        off = np.nonzero(np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE)[0]
        if off.size:
            row = off[0]
            raise UserError(
                f"{name}: {where[row]}: quaternion (qx, qy, qz, qw) has norm {norm[row]:.6g}, "
                "expected a unit quaternion, scalar last"
            )
        quat = quat / norm[:, None]
    elif euler_cols is not None:
        quat = _np_quat.from_euler(take(euler_cols))
    return FlightLog(
        t=t,
        rotor_speed=w,
        pos=take(pos_cols) if has_pose else None,
        quat=quat if has_pose else None,
        vel=take(vel_cols) if has_pose else None,
        omega=take(rate_cols),
        accel=take(acc_cols),
        source=str(path),
        commands=commands,
    )


def split_at_gaps(log: FlightLog, factor: float = 5.0, min_samples: int = 20) -> list[FlightLog]:
    """The log cut where the time between two samples exceeds `factor` times its median:
    the rotor speed of the sample before a gap would otherwise be held across it. Segments
    of fewer than `min_samples` samples are dropped."""
    step = np.diff(log.t)
    cuts = np.nonzero(step > factor * np.median(step))[0] + 1
    bounds = [0, *cuts.tolist(), log.num_samples]
    return [
        log.slice(a, b)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        if b - a >= min_samples
    ]
