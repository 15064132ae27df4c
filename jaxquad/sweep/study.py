"""A study: the nominal vehicle, the spread of its parameters, the disturbed start, the controller
and the flight, read from and written to TOML with every key validated."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxquad.control import CONTROLLERS
from jaxquad.errors import UserError
from jaxquad.integrate import TABLEAUS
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


@dataclasses.dataclass(frozen=True)
class Study:
    """A Monte-Carlo study (`load_study` reads it from TOML: n, seed, duration, dt, integrator
    and precision at the top; the tables [vehicle]; [controller] name = controller, rate =
    controller_rate, gains = gains; [spread] distribution and the spreads; [initial] tilt,
    yaw, rate, velocity; [criteria] settle_position, settle_tilt, hold, diverge; [output]
    trace_rate; [wind] mean, speed_spread, direction, turbulence, gust; [sensors] the noise
    the controller flies on; [tune] is read by `jaxquad tune`).

    Attributes:
      n: number of vehicles.  seed: random seed (non-negative integer).
      duration: simulated time, s.  dt: integrator step, s.  integrator: "rk4" or "euler".
      precision: "float32" or "float64".
      vehicle: the nominal vehicle: {"preset": NAME} or {"params": FILE} and/or parameter
        keys (which override the preset or file); FILE is relative to the study file.
      controller: name ("pd", "cascaded", "se3", "lqr"), built for the nominal vehicle.
      controller_rate: Hz, the controller runs sample-and-hold at this rate; 0: evaluated at
        every integrator stage.
      gains: {} (the controller's default gains for the nominal vehicle), or some of its
        gains (`jaxquad.control.GAINS`: name -> values, one per axis or a single one for all
        axes), as `jaxquad tune` writes them ([controller] gains = {kx = [..], ...}).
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
      wind_mean: (3,) the mean wind, world frame, m/s ([wind] mean).
      wind_speed_spread: m/s, standard deviation (normal) or half-width (uniform) of each
        vehicle's horizontal wind speed about that of `wind_mean` (floored at 0).
      wind_direction: "fixed" (the mean's horizontal direction) or "random" (uniform).
      turbulence: "none", or a Dryden level ("light", "moderate", "severe") about each
        vehicle's mean wind, an independent field per vehicle.
      gust: () for none, or (t0, duration, vx, vy, vz): a 1-cosine gust for every vehicle.
      sensors: {} (the controller reads the true state), or the noise it flies on
        (`jaxquad.sensors.Measured`, one key per vehicle): the keys of `SENSOR_KEYS`, those
        not given at the defaults of `jaxquad.sensors.IMU` and `Mocap` ([sensors]).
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
    gains: Mapping[str, tuple[float, ...]] = dataclasses.field(default_factory=dict)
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
    wind_mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    wind_speed_spread: float = 0.0
    wind_direction: str = "fixed"
    turbulence: str = "none"
    gust: tuple[float, ...] = ()
    sensors: Mapping[str, float] = dataclasses.field(default_factory=dict)
    source: str | None = dataclasses.field(default=None, compare=False)

    @property
    def steps(self) -> int:
        return round(self.duration / self.dt)

    @property
    def has_wind(self) -> bool:
        """Whether the air moves in this study (a [wind] table other than calm)."""
        return (
            any(self.wind_mean)
            or self.wind_speed_spread > 0
            or self.wind_direction != "fixed"
            or self.turbulence != "none"
            or bool(self.gust)
        )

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
    "controller": ("name", "rate", "gains"),
    "reference": ("trajectory", "radius"),
    "output": ("trace_rate",),
    "wind": ("mean", "speed_spread", "direction", "turbulence", "gust"),
}
# [sensors] keys and their defaults (the gyroscope of `jaxquad.sensors.IMU`, the position and
# attitude of `Mocap`, the velocity noise of `Measured`).
SENSOR_KEYS: dict[str, float] = {
    "gyro_noise": 1.7e-4,
    "gyro_bias_walk": 2.0e-5,
    "cutoff": 0.0,
    "position": 1.0e-3,
    "attitude": 2.0e-3,
    "velocity": 1.0e-2,
}
# [wind] keys -> Study fields.
_WIND_FIELDS = {
    "mean": "wind_mean",
    "speed_spread": "wind_speed_spread",
    "direction": "wind_direction",
    "turbulence": "turbulence",
    "gust": "gust",
}
TURBULENCE_LEVELS = ("none", "light", "moderate", "severe")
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


def _vector(value: Any, key: str, source: str | None, sizes: tuple[int, ...]) -> tuple:
    """A list of finite numbers of one of `sizes` lengths."""
    if not isinstance(value, (list, tuple)) or len(value) not in sizes:
        want = " or ".join(str(n) for n in sizes)
        raise UserError(f"{_at(source, key)}: expected a list of {want} numbers, got {value!r}")
    out = []
    for item in value:
        if isinstance(item, bool) or not isinstance(item, (int, float)):
            raise UserError(f"{_at(source, key)}: expected numbers, got {item!r}")
        if not math.isfinite(item):
            raise UserError(f"{_at(source, key)}: values must be finite, got {item!r}")
        out.append(float(item))
    return tuple(out)


def study_to_dict(study: Study) -> dict[str, Any]:
    """The study as flat field values (the inverse of `study_from_dict`)."""
    out = {f.name: getattr(study, f.name) for f in dataclasses.fields(study)}
    out.pop("source")
    out["vehicle"] = dict(study.vehicle)
    out["spread"] = dict(study.spread)
    out["wind_mean"] = list(study.wind_mean)
    out["gust"] = list(study.gust)
    out["sensors"] = dict(study.sensors)
    out["gains"] = {k: list(v) for k, v in study.gains.items()}
    return out


def _gains(value: Any, controller: str, source: str | None) -> dict[str, tuple[float, ...]]:
    """[controller] gains: known gains of the controller, each one value or one per axis,
    finite and non-negative."""
    from jaxquad.control import GAINS

    if not isinstance(value, Mapping):
        raise UserError(f"{_at(source, 'controller.gains')}: expected a table of gains")
    known = GAINS[controller]
    out = {}
    for name, item in value.items():
        key = f"controller.gains.{name}"
        if name not in known:
            what = f"known: {', '.join(known)}" if known else "it has no gains to set"
            raise UserError(f"{_at(source, key)}: not a gain of {controller} ({what})")
        size = int(np.prod(known[name], dtype=int))
        items = _vector(item if isinstance(item, (list, tuple)) else [item], key, source, (1, size))
        if any(v < 0 for v in items):
            raise UserError(f"{_at(source, key)}: gains must be non-negative, got {item!r}")
        out[name] = items * (size // len(items)) if len(items) == 1 else items
    return out


_MAX_STEPS = 1e8  # steps per vehicle: beyond it a study is a typo, not a flight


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
    if not duration / dt <= _MAX_STEPS:
        raise UserError(
            f"{_at(source, 'dt')}: {dt:g} s makes more than {_MAX_STEPS:.0e} steps of "
            f"duration {duration:g} s"
        )
    steps = round(duration / dt)
    if abs(steps * dt - duration) > 1e-9 * duration:
        raise UserError(f"{_at(source, 'duration')}: not a whole number of steps of dt {dt:g}")
    integrator = _choice(get["integrator"], "integrator", source, tuple(TABLEAUS))
    precision = _choice(get["precision"], "precision", source, ("float32", "float64"))
    controller = _choice(get["controller"], "controller.name", source, tuple(CONTROLLERS))
    rate = _number(get["controller_rate"], "controller.rate", source)
    gains = _gains(get["gains"], controller, source)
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
    wind_mean = _vector(get["wind_mean"], "wind.mean", source, (3,))
    wind_speed_spread = _number(get["wind_speed_spread"], "wind.speed_spread", source)
    wind_direction = _choice(get["wind_direction"], "wind.direction", source, ("fixed", "random"))
    turbulence = _choice(get["turbulence"], "wind.turbulence", source, TURBULENCE_LEVELS)
    gust = _vector(get["gust"], "wind.gust", source, (0, 5))
    if gust and not gust[1] > 0:
        raise UserError(f"{_at(source, 'wind.gust')}: the duration (second) must be positive")
    sensors_in = get["sensors"]
    if not isinstance(sensors_in, Mapping):
        raise UserError(f"{_at(source, 'sensors')}: expected a table")
    for key in sensors_in:
        if key not in SENSOR_KEYS:
            raise UserError(
                f"{_at(source, 'sensors.' + key)}: unknown key (known: {', '.join(SENSOR_KEYS)})"
            )
    sensors = (
        {
            k: _number(sensors_in.get(k, default), f"sensors.{k}", source)
            for k, default in SENSOR_KEYS.items()
        }
        if sensors_in
        else {}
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
        gains=gains,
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
        wind_mean=wind_mean,
        wind_speed_spread=wind_speed_spread,
        wind_direction=wind_direction,
        turbulence=turbulence,
        gust=gust,
        sensors=sensors,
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
        elif key == "sensors":
            if not isinstance(value, Mapping):
                raise UserError(f"{_at(source, key)}: expected a table")
            # A [sensors] table, even an empty one, flies the controller on measurements.
            flat["sensors"] = SENSOR_KEYS | dict(value)
        elif key == "tune":
            continue  # read and validated by `jaxquad tune`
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
                    flat[{"name": "controller", "rate": "controller_rate"}.get(sub, sub)] = item
                elif key == "wind":
                    flat[_WIND_FIELDS[sub]] = item
                else:
                    flat[sub] = item
        else:
            known = ", ".join(_TOP + ("vehicle",) + tuple(_SECTIONS) + ("sensors", "tune"))
            raise UserError(f"{_at(source, key)}: unknown key (known: {known})")
    return flat


def read_toml(path: str | Path, what: str = "study file") -> dict[str, Any]:
    """A TOML file's tables; a missing or unreadable file or invalid TOML is a one-line error
    naming the file (and `what` it is)."""
    path = Path(path)
    text = read_text(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: invalid TOML: {exc}") from None


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file; errors name the file and key (or line)."""
    path = Path(path)
    values = read_toml(path)
    flat = _flatten_toml(values, str(path))
    if "spread" in flat:
        # A study file that gives a [spread] table sweeps exactly what it lists.
        flat["spread"] = {k: flat["spread"].get(k, 0.0) for k in SWEPT} | flat["spread"]
    return study_from_dict(flat, source=str(path))


def read_gains_file(path: str | Path, controller: str) -> dict[str, tuple[float, ...]]:
    """The gains of a gains file (``--gains FILE``: a TOML file with a [controller] table
    holding ``gains = {...}`` and optionally ``name``, as `jaxquad tune` writes it, or any
    study file) for `controller`; errors name the file and key."""
    path = Path(path)
    values = read_toml(path, "gains file")
    table = values.get("controller")
    if not isinstance(table, Mapping) or "gains" not in table:
        raise UserError(f"{path}: no [controller] table with gains = {{...}}")
    name = table.get("name", controller)
    if name != controller:
        raise UserError(
            f"{path}: key 'controller.name': gains of {name!r}, but the controller is "
            f"{controller!r}"
        )
    return _gains(table["gains"], controller, str(path))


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
    if study.gains:  # default gains: no key
        items = ", ".join(f"{k} = {toml_value(list(v))}" for k, v in study.gains.items())
        lines += [f"gains = {{ {items} }}"]
    lines += ["", "[spread]", f"distribution = {toml_value(study.distribution)}"]
    lines += [f"{k} = {toml_value(study.spread[k])}" for k in SWEPT]
    for section in ("initial", "criteria", "reference", "output"):
        lines += ["", f"[{section}]"]
        lines += [f"{k} = {toml_value(getattr(study, k))}" for k in _SECTIONS[section]]
    if study.has_wind:  # a calm study's file (and fingerprint) has no [wind]
        lines += ["", "[wind]"]
        lines += [
            f"{k} = {toml_value(list(v) if isinstance(v, tuple) else v)}"
            for k, v in ((k, getattr(study, f)) for k, f in _WIND_FIELDS.items())
        ]
    if study.sensors:  # a study on the true state has no [sensors]
        lines += ["", "[sensors]"] + [f"{k} = {toml_value(v)}" for k, v in study.sensors.items()]
    return "\n".join(lines) + "\n"


def _fingerprint(study: Study) -> str:
    return hashlib.sha256(study_to_toml(study).encode()).hexdigest()[:16]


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
