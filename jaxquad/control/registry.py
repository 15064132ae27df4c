"""The controllers by name, as the command line and the sweep studies name them."""

from __future__ import annotations

import dataclasses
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


#: The gains of each controller by name and their shapes (what `with_gains`, a study's
#: ``[controller] gains`` and `jaxquad tune` set). LQR's gain follows from its weights.
GAINS: dict[str, dict[str, tuple[int, ...]]] = {
    "pd": {"kp_z": (), "kd_z": (), "kp_att": (3,), "kd_att": (3,)},
    "cascaded": {"kx": (3,), "kv": (3,), "ki": (3,), "kp_att": (3,), "kd_att": (3,)},
    "se3": {"kx": (3,), "kv": (3,), "ki": (3,), "kR": (3,), "kOmega": (3,)},
    "lqr": {},
}

_CLASSES = {"pd": "PDHover", "cascaded": "Cascaded", "se3": "SE3", "lqr": "LQRHover"}


def controller_name(policy: Any) -> str:
    """The registry name of the controller inside `policy`, found through the ``policy``
    fields of its wrappers (sample and hold, measurements, recorders)."""
    while type(policy).__name__ not in _CLASSES.values():
        if not hasattr(policy, "policy"):
            raise ValueError(f"no controller in {type(policy).__name__}")
        policy = policy.policy
    return next(k for k, v in _CLASSES.items() if v == type(policy).__name__)


def _controller_of(policy: Any) -> Any:
    while type(policy).__name__ not in _CLASSES.values():
        policy = policy.policy
    return policy


def with_gains(policy: Any, gains: dict[str, Any]) -> Any:
    """`policy` with gains replaced: the first controller found through the ``policy`` fields
    of its wrappers (sample and hold, measurements, recorders) gets ``replace(**gains)``,
    each value broadcast to the gain's shape. Works on any pytree of the same structure (an
    axes tree for `batch_rollout`'s ``policy_axes``, say)."""
    if type(policy).__name__ in _CLASSES.values():
        name = controller_name(policy)
        shapes = GAINS[name]
        unknown = [k for k in gains if k not in shapes]
        if unknown:
            raise ValueError(f"{name} has no gain {unknown[0]!r} (its gains: {', '.join(shapes)})")
        return dataclasses.replace(policy, **gains)
    if not hasattr(policy, "policy"):
        raise ValueError(f"no controller in {type(policy).__name__}")
    return dataclasses.replace(policy, policy=with_gains(policy.policy, gains))


def gains_of(policy: Any) -> dict[str, np.ndarray]:
    """The gains of the controller inside `policy` (see `with_gains`), as NumPy arrays."""
    name = controller_name(policy)
    inner = _controller_of(policy)
    return {k: np.asarray(getattr(inner, k)) for k in GAINS[name]}


def make_controller(name: str, params: Params, reference: Any = None) -> Policy:
    """The controller `name` ("pd", "cascaded", "se3" or "lqr") for `params`, default gains.

    "pd" holds the reference's altitude and heading only; "lqr" stabilises hover at the
    reference's position and heading at t = 0; "cascaded" and "se3" track the reference.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(CONTROLLERS)})")
    return CONTROLLERS[name](params, reference)
