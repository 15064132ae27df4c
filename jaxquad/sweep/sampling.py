"""The vehicles of a study: parameters and start states drawn around the nominal vehicle from
NumPy's PCG64, seeded per block of vehicles from (seed, block), so that vehicle i's draws
depend only on the seed and i."""

from __future__ import annotations

import jax
import numpy as np

from jaxquad import _np_quat
from jaxquad.sweep.study import _RNG_BLOCK, Study, _nominal_values

Array = jax.Array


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
    out["quat"] = _np_quat.multiply(q_yaw, q_tilt)  # R = Rz(yaw) R_tilt: tilt stays `tilt`
    out["omega"] = study.rate * d["g"][:, :3]
    out["vel"] = study.velocity * d["g"][:, 3:]
    out["tilt0"] = np.degrees(tilt)
    out["yaw0"] = np.degrees(yaw)
    out["heading_error0"] = np.abs(out["yaw0"])
    out["rate0"] = np.linalg.norm(out["omega"], axis=-1)
    out["speed0"] = np.linalg.norm(out["vel"], axis=-1)
    if study.has_wind:
        out.update(_wind_draws(study, start, stop))
    if study.sensors:
        out["sensor_key"] = sensor_keys(study.seed, start, stop)
    return out


def sensor_keys(seed: int, start: int, stop: int) -> np.ndarray:
    """(stop - start, 2) the keys of the noise vehicles start ... stop - 1 fly on:
    ``fold_in(split(PRNGKey(seed))[1], index)``, a stream apart from the wind's."""
    base = jax.random.split(jax.random.PRNGKey(seed))[1]
    index = jax.numpy.arange(start, stop)
    return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(index), np.uint32)


def _wind_draws(study: Study, start: int, stop: int) -> dict[str, np.ndarray]:
    """Each vehicle's mean wind (its horizontal speed and direction drawn from a stream of
    their own, so that a [wind] table changes no other draw), and for turbulence its
    airspeed and the key of its field (``fold_in(PRNGKey(seed), index)``)."""
    z, u = [], []
    for block in range(start // _RNG_BLOCK, (stop - 1) // _RNG_BLOCK + 1):
        seq = np.random.SeedSequence([study.seed, block, 1])
        rng = np.random.Generator(np.random.PCG64(seq))
        if study.distribution == "normal":
            zb = np.clip(rng.standard_normal(_RNG_BLOCK), -3.0, 3.0)
        else:
            zb = rng.uniform(-1.0, 1.0, _RNG_BLOCK)
        ub = rng.random(_RNG_BLOCK)
        lo = max(start - block * _RNG_BLOCK, 0)
        hi = min(stop - block * _RNG_BLOCK, _RNG_BLOCK)
        z.append(zb[lo:hi])
        u.append(ub[lo:hi])
    z, u = np.concatenate(z), np.concatenate(u)
    mx, my, mz = study.wind_mean
    speed = np.maximum(np.hypot(mx, my) + study.wind_speed_spread * z, 0.0)
    if study.wind_direction == "fixed":
        heading = np.full_like(speed, np.arctan2(my, mx))
    else:
        heading = 2.0 * np.pi * u - np.pi  # uniform in [-pi, pi)
    mean = np.stack([speed * np.cos(heading), speed * np.sin(heading), np.full_like(speed, mz)], -1)
    out = {
        "wind_mean": mean,
        "wind_speed": speed,
        "wind_direction": np.degrees(heading),
    }
    if study.turbulence != "none":
        from jaxquad.wind import TURBULENCE

        base = jax.random.PRNGKey(study.seed)
        index = np.arange(start, stop)
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jax.numpy.asarray(index))
        out["wind_key"] = np.asarray(keys, np.uint32)
        reference = TURBULENCE[study.turbulence]
        out["wind_airspeed"] = np.maximum(np.linalg.norm(mean, axis=-1), max(reference, 1.0))
    return out
