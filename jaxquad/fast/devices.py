"""Batches over several devices: the mesh to split the vehicles over and the `shard_map` that
runs each device's share."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.fast.scan import params_axes
from jaxquad.multirotor.params import Params, leaf_ndims
from jaxquad.wind import batched_leaves

Array = jax.Array


def batch_mesh(mesh: Any, state0: Any) -> tuple[Any, tuple[str, ...]] | None:
    """(mesh, axis names) to split the vehicles over, or None for one device: the `mesh`
    argument (all its axes), else the mesh in context (`jax.set_mesh`; None inside a
    `jax.shard_map`, whose body holds one device's vehicles), else the mesh and
    axes that split the first axis of `state0`'s `NamedSharding`: an eager array's, or under
    `jax.jit` the sharding of its traced inputs (an explicit axis split names its axes; a
    mesh of `Auto` axes, whose split XLA chooses, splits the vehicles over all its axes when
    they divide evenly)."""
    if mesh is not None:
        if not isinstance(mesh, (jax.sharding.Mesh, jax.sharding.AbstractMesh)):
            raise TypeError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
        return (mesh, tuple(mesh.axis_names)) if mesh.size > 1 else None
    context = jax.sharding.get_abstract_mesh()
    if not context.empty and context.manual_axes:
        # Inside a `jax.shard_map`: the vehicles here are this device's share already.
        return None
    if not context.empty and context.size > 1:
        return context, tuple(context.axis_names)
    leaf = jax.tree.leaves(state0)[0]
    if isinstance(leaf, jax.core.Tracer):
        return _traced_mesh(leaf)
    sharding = getattr(leaf, "sharding", None)
    if not isinstance(sharding, jax.sharding.NamedSharding):
        return None
    return _first_axis_split(sharding)


def _first_axis_split(sharding: Any) -> tuple[Any, tuple[str, ...]] | None:
    first = sharding.spec[0] if len(sharding.spec) else None
    if first is None or sharding.mesh.size == 1:
        return None
    axes = (first,) if isinstance(first, str) else tuple(first)
    if int(np.prod([sharding.mesh.shape[a] for a in axes])) == 1:
        return None
    return sharding.mesh, axes


def _traced_mesh(leaf: Any) -> tuple[Any, tuple[str, ...]] | None:
    # Without this, XLA's partitioner would gather the batch on every device: it cannot
    # split the loop over blocks of vehicles (benchmarks/RESULTS.md).
    sharding = getattr(jax.typeof(leaf), "sharding", None)
    if not isinstance(sharding, jax.sharding.NamedSharding):
        return None
    mesh = sharding.mesh
    if mesh.empty or mesh.size == 1:
        return None
    split = _first_axis_split(sharding)
    if split is not None:
        return split
    auto = jax.sharding.AxisType.Auto
    if not all(t == auto for t in mesh.axis_types) or leaf.shape[0] % mesh.size:
        return None
    return mesh, tuple(mesh.axis_names)


def check_split(mesh: Any, axes: tuple[str, ...], state0: Any) -> None:
    """Raise a one-line ValueError when the vehicles do not split evenly over `axes`."""
    count = int(np.prod([mesh.shape[a] for a in axes]))
    n = jax.tree.leaves(state0)[0].shape[0]
    if n % count:
        raise ValueError(
            f"batch_rollout: {n} vehicles do not split evenly over the {count} devices of the "
            "mesh (pad the batch to a multiple)"
        )


def over_devices(run, mesh, axes, params, state0, commands, policy, wind=None, policy_batched=()):
    """`run` under `jax.shard_map`: batched leaves split over `axes`, the rest replicated
    (policy_batched: the policy's leaves that carry the vehicles; the split is checked
    before, `check_split`)."""
    from jax.sharding import PartitionSpec

    split, whole = PartitionSpec(axes), PartitionSpec()
    axes_of = params_axes(params)
    param_specs = Params(
        **{k: split if getattr(axes_of, k) == 0 else whole for k in leaf_ndims()},
        terms=params.terms,
    )
    if wind is None:
        wind_specs = None
    else:
        wind_specs = jax.tree.unflatten(
            jax.tree.structure(wind), [split if b else whole for b in batched_leaves(wind)]
        )
    if policy is None or not any(policy_batched):
        policy_specs = whole
    else:
        policy_specs = jax.tree.unflatten(
            jax.tree.structure(policy), [split if b else whole for b in policy_batched]
        )
    in_specs = (
        param_specs,
        split,
        whole if commands is None else split,
        policy_specs,
        whole,
        whole,
        wind_specs,
    )
    sharded = jax.shard_map(
        run, mesh=mesh, in_specs=in_specs, out_specs=split, axis_names=set(axes), check_vma=False
    )

    explicit = any(t == jax.sharding.AxisType.Explicit for t in mesh.axis_types)

    def call(params, state0, commands, policy, dt, t0, wind=None):
        dtype = state0.pos.dtype
        args = (params, state0, commands, policy, jnp.asarray(dt, dtype), jnp.asarray(t0, dtype))
        args = (*args, wind)
        if explicit:  # shard_map takes inputs of Explicit axes only as its specs say
            args = jax.tree.map(
                lambda spec, sub: jax.tree.map(
                    lambda x: jax.reshard(x, jax.sharding.NamedSharding(mesh, spec)), sub
                ),
                in_specs,
                args,
                is_leaf=lambda x: isinstance(x, PartitionSpec),
            )
        return sharded(*args)

    return call
