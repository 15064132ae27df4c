"""Wind: the velocity of the air, an input of the rollouts like the commands.

Body drag and rotor drag act on the velocity of the vehicle relative to the air,
``v_B - R^T w_air(t, pos)`` (world frame, ENU, m/s). A wind model is a pytree with the
protocol of a policy, for one vehicle:

- ``wind.init(t0) -> memory``: its initial memory (the filter states of turbulence);
- ``wind(memory, t, pos) -> (3,)``: the air velocity at an integrator stage;
- ``wind.update(memory, k, t, dt) -> memory``: after step k (from t to t + dt).

Models: `ConstantWind`, `WindField` (a function of time and position), `Gust` (1-cosine),
`Dryden` turbulence (MIL-F-8785C / MIL-HDBK-1797 low-altitude forms) and `WindSum`.
`batch_rollout` takes one model for all vehicles, or one whose leaves carry a leading batch
axis (one wind per vehicle: `Dryden.per_vehicle` gives N independent fields).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._pytree import pytree_dataclass, static_field

__all__ = [
    "Wind",
    "ConstantWind",
    "WindField",
    "Gust",
    "Dryden",
    "WindSum",
    "TURBULENCE",
    "as_wind",
    "dryden",
    "dryden_psd",
    "sample_wind",
    "wind_axes",
]

Array = jax.Array

KNOT = 0.514444  # m/s
FOOT = 0.3048  # m

# Wind speed at 20 ft (6.1 m) of each turbulence level, MIL-HDBK-1797 low altitude.
TURBULENCE: dict[str, float] = {"light": 15 * KNOT, "moderate": 30 * KNOT, "severe": 45 * KNOT}


class Wind:
    """Base class of wind models (frozen dataclass pytrees). `NDIMS` gives each leaf's
    dimensions for one vehicle (a leaf with one more carries the batch axis)."""

    NDIMS: dict[str, int] = {}

    def init(self, t0: Array) -> Any:
        return ()

    def update(self, memory: Any, k: Array, t: Array, dt: Array) -> Any:
        return memory

    def __call__(self, memory: Any, t: Array, pos: Array) -> Array:
        raise NotImplementedError

    def axes(self) -> Any:
        """vmap axes of the leaves: 0 for those with a leading batch axis, None otherwise."""
        return dataclasses.replace(
            self,
            **{
                name: (0 if jnp.ndim(getattr(self, name)) > nd else None)
                for name, nd in self.NDIMS.items()
            },
        )


@pytree_dataclass
class ConstantWind(Wind):
    """A steady wind, (3,) world frame, m/s."""

    velocity: Array
    NDIMS = {"velocity": 1}

    def __call__(self, memory, t, pos):
        return self.velocity


@pytree_dataclass
class WindField(Wind):
    """A wind given as a function ``fn(t, pos) -> (3,)`` (world frame, m/s) of one vehicle's
    time and position."""

    fn: Callable[[Array, Array], Array] = static_field()

    def __call__(self, memory, t, pos):
        return jnp.asarray(self.fn(t, pos), pos.dtype)


@pytree_dataclass
class Gust(Wind):
    """A 1-cosine gust: ``amplitude (1 - cos(2 pi (t - start) / duration)) / 2`` during
    [start, start + duration], zero outside; amplitude (3,) world frame, m/s."""

    start: Array
    duration: Array
    amplitude: Array
    NDIMS = {"start": 0, "duration": 0, "amplitude": 1}

    def __call__(self, memory, t, pos):
        phase = (t - self.start) / self.duration
        inside = (phase >= 0) & (phase <= 1)
        shape = jnp.where(inside, 0.5 * (1 - jnp.cos(2 * jnp.pi * phase)), 0.0)
        return shape * self.amplitude


@pytree_dataclass
class WindSum(Wind):
    """The sum of several winds (e.g. a mean wind, turbulence and a gust)."""

    parts: tuple

    def init(self, t0):
        return tuple(p.init(t0) for p in self.parts)

    def update(self, memory, k, t, dt):
        return tuple(p.update(m, k, t, dt) for p, m in zip(self.parts, memory, strict=True))

    def __call__(self, memory, t, pos):
        total = None
        for p, m in zip(self.parts, memory, strict=True):
            v = p(m, t, pos)
            total = v if total is None else total + v
        return total

    def axes(self):
        return WindSum(tuple(p.axes() for p in self.parts))


# Stationary covariance of the scaled state of the second-order Dryden filter, per sigma^2.
_P2 = np.array([[0.5, 0.25], [0.25, 0.25]])
_C2 = (math.sqrt(3.0), 1.0 - math.sqrt(3.0))


@pytree_dataclass
class Dryden(Wind):
    """Dryden turbulence about a mean wind, generated inside the scan from a PRNG key.

    The longitudinal component u (along the horizontal mean wind; +x when there is none),
    the lateral v (horizontal, to its left) and the vertical w are white noise through the
    Dryden forming filters of the frozen field carried past the vehicle at `airspeed` V:

        H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u / V) s)
        H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v / V) s) / (1 + (L_v / V) s)^2

    (w as v), discretised exactly for the step (the sampled process has the continuous
    process's covariance at the sample times) and held over each step. The filters start in
    their stationary distribution. Step k's noise comes from ``fold_in(key, k + 1)``, so the
    same key gives the same field whatever the batch, block or device.

    Attributes:
      mean: (3,) mean wind, world frame, m/s.
      sigma: (3,) standard deviations of u, v, w, m/s.
      length: (3,) length scales L_u, L_v, L_w, m.
      airspeed: () V, m/s.
      key: (2,) uint32 raw PRNG key (`jax.random.PRNGKey`).
    """

    mean: Array
    sigma: Array
    length: Array
    airspeed: Array
    key: Array
    NDIMS = {"mean": 1, "sigma": 1, "length": 1, "airspeed": 0, "key": 1}

    @classmethod
    def per_vehicle(cls, model: Dryden, n: int) -> Dryden:
        """N independent fields: the model's key split into N, the other leaves shared."""
        return model.replace(key=jax.random.split(model.key, n))

    def replace(self, **changes: Any) -> Dryden:
        return dataclasses.replace(self, **changes)

    def _noise(self, k: Array, dtype: Any) -> Array:
        return jax.random.normal(jax.random.fold_in(self.key, k), (5,), dtype)

    def init(self, t0):
        dtype = self.mean.dtype
        n = self._noise(jnp.asarray(0, jnp.uint32), dtype)
        su, sv, sw = self.sigma[0], self.sigma[1], self.sigma[2]
        chol = np.linalg.cholesky(_P2).astype(dtype)
        xv = sv * (jnp.asarray(chol) @ n[1:3])
        xw = sw * (jnp.asarray(chol) @ n[3:5])
        return jnp.concatenate([(su * n[0])[None], xv, xw])

    def update(self, memory, k, t, dt):
        dtype = memory.dtype
        n = self._noise(k.astype(jnp.uint32) + 1, dtype)
        eps = dt * self.airspeed / self.length  # dt / tau of each axis
        a = jnp.exp(-eps[0])
        u = a * memory[0] + self.sigma[0] * jnp.sqrt(-jnp.expm1(-2 * eps[0])) * n[0]
        v = _second_order(memory[1:3], eps[1], self.sigma[1], n[1:3])
        w = _second_order(memory[3:5], eps[2], self.sigma[2], n[3:5])
        return jnp.concatenate([u[None], v, w])

    def __call__(self, memory, t, pos):
        u = memory[0]
        v = _C2[0] * memory[1] + _C2[1] * memory[2]
        w = _C2[0] * memory[3] + _C2[1] * memory[4]
        mx, my = self.mean[0], self.mean[1]
        horizontal = mx * mx + my * my
        calm = horizontal == 0
        norm = jnp.sqrt(jnp.where(calm, 1.0, horizontal))
        cx = jnp.where(calm, 1.0, mx / norm)
        sy = jnp.where(calm, 0.0, my / norm)
        return self.mean + jnp.stack([cx * u - sy * v, sy * u + cx * v, w])


def _second_order(x: Array, eps: Array, sigma: Array, n: Array) -> Array:
    """One exact step of the scaled state of (1 + sqrt(3) tau s) / (1 + tau s)^2 (a cascade
    of two lags), eps = dt / tau: x' = Phi x + L n, Q = L L^T = P - Phi P Phi^T."""
    decay = jnp.exp(-eps)
    x1 = decay * x[0]
    x2 = decay * (eps * x[0] + x[1])
    e2 = jnp.exp(-2 * eps)
    one_minus = -jnp.expm1(-2 * eps)
    q11 = one_minus / 2
    q12 = one_minus / 4 - e2 * eps / 2
    q22 = one_minus / 4 - e2 * (eps * eps / 2 + eps / 2)
    l11 = jnp.sqrt(q11)
    l21 = q12 / l11
    l22 = jnp.sqrt(jnp.maximum(q22 - l21 * l21, 0.0))  # O(eps^3): rounding may cross zero
    return jnp.stack([x1 + sigma * l11 * n[0], x2 + sigma * (l21 * n[0] + l22 * n[1])])


def dryden(
    mean: Any = (0.0, 0.0, 0.0),
    *,
    turbulence: str | None = None,
    sigma: Any = None,
    length: Any = None,
    altitude: float = 20 * FOOT,
    airspeed: float | None = None,
    key: Any = 0,
    dtype: Any = None,
) -> Dryden:
    """Dryden turbulence from a level or from given intensities.

    Args:
      mean: (3,) mean wind, world frame, m/s.
      turbulence: "light", "moderate" or "severe": sigma_w = 0.1 W20 (W20 the level's wind
        speed at 20 ft: 15, 30, 45 kt), sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4,
        L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2 (h the altitude in feet).
      sigma: (3,) intensities of u, v, w (m/s), with `length`, instead of a level.
      length: (3,) length scales L_u, L_v, L_w (m).
      altitude: h for the level's length scales and intensities, m (default 20 ft).
      airspeed: the speed V of the field past the vehicle, m/s; default the mean wind's speed,
        or the level's W20 where that is larger (turbulence in calm air keeps the time scales
        of its level), at least 1 m/s.
      key: an int seed or a PRNG key.
      dtype: of the leaves (default: jax's default float).
    """
    dtype = dtype or jnp.asarray(0.0).dtype
    mean = np.asarray(mean, float)
    reference = 1.0
    if turbulence is not None:
        if turbulence not in TURBULENCE:
            raise ValueError(
                f"unknown turbulence level {turbulence!r} (choose from {', '.join(TURBULENCE)})"
            )
        if sigma is not None or length is not None:
            raise ValueError("give a turbulence level or sigma and length, not both")
        w20 = TURBULENCE[turbulence]
        h = max(altitude / FOOT, 10.0)  # the low-altitude forms hold from 10 ft
        scale = 0.177 + 0.000823 * h
        sigma_w = 0.1 * w20
        sigma = [sigma_w / scale**0.4, sigma_w / scale**0.4, sigma_w]
        length = [h / scale**1.2 * FOOT, h / scale**1.2 * FOOT, h * FOOT]
        reference = w20
    elif sigma is None or length is None:
        raise ValueError("give a turbulence level, or both sigma and length")
    if airspeed is None:
        airspeed = max(float(np.linalg.norm(mean)), reference, 1.0)
    if isinstance(key, (int, np.integer)):
        key = jax.random.PRNGKey(int(key))
    elif jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return Dryden(
        mean=jnp.asarray(mean, dtype),
        sigma=jnp.asarray(sigma, dtype),
        length=jnp.asarray(length, dtype),
        airspeed=jnp.asarray(airspeed, dtype),
        key=jnp.asarray(key, jnp.uint32),
    )


def dryden_psd(model: Dryden, omega: Any) -> np.ndarray:
    """One-sided power spectral densities (3, F) of u, v, w at angular frequencies omega
    (rad/s), (m/s)^2 per rad/s: each integrates over [0, inf) to sigma^2."""
    omega = np.asarray(omega, float)
    sigma, length = np.asarray(model.sigma, float), np.asarray(model.length, float)
    v = float(model.airspeed)
    x = length[:, None] * omega[None] / v
    tau = length[:, None] / v
    long = sigma[0] ** 2 * 2 * tau[0] / np.pi / (1 + x[0] ** 2)
    lat = sigma[1:, None] ** 2 * tau[1:] / np.pi * (1 + 3 * x[1:] ** 2) / (1 + x[1:] ** 2) ** 2
    return np.concatenate([long[None], lat])


def as_wind(wind: Any) -> Wind | None:
    """None, a `Wind`, a function ``f(t, pos) -> (3,)``, or a constant (3,) vector (or (N, 3)
    for one per vehicle)."""
    if wind is None or isinstance(wind, Wind):
        return wind
    if callable(wind):
        return WindField(wind)
    velocity = jnp.asarray(wind)
    if velocity.ndim not in (1, 2) or velocity.shape[-1] != 3:
        raise ValueError(f"wind must be (3,) or (N, 3) m/s, got shape {velocity.shape}")
    if not jnp.issubdtype(velocity.dtype, jnp.floating):
        velocity = velocity.astype(jnp.asarray(0.0).dtype)
    return ConstantWind(velocity)


def sample_wind(
    wind: Wind, dt: float, steps: int, *, t0: float = 0.0, pos: Any = (0.0, 0.0, 0.0)
) -> Array:
    """(steps, 3) air velocity that a rollout's steps 0 .. steps - 1 see at their start, at a
    fixed position (the record of a model: spectra, plots)."""
    wind = as_wind(wind)
    dtype = jax.tree.leaves(wind)[0].dtype if jax.tree.leaves(wind) else jnp.asarray(0.0).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.asarray(0.0).dtype
    return _sample(
        wind, jnp.asarray(dt, dtype), jnp.asarray(t0, dtype), jnp.asarray(pos, dtype), steps
    )


@functools.partial(jax.jit, static_argnums=4)
def _sample(wind, dt, t0, pos, steps):
    def one(memory, k):
        t = t0 + k.astype(dt.dtype) * dt
        return wind.update(memory, k, t, dt), wind(memory, t, pos)

    return jax.lax.scan(one, wind.init(t0), jnp.arange(steps))[1]


def wind_axes(wind: Wind) -> Any:
    """vmap in_axes of a wind model's leaves (see `Wind.axes`)."""
    return wind.axes()
