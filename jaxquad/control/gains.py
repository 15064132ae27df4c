"""Default gains from the vehicle: closed-loop bandwidths chosen from its inertia and its rotors'
lag, normalised by the nominal mass and inertia."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxquad.control.common import _hold
from jaxquad.multirotor.params import Params

Array = jax.Array


_ZETA_ATT = 0.7
_ZETA_POS = 0.8
_WN_ATT_MAX = 45.0  # rad/s, roll/pitch bandwidth for instant rotors
_WN_POS_MAX = 10.0  # rad/s
_POS_FRACTION = (1.0 / 5.0, 1.0 / 6.0)  # position / roll-pitch bandwidth: instant, lagged rotors
_KI_FRACTION = 0.2  # ki = _KI_FRACTION wn^3
_YAW_FRACTION = 0.4  # yaw bandwidth / roll-pitch bandwidth
_ACC_LIMIT = 0.5  # bound on the norm of the position feedback acceleration, in g
_RATE_LIMIT = 4.0  # rad/s, bound on the body rate the attitude error asks for
_LAG_SPEEDUP = 4.0  # rotor-lag compensation of the controllers' mixers (`make_mixer`)


# The designs run under jit: called eagerly, each of their operations would compile apart.
@jax.jit
def _attitude_design(params: Params) -> tuple[Array, Array, Array]:
    """Roll/pitch/yaw PD gains (kp (3,), kd (3,)) and the roll/pitch bandwidth wn ().

    A rotor lag tau puts a third pole in each attitude axis, tau s^3 + s^2 + kd s + kp, with
    tau the lag left after the mixer's compensation (motor_tau / 4; 0 for instant rotors).
    The gains place its roots at -p and at a pair of natural frequency wn and damping 0.7,
    with wn = min(45 rad/s, 1 / (2.4 tau)) (the lag pole then at least as fast as the pair):
    kp = (1 - 2 zeta wn tau) wn^2, kd = 2 zeta wn (1 - 2 zeta wn tau) + tau wn^2. Yaw: the
    same with 0.4 wn.
    """
    dtype = params.mass.dtype
    tau = params.motor_tau / _LAG_SPEEDUP if params.terms.motor_lag else jnp.zeros((), dtype)
    limit = 1.0 / ((1.0 + 2.0 * _ZETA_ATT) * jnp.maximum(tau, 1e-9))
    wn = jnp.minimum(jnp.asarray(_WN_ATT_MAX, dtype), limit)
    wn3 = wn * jnp.array([1.0, 1.0, _YAW_FRACTION], dtype)
    lag = 1.0 - 2.0 * _ZETA_ATT * wn3 * tau
    kp = lag * wn3**2
    kd = 2.0 * _ZETA_ATT * wn3 * lag + tau * wn3**2
    return kp, kd, wn


@jax.jit
def _position_design(params: Params, wn_att: Array) -> tuple[Array, Array, Array]:
    """Position gains kx = wn^2, kv = 1.6 wn, ki = 0.2 wn^3, with wn = min(10 rad/s, wn_att / 5)
    for instant rotors and wn_att / 6 with rotor lag.

    With the attitude loop of `_attitude_design`, every closed-loop pole of the linearised
    chain (position, attitude, rotor lag) then has a damping ratio of about 0.5 or more
    (0.64 for instant rotors).
    """
    fraction = _POS_FRACTION[1] if params.terms.motor_lag else _POS_FRACTION[0]
    wn = jnp.minimum(_WN_POS_MAX, fraction * wn_att)
    ones = jnp.ones(3, wn_att.dtype)
    return ones * wn**2, ones * 2.0 * _ZETA_POS * wn, ones * _KI_FRACTION * wn**3


@jax.jit
def _integral_limit(params: Params, ki: Array) -> Array:
    """Anti-windup bound: the integral may contribute at most 0.3 g of acceleration."""
    return 0.3 * params.gravity / jnp.maximum(jnp.max(ki), 1e-9)


def _reference(params: Params, reference: Any) -> Any:
    return _hold(params) if reference is None else reference
