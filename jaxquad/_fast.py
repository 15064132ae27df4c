"""The fast layer of the rollouts: how the plain physics of one vehicle runs fast for many.

The physics (`jaxquad.dynamics`, `jaxquad.rotors`, `jaxquad.state`) is written for one
vehicle. Everything that makes rollouts fast lives here and serves every term and policy
alike, composing the same stages:

- layout: inside the scan every array is component-first with the vehicles on its last axis,
  so that each state component is a contiguous row of vehicles and the step vectorises
  across them (`_block_rollout`);
- blocking: batches run block after block so that each block stays in cache
  (`_blocked_rollout`, `_forward_chunk`), and over a mesh's devices (`_over_devices`);
- barriers and packing: values that several parts of a stage share are computed once per
  stage (`_fast_dynamics`, `_packed_step`);
- the derivative rule: each step is recomputed in the reverse pass from its stored state, and
  its derivative code is traced with parameters as wide as the block and components taken
  apart by `jaxquad._components.split_components` (`_differentiated_by_split`).

Every path gives the values of ``jax.vmap`` of the plain code to rounding (tests/test_fast.py).
Measurements behind each choice: benchmarks/RESULTS.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jax.extend.core import Literal

from jaxquad import _xla_flags
from jaxquad._components import split_components, splitting_components, unstack
from jaxquad._rk import Tableau, finish_step, rk_step, tableau
from jaxquad.dynamics import (
    body_velocity,
    dynamics_with,
    inverse_inertia,
    rotation,
    state_derivative,
)
from jaxquad.params import Params, leaf_ndims
from jaxquad.policy import Policy
from jaxquad.rotors import aerodynamic_terms, effective_rotor_speed, wrench_parts
from jaxquad.state import EulerState, State

Array = jax.Array
CommandFn = Callable[[Array, Any], Array]

_keep = jax.lax.optimization_barrier


def _fast_dynamics(
    params: Params, inv_inertia: Array, state: State | EulerState, command: Array
) -> State | EulerState:
    """`jaxquad.dynamics.dynamics_with`, composed from the same stages with optimization
    barriers around the values that several components of the derivative share (with drag:
    the rotation, the body velocity and the wrench). XLA on the CPU otherwise fuses a copy of
    a shared value into every kernel that reads it. Thrust alone needs none: XLA computes the
    three entries of R[:, 2] and the thrust where they are used."""
    if not aerodynamic_terms(params):
        return dynamics_with(params, inv_inertia, state, command)
    w = effective_rotor_speed(params, state.rotor_speed, command)
    rot = _keep(rotation(state))
    v_body = _keep(body_velocity(rot, state.vel))
    thrust, force, torque = wrench_parts(params, w, v_body, state.omega)
    fx, fy, fz = unstack(force)
    force, torque = _keep((jnp.stack([fx, fy, fz + thrust]), torque))  # thrust joins F_B
    return state_derivative(params, inv_inertia, state, command, rot, (None, force, torque))


def _stage_derivative(
    params: Params, inv_inertia: Array, stage: Any, command: Array, fast: bool
) -> Any:
    """The derivative at one stage as one jitted function, traced once for the stages of a
    step (they share their shapes) and inlined by XLA: the same kernels and values, with a
    quarter of the tracing and less lowering for RK4 (benchmarks/RESULTS.md)."""
    return _stage_derivative_jit(params, inv_inertia, stage, command, fast, splitting_components())


@functools.partial(jax.jit, static_argnums=(4, 5))
def _stage_derivative_jit(params, inv_inertia, stage, command, fast, split):
    # `split` keys the trace: code traced within `split_components` differs.
    with split_components() if split else contextlib.nullcontext():
        return (_fast_dynamics if fast else dynamics_with)(params, inv_inertia, stage, command)


def _plain_step(
    params: Params,
    inv_inertia: Array,
    state: State | EulerState,
    command_fn: CommandFn,
    t: Array,
    dt: Array,
    method: Tableau,
) -> State | EulerState:
    """One step of the state pytree (one vehicle, or a block in the component-first layout)."""

    def field(tt, stage):
        command = command_fn(tt, stage)
        return _stage_derivative(params, inv_inertia, stage, command, False), command

    new, command = rk_step(field, state, t, dt, method)
    return finish_step(params, new, command)


def _pack(state: Any) -> Array:
    """Component-first state (leaves (c_i, N)) -> one (sum c_i, N) array."""
    return jnp.concatenate(jax.tree.leaves(state), axis=0)


def _unpack(x: Array, like: Any) -> Any:
    """Inverse of `_pack`: rows of x back into a pytree shaped like `like`."""
    leaves, treedef = jax.tree.flatten(like)
    if splitting_components():
        return jax.tree.unflatten(treedef, jax.lax.split(x, [leaf.shape[0] for leaf in leaves]))
    out, start = [], 0
    for leaf in leaves:
        out.append(x[start : start + leaf.shape[0]])
        start += leaf.shape[0]
    return jax.tree.unflatten(treedef, out)


def _packable(state: Any) -> bool:
    """Whether every leaf is (c_i, N) with one N and one dtype (then `_pack` applies)."""
    leaves = jax.tree.leaves(state)
    return all(x.ndim == 2 for x in leaves) and (len({(x.shape[1], x.dtype) for x in leaves}) == 1)


def _packed_step(
    params: Params,
    inv_inertia: Array,
    x: Array,
    like: Any,
    command_fn: CommandFn,
    t: Array,
    dt: Array,
    method: Tableau,
    per_stage: bool,
) -> Array:
    """`_plain_step` on a packed component-first state x ((components, N)), for batches: the
    same arithmetic in the same order, with each stage's state, command and derivative one
    array behind a barrier, so that XLA computes each once per stage and updates it in one
    kernel. per_stage: whether command_fn computes the command at each stage (a policy; an
    array command is one value per step)."""

    def field(tt, xi):
        stage = _unpack(xi, like)
        command = command_fn(tt, stage)
        if per_stage:
            command = _keep(command)
        return _pack(_stage_derivative(params, inv_inertia, stage, command, True)), command

    new, command = rk_step(field, x, t, dt, method, between=_keep)
    return _pack(finish_step(params, _unpack(new, like), command))


DERIVATIVES = ("auto", "recompute", "direct")


def _derivative_rule(
    derivative: str, policy: Policy | None, state0: Any, t0: Any, dt: Any, batched: bool
) -> str:
    """The derivative strategy of a rollout: "recompute" (jaxquad's rule, see `rollout`) or
    "direct"; "auto" is "direct" only for a policy that closes over traced values (which a
    custom rule cannot see), found by tracing the policy once for one vehicle."""
    if derivative not in DERIVATIVES:
        raise ValueError(f"derivative must be one of {', '.join(DERIVATIVES)}, got {derivative!r}")
    if policy is None:  # commands: nothing to close over
        return "recompute" if derivative == "auto" else derivative
    if derivative == "direct":
        return derivative
    one = jax.tree.map(lambda x: x[0], state0) if batched else state0
    dtype = one.pos.dtype

    def run(policy, state, t, h):
        memory = policy.update(policy.init(state, t), t, state, h)
        return policy(memory, t, state)

    _, hoisted = jax.closure_convert(
        run, policy, one, jnp.asarray(t0, dtype), jnp.asarray(dt, dtype)
    )
    if hoisted and derivative == "recompute":
        raise ValueError(
            "derivative='recompute': the policy closes over traced values, which this rule "
            "cannot see; use derivative='auto' or 'direct', or hold them as Policy pytree leaves"
        )
    return "direct" if hoisted else "recompute"


# Scalar leaves that the force model applies only to per-rotor arrays ((R, ...): rotor
# speeds, commands, thrusts). The derivative code widens them to (R, N) (`_per_rotor`).
ROTOR_SCALARS = ("k_thrust", "motor_tau", "rotor_speed_min", "rotor_speed_max")


def _with_derivatives_of(
    fn: Callable[..., Any], derivative: Callable[..., Any]
) -> Callable[..., Any]:
    """fn, with the derivatives (forward and reverse mode) of `derivative`, a function of the
    same values computed another way. Under differentiation the primal values are those of
    `derivative` (equal to fn's to rounding). Every traced value either uses must be one of
    the arguments (a custom_jvp does not differentiate closed-over values).
    """

    @jax.custom_jvp
    def wrapped(*args):
        return fn(*args)

    def wrapped_jvp(primals, tangents):
        # Differentiate with respect to the perturbed leaves only: zero tangents of the
        # others (the commands, the initial state, ...) would otherwise be carried through
        # every step.
        leaves, tree = jax.tree.flatten(primals)
        dots = tree.flatten_up_to(tangents)
        live = [not isinstance(d, SymbolicZero) for d in dots]

        def of_live(*live_leaves):
            it = iter(live_leaves)
            full = [next(it) if on else x for x, on in zip(leaves, live, strict=True)]
            return derivative(*jax.tree.unflatten(tree, full))

        pick = [x for x, on in zip(leaves, live, strict=True) if on]
        return jax.jvp(of_live, pick, [d for d, on in zip(dots, live, strict=True) if on])

    wrapped.defjvp(wrapped_jvp, symbolic_zeros=True)
    return wrapped


def _differentiated_by_split(
    fn: Callable[..., Any], derivative: Callable[..., Any] | None = None
) -> Callable[..., Any]:
    """fn, whose derivatives are those of `derivative` (default: fn itself; the same values)
    traced within `jaxquad._components.split_components`: the forward code that runs fastest and
    derivative code that transposes to few, large kernels."""
    derivative = fn if derivative is None else derivative

    def split(*args):
        with split_components():
            return derivative(*args)

    return _with_derivatives_of(fn, split)


def _widen(x: Array, n: int) -> Array:
    """x (..., 1) as (..., n), as the outer product of its entries with n ones: XLA computes
    it as a broadcast, and its transpose, the sum over the n vehicles, as one matrix-vector
    product (a broadcast transposes to a reduction per parameter leaf, which XLA:CPU runs far
    slower than its other kernels; benchmarks/RESULTS.md)."""
    if x.shape[-1] == n:
        return x
    return (x.reshape(-1, 1) @ jnp.ones((1, n), x.dtype)).reshape(x.shape[:-1] + (n,))


def _per_rotor(params: Params) -> Params:
    """Params whose `ROTOR_SCALARS` leaves, (N,) in a block, are repeated to (R, N) as one
    row per rotor: the force model applies them to per-rotor arrays, and a (N,) leaf
    broadcast across the rotors transposes to a reduction over them, which XLA:CPU computes
    inside its fused kernels without vectorising them; the (R, N) leaf's cotangent is summed
    over its rows by element-wise adds instead (benchmarks/RESULTS.md)."""
    rotors = params.rotor_directions.shape[0]
    rows = {k: jnp.concatenate([getattr(params, k)[None]] * rotors) for k in ROTOR_SCALARS}
    return params.replace(**rows, terms=params.terms)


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


def _scan_rollout(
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
    memory: bool = False,
    derivative: str = "recompute",
    packed: bool = False,
    vehicles: int | None = None,
) -> Any:
    """The rollout's scan. vehicles: the batch width when every leaf carries the vehicles on
    its last axis (`_block_rollout`; None for one vehicle)."""
    method_ = tableau(method)
    every = save_every(save, steps)
    inv_inertia = inverse_inertia(params)
    dtype = state0.pos.dtype
    dt = jnp.asarray(dt, dtype)
    t0 = jnp.asarray(t0, dtype)

    if packed and _packable(state0):
        like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state0)
        to_carry, from_carry = _pack, lambda x: _unpack(x, like)

        def advance(params, inv_inertia, state, fn, t, dt):
            per_stage = policy is not None  # an array command is the same at every stage
            return _packed_step(params, inv_inertia, state, like, fn, t, dt, method_, per_stage)
    else:
        to_carry = from_carry = lambda x: x

        def advance(params, inv_inertia, state, fn, t, dt):
            return _plain_step(params, inv_inertia, state, fn, t, dt, method_)

    def advance_derivative(params, inv_inertia, state, fn, t, dt):
        # Every parameter as wide as the block: the derivative of a step with respect to a
        # shared parameter then sums over the vehicles once, where each use of a (..., 1)
        # parameter would transpose to a sum of its own.
        if vehicles is not None:
            params, inv_inertia = jax.tree.map(lambda x: _widen(x, vehicles), (params, inv_inertia))
            params = _per_rotor(params)
        return advance(params, inv_inertia, state, fn, t, dt)

    # Every value a step uses is an argument (see `_differentiated_by_split`).
    if policy is not None:
        memory0 = policy.init(state0, t0)
        carry0 = (to_carry(state0), memory0)

        def step_with(advance):
            def step_of(params, inv_inertia, policy, dt, t0, carry, k):
                state, memory = carry
                t = t0 + k.astype(dtype) * dt
                memory = policy.update(memory, t, from_carry(state), dt)
                fn = lambda tt, s: policy(memory, tt, s)  # noqa: E731
                return advance(params, inv_inertia, state, fn, t, dt), memory

            return step_of

        xs = jnp.arange(steps)
    else:
        carry0 = (to_carry(state0), ())
        commands = jnp.asarray(commands, dtype)

        def step_with(advance):
            def step_of(params, inv_inertia, policy, dt, t0, carry, inputs):
                state, memory = carry
                k, command = inputs
                t = t0 + k.astype(dtype) * dt
                return advance(params, inv_inertia, state, lambda tt, s: command, t, dt), memory

            return step_of

        xs = (jnp.arange(steps), commands)

    step_of = step_with(advance)
    if derivative == "direct":
        step = step_of
    else:
        step = _differentiated_by_split(step_of, step_with(advance_derivative))
    # Reverse mode stores the state of each step and recomputes the step's intermediate
    # values (far fewer stored arrays, and the recomputation is cheap beside the transpose).
    one_step = jax.checkpoint(step)

    def one(carry, inputs):
        return one_step(params, inv_inertia, policy, dt, t0, carry, inputs), None

    def block(carry, xs_block):
        carry, _ = jax.lax.scan(one, carry, xs_block)
        return carry, from_carry(carry[0])

    blocks = jax.tree.map(lambda x: x.reshape((steps // every, every) + x.shape[1:]), xs)
    (final, memory_final), saved = jax.lax.scan(block, carry0, blocks)
    final = from_carry(final)
    if save == "final":
        out = final
    else:
        out = jax.tree.map(lambda x0, xs_: jnp.concatenate([x0[None], xs_]), state0, saved)
    return (out, memory_final) if memory else out


_rollout = jax.jit(
    _scan_rollout, static_argnames=("method", "save", "steps", "memory", "derivative")
)


def _wrench_depends_on_state(params: Params) -> bool:
    """Whether the body wrench depends on the state (lagged rotor speeds, drag, gyroscopic
    torque) and not on the command alone."""
    terms = params.terms
    return terms.motor_lag or terms.drag or terms.rotor_drag or terms.gyroscopic


# Forward blocks: with each block's step loop one kernel (`XLA_FLAGS`), small blocks that
# stay in L1 win; without, each kernel's dispatch costs the same for any block and larger
# blocks win (benchmarks/RESULTS.md).
DEFAULT_CHUNK = 256
SMALL_LOOP_CHUNK = 64
_LANES = 16  # float32 lanes of a 512-bit vector


def _forward_chunk(chunk: int | str | None) -> int | None:
    if chunk != "auto":
        if chunk is not None and (
            isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1
        ):
            raise ValueError(f"chunk must be a positive integer, None or 'auto', got {chunk!r}")
        return None if chunk is None else int(chunk)
    return SMALL_LOOP_CHUNK if _xla_flags.small_loops() else DEFAULT_CHUNK


def _batch_mesh(mesh: Any, state0: Any) -> tuple[Any, tuple[str, ...]] | None:
    """(mesh, axis names) to split the vehicles over, or None for one device: the `mesh`
    argument (all its axes), else the mesh in context (`jax.set_mesh`), else the mesh and
    axes that split the first axis of an eager `state0`'s `NamedSharding`."""
    if mesh is not None:
        if not isinstance(mesh, (jax.sharding.Mesh, jax.sharding.AbstractMesh)):
            raise TypeError(f"mesh must be a jax.sharding.Mesh, got {type(mesh).__name__}")
        return (mesh, tuple(mesh.axis_names)) if mesh.size > 1 else None
    context = jax.sharding.get_abstract_mesh()
    if not context.empty and context.size > 1:
        return context, tuple(context.axis_names)
    leaf = jax.tree.leaves(state0)[0]
    sharding = getattr(leaf, "sharding", None)
    if isinstance(leaf, jax.core.Tracer) or not isinstance(sharding, jax.sharding.NamedSharding):
        return None
    first = sharding.spec[0] if len(sharding.spec) else None
    if first is None or sharding.mesh.size == 1:
        return None
    axes = (first,) if isinstance(first, str) else tuple(first)
    if int(np.prod([sharding.mesh.shape[a] for a in axes])) == 1:
        return None
    return sharding.mesh, axes


def _over_devices(run, mesh, axes, params, state0, commands, policy):
    """`run` under `jax.shard_map`: batched leaves split over `axes`, the rest replicated."""
    from jax.sharding import PartitionSpec

    split, whole = PartitionSpec(axes), PartitionSpec()
    count = int(np.prod([mesh.shape[a] for a in axes]))
    n = jax.tree.leaves(state0)[0].shape[0]
    if n % count:
        raise ValueError(
            f"batch_rollout: {n} vehicles do not split evenly over the {count} devices of the "
            "mesh (pad the batch to a multiple)"
        )
    axes_of = params_axes(params)
    param_specs = Params(
        **{k: split if getattr(axes_of, k) == 0 else whole for k in leaf_ndims()},
        terms=params.terms,
    )
    in_specs = (param_specs, split, whole if commands is None else split, whole, whole, whole)
    sharded = jax.shard_map(
        run, mesh=mesh, in_specs=in_specs, out_specs=split, axis_names=set(axes), check_vma=False
    )

    def call(params, state0, commands, policy, dt, t0):
        dtype = state0.pos.dtype
        return sharded(
            params, state0, commands, policy, jnp.asarray(dt, dtype), jnp.asarray(t0, dtype)
        )

    return call


def _flow(jaxpr: Any, flags: list[bool]) -> list[bool]:
    """Which outputs of `jaxpr` depend on the inputs that `flags` marks. An equation with a
    marked input marks all its outputs, except a `cond` with an unmarked predicate and a
    nested jit, whose outputs follow their own jaxprs."""
    marked = {v for v, flag in zip(jaxpr.invars, flags, strict=True) if flag}

    def hit(v):
        return not isinstance(v, Literal) and v in marked

    for eqn in jaxpr.eqns:
        ins = [hit(v) for v in eqn.invars]
        if not any(ins):
            continue
        outs = [True] * len(eqn.outvars)
        if eqn.primitive.name == "cond" and not ins[0]:
            outs = [False] * len(eqn.outvars)
            for branch in eqn.params["branches"]:
                outs = [a or b for a, b in zip(outs, _flow(branch.jaxpr, ins[1:]), strict=True)]
        elif eqn.primitive.name in ("pjit", "jit") and "jaxpr" in eqn.params:
            outs = _flow(eqn.params["jaxpr"].jaxpr, ins)
        marked.update(v for v, out in zip(eqn.outvars, outs, strict=True) if out)
    return [hit(v) for v in jaxpr.outvars]


def _depends(fn: Callable[..., Any], args: tuple, on: list[bool]) -> list[bool]:
    """For each output leaf of fn(*args), whether it depends on the input leaves that `on`
    flags (one flag per leaf of args)."""
    leaves, tree = jax.tree.flatten(args)
    jaxpr = jax.make_jaxpr(lambda *xs: fn(*jax.tree.unflatten(tree, xs)))(*leaves).jaxpr
    return _flow(jaxpr, on)


@dataclasses.dataclass(frozen=True)
class _BatchLastPolicy(Policy):
    """A per-vehicle policy applied to the component-first batch layout: vmap over the last
    axis of every state leaf and of the memory leaves that differ between vehicles.

    shared: for each memory leaf, whether it is the same for every vehicle (it depends on
    neither the state nor a per-vehicle memory leaf, e.g. the clock of `SampleAndHold`).
    Such a leaf stays unbatched, so a `lax.cond` on it stays a branch for the whole batch
    (a held controller is computed only at the steps that sample) instead of becoming a
    select that computes and discards it for every vehicle at every step.
    """

    policy: Policy
    shared: tuple[bool, ...]

    @classmethod
    def of(cls, policy: Policy, state0: Any, t0: Array, dt: Array) -> _BatchLastPolicy:
        """The wrapper of `policy` for a batch-last `state0`, with its shared leaves found
        from one vehicle's init and update."""
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[:-1], x.dtype), state0)
        n_state = len(jax.tree.leaves(one))
        batched = _depends(lambda s: policy.init(s, t0), (one,), [True] * n_state)
        memory = jax.eval_shape(policy.init, one, t0)
        while True:
            on = batched + [True] * n_state + [False, False]
            after = _depends(
                lambda m, s, t, h: policy.update(m, t, s, h), (memory, one, t0, dt), on
            )
            grown = [a or b for a, b in zip(batched, after, strict=True)]
            if grown == batched:
                return cls(policy, tuple(not b for b in batched))
            batched = grown

    def _axes(self, memory):
        flat, tree = jax.tree.flatten(memory)
        return jax.tree.unflatten(tree, [None if s else -1 for s in self.shared])

    def init(self, state0, t0):
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[:-1], x.dtype), state0)
        memory = jax.eval_shape(self.policy.init, one, t0)
        return jax.vmap(lambda s: self.policy.init(s, t0), in_axes=-1, out_axes=self._axes(memory))(
            state0
        )

    def update(self, memory, t, state, dt):
        def one(m, s):
            return self.policy.update(m, t, s, dt)

        axes = self._axes(memory)
        return jax.vmap(one, in_axes=(axes, -1), out_axes=axes)(memory, state)

    def __call__(self, memory, t, state):
        def one(m, s):
            return self.policy(m, t, s)

        return jax.vmap(one, in_axes=(self._axes(memory), -1), out_axes=-1)(memory, state)

    def per_vehicle(self, memory, n: int):
        """The memory with every leaf carrying the vehicles on its last axis."""
        flat, tree = jax.tree.flatten(memory)
        wide = [
            jnp.broadcast_to(x[..., None], x.shape + (n,)) if s else x
            for x, s in zip(flat, self.shared, strict=True)
        ]
        return jax.tree.unflatten(tree, wide)


jax.tree_util.register_dataclass(_BatchLastPolicy, data_fields=["policy"], meta_fields=["shared"])


def _to_batch_last(params: Params) -> Params:
    """Params with the batch axis last: batched leaves (N, ...) -> (..., N); shared leaves gain
    a trailing axis of length 1, so every leaf broadcasts against (components, N) arrays."""
    ndims = leaf_ndims()
    leaves = {}
    for name, nd in ndims.items():
        leaf = getattr(params, name)
        leaves[name] = jnp.moveaxis(leaf, 0, -1) if leaf.ndim > nd else leaf[..., None]
    return Params(**leaves, terms=params.terms)


def _block_rollout(
    params, state0, commands, policy, dt, t0, *, method, save, steps, memory, derivative, rule
):
    """One block of vehicles in the component-first layout (leading batch axis in and out).
    derivative: the block is traced for its derivatives (see `_batch_rollout`); rule: the
    derivative strategy ("recompute" or "direct")."""
    # Inside the scan every array is component-first with the vehicles on the last axis, so
    # each component is a contiguous row of vehicles and the step vectorises across them.
    state = jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), state0)
    if commands is not None:
        commands = jnp.moveaxis(jnp.asarray(commands), 0, -1)  # (T, R, N)
    if policy is not None:
        dtype = state0.pos.dtype
        policy = _BatchLastPolicy.of(policy, state, jnp.asarray(t0, dtype), jnp.asarray(dt, dtype))
    out = _scan_rollout(
        _to_batch_last(params),
        state,
        commands,
        policy,
        dt,
        t0,
        method=method,
        save=save,
        steps=steps,
        memory=memory,
        derivative=rule,
        # A command array with a wrench of the command alone: the wrench is the same at
        # every stage of a step and the plain step computes it once; otherwise the packed
        # step (measured faster in both cases). Derivatives take the plain step: the packed
        # one's concatenated stages transpose to slow kernels (benchmarks/RESULTS.md).
        packed=not derivative and (policy is not None or _wrench_depends_on_state(params)),
        vehicles=jax.tree.leaves(state0)[0].shape[0],
    )
    if memory and policy is not None:
        states, final = out
        out = (states, policy.per_vehicle(final, jax.tree.leaves(state0)[0].shape[0]))
    return jax.tree.map(lambda x: jnp.moveaxis(x, -1, 0), out)


# Reverse mode prefers wide blocks (benchmarks/RESULTS.md), and storing each step's state
# costs the same memory whatever the blocks, so derivatives run in blocks of at least this.
DERIVATIVE_CHUNK = 4096


@functools.partial(
    jax.jit, static_argnames=("method", "save", "steps", "chunk", "memory", "derivative")
)
def _batch_rollout(
    params, state0, commands, policy, dt, t0, *, method, save, steps, chunk, memory, derivative
):
    run = functools.partial(
        _blocked_rollout, method=method, save=save, steps=steps, memory=memory, rule=derivative
    )
    if derivative == "direct":
        return run(params, state0, commands, policy, dt, t0, chunk=chunk)
    # The forward blocks are never differentiated themselves, so they may read the inputs
    # in place (see _blocked_rollout); derivatives run on blocks of their own.
    forward = functools.partial(run, chunk=chunk, in_place=True)
    derivative_chunk = None if chunk is None else max(chunk, DERIVATIVE_CHUNK)
    derivative = functools.partial(run, chunk=derivative_chunk, derivative=True)
    return _with_derivatives_of(forward, derivative)(params, state0, commands, policy, dt, t0)


def _blocked_rollout(
    params,
    state0,
    commands,
    policy,
    dt,
    t0,
    *,
    method,
    save,
    steps,
    memory,
    chunk,
    rule="recompute",
    in_place=False,
    derivative=False,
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
        _block_rollout,
        method=method,
        save=save,
        steps=steps,
        memory=memory,
        derivative=derivative,
        rule=rule,
    )
    n = jax.tree.leaves(state0)[0].shape[0]
    axes = params_axes(params)
    batched = {k: getattr(params, k) for k in leaf_ndims() if getattr(axes, k) == 0}
    inputs = (batched, state0, None if commands is None else jnp.asarray(commands))

    def one_block(block):
        leaves, state, cmd = block
        return run(params.replace(**leaves, terms=params.terms), state, cmd, policy, dt, t0)

    def padded(x, width):  # copies of the last vehicle up to `width`
        return jnp.concatenate([x, jnp.repeat(x[-1:], width - n, axis=0)]) if width > n else x

    if chunk is None or n <= chunk:
        # A block of 8 or more vehicles, not a multiple of the 16 float32 lanes of a 512-bit
        # vector, is padded to one: its vector loops then need no remainder loop, which
        # compiles faster (benchmarks/RESULTS.md).
        width = -(-n // _LANES) * _LANES
        if chunk is None or n < _LANES // 2 or width == n or width > chunk:
            return run(params, state0, commands, policy, dt, t0)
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
