"""Momentum-theory sizing, and the brushless motor and battery (the `jaxquad size` command:
tests/cli/test_size.py)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import EXAMPLE, G, hand

import jaxquad
from jaxquad.errors import UserError
from jaxquad.extras.motor import (
    RPM_PER_VOLT,
    battery_energy,
    electrical_energy,
    endurance,
    hover_electrical_power,
    make_battery,
    make_motor,
    motor_current,
    motor_efficiency,
    motor_electrical_power,
    motor_voltage,
    rotor_electrical_power,
)
from jaxquad.extras.sizing import (
    disk_area,
    figure_of_merit,
    hover_induced_velocity,
    hover_speed_fraction,
    hover_throttle,
    ideal_power,
    max_climb_rate,
    max_forward_speed,
    max_forward_tilt,
    size_multirotor,
)

# --------------------------------------------------------------------------- formulas


@pytest.mark.parametrize(
    "case",
    [
        EXAMPLE,
        dict(mass=0.45, num_rotors=4, rotor_radius=0.127, thrust_ratio=2.5, top_area=0.03),
        dict(mass=25.0, num_rotors=8, rotor_radius=0.38, thrust_ratio=1.6, top_area=0.9),
        dict(mass=0.03, num_rotors=4, rotor_radius=0.023, thrust_ratio=1.9, top_area=0.008),
    ],
)
def test_size_multirotor_matches_the_formulas(case):
    sizing = size_multirotor(**case)
    for key, value in hand(**case).items():
        assert float(getattr(sizing, key)) == pytest.approx(value, rel=1e-12), key
    assert float(sizing.hover_power) == pytest.approx(float(sizing.hover_power_ideal), rel=1e-15)


def test_example_numbers():
    s = size_multirotor(**EXAMPLE)
    assert float(s.hover_induced_velocity) == pytest.approx(5.206350, rel=1e-6)
    assert float(s.hover_power_ideal) == pytest.approx(61.28915, rel=1e-6)
    assert float(s.max_climb_rate) == pytest.approx(17.37372, rel=1e-6)
    assert float(s.max_forward_speed) == pytest.approx(22.86510, rel=1e-6)
    assert float(s.hover_throttle) == 0.5


def test_rho_cd_gravity_and_figure_of_merit_options():
    s = size_multirotor(**EXAMPLE, rho=1.0, cd=0.9, gravity=9.8, figure_of_merit=0.65)
    ref = hand(**EXAMPLE, rho=1.0, cd=0.9, g=9.8)
    for key in ("hover_induced_velocity", "hover_power_ideal", "max_climb_rate"):
        assert float(getattr(s, key)) == pytest.approx(ref[key], rel=1e-12)
    assert float(s.hover_power) == pytest.approx(ref["hover_power_ideal"] / 0.65, rel=1e-12)


def test_momentum_theory_at_hover():
    """Thrust = mass flow through the disk times the far-wake velocity 2 v_h, and the ideal
    power is the kinetic energy flux into the wake, for the hover thrust of a preset."""
    params = jaxquad.preset("seed004", dtype=jnp.float64)
    w = jaxquad.hover_speed(params)
    thrust = params.k_thrust * w**2  # per rotor
    assert float(thrust) == pytest.approx(0.45 * 9.81 / 4, rel=1e-12)
    rho, area = 1.2, float(disk_area(0.127))
    v_h = hover_induced_velocity(thrust, area, rho)
    mass_flow = rho * area * v_h
    assert float(mass_flow * 2 * v_h) == pytest.approx(float(thrust), rel=1e-12)
    assert float(ideal_power(thrust, area, rho)) == pytest.approx(
        float(0.5 * mass_flow * (2 * v_h) ** 2), rel=1e-12
    )
    sizing = size_multirotor(0.45, 4, 0.127, 2.0, 0.05)
    assert float(sizing.hover_induced_velocity) == pytest.approx(float(v_h), rel=1e-12)
    fm = figure_of_merit(thrust, area, 2.0 * ideal_power(thrust, area, rho), rho)
    assert float(fm) == pytest.approx(0.5, rel=1e-14)


def test_climb_and_forward_force_balance():
    m, tr, a_top, rho, cd = 1.2, 2.3, 0.05, 1.2, 1.3
    weight = m * G

    def drag(v):
        return 0.5 * rho * cd * a_top * v * v

    v_c = float(max_climb_rate(m, tr, a_top, rho, cd, G))
    assert tr * weight == pytest.approx(weight + drag(v_c), rel=1e-12)
    v_f = float(max_forward_speed(m, tr, a_top, rho, cd, G))
    tilt = float(max_forward_tilt(tr))
    assert tr * weight * math.cos(tilt) == pytest.approx(weight, rel=1e-12)
    assert tr * weight * math.sin(tilt) == pytest.approx(drag(v_f), rel=1e-12)
    assert float(hover_throttle(tr)) == pytest.approx(1 / tr, rel=1e-15)
    assert float(hover_speed_fraction(tr)) ** 2 == pytest.approx(1 / tr, rel=1e-14)


def test_broadcasting_and_vmap():
    ratios = jnp.linspace(1.2, 3.0, 7)
    s = size_multirotor(1.2, 4, 0.12, ratios, 0.05)
    assert s.max_climb_rate.shape == (7,)
    one = jax.vmap(lambda tr: size_multirotor(1.2, 4, 0.12, tr, 0.05).max_forward_speed)(ratios)
    np.testing.assert_allclose(one, s.max_forward_speed, rtol=1e-15)
    assert np.all(np.diff(np.asarray(s.max_climb_rate)) > 0)


def test_gradients_match_finite_differences():
    def figures(x):
        s = size_multirotor(x[0], 4, x[1], x[2], x[3], rho=x[4], cd=x[5])
        return jnp.stack(
            [s.hover_induced_velocity, s.hover_power_ideal, s.max_climb_rate, s.max_forward_speed]
        )

    figures = jax.jit(figures)
    x0 = jnp.array([1.2, 0.12, 2.0, 0.05, 1.2, 1.3])
    jac = jax.jit(jax.jacfwd(figures))(x0)
    for i in range(len(x0)):
        h = 1e-6 * float(x0[i])
        e = jnp.zeros(len(x0)).at[i].set(h)
        fd = (figures(x0 + e) - figures(x0 - e)) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-7, atol=1e-9)
    # closed form: d v_h / d R = -v_h / R
    g = jax.grad(lambda r: size_multirotor(1.2, 4, r, 2.0, 0.05).hover_induced_velocity)(0.12)
    assert float(g) == pytest.approx(-hand(**EXAMPLE)["hover_induced_velocity"] / 0.12, rel=1e-12)


def test_num_rotors_must_be_a_positive_integer():
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="num_rotors"):
            size_multirotor(1.0, bad, 0.1, 2.0, 0.05)


# --------------------------------------------------------------------------- motor, battery


def test_motor_equations_by_hand():
    motor = make_motor(kv_rpm_per_volt=920.0, resistance=0.12, no_load_current=0.5)
    kv = 920.0 * 2 * math.pi / 60
    assert float(motor.kv) == pytest.approx(kv, rel=1e-15)
    assert float(motor.kt) == pytest.approx(1 / kv, rel=1e-15)
    assert RPM_PER_VOLT == pytest.approx(2 * math.pi / 60)
    torque, speed = 0.05, 700.0
    current = torque * kv + 0.5
    voltage = speed / kv + current * 0.12
    assert float(motor_current(motor, torque)) == pytest.approx(current, rel=1e-14)
    assert float(motor_voltage(motor, speed, current)) == pytest.approx(voltage, rel=1e-14)
    power = float(motor_electrical_power(motor, torque, speed))
    assert power == pytest.approx(voltage * current, rel=1e-14)
    # losses: copper I^2 R and no-load I_0 U_back; the rest reaches the shaft
    shaft = torque * speed
    losses = current**2 * 0.12 + 0.5 * speed / kv
    assert power == pytest.approx(shaft + losses, rel=1e-12)
    assert float(motor_efficiency(motor, torque, speed)) == pytest.approx(shaft / power)


def test_battery_and_endurance():
    pack = make_battery(capacity_ah=2.2, voltage=11.1)
    assert float(battery_energy(pack)) == pytest.approx(2.2 * 3600 * 11.1, rel=1e-15)
    assert float(endurance(pack, 120.0)) == pytest.approx(2.2 * 3600 * 11.1 / 120.0, rel=1e-15)


def test_rotor_power_at_hover_by_hand():
    params = jaxquad.preset("seed004", dtype=jnp.float64)
    motor = make_motor(kv_rpm_per_volt=920.0, resistance=0.12, no_load_current=0.5)
    w = math.sqrt(0.45 * 9.81 / (4 * 2.98e-6))
    q = 1.14e-7 * w**2
    kv = 920.0 * 2 * math.pi / 60
    current = q * kv + 0.5
    per_rotor = (w / kv + current * 0.12) * current
    assert float(hover_electrical_power(params, motor)) == pytest.approx(4 * per_rotor, rel=1e-12)
    speeds = jnp.array([[600.0, 610.0, 620.0, 630.0], [0.0, 0.0, 0.0, 0.0]])
    power = rotor_electrical_power(params, motor, speeds)
    assert power.shape == (2,)
    assert float(power[1]) == pytest.approx(4 * 0.5**2 * 0.12, rel=1e-12)  # idle: I_0^2 R


def test_electrical_energy_over_a_rollout():
    params = jaxquad.preset("seed004", dtype=jnp.float64)
    motor = make_motor(kv_rpm_per_volt=920.0, resistance=0.12, no_load_current=0.5)
    state0 = jaxquad.hover_state(params)
    steps, dt = 500, 2e-3
    commands = jnp.broadcast_to(state0.rotor_speed, (steps, 4))
    states = jaxquad.rollout(params, state0, commands, dt)
    energy = electrical_energy(params, motor, states, dt)
    hover = hover_electrical_power(params, motor)
    assert float(energy) == pytest.approx(float(hover) * steps * dt, rel=1e-12)
    # the trapezoid rule against numpy on a varying profile, with a batch axis
    t = np.linspace(0.0, 1.0, 101)
    speeds = 500.0 + 100.0 * np.sin(3 * t)[:, None] * np.ones(4)
    batch = np.stack([speeds, 0.9 * speeds])  # (2, T+1, R)
    got = jax.jit(electrical_energy)(params, motor, jnp.asarray(batch), t[1] - t[0])
    for i in range(2):
        power = np.asarray(jax.jit(rotor_electrical_power)(params, motor, jnp.asarray(batch[i])))
        assert float(got[i]) == pytest.approx(np.trapezoid(power, t), rel=1e-12)
    # sweeps compare endurance: a heavier vehicle hovers for less time
    pack = make_battery(capacity_ah=2.2, voltage=11.1)
    heavy = params.replace(mass=0.6)
    assert float(endurance(pack, hover_electrical_power(heavy, motor))) < float(
        endurance(pack, hover)
    )


def test_motor_gradient_matches_finite_differences():
    params = jaxquad.preset("seed004", dtype=jnp.float64)
    motor = make_motor(kv_rpm_per_volt=920.0, resistance=0.12, no_load_current=0.5)

    def power(kv, res):
        return hover_electrical_power(params, motor.replace(kv=kv, resistance=res))

    g = jax.grad(power, argnums=(0, 1))(motor.kv, motor.resistance)
    for i, x0 in enumerate((float(motor.kv), 0.12)):
        h = 1e-6 * x0
        lo, hi = [float(motor.kv), 0.12], [float(motor.kv), 0.12]
        lo[i] -= h
        hi[i] += h
        fd = (power(*hi) - power(*lo)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-7)


def test_make_motor_and_battery_refuse_bad_values():
    with pytest.raises(UserError, match="kv_rpm_per_volt"):
        make_motor(kv_rpm_per_volt=0.0, resistance=0.1)
    with pytest.raises(UserError, match="resistance"):
        make_motor(kv_rpm_per_volt=900.0, resistance=-0.1)
    with pytest.raises(UserError, match="no_load_current"):
        make_motor(kv_rpm_per_volt=900.0, resistance=0.1, no_load_current=float("nan"))
    with pytest.raises(UserError, match="capacity_ah"):
        make_battery(capacity_ah=-1.0, voltage=11.1)
    with pytest.raises(UserError, match="voltage"):
        make_battery(capacity_ah=1.0, voltage="high")
