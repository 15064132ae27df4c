"""How the vector helpers take an array apart into its components: part of the fast layer.

The physics takes vectors apart with `unstack` (``x, y, z = unstack(v)``), which is
indexing. The fast layer of the rollout (`jaxquad.fast`) traces the derivative code of a
step within `split_components`, where `unstack` takes each array apart with one `lax.split`,
once per array and trace: the same values, and derivative code that transposes to few large
kernels.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import jax
import jax.numpy as jnp
from jax.extend.core import get_opaque_trace_state

__all__ = ["split_components", "splitting_components", "unstack"]

Array = jax.Array

_split = threading.local()


@contextlib.contextmanager
def split_components() -> Iterator[None]:
    """Within the block, `unstack` takes components apart with one `lax.split`, once per
    array and trace.

    The values are those of indexing. What differs is the derivative code: a split
    transposes to one concatenate of the components' cotangents, where each indexed
    component transposes to a zero-padded copy of the whole array, and the copies are summed
    (on the CPU, most of the reverse pass of a rollout). The forward code of indexing is the
    faster one, so rollouts trace their steps with indexing and their derivatives within
    this block.
    """
    before = getattr(_split, "on", False)
    _split.on = True
    if not before:
        _split.parts = {}
    try:
        yield
    finally:
        _split.on = before
        if not before:
            _split.parts = {}


def splitting_components() -> bool:
    """Whether `unstack` splits (inside `split_components`)."""
    return getattr(_split, "on", False)


def unstack(a: Array) -> tuple[Array, ...]:
    """The components a[0], a[1], ... of `a` along its first axis (see `split_components`).

    Within `split_components`, an array already taken apart in the same trace gives the
    same components again: its cotangent is then one concatenate of the summed cotangents
    of its components, where each split would transpose to a concatenate of its own, and
    the whole-array sums of those ran in XLA:CPU's slowest kernels (benchmarks/RESULTS.md).
    """
    if not splitting_components():
        a = jnp.asarray(a)
        return tuple(a[i] for i in range(a.shape[0]))
    trace = get_opaque_trace_state()
    seen = _split.parts.get(id(a))
    if seen is not None and seen[0] is a and seen[1] == trace:
        return seen[2]
    x = jnp.asarray(a)
    if x.shape[0] == 1:
        parts = (x[0],)
    else:
        parts = tuple(part[0] for part in jax.lax.split(x, (1,) * x.shape[0]))
    # Holding `a` keeps its id from being reused while the entry lives (one block).
    _split.parts[id(a)] = (a, trace, parts)
    return parts
