"""Batch rollouts: blocks of vehicles in the component-first layout (vehicles on the last axis),
run block after block and over devices."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxquad._xla_flags import COMPILER_OPTIONS
from jaxquad.fast.derivative import with_derivatives_of
from jaxquad.fast.devices import over_devices
from jaxquad.fast.policy import BatchLastPolicy, BatchLastWind
from jaxquad.fast.scan import LANES, params_axes, scan_rollout, wrench_depends_on_state
from jaxquad.multirotor.params import Params, leaf_ndims
from jaxquad.wind import batched_leaves

Array = jax.Array


def to_batch_last(params: Params) -> Params:
    """Params with the batch axis last: batched leaves (N, ...) -> (..., N); shared leaves gain
    a trailing axis of length 1, so every leaf broadcasts against (components, N) arrays."""
    ndims = leaf_ndims()
    leaves = {}
    for name, nd in ndims.items():
        leaf = getattr(params, name)
        leaves[name] = jnp.moveaxis(leaf, 0, -1) if leaf.ndim > nd else leaf[..., None]
    return Params(**leaves, terms=params.terms)


def block_rollout(
    params,
    state0,
    commands,
    policy,
    dt,
    t0,
    wind=None,
    *,
    method,
    save,
    steps,
    memory,
    derivative,
    rule,
    policy_batched=(),
):
    """One block of vehicles in the component-first layout (leading batch axis in and out).
    derivative: the block is traced for its derivatives (see `run_batch`); rule: the
    derivative strategy ("recompute" or "direct"); policy_batched: the policy's leaves that
    carry the vehicles."""
    # Inside the scan every array is component-first with the vehicles on the last axis, so
    # each component is a contiguous row of vehicles and the step vectorises across them.
    state = jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), state0)
    if commands is not None:
        commands = jnp.moveaxis(jnp.asarray(commands), 0, -1)  # (T, R, N)
    interpret = not derivative and rule == "recompute"  # vehicles-last for forward code only
    if policy is not None:
        dtype = state0.pos.dtype
        policy = BatchLastPolicy.of(
            policy,
            state,
            jnp.asarray(t0, dtype),
            jnp.asarray(dt, dtype),
            policy_batched or None,
            interpret=interpret,
        )
    out = scan_rollout(
        to_batch_last(params),
        state,
        commands,
        policy,
        dt,
        t0,
        None if wind is None else BatchLastWind.of(wind, interpret),
        method=method,
        save=save,
        steps=steps,
        memory=memory,
        derivative=rule,
        # A command array with a wrench of the command alone: the wrench is the same at
        # every stage of a step and the plain step computes it once; otherwise the packed
        # step (measured faster in both cases). Derivatives take the plain step: the packed
        # one's concatenated stages transpose to slow kernels (benchmarks/RESULTS.md).
        packed=not derivative and (policy is not None or wrench_depends_on_state(params)),
        vehicles=jax.tree.leaves(state0)[0].shape[0],
    )
    if memory and policy is not None:
        states, final = out
        out = (states, policy.per_vehicle(final, jax.tree.leaves(state0)[0].shape[0]))
    return jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0), out)


def _per_vehicle(tree, flags):
    """The leaves of `tree` that `flags` marks as carrying the vehicles, and the function
    that puts a block of them back in the tree."""
    leaves, structure = jax.tree.flatten(tree)
    flags = tuple(flags) or (False,) * len(leaves)
    picked = [x for x, b in zip(leaves, flags, strict=True) if b]

    def rebuild(block):
        it = iter(block)
        return jax.tree.unflatten(
            structure, [next(it) if b else x for x, b in zip(leaves, flags, strict=True)]
        )

    return picked, rebuild


# Derivatives run in blocks of this many vehicles (or the forward block, if larger): the
# reverse step loop of a block this wide stays under XLA's small-loop threshold (one kernel)
# for every preset with every term on, in float64 too; wider blocks crossed it and ran
# kernel by kernel (the crazyflie's gradient at N = 1000, any at N = 4096: 3-5x slower),
# and narrower ones were no faster (benchmarks/RESULTS.md).
DERIVATIVE_CHUNK = 128


def _run_batch(
    params,
    state0,
    commands,
    policy,
    dt,
    t0,
    wind=None,
    *,
    method,
    save,
    steps,
    chunk,
    memory,
    derivative,
    policy_batched=(),
):
    run = functools.partial(
        blocked_rollout,
        method=method,
        save=save,
        steps=steps,
        memory=memory,
        rule=derivative,
        policy_batched=policy_batched,
    )
    if derivative == "direct":
        return run(params, state0, commands, policy, dt, t0, wind, chunk=chunk)
    # The forward blocks are never differentiated themselves, so they may read the inputs
    # in place (see blocked_rollout); derivatives run on blocks of their own.
    forward = functools.partial(run, chunk=chunk, in_place=True)
    derivative_chunk = None if chunk is None else max(chunk, DERIVATIVE_CHUNK)
    derivative = functools.partial(run, chunk=derivative_chunk, derivative=True)
    return with_derivatives_of(forward, derivative)(params, state0, commands, policy, dt, t0, wind)


_STATIC = ("method", "save", "steps", "chunk", "memory", "derivative", "policy_batched")
run_batch = jax.jit(_run_batch, static_argnames=_STATIC)
# The same program as the outermost jit, which alone may carry XLA's compiler options: a
# batch rollout called outside any trace compiles in less time and runs as fast or faster
# (benchmarks/RESULTS.md).
outermost_run_batch = jax.jit(
    _run_batch, static_argnames=_STATIC, compiler_options=dict(COMPILER_OPTIONS)
)


def run_over_devices(params, state0, commands, policy, dt, t0, wind=None, *, mesh, axes, **how):
    """`run_batch` with its vehicles split over the `axes` of `mesh` (`over_devices`)."""
    run = functools.partial(run_batch, **how)
    call = over_devices(
        run, mesh, axes, params, state0, commands, policy, wind, how["policy_batched"]
    )
    return call(params, state0, commands, policy, dt, t0, wind)


# An eager call over a mesh as one cached program (a `shard_map` called eagerly is traced and
# compiled again at every call), the outermost jit, with XLA's options.
outermost_over_devices = jax.jit(
    run_over_devices,
    static_argnames=(*_STATIC, "mesh", "axes"),
    compiler_options=dict(COMPILER_OPTIONS),
)


def blocked_rollout(
    params,
    state0,
    commands,
    policy,
    dt,
    t0,
    wind=None,
    *,
    method,
    save,
    steps,
    memory,
    chunk,
    rule="recompute",
    in_place=False,
    derivative=False,
    policy_batched=(),
):
    """Blocks of `chunk` vehicles, one after another, so each block's working set stays in
    cache for the whole scan. Every block holds `chunk` real vehicles (each vehicle's result
    then comes from the same compiled code whatever N):
    - in_place: block b reads vehicles min(b chunk, N - chunk) ... + chunk of the inputs with a
      dynamic slice (the last block repeats some vehicles of the one before it when chunk does
      not divide N). No copy of the inputs, whose padding is a large share of the time for
      large N; a dynamic slice of a closed-over array transposes to an update of
      the whole array per block, so only for code that is not differentiated.
    - otherwise: the inputs padded with copies of the last vehicle and cut into blocks.
    """
    run = functools.partial(
        block_rollout,
        method=method,
        save=save,
        steps=steps,
        memory=memory,
        derivative=derivative,
        rule=rule,
        policy_batched=policy_batched,
    )
    n = jax.tree.leaves(state0)[0].shape[0]
    axes = params_axes(params)
    batched = {k: getattr(params, k) for k in leaf_ndims() if getattr(axes, k) == 0}
    # The wind's and the policy's leaves with a batch axis are cut into blocks with the
    # vehicles.
    wind_vehicles, wind_of = _per_vehicle(wind, batched_leaves(wind))
    policy_vehicles, policy_of = _per_vehicle(policy, policy_batched)
    inputs = (
        batched,
        state0,
        None if commands is None else jnp.asarray(commands),
        wind_vehicles,
        policy_vehicles,
    )

    def one_block(block):
        leaves, state, cmd, wind_block, policy_block = block
        return run(
            params.replace(**leaves, terms=params.terms),
            state,
            cmd,
            policy_of(policy_block),
            dt,
            t0,
            wind_of(wind_block),
        )

    def padded(x, width):  # copies of the last vehicle up to `width`
        return jnp.concatenate([x, jnp.repeat(x[-1:], width - n, axis=0)]) if width > n else x

    if chunk is None or n <= chunk:
        # A block of 8 or more vehicles, not a multiple of the 16 float32 lanes of a 512-bit
        # vector, is padded to one: its vector loops then need no remainder loop, which
        # compiles faster (benchmarks/RESULTS.md).
        width = -(-n // LANES) * LANES
        if chunk is None or n < LANES // 2 or width == n or width > chunk:
            return run(params, state0, commands, policy, dt, t0, wind)
        out = one_block(jax.tree.map(lambda x: padded(x, width), inputs))
        return jax.tree.map(lambda x: x[:n], out)

    blocks = -(-n // chunk)

    if in_place:
        tail = n - (blocks - 1) * chunk  # vehicles of the last block not in the one before

        def one(start):
            take = functools.partial(
                jax.lax.dynamic_slice_in_dim, start_index=start, slice_size=chunk
            )
            return one_block(jax.tree.map(take, inputs))

        starts = jnp.minimum(jnp.arange(blocks) * chunk, n - chunk)
        out = jax.lax.map(one, starts)

        def assemble(x):
            if tail == chunk:
                return x.reshape((n,) + x.shape[2:])
            head = x[:-1].reshape(((blocks - 1) * chunk,) + x.shape[2:])
            return jnp.concatenate([head, x[-1, chunk - tail :]])

        return jax.tree.map(assemble, out)

    def split(x):
        return padded(x, blocks * chunk).reshape((blocks, chunk) + x.shape[1:])

    out = jax.lax.map(one_block, jax.tree.map(split, inputs))
    return jax.tree.map(lambda x: x.reshape((blocks * chunk,) + x.shape[2:])[:n], out)
