"""Test configuration: float64 by default; a test asks for float32, or for both precisions
with the `precision` fixture."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

jax.config.update("jax_enable_x64", True)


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
