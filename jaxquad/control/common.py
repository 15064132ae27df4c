"""What the controllers share: small vector algebra written out for XLA:CPU, and the
reference a controller tracks (`reference(t)` -> flat outputs)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad.multirotor.params import Params
from jaxquad.trajectory.flatness import body_frame
from jaxquad.trajectory.polynomial import FlatOutput, Hover

Array = jax.Array


def _astype(tree: Any, dtype: Any) -> Any:
    """Cast every floating leaf of a pytree to dtype (integer and boolean leaves are kept)."""

    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree.map(cast, tree)


def _dot3(a: Array, b: Array) -> Array:
    """a . b of two (3,) vectors, written out (under `vmap` element-wise, no `dot`)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _matvec(m: Array, v: Array) -> Array:
    """m @ v for a matrix m (r, c) and a vector v (c,), column by column.

    The controllers run per vehicle under `vmap`; written out, a product with a small matrix
    becomes element-wise arithmetic that XLA fuses with its neighbours, where `@` would
    become a batched matrix kernel of (r, c) blocks.
    """
    out = m[:, 0] * v[0]
    for j in range(1, m.shape[1]):
        out = out + m[:, j] * v[j]
    return out


def _tmatmul(a: Array, b: Array) -> Array:
    """a.T @ b for two (3, 3) matrices, entry by entry (see `_matvec`)."""
    return jnp.stack([jnp.stack([_dot3(a[:, i], b[:, k]) for k in range(3)]) for i in range(3)])


def _safe_norm(v: Array, eps: float = 1e-12) -> Array:
    """|v| with a finite gradient at v = 0."""
    n2 = _dot3(v, v) if v.shape == (3,) else jnp.sum(v * v, axis=-1)
    ok = n2 > eps * eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), eps)


def _vee(m: Array) -> Array:
    """(3,) vector of the skew-symmetric part of a (3, 3) matrix (vee(hat(v)) = v)."""
    return 0.5 * jnp.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def _e_z(dtype: Any) -> Array:
    return jnp.array([0.0, 0.0, 1.0], dtype)


class _Replace:
    def replace(self, **changes: Any):
        """A copy with some fields changed (gains, reference, model, ...)."""
        return dataclasses.replace(self, **changes)


def _hold(params: Params, pos: Any = None) -> Hover:
    """Default reference: rest at pos (default the origin), heading 0, indefinitely."""
    dtype = params.mass.dtype
    pos = jnp.zeros(3, dtype) if pos is None else jnp.asarray(pos, dtype)
    return Hover(pos=pos, duration=jnp.asarray(jnp.inf, dtype))


def _flat(reference: Any, t: Array, dtype: Any) -> FlatOutput:
    return _astype(reference(t), dtype)


def _at_rest(reference: Any) -> bool:
    """Whether the reference rests at a fixed pose (a `Hover`): a static property of its type,
    so a controller drops the feed-forward terms that are then exactly zero."""
    return type(reference) is Hover


def _attitude_from_force(force: Array, yaw: Array) -> Array:
    """(3, 3) desired attitude: z axis along force (3,), ZYX yaw `yaw` (x axis in the vertical
    plane of the heading): the frame of `jaxquad.flatness`, so that the controllers' desired
    attitude and the feed-forward of `inverse_dynamics` agree."""
    return body_frame(force, yaw)[0]
