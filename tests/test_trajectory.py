"""Trajectories and inverse dynamics by differential flatness.

The open-loop replay of what `jaxquad track` writes, against an independent simulator, is in
tests/cli/test_track.py.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import DT, DURATION, HEIGHT, RADIUS, STEPS, TIMES, WAYPOINTS

import jaxquad
from jaxquad import flatness, trajectory
from jaxquad.trajectory import polynomial


def derivative(fn, t, order: int = 1):
    """order-th derivative of fn at t (a scalar, or (N,) for a vmapped call) by autodiff."""
    return _derivative(fn, jnp.asarray(t, jnp.float64), order)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _derivative(fn, t, order):
    one = lambda tt: trajectory.derivatives(fn, tt, order)[order]  # noqa: E731
    return jax.vmap(one)(t) if t.ndim else one(t)


@pytest.fixture(scope="module")
def seed() -> jaxquad.Params:
    return jaxquad.preset("seed004", dtype=jnp.float64)


@pytest.fixture(scope="module")
def lap() -> trajectory.Circle:
    return jaxquad.circle(RADIUS, HEIGHT, DURATION)


# --------------------------------------------------------------------------- trajectories


def test_rest_to_rest_profile():
    s = jaxquad.rest_to_rest
    assert float(s(0.0)) == 0.0 and float(s(1.0)) == 1.0
    assert float(s(0.5)) == pytest.approx(0.5, abs=1e-15)
    ends = jnp.array([0.0, 1.0])
    for order in (1, 2, 3):
        np.testing.assert_allclose(derivative(s, ends, order), 0.0, atol=1e-12)
    # The snap does not vanish: 840 at both ends, from inside; zero outside (rest).
    np.testing.assert_allclose(jnp.abs(derivative(s, ends, 4)), 840.0, rtol=1e-12)
    outside = jnp.array([-0.1, 1.1])
    for order in (1, 2, 3, 4):
        np.testing.assert_array_equal(derivative(s, outside, order), 0.0)
    assert float(s(-0.3)) == 0.0 and float(s(1.7)) == 1.0
    tau = jnp.linspace(0.0, 1.0, 2001)
    snap = derivative(s, tau, 4)
    assert float(jnp.max(jnp.abs(snap))) <= 840.0 + 1e-9  # bounded, largest at the ends
    values = jax.vmap(s)(tau)
    assert bool(jnp.all(jnp.diff(values) >= 0))  # monotone


def test_circle_geometry_direction_and_rest(lap):
    t = jnp.linspace(0.0, DURATION, 601)
    flat = jax.jit(jax.vmap(lap))(t)
    pos = np.asarray(flat.pos)
    np.testing.assert_allclose(np.hypot(pos[:, 0], pos[:, 1]), RADIUS, rtol=1e-14)
    np.testing.assert_allclose(pos[:, 2], HEIGHT, rtol=0, atol=0)
    np.testing.assert_allclose(pos[0], [RADIUS, 0, HEIGHT], atol=1e-15)
    np.testing.assert_allclose(pos[-1], [RADIUS, 0, HEIGHT], atol=1e-13)
    # Counter-clockwise seen from above (z up): positive angular momentum about +z.
    lz = pos[:, 0] * np.asarray(flat.vel)[:, 1] - pos[:, 1] * np.asarray(flat.vel)[:, 0]
    assert np.all(lz[1:-1] > 0)
    # One lap: the unwrapped angle goes from 0 to 2 pi.
    angle = np.unwrap(np.arctan2(pos[:, 1], pos[:, 0]))
    assert angle[-1] == pytest.approx(2 * math.pi, rel=1e-12)
    # At rest at both ends (velocity, acceleration, jerk); snap jumps from 0 to non-zero.
    for end in (0.0, DURATION):
        f = lap(end)
        for name in ("vel", "acc", "jerk"):
            np.testing.assert_allclose(getattr(f, name), 0.0, atol=1e-12, err_msg=name)
        assert float(jnp.linalg.norm(f.snap)) > 1.0
    for outside in (-1e-9, DURATION + 1e-9):
        np.testing.assert_array_equal(lap(outside).snap, 0.0)
    np.testing.assert_array_equal(np.asarray(flat.yaw), 0.0)
    shifted = jaxquad.circle(1.0, 2.0, 4.0, center=(3.0, -1.0))
    np.testing.assert_allclose(shifted(0.0).pos, [4.0, -1.0, 2.0], atol=1e-15)
    np.testing.assert_allclose(shifted(2.0).pos, [2.0, -1.0, 2.0], atol=1e-14)


def test_derivatives_are_consistent(lap):
    """vel, acc, jerk, snap are the time derivatives of pos, acc of vel, ... (central
    differences), and yaw derivatives likewise."""
    h = 1e-4
    t = 1.7
    lo, mid, hi = lap(t - h), lap(t), lap(t + h)
    chain = ("pos", "vel", "acc", "jerk", "snap")
    for lower, upper in zip(chain[:-1], chain[1:], strict=True):
        fd = (getattr(hi, lower) - getattr(lo, lower)) / (2 * h)
        np.testing.assert_allclose(fd, getattr(mid, upper), rtol=1e-6, atol=1e-6)


def test_line_lemniscate_hover():
    seg = jaxquad.line([0.0, 1.0, 2.0], [3.0, -1.0, 2.5], 4.0)
    np.testing.assert_allclose(seg(0.0).pos, [0, 1, 2])
    np.testing.assert_allclose(seg(4.0).pos, [3, -1, 2.5])
    np.testing.assert_allclose(seg(2.0).pos, [1.5, 0.0, 2.25])
    np.testing.assert_allclose(seg(2.0).acc, 0.0, atol=1e-12)  # inflection at mid-way
    fig8 = jaxquad.lemniscate(1.5, 2.0, 8.0)
    pos = np.asarray(jax.jit(jax.vmap(fig8))(jnp.linspace(0.0, 8.0, 801)).pos)
    np.testing.assert_allclose(pos[0], [1.5, 0, 2], atol=1e-15)
    np.testing.assert_allclose(pos[-1], [1.5, 0, 2], atol=1e-12)
    assert pos[:, 0].min() == pytest.approx(-1.5, abs=1e-4)
    assert np.min(np.hypot(pos[:, 0], pos[:, 1])) < 1e-2  # crosses the centre
    np.testing.assert_allclose(pos[:, 2], 2.0)
    # Bernoulli's lemniscate: (x^2 + y^2)^2 = a^2 (x^2 - y^2).
    x, y = pos[:, 0], pos[:, 1]
    np.testing.assert_allclose((x**2 + y**2) ** 2, 1.5**2 * (x**2 - y**2), atol=1e-12)
    still = jaxquad.hover([1.0, 2.0, 3.0], 5.0)
    f = still(2.5)
    np.testing.assert_array_equal(f.pos, [1, 2, 3])
    np.testing.assert_array_equal(f.snap, 0.0)


@jax.jit
def _position_derivatives(traj, t):
    return trajectory.derivatives(traj.position, t, 7)


def test_min_snap_passes_waypoints_with_continuous_derivatives():
    traj = jaxquad.min_snap(WAYPOINTS, TIMES)
    assert float(traj.duration) == 5.0
    for point, t in zip(WAYPOINTS, TIMES, strict=True):
        np.testing.assert_allclose(traj(t).pos, point, atol=1e-12)
    np.testing.assert_allclose(traj.waypoints, WAYPOINTS, atol=1e-12)
    for end in (TIMES[0], TIMES[-1]):
        f = traj(end)
        for name in ("vel", "acc", "jerk"):
            np.testing.assert_allclose(getattr(f, name), 0.0, atol=1e-10, err_msg=name)
    # Derivatives 1..6 agree on both sides of every interior waypoint; the 7th jumps.
    eps = 1e-9
    for knot in TIMES[1:-1]:
        left = _position_derivatives(traj, jnp.asarray(knot - eps))
        right = _position_derivatives(traj, jnp.asarray(knot + eps))
        for order in range(1, 7):
            scale = 1.0 + float(jnp.max(jnp.abs(left[order])))
            np.testing.assert_allclose(left[order], right[order], atol=1e-5 * scale)
        assert float(jnp.max(jnp.abs(left[7] - right[7]))) > 1e-3
    # Before the first and after the last waypoint: rest there.
    np.testing.assert_allclose(traj(-1.0).pos, WAYPOINTS[0])
    np.testing.assert_allclose(traj(7.0).pos, WAYPOINTS[-1], atol=1e-12)
    np.testing.assert_array_equal(traj(7.0).vel, 0.0)


def _snap_cost_matrix(h: float) -> np.ndarray:
    """Integral over a segment of length h of |d^4 p/dt^4|^2 for p = sum c_k (t/h)^k."""
    q = np.zeros((8, 8))
    for k in range(4, 8):
        for m in range(4, 8):
            ck = math.factorial(k) / math.factorial(k - 4)
            cm = math.factorial(m) / math.factorial(m - 4)
            q[k, m] = ck * cm / (k + m - 7) / h**7
    return q


def test_min_snap_is_the_minimum_of_the_snap_qp():
    """The min-snap linear system equals the KKT solution of the QP that minimises the
    integral of |snap|^2 with only the waypoints, rest at the ends and C^3 continuity fixed;
    perturbing within the constraints raises the cost."""
    traj = jaxquad.min_snap(WAYPOINTS, TIMES)
    h = np.diff(TIMES)
    m = h.size
    cost = np.zeros((8 * m, 8 * m))
    for i in range(m):
        cost[8 * i : 8 * i + 8, 8 * i : 8 * i + 8] = _snap_cost_matrix(h[i])
    rows = []
    full = polynomial.min_snap_system(TIMES)
    # Positions and end rest conditions are the first 2m + 6 rows; continuity up to jerk only.
    rows = list(full[: 2 * m + 6])
    for i in range(1, m):
        block = full[2 * m + 6 + 6 * (i - 1) : 2 * m + 6 + 6 * i]
        rows.extend(block[:3])
    a = np.asarray(rows)
    coeffs = np.asarray(traj.coeffs)
    for axis in range(3):
        b = a @ coeffs[:, :, axis].reshape(-1)
        kkt = np.block([[2 * cost, a.T], [a, np.zeros((a.shape[0], a.shape[0]))]])
        sol = np.linalg.solve(kkt, np.concatenate([np.zeros(8 * m), b]))[: 8 * m]
        np.testing.assert_allclose(sol, coeffs[:, :, axis].reshape(-1), rtol=1e-7, atol=1e-7)
        # A feasible perturbation (in the null space of the constraints) costs more.
        null = np.linalg.svd(a)[2][a.shape[0] :]
        best = sol @ cost @ sol
        rng = np.random.default_rng(axis)
        for _ in range(5):
            trial = sol + 1e-2 * rng.standard_normal(null.shape[0]) @ null
            assert trial @ cost @ trial > best


def test_min_snap_through_two_points_is_the_line():
    a, b = [0.0, 0.0, 1.0], [2.0, -1.0, 3.0]
    ms, seg = jaxquad.min_snap([a, b], [0.0, 3.0]), jaxquad.line(a, b, 3.0)
    for t in (0.0, 0.4, 1.5, 2.9, 3.0):
        for name in ("pos", "vel", "acc", "jerk", "snap"):
            np.testing.assert_allclose(
                getattr(ms(t), name), getattr(seg(t), name), atol=1e-10, err_msg=name
            )


def test_bad_trajectory_arguments():
    with pytest.raises(ValueError, match="radius"):
        jaxquad.circle(-1.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="times must increase"):
        jaxquad.min_snap(WAYPOINTS, [0.0, 2.0, 1.0, 3.0])
    with pytest.raises(ValueError, match="waypoints"):
        jaxquad.min_snap([[0.0, 0.0]], [0.0])


# --------------------------------------------------------------------------- inverse dynamics

inverse_at = jax.jit(flatness.inverse_dynamics)


@pytest.mark.parametrize("name", ["seed004"])
def test_inverse_dynamics_at_hover_is_hover_speed(name):
    params = jaxquad.preset(name, dtype=jnp.float64)
    inv = inverse_at(params, jaxquad.hover([1.0, -2.0, 3.0], 1.0)(0.5))
    np.testing.assert_allclose(inv.rotor_speed, jaxquad.hover_speed(params), rtol=1e-12)
    assert float(inv.thrust) == pytest.approx(float(params.mass * params.gravity), rel=1e-14)
    np.testing.assert_allclose(inv.quat, [0, 0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(inv.omega, 0.0, atol=1e-15)
    np.testing.assert_allclose(inv.torque, 0.0, atol=1e-15)
    assert not bool(inv.clipped) and not bool(inv.saturated)


@dataclasses.dataclass(frozen=True)
class _YawingCircle(trajectory.Circle):
    """The circle with a heading that turns (yaw(t) = amplitude sin(t)), to exercise the yaw
    terms. The amplitude is a field of its own: JAX compares dataclass pytree structures by
    their fields, not their class, so with Circle's fields alone a jit cache could take this
    trajectory for a Circle (it did, when the two structures' hashes collided)."""

    amplitude: jax.Array

    def yaw(self, t):
        return self.amplitude * jnp.sin(t)


jax.tree_util.register_dataclass(
    _YawingCircle,
    data_fields=["radius", "height", "center", "duration", "amplitude"],
    meta_fields=[],
)


def _yawing(radius: float = RADIUS, duration: float = DURATION) -> _YawingCircle:
    c = jaxquad.circle(radius, HEIGHT, duration)
    return _YawingCircle(c.radius, c.height, c.center, c.duration, jnp.asarray(0.7))


@jax.jit
def _rates_three_ways(traj, params, t):
    """(flat, inverse dynamics, dR/dt, d(omega)/dt) at times t (N,), the derivatives taken
    along the trajectory by autodiff."""

    def one(tt):
        def inv(s):
            return flatness.inverse_dynamics(params, traj(s))

        d_rot, d_omega = jax.jacfwd(lambda s: (inv(s).rotation, inv(s).omega))(tt)
        return traj(tt), inv(tt), d_rot, d_omega

    return jax.vmap(one)(t)


def test_body_rates_match_closed_form_and_autodiff_of_rotation(seed):
    """omega three ways: jaxquad (autodiff of R along the flat outputs' Taylor series), the
    closed form from the jerk (Mellinger & Kumar; r from the ZYX heading constraint
    x_B . y_C = 0),
    and hat(omega) = R^T dR/dt with R(t) differentiated along the trajectory. omega_dot is
    d(omega)/dt along the trajectory; the torque is J omega_dot + omega x J omega and the
    allocation reproduces thrust and torque."""
    times = jnp.array([0.0, 1.1, 2.9, 4.4, 5.99])
    flats, invs, d_rots, d_omegas = _rates_three_ways(_yawing(), seed, times)
    mass, g = float(seed.mass), float(seed.gravity)
    inertia = np.asarray(seed.inertia)
    alloc = np.asarray(jaxquad.allocation_matrix(seed))
    for k in range(times.size):
        flat = jax.tree.map(lambda x, k=k: np.asarray(x[k]), flats)
        inv = jax.tree.map(lambda x, k=k: np.asarray(x[k]), invs)
        rot = inv.rotation
        x_b, y_b, z_b = rot[:, 0], rot[:, 1], rot[:, 2]
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(inv.thrust * z_b, mass * (flat.acc + [0, 0, g]), rtol=1e-13)
        yaw = float(flat.yaw)
        x_c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        y_c = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        assert abs(x_b @ y_c) < 1e-14  # x_B in the vertical plane of the heading
        np.testing.assert_allclose(np.arctan2(rot[1, 0], rot[0, 0]), yaw, atol=1e-12)  # ZYX yaw
        h = mass / inv.thrust * (flat.jerk - (z_b @ flat.jerk) * z_b)
        p, q = -h @ y_b, h @ x_b
        r = (q * (z_b @ y_c) + flat.yaw_rate * (x_b @ x_c)) / (y_b @ y_c)
        np.testing.assert_allclose(inv.omega, [p, q, r], rtol=1e-10, atol=1e-12)
        hat = rot.T @ np.asarray(d_rots[k])
        np.testing.assert_allclose(hat, -hat.T, atol=1e-12)
        np.testing.assert_allclose(inv.omega, [hat[2, 1], hat[0, 2], hat[1, 0]], atol=1e-12)
        omega_dot = np.asarray(d_omegas[k])
        np.testing.assert_allclose(inv.omega_dot, omega_dot, rtol=1e-9, atol=1e-10)
        w = inv.omega
        torque = inertia @ omega_dot + np.cross(w, inertia @ w)
        np.testing.assert_allclose(inv.torque, torque, rtol=1e-9, atol=1e-12)
        wrench = alloc @ inv.rotor_speed**2
        np.testing.assert_allclose(wrench, np.concatenate([[inv.thrust], inv.torque]), atol=1e-12)
    assert float(jnp.max(jnp.abs(flats.yaw_rate))) > 0.1  # the yaw terms are exercised


@pytest.fixture(scope="module")
def loaded():
    """The hexacopter (six rotors: pseudo-inverse allocation; motor lag; saturation) with
    anisotropic body drag and rotor inertia (gyroscopic torque) added, on a yawing circle,
    sampled for open-loop flight."""
    params = jaxquad.preset("hexacopter", dtype=jnp.float64).replace(
        drag=jnp.array([0.1, 0.3, 0.2]), rotor_inertia=1e-4
    )
    terms = params.terms
    assert terms.drag and terms.gyroscopic and terms.motor_lag and terms.saturation
    traj = _yawing(1.0, 8.0)
    dt = 2e-3
    table = jaxquad.feedforward_table(params, traj, dt, 4001)
    assert not bool(jnp.any(table.inverse.clipped | table.inverse.saturated))
    return params, traj, dt, table


def test_inverse_dynamics_inverts_the_dynamics(loaded):
    """jaxquad.dynamics at the reference states, with the rotors at the inverse-dynamics
    speeds, returns the reference's acceleration and angular acceleration: drag, gyroscopic
    torque and the six-rotor allocation are compensated exactly."""
    params, traj, dt, table = loaded
    states = table.states()
    deriv = jax.jit(jax.vmap(jaxquad.dynamics, in_axes=(None, 0, 0)))(
        params, states, states.rotor_speed
    )
    np.testing.assert_allclose(deriv.vel, table.flat.acc, atol=1e-11)
    np.testing.assert_allclose(deriv.omega, table.inverse.omega_dot, atol=1e-10)
    np.testing.assert_array_equal(deriv.rotor_speed, 0.0)
    assert float(jnp.max(jnp.linalg.norm(table.flat.vel, axis=-1))) > 1.0  # drag matters
    assert float(jnp.max(jnp.abs(table.flat.yaw_rate))) > 0.5


def test_motor_lag_commands_lead_the_rotor_speeds(loaded):
    """With motor lag the continuous feed-forward is w + motor_tau dw/dt (checked against a
    central difference of w); the zero-order-hold commands are the lag's exact
    discretisation, so replayed open loop the rotors reach w at every step end and the
    vehicle stays close to the path."""
    params, traj, dt, table = loaded
    w = np.asarray(table.inverse.rotor_speed)
    k = np.array([700, 1500, 2600])
    command = jax.jit(jax.vmap(flatness.rotor_command, in_axes=(None, None, 0)))(
        params, traj, jnp.asarray(k * dt)
    )
    lead = w[k] + float(params.motor_tau) * (w[k + 1] - w[k - 1]) / (2 * dt)
    np.testing.assert_allclose(command, lead, rtol=1e-6)
    assert np.max(np.abs(command - w[k])) > 1.0
    ref = table.states()
    zoh = jaxquad.rollout(params, jax.tree.map(lambda x: x[0], ref), table.commands[:-1], dt)
    np.testing.assert_allclose(zoh.rotor_speed, ref.rotor_speed, rtol=1e-8)
    assert float(jnp.max(jnp.linalg.norm(zoh.pos - ref.pos, axis=-1))) < 2e-3


def test_torques_jump_at_start_and_end(seed, lap):
    """The snap of the rest-to-rest profile jumps, so the torque does: zero at t = 0- and
    T+ (at rest), non-zero at 0+ and T- (here J_xx * (-snap_y / g) about x)."""
    eps = 1e-9
    before, start = inverse_at(seed, lap(-eps)), inverse_at(seed, lap(0.0))
    end, after = inverse_at(seed, lap(DURATION)), inverse_at(seed, lap(DURATION + eps))
    np.testing.assert_array_equal(before.torque, 0.0)
    np.testing.assert_array_equal(after.torque, 0.0)
    snap_y = 2 * math.pi * RADIUS * 840 / DURATION**4
    expected = -float(seed.inertia[0, 0]) * snap_y / float(seed.gravity)
    assert float(start.torque[0]) == pytest.approx(expected, rel=1e-10)
    assert float(end.torque[0]) == pytest.approx(-expected, rel=1e-8)
    assert abs(expected) > 4e-3  # N m: about 1 % of the hover thrust times the arm
    # The rotor speeds jump with it; the body rates do not.
    assert float(jnp.max(jnp.abs(start.rotor_speed - before.rotor_speed))) > 1.0
    np.testing.assert_allclose(start.omega, before.omega, atol=1e-12)
    # And the reference state is continuous: inverse dynamics of the rest state is hover.
    np.testing.assert_allclose(before.rotor_speed, jaxquad.hover_speed(seed), rtol=1e-12)


def test_infeasible_trajectory_is_clipped_and_flagged(seed):
    """A 1 m circle in 1 s asks for negative rotor thrust: clipped to 0 and flagged."""
    inv = jaxquad.feedforward_table(seed, jaxquad.circle(1, 1, 1), 0.01, 101).inverse
    assert bool(jnp.any(inv.clipped))
    clipped = np.asarray(inv.rotor_speed_sq) < 0
    np.testing.assert_array_equal(np.asarray(inv.rotor_speed)[clipped], 0.0)


# --------------------------------------------------------------------------- forward replay


def test_policy_replay_reproduces_the_path(seed, lap):
    """The inverse-dynamics rotor speeds as a policy w(t), evaluated at every RK4 stage,
    reproduce the circle: the inverse dynamics inverts jaxquad.dynamics."""
    table = jaxquad.feedforward_table(seed, lap, DT, STEPS + 1)
    ref = table.states()
    state0 = jax.tree.map(lambda x: x[0], ref)
    states = jaxquad.rollout(seed, state0, jaxquad.FeedforwardPolicy(seed, lap), DT, steps=STEPS)
    assert float(jnp.max(jnp.abs(states.pos - ref.pos))) < 1e-8
    assert float(jnp.max(jnp.abs(states.quat - ref.quat))) < 1e-9
    assert float(jnp.max(jnp.abs(states.omega - ref.omega))) < 1e-7


# --------------------------------------------------------------------------- replaying the ZOH CSV
def test_zoh_sampled_at_step_start_is_worse(seed, lap):
    """Holding the reference rotor speed of each step's start, w(t_k), delays the inputs by
    dt/2: the open-loop replay then leaves the circle by more than 1 cm."""
    table = jaxquad.feedforward_table(seed, lap, DT, STEPS + 1)
    ref = table.states()
    state0 = jax.tree.map(lambda x: x[0], ref)
    pos = jaxquad.rollout(seed, state0, ref.rotor_speed[:-1], DT).pos
    assert float(jnp.max(jnp.linalg.norm(pos - ref.pos, axis=-1))) > 0.01
