"""Altitude and attitude PD about hover (Luukkonen 2011)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxquad._eager import one_program
from jaxquad._pytree import pytree_dataclass
from jaxquad.control.common import _astype, _flat, _Replace
from jaxquad.control.gains import _LAG_SPEEDUP, _attitude_design, _position_design, _reference
from jaxquad.control.mixer import Mixer, _safe_sqrt, make_mixer
from jaxquad.multirotor.dynamics import rotation
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.state import EulerState, State
from jaxquad.multirotor.state import matvec as _matvec3

Array = jax.Array


@pytree_dataclass
class PDHover(Policy, _Replace):
    """Altitude and attitude PD of the teaching notes (Luukkonen 2011, section 4).

    With ZYX angles eta = (phi, theta, psi) and their rates from the body rates::

        T = m (g + kd_z (zd_dot - z_dot) + kp_z (zd - z)) / max(cos phi cos theta, min_tilt_cos)
        tau = J @ (kp_att * (eta_d - eta) + kd_att * (eta_d_dot - eta_dot))

    with eta_d = (0, 0, psi_d); zd, zd_dot, psi_d, psi_d_dot from the reference; the yaw error
    is wrapped to [-pi, pi]. It holds altitude, heading and a level attitude, not a
    horizontal position (a vehicle that was pushed keeps drifting). The mixer compensates
    the rotor lag, if any.

    Attributes:
      params: the nominal vehicle (mass, inertia, gravity).  mixer: its `Mixer`.
      reference: flat-output pytree (a `jaxquad.trajectory.Trajectory`).
      kp_z, kd_z: () 1/s^2, 1/s.  kp_att, kd_att: (3,) roll, pitch, yaw, 1/s^2, 1/s.
      min_tilt_cos: () floor of cos phi cos theta in the thrust compensation.
    """

    params: Params
    mixer: Mixer
    reference: Any
    kp_z: Array
    kd_z: Array
    kp_att: Array
    kd_att: Array
    min_tilt_cos: Array

    def __call__(self, memory: Any, t: Array, state: State | EulerState) -> Array:
        dtype = state.pos.dtype
        c = _astype(self, dtype)
        ref = _flat(c.reference, t, dtype)
        p = c.params
        # The ZYX angles and their rates from R = R(q): three arctangents (roll, pitch and the
        # wrapped yaw error) and no sine, cosine or tangent of the state, which XLA:CPU
        # computes element by element, unvectorised; cos(phi) cos(theta) = R33, and
        # W(phi, theta) omega written with R's entries.
        rot = rotation(state)
        r11, r21, r31, r32, r33 = rot[0, 0], rot[1, 0], rot[2, 0], rot[2, 1], rot[2, 2]
        cos_pitch = _safe_sqrt((1.0 - r31) * (1.0 + r31))
        roll = jnp.arctan2(r32, r33)
        pitch = jnp.arctan2(-r31, cos_pitch)
        pq, qq, rq = state.omega[0], state.omega[1], state.omega[2]
        yaw_rate_cp = (r32 * qq + r33 * rq) / cos_pitch  # cos(theta) d(psi)/dt
        roll_rate = pq - r31 * yaw_rate_cp / cos_pitch
        pitch_rate = (r33 * qq - r32 * rq) / cos_pitch
        yaw_rate = yaw_rate_cp / cos_pitch
        tilt = jnp.maximum(r33, c.min_tilt_cos)
        acc_z = c.kd_z * (ref.vel[2] - state.vel[2]) + c.kp_z * (ref.pos[2] - state.pos[2])
        thrust = p.mass * (p.gravity + acc_z) / tilt
        # psi_d - psi wrapped to [-pi, pi]: the angle from (cos psi, sin psi) ~ (R11, R21)
        # to the reference heading.
        sy, cy = jnp.sin(ref.yaw), jnp.cos(ref.yaw)
        yaw_err = jnp.arctan2(sy * r11 - cy * r21, cy * r11 + sy * r21)
        err = jnp.stack([-roll, -pitch, yaw_err])
        err_dot = jnp.stack([-roll_rate, -pitch_rate, ref.yaw_rate - yaw_rate])
        torque = _matvec3(p.inertia, c.kp_att * err + c.kd_att * err_dot)
        return c.mixer(thrust, torque, state.rotor_speed)


@one_program  # from eager code one compile, not one per operation
def make_pd_hover(params: Params, reference: Any = None) -> PDHover:
    """`PDHover` with default gains for the vehicle; default reference: rest at the origin.

    Default gains: the attitude PD of `make_cascaded`; altitude kp_z = wn^2, kd_z = 1.6 wn
    with the position bandwidth wn of `make_cascaded`.
    """
    kp_att, kd_att, wn_att = _attitude_design(params)
    kx, kv, _ = _position_design(params, wn_att)
    return PDHover(
        params=params,
        mixer=make_mixer(params, lag_speedup=_LAG_SPEEDUP),
        reference=_reference(params, reference),
        kp_z=kx[2],
        kd_z=kv[2],
        kp_att=kp_att,
        kd_att=kd_att,
        min_tilt_cos=jnp.asarray(0.5, params.mass.dtype),
    )
