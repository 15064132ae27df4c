"""XLA's CPU flags for rollouts, arranged when jaxquad is imported.

XLA:CPU compiles a while loop whose body accesses fewer than
``xla_cpu_small_while_loop_byte_threshold`` bytes (1 KiB by default, from XLA's cost analysis
of one iteration) into one kernel; any larger loop runs its body's kernels one by one through
XLA's thunk executor. At 16 MiB the step loop of each `batch_rollout` block, the loop over the
blocks and the reverse loop of a gradient each become one kernel, which is most of the
rollout's speed on the CPU (`benchmarks/RESULTS.md`, "Fast by default"). The second flag,
512-bit vectors where the CPU has AVX-512, is one of `jaxquad.COMPILER_OPTIONS`, which reach
only the outermost `jax.jit` of a program: as a flag it reaches a user's own ``jax.jit`` of a
rollout too. (The other option, XLA's elemental fusion emitters, stays out of the flags: it
made optax training loops inside one ``fori_loop`` 1.7-3x slower.)

The threshold is read from the XLA_FLAGS environment variable once, when JAX starts its
backends, and cannot be given to one `jax.jit` (it is an entry of XLA's
``xla_backend_extra_options`` map, which JAX's ``compiler_options`` cannot set). So
``import jaxquad`` adds `XLA_FLAGS` to the environment when JAX has not started yet:

- a flag already in XLA_FLAGS is kept (yours wins: a threshold or a vector width of your
  own), as is every other flag there;
- ``JAXQUAD_XLA_FLAGS=0`` in the environment opts out (nothing is added, nothing warned);
- when JAX started before jaxquad was imported, the first CPU rollout warns once, naming the
  line that fixes it.

The flag changes only how XLA:CPU schedules loops; the values computed are the same (tested),
and other programs in the process were measured no slower with it (`benchmarks/RESULTS.md`).
"""

from __future__ import annotations

import os
import types
import warnings
from collections.abc import Mapping
from typing import Any

__all__ = [
    "COMPILER_OPTIONS",
    "XLA_FLAGS",
    "OPT_OUT",
    "arrange",
    "use_xla_flags",
    "small_loops",
    "warn_if_missing",
]

_SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
# (name looked for in the user's XLA_FLAGS, the flag added when it is absent)
_FLAGS = (
    (_SMALL_LOOP_OPTION, f"--xla_backend_extra_options={_SMALL_LOOP_OPTION}=16777216"),
    ("--xla_cpu_prefer_vector_width", "--xla_cpu_prefer_vector_width=512"),
)
XLA_FLAGS = " ".join(flag for _, flag in _FLAGS)
OPT_OUT = "JAXQUAD_XLA_FLAGS"  # "0" (or "off", "false", "no"): leave XLA_FLAGS alone

_state = {"warned": False}

# XLA options for the top-level `jax.jit` of a program built on jaxquad
# (``jax.jit(f, compiler_options=jaxquad.COMPILER_OPTIONS)``; JAX accepts compiler options on
# the outermost jit only). `batch_rollout` called outside any trace compiles with them, as do
# jaxquad's own programs (the sweep, identification, the benchmark); a rollout inside your
# own jit cannot carry them. Only XLA's CPU compiler reads them:
# - XLA's elemental fusion emitters instead of its MLIR ones: rollouts compile in less time
#   and their kernels run as fast (as a flag they slowed optax loops, so they are not one);
# - 512-bit vectors where the CPU has them (AVX-512; XLA prefers 256 bits): faster RK4.
# Neither changes the states computed. Measurements: benchmarks/RESULTS.md, "Measurements
# behind the code's choices". Read-only: copy it to change it.
COMPILER_OPTIONS: Mapping[str, Any] = types.MappingProxyType(
    {"xla_cpu_use_fusion_emitters": False, "xla_cpu_prefer_vector_width": 512}
)


def jax_started() -> bool:
    """Whether JAX has started its backends (XLA has read XLA_FLAGS)."""
    from jax._src import xla_bridge

    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else True


def opted_out(variable: str = OPT_OUT) -> bool:
    """Whether the environment variable turns something of jaxquad's off ("0", "off", ...)."""
    return os.environ.get(variable, "").strip().lower() in {"0", "off", "false", "no"}


def small_loops() -> bool:
    """Whether XLA_FLAGS raise XLA's small-loop threshold to a `batch_rollout` block's step
    loop (at least 1 MiB; a block of 128 vehicles needs about 0.6 MB)."""
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if flag.startswith("--xla_backend_extra_options="):
            for item in flag.split("=", 1)[1].split(","):
                key, _, value = item.partition("=")
                if key.strip() == _SMALL_LOOP_OPTION:
                    try:
                        return int(value) >= 1 << 20
                    except ValueError:
                        return False
    return False


def _missing(flags: str) -> list[str]:
    """jaxquad's flags whose setting `flags` (the user's XLA_FLAGS) does not name."""
    return [flag for name, flag in _FLAGS if name not in flags]


def _add() -> str:
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join([flags, *_missing(flags)]).strip()
    return os.environ["XLA_FLAGS"]


def arrange() -> None:
    """Add `XLA_FLAGS` to the environment if JAX has not started and the user did not opt out
    (called by ``import jaxquad``)."""
    if not opted_out() and not jax_started():
        _add()


def use_xla_flags() -> str:
    """Add `jaxquad.XLA_FLAGS` to the XLA_FLAGS environment variable, for XLA to read when
    JAX starts its backends (``import jaxquad`` already does this unless ``JAXQUAD_XLA_FLAGS=0``).
    A flag already in XLA_FLAGS is kept (yours wins), as is every other flag.

    Returns the XLA_FLAGS it leaves. Raises RuntimeError when JAX has already started and the
    flags are not in effect (XLA reads XLA_FLAGS once).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if not _missing(flags):
        return flags
    if jax_started():
        raise RuntimeError(
            "jaxquad.use_xla_flags(): JAX has already started its backends, so XLA has read "
            "XLA_FLAGS; call it before JAX runs anything, or start Python with "
            f"XLA_FLAGS='{XLA_FLAGS}'"
        )
    return _add()


def warn_if_missing() -> None:
    """Warn once per process when rollouts run on the CPU without the flags (JAX started
    before ``import jaxquad``, or XLA_FLAGS was overwritten after it), unless opted out."""
    if _state["warned"] or opted_out() or small_loops():
        return
    import jax

    if jax.default_backend() != "cpu":
        return
    _state["warned"] = True
    warnings.warn(
        "jaxquad: XLA started without jaxquad's CPU loop flags, so rollouts run several times "
        "slower; put `import jaxquad` before any code that runs JAX (or start Python with "
        f"XLA_FLAGS='{XLA_FLAGS}'); set {OPT_OUT}=0 to silence this",
        RuntimeWarning,
        stacklevel=3,
    )
