r"""The planar single-track (bicycle) car: rear-wheel drive, no-slip kinematics, D'Alembert forces.

The car is one rigid body moving in the ground plane on two wheels: a driven rear wheel and a
steered, free-rolling front wheel, a wheelbase ``l`` apart. Neither wheel slips sideways (the
no-slip, or kinematic, single-track model). The driver prescribes the rear-axle speed ``v(t)``
and the steering angle ``delta(t)``; the model returns the path and the ground forces that the
motion needs.

Frames and signs
----------------
World frame: x, y in the ground plane, z up; ``yaw`` is the heading of the car's x axis from
world x, counter-clockwise positive. Body frame: origin at the rear axle, x forward along the
car, y to the left. The centre of mass (CG) sits on the x axis a distance ``a = cg_to_rear``
ahead of the rear axle (``0 < a < l``). A positive steering angle turns left.

Kinematics (no slip)
--------------------
The rear axle moves along the car's heading with speed ``v``. The front axle, at ``l e_x``,
moves with ``v e_x + r l e_y``; no side slip there means this velocity points along the front
wheel, ``(cos delta, sin delta)``, so the yaw rate is::

    r = v tan(delta) / l,         dr/dt = (dv/dt tan(delta) + v (1 + tan^2 delta) ddelta/dt) / l.

With constant steering the rear axle runs on a circle of radius ``R = l / tan(delta)`` (the
"turn radius" of this module), the CG on one of radius ``sqrt(R^2 + a^2)``. The CG velocity
and acceleration in body components (the frame turns at ``r``) are::

    v_cg = (v,  r a),      a_cg = (dv/dt - r^2 a,  v r + a dr/dt).

Forces (D'Alembert)
-------------------
The ground acts on the rear wheel with the traction ``F_t`` along body x and the lateral force
``F_r`` along body y, and on the front wheel with a lateral force ``F_f`` perpendicular to the
front wheel, along ``(-sin delta, cos delta)`` (free rolling, no rolling resistance, so nothing
along the front wheel). Newton along body x and y, and the moment about the CG (the front force
acts ``l - a`` ahead of it, the rear force ``a`` behind; ``F_f``'s x part passes through the
body axis and has no moment)::

    m (dv/dt - r^2 a) = F_t - F_f sin(delta)
    m (v r + a dr/dt) = F_r + F_f cos(delta)
    I_z dr/dt         = F_f cos(delta) (l - a) - F_r a

Three linear equations in three unknowns; with ``a_y = v r + a dr/dt``::

    F_f cos(delta) = (I_z dr/dt + m a a_y) / l
    F_r            = m a_y - F_f cos(delta)     = (m (l - a) a_y - I_z dr/dt) / l
    F_t            = m (dv/dt - r^2 a) + F_f cos(delta) tan(delta)

Substituting ``r = v tan(delta) / l`` the two centripetal terms in ``F_t`` cancel exactly
(``-m a r^2 + m a v r tan(delta) / l = 0``), leaving::

    F_t = m dv/dt + (I_z + m a^2) (tan(delta) / l) dr/dt.

So at constant speed on a constant curve the tractive force is exactly zero, although the front
lateral force has a component ``-F_f sin(delta)`` against the motion: the CG lies ahead of the
rear axle, and the body-x part of its centripetal acceleration, ``-r^2 a``, is supplied by that
very component. With constant steering and acceleration ``A``, ``dr/dt = A tan(delta) / l`` and
``F_t = A (m + (I_z + m a^2) tan^2(delta) / l^2)``: the yaw inertia about the rear axle adds an
effective mass.

Energy
------
The lateral forces do no work (each is perpendicular to its wheel's velocity), so the power of
the traction is the rate of change of the kinetic energy::

    E = 1/2 m |v_cg|^2 + 1/2 I_z r^2 + 1/2 J_w (v / r_w)^2,
    dE/dt = F_t v + J_w (v / r_w^2) dv/dt = M_w v / r_w,

where ``J_w`` (``wheel_inertia``, optional) is the spin inertia of the driven rear axle about
its axis and ``M_w`` the torque the motor applies at the driven wheels::

    M_w = F_t r_w + J_w (dv/dt) / r_w.

The front wheel's spin inertia is neglected (spinning it up would need a force along the
front wheel). The model has no tyre friction limit: at the example's speeds on a 20 m curve the
lateral acceleration is 2.5 g (80 km/h) to 5.7 g (120 km/h), far beyond real tyres; the figures
are what the no-slip idealisation demands.

Every function works on one car; batch with `jax.vmap`, differentiate with `jax.grad`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._pytree import pytree_dataclass
from jaxquad.errors import UserError

__all__ = [
    "CarParams",
    "CarState",
    "CarCommand",
    "CarForces",
    "CarTrajectory",
    "make_car",
    "validate_car",
    "example_car",
    "EXAMPLE_CAR",
    "EXAMPLE_TURN_RADIUS",
    "EXAMPLE_CASES",
    "steer_for_radius",
    "turn_radius",
    "car_state",
    "yaw_rate",
    "yaw_acceleration",
    "cg_velocity",
    "cg_acceleration",
    "car_forces",
    "kinetic_energy",
    "wheel_power",
    "car_derivative",
    "car_step",
    "simulate_car",
    "ramp_schedule",
]

Array = jax.Array

_CAR_FIELDS = ("mass", "yaw_inertia", "wheelbase", "cg_to_rear", "wheel_radius", "wheel_inertia")


@pytree_dataclass
class CarParams:
    """Physical constants of a single-track car. SI units.

    Attributes:
      mass: () kg.
      yaw_inertia: () moment of inertia about the vertical axis through the CG, kg m^2.
      wheelbase: () distance l from the rear to the front axle, m.
      cg_to_rear: () distance a of the CG ahead of the rear axle, 0 < a < l, m.
      wheel_radius: () rolling radius r_w of the driven rear wheel, m.
      wheel_inertia: () spin inertia J_w of the driven rear axle (wheels and what turns with
        them, referred to the wheel speed), kg m^2; 0 neglects it.

    Leaves may carry a leading batch axis (one car per row).
    """

    mass: Array
    yaw_inertia: Array
    wheelbase: Array
    cg_to_rear: Array
    wheel_radius: Array
    wheel_inertia: Array

    def replace(self, **changes: Any) -> CarParams:
        """A copy with some fields changed (new leaves take the replaced leaves' dtype)."""
        changes = {k: jnp.asarray(v, dtype=getattr(self, k).dtype) for k, v in changes.items()}
        return dataclasses.replace(self, **changes)


@pytree_dataclass
class CarState:
    """State of one car (leaves may carry leading batch or time axes).

    Attributes:
      x, y: () position of the rear axle centre, world frame, m.
      yaw: () heading of the body x axis from world x, counter-clockwise, rad.
      speed: () rear-axle speed v along the body x axis, m/s.
      steer: () front-wheel steering angle delta, positive left, rad.
    """

    x: Array
    y: Array
    yaw: Array
    speed: Array
    steer: Array

    def replace(self, **changes: Any) -> CarState:
        return dataclasses.replace(self, **changes)


@pytree_dataclass
class CarCommand:
    """The driver's input, held over a step (leaves may carry leading axes).

    Attributes:
      accel: () dv/dt, rear-axle acceleration along the body x axis, m/s^2.
      steer_rate: () d(delta)/dt, rad/s.
    """

    accel: Array
    steer_rate: Array


@pytree_dataclass
class CarForces:
    """Ground forces and motor torque that a motion needs (leaves may carry leading axes).

    Attributes:
      traction: () F_t, rear wheel, along body x, N.
      front: () F_f, front wheel, perpendicular to the front wheel, positive to its left, N.
      rear: () F_r, rear wheel, along body y (left), N.
      motor_torque: () M_w = F_t r_w + J_w (dv/dt) / r_w, at the driven wheels, N m.
    """

    traction: Array
    front: Array
    rear: Array
    motor_torque: Array


@pytree_dataclass
class CarTrajectory:
    """A simulated run: T+1 samples.

    Attributes:
      t: (T+1,) time, s.
      state: `CarState` with (T+1,) leaves.
      forces: `CarForces` with (T+1,) leaves; sample k uses the command of step k (the one
        acting from t_k on), the last sample the last command.
    """

    t: Array
    state: CarState
    forces: CarForces


# --------------------------------------------------------------------------- construction


def validate_car(values: dict[str, float], names: dict[str, str] | None = None) -> None:
    """Check car constants (plain floats); raise `UserError` naming the bad one.

    Args:
      values: the `CarParams` fields as floats (``wheel_inertia`` may be missing).
      names: how to name each field in a message (e.g. CLI options); default
        ``parameter 'mass'``.
    """

    def name(key: str) -> str:
        return names[key] if names and key in names else f"parameter '{key}'"

    for key in _CAR_FIELDS:
        if key not in values:
            if key == "wheel_inertia":
                continue
            raise UserError(f"{name(key)}: required")
        value = values[key]
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)):
            raise UserError(f"{name(key)}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise UserError(f"{name(key)}: must be finite, got {value}")
        if key == "wheel_inertia":
            if value < 0:
                raise UserError(f"{name(key)}: must be non-negative, got {value:g}")
        elif value <= 0:
            raise UserError(f"{name(key)}: must be positive, got {value:g}")
    if not values["cg_to_rear"] < values["wheelbase"]:
        raise UserError(
            f"{name('cg_to_rear')}: the centre of mass must lie between the axles, "
            f"closer to the rear one than the wheelbase {values['wheelbase']:g} m, "
            f"got {values['cg_to_rear']:g}"
        )


def make_car(
    *,
    mass: float,
    yaw_inertia: float,
    wheelbase: float,
    cg_to_rear: float,
    wheel_radius: float,
    wheel_inertia: float = 0.0,
    dtype: Any = None,
) -> CarParams:
    """A validated `CarParams` from SI values (see `CarParams`); `UserError` names a bad one.

    Args:
      dtype: floating dtype of the leaves; default JAX's default float.
    """
    values = dict(
        mass=mass,
        yaw_inertia=yaw_inertia,
        wheelbase=wheelbase,
        cg_to_rear=cg_to_rear,
        wheel_radius=wheel_radius,
        wheel_inertia=wheel_inertia,
    )
    validate_car({k: float(v) if _is_real(v) else v for k, v in values.items()})
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    return CarParams(**{k: jnp.asarray(float(v), dtype) for k, v in values.items()})


def _is_real(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float, np.number))


#: The example car of the course notes on vehicle dynamics: m 1300 kg, I_z 2500 kg m^2,
#: l 2.5 m, CG 1.3 m ahead of the rear axle, wheel radius 0.3367 m, wheel inertia neglected.
EXAMPLE_CAR = dict(
    mass=1300.0,
    yaw_inertia=2500.0,
    wheelbase=2.5,
    cg_to_rear=1.3,
    wheel_radius=0.3367,
    wheel_inertia=0.0,
)

#: The example's curve: the rear axle on a 20 m circle, tan(delta) = l / R = 0.125.
EXAMPLE_TURN_RADIUS = 20.0

#: The example's three cases on that curve: (speed km/h, acceleration m/s^2, until km/h).
EXAMPLE_CASES: dict[str, tuple[float, float, float | None]] = {
    "80 km/h": (80.0, 0.0, None),
    "120 km/h": (120.0, 0.0, None),
    "80 to 120 km/h at 9.82 m/s^2": (80.0, 9.82, 120.0),
}


def example_car(dtype: Any = None) -> CarParams:
    """The example car of the course notes (`EXAMPLE_CAR`); drive it on `EXAMPLE_TURN_RADIUS`."""
    return make_car(**EXAMPLE_CAR, dtype=dtype)


# Former names, kept working.
lecture_car = example_car
LECTURE_CAR, LECTURE_TURN_RADIUS, LECTURE_CASES = EXAMPLE_CAR, EXAMPLE_TURN_RADIUS, EXAMPLE_CASES


def steer_for_radius(wheelbase: Array | float, radius: Array | float) -> Array:
    """Steering angle delta = atan(l / R) that puts the rear axle on a circle of radius R, rad."""
    return jnp.arctan2(wheelbase, radius)


def turn_radius(wheelbase: Array | float, steer: Array | float) -> Array:
    """Radius R = l / tan(delta) of the rear axle's circle, m (inf for delta = 0)."""
    return wheelbase / jnp.tan(steer)


def car_state(
    *,
    speed: Array | float,
    steer: Array | float = 0.0,
    x: Array | float = 0.0,
    y: Array | float = 0.0,
    yaw: Array | float = 0.0,
    dtype: Any = None,
) -> CarState:
    """A `CarState` from scalars (rear axle at (x, y), heading yaw, speed m/s, steer rad)."""
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    return CarState(
        x=jnp.asarray(x, dtype),
        y=jnp.asarray(y, dtype),
        yaw=jnp.asarray(yaw, dtype),
        speed=jnp.asarray(speed, dtype),
        steer=jnp.asarray(steer, dtype),
    )


# --------------------------------------------------------------------------- the model


@jax.jit
def yaw_rate(car: CarParams, state: CarState) -> Array:
    """r = v tan(delta) / l, rad/s."""
    return state.speed * jnp.tan(state.steer) / car.wheelbase


@jax.jit
def yaw_acceleration(car: CarParams, state: CarState, command: CarCommand) -> Array:
    """dr/dt = (dv/dt tan(delta) + v (1 + tan^2 delta) ddelta/dt) / l, rad/s^2."""
    tan = jnp.tan(state.steer)
    return (command.accel * tan + state.speed * (1.0 + tan * tan) * command.steer_rate) / (
        car.wheelbase
    )


@jax.jit
def cg_velocity(car: CarParams, state: CarState) -> Array:
    """(2,) velocity of the centre of mass, body frame (x forward, y left), m/s."""
    return jnp.stack([state.speed, yaw_rate(car, state) * car.cg_to_rear])


@jax.jit
def cg_acceleration(car: CarParams, state: CarState, command: CarCommand) -> Array:
    """(2,) inertial acceleration of the centre of mass in body components, m/s^2.

    ``(dv/dt - r^2 a, v r + a dr/dt)``.
    """
    r = yaw_rate(car, state)
    r_dot = yaw_acceleration(car, state, command)
    a = car.cg_to_rear
    return jnp.stack([command.accel - r * r * a, state.speed * r + a * r_dot])


@jax.jit
def car_forces(car: CarParams, state: CarState, command: CarCommand) -> CarForces:
    """Ground forces and wheel torque that hold the car on its no-slip motion.

    Solves the three D'Alembert equations of the module docstring for (F_t, F_f, F_r).

    Args:
      car: the car.
      state: its state (speed v and steering angle delta matter).
      command: dv/dt and d(delta)/dt at this instant.

    Returns:
      `CarForces` (N, N, N, N m).
    """
    m, a, l = car.mass, car.cg_to_rear, car.wheelbase
    tan = jnp.tan(state.steer)
    r = yaw_rate(car, state)
    r_dot = yaw_acceleration(car, state, command)
    a_y = state.speed * r + a * r_dot
    front_y = (car.yaw_inertia * r_dot + m * a * a_y) / l  # F_f cos(delta)
    rear = m * a_y - front_y
    # m (dv/dt - r^2 a) + F_f cos(delta) tan(delta), with the centripetal terms cancelled
    # analytically, so that constant speed on a constant curve gives exactly zero.
    traction = m * command.accel + (car.yaw_inertia + m * a * a) * (tan / l) * r_dot
    front = front_y / jnp.cos(state.steer)
    torque = traction * car.wheel_radius + car.wheel_inertia * command.accel / car.wheel_radius
    return CarForces(traction=traction, front=front, rear=rear, motor_torque=torque)


@jax.jit
def kinetic_energy(car: CarParams, state: CarState) -> Array:
    """E = 1/2 m |v_cg|^2 + 1/2 I_z r^2 + 1/2 J_w (v / r_w)^2, J."""
    v_cg = cg_velocity(car, state)
    r = yaw_rate(car, state)
    spin = state.speed / car.wheel_radius
    return 0.5 * (
        car.mass * jnp.sum(v_cg * v_cg) + car.yaw_inertia * r * r + car.wheel_inertia * spin**2
    )


@jax.jit
def wheel_power(car: CarParams, state: CarState, command: CarCommand) -> Array:
    """Power delivered at the driven wheels, M_w v / r_w = dE/dt, W."""
    return car_forces(car, state, command).motor_torque * state.speed / car.wheel_radius


@jax.jit
def car_derivative(car: CarParams, state: CarState, command: CarCommand) -> CarState:
    """d(state)/dt: (v cos yaw, v sin yaw, v tan(delta) / l, dv/dt, d(delta)/dt)."""
    return CarState(
        x=state.speed * jnp.cos(state.yaw),
        y=state.speed * jnp.sin(state.yaw),
        yaw=yaw_rate(car, state),
        speed=jnp.broadcast_to(command.accel, jnp.shape(state.speed)).astype(state.speed.dtype),
        steer=jnp.broadcast_to(command.steer_rate, jnp.shape(state.steer)).astype(
            state.steer.dtype
        ),
    )


def _rk4(car: CarParams, state: CarState, command: CarCommand, dt: Array) -> CarState:
    def axpy(s: CarState, h: Array, d: CarState) -> CarState:
        return jax.tree.map(lambda x, dx: x + h * dx, s, d)

    k1 = car_derivative(car, state, command)
    k2 = car_derivative(car, axpy(state, 0.5 * dt, k1), command)
    k3 = car_derivative(car, axpy(state, 0.5 * dt, k2), command)
    k4 = car_derivative(car, axpy(state, dt, k3), command)
    return jax.tree.map(
        lambda x, d1, d2, d3, d4: x + (dt / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4),
        state,
        k1,
        k2,
        k3,
        k4,
    )


@jax.jit
def car_step(car: CarParams, state: CarState, command: CarCommand, dt: Array | float) -> CarState:
    """One classical RK4 step of length dt (s), the command held over it."""
    return _rk4(car, state, command, jnp.asarray(dt, state.x.dtype))


@jax.jit
def simulate_car(
    car: CarParams, state0: CarState, commands: CarCommand, dt: Array | float
) -> CarTrajectory:
    """Integrate one car with RK4 over `lax.scan`, and the forces at every sample.

    Args:
      car: the car.
      state0: initial `CarState` (time 0).
      commands: `CarCommand` with (T,) leaves; step k holds command k (zero-order hold).
      dt: () step length, or (T,) one length per step (e.g. from `ramp_schedule`), s.

    Returns:
      `CarTrajectory` with T+1 samples. Speed and steering are integrated exactly (they are
      linear over a step); x, y and yaw to RK4 accuracy.
    """
    dtype = state0.x.dtype
    commands = jax.tree.map(lambda c: jnp.asarray(c, dtype), commands)
    steps = jnp.shape(commands.accel)[0]
    dts = jnp.broadcast_to(jnp.asarray(dt, dtype), (steps,))

    def one(state, xs):
        command, h = xs
        new = _rk4(car, state, command, h)
        return new, new

    _, states = jax.lax.scan(one, state0, (commands, dts))
    states = jax.tree.map(lambda x0, xs: jnp.concatenate([x0[None], xs]), state0, states)
    held = jax.tree.map(lambda c: jnp.concatenate([c, c[-1:]]), commands)
    forces = jax.vmap(car_forces, in_axes=(None, 0, 0))(car, states, held)
    t = jnp.concatenate([jnp.zeros((1,), dtype), jnp.cumsum(dts)])
    return CarTrajectory(t=t, state=states, forces=forces)


def ramp_schedule(
    speed: float,
    accel: float,
    until: float | None,
    duration: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Step lengths and accelerations for "accelerate at `accel` until `until`, then hold".

    The time grid is ``0, dt, 2 dt, ...`` up to `duration` (the last step may be shorter),
    with the instant the speed reaches `until` added as a sample, so that no step straddles the
    change of acceleration and the speed profile is integrated exactly.

    Args:
      speed: initial rear-axle speed, m/s.
      accel: dv/dt while ramping, m/s^2 (0: constant speed).
      until: speed at which the ramp stops, m/s, or None to ramp for the whole run.
      duration: run length, s.
      dt: nominal step, s.

    Returns:
      (dts, accels): (T,) step lengths, s, and (T,) acceleration of each step, m/s^2.
    """
    n = int(math.floor(duration / dt + 1e-9))
    times = [k * dt for k in range(n + 1)]
    if duration - times[-1] > 1e-9 * dt:
        times.append(duration)
    else:
        times[-1] = duration
    switch = None
    if accel != 0.0 and until is not None:
        switch = (until - speed) / accel
        if 0.0 < switch < duration:
            near = min(times, key=lambda t: abs(t - switch))
            if abs(near - switch) <= 1e-9 * dt:
                times[times.index(near)] = switch
            else:
                times.append(switch)
                times.sort()
    grid = np.asarray(times, dtype=np.float64)
    dts = np.diff(grid)
    if switch is None:
        accels = np.full(dts.shape, float(accel))
    else:
        accels = np.where(grid[1:] <= switch * (1 + 1e-12) + 1e-15, accel, 0.0)
    return dts, accels
