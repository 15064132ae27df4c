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

`Measured` flies a controller on measurements instead of the true state: at the start of
each rollout step it reads the gyroscope (rates with the IMU's noise, bias walk and
low-pass) and a position and attitude fix (`Mocap`) with a velocity estimate of given
noise, and the controller computes its command from them, held over the step. With one key
per vehicle (`vehicle_keys`), `jaxquad.batch_rollout` gives each vehicle its own noise.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad._pytree import pytree_dataclass
from jaxquad.multirotor.dynamics import dynamics, rotation
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.state import quat_multiply

__all__ = [
    "IMU",
    "Mocap",
    "Measured",
    "MeasuredMemory",
    "measured",
    "vehicle_keys",
    "specific_force",
    "measure_imu",
    "measure_mocap",
]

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
    quat = jnp.reshape(jnp.asarray(states.quat), (-1, 4))
    quat = jax.vmap(_turned)(quat, jnp.reshape(angle, (-1, 3))).reshape(angle.shape[:-1] + (4,))
    return {"pos": pos + noise_p, "quat": quat}


def _turned(quat: Array, angle: Array) -> Array:
    """(4,) quat followed by the body rotation of rotation vector `angle` (3,), unit norm."""
    half = 0.5 * angle
    norm = jnp.sqrt(jnp.sum(half * half))
    sinc = jnp.where(norm > 0, jnp.sin(norm) / jnp.where(norm > 0, norm, 1.0), 1.0)
    out = quat_multiply(quat, jnp.concatenate([half * sinc, jnp.cos(norm)[None]]))
    return out / jnp.linalg.norm(out)


def vehicle_keys(key: Array | int, n: int) -> Array:
    """(n, 2) PRNG keys, one per vehicle: ``fold_in(key, i)`` for vehicle i (a seed int is
    taken too), so a vehicle's noise does not depend on the batch it flies in."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if isinstance(key, int):
        key = jax.random.PRNGKey(key)
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))


@pytree_dataclass
class MeasuredMemory:
    """Memory of `Measured`: the controller's memory, the state it last read (`estimate`),
    the gyroscope's bias (3,) and low-pass output (3,), the samples taken (()) and the
    command held over the step (R,)."""

    inner: Any
    estimate: Any
    gyro_bias: Array
    gyro_filter: Array
    count: Array
    command: Array


@pytree_dataclass
class Measured(Policy):
    """`policy` flown on measurements: at the start of each rollout step, the rates from the
    gyroscope of `imu` (its white noise at the step's rate, its bias walk and initial bias,
    its low-pass; the accelerometer is not read), the position and attitude from `mocap`,
    the velocity with white noise of standard deviation `velocity` (m/s, each axis; what an
    estimator would give), the rotor speeds as they are. The policy's memory is advanced and
    its command computed from that reading, and held until the next step.

    `key` is a PRNG key (2,), or one per vehicle (N, 2) (`vehicle_keys`): those are the
    policy's per-vehicle leaves in `jaxquad.batch_rollout` (`Policy.axes`). The reading of
    step m draws ``normal(fold_in(key, m + 1), (5, 3))`` alone, so the same key gives the
    same noise in any batch, block or device. With every noise zero, the flight is that of
    ``SampleAndHold(policy, dt)``: the true state read once per step.
    """

    policy: Policy
    key: Array
    imu: IMU = IMU()
    mocap: Mocap = Mocap()
    velocity: Any = 1.0e-2

    def axes(self) -> Any:
        inner = self.policy.axes() if isinstance(self.policy, Policy) else None
        return Measured(inner, 0 if jnp.ndim(self.key) == 2 else None, None, None, None)

    def init(self, state0: Any, t0: Array) -> MeasuredMemory:
        dtype = state0.pos.dtype
        inner = self.policy.init(state0, t0)
        command = jax.eval_shape(self.policy, inner, jnp.asarray(t0, dtype), state0)
        return MeasuredMemory(
            inner=inner,
            estimate=state0,
            gyro_bias=jnp.broadcast_to(jnp.asarray(self.imu.gyro_bias, dtype), (3,)),
            gyro_filter=jnp.asarray(state0.omega, dtype),
            count=jnp.zeros((), jnp.int32),
            command=jnp.zeros(command.shape, dtype),
        )

    def read(self, memory: MeasuredMemory, state: Any, dt: Array) -> MeasuredMemory:
        """The memory after one reading of `state` (dt: the time since the last one)."""
        dtype = state.pos.dtype
        dt = jnp.asarray(dt, dtype)
        count = memory.count + 1
        key = jax.random.fold_in(jnp.asarray(self.key, jnp.uint32), count)
        # One draw for the reading (bias walk, gyro, position, attitude, velocity): a single
        # generator call per step compiles and runs faster than five.
        draws = jax.random.normal(key, (5, 3), dtype)

        def normal(i):
            return draws[i]

        imu = self.imu
        cutoff = jnp.asarray(imu.cutoff, dtype)
        alpha = jnp.where(cutoff > 0, -jnp.expm1(-2 * jnp.pi * cutoff * dt), 1.0)
        gyro_filter = memory.gyro_filter + alpha * (state.omega - memory.gyro_filter)
        gyro_bias = memory.gyro_bias + normal(0) * (imu.gyro_bias_walk * jnp.sqrt(dt))
        gyro = gyro_filter + gyro_bias + normal(1) * (imu.gyro_noise / jnp.sqrt(dt))
        turn = normal(3) * self.mocap.attitude
        if hasattr(state, "quat"):
            attitude = {"quat": _turned(state.quat, turn)}
        else:  # an EulerState: the angles read with the same noise
            attitude = {"euler": state.euler + turn}
        estimate = state.replace(
            pos=state.pos + normal(2) * self.mocap.position,
            vel=state.vel + normal(4) * self.velocity,
            omega=gyro,
            **attitude,
        )
        return dataclasses.replace(
            memory, estimate=estimate, gyro_bias=gyro_bias, gyro_filter=gyro_filter, count=count
        )

    def update(self, memory: MeasuredMemory, t: Array, state: Any, dt: Array) -> MeasuredMemory:
        memory = self.read(memory, state, dt)
        inner = self.policy.update(memory.inner, t, memory.estimate, dt)
        command = jnp.asarray(self.policy(inner, t, memory.estimate), memory.command.dtype)
        return dataclasses.replace(memory, inner=inner, command=command)

    def __call__(self, memory: MeasuredMemory, t: Array, state: Any) -> Array:
        return memory.command


def measured(
    policy: Policy,
    key: Array | int,
    imu: IMU | None = None,
    mocap: Mocap | None = None,
    velocity: float = 1.0e-2,
    *,
    vehicles: int | None = None,
) -> Measured:
    """`policy` flown on measurements (`Measured`), its noise checked: key a PRNG key or a
    seed, or with ``vehicles=N`` one key per vehicle (`vehicle_keys`)."""
    imu = IMU() if imu is None else imu
    mocap = Mocap() if mocap is None else mocap
    for name in ("gyro_noise", "gyro_bias_walk", "cutoff"):
        _check(f"IMU {name}", getattr(imu, name))
    for name in ("position", "attitude"):
        _check(f"Mocap {name}", getattr(mocap, name))
    _check("velocity", velocity)
    if vehicles is not None:
        key = vehicle_keys(key, vehicles)
    elif isinstance(key, int):
        key = jax.random.PRNGKey(key)
    key = jnp.asarray(key)
    if key.dtype != jnp.uint32 or key.shape[-1:] != (2,) or key.ndim > 2:
        raise ValueError(
            f"key must be a PRNG key (2,) or one per vehicle (N, 2) of uint32, got "
            f"{key.dtype}{key.shape}"
        )
    return Measured(policy, key, imu, mocap, velocity)
