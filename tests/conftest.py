"""Test configuration: float64 by default; a test asks for float32, or for both precisions
with the `precision` fixture."""

import dataclasses
import os
from pathlib import Path

# One persistent compilation cache for the run's workers and the processes the tests start:
# many tests compile the same programs, and compiling is most of the suite's time.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).parent.parent / ".pytest_cache" / "jax")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
# The tests check what the code computes, not how fast it runs (the benchmarks measure the
# default path): LLVM's optimisation level 0 halves the compile time that dominates the suite.
# Children started with `helpers.child_json` (the XLA-flag tests) start from a clean XLA_FLAGS.
_OPT = "--xla_backend_optimization_level=0"
if _OPT.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_OPT}".strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)


@dataclasses.dataclass(frozen=True)
class Precision:
    dtype: object
    x64: bool

    def tol(self, float64: float, float32: float) -> float:
        """The tolerance of this precision: each test states both."""
        return float64 if self.x64 else float32


@pytest.fixture(params=["float64", "float32"])
def precision(request):
    """Run the test in float64 and in float32 (what a user gets by default, x64 off)."""
    x64 = request.param == "float64"
    with jax.enable_x64(x64):
        yield Precision(jnp.float64 if x64 else jnp.float32, x64)
