"""Frozen dataclasses that are JAX pytrees: the one way jaxquad declares its pytree classes.

``@pytree_dataclass`` makes a class a frozen dataclass and registers it with
`jax.tree_util.register_dataclass`: its fields are leaves, in field order, except those
declared with `static_field`, which are part of the tree structure (hashed and compared by
`jax.jit`'s cache: a new value recompiles).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar, dataclass_transform

import jax

_T = TypeVar("_T")

_STATIC = "static"


def static_field(
    default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING
) -> Any:
    """A dataclass field that is static in the pytree (not a leaf); it must be hashable."""
    return dataclasses.field(
        default=default, default_factory=default_factory, metadata={_STATIC: True}
    )


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, static_field))
def pytree_dataclass(cls: type[_T]) -> type[_T]:
    """Make `cls` a frozen dataclass and register it as a pytree (see the module docstring)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    jax.tree_util.register_dataclass(
        cls,
        data_fields=[f.name for f in fields if not f.metadata.get(_STATIC, False)],
        meta_fields=[f.name for f in fields if f.metadata.get(_STATIC, False)],
    )
    return cls
