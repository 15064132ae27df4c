"""Linearisation about a trim and the LQR hover controller built on it."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._eager import one_program
from jaxquad._pytree import pytree_dataclass, static_field
from jaxquad.control.common import _astype, _dot3, _matvec, _Replace
from jaxquad.control.mixer import make_mixer
from jaxquad.multirotor.dynamics import dynamics, hover_state
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.rotors import hover_speed
from jaxquad.multirotor.state import (
    EulerState,
    State,
    attitude_quat,
    quat_conjugate,
    quat_multiply,
)

Array = jax.Array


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


def error_state(reference: State, state: State | EulerState, *, rotors: bool = False) -> Array:
    """Error-state vector of `state` about `reference` (single vehicle).

    ``x = (pos - pos_r, vel - vel_r, theta, omega - omega_r[, rotor_speed - rotor_speed_r])``,
    with the attitude error theta (3,) the rotation vector of ``q_r^-1 (x) q`` (body frame of
    the reference, so ``q = q_r (x) exp(theta)``). Length 12, or 12 + R with rotors=True.
    """
    theta = _quat_log(quat_multiply(quat_conjugate(reference.quat), attitude_quat(state)))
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


@one_program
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
      a: (n, n) state matrix.
      b: (n, m) input matrix.
      q: (n, n) state weight, symmetric positive semi-definite.
      r: (m, m) input weight, positive definite.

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


@pytree_dataclass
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
    rotors: bool = static_field(False)

    def __call__(self, memory: Any, t: Array, state: State | EulerState) -> Array:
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
