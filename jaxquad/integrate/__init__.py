"""Fixed-step integration: explicit Runge-Kutta steps and rollouts over `lax.scan`.

An integrator is a Butcher tableau; one stepper serves them all (`jaxquad.integrate.rk`). After each
step the quaternion is renormalised and, for instant rotors, the rotor speeds are set to the
saturated command that acted at the end of the step. The rollouts run the plain physics
through the fast layer (`jaxquad.fast`): the same values as ``jax.vmap`` of a plain scan.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad import _xla_flags
from jaxquad import fast as _fast
from jaxquad.fast import (
    DEFAULT_CHUNK,
    DERIVATIVE_CHUNK,
    DERIVATIVES,
    SMALL_LOOP_CHUNK,
    params_axes,
)
from jaxquad.integrate.rk import TABLEAUS, Tableau, tableau
from jaxquad.multirotor.dynamics import inverse_inertia
from jaxquad.multirotor.params import Params, leaf_ndims
from jaxquad.multirotor.policy import Policy, as_policy, policy_batched_leaves
from jaxquad.multirotor.state import EulerState, State
from jaxquad.wind import Wind, as_wind, check_wind, for_step

__all__ = [
    "COMPILER_OPTIONS",
    "XLA_FLAGS",
    "use_xla_flags",
    "Tableau",
    "TABLEAUS",
    "step",
    "rollout",
    "batch_rollout",
    "is_finite",
    "params_axes",
    "DERIVATIVES",
    "DEFAULT_CHUNK",
    "SMALL_LOOP_CHUNK",
    "DERIVATIVE_CHUNK",
]

Array = jax.Array

# XLA options for the top-level `jax.jit` of a program built on jaxquad (see
# `jaxquad._xla_flags.COMPILER_OPTIONS`).
COMPILER_OPTIONS = _xla_flags.COMPILER_OPTIONS

# XLA's CPU loop flags (arranged by ``import jaxquad``; see `jaxquad._xla_flags`).
XLA_FLAGS = _xla_flags.XLA_FLAGS
use_xla_flags = _xla_flags.use_xla_flags


def step(
    params: Params,
    state: State | EulerState,
    command: Array | Policy | Callable[[Array, Any], Array],
    dt: float | Array,
    *,
    method: str = "rk4",
    t: float | Array = 0.0,
    wind: Wind | Array | Callable[[Array, Array], Array] | None = None,
) -> State | EulerState:
    """Advance one vehicle by one step of length dt.

    Args:
      params: the vehicle.
      state: `State` or `EulerState`.
      command: (R,) rotor speed commands held over the step, or a memoryless function
        ``f(t, state) -> (R,)`` evaluated at every stage, or a `Policy` started afresh at t
        (for a policy with memory over many steps use `rollout`).
      dt: step length, s.
      method: "rk4" or "euler".
      t: time at the start of the step (for a function command).
      wind: the air's velocity (see `rollout`); a model with memory starts afresh at t.
    """
    _check_inputs("step", params, state, command, dt, t, batched=False, steps=False)
    _check_method("step", method)
    dtype = state.pos.dtype
    if isinstance(command, Policy) or callable(command):
        command = as_policy(command)
    else:
        command = jnp.asarray(command, dtype)
    air = _air("step", wind, dt, None, dtype)
    return _step_jit(params, state, command, dt, t, air, method=method)


@functools.partial(jax.jit, static_argnames=("method",))
def _step_jit(params, state, command, dt, t, air, *, method):
    # One jitted step: called in a Python loop, op-by-op dispatch cost milliseconds a step.
    method_ = tableau(method)
    dtype = state.pos.dtype
    dt = jnp.asarray(dt, dtype)
    t = jnp.asarray(t, dtype)
    if isinstance(command, Policy):
        memory = command.update(command.init(state, t), t, state, dt)

        def fn(tt, s):
            return command(memory, tt, s)
    else:

        def fn(tt, s):
            return command

    if air is None:
        return _fast.plain_step(params, inverse_inertia(params), state, fn, t, dt, method_)
    air = air.prepare(t, dt, 1)
    air_memory = air.init(t)

    def air_fn(tt, s):
        return air(air_memory, tt, s.pos)

    return _fast.plain_step(params, inverse_inertia(params), state, fn, t, dt, method_, air_fn)


_STATE_WIDTHS = {"pos": 3, "vel": 3, "quat": 4, "euler": 3, "omega": 3}


def _check_method(name: str, method: Any) -> None:
    """The integrator's name, checked before tracing (a one-line error naming the function)."""
    try:
        tableau(method)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{name}: {exc}") from None


def _check_inputs(
    name: str,
    params: Params,
    state0: Any,
    commands: Any,
    dt: Any,
    t0: Any,
    batched: bool,
    steps: bool = True,
) -> None:
    """Shapes of the state, the parameters and a command array, and a concrete dt and t0,
    checked before tracing: a one-line error naming the argument instead of a failure inside
    the compiled step (shapes are static, so traced inputs are checked too; traced values
    are not read). steps: commands carry a time axis (False: `step`'s one command (R,))."""
    if not isinstance(state0, (State, EulerState)):
        raise TypeError(
            f"{name}: state0 must be a jaxquad State or EulerState, got {type(state0).__name__}"
        )
    rotors = int(jnp.shape(params.rotor_positions)[-2])
    n = None
    for field in dataclasses.fields(state0):
        shape = tuple(jnp.shape(getattr(state0, field.name)))
        width = rotors if field.name == "rotor_speed" else _STATE_WIDTHS[field.name]
        if batched and (len(shape) != 2 or shape[1] != width):
            raise ValueError(
                f"{name}: state0.{field.name} has shape {shape}, expected (N, {width}): "
                "one row per vehicle"
            )
        if not batched and shape != (width,):
            raise ValueError(
                f"{name}: state0.{field.name} has shape {shape}, expected ({width},) for one "
                "vehicle (batch_rollout flies many)"
            )
        if batched and n is None:
            n = shape[0]
        elif batched and shape[0] != n:
            raise ValueError(
                f"{name}: state0.{field.name} has {shape[0]} vehicles, state0.pos has {n}"
            )
    for key, nd in leaf_ndims().items():
        shape = tuple(jnp.shape(getattr(params, key)))
        if len(shape) > nd and (not batched or len(shape) != nd + 1 or shape[0] != n):
            per = f"one value per vehicle needs a leading axis of the {n} vehicles"
            raise ValueError(
                f"{name}: params.{key} has shape {shape}; "
                + (per if batched else f"{name} takes one vehicle's parameters")
            )
    if commands is not None and not (isinstance(commands, Policy) or callable(commands)):
        shape = tuple(jnp.shape(commands))
        if not steps:
            want, arg, axes = (rotors,), "command", ""
        else:
            want = (n, "T", rotors) if batched else ("T", rotors)
            arg = "commands"
            axes = " (vehicles, steps, rotors)" if batched else " (steps, rotors)"
        if len(shape) != len(want) or any(
            w != "T" and s != w for s, w in zip(shape, want, strict=True)
        ):
            spelled = "(" + ", ".join(str(w) for w in want) + ("," if len(want) == 1 else "") + ")"
            raise ValueError(f"{name}: {arg} has shape {shape}, expected {spelled}{axes}")
    for arg, value, positive in (("dt", dt, True), ("t0" if steps else "t", t0, False)):
        if isinstance(value, jax.core.Tracer):
            continue
        v = np.asarray(value)
        if not np.all(np.isfinite(v)) or (positive and v.ndim == 0 and v <= 0):
            what = "a positive, finite step" if positive else "a finite time"
            raise ValueError(f"{name}: {arg} must be {what} in seconds, got {value!r}")


def _air(name: str, wind: Any, dt: Any, vehicles: int | None, dtype: Any) -> Wind | None:
    """The rollout's wind model for steps of dt, checked (`jaxquad.wind.check_wind`)."""
    air = for_step(as_wind(wind), dt)
    check_wind(name, air, vehicles, dtype)
    return air


def _policy_or_commands(name: str, commands: Any, steps: int | None, save: Any, time_axis: int):
    """(policy, command array, steps) of a rollout's `commands` argument, checked against
    `steps` and `save` before tracing."""
    if steps is not None and (
        isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1
    ):
        raise ValueError(f"{name}: steps must be a positive integer, got {steps!r}")
    if isinstance(commands, Policy) or callable(commands):
        if steps is None:
            raise ValueError(f"{name}: a policy needs steps=T (the number of steps)")
        policy, cmd = as_policy(commands), None
    else:
        cmd = commands
        n = jnp.shape(commands)[time_axis]
        if n < 1:
            raise ValueError(f"{name}: commands has no steps (axis {time_axis} is empty)")
        if steps is not None and steps != n:
            raise ValueError(
                f"{name}: steps={steps} but commands has {n} steps along axis {time_axis}"
            )
        steps, policy = n, None
    _fast.save_every(save, steps)
    return policy, cmd, steps


def _check_attitude(name: str, policy: Policy | None, state0: Any, batched: bool) -> None:
    """A policy that reads `state.quat`, given an `EulerState`: a one-line error naming the
    conversion, before tracing (jaxquad's controllers fly either form; a user's policy may
    not). Any other failure of this one trace is left to the rollout, which reports it."""
    if policy is None or not isinstance(state0, EulerState):
        return
    one = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(jnp.shape(x)[1:] if batched else jnp.shape(x), x.dtype),
        state0,
    )

    def run(state):
        t = jnp.zeros((), state.pos.dtype)
        memory = policy.update(policy.init(state, t), t, state, t)
        return policy(memory, t, state)

    try:
        jax.eval_shape(run, one)
    except AttributeError as e:
        if "EulerState" not in str(e):
            return
        raise ValueError(
            f"{name}: the policy {type(policy).__name__} needs a quaternion State, got an "
            "EulerState (convert it with jaxquad.to_quat_state)"
        ) from None
    except Exception:  # noqa: BLE001  (the rollout reports anything else)
        return


def rollout(
    params: Params,
    state0: State | EulerState,
    commands: Array | Policy | Callable[[Array, Any], Array],
    dt: float | Array,
    *,
    method: str = "rk4",
    save: str | int = "all",
    steps: int | None = None,
    t0: float | Array = 0.0,
    return_memory: bool = False,
    derivative: str = "auto",
    wind: Wind | Array | Callable[[Array, Array], Array] | None = None,
) -> State | EulerState | tuple[State | EulerState, Any]:
    """Integrate one vehicle over a sequence of steps (jitted, `lax.scan`).

    Args:
      params: the vehicle.
      state0: initial `State` (or `EulerState`).
      commands: (T, R) rotor speed commands, row k held over step k (zero-order hold); or a
        policy, ``f(t, state) -> (R,)`` or a `Policy` with memory, evaluated at every stage.
      dt: step length, s.
      method: "rk4" or "euler".
      save: "all" (T+1 states, leaves gain a leading time axis), "final" (the last state), or
        an integer k (every k-th state from the first, T/k + 1 states; T a multiple of k).
      steps: number of steps T; required for a policy, taken from `commands` otherwise.
      t0: time of `state0`, s.
      return_memory: also return the policy's memory after the last step (`()` for
        commands or a memoryless function): ``states, memory = rollout(...)``.
      derivative: how `jax.grad`, `jax.jvp` and the rest differentiate the rollout.
        "recompute": jaxquad's rule, each step recomputed from its stored state in the
        reverse pass and its derivative code traced in a form that transposes to few large
        kernels; it sees only values that are leaves of params, state0, commands or the
        policy pytree. "direct": JAX differentiates the forward step as written (each step
        checkpointed), correct also for a function that closes over values being
        differentiated, and slower. "auto" (default): "recompute", unless the policy closes
        over traced values (found by tracing it once), then "direct"; "recompute" refuses
        such a policy.

    Returns:
      The saved states. A vehicle whose state becomes non-finite keeps integrating to NaN;
      `is_finite` flags it.
    """
    _check_inputs("rollout", params, state0, commands, dt, t0, batched=False)
    _check_method("rollout", method)
    policy, cmd, steps = _policy_or_commands("rollout", commands, steps, save, time_axis=0)
    _check_attitude("rollout", policy, state0, False)
    air = _air("rollout", wind, dt, None, state0.pos.dtype)
    return _fast.scan_rollout_jit(
        params,
        state0,
        cmd,
        policy,
        dt,
        t0,
        air,
        method=method,
        save=save,
        steps=steps,
        memory=bool(return_memory),
        derivative=_fast.derivative_rule(derivative, policy, state0, t0, dt, False, air),
    )


def batch_rollout(
    params: Params,
    state0: State | EulerState,
    commands: Array | Policy | Callable[[Array, Any], Array],
    dt: float | Array,
    *,
    method: str = "rk4",
    save: str | int = "all",
    steps: int | None = None,
    t0: float | Array = 0.0,
    chunk: int | str | None = "auto",
    return_memory: bool = False,
    derivative: str = "auto",
    mesh: jax.sharding.Mesh | None = None,
    wind: Wind | Array | Callable[[Array, Array], Array] | None = None,
    policy_axes: Any = None,
) -> State | EulerState | tuple[State | EulerState, Any]:
    """`rollout` for N vehicles at once.

    Leaves of `state0` carry a leading batch axis N, and so do `commands` ((N, T, R)) when
    they are an array. A policy flies every vehicle, except for its leaves that carry a
    leading batch axis N (one value per vehicle: gains, the noise keys of
    `jaxquad.sensors.Measured`), which `policy_axes` names as `jax.vmap`'s ``in_axes``
    would (a pytree prefix of the policy, 0 or None; default ``policy.axes()``, which
    finds the per-vehicle keys of a `Measured` policy). Leaves of `params` may carry the
    batch axis (one parameter set per vehicle) or not (shared). Results equal
    ``jax.vmap(rollout)`` to rounding and carry the batch axis first (then time, for saved
    states).

    Underneath, the step runs on a component-first layout (each state component a contiguous row
    of vehicles), and batches larger than `chunk` vehicles run block after block so that each
    block stays in cache (None: one block; "auto": `SMALL_LOOP_CHUNK` (64) when `XLA_FLAGS` in
    the environment let XLA compile each block's step loop into one kernel, which ``import
    jaxquad`` arranges, and 128 then for a policy whose memory every vehicle shares, such as
    a `SampleAndHold` clock; `DEFAULT_CHUNK` (256) otherwise). Results do not depend on `chunk`
    beyond rounding (the compiled code differs with the block's size; to reproduce results to
    the last bit, keep the block size). Derivatives (reverse and forward mode) run in blocks of
    `DERIVATIVE_CHUNK` (128) vehicles, or of `chunk` if larger (one block for None), whose
    reverse step loop XLA then compiles into one kernel, with the steps recomputed from the
    stored state of each step; under differentiation the primal values are those of the
    derivative blocks (equal to the forward blocks' to rounding).

    `derivative` is that of `rollout` ("auto", "recompute" or "direct"). `wind` is that of
    `rollout`, one for every vehicle, or with a leading batch axis on its leaves (an (N, 3)
    vector, or a model whose leaves carry N: one wind per vehicle, e.g.
    `jaxquad.wind.Dryden.per_vehicle` for N independent turbulent fields).

    With return_memory, returns ``(states, memory)``: the policy's memory after the last step,
    each leaf with the batch axis first (a policy can accumulate per-vehicle statistics of
    the whole flight in its memory; see `jaxquad.sweep`).

    Several devices: with ``mesh=`` (a `jax.sharding.Mesh`), the vehicles are split over all
    of the mesh's devices (`jax.shard_map` over the batch axis; N must be a multiple of the
    mesh's size) and each device runs its share as one device would. Without it, a
    `jax.sharding.Mesh` set with `jax.set_mesh` is used, and so is the mesh of a `state0`
    placed with a `NamedSharding` whose first axis is split, eager or traced by your own
    `jax.jit` (a traced input on a mesh of `Auto` axes splits the vehicles over all of them
    when N divides evenly). Results equal one device's to rounding (each device's blocks hold
    fewer vehicles).

    Called outside any trace (no `jax.jit`, `jax.grad` or `jax.vmap` around it), the
    rollout is the program's outermost jit and compiles with `COMPILER_OPTIONS`, over a mesh
    as one cached program; inside your own jit it compiles with that jit's options.
    """
    _check_inputs("batch_rollout", params, state0, commands, dt, t0, batched=True)
    _check_method("batch_rollout", method)
    policy, cmd, steps = _policy_or_commands("batch_rollout", commands, steps, save, time_axis=1)
    _check_attitude("batch_rollout", policy, state0, True)
    air = _air("batch_rollout", wind, dt, state0.pos.shape[0], state0.pos.dtype)
    policy_batched = _policy_batched(policy, policy_axes, state0)
    _xla_flags.warn_if_missing()
    how = dict(
        method=method,
        save=save,
        steps=steps,
        chunk=_fast.forward_chunk(chunk, _shares_memory(chunk, policy, state0, policy_batched)),
        memory=bool(return_memory),
        derivative=_fast.derivative_rule(
            derivative, policy, state0, t0, dt, True, air, policy_batched
        ),
        policy_batched=policy_batched,
    )
    args = (params, state0, cmd, policy, dt, t0, air)
    placed = _fast.batch_mesh(mesh, state0)
    # Outside every trace the rollout is the program's outermost jit: it compiles with
    # `COMPILER_OPTIONS`, and over a mesh as one cached program.
    outermost = _fast.outside_traces(*args)
    if placed is None:
        return (_fast.outermost_run_batch if outermost else _fast.run_batch)(*args, **how)
    _fast.check_split(*placed, state0)
    run = _fast.outermost_over_devices if outermost else _fast.run_over_devices
    return run(*args, mesh=placed[0], axes=placed[1], **how)


def _shares_memory(chunk: Any, policy: Policy | None, state0: Any, batched: Any) -> bool:
    """Whether the automatic block size is that of a policy with memory every vehicle
    shares (`jaxquad.fast.scan.SHARED_MEMORY_CHUNK`)."""
    if chunk != "auto" or policy is None:
        return False
    return _fast.holds_shared_memory(policy, state0, batched)


def _policy_batched(policy: Policy | None, policy_axes: Any, state0: Any) -> tuple[bool, ...]:
    """The policy's leaves that carry the vehicles, checked against the batch size."""
    if policy is None:
        if policy_axes is not None:
            raise ValueError("batch_rollout: policy_axes is for a policy, not for commands")
        return ()
    flags = policy_batched_leaves(policy, policy_axes)
    n = jax.tree.leaves(state0)[0].shape[0]
    for leaf, batched in zip(jax.tree.leaves(policy), flags, strict=True):
        if batched and (jnp.ndim(leaf) == 0 or jnp.shape(leaf)[0] != n):
            raise ValueError(
                f"batch_rollout: a per-vehicle leaf of the policy has shape {jnp.shape(leaf)}, "
                f"not a leading axis of the {n} vehicles"
            )
    return flags if any(flags) else ()


def is_finite(state: State | EulerState) -> Array:
    """True where every state component is finite, reducing the trailing per-vehicle axes.

    For a batch of final states (leaves (N, ...)) the result is (N,); for saved trajectories
    ((N, T+1, ...)) it is (N, T+1). A vehicle that diverged is False there and stays so.
    """
    leaves = jax.tree.leaves(state)
    ok = None
    for leaf in leaves:
        # Every leaf's last axis is its component axis.
        leaf_ok = jnp.all(jnp.isfinite(leaf), axis=-1)
        ok = leaf_ok if ok is None else ok & leaf_ok
    return ok
