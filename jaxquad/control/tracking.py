"""Trajectory tracking: the cascaded position-attitude PID and the geometric SE(3) controller
of Lee, Leok & McClamroch (2010), with feed-forward from the reference's flat outputs."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxquad._eager import one_program
from jaxquad._pytree import pytree_dataclass
from jaxquad.control.common import (
    _astype,
    _at_rest,
    _attitude_from_force,
    _dot3,
    _e_z,
    _flat,
    _Replace,
    _safe_norm,
    _tmatmul,
    _vee,
)
from jaxquad.control.gains import (
    _ACC_LIMIT,
    _LAG_SPEEDUP,
    _RATE_LIMIT,
    _attitude_design,
    _integral_limit,
    _position_design,
    _reference,
)
from jaxquad.control.hold import SampleAndHold, sample_and_hold
from jaxquad.control.mixer import Mixer, make_mixer
from jaxquad.multirotor.dynamics import rotation
from jaxquad.multirotor.params import Params, Terms
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.state import (
    EulerState,
    State,
    cross,
    matrix_to_quat,
)
from jaxquad.multirotor.state import matvec as _matvec3
from jaxquad.trajectory.flatness import inverse_dynamics
from jaxquad.trajectory.polynomial import FlatOutput

Array = jax.Array


def _rate_limited(p_term: Array, kd: Array, limit: Array) -> Array:
    """The proportional attitude term kp e (3,), scaled down so that the rate it asks for,
    kp e / kd, has a norm of at most `limit` (rad/s); axes with kd = 0 are not limited.

    For small errors this is the PD law itself; for large ones the attitude loop becomes a
    rate loop towards a bounded rate, which keeps saturated rotors (and rotor lag) from
    turning the PD into an oscillating bang-bang controller.
    """
    positive = kd > 0
    rate = jnp.where(positive, p_term / jnp.where(positive, kd, 1.0), 0.0)
    return p_term * jnp.minimum(1.0, limit / _safe_norm(rate))


class _Tracking(Policy, _Replace):
    """Shared position loop of `Cascaded` and `SE3`, with the integral of the position error
    as memory: advanced once per step (at the step start), clipped to +-integral_limit per
    axis (anti-windup)."""

    def init(self, state0: State, t0: Array) -> Array:
        return jnp.zeros(3, state0.pos.dtype)

    def update(self, memory: Array, t: Array, state: State | EulerState, dt: Array) -> Array:
        c = _astype(self, memory.dtype)
        ref = _flat(c.reference, t, memory.dtype)
        integral = memory + dt * (state.pos - ref.pos)
        return jnp.clip(integral, -c.integral_limit, c.integral_limit)

    def _thrust_and_attitude(self, memory: Array, t: Array, state: State | EulerState):
        """(c, ref, R, f, R_d): the controller in the state's dtype, the flat outputs at t,
        the attitude R (3, 3), the collective thrust f = F . R e_z () N and the desired
        attitude R_d (3, 3) (z axis along F, ZYX yaw of the reference)."""
        dtype = state.pos.dtype
        c = _astype(self, dtype)
        ref = _flat(c.reference, t, dtype)
        rot = rotation(state)
        force = c._thrust_vector(ref, state, memory.astype(dtype))
        return c, ref, rot, _dot3(force, rot[:, 2]), _attitude_from_force(force, ref.yaw)

    def _thrust_vector(self, ref: FlatOutput, state: State | EulerState, integral: Array) -> Array:
        """F = m (acc_d + g e_z + sat(-kx e_x - kv e_v - ki I)), world frame, N; sat scales
        the feedback acceleration down to a norm of at most acc_limit."""
        p = self.params
        e_x = state.pos - ref.pos
        e_v = state.vel - ref.vel
        feedback = -self.kx * e_x - self.kv * e_v - self.ki * integral
        norm = _safe_norm(feedback)
        feedback = feedback * jnp.minimum(1.0, self.acc_limit / norm)
        return p.mass * (ref.acc + feedback + p.gravity * _e_z(norm.dtype))


@pytree_dataclass
class Cascaded(_Tracking):
    """Cascaded position controller: position PID -> acceleration -> attitude -> attitude PD.

    With e_x = pos - pos_d, e_v = vel - vel_d and the integral I = int e_x dt (memory)::

        F = m (acc_d + sat_a(-kx e_x - kv e_v - ki I) + g e_z),   T = F . R e_z
        R_d: z axis along F, ZYX yaw = yaw_d
        e_att = 2 q_e,xyz with q_e = q^-1 (x) q_d, q_e,w >= 0  (body frame, ~ rotation vector)
        tau = J @ (sat_r(kp_att * e_att) - kd_att * omega) + omega x J omega

    sat_a scales the feedback acceleration to a norm of at most acc_limit, sat_r the
    proportional attitude term to a commanded rate of at most rate_limit (`_rate_limited`);
    neither acts near the reference. No rate or angular-acceleration feed-forward (compare
    `SE3`). ki = 0 switches the integral off in effect. For a discrete update rate wrap it in
    `SampleAndHold` (``make_cascaded(..., rate=500.0)``).

    Attributes:
      params: the nominal vehicle.  mixer: its `Mixer`.  reference: flat-output pytree.
      kx, kv, ki: (3,) per world axis, 1/s^2, 1/s, 1/s^3.  integral_limit: () m s.
      acc_limit: () m/s^2.  kp_att, kd_att: (3,) body roll, pitch, yaw, 1/s^2, 1/s.
      rate_limit: () rad/s.
    """

    params: Params
    mixer: Mixer
    reference: Any
    kx: Array
    kv: Array
    ki: Array
    integral_limit: Array
    acc_limit: Array
    kp_att: Array
    kd_att: Array
    rate_limit: Array

    def __call__(self, memory: Array, t: Array, state: State | EulerState) -> Array:
        c, ref, rot, thrust, rot_d = self._thrust_and_attitude(memory, t, state)
        e_att = 2.0 * matrix_to_quat(_tmatmul(rot, rot_d))[:3]  # q^-1 (x) q_d, with qw >= 0
        j, omega = c.params.inertia, state.omega
        p_term = _rate_limited(c.kp_att * e_att, c.kd_att, c.rate_limit)
        torque = _matvec3(j, p_term - c.kd_att * omega) + cross(omega, _matvec3(j, omega))
        return c.mixer(thrust, torque, state.rotor_speed)


@pytree_dataclass
class SE3(_Tracking):
    """Geometric tracking on SE(3) (Lee, Leok & McClamroch 2010), rewritten for world z up.

    With e_x = pos - pos_d, e_v = vel - vel_d, I = int e_x dt (memory; ki = 0 gives the
    controller of the paper)::

        F = m (acc_d + sat_a(-kx e_x - kv e_v - ki I) + g e_z),   f = F . R e_z
        R_d: z axis b_3d = F / |F|, ZYX yaw = yaw_d (the x axis in the vertical plane of
             the heading, as in `jaxquad.flatness`; the paper projects the heading instead)
        e_R = vee(R_d^T R - R^T R_d) / 2,   e_Omega = Omega - R^T R_d Omega_d
        M = J (sat_r(-kR e_R) - kOmega e_Omega) + Omega x J Omega
            - J (hat(Omega) R^T R_d Omega_d - R^T R_d Omega_d_dot)

    The saturations sat_a and sat_r are those of `Cascaded` (inactive near the reference;
    acc_limit = rate_limit = inf removes them).

    Omega_d and Omega_d_dot are the feed-forward body rates and angular acceleration of the
    reference, from its flat outputs (acc, jerk, snap, yaw, yaw_rate, yaw_acc) by
    `jaxquad.flatness.inverse_dynamics` of the nominal rigid body (thrust along
    acc + g e_z, as in F; drag is left to feedback). The paper's gain matrices are k_x = m kx,
    k_v = m kv, k_R = J diag(kR), k_Omega = J diag(kOmega): gains normalised by the nominal
    mass and inertia.

    Attributes:
      params: the nominal vehicle.  mixer: its `Mixer`.  reference: flat-output pytree.
      kx, kv, ki: (3,) per world axis, 1/s^2, 1/s, 1/s^3.  integral_limit: () m s.
      acc_limit: () m/s^2.  kR, kOmega: (3,) body roll, pitch, yaw, 1/s^2, 1/s.
      rate_limit: () rad/s.
    """

    params: Params
    mixer: Mixer
    reference: Any
    kx: Array
    kv: Array
    ki: Array
    integral_limit: Array
    acc_limit: Array
    kR: Array
    kOmega: Array
    rate_limit: Array

    def __call__(self, memory: Array, t: Array, state: State | EulerState) -> Array:
        c, ref, rot, thrust, rot_d = self._thrust_and_attitude(memory, t, state)
        omega = state.omega
        e_r = _vee(_tmatmul(rot_d, rot))  # = vee(R_d^T R - R^T R_d) / 2 (the skew part)
        j = c.params.inertia
        if _at_rest(c.reference):
            # Omega_d = Omega_d_dot = 0 exactly: the feed-forward terms vanish.
            e_omega = omega
            feedforward = None
        else:
            # The flat outputs' attitude, without drag or rotor terms: the frame of F above.
            inverse = inverse_dynamics(c.params.replace(terms=Terms()), ref)
            rtrd = _tmatmul(rot, rot_d)
            omega_d = _matvec3(rtrd, inverse.omega)
            e_omega = omega - omega_d
            feedforward = cross(omega, omega_d) - _matvec3(rtrd, inverse.omega_dot)
        torque = _matvec3(
            j, _rate_limited(-c.kR * e_r, c.kOmega, c.rate_limit) - c.kOmega * e_omega
        ) + cross(omega, _matvec3(j, omega))
        if feedforward is not None:
            torque = torque - _matvec3(j, feedforward)
        return c.mixer(thrust, torque, state.rotor_speed)


@one_program(static_argnames=("integral", "rate"))  # one compile from eager code
def make_cascaded(
    params: Params, reference: Any = None, *, integral: bool = True, rate: float | None = None
) -> Cascaded | SampleAndHold:
    """`Cascaded` with default gains for the vehicle, wrapped in `SampleAndHold` at `rate` Hz
    if given; default reference: rest at the origin.

    Default gains (normalised by the nominal mass and inertia, so they scale with the
    vehicle): roll/pitch PD placed with the rotor lag tau (`_attitude_design`): bandwidth
    wn_att = min(45 rad/s, 1 / (2.4 tau)), damping 0.7; yaw at 0.4 wn_att. Position:
    wn = min(10 rad/s, wn_att / 5) (wn_att / 6 with rotor lag), kx = wn^2, kv = 1.6 wn,
    ki = 0.2 wn^3 (0 with integral=False); the integral's authority is bounded by 0.3 g.
    """
    kp_att, kd_att, wn_att = _attitude_design(params)
    kx, kv, ki = _position_design(params, wn_att)
    ki = ki if integral else jnp.zeros_like(ki)
    policy = Cascaded(
        params=params,
        mixer=make_mixer(params, lag_speedup=_LAG_SPEEDUP),
        reference=_reference(params, reference),
        kx=kx,
        kv=kv,
        ki=ki,
        integral_limit=_integral_limit(params, ki),
        acc_limit=_ACC_LIMIT * params.gravity,
        kp_att=kp_att,
        kd_att=kd_att,
        rate_limit=jnp.asarray(_RATE_LIMIT, params.mass.dtype),
    )
    return policy if rate is None else sample_and_hold(policy, rate, params.mass.dtype)


@one_program(static_argnames=("integral", "rate"))  # one compile from eager code
def make_se3(
    params: Params, reference: Any = None, *, integral: bool = True, rate: float | None = None
) -> SE3 | SampleAndHold:
    """`SE3` with the default gains of `make_cascaded` (kR, kOmega = its attitude PD).

    integral=False gives the controller of Lee et al. exactly; the default adds a small
    integral of the position error (ki = 0.2 wn^3), which removes the steady-state error of a
    mass or thrust-coefficient mismatch.
    """
    kp_att, kd_att, wn_att = _attitude_design(params)
    kx, kv, ki = _position_design(params, wn_att)
    ki = ki if integral else jnp.zeros_like(ki)
    policy = SE3(
        params=params,
        mixer=make_mixer(params, lag_speedup=_LAG_SPEEDUP),
        reference=_reference(params, reference),
        kx=kx,
        kv=kv,
        ki=ki,
        integral_limit=_integral_limit(params, ki),
        acc_limit=_ACC_LIMIT * params.gravity,
        kR=kp_att,
        kOmega=kd_att,
        rate_limit=jnp.asarray(_RATE_LIMIT, params.mass.dtype),
    )
    return policy if rate is None else sample_and_hold(policy, rate, params.mass.dtype)
