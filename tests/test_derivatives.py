"""Every way a user differentiates a rollout gives the derivative that finite differences give:
with respect to the command array, forward mode (`jax.jacfwd`) through `rollout` and
`batch_rollout`, `vmap` of a gradient, and in float32."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxquad as jq

DT, STEPS = 1e-3, 60


def _vehicle():
    """The crazyflie (motor lag, rotor drag) turning and climbing: every term acts."""
    p = jq.preset("crazyflie")
    s0 = jq.hover_state(p).replace(
        vel=jnp.array([0.3, -0.2, 0.1]), omega=jnp.array([0.5, -0.4, 0.3])
    )
    w = jq.hover_speed(p)
    commands = w * (1.0 + 0.05 * jnp.sin(jnp.arange(STEPS)[:, None] * 0.1 + jnp.arange(4)))
    return p, s0, commands


def _final(p, s0, commands, method="euler"):
    # Euler unless the stages matter: the derivative paths do not depend on the tableau.
    final = jq.rollout(p, s0, commands, DT, method=method, save="final")
    return jnp.concatenate([final.pos, final.quat, final.omega])


def _central(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def test_gradient_with_respect_to_the_commands_matches_finite_differences():
    p, s0, commands = _vehicle()
    loss = lambda c: jnp.sum(_final(p, s0, c) ** 2)  # noqa: E731
    grad = jax.grad(loss)(commands)
    assert grad.shape == commands.shape
    for k, r in [(0, 0), (17, 2), (STEPS - 1, 3), (40, 1)]:
        e = jnp.zeros_like(commands).at[k, r].set(1.0)
        fd = (loss(commands + 1e-2 * e) - loss(commands - 1e-2 * e)) / 2e-2
        assert float(grad[k, r]) == pytest.approx(float(fd), rel=1e-5, abs=1e-12), (k, r)


def test_forward_mode_equals_reverse_mode_and_finite_differences():
    p, s0, commands = _vehicle()
    of_k = lambda k: _final(p.replace(k_thrust=k), s0, commands, "rk4")  # noqa: E731
    forward = jax.jacfwd(of_k)(p.k_thrust)
    reverse = jax.jacrev(of_k)(p.k_thrust)
    np.testing.assert_allclose(forward, reverse, rtol=1e-9, atol=1e-9 * np.abs(reverse).max())
    fd = _central(of_k, p.k_thrust, 1e-6 * p.k_thrust)
    np.testing.assert_allclose(forward, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_forward_mode_through_batch_rollout_is_per_vehicle():
    p, s0, commands = _vehicle()
    n = 3
    ks = p.k_thrust * jnp.array([0.95, 1.0, 1.05])
    s0s = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), s0)
    cmds = jnp.broadcast_to(commands, (n, *commands.shape))

    def heights(k):
        out = jq.batch_rollout(p.replace(k_thrust=k), s0s, cmds, DT, method="euler", save="final")
        return out.pos[:, 2]

    jac = jax.jacfwd(heights)(ks)
    assert jac.shape == (n, n)
    np.testing.assert_allclose(jac - jnp.diag(jnp.diag(jac)), 0.0, atol=0.0)  # independent
    one = [jax.grad(lambda k: _final(p.replace(k_thrust=k), s0, commands)[2])(k) for k in ks]
    np.testing.assert_allclose(jnp.diag(jac), jnp.stack(one), rtol=1e-9)


def test_vmap_of_a_gradient_equals_each_gradient():
    p, s0, commands = _vehicle()
    grad = jax.grad(lambda m: _final(p.replace(mass=m), s0, commands)[2])
    masses = p.mass * jnp.array([0.9, 1.1])
    batched = jax.vmap(grad)(masses)
    np.testing.assert_allclose(batched, jnp.stack([grad(m) for m in masses]), rtol=1e-10)


def test_hover_state_batches_over_any_parameter():
    p = jq.preset("crazyflie")
    ks = p.k_thrust * jnp.array([0.9, 1.0, 1.1])
    s = jq.hover_state(p.replace(k_thrust=ks))  # the mass stays shared
    assert s.rotor_speed.shape == (3, 4) and s.pos.shape == (3, 3)
    np.testing.assert_allclose(s.rotor_speed[:, 0], jnp.sqrt(p.mass * p.gravity / (4 * ks)))


def test_float32_gradient_is_close_to_float64():
    with jax.enable_x64(False):
        p32 = jq.preset("crazyflie", dtype=jnp.float32)
        s32 = jq.hover_state(p32)
        c32 = jnp.full((STEPS, 4), 1.02 * jq.hover_speed(p32), jnp.float32)
        g32 = jax.grad(
            lambda k: jq.rollout(
                p32.replace(k_thrust=k), s32, c32, DT, method="euler", save="final"
            ).pos[2]
        )(p32.k_thrust)
    assert g32.dtype == jnp.float32
    p64 = jq.preset("crazyflie", dtype=jnp.float64)
    s64 = jq.hover_state(p64)
    c64 = jnp.full((STEPS, 4), 1.02 * jq.hover_speed(p64))
    g64 = jax.grad(
        lambda k: jq.rollout(
            p64.replace(k_thrust=k), s64, c64, DT, method="euler", save="final"
        ).pos[2]
    )(p64.k_thrust)
    assert float(g32) == pytest.approx(float(g64), rel=1e-3)
