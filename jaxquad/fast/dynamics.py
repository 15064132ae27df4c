"""The physics composed for speed: the same stages as `jaxquad.multirotor.dynamics` with
optimization barriers around the values several parts of a stage share, and the plain and
packed Runge-Kutta steps built on them."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad.fast.components import split_components, splitting_components, unstack
from jaxquad.fast.trig import vector_trig
from jaxquad.integrate.rk import Tableau, finish_step, rk_step
from jaxquad.multirotor.dynamics import (
    air_velocity,
    body_velocity,
    dynamics_with,
    heights,
    state_derivative,
)
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.rotors import aerodynamic_terms, effective_rotor_speed, wrench_parts
from jaxquad.multirotor.state import EulerState, State

Array = jax.Array
CommandFn = Callable[[Array, Any], Array]

_keep = jax.lax.optimization_barrier


def fast_dynamics(
    params: Params,
    inv_inertia: Array,
    state: State | EulerState,
    command: Array,
    air: Array | None = None,
) -> State | EulerState:
    """`jaxquad.dynamics.dynamics_with`, composed from the same stages with optimization
    barriers around the values that several components of the derivative share (with drag:
    the body velocity and the wrench). XLA:CPU removes the barriers before it fuses; its
    simplification passes, which run first, then keep a shared value one value instead of
    rewriting it into each use (fewer multiplies and adds: benchmarks/RESULTS.md). Thrust
    alone needs none: XLA computes the three entries of R[:, 2] and the thrust where they
    are used."""
    if not aerodynamic_terms(params):
        return dynamics_with(params, inv_inertia, state, command, air)
    w = effective_rotor_speed(params, state.rotor_speed, command)
    v_body = _keep(body_velocity(state, air_velocity(state, air)))
    thrust, force, torque = wrench_parts(params, w, v_body, state.omega, heights(params, state))
    fx, fy, fz = unstack(force)
    force, torque = _keep((jnp.stack([fx, fy, fz + thrust]), torque))  # thrust joins F_B
    return state_derivative(params, inv_inertia, state, command, (None, force, torque))


def stage_derivative(
    params: Params, inv_inertia: Array, stage: Any, command: Array, air: Any, fast: bool
) -> Any:
    """The derivative at one stage as one jitted function, traced once for the stages of a
    step (they share their shapes) and inlined by XLA: the same kernels and values, with a
    quarter of the tracing and less lowering for RK4 (benchmarks/RESULTS.md)."""
    return stage_derivative_jit(
        params, inv_inertia, stage, command, air, fast, splitting_components()
    )


@functools.partial(jax.jit, static_argnums=(5, 6))
def stage_derivative_jit(params, inv_inertia, stage, command, air, fast, split):
    # `split` keys the trace: code traced within `split_components` differs.
    fn = fast_dynamics if fast else dynamics_with
    if isinstance(stage, EulerState) and stage.pos.dtype == jnp.float32:
        fn = vector_trig(fn)  # XLA:CPU computes jnp.sin and jnp.cos one vehicle at a time
    with split_components() if split else contextlib.nullcontext():
        return fn(params, inv_inertia, stage, command, air)


def no_air(t: Any, stage: Any) -> None:
    """The air velocity in calm air (None: drag acts on the vehicle's own velocity)."""
    return None


def plain_step(
    params: Params,
    inv_inertia: Array,
    state: State | EulerState,
    command_fn: CommandFn,
    t: Array,
    dt: Array,
    method: Tableau,
    air_fn: Callable[[Array, Any], Any] = no_air,
    rolled: bool = False,
) -> State | EulerState:
    """One step of the state pytree (one vehicle, or a block in the component-first layout);
    air_fn(t, stage): the air velocity at a stage (`jaxquad.wind`); rolled: the RK stages as
    one scan (`jaxquad.integrate.rk.rk_step`)."""

    def field(tt, stage):
        command = command_fn(tt, stage)
        air = air_fn(tt, stage)
        return stage_derivative(params, inv_inertia, stage, command, air, False), command

    new, command = rk_step(field, state, t, dt, method, rolled=rolled)
    return finish_step(params, new, command)


def pack(state: Any) -> Array:
    """Component-first state (leaves (c_i, N)) -> one (sum c_i, N) array."""
    return jnp.concatenate(jax.tree.leaves(state), axis=0)


def unpack(x: Array, like: Any) -> Any:
    """Inverse of `pack`: rows of x back into a pytree shaped like `like`."""
    leaves, treedef = jax.tree.flatten(like)
    if splitting_components():
        return jax.tree.unflatten(treedef, jax.lax.split(x, [leaf.shape[0] for leaf in leaves]))
    out, start = [], 0
    for leaf in leaves:
        out.append(x[start : start + leaf.shape[0]])
        start += leaf.shape[0]
    return jax.tree.unflatten(treedef, out)


def packable(state: Any) -> bool:
    """Whether every leaf is (c_i, N) with one N and one dtype (then `pack` applies)."""
    leaves = jax.tree.leaves(state)
    return all(x.ndim == 2 for x in leaves) and (len({(x.shape[1], x.dtype) for x in leaves}) == 1)


def packed_step(
    params: Params,
    inv_inertia: Array,
    x: Array,
    like: Any,
    command_fn: CommandFn,
    t: Array,
    dt: Array,
    method: Tableau,
    per_stage: bool,
    air_fn: Callable[[Array, Any], Any] = no_air,
    rolled: bool = False,
) -> Array:
    """`plain_step` on a packed component-first state x ((components, N)), for batches: the
    same arithmetic in the same order, with each stage's state, command and derivative one
    array behind a barrier, updated in one kernel. (XLA:CPU still fuses the stage state's
    x + a dt k into each kernel that reads its rows: benchmarks/RESULTS.md.) per_stage:
    whether command_fn computes the command at each stage (a policy; an array command is one
    value per step); rolled: the stages as one scan (`jaxquad.integrate.rk.rk_step`)."""

    def field(tt, xi):
        stage = unpack(xi, like)
        command = command_fn(tt, stage)
        if per_stage:
            command = _keep(command)
        air = air_fn(tt, stage)
        if air is not None:  # computed once per stage, not in every kernel that reads it
            air = _keep(air)
        return pack(stage_derivative(params, inv_inertia, stage, command, air, True)), command

    new, command = rk_step(field, x, t, dt, method, between=_keep, rolled=rolled)
    return pack(finish_step(params, unpack(new, like), command))
