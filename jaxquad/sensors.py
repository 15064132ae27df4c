"""Sensor models: what an IMU and a motion-capture system would have measured along a flight.

An `IMU` measures the specific force (accelerometer) and the body rates (gyroscope) in the
body frame, with white noise of given densities, biases that walk (integrated white noise),
an optional first-order low-pass and an optional sample rate below the rollout's.
`Mocap` adds white noise to positions and a small random rotation to attitudes. Both are
pytrees (differentiable in their parameters, batchable with `jax.vmap` over states and keys)
and reproducible from a PRNG key.

The specific force is ``f_B = R^T (dv/dt + g e_z)``, with dv/dt from `jaxquad.dynamics` at each
state under the command (and wind) that acted there, so every force term the vehicle feels
is in it: a vehicle at rest reads ``(0, 0, g)``.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad._pytree import pytree_dataclass
from jaxquad.multirotor.dynamics import dynamics, rotation
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.state import quat_multiply

__all__ = ["IMU", "Mocap", "specific_force", "measure_imu", "measure_mocap"]

Array = jax.Array


@pytree_dataclass
class IMU:
    """An inertial measurement unit (defaults: a good MEMS IMU).

    Attributes:
      accel_noise: accelerometer white-noise density, m/s^2/sqrt(Hz).
      gyro_noise: gyroscope white-noise density, rad/s/sqrt(Hz).
      accel_bias_walk: accelerometer bias random walk, m/s^3/sqrt(Hz).
      gyro_bias_walk: gyroscope bias random walk, rad/s^2/sqrt(Hz).
      accel_bias: (3,) initial accelerometer bias, m/s^2.
      gyro_bias: (3,) initial gyroscope bias, rad/s.
      cutoff: first-order low-pass corner of both sensors, Hz (0: none).
    """

    accel_noise: Any = 2.0e-3
    gyro_noise: Any = 1.7e-4
    accel_bias_walk: Any = 3.0e-3
    gyro_bias_walk: Any = 2.0e-5
    accel_bias: Any = (0.0, 0.0, 0.0)
    gyro_bias: Any = (0.0, 0.0, 0.0)
    cutoff: Any = 0.0


@pytree_dataclass
class Mocap:
    """A motion-capture system: white noise per sample (standard deviations).

    Attributes:
      position: m, on each axis.
      attitude: rad, a rotation about each body axis.
    """

    position: Any = 1.0e-3
    attitude: Any = 2.0e-3


def _check(name: str, value: Any) -> None:
    """Refuse a negative or non-finite density where it is concrete (before tracing)."""
    try:
        concrete = float(jnp.min(jnp.asarray(value)))
        finite = bool(jnp.all(jnp.isfinite(jnp.asarray(value))))
    except (jax.errors.ConcretizationTypeError, TypeError):
        return
    if not finite or concrete < 0:
        raise ValueError(f"{name}: must be a finite, non-negative number, got {value!r}")


def specific_force(params: Params, state: Any, command: Array, air: Array | None = None) -> Array:
    """(3,) specific force of one state in the body frame, m/s^2: ``R^T (dv/dt + g e_z)``."""
    accel = dynamics(params, state, command, air).vel
    gravity = jnp.stack([0.0 * params.gravity, 0.0 * params.gravity, params.gravity])
    return rotation(state).T @ (accel + gravity)


def measure_imu(
    params: Params,
    states: Any,
    commands: Array,
    dt: float,
    key: Array,
    imu: IMU | None = None,
    *,
    every: int = 1,
    wind: Array | None = None,
) -> dict[str, Array]:
    """IMU readings along a saved flight.

    Args:
      params: the vehicle.
      states: the states of a rollout saved at every step (leaves (T + 1, ...)).
      commands: (T, R) the commands that acted over each step (the last one is taken again
        for the final state), or (T + 1, R).
      dt: the step of `states`, s.
      key: PRNG key (a seed int is taken too).
      imu: the sensor (default `IMU()`).
      every: sample every k-th state (an IMU at 1 / (k dt)); the low-pass runs at every state.
      wind: (T + 1, 3) air velocity at each state, when the flight flew in a wind.

    Returns:
      ``{"t": (K,), "accel": (K, 3), "gyro": (K, 3)}``, K = T // every + 1, t in units of dt
      from the first state.
    """
    imu = IMU() if imu is None else imu
    for name in ("accel_noise", "gyro_noise", "accel_bias_walk", "gyro_bias_walk", "cutoff"):
        _check(f"IMU {name}", getattr(imu, name))
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    if isinstance(key, int):
        key = jax.random.PRNGKey(key)
    count = jax.tree.leaves(states)[0].shape[0]
    commands = jnp.asarray(commands)
    if commands.shape[0] == count - 1:
        commands = jnp.concatenate([commands, commands[-1:]])
    if commands.shape[0] != count:
        raise ValueError(
            f"commands has {commands.shape[0]} rows for {count} states (give T or T + 1)"
        )
    return _measure_imu(params, states, commands, dt, key, imu, every, wind)


@functools.partial(jax.jit, static_argnums=6)
def _measure_imu(params, states, commands, dt, key, imu, every, wind):
    if wind is None:
        force = jax.vmap(lambda s, c: specific_force(params, s, c))(states, commands)
    else:
        force = jax.vmap(lambda s, c, a: specific_force(params, s, c, a))(
            states, commands, jnp.asarray(wind)
        )
    rates = states.omega
    dtype = force.dtype
    dt = jnp.asarray(dt, dtype)
    cutoff = jnp.asarray(imu.cutoff, dtype)
    alpha = jnp.where(cutoff > 0, -jnp.expm1(-2 * jnp.pi * cutoff * dt), 1.0)

    def low_pass(x):
        def one(y, xi):
            y = y + alpha * (xi - y)
            return y, y

        return jnp.where(cutoff > 0, jax.lax.scan(one, x[0], x)[1], x)

    force, rates = low_pass(force), low_pass(rates)
    force, rates = force[::every], rates[::every]
    samples = force.shape[0]
    h = dt * every
    keys = [jax.random.fold_in(key, i) for i in range(4)]

    def walk(k, density, start):
        steps = jax.random.normal(k, (samples, 3), dtype) * (density * jnp.sqrt(h))
        steps = steps.at[0].set(0.0)
        return jnp.asarray(start, dtype) + jnp.cumsum(steps, axis=0)

    def white(k, density):
        return jax.random.normal(k, (samples, 3), dtype) * (density / jnp.sqrt(h))

    accel = force + walk(keys[2], imu.accel_bias_walk, imu.accel_bias)
    accel = accel + white(keys[0], imu.accel_noise)
    gyro = rates + walk(keys[3], imu.gyro_bias_walk, imu.gyro_bias)
    gyro = gyro + white(keys[1], imu.gyro_noise)
    t = jnp.arange(samples, dtype=dtype) * h
    return {"t": t, "accel": accel, "gyro": gyro}


def measure_mocap(states: Any, key: Array, mocap: Mocap | None = None) -> dict[str, Array]:
    """Motion-capture readings of saved states (leaves (K, ...)): ``{"pos": (K, 3), "quat":
    (K, 4)}``, the quaternion turned by a small random body rotation and renormalised."""
    mocap = Mocap() if mocap is None else mocap
    for name in ("position", "attitude"):
        _check(f"Mocap {name}", getattr(mocap, name))
    if isinstance(key, int):
        key = jax.random.PRNGKey(key)
    pos = jnp.asarray(states.pos)
    dtype = pos.dtype
    noise_p = jax.random.normal(jax.random.fold_in(key, 0), pos.shape, dtype) * mocap.position
    angle = jax.random.normal(jax.random.fold_in(key, 1), pos.shape, dtype) * mocap.attitude
    half = 0.5 * angle
    norm = jnp.sqrt(jnp.sum(half * half, axis=-1, keepdims=True))
    sinc = jnp.where(norm > 0, jnp.sin(norm) / jnp.where(norm > 0, norm, 1.0), 1.0)
    delta = jnp.concatenate([half * sinc, jnp.cos(norm)], axis=-1)
    quat = jax.vmap(quat_multiply)(jnp.asarray(states.quat), delta)
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    return {"pos": pos + noise_p, "quat": quat}
