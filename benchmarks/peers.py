"""The peers `jaxquad.batch_rollout` is measured against, on the same vehicle, initial states
and commands (see benchmarks/harness.py for what is timed):

* `batch_last_rollout`: a hand-written, vectorised, batch-last NumPy Runge-Kutta step of the
  same force model (every state component one row of N vehicles);
* `jax_batch_last`: the same hand-written rows under `jax.jit` and `lax.scan`: what XLA makes
  of the equations written out by hand, row by row;
* `scipy_rollout`: `scipy.integrate.solve_ivp` (RK45 at MATLAB ode45's default tolerances,
  rtol 1e-3, atol 1e-6), one vehicle after another, float64;
* `crazyflow_sim`: crazyflow 0.4.0's `Sim` (first-principles physics, its RK4 or Euler,
  rotor-speed commands), one drone in each of N worlds, its parameters set to the same vehicle
  (and its command limits replaced by `replace_clip`);
* `rotorpy_rollout`: RotorPy 3.0.0's `BatchedMultirotor` (PyTorch, float64, its RK4).

The hand-written baselines repeat the force model's equations on purpose: they are the
independent implementation that `batch_rollout`'s final states are checked against.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import importlib.util
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad import TABLEAUS, Params, State, Tableau, Terms

__all__ = [
    "BASELINES",
    "CRAZYFLOW_LIFT",
    "available",
    "batch_last_rollout",
    "crazyflow_final",
    "crazyflow_sim",
    "jax_batch_last",
    "replace_clip",
    "rotorpy_rollout",
    "scipy_rollout",
    "state_diff",
]

BASELINES = ("numpy", "jax", "scipy", "crazyflow", "rotorpy")
CRAZYFLOW_LIFT = 10.0  # m: crazyflow clips z at the floor; its drones start this high


# --------------------------------------------------------------------------- state rows


def _state_rows(state: State) -> tuple[np.ndarray, ...]:
    """Batch-first `State` -> tuple of component rows (N,), float64 NumPy."""
    leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves(state)]
    return tuple(row for leaf in leaves for row in leaf.T)


def _rows_state(rows: Sequence[Any], num_rotors: int, stack=np.stack) -> State:
    """Tuple of component rows (N,) -> batch-first `State`."""
    cuts = [0, 3, 6, 10, 13, 13 + num_rotors]
    leaves = [stack(rows[a:b], axis=-1) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    return State(*leaves)


def state_diff(a: State, b: State) -> dict[str, float]:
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


def jax_batch_last(params: Params, dt: float, method: str) -> Callable[[State, Any], State]:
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


# --------------------------------------------------------------------------- baselines


def scipy_rollout(params: Params, state0: State, commands: np.ndarray, dt: float) -> State:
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


def crazyflow_sim(params: Params, n: int, dt: float, method: str, state0: State):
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
    replace_clip(sim, lo, hi)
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


def replace_clip(sim, lo: float, hi: float) -> None:
    """Set the command limits of crazyflow's pipeline (in RPM) and rebuild its step."""
    from crazyflow.dynamics import Dynamics
    from crazyflow.sim.sim import clip_rotor_vel_cmd

    sim.step_pipeline["clip_rotor_vel_cmd"] = functools.partial(
        clip_rotor_vel_cmd, lower=lo, upper=hi, dynamics=Dynamics.first_principles
    )
    sim.build_step_fn()


def crazyflow_final(sim, rpm: float, num_rotors: int, data) -> State:
    s = data.states
    return State(
        np.asarray(s.pos[:, 0], np.float64) - np.array([0.0, 0.0, CRAZYFLOW_LIFT]),
        np.asarray(s.vel[:, 0], np.float64),
        np.asarray(s.quat[:, 0], np.float64),
        np.asarray(s.ang_vel[:, 0], np.float64),
        np.asarray(s.rotor_vel[:, 0], np.float64) / rpm,
    )


def rotorpy_rollout(params: Params, state0: State, commands: np.ndarray, dt: float):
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
    return importlib.util.find_spec(name)


def available(name: str) -> str | None:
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
        version = importlib.metadata.version("crazyflow")
        if version != "0.4.0":
            return f"crazyflow: skipped, version {version} installed (the benchmark needs 0.4.0)"
        try:  # crazyflow must be imported before SciPy (it sets SCIPY_ARRAY_API)
            import crazyflow.sim  # noqa: F401
        except Exception as exc:  # noqa: BLE001
            return f"crazyflow: skipped, it fails to import ({' '.join(str(exc).split())})"
    return None
