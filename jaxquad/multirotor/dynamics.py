"""Newton-Euler equations of a multirotor: the time derivative of the state of one vehicle.

Translational: m dv/dt = R(q) (T e_z + F_B) - m g e_z (world frame), with the collective
thrust T along the body z axis and the other body-frame forces F_B (drag). A quaternion state
rotates vectors with the quaternion itself (`quat_rotate`), an Euler state with R.
Rotational: J domega/dt = tau_B - omega x (J omega) (body frame).
Attitude: dq/dt = q (x) (omega, 0) / 2, or, for `EulerState`, the ZYX Euler rates
d(roll, pitch, yaw)/dt = W(roll, pitch) omega (Luukkonen 2011, equations (1)-(2)).

`dynamics` composes named stages, each a function of one vehicle: the body velocity, the
wrench (`jaxquad.rotors`), the accelerations and the attitude rate.
`batch_rollout` composes the same stages in its fast layer (`jaxquad.fast`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.fast.components import unstack
from jaxquad.multirotor.params import Params, leaf_ndims
from jaxquad.multirotor.rotors import (
    effective_rotor_speed,
    hover_speed,
    motor_derivative,
    rotor_heights,
    wrench_parts,
)
from jaxquad.multirotor.state import (
    EulerState,
    State,
    column,
    cross,
    euler_rate_matrix,
    euler_to_matrix,
    matvec,
    quat_derivative,
    quat_rotate,
    quat_rotate_inverse,
    quat_to_matrix,
    rmatvec,
)

__all__ = [
    "dynamics",
    "hover_state",
    "inverse_inertia",
    "rotation",
    "body_velocity",
    "to_world",
    "air_velocity",
    "linear_acceleration",
    "angular_acceleration",
    "attitude_rate",
    "state_derivative",
]

Array = jax.Array


def inverse_inertia(params: Params) -> Array:
    """(3, 3) inverse of the inertia tensor ((3, 3, ...) for trailing batch axes)."""
    inertia = params.inertia
    if inertia.ndim == 2:
        return jnp.linalg.inv(inertia)
    batch_first = jnp.moveaxis(inertia.reshape(3, 3, -1), -1, 0)
    inv = jnp.moveaxis(jnp.linalg.inv(batch_first), 0, -1)
    return inv.reshape(inertia.shape)


def rotation(state: State | EulerState) -> Array:
    """(3, 3) body->world rotation matrix R of the state's attitude."""
    if isinstance(state, EulerState):
        return euler_to_matrix(state.euler)
    return quat_to_matrix(state.quat)


def body_velocity(state: State | EulerState, vel: Array) -> Array:
    """v_B = R^T v, a world-frame velocity in the body frame."""
    if isinstance(state, EulerState):
        return rmatvec(rotation(state), vel)
    return quat_rotate_inverse(state.quat, vel)


def to_world(state: State | EulerState, force: Array) -> Array:
    """R F, a body-frame vector in the world frame."""
    if isinstance(state, EulerState):
        return matvec(rotation(state), force)
    return quat_rotate(state.quat, force)


def linear_acceleration(
    params: Params, state: State | EulerState, thrust: Array | None, force: Array | None
) -> Array:
    """dv/dt = R (T e_z + F_B) / m - g e_z, world frame, for the collective thrust T () along
    z_B and the other body-frame forces F_B (3,). None for F_B: thrust alone, R[:, 2] T; None
    for T: F_B is the whole body force."""
    if force is None:
        total = column(rotation(state), 2) * thrust
    else:
        if thrust is not None:
            fx, fy, fz = unstack(force)
            force = jnp.stack([fx, fy, fz + thrust])
        total = to_world(state, force)
    ax, ay, az = unstack(total / params.mass)
    return jnp.stack([ax, ay, az - params.gravity])


def angular_acceleration(params: Params, inv_inertia: Array, torque: Array, omega: Array) -> Array:
    """domega/dt = J^-1 (tau - omega x (J omega)), body frame."""
    return matvec(inv_inertia, torque - cross(omega, matvec(params.inertia, omega)))


def attitude_rate(state: State | EulerState) -> Array:
    """dq/dt = q (x) (omega, 0) / 2, or d(roll, pitch, yaw)/dt = W omega for `EulerState`."""
    if isinstance(state, EulerState):
        return matvec(euler_rate_matrix(state.euler), state.omega)
    return quat_derivative(state.quat, state.omega)


def state_derivative(
    params: Params,
    inv_inertia: Array,
    state: State | EulerState,
    command: Array,
    wrench: tuple[Array | None, Array | None, Array],
) -> State | EulerState:
    """The derivative of the state from the (thrust, force, torque) on the body
    (`jaxquad.rotors.wrench_parts`; see `linear_acceleration` for thrust None)."""
    thrust, force, torque = wrench
    return type(state)(
        state.vel,
        linear_acceleration(params, state, thrust, force),
        attitude_rate(state),
        angular_acceleration(params, inv_inertia, torque, state.omega),
        motor_derivative(params, state.rotor_speed, command),
    )


def heights(params: Params, state: State | EulerState) -> Array | None:
    """The rotors' heights above the ground where the ground effect is on, else None."""
    if not params.terms.ground_effect:
        return None
    return rotor_heights(params, rotation(state), state.pos)


def air_velocity(state: State | EulerState, air: Array | None) -> Array:
    """The velocity of the vehicle relative to the air, world frame: v - w_air (v in calm air)."""
    return state.vel if air is None else state.vel - air


def dynamics_with(
    params: Params,
    inv_inertia: Array,
    state: State | EulerState,
    command: Array,
    air: Array | None = None,
) -> State | EulerState:
    """`dynamics` with the inverse inertia supplied (computed once outside a rollout)."""
    w = effective_rotor_speed(params, state.rotor_speed, command)
    v_body = body_velocity(state, air_velocity(state, air))
    wrench = wrench_parts(params, w, v_body, state.omega, heights(params, state))
    return state_derivative(params, inv_inertia, state, command, wrench)


def dynamics(
    params: Params, state: State | EulerState, command: Array, air: Array | None = None
) -> State | EulerState:
    """Time derivative of the state of one vehicle.

    Args:
      params: the vehicle (unbatched leaves).
      state: a `State` (quaternion) or an `EulerState` (ZYX angles).
      command: (R,) rotor speed commands, rad/s, saturated to the rotor speed limits.
      air: (3,) velocity of the air at the vehicle, world frame, m/s (None: calm air). Body
        and rotor drag act on the velocity relative to the air, ``v_B - R^T air``.

    Returns:
      The derivative as a pytree of the same type. Its `rotor_speed` field is the motor-lag
      rate; with instant rotors it is zero (the integrator then sets the rotor speeds to the
      saturated command).
    """
    rotors = jnp.shape(params.rotor_positions)[-2]
    if jnp.shape(command) != (rotors,):
        raise ValueError(
            f"dynamics: command has shape {jnp.shape(command)}, expected ({rotors},) "
            "(jax.vmap for a batch)"
        )
    return _dynamics(params, state, command, air)


# One compile for calls from eager code (a solver's right-hand side), not one per operation
# (benchmarks/RESULTS.md).
@jax.jit
def _dynamics(params, state, command, air):
    return dynamics_with(params, inverse_inertia(params), state, command, air)


@jax.jit  # one compile for a call from eager code, not one per operation
def hover_state(params: Params) -> State:
    """At the origin, level, at rest, every rotor at `hover_speed`; with batched `params` (any
    leaf with a leading batch axis), one state per vehicle."""
    dtype = params.mass.dtype
    batch = jnp.broadcast_shapes(
        *(
            getattr(params, name).shape[: getattr(params, name).ndim - nd]
            for name, nd in leaf_ndims().items()
        )
    )
    w = jnp.broadcast_to(hover_speed(params), batch)
    zeros3 = jnp.zeros(batch + (3,), dtype)
    quat = jnp.zeros(batch + (4,), dtype).at[..., 3].set(1.0)
    rotor = jnp.broadcast_to(w[..., None], batch + (params.num_rotors,))
    return State(zeros3, zeros3, quat, zeros3, rotor.astype(dtype))
