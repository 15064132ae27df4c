"""Controllers as pure policies, control allocation, linearisation and LQR.

Every controller is a frozen dataclass pytree and a `jaxquad.Policy`: its gains, its nominal
vehicle parameters and its reference are array leaves, so a controller can be batched with
`vmap`, swept, and differentiated with respect to any gain; its own state (an integral term, a
held command) is the policy memory carried through the rollout's scan.

A controller computes a collective thrust and a body torque from its *nominal* parameters
(mass, inertia, gravity, and the `Mixer` of the vehicle it was built for), then turns them
into rotor speeds with that mixer. The vehicle it flies may differ: pass other `Params` to
`rollout` to fly a vehicle whose true parameters are off.

- `PDHover`: altitude and attitude PD of the teaching notes (Luukkonen 2011).
- `Cascaded`: position PID -> desired acceleration -> attitude and thrust -> attitude PD.
- `SE3`: the geometric tracking controller of Lee, Leok & McClamroch (2010), in z-up form,
  with rate and angular-acceleration feed-forward from the reference's flat outputs.
- `LQRHover`: LQR about a hover trim, from `linearize` and `lqr`.
- `SampleAndHold`: runs any policy at a slower, discrete rate.

A reference is any pytree ``reference(t)`` returning flat outputs with the fields
``pos, vel, acc, jerk, snap`` ((3,) world frame) and ``yaw, yaw_rate, yaw_acc`` (()); the
trajectories of `jaxquad.trajectory` (`FlatOutput`) are such pytrees. Without one, a
controller holds the origin.

Conventions: world z up, gravity -g e_z, body FLU, thrust along +z_B. Gains are normalised by
the nominal mass and inertia (position gains in 1/s^2 and 1/s, attitude gains in 1/s^2 and
1/s), so the same gains mean the same closed-loop bandwidths on any vehicle; the `make_*`
constructors choose them from the vehicle's rotor lag (see `make_cascaded`).

Far from the reference, rotors saturate. The mixer then gives up yaw first, then roll and
pitch, thrust last; the position loops bound their feedback acceleration and the attitude
loops the rate they ask for, so that a large error is flown out at a bounded rate instead of
in saturated bang-bang. Near the reference none of this acts.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.multirotor.dynamics import dynamics, hover_state
from jaxquad.multirotor.params import Params, Terms
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.rotors import allocation_matrix, hover_speed
from jaxquad.multirotor.state import (
    State,
    cross,
    matrix_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_to_matrix,
)
from jaxquad.multirotor.state import matvec as _matvec3
from jaxquad.trajectory.flatness import body_frame, inverse_dynamics
from jaxquad.trajectory.polynomial import FlatOutput, Hover

__all__ = [
    "Mixer",
    "make_mixer",
    "allocate",
    "PDHover",
    "Cascaded",
    "SE3",
    "LQRHover",
    "SampleAndHold",
    "HoldMemory",
    "make_pd_hover",
    "make_cascaded",
    "make_se3",
    "make_lqr_hover",
    "make_controller",
    "CONTROLLERS",
    "sample_and_hold",
    "error_state",
    "linearize",
    "lqr",
]

Array = jax.Array


def _pytree(cls):
    """Register a frozen dataclass as a pytree; fields with metadata static=True are static."""
    fields = dataclasses.fields(cls)
    jax.tree_util.register_dataclass(
        cls,
        data_fields=[f.name for f in fields if not f.metadata.get("static", False)],
        meta_fields=[f.name for f in fields if f.metadata.get("static", False)],
    )
    return cls


def _static(default: Any = dataclasses.MISSING) -> Any:
    return dataclasses.field(default=default, metadata={"static": True})


def _astype(tree: Any, dtype: Any) -> Any:
    """Cast every floating leaf of a pytree to dtype (integer and boolean leaves are kept)."""

    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree.map(cast, tree)


def _dot3(a: Array, b: Array) -> Array:
    """a . b of two (3,) vectors, written out (under `vmap` element-wise, no `dot`)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _matvec(m: Array, v: Array) -> Array:
    """m @ v for a matrix m (r, c) and a vector v (c,), column by column.

    The controllers run per vehicle under `vmap`; written out, a product with a small matrix
    becomes element-wise arithmetic that XLA fuses with its neighbours, where `@` would
    become a batched matrix kernel of (r, c) blocks.
    """
    out = m[:, 0] * v[0]
    for j in range(1, m.shape[1]):
        out = out + m[:, j] * v[j]
    return out


def _tmatmul(a: Array, b: Array) -> Array:
    """a.T @ b for two (3, 3) matrices, entry by entry (see `_matvec`)."""
    return jnp.stack([jnp.stack([_dot3(a[:, i], b[:, k]) for k in range(3)]) for i in range(3)])


def _safe_norm(v: Array, eps: float = 1e-12) -> Array:
    """|v| with a finite gradient at v = 0."""
    n2 = _dot3(v, v) if v.shape == (3,) else jnp.sum(v * v, axis=-1)
    ok = n2 > eps * eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), eps)


def _vee(m: Array) -> Array:
    """(3,) vector of the skew-symmetric part of a (3, 3) matrix (vee(hat(v)) = v)."""
    return 0.5 * jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def _e_z(dtype: Any) -> Array:
    return jnp.array([0.0, 0.0, 1.0], dtype)


class _Replace:
    def replace(self, **changes: Any):
        """A copy with some fields changed (gains, reference, model, ...)."""
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- allocation


@_pytree
@dataclasses.dataclass(frozen=True)
class Mixer(_Replace):
    """Control allocation: collective thrust and body torque -> rotor speeds.

    Attributes:
      matrix: (4, R) allocation matrix A, (T, L, M, N) = A @ w**2 (`jaxquad.allocation_matrix`).
      pinv: (R, 4) its Moore-Penrose pseudo-inverse, computed once by `make_mixer`.
      w2_min, w2_max: () bounds on w**2, (rad/s)^2 (rotor_speed_min**2, rotor_speed_max**2;
        w2_max is inf for unbounded rotors).
      lead: () rotor-lag compensation gain (0: none; see below).

    Allocation (`__call__`), with u = w**2 and P = pinv, in order of priority:

    1. thrust: u = P[:, 0] T, with T clipped to the range every rotor can deliver;
    2. roll and pitch: add s (P[:, 1] L + P[:, 2] M) with the largest s in [0, 1] that keeps
       every rotor within [w2_min, w2_max] (the roll/pitch torque keeps its direction and is
       scaled down only if it does not fit);
    3. yaw: add s' P[:, 3] N, again with the largest s' in [0, 1] that fits.

    Unsaturated, the result is exactly u = P @ (T, L, M, N), which reproduces the wrench
    exactly for any layout whose A has full row rank (quad, hexa, octo). Saturated, yaw is
    given up first, then roll and pitch; thrust last. w = sqrt(u) (grad-safe at 0).

    Rotor lag: given the measured rotor speeds w_m, the command leads the desired speeds,
    ``w_cmd = w + lead (w - w_m)``, clipped to the rotor speed bounds. For a first-order lag
    of time constant tau this makes the rotors follow w with the time constant
    tau / (1 + lead) while the command stays within the bounds.
    """

    matrix: Array
    pinv: Array
    w2_min: Array
    w2_max: Array
    lead: Array

    @property
    def num_rotors(self) -> int:
        return self.matrix.shape[-1]

    def wrench(self, w: Array) -> Array:
        """(4,) thrust and body torque (T, L, M, N) that rotor speeds (R,) produce (nominal)."""
        return _matvec(self.matrix, w * w)

    def __call__(self, thrust: Array, torque: Array, rotor_speed: Array | None = None) -> Array:
        """(R,) rotor speed commands, rad/s, for a collective thrust () N and body torque (3,)
        N m; with the measured rotor_speed (R,), lag-compensated (see the class notes)."""
        lo, hi = self.w2_min, self.w2_max
        p = self.pinv
        col_t = p[:, 0]
        # 1. Thrust, clipped to [t_lo, t_hi], the range where lo <= col_t T <= hi.
        up, down = col_t > 0, col_t < 0
        lo_t = jnp.where(up, _ratio(lo, col_t, -jnp.inf), _ratio(hi, col_t, -jnp.inf))
        hi_t = jnp.where(down, _ratio(lo, col_t, jnp.inf), _ratio(hi, col_t, jnp.inf))
        t_clip = jnp.clip(thrust, jnp.max(lo_t), jnp.min(hi_t))
        u = col_t * t_clip
        # 2. Roll and pitch, scaled to fit; 3. yaw, scaled to fit what is left.
        u = u + _fit(u, p[:, 1] * torque[0] + p[:, 2] * torque[1], lo, hi)
        u = u + _fit(u, p[:, 3] * torque[2], lo, hi)
        w = _safe_sqrt(jnp.clip(u, lo, hi))
        if rotor_speed is None:
            return w
        command = w + self.lead * (w - rotor_speed.astype(w.dtype))
        return jnp.clip(command, _safe_sqrt(lo), jnp.sqrt(hi))


def _safe_sqrt(x: Array) -> Array:
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _ratio(num: Array, den: Array, default: float) -> Array:
    """num / den, or `default` where den = 0 or num is infinite (an absent bound). The
    infinities stay out of the arithmetic, so gradients stay finite."""
    ok = (den != 0) & jnp.isfinite(num)
    return jnp.where(ok, jnp.where(ok, num, 1.0) / jnp.where(ok, den, 1.0), default)


def _fit(base: Array, delta: Array, lo: Array, hi: Array) -> Array:
    """s * delta with the largest s in [0, 1] such that lo <= base + s delta <= hi."""
    room = jnp.where(delta > 0, hi - base, lo - base)
    s = jnp.clip(jnp.min(_ratio(room, delta, jnp.inf)), 0.0, 1.0)
    return s * delta


def make_mixer(params: Params, *, lag_speedup: float = 4.0) -> Mixer:
    """The `Mixer` of a vehicle (unbatched `params`); computes the pseudo-inverse once.

    With rotor lag (``params.terms.motor_lag``) the lead is lag_speedup - 1, so the
    compensated rotors respond lag_speedup times faster; without, it is 0.
    """
    a = allocation_matrix(params)
    lo = params.rotor_speed_min if params.terms.saturation else jnp.zeros_like(params.mass)
    hi = params.rotor_speed_max if params.terms.saturation else jnp.full_like(params.mass, jnp.inf)
    lead = jnp.full_like(params.mass, lag_speedup - 1.0 if params.terms.motor_lag else 0.0)
    return Mixer(matrix=a, pinv=jnp.linalg.pinv(a), w2_min=lo * lo, w2_max=hi * hi, lead=lead)


def allocate(params: Params | Mixer, thrust: Array, torque: Array) -> Array:
    """(R,) rotor speeds, rad/s, that produce thrust () N and body torque (3,) N m.

    ``w**2 = pinv(A) @ (T, L, M, N)`` with saturation handled as documented in `Mixer`.
    Given `Params`, builds the mixer (and its pseudo-inverse) on every call; inside a rollout
    use a `Mixer` (controllers hold one), so the pseudo-inverse is computed once.
    """
    mixer = params if isinstance(params, Mixer) else make_mixer(params)
    return mixer(jnp.asarray(thrust), jnp.asarray(torque))


# --------------------------------------------------------------------------- references


def _hold(params: Params, pos: Any = None) -> Hover:
    """Default reference: rest at pos (default the origin), heading 0, indefinitely."""
    dtype = params.mass.dtype
    pos = jnp.zeros(3, dtype) if pos is None else jnp.asarray(pos, dtype)
    return Hover(pos=pos, duration=jnp.asarray(jnp.inf, dtype))


def _flat(reference: Any, t: Array, dtype: Any) -> FlatOutput:
    return _astype(reference(t), dtype)


def _at_rest(reference: Any) -> bool:
    """Whether the reference rests at a fixed pose (a `Hover`): a static property of its type,
    so a controller drops the feed-forward terms that are then exactly zero."""
    return type(reference) is Hover


def _attitude_from_force(force: Array, yaw: Array) -> Array:
    """(3, 3) desired attitude: z axis along force (3,), ZYX yaw `yaw` (x axis in the vertical
    plane of the heading): the frame of `jaxquad.flatness`, so that the controllers' desired
    attitude and the feed-forward of `inverse_dynamics` agree."""
    return body_frame(force, yaw)[0]


# --------------------------------------------------------------------------- controllers


@_pytree
@dataclasses.dataclass(frozen=True)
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

    def __call__(self, memory: Any, t: Array, state: State) -> Array:
        dtype = state.pos.dtype
        c = _astype(self, dtype)
        ref = _flat(c.reference, t, dtype)
        p = c.params
        # The ZYX angles and their rates from R = R(q): three arctangents (roll, pitch and the
        # wrapped yaw error) and no sine, cosine or tangent of the state, which XLA:CPU
        # computes element by element, unvectorised; cos(phi) cos(theta) = R33, and
        # W(phi, theta) omega written with R's entries.
        rot = quat_to_matrix(state.quat)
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

    def update(self, memory: Array, t: Array, state: State, dt: Array) -> Array:
        c = _astype(self, memory.dtype)
        ref = _flat(c.reference, t, memory.dtype)
        integral = memory + dt * (state.pos - ref.pos)
        return jnp.clip(integral, -c.integral_limit, c.integral_limit)

    def _thrust_and_attitude(self, memory: Array, t: Array, state: State):
        """(c, ref, R, f, R_d): the controller in the state's dtype, the flat outputs at t,
        the attitude R (3, 3), the collective thrust f = F . R e_z () N and the desired
        attitude R_d (3, 3) (z axis along F, ZYX yaw of the reference)."""
        dtype = state.pos.dtype
        c = _astype(self, dtype)
        ref = _flat(c.reference, t, dtype)
        rot = quat_to_matrix(state.quat)
        force = c._thrust_vector(ref, state, memory.astype(dtype))
        return c, ref, rot, _dot3(force, rot[:, 2]), _attitude_from_force(force, ref.yaw)

    def _thrust_vector(self, ref: FlatOutput, state: State, integral: Array) -> Array:
        """F = m (acc_d + g e_z + sat(-kx e_x - kv e_v - ki I)), world frame, N; sat scales
        the feedback acceleration down to a norm of at most acc_limit."""
        p = self.params
        e_x = state.pos - ref.pos
        e_v = state.vel - ref.vel
        feedback = -self.kx * e_x - self.kv * e_v - self.ki * integral
        norm = _safe_norm(feedback)
        feedback = feedback * jnp.minimum(1.0, self.acc_limit / norm)
        return p.mass * (ref.acc + feedback + p.gravity * _e_z(norm.dtype))


@_pytree
@dataclasses.dataclass(frozen=True)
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

    def __call__(self, memory: Array, t: Array, state: State) -> Array:
        c, ref, rot, thrust, rot_d = self._thrust_and_attitude(memory, t, state)
        e_att = 2.0 * matrix_to_quat(_tmatmul(rot, rot_d))[:3]  # q^-1 (x) q_d, with qw >= 0
        j, omega = c.params.inertia, state.omega
        p_term = _rate_limited(c.kp_att * e_att, c.kd_att, c.rate_limit)
        torque = _matvec3(j, p_term - c.kd_att * omega) + cross(omega, _matvec3(j, omega))
        return c.mixer(thrust, torque, state.rotor_speed)


@_pytree
@dataclasses.dataclass(frozen=True)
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

    def __call__(self, memory: Array, t: Array, state: State) -> Array:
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


@_pytree
@dataclasses.dataclass(frozen=True)
class HoldMemory:
    """Memory of `SampleAndHold`: the inner policy's memory, the held command (R,) and the
    time of the next sample ()."""

    inner: Any
    command: Array
    next_time: Array


@_pytree
@dataclasses.dataclass(frozen=True)
class SampleAndHold(Policy, _Replace):
    """Run `policy` at a discrete rate: sample and hold its command every `period` seconds.

    At the start of each step whose midpoint reaches the next sample time, the inner
    policy's memory is advanced (with dt = period) and its command at the step start is
    held; every integrator stage until the next sample returns the held command. A period
    that is a whole number of rollout steps (for 500 Hz, dt = 2 ms, 1 ms, ...) samples
    exactly every period; another period samples at the step starts nearest the sample
    times (the right rate on average); a period shorter than dt samples once per step.

    Attributes:
      policy: the inner `Policy`.  period: () s.
    """

    policy: Any
    period: Array

    def init(self, state0: State, t0: Array) -> HoldMemory:
        dtype = state0.pos.dtype
        t0 = jnp.asarray(t0, dtype)
        inner = self.policy.init(state0, t0)
        command = jax.eval_shape(self.policy, inner, t0, state0)
        return HoldMemory(inner, jnp.zeros(command.shape, dtype), t0)

    def due(self, memory: HoldMemory, t: Array, dt: Array) -> Array:
        """Whether the step starting at t samples: its midpoint reaches the next sample time.
        The clock depends on t, dt and the period only, so in a batch every vehicle samples
        at the same steps (`batch_rollout` then samples all of them under one branch)."""
        return t + 0.5 * dt >= memory.next_time

    def sample(self, memory: HoldMemory, t: Array, state: State, dt: Array) -> HoldMemory:
        """The memory after a sample at t: the inner policy advanced and its command held."""
        period = jnp.asarray(self.period, memory.next_time.dtype)
        inner = self.policy.update(memory.inner, t, state, jnp.maximum(period, dt))
        command = jnp.asarray(self.policy(inner, t, state), memory.command.dtype)
        next_time = jnp.maximum(memory.next_time + period, t + dt)
        return HoldMemory(inner, command, next_time)

    def update(self, memory: HoldMemory, t: Array, state: State, dt: Array) -> HoldMemory:
        # A branch: in a batch the clock is shared, so the inner policy runs only at the
        # steps that sample (under a vmap over clocks it becomes a select).
        return jax.lax.cond(
            self.due(memory, t, dt),
            lambda m: self.sample(m, t, state, dt),
            lambda m: m,
            memory,
        )

    def __call__(self, memory: HoldMemory, t: Array, state: State) -> Array:
        return memory.command


# --------------------------------------------------------------------------- default gains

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


def _integral_limit(params: Params, ki: Array) -> Array:
    """Anti-windup bound: the integral may contribute at most 0.3 g of acceleration."""
    return 0.3 * params.gravity / jnp.maximum(jnp.max(ki), 1e-9)


def _reference(params: Params, reference: Any) -> Any:
    return _hold(params) if reference is None else reference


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


def sample_and_hold(policy: Policy, rate: float, dtype: Any = None) -> SampleAndHold:
    """`policy` run at `rate` Hz (> 0): a `SampleAndHold` with period 1 / rate."""
    if isinstance(rate, bool) or not isinstance(rate, (int, float)):
        raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
    return SampleAndHold(policy, jnp.asarray(1.0 / rate, dtype))


# --------------------------------------------------------------------------- linearisation


def _quat_exp(v: Array) -> Array:
    """Unit quaternion (scalar last) of the rotation vector v (3,); smooth at 0."""
    t2 = _dot3(v, v)
    small = t2 < 1e-12
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    s = jnp.where(small, 0.5 - t2 / 48.0, jnp.sin(0.5 * t) / t)
    c = jnp.where(small, 1.0 - t2 / 8.0, jnp.cos(0.5 * t))
    return jnp.concatenate([s * v, c[None]])


def _quat_log(q: Array) -> Array:
    """Rotation vector (3,) of a unit quaternion (the short way round); smooth at identity."""
    q = q * jnp.where(q[3] < 0, -1.0, 1.0)
    v, w = q[:3], q[3]
    n2 = _dot3(v, v)
    small = n2 < 1e-12
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)
    scale = jnp.where(
        small, 2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe**2)), 2.0 * jnp.arctan2(n, w) / n
    )
    return scale * v


def error_state(reference: State, state: State, *, rotors: bool = False) -> Array:
    """Error-state vector of `state` about `reference` (single vehicle).

    ``x = (pos - pos_r, vel - vel_r, theta, omega - omega_r[, rotor_speed - rotor_speed_r])``,
    with the attitude error theta (3,) the rotation vector of ``q_r^-1 (x) q`` (body frame of
    the reference, so ``q = q_r (x) exp(theta)``). Length 12, or 12 + R with rotors=True.
    """
    theta = _quat_log(quat_multiply(quat_conjugate(reference.quat), state.quat))
    parts = [state.pos - reference.pos, state.vel - reference.vel, theta]
    parts.append(state.omega - reference.omega)
    if rotors:
        parts.append(state.rotor_speed - reference.rotor_speed)
    return jnp.concatenate(parts)


def _perturb(reference: State, x: Array, rotors: bool) -> State:
    """The state whose `error_state` about reference is x."""
    rotor = reference.rotor_speed + x[12:] if rotors else reference.rotor_speed
    return State(
        pos=reference.pos + x[0:3],
        vel=reference.vel + x[3:6],
        quat=quat_multiply(reference.quat, _quat_exp(x[6:9])),
        omega=reference.omega + x[9:12],
        rotor_speed=rotor,
    )


def linearize(params: Params, state: State, command: Array) -> tuple[Array, Array]:
    """Jacobians of the error-state dynamics at (state, command), by `jax.jacfwd`.

    The error state is that of `error_state` about `state` (12 entries, plus the R rotor
    speeds when ``params.terms.motor_lag``); the input is the (R,) rotor speed command, rad/s.
    With x' = f(x, u) the error-state derivative (the chart about `state` held fixed),
    returns ``A = df/dx (n, n)`` and ``B = df/du (n, R)`` at x = 0. At a trim (an equilibrium
    such as `jaxquad.hover_state`), x' = A x + B (u - command) to first order. Jitted.
    """
    return _linearize(params, state, jnp.asarray(command, state.pos.dtype))


@jax.jit
def _linearize(params: Params, state: State, command: Array) -> tuple[Array, Array]:
    rotors = params.terms.motor_lag

    def f(x, u):
        s = _perturb(state, x, rotors)
        ds = dynamics(params, s, u)
        _, dx = jax.jvp(lambda s_: error_state(state, s_, rotors=rotors), (s,), (ds,))
        return dx

    n = 12 + (params.num_rotors if rotors else 0)
    x0 = jnp.zeros(n, state.pos.dtype)
    a = jax.jacfwd(f, argnums=0)(x0, command)
    b = jax.jacfwd(f, argnums=1)(x0, command)
    return a, b


def lqr(a: Any, b: Any, q: Any, r: Any) -> np.ndarray:
    """Continuous-time LQR gain K = R^-1 B^T P, u = -K x, with P the stabilising solution of
    A^T P + P A - P B R^-1 B^T P + Q = 0.

    Solved in float64 NumPy by the matrix sign function of the Hamiltonian
    H = [[A, -B R^-1 B^T], [-Q, -A^T]] (Newton iteration with determinant scaling; Roberts
    1971, Byers 1987): the stable invariant subspace [I; P] spans the null space of
    sign(H) + I. Not traceable (a constructor-time computation). Raises ValueError when it
    finds no stabilising solution ((A, B) not stabilisable, or H with eigenvalues on the
    imaginary axis).

    Args:
      a: (n, n), b: (n, m), q: (n, n) symmetric positive semi-definite, r: (m, m) positive
      definite.

    Returns:
      K: (m, n) float64.
    """
    a, b, q, r = (np.asarray(x, np.float64) for x in (a, b, q, r))
    n = a.shape[0]
    r_inv_bt = np.linalg.solve(r, b.T)
    h = np.block([[a, -b @ r_inv_bt], [-q, -a.T]])
    z = h
    for _ in range(100):
        sign, logdet = np.linalg.slogdet(z)
        if sign == 0 or not np.isfinite(logdet):
            raise ValueError("lqr: the Hamiltonian has eigenvalues on the imaginary axis")
        c = np.exp(logdet / (2 * n))
        z_next = 0.5 * (z / c + c * np.linalg.inv(z))
        done = np.linalg.norm(z_next - z, 1) <= 1e-13 * np.linalg.norm(z_next, 1)
        z = z_next
        if done:
            break
    w11, w12, w21, w22 = z[:n, :n], z[:n, n:], z[n:, :n], z[n:, n:]
    eye = np.eye(n)
    lhs = np.vstack([w12, w22 + eye])
    rhs = -np.vstack([w11 + eye, w21])
    p = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    p = 0.5 * (p + p.T)
    k = r_inv_bt @ p
    if not np.all(np.isfinite(k)) or np.max(np.linalg.eigvals(a - b @ k).real) >= 0:
        raise ValueError("lqr: no stabilising solution (is (A, B) stabilisable?)")
    return k


@_pytree
@dataclasses.dataclass(frozen=True)
class LQRHover(Policy, _Replace):
    """Linear-quadratic regulator about a hover trim: u = command0 - K error_state(trim, x).

    With rotor lag the error state includes the rotor speeds, so the gain accounts for the
    lag itself (the command is not lag-compensated further).

    Attributes:
      trim: the trim `State` (position, yaw, rotor speeds at hover).
      command0: (R,) trim rotor speed command, rad/s.
      gain: (R, n) LQR gain K (n = 12, or 12 + R with rotor lag; see `error_state`).
      w_min, w_max: () rotor speed bounds applied to the command, rad/s.
      rotors: static, whether the error state includes the rotor speeds.
    """

    trim: State
    command0: Array
    gain: Array
    w_min: Array
    w_max: Array
    rotors: bool = _static(False)

    def __call__(self, memory: Any, t: Array, state: State) -> Array:
        c = _astype(self, state.pos.dtype)
        x = error_state(c.trim, state, rotors=self.rotors)
        return jnp.clip(c.command0 - _matvec(c.gain, x), c.w_min, c.w_max)


def _default_weights(params: Params) -> tuple[np.ndarray, np.ndarray]:
    """Bryson's rule: 1 / (acceptable excursion)^2 per error-state entry and per input."""
    w_h = float(np.asarray(hover_speed(params)))
    scale = [0.1] * 3 + [0.5] * 3 + [0.2] * 3 + [1.0] * 3
    if params.terms.motor_lag:
        scale += [0.3 * w_h] * params.num_rotors
    q = np.diag(1.0 / np.square(scale))
    r = np.eye(params.num_rotors) / (0.2 * w_h) ** 2
    return q, r


def make_lqr_hover(
    params: Params,
    pos: Any = None,
    yaw: float = 0.0,
    *,
    q: Any = None,
    r: Any = None,
) -> LQRHover:
    """`LQRHover` about hover at `pos` (default origin) with heading `yaw`, for `params`.

    Linearises the vehicle's full model (`linearize`) at the trim and solves the LQR
    (`lqr`). Default weights by Bryson's rule (1 / acceptable excursion^2): 0.1 m, 0.5 m/s,
    0.2 rad, 1 rad/s (and 0.3 w_hover on the lagged rotor speeds), and 0.2 w_hover on each
    rotor command.
    """
    dtype = params.mass.dtype
    trim = hover_state(params)
    if pos is not None:
        trim = trim.replace(pos=jnp.asarray(pos, dtype))
    half = 0.5 * jnp.asarray(yaw, dtype)
    zero = jnp.zeros_like(half)
    trim = trim.replace(quat=jnp.stack([zero, zero, jnp.sin(half), jnp.cos(half)]))
    command0 = trim.rotor_speed
    a, b = linearize(params, trim, command0)
    q_default, r_default = _default_weights(params)
    k = lqr(a, b, q_default if q is None else q, r_default if r is None else r)
    mixer = make_mixer(params)
    return LQRHover(
        trim=trim,
        command0=command0,
        gain=jnp.asarray(k, dtype),
        w_min=jnp.sqrt(mixer.w2_min),
        w_max=jnp.sqrt(mixer.w2_max),
        rotors=params.terms.motor_lag,
    )


# --------------------------------------------------------------------------- registry


def _lqr_at(params: Params, reference: Any = None) -> LQRHover:
    """`make_lqr_hover` at the reference's position and heading at t = 0."""
    if reference is None:
        return make_lqr_hover(params)
    ref = reference(jnp.zeros((), params.mass.dtype))
    return make_lqr_hover(params, ref.pos, float(np.asarray(ref.yaw)))


CONTROLLERS: dict[str, Callable[[Params, Any], Policy]] = {
    "pd": make_pd_hover,
    "cascaded": make_cascaded,
    "se3": make_se3,
    "lqr": _lqr_at,
}


def make_controller(name: str, params: Params, reference: Any = None) -> Policy:
    """The controller `name` ("pd", "cascaded", "se3" or "lqr") for `params`, default gains.

    "pd" holds the reference's altitude and heading only; "lqr" stabilises hover at the
    reference's position and heading at t = 0; "cascaded" and "se3" track the reference.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(CONTROLLERS)})")
    return CONTROLLERS[name](params, reference)
