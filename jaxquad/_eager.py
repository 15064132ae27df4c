"""Setup helpers called from eager code run as one compiled program.

Called outside any JAX trace, a function of jax.numpy operations runs op by op: each
operation is compiled on its first use and dispatched on its own, so a helper of a few
hundred operations (inverse dynamics, a controller's default gains) takes seconds on its
first call and tens of milliseconds on each later one. `one_program` compiles such a helper
as one program (with `jaxquad.COMPILER_OPTIONS`: it is the outermost jit) when it is called
from eager code, and leaves it as written under a trace, where its operations join the
caller's program as before (benchmarks/RESULTS.md, "Setup helpers as one program").
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import jax
import numpy as np

from jaxquad._xla_flags import COMPILER_OPTIONS

F = TypeVar("F", bound=Callable[..., Any])

_ARRAY_LIKE = (jax.Array, np.ndarray, np.generic, bool, int, float, complex)


def outside_traces(*args: Any) -> bool:
    """Whether a call runs outside every JAX trace (no jit, grad or vmap around it, no tracer
    among `args`): its jit is then the program's outermost."""
    from jax._src import core

    clean = getattr(core, "trace_state_clean", None)
    if clean is None or not clean():
        return False
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args))


def one_program(fn: F | None = None, *, static_argnames: Sequence[str] = ()) -> Any:
    """`fn`, compiled as one program when called from eager code with array-like arguments;
    under a trace, or with an argument jit cannot take (a plain Python callable, a string
    outside `static_argnames`, an unhashable static value), `fn` as written. The jitted
    function is ``.program``."""
    if fn is None:
        return functools.partial(one_program, static_argnames=static_argnames)
    static = tuple(static_argnames)
    program = jax.jit(fn, static_argnames=static, compiler_options=dict(COMPILER_OPTIONS))
    positional = [
        p.name
        for p in inspect.signature(fn).parameters.values()
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
    ]
    static_at = {i for i, name in enumerate(positional) if name in static}

    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        traced, fixed = [], []  # the arguments jit traces, and its static ones
        for i, a in enumerate(args):
            (fixed if i in static_at else traced).append(a)
        for k, v in kwargs.items():
            (fixed if k in static else traced).append(v)
        leaves = jax.tree.leaves(traced)
        if (
            all(isinstance(x, _ARRAY_LIKE) for x in leaves)
            and _hashable(fixed)
            and outside_traces(leaves)
        ):
            return program(*args, **kwargs)
        return fn(*args, **kwargs)

    call.program = program  # type: ignore[attr-defined]
    return call


def _hashable(values: list[Any]) -> bool:
    # an unhashable static value (an array given as `rate`) gets fn's own error, not jit's
    try:
        for value in values:
            hash(value)
    except TypeError:
        return False
    return True
