"""Setup helpers called from eager code run as one compiled program (`jaxquad._eager`);
under a trace they are the plain code, and arguments jit cannot take fall back to it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxquad as jq
from jaxquad._eager import one_program
from jaxquad.control.tracking import make_se3
from jaxquad.trajectory.flatness import inverse_dynamics


def _close(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)


def test_inverse_dynamics_from_eager_code_is_one_program_and_the_plain_code_under_jit():
    """New values reuse the one program, with the plain code's values; under the caller's
    jit the helper's operations join the caller's program (its own cache does not grow)."""
    p = jq.preset("crazyflie")
    lap = jq.circle(2.0, 1.0, 6.0)
    inverse_dynamics(p, lap(0.1))
    compiled = inverse_dynamics.program._cache_size()
    assert compiled >= 1
    heavy = p.replace(mass=p.mass * 1.1)
    out = jq.inverse_dynamics(heavy, lap(0.7))
    assert inverse_dynamics.program._cache_size() == compiled
    assert float(out.thrust) > float(jq.inverse_dynamics(p, lap(0.7)).thrust)  # mass counts

    def thrust(m):
        return jq.inverse_dynamics(p.replace(mass=m), lap(0.7)).thrust

    # the plain code inside the caller's jit, whose program holds it
    _close(out, jax.jit(lambda m: jq.inverse_dynamics(p.replace(mass=m), lap(0.7)))(heavy.mass))
    # the derivative through it: the thrust along a fixed path is linear in the mass
    np.testing.assert_allclose(jax.jit(jax.grad(thrust))(p.mass), out.thrust / heavy.mass)
    assert inverse_dynamics.program._cache_size() == compiled


def test_a_feedforward_table_from_eager_code_is_one_program_for_new_values():
    """feedforward_table (rows and rule static) reuses its program for a new vehicle and
    trajectory of the same shapes, and under the caller's jit gives the same table."""
    from jaxquad.trajectory.flatness import _feedforward_table

    p = jq.preset("seed004")
    table = jq.feedforward_table(p, jq.circle(2.0, 1.0, 6.0), 2e-3, 11)
    compiled = _feedforward_table.program._cache_size()
    assert compiled >= 1
    heavy, wide = p.replace(mass=p.mass * 1.2), jq.circle(3.0, 1.0, 6.0)
    again = jq.feedforward_table(heavy, wide, 2e-3, 11)
    assert _feedforward_table.program._cache_size() == compiled
    assert not np.allclose(np.asarray(again.commands), np.asarray(table.commands))
    traced = jax.jit(lambda q, tr: jq.feedforward_table(q, tr, 2e-3, 11))(heavy, wide)
    _close(again, traced)
    assert _feedforward_table.program._cache_size() == compiled


def test_a_controller_built_from_eager_code_is_one_program_with_static_options():
    """make_se3 with rate= (static: it picks SampleAndHold) compiles once for new params."""
    p = jq.preset("crazyflie")
    held = make_se3(p, rate=250.0)
    compiled = make_se3.program._cache_size()
    assert compiled >= 1
    again = make_se3(p.replace(mass=p.mass * 0.9), rate=250.0)
    assert make_se3.program._cache_size() == compiled
    assert type(held).__name__ == "SampleAndHold" and float(held.period) == 1 / 250.0
    _close(again, make_se3.__wrapped__(p.replace(mass=p.mass * 0.9), rate=250.0))
    np.testing.assert_allclose(again.policy.params.mass, 0.9 * p.mass, rtol=1e-12)
    with pytest.raises(ValueError, match="rate must be a positive number"):  # its own message
        make_se3(p, rate=np.array(250.0))


def test_one_program_falls_back_to_the_plain_function_for_arguments_jit_cannot_take():
    """A string outside the static names, or a plain Python callable, runs the function as
    written (no compile); static names given positionally or by keyword compile."""
    calls = []

    def scale(x, how, factor=2.0):
        calls.append(isinstance(x, jax.core.Tracer))
        return how(x) * factor if callable(how) else jnp.asarray(x) * factor

    plain = one_program(scale)
    assert float(plain(3.0, lambda v: v + 1.0)) == 8.0 and calls[-1] is False
    assert float(plain(3.0, "double")) == 6.0 and calls[-1] is False
    assert plain.program._cache_size() == 0

    static = one_program(scale, static_argnames=("how",))
    assert float(static(3.0, "double")) == 6.0 and calls[-1] is True
    assert float(static(4.0, how="double")) == 8.0
    assert static.program._cache_size() == 2  # positional and keyword calls key differently
    assert float(static(3.0, [1.0], factor=1.0)) == 3.0  # an unhashable static value
    assert calls[-1] is False and static.program._cache_size() == 2
