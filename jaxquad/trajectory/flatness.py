"""Inverse dynamics by differential flatness: from a reference trajectory to the attitude,
body rates, torques and rotor speeds that fly it (after Mellinger & Kumar 2011, with the
heading expressed as the ZYX yaw).

For one instant, `inverse_dynamics` maps the flat outputs (position and its derivatives, yaw)
to the state and inputs:

- thrust vector ``f = m (acc + g e_z)`` (plus the body drag, see below), total thrust
  ``T = |f|``, body z axis ``z_B = f / T``;
- heading: yaw is the ZYX yaw of `jaxquad.quat_to_euler`, so x_B lies in the vertical plane of the
  heading: ``y_C = (-sin yaw, cos yaw, 0)``, ``x_B = y_C x z_B / |y_C x z_B|``,
  ``y_B = z_B x x_B``, ``R = [x_B y_B z_B]`` (body -> world) = Rz(yaw) Ry(pitch) Rx(roll);
- body rates and angular acceleration from the time derivatives of R:
  ``hat(omega) = R^T dR/dt`` and ``hat(omega_dot) = skew(R^T d2R/dt2)``. R depends on acc and
  yaw only (and vel, with drag), so its first two derivatives follow exactly from jerk, snap,
  yaw_rate and yaw_acc; jaxquad takes them by forward-mode autodiff of R along the Taylor
  expansion of the flat outputs (the tests check them against the closed-form body rates
  ``p = -h.y_B, q = h.x_B`` with ``h = dz_B/dt``, and against d(omega)/dt);
- torque ``tau = J omega_dot + omega x J omega`` and rotor speeds from the allocation
  matrix, ``A w^2 = (T, tau)``; for more than four rotors the minimum-norm (pseudo-inverse)
  solution. A negative ``w^2`` (an infeasible manoeuvre) is clipped to 0 and flagged.

The force model terms: linear body drag is compensated exactly (the thrust vector then
depends on R, solved by fixed-point iteration); the rotors' gyroscopic torque is compensated
exactly (fixed-point iteration on the rotor speeds); rotor drag is not compensated (left to
feedback). With motor lag the command must lead the rotor speed:
``w_cmd = w + motor_tau dw/dt`` (`rotor_command`).

The snap of a rest-to-rest profile jumps at the start and end, so the angular acceleration
and the torques jump there too: a trajectory's torque at t = 0+ is non-zero while at t = 0-
(at rest) it is zero.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad._eager import one_program
from jaxquad._pytree import pytree_dataclass, static_field
from jaxquad.integrate import TABLEAUS
from jaxquad.multirotor.params import Params, Terms
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.rotors import allocation_matrix, body_wrench
from jaxquad.multirotor.state import State, _safe_sqrt, matrix_to_euler, matrix_to_quat
from jaxquad.trajectory.polynomial import FlatOutput, Trajectory, derivatives

__all__ = [
    "InverseDynamics",
    "inverse_dynamics",
    "rotor_command",
    "inverse_dynamics_at",
    "reference_states",
    "feedforward_commands",
    "feedforward_table",
    "FeedforwardTable",
    "FeedforwardPolicy",
]

Array = jax.Array

# Fixed-point iterations for the optional terms (each contracts by a factor of about
# |drag_x - drag_y| |v| / thrust, or rotor_inertia |omega| / (k_thrust arm w) for the
# gyroscopic torque).
_DRAG_ITERATIONS = 20
_GYRO_ITERATIONS = 10


@pytree_dataclass
class InverseDynamics:
    """State and inputs that realise a flat output (one instant; leaves may gain axes).

    Attributes:
      thrust: () total rotor thrust, N.
      z_body: (3,) body z axis in the world frame.
      rotation: (3, 3) body->world rotation matrix [x_B y_B z_B].
      quat: (4,) the same attitude, body->world, scalar last, qw >= 0.
      euler: (3,) roll, pitch, yaw (ZYX), rad.
      omega: (3,) body rates p, q, r, rad/s.
      omega_dot: (3,) angular acceleration, body frame, rad/s^2.
      torque: (3,) J omega_dot + omega x J omega, body frame, N m.
      rotor_speed: (R,) rotor speeds, rad/s (sqrt of the clipped squares).
      rotor_speed_sq: (R,) the allocation's w^2 before clipping, (rad/s)^2.
      clipped: () True where some w^2 < 0 was clipped to 0 (infeasible).
      saturated: () True where some rotor speed lies outside the vehicle's limits.
    """

    thrust: Array
    z_body: Array
    rotation: Array
    quat: Array
    euler: Array
    omega: Array
    omega_dot: Array
    torque: Array
    rotor_speed: Array
    rotor_speed_sq: Array
    clipped: Array
    saturated: Array


def _vee(m: Array) -> Array:
    """(3,) vector of the skew-symmetric part of a (3, 3) matrix."""
    return 0.5 * jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def _safe_norm(v: Array) -> Array:
    n2 = jnp.sum(v * v)
    return jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))


def body_frame(thrust_vector: Array, yaw: Array) -> tuple[Array, Array]:
    """(R, T): the body frame whose z axis is along the thrust vector and whose x axis lies in
    the vertical plane of heading `yaw`; T the vector's length."""
    thrust = _safe_norm(thrust_vector)
    z_b = thrust_vector / thrust
    # ZYX yaw: x_B stays in the vertical plane of the heading, i.e. orthogonal to
    # y_C = (-sin yaw, cos yaw, 0), so that R = Rz(yaw) Ry(pitch) Rx(roll) with this yaw.
    y_c = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), jnp.zeros_like(yaw)])
    x_b = jnp.cross(y_c, z_b)
    x_b = x_b / _safe_norm(x_b)
    y_b = jnp.cross(z_b, x_b)
    return jnp.stack([x_b, y_b, z_b], axis=1), thrust


def _attitude(params: Params, vel: Array, acc: Array, yaw: Array) -> tuple[Array, Array]:
    """(R, T) from the translational balance m acc = R (T e_z - D R^T vel) - m g e_z."""
    zeros = jnp.zeros_like(params.gravity)
    f_world = params.mass * (acc + jnp.stack([zeros, zeros, params.gravity]))
    if not params.terms.drag:
        return body_frame(f_world, yaw)
    # With D = diag(dx, dy, dz), d = (dx + dy) / 2, e = (dx - dy) / 2:
    #   R D R^T v = d v + (dz - d) z_B (z_B . v) + e (x_B (x_B . v) - y_B (y_B . v)),
    # so T z_B = f + d v + e (...) + (dz - d) (z_B . v) z_B: z_B is along f + d v + e (...)
    # and T = |f + d v + e (...)| + (dz - d) (z_B . v). Exact when dx = dy; the heading-
    # dependent e-term is found by fixed-point iteration (each step contracts by about
    # |dx - dy| |v| / T).
    dx, dy, dz = params.drag[0], params.drag[1], params.drag[2]
    d, e = 0.5 * (dx + dy), 0.5 * (dx - dy)
    base = f_world + d * vel

    def step(_, rot):
        x_b, y_b = rot[:, 0], rot[:, 1]
        return body_frame(base + e * (x_b * (x_b @ vel) - y_b * (y_b @ vel)), yaw)[0]

    rot = jax.lax.fori_loop(0, _DRAG_ITERATIONS, step, body_frame(base, yaw)[0])
    x_b, y_b, z_b = rot[:, 0], rot[:, 1], rot[:, 2]
    thrust = _safe_norm(base + e * (x_b * (x_b @ vel) - y_b * (y_b @ vel)))
    return rot, thrust + (dz - d) * (z_b @ vel)


def _rotor_squares(params: Params, wrench: Array, v_body: Array, omega: Array) -> Array:
    """w^2 (R,) with A w^2 = wrench ((4,): thrust, body torque), compensating the gyroscopic
    torque of the rotors (which depends on w) by fixed-point iteration."""
    a = allocation_matrix(params)
    # Minimum-norm solution A^T (A A^T)^-1: the pseudo-inverse for A of full row rank (any
    # vehicle that controls thrust and three torques), the inverse for four rotors.
    pinv = a.T @ jnp.linalg.inv(a @ a.T)
    w2 = pinv @ wrench
    if params.terms.gyroscopic:
        gyro_only = params.replace(terms=Terms(gyroscopic=True))

        def body(_, w2):
            w = _safe_sqrt(w2)
            _, torque = body_wrench(gyro_only, w, v_body, omega)
            extra = torque - a[1:] @ (w * w)
            return pinv @ (wrench - jnp.concatenate([jnp.zeros_like(extra[:1]), extra]))

        w2 = jax.lax.fori_loop(0, _GYRO_ITERATIONS, body, w2)
    return w2


@one_program  # from eager code one compile, not one per operation
def inverse_dynamics(params: Params, flat: FlatOutput) -> InverseDynamics:
    """Attitude, body rates, torques and rotor speeds that fly `flat` (one instant).

    Args:
      params: the vehicle (unbatched leaves).
      flat: the flat outputs at one instant (`Trajectory.__call__`).

    Returns:
      An `InverseDynamics`. Exact for the force model without rotor drag (rotor drag is not
      compensated); `rotor_speed` is the speed the rotors must have, not the command of a
      lagged motor (see `rotor_command`). Called from eager code, one compiled program.
    """
    dtype = flat.pos.dtype

    def frame_at(eps: Array) -> Array:
        # R along the Taylor expansion of the flat outputs: exact to second order in eps.
        vel = flat.vel + eps * (flat.acc + 0.5 * eps * (flat.jerk + eps / 3.0 * flat.snap))
        acc = flat.acc + eps * (flat.jerk + 0.5 * eps * flat.snap)
        yaw = flat.yaw + eps * (flat.yaw_rate + 0.5 * eps * flat.yaw_acc)
        return _attitude(params, vel, acc, yaw)[0]

    rot, thrust = _attitude(params, flat.vel, flat.acc, flat.yaw)
    _, d_rot, dd_rot = derivatives(frame_at, jnp.zeros((), dtype), 2)
    omega = _vee(rot.T @ d_rot)
    omega_dot = _vee(rot.T @ dd_rot)  # skew part of R^T R'' = hat(omega)^2 + hat(omega_dot)
    inertia = params.inertia
    torque = inertia @ omega_dot + jnp.cross(omega, inertia @ omega)
    v_body = rot.T @ flat.vel
    w2 = _rotor_squares(params, jnp.concatenate([thrust[None], torque]), v_body, omega)
    clipped = jnp.any(w2 < 0)
    w = _safe_sqrt(w2)
    if params.terms.saturation:
        saturated = jnp.any((w < params.rotor_speed_min) | (w > params.rotor_speed_max))
    else:
        saturated = jnp.zeros((), bool)
    return InverseDynamics(
        thrust=thrust,
        z_body=rot[:, 2],
        rotation=rot,
        quat=matrix_to_quat(rot),
        euler=matrix_to_euler(rot),
        omega=omega,
        omega_dot=omega_dot,
        torque=torque,
        rotor_speed=w,
        rotor_speed_sq=w2,
        clipped=clipped,
        saturated=saturated,
    )


def _speed(params: Params, trajectory: Trajectory, t: Array) -> Array:
    return inverse_dynamics(params, trajectory(t)).rotor_speed


def rotor_command(params: Params, trajectory: Trajectory, t: Any) -> Array:
    """Feed-forward rotor speed command (R,) at time t (s), rad/s.

    Instant rotors: the inverse-dynamics rotor speed w(t). With motor lag
    (dw/dt = (w_cmd - w) / motor_tau) the command leads it: ``w_cmd = w + motor_tau dw/dt``,
    so that a rotor started at w(0) follows w(t) exactly.
    """
    t = trajectory._time(t)
    if not params.terms.motor_lag:
        return _speed(params, trajectory, t)
    w, dw = jax.jvp(lambda tt: _speed(params, trajectory, tt), (t,), (jnp.ones_like(t),))
    return w + params.motor_tau.astype(w.dtype) * dw


def _stage_nodes() -> tuple[float, ...]:
    """The distinct stage times c (in steps) of jaxquad's integrators: (0, 0.5, 1)."""
    return tuple(sorted({float(c) for tableau in TABLEAUS.values() for c in tableau.c}))


@pytree_dataclass
class FeedforwardPolicy(Policy):
    """The open-loop policy ``f(t, state) = rotor_command(params, trajectory, t)``.

    The command does not depend on the state, so `update` evaluates it once per step, at the
    step's stage times t_k + c dt (c in `nodes`, by default those of jaxquad's integrators:
    0, 1/2, 1), in one vectorised call, and each stage picks its value: the same as
    evaluating it at every stage, for a quarter of the compile time. A stage at any other
    time gets NaN (the rollout then flags the vehicle with `jaxquad.is_finite`).

    The torque jumps where the trajectory's motion begins and ends (`Trajectory.span`), so
    each step is assigned to the piece (rest before, motion, rest after) that contains its
    midpoint, and its stages are evaluated in that piece: a stage at the end of a step, whose
    time may round to just past the end of the motion, never samples the far side of the
    jump. A pytree (params and trajectory are leaves), so new values do not recompile.
    """

    params: Params
    trajectory: Trajectory
    nodes: tuple[float, ...] = static_field(default_factory=_stage_nodes)

    def init(self, state0: Any, t0: Array) -> tuple[Array, Array, Array]:
        dtype = jnp.asarray(t0).dtype
        zeros = jnp.zeros((len(self.nodes), self.params.num_rotors), dtype)
        return jnp.asarray(t0), jnp.zeros((), dtype), zeros

    def update(self, memory: Any, t: Array, state: Any, dt: Array) -> tuple[Array, Array, Array]:
        begin, end = (x.astype(t.dtype) for x in self.trajectory.span)
        mid = t + 0.5 * dt
        times = t + dt * jnp.asarray(self.nodes, t.dtype)
        inside = jnp.clip(times, begin, end)
        before = jnp.minimum(times, mid)  # at rest: any time in the piece gives the same
        after = jnp.maximum(times, mid)
        times = jnp.where(mid < begin, before, jnp.where(mid > end, after, inside))
        commands = jax.vmap(lambda tt: rotor_command(self.params, self.trajectory, tt))(times)
        return t, dt, commands.astype(t.dtype)

    def __call__(self, memory: Any, t: Array, state: Any) -> Array:
        start, dt, commands = memory
        offset = jnp.abs(start + dt * jnp.asarray(self.nodes, t.dtype) - t)
        k = jnp.argmin(offset)
        ok = offset[k] <= 1e-6 * dt
        return jnp.where(ok, commands[k], jnp.nan).astype(t.dtype)


def inverse_dynamics_at(
    params: Params, trajectory: Trajectory, t: Any
) -> tuple[FlatOutput, InverseDynamics]:
    """The flat outputs and `inverse_dynamics` at times t ((N,), s); leaves gain a leading axis
    N. Jitted."""
    return _inverse_dynamics_at(params, trajectory, trajectory._time(jnp.asarray(t)))


@one_program  # from eager code one program, with jaxquad's compiler options
def _inverse_dynamics_at(
    params: Params, trajectory: Trajectory, t: Array
) -> tuple[FlatOutput, InverseDynamics]:
    def one(tt):
        flat = trajectory(tt)
        return flat, inverse_dynamics(params, flat)

    return jax.vmap(one)(t)


def reference_states(params: Params, trajectory: Trajectory, t: Any) -> State:
    """Reference `State`s at times t ((N,), s): the trajectory's position and velocity, the
    inverse-dynamics attitude and body rates, and the rotor speeds w(t) the rotors must have.
    Leaves carry a leading axis N. Jitted."""
    flat, inv = inverse_dynamics_at(params, trajectory, t)
    return State(flat.pos, flat.vel, inv.quat, inv.omega, inv.rotor_speed)


# Three-point Gauss-Legendre rule on [0, 1]: exact for polynomials of degree 5. Its nodes are
# inside the interval, so a jump at a step boundary is never sampled from the wrong side.
_GAUSS_NODES = (0.5 - math.sqrt(15.0) / 10.0, 0.5, 0.5 + math.sqrt(15.0) / 10.0)
_GAUSS_WEIGHTS = (5.0 / 18.0, 8.0 / 18.0, 5.0 / 18.0)
RULES = ("moments", "mean", "start")


@pytree_dataclass
class FeedforwardTable:
    """A trajectory sampled for open-loop flight with zero-order-hold commands.

    Attributes:
      t: (N,) sample times t_k = t0 + k dt, s.
      flat: `FlatOutput` at t (leaves (N, ...)).
      inverse: `InverseDynamics` at t (leaves (N, ...)).
      commands: (N, R) rotor speed commands, row k held over [t_k, t_k + dt), rad/s.
    """

    t: Array
    flat: FlatOutput
    inverse: InverseDynamics
    commands: Array

    def states(self) -> State:
        """Reference `State`s at t (leaves (N, ...)); rotor speeds are those the rotors must
        have (`inverse.rotor_speed`), not the commands."""
        inv = self.inverse
        return State(self.flat.pos, self.flat.vel, inv.quat, inv.omega, inv.rotor_speed)


def feedforward_table(
    params: Params,
    trajectory: Trajectory,
    dt: float,
    rows: int,
    *,
    t0: float = 0.0,
    rule: str = "moments",
) -> FeedforwardTable:
    """Reference states and zero-order-hold rotor speed commands that fly `trajectory` open
    loop, at the `rows` times t_k = t0 + k dt (one jitted evaluation).

    Row k of the commands holds over [t_k, t_k + dt), as in `jaxquad.rollout` and a control
    CSV. Instant rotors: forces and torques are linear in u = w^2, so the rows are built from
    u(t) = w(t)^2 of the inverse dynamics over each step (3-point Gauss-Legendre quadrature,
    whose nodes lie inside the step, so the jump in torque at the start and end of a
    rest-to-rest profile is never sampled from the wrong side). `rule`:

    - ``"moments"`` (default): u_k = mean_k + (m_{k-1} - m_k) / dt^2, with mean_k the mean of u
      over step k and m_k = integral over step k of (t - t_k - dt/2) u(t) dt its first moment.
      The mean gives each step the reference's thrust and torque impulse; what is left of a
      step's input is a dipole m_k, which acts like impulses -m_k/dt in step k and +m_k/dt
      in step k+1, and the second term cancels those. Open-loop error O(dt^3).
    - ``"mean"``: u_k = mean_k. Open-loop error O(dt^2).
    - ``"start"``: w(t_k), the speed at the step's start: it delays the inputs by dt/2, an
      O(dt) error (shown for comparison).

    Motor lag: only ``"moments"``, which then is the exact discretisation of the lag at the
    step ends: the constant command that takes a rotor from w(t_k) to w(t_k+1) over the step,
    ``(w(t_k+1) - a w(t_k)) / (1 - a)``, ``a = exp(-dt / motor_tau)``; it tends to
    ``w + motor_tau dw/dt`` as dt -> 0. Open-loop error O(dt^2).

    To replay the commands, start from ``table.states()`` at row 0 (with instant rotors the
    rotor speeds there do not matter).
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {', '.join(RULES)}, got {rule!r}")
    if params.terms.motor_lag and rule != "moments":
        raise ValueError("with motor lag the commands use the lag's exact discretisation only")
    dtype = jnp.result_type(*jax.tree.leaves(trajectory), float)
    return _feedforward_table(
        params,
        trajectory,
        jnp.asarray(dt, dtype),
        jnp.asarray(t0, dtype),
        rows=int(rows),
        rule=rule,
    )


def feedforward_commands(
    params: Params,
    trajectory: Trajectory,
    dt: float,
    rows: int,
    *,
    t0: float = 0.0,
    rule: str = "moments",
) -> Array:
    """(rows, R) zero-order-hold rotor speed commands: `feedforward_table`'s ``commands``."""
    return feedforward_table(params, trajectory, dt, rows, t0=t0, rule=rule).commands


@one_program(static_argnames=("rows", "rule"))  # (as _inverse_dynamics_at)
def _feedforward_table(
    params: Params, trajectory: Trajectory, dt: Array, t0: Array, *, rows: int, rule: str
) -> FeedforwardTable:
    def one(tt):
        flat = trajectory(tt)
        return flat, inverse_dynamics(params, flat)

    # One vmapped evaluation at the grid (rows + 1 times) and, for the quadrature, the nodes.
    grid = t0 + dt * jnp.arange(rows + 1, dtype=dt.dtype)
    quadrature = not params.terms.motor_lag and rule != "start"
    nodes = jnp.asarray(_GAUSS_NODES, dt.dtype)
    times = grid
    if quadrature:
        times = jnp.concatenate([grid, (grid[:-1, None] + dt * nodes[None, :]).reshape(-1)])
    flat, inv = jax.vmap(one)(times)
    w = inv.rotor_speed
    if params.terms.motor_lag:
        a = jnp.exp(-dt / params.motor_tau.astype(dt.dtype))
        commands = (w[1 : rows + 1] - a * w[:rows]) / (1.0 - a)
    elif rule == "start":
        commands = w[:rows]
    else:
        u = (w[rows + 1 :] ** 2).reshape(rows, nodes.size, -1)
        weights = jnp.asarray(_GAUSS_WEIGHTS, dt.dtype)
        mean = jnp.einsum("j,kjr->kr", weights, u)
        if rule == "moments":
            moment = dt * dt * jnp.einsum("j,kjr->kr", weights * (nodes - 0.5), u)
            before = jnp.concatenate([jnp.zeros_like(moment[:1]), moment[:-1]])
            mean = mean + (before - moment) / (dt * dt)
        commands = _safe_sqrt(mean)
    head = functools.partial(jax.tree.map, lambda x: x[:rows])
    return FeedforwardTable(grid[:rows], head(flat), head(inv), commands)
