"""A vehicle whose state becomes non-finite does not disturb the others: in blocks with
padding, in closed loop, in float32, and through gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxquad as jq

N, BAD, DT, STEPS = 7, 3, 2e-3, 60


@pytest.fixture(scope="module")
def setup():
    with jax.enable_x64(False):
        p = jq.preset("crazyflie", dtype=jnp.float32)
        s0 = jq.hover_state(p.replace(mass=p.mass * jnp.linspace(0.95, 1.05, N)))
        s0 = s0.replace(omega=s0.omega + jnp.array([0.3, -0.2, 0.1], jnp.float32))
        bad = s0.replace(omega=s0.omega.at[BAD].set(jnp.nan))
        yield p, s0, bad, jq.make_se3(p)


@pytest.mark.parametrize("chunk", [None, 4])  # 4: two blocks, the last one padded
def test_a_nan_vehicle_leaves_the_others_bit_for_bit(setup, chunk):
    p, clean, bad, policy = setup
    with jax.enable_x64(False):
        mass = p.mass * jnp.linspace(0.95, 1.05, N)
        run = lambda s: jq.batch_rollout(  # noqa: E731
            p.replace(mass=mass), s, policy, DT, steps=STEPS, save="final", chunk=chunk
        )
        got, want = run(bad), run(clean)
    assert got.pos.dtype == jnp.float32
    finite = np.asarray(jq.is_finite(got))
    assert finite.tolist() == [i != BAD for i in range(N)]
    keep = np.arange(N) != BAD
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a[keep], b[keep]), got, want)


def test_a_nan_vehicle_does_not_poison_the_others_gradients(setup):
    p, clean, bad, _ = setup
    keep = jnp.arange(N) != BAD
    commands = jnp.broadcast_to(1.01 * jq.hover_speed(p), (N, STEPS, 4))

    def loss(k, s):
        # Open loop and Euler steps: what matters is the blocks' reverse pass, not the policy.
        out = jq.batch_rollout(
            p.replace(k_thrust=k), s, commands, DT, method="euler", save="final", chunk=2
        )
        return jnp.sum(jnp.where(keep, out.pos[:, 2], 0.0))

    with jax.enable_x64(False):
        ks = jnp.full(N, p.k_thrust)
        got = jax.grad(loss)(ks, bad)
        want = jax.grad(loss)(ks, clean)
    assert np.all(np.isfinite(np.asarray(got)[np.asarray(keep)]))
    np.testing.assert_array_equal(
        np.asarray(got)[np.asarray(keep)], np.asarray(want)[np.asarray(keep)]
    )
    assert float(jnp.min(jnp.abs(want[keep]))) > 0.0  # the gradient is not trivially zero
