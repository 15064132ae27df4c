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
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

from jaxquad._pytree import pytree_dataclass, static_field

__all__ = ["Policy", "FunctionPolicy", "as_policy"]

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
