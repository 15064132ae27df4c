"""The single-track car: the example cases of the course notes against an independent
derivation, closed forms, the energy equation, kinematics, gradients and batching (the
`jaxquad ground` command: tests/cli/test_ground_command.py)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import IZ, KMH, RW, TAN, A, L, M, example_delta, reference_forces

import jaxquad
from jaxquad.errors import UserError
from jaxquad.extras.ground import (
    EXAMPLE_CAR,
    EXAMPLE_CASES,
    EXAMPLE_TURN_RADIUS,
    CarCommand,
    car_derivative,
    car_forces,
    car_state,
    example_car,
    kinetic_energy,
    make_car,
    ramp_schedule,
    simulate_car,
    steer_for_radius,
    turn_radius,
    wheel_power,
)


def cmd(accel: float = 0.0, steer_rate: float = 0.0) -> CarCommand:
    return CarCommand(accel=jnp.asarray(accel), steer_rate=jnp.asarray(steer_rate))


# --------------------------------------------------------------------------- the example car


def test_example_preset_and_curve():
    car = example_car(jnp.float64)
    assert float(car.mass) == M and float(car.yaw_inertia) == IZ
    assert float(car.wheelbase) == L and float(car.cg_to_rear) == A
    assert float(car.wheel_radius) == RW and float(car.wheel_inertia) == 0.0
    delta = steer_for_radius(car.wheelbase, EXAMPLE_TURN_RADIUS)
    assert float(jnp.tan(delta)) == pytest.approx(TAN, rel=1e-15)
    assert float(turn_radius(car.wheelbase, delta)) == pytest.approx(20.0, rel=1e-14)


@pytest.mark.parametrize("name", list(EXAMPLE_CASES))
def test_example_cases_match_independent_derivation(name):
    kmh, accel, until = EXAMPLE_CASES[name]
    car = example_car(jnp.float64)
    delta = example_delta()
    speeds = [kmh * KMH] if until is None else np.linspace(kmh, until, 9)[:-1] * KMH
    for v in speeds:
        f = car_forces(car, car_state(speed=v, steer=delta), cmd(accel))
        ref = reference_forces(v, accel, lambda t: delta)
        got = (f.traction, f.front, f.rear, f.motor_torque)
        scale = abs(ref[1])
        for g, e in zip(got, ref, strict=True):
            assert float(g) == pytest.approx(e, rel=1e-9, abs=1e-9 * scale)


def test_example_cases_hand_numbers():
    """The example cases from the closed forms of the module docstring, by hand."""
    car = example_car(jnp.float64)
    delta = example_delta()
    cos = math.cos(delta)
    for kmh in (80.0, 120.0):
        v = kmh * KMH
        f = car_forces(car, car_state(speed=v, steer=delta), cmd())
        assert float(f.traction) == 0.0  # exactly: the centripetal terms cancel analytically
        assert float(f.motor_torque) == 0.0
        assert float(f.front) == pytest.approx(M * A * v**2 * TAN / (L**2 * cos), rel=1e-12)
        assert float(f.rear) == pytest.approx(M * (L - A) * v**2 * TAN / L**2, rel=1e-12)
    f80 = car_forces(car, car_state(speed=80 * KMH, steer=delta), cmd())
    assert float(f80.front) == pytest.approx(16821.2538, rel=1e-8)
    assert float(f80.rear) == pytest.approx(15407.4074, rel=1e-8)
    # Accelerating: F_t = A (m + (I_z + m a^2) tan^2 / l^2), the same at every speed.
    traction = 9.82 * (M + (IZ + M * A**2) * TAN**2 / L**2)
    assert traction == pytest.approx(12881.31135, rel=1e-12)
    for kmh in (80.0, 100.0, 119.0):
        f = car_forces(car, car_state(speed=kmh * KMH, steer=delta), cmd(9.82))
        assert float(f.traction) == pytest.approx(traction, rel=1e-12)
        assert float(f.motor_torque) == pytest.approx(traction * RW, rel=1e-12)


def test_constant_speed_traction_is_zero_on_any_curve():
    car = example_car(jnp.float64)
    for v, delta in [(3.0, 0.05), (30.0, 0.3), (10.0, -0.7), (0.5, 1.2)]:
        f = car_forces(car, car_state(speed=v, steer=delta), cmd())
        assert abs(float(f.traction)) <= 1e-12 * abs(float(f.front))
        assert abs(float(f.front)) > 0


def test_steering_while_driving_matches_reference_and_wheel_inertia():
    car = make_car(**dict(EXAMPLE_CAR, wheel_inertia=1.7), dtype=jnp.float64)
    state = car_state(speed=12.0, steer=0.2)
    f = car_forces(car, state, cmd(accel=-2.5, steer_rate=0.4))
    ref = reference_forces(12.0, -2.5, lambda t: 0.2 + 0.4 * t, jw=1.7)
    for g, e in zip((f.traction, f.front, f.rear, f.motor_torque), ref, strict=True):
        assert float(g) == pytest.approx(e, rel=1e-7)
    assert float(f.motor_torque) == pytest.approx(
        float(f.traction) * RW + 1.7 * (-2.5) / RW, rel=1e-12
    )


# --------------------------------------------------------------------------- energy


def test_energy_equation_pointwise():
    """dE/dt along the motion equals the power at the wheels, for any state and command."""
    car = make_car(**dict(EXAMPLE_CAR, wheel_inertia=2.0), dtype=jnp.float64)
    body = car.replace(wheel_inertia=0.0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        v, delta, yaw = rng.uniform(1, 40), rng.uniform(-0.6, 0.6), rng.uniform(-3, 3)
        command = cmd(rng.uniform(-5, 5), rng.uniform(-0.5, 0.5))
        state = car_state(speed=v, steer=delta, yaw=yaw, x=1.0, y=-2.0)
        _, de_dt = jax.jvp(
            lambda s: kinetic_energy(car, s), (state,), (car_derivative(car, state, command),)
        )
        power = wheel_power(car, state, command)
        forces = car_forces(car, state, command)
        assert float(de_dt) == pytest.approx(float(power), rel=1e-10, abs=1e-8)
        # and the traction power alone balances the body's kinetic energy (no wheel inertia)
        _, de_body = jax.jvp(
            lambda s: kinetic_energy(body, s), (state,), (car_derivative(car, state, command),)
        )
        assert float(de_body) == pytest.approx(float(forces.traction) * v, rel=1e-10, abs=1e-8)


def test_energy_equation_along_a_run():
    """E(T) - E(0) = integral of the wheel power over a run that accelerates and steers."""
    car = make_car(**dict(EXAMPLE_CAR, wheel_inertia=1.2), dtype=jnp.float64)
    steps, dt = 4000, 1e-3
    t = np.arange(steps) * dt
    commands = CarCommand(
        accel=jnp.asarray(np.where(t < 2.0, 3.0, -1.5)),
        steer_rate=jnp.asarray(0.2 * np.cos(2.0 * t)),
    )
    run = simulate_car(car, car_state(speed=10.0, steer=0.05), commands, dt)
    energy = jax.vmap(kinetic_energy, in_axes=(None, 0))(car, run.state)
    # power over each step from the exact state at both ends and the step's command
    held = jax.tree.map(lambda c: jnp.concatenate([c, c[-1:]]), commands)
    power_start = jax.vmap(wheel_power, in_axes=(None, 0, 0))(car, run.state, held)[:-1]
    power_end = jax.vmap(wheel_power, in_axes=(None, 0, 0))(
        car, jax.tree.map(lambda x: x[1:], run.state), commands
    )
    work = float(jnp.sum(0.5 * dt * (power_start + power_end)))
    change = float(energy[-1] - energy[0])
    assert change == pytest.approx(work, rel=1e-5)


# --------------------------------------------------------------------------- kinematics


def test_constant_curve_keeps_the_rear_axle_on_its_circle():
    car = example_car(jnp.float64)
    v, delta = 80 * KMH, example_delta()
    lap = 2 * math.pi * EXAMPLE_TURN_RADIUS / v
    steps = 2000
    commands = CarCommand(accel=jnp.zeros(steps), steer_rate=jnp.zeros(steps))
    run = simulate_car(car, car_state(speed=v, steer=delta), commands, lap / steps)
    radius = np.hypot(np.asarray(run.state.x), np.asarray(run.state.y) - EXAMPLE_TURN_RADIUS)
    np.testing.assert_allclose(radius, EXAMPLE_TURN_RADIUS, rtol=1e-9)
    assert float(run.t[-1]) == pytest.approx(lap, rel=1e-13)
    assert float(run.state.yaw[-1]) == pytest.approx(2 * math.pi, rel=1e-12)
    assert abs(float(run.state.x[-1])) < 1e-8 and abs(float(run.state.y[-1])) < 1e-8
    np.testing.assert_allclose(run.forces.front, run.forces.front[0], rtol=1e-12)


def test_rk4_error_falls_as_dt4():
    """Position after a steering manoeuvre against a fine reference: slope 4 in log-log."""
    car = example_car(jnp.float64)
    state0 = car_state(speed=15.0, steer=0.0)
    duration, slots = 2.0, 4096
    commands = CarCommand(accel=jnp.full(slots, 1.0), steer_rate=jnp.full(slots, 0.3))

    def final(steps):
        # n steps of duration / n, then zero-length steps (exact no-ops): one compilation.
        dts = np.where(np.arange(slots) < steps, duration / steps, 0.0)
        run = simulate_car(car, state0, commands, jnp.asarray(dts))
        return np.array([run.state.x[-1], run.state.y[-1]])

    reference = final(slots)
    ns = np.array([16, 32, 64])
    errors = np.array([np.linalg.norm(final(n) - reference) for n in ns])
    slope = np.polyfit(np.log(duration / ns), np.log(errors), 1)[0]
    assert 3.7 < slope < 4.3, (slope, errors)


def test_speed_is_integrated_exactly_through_the_ramp():
    speed, until = 80 * KMH, 120 * KMH
    dts, accels = ramp_schedule(speed, 9.82, until, 3.0, 0.01)
    switch = (until - speed) / 9.82
    grid = np.concatenate([[0.0], np.cumsum(dts)])
    assert grid[-1] == pytest.approx(3.0, abs=1e-12)
    assert np.min(np.abs(grid - switch)) < 1e-12  # the switch is a sample
    assert np.all(accels[grid[1:] <= switch + 1e-12] == 9.82)
    assert np.all(accels[grid[1:] > switch + 1e-12] == 0.0)
    car = example_car(jnp.float64)
    commands = CarCommand(jnp.asarray(accels), jnp.zeros(len(dts)))
    run = simulate_car(car, car_state(speed=speed, steer=example_delta()), commands, dts)
    expected = np.minimum(speed + 9.82 * grid, until)
    np.testing.assert_allclose(run.state.speed, expected, rtol=1e-13)


def test_ramp_schedule_edges():
    dts, accels = ramp_schedule(10.0, 0.0, None, 1.005, 0.01)
    assert len(dts) == 101 and dts[-1] == pytest.approx(0.005) and np.all(accels == 0)
    dts, accels = ramp_schedule(10.0, 2.0, None, 1.0, 0.1)
    assert len(dts) == 10 and np.all(accels == 2.0)
    dts, accels = ramp_schedule(10.0, -2.0, 9.0, 1.0, 0.1)  # braking, reached at 0.5 s
    assert len(dts) == 10 and np.all(accels[:5] == -2.0) and np.all(accels[5:] == 0.0)


# --------------------------------------------------------------------------- JAX behaviour


def test_gradients_match_finite_differences():
    car = example_car(jnp.float64)
    delta = example_delta()

    def traction_and_front(p):
        car_p = car.replace(
            mass=p[0], yaw_inertia=p[1], cg_to_rear=p[2], wheelbase=p[3], wheel_radius=p[4]
        )
        f = car_forces(car_p, car_state(speed=25.0, steer=delta), cmd(9.82))
        return jnp.stack([f.traction, f.front, f.rear, f.motor_torque])

    traction_and_front = jax.jit(traction_and_front)
    p0 = jnp.array([M, IZ, A, L, RW])
    jac = jax.jit(jax.jacfwd(traction_and_front))(p0)
    jac_rev = jax.jit(jax.jacrev(traction_and_front))(p0)
    np.testing.assert_allclose(jac, jac_rev, rtol=1e-12)
    for i in range(5):
        h = 1e-6 * float(p0[i])
        e = jnp.zeros(5).at[i].set(h)
        fd = (traction_and_front(p0 + e) - traction_and_front(p0 - e)) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-6, atol=1e-6)


def test_gradient_through_a_rollout():
    car = example_car(jnp.float64)
    steps = 200
    commands = CarCommand(accel=jnp.full(steps, 2.0), steer_rate=jnp.full(steps, 0.05))

    def end_y(speed, wheelbase):
        c = car.replace(wheelbase=wheelbase)
        run = simulate_car(c, car_state(speed=speed, steer=0.1), commands, 0.01)
        return run.state.y[-1] + 1e-4 * run.forces.front[-1]

    end_y = jax.jit(end_y)
    g = jax.jit(jax.grad(end_y, argnums=(0, 1)))(20.0, 2.5)
    for i, x0 in enumerate((20.0, 2.5)):
        h = 1e-6 * x0
        args_p = [20.0, 2.5]
        args_m = [20.0, 2.5]
        args_p[i] += h
        args_m[i] -= h
        fd = (end_y(*args_p) - end_y(*args_m)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-6)


def test_vmap_over_cars_and_states():
    base = example_car(jnp.float64)
    masses = jnp.array([900.0, 1300.0, 2000.0])
    cars = jax.tree.map(lambda x: jnp.broadcast_to(x, (3,)), base).replace(mass=masses)
    speeds = jnp.array([10.0, 20.0, 30.0])
    states = jax.vmap(lambda v: car_state(speed=v, steer=0.125))(speeds)
    commands = CarCommand(jnp.array([0.0, 1.0, 2.0]), jnp.zeros(3))
    batched = jax.vmap(car_forces)(cars, states, commands)
    for i in range(3):
        one = car_forces(
            base.replace(mass=masses[i]),
            car_state(speed=float(speeds[i]), steer=0.125),
            cmd(float(commands.accel[i])),
        )
        for name in ("traction", "front", "rear", "motor_torque"):
            assert float(getattr(batched, name)[i]) == pytest.approx(float(getattr(one, name)))
    steps = 50
    runs = jax.vmap(simulate_car, in_axes=(0, 0, None, None))(
        cars, states, CarCommand(jnp.ones(steps), jnp.zeros(steps)), 0.01
    )
    assert runs.state.x.shape == (3, steps + 1)


def test_simulate_car_compiles_once():
    car = example_car(jnp.float64)
    steps = 30
    commands = CarCommand(jnp.zeros(steps), jnp.zeros(steps))
    simulate_car(car, car_state(speed=10.0, steer=0.1), commands, 0.01)
    size = simulate_car._cache_size()
    simulate_car(car.replace(mass=1500.0), car_state(speed=12.0, steer=0.2), commands, 0.02)
    simulate_car(
        car, car_state(speed=5.0, steer=0.0), CarCommand(jnp.ones(steps), commands.accel), 0.03
    )
    assert simulate_car._cache_size() == size


def test_float32():
    car = example_car(jnp.float32)
    state = car_state(speed=80 * KMH, steer=example_delta(), dtype=jnp.float32)
    f = car_forces(car, state, CarCommand(jnp.float32(9.82), jnp.float32(0.0)))
    assert f.front.dtype == jnp.float32
    ref = reference_forces(80 * KMH, 9.82, lambda t: example_delta())
    for g, e in zip((f.traction, f.front, f.rear, f.motor_torque), ref, strict=True):
        assert float(g) == pytest.approx(e, rel=1e-5)


def test_public_names():
    assert jaxquad.example_car is example_car and jaxquad.simulate_car is simulate_car
    assert jaxquad.CarParams is type(example_car())
    # The former names keep working, on the command line too.
    assert jaxquad.lecture_car is example_car and jaxquad.ground.LECTURE_CAR is EXAMPLE_CAR


def test_make_car_refuses_bad_values():
    with pytest.raises(UserError, match="parameter 'cg_to_rear'"):
        make_car(**dict(EXAMPLE_CAR, cg_to_rear=2.5))
    with pytest.raises(UserError, match="parameter 'mass'"):
        make_car(**dict(EXAMPLE_CAR, mass=0.0))
    with pytest.raises(UserError, match="parameter 'wheel_inertia'"):
        make_car(**dict(EXAMPLE_CAR, wheel_inertia=-1.0))
    with pytest.raises(UserError, match="parameter 'yaw_inertia'"):
        make_car(**dict(EXAMPLE_CAR, yaw_inertia=float("nan")))
