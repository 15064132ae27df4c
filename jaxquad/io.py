"""Files: trajectory CSV/NPZ output, control CSV input, initial-state JSON input.

Readers validate everything at the boundary and raise `UserError` with the file name and, for
CSV files, the line number (the header is line 1).
"""

from __future__ import annotations

import csv
import io
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxquad.errors import UserError
from jaxquad.multirotor.params import parse_json
from jaxquad.multirotor.state import State, quat_to_euler

__all__ = [
    "trajectory_columns",
    "trajectory_table",
    "write_trajectory",
    "write_table",
    "read_controls",
    "controls_to_steps",
    "read_init",
    "read_csv_table",
    "read_csv_table_lines",
]


def trajectory_columns(num_rotors: int) -> list[str]:
    """Column names of the trajectory CSV for R rotors."""
    return (
        ["t", "x", "y", "z", "vx", "vy", "vz", "qx", "qy", "qz", "qw", "p", "q", "r"]
        + [f"w{i + 1}" for i in range(num_rotors)]
        + ["roll", "pitch", "yaw"]
    )


def trajectory_table(t: np.ndarray, states: State) -> np.ndarray:
    """(T, C) float64 table in `trajectory_columns` order from saved states (time axis first)."""
    quat = np.asarray(states.quat, dtype=np.float64)
    euler = np.asarray(jax.vmap(quat_to_euler)(quat))
    return np.column_stack(
        [
            np.asarray(t, dtype=np.float64),
            np.asarray(states.pos, dtype=np.float64),
            np.asarray(states.vel, dtype=np.float64),
            quat,
            np.asarray(states.omega, dtype=np.float64),
            np.asarray(states.rotor_speed, dtype=np.float64),
            euler,
        ]
    )


def _umask_mode() -> int:
    """The mode `open` gives a new file: 0o666 less the process's umask."""
    umask = os.umask(0o022)
    os.umask(umask)
    return 0o666 & ~umask


def _atomic_write(path: Path, write: Any) -> None:
    """Write through a temporary file in the same folder, then rename over `path`; the file
    gets the mode any program's would (mkstemp's is 0600, unreadable for the user's group)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_trajectory(path: str | Path, t: np.ndarray, states: State) -> None:
    """Write saved states as a trajectory CSV or NPZ (chosen by the suffix)."""
    columns = trajectory_columns(np.shape(states.rotor_speed)[-1])
    write_table(path, columns, trajectory_table(t, states))


def write_table(path: str | Path, columns: Sequence[str], table: np.ndarray) -> None:
    """Write named columns as CSV (header row) or NPZ (one array per column), by the
    suffix, atomically; errors name the --out option."""
    path = Path(path)
    if path.suffix.lower() == ".csv":

        def write(tmp: Path) -> None:
            with open(tmp, "w", newline="", encoding="utf-8") as fh:
                fh.write(",".join(columns) + "\n")
                np.savetxt(fh, table, delimiter=",", fmt="%.17g")

    elif path.suffix.lower() == ".npz":

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **{name: table[:, i] for i, name in enumerate(columns)})

    else:
        raise UserError(f"--out {path}: output must end in .csv or .npz")
    try:
        _atomic_write(path, write)
    except OSError as exc:
        raise UserError(f"--out {path}: cannot write ({exc.strerror or exc})") from None


def read_csv_table(path: str | Path, option: str) -> tuple[list[str], np.ndarray]:
    """Read a numeric CSV with a header row; refuse empty, ragged or non-finite rows."""
    header, data, _ = read_csv_table_lines(path, option)
    return header, data


def read_csv_table_lines(path: str | Path, option: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """`read_csv_table`, plus the line number in the file of each data row (header: line 1)."""
    name = f"{option} {path}" if option else str(path)
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise UserError(f"{name}: no such file") from None
    except OSError as exc:
        raise UserError(f"{name}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise UserError(f"{name}: line {line}: not UTF-8 text") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader)
    except StopIteration:
        raise UserError(f"{name}: line 1: empty file, expected a header row") from None
    except csv.Error as exc:
        raise UserError(f"{name}: line 1: not a CSV file ({exc})") from None
    header = [h.strip() for h in header]
    if len(set(header)) != len(header):
        raise UserError(f"{name}: line 1: duplicate column names")
    rows: list[list[float]] = []
    lines: list[int] = []
    line = reader.line_num
    try:
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise UserError(
                    f"{name}: line {line}: {len(row)} values but the header has "
                    f"{len(header)} columns"
                )
            try:
                values = [float(c) for c in row]
            except ValueError:
                bad = next(c for c in row if not _is_float(c))
                raise UserError(f"{name}: line {line}: not a number: {bad.strip()!r}") from None
            if not all(math.isfinite(v) for v in values):
                col = header[next(i for i, v in enumerate(values) if not math.isfinite(v))]
                raise UserError(f"{name}: line {line}: non-finite value in column '{col}'")
            rows.append(values)
            lines.append(line)
    except csv.Error as exc:
        raise UserError(f"{name}: line {reader.line_num}: unreadable CSV ({exc})") from None
    if not rows:
        raise UserError(f"{name}: line 2: no data rows after the header")
    return header, np.asarray(rows, dtype=np.float64), np.asarray(lines)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_time(name: str, t: np.ndarray, lines: np.ndarray) -> None:
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        line = int(lines[bad[0] + 1])
        raise UserError(f"{name}: line {line}: time does not increase (t = {t[bad[0] + 1]:g})")


def read_controls(path: str | Path, num_rotors: int) -> tuple[np.ndarray, np.ndarray]:
    """Read a controls CSV with columns ``t, w1..wR`` (rad/s). Returns (t (K,), w (K, R))."""
    name = f"--controls {path}"
    header, data, lines = read_csv_table_lines(path, "--controls")
    expected = ["t"] + [f"w{i + 1}" for i in range(num_rotors)]
    missing = [c for c in expected if c not in header]
    if missing:
        raise UserError(
            f"{name}: line 1: missing column '{missing[0]}' (the vehicle has {num_rotors} rotors: "
            f"expected {', '.join(expected)})"
        )
    extra = [c for c in header if c.startswith("w") and c[1:].isdigit() and c not in expected]
    if extra:
        raise UserError(
            f"{name}: line 1: column '{extra[0]}' but the vehicle has {num_rotors} rotors"
        )
    t = data[:, header.index("t")]
    w = data[:, [header.index(c) for c in expected[1:]]]
    _check_time(name, t, lines)
    if t[0] > 0:
        raise UserError(
            f"{name}: line {int(lines[0])}: the first row must be at t <= 0 (got t = {t[0]:g})"
        )
    neg = np.nonzero(np.any(w < 0, axis=1))[0]
    if neg.size:
        raise UserError(f"{name}: line {int(lines[neg[0]])}: rotor speeds must be non-negative")
    return t, w


def controls_to_steps(t_rows: np.ndarray, w_rows: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """Zero-order hold: the command of each step k is the row i with t_i <= k dt < t_{i+1}."""
    t_steps = np.arange(steps) * dt
    index = np.searchsorted(t_rows, t_steps + 1e-9 * dt, side="right") - 1
    return w_rows[np.clip(index, 0, len(t_rows) - 1)]


_INIT_SHAPES = {"pos": 3, "vel": 3, "quat": 4, "omega": 3}


def read_init(path: str | Path, num_rotors: int) -> dict[str, np.ndarray]:
    """Read an initial-state JSON (keys pos, vel, quat, omega, rotor_speed; all optional)."""
    name = f"--init {path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{name}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{name}: cannot read ({exc})") from None
    values = parse_json(text, name)
    if not isinstance(values, dict):
        raise UserError(
            f"{name}: expected a JSON object with keys pos, vel, quat, omega, rotor_speed"
        )
    shapes = dict(_INIT_SHAPES, rotor_speed=num_rotors)
    out: dict[str, np.ndarray] = {}
    for key, value in values.items():
        if key not in shapes:
            raise UserError(f"{name}: key '{key}': unknown key (known: {', '.join(shapes)})")
        arr = _vector(value, shapes[key], f"{name}: key '{key}'")
        out[key] = arr
    if "quat" in out:
        norm = float(np.linalg.norm(out["quat"]))
        if abs(norm - 1.0) > 1e-6:
            raise UserError(
                f"{name}: key 'quat': not a unit quaternion (norm {norm:.6g}); "
                "order is (qx, qy, qz, qw)"
            )
        out["quat"] = out["quat"] / norm
    if "rotor_speed" in out and np.any(out["rotor_speed"] < 0):
        raise UserError(f"{name}: key 'rotor_speed': rotor speeds must be non-negative")
    return out


def _vector(value: Any, length: int, where: str) -> np.ndarray:
    if (
        not isinstance(value, Sequence)
        or isinstance(value, str)
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
    ):
        raise UserError(f"{where}: expected a list of {length} numbers")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except OverflowError:
        raise UserError(f"{where}: number too large") from None
    if arr.shape != (length,):
        raise UserError(f"{where}: expected {length} numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{where}: values must be finite")
    return arr
