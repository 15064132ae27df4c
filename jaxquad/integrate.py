"""Fixed-step integration: explicit Runge-Kutta steps and rollouts over `lax.scan`.

An integrator is a Butcher tableau; one stepper serves them all. After each step the
quaternion is renormalised and, for instant rotors, the rotor speeds are set to the saturated
command that acted at the end of the step.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.dynamics import dynamics_with, inverse_inertia
from jaxquad.params import Params, leaf_ndims
from jaxquad.policy import Policy, as_policy
from jaxquad.rotors import saturate
from jaxquad.state import EulerState, State, normalize_quat

__all__ = ["Tableau", "TABLEAUS", "step", "rollout", "batch_rollout", "is_finite", "params_axes"]

Array = jax.Array
CommandFn = Callable[[Array, Any], Array]


@dataclasses.dataclass(frozen=True)
class Tableau:
    """Butcher tableau of an explicit Runge-Kutta method (lower-triangular `a`)."""

    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[float, ...]


TABLEAUS: dict[str, Tableau] = {
    "euler": Tableau(a=((),), b=(1.0,), c=(0.0,)),
    "rk4": Tableau(
        a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
        b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
        c=(0.0, 0.5, 0.5, 1.0),
    ),
}


def _tableau(method: str) -> Tableau:
    try:
        return TABLEAUS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r} (choose from {', '.join(TABLEAUS)})") from None


def _axpy(state: Any, dt: Array, terms: list[tuple[float, Any]]) -> Any:
    """state + dt * sum(coef * deriv) over a pytree."""
    out = state
    for coef, deriv in terms:
        if coef != 0.0:
            out = jax.tree.map(lambda x, d, c=coef: x + (c * dt) * d, out, deriv)
    return out


def _rk_step(
    params: Params,
    inv_inertia: Array,
    state: State | EulerState,
    command_fn: CommandFn,
    t: Array,
    dt: Array,
    tableau: Tableau,
) -> State | EulerState:
    derivs: list[Any] = []
    command = None
    for i, c_i in enumerate(tableau.c):
        stage = _axpy(state, dt, list(zip(tableau.a[i], derivs, strict=False)))
        command = command_fn(t + c_i * dt, stage)
        derivs.append(dynamics_with(params, inv_inertia, stage, command))
    new = _axpy(state, dt, list(zip(tableau.b, derivs, strict=True)))
    if isinstance(new, State):
        new = new.replace(quat=normalize_quat(new.quat))
    if not params.terms.motor_lag:
        # Instant rotors: the state's rotor speeds are the (last) saturated command.
        new = new.replace(rotor_speed=saturate(params, command).astype(new.rotor_speed.dtype))
    return new


def step(
    params: Params,
    state: State | EulerState,
    command: Array | Policy | Callable[[Array, Any], Array],
    dt: float | Array,
    *,
    method: str = "rk4",
    t: float | Array = 0.0,
) -> State | EulerState:
    """Advance one vehicle by one step of length dt.

    Args:
      params: the vehicle.
      state: `State` or `EulerState`.
      command: (R,) rotor speed commands held over the step, or a memoryless function
        ``f(t, state) -> (R,)`` evaluated at every stage.
      dt: step length, s.
      method: "rk4" or "euler".
      t: time at the start of the step (for a function command).
    """
    tableau = _tableau(method)
    dtype = state.pos.dtype
    dt = jnp.asarray(dt, dtype)
    t = jnp.asarray(t, dtype)
    if isinstance(command, Policy):
        memory = command.update(command.init(state, t), t, state, dt)

        def fn(tt, s):
            return command(memory, tt, s)
    elif callable(command):
        fn = command
    else:
        held = jnp.asarray(command, dtype)

        def fn(tt, s):
            return held

    return _rk_step(params, inverse_inertia(params), state, fn, t, dt, tableau)


def _save_every(save: str | int, steps: int) -> int:
    if save == "all":
        return 1
    if save == "final":
        return steps
    if isinstance(save, (int, np.integer)) and not isinstance(save, bool) and save >= 1:
        if steps % int(save) != 0:
            raise ValueError(f"save={save}: the number of steps ({steps}) must be a multiple")
        return int(save)
    raise ValueError(f"save must be 'all', 'final' or a positive integer, got {save!r}")


@functools.partial(jax.jit, static_argnames=("method", "save", "steps"))
def _rollout(
    params: Params,
    state0: State | EulerState,
    commands: Array | None,
    policy: Policy | None,
    dt: Array,
    t0: Array,
    *,
    method: str,
    save: str | int,
    steps: int,
) -> State | EulerState:
    tableau = _tableau(method)
    every = _save_every(save, steps)
    inv_inertia = inverse_inertia(params)
    dtype = state0.pos.dtype
    dt = jnp.asarray(dt, dtype)
    t0 = jnp.asarray(t0, dtype)

    if policy is not None:
        memory0 = policy.init(state0, t0)
        carry0 = (state0, memory0)

        def one(carry, k):
            state, memory = carry
            t = t0 + k.astype(dtype) * dt
            memory = policy.update(memory, t, state, dt)
            state = _rk_step(
                params, inv_inertia, state, lambda tt, s: policy(memory, tt, s), t, dt, tableau
            )
            return (state, memory), None

        xs = jnp.arange(steps)
    else:
        carry0 = (state0, ())
        commands = jnp.asarray(commands, dtype)

        def one(carry, inputs):
            state, memory = carry
            k, command = inputs
            t = t0 + k.astype(dtype) * dt
            state = _rk_step(params, inv_inertia, state, lambda tt, s: command, t, dt, tableau)
            return (state, memory), None

        xs = (jnp.arange(steps), commands)

    def block(carry, xs_block):
        carry, _ = jax.lax.scan(one, carry, xs_block)
        return carry, carry[0]

    blocks = jax.tree.map(lambda x: x.reshape((steps // every, every) + x.shape[1:]), xs)
    (final, _), saved = jax.lax.scan(block, carry0, blocks)
    if save == "final":
        return final
    return jax.tree.map(lambda x0, xs_: jnp.concatenate([x0[None], xs_]), state0, saved)


def rollout(
    params: Params,
    state0: State | EulerState,
    commands: Array | Policy | Callable[[Array, Any], Array],
    dt: float | Array,
    *,
    method: str = "rk4",
    save: str | int = "all",
    steps: int | None = None,
    t0: float | Array = 0.0,
) -> State | EulerState:
    """Integrate one vehicle over a sequence of steps (jitted, `lax.scan`).

    Args:
      params: the vehicle.
      state0: initial `State` (or `EulerState`).
      commands: (T, R) rotor speed commands, row k held over step k (zero-order hold); or a
        policy, ``f(t, state) -> (R,)`` or a `Policy` with memory, evaluated at every stage.
      dt: step length, s.
      method: "rk4" or "euler".
      save: "all" (T+1 states, leaves gain a leading time axis), "final" (the last state), or
        an integer k (every k-th state from the first, T/k + 1 states; T a multiple of k).
      steps: number of steps T; required for a policy, taken from `commands` otherwise.
      t0: time of `state0`, s.

    Returns:
      The saved states. A vehicle whose state becomes non-finite keeps integrating to NaN;
      `is_finite` flags it.
    """
    if isinstance(commands, Policy) or callable(commands):
        if steps is None:
            raise ValueError("rollout with a policy needs steps=T")
        policy, cmd = as_policy(commands), None
    else:
        cmd = commands
        n = jnp.shape(commands)[0]
        if steps is not None and steps != n:
            raise ValueError(f"steps={steps} but commands has {n} rows")
        steps, policy = n, None
    _save_every(save, steps)
    return _rollout(params, state0, cmd, policy, dt, t0, method=method, save=save, steps=steps)


def params_axes(params: Params) -> Params:
    """vmap `in_axes` for `params`: 0 for leaves with a leading batch axis, None otherwise."""
    ndims = leaf_ndims()
    axes = {name: (0 if getattr(params, name).ndim > nd else None) for name, nd in ndims.items()}
    return Params(**axes, terms=params.terms)


def batch_rollout(
    params: Params,
    state0: State | EulerState,
    commands: Array | Policy | Callable[[Array, Any], Array],
    dt: float | Array,
    *,
    method: str = "rk4",
    save: str | int = "all",
    steps: int | None = None,
    t0: float | Array = 0.0,
) -> State | EulerState:
    """`rollout` for N vehicles at once.

    Leaves of `state0` carry a leading batch axis N, and so do `commands` ((N, T, R)) when
    they are an array; a policy is shared by all vehicles. Leaves of `params` may carry the
    batch axis (one parameter set per vehicle) or not (shared). Results equal
    ``jax.vmap(rollout)`` and carry the batch axis first (then time, for saved states).
    """
    if isinstance(commands, Policy) or callable(commands):
        if steps is None:
            raise ValueError("batch_rollout with a policy needs steps=T")
        policy = as_policy(commands)

        def one(p, s):
            return rollout(p, s, policy, dt, method=method, save=save, steps=steps, t0=t0)

        return jax.vmap(one, in_axes=(params_axes(params), 0))(params, state0)

    def one_cmd(p, s, c):
        return rollout(p, s, c, dt, method=method, save=save, t0=t0)

    return jax.vmap(one_cmd, in_axes=(params_axes(params), 0, 0))(params, state0, commands)


def is_finite(state: State | EulerState) -> Array:
    """True where every state component is finite, reducing the trailing per-vehicle axes.

    For a batch of final states (leaves (N, ...)) the result is (N,); for saved trajectories
    ((N, T+1, ...)) it is (N, T+1). A vehicle that diverged is False there and stays so.
    """
    leaves = jax.tree.leaves(state)
    ok = None
    for leaf in leaves:
        # Every leaf's last axis is its component axis.
        leaf_ok = jnp.all(jnp.isfinite(leaf), axis=-1)
        ok = leaf_ok if ok is None else ok & leaf_ok
    return ok
