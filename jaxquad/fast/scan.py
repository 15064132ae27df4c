"""The step loop: `lax.scan` over the steps of one rollout, saving every k-th state, and the
block sizes of the forward pass."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad import _xla_flags
from jaxquad.fast.derivative import differentiated_by_split, per_rotor, widen
from jaxquad.fast.dynamics import no_air, pack, packable, packed_step, plain_step, unpack
from jaxquad.integrate.rk import _same, tableau
from jaxquad.multirotor.dynamics import (
    inverse_inertia,
)
from jaxquad.multirotor.params import Params, leaf_ndims
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.state import EulerState, State

Array = jax.Array


def save_every(save: str | int, steps: int) -> int:
    """The step interval of saved states for `save` ("all", "final" or an integer)."""
    if save == "all":
        return 1
    if save == "final":
        return steps
    if isinstance(save, (int, np.integer)) and not isinstance(save, bool) and save >= 1:
        if steps % int(save) != 0:
            raise ValueError(f"save={save}: the number of steps ({steps}) must be a multiple")
        return int(save)
    raise ValueError(f"save must be 'all', 'final' or a positive integer, got {save!r}")


def params_axes(params: Params) -> Params:
    """vmap `in_axes` for `params`: 0 for leaves with a leading batch axis, None otherwise."""
    ndims = leaf_ndims()
    axes = {name: (0 if getattr(params, name).ndim > nd else None) for name, nd in ndims.items()}
    return Params(**axes, terms=params.terms)


def scan_rollout(
    params: Params,
    state0: State | EulerState,
    commands: Array | None,
    policy: Policy | None,
    dt: Array,
    t0: Array,
    wind: Any = None,
    *,
    method: str,
    save: str | int,
    steps: int,
    memory: bool = False,
    derivative: str = "recompute",
    packed: bool = False,
    vehicles: int | None = None,
) -> Any:
    """The rollout's scan. wind: a `jaxquad.wind` model or None (calm air); its memory is
    carried beside the policy's. vehicles: the batch width when every leaf carries the
    vehicles on its last axis (`block_rollout`; None for one vehicle)."""
    method_ = tableau(method)
    every = save_every(save, steps)
    inv_inertia = inverse_inertia(params)
    dtype = state0.pos.dtype
    dt = jnp.asarray(dt, dtype)
    t0 = jnp.asarray(t0, dtype)

    if packed and packable(state0):
        like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state0)
        to_carry, from_carry = pack, lambda x: unpack(x, like)

        def advance(params, inv_inertia, state, fn, t, dt, air_fn, rolled=False):
            # (forward only: derivatives take the plain step and its `rolled`)
            per_stage = policy is not None  # an array command is the same at every stage
            scan_stages = per_stage and ROLLED_CLOSED_LOOPS
            return packed_step(
                params, inv_inertia, state, like, fn, t, dt, method_, per_stage, air_fn, scan_stages
            )
    else:
        to_carry = from_carry = _same

        def advance(params, inv_inertia, state, fn, t, dt, air_fn, rolled=False):
            return plain_step(params, inv_inertia, state, fn, t, dt, method_, air_fn, rolled)

    # Derivatives of a step whose stages share nothing (a policy's command, a wrench of the
    # state) trace the stage once, its stages a scan: the crazyflie's gradient compiles a
    # third faster at the same speed. A wrench of the command alone stays unrolled, where
    # XLA computes it once for the four stages (benchmarks/RESULTS.md).
    rolled = policy is not None or wrench_depends_on_state(params)

    def advance_derivative(params, inv_inertia, state, fn, t, dt, air_fn):
        # Every parameter as wide as the block: the derivative of a step with respect to a
        # shared parameter then sums over the vehicles once, where each use of a (..., 1)
        # parameter would transpose to a sum of its own.
        if vehicles is not None:
            params, inv_inertia = jax.tree.map(lambda x: widen(x, vehicles), (params, inv_inertia))
            params = per_rotor(params)
        return advance(params, inv_inertia, state, fn, t, dt, air_fn, rolled)

    def through_air(advance):
        # The wind's memory is read at every stage and advanced after the step.
        def advance_in(params, inv_inertia, wind, state, wind_memory, fn, k, t, dt):
            if wind is None:
                return advance(params, inv_inertia, state, fn, t, dt, no_air), wind_memory

            def air_fn(tt, stage):
                return wind(wind_memory, tt, stage.pos)

            new = advance(params, inv_inertia, state, fn, t, dt, air_fn)
            return new, wind.update(wind_memory, k, t, dt)

        return advance_in

    if wind is not None:
        wind = wind.prepare(t0, dt, steps)
    wind_memory0 = () if wind is None else wind.init(t0)

    # Every value a step uses is an argument (see `differentiated_by_split`).
    if policy is not None:
        memory0 = policy.init(state0, t0)
        carry0 = (to_carry(state0), memory0, wind_memory0)

        def step_with(advance):
            advance_in = through_air(advance)

            def step_of(params, inv_inertia, policy, wind, dt, t0, carry, k):
                state, memory, air_memory = carry
                t = t0 + k.astype(dtype) * dt
                memory = policy.update(memory, t, from_carry(state), dt)
                fn = lambda tt, s: policy(memory, tt, s)  # noqa: E731
                state, air_memory = advance_in(
                    params, inv_inertia, wind, state, air_memory, fn, k, t, dt
                )
                return state, memory, air_memory

            return step_of

        xs = jnp.arange(steps)
    else:
        carry0 = (to_carry(state0), (), wind_memory0)
        commands = jnp.asarray(commands, dtype)

        def step_with(advance):
            advance_in = through_air(advance)

            def step_of(params, inv_inertia, policy, wind, dt, t0, carry, inputs):
                state, memory, air_memory = carry
                k, command = inputs
                t = t0 + k.astype(dtype) * dt
                fn = lambda tt, s: command  # noqa: E731
                state, air_memory = advance_in(
                    params, inv_inertia, wind, state, air_memory, fn, k, t, dt
                )
                return state, memory, air_memory

            return step_of

        xs = (jnp.arange(steps), commands)

    step_of = step_with(advance)
    if derivative == "direct":
        step = step_of
    else:
        step = differentiated_by_split(step_of, step_with(advance_derivative))
    # Reverse mode stores the state of each step and recomputes the step's intermediate
    # values (far fewer stored arrays, and the recomputation is cheap beside the transpose).
    one_step = jax.checkpoint(step)

    def one(carry, inputs):
        return one_step(params, inv_inertia, policy, wind, dt, t0, carry, inputs), None

    def block(carry, xs_block):
        carry, _ = jax.lax.scan(one, carry, xs_block)
        return carry, from_carry(carry[0])

    blocks = jax.tree.map(lambda x: x.reshape((steps // every, every) + x.shape[1:]), xs)
    (final, memory_final, _), saved = jax.lax.scan(block, carry0, blocks)
    final = from_carry(final)
    if save == "final":
        out = final
    else:
        out = jax.tree.map(lambda x0, xs_: jnp.concatenate([x0[None], xs_]), state0, saved)
    return (out, memory_final) if memory else out


scan_rollout_jit = jax.jit(
    scan_rollout, static_argnames=("method", "save", "steps", "memory", "derivative")
)


def wrench_depends_on_state(params: Params) -> bool:
    """Whether the body wrench depends on the state (lagged rotor speeds, drag, gyroscopic
    torque, ground effect) and not on the command alone."""
    terms = params.terms
    return (
        terms.motor_lag or terms.drag or terms.rotor_drag or terms.gyroscopic or terms.ground_effect
    )


# Closed loops run RK4's stages as one scan, the stage traced and compiled once: a policy
# evaluated at every stage compiles in 0.4-0.6x the time at the same speed, a held one in
# 0.7-0.85x at 0.93-1.0x (benchmarks/RESULTS.md). Open loops stay unrolled (the scan ran
# them 0.8-0.95x as fast).
ROLLED_CLOSED_LOOPS = True

# Forward blocks: with each block's step loop one kernel (`XLA_FLAGS`), small blocks that
# stay in L1 win; without, each kernel's dispatch costs the same for any block and larger
# blocks win (benchmarks/RESULTS.md).
DEFAULT_CHUNK = 256
SMALL_LOOP_CHUNK = 64
# A policy whose memory every vehicle shares (a sample-and-hold clock) branches on it once
# per block and step: blocks of 128 share that work between twice the vehicles (held
# controllers 1.1-1.3x; unheld ones and open loops 0.9-1.05x, so they keep 64).
SHARED_MEMORY_CHUNK = 128
LANES = 16  # float32 lanes of a 512-bit vector


def forward_chunk(chunk: int | str | None, shared_memory: bool = False) -> int | None:
    """The forward block size that `chunk` ("auto", an integer or None) comes to; for
    "auto", `shared_memory`: the policy keeps memory that every vehicle shares."""
    if chunk != "auto":
        if chunk is not None and (
            isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1
        ):
            raise ValueError(f"chunk must be a positive integer, None or 'auto', got {chunk!r}")
        return None if chunk is None else int(chunk)
    if not _xla_flags.small_loops():
        return DEFAULT_CHUNK
    return SHARED_MEMORY_CHUNK if shared_memory else SMALL_LOOP_CHUNK
