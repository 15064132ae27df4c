"""Explicit Runge-Kutta steps: a Butcher tableau and the one stepper that serves them all."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad.multirotor.params import Params
from jaxquad.multirotor.rotors import saturate
from jaxquad.multirotor.state import EulerState, State, normalize_quat

__all__ = ["Tableau", "TABLEAUS", "tableau", "rk_step", "finish_step"]


@dataclasses.dataclass(frozen=True)
class Tableau:
    """Butcher tableau of an explicit Runge-Kutta method (lower-triangular `a`)."""

    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[float, ...]


TABLEAUS: dict[str, Tableau] = {
    "euler": Tableau(a=((),), b=(1.0,), c=(0.0,)),
    "rk4": Tableau(
        a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
        b=(1 / 6, 1 / 3, 1 / 3, 1 / 6),
        c=(0.0, 0.5, 0.5, 1.0),
    ),
}


def tableau(method: str) -> Tableau:
    try:
        return TABLEAUS[method]
    except KeyError:
        raise ValueError(f"unknown method {method!r} (choose from {', '.join(TABLEAUS)})") from None


def _same(x: Any) -> Any:
    """The identity (a stage hook that leaves the values as they are)."""
    return x


def _axpy(x: Any, dt: Any, terms: Any) -> Any:
    """x + dt * sum(coef * k) over a pytree, term by term."""
    for coef, k in terms:
        if coef != 0.0:
            x = jax.tree.map(lambda xi, ki, c=coef: xi + (c * dt) * ki, x, k)
    return x


def rk_step(
    field: Callable[[Any, Any], tuple[Any, Any]],
    x: Any,
    t: Any,
    dt: Any,
    method: Tableau,
    between: Callable[[Any], Any] = _same,
    rolled: bool = False,
) -> tuple[Any, Any]:
    """One step of dx/dt = f(t, x), where ``field(t, x) = (f(t, x), aux)``.

    Returns the new x and the aux of the last stage (the command that acted at the end of
    the step). `between` is applied to each stage's state after the first and to each
    stage's derivative (the fast layer's barriers; the identity leaves the values as they are).
    rolled: the stages after the first as one `lax.scan`, for a tableau whose stages each
    read only the stage before (RK4): the stage is traced and compiled once, not once per
    stage; the same arithmetic in the same order (other tableaus run unrolled).
    """
    if rolled and _chained(method):
        return _rolled_step(field, x, t, dt, method, between)
    ks: list[Any] = []
    aux = None
    for i, c_i in enumerate(method.c):
        xi = _axpy(x, dt, zip(method.a[i], ks, strict=False))
        if i > 0:
            xi = between(xi)
        k, aux = field(t + c_i * dt, xi)
        ks.append(between(k))
    return _axpy(x, dt, zip(method.b, ks, strict=True)), aux


def _chained(method: Tableau) -> bool:
    """Whether each stage after the first reads the stage before it alone (and b has no
    zero), so that a scan over the stages carries one stage derivative and the sum."""
    rows = method.a[1:]
    return (
        len(method.c) > 1
        and all(a[-1] != 0.0 and all(v == 0.0 for v in a[:-1]) for a in rows)
        and all(b != 0.0 for b in method.b)
    )


def _rolled_step(field, x, t, dt, method: Tableau, between) -> tuple[Any, Any]:
    def scaled(coefs):  # each stage's coefficient times dt, as the unrolled step rounds it
        return jnp.stack([jnp.asarray(c * dt) for c in coefs])

    a = scaled([row[-1] for row in method.a[1:]])
    b = scaled(method.b)
    c = scaled(method.c)
    k, aux = field(t + c[0], x)
    k = between(k)
    total = jax.tree.map(lambda xi, ki: xi + b[0] * ki, x, k)

    def stage(carry, i):
        k, total, _ = carry
        xi = between(jax.tree.map(lambda xx, kk: xx + a[i - 1] * kk, x, k))
        k, aux = field(t + c[i], xi)
        k = between(k)
        total = jax.tree.map(lambda s, kk: s + b[i] * kk, total, k)
        return (k, total, aux), None

    (_, total, aux), _ = jax.lax.scan(stage, (k, total, aux), jnp.arange(1, len(method.c)))
    return total, aux


def finish_step(params: Params, state: State | EulerState, command: Any) -> State | EulerState:
    """After a step: the quaternion renormalised; for instant rotors, the rotor speeds set to
    the saturated command that acted at the end of the step."""
    if isinstance(state, State):
        state = state.replace(quat=normalize_quat(state.quat))
    if not params.terms.motor_lag:
        state = state.replace(rotor_speed=saturate(params, command).astype(state.rotor_speed.dtype))
    return state
