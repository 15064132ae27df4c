"""Integrators and rollouts: accuracy order, the seed scenario, batching, gradients, compilation."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import child_json
from scipy.integrate import solve_ivp

import jaxquad as jq
from jaxquad.fast import derivative_rule, scan_rollout_jit
from jaxquad.integrate import params_axes

# --------------------------------------------------------------------------- seed scenario


def _seed_reference(t_end=4.0):
    """The seed equations, written independently: ZYX Euler angles, body rates, "+" torques.

    The rotor profile is evaluated in continuous time; each piece of the profile is integrated
    on its own interval with DOP853 at tight tolerances.
    """
    m, l, k, b, g = 0.450, 0.225, 2.98e-6, 1.14e-7, 9.81
    inertia = np.diag([4.85e-3, 4.85e-3, 8.80e-3])
    wh = math.sqrt(m * g / (4 * k))
    pieces = [
        (0.0, 1.0, lambda t: wh + 70 * math.sin(2 * math.pi * t / 4)),
        (1.0, 2.0, lambda t: wh - 77 * math.sin(2 * math.pi * t / 4)),
        (2.0, t_end, lambda t: wh),
    ]

    def rhs(t, y, profile):
        _, _, _, vx, vy, vz, phi, theta, psi, p, q, r = y
        w2 = np.full(4, profile(t)) ** 2
        thrust = k * w2.sum()
        tau = np.array(
            [k * l * (w2[3] - w2[1]), k * l * (w2[2] - w2[0]), b * (w2[0] - w2[1] + w2[2] - w2[3])]
        )
        cph, sph, cth, sth, cps, sps = (
            math.cos(phi),
            math.sin(phi),
            math.cos(theta),
            math.sin(theta),
            math.cos(psi),
            math.sin(psi),
        )
        acc = np.array(
            [
                (cph * sth * cps + sph * sps) * thrust / m,
                (cph * sth * sps - sph * cps) * thrust / m,
                cph * cth * thrust / m - g,
            ]
        )
        omega = np.array([p, q, r])
        euler_dot = np.array(
            [
                p + sph * math.tan(theta) * q + cph * math.tan(theta) * r,
                cph * q - sph * r,
                (sph * q + cph * r) / cth,
            ]
        )
        omega_dot = np.linalg.solve(inertia, tau - np.cross(omega, inertia @ omega))
        return np.concatenate([[vx, vy, vz], acc, euler_dot, omega_dot])

    y = np.zeros(12)
    samples = {}
    for t0, t1, profile in pieces:
        sol = solve_ivp(
            rhs,
            (t0, t1),
            y,
            method="DOP853",
            rtol=1e-12,
            atol=1e-13,
            args=(profile,),
            dense_output=True,
        )
        y = sol.y[:, -1]
        for t in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0):
            if t0 < t <= t1:
                samples[t] = sol.sol(t)
    return samples


@pytest.fixture(scope="module")
def seed_reference():
    return _seed_reference()


@pytest.mark.parametrize("dtype, tol", [(jnp.float64, 1e-9), (jnp.float32, 2e-4)])
def test_seed_scenario_matches_independent_solution(seed_reference, dtype, tol):
    p = jq.preset("seed004", dtype=dtype)
    policy = jq.seed004_scenario(p)
    s0 = jq.hover_state(p).replace(rotor_speed=policy.at(0.0))
    states = jq.rollout(p, s0, policy, 1e-3, steps=4000)
    assert states.pos.dtype == dtype
    for t, ref in seed_reference.items():
        k = round(t * 1000)
        np.testing.assert_allclose(states.pos[k], ref[:3], atol=tol, err_msg=f"t={t}")
        np.testing.assert_allclose(states.vel[k], ref[3:6], atol=50 * tol, err_msg=f"t={t}")
    assert abs(float(states.pos[2000, 2]) - 1.09) < 0.01  # climbs about 1.09 m ...
    assert abs(float(states.pos[4000, 2] - states.pos[2000, 2])) < 1e-3  # ... and holds
    np.testing.assert_array_equal(states.pos[:, :2], 0.0)  # no lateral drift at all


def test_seed_scenario_steps_never_straddle_a_jump():
    """With a step that does not divide the jump times the error is O(dt), not O(dt^4),
    but no step samples the far side of a jump: the left limit is used up to t = 1 s."""
    p = jq.preset("seed004")
    policy = jq.seed004_scenario(p)
    wh = float(jq.hover_speed(p))
    np.testing.assert_allclose(policy.at(0.999999), wh + 70 * math.sin(2 * math.pi * 0.999999 / 4))
    np.testing.assert_allclose(policy.at(1.0), wh - 77.0)
    np.testing.assert_allclose(policy.at(3.0), wh)
    # Inside a rollout, the step [0.999, 1.0] ends on the climbing piece: the rotor speed of
    # the state at t = 1 s (instant rotors: the last command that acted) is w_hover + 70.
    s0 = jq.hover_state(p).replace(rotor_speed=policy.at(0.0))
    states = jq.rollout(p, s0, policy, 1e-3, steps=1001)
    np.testing.assert_allclose(states.rotor_speed[1000], wh + 70.0, rtol=1e-12)
    np.testing.assert_allclose(
        states.rotor_speed[1001], wh - 77 * math.sin(2 * math.pi * 1.001 / 4), rtol=1e-12
    )


# --------------------------------------------------------------------------- order of accuracy


def _smooth_flight(method, dt, t_end=0.8):
    p = jq.preset("hexacopter").replace(rotor_inertia=2e-5)
    wh = float(jq.hover_speed(p))
    phase = jnp.arange(6.0)

    def command(t, state):
        return wh + 20.0 * jnp.sin(4.0 * t + phase)

    s0 = jq.hover_state(p).replace(
        vel=jnp.array([0.5, 0.2, 0.0]), omega=jnp.array([0.3, -0.2, 0.4])
    )
    steps = round(t_end / dt)
    final = jq.rollout(p, s0, command, dt, method=method, steps=steps, save="final")
    return np.concatenate([np.asarray(x) for x in jax.tree.leaves(final)])


@pytest.mark.parametrize("method, order", [("rk4", 4), ("euler", 1)])
def test_convergence_order(method, order):
    reference = _smooth_flight("rk4", 2.5e-4)
    dts = (
        np.array([0.04, 0.02, 0.01, 0.005])
        if method == "rk4"
        else np.array([0.01, 0.005, 0.0025, 0.00125])
    )
    errors = np.array([np.abs(_smooth_flight(method, dt) - reference).max() for dt in dts])
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert order - 0.3 < slope < order + 0.4, (slope, errors)


# --------------------------------------------------------------------------- rollout API


def test_save_options_agree():
    p = jq.preset("crazyflie")
    s0 = jq.hover_state(p)
    commands = jnp.asarray(np.random.default_rng(0).normal(1790.0, 30.0, (200, 4)))
    full = jq.rollout(p, s0, commands, 1e-3)
    final = jq.rollout(p, s0, commands, 1e-3, save="final")
    every = jq.rollout(p, s0, commands, 1e-3, save=20)
    assert full.pos.shape == (201, 3) and every.pos.shape == (11, 3)
    np.testing.assert_array_equal(final.pos, full.pos[-1])
    np.testing.assert_array_equal(every.quat, full.quat[::20])
    with pytest.raises(ValueError, match="multiple"):
        jq.rollout(p, s0, commands, 1e-3, save=30)


@dataclasses.dataclass(frozen=True)
class SampleAndHold(jq.Policy):
    """A controller running at a slower rate: it samples every `every` steps and holds."""

    base: jax.Array
    gain: jax.Array
    every: int = dataclasses.field(metadata={"static": True})

    def init(self, state0, t0):
        return (jnp.zeros((), jnp.int32), self.base)

    def update(self, memory, t, state, dt):
        count, held = memory
        fresh = self.base - self.gain * state.vel[2]
        held = jnp.where(count % self.every == 0, fresh, held)
        return count + 1, held

    def __call__(self, memory, t, state):
        return memory[1]


jax.tree_util.register_dataclass(SampleAndHold, data_fields=["base", "gain"], meta_fields=["every"])


def test_policy_memory_is_carried_through_the_scan():
    p = jq.preset("seed004")
    wh = float(jq.hover_speed(p))
    s0 = jq.hover_state(p).replace(vel=jnp.array([0.0, 0.0, 0.5]))
    policy = SampleAndHold(jnp.full(4, wh), jnp.asarray(20.0), 10)
    states = jq.rollout(p, s0, policy, 1e-3, steps=500)
    # Replaying the held commands as a zero-order-hold array reproduces the flight.
    commands = []
    for k in range(500):
        if k % 10 == 0:
            held = wh - 20.0 * float(states.vel[k, 2])
        commands.append([held] * 4)
    replay = jq.rollout(p, s0, jnp.asarray(commands), 1e-3)
    np.testing.assert_allclose(replay.pos, states.pos, atol=1e-12)
    assert float(jnp.abs(states.vel[-1, 2])) < 0.4  # the feedback damps the climb (0.5 m/s)


@pytest.mark.slow
def test_batch_rollout_equals_vmap_of_rollout(precision):
    """In float64 and float32: the fast batch equals jax.vmap of single rollouts, blocks
    change nothing, shared parameters and policies broadcast."""
    p = jq.preset("crazyflie")
    assert p.mass.dtype == precision.dtype
    tight, same = precision.tol(1e-12, 2e-6), precision.tol(1e-13, 1e-6)
    n = 5
    rng = np.random.default_rng(2)
    batched = p.replace(
        mass=jnp.asarray(rng.uniform(0.025, 0.035, n)),
        k_thrust=jnp.asarray(rng.uniform(2.0e-8, 2.6e-8, n)),
        inertia=jnp.asarray(np.stack([np.diag(rng.uniform(1.2e-5, 3e-5, 3)) for _ in range(n)])),
    )
    s0 = jq.hover_state(batched)  # batched parameters give a batch of states
    assert s0.rotor_speed.shape == (n, 4)
    commands = jnp.asarray(rng.normal(1790.0, 40.0, (n, 150, 4)))
    got = jq.batch_rollout(batched, s0, commands, 1e-3)
    axes = jq.integrate.params_axes(batched)
    ref = jax.vmap(lambda pp, s, c: jq.rollout(pp, s, c, 1e-3), in_axes=(axes, 0, 0))(
        batched, s0, commands
    )
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=tight, atol=tight), got, ref)
    assert got.pos.shape == (n, 151, 3) and got.pos.dtype == precision.dtype
    # Each vehicle equals its own single rollout.
    one_params = p.replace(
        mass=batched.mass[3], k_thrust=batched.k_thrust[3], inertia=batched.inertia[3]
    )
    one = jq.rollout(one_params, jax.tree.map(lambda x: x[3], s0), commands[3], 1e-3)
    np.testing.assert_allclose(got.pos[3], one.pos, rtol=tight, atol=same)
    # Running the batch in blocks (the last one padded) changes nothing.
    for chunk in (2, 3):
        blocked = jq.batch_rollout(batched, s0, commands, 1e-3, chunk=chunk)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=same), blocked, got)
    if not precision.x64:
        return  # float32: the batch and its blocks (suite time)
    # Shared parameters broadcast; a policy is shared too.
    shared = jq.batch_rollout(p, s0, commands, 1e-3, save="final")
    assert shared.pos.shape == (n, 3)
    policy = SampleAndHold(jnp.full(4, 1790.0), jnp.asarray(50.0), 5)
    pol = jq.batch_rollout(batched, s0, policy, 1e-3, steps=50, save="final")
    assert pol.pos.shape == (n, 3)
    ref = jax.vmap(
        lambda pp, s: jq.rollout(pp, s, policy, 1e-3, steps=50, save="final"), in_axes=(axes, 0)
    )(batched, s0)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=tight, atol=same), pol, ref)
    blocked = jq.batch_rollout(batched, s0, policy, 1e-3, steps=50, save="final", chunk=2)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=same), blocked, pol)


@pytest.mark.slow
def test_blocks_hold_real_vehicles_so_results_do_not_depend_on_n():
    """Forward blocks read the inputs in place; when the block size does not divide N the
    last block starts earlier (repeating vehicles of the one before it), so every vehicle is
    computed by the same compiled block as in a batch of exactly one block: the same bits."""
    p = jq.preset("crazyflie")
    rng = np.random.default_rng(11)
    n, chunk = 7, 3
    s0 = jax.vmap(lambda _: jq.hover_state(p))(jnp.arange(n))
    s0 = s0.replace(omega=jnp.asarray(rng.normal(0.0, 2.0, (n, 3))))
    commands = jnp.asarray(rng.normal(1790.0, 60.0, (n, 120, 4)))

    def run(lo, hi):
        s = jax.tree.map(lambda x: x[lo:hi], s0)
        return jq.batch_rollout(p, s, commands[lo:hi], 1e-3, save="final", chunk=chunk)

    whole = run(0, n)
    for lo in (0, 3, 4):  # the blocks of 7 vehicles: 0-2, 3-5, 4-6
        alone = run(lo, lo + chunk)
        for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(alone), strict=True):
            np.testing.assert_array_equal(a[lo : lo + chunk], b)
    # A block of 8 or more vehicles is padded to a multiple of 16 (a chunk of 64 pads 7 + 3
    # = 10 vehicles to 16): the same states as one block of exactly 10.
    ten = jax.tree.map(lambda x: jnp.concatenate([x, x[:3]]), (s0, commands))
    got = jq.batch_rollout(p, *ten, 1e-3, save="final", chunk=64)
    ref = jq.batch_rollout(p, *ten, 1e-3, save="final", chunk=None)
    assert got.pos.shape == (10, 3)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13), got, ref)


def test_a_diverging_vehicle_is_flagged_and_does_not_disturb_the_others():
    p = jq.preset("seed004")
    s0 = jax.vmap(lambda _: jq.hover_state(p))(jnp.arange(3))
    s0 = s0.replace(omega=s0.omega.at[1].set(jnp.array([1e300, 0.0, 0.0])))
    commands = jnp.tile(jq.hover_state(p).rotor_speed, (3, 100, 1))
    out = jq.batch_rollout(p, s0, commands, 1e-3)
    flags = np.asarray(jq.is_finite(out))
    assert flags.shape == (3, 101)
    assert flags[0].all() and flags[2].all() and not flags[1, -1]
    alone = jq.rollout(p, jq.hover_state(p), commands[0], 1e-3)
    np.testing.assert_allclose(out.pos[0], alone.pos, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out.pos[2], alone.pos, rtol=0, atol=1e-15)


def test_no_recompilation_for_new_values():
    p = jq.preset("seed004")
    s0 = jq.hover_state(p)
    commands = jnp.full((100, 4), 610.0)
    jq.rollout(p, s0, commands, 1e-3)
    before = scan_rollout_jit._cache_size()
    for mass in (0.4, 0.5, 0.6):
        jq.rollout(
            p.replace(mass=jnp.asarray(mass)), s0.replace(pos=jnp.ones(3)), commands + mass, 2e-3
        )
    assert scan_rollout_jit._cache_size() == before


# --------------------------------------------------------------------------- gradients


def _climb(params, w=620.0, steps=400):
    s0 = jq.hover_state(params).replace(rotor_speed=jnp.full(4, w))
    final = jq.rollout(params, s0, jnp.full((steps, 4), w), 1e-3, save="final")
    return final.pos[2]


def test_gradient_of_altitude_with_respect_to_k_thrust_matches_finite_difference():
    p = jq.preset("seed004")
    grad = jax.grad(lambda k: _climb(p.replace(k_thrust=k)))(p.k_thrust)
    h = 1e-12
    fd = (
        _climb(p.replace(k_thrust=p.k_thrust + h)) - _climb(p.replace(k_thrust=p.k_thrust - h))
    ) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    # Closed form for a constant-thrust climb: z = (4 k w^2 / m - g) t^2 / 2.
    np.testing.assert_allclose(grad, 0.5 * 4 * 620.0**2 / 0.45 * 0.4**2, rtol=1e-9)


def test_gradients_through_a_full_model_match_finite_differences():
    p = jq.preset("crazyflie").replace(drag=jnp.array([0.01, 0.01, 0.02]), rotor_inertia=1e-8)
    rng = np.random.default_rng(3)
    commands = jnp.asarray(rng.normal(1790.0, 60.0, (300, 4)))
    s0 = jq.hover_state(p).replace(vel=jnp.array([0.3, -0.2, 0.1]))

    def loss(params, state0):
        out = jq.rollout(params, state0, commands, 1e-3, save="final")
        return jnp.sum(out.pos**2) + jnp.sum(out.quat[:3] ** 2) + jnp.sum(out.omega**2)

    g_params, g_state = jax.grad(loss, argnums=(0, 1))(p, s0)
    for name, h in [
        ("k_thrust", 1e-12),
        ("k_torque", 1e-14),
        ("mass", 1e-7),
        ("motor_tau", 1e-7),
        ("rotor_drag", 1e-10),
        ("drag", 1e-6),
        ("rotor_inertia", 1e-10),
    ]:
        leaf = getattr(p, name)
        direction = jnp.ones_like(leaf)
        fd = (
            loss(p.replace(**{name: leaf + h * direction}), s0)
            - loss(p.replace(**{name: leaf - h * direction}), s0)
        ) / (2 * h)
        np.testing.assert_allclose(
            jnp.sum(getattr(g_params, name) * direction), fd, rtol=2e-5, err_msg=name
        )
    # Inertia: a symmetric perturbation.
    d = jnp.array([[1.0, 0.2, 0.0], [0.2, 1.0, 0.1], [0.0, 0.1, 1.0]]) * 1e-10
    fd = (
        loss(p.replace(inertia=p.inertia + d), s0) - loss(p.replace(inertia=p.inertia - d), s0)
    ) / 2
    np.testing.assert_allclose(jnp.sum(g_params.inertia * d), fd, rtol=2e-5)
    # Initial state.
    h = 1e-6
    fd = (loss(p, s0.replace(omega=s0.omega + h)) - loss(p, s0.replace(omega=s0.omega - h))) / (
        2 * h
    )
    np.testing.assert_allclose(jnp.sum(g_state.omega), fd, rtol=2e-5)


@pytest.mark.slow
def test_batch_gradients_in_blocks_equal_those_of_single_rollouts():
    """Reverse and forward mode through batch_rollout (whose derivatives run their own blocks
    and split components) against vmap of rollout, per vehicle, for a policy and commands.
    (Euler steps: the same code paths as RK4, compiled in a fraction of the time; each
    derivative jitted: one program, where eager autodiff compiles the passes apart.)"""
    p = jq.preset("crazyflie").replace(drag=jnp.array([0.01, 0.01, 0.02]))
    n, steps = 5, 60
    rng = np.random.default_rng(4)
    s0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), jq.hover_state(p))
    s0 = s0.replace(omega=jnp.asarray(rng.normal(0.0, 1.0, (n, 3))))
    commands = jnp.asarray(rng.normal(1790.0, 40.0, (n, steps, 4)))
    policy = SampleAndHold(jnp.full(4, 1790.0), jnp.asarray(50.0), 5)

    def loss(params, state0, cmd, chunk):
        out = jq.batch_rollout(
            params, state0, cmd, 1e-3, method="euler", save="final", steps=steps, chunk=chunk
        )
        return jnp.sum(out.pos**2) + jnp.sum(out.omega**2)

    def reference(params, state0, cmd):
        one = jax.vmap(
            lambda s, c: jq.rollout(params, s, c, 1e-3, method="euler", steps=steps, save="final"),
            in_axes=(0, None if isinstance(cmd, SampleAndHold) else 0),
        )(state0, cmd)
        return jnp.sum(one.pos**2) + jnp.sum(one.omega**2)

    for cmd in (commands, policy):
        want = jax.jit(jax.grad(reference, argnums=(0, 1)))(p, s0, cmd)
        for chunk in (2,):
            got = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=3)(p, s0, cmd, chunk)
            jax.tree.map(
                lambda a, b: np.testing.assert_allclose(
                    a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b)))
                ),
                got,
                want,
            )
        # Forward mode: the derivative along k_thrust.
        tangent = jax.tree.map(jnp.zeros_like, p).replace(k_thrust=jnp.asarray(1e-10))
        _, got = jax.jit(jax.jvp, static_argnums=0)(
            lambda q, cmd=cmd: loss(q, s0, cmd, 2), (p,), (tangent,)
        )
        _, want = jax.jit(jax.jvp, static_argnums=0)(
            lambda q, cmd=cmd: reference(q, s0, cmd), (p,), (tangent,)
        )
        np.testing.assert_allclose(got, want, rtol=1e-9)

    # One mass, inertia, thrust coefficient and motor time constant per vehicle, the other
    # parameters shared (the derivative blocks widen the shared ones to the block and sum
    # over its vehicles, and repeat the per-rotor scalars once per rotor).
    spread = jnp.asarray(rng.uniform(0.9, 1.1, n))
    batch = p.replace(
        mass=p.mass * spread,
        inertia=p.inertia * spread[:, None, None],
        k_thrust=p.k_thrust * spread[::-1],
        motor_tau=p.motor_tau * spread**2,
    )
    axes = params_axes(batch)

    def reference_batch(params, state0, cmd):
        one = jax.vmap(
            lambda q, s, c: jq.rollout(q, s, c, 1e-3, method="euler", steps=steps, save="final"),
            in_axes=(axes, 0, 0),
        )(params, state0, cmd)
        return jnp.sum(one.pos**2) + jnp.sum(one.omega**2)

    want = jax.jit(jax.grad(reference_batch))(batch, s0, commands)
    for chunk in (2, None):
        got = jax.jit(jax.grad(loss), static_argnums=3)(batch, s0, commands, chunk)
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(
                a, b, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(b)))
            ),
            got,
            want,
        )


def test_gradient_with_respect_to_a_value_a_command_function_closes_over():
    """A plain function closing over the value being differentiated (no custom derivative
    rule can see it: rollouts then differentiate the plain step), single and batched."""
    p = jq.preset("crazyflie")
    s0 = jq.hover_state(p)
    pattern = jnp.array([1.0, -1.0, 1.0, -1.0])
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), s0)

    def loss(theta):
        def fn(t, s):
            return s0.rotor_speed + theta * pattern

        one = jq.rollout(p, s0, fn, 1e-3, method="euler", steps=40, save="final")
        many = jq.batch_rollout(p, batch, fn, 1e-3, method="euler", steps=40, save="final", chunk=2)
        return jnp.sum(one.omega**2) + one.pos[2] + jnp.sum(many.omega**2)

    h = 1e-3
    fd = (loss(0.5 + h) - loss(0.5 - h)) / (2 * h)
    np.testing.assert_allclose(jax.grad(loss)(0.5), fd, rtol=1e-6)


def test_derivative_strategy_is_an_option_and_auto_finds_closed_over_values():
    """derivative="recompute" and "direct" give the same gradient for a policy pytree; "auto"
    picks "direct" exactly when the policy closes over a traced value, and "recompute" refuses
    such a function (the custom rule cannot see the value)."""

    p = jq.preset("seed004")
    s0 = jq.hover_state(p).replace(omega=jnp.array([0.3, -0.2, 0.1]))
    policy = jq.make_pd_hover(p)
    assert derivative_rule("auto", policy, s0, 0.0, 1e-3, batched=False) == "recompute"
    assert derivative_rule("auto", None, s0, 0.0, 1e-3, batched=False) == "recompute"
    seen = []

    def gain_loss(scale, rule):
        tuned = policy.replace(kp_att=policy.kp_att * scale)
        out = jq.rollout(p, s0, tuned, 2e-3, steps=60, method="euler", derivative=rule)
        return jnp.sum(out.omega**2)

    g = {rule: jax.grad(gain_loss)(1.0, rule) for rule in ("recompute", "direct", "auto")}
    assert abs(float(g["direct"])) > 1e-6
    np.testing.assert_allclose(g["recompute"], g["direct"], rtol=1e-9)
    np.testing.assert_allclose(g["auto"], g["direct"], rtol=1e-9)

    def closure_loss(theta, rule):
        def fn(t, s):
            return s0.rotor_speed + theta * jnp.array([1.0, -1.0, 1.0, -1.0])

        seen.append(derivative_rule("auto", jq.as_policy(fn), s0, 0.0, 1e-3, batched=False))
        out = jq.rollout(p, s0, fn, 1e-3, steps=40, method="euler", derivative=rule)
        return jnp.sum(out.omega**2)

    direct = jax.grad(closure_loss)(0.5, "direct")
    auto = jax.grad(closure_loss)(0.5, "auto")
    assert seen == ["direct"] * 2
    np.testing.assert_allclose(auto, direct, rtol=1e-12)
    assert abs(float(direct)) > 1e-3
    with pytest.raises(ValueError, match="closes over traced values"):
        jax.grad(closure_loss)(0.5, "recompute")
    for fn in (jq.rollout, jq.batch_rollout):
        with pytest.raises(ValueError, match="derivative must be one of auto, recompute"):
            fn(
                p,
                s0 if fn is jq.rollout else jax.tree.map(lambda x: x[None], s0),
                policy,
                1e-3,
                steps=2,
                derivative="adjoint",
            )


def test_an_eager_call_does_not_trace_its_policy_again():
    """Outside every transformation a policy cannot close over traced values, so a repeated
    eager call goes straight to the compiled rollout (tracing the policy on every call cost
    a closed-loop call tens of milliseconds); under jit the policy is traced with the rest."""
    p = jq.preset("seed004")
    s0 = jq.hover_state(p)
    hover = jq.make_pd_hover(p)
    traced = []

    def fn(t, s):
        traced.append(1)
        return hover(hover.init(s, t), t, s)

    batch = jax.tree.map(lambda x: jnp.stack([x, x]), s0)
    for run, state in ((jq.rollout, s0), (jq.batch_rollout, batch)):
        run(p, state, fn, 1e-3, steps=4)
        before = len(traced)
        out = run(p, state, fn, 1e-3, steps=4)
        assert len(traced) == before, run.__name__
        assert bool(jnp.all(jnp.isfinite(out.pos)))
    assert derivative_rule("auto", jq.as_policy(fn), s0, 0.0, 1e-3, batched=False) == "recompute"


def test_step_is_one_compiled_program_for_new_values():
    """`step` runs as one jitted program (called in a Python loop, op-by-op dispatch cost
    milliseconds a step): new commands, times, steps and gains reuse it, and it equals the
    first step of `rollout`."""
    p = jq.preset("crazyflie")
    s = jq.hover_state(p).replace(omega=jnp.asarray([0.3, -0.2, 0.1]))
    w = jq.hover_speed(p) * jnp.asarray([1.01, 0.99, 1.02, 0.98])
    pd = jq.make_pd_hover(p)
    size = jq.integrate._step_jit._cache_size
    for command in (w, pd):
        jq.step(p, s, command, 2e-3, t=0.1)
        compiled = size()
        again = jq.step(p, s, command if command is pd else 1.01 * w, 1e-3, t=0.3)
        assert size() == compiled
        first = jq.rollout(
            p, s, command if command is pd else 1.01 * w[None], 1e-3, steps=1, t0=0.3, save="final"
        )
        for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(first), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15)
    jq.step(p, s, pd.replace(kp_z=2.0 * pd.kp_z), 2e-3)
    assert size() == compiled  # a new gain is a new value


def test_an_eager_batch_rollout_compiles_with_the_compiler_options_and_a_traced_one_without():
    """XLA takes compiler options on the outermost jit only (on a nested one they are an
    error): an eager call compiles with `COMPILER_OPTIONS`, a call under any trace (jit,
    grad, vmap, or a jit whose inputs are all closed-over constants) without, with the same
    states."""
    p = jq.preset("crazyflie")
    # 5 vehicles, 9 steps: shapes no other test compiles, so each call's compile is counted
    s0 = jax.tree.map(lambda x: jnp.stack([x] * 5), jq.hover_state(p))
    w = jnp.broadcast_to(jq.hover_speed(p) * jnp.asarray([1.0, 1.02, 0.98, 1.0]), (5, 9, 4))
    eager_jit, traced_jit = jq.fast.outermost_run_batch, jq.fast.run_batch

    def sizes():
        return eager_jit._cache_size(), traced_jit._cache_size()

    eager_before, traced_before = sizes()
    eager = jq.batch_rollout(p, s0, w, 2e-3, save="final", chunk=None)
    assert sizes() == (eager_before + 1, traced_before)
    closed = jax.jit(lambda: jq.batch_rollout(p, s0, w, 2e-3, save="final", chunk=None))()
    assert sizes() == (eager_before + 1, traced_before + 1)
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(closed), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)

    def loss(mass):
        f = jq.batch_rollout(p.replace(mass=mass), s0, w, 2e-3, save="final", chunk=None)
        return jnp.sum(f.vel[:, 2])

    # Under grad (no jit) the rollout is traced too; its derivative is the finite difference.
    g = jax.grad(loss)(p.mass)
    h = 1e-6 * p.mass
    np.testing.assert_allclose(g, (loss(p.mass + h) - loss(p.mass - h)) / (2 * h), rtol=1e-5)
    per_vehicle = jax.vmap(lambda s: jq.batch_rollout(p, s, w, 2e-3, save="final", chunk=None))
    stacked = per_vehicle(jax.tree.map(lambda x: jnp.stack([x, x]), s0))
    np.testing.assert_allclose(stacked.pos[1], eager.pos, rtol=1e-12, atol=1e-12)
    assert sizes()[0] == eager_before + 1


def test_unstack_splits_and_indexes_to_the_same_values_and_gradients():
    from jaxquad.fast.components import split_components, splitting_components
    from jaxquad.multirotor.state import quat_to_matrix

    q = jnp.asarray(np.random.default_rng(0).normal(size=(4, 7)))

    def f(q):
        return jnp.sum(jnp.sin(quat_to_matrix(q)) * jnp.arange(9.0).reshape(3, 3, 1))

    plain, plain_grad = jax.value_and_grad(f)(q)
    with split_components():
        assert splitting_components()
        split, split_grad = jax.value_and_grad(f)(q)
        split_jaxpr = str(jax.make_jaxpr(jax.grad(f))(q))
    assert not splitting_components()
    assert "split" in split_jaxpr and "pad" not in split_jaxpr
    assert "pad" in str(jax.make_jaxpr(jax.grad(f))(q))
    np.testing.assert_array_equal(split, plain)
    np.testing.assert_allclose(split_grad, plain_grad, rtol=1e-14)


def test_gradient_is_finite_from_rest_and_level():
    """Grad-safe norms: no NaN at zero rates, zero velocity and the identity attitude."""
    p = jq.preset("crazyflie")
    s0 = jq.hover_state(p)
    g = jax.grad(
        lambda s: jnp.sum(
            jq.rollout(p, s, jnp.tile(s0.rotor_speed, (50, 1)), 1e-3, save="final").pos
        )
    )(s0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g))


def test_float32_rollout_stays_float32_and_close_to_float64():
    p64 = jq.preset("luukkonen")
    p32 = jq.preset("luukkonen", dtype=jnp.float32)
    cmd = jnp.full((500, 4), 640.0)
    out64 = jq.rollout(p64, jq.hover_state(p64), cmd, 1e-3, save="final")
    out32 = jq.rollout(p32, jq.hover_state(p32), cmd.astype(jnp.float32), 1e-3, save="final")
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(out32))
    np.testing.assert_allclose(out32.pos, out64.pos, atol=1e-5)


def test_return_memory_gives_the_policy_memory_after_the_last_step():
    p = jq.preset("seed004")
    wh = float(jq.hover_speed(p))
    s0 = jq.hover_state(p).replace(vel=jnp.array([0.0, 0.0, 0.5]))
    policy = SampleAndHold(jnp.full(4, wh), jnp.asarray(20.0), 10)
    states, (count, held) = jq.rollout(p, s0, policy, 1e-3, steps=95, return_memory=True)
    assert int(count) == 95
    # The last sample was taken at the start of step 90, from the state there.
    np.testing.assert_allclose(held, wh - 20.0 * float(states.vel[90, 2]), rtol=1e-12)
    final, memory = jq.rollout(p, s0, jnp.full((7, 4), wh), 1e-3, save="final", return_memory=True)
    assert memory == () and final.pos.shape == (3,)

    # Batched: the memory carries the batch axis first and does not depend on the blocking.
    n = 5
    s0b = jax.tree.map(lambda x: jnp.stack([x] * n), s0)
    s0b = s0b.replace(vel=s0b.vel.at[:, 2].set(jnp.linspace(-0.5, 0.5, n)))
    finals, (counts, helds) = jq.batch_rollout(
        p, s0b, policy, 1e-3, steps=95, save="final", return_memory=True
    )
    assert counts.shape == (n,) and helds.shape == (n, 4)
    for i in range(n):
        _, (c_i, h_i) = jq.rollout(
            p, jax.tree.map(lambda x, i=i: x[i], s0b), policy, 1e-3, steps=95, return_memory=True
        )
        assert int(counts[i]) == int(c_i) == 95
        np.testing.assert_allclose(helds[i], h_i, rtol=1e-12)
    _, (_, blocked) = jq.batch_rollout(
        p, s0b, policy, 1e-3, steps=95, save="final", chunk=2, return_memory=True
    )
    np.testing.assert_allclose(blocked, helds, rtol=0, atol=1e-12)


@pytest.mark.parametrize("closed_loop", [False, True])
def test_a_vehicles_result_does_not_depend_on_its_place_in_the_batch(closed_loop):
    """For a fixed block size, vehicle i of a batch of n equals, to the bit, vehicle i - 1 of
    the same batch without its first vehicle (float32, the blocked path, the padded last
    block): nothing in a step mixes vehicles."""
    p = jq.preset("crazyflie", dtype=jnp.float32)
    n, steps, chunk = 21, 60, 8
    rng = np.random.default_rng(5)
    batch = p.replace(mass=jnp.asarray(rng.uniform(0.9, 1.1, n), jnp.float32) * p.mass)
    s0 = jq.hover_state(batch)
    s0 = s0.replace(omega=jnp.asarray(rng.normal(0.0, 2.0, (n, 3)), jnp.float32))
    if closed_loop:
        commands = jq.control.sample_and_hold(jq.control.make_controller("se3", p), 500.0)
    else:
        commands = jnp.asarray(rng.normal(2000.0, 50.0, (n, steps, 4)), jnp.float32)

    def run(first):
        cut = jax.tree.map(lambda x: x[first:], s0)
        cmd = commands if closed_loop else commands[first:]
        return jq.batch_rollout(
            batch.replace(mass=batch.mass[first:]),
            cut,
            cmd,
            1e-3,
            steps=steps,
            save="final",
            chunk=chunk,
            return_memory=True,
        )

    whole, rest = run(0), run(1)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(rest), strict=True):
        np.testing.assert_array_equal(np.asarray(a)[1:], np.asarray(b))


_MESH_CHILD = """
import json
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import jaxquad as jq
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

n, steps = 40, 60
p = jq.preset("crazyflie")
batch = p.replace(mass=p.mass * (1 + 0.05 * jax.random.normal(jax.random.key(0), (n,))))
s0 = jq.hover_state(batch)
s0 = s0.replace(omega=jax.random.normal(jax.random.key(1), (n, 3)))
w = jnp.full((n, steps, 4), float(jq.hover_speed(p)) * 1.02)
mesh = Mesh(np.array(jax.devices()), ("v",))
out = {"devices": len(jax.devices())}

def gap(a, b):
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b))
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in pairs)

one = jq.batch_rollout(batch, s0, w, 2e-3, save="final")
fly = jax.jit(lambda b, s, c: jq.batch_rollout(b, s, c, 2e-3, save="final", mesh=mesh))
split = fly(batch, s0, w)
out["mesh_gap"] = gap(one, split)
out["mesh_sharded"] = len(split.pos.sharding.device_set)
placed = NamedSharding(mesh, P("v"))
s_placed, w_placed = jax.device_put(s0, placed), jax.device_put(w, placed)
eager = jq.batch_rollout(batch, s_placed, w_placed, 2e-3, save="final")
out["eager_gap"] = gap(one, eager)
out["eager_sharded"] = len(eager.pos.sharding.device_set)
with jax.set_mesh(mesh):
    ctx = jax.jit(lambda b, s, c: jq.batch_rollout(b, s, c, 2e-3, save="final"))(batch, s0, w)
out["context_gap"] = gap(one, ctx)
# A plain jax.jit of placed inputs, no mesh named: split as the inputs are (XLA's partitioner
# alone would gather the batch on each device), for Auto axes and for Explicit ones.
plain = jax.jit(lambda b, s, c: jq.batch_rollout(b, s, c, 2e-3, save="final"))
explicit = jax.make_mesh((2,), ("v",), axis_types=(jax.sharding.AxisType.Explicit,))
for name, m in (("jit_auto", mesh), ("jit_explicit", explicit)):
    args = (batch, jax.device_put(s0, NamedSharding(m, P("v"))),
            jax.device_put(w, NamedSharding(m, P("v"))))
    out[name + "_gap"] = gap(one, plain(*args))
    out[name + "_split"] = plain.lower(*args).as_text().count("manual_computation")
out["jit_unplaced_split"] = plain.lower(batch, s0, w).as_text().count("manual_computation")
# jax.make_mesh's default (Explicit axes) as mesh=, inputs not placed: resharded to the split.
out["mesh_explicit_gap"] = gap(one, jq.batch_rollout(batch, s0, w, 2e-3, save="final",
                                                     mesh=explicit))
# Each vehicle flies on its own sensor noise: the policy's keys are split with the vehicles.
policy = jq.sensors.measured(jq.sample_and_hold(jq.make_se3(p), 250.0), 4, vehicles=n)
closed = jq.batch_rollout(batch, s0, policy, 2e-3, steps=steps, save=20)
closed_split = jq.batch_rollout(batch, s0, policy, 2e-3, steps=steps, save=20, mesh=mesh)
out["closed_gap"] = gap(closed, closed_split)
# Eager calls over a mesh are one cached program each: called again, nothing compiles.
programs = jq.fast.outermost_over_devices._cache_size()
again = jq.batch_rollout(batch, s0, policy, 2e-3, steps=steps, save=20, mesh=mesh)
eager_again = jq.batch_rollout(batch, s_placed, w_placed, 2e-3, save="final")
out["programs"] = programs
out["recompiled"] = jq.fast.outermost_over_devices._cache_size() - programs
out["again_gap"] = max(gap(closed_split, again), gap(eager, eager_again))
fields = jq.wind.Dryden.per_vehicle(jq.wind.dryden([3.0, 0.0, 0.0], turbulence="moderate"), n)
windy = jq.batch_rollout(batch, s0, w, 2e-3, save="final", wind=fields)
windy_split = jq.batch_rollout(batch, s0, w, 2e-3, save="final", wind=fields, mesh=mesh)
out["wind_gap"] = gap(windy, windy_split)
out["wind_moved"] = gap(windy, one)
out["moved"] = float(jnp.max(jnp.abs(closed.pos)))
# Inside a user's own shard_map the body holds one device's vehicles: flown there as they are.
mine = jax.jit(jax.shard_map(
    lambda b, s, c: jq.batch_rollout(b, s, c, 2e-3, save="final"), mesh=mesh,
    in_specs=(jax.tree.map(lambda x: P("v") if x.shape[:1] == (n,) else P(), batch),
              P("v"), P("v")),
    out_specs=P("v"), check_vma=False))
out["shard_map_gap"] = gap(one, mine(batch, s0, w))

def loss(b, m):
    f = jq.batch_rollout(b, s0, w, 2e-3, save="final", method="euler", mesh=m)
    return jnp.sum(f.pos ** 2) + jnp.sum(f.omega ** 2)

g1, g2 = jax.grad(loss)(batch, None), jax.grad(loss)(batch, mesh)
out["grad_rel"] = max(float(jnp.max(jnp.abs(a - b)) / (jnp.max(jnp.abs(a)) + 1e-300))
                      for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)))
out["grad_scale"] = float(jnp.max(jnp.abs(g1.mass)))
try:
    odd = batch.replace(mass=batch.mass[:39])
    jq.batch_rollout(odd, jax.tree.map(lambda x: x[:39], s0), w[:39], 2e-3, mesh=mesh)
    out["uneven"] = ""
except ValueError as exc:
    out["uneven"] = str(exc)
print(json.dumps(out))
"""


@pytest.mark.slow
@pytest.mark.multiprocess
def test_batch_rollout_over_several_devices_matches_one_device():
    """On 2 CPU devices, `mesh=`, a `jax.set_mesh` context, an eager state0 placed with a
    NamedSharding and a plain jit of placed inputs (Auto or Explicit mesh axes) split the
    vehicles over both devices (outputs sharded), with the states of
    one device to rounding, open loop, closed loop on sensor noise of each vehicle's own key,
    in turbulence (each vehicle's field from its own key), and gradients to rounding; eager
    calls over a mesh compile once; a batch that does not split evenly is refused with a
    message."""
    # Two devices, and the suite's compile flag (the child compares with itself).
    flags = "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0"
    out = child_json(_MESH_CHILD, env={"XLA_FLAGS": flags})
    assert out["devices"] == 2
    assert out["mesh_sharded"] == 2 and out["eager_sharded"] == 2
    for key in ("mesh_gap", "eager_gap", "context_gap", "closed_gap", "wind_gap", "shard_map_gap"):
        assert out[key] < 1e-12, (key, out[key])
    assert out["mesh_explicit_gap"] < 1e-12
    assert out["programs"] >= 3 and out["recompiled"] == 0 and out["again_gap"] == 0
    for key in ("jit_auto", "jit_explicit"):
        assert out[key + "_gap"] < 1e-12 and out[key + "_split"] >= 1, (key, out)
    assert out["jit_unplaced_split"] == 0
    assert out["moved"] > 1e-3  # the closed loop did something
    assert out["wind_moved"] > 1e-4  # each vehicle's turbulence, the same on both devices
    assert out["grad_scale"] > 0 and out["grad_rel"] < 1e-10
    assert "39 vehicles" in out["uneven"] and "2 devices" in out["uneven"]


def test_per_vehicle_policy_leaves_fly_each_vehicle_on_its_own_gains():
    """policy_axes marks leaves of the policy with one value per vehicle (here the altitude
    gain of a PD hover): batch_rollout (blocks, padding) gives each vehicle's flight under its
    own gains as vmap of rollout does, and the gradient with respect to the gains matches
    central differences (altitude PD: a policy that compiles fast);
    a leaf without the vehicles' leading axis is refused before tracing."""
    p = jq.preset("crazyflie")
    n, steps, dt = 5, 150, 2e-3
    pd = jq.make_pd_hover(p)
    gains = pd.kp_z * jnp.linspace(0.5, 1.5, n)  # (N,)
    s0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), jq.hover_state(p))
    s0 = s0.replace(pos=jnp.asarray(np.random.default_rng(0).normal(0.0, 0.1, (n, 3))))
    axes = dataclasses.replace(jax.tree.map(lambda _: None, pd), kp_z=0)

    def flown(kx, chunk):
        out = jq.batch_rollout(
            p, s0, pd.replace(kp_z=kx), dt, steps=steps, method="euler", save="final",
            chunk=chunk, policy_axes=axes,
        )  # fmt: skip
        return out

    def alone(kx):
        fly = lambda s, k: jq.rollout(  # noqa: E731
            p, s, pd.replace(kp_z=k), dt, steps=steps, method="euler", save="final"
        )
        return jax.vmap(fly)(s0, kx)

    want = alone(gains)
    got = flown(gains, 2)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12), got, want)
    assert float(jnp.std(want.pos[:, 2] / s0.pos[:, 2])) > 1e-3  # the gains differ in effect

    def loss(kx):
        return jnp.sum(flown(kx, 2).pos ** 2)

    # Along a direction that moves every vehicle's gain: central differences.
    d, h = jnp.linspace(1.0, -1.0, n), 1e-4
    along = jnp.sum(jax.grad(loss)(gains) * d)
    fd = (loss(gains + h * d) - loss(gains - h * d)) / (2 * h)
    np.testing.assert_allclose(along, fd, rtol=1e-6)
    with pytest.raises(ValueError, match="not a leading axis of the 5 vehicles"):
        jq.batch_rollout(p, s0, pd, dt, steps=steps, policy_axes=axes)
    with pytest.raises(ValueError, match="policy_axes: each axis must be 0 or None"):
        jq.batch_rollout(p, s0, pd, dt, steps=steps, policy_axes=1)


def test_rk4_stages_as_a_scan_give_the_unrolled_steps_arithmetic():
    """`rk_step(..., rolled=True)` (RK4's stages as one scan, which the derivative code of a
    step whose stages share nothing uses) gives the unrolled step's state, last-stage aux
    and gradient to rounding, on a nonlinear field of a pytree state; a tableau that is not
    a chain (Euler, one stage) runs unrolled."""
    from jaxquad.integrate.rk import rk_step, tableau

    def field(t, x):
        k = {"a": jnp.sin(x["b"]) * (1.0 + t), "b": -(x["a"] ** 3) + jnp.cos(3.0 * t) * x["b"]}
        return k, x["a"] * x["b"]

    x0 = {"a": jnp.array([0.3, -1.2, 2.0]), "b": jnp.array([1.1, 0.4, -0.7])}

    @functools.partial(jax.jit, static_argnames=("method", "rolled"))
    def steps(x, method, rolled):
        aux = None
        for i in range(3):
            x, aux = rk_step(field, x, 0.1 * i, jnp.asarray(0.1), tableau(method), rolled=rolled)
        return x, aux

    for method in ("rk4", "euler"):
        a, b = steps(x0, method, False), steps(x0, method, True)
        for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_allclose(v, u, rtol=1e-14, atol=1e-15)
    assert float(jnp.max(jnp.abs(a[0]["a"] - x0["a"]))) > 0.05  # the steps did something

    def loss(x, rolled):
        y, aux = steps(x, "rk4", rolled)
        return jnp.sum(y["a"] ** 2) + jnp.sum(y["b"]) + jnp.sum(aux)

    g = jax.grad(loss)(x0, False)
    g_rolled = jax.grad(loss)(x0, True)
    for u, v in zip(jax.tree.leaves(g), jax.tree.leaves(g_rolled), strict=True):
        assert float(jnp.max(jnp.abs(u))) > 0
        np.testing.assert_allclose(v, u, rtol=1e-13, atol=1e-15)


# --------------------------------------------------------------------------- input checks


def _bad_inputs():
    p = jq.preset("crazyflie")
    one = jq.hover_state(p)
    many = jax.tree.map(lambda v: jnp.broadcast_to(v, (8,) + v.shape), one)
    w = jnp.broadcast_to(jq.hover_speed(p), (8, 50, 4))
    per_mass = p.replace(mass=jnp.full((3,), p.mass))
    return {
        "commands (5, 50, 4)": (
            lambda: jq.batch_rollout(p, many, w[:5], 2e-3),
            r"^batch_rollout: commands has shape \(5, 50, 4\), expected \(8, T, 4\)",
        ),
        "commands (T, N, R)": (
            lambda: jq.batch_rollout(p, many, jnp.swapaxes(w, 0, 1), 2e-3),
            r"^batch_rollout: commands has shape \(50, 8, 4\), expected \(8, T, 4\)",
        ),
        "commands of 3 rotors": (
            lambda: jq.batch_rollout(p, many, w[..., :3], 2e-3),
            r"commands has shape \(8, 50, 3\), expected \(8, T, 4\)",
        ),
        "commands without steps": (
            lambda: jq.batch_rollout(p, many, w[:, 0], 2e-3),
            r"commands has shape \(8, 4\), expected \(8, T, 4\)",
        ),
        "negative dt": (
            lambda: jq.batch_rollout(p, many, w, -1e-3),
            r"^batch_rollout: dt must be a positive, finite step in seconds, got -0.001",
        ),
        "nan dt": (lambda: jq.rollout(p, one, w[0], float("nan")), r"^rollout: dt must be"),
        "zero dt": (lambda: jq.step(p, one, w[0, 0], 0.0), r"^step: dt must be"),
        "infinite t": (
            lambda: jq.step(p, one, w[0, 0], 1e-3, t=float("inf")),
            r"^step: t must be a finite time in seconds, got inf",
        ),
        "one vehicle's state": (
            lambda: jq.batch_rollout(p, one, w, 2e-3),
            r"^batch_rollout: state0.pos has shape \(3,\), expected \(N, 3\)",
        ),
        "leaves of different N": (
            lambda: jq.batch_rollout(p, many.replace(pos=many.pos[:3]), w, 2e-3),
            r"^batch_rollout: state0.vel has 8 vehicles, state0.pos has 3",
        ),
        "rotor speeds of the wrong vehicle": (
            lambda: jq.rollout(p, one.replace(rotor_speed=jnp.zeros(6)), w[0], 2e-3),
            r"^rollout: state0.rotor_speed has shape \(6,\), expected \(4,\)",
        ),
        "per-vehicle params of another batch": (
            lambda: jq.batch_rollout(per_mass, many, w, 2e-3),
            r"^batch_rollout: params.mass has shape \(3,\); one value per vehicle needs a "
            r"leading axis of the 8 vehicles",
        ),
        "per-vehicle params in rollout": (
            lambda: jq.rollout(per_mass, one, w[0], 2e-3),
            r"^rollout: params.mass has shape \(3,\); rollout takes one vehicle's parameters",
        ),
        "rollout of a batch of commands": (
            lambda: jq.rollout(p, one, w, 2e-3),
            r"^rollout: commands has shape \(8, 50, 4\), expected \(T, 4\)",
        ),
        "step of a sequence": (
            lambda: jq.step(p, one, w[0], 2e-3),
            r"^step: command has shape \(50, 4\), expected \(4,\)",
        ),
        "no steps": (
            lambda: jq.batch_rollout(p, many, w[:, :0], 2e-3),
            r"^batch_rollout: commands has no steps \(axis 1 is empty\)",
        ),
        "zero steps of a policy": (
            lambda: jq.rollout(p, one, jq.make_pd_hover(p), 2e-3, steps=0),
            r"^rollout: steps must be a positive integer, got 0",
        ),
        "fractional steps": (
            lambda: jq.batch_rollout(p, many, jq.make_pd_hover(p), 2e-3, steps=2.5),
            r"^batch_rollout: steps must be a positive integer, got 2.5",
        ),
        "nan t0": (
            lambda: jq.rollout(p, one, w[0], 2e-3, t0=float("nan")),
            r"^rollout: t0 must be a finite time in seconds, got nan",
        ),
        "dynamics of three rotor speeds": (
            lambda: jq.dynamics(p, one, jnp.zeros(3)),
            r"^dynamics: command has shape \(3,\), expected \(4,\)",
        ),
        "integer parameters": (
            lambda: jq.preset("crazyflie", dtype="int32"),
            r"^dtype int32: parameters are floating point",
        ),
        "a policy without steps": (
            lambda: jq.batch_rollout(p, many, jq.make_pd_hover(p), 2e-3),
            r"^batch_rollout: a policy needs steps=T",
        ),
        "steps against the commands": (
            lambda: jq.rollout(p, one, w[0], 2e-3, steps=10),
            r"^rollout: steps=10 but commands has 50 steps along axis 0",
        ),
        "an unknown integrator": (
            lambda: jq.batch_rollout(p, many, w, 2e-3, method="rk5"),
            r"^batch_rollout: unknown method 'rk5' \(choose from euler, .*rk4\)",
        ),
        "an unknown integrator for a step": (
            lambda: jq.step(p, one, w[0, 0], 2e-3, method="midpoint"),
            r"^step: unknown method 'midpoint'",
        ),
        "not a state": (
            lambda: jq.rollout(p, {"pos": one.pos}, w[0], 2e-3),
            r"^rollout: state0 must be a jaxquad State or EulerState, got dict",
        ),
    }


@pytest.mark.parametrize("case", list(_bad_inputs()))
def test_bad_inputs_get_a_one_line_error_before_tracing(case, monkeypatch):
    call, message = _bad_inputs()[case]
    traced = []
    monkeypatch.setattr(jq.fast, "run_batch", lambda *a, **k: traced.append(1))
    monkeypatch.setattr(jq.fast, "outermost_run_batch", lambda *a, **k: traced.append(1))
    monkeypatch.setattr(jq.integrate, "_step_jit", lambda *a, **k: traced.append(1))
    monkeypatch.setattr(jq.fast, "scan_rollout_jit", lambda *a, **k: traced.append(1))
    error = TypeError if case == "not a state" else ValueError
    with pytest.raises(error, match=message) as info:
        call()
    assert "\n" not in str(info.value)
    assert not traced


def test_input_checks_pass_traced_inputs_and_let_good_ones_through():
    # Under a user's jit the shapes are checked and a traced dt is not read.
    p = jq.preset("crazyflie")
    many = jax.tree.map(lambda v: jnp.broadcast_to(v, (4,) + v.shape), jq.hover_state(p))
    w = jnp.broadcast_to(jq.hover_speed(p), (4, 10, 4))
    fly = jax.jit(lambda s, u, dt: jq.batch_rollout(p, s, u, dt, save="final"))
    out = fly(many, w, 2e-3)
    np.testing.assert_allclose(out.pos, many.pos, atol=1e-9)  # hover stays put
    with pytest.raises(ValueError, match="commands has shape"):
        fly(many, w[:3], 2e-3)
