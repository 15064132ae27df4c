"""Rotor models: thrust and reaction torque from the geometry, rotor drag, gyroscopic torque,
command saturation, first-order motor lag, and the allocation (mixer) matrix.

Every function works on one vehicle: `w` is (R,) rotor speeds in rad/s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad.params import Params

__all__ = [
    "saturate",
    "effective_rotor_speed",
    "motor_derivative",
    "body_wrench",
    "allocation_matrix",
    "hover_speed",
]

Array = jax.Array


def saturate(params: Params, command: Array) -> Array:
    """Clip (R,) rotor speed commands to [rotor_speed_min, rotor_speed_max] (if enabled)."""
    if not params.terms.saturation:
        return command
    return jnp.clip(command, params.rotor_speed_min, params.rotor_speed_max)


def effective_rotor_speed(params: Params, rotor_speed: Array, command: Array) -> Array:
    """Rotor speeds that produce forces: the lagged state, or the saturated command."""
    if params.terms.motor_lag:
        return rotor_speed
    return saturate(params, command)


def motor_derivative(params: Params, rotor_speed: Array, command: Array) -> Array:
    """d(rotor_speed)/dt = (sat(command) - rotor_speed) / motor_tau; zero for instant rotors."""
    if not params.terms.motor_lag:
        return jnp.zeros_like(rotor_speed)
    return (saturate(params, command) - rotor_speed) / params.motor_tau


def _balanced_dot(arm: Array, value: Array) -> Array:
    """sum_i arm_i value_i, as (positive part) - (negative part).

    Mirror-symmetric terms then cancel exactly even when the compiler fuses multiply-adds,
    so a symmetric vehicle at hover feels exactly zero torque.
    """
    positive = jnp.sum(jnp.maximum(arm, 0.0) * value, axis=-1)
    negative = jnp.sum(jnp.maximum(-arm, 0.0) * value, axis=-1)
    return positive - negative


def body_wrench(params: Params, w: Array, v_body: Array, omega: Array) -> tuple[Array, Array]:
    """Force and torque on the body, both (3,) in the body frame, except gravity.

    Args:
      params: the vehicle.
      w: (R,) rotor speeds, rad/s.
      v_body: (3,) velocity of the centre of mass relative to the air, body frame, m/s.
      omega: (3,) body rates, rad/s.

    Returns:
      (force, torque): rotor thrust along +z_B, linear body drag, rotor drag (applied at each
      rotor), reaction torques s_i k_torque w_i^2 about +z_B, and the rotors' gyroscopic torque.
    """
    r = params.rotor_positions  # (R, 3)
    w2 = w * w
    thrust = params.k_thrust * w2  # (R,)
    # sum_i r_i x (0, 0, T_i) = (sum y_i T_i, -sum x_i T_i, 0)
    force = jnp.stack([jnp.zeros_like(thrust[0]), jnp.zeros_like(thrust[0]), jnp.sum(thrust)])
    yaw = params.k_torque * _balanced_dot(params.rotor_directions, w2)
    torque = jnp.stack([_balanced_dot(r[:, 1], thrust), -_balanced_dot(r[:, 0], thrust), yaw])

    if params.terms.drag:
        force = force - params.drag * v_body
    if params.terms.rotor_drag:
        v_rotor = v_body + jnp.cross(omega, r)  # (R, 3) air velocity at each rotor
        h = -w[:, None] * params.rotor_drag * v_rotor  # (R, 3)
        force = force + jnp.sum(h, axis=0)
        torque = torque + jnp.sum(jnp.cross(r, h), axis=0)
    if params.terms.gyroscopic:
        # Rotor i spins about -s_i z_B (its reaction torque is +s_i about z_B), so the rotors'
        # angular momentum is h = -J_r sum_i s_i w_i e_z and the body feels -omega x h.
        spin = params.rotor_inertia * _balanced_dot(params.rotor_directions, w)
        torque = torque + spin * jnp.stack([omega[1], -omega[0], jnp.zeros_like(omega[0])])
    return force, torque


def allocation_matrix(params: Params) -> Array:
    """(4, R) matrix A with (total thrust, roll, pitch, yaw torque) = A @ w**2, body frame."""
    r = params.rotor_positions
    ones = jnp.ones_like(params.rotor_directions)
    return jnp.stack(
        [
            params.k_thrust * ones,
            params.k_thrust * r[:, 1],
            -params.k_thrust * r[:, 0],
            params.k_torque * params.rotor_directions,
        ]
    )


def hover_speed(params: Params) -> Array:
    """Rotor speed, equal on every rotor, whose thrust balances gravity, rad/s."""
    return jnp.sqrt(params.mass * params.gravity / (params.num_rotors * params.k_thrust))
