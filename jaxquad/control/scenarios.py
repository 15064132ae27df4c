"""Built-in open-loop scenarios (rotor speed profiles as functions of time).

Profiles with jumps are `PiecewisePolicy` objects: each step is assigned, at its start, to the
piece that contains its midpoint, and every stage of the step evaluates that piece's formula.
No step samples the far side of a jump, so when the steps line up with the jumps the result
matches an adaptive solver integrated piece by piece to the integrator's full order.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxquad._pytree import pytree_dataclass, static_field
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.rotors import hover_speed

__all__ = ["PiecewisePolicy", "seed004_scenario", "scenario", "SCENARIOS"]

Array = jax.Array


@pytree_dataclass
class PiecewisePolicy(Policy):
    """Open-loop rotor commands made of smooth pieces separated by jumps.

    Attributes:
      breaks: (P-1,) increasing times of the jumps, s.
      hover: (R,) per-rotor offset passed to every piece, rad/s.
      pieces: static tuple of P functions ``piece(t, hover) -> (R,)``.
    """

    breaks: Array
    hover: Array
    pieces: tuple[Callable[[Array, Array], Array], ...] = static_field()

    def init(self, state0, t0):
        return jnp.zeros((), jnp.int32)

    def update(self, memory, t, state, dt):
        midpoint = t + 0.5 * dt
        return jnp.sum(midpoint >= self.breaks.astype(midpoint.dtype)).astype(jnp.int32)

    def __call__(self, memory, t, state):
        hover = self.hover.astype(t.dtype)
        branches = [lambda tt, h, f=f: f(tt, h).astype(t.dtype) for f in self.pieces]
        return jax.lax.switch(memory, branches, t, hover)

    def at(self, t: Array) -> Array:
        """The profile at time t (the piece containing t), outside a rollout."""
        t = jnp.asarray(t)
        index = jnp.sum(t >= self.breaks.astype(t.dtype)).astype(jnp.int32)
        return self(index, t, None)


def _seed_climb(t: Array, hover: Array) -> Array:
    return hover + 70.0 * jnp.sin(2.0 * math.pi * t / 4.0)


def _seed_brake(t: Array, hover: Array) -> Array:
    return hover - 77.0 * jnp.sin(2.0 * math.pi * t / 4.0)


def _seed_hold(t: Array, hover: Array) -> Array:
    return hover + jnp.zeros_like(t)


def seed004_scenario(params: Params) -> PiecewisePolicy:
    """The test profile of the course notes' "+" quadcopter, the same on every rotor:

    w = w_hover + 70 sin(2 pi t / 4) for t < 1 s, w_hover - 77 sin(2 pi t / 4) for
    1 <= t < 2 s, w_hover afterwards, with w_hover = `hover_speed(params)`.
    """
    hover = jnp.broadcast_to(hover_speed(params), (params.num_rotors,))
    return PiecewisePolicy(
        breaks=jnp.array([1.0, 2.0], hover.dtype),
        hover=hover,
        pieces=(_seed_climb, _seed_brake, _seed_hold),
    )


SCENARIOS: dict[str, Callable[[Params], Policy]] = {"seed004": seed004_scenario}


def scenario(name: str, params: Params) -> Policy:
    """The named built-in scenario for a vehicle."""
    from jaxquad.errors import UserError

    if name not in SCENARIOS:
        raise UserError(
            f"--scenario: unknown scenario '{name}' (available: {', '.join(SCENARIOS)})"
        )
    return SCENARIOS[name](params)
