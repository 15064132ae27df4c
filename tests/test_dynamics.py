"""Physics of the force model and the equations of motion, against closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxquad as jq

PRESETS = ["seed004", "luukkonen", "crazyflie", "hexacopter", "octocopter"]


def _tree_max_abs(tree):
    return max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(tree))


@pytest.mark.parametrize("name", PRESETS)
def test_hover_is_a_fixed_point(name, precision):
    p = jq.preset(name, dtype=precision.dtype)
    s = jq.hover_state(p)
    d = jq.dynamics(p, s, s.rotor_speed)
    assert d.vel.dtype == precision.dtype
    assert _tree_max_abs(d) < precision.tol(1e-12, 1e-5)
    # ... and stays one over a second of flight, also in the Euler form.
    states = jq.rollout(p, s, jnp.tile(s.rotor_speed, (1000, 1)), 1e-3, save="final")
    np.testing.assert_allclose(states.pos, 0.0, atol=precision.tol(1e-10, 1e-5))
    np.testing.assert_allclose(states.quat, [0, 0, 0, 1], atol=precision.tol(1e-12, 1e-6))
    euler = jq.rollout(
        p, jq.to_euler_state(s), jnp.tile(s.rotor_speed, (1000, 1)), 1e-3, save="final"
    )
    np.testing.assert_allclose(euler.pos, 0.0, atol=precision.tol(1e-10, 1e-5))


@pytest.mark.parametrize("name", PRESETS)
def test_hover_is_an_exact_fixed_point_in_float32(name):
    """Mirror-symmetric layouts produce exactly zero torque at hover, even in float32."""
    p = jq.preset(name, dtype=jnp.float32)
    s = jq.hover_state(p)
    d = jq.dynamics(p, s, s.rotor_speed)
    assert d.omega.dtype == jnp.float32
    np.testing.assert_array_equal(d.omega, 0.0)
    np.testing.assert_array_equal(d.vel[:2], 0.0)


def test_plus_layout_gives_the_seed_torques():
    p = jq.preset("seed004")
    w = jnp.array([610.0, 590.0, 640.0, 600.0])
    k, b, l = 2.98e-6, 1.14e-7, 0.225
    force, torque = jq.body_wrench(p, w, jnp.zeros(3), jnp.zeros(3))
    w2 = np.asarray(w) ** 2
    np.testing.assert_allclose(force, [0, 0, k * w2.sum()], rtol=1e-14)
    np.testing.assert_allclose(
        torque,
        [k * l * (w2[3] - w2[1]), k * l * (w2[2] - w2[0]), b * (w2[0] - w2[1] + w2[2] - w2[3])],
        rtol=1e-12,
    )


def test_free_fall_matches_closed_form(precision):
    p = jq.preset("seed004", dtype=precision.dtype)
    v0 = jnp.array([1.0, -0.5, 3.0], precision.dtype)
    s0 = jq.hover_state(p).replace(vel=v0, rotor_speed=jnp.zeros(4))
    t = 1.5
    states = jq.rollout(p, s0, jnp.zeros((1500, 4), precision.dtype), 1e-3, save="final")
    assert states.pos.dtype == precision.dtype
    expected = np.asarray(v0, np.float64) * t + 0.5 * np.array([0, 0, -9.81]) * t**2
    # float32: each step's rounding (about eps |pos|) adds up over the 1500 steps.
    np.testing.assert_allclose(states.pos, expected, atol=precision.tol(1e-10, 3e-4))
    v = np.asarray(v0, np.float64) + [0, 0, -9.81 * t]
    np.testing.assert_allclose(states.vel, v, atol=precision.tol(1e-10, 3e-4))


def test_vertical_climb_matches_closed_form(precision):
    p = jq.preset("seed004", dtype=precision.dtype)
    w = 650.0
    s0 = jq.hover_state(p).replace(rotor_speed=jnp.full(4, w, precision.dtype))
    states = jq.rollout(p, s0, jnp.full((2000, 4), w, precision.dtype), 1e-3)
    t = np.arange(2001) * 1e-3
    a = 4 * 2.98e-6 * w**2 / 0.45 - 9.81
    z = 0.5 * a * t**2
    np.testing.assert_allclose(states.pos[:, 2], z, atol=precision.tol(1e-10, 3e-4))
    np.testing.assert_allclose(states.pos[:, :2], 0.0, atol=precision.tol(1e-12, 1e-7))


def test_vertical_climb_with_linear_drag_matches_closed_form(precision):
    p = jq.preset("luukkonen", dtype=precision.dtype)
    w = 650.0
    s0 = jq.hover_state(p).replace(rotor_speed=jnp.full(4, w, precision.dtype))
    states = jq.rollout(p, s0, jnp.full((2000, 4), w, precision.dtype), 1e-3)
    t = np.arange(2001) * 1e-3
    a = 4 * 2.980e-6 * w**2 / 0.468 - 9.81
    c = 0.25 / 0.468
    z = (a / c) * (t - (1 - np.exp(-c * t)) / c)
    np.testing.assert_allclose(states.pos[:, 2], z, atol=precision.tol(1e-9, 2e-5))


def test_motor_lag_is_first_order(precision):
    p = jq.preset("crazyflie", dtype=precision.dtype)
    w0, w1, tau = 1500.0, 2000.0, 0.072
    s0 = jq.hover_state(p).replace(rotor_speed=jnp.full(4, w0, precision.dtype))
    states = jq.rollout(p, s0, jnp.full((300, 4), w1, precision.dtype), 1e-3)
    t = np.arange(301) * 1e-3
    np.testing.assert_allclose(
        states.rotor_speed[:, 0],
        w1 + (w0 - w1) * np.exp(-t / tau),
        rtol=precision.tol(1e-10, 1e-6),
    )


def test_commands_are_saturated():
    p = jq.preset("crazyflie").replace(motor_tau=0.0)
    s0 = jq.hover_state(p)
    out = jq.step(p, s0, jnp.array([3000.0, -5.0, 100.0, 2500.0]), 1e-3)
    np.testing.assert_allclose(out.rotor_speed, [2500.0, 0.0, 100.0, 2500.0])


def _torque_free_params(inertia, rotor_inertia=0.0):
    return jq.make_params(
        mass=1.0,
        inertia=inertia,
        rotor_positions=[[0.2, 0, 0], [0, -0.2, 0], [-0.2, 0, 0], [0, 0.2, 0]],
        rotor_directions=[1, -1, 1, -1],
        k_thrust=1e-30,
        k_torque=0.0,
        rotor_inertia=rotor_inertia,
        gravity=0.0,
    )


def test_torque_free_body_conserves_energy_and_momentum_and_flips():
    """Dzhanibekov effect: spin about the intermediate axis is unstable."""
    inertia = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]])
    p = _torque_free_params(inertia)
    omega0 = jnp.array([1e-3, 2.0, 1e-3])
    s0 = jq.hover_state(p).replace(omega=omega0, rotor_speed=jnp.zeros(4))
    states = jq.rollout(p, s0, jnp.zeros((20000, 4)), 1e-3, save=10)
    omega = np.asarray(states.omega)
    energy = 0.5 * np.einsum("ti,ij,tj->t", omega, inertia, omega)
    rot = Rotation.from_quat(np.asarray(states.quat)).as_matrix()
    momentum = np.einsum("tij,jk,tk->ti", rot, inertia, omega)
    np.testing.assert_allclose(energy, energy[0], rtol=1e-9)
    np.testing.assert_allclose(momentum, np.broadcast_to(momentum[0], momentum.shape), atol=1e-8)
    assert omega[:, 1].min() < -1.9  # the spin axis turned over
    assert omega[:, 1].max() > 1.9


def test_gyroscopic_torque_conserves_total_angular_momentum():
    """With spinning rotors, body + rotor angular momentum is conserved (sign of the term)."""
    inertia = np.diag([0.02, 0.03, 0.04])
    rotor_inertia = 3e-5
    p = _torque_free_params(inertia, rotor_inertia)
    w = jnp.array([800.0, 500.0, 800.0, 300.0])
    s0 = jq.hover_state(p).replace(omega=jnp.array([0.5, -0.3, 0.2]), rotor_speed=w)
    states = jq.rollout(p, s0, jnp.tile(w, (5000, 1)), 1e-3, save=50)
    omega = np.asarray(states.omega)
    # Rotor i spins about -s_i z_B: rotor momentum h = -J_r sum_i s_i w_i e_z (body frame).
    h = -rotor_inertia * np.dot([1, -1, 1, -1], np.asarray(w)) * np.array([0, 0, 1.0])
    rot = Rotation.from_quat(np.asarray(states.quat)).as_matrix()
    total = np.einsum("tij,tj->ti", rot, omega @ inertia + h)
    np.testing.assert_allclose(total, np.broadcast_to(total[0], total.shape), atol=1e-9)
    # The term matters: without it the same flight does not conserve this quantity.
    q = jq.rollout(
        p.replace(terms=p.terms.replace(gyroscopic=False)),
        s0,
        jnp.tile(w, (5000, 1)),
        1e-3,
        save=50,
    )
    rot = Rotation.from_quat(np.asarray(q.quat)).as_matrix()
    other = np.einsum("tij,tj->ti", rot, np.asarray(q.omega) @ inertia + h)
    assert np.abs(other - other[0]).max() > 1e-4


def test_hexacopter_pure_yaw():
    """Equal and opposite changes of w^2 on the two spin groups: yaw = alpha t^2 / 2."""
    p = jq.preset("hexacopter")
    s = np.asarray(p.rotor_directions)
    wh = float(jq.hover_speed(p))
    delta = 0.02 * wh**2
    w = jnp.asarray(np.sqrt(wh**2 + s * delta))
    s0 = jq.hover_state(p).replace(rotor_speed=w)
    states = jq.rollout(p, s0, jnp.tile(w, (2000, 1)), 1e-3)
    t = np.arange(2001) * 1e-3
    euler = np.asarray(jax.vmap(jq.quat_to_euler)(states.quat))
    alpha = 6 * float(p.k_torque) * delta / float(p.inertia[2, 2])
    np.testing.assert_allclose(states.pos, 0.0, atol=1e-9)
    np.testing.assert_allclose(euler[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.unwrap(euler[:, 2]), 0.5 * alpha * t**2, rtol=1e-9, atol=1e-12)


def test_euler_and_quaternion_forms_agree():
    p = jq.preset("luukkonen")
    wh = float(jq.hover_speed(p))

    def command(t, state):
        phase = jnp.array([0.0, 1.0, 2.0, 3.0])
        return wh + 2.0 * jnp.sin(3.0 * t + phase) + 3.0

    s0 = jq.hover_state(p).replace(omega=jnp.array([0.2, -0.1, 0.3]))
    quat = jq.rollout(p, s0, command, 1e-3, steps=1500)
    euler = jq.rollout(p, jq.to_euler_state(s0), command, 1e-3, steps=1500)
    tilt = np.abs(np.asarray(euler.euler[:, :2])).max()
    assert 0.05 < tilt < 1.2  # a real manoeuvre, well away from gimbal lock
    np.testing.assert_allclose(euler.pos, quat.pos, atol=1e-9)
    np.testing.assert_allclose(euler.omega, quat.omega, atol=1e-9)
    np.testing.assert_allclose(
        jax.vmap(jq.euler_to_quat)(euler.euler) * jnp.sign(quat.quat[:, 3:]), quat.quat, atol=1e-9
    )


@pytest.mark.parametrize("seed", range(3))
def test_rotor_drag_force_and_moment_sum_the_drag_of_each_rotor(seed):
    # Any layout (rotors above and below the centre of mass), anisotropic drag, a vehicle
    # spinning and moving: the wrench against each rotor's H_i = -w_i K (v_B + omega x r_i),
    # applied at r_i, summed in NumPy.
    rng = np.random.default_rng(seed)
    r = rng.normal(scale=0.2, size=(6, 3))
    kd = rng.uniform(1e-6, 3e-6, size=3)
    p = jq.make_params(
        mass=1.0,
        inertia=[0.01, 0.01, 0.02],
        rotor_positions=r,
        rotor_directions=[1, -1] * 3,
        k_thrust=1e-6,
        k_torque=1e-8,
        rotor_drag=kd,
    )
    w, v, omega = rng.uniform(300, 900, size=6), rng.normal(size=3), rng.normal(size=3)
    force, torque = jq.body_wrench(p, jnp.asarray(w), jnp.asarray(v), jnp.asarray(omega))
    h = -w[:, None] * kd * (v + np.cross(omega, r))
    thrust = np.zeros((6, 3))
    thrust[:, 2] = 1e-6 * w**2
    reaction = np.sum(p.rotor_directions * 1e-8 * w**2)
    np.testing.assert_allclose(force, h.sum(0) + thrust.sum(0), rtol=1e-12)
    expected = np.cross(r, h + thrust).sum(0) + np.array([0.0, 0.0, reaction])
    np.testing.assert_allclose(torque, expected, rtol=1e-10, atol=1e-16)


def test_rotor_drag_opposes_air_velocity_at_each_rotor():
    p = jq.preset("crazyflie")
    w = jnp.full(4, 2000.0)
    v = jnp.array([1.0, -0.5, 0.2])
    force, _ = jq.body_wrench(p, w, v, jnp.zeros(3))
    thrust = 4 * 2.3e-8 * 2000.0**2
    kd = np.array([1.02506e-6, 1.02506e-6, 7.553e-7])
    np.testing.assert_allclose(
        force, np.array([0, 0, thrust]) - 4 * 2000.0 * kd * np.asarray(v), rtol=1e-12
    )


def test_dynamics_from_eager_code_is_one_compiled_program():
    """Called from eager code (a solver's right-hand side), `dynamics` runs one compiled
    program that new states and commands reuse, with the values of the plain stages."""
    from jaxquad.multirotor.dynamics import _dynamics, dynamics_with

    p = jq.preset("crazyflie")
    s = jq.hover_state(p).replace(omega=jnp.asarray([0.2, -0.1, 0.3]))
    w = jq.hover_speed(p) * jnp.asarray([1.01, 0.99, 1.02, 0.98])
    jq.dynamics(p, s.replace(vel=jnp.asarray([1.0, 0.0, -0.5])), 1.02 * w, jnp.ones(3))
    compiled = _dynamics._cache_size()
    out = jq.dynamics(p, s.replace(vel=jnp.asarray([0.5, 0.1, 0.0])), 0.99 * w, jnp.ones(3))
    assert _dynamics._cache_size() == compiled
    plain = dynamics_with(
        p, jq.inverse_inertia(p), s.replace(vel=jnp.asarray([0.5, 0.1, 0.0])), 0.99 * w, jnp.ones(3)
    )
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(plain), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
