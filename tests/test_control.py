"""Controllers, control allocation, linearisation and LQR: closed-loop physics, not plumbing.

Compilation dominates the run time of these tests, so each test compiles few rollouts:
flights from several initial states, of a batch of vehicles or with other gains (changed by
`replace`) reuse one compilation.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import solve_continuous_are
from scipy.spatial.transform import Rotation

import jaxquad as jq
from jaxquad._pytree import pytree_dataclass
from jaxquad.fast import scan_rollout_jit

RECOVERY_PRESETS = ["seed004", "hexacopter", "crazyflie"]
CONTROLLERS = ["pd", "cascaded", "se3", "lqr"]


def _stack(tree, n):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), tree)


# --------------------------------------------------------------------------- allocation


@pytest.mark.parametrize("name", ["seed004", "crazyflie", "hexacopter", "octocopter"])
def test_allocation_reproduces_the_wrench_exactly(name):
    """Unsaturated, the rotor speeds produce exactly the requested thrust and torque."""
    p = jq.preset(name)
    mixer = jq.make_mixer(p)
    u_hover = float(jq.hover_speed(p)) ** 2
    rng = np.random.default_rng(0)
    # Wrenches that rotor speeds within +-10 % of w_hover^2 produce.
    u = u_hover * (1.0 + 0.1 * rng.uniform(-1.0, 1.0, (10, p.num_rotors)))
    wrench = u @ np.asarray(jq.allocation_matrix(p)).T  # (10, 4)
    w = np.asarray(jax.jit(jax.vmap(mixer))(wrench[:, 0], wrench[:, 1:]))
    # The wrench of those speeds, from the rotor geometry (not from the allocation matrix).
    thrust = float(p.k_thrust) * w**2  # (10, R)
    r, s = np.asarray(p.rotor_positions), np.asarray(p.rotor_directions)
    torque = np.cross(r, np.stack([0 * thrust, 0 * thrust, thrust], axis=-1)).sum(axis=1)
    torque[:, 2] += float(p.k_torque) * (s * w**2).sum(axis=1)
    np.testing.assert_allclose(thrust.sum(axis=1), wrench[:, 0], rtol=1e-12)
    scale = np.abs(wrench[:, 1:]).max()
    np.testing.assert_allclose(torque, wrench[:, 1:], rtol=1e-10, atol=1e-10 * scale)


def test_allocation_gives_up_yaw_first_then_roll_and_pitch():
    p = jq.preset("seed004").replace(rotor_speed_max=800.0)
    a = np.asarray(jq.allocation_matrix(p))
    mixer = jq.make_mixer(p)
    u_max = 800.0**2
    weight = float(p.mass * p.gravity)

    def produced(w):
        return a @ np.asarray(w) ** 2

    # 1. High thrust, a modest roll torque and far too much yaw torque: thrust and roll are
    #    exact, yaw is scaled down (same sign) until a rotor sits at its bound.
    request = np.array([1.3 * weight, 0.05, -0.02, 0.5])
    w = mixer(jnp.asarray(request[0]), jnp.asarray(request[1:]))
    got = produced(w)
    np.testing.assert_allclose(got[:3], request[:3], rtol=1e-10, atol=1e-12)
    assert 0.0 < got[3] < 0.5 * request[3]
    assert np.isclose(np.max(np.asarray(w) ** 2), u_max, rtol=1e-10) or np.isclose(
        np.min(np.asarray(w) ** 2), 0.0, atol=1e-6
    )
    # Plain clipping of pinv(A) @ wrench would have lost thrust and roll instead.
    naive = np.clip(np.linalg.pinv(a) @ request, 0.0, u_max)
    assert abs((a @ naive)[0] - request[0]) > 0.01 * request[0]

    # 2. A roll/pitch request that does not fit: thrust exact, (L, M) scaled along itself,
    #    yaw gets the little room that is left.
    request = np.array([1.3 * weight, 0.6, 0.45, 0.3])
    got = produced(mixer(jnp.asarray(request[0]), jnp.asarray(request[1:])))
    np.testing.assert_allclose(got[0], request[0], rtol=1e-10)
    scale = got[1] / request[1]
    assert 0.0 < scale < 1.0
    np.testing.assert_allclose(got[2], scale * request[2], rtol=1e-9)
    assert 0.0 <= got[3] < 0.2 * request[3]

    # 3. More thrust than the rotors have: every rotor at its maximum.
    w = mixer(jnp.asarray(10.0 * weight), jnp.zeros(3))
    np.testing.assert_allclose(w, 800.0, rtol=1e-12)
    # `allocate` is the same allocation, from the vehicle's parameters.
    np.testing.assert_allclose(jq.allocate(p, 10.0 * weight, jnp.zeros(3)), w, rtol=1e-12)


def test_allocation_respects_the_lower_speed_bound_of_a_hexacopter():
    p = jq.preset("hexacopter")  # 50 .. 1100 rad/s
    mixer = jq.make_mixer(p)
    w = mixer(jnp.asarray(0.3 * float(p.mass * p.gravity)), jnp.array([0.0, 0.0, 5.0]))
    assert float(jnp.min(w)) >= 50.0 - 1e-9 and float(jnp.max(w)) <= 1100.0 + 1e-9
    np.testing.assert_allclose(jnp.sum(p.k_thrust * w**2), 0.3 * float(p.mass * p.gravity))


# --------------------------------------------------------------------------- recovery


def _quat(roll_pitch_yaw_deg):
    """(N, 4) scalar-last quaternions of ZYX (roll, pitch, yaw) angles in degrees."""
    angles = np.atleast_2d(roll_pitch_yaw_deg)[:, ::-1]
    return jnp.asarray(Rotation.from_euler("ZYX", angles, degrees=True).as_quat())


def _tilt_and_yaw(quat):
    """Tilt of the body z axis from the vertical and ZYX yaw, degrees, of (N, 4) quaternions."""
    rot = Rotation.from_quat(np.asarray(quat))
    tilt = np.degrees(np.arccos(np.clip(rot.as_matrix()[:, 2, 2], -1.0, 1.0)))
    return tilt, rot.as_euler("ZYX", degrees=True)[:, 0]


def _disturbed(p):
    """Two disturbed hovers: 20 deg roll with rates, and -20 deg pitch, 30 deg yaw, rates."""
    omega = jnp.array([[1.0, -1.0, 0.5], [-1.0, 1.0, -0.5]])
    quat = _quat([[20.0, 0.0, 0.0], [0.0, -20.0, 30.0]])
    return _stack(jq.hover_state(p), 2).replace(quat=quat, omega=omega)


def _final_states(p, states0, policy):
    """Final states (numpy) after 3 s from each of a stack of initial states: Euler steps of
    1 ms, one vehicle at a time (one compilation per policy type and vehicle)."""
    finals = []
    for i in range(states0.pos.shape[0]):
        s0 = jax.tree.map(lambda x, i=i: x[i], states0)
        states = jq.rollout(p, s0, policy, 1e-3, steps=3000, save="all", method="euler")
        finals.append(jax.tree.map(lambda x: x[-1], states))
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *finals)


@pytest.mark.parametrize("name", RECOVERY_PRESETS)
def test_every_controller_recovers_a_disturbed_attitude_to_hover(name):
    """From 20 deg of roll (or pitch and yaw) with rates of 1 rad/s, each controller is back
    level, at rest and (but pd, which holds altitude only) at the origin within 3 s.

    These closed loops are integrated with Euler at dt = 1 ms: the property under test is the
    controller's, and one stage per step compiles about 2.5 times faster than RK4's four (the
    tracking test below uses RK4)."""
    p = jq.preset(name)
    s0 = _disturbed(p)
    for controller in CONTROLLERS:
        policy = jq.make_controller(controller, p)
        final = _final_states(p, s0, policy)
        where = f"{name} {controller}"
        assert np.all(np.isfinite(final.pos)) and np.all(np.isfinite(final.quat)), where
        tilt, yaw = _tilt_and_yaw(final.quat)
        assert tilt.max() < 0.5, (where, tilt)
        assert np.abs(yaw).max() < 1.0, (where, yaw)
        assert np.abs(final.omega).max() < 0.05, (where, final.omega)
        assert np.abs(final.pos[:, 2]).max() < 0.01, (where, final.pos)
        assert np.abs(final.vel[:, 2]).max() < 0.03, (where, final.vel)
        if controller != "pd":
            assert np.abs(final.pos).max() < 0.02, (where, final.pos)
            assert np.abs(final.vel).max() < 0.03, (where, final.vel)


# --------------------------------------------------------------------------- tracking


@pytest.mark.slow
def test_se3_tracks_a_circle_with_parameters_off_by_ten_percent():
    """SE(3) on the 2 m, 1 m high, 6 s circle (rest to rest, up to 4.6 m/s and 10.5 m/s^2):
    the nominal vehicle tracks it to 1e-7 m, and each of 63 vehicles whose mass, inertia and
    thrust coefficient are off by up to +-10 % (the 8 corners included), flown by the
    controller built for the nominal one, stays stable and within 3 cm (as documented in
    docs/trajectories-and-control.md)."""
    p = jq.preset("seed004")
    reference = jq.circle(2.0, 1.0, 6.0)
    policy = jq.make_se3(p, reference)
    n = 64
    f = jax.random.uniform(jax.random.key(0), (3, n), minval=-0.1, maxval=0.1)
    corners = np.array([[a, b, c] for a in (-0.1, 0.1) for b in (-0.1, 0.1) for c in (-0.1, 0.1)])
    f = f.at[:, 1:9].set(corners.T).at[:, 0].set(0.0)  # vehicle 0 is the nominal one
    vehicles = p.replace(
        mass=p.mass * (1.0 + f[0]),
        inertia=p.inertia[None] * (1.0 + f[1])[:, None, None],
        k_thrust=p.k_thrust * (1.0 + f[2]),
    )
    s0 = jq.hover_state(p).replace(pos=reference(0.0).pos)
    dt, every, steps = 2e-3, 10, 3500  # 7 s: the lap and 1 s of hover at its end
    states = jq.batch_rollout(vehicles, _stack(s0, n), policy, dt, steps=steps, save=every)
    t = np.arange(steps // every + 1) * dt * every
    ref = np.asarray(jax.jit(jax.vmap(lambda tt: reference(tt).pos))(jnp.asarray(t)))
    error = np.linalg.norm(np.asarray(states.pos) - ref[None], axis=-1)  # (n, T)
    assert np.all(np.asarray(jq.is_finite(states)))
    print(f"nominal max error {error[0].max():.3g} m; batch max {error[1:].max():.3g} m")
    assert error[0].max() < 2e-7
    assert error[1:].max() < 0.035
    assert error[1:, -1].max() < 0.01  # and the integral term has settled at the end


def test_integral_term_removes_the_steady_state_error_of_a_mass_mismatch():
    """The vehicle is 10 % heavier than the cascaded controller, running at a discrete 500 Hz
    (`SampleAndHold`, dt = 1 ms), believes. Without the integral term it hangs low by exactly
    0.1 g / kx; with it, the error vanishes."""
    nominal = jq.preset("seed004")
    heavy = nominal.replace(mass=1.1 * nominal.mass)
    target = jnp.array([0.0, 0.0, 1.0])
    policy = jq.make_cascaded(nominal, jq.hover(target, 6.0), rate=500.0)
    assert isinstance(policy, jq.SampleAndHold) and isinstance(policy.policy, jq.Cascaded)
    s0 = jq.hover_state(nominal).replace(pos=target)
    # The steady state does not depend on the integrator: Euler steps, which compile fast.
    states = jq.rollout(heavy, s0, policy, 1e-3, steps=6000, method="euler")

    compiled = scan_rollout_jit._cache_size()
    proportional = policy.replace(policy=policy.policy.replace(ki=jnp.zeros(3)))
    without = jq.rollout(heavy, s0, proportional, 1e-3, steps=6000, method="euler")
    assert scan_rollout_jit._cache_size() == compiled  # a new gain is a new value: no recompilation
    expected = -0.1 * float(nominal.gravity) / float(policy.policy.kx[2])
    np.testing.assert_allclose(without.pos[-1, 2] - 1.0, expected, rtol=1e-3)
    error = abs(float(states.pos[-1, 2]) - 1.0)
    assert error < 1e-4 and abs(expected) > 100 * error
    # Instant rotors: row k + 1 holds the command of step k, and it changes every 2 steps.
    w = np.asarray(states.rotor_speed)
    np.testing.assert_array_equal(w[1:-1:2], w[2::2])
    assert np.any(w[2:-1:2] != w[3::2])


def test_closed_loop_gradient_with_respect_to_a_gain_matches_finite_differences():
    """d(loss)/d(gain scale) of a 1 s closed-loop flight by `jax.grad`, against central
    differences computed by a vmapped sweep of the gains. (Euler steps: the reverse pass of
    an RK4 rollout takes long to compile.)"""
    p = jq.preset("seed004")
    s0 = jq.hover_state(p).replace(
        pos=jnp.array([0.3, -0.2, 0.1]), quat=_quat([10.0, -5.0, 20.0])[0]
    )
    policy = jq.make_pd_hover(p)

    def loss(scale):
        tuned = policy.replace(kp_z=policy.kp_z * scale, kp_att=policy.kp_att * scale)
        states = jq.rollout(p, s0, tuned, 2e-3, steps=500, save=10, method="euler")
        return jnp.mean(states.pos[:, 2] ** 2 + jnp.sum(states.quat[:, :3] ** 2, axis=-1))

    value, grad = jax.value_and_grad(loss)(jnp.asarray(1.0))
    # The finite differences as one gain sweep: the policy is a pytree, so vmap batches it.
    h = 1e-5
    swept = jax.vmap(loss)(jnp.array([1.0 + h, 1.0 - h, 1.0]))
    # Two compiled programs: the PD mixer commands a rotor to about zero speed (the square
    # root of a rounding-sized w^2), which amplifies their rounding differences.
    np.testing.assert_allclose(swept[2], value, rtol=1e-6)
    fd = float((swept[0] - swept[1]) / (2 * h))
    assert abs(float(grad)) > 1e-5
    np.testing.assert_allclose(float(grad), fd, rtol=1e-6)


# --------------------------------------------------------------------------- linearisation


def _rotvec_rate(theta, omega):
    """d theta / dt = Jr^-1(theta) omega for q = q0 (x) exp(theta): the inverse right Jacobian
    of SO(3), written out (independent of jaxquad's chart)."""
    a = np.linalg.norm(theta)
    k = np.array([[0, -theta[2], theta[1]], [theta[2], 0, -theta[0]], [-theta[1], theta[0], 0]])
    if a < 1e-8:
        c = 1.0 / 12.0
    else:
        c = 1.0 / a**2 - (1.0 + math.cos(a)) / (2.0 * a * math.sin(a))
    return (np.eye(3) + 0.5 * k + c * k @ k) @ omega


def _error_dynamics(p, trim, rotors):
    """Error-state dynamics x' = f(x, u) in numpy, from jaxquad.dynamics and scipy's rotations."""
    q0 = Rotation.from_quat(np.asarray(trim.quat))
    dynamics = jax.jit(jq.dynamics)

    def f(x, u):
        quat = (q0 * Rotation.from_rotvec(x[6:9])).as_quat()
        rotor = np.asarray(trim.rotor_speed) + (x[12:] if rotors else 0.0)
        s = jq.State(
            jnp.asarray(trim.pos + x[0:3]),
            jnp.asarray(trim.vel + x[3:6]),
            jnp.asarray(quat),
            jnp.asarray(trim.omega + x[9:12]),
            jnp.asarray(rotor),
        )
        d = dynamics(p, s, jnp.asarray(u))
        parts = [d.pos, d.vel, _rotvec_rate(x[6:9], np.asarray(s.omega)), d.omega]
        if rotors:
            parts.append(d.rotor_speed)
        return np.concatenate([np.asarray(v, np.float64) for v in parts])

    return f


@pytest.mark.parametrize("name", ["seed004", "crazyflie"])
def test_linearize_matches_central_differences(name):
    """seed004 (12 error states); crazyflie (motor lag and rotor drag: 16 error states)."""
    p = jq.preset(name)
    trim = jq.hover_state(p)
    u0 = np.asarray(trim.rotor_speed)
    a, b = jq.linearize(p, trim, trim.rotor_speed)
    rotors = p.terms.motor_lag
    n = 12 + (p.num_rotors if rotors else 0)
    assert a.shape == (n, n) and b.shape == (n, p.num_rotors)
    f = _error_dynamics(p, trim, rotors)
    h = 1e-6
    a_fd = np.stack([(f(h * e, u0) - f(-h * e, u0)) / (2 * h) for e in np.eye(n)], axis=1)
    hu = 1e-3
    b_fd = np.stack(
        [
            (f(np.zeros(n), u0 + hu * e) - f(np.zeros(n), u0 - hu * e)) / (2 * hu)
            for e in np.eye(len(u0))
        ],
        axis=1,
    )
    np.testing.assert_allclose(a, a_fd, rtol=1e-6, atol=1e-6 * np.abs(a).max())
    np.testing.assert_allclose(b, b_fd, rtol=1e-6, atol=1e-6 * np.abs(b).max())


def test_linearize_about_hover_has_the_closed_form_structure():
    p = jq.preset("seed004")
    trim = jq.hover_state(p)
    a, b = map(np.asarray, jq.linearize(p, trim, trim.rotor_speed))
    g, m, k, arm = 9.81, 0.45, 2.98e-6, 0.225
    w0 = math.sqrt(m * g / (4 * k))
    np.testing.assert_allclose(a[0:3, 3:6], np.eye(3), atol=1e-12)  # pos' = vel
    # A small pitch tilts the thrust forward (+x), a small roll to the right (-y).
    np.testing.assert_allclose(a[3:6, 6:9], [[0, g, 0], [-g, 0, 0], [0, 0, 0]], atol=1e-9)
    np.testing.assert_allclose(a[6:9, 9:12], np.eye(3), atol=1e-12)  # theta' = omega
    np.testing.assert_allclose(b[5], np.full(4, 2 * k * w0 / m), rtol=1e-9)
    # L = k l (w4^2 - w2^2): roll acceleration from rotors 4 and 2.
    np.testing.assert_allclose(b[9], [0, -1, 0, 1] * np.full(4, 2 * k * arm * w0 / 4.85e-3))


@pytest.mark.parametrize("name", ["seed004", "crazyflie"])
def test_lqr_matches_scipy_and_stabilises_the_linearisation(name):
    p = jq.preset(name)
    trim = jq.hover_state(p)
    a, b = map(np.asarray, jq.linearize(p, trim, trim.rotor_speed))
    n, m = b.shape
    q = np.diag(np.linspace(1.0, 50.0, n))
    r = np.eye(m) * 1e-4
    k = jq.lqr(a, b, q, r)
    reference = np.linalg.solve(r, b.T @ solve_continuous_are(a, b, q, r))
    np.testing.assert_allclose(k, reference, rtol=1e-7, atol=1e-9 * np.abs(reference).max())
    assert np.linalg.eigvals(a - b @ k).real.max() < 0.0
    policy = jq.make_lqr_hover(p)
    assert np.linalg.eigvals(a - b @ np.asarray(policy.gain)).real.max() < 0.0


def test_lqr_refuses_an_unstabilisable_system():
    with pytest.raises(ValueError, match="stabilis"):
        jq.lqr(np.eye(2), np.array([[1.0], [0.0]]), np.eye(2), np.eye(1))


def test_lqr_hover_brings_perturbed_vehicles_back_in_the_full_nonlinear_model():
    """Hover at (1, -2, 3) with heading 0.5 rad, from 0.5 m away, moving, tilted by 20 deg
    and spinning. (Euler, dt = 1 ms, 3 s: the rollout of the recovery test above.)"""
    p = jq.preset("seed004")
    target = jnp.array([1.0, -2.0, 3.0])
    policy = jq.make_lqr_hover(p, target, yaw=0.5)
    s0 = _stack(jq.hover_state(p), 2).replace(
        pos=target + jnp.array([[0.5, -0.4, 0.3], [-0.3, 0.0, -0.5]]),
        vel=jnp.array([[0.5, 0.0, -0.5], [0.0, 1.0, 0.0]]),
        quat=_quat([[20.0, -10.0, 0.0], [0.0, 15.0, 60.0]]),
        omega=jnp.array([[1.0, -1.0, 0.5], [0.0, 0.5, -1.0]]),
    )
    final = _final_states(p, s0, policy)
    np.testing.assert_allclose(final.pos, jnp.broadcast_to(target, (2, 3)), atol=1e-3)
    np.testing.assert_allclose(final.vel, 0.0, atol=1e-3)
    tilt, yaw = _tilt_and_yaw(final.quat)
    np.testing.assert_allclose(tilt, 0.0, atol=0.05)
    np.testing.assert_allclose(yaw, np.degrees(0.5), atol=0.05)


def test_se3_about_a_hover_equals_se3_about_the_same_rest_as_a_line():
    """SE3 drops the feed-forward of a `Hover` reference (its body rates and angular
    acceleration are exactly zero): the command equals that for a reference of another type
    resting at the same point."""
    p = jq.preset("crazyflie")
    pos = jnp.array([0.3, -0.2, 1.0])
    hover = jq.control.make_se3(p, jq.trajectory.Hover(pos=pos, duration=jnp.asarray(5.0)))
    line = hover.replace(reference=jq.trajectory.line(pos, pos, 5.0))
    rng = np.random.default_rng(3)
    n = 16
    s0 = _stack(jq.hover_state(p), n)
    s0 = s0.replace(
        pos=jnp.asarray(rng.normal(0.0, 0.3, (n, 3))),
        vel=jnp.asarray(rng.normal(0.0, 0.5, (n, 3))),
        quat=jnp.asarray(Rotation.random(n, random_state=4).as_quat()),
        omega=jnp.asarray(rng.normal(0.0, 2.0, (n, 3))),
    )
    memory = jnp.asarray(rng.normal(0.0, 0.01, (n, 3)))
    t = jnp.asarray(1.3)
    got = jax.jit(jax.vmap(hover, in_axes=(0, None, 0)))(memory, t, s0)
    want = jax.jit(jax.vmap(line, in_axes=(0, None, 0)))(memory, t, s0)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Turning(jq.trajectory.Trajectory):
    """At rest at `pos`, turning at 0.5 rad/s from the heading `heading` at t = 0."""

    pos: jax.Array
    heading: jax.Array
    duration: jax.Array

    def position(self, t):
        return self.pos + jnp.zeros_like(t)

    def yaw(self, t):
        return self.heading + 0.5 * t


def test_pd_hover_is_the_euler_angle_law_of_its_docstring():
    """The PD computes its angles and rates from R without trigonometric calls; the law of
    the docstring, written with scipy's ZYX angles and W(phi, theta), gives the same command
    for attitudes across the range (yaw errors wrapping across +-pi included)."""
    p = jq.preset("crazyflie")
    ref = _Turning(jnp.array([0.1, 0.0, 0.4]), jnp.asarray(3.0), jnp.asarray(10.0))
    policy = jq.make_pd_hover(p, ref)
    rng = np.random.default_rng(4)
    angles = np.column_stack(
        [rng.uniform(-1.2, 1.2, 8), rng.uniform(-1.2, 1.2, 8), rng.uniform(-3.1, 3.1, 8)]
    )
    rotor = rng.uniform(1500.0, 2000.0, (8, 4))
    for (roll, pitch, yaw), w in zip(angles, rotor, strict=True):
        quat = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
        omega = rng.normal(0.0, 2.0, 3)
        state = jq.State(
            pos=jnp.asarray(rng.normal(0.0, 0.3, 3)),
            vel=jnp.asarray(rng.normal(0.0, 0.5, 3)),
            quat=jnp.asarray(quat),
            omega=jnp.asarray(omega),
            rotor_speed=jnp.asarray(w),
        )
        got = policy(None, jnp.asarray(0.0), state)
        sr, cr, tp, cp = np.sin(roll), np.cos(roll), np.tan(pitch), np.cos(pitch)
        w_rate = np.array([[1, sr * tp, cr * tp], [0, cr, -sr], [0, sr / cp, cr / cp]])
        eta_dot = w_rate @ omega
        c = policy
        acc_z = float(c.kd_z) * (0.0 - float(state.vel[2])) + float(c.kp_z) * (
            0.4 - float(state.pos[2])
        )
        tilt = max(cr * cp, float(c.min_tilt_cos))
        thrust = float(p.mass) * (float(p.gravity) + acc_z) / tilt
        yaw_err = (3.0 - yaw + np.pi) % (2 * np.pi) - np.pi
        err = np.array([-roll, -pitch, yaw_err])
        err_dot = np.array([-eta_dot[0], -eta_dot[1], 0.5 - eta_dot[2]])
        torque = np.asarray(p.inertia) @ (
            np.asarray(c.kp_att) * err + np.asarray(c.kd_att) * err_dot
        )
        want = c.mixer(jnp.asarray(thrust), jnp.asarray(torque), state.rotor_speed)
        np.testing.assert_allclose(got, want, rtol=1e-9)


_TRACED = []  # one entry per Python trace of `_Counted.update`


@pytree_dataclass
class _Counted(jq.Policy):
    """Hover speed times a gain, lowered with height, with a memory counting the samples;
    counts its Python traces."""

    speed: jax.Array
    gain: jax.Array

    def init(self, state0, t0):
        return jnp.zeros((), state0.pos.dtype)

    def update(self, memory, t, state, dt):
        _TRACED.append(t)
        return memory + 1.0

    def __call__(self, memory, t, state):
        level = self.gain * self.speed * (1.0 - 0.01 * state.pos[2]) * (1.0 + 0.0 * memory)
        return jnp.broadcast_to(level, state.rotor_speed.shape[-1:])


def test_a_held_policy_is_traced_once_for_the_traces_of_a_step():
    """A rollout traces each step several times (forward, its derivative rule, the
    vehicles-last passes); the held policy's sample is one jitted function, so the inner
    policy's Python runs once or twice for all of them (seven times before), and a new
    program with the same shapes reuses that trace. Values and gradients stay those of the
    policy (central differences)."""
    params = jq.preset("crazyflie")
    speed = jnp.asarray(float(jq.hover_speed(params)))
    n, steps, dt = 4, 30, 2e-3
    s0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), jq.hover_state(params))
    s0 = s0.replace(pos=s0.pos.at[:, 2].set(jnp.linspace(0.0, 0.3, n)))

    def loss(gain):
        held = jq.sample_and_hold(_Counted(speed, gain), 250.0)
        final = jq.batch_rollout(params, s0, held, dt, steps=steps, save="final")
        return jnp.sum(final.vel[:, 2] ** 2)

    _TRACED.clear()
    value, grad = jax.jit(jax.value_and_grad(loss))(jnp.asarray(1.02))
    assert 1 <= len(_TRACED) <= 2, len(_TRACED)
    _TRACED.clear()
    again = jax.jit(jax.value_and_grad(lambda g: 2.0 * loss(g)))(jnp.asarray(1.03))
    assert not _TRACED  # the same shapes: the first trace serves
    h = 1e-6
    fd = (loss(1.02 + h) - loss(1.02 - h)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5)
    np.testing.assert_allclose(value, loss(1.02), rtol=1e-12)
    fd_again = 2.0 * (loss(1.03 + h) - loss(1.03 - h)) / (2 * h)
    np.testing.assert_allclose(again[1], fd_again, rtol=1e-5)
    assert float(grad) != 0.0 and float(again[0]) != 2.0 * float(value)


@pytest.mark.parametrize("name", ["pd", "se3_held", "lqr", "cascaded"])
def test_controllers_fly_an_euler_state_as_they_fly_its_quaternion_state(name):
    """The controllers read the attitude through R (or the quaternion of the Euler angles):
    a closed loop from an `EulerState` gives the states of the same loop from the quaternion
    `State`, to the difference of RK4 in the two state forms (float64, tilted and spinning)."""
    cf = jq.preset("crazyflie")
    policy = {
        "pd": lambda: jq.make_pd_hover(cf),
        "se3_held": lambda: jq.control.sample_and_hold(
            jq.control.make_controller("se3", cf), 500.0
        ),
        "lqr": lambda: jq.make_lqr_hover(cf),
        "cascaded": lambda: jq.control.make_controller("cascaded", cf),
    }[name]()
    n = 3
    rng = np.random.default_rng(1)
    quat = rng.normal([0, 0, 0, 6], 1.0, (n, 4))
    s0 = jax.tree.map(lambda v: jnp.broadcast_to(v, (n,) + v.shape), jq.hover_state(cf))
    s0 = s0.replace(
        quat=jnp.asarray(quat / np.linalg.norm(quat, axis=1)[:, None]),
        omega=jnp.asarray(rng.normal(0, 0.5, (n, 3))),
    )
    quat_final = jq.batch_rollout(cf, s0, policy, 2e-3, steps=300, save="final")
    euler_final = jq.batch_rollout(
        cf, jax.vmap(jq.to_euler_state)(s0), policy, 2e-3, steps=300, save="final"
    )
    assert isinstance(euler_final, jq.EulerState)
    want = jax.vmap(jq.to_euler_state)(quat_final)
    for got, ref in zip(jax.tree.leaves(euler_final), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(got, ref, atol=1e-9)
    # The single-vehicle rollout too.
    one = jq.rollout(
        cf,
        jq.to_euler_state(jax.tree.map(lambda x: x[0], s0)),
        policy,
        2e-3,
        steps=300,
        save="final",
    )
    np.testing.assert_allclose(one.euler, want.euler[0], atol=1e-9)


def test_a_policy_that_reads_the_quaternion_given_an_euler_state_says_to_convert_it():
    """A policy of the user's that reads `state.quat` gets a one-line error naming
    `to_quat_state`, from rollout and batch_rollout, before anything is compiled."""
    cf = jq.preset("crazyflie")
    s = jq.to_euler_state(jq.hover_state(cf))
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), s)
    hover = float(jq.hover_speed(cf))

    def tilt_back(t, state):
        return jnp.full(4, hover) * (1.0 + 0.1 * state.quat[0])

    with pytest.raises(ValueError, match="^rollout: the policy FunctionPolicy needs a quaternion"):
        jq.rollout(cf, s, tilt_back, 2e-3, steps=5)
    with pytest.raises(ValueError, match="EulerState \\(convert it with jaxquad.to_quat"):
        jq.batch_rollout(cf, batch, tilt_back, 2e-3, steps=5)
    final = jq.rollout(cf, jq.hover_state(cf), tilt_back, 2e-3, steps=5, save="final")
    assert isinstance(final, jq.State)
