"""XLA's CPU flags for rollouts, arranged when jaxquad is imported.

XLA:CPU compiles a while loop whose body accesses fewer than
``xla_cpu_small_while_loop_byte_threshold`` bytes (1 KiB by default, from XLA's cost analysis
of one iteration) into one kernel; any larger loop runs its body's kernels one by one through
XLA's thunk executor. At 16 MiB the step loop of each `batch_rollout` block, the loop over the
blocks and the reverse loop of a gradient each become one kernel, which is most of the
rollout's speed on the CPU (`benchmarks/RESULTS.md`, "Fast by default").

The threshold is read from the XLA_FLAGS environment variable once, when JAX starts its
backends, and cannot be given to one `jax.jit` (it is an entry of XLA's
``xla_backend_extra_options`` map, which JAX's ``compiler_options`` cannot set). So
``import jaxquad`` adds `XLA_FLAGS` to the environment when JAX has not started yet:

- a threshold already in XLA_FLAGS is kept (yours wins), as is every other flag there;
- ``JAXQUAD_XLA_FLAGS=0`` in the environment opts out (nothing is added, nothing warned);
- when JAX started before jaxquad was imported, the first CPU rollout warns once, naming the
  line that fixes it.

The flag changes only how XLA:CPU schedules loops; the values computed are the same (tested),
and other programs in the process were measured no slower with it (`benchmarks/RESULTS.md`).
"""

from __future__ import annotations

import os
import warnings

__all__ = ["XLA_FLAGS", "OPT_OUT", "arrange", "use_xla_flags", "small_loops", "warn_if_missing"]

XLA_FLAGS = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=16777216"
OPT_OUT = "JAXQUAD_XLA_FLAGS"  # "0" (or "off", "false", "no"): leave XLA_FLAGS alone
_SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"

_state = {"warned": False}


def jax_started() -> bool:
    """Whether JAX has started its backends (XLA has read XLA_FLAGS)."""
    from jax._src import xla_bridge

    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else True


def opted_out() -> bool:
    return os.environ.get(OPT_OUT, "").strip().lower() in {"0", "off", "false", "no"}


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


def _add() -> str:
    flags = os.environ.get("XLA_FLAGS", "")
    if _SMALL_LOOP_OPTION not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {XLA_FLAGS}".strip()
    return os.environ["XLA_FLAGS"]


def arrange() -> None:
    """Add `XLA_FLAGS` to the environment if JAX has not started and the user did not opt out
    (called by ``import jaxquad``)."""
    if not opted_out() and not jax_started():
        _add()


def use_xla_flags() -> str:
    """Add `jaxquad.XLA_FLAGS` to the XLA_FLAGS environment variable, for XLA to read when
    JAX starts its backends (``import jaxquad`` already does this unless ``JAXQUAD_XLA_FLAGS=0``).
    A small-loop threshold already in XLA_FLAGS is kept (yours wins), as is every other flag.

    Returns the XLA_FLAGS it leaves. Raises RuntimeError when JAX has already started and the
    flags are not in effect (XLA reads XLA_FLAGS once).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if _SMALL_LOOP_OPTION in flags:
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
