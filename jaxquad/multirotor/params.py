"""Vehicle parameters: the `Params` pytree, validation, presets and file loading.

A `Params` holds the physical constants of one multirotor (or, with a leading batch axis on
its leaves, of many). Every numeric field is an array leaf, so any of them can be traced,
batched with `vmap` or differentiated. Which optional force terms are evaluated at all is
decided by the static `terms` field, so a vehicle without drag, motor lag or gyroscopic
torque pays nothing for them inside `jit`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import tomllib
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._pytree import pytree_dataclass, static_field
from jaxquad.errors import UserError

__all__ = [
    "Params",
    "Terms",
    "make_params",
    "params_from_dict",
    "load_params",
    "params_to_dict",
    "plain_values",
    "read_params_file",
    "read_text",
    "toml_value",
    "preset",
    "preset_names",
    "preset_source",
    "PRESETS",
]

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class Terms:
    """Static switches for the optional parts of the force model.

    Each switch picks a code path at trace time; a switched-off term is not computed.
    `make_params` and the loaders set a switch when its parameter is non-zero; set one
    explicitly (``params.replace(terms=...)``) to differentiate with respect to a parameter
    whose nominal value is zero.
    """

    drag: bool = False
    rotor_drag: bool = False
    motor_lag: bool = False
    gyroscopic: bool = False
    saturation: bool = False
    ground_effect: bool = False

    def replace(self, **changes: bool) -> Terms:
        return dataclasses.replace(self, **changes)


# Field name -> number of dimensions of that leaf for one vehicle. Order is the file order.
_LEAF_NDIM: dict[str, int] = {
    "mass": 0,
    "inertia": 2,
    "rotor_positions": 2,
    "rotor_directions": 1,
    "k_thrust": 0,
    "k_torque": 0,
    "drag": 1,
    "rotor_drag": 1,
    "motor_tau": 0,
    "rotor_inertia": 0,
    "rotor_speed_min": 0,
    "rotor_speed_max": 0,
    "gravity": 0,
    "rotor_radius": 0,
}
REQUIRED_KEYS = ("mass", "inertia", "rotor_positions", "rotor_directions", "k_thrust", "k_torque")
DEFAULTS: dict[str, Any] = {
    "drag": [0.0, 0.0, 0.0],
    "rotor_drag": [0.0, 0.0, 0.0],
    "motor_tau": 0.0,
    "rotor_inertia": 0.0,
    "rotor_speed_min": 0.0,
    "rotor_speed_max": math.inf,
    "gravity": 9.81,
    "rotor_radius": 0.0,
}
# Keys of the parameter files that are switches, not values: key -> `Terms` field.
SWITCH_KEYS = {"ground_effect": "ground_effect"}


@pytree_dataclass
class Params:
    """Physical parameters of a multirotor. SI units; body frame FLU.

    Attributes:
      mass: () kg.
      inertia: (3, 3) body-frame inertia tensor about the centre of mass, kg m^2.
      rotor_positions: (R, 3) rotor centres in the body frame, m.
      rotor_directions: (R,) +1/-1, sign of each rotor's reaction torque about +z_B.
      k_thrust: () thrust coefficient, T_i = k_thrust w_i^2, N/(rad/s)^2.
      k_torque: () reaction torque coefficient, Q_i = s_i k_torque w_i^2, N m/(rad/s)^2.
      drag: (3,) linear body drag, F_B = -diag(drag) v_B, N s/m.
      rotor_drag: (3,) per-rotor drag, H_i = -w_i diag(rotor_drag) v_i, N s/m per rad/s.
      motor_tau: () first-order rotor lag time constant, s (0: instant rotors).
      rotor_inertia: () rotor spin inertia for the gyroscopic torque, kg m^2.
      rotor_speed_min, rotor_speed_max: () command saturation, rad/s.
      gravity: () m/s^2, acting along -z of the world frame.
      rotor_radius: () rotor radius for the ground effect, m (0: not given).
      terms: static `Terms`: which optional force terms are evaluated.

    Leaves may carry a leading batch axis (one parameter set per vehicle).
    """

    mass: Array
    inertia: Array
    rotor_positions: Array
    rotor_directions: Array
    k_thrust: Array
    k_torque: Array
    drag: Array
    rotor_drag: Array
    motor_tau: Array
    rotor_inertia: Array
    rotor_speed_min: Array
    rotor_speed_max: Array
    gravity: Array
    rotor_radius: Array
    terms: Terms = static_field(default_factory=Terms)

    @property
    def num_rotors(self) -> int:
        """Number of rotors R (static)."""
        return self.rotor_directions.shape[-1]

    def replace(self, **changes: Any) -> Params:
        """A copy with some fields changed.

        New leaves take the dtype of the leaves they replace. Unless `terms` is given, the
        switch of each changed optional term follows the new value when that value is concrete
        (non-zero switches it on, zero off); a traced value keeps the current switch.
        """
        for name, value in list(changes.items()):
            if name in _LEAF_NDIM:
                changes[name] = jnp.asarray(value, dtype=getattr(self, name).dtype)
        if "terms" not in changes:
            concrete = {
                name: value
                for name, value in changes.items()
                if name in _TERM_OF_FIELD and not isinstance(value, jax.core.Tracer)
            }
            # Saturation depends on both bounds: take the unchanged one from self.
            bounds = ("rotor_speed_min", "rotor_speed_max")
            if any(b in concrete for b in bounds):
                for b in bounds:
                    current = getattr(self, b)
                    if b not in changes and not isinstance(current, jax.core.Tracer):
                        concrete[b] = current
            changes["terms"] = self.terms.replace(**_term_flags(concrete, self.terms))
        return dataclasses.replace(self, **changes)


_TERM_OF_FIELD = {
    "drag": "drag",
    "rotor_drag": "rotor_drag",
    "motor_tau": "motor_lag",
    "rotor_inertia": "gyroscopic",
    "rotor_speed_min": "saturation",
    "rotor_speed_max": "saturation",
}


def _term_flags(values: Mapping[str, Any], terms: Terms) -> dict[str, bool]:
    """Switches implied by concrete values of the optional fields present in `values`."""
    flags: dict[str, bool] = {}
    for name in ("drag", "rotor_drag", "motor_tau", "rotor_inertia"):
        if name in values:
            flags[_TERM_OF_FIELD[name]] = bool(np.any(np.asarray(values[name]) != 0))
    if "rotor_speed_min" in values or "rotor_speed_max" in values:
        lo = values.get("rotor_speed_min")
        hi = values.get("rotor_speed_max")
        on = False
        if lo is not None:
            on |= bool(np.any(np.asarray(lo) > 0))
        if hi is not None:
            on |= bool(np.any(np.isfinite(np.asarray(hi))))
        if lo is None or hi is None:
            on |= terms.saturation
        flags["saturation"] = on
    return flags


def leaf_ndims() -> dict[str, int]:
    """Dimensions of each `Params` leaf for a single vehicle."""
    return dict(_LEAF_NDIM)


# --------------------------------------------------------------------------- validation


def _where(source: str | None, key: str) -> str:
    return f"{source}: key '{key}'" if source else f"parameter '{key}'"


def _is_numeric(value: Any) -> bool:
    """True for numbers and (nested) lists or arrays of numbers; False for bools and strings."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, numbers.Real):
        return True
    if isinstance(value, (np.ndarray, jax.Array)):
        return value.dtype.kind in "fiu"
    if isinstance(value, (list, tuple)):
        return all(_is_numeric(v) for v in value)
    return False


def _as_float_array(value: Any, key: str, source: str | None) -> np.ndarray:
    if not _is_numeric(value):
        raise UserError(f"{_where(source, key)}: expected numbers, got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise UserError(f"{_where(source, key)}: expected numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr[~np.isposinf(arr)] if key == "rotor_speed_max" else arr)):
        raise UserError(f"{_where(source, key)}: values must be finite")
    return arr


def validate_dict(values: Mapping[str, Any], source: str | None = None) -> dict[str, np.ndarray]:
    """Check a mapping of parameter-file keys and return float64 arrays with defaults filled
    (and the switches given, such as ground_effect, as bools).

    Raises `UserError` naming `source` and the offending key.
    """
    if not isinstance(values, Mapping):
        raise UserError(f"{source or 'parameters'}: expected a table of parameter keys")
    unknown = [k for k in values if k not in _LEAF_NDIM and k not in SWITCH_KEYS]
    if unknown:
        known = ", ".join([*_LEAF_NDIM, *SWITCH_KEYS])
        raise UserError(f"{_where(source, unknown[0])}: unknown key (known keys: {known})")
    missing = [k for k in REQUIRED_KEYS if k not in values]
    if missing:
        raise UserError(f"{_where(source, missing[0])}: required key is missing")

    out: dict[str, np.ndarray] = {}
    for key in _LEAF_NDIM:
        raw = values[key] if key in values else DEFAULTS[key]
        out[key] = _as_float_array(raw, key, source)

    def scalar(key: str, *, positive: bool = False, nonneg: bool = False) -> None:
        arr = out[key]
        if arr.shape != ():
            raise UserError(f"{_where(source, key)}: expected a single number")
        if positive and not arr > 0:
            raise UserError(f"{_where(source, key)}: must be positive, got {float(arr):g}")
        if nonneg and not arr >= 0:
            raise UserError(f"{_where(source, key)}: must be non-negative, got {float(arr):g}")

    scalar("mass", positive=True)
    scalar("k_thrust", positive=True)
    scalar("k_torque", nonneg=True)
    scalar("motor_tau", nonneg=True)
    scalar("rotor_inertia", nonneg=True)
    scalar("rotor_speed_min", nonneg=True)
    scalar("rotor_speed_max", positive=True)
    scalar("gravity", nonneg=True)
    scalar("rotor_radius", nonneg=True)
    for key in SWITCH_KEYS:
        if key in values and not isinstance(values[key], (bool, np.bool_)):
            raise UserError(f"{_where(source, key)}: expected true or false, got {values[key]!r}")
    if values.get("ground_effect") and not out["rotor_radius"] > 0:
        raise UserError(f"{_where(source, 'ground_effect')}: needs rotor_radius (m)")
    for key in SWITCH_KEYS:
        if key in values:
            out[key] = bool(values[key])
    if not out["rotor_speed_max"] > out["rotor_speed_min"]:
        raise UserError(f"{_where(source, 'rotor_speed_max')}: must exceed rotor_speed_min")

    inertia = out["inertia"]
    if inertia.shape == (3,):
        inertia = np.diag(inertia)
    if inertia.shape != (3, 3):
        raise UserError(
            f"{_where(source, 'inertia')}: expected a 3x3 matrix or [Ixx, Iyy, Izz], "
            f"got shape {inertia.shape}"
        )
    if not np.allclose(inertia, inertia.T, rtol=1e-9, atol=1e-12 * np.abs(inertia).max()):
        raise UserError(f"{_where(source, 'inertia')}: matrix is not symmetric")
    if np.linalg.eigvalsh(inertia).min() <= 0:
        raise UserError(f"{_where(source, 'inertia')}: matrix is not positive definite")
    # Halve only the pairs that differ: halving a symmetric pair rounds a subnormal entry.
    out["inertia"] = np.where(inertia == inertia.T, inertia, 0.5 * inertia + 0.5 * inertia.T)

    pos = out["rotor_positions"]
    if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 1:
        raise UserError(
            f"{_where(source, 'rotor_positions')}: expected a list of [x, y, z] per rotor"
        )
    dirs = out["rotor_directions"]
    if dirs.ndim != 1:
        raise UserError(f"{_where(source, 'rotor_directions')}: expected a list of +1/-1")
    if dirs.shape[0] != pos.shape[0]:
        raise UserError(
            f"{_where(source, 'rotor_directions')}: has {dirs.shape[0]} entries but "
            f"rotor_positions has {pos.shape[0]}"
        )
    if not np.all(np.abs(dirs) == 1):
        raise UserError(f"{_where(source, 'rotor_directions')}: entries must be +1 or -1")
    for key in ("drag", "rotor_drag"):
        if out[key].shape != (3,):
            raise UserError(f"{_where(source, key)}: expected three numbers [x, y, z]")
        if np.any(out[key] < 0):
            raise UserError(f"{_where(source, key)}: must be non-negative")
    return out


def make_params(dtype: Any = None, terms: Terms | None = None, **values: Any) -> Params:
    """Build a validated `Params` from parameter-file keys (keyword arguments).

    Args:
      dtype: floating dtype of the leaves; default is JAX's default float (float32 unless
        x64 is enabled).
      terms: static switches; by default derived from which optional values are non-zero.
      **values: the keys of the parameter file (docs/parameter-files.md), SI units.
    """
    return params_from_dict(values, dtype=dtype, terms=terms)


def params_from_dict(
    values: Mapping[str, Any],
    *,
    source: str | None = None,
    dtype: Any = None,
    terms: Terms | None = None,
) -> Params:
    """Validate a mapping of parameter-file keys and build `Params`."""
    arrays = validate_dict(values, source)
    switches = {field: arrays.pop(key) for key, field in SWITCH_KEYS.items() if key in arrays}
    if terms is None:
        terms = Terms(**_term_flags(arrays, Terms()), **switches)
    dtype = jnp.zeros(()).dtype if dtype is None else _available(dtype)
    # converted on the host and put as they are (jnp.asarray compiles a program per shape)
    leaves = {k: jax.device_put(np.asarray(v, dtype=dtype)) for k, v in arrays.items()}
    return Params(**leaves, terms=terms)


def _available(dtype: Any) -> np.dtype:
    """The dtype JAX gives for a requested one; a float64 with x64 off becomes float32 with a
    warning, as `jnp.asarray` does."""
    try:
        requested = np.dtype(dtype)
    except TypeError:
        raise UserError(f"dtype {dtype!r} is not a NumPy dtype (float32 or float64)") from None
    if not np.issubdtype(requested, np.floating):
        raise UserError(f"dtype {requested}: parameters are floating point (float32 or float64)")
    given = np.dtype(jax.dtypes.canonicalize_dtype(requested))
    if given != requested:
        warnings.warn(
            f"dtype {requested} is not available with x64 off (jax.config.update("
            f"'jax_enable_x64', True) turns it on): the parameters are {given}",
            UserWarning,
            stacklevel=3,
        )
    return given


def params_to_dict(params: Params) -> dict[str, Any]:
    """Plain-Python parameter-file mapping of an unbatched `Params` (for TOML/JSON output);
    `rotor_radius` and `ground_effect` only where given."""
    keys = [k for k in _LEAF_NDIM if k != "rotor_radius" or float(params.rotor_radius) > 0]
    out = plain_values({key: getattr(params, key) for key in keys})
    for key, field in SWITCH_KEYS.items():
        if getattr(params.terms, field):
            out[key] = True
    return out


def plain_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """Parameter values (arrays) as plain Python numbers and lists, ready for TOML or JSON;
    rotor directions as integers."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, (bool, np.bool_)):  # a switch (ground_effect)
            out[key] = bool(value)
            continue
        arr = np.asarray(value, dtype=np.float64)
        out[key] = [int(v) for v in arr] if key == "rotor_directions" else arr.tolist()
    return out


def load_params(path: str | Path, *, dtype: Any = None) -> Params:
    """Load and validate a parameter file (`.toml` or `.json`, same keys).

    Raises `UserError` naming the file (and line, for syntax errors) and the key at fault.
    """
    return params_from_dict(read_params_file(path), source=str(path), dtype=dtype)


def read_params_file(path: str | Path) -> dict[str, Any]:
    """The keys of a parameter file (`.toml` or `.json`) as read, before validation.

    Raises `UserError` naming the file (and line, for syntax errors).
    """
    path = Path(path)
    name = str(path)
    text = read_text(path, "parameter file")
    suffix = path.suffix.lower()
    if suffix == ".toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise UserError(f"{name}: invalid TOML: {exc}") from None
    if suffix == ".json":
        return parse_json(text, name)
    raise UserError(f"{name}: parameter file must end in .toml or .json")


def read_text(path: Path, kind: str) -> str:
    """The text of a user's file; `UserError` naming it if it is missing or unreadable."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: no such {kind}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read {kind} ({exc})") from None


def parse_json(text: str, name: str) -> Any:
    """JSON text as read; `UserError` naming `name` (and the line) for a syntax error or a key
    given twice in one object (as TOML refuses)."""
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys(name))
    except json.JSONDecodeError as exc:
        raise UserError(f"{name}: line {exc.lineno}: invalid JSON: {exc.msg}") from None


def _no_duplicate_keys(name: str) -> Any:
    """A `json.loads` object hook that refuses a key given twice (as TOML does)."""

    def hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in pairs:
            if key in out:
                raise UserError(f"{name}: key '{key}': given twice")
            out[key] = value
        return out

    return hook


def write_params_toml(params: Params, path: str | Path) -> None:
    """Write an unbatched `Params` as a parameter file that `load_params` reads back."""
    lines = []
    for key, value in params_to_dict(params).items():
        lines.append(f"{key} = {toml_value(value)}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def toml_value(value: Any) -> str:
    """A TOML value: numbers (inf as inf), booleans, strings and (nested) lists of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    return str(value)


# --------------------------------------------------------------------------- presets


def _plus_layout(arm: float) -> list[list[float]]:
    """The "+" layout of the course notes: rotors 1-4 front, right, back, left."""
    return [[arm, 0.0, 0.0], [0.0, -arm, 0.0], [-arm, 0.0, 0.0], [0.0, arm, 0.0]]


def _ring_layout(count: int, arm: float) -> list[list[float]]:
    """Rotors on a circle, rotor 1 straight ahead, numbered clockwise seen from above."""
    angles = [-2.0 * math.pi * i / count for i in range(count)]
    return [[arm * math.cos(a), arm * math.sin(a), 0.0] for a in angles]


def _alternating(count: int) -> list[int]:
    return [1 if i % 2 == 0 else -1 for i in range(count)]


_CF_ARM = 0.043 * math.sqrt(0.5)

PRESETS: dict[str, tuple[dict[str, Any], str]] = {
    "seed004": (
        {
            "mass": 0.450,
            "inertia": [4.85e-3, 4.85e-3, 8.80e-3],
            "rotor_positions": _plus_layout(0.225),
            "rotor_directions": [1, -1, 1, -1],
            "k_thrust": 2.98e-6,
            "k_torque": 1.14e-7,
            "gravity": 9.81,
        },
        "The '+' quadcopter of the course notes on quadcopter dynamics: arm 0.225 m, no drag, "
        "instant motors.",
    ),
    "luukkonen": (
        {
            "mass": 0.468,
            "inertia": [4.856e-3, 4.856e-3, 8.801e-3],
            "rotor_positions": _plus_layout(0.225),
            "rotor_directions": [1, -1, 1, -1],
            "k_thrust": 2.980e-6,
            "k_torque": 1.140e-7,
            "drag": [0.25, 0.25, 0.25],
            "rotor_inertia": 3.357e-5,
            "gravity": 9.81,
        },
        "T. Luukkonen, 'Modelling and control of quadcopter', Aalto University (2011), Table 1.",
    ),
    "crazyflie": (
        {
            "mass": 0.03,
            "inertia": [1.43e-5, 1.43e-5, 2.89e-5],
            "rotor_positions": [
                [_CF_ARM, _CF_ARM, 0.0],
                [_CF_ARM, -_CF_ARM, 0.0],
                [-_CF_ARM, -_CF_ARM, 0.0],
                [-_CF_ARM, _CF_ARM, 0.0],
            ],
            "rotor_directions": [1, -1, 1, -1],
            "k_thrust": 2.3e-8,
            "k_torque": 7.8e-10,
            "rotor_drag": [1.02506e-6, 1.02506e-6, 7.553e-7],
            "motor_tau": 0.072,
            "rotor_speed_min": 0.0,
            "rotor_speed_max": 2500.0,
            "gravity": 9.81,
        },
        "Bitcraze Crazyflie 2.x, X layout; values as in RotorPy's crazyflie_params "
        "(Förster 2015 system identification).",
    ),
    "hexacopter": (
        {
            "mass": 1.5,
            "inertia": [2.9e-2, 2.9e-2, 5.5e-2],
            "rotor_positions": _ring_layout(6, 0.275),
            "rotor_directions": _alternating(6),
            "k_thrust": 9.8e-6,
            "k_torque": 1.6e-7,
            "drag": [0.1, 0.1, 0.15],
            "motor_tau": 0.03,
            "rotor_speed_min": 50.0,
            "rotor_speed_max": 1100.0,
            "gravity": 9.81,
        },
        "Representative 550 mm hexacopter (F550-class frame, 10-inch props); jaxquad's own "
        "round numbers, not a measured vehicle.",
    ),
    "octocopter": (
        {
            "mass": 3.2,
            "inertia": [9.0e-2, 9.0e-2, 0.17],
            "rotor_positions": _ring_layout(8, 0.40),
            "rotor_directions": _alternating(8),
            "k_thrust": 1.1e-5,
            "k_torque": 2.0e-7,
            "drag": [0.2, 0.2, 0.3],
            "motor_tau": 0.04,
            "rotor_speed_min": 50.0,
            "rotor_speed_max": 1100.0,
            "gravity": 9.81,
        },
        "Representative 800 mm octocopter (S1000-class frame, 15-inch props); jaxquad's own "
        "round numbers, not a measured vehicle.",
    ),
}


def preset_names() -> list[str]:
    return list(PRESETS)


def preset_source(name: str) -> str:
    return PRESETS[_check_preset(name)][1]


def _check_preset(name: str) -> str:
    if name not in PRESETS:
        raise UserError(f"unknown preset '{name}' (available: {', '.join(PRESETS)})")
    return name


def preset(name: str, *, dtype: Any = None) -> Params:
    """The named preset vehicle (see `preset_names`)."""
    values, _ = PRESETS[_check_preset(name)]
    return params_from_dict(values, source=f"preset {name}", dtype=dtype)
