"""The controllers by name, as the command line and the sweep studies name them."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.lqr import LQRHover, make_lqr_hover
from jaxquad.control.pd import make_pd_hover
from jaxquad.control.tracking import make_cascaded, make_se3
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.policy import Policy

Array = jax.Array


def _lqr_at(params: Params, reference: Any = None) -> LQRHover:
    """`make_lqr_hover` at the reference's position and heading at t = 0."""
    if reference is None:
        return make_lqr_hover(params)
    ref = reference(jnp.zeros((), params.mass.dtype))
    return make_lqr_hover(params, ref.pos, float(np.asarray(ref.yaw)))


CONTROLLERS: dict[str, Callable[[Params, Any], Policy]] = {
    "pd": make_pd_hover,
    "cascaded": make_cascaded,
    "se3": make_se3,
    "lqr": _lqr_at,
}


def make_controller(name: str, params: Params, reference: Any = None) -> Policy:
    """The controller `name` ("pd", "cascaded", "se3" or "lqr") for `params`, default gains.

    "pd" holds the reference's altitude and heading only; "lqr" stabilises hover at the
    reference's position and heading at t = 0; "cascaded" and "se3" track the reference.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(CONTROLLERS)})")
    return CONTROLLERS[name](params, reference)
