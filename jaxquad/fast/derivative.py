"""The derivative rule of a rollout step: each step is recomputed in the reverse pass from its
stored state, its derivative code traced with parameters as wide as the block and the state
components taken apart (`jaxquad.fast.components.split_components`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from jaxquad.fast.components import split_components
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.policy import Policy
from jaxquad.wind import WindField

Array = jax.Array


DERIVATIVES = ("auto", "recompute", "direct")


def derivative_rule(
    derivative: str,
    policy: Policy | None,
    state0: Any,
    t0: Any,
    dt: Any,
    batched: bool,
    wind: Any = None,
    policy_batched: tuple[bool, ...] = (),
) -> str:
    """The derivative strategy of a rollout: "recompute" (jaxquad's rule, see `rollout`) or
    "direct"; "auto" is "direct" only for a policy (or a wind function) that closes over
    traced values (which a custom rule cannot see), found by tracing it once for one
    vehicle. Outside every JAX transformation there are no traced values to close over, and
    the trace is skipped (it cost an eager closed-loop call tens of milliseconds)."""
    if derivative not in DERIVATIVES:
        raise ValueError(f"derivative must be one of {', '.join(DERIVATIVES)}, got {derivative!r}")
    field = wind if isinstance(wind, WindField) else None
    if policy is None and field is None:  # commands, a wind model: nothing to close over
        return "recompute" if derivative == "auto" else derivative
    if derivative == "direct":
        return derivative
    if _eager():
        return "recompute"
    one = jax.tree.map(lambda x: x[0], state0) if batched else state0
    if any(policy_batched):  # one vehicle's policy
        leaves, tree = jax.tree.flatten(policy)
        policy = jax.tree.unflatten(
            tree, [x[0] if b else x for x, b in zip(leaves, policy_batched, strict=True)]
        )
    dtype = one.pos.dtype

    def run(policy, state, t, h):
        air = () if field is None else field((), t, state.pos)
        if policy is None:
            return air
        memory = policy.update(policy.init(state, t), t, state, h)
        return policy(memory, t, state), air

    _, hoisted = jax.closure_convert(
        run, policy, one, jnp.asarray(t0, dtype), jnp.asarray(dt, dtype)
    )
    if hoisted and derivative == "recompute":
        raise ValueError(
            "derivative='recompute': the policy closes over traced values, which this rule "
            "cannot see; use derivative='auto' or 'direct', or hold them as Policy pytree leaves"
        )
    return "direct" if hoisted else "recompute"


def _eager() -> bool:
    """Whether no JAX transformation (jit, grad, vmap, ...) is tracing the caller."""
    try:
        from jax._src.core import trace_state_clean
    except ImportError:  # JAX moved it: always trace (correct, slower)
        return False
    return bool(trace_state_clean())


# Scalar leaves that the force model applies only to per-rotor arrays ((R, ...): rotor
# speeds, commands, thrusts). The derivative code widens them to (R, N) (`per_rotor`).
ROTOR_SCALARS = ("k_thrust", "motor_tau", "rotor_speed_min", "rotor_speed_max")


def with_derivatives_of(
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


def differentiated_by_split(
    fn: Callable[..., Any], derivative: Callable[..., Any] | None = None
) -> Callable[..., Any]:
    """fn, whose derivatives are those of `derivative` (default: fn itself; the same values)
    traced within `jaxquad.fast.components.split_components`: the forward code that runs fastest and
    derivative code that transposes to few, large kernels."""
    derivative = fn if derivative is None else derivative

    def split(*args):
        with split_components():
            return derivative(*args)

    return with_derivatives_of(fn, split)


def widen(x: Array, n: int) -> Array:
    """x (..., 1) as (..., n), as the outer product of its entries with n ones: XLA computes
    it as a broadcast, and its transpose, the sum over the n vehicles, as one matrix-vector
    product (a broadcast transposes to a reduction per parameter leaf, which XLA:CPU runs far
    slower than its other kernels; benchmarks/RESULTS.md)."""
    if x.shape[-1] == n:
        return x
    return (x.reshape(-1, 1) @ jnp.ones((1, n), x.dtype)).reshape(x.shape[:-1] + (n,))


def per_rotor(params: Params) -> Params:
    """Params whose `ROTOR_SCALARS` leaves, (N,) in a block, are repeated to (R, N) as one
    row per rotor: the force model applies them to per-rotor arrays, and a (N,) leaf
    broadcast across the rotors transposes to a reduction over them, which XLA:CPU computes
    inside its fused kernels without vectorising them; the (R, N) leaf's cotangent is summed
    over its rows by element-wise adds instead (benchmarks/RESULTS.md)."""
    rotors = params.rotor_directions.shape[0]
    rows = {k: jnp.concatenate([getattr(params, k)[None]] * rotors) for k in ROTOR_SCALARS}
    return params.replace(**rows, terms=params.terms)
