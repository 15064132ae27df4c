"""Policies: rotor speed commands computed inside a rollout.

A policy is evaluated at every integrator stage, so a command that is a smooth function of
time and state is integrated to the integrator's full order. A policy may keep its own state
(integral terms, filters, a sample-and-hold command at a slower rate): that state is a pytree
carried through the scan next to the vehicle state.

The protocol, for a policy object `p`:

- ``p.init(state0, t0) -> memory``: the policy's initial memory (any pytree).
- ``p.update(memory, t, state, dt) -> memory``: called once at the start of each step, with
  the step's start time and the vehicle state there (sample, integrate, switch modes).
- ``p(memory, t, state) -> command``: (R,) rotor speed commands at an integrator stage at time
  t; pure, it cannot change the memory.

A plain function ``f(t, state) -> command`` is a policy with no memory (see `as_policy`).

In `jaxquad.batch_rollout` one policy flies every vehicle, unless some of its leaves carry a
leading batch axis (one value per vehicle: gains, noise keys): ``p.axes()`` says which, as
`jax.vmap`'s ``in_axes`` would (a pytree prefix of the policy, 0 or None). The default
asks each field that is itself a policy and shares every other leaf.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax

from jaxquad._pytree import pytree_dataclass, static_field

__all__ = ["Policy", "FunctionPolicy", "as_policy", "policy_batched_leaves"]

Array = jax.Array


class Policy:
    """Base class of policies with memory. Subclasses are frozen dataclass pytrees.

    Override `init`, `update` and `__call__`; the defaults keep no memory.
    """

    def init(self, state0: Any, t0: Array) -> Any:
        return ()

    def update(self, memory: Any, t: Array, state: Any, dt: Array) -> Any:
        return memory

    def __call__(self, memory: Any, t: Array, state: Any) -> Array:
        raise NotImplementedError

    def axes(self) -> Any:
        """vmap axes of the leaves in a batch: 0 for those with a leading batch axis (one
        value per vehicle), None for those every vehicle shares. The default: the axes of
        the fields that are policies (a wrapper's inner policy), None for the rest."""
        if not dataclasses.is_dataclass(self):
            return None
        return dataclasses.replace(
            self,
            **{
                f.name: (
                    getattr(self, f.name).axes()
                    if isinstance(getattr(self, f.name), Policy)
                    else None
                )
                for f in dataclasses.fields(self)
                if f.init and not f.metadata.get("static", False)
            },
        )


@pytree_dataclass
class FunctionPolicy(Policy):
    """A memoryless policy from a function ``fn(t, state) -> (R,) command``."""

    fn: Callable[[Array, Any], Array] = static_field()

    def __call__(self, memory: Any, t: Array, state: Any) -> Array:
        return self.fn(t, state)


def as_policy(policy: Policy | Callable[[Array, Any], Array]) -> Policy:
    """Wrap a plain function ``f(t, state)`` as a `Policy`; return policies unchanged."""
    if isinstance(policy, Policy):
        return policy
    if callable(policy):
        return FunctionPolicy(policy)
    raise TypeError(f"expected a Policy or a function f(t, state), got {type(policy).__name__}")


def policy_batched_leaves(policy: Policy | None, axes: Any = None) -> tuple[bool, ...]:
    """For each leaf of `policy` (in `jax.tree.leaves` order), whether it carries a leading
    batch axis, from `axes` (a pytree prefix of the policy, 0 or None, as `jax.vmap`'s
    ``in_axes``; default ``policy.axes()``)."""
    if policy is None:
        return ()
    axes = policy.axes() if axes is None else axes

    def spread(axis, sub):
        if axis not in (0, None):
            raise ValueError(f"policy_axes: each axis must be 0 or None, got {axis!r}")
        return jax.tree.map(lambda _: axis == 0, sub)

    try:
        flags = jax.tree.map(spread, axes, policy, is_leaf=lambda x: x is None)
    except ValueError as error:
        if "policy_axes" in str(error):
            raise
        raise ValueError(
            f"policy_axes: not a pytree prefix of the policy ({type(policy).__name__}): {error}"
        ) from None
    return tuple(jax.tree.leaves(flags))
