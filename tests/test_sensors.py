"""Sensor models: an IMU at rest reads gravity plus its modelled noise (Allan deviations of
the white noise and of the bias walk), the specific force of a flight, motion capture."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxquad as jq
from jaxquad import sensors


def _allan(x, dt, tau):
    """Overlapping Allan deviation of the samples x (K, ...) at averaging time tau."""
    m = int(round(tau / dt))
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)]) * dt
    d = c[2 * m :] - 2 * c[m:-m] + c[: -2 * m]
    return np.sqrt(np.mean(d**2, axis=0) / (2 * tau**2))


def _at_rest(params, steps):
    s0 = jq.hover_state(params)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (steps + 1,) + x.shape), s0)
    return states, jnp.broadcast_to(s0.rotor_speed, (steps, params.num_rotors))


def test_an_imu_at_rest_reads_gravity_and_its_white_noise_densities():
    p = jq.preset("crazyflie")
    steps, dt = 200_000, 0.01
    states, commands = _at_rest(p, steps)
    imu = sensors.IMU(accel_noise=4e-3, gyro_noise=3e-4, accel_bias_walk=0.0, gyro_bias_walk=0.0)
    out = sensors.measure_imu(p, states, commands, dt, jax.random.PRNGKey(1), imu)
    accel, gyro = np.asarray(out["accel"]), np.asarray(out["gyro"])
    np.testing.assert_allclose(accel.mean(0), [0.0, 0.0, float(p.gravity)], atol=1e-3)
    np.testing.assert_allclose(gyro.mean(0), 0.0, atol=1e-4)
    # White noise of density N has the Allan deviation N / sqrt(tau): N at 1 s.
    np.testing.assert_allclose(_allan(accel, dt, 1.0), 4e-3, rtol=0.10)
    np.testing.assert_allclose(_allan(gyro, dt, 1.0), 3e-4, rtol=0.10)


def test_bias_walk_has_the_allan_deviation_of_a_random_walk():
    """A bias random walk of density K has the Allan deviation K sqrt(tau / 3)."""
    p = jq.preset("crazyflie")
    steps, dt = 100_000, 0.01
    states, commands = _at_rest(p, steps)
    imu = sensors.IMU(accel_noise=0.0, gyro_noise=0.0, accel_bias_walk=2e-3, gyro_bias_walk=1e-4)
    keys = jax.random.split(jax.random.PRNGKey(2), 16)
    out = jax.vmap(lambda k: sensors.measure_imu(p, states, commands, dt, k, imu))(keys)
    tau = 10.0
    accel = np.mean([_allan(np.asarray(a), dt, tau) ** 2 for a in out["accel"]], axis=0) ** 0.5
    gyro = np.mean([_allan(np.asarray(g), dt, tau) ** 2 for g in out["gyro"]], axis=0) ** 0.5
    np.testing.assert_allclose(accel, 2e-3 * np.sqrt(tau / 3), rtol=0.10)
    np.testing.assert_allclose(gyro, 1e-4 * np.sqrt(tau / 3), rtol=0.10)


def test_the_specific_force_of_a_flight_and_the_sample_rate():
    """Noise-free, the accelerometer reads R^T (dv/dt + g e_z), with dv/dt from the saved
    velocities (fourth-order central differences) along a climbing, turning flight;
    every=k samples every k-th state; the same key gives the same readings."""
    p = jq.preset("crazyflie")
    dt, steps = 1e-3, 400
    s0 = jq.hover_state(p).replace(omega=jnp.array([0.5, -0.3, 0.2]))
    commands = jnp.tile(s0.rotor_speed * jnp.array([1.03, 1.0, 1.02, 1.01]), (steps, 1))
    states = jq.rollout(p, s0, commands, dt)
    quiet = sensors.IMU(0.0, 0.0, 0.0, 0.0)
    out = sensors.measure_imu(p, states, commands, dt, 0, quiet)
    rot = jax.vmap(jq.quat_to_matrix)(states.quat)
    v = np.asarray(states.vel)
    accel = (-v[4:] + 8 * v[3:-1] - 8 * v[1:-3] + v[:-4]) / (12 * dt)  # fourth order
    accel[:, 2] += float(p.gravity)
    want = np.einsum("kji,kj->ki", np.asarray(rot[2:-2]), accel)
    np.testing.assert_allclose(out["accel"][2:-2], want, atol=1e-8)
    np.testing.assert_array_equal(out["gyro"], states.omega)
    tenth = sensors.measure_imu(p, states, commands, dt, 3, sensors.IMU(), every=10)
    assert tenth["accel"].shape == (41, 3) and float(tenth["t"][1]) == pytest.approx(0.01)
    again = sensors.measure_imu(p, states, commands, dt, 3, sensors.IMU(), every=10)
    np.testing.assert_array_equal(tenth["accel"], again["accel"])
    lag = sensors.measure_imu(
        p, states, commands, dt, 0, sensors.IMU(0.0, 0.0, 0.0, 0.0, cutoff=20.0)
    )
    assert float(jnp.max(jnp.abs(lag["gyro"] - states.omega))) > 1e-4  # filtered


def test_mocap_noise_has_its_standard_deviations():
    p = jq.preset("crazyflie")
    states, _ = _at_rest(p, 50_000)
    out = sensors.measure_mocap(states, jax.random.PRNGKey(4), sensors.Mocap(2e-3, 1e-2))
    np.testing.assert_allclose(np.std(out["pos"], axis=0), 2e-3, rtol=0.03)
    angles = 2 * np.asarray(out["quat"])[:, :3]  # small rotations from level
    np.testing.assert_allclose(np.std(angles, axis=0), 1e-2, rtol=0.03)
    np.testing.assert_allclose(np.linalg.norm(out["quat"], axis=1), 1.0, atol=1e-12)


def test_negative_densities_are_refused():
    p = jq.preset("crazyflie")
    states, commands = _at_rest(p, 10)
    with pytest.raises(ValueError, match="IMU gyro_noise: must be a finite, non-negative"):
        sensors.measure_imu(p, states, commands, 1e-3, 0, sensors.IMU(gyro_noise=-1.0))
    with pytest.raises(ValueError, match="Mocap position"):
        sensors.measure_mocap(states, 0, sensors.Mocap(position=float("nan")))
    with pytest.raises(ValueError, match="every must be a positive integer"):
        sensors.measure_imu(p, states, commands, 1e-3, 0, every=0)


def test_generated_flights_fly_through_an_imu():
    """generate_flight(imu=IMU(...)): a noise-free IMU logs the specific force computed from
    the body wrench (imu=True) to rounding and the true rates; a noisy one adds white noise
    of its density at the log's rate."""
    p = jq.preset("crazyflie")
    truth = jq.generate_flight(p, duration=2.0, rate=200.0, seed=1, imu=True)
    quiet = jq.generate_flight(
        p, duration=2.0, rate=200.0, seed=1, imu=sensors.IMU(0.0, 0.0, 0.0, 0.0)
    )
    np.testing.assert_allclose(quiet.accel, truth.accel, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(quiet.omega, truth.omega)
    imu = sensors.IMU(accel_noise=0.02, gyro_noise=1e-3, accel_bias_walk=0.0, gyro_bias_walk=0.0)
    noisy = jq.generate_flight(p, duration=2.0, rate=200.0, seed=1, imu=imu)
    np.testing.assert_allclose(np.std(noisy.accel - truth.accel), 0.02 * np.sqrt(200), rtol=0.05)
    np.testing.assert_allclose(np.std(noisy.omega - truth.omega), 1e-3 * np.sqrt(200), rtol=0.05)
    np.testing.assert_array_equal(noisy.pos, truth.pos)


def test_a_measured_reading_has_the_modelled_noise():
    """`Measured.read` of a vehicle at rest, many steps: the gyroscope's white noise is its
    density over sqrt(dt), the bias walks with variance walk^2 t, positions, velocities and
    attitudes carry the given standard deviations, and a reading depends on the key alone."""
    p = jq.preset("crazyflie")
    s0 = jq.hover_state(p)
    imu = sensors.IMU(gyro_noise=2e-3, gyro_bias_walk=1e-3)
    mocap = sensors.Mocap(position=3e-3, attitude=4e-3)
    policy = sensors.measured(jq.make_se3(p), 3, imu, mocap, velocity=0.02)
    dt, steps = 1e-3, 4000

    @jax.jit
    def readings(key):
        wrapped = dataclasses.replace(policy, key=key)
        memory = wrapped.init(s0, 0.0)

        def one(m, _):
            m = wrapped.read(m, s0, dt)
            return m, (m.estimate, m.gyro_bias)

        return jax.lax.scan(one, memory, None, length=steps)[1]

    estimates, bias = jax.vmap(readings)(sensors.vehicle_keys(7, 64))
    white = np.asarray(estimates.omega - bias)  # (vehicles, steps, 3)
    np.testing.assert_allclose(white.std(), 2e-3 / np.sqrt(dt), rtol=0.02)
    # The bias after t seconds: variance walk^2 t, over the 64 vehicles and 3 axes.
    np.testing.assert_allclose(np.asarray(bias[:, -1]).std(), 1e-3 * np.sqrt(steps * dt), rtol=0.15)
    np.testing.assert_allclose(np.asarray(estimates.pos - s0.pos).std(), 3e-3, rtol=0.02)
    np.testing.assert_allclose(np.asarray(estimates.vel).std(), 0.02, rtol=0.02)
    # The attitude turned by a small rotation: twice the vector part of q0^-1 q.
    turn = 2 * np.asarray(estimates.quat)[..., :3] * np.sign(np.asarray(estimates.quat)[..., 3:])
    np.testing.assert_allclose(turn.std(), 4e-3, rtol=0.02)
    np.testing.assert_array_equal(estimates.rotor_speed[3, 5], s0.rotor_speed)
    again = jax.vmap(readings)(sensors.vehicle_keys(7, 64)[5:6])
    # The same reading for the same key, whatever the batch (to the rounding of its width).
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a[5], b[0], rtol=1e-13, atol=1e-18),
        (estimates, bias),
        again,
    )


def test_without_noise_a_measured_policy_flies_as_the_policy_held_each_step():
    p = jq.preset("crazyflie")
    policy = jq.make_pd_hover(p)  # a controller that compiles fast
    quiet = sensors.measured(
        policy,
        0,
        sensors.IMU(gyro_noise=0.0, gyro_bias_walk=0.0),
        sensors.Mocap(position=0.0, attitude=0.0),
        velocity=0.0,
    )
    dt, steps = 2e-3, 300
    s0 = jq.hover_state(p).replace(pos=jnp.array([0.1, -0.1, 0.05]))
    got = jq.rollout(p, s0, quiet, dt, steps=steps)
    want = jq.rollout(p, s0, jq.control.sample_and_hold(policy, 1 / dt), dt, steps=steps)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12), got, want)


def test_each_vehicle_flies_on_its_own_noise_whatever_the_batch():
    """One key per vehicle: batch_rollout (blocks, padding) gives each vehicle the flight of
    `rollout` with its key; vehicles that start alike fly apart; and a hovering vehicle's
    position error grows with the position noise it flies on."""
    p = jq.preset("crazyflie")
    pd = jq.make_pd_hover(p)  # a controller that compiles fast
    n, dt, steps = 5, 2e-3, 400
    s0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), jq.hover_state(p))

    def flights(position):
        policy = sensors.measured(pd, 11, mocap=sensors.Mocap(position, 2e-3), vehicles=n)
        one = jax.vmap(
            lambda s, key: jq.rollout(p, s, dataclasses.replace(policy, key=key), dt, steps=steps)
        )(s0, policy.key)
        return policy, one

    policy, want = flights(5e-3)
    for chunk in (2,):
        got = jq.batch_rollout(p, s0, policy, dt, steps=steps, chunk=chunk)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9), got, want)
    final = np.asarray(want.pos[:, -1])
    assert np.min(np.linalg.norm(final[1:] - final[0], axis=-1)) > 1e-5
    error = np.sqrt(np.mean(np.asarray(want.pos[:, steps // 2 :]) ** 2))
    _, calm = flights(5e-4)
    calm_error = np.sqrt(np.mean(np.asarray(calm.pos[:, steps // 2 :]) ** 2))
    assert 0 < calm_error < error < 0.05
