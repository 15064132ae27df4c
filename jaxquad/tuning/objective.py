"""The tuning objective: a study's vehicles flown by its controller with the gains being tuned,
the cost of each flight integrated in the policy's memory, and its gradient from one reverse
pass through `batch_rollout`."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._pytree import pytree_dataclass
from jaxquad.control import GAINS, with_gains
from jaxquad.integrate import batch_rollout
from jaxquad.multirotor.dynamics import hover_state
from jaxquad.multirotor.policy import Policy
from jaxquad.sweep.recorder import _controller, block_vehicles, study_gains, study_wind
from jaxquad.sweep.study import Study, _dtype, nominal_vehicle
from jaxquad.tuning.config import TuneConfig

Array = jax.Array


@pytree_dataclass
class CostMemory:
    """Per-vehicle integrals of the flight so far (leaves ()): the inner policy's memory, the
    softened squared position error (m^2 s), 1 - cos(tilt) (s), the rotors' relative effort
    (s) and the position error itself (m s)."""

    inner: Any
    position: Array
    tilt: Array
    effort: Array
    error: Array


@pytree_dataclass
class Cost(Policy):
    """Flies `policy` and integrates the tuning cost in its memory, once per step, from the
    state at the step's start and the command there (held over the step).

    Attributes:
      policy: the controller (and its wrappers).  reference: the trajectory flown.
      w_hover: () the nominal hover speed, rad/s.  envelope: () m, see `TuneConfig`.
    """

    policy: Any
    reference: Any
    w_hover: Array
    envelope: Array

    def init(self, state0: Any, t0: Array) -> CostMemory:
        zero = jnp.zeros((), state0.pos.dtype)
        return CostMemory(self.policy.init(state0, t0), zero, zero, zero, zero)

    def update(self, memory: CostMemory, t: Array, state: Any, dt: Array) -> CostMemory:
        dtype = state.pos.dtype
        inner = self.policy.update(memory.inner, t, state, dt)
        command = self.policy(inner, t, state)
        offset = state.pos - self.reference.position(t).astype(dtype)
        e2 = jnp.sum(offset**2)
        d2 = self.envelope.astype(dtype) ** 2
        # 1 - cos(tilt) = 1 - _tilt_cos(quat), written so that small tilts keep their digits.
        tilt = 2.0 * (state.quat[0] ** 2 + state.quat[1] ** 2)
        effort = jnp.mean(((command - self.w_hover) / self.w_hover) ** 2)
        return CostMemory(
            inner=inner,
            position=memory.position + dt * d2 * jnp.log1p(e2 / d2),
            tilt=memory.tilt + dt * tilt,
            effort=memory.effort + dt * effort,
            error=memory.error + dt * jnp.sqrt(e2 + 1e-12),  # smooth at 0: finite gradients
        )

    def __call__(self, memory: CostMemory, t: Array, state: Any) -> Array:
        return self.policy(memory.inner, t, state)


@dataclasses.dataclass(frozen=True)
class Coordinates:
    """The tuned gains as one vector theta of log-gains (each axis of each gain)."""

    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]

    @property
    def size(self) -> int:
        return sum(int(np.prod(s, dtype=int)) for s in self.shapes)

    def gains(self, theta: Array) -> dict[str, Array]:
        """Gains of theta (..., size) (traceable): exp of each block."""
        out, at = {}, 0
        for name, shape in zip(self.names, self.shapes, strict=True):
            k = int(np.prod(shape, dtype=int))
            block = jnp.exp(theta[..., at : at + k])
            out[name] = block.reshape(theta.shape[:-1] + shape)
            at += k
        return out

    def theta(self, gains: dict[str, Any]) -> np.ndarray:
        return np.concatenate(
            [np.log(np.asarray(gains[n], np.float64)).reshape(-1) for n in self.names]
        )

    def labels(self) -> list[str]:
        """A name per entry of theta: kx[0], kx[1], ..."""
        out = []
        for name, shape in zip(self.names, self.shapes, strict=True):
            k = int(np.prod(shape, dtype=int))
            out += [name] if not shape else [f"{name}[{i}]" for i in range(k)]
        return out


def coordinates(study: Study, config: TuneConfig) -> Coordinates:
    shapes = GAINS[study.controller]
    return Coordinates(config.parameters, tuple(shapes[n] for n in config.parameters))


def start_gains(study: Study) -> dict[str, np.ndarray]:
    """Every gain of the study's controller as it flies (its [controller] gains over the
    defaults for the nominal vehicle)."""
    return {k: np.asarray(v, np.float64) for k, v in study_gains(study).items()}


def _axes_with_gains(policy: Cost, names: tuple[str, ...]) -> Any:
    """`policy_axes` with the gains `names` per vehicle (axis 0) and the rest as the policy's
    own axes."""
    return with_gains(policy.axes(), dict.fromkeys(names, 0))


def make_objective(
    study: Study, config: TuneConfig, steps: int, derivative: str = "recompute"
) -> Callable[..., Any]:
    """f(theta, inputs) -> (mean cost, per-vehicle parts) of a block of drawn vehicles
    (`jaxquad.sweep.sample_vehicles` leaves) flown for `steps` steps.

    theta: (size,) log-gains shared by every vehicle, or (P, size) P candidates, each flying
    the whole block (the block repeated P times; the mean cost then has shape (P,)).
    """
    nominal = nominal_vehicle(study)
    dtype = nominal.mass.dtype
    coords = coordinates(study, config)
    w_hover = jnp.asarray(float(np.max(np.asarray(hover_state(nominal).rotor_speed))), dtype)
    envelope = jnp.asarray(config.envelope, dtype)
    weights = {k: jnp.asarray(v, dtype) for k, v in config.weights.items()}
    recorder = _controller(study, nominal)  # built eagerly: its defaults are concrete

    def objective(theta: Array, inputs: dict[str, Array]):
        population = theta.ndim == 2
        gains = coords.gains(theta.astype(dtype))
        if population:  # candidate p flies vehicles p * B ... (p + 1) * B - 1
            count = theta.shape[0]
            block = inputs["mass"].shape[0]
            gains = {k: jnp.repeat(v, block, axis=0) for k, v in gains.items()}
            inputs = jax.tree.map(lambda x: jnp.concatenate([x] * count), inputs)
        params, state0, flown = block_vehicles(study, nominal, recorder, inputs)
        cost = Cost(with_gains(flown.policy, gains), recorder.reference, w_hover, envelope)
        axes = _axes_with_gains(cost, coords.names) if population else None
        _, memory = batch_rollout(
            params,
            state0,
            cost,
            study.dt,
            method=study.integrator,
            save="final",
            steps=steps,
            return_memory=True,
            wind=study_wind(study, inputs, dtype),
            policy_axes=axes,
            derivative=derivative,
        )
        per_vehicle = (
            weights["position"] * memory.position
            + weights["tilt"] * memory.tilt
            + weights["effort"] * memory.effort
        )
        parts = {
            "cost": per_vehicle,
            "position": memory.position,
            "tilt": memory.tilt,
            "effort": memory.effort,
            "error": memory.error,
        }
        if population:
            mean = per_vehicle.reshape(theta.shape[0], -1).mean(axis=1)
        else:
            mean = jnp.mean(per_vehicle)
        return mean, parts

    return objective


def input_arrays(study: Study, sample: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The leaves of a drawn sample that the objective reads, in the study's precision."""
    from jaxquad.sweep.recorder import input_leaves

    dtype = _dtype(study)
    return {
        k: np.asarray(sample[k], np.uint32 if k.endswith("_key") else dtype)
        for k in input_leaves(study)
    }
