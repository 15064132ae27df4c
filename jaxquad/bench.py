"""Throughput benchmarks of `batch_rollout`, and the baselines it is measured against.

What is timed is what users run: `jax.jit(batch_rollout)` on N vehicles for T steps, final
state only, compiled apart (`lower().compile()`, from empty caches, with
`jaxquad.COMPILER_OPTIONS`, the median of `COMPILE_REPEATS` compiles; the compile time with
XLA's default options is recorded too),
then called `repeats` times with `block_until_ready`; the median is reported as
vehicle-steps per second (N T / seconds). The JAX baselines compile as written and shipped
(XLA's default options); their speed with jaxquad's options is recorded beside it, and
jaxquad's with XLA's defaults.
The baselines are measured in the same run, on the same vehicle, initial states and
commands:

* ``numpy``: a hand-written, vectorised, batch-last NumPy Runge-Kutta step of the same force
  model (every state component one row of N vehicles).
* ``jax``: the same hand-written batch-last code under `jax.jit` and `lax.scan`: what XLA
  makes of the equations written out by hand, row by row.
* ``scipy``: `scipy.integrate.solve_ivp` (RK45 at MATLAB ode45's default tolerances,
  rtol 1e-3, atol 1e-6), one vehicle after another, float64.
* ``crazyflow``: crazyflow's `Sim` (first-principles physics, its RK4 or Euler, rotor-speed
  commands), one drone in each of N worlds, its parameters set to the same vehicle; its
  fastest path `Sim._step(data, n_steps=T)`, with the command held over the T steps.
* ``rotorpy``: RotorPy's `BatchedMultirotor` (PyTorch, float64, its RK4), the same vehicle.

The vehicle is the seed004 quadcopter with the chosen optional force terms switched on
(default: first-order motor lag, so the rotor speeds are integrated with the rigid body).
The hand-written baselines repeat the force model's equations on purpose: they are the
independent implementation that `batch_rollout`'s final states are checked against.

Memory per vehicle is XLA's own account of the compiled rollout,
``compiled.memory_analysis()``: argument + output + temporary bytes, less aliased bytes,
divided by N; the commands, (N, T, R) in the rollout's dtype, are most of it. The process's
peak resident set (``getrusage`` max RSS) is recorded once for the whole run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.fast import forward_chunk
from jaxquad.integrate import (
    COMPILER_OPTIONS,
    TABLEAUS,
    Tableau,
    batch_rollout,
)
from jaxquad.multirotor.dynamics import hover_state
from jaxquad.multirotor.params import PRESETS, Params, Terms, params_from_dict
from jaxquad.multirotor.rotors import hover_speed
from jaxquad.multirotor.state import State

__all__ = [
    "BASELINES",
    "BenchOptions",
    "QUICK",
    "TERM_NAMES",
    "batch_last_rollout",
    "bench_vehicle",
    "format_table",
    "plot_throughput",
    "run_bench",
]

METHODS = ("rk4", "euler")
DTYPES = ("float32", "float64")
BASELINES = ("numpy", "jax", "scipy", "crazyflow", "rotorpy")
TERM_NAMES = tuple(f.name for f in dataclasses.fields(Terms))

# Values that switch each optional term on for the seed004 airframe (the cost of a term does
# not depend on its value). Saturation: the bounds bracket the commands used here.
TERM_VALUES: dict[str, dict[str, Any]] = {
    "motor_lag": {"motor_tau": 0.03},
    "drag": {"drag": [0.25, 0.25, 0.25]},
    "rotor_drag": {"rotor_drag": [1.0e-5, 1.0e-5, 7.5e-6]},
    "gyroscopic": {"rotor_inertia": 3.357e-5},
    "saturation": {"rotor_speed_min": 50.0, "rotor_speed_max": 1000.0},
}
COMMAND_SPREAD = 20.0  # rad/s: commands are uniform in hover +- this, drawn per step.

# Slow baselines run at small N only, and RotorPy over fewer steps: its cost is per step, so
# its throughput does not depend on the horizon (its speed: benchmarks/RESULTS.md).
BASELINE_MAX_N = {"scipy": 10, "rotorpy": 1000}
ROTORPY_MAX_STEPS = 100
BASELINE_MAX_REPEATS = 3  # numpy, scipy, crazyflow, rotorpy
# No new timed run starts once this much time has gone into one measurement (at least one
# run is made): at N = 100k one run of a baseline takes up to minutes.
BUDGET_S = 120.0
BASELINE_BUDGET_S = 60.0
# jaxquad's forward programs are compiled this many times (each from empty caches) and the
# median compile time reported: one compile's time varies by up to a half between minutes.
COMPILE_REPEATS = 3
CRAZYFLOW_LIFT = 10.0  # m: crazyflow clips z at the floor; its drones start this high


@dataclasses.dataclass(frozen=True)
class BenchOptions:
    """What `run_bench` measures. See `jaxquad bench --help` for each field."""

    n: tuple[int, ...] = (1, 10, 100, 1000, 10_000, 100_000)
    steps: int = 1000
    dt: float = 1e-3
    repeats: int = 5
    methods: tuple[str, ...] = METHODS
    dtypes: tuple[str, ...] = DTYPES
    baselines: tuple[str, ...] = BASELINES
    terms: tuple[str, ...] = ("motor_lag",)
    devices: int = 1
    grad: bool = False
    grad_n: int = 1000
    grad_steps: int = 500
    chunk: int | str | None = "auto"
    seed: int = 0


# A configuration that runs in seconds (used by the tests).
QUICK = BenchOptions(
    n=(2, 8),
    steps=20,
    repeats=2,
    methods=("rk4",),
    dtypes=("float32",),
    baselines=("numpy",),
    grad_n=8,
    grad_steps=10,
)


# --------------------------------------------------------------------------- the problem


def bench_vehicle(terms: Sequence[str] = ("motor_lag",), dtype: Any = None) -> Params:
    """The seed004 quadcopter with exactly the named optional force terms switched on."""
    values = dict(PRESETS["seed004"][0])
    for name in terms:
        values.update(TERM_VALUES[name])
    switches = Terms(**{name: name in terms for name in TERM_NAMES})
    return params_from_dict(values, source="bench vehicle", dtype=dtype, terms=switches)


def _commands(params: Params, n: int, steps: int, seed: int) -> np.ndarray:
    """(n, steps, R) float32 rotor speed commands, uniform in hover +- COMMAND_SPREAD."""
    rng = np.random.default_rng(seed)
    out = rng.random((n, steps, params.num_rotors), dtype=np.float32)
    out *= np.float32(2 * COMMAND_SPREAD)
    out += np.float32(float(hover_speed(params)) - COMMAND_SPREAD)
    return out


def _initial_state(params: Params, n: int) -> State:
    """N vehicles at hover at the origin (leaves with a leading batch axis)."""
    state = hover_state(params)
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state)


def _state_rows(state: State) -> tuple[np.ndarray, ...]:
    """Batch-first `State` -> tuple of component rows (N,), float64 NumPy."""
    leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(state)]
    return tuple(row for leaf in leaves for row in leaf.T)


def _rows_state(rows: Sequence[Any], num_rotors: int, stack=np.stack) -> State:
    """Tuple of component rows (N,) -> batch-first `State`."""
    cuts = [0, 3, 6, 10, 13, 13 + num_rotors]
    leaves = [stack(rows[a:b], axis=-1) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    return State(*leaves)


def _state_diff(a: State, b: State) -> dict[str, float]:
    """Largest differences between two batches of final states: position (m), and every
    component relative to max(1, |component|)."""
    pos = float(np.max(np.abs(np.asarray(a.pos, np.float64) - np.asarray(b.pos, np.float64))))
    rel = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        rel = max(rel, float(np.max(np.abs(x - y) / np.maximum(1.0, np.abs(y)))))
    return {"max_pos_diff_m": pos, "max_state_diff": rel}


# --------------------------------------------------------------------------- hand-written model


@dataclasses.dataclass(frozen=True)
class _Vehicle:
    """The constants of the hand-written model, as Python floats."""

    mass: float
    gravity: float
    k_thrust: float
    k_torque: float
    inertia: tuple[tuple[float, ...], ...]
    inv_inertia: tuple[tuple[float, ...], ...]
    rotors: tuple[tuple[float, ...], ...]
    directions: tuple[float, ...]
    drag: tuple[float, ...]
    rotor_drag: tuple[float, ...]
    motor_tau: float
    rotor_inertia: float
    speed_min: float
    speed_max: float
    terms: Terms


def _vehicle(params: Params) -> _Vehicle:
    def f(name):
        return np.asarray(getattr(params, name), np.float64)

    inertia = f("inertia")
    return _Vehicle(
        mass=float(f("mass")),
        gravity=float(f("gravity")),
        k_thrust=float(f("k_thrust")),
        k_torque=float(f("k_torque")),
        inertia=tuple(map(tuple, inertia.tolist())),
        inv_inertia=tuple(map(tuple, np.linalg.inv(inertia).tolist())),
        rotors=tuple(map(tuple, f("rotor_positions").tolist())),
        directions=tuple(f("rotor_directions").tolist()),
        drag=tuple(f("drag").tolist()),
        rotor_drag=tuple(f("rotor_drag").tolist()),
        motor_tau=float(f("motor_tau")),
        rotor_inertia=float(f("rotor_inertia")),
        speed_min=float(f("rotor_speed_min")),
        speed_max=float(f("rotor_speed_max")),
        terms=params.terms,
    )


class _Scalars:
    """The two functions the hand-written model needs, for plain Python floats (SciPy RHS)."""

    @staticmethod
    def clip(x, lo, hi):
        return min(max(x, lo), hi)

    sqrt = staticmethod(math.sqrt)


def _saturate(xp, v: _Vehicle, cmd):
    if not v.terms.saturation:
        return tuple(cmd)
    return tuple(xp.clip(c, v.speed_min, v.speed_max) for c in cmd)


def _rows_derivative(xp, v: _Vehicle, x, cmd):
    """d/dt of the state rows (px, py, pz, vx, vy, vz, qx, qy, qz, qw, p, q, r, w_1..w_R).

    Every row is an array of N vehicles (or a float); `cmd` is R rows of rotor speed commands.
    Returns the rows of the derivative; the rotor rows are None for instant rotors.
    """
    t = v.terms
    vx, vy, vz, qx, qy, qz, qw, p, q, r = x[3:13]
    rotor = x[13:]
    sat = _saturate(xp, v, cmd)
    w = rotor if t.motor_lag else sat
    # Rotation body -> world of the unit quaternion (scalar last).
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)
    r10, r11, r12 = 2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)
    r20, r21, r22 = 2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)
    w2 = [wi * wi for wi in w]
    thrust = [v.k_thrust * wi2 for wi2 in w2]
    fz = sum(thrust)
    tx = sum(ri[1] * ti for ri, ti in zip(v.rotors, thrust, strict=True))
    ty = -sum(ri[0] * ti for ri, ti in zip(v.rotors, thrust, strict=True))
    tz = v.k_torque * sum(si * wi2 for si, wi2 in zip(v.directions, w2, strict=True))
    horizontal = t.drag or t.rotor_drag
    if horizontal:
        fx = fy = 0.0
        bx = r00 * vx + r10 * vy + r20 * vz  # body-frame velocity R^T v
        by = r01 * vx + r11 * vy + r21 * vz
        bz = r02 * vx + r12 * vy + r22 * vz
    if t.drag:
        fx = fx - v.drag[0] * bx
        fy = fy - v.drag[1] * by
        fz = fz - v.drag[2] * bz
    if t.rotor_drag:
        kx, ky, kz = v.rotor_drag
        for (rx, ry, rz), wi in zip(v.rotors, w, strict=True):
            hx = -wi * kx * (bx + q * rz - r * ry)
            hy = -wi * ky * (by + r * rx - p * rz)
            hz = -wi * kz * (bz + p * ry - q * rx)
            fx, fy, fz = fx + hx, fy + hy, fz + hz
            tx = tx + (ry * hz - rz * hy)
            ty = ty + (rz * hx - rx * hz)
            tz = tz + (rx * hy - ry * hx)
    if t.gyroscopic:
        spin = v.rotor_inertia * sum(si * wi for si, wi in zip(v.directions, w, strict=True))
        tx = tx + spin * q
        ty = ty - spin * p
    if horizontal:
        ax = (r00 * fx + r01 * fy + r02 * fz) / v.mass
        ay = (r10 * fx + r11 * fy + r12 * fz) / v.mass
        az = (r20 * fx + r21 * fy + r22 * fz) / v.mass - v.gravity
    else:  # thrust only: the force is along z_B
        ax, ay, az = r02 * fz / v.mass, r12 * fz / v.mass, r22 * fz / v.mass - v.gravity
    (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = v.inertia
    jx, jy, jz = (
        i00 * p + i01 * q + i02 * r,
        i10 * p + i11 * q + i12 * r,
        i20 * p + i21 * q + i22 * r,
    )
    ux, uy, uz = tx - (q * jz - r * jy), ty - (r * jx - p * jz), tz - (p * jy - q * jx)
    (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = v.inv_inertia
    dp = k00 * ux + k01 * uy + k02 * uz
    dq = k10 * ux + k11 * uy + k12 * uz
    dr = k20 * ux + k21 * uy + k22 * uz
    dqx = 0.5 * (qw * p + qy * r - qz * q)
    dqy = 0.5 * (qw * q + qz * p - qx * r)
    dqz = 0.5 * (qw * r + qx * q - qy * p)
    dqw = -0.5 * (qx * p + qy * q + qz * r)
    if t.motor_lag:
        drotor = tuple((si - wi) / v.motor_tau for si, wi in zip(sat, rotor, strict=True))
    else:
        drotor = (None,) * len(rotor)
    return (vx, vy, vz, ax, ay, az, dqx, dqy, dqz, dqw, dp, dq, dr) + drotor


def _rows_step(xp, v: _Vehicle, x, cmd, dt: float, tableau: Tableau):
    """One explicit Runge-Kutta step of the state rows under commands held over the step."""

    def combine(coefs, ks):
        out = []
        for j, xj in enumerate(x):
            acc = xj
            for c, k in zip(coefs, ks, strict=False):
                if c != 0.0 and k[j] is not None:
                    acc = acc + (c * dt) * k[j]
            out.append(acc)
        return out

    ks = []
    for i in range(len(tableau.c)):
        stage = x if i == 0 else combine(tableau.a[i], ks)
        ks.append(_rows_derivative(xp, v, stage, cmd))
    new = combine(tableau.b, ks)
    qx, qy, qz, qw = new[6:10]
    norm = xp.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    new[6:10] = [qx / norm, qy / norm, qz / norm, qw / norm]
    if not v.terms.motor_lag:
        new[13:] = _saturate(xp, v, cmd)
    return tuple(new)


def batch_last_rollout(
    params: Params,
    state0: State,
    commands: np.ndarray,
    dt: float,
    *,
    method: str = "rk4",
    dtype: Any = np.float64,
    block: int = 64,
) -> State:
    """The hand-written NumPy baseline: final states of N vehicles, batch-last rows.

    Args:
      params: an unbatched vehicle.
      state0: initial states, leaves (N, ...).
      commands: (N, T, R) rotor speed commands, zero-order hold.
      dt: step, s.
      method: "rk4" or "euler".
      dtype: the NumPy dtype of the computation.
      block: commands are transposed to (steps, R, N) `block` steps at a time.

    Returns:
      The final states, leaves (N, ...), as NumPy arrays.
    """
    v = _vehicle(params)
    tableau = TABLEAUS[method]
    x = tuple(np.ascontiguousarray(row, dtype) for row in _state_rows(state0))
    dt = float(dt)
    steps = commands.shape[1]
    for k0 in range(0, steps, block):
        chunk = np.ascontiguousarray(np.moveaxis(commands[:, k0 : k0 + block], 0, -1), dtype)
        for cmd in chunk:  # (R, N)
            x = _rows_step(np, v, x, tuple(cmd), dt, tableau)
    return _rows_state(x, params.num_rotors)


def _jax_batch_last(params: Params, dt: float, method: str) -> Callable[[State, Any], State]:
    """The same hand-written rows under `jax.jit` and `lax.scan` (state0, commands) -> final."""
    v = _vehicle(params)
    tableau = TABLEAUS[method]
    num_rotors = params.num_rotors

    def run(state0: State, commands):
        x = tuple(row for leaf in jax.tree.leaves(state0) for row in jnp.moveaxis(leaf, -1, 0))
        dtype = state0.pos.dtype

        def one(x, cmd):
            return _rows_step(jnp, v, x, tuple(cmd), dt, tableau), None

        cmds = jnp.moveaxis(jnp.asarray(commands, dtype), 0, -1)  # (T, R, N)
        x, _ = jax.lax.scan(one, x, cmds)
        return _rows_state(x, num_rotors, stack=jnp.stack)

    return jax.jit(run)


# --------------------------------------------------------------------------- timing


def _median_time(fn: Callable[[], Any], repeats: int, budget_s: float = 120.0) -> list[float]:
    """Wall times of up to `repeats` calls; no new call starts once `budget_s` is spent."""
    times: list[float] = []
    while len(times) < repeats and sum(times) < budget_s:
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def _row(impl: str, method: str, dtype: str, n: int, steps: int, times: list[float], **extra):
    median = statistics.median(times)
    return {
        "impl": impl,
        "method": method,
        "dtype": dtype,
        "n": n,
        "steps": steps,
        "repeats": len(times),
        "times_s": times,
        "median_s": median,
        "vehicle_steps_per_s": n * steps / median,
        **extra,
    }


def _memory_bytes(compiled) -> int | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001  (not every backend reports it)
        return None
    if m is None:
        return None
    return int(
        m.argument_size_in_bytes
        + m.output_size_in_bytes
        + m.temp_size_in_bytes
        - m.alias_size_in_bytes
    )


def _scan_body_fusions(hlo: str, steps: int) -> int | None:
    """Kernels (fusions) in the body of the compiled while loop that runs `steps` times: the
    per-step kernel count of a rollout. None when no such loop is found."""
    bodies = re.findall(
        r"while\(.*?body=%?([\w.\-]+).*?\"known_trip_count\":\{\"n\":\"(\d+)\"", hlo
    )
    names = [body for body, trips in bodies if int(trips) == steps]
    if not names:
        return None
    block = re.search(rf"^%?{re.escape(names[0])} .*?^\}}", hlo, flags=re.M | re.S)
    return None if block is None else block.group(0).count(" fusion(")


def _compile(fn, *args, options=None, repeats=1):
    """`jax.jit(fn).lower(*args).compile()` from empty caches (a first compile), with
    `options` (None: XLA's defaults), `repeats` times; the compiled program and the seconds
    each compile took."""
    seconds = []
    for _ in range(repeats):
        jax.clear_caches()
        start = time.perf_counter()
        compiled = jax.jit(fn, compiler_options=options).lower(*args).compile()
        seconds.append(time.perf_counter() - start)
    return compiled, seconds


def _measure_jit(
    impl,
    fn,
    args,
    repeats,
    method,
    dtype,
    n,
    steps,
    budget_s=BUDGET_S,
    *,
    options=None,
    compile_repeats=1,
):
    """Compile (with XLA compiler `options`; None: XLA's defaults), warm up, time."""
    ready = _Compiled(fn, args, steps, options, compile_repeats)
    row = ready.row(impl, method, dtype, n, _median_time(ready.run, repeats, budget_s))
    return row, ready.out


class _Compiled:
    """`fn` compiled for `args` (with XLA compiler `options`; None: XLA's defaults; the
    median of `compile_repeats` compiles) and run once (the warm-up, whose result is `out`);
    `run()` times nothing, it runs once more."""

    def __init__(self, fn, args, steps, options=None, compile_repeats=1):
        self.compiled, self.compile_times = _compile(
            fn, *args, options=options, repeats=compile_repeats
        )
        self.compile_s = statistics.median(self.compile_times)
        self.args, self.steps = args, steps
        self.out = self.run()
        self.memory = _memory_bytes(self.compiled)
        try:
            self.fusions = _scan_body_fusions(self.compiled.as_text(), steps)
        except Exception:  # noqa: BLE001  (the count is informative only)
            self.fusions = None

    def run(self):
        return jax.block_until_ready(self.compiled(*self.args))

    def row(self, impl, method, dtype, n, times, **extra):
        return _row(
            impl,
            method,
            dtype,
            n,
            self.steps,
            times,
            compile_s=self.compile_s,
            compile_times_s=self.compile_times,
            memory_bytes_per_vehicle=None if self.memory is None else self.memory / n,
            scan_body_fusions=self.fusions,
            **extra,
        )


def _interleaved_times(
    runs: Sequence[Callable[[], Any]], repeats: int, budget_s: float = BUDGET_S
) -> list[list[float]]:
    """Wall times of each of `runs`, called in turn for up to `repeats` rounds, the order
    reversed every other round; no new round starts once `budget_s` is spent. Programs
    compared this way see the same machine: its speed drifts by tens of percent over
    minutes, which would otherwise fall on whichever was timed at the slower moment."""
    times: list[list[float]] = [[] for _ in runs]
    spent = 0.0
    for r in range(repeats):
        if r and spent >= budget_s:
            break
        order = range(len(runs)) if r % 2 == 0 else reversed(range(len(runs)))
        for i in order:
            start = time.perf_counter()
            runs[i]()
            times[i].append(time.perf_counter() - start)
            spent += times[i][-1]
    return times


def _also(row: dict, key: str, other: dict) -> None:
    """Record under row[key] the compile time and speed of `other`: the same program,
    compiled with other XLA options."""
    row[key] = {k: other[k] for k in ("compile_s", "vehicle_steps_per_s")}


# --------------------------------------------------------------------------- baselines


def _scipy_rollout(params: Params, state0: State, commands: np.ndarray, dt: float) -> State:
    """Each vehicle on its own through `solve_ivp` (RK45, rtol 1e-3, atol 1e-6: ode45's
    defaults), one call per hold interval of the command (zero-order hold: the ODE is smooth
    on each interval; an adaptive solver run over the whole horizon would step across the
    command's jumps). The quaternion is renormalised at the start of each interval."""
    from scipy.integrate import solve_ivp

    v = _vehicle(params)
    rows = _state_rows(state0)
    finals = []
    for i in range(commands.shape[0]):
        y = np.array([float(row[i]) for row in rows])
        for k, cmd in enumerate(commands[i].astype(np.float64).tolist()):

            def rhs(t, y, cmd=cmd):
                d = _rows_derivative(_Scalars, v, y.tolist(), cmd)
                return [0.0 if di is None else di for di in d]

            y[6:10] /= np.linalg.norm(y[6:10])
            sol = solve_ivp(rhs, (k * dt, (k + 1) * dt), y, method="RK45", rtol=1e-3, atol=1e-6)
            y = sol.y[:, -1].copy()
            if not v.terms.motor_lag:
                y[13:] = _saturate(_Scalars, v, cmd)
        y[6:10] /= np.linalg.norm(y[6:10])
        finals.append(y)
    return _rows_state(tuple(np.array(finals).T), params.num_rotors)


def _crazyflow_sim(params: Params, n: int, dt: float, method: str, state0: State):
    """crazyflow's Sim with one drone in each of n worlds, its first-principles parameters
    set to `params` (rotor speeds in RPM), in the current default float dtype."""
    from crazyflow.control import Control
    from crazyflow.dynamics import Dynamics
    from crazyflow.sim import Sim
    from crazyflow.sim.integration import Integrator

    freq = round(1.0 / dt)
    v = _vehicle(params)
    sim = Sim(
        n_worlds=n,
        n_drones=1,
        dynamics=Dynamics.first_principles,
        control=Control.rotor_vel,
        integrator=Integrator(method),
        freq=freq,
        device="cpu",
    )
    rpm = 60.0 / (2.0 * math.pi)  # RPM per rad/s
    dtype = sim.data.states.pos.dtype
    tau = v.motor_tau if v.terms.motor_lag else dt  # crazyflow always integrates the rotors
    spin = v.rotor_inertia if v.terms.gyroscopic else 0.0
    drag = [-d if v.terms.drag else 0.0 for d in v.drag]

    def a(x):
        return jnp.asarray(x, dtype)

    cf_params = sim.data.params.replace(
        mass=a([v.mass]),
        L=a([1.0]),  # the mixing matrix below carries the lever arms
        prop_inertia=a([spin]),
        gravity_vec=a([0.0, 0.0, -v.gravity]),
        J=a(v.inertia),
        J_inv=a(v.inv_inertia),
        rpm2thrust=a([[0.0, 0.0, v.k_thrust / rpm**2]]),
        rpm2torque=a([[0.0, 0.0, v.k_torque / rpm**2]]),
        mixing_matrix=a([[r[1] for r in v.rotors], [-r[0] for r in v.rotors], list(v.directions)]),
        drag_matrix=a(np.diag(drag)),
        rotor_dyn_coef=a([[1.0 / tau, 0.0, 1.0 / tau, 0.0]]),
    )
    lo = v.speed_min * rpm if v.terms.saturation else 0.0
    hi = v.speed_max * rpm if v.terms.saturation else 1e9
    _replace_clip(sim, lo, hi)
    states = sim.data.states.replace(
        pos=a(np.asarray(state0.pos)[:, None, :])
        + a([0.0, 0.0, CRAZYFLOW_LIFT]),  # clear of the floor
        vel=a(np.asarray(state0.vel)[:, None, :]),
        quat=a(np.asarray(state0.quat)[:, None, :]),
        ang_vel=a(np.asarray(state0.omega)[:, None, :]),
        rotor_vel=a(np.asarray(state0.rotor_speed)[:, None, :] * rpm),
    )
    sim.data = sim.data.replace(states=states, params=cf_params)
    return sim, rpm


def _replace_clip(sim, lo: float, hi: float) -> None:
    """Set the command limits of crazyflow's pipeline (in RPM) and rebuild its step."""
    import functools

    from crazyflow.dynamics import Dynamics
    from crazyflow.sim.sim import clip_rotor_vel_cmd

    sim.step_pipeline["clip_rotor_vel_cmd"] = functools.partial(
        clip_rotor_vel_cmd, lower=lo, upper=hi, dynamics=Dynamics.first_principles
    )
    sim.build_step_fn()


def _crazyflow_final(sim, rpm: float, num_rotors: int, data) -> State:
    s = data.states
    return State(
        np.asarray(s.pos[:, 0], np.float64) - np.array([0.0, 0.0, CRAZYFLOW_LIFT]),
        np.asarray(s.vel[:, 0], np.float64),
        np.asarray(s.quat[:, 0], np.float64),
        np.asarray(s.ang_vel[:, 0], np.float64),
        np.asarray(s.rotor_vel[:, 0], np.float64) / rpm,
    )


def _rotorpy_rollout(params: Params, state0: State, commands: np.ndarray, dt: float):
    """RotorPy's BatchedMultirotor, RK4, motor-speed commands. Returns (final, seconds)."""
    import torch
    from rotorpy.vehicles.multirotor import BatchedMultirotor, BatchedMultirotorParams

    v = _vehicle(params)
    n = commands.shape[0]
    quad = {
        "mass": v.mass,
        "Ixx": v.inertia[0][0],
        "Iyy": v.inertia[1][1],
        "Izz": v.inertia[2][2],
        "Ixy": v.inertia[0][1],
        "Iyz": v.inertia[1][2],
        "Ixz": v.inertia[0][2],
        "num_rotors": params.num_rotors,
        "rotor_pos": {f"r{i + 1}": np.array(r) for i, r in enumerate(v.rotors)},
        "rotor_directions": np.array(v.directions),
        "rI": np.zeros(3),
        "c_Dx": 0.0,
        "c_Dy": 0.0,
        "c_Dz": 0.0,
        "k_eta": v.k_thrust,
        "k_m": v.k_torque,
        "k_d": v.rotor_drag[0] if v.terms.rotor_drag else 0.0,
        "k_z": v.rotor_drag[2] if v.terms.rotor_drag else 0.0,
        "k_h": 0.0,
        "k_flap": 0.0,
        "tau_m": v.motor_tau,
        "rotor_speed_min": v.speed_min if v.terms.saturation else 0.0,
        "rotor_speed_max": v.speed_max if v.terms.saturation else 1e9,
        "motor_noise_std": 0.0,
    }
    device = torch.device("cpu")
    batched = BatchedMultirotorParams([quad] * n, n, device)

    def t(x):
        return torch.from_numpy(np.ascontiguousarray(x, np.float64))

    state = {
        "x": t(state0.pos),
        "v": t(state0.vel),
        "q": t(state0.quat),
        "w": t(state0.omega),
        "wind": t(np.zeros((n, 3))),
        "rotor_speeds": t(state0.rotor_speed),
    }
    vehicle = BatchedMultirotor(
        batched,
        n,
        state,
        device,
        control_abstraction="cmd_motor_speeds",
        aero=bool(v.terms.rotor_drag),
        integrator="rk4",
    )
    cmds = [t(commands[:, k]) for k in range(commands.shape[1])]
    idxs = list(range(n))
    start = time.perf_counter()
    with torch.no_grad():
        for cmd in cmds:
            state = vehicle.step(state, {"cmd_motor_speeds": cmd}, dt, idxs)
    seconds = time.perf_counter() - start
    final = State(*(state[k].numpy() for k in ("x", "v", "q", "w", "rotor_speeds")))
    return final, seconds


def _find_spec(name: str):
    import importlib.util

    return importlib.util.find_spec(name)


def _available(name: str) -> str | None:
    """None if the baseline can run here, else why not."""
    needs = {
        "scipy": ("scipy",),
        "crazyflow": ("crazyflow",),
        "rotorpy": ("rotorpy", "torch", "torchdiffeq", "roma"),
    }.get(name, ())
    missing = [m for m in needs if _find_spec(m) is None]
    if missing:
        return (
            f"{name}: skipped, not installed ({', '.join(missing)}; pip install 'jaxquad[bench]')"
        )
    if name == "crazyflow":
        import importlib.metadata

        version = importlib.metadata.version("crazyflow")
        if version != "0.4.0":
            return f"crazyflow: skipped, version {version} installed (the benchmark needs 0.4.0)"
        try:  # crazyflow must be imported before SciPy (it sets SCIPY_ARRAY_API)
            import crazyflow.sim  # noqa: F401
        except Exception as exc:  # noqa: BLE001
            return f"crazyflow: skipped, it fails to import ({' '.join(str(exc).split())})"
    return None


# --------------------------------------------------------------------------- the run


def _log(message: str) -> None:
    print(f"jaxquad bench: {message}", file=sys.stderr, flush=True)


def run_bench(opts: BenchOptions, log: Callable[[str], None] = _log) -> dict:
    """Run every measurement that `opts` asks for and return the results (JSON-ready)."""
    notes: list[str] = []
    baselines = []
    for name in opts.baselines:
        why = _available(name)
        if why is None:
            baselines.append(name)
        else:
            notes.append(why)
            log(why)
    if "crazyflow" in baselines and abs(1.0 / opts.dt - round(1.0 / opts.dt)) > 1e-9:
        notes.append(f"crazyflow: skipped, its frequency must be whole (1/dt = {1 / opts.dt:g})")
        baselines.remove("crazyflow")
    if "rotorpy" in baselines and "motor_lag" not in opts.terms:
        notes.append("rotorpy: skipped, it has no instant-rotor model (use --terms with motor_lag)")
        baselines.remove("rotorpy")
    if "crazyflow" in baselines and "rotor_drag" in opts.terms:
        notes.append("crazyflow: its first-principles model has no rotor drag term")
    if "rotorpy" in baselines and "drag" in opts.terms:
        notes.append("rotorpy: its body drag is quadratic, not linear; run without it")

    load_before = os.getloadavg()
    results: list[dict] = []
    checks: list[dict] = []
    grads: list[dict] = []
    scipy_done: set[int] = set()
    rotorpy_done: set[int] = set()
    for dtype in opts.dtypes:
        with jax.enable_x64(dtype == "float64"):
            params = bench_vehicle(opts.terms, dtype=dtype)
            for n in opts.n:
                cmd32 = _commands(params, n, opts.steps, opts.seed)
                commands = jnp.asarray(cmd32, dtype)
                del cmd32
                state0 = _initial_state(params, n)
                cmd_np = np.asarray(commands)  # a view of the same buffer on the CPU
                for method in opts.methods:
                    tag = f"{method} {dtype} N={n}"
                    log(f"{tag}: jaxquad")

                    def fwd(s, c, method=method, params=params):
                        return batch_rollout(
                            params, s, c, opts.dt, method=method, save="final", chunk=opts.chunk
                        )

                    args = ("jaxquad", fwd, (state0, commands), opts.repeats, method, dtype)
                    args += (n, opts.steps)
                    row, final = _measure_jit(
                        *args, options=COMPILER_OPTIONS, compile_repeats=COMPILE_REPEATS
                    )
                    again = _measure_jit(*args, compile_repeats=COMPILE_REPEATS)[0]
                    _also(row, "xla_defaults", again)
                    results.append(row)
                    _run_baselines(
                        opts,
                        baselines,
                        params,
                        method,
                        dtype,
                        n,
                        state0,
                        commands,
                        cmd_np,
                        final,
                        results,
                        checks,
                        scipy_done,
                        rotorpy_done,
                        log,
                    )
                del commands, cmd_np
            if opts.grad:
                for method in opts.methods:
                    grads.extend(_measure_grads(opts, baselines, params, method, dtype, log))

    devices = []
    if opts.devices > 1:
        devices = _measure_devices(opts, notes, log)
    load_after = os.getloadavg()
    return {
        "jaxquad": _version("jaxquad"),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "device": jax.devices()[0].device_kind,
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "load_average_before": list(load_before),
        "load_average_after": list(load_after),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "compiler_options": dict(COMPILER_OPTIONS),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "chunk": forward_chunk(opts.chunk),
        "vehicle": {
            "preset": "seed004",
            "terms": list(opts.terms),
            "values": {k: v for t in opts.terms for k, v in TERM_VALUES[t].items()},
            "commands": f"uniform in hover +- {COMMAND_SPREAD:g} rad/s, new every step",
        },
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(opts).items()},
        "results": results,
        "checks": checks,
        "grad": grads,
        "devices": devices,
        "notes": notes,
    }


def _run_baselines(
    opts,
    baselines,
    params,
    method,
    dtype,
    n,
    state0,
    commands,
    cmd_np,
    final,
    results,
    checks,
    scipy_done,
    rotorpy_done,
    log,
):
    tag = f"{method} {dtype} N={n}"
    base_repeats = min(opts.repeats, BASELINE_MAX_REPEATS)
    for name in baselines:
        if n > BASELINE_MAX_N.get(name, n):
            continue
        if name in ("scipy", "rotorpy"):  # float64 and method-independent: measured once
            if n in (scipy_done if name == "scipy" else rotorpy_done):
                continue
            if method != "rk4" and "rk4" in opts.methods:
                continue
            if dtype != "float64" and "float64" in opts.dtypes:
                continue
        log(f"{tag}: {name}")
        if name == "numpy":
            out: list[State] = []

            def run_np(out=out):
                out[:] = [
                    batch_last_rollout(
                        params, state0, cmd_np, opts.dt, method=method, dtype=np.dtype(dtype)
                    )
                ]

            times = _median_time(run_np, base_repeats, BASELINE_BUDGET_S)
            results.append(
                _row("numpy", method, dtype, n, opts.steps, times, **_state_diff(out[0], final))
            )
        elif name == "jax":
            args = (
                "jax",
                _jax_batch_last(params, opts.dt, method),
                (state0, commands),
                base_repeats,
                method,
                dtype,
                n,
                opts.steps,
                BASELINE_BUDGET_S,
            )
            row, out_jax = _measure_jit(*args)  # as written: XLA's default options
            _also(row, "jaxquad_options", _measure_jit(*args, options=COMPILER_OPTIONS)[0])
            row.update(_state_diff(out_jax, final))
            results.append(row)
        elif name == "scipy":
            # Adaptive and float64: measured once per N, against the float64 RK4 if it runs.
            scipy_done.add(n)
            out = []

            def run_sp(out=out):
                out[:] = [_scipy_rollout(params, state0, cmd_np, opts.dt)]

            times = _median_time(run_sp, base_repeats, BASELINE_BUDGET_S)
            results.append(
                _row("scipy", "rk45", "float64", n, opts.steps, times, **_state_diff(out[0], final))
            )
        elif name == "crazyflow":
            results.append(
                _crazyflow_forward(
                    opts, params, method, dtype, n, state0, cmd_np, checks, base_repeats
                )
            )
        elif name == "rotorpy":
            if method != "rk4":
                continue
            rotorpy_done.add(n)
            steps = min(opts.steps, ROTORPY_MAX_STEPS)
            sub = np.asarray(cmd_np[:, :steps], np.float64)
            times, out = [], None
            while len(times) < base_repeats and sum(times) < BASELINE_BUDGET_S:
                out, seconds = _rotorpy_rollout(params, state0, sub, opts.dt)
                times.append(seconds)
            extra = {}
            if steps == opts.steps:
                extra = _state_diff(out, final)
            else:  # the same model over the same shorter horizon, by the NumPy baseline
                ref = batch_last_rollout(params, state0, sub, opts.dt, method="rk4")
                extra = _state_diff(out, ref)
            results.append(_row("rotorpy", "rk4", "float64", n, steps, times, **extra))


def _crazyflow_forward(opts, params, method, dtype, n, state0, cmd_np, checks, repeats):
    sim, rpm = _crazyflow_sim(params, n, opts.dt, method, state0)
    held = np.asarray(cmd_np[:, 0], np.float64)  # (n, R): crazyflow holds one command
    sim.rotor_vel_control(jnp.asarray(held[:, None, :] * rpm, sim.data.states.pos.dtype))
    data = sim.data
    step = sim._step

    def timed(options):
        """Compile crazyflow's step from empty caches with XLA `options`, warm up, time."""
        jax.clear_caches()
        start = time.perf_counter()
        compiled = step.lower(data, n_steps=opts.steps).compile(compiler_options=options)
        seconds = time.perf_counter() - start
        out = jax.block_until_ready(compiled(data))
        run = lambda: jax.block_until_ready(compiled(data))  # noqa: E731
        return out, seconds, _median_time(run, repeats, BASELINE_BUDGET_S)

    # As shipped (crazyflow's own jit, XLA's default options), and with jaxquad's.
    out, compile_s, times = timed(None)
    _, same_compile_s, same_times = timed(COMPILER_OPTIONS)
    # Same model, same held command: the NumPy baseline on a few of the vehicles.
    k = min(n, 16)
    sub_state = jax.tree.map(lambda x: np.asarray(x)[:k], state0)
    ref = batch_last_rollout(
        params,
        sub_state,
        np.broadcast_to(held[:k, None, :], (k, opts.steps, held.shape[1])),
        opts.dt,
        method=method,
        dtype=np.dtype(dtype),
    )
    got = jax.tree.map(lambda x: x[:k], _crazyflow_final(sim, rpm, params.num_rotors, out))
    diff = _state_diff(got, ref)
    checks.append(
        {"impl": "crazyflow", "method": method, "dtype": dtype, "n": n, "checked": k, **diff}
    )
    return _row(
        "crazyflow",
        method,
        str(sim.data.states.pos.dtype),
        n,
        opts.steps,
        times,
        compile_s=compile_s,
        command="held over the rollout",
        jaxquad_options={
            "compile_s": same_compile_s,
            "vehicle_steps_per_s": n * opts.steps / statistics.median(same_times),
        },
        **diff,
    )


def _measure_grads(opts, baselines, params, method, dtype, log) -> list[dict]:
    """value_and_grad of a rollout loss with respect to every parameter leaf; with crazyflow
    installed, its gradient too, the timed runs of both interleaved."""
    n, steps = opts.grad_n, opts.grad_steps
    log(f"{method} {dtype} gradient N={n}, {steps} steps: jaxquad")
    commands = jnp.asarray(_commands(params, n, steps, opts.seed), dtype)
    state0 = _initial_state(params, n)

    def loss(p, s, c):
        final = batch_rollout(p, s, c, opts.dt, method=method, save="final", chunk=opts.chunk)
        return jnp.mean(jnp.sum(final.pos**2, -1) + jnp.sum(final.omega**2, -1))

    ours = _Compiled(jax.value_and_grad(loss), (params, state0, commands), steps, COMPILER_OPTIONS)
    theirs: list[_Compiled] = []
    error_row = None
    if "crazyflow" in baselines:
        log(f"{method} {dtype} gradient N={n}, {steps} steps: crazyflow")
        sim, rpm = _crazyflow_sim(params, n, opts.dt, method, state0)
        held = np.asarray(commands[:, 0], np.float64)
        sim.rotor_vel_control(jnp.asarray(held[:, None, :] * rpm, sim.data.states.pos.dtype))
        data = sim.data
        step = sim._step

        def cf_loss(p, data):
            out = step(data.replace(params=p), n_steps=steps)
            return jnp.mean(jnp.sum(out.states.pos**2, -1) + jnp.sum(out.states.ang_vel**2, -1))

        try:
            # As crazyflow's users compile it (XLA's defaults), and with jaxquad's options.
            cf_grad = jax.value_and_grad(cf_loss)
            theirs = [
                _Compiled(cf_grad, (data.params, data), steps, options)
                for options in (None, COMPILER_OPTIONS)
            ]
        except Exception as exc:  # noqa: BLE001  (a baseline that cannot be differentiated)
            error_row = {
                "impl": "crazyflow",
                "method": method,
                "dtype": dtype,
                "n": n,
                "steps": steps,
                "error": f"{type(exc).__name__}: {exc}",
            }
    times = _interleaved_times([c.run for c in [ours, *theirs]], opts.repeats)
    rows = [ours.row("jaxquad", method, dtype, n, times[0])]
    if theirs:
        cf_dtype = str(data.states.pos.dtype)
        cf_row = theirs[0].row("crazyflow", method, cf_dtype, n, times[1])
        other = theirs[1].row("crazyflow", method, cf_dtype, n, times[2])
        _also(cf_row, "jaxquad_options", other)
        _, g = theirs[0].out
        cf_row["finite_gradient"] = all(
            bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(g)
        )
        cf_row["interleaved_with_jaxquad"] = True
        rows.append(cf_row)
    elif error_row is not None:
        rows.append(error_row)
    return rows


# --------------------------------------------------------------------------- devices


def _measure_devices(opts: BenchOptions, notes: list[str], log) -> list[dict]:
    """Throughput on 1 and on `opts.devices` CPU devices, in a child process (the number of
    CPU devices is fixed when JAX starts)."""
    sizes = [n for n in opts.n if n >= 1000 and n % opts.devices == 0] or [max(opts.n)]
    sizes = [n for n in sizes if n % opts.devices == 0]
    if not sizes:
        notes.append(f"devices: skipped, no N divisible by {opts.devices}")
        return []
    config = dataclasses.replace(
        opts, n=tuple(sizes), methods=opts.methods[:1], dtypes=opts.dtypes[:1]
    )
    env = dict(os.environ)
    flag = f"--xla_force_host_platform_device_count={opts.devices}"
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
    env["JAX_PLATFORMS"] = "cpu"
    log(f"{config.methods[0]} {config.dtypes[0]} on 1 and {opts.devices} CPU devices: N={sizes}")
    proc = subprocess.run(
        [sys.executable, "-c", "import sys, jaxquad.bench as b; sys.exit(b._devices_child())"],
        input=json.dumps(vars(config)),
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        tail = " ".join(proc.stderr.strip().splitlines()[-1:])
        notes.append(f"devices: the child process failed ({tail})")
        return []
    return json.loads(proc.stdout)


def _devices_child() -> int:
    """In a process started with several CPU devices: time 1 device against all of them, the
    runs of the two interleaved."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    raw = json.loads(sys.stdin.read())
    raw = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
    opts = BenchOptions(**raw)
    method, dtype = opts.methods[0], opts.dtypes[0]
    count = len(jax.devices())
    mesh = Mesh(np.array(jax.devices()), ("vehicles",))
    spec = PartitionSpec("vehicles")
    rows = []
    with jax.enable_x64(dtype == "float64"):
        params = bench_vehicle(opts.terms, dtype=dtype)

        def fwd(s, c):
            return batch_rollout(
                params, s, c, opts.dt, method=method, save="final", chunk=opts.chunk
            )

        sharded = jax.shard_map(fwd, mesh=mesh, in_specs=(spec, spec), out_specs=spec)
        for n in opts.n:
            commands = jnp.asarray(_commands(params, n, opts.steps, opts.seed), dtype)
            state0 = _initial_state(params, n)
            place = NamedSharding(mesh, spec)
            s_sh = jax.device_put(state0, place)
            c_sh = jax.device_put(commands, place)
            # Timed in turn, so that both see the same machine.
            single = _Compiled(fwd, (state0, commands), opts.steps, COMPILER_OPTIONS)
            split = _Compiled(sharded, (s_sh, c_sh), opts.steps, COMPILER_OPTIONS)
            times = _interleaved_times([single.run, split.run], opts.repeats)
            one = single.row("jaxquad", method, dtype, n, times[0], devices=1)
            many = split.row("jaxquad", method, dtype, n, times[1], devices=count)
            many["speedup"] = one["median_s"] / many["median_s"]
            many.update(_state_diff(split.out, single.out))
            rows += [one, many]
            del commands, s_sh, c_sh
    print(json.dumps(rows))
    return 0


# --------------------------------------------------------------------------- output


def _version(name: str) -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


LABELS = {
    "jaxquad": "jaxquad",
    "jax": "hand-written JAX",
    "numpy": "NumPy",
    "scipy": "solve_ivp",
    "crazyflow": "crazyflow",
    "rotorpy": "RotorPy",
}


def _fmt_rate(x: float) -> str:
    """Vehicle-steps per second, in M/s with 3 significant digits."""
    m = x / 1e6
    return f"{m:.3g}"


def _find(rows, **keys):
    for row in rows:
        if all(row.get(k) == v for k, v in keys.items()):
            return row
    return None


def format_table(res: dict) -> str:
    """The results as plain-text tables (throughput in M vehicle-steps/s)."""
    opts = res["options"]
    rows = res["results"]
    lines = [
        f"jaxquad bench: seed004 with {'+'.join(res['vehicle']['terms']) or 'no optional terms'}"
        f", {opts['steps']} steps of {opts['dt']:g} s, final state only",
        f"{res['cpu']}, {res['cores']} cores, jax {res['jax']} on {res['device']}; "
        f"load average {res['load_average_before'][0]:.2f} before, "
        f"{res['load_average_after'][0]:.2f} after",
        f"XLA_FLAGS={res.get('xla_flags') or '(none)'}; jaxquad's blocks of "
        f"{res.get('chunk') or 'N'} vehicles",
        f"M vehicle-steps/s, median of {opts['repeats']} runs (baselines: of at most "
        f"{BASELINE_MAX_REPEATS}); (x) = jaxquad's speed-up over that baseline",
        "compile s: jit(..., compiler_options=jaxquad.COMPILER_OPTIONS).lower().compile(), "
        f"median of {COMPILE_REPEATS} from empty caches (XLA's defaults in brackets); "
        "B/vehicle: XLA's memory_analysis() (arguments + outputs + temporaries) / N; "
        "fusions: kernels per step in the compiled scan body",
    ]
    impls = [
        b
        for b in ("jax", "numpy", "crazyflow", "rotorpy", "scipy")
        if any(r["impl"] == b for r in rows)
    ]
    for method in opts["methods"]:
        for dtype in opts["dtypes"]:
            head = f"{'N':>7} {'compile s':>16} {'B/vehicle':>9} {'fusions':>7} {'jaxquad':>8}"
            for b in impls:
                head += f" {LABELS[b]:>19}"
            head += f" {'max |dpos| NumPy':>17}"
            body = []
            for n in opts["n"]:
                jq = _find(rows, impl="jaxquad", method=method, dtype=dtype, n=n)
                if jq is None:
                    continue
                mem = jq.get("memory_bytes_per_vehicle")
                default = jq.get("xla_defaults", {}).get("compile_s")
                compile_cell = f"{jq['compile_s']:.2f}" + (
                    "" if default is None else f" ({default:.2f})"
                )
                line = (
                    f"{n:>7} {compile_cell:>16} "
                    f"{'-' if mem is None else f'{mem:.0f}':>9} "
                    f"{jq.get('scan_body_fusions') or '-':>7} "
                    f"{_fmt_rate(jq['vehicle_steps_per_s']):>8}"
                )
                for b in impls:
                    base = _baseline_row(rows, b, method, dtype, n)
                    if base is None:
                        cell = "-"
                    else:
                        ratio = jq["vehicle_steps_per_s"] / base["vehicle_steps_per_s"]
                        cell = f"{_fmt_rate(base['vehicle_steps_per_s'])} ({ratio:.3g}x)"
                    line += f" {cell:>19}"
                npy = _find(rows, impl="numpy", method=method, dtype=dtype, n=n)
                line += f" {'-' if npy is None else format(npy['max_pos_diff_m'], '.1e'):>17}"
                body.append(line)
            if body:
                lines += ["", f"{method} {dtype}", head, *body]
    notes = []
    if any(r["impl"] == "crazyflow" for r in rows):
        notes.append(
            "crazyflow: its fastest path, Sim._step(n_steps=T), the command held "
            "over the T steps (jaxquad reads a new command every step)"
        )
    if any(r["impl"] in ("jax", "crazyflow") for r in rows):
        notes.append(
            "jaxquad compiles with jaxquad.COMPILER_OPTIONS, the JAX baselines as written and "
            "shipped (XLA's default options)"
        )
    for impl, what in (("jax", "forward"), ("crazyflow", "forward"), ("crazyflow", "gradient")):
        same = [
            f"{r['method']} {r['dtype']} N={r['n']} "
            f"{_fmt_rate(r['jaxquad_options']['vehicle_steps_per_s'])}"
            for r in (rows if what == "forward" else res["grad"] or [])
            if r["impl"] == impl and "jaxquad_options" in r
        ]
        if same:
            notes.append(
                f"{LABELS[impl]} {what} compiled with jaxquad.COMPILER_OPTIONS, M vehicle-steps/s: "
                + ", ".join(same)
            )
    if any(r["impl"] == "rotorpy" for r in rows):
        steps = {r["steps"] for r in rows if r["impl"] == "rotorpy"}
        notes.append(
            f"RotorPy: float64 (PyTorch), timed over {min(steps)} steps, N <= "
            f"{BASELINE_MAX_N['rotorpy']}"
        )
    if any(r["impl"] == "scipy" for r in rows):
        notes.append(
            "solve_ivp: RK45, rtol 1e-3, atol 1e-6 (ode45's defaults), float64, "
            f"one vehicle at a time, N <= {BASELINE_MAX_N['scipy']}"
        )
    if res["grad"]:
        lines += [
            "",
            "gradient: value_and_grad of mean(|pos_T|^2 + |omega_T|^2) with respect to "
            "every parameter, M vehicle-steps/s; crazyflow's runs interleaved with jaxquad's",
        ]
        lines.append(
            f"{'method':>6} {'dtype':>8} {'N':>6} {'steps':>5} {'compile s':>9} "
            f"{'jaxquad':>8} {'crazyflow':>17}"
        )
        for row in res["grad"]:
            if row["impl"] != "jaxquad":
                continue
            cf = _find(
                res["grad"], impl="crazyflow", method=row["method"], dtype=row["dtype"], n=row["n"]
            )
            if cf is None:
                cell = "-"
            elif "error" in cf:
                cell = "fails"
            else:
                ratio = row["vehicle_steps_per_s"] / cf["vehicle_steps_per_s"]
                cell = f"{_fmt_rate(cf['vehicle_steps_per_s'])} ({ratio:.3g}x)"
            lines.append(
                f"{row['method']:>6} {row['dtype']:>8} {row['n']:>6} {row['steps']:>5} "
                f"{row['compile_s']:>9.2f} {_fmt_rate(row['vehicle_steps_per_s']):>8} {cell:>17}"
            )
        for cf in res["grad"]:
            if cf["impl"] == "crazyflow" and "error" in cf:
                notes.append(f"crazyflow gradient ({cf['method']}): {cf['error'][:200]}")
    if res["devices"]:
        lines += [
            "",
            "CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count, "
            "shard_map over the vehicles), M vehicle-steps/s",
        ]
        lines.append(
            f"{'method':>6} {'dtype':>8} {'N':>7} {'1 device':>9} {'sharded':>9} "
            f"{'devices':>7} {'speed-up':>8}"
        )
        for row in res["devices"]:
            if row["devices"] == 1:
                continue
            one = _find(res["devices"], n=row["n"], devices=1)
            lines.append(
                f"{row['method']:>6} {row['dtype']:>8} {row['n']:>7} "
                f"{_fmt_rate(one['vehicle_steps_per_s']):>9} "
                f"{_fmt_rate(row['vehicle_steps_per_s']):>9} {row['devices']:>7} "
                f"{row['speedup']:>7.2f}x"
            )
    notes += res["notes"]
    if notes:
        lines += [""] + [f"note: {n}" for n in notes]
    return "\n".join(lines)


def _baseline_row(rows, impl, method, dtype, n):
    if impl == "scipy":
        return _find(rows, impl="scipy", n=n) if method == "rk4" else None
    if impl == "rotorpy":
        return _find(rows, impl="rotorpy", n=n) if method == "rk4" else None
    return _find(rows, impl=impl, method=method, dtype=dtype, n=n)


def plot_throughput(res: dict, path) -> None:
    """Log-log plot of throughput against N, one panel per (method, dtype), as PNG."""
    from jaxquad.plots import _pyplot

    plt = _pyplot()
    opts = res["options"]
    combos = [(m, d) for m in opts["methods"] for d in opts["dtypes"]]
    cols = min(2, len(combos))
    rows_n = -(-len(combos) // cols)
    fig, axes = plt.subplots(
        rows_n, cols, figsize=(6.5 * cols, 4.6 * rows_n), squeeze=False, layout="constrained"
    )
    styles = {
        "jaxquad": ("C0", "o", "-"),
        "jax": ("C1", "s", "--"),
        "numpy": ("C2", "^", "-"),
        "crazyflow": ("C3", "D", "-"),
        "rotorpy": ("C4", "v", "-"),
        "scipy": ("C5", "x", "-"),
    }
    for ax, (method, dtype) in zip(axes.flat, combos, strict=False):
        for impl, (color, marker, line) in styles.items():
            pts = []
            for n in opts["n"]:
                row = _baseline_row(res["results"], impl, method, dtype, n)
                if row is not None:
                    pts.append((n, row["vehicle_steps_per_s"]))
            if pts:
                label = LABELS[impl]
                if impl in ("rotorpy", "scipy"):
                    label += " (float64)"
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, marker=marker, linestyle=line, color=color, label=label)
        dev = [
            r
            for r in res["devices"]
            if r["devices"] > 1 and r["method"] == method and r["dtype"] == dtype
        ]
        if dev:
            one = [
                r
                for r in res["devices"]
                if r["devices"] == 1 and r["method"] == method and r["dtype"] == dtype
            ]
            ax.plot(
                [r["n"] for r in one],
                [r["vehicle_steps_per_s"] for r in one],
                marker="o",
                markerfacecolor="none",
                linestyle=":",
                color="C0",
                label="jaxquad, 1 device (same child process)",
            )
            ax.plot(
                [r["n"] for r in dev],
                [r["vehicle_steps_per_s"] for r in dev],
                marker="*",
                markersize=11,
                linestyle=":",
                color="C0",
                label=f"jaxquad, {dev[0]['devices']} CPU devices",
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("vehicles N")
        ax.set_ylabel("vehicle-steps per second")
        ax.set_title(f"{method.upper()}, {dtype}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(combos) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"jaxquad bench: seed004 + {'+'.join(res['vehicle']['terms']) or 'rigid rotors'}, "
        f"{opts['steps']} steps of {opts['dt']:g} s; {res['cpu']}, {res['cores']} cores"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
