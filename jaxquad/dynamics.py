"""Newton-Euler equations of a multirotor: the time derivative of the state.

Translational: m dv/dt = R(q) F_B - m g e_z (world frame).
Rotational: J domega/dt = tau_B - omega x (J omega) (body frame).
Attitude: dq/dt = q (x) (omega, 0) / 2, or, for `EulerState`, the ZYX Euler rates
d(roll, pitch, yaw)/dt = W(roll, pitch) omega of the seed assignment's equations (1)-(2).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad.params import Params, Terms
from jaxquad.rotors import body_wrench, effective_rotor_speed, hover_speed, motor_derivative
from jaxquad.state import (
    EulerState,
    State,
    cross,
    each_component,
    euler_rate_matrix,
    euler_to_matrix,
    matvec,
    quat_derivative,
    quat_to_matrix,
    rmatvec,
    unstack,
)

__all__ = ["dynamics", "hover_state", "inverse_inertia"]

Array = jax.Array


def inverse_inertia(params: Params) -> Array:
    """(3, 3) inverse of the inertia tensor ((3, 3, ...) for trailing batch axes)."""
    inertia = params.inertia
    if inertia.ndim == 2:
        return jnp.linalg.inv(inertia)
    batch_first = jnp.moveaxis(inertia.reshape(3, 3, -1), -1, 0)
    inv = jnp.moveaxis(jnp.linalg.inv(batch_first), 0, -1)
    return inv.reshape(inertia.shape)


def _same(x: Any) -> Any:
    return x


def wrench_depends_on_state(terms: Terms) -> bool:
    """Whether the body wrench depends on the state (lagged rotor speeds, drag, gyroscopic
    torque) and not on the command alone."""
    return terms.motor_lag or terms.drag or terms.rotor_drag or terms.gyroscopic


def _rigid_body(
    params: Params,
    inv_inertia: Array,
    rot: Array,
    state: State | EulerState,
    command: Array,
    keep: Callable[[Any], Any] = _same,
) -> tuple[Array, Array, Array]:
    """Acceleration (world), angular acceleration (body) and rotor acceleration."""
    w = effective_rotor_speed(params, state.rotor_speed, command)
    if params.terms.drag or params.terms.rotor_drag:
        # The rotation, the body velocity and the wrench are each shared by several terms.
        rot = keep(rot)
        v_body = keep(rmatvec(rot, state.vel))
        force, torque = keep(body_wrench(params, w, v_body, state.omega, keep))
        acc = each_component(jnp.divide, matvec(rot, force), params.mass)
    else:
        # Thrust along +z_B alone: R F_B = R[:, 2] F_z, the same values as the full product
        # (whose other terms are products with zero). No barriers: XLA computes the three
        # entries of R and the thrust where they are used (fewer kernels per step, measured
        # faster). v_body is unused without drag.
        force, torque = body_wrench(params, w, rmatvec(rot, state.vel), state.omega, keep)
        fz = unstack(force)[2]
        acc = each_component(
            jnp.divide, jnp.stack([unstack(row)[2] * fz for row in unstack(rot)]), params.mass
        )
    ax, ay, az = unstack(acc)
    acc = jnp.stack([ax, ay, az - params.gravity])
    omega = state.omega
    gyro = cross(omega, matvec(params.inertia, omega))
    omega_dot = matvec(inv_inertia, torque - gyro)
    return acc, omega_dot, motor_derivative(params, state.rotor_speed, command)


def dynamics_with(
    params: Params,
    inv_inertia: Array,
    state: State | EulerState,
    command: Array,
    keep: Callable[[Any], Any] = _same,
) -> State | EulerState:
    """`dynamics` with the inverse inertia supplied (computed once outside a rollout).

    `keep` is applied to intermediate values that several components of the derivative
    share (with drag: the rotation matrix, the body velocity and the body wrench):
    `batch_rollout` passes `jax.lax.optimization_barrier`, so that XLA computes each once
    per stage instead of fusing a copy into every component that uses it. Values are
    unchanged.
    """
    if isinstance(state, EulerState):
        rot = euler_to_matrix(state.euler)
        acc, omega_dot, rotor_dot = _rigid_body(params, inv_inertia, rot, state, command, keep)
        euler_dot = matvec(euler_rate_matrix(state.euler), state.omega)
        return EulerState(state.vel, acc, euler_dot, omega_dot, rotor_dot)
    rot = quat_to_matrix(state.quat)
    acc, omega_dot, rotor_dot = _rigid_body(params, inv_inertia, rot, state, command, keep)
    quat_dot = quat_derivative(state.quat, state.omega)
    return State(state.vel, acc, quat_dot, omega_dot, rotor_dot)


def dynamics(params: Params, state: State | EulerState, command: Array) -> State | EulerState:
    """Time derivative of the state of one vehicle.

    Args:
      params: the vehicle (unbatched leaves).
      state: a `State` (quaternion) or an `EulerState` (ZYX angles).
      command: (R,) rotor speed commands, rad/s, saturated to the rotor speed limits.

    Returns:
      The derivative as a pytree of the same type. Its `rotor_speed` field is the motor-lag
      rate; with instant rotors it is zero (the integrator then sets the rotor speeds to the
      saturated command).
    """
    return dynamics_with(params, inverse_inertia(params), state, command)


def hover_state(params: Params) -> State:
    """At the origin, level, at rest, every rotor at `hover_speed`."""
    dtype = params.mass.dtype
    w = hover_speed(params)
    zeros3 = jnp.zeros(params.mass.shape + (3,), dtype)
    quat = jnp.zeros(params.mass.shape + (4,), dtype).at[..., 3].set(1.0)
    rotor = jnp.broadcast_to(w[..., None], params.mass.shape + (params.num_rotors,))
    return State(zeros3, zeros3, quat, zeros3, rotor.astype(dtype))
