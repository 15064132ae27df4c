"""System identification recovers known parameters.

The truth is a "+" quadcopter with the seed004 geometry and mass but k_thrust, k_torque and
the inertia 0.55 to 1.9 times the preset's; every fit starts from the seed004 preset. Logs
come from jaxquad's own closed-loop flights and, for logs that jaxquad did not make, from an
independent simulator (scipy's DOP853 on the "+" equations written out here, replaying the
flight's zero-order-hold rotor speeds). All flights last 12 s at 200 Hz, so that the fits
share one compiled function.

Noise model of the noisy logs (`NoiseModel()`): white Gaussian, position 2 mm, attitude 0.2
deg about each body axis, velocity 0.02 m/s, body rates 0.01 rad/s, accelerometer 0.05
m/s^2, rotor speeds 2 rad/s.
"""

from __future__ import annotations

import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FIT, PRIOR, TRUE, TRUTH, truth_flight
from helpers import FLIGHT_DURATION as DURATION
from helpers import FLIGHT_RATE as RATE

import jaxquad
from jaxquad import sysid
from jaxquad.errors import UserError
from jaxquad.sysid import parameters, prepare, solver
from jaxquad.sysid.flights import NoiseModel, add_noise, generate_flight

RATIO = TRUTH["k_torque"] / TRUTH["Izz"]
# Twice what docs/identification.md states for noisy logs, so that a regression shows.
NOISY_BOUND = {"k_thrust": 0.002, "Ixx": 0.01, "Iyy": 0.01, "k_torque/Izz": 0.008}


def relative_errors(result: sysid.FitResult) -> dict[str, float]:
    out = {n: result.values[n] / TRUTH[n] - 1 for n in FIT}
    out["k_torque/Izz"] = result.identifiable["k_torque/Izz"] / RATIO - 1
    return out


def check_noisy(result: sysid.FitResult, sigmas: float = 4.0) -> None:
    """Within the documented bounds and within `sigmas` stated standard errors."""
    err = relative_errors(result)
    for name, bound in NOISY_BOUND.items():
        assert abs(err[name]) < bound, (name, err)
    for name in FIT:
        rel_se = result.stderr[name] / result.values[name]
        assert abs(err[name]) < sigmas * rel_se, (name, err[name], rel_se)
    rel_se = result.identifiable_stderr["k_torque/Izz"] / result.identifiable["k_torque/Izz"]
    assert abs(err["k_torque/Izz"]) < sigmas * rel_se, (err["k_torque/Izz"], rel_se)


@pytest.fixture(scope="module")
def flight() -> jaxquad.FlightLog:
    return truth_flight()


@pytest.fixture(scope="module")
def clean_fit(flight):
    return sysid.identify(PRIOR, flight.replace(accel=None), FIT)


# --------------------------------------------------------------------------- the flights


def test_flight_is_excited_and_replays_as_a_zoh_log(flight):
    """The flyer tilts, turns and climbs; replaying the logged rotor speeds open loop (row i
    held on [t_i, t_i+1)) reproduces the logged states."""
    euler = np.degrees(np.asarray(jax.vmap(jaxquad.quat_to_euler)(jnp.asarray(flight.quat))))
    assert 5 < np.abs(euler[:, 0]).max() < 40 and 5 < np.abs(euler[:, 1]).max() < 40
    assert np.ptp(euler[:, 2]) > 30
    assert np.abs(flight.omega).max() > 1.0
    substeps = 4
    commands = np.repeat(flight.rotor_speed[:-1], substeps, axis=0)
    state0 = jaxquad.hover_state(TRUE).replace(pos=jnp.asarray(flight.pos[0]))
    states = jaxquad.rollout(TRUE, state0, jnp.asarray(commands), 1 / (RATE * substeps), save=4)
    np.testing.assert_allclose(np.asarray(states.pos), flight.pos, atol=1e-9)
    np.testing.assert_allclose(np.asarray(states.omega), flight.omega, atol=1e-8)
    f_b = flight.accel[:, 2]
    k_sum = TRUTH["k_thrust"] * np.sum(flight.rotor_speed**2, axis=1) / 0.45
    np.testing.assert_allclose(f_b, k_sum, rtol=1e-12)


def test_noise_model(flight):
    noisy = add_noise(flight, NoiseModel(), 0)
    assert np.std(noisy.pos - flight.pos) == pytest.approx(2e-3, rel=0.05)
    assert np.std(noisy.rotor_speed - flight.rotor_speed) == pytest.approx(2.0, rel=0.05)
    rel = jax.vmap(
        lambda a, b: jaxquad.quat_multiply(jaxquad.multirotor.state.quat_conjugate(a), b)
    )(jnp.asarray(flight.quat), jnp.asarray(noisy.quat))
    assert np.std(2 * np.asarray(rel)[:, :3]) == pytest.approx(np.radians(0.2), rel=0.05)


# --------------------------------------------------------------------------- the methods


def test_equation_error_starts_close(flight):
    values, notes = sysid.equation_error(PRIOR, flight.replace(accel=None), FIT)
    assert notes == []
    for name in FIT:
        assert values[name] / TRUTH[name] - 1 == pytest.approx(0, abs=3e-3), name
    noisy = add_noise(flight, NoiseModel(), 1)
    values, _ = sysid.equation_error(PRIOR, noisy, FIT)
    for name in FIT:
        assert values[name] / TRUTH[name] - 1 == pytest.approx(0, abs=0.05), name


def test_noise_free_recovery_is_exact(clean_fit):
    err = relative_errors(clean_fit)
    assert max(abs(e) for e in err.values()) < 1e-6, err
    assert clean_fit.held == () and clean_fit.rotor_timing == "zoh"
    assert clean_fit.loss < 1e-6


def test_noisy_recovery_within_stated_errors(flight):
    result = sysid.identify(PRIOR, add_noise(flight.replace(accel=None), NoiseModel(), 11), FIT)
    check_noisy(result)
    assert 0.5 < result.loss < 2.0  # the noise levels estimated from the log fit
    noise = result.noise[0]
    assert noise["position"] == pytest.approx(2e-3, rel=0.1)
    assert noise["attitude"] == pytest.approx(np.radians(0.2), rel=0.1)
    corr = result.correlation
    assert corr["k_torque"]["Izz"] == pytest.approx(corr["Izz"]["k_torque"])
    assert abs(corr["k_torque"]["Izz"]) <= 1.0


def test_imu_only_log(flight):
    """Accelerometer and gyro only (no pose): k_thrust from the specific force, the rest from
    the rates."""
    imu = flight.replace(pos=None, quat=None, vel=None)
    result = sysid.identify(PRIOR, imu, FIT)
    err = relative_errors(result)
    assert max(abs(e) for e in err.values()) < 1e-6, err
    check_noisy(sysid.identify(PRIOR, add_noise(imu, NoiseModel(), 4), FIT))


def test_logs_fitted_jointly(flight):
    """Two halves of the flight, one with the pose and one with the IMU alone."""
    half = flight.num_samples // 2
    first = flight.slice(0, half + 1).replace(accel=None)
    second = flight.slice(half, flight.num_samples).replace(pos=None, quat=None, vel=None)
    result = sysid.identify(PRIOR, [first, second], FIT)
    err = relative_errors(result)
    assert max(abs(e) for e in err.values()) < 1e-6, err
    assert len(result.noise) == 2 and len(result.predictions) == 2


def test_rotor_timing_is_detected(flight):
    """Rotor speeds logged as in a simulated trajectory (row i = what acted over
    [t_i-1, t_i)) are recognised and read that way; the default reading is kept otherwise."""
    w = flight.rotor_speed
    shifted = flight.replace(rotor_speed=np.concatenate([w[:1], w[:-1]]), accel=None)
    result = sysid.identify(PRIOR, shifted, FIT)
    assert result.rotor_timing == "state"
    assert any("simulated trajectory" in note for note in result.notes)
    err = relative_errors(result)
    assert max(abs(e) for e in err.values()) < 1e-6, err


def test_yaw_only_flight_reports_the_ratio(flight):
    """Hovering in place, turning only: rigid-body yaw motion fixes k_torque/Izz, not each,
    so Izz is held at its prior and the ratio is reported instead."""
    yaw_only = generate_flight(
        TRUE, duration=DURATION, rate=RATE, seed=5, box=(0, 0, 0), excitation=(0.5, 0, 0, 1)
    )
    result = sysid.identify(PRIOR, add_noise(yaw_only, NoiseModel(), 2), FIT)
    assert "Izz" in result.held
    assert result.values["Izz"] == pytest.approx(sysid.scalar_value(PRIOR, "Izz"))
    ratio = result.identifiable["k_torque/Izz"]
    assert ratio / RATIO - 1 == pytest.approx(0, abs=0.03)
    assert result.values["k_torque"] / result.values["Izz"] == pytest.approx(ratio, rel=1e-6)
    assert any("k_torque/Izz" in note and "held at its prior" in note for note in result.notes)
    assert abs(result.values["k_thrust"] / TRUTH["k_thrust"] - 1) < 0.01
    # Gauss-Newton stops once the loss settles, though the step along the direction the flight
    # does not fix stays large: four runs (three parameters held in turn), none of 30 steps.
    steps = [loss for stage, loss in result.history if stage == "gauss-newton"]
    assert len(steps) < 60, len(steps)


# --------------------------------------------------------------------------- independent simulator


def _cross(a, b):
    """a x b of two 3-vectors (np.cross costs about 20 times as much per call)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _plus_quad_rhs(t, x, w2, m, g, k, b, arm, inertia, inertia_inv):
    """The "+" quadcopter of the course notes, written out independently of jaxquad."""
    v, q, om = x[3:6], x[6:10], x[10:13]
    qx, qy, qz, qw = q
    thrust_dir = np.array(
        [2 * (qx * qz + qy * qw), 2 * (qy * qz - qx * qw), 1 - 2 * (qx * qx + qy * qy)]
    )
    acc = thrust_dir * k * w2.sum() / m - np.array([0.0, 0.0, g])
    torque = np.array(
        [k * arm * (w2[3] - w2[1]), k * arm * (w2[2] - w2[0]), b * (w2[0] - w2[1] + w2[2] - w2[3])]
    )
    om_dot = inertia_inv @ (torque - _cross(om, inertia @ om))
    q_dot = np.concatenate([0.5 * (qw * om + _cross(q[:3], om)), [-0.5 * q[:3] @ om]])
    return np.concatenate([v, acc, q_dot, om_dot])


def _independent_log(flight: jaxquad.FlightLog) -> jaxquad.FlightLog:
    from scipy.integrate import solve_ivp

    inertia = np.asarray(TRUE.inertia)
    args = (
        0.45,
        9.81,
        TRUTH["k_thrust"],
        TRUTH["k_torque"],
        0.225,
        inertia,
        np.linalg.inv(inertia),
    )
    x = np.concatenate([flight.pos[0], flight.vel[0], flight.quat[0], flight.omega[0]])
    states = [x]
    for i in range(flight.num_samples - 1):
        sol = solve_ivp(
            _plus_quad_rhs,
            (flight.t[i], flight.t[i + 1]),
            x,
            method="DOP853",
            rtol=1e-10,
            atol=1e-12,
            args=(flight.rotor_speed[i] ** 2, *args),
        )
        x = sol.y[:, -1]
        x[6:10] /= np.linalg.norm(x[6:10])
        states.append(x)
    s = np.array(states)
    return jaxquad.FlightLog(
        t=flight.t,
        rotor_speed=flight.rotor_speed,
        pos=s[:, :3],
        vel=s[:, 3:6],
        quat=s[:, 6:10],
        omega=s[:, 10:13],
        source="scipy",
    )


@pytest.fixture(scope="module")
def independent(flight):
    return _independent_log(flight)


@pytest.mark.slow
def test_independent_simulator_noise_free(independent, flight):
    assert np.abs(independent.pos - flight.pos).max() < 1e-5  # the same flight, open loop
    result = sysid.identify(PRIOR, independent, FIT)
    err = relative_errors(result)
    assert max(abs(e) for e in err.values()) < 5e-8, err  # documented: below 1e-8


def test_independent_simulator_noisy_pose_only(independent):
    """Positions and quaternions only (no velocities or rates), with noise."""
    log = add_noise(independent.replace(vel=None, omega=None), NoiseModel(), 9)
    check_noisy(sysid.identify(PRIOR, log, FIT))


# --------------------------------------------------------------------------- gradients, compile


def test_loss_gradients_match_finite_differences(flight):
    """The gradient the optimiser uses (forward-mode Jacobian, reduced per window) against
    central differences of the loss, in the log-space parameters and the start states."""
    prep = prepare._prepare(flight.replace(accel=None), "zoh")
    windows, _ = sysid.make_windows([prep], 0.4)
    names = FIT
    ref = np.array([TRUTH[n] * 1.02 for n in names])
    coords = solver._Coords(names, ref, ref, np.ones(len(names), bool))
    problem = solver._Problem(PRIOR, coords, windows, 1, (np.zeros(5), np.zeros(5)))
    rng = np.random.default_rng(0)
    u = 0.01 * rng.normal(size=len(names))
    z = 0.5 * rng.normal(size=(problem.num_w, 12))
    lin = problem.linearize(u, z)
    for i in range(len(names)):
        h = 1e-6
        e = np.zeros_like(u)
        e[i] = h
        fd = (problem.linearize(u + e, z).data - problem.linearize(u - e, z).data) / (2 * h)
        assert lin.gu[i] == pytest.approx(fd, rel=1e-6), names[i]
    direction = rng.normal(size=z.shape)
    h = 1e-5
    fd = (
        problem.linearize(u, z + h * direction).data - problem.linearize(u, z - h * direction).data
    ) / (2 * h)
    assert np.sum(lin.gz * direction) == pytest.approx(fd, rel=1e-6)


def test_shooting_loss_is_the_fitted_loss(flight):
    """The public `shooting_loss(params, windows, z)` is the loss the fit minimises."""
    prep = prepare._prepare(flight.replace(accel=None), "zoh")
    windows, _ = sysid.make_windows([prep], 0.4)
    ref = np.array([TRUTH[n] for n in FIT])
    coords = solver._Coords(FIT, ref, ref, np.ones(len(FIT), bool))
    problem = solver._Problem(PRIOR, coords, windows, 1, (np.zeros(5), np.zeros(5)))
    u = np.full(len(FIT), 0.01)
    z = np.full((problem.num_w, 12), 0.2)
    params = sysid.with_scalars(PRIOR, {n: TRUTH[n] * np.exp(0.01) for n in FIT})
    loss = jax.jit(sysid.shooting_loss)(params, windows, jnp.asarray(z))
    assert float(loss) == pytest.approx(problem.linearize(u, z).data, rel=1e-10)


@pytest.mark.slow
def test_extended_model_and_mass(flight):
    """Full inertia tensor, body drag and motor lag fitted too (noise-free); with the mass
    free as well every force scales together, so the mass is held and the ratios reported,
    without the fit first creeping towards the mass's prior."""
    inertia = np.array([[2.7e-3, 1.5e-4, -1e-4], [1.5e-4, 3.9e-3, 2e-4], [-1e-4, 2e-4, 1.67e-2]])
    truth = TRUE.replace(inertia=inertia, drag=np.array([0.2, 0.25, 0.3]), motor_tau=0.03)
    log = generate_flight(truth, duration=DURATION, rate=RATE, seed=3)
    names = sysid.fit_names("k_thrust,k_torque,inertia_full,drag,motor_tau,mass")
    result = sysid.identify(PRIOR, log, names)
    assert result.held == ("mass",)
    # The first fit stops once only the prior moves the mass (its last 13 of 30 iterations
    # before: 50 in all).
    assert result.iterations < 45, result.iterations
    assert result.identifiable["k_thrust/mass"] == pytest.approx(TRUTH["k_thrust"] / 0.45)
    assert any("mass is held at its prior" in note for note in result.notes)
    for name in names:
        true = sysid.scalar_value(truth, name)
        scale = abs(true) if name in parameters._LOG_SPACE else 1e-2 * np.abs(inertia).max()
        if name.startswith("drag"):
            scale = 0.1
        assert abs(result.values[name] - true) < 1e-4 * scale, name
    text = json.dumps(result.to_dict())
    fit = json.loads(text)
    assert fit["drag"] == pytest.approx([0.2, 0.25, 0.3], rel=1e-4)
    assert fit["motor_tau"] == pytest.approx(0.03, rel=1e-4)
    assert fit["held_at_prior"] == ["mass"]


def test_second_fit_does_not_recompile(flight):
    sysid.identify(PRIOR, flight.replace(accel=None), FIT, adam_steps=0, max_iterations=1)
    before = solver._linearize._cache_size()
    sysid.identify(PRIOR, add_noise(flight, NoiseModel(), 3).replace(accel=None), FIT)
    assert solver._linearize._cache_size() == before


def test_the_fits_window_loop_runs_kernel_by_kernel(flight, monkeypatch):
    """XLA's small-loop rule (raised by jaxquad's flag) would compile the window loop, a step
    with a tangent per unknown, into one kernel: about 3x the compile time for no speed. The
    compiled fit keeps that loop out of the one-kernel calls (small loops inside it, the
    inertia's LU pivots, may still be one kernel each)."""
    calls = []

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        raise RuntimeError("stop")

    original = solver._linearize
    monkeypatch.setattr(solver, "_linearize", spy)
    with pytest.raises(RuntimeError, match="stop"):
        sysid.identify(PRIOR, flight.slice(0, 400), FIT)
    args, kwargs = calls[0]
    text = original.lower(*args, **kwargs).compile().as_text()
    hoisted = [
        re.search(r'op_name="([^"]+)"', line).group(1)
        for line in text.splitlines()
        if "xla_cpu_small_call" in line
    ]
    assert not [name for name in hoisted if name.endswith("jvp()))/while")], hoisted


# --------------------------------------------------------------------------- refusals


def test_bad_inputs_refused(flight):
    with pytest.raises(UserError, match="--fit: unknown parameter 'k'"):
        sysid.identify(PRIOR, flight, "k")
    with pytest.raises(UserError, match="6 rotors"):
        sysid.identify(jaxquad.preset("hexacopter"), flight, FIT)
    with pytest.raises(UserError, match="too short"):
        sysid.identify(PRIOR, flight.slice(0, 20), FIT)
    imu = flight.replace(pos=None, quat=None, vel=None)
    with pytest.raises(UserError, match="drag"):
        sysid.identify(PRIOR, imu, ("k_thrust", "drag"))


def test_a_huber_loss_keeps_outliers_from_pulling_the_fit():
    """2 % of the samples with position glitches of 0.3 m and rate glitches of 2 rad/s: least
    squares is pulled (k_torque, Ixx or Izz off by more than 3 %), the Huber loss is not (every
    parameter within 1 %)."""
    flight = jaxquad.generate_flight(TRUE, duration=6.0, rate=100.0, seed=3)
    noisy = jaxquad.add_noise(flight, jaxquad.NoiseModel(), seed=7)
    rng = np.random.default_rng(0)
    rows = rng.choice(noisy.num_samples, size=noisy.num_samples // 50, replace=False)
    pos, omega = noisy.pos.copy(), noisy.omega.copy()
    pos[rows] += rng.normal(0.0, 0.3, (len(rows), 3))
    omega[rows] += rng.normal(0.0, 2.0, (len(rows), 3))
    glitched = noisy.replace(pos=pos, omega=omega)
    fits = {
        loss: jaxquad.identify(PRIOR, glitched, ("k_thrust", "k_torque", "inertia"), loss=loss)
        for loss in ("l2", "huber")
    }
    error = {k: {n: abs(f.values[n] / TRUTH[n] - 1) for n in FIT} for k, f in fits.items()}
    assert max(error["l2"].values()) > 0.03, error["l2"]
    assert max(error["huber"].values()) < 0.01, error["huber"]
    assert any("Huber loss" in note for note in fits["huber"].notes)
    with pytest.raises(jaxquad.UserError, match="--loss cauchy: choose l2 or huber"):
        jaxquad.identify(PRIOR, glitched, ("k_thrust",), loss="cauchy")


def test_a_late_rotor_signal_is_found_and_realigned():
    """Rotor speeds logged 25 ms late (ESC telemetry): read as logged, the fit is off by more
    than 3 %; with motor_delay="auto" the delay is found within 2 ms and the parameters meet
    the noisy-log tolerances (k_thrust 1 %, Ixx and Iyy 3 %, k_torque/Izz 3 %)."""
    flight = jaxquad.add_noise(
        jaxquad.generate_flight(TRUE, duration=6.0, rate=100.0, seed=3), jaxquad.NoiseModel(), 7
    )
    late = np.column_stack(
        [np.interp(flight.t - 0.025, flight.t, flight.rotor_speed[:, j]) for j in range(4)]
    )
    lagged = flight.replace(rotor_speed=late)
    as_logged = jaxquad.identify(PRIOR, lagged, ("k_thrust", "k_torque", "inertia"))
    assert max(abs(as_logged.values[n] / TRUTH[n] - 1) for n in FIT) > 0.03
    fit = jaxquad.identify(PRIOR, lagged, ("k_thrust", "k_torque", "inertia"), motor_delay="auto")
    assert abs(fit.identifiable["motor_delay"] - 0.025) < 0.002
    assert abs(fit.values["k_thrust"] / TRUTH["k_thrust"] - 1) < 0.01
    for n in ("Ixx", "Iyy"):
        assert abs(fit.values[n] / TRUTH[n] - 1) < 0.03, n
    ratio = fit.values["k_torque"] / fit.values["Izz"]
    assert abs(ratio / (TRUTH["k_torque"] / TRUTH["Izz"]) - 1) < 0.03
    with pytest.raises(jaxquad.UserError, match="at most 0.1 s either way"):
        jaxquad.identify(PRIOR, lagged, ("k_thrust",), motor_delay=0.5)


def test_constant_imu_biases_are_fitted_per_log():
    """An accelerometer reading 0.25 to 0.4 m/s^2 off and a gyroscope 0.01 to 0.02 rad/s off
    on each axis: the equation error, which takes the IMU as read, is more than 2 % off in
    k_thrust; with imu_bias=True the biases are found (within 4 standard errors) and the
    parameters meet the noisy-log tolerances (k_thrust 1 %, Ixx and Iyy 3 %,
    k_torque/Izz 3 %)."""
    flight = jaxquad.generate_flight(TRUE, duration=6.0, rate=100.0, seed=3, imu=True)
    noisy = jaxquad.add_noise(flight, jaxquad.NoiseModel(), seed=7)
    accel_bias, gyro_bias = np.array([0.25, -0.2, 0.4]), np.array([0.02, -0.015, 0.01])
    biased = noisy.replace(accel=noisy.accel + accel_bias, omega=noisy.omega + gyro_bias)
    fit = jaxquad.identify(PRIOR, biased, ("k_thrust", "k_torque", "inertia"), imu_bias=True)
    assert abs(fit.equation_error["k_thrust"] / TRUTH["k_thrust"] - 1) > 0.02
    assert abs(fit.values["k_thrust"] / TRUTH["k_thrust"] - 1) < 0.01
    for n in ("Ixx", "Iyy"):
        assert abs(fit.values[n] / TRUTH[n] - 1) < 0.03, n
    ratio = fit.identifiable["k_torque/Izz"] / RATIO
    assert abs(ratio - 1) < 0.03
    (bias,) = fit.imu_bias
    for key, truth in (("accel", accel_bias), ("gyro", gyro_bias)):
        error = np.abs(np.asarray(bias[key]) - truth)
        assert np.all(error < 4 * np.asarray(bias[f"{key}_stderr"])), (key, bias)
    assert fit.to_dict()["imu_bias"] == fit.imu_bias
    with pytest.raises(UserError, match="--imu-bias needs positions and attitude"):
        jaxquad.identify(PRIOR, biased.replace(pos=None, quat=None), ("k_thrust",), imu_bias=True)
