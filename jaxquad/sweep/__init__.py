"""Monte-Carlo sweeps: many vehicles drawn around a nominal one, each recovering to hover.

A study (`Study`, a TOML file) names a nominal vehicle, the spread of its parameters, a
disturbed start and a controller. Vehicle i gets its own mass, inertia, thrust and torque
coefficients, arm length and rotor lag, starts at the hover point with a tilted attitude,
body rates and a velocity, and is flown by a controller built for the *nominal* vehicle (a
robustness study: the controller does not know the vehicle's true parameters). For each
vehicle the sweep records whether it recovered, its settle time, the altitude it lost, its
peak tilt, the time its rotors spent at a speed bound, and whether it diverged.

The batch runs in chunks of vehicles; each finished chunk is written atomically to
``DIR/chunks/``, so a killed sweep loses at most the chunk in flight and `run_sweep` with
``resume=True`` finishes it. Each chunk runs on every local device at once (``jax.shard_map``
over a one-axis mesh), in blocks of a fixed number of vehicles per device; since the block
size depends only on the study, a vehicle's results are the same to the last bit whatever the
chunk size and the number of devices, and so is the summary. Several processes (hosts) split
the chunks between them (chunk k goes to process k mod P, see `run_sweep`), and process 0
merges the results.

Random draws come from NumPy's PCG64, seeded per block of 1024 vehicles from (seed, block), so
vehicle i's draws depend only on the seed and i.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control import CONTROLLERS, make_controller, sample_and_hold
from jaxquad.errors import UserError
from jaxquad.integrate import COMPILER_OPTIONS, TABLEAUS, batch_rollout, is_finite
from jaxquad.io import _atomic_write
from jaxquad.multirotor.dynamics import hover_state
from jaxquad.multirotor.params import (
    PRESETS,
    Params,
    params_from_dict,
    plain_values,
    read_params_file,
    read_text,
    toml_value,
    validate_dict,
)
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.rotors import saturate

__all__ = [
    "Study",
    "SWEPT",
    "METRICS",
    "default_study",
    "load_study",
    "study_from_dict",
    "study_to_toml",
    "nominal_vehicle",
    "sample_vehicles",
    "simulate_vehicles",
    "run_sweep",
    "summarize",
    "summary_table",
    "plot_sweep",
    "spearman",
    "trace_times",
    "reference_trajectory",
    "TRAJECTORIES",
    "Recorder",
    "RecorderMemory",
    "DEFAULT_CHUNK",
]

Array = jax.Array

#: Parameters drawn around the nominal vehicle (relative spread each).
SWEPT = ("mass", "inertia", "k_thrust", "k_torque", "arm", "motor_tau")

#: Per-vehicle metrics and their units.
METRICS = {
    "settle_time": "s",
    "altitude_lost": "m",
    "peak_tilt": "deg",
    "saturation_time": "s",
    "final_error": "m",
}

_RNG_BLOCK = 1024  # vehicles per random-number stream
_MAX_BLOCK = 1024  # vehicles per device per compiled call
_MAX_TRACE = 2000  # altitude samples per vehicle
_PERCENTILES = (1, 5, 25, 50, 75, 95, 99)
_FAN = (1, 5, 25, 50, 75, 95, 99)  # percentile bands of the altitude fan chart


# --------------------------------------------------------------------------- the study


@dataclasses.dataclass(frozen=True)
class Study:
    """A Monte-Carlo study (`load_study` reads it from TOML: n, seed, duration, dt, integrator
    and precision at the top; the tables [vehicle]; [controller] name = controller, rate =
    controller_rate; [spread] distribution and the spreads; [initial] tilt, yaw, rate,
    velocity; [criteria] settle_position, settle_tilt, hold, diverge; [output] trace_rate).

    Attributes:
      n: number of vehicles.  seed: random seed (non-negative integer).
      duration: simulated time, s.  dt: integrator step, s.  integrator: "rk4" or "euler".
      precision: "float32" or "float64".
      vehicle: the nominal vehicle: {"preset": NAME} or {"params": FILE} and/or parameter
        keys (which override the preset or file); FILE is relative to the study file.
      controller: name ("pd", "cascaded", "se3", "lqr"), built for the nominal vehicle.
      controller_rate: Hz, the controller runs sample-and-hold at this rate; 0: evaluated at
        every integrator stage.
      distribution: "normal" (clipped at 3 sigma) or "uniform".
      spread: relative standard deviation (normal) or half-width (uniform) of each of
        `SWEPT`: value = nominal (1 + spread z). Inertia: each principal moment gets its own
        factor (J -> D^1/2 J D^1/2); arm: the rotors' horizontal positions scale together.
      tilt: deg, the initial tilt is uniform in [0, tilt] about a uniformly random horizontal
        axis.  yaw: deg, initial heading uniform in [-yaw, yaw] (the controller holds 0).
      rate: rad/s, standard deviation of each initial body rate.
      velocity: m/s, standard deviation of each initial velocity component.
      settle_position: m and settle_tilt: deg: a vehicle is settled within this distance of
        the hover point and this tilt.  hold: s, recovered means settled for at least the
        last `hold` seconds (settle_time <= duration - hold).
      diverge: m, a vehicle farther than this from the hover point (or non-finite) diverged.
      trace_rate: Hz, altitude samples per vehicle for the fan chart (0: none).
      trajectory: what the vehicles fly: "hover" at the origin, or one lap of a "circle" or
        "lemniscate" of `radius` m (half-width) in the horizontal plane z = 0, rest to rest
        over the whole flight, starting at the origin. Distances (settle, diverge, final
        error, altitude lost) are measured from the reference position at each time.
    """

    n: int = 10_000
    seed: int = 0
    duration: float = 5.0
    dt: float = 1e-3
    integrator: str = "rk4"
    precision: str = "float32"
    vehicle: Mapping[str, Any] = dataclasses.field(default_factory=lambda: {"preset": "crazyflie"})
    controller: str = "se3"
    controller_rate: float = 1000.0
    distribution: str = "normal"
    spread: Mapping[str, float] = dataclasses.field(
        default_factory=lambda: {
            "mass": 0.10,
            "inertia": 0.10,
            "k_thrust": 0.05,
            "k_torque": 0.10,
            "arm": 0.05,
            "motor_tau": 0.20,
        }
    )
    tilt: float = 30.0
    yaw: float = 30.0
    rate: float = 2.0
    velocity: float = 0.5
    settle_position: float = 0.1
    settle_tilt: float = 5.0
    hold: float = 1.0
    diverge: float = 50.0
    trace_rate: float = 20.0
    trajectory: str = "hover"
    radius: float = 1.0
    source: str | None = dataclasses.field(default=None, compare=False)

    @property
    def steps(self) -> int:
        return round(self.duration / self.dt)

    @property
    def trace_every(self) -> int:
        """Steps between altitude samples (0: no trace)."""
        return 0 if self.trace_rate == 0 else round(1.0 / (self.trace_rate * self.dt))

    def replace(self, **changes: Any) -> Study:
        """A copy with some fields changed, validated again."""
        values = study_to_dict(self)
        for key, value in changes.items():
            if key not in values:
                raise UserError(f"unknown study key '{key}'")
            values[key] = value
        return study_from_dict(values, source=self.source)


def default_study() -> Study:
    """The embedded default study (crazyflie, 10 000 vehicles, 5 s, SE(3) at 1 kHz)."""
    return Study()


_SECTIONS = {
    "spread": ("distribution",) + SWEPT,
    "initial": ("tilt", "yaw", "rate", "velocity"),
    "criteria": ("settle_position", "settle_tilt", "hold", "diverge"),
    "controller": ("name", "rate"),
    "reference": ("trajectory", "radius"),
    "output": ("trace_rate",),
}
TRAJECTORIES = ("hover", "circle", "lemniscate")
_TOP = ("n", "seed", "duration", "dt", "integrator", "precision")


def _at(source: str | None, key: str) -> str:
    return f"{source}: key '{key}'" if source else f"study key '{key}'"


def _number(value: Any, key: str, source: str | None, *, low: float = 0.0, strict=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{_at(source, key)}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < low or (strict and value <= low):
        bound = "positive" if strict and low == 0 else f"at least {low:g}"
        raise UserError(f"{_at(source, key)}: must be {bound}, got {value:g}")
    return value


def _integer(value: Any, key: str, source: str | None, *, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise UserError(f"{_at(source, key)}: expected a whole number, got {value!r}")
    if value < low:
        raise UserError(f"{_at(source, key)}: must be at least {low}, got {value}")
    return value


def _choice(value: Any, key: str, source: str | None, choices) -> str:
    if value not in choices:
        raise UserError(f"{_at(source, key)}: expected one of {', '.join(choices)}, got {value!r}")
    return value


def study_to_dict(study: Study) -> dict[str, Any]:
    """The study as flat field values (the inverse of `study_from_dict`)."""
    out = {f.name: getattr(study, f.name) for f in dataclasses.fields(study)}
    out.pop("source")
    out["vehicle"] = dict(study.vehicle)
    out["spread"] = dict(study.spread)
    return out


def study_from_dict(values: Mapping[str, Any], source: str | None = None) -> Study:
    """Validate flat study field values (see `Study`) and build the study."""
    d = Study()
    get = {f.name: values.get(f.name, getattr(d, f.name)) for f in dataclasses.fields(Study)}
    n = _integer(get["n"], "n", source, low=1)
    seed = _integer(get["seed"], "seed", source, low=0)
    duration = _number(get["duration"], "duration", source, strict=True)
    dt = _number(get["dt"], "dt", source, strict=True)
    if dt > duration:
        raise UserError(f"{_at(source, 'dt')}: longer than duration ({dt:g} > {duration:g})")
    steps = round(duration / dt)
    if abs(steps * dt - duration) > 1e-9 * duration:
        raise UserError(f"{_at(source, 'duration')}: not a whole number of steps of dt {dt:g}")
    integrator = _choice(get["integrator"], "integrator", source, tuple(TABLEAUS))
    precision = _choice(get["precision"], "precision", source, ("float32", "float64"))
    controller = _choice(get["controller"], "controller.name", source, tuple(CONTROLLERS))
    rate = _number(get["controller_rate"], "controller.rate", source)
    distribution = _choice(
        get["distribution"], "spread.distribution", source, ("normal", "uniform")
    )
    spread_in = get["spread"]
    if not isinstance(spread_in, Mapping):
        raise UserError(f"{_at(source, 'spread')}: expected a table")
    unknown = [k for k in spread_in if k not in SWEPT]
    if unknown:
        raise UserError(
            f"{_at(source, 'spread.' + unknown[0])}: unknown parameter (swept: {', '.join(SWEPT)})"
        )
    limit = 1.0 / 3.0 if distribution == "normal" else 1.0
    spread = {}
    for key in SWEPT:
        value = _number(spread_in.get(key, 0.0), f"spread.{key}", source)
        if value >= limit:
            raise UserError(
                f"{_at(source, 'spread.' + key)}: must be below {limit:.4g} so that every "
                f"{distribution} draw stays positive, got {value:g}"
            )
        spread[key] = value
    tilt = _number(get["tilt"], "initial.tilt", source)
    if tilt > 180.0:
        raise UserError(f"{_at(source, 'initial.tilt')}: at most 180 deg, got {tilt:g}")
    yaw = _number(get["yaw"], "initial.yaw", source)
    if yaw > 180.0:
        raise UserError(f"{_at(source, 'initial.yaw')}: at most 180 deg, got {yaw:g}")
    init_rate = _number(get["rate"], "initial.rate", source)
    velocity = _number(get["velocity"], "initial.velocity", source)
    settle_position = _number(
        get["settle_position"], "criteria.settle_position", source, strict=True
    )
    settle_tilt = _number(get["settle_tilt"], "criteria.settle_tilt", source, strict=True)
    hold = _number(get["hold"], "criteria.hold", source)
    if hold >= duration:
        raise UserError(f"{_at(source, 'criteria.hold')}: must be shorter than duration")
    diverge = _number(get["diverge"], "criteria.diverge", source, strict=True)
    if diverge <= settle_position:
        raise UserError(f"{_at(source, 'criteria.diverge')}: must exceed settle_position")
    trace_rate = _number(get["trace_rate"], "output.trace_rate", source)
    if trace_rate:
        every = 1.0 / (trace_rate * dt)
        if every < 1 - 1e-9 or abs(every - round(every)) > 1e-6 or steps % round(every):
            raise UserError(
                f"{_at(source, 'output.trace_rate')}: {trace_rate:g} Hz is not a whole number "
                f"of steps of dt {dt:g} dividing the {steps} steps"
            )
        if steps // round(every) > _MAX_TRACE:
            raise UserError(
                f"{_at(source, 'output.trace_rate')}: more than {_MAX_TRACE} samples per vehicle"
            )
    trajectory = _choice(get["trajectory"], "reference.trajectory", source, TRAJECTORIES)
    radius = _number(get["radius"], "reference.radius", source, strict=True)
    if trajectory != "hover" and controller in ("pd", "lqr"):
        raise UserError(
            f"{_at(source, 'controller.name')}: {controller} holds a hover only (use se3 or "
            f"cascaded to track a {trajectory})"
        )
    vehicle = get["vehicle"]
    if not isinstance(vehicle, Mapping):
        raise UserError(f"{_at(source, 'vehicle')}: expected a table")
    study = Study(
        n=n,
        seed=seed,
        duration=duration,
        dt=dt,
        integrator=integrator,
        precision=precision,
        vehicle=dict(vehicle),
        controller=controller,
        controller_rate=rate,
        distribution=distribution,
        spread=spread,
        tilt=tilt,
        yaw=yaw,
        rate=init_rate,
        velocity=velocity,
        settle_position=settle_position,
        settle_tilt=settle_tilt,
        hold=hold,
        diverge=diverge,
        trace_rate=trace_rate,
        trajectory=trajectory,
        radius=radius,
        source=source,
    )
    _nominal_values(study)  # validate the vehicle now, naming the study file
    return study


def _flatten_toml(values: Mapping[str, Any], source: str) -> dict[str, Any]:
    """TOML tables -> flat `Study` field values; unknown keys are errors."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        if key in _TOP:
            flat[key] = value
        elif key == "vehicle":
            if not isinstance(value, Mapping):
                raise UserError(f"{_at(source, 'vehicle')}: expected a table")
            flat["vehicle"] = dict(value)
        elif key in _SECTIONS:
            if not isinstance(value, Mapping):
                raise UserError(f"{_at(source, key)}: expected a table")
            for sub, item in value.items():
                if sub not in _SECTIONS[key]:
                    raise UserError(
                        f"{_at(source, key + '.' + sub)}: unknown key (known: "
                        f"{', '.join(_SECTIONS[key])})"
                    )
                if key == "spread" and sub != "distribution":
                    flat.setdefault("spread", {})[sub] = item
                elif key == "controller":
                    flat["controller" if sub == "name" else "controller_rate"] = item
                else:
                    flat[sub] = item
        else:
            known = ", ".join(_TOP + ("vehicle",) + tuple(_SECTIONS))
            raise UserError(f"{_at(source, key)}: unknown key (known: {known})")
    return flat


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file; errors name the file and key (or line)."""
    path = Path(path)
    text = read_text(path, "study file")
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: invalid TOML: {exc}") from None
    flat = _flatten_toml(values, str(path))
    if "spread" in flat:
        # A study file that gives a [spread] table sweeps exactly what it lists.
        flat["spread"] = {k: flat["spread"].get(k, 0.0) for k in SWEPT} | flat["spread"]
    return study_from_dict(flat, source=str(path))


def study_to_toml(study: Study) -> str:
    """The study as a TOML file that `load_study` reads back to an equal study.

    A vehicle given by a parameter file is written out in full (its parameter keys), so the
    file reproduces the study without the parameter file.
    """
    vehicle = dict(study.vehicle)
    if "params" in vehicle:
        vehicle = plain_values(_nominal_values(study))
    lines = ["# jaxquad sweep study", ""]
    lines += [f"{key} = {toml_value(getattr(study, key))}" for key in _TOP]
    lines += ["", "[vehicle]"] + [f"{k} = {toml_value(v)}" for k, v in vehicle.items()]
    lines += ["", "[controller]", f"name = {toml_value(study.controller)}"]
    lines += [f"rate = {toml_value(study.controller_rate)}"]
    lines += ["", "[spread]", f"distribution = {toml_value(study.distribution)}"]
    lines += [f"{k} = {toml_value(study.spread[k])}" for k in SWEPT]
    for section in ("initial", "criteria", "reference", "output"):
        lines += ["", f"[{section}]"]
        lines += [f"{k} = {toml_value(getattr(study, k))}" for k in _SECTIONS[section]]
    return "\n".join(lines) + "\n"


def _fingerprint(study: Study) -> str:
    return hashlib.sha256(study_to_toml(study).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- vehicles


def _dtype(study: Study) -> Any:
    return np.float64 if study.precision == "float64" else np.float32


def _nominal_values(study: Study) -> dict[str, np.ndarray]:
    """The nominal vehicle's validated parameter values (float64): a preset or parameter
    file, with the study's parameter keys overriding it."""
    source = study.source
    spec = dict(study.vehicle)
    name = spec.pop("preset", None)
    file = spec.pop("params", None)
    if name is not None and file is not None:
        raise UserError(f"{_at(source, 'vehicle')}: give either preset or params, not both")
    if name is not None:
        if name not in PRESETS:
            raise UserError(
                f"{_at(source, 'vehicle.preset')}: unknown preset {name!r} "
                f"(available: {', '.join(PRESETS)})"
            )
        base = dict(PRESETS[name][0])
    elif file is not None:
        if not isinstance(file, str):
            raise UserError(f"{_at(source, 'vehicle.params')}: expected a file name")
        path = Path(file)
        if not path.is_absolute() and source is not None:
            path = Path(source).parent / path
        base = read_params_file(path)
        validate_dict(base, str(path))
    else:
        base = {}
    where = f"{source} [vehicle]" if source else "study vehicle"
    return validate_dict(base | spec, where)


def nominal_vehicle(study: Study, dtype: Any = None) -> Params:
    """The study's nominal vehicle (`Params` in the study's precision, or `dtype`)."""
    values = _nominal_values(study)
    return params_from_dict(values, dtype=_dtype(study) if dtype is None else dtype)


# Draw columns: the swept parameters, with one factor per principal moment of inertia.
_FACTORS = ("mass", "Ixx", "Iyy", "Izz", "k_thrust", "k_torque", "arm", "motor_tau")
_FACTOR_SPREAD = (
    "mass",
    "inertia",
    "inertia",
    "inertia",
    "k_thrust",
    "k_torque",
    "arm",
    "motor_tau",
)


def _draws(study: Study, start: int, stop: int) -> dict[str, np.ndarray]:
    """Standardised draws for vehicles [start, stop): z (k, 8) for the parameter factors,
    u (k, 3) uniform in [0, 1) and g (k, 6) normal for the initial state. Vehicle i's draws
    depend only on the seed, the distribution and i."""
    parts: dict[str, list[np.ndarray]] = {"z": [], "u": [], "g": []}
    for block in range(start // _RNG_BLOCK, (stop - 1) // _RNG_BLOCK + 1):
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([study.seed, block])))
        if study.distribution == "normal":
            z = np.clip(rng.standard_normal((_RNG_BLOCK, len(_FACTORS))), -3.0, 3.0)
        else:
            z = rng.uniform(-1.0, 1.0, (_RNG_BLOCK, len(_FACTORS)))
        u = rng.random((_RNG_BLOCK, 3))
        g = rng.standard_normal((_RNG_BLOCK, 6))
        lo = max(start - block * _RNG_BLOCK, 0)
        hi = min(stop - block * _RNG_BLOCK, _RNG_BLOCK)
        for key, value in (("z", z), ("u", u), ("g", g)):
            parts[key].append(value[lo:hi])
    return {key: np.concatenate(value) for key, value in parts.items()}


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of scalar-last quaternions (..., 4)."""
    va, wa = a[..., :3], a[..., 3:]
    vb, wb = b[..., :3], b[..., 3:]
    v = wa * vb + wb * va + np.cross(va, vb)
    w = wa * wb - np.sum(va * vb, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def sample_vehicles(study: Study, start: int = 0, stop: int | None = None) -> dict[str, np.ndarray]:
    """The drawn parameters and initial states of vehicles [start, stop), float64 arrays.

    Keys: ``index`` (k,); the vehicle leaves ``mass`` (k,), ``inertia`` (k, 3, 3) kg m^2,
    ``k_thrust``, ``k_torque``, ``rotor_positions`` (k, R, 3) m, ``motor_tau`` (k,) s; the
    reported parameters ``Ixx``, ``Iyy``, ``Izz`` and ``arm`` (mean horizontal rotor
    distance, m); the initial state ``vel`` (k, 3) m/s, ``quat`` (k, 4) (x, y, z, w),
    ``omega`` (k, 3) rad/s (position: the hover point, the origin); and ``tilt0``, ``yaw0``,
    ``heading_error0`` (|yaw0|, the controller holds heading 0) deg, ``rate0`` rad/s (norm),
    ``speed0`` m/s (norm).
    """
    stop = study.n if stop is None else stop
    if not 0 <= start < stop <= study.n:
        raise ValueError(f"vehicles [{start}, {stop}) outside [0, {study.n})")
    nominal = _nominal_values(study)
    d = _draws(study, start, stop)
    spread = np.array([study.spread[k] for k in _FACTOR_SPREAD])
    f = dict(zip(_FACTORS, (1.0 + d["z"] * spread).T, strict=True))
    root = np.sqrt(np.stack([f["Ixx"], f["Iyy"], f["Izz"]], axis=-1))
    inertia = root[:, :, None] * np.asarray(nominal["inertia"])[None] * root[:, None, :]
    positions = np.broadcast_to(
        np.asarray(nominal["rotor_positions"]),
        (stop - start,) + np.shape(nominal["rotor_positions"]),
    ).copy()
    positions[..., :2] *= f["arm"][:, None, None]
    out = {
        "index": np.arange(start, stop),
        "mass": nominal["mass"] * f["mass"],
        "inertia": inertia,
        "k_thrust": nominal["k_thrust"] * f["k_thrust"],
        "k_torque": nominal["k_torque"] * f["k_torque"],
        "rotor_positions": positions,
        "motor_tau": nominal["motor_tau"] * f["motor_tau"],
        "Ixx": inertia[:, 0, 0],
        "Iyy": inertia[:, 1, 1],
        "Izz": inertia[:, 2, 2],
        "arm": np.mean(np.hypot(positions[..., 0], positions[..., 1]), axis=-1),
    }
    tilt = np.radians(study.tilt) * d["u"][:, 0]
    axis = 2.0 * np.pi * d["u"][:, 1]
    yaw = np.radians(study.yaw) * (2.0 * d["u"][:, 2] - 1.0)
    half = 0.5 * tilt
    q_tilt = np.stack(
        [np.cos(axis) * np.sin(half), np.sin(axis) * np.sin(half), 0 * half, np.cos(half)], -1
    )
    q_yaw = np.stack([0 * yaw, 0 * yaw, np.sin(0.5 * yaw), np.cos(0.5 * yaw)], -1)
    out["quat"] = _quat_multiply(q_yaw, q_tilt)  # R = Rz(yaw) R_tilt: tilt stays `tilt`
    out["omega"] = study.rate * d["g"][:, :3]
    out["vel"] = study.velocity * d["g"][:, 3:]
    out["tilt0"] = np.degrees(tilt)
    out["yaw0"] = np.degrees(yaw)
    out["heading_error0"] = np.abs(out["yaw0"])
    out["rate0"] = np.linalg.norm(out["omega"], axis=-1)
    out["speed0"] = np.linalg.norm(out["vel"], axis=-1)
    return out


# --------------------------------------------------------------------------- the flight


@dataclasses.dataclass(frozen=True)
class RecorderMemory:
    """Per-vehicle statistics of the flight so far (leaves ()): the inner policy's memory,
    the lowest altitude (m), the lowest cos(tilt), the largest distance from the hover point
    (m), the number of steps with a rotor command at a speed bound, and the time from which
    the vehicle has stayed settled (s)."""

    inner: Any
    min_z: Array
    min_cos: Array
    max_error: Array
    saturated: Array
    unsettled: Array


jax.tree_util.register_dataclass(
    RecorderMemory,
    data_fields=["inner", "min_z", "min_cos", "max_error", "saturated", "unsettled"],
    meta_fields=[],
)


def _tilt_cos(quat: Array) -> Array:
    """cos of the angle between z_B and z_W for a unit quaternion (..., 4), scalar last."""
    return 1.0 - 2.0 * (quat[..., 0] ** 2 + quat[..., 1] ** 2)


@dataclasses.dataclass(frozen=True)
class Recorder(Policy):
    """Flies `policy` and records the statistics of `RecorderMemory` once per step, from the
    state at the step's start and the policy's command there.

    Attributes:
      policy: the controller.  reference: the trajectory flown (`jaxquad.trajectory`);
        distances are measured from ``reference.position(t)``.
      w_low, w_high: () a rotor command at or below w_low or at or above w_high is at a bound.
      settle_position: () m.  settle_cos: () cos of the settle tilt.
    """

    policy: Any
    reference: Any
    w_low: Array
    w_high: Array
    settle_position: Array
    settle_cos: Array

    def init(self, state0: Any, t0: Array) -> RecorderMemory:
        dtype = state0.pos.dtype
        t0 = jnp.asarray(t0, dtype)
        zero = jnp.zeros((), dtype)
        return RecorderMemory(
            inner=self.policy.init(state0, t0),
            min_z=(state0.pos - self.reference.position(t0))[2].astype(dtype),
            min_cos=zero + 1.0,
            max_error=zero,
            saturated=zero,
            unsettled=t0,
        )

    def update(self, memory: RecorderMemory, t: Array, state: Any, dt: Array) -> RecorderMemory:
        dtype = state.pos.dtype
        inner = self.policy.update(memory.inner, t, state, dt)
        command = self.policy(inner, t, state)
        at_bound = jnp.any((command <= self.w_low) | (command >= self.w_high))
        offset = state.pos - self.reference.position(t).astype(dtype)
        error = jnp.sqrt(jnp.sum(offset**2))
        cos = _tilt_cos(state.quat)
        settled = (error <= self.settle_position) & (cos >= self.settle_cos)
        return RecorderMemory(
            inner=inner,
            min_z=jnp.minimum(memory.min_z, offset[2]),
            min_cos=jnp.minimum(memory.min_cos, cos),
            max_error=jnp.maximum(memory.max_error, error),
            saturated=memory.saturated + at_bound.astype(dtype),
            unsettled=jnp.where(settled, memory.unsettled, t + dt),
        )

    def __call__(self, memory: RecorderMemory, t: Array, state: Any) -> Array:
        return self.policy(memory.inner, t, state)


jax.tree_util.register_dataclass(
    Recorder,
    data_fields=["policy", "reference", "w_low", "w_high", "settle_position", "settle_cos"],
    meta_fields=[],
)

_VEHICLE_LEAVES = ("mass", "inertia", "k_thrust", "k_torque", "rotor_positions", "motor_tau")
_STATE_LEAVES = ("vel", "quat", "omega")


def reference_trajectory(study: Study, dtype: Any = None) -> Any:
    """The trajectory the study's vehicles fly (see `Study.trajectory`), starting at the
    origin."""
    from jaxquad import trajectory as traj

    r = study.radius
    if study.trajectory == "circle":
        return traj.circle(r, 0.0, study.duration, (-r, 0.0), dtype=dtype)
    if study.trajectory == "lemniscate":
        return traj.lemniscate(r, 0.0, study.duration, (-r, 0.0), dtype=dtype)
    return traj.hover((0.0, 0.0, 0.0), study.duration, dtype=dtype)


def _controller(study: Study, nominal: Params) -> Recorder:
    reference = reference_trajectory(study, nominal.mass.dtype)
    policy = make_controller(study.controller, nominal, reference)
    if study.controller_rate:
        policy = sample_and_hold(policy, study.controller_rate, nominal.mass.dtype)
    dtype = nominal.mass.dtype
    w_hover = float(np.max(np.asarray(hover_state(nominal).rotor_speed)))
    tol = 1e-4 * w_hover
    lo = float(nominal.rotor_speed_min) if nominal.terms.saturation else 0.0
    hi = float(nominal.rotor_speed_max) if nominal.terms.saturation else math.inf
    return Recorder(
        policy=policy,
        reference=reference,
        w_low=jnp.asarray(lo + tol, dtype),
        w_high=jnp.asarray(hi - tol, dtype),
        settle_position=jnp.asarray(study.settle_position, dtype),
        # Along a trajectory the reference itself banks: settled is within settle_position.
        settle_cos=jnp.asarray(
            math.cos(math.radians(study.settle_tilt)) if study.trajectory == "hover" else -1.0,
            dtype,
        ),
    )


def _flight(study: Study) -> Callable[[dict[str, Array]], dict[str, Array]]:
    """The per-device function: a block of vehicles (leading axis) -> raw statistics."""
    nominal = nominal_vehicle(study)
    recorder = _controller(study, nominal)
    every = study.trace_every
    dtype = nominal.mass.dtype

    def flight(inputs: dict[str, Array]) -> dict[str, Array]:
        params = nominal.replace(**{k: inputs[k] for k in _VEHICLE_LEAVES})
        state0 = hover_state(params)
        state0 = state0.replace(
            rotor_speed=saturate(params, state0.rotor_speed),  # a vehicle too weak to hover
            **{k: inputs[k].astype(dtype) for k in _STATE_LEAVES},
        )
        states, memory = batch_rollout(
            params,
            state0,
            recorder,
            study.dt,
            method=study.integrator,
            save=every if every else "final",
            steps=study.steps,
            chunk=None,
            return_memory=True,
        )
        final = jax.tree.map(lambda x: x[:, -1], states) if every else states
        finite = is_finite(final)
        end = recorder.reference.position(jnp.asarray(study.duration, dtype))
        error = jnp.sqrt(jnp.sum((final.pos - end) ** 2, axis=-1))
        cos = _tilt_cos(final.quat / jnp.linalg.norm(final.quat, axis=-1, keepdims=True))
        settled = (error <= recorder.settle_position) & (cos >= recorder.settle_cos)
        out = {
            "finite": finite,
            "final_error": error,
            "min_z": jnp.minimum(memory.min_z, final.pos[:, 2] - end[2]),
            "min_cos": jnp.minimum(memory.min_cos, cos),
            "max_error": jnp.maximum(memory.max_error, error),
            "saturated_steps": memory.saturated,
            "unsettled": jnp.where(settled, memory.unsettled, jnp.asarray(study.duration, dtype)),
        }
        if every:
            out["altitude"] = states.pos[:, :, 2]
        return out

    return flight


def _block_size(n: int) -> int:
    """Vehicles per device per compiled call: depends on n only (never on the chunk size or
    the device count), so every vehicle runs in the same compiled program."""
    return min(_MAX_BLOCK, max(64, 1 << (n - 1).bit_length()))


class _Engine:
    """The compiled flight of one block of vehicles, on every local device.

    Each device runs the same single-device program on its own block, dispatched
    asynchronously so the devices work at once. (A program partitioned over a mesh with
    `jax.shard_map` would run too, but XLA optimises the partitioned per-device code
    differently from the single-device code, which changes results in the last bit with the
    number of devices.)
    """

    def __init__(self, study: Study, devices: list[Any]):
        from jax.sharding import SingleDeviceSharding

        self.study = study
        self.devices = devices
        self.block = _block_size(study.n)
        self.per_call = self.block * len(devices)
        self.shardings = [SingleDeviceSharding(d) for d in devices]
        self.fn = jax.jit(_flight(study), compiler_options=COMPILER_OPTIONS)
        self.compiled: list[Any] | None = None
        self.compile_s = 0.0

    def _inputs(self, sample: dict[str, np.ndarray], lo: int, hi: int) -> list[dict[str, Any]]:
        dtype = _dtype(self.study)
        blocks = []
        for d, sharding in enumerate(self.shardings):
            a, b = lo + d * self.block, lo + (d + 1) * self.block
            block = {}
            for key in _VEHICLE_LEAVES + _STATE_LEAVES:
                x = np.asarray(sample[key][a : min(b, hi)], dtype)
                if len(x) < self.block:  # pad with copies of the chunk's last vehicle
                    last = np.asarray(sample[key][hi - 1 : hi], dtype)
                    x = np.concatenate([x, np.repeat(last, self.block - len(x), axis=0)])
                block[key] = jax.device_put(x, sharding)
            blocks.append(block)
        return blocks

    def compile(self, sample: dict[str, np.ndarray]) -> None:
        """Compile the flight for every device (in parallel threads), apart from the runs."""
        from concurrent.futures import ThreadPoolExecutor

        blocks = self._inputs(sample, 0, min(self.per_call, len(sample["index"])))
        start = time.perf_counter()
        with ThreadPoolExecutor(len(blocks)) as pool:
            self.compiled = list(pool.map(lambda b: self.fn.lower(b).compile(), blocks))
        self.compile_s = time.perf_counter() - start

    def __call__(self, sample: dict[str, np.ndarray], lo: int, hi: int) -> dict[str, np.ndarray]:
        """Raw statistics of vehicles [lo, hi) of `sample` (at most `per_call` of them)."""
        if self.compiled is None:
            self.compile(sample)
        blocks = self._inputs(sample, lo, hi)
        outs = [fn(block) for fn, block in zip(self.compiled, blocks, strict=True)]
        host = [{k: np.asarray(v) for k, v in out.items()} for out in outs]
        return {k: np.concatenate([h[k] for h in host])[: hi - lo] for k in host[0]}


_ENGINES: dict[tuple[str, tuple[int, ...]], _Engine] = {}


def _engine(study: Study, devices: list[Any] | None) -> _Engine:
    """The compiled flight for a study on some devices, compiled once per process."""
    devices = list(jax.local_devices() if devices is None else devices)
    # The program depends on the study's physics and block size, not on n or the seed.
    physics = _fingerprint(dataclasses.replace(study, n=1, seed=0))
    key = (physics, _block_size(study.n), tuple(d.id for d in devices))
    if key not in _ENGINES:
        _ENGINES.clear()  # keep one study's programs at a time
        _ENGINES[key] = _Engine(study, devices)
    return _ENGINES[key]


def _results(study: Study, sample: dict[str, np.ndarray], raw: dict[str, np.ndarray]):
    """Per-vehicle results from the drawn sample and the raw flight statistics."""
    f64 = {k: np.asarray(v, np.float64) for k, v in raw.items() if k != "finite"}
    with np.errstate(invalid="ignore"):
        diverged = ~raw["finite"] | ~(f64["max_error"] <= study.diverge)
        settled_for = study.duration - f64["unsettled"]
        recovered = ~diverged & (settled_for >= study.hold - 1e-9 * study.duration)
        out = {k: sample[k] for k in ("index",) + _REPORTED}
        out["recovered"] = recovered
        out["diverged"] = diverged
        out["settle_time"] = np.where(recovered, f64["unsettled"], np.nan)
        out["altitude_lost"] = np.where(diverged, np.nan, np.maximum(0.0, -f64["min_z"]) + 0.0)
        peak = np.degrees(np.arccos(np.clip(f64["min_cos"], -1.0, 1.0)))
        out["peak_tilt"] = np.where(diverged, np.nan, peak)
        out["saturation_time"] = f64["saturated_steps"] * study.dt
        out["final_error"] = np.where(diverged, np.nan, f64["final_error"])
    if "altitude" in raw:
        out["altitude"] = np.asarray(raw["altitude"], np.float32)
    return out


#: Sampled quantities reported per vehicle (candidates for the driver of each metric).
_REPORTED = (
    "mass",
    "Ixx",
    "Iyy",
    "Izz",
    "k_thrust",
    "k_torque",
    "arm",
    "motor_tau",
    "tilt0",
    "yaw0",
    "heading_error0",
    "rate0",
    "speed0",
)


def simulate_vehicles(
    study: Study, start: int = 0, stop: int | None = None, devices: list[Any] | None = None
) -> dict[str, np.ndarray]:
    """Draw and fly vehicles [start, stop) of the study; per-vehicle results as NumPy arrays.

    Keys: ``index``, the sampled quantities (see `sample_vehicles`), ``recovered``,
    ``diverged`` (bool), the `METRICS` (float64; settle_time is NaN unless recovered, the
    others NaN where diverged), and ``altitude`` (k, S) float32 when the study has a trace.
    Results do not depend on how the range is split or on the devices (default: all local).
    """
    _check_precision(study)
    stop = study.n if stop is None else stop
    engine = _engine(study, devices)
    sample = sample_vehicles(study, start, stop)
    raws = [
        engine(sample, lo, min(lo + engine.per_call, stop - start))
        for lo in range(0, stop - start, engine.per_call)
    ]
    raw = {k: np.concatenate([r[k] for r in raws]) for k in raws[0]}
    return _results(study, sample, raw)


def _check_precision(study: Study) -> None:
    if study.precision == "float64" and not jax.config.jax_enable_x64:
        raise UserError(
            "precision float64 needs float64 enabled: jax.config.update('jax_enable_x64', "
            "True) (or --x64 on the command line)"
        )


def trace_times(study: Study) -> np.ndarray:
    """(S,) times of the altitude samples, s."""
    every = study.trace_every
    if not every:
        return np.zeros(0)
    return np.arange(study.steps // every + 1) * every * study.dt


# --------------------------------------------------------------------------- summary


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of x (1-based), ties given their average rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return (sums / counts)[inverse]


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation of x and y (NaN if either is constant)."""
    rx, ry = _ranks(np.asarray(x, float)), _ranks(np.asarray(y, float))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float(np.sum(rx * rx) * np.sum(ry * ry)))
    return float(np.sum(rx * ry) / den) if den > 0 else math.nan


def _canonical(study: Study) -> dict[str, Any]:
    """The study as the tables of its TOML file (the same for a study and its reload)."""
    return tomllib.loads(study_to_toml(study))


def _json_safe(value: Any) -> Any:
    """Non-finite floats as the strings "inf", "-inf", "nan" (JSON has no such numbers)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def _g(x: float) -> float | None:
    """A float for JSON: 6 significant digits, None for NaN."""
    return None if not math.isfinite(x) else float(f"{x:.6g}")


def summarize(study: Study, results: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The summary of a sweep's per-vehicle results (what ``summary.json`` holds).

    ``n``, ``seed``, the ``study`` (flat field values), counts and fractions of recovered and
    diverged vehicles, for each metric its count of valid vehicles, mean, max and
    percentiles (settle time over recovered vehicles, the others over vehicles that did not
    diverge), and for each metric the sampled quantity with the largest rank correlation
    (its ``driver``, with every candidate's Spearman coefficient).
    """
    n = len(results["index"])
    summary: dict[str, Any] = {"n": n, "seed": study.seed, "study": _json_safe(_canonical(study))}
    for key in ("recovered", "diverged"):
        count = int(np.sum(results[key]))
        summary[key] = {"count": count, "fraction": _g(count / n)}
    metrics: dict[str, Any] = {}
    drivers: dict[str, Any] = {}
    for name, unit in METRICS.items():
        x = np.asarray(results[name], np.float64)
        valid = np.isfinite(x)
        entry: dict[str, Any] = {"unit": unit, "count": int(valid.sum())}
        if valid.any():
            v = x[valid]
            entry["mean"] = _g(float(np.mean(v)))
            for q, value in zip(_PERCENTILES, np.percentile(v, _PERCENTILES), strict=True):
                entry[f"p{q}"] = _g(float(value))
            entry["max"] = _g(float(np.max(v)))
        metrics[name] = entry
        if valid.sum() >= 3:
            rho = {k: spearman(results[k][valid], x[valid]) for k in _REPORTED}
            rho = {k: r for k, r in rho.items() if math.isfinite(r)}
            if rho:
                best = max(rho, key=lambda k: abs(rho[k]))
                drivers[name] = {
                    "driver": best,
                    "spearman": {k: _g(r) for k, r in sorted(rho.items())},
                }
    summary["metrics"] = metrics
    summary["drivers"] = drivers
    return summary


def summary_table(summary: Mapping[str, Any]) -> str:
    """The summary as a text table (printed at the end of `jaxquad sweep`)."""
    n = summary["n"]
    rec, div = summary["recovered"], summary["diverged"]
    lines = [
        f"{n} vehicles, seed {summary['seed']}: recovered {rec['count']} "
        f"({100 * rec['fraction']:.2f} %), diverged {div['count']} "
        f"({100 * div['fraction']:.2f} %)",
        f"{'metric':<16} {'unit':>4} {'count':>8} {'p5':>10} {'p50':>10} {'p95':>10} "
        f"{'max':>10}  driver (spearman)",
    ]

    def cell(x):
        return f"{x:>10.4g}" if x is not None else f"{'-':>10}"

    for name, entry in summary["metrics"].items():
        row = f"{name:<16} {entry['unit']:>4} {entry['count']:>8}"
        row += " " + " ".join(cell(entry.get(k)) for k in ("p5", "p50", "p95", "max"))
        driver = summary["drivers"].get(name)
        if driver:
            key = driver["driver"]
            row += f"  {key} ({driver['spearman'][key]:+.2f})"
        lines.append(row)
    return "\n".join(lines)


# --------------------------------------------------------------------------- plots


def plot_sweep(
    study: Study, results: Mapping[str, np.ndarray], summary: Mapping[str, Any], out: Path
) -> list[Path]:
    """Histograms of the metrics, a fan chart of altitude against time, and each metric
    against its driver; PNGs in `out`. Returns the paths written."""
    from jaxquad.plots import _pyplot

    plt = _pyplot()
    written = []
    n = len(results["index"])
    title = (
        f"{n} vehicles, seed {study.seed}: recovered {100 * summary['recovered']['fraction']:.1f} %"
        f", diverged {100 * summary['diverged']['fraction']:.1f} %"
    )

    fig, axes = plt.subplots(2, 3, figsize=(13, 7), layout="constrained")
    for ax, (name, unit) in zip(axes.flat, METRICS.items(), strict=False):
        x = np.asarray(results[name], float)
        x = x[np.isfinite(x)]
        ax.hist(x, bins=60, color="tab:blue") if len(x) else None
        ax.set_xlabel(f"{name.replace('_', ' ')} [{unit}]")
        ax.set_ylabel("vehicles")
        if name in ("altitude_lost", "saturation_time", "final_error"):
            ax.set_yscale("log")  # heavy tails
    ax = axes.flat[-1]
    counts = [
        int(np.sum(results["recovered"])),
        int(np.sum(~results["recovered"] & ~results["diverged"])),
        int(np.sum(results["diverged"])),
    ]
    ax.bar(
        ["recovered", "not settled", "diverged"],
        counts,
        color=["tab:green", "tab:orange", "tab:red"],
    )
    ax.set_ylabel("vehicles")
    fig.suptitle(title)
    written.append(out / "histograms.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    if "altitude" in results:
        t = trace_times(study)
        z = results["altitude"]  # (n, S), possibly memory-mapped
        keep = np.flatnonzero(~results["diverged"])
        fig, ax = plt.subplots(figsize=(9, 5), layout="constrained")
        if len(keep):
            q = np.concatenate(
                [
                    np.percentile(np.asarray(z[keep, a : a + 16], float), _FAN, axis=0)
                    for a in range(0, z.shape[1], 16)
                ],
                axis=1,
            )
            ax.fill_between(t, q[0], q[6], color="tab:blue", alpha=0.15, label="1-99 %")
            ax.fill_between(t, q[1], q[5], color="tab:blue", alpha=0.25, label="5-95 %")
            ax.fill_between(t, q[2], q[4], color="tab:blue", alpha=0.45, label="25-75 %")
            ax.plot(t, q[3], color="tab:blue", label="median")
            lost = np.nan_to_num(results["altitude_lost"][keep], nan=-np.inf)
            worst = keep[np.argsort(-lost, kind="stable")[:5]]
            for i, k in enumerate(worst):
                ax.plot(t, z[k], color="tab:red", lw=0.8, label="lowest 5" if i == 0 else None)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("altitude above the hover point [m]")
        ax.legend(loc="lower right")
        ax.set_title(f"altitude of the vehicles that did not diverge ({len(keep)})")
        written.append(out / "altitude.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)

    drivers = summary["drivers"]
    names = [m for m in METRICS if m in drivers]
    if names:
        cols = min(3, len(names))
        rows = -(-len(names) // cols)
        fig, axes = plt.subplots(
            rows, cols, figsize=(4.5 * cols, 3.8 * rows), layout="constrained", squeeze=False
        )
        for ax in axes.flat[len(names) :]:
            ax.set_visible(False)
        rng = np.random.default_rng(0)
        for ax, name in zip(axes.flat, names, strict=False):
            key = drivers[name]["driver"]
            y = np.asarray(results[name], float)
            x = np.asarray(results[key], float)
            ok = np.isfinite(y)
            x, y = x[ok], y[ok]
            show = rng.permutation(len(x))[:5000]
            ax.scatter(x[show], y[show], s=3, alpha=0.3, color="tab:blue")
            edges = np.quantile(x, np.linspace(0, 1, 21))
            which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 19)
            mid = [np.median(x[which == b]) for b in range(20) if np.any(which == b)]
            med = [np.median(y[which == b]) for b in range(20) if np.any(which == b)]
            ax.plot(mid, med, color="tab:red", label="binned median")
            ax.set_xlabel(key)
            ax.set_ylabel(f"{name.replace('_', ' ')} [{METRICS[name]}]")
            ax.set_title(f"spearman {drivers[name]['spearman'][key]:+.2f}")
            ax.legend(loc="best")
        written.append(out / "drivers.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written


# --------------------------------------------------------------------------- the sweep


DEFAULT_CHUNK = 8192


def _write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    _atomic_write(path, write)


def _write_text(path: Path, text: str) -> None:
    _atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk-{k:06d}.npz"


def _read_chunk(
    path: Path, fingerprint: str, start: int, stop: int
) -> dict[str, np.ndarray] | None:
    """A finished chunk's results, or None if the file is missing or not this chunk's."""
    if not path.exists():
        return None
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError):
        return None
    meta = (
        str(arrays.pop("fingerprint", "")),
        int(arrays.pop("start", -1)),
        int(arrays.pop("stop", -1)),
    )
    if meta != (fingerprint, start, stop):
        return None
    return arrays


class _Progress:
    """A tqdm bar over vehicles when tqdm is installed; else one line per chunk."""

    def __init__(self, total: int, enabled: bool, chunks: int):
        self.enabled, self.chunks, self.bar = enabled, chunks, None
        if enabled and total:
            try:
                from tqdm import tqdm
            except ImportError:
                return
            self.bar = tqdm(
                total=total, unit="vehicle", desc="sweep", file=sys.stderr, smoothing=0.1
            )

    def vehicles(self, count: int) -> None:
        if self.bar is not None:
            self.bar.update(count)

    def chunk(self, k: int, start: int, stop: int) -> None:
        if self.enabled and self.bar is None:
            print(
                f"jaxquad sweep: chunk {k + 1}/{self.chunks} (vehicles {start}-{stop - 1}) written",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_sweep(
    study: Study,
    out: str | Path,
    *,
    chunk: int | None = None,
    resume: bool = False,
    plots: bool = True,
    progress: bool = True,
    devices: list[Any] | None = None,
    process_index: int | None = None,
    process_count: int | None = None,
    poll_s: float = 0.5,
) -> dict[str, Any] | None:
    """Run a study into folder `out` and return its summary.

    Writes ``study.toml`` (reproduces the study), ``sweep.json`` (the chunking), one file
    per finished chunk under ``chunks/`` (atomically: a killed sweep loses at most the chunk
    in flight), and at the end ``vehicles.npz`` (every per-vehicle result, see
    `simulate_vehicles` but the traces; also ``vehicles.parquet`` when pyarrow is installed),
    ``summary.json`` (`summarize`), ``altitude.npy`` ((n, S) float32 altitude traces at
    the times ``t`` of vehicles.npz, written chunk by chunk so memory stays bounded),
    ``run.json`` (timings, devices) and, with `plots`, the PNGs of `plot_sweep`.

    Args:
      chunk: vehicles per chunk file (default `DEFAULT_CHUNK`; when resuming, the sweep's
        own). A multiple of 1024 per device wastes nothing.
      resume: finish the sweep already in `out` (its study must equal `study`); without it,
        a folder that already holds a sweep is an error.
      devices: devices to run on (default: all local devices).
      process_index, process_count: this process's share of a multi-process sweep (default:
        ``jax.process_index()`` and ``jax.process_count()``): chunk k runs on process
        k mod count; every process writes into the same `out` (a shared file system), and
        process 0 waits for all chunks, merges them and returns the summary (the others
        return None).
    """
    _check_precision(study)
    out = Path(out)
    pid = jax.process_index() if process_index is None else process_index
    count = jax.process_count() if process_count is None else process_count
    fingerprint = _fingerprint(study)
    manifest_path = out / "sweep.json"
    if manifest_path.exists():
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
            old_chunk, old_print = int(manifest["chunk"]), str(manifest["fingerprint"])
        except (OSError, ValueError, KeyError, TypeError):
            raise UserError(f"{manifest_path}: not a jaxquad sweep manifest") from None
        if not resume and pid == 0:
            raise UserError(
                f"--out {out}: already holds a sweep; add --resume to finish it, or choose "
                "another folder"
            )
        if old_print != fingerprint:
            raise UserError(
                f"--resume: the study differs from the one in {out / 'study.toml'} "
                "(resume it without changing the study options)"
            )
        if chunk is not None and chunk != old_chunk:
            raise UserError(f"--chunk {chunk}: the sweep in {out} uses --chunk {old_chunk}")
        chunk = old_chunk
    else:
        if resume and pid == 0 and count == 1:
            raise UserError(f"--resume: {out} holds no sweep to resume")
        chunk = DEFAULT_CHUNK if chunk is None else chunk
        if chunk < 1:
            raise UserError(f"--chunk {chunk}: must be at least 1")
        if pid == 0:
            _write_text(out / "study.toml", study_to_toml(study))
            _write_text(
                manifest_path,
                json.dumps({"fingerprint": fingerprint, "chunk": chunk, "n": study.n}, indent=1),
            )
        else:  # the other processes wait for process 0's manifest
            while not manifest_path.exists():
                time.sleep(poll_s)
    chunks = [(k, k * chunk, min((k + 1) * chunk, study.n)) for k in range(-(-study.n // chunk))]
    mine = [c for c in chunks if c[0] % count == pid]
    todo = [c for c in mine if _read_chunk(_chunk_path(out, c[0]), fingerprint, c[1], c[2]) is None]

    engine = _engine(study, devices)
    compile_before = engine.compile_s if engine.compiled is not None else 0.0
    bar = _Progress(sum(stop - start for _, start, stop in todo), progress, len(chunks))
    started = time.perf_counter()
    simulated = 0
    try:
        for k, start, stop in todo:
            sample = sample_vehicles(study, start, stop)
            raws = []
            for lo in range(0, stop - start, engine.per_call):
                hi = min(lo + engine.per_call, stop - start)
                raws.append(engine(sample, lo, hi))
                bar.vehicles(hi - lo)
            raw = {key: np.concatenate([r[key] for r in raws]) for key in raws[0]}
            results = _results(study, sample, raw)
            _write_npz(
                _chunk_path(out, k),
                dict(
                    results,
                    fingerprint=np.asarray(fingerprint),
                    start=np.asarray(start),
                    stop=np.asarray(stop),
                ),
            )
            simulated += stop - start
            bar.chunk(k, start, stop)
    finally:
        bar.close()
    elapsed = time.perf_counter() - started
    compile_s = engine.compile_s - compile_before if engine.compiled is not None else 0.0
    if pid != 0:
        return None

    # Process 0 merges, waiting for the chunks of the other processes. The altitude traces
    # go chunk by chunk into a memory-mapped altitude.npy, so memory stays bounded.
    traces = None
    if study.trace_every:
        samples = len(trace_times(study))
        tmp_trace = out / ".altitude.npy.partial"
        traces = np.lib.format.open_memmap(
            tmp_trace, mode="w+", dtype=np.float32, shape=(study.n, samples)
        )
    scalars: dict[str, list[np.ndarray]] = {}
    for k, start, stop in chunks:
        part = _read_chunk(_chunk_path(out, k), fingerprint, start, stop)
        while part is None and count > 1:
            time.sleep(poll_s)
            part = _read_chunk(_chunk_path(out, k), fingerprint, start, stop)
        if part is None:
            raise UserError(f"{_chunk_path(out, k)}: missing; run again with --resume")
        if traces is not None:
            traces[start:stop] = part.pop("altitude")
        for key, value in part.items():
            scalars.setdefault(key, []).append(value)
    results = {key: np.concatenate(value) for key, value in scalars.items()}
    if traces is not None:
        traces.flush()
        del traces
        os.replace(tmp_trace, out / "altitude.npy")
        results["t"] = trace_times(study)
    _write_npz(out / "vehicles.npz", results)
    _write_parquet(out / "vehicles.parquet", results)
    summary = summarize(study, {k: v for k, v in results.items() if k != "t"})
    if study.trace_every:
        results["altitude"] = np.load(out / "altitude.npy", mmap_mode="r")
    _write_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    run = {
        "devices": [str(d) for d in engine.devices],
        "processes": count,
        "block": engine.block,
        "chunk": chunk,
        "vehicles_simulated": simulated,
        "compile_s": round(compile_s, 3),
        "elapsed_s": round(elapsed, 3),
        "vehicle_steps_per_s": round(simulated * study.steps / (elapsed - compile_s), 1)
        if simulated and elapsed > compile_s
        else None,
        "jax": jax.__version__,
    }
    _write_text(out / "run.json", json.dumps(run, indent=1) + "\n")
    if plots:
        plot_sweep(study, results, summary, out)
    return summary


def _write_parquet(path: Path, results: Mapping[str, np.ndarray]) -> None:
    """The per-vehicle scalars as Parquet, when pyarrow is installed."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return
    columns = {k: v for k, v in results.items() if np.ndim(v) == 1 and k != "t"}
    _atomic_write(path, lambda tmp: pq.write_table(pa.table(columns), tmp))
