r"""Multirotor sizing from momentum theory and a flat-plate drag model.

Hover (momentum theory, one rotor of disk area ``A = pi R^2`` carrying thrust ``T``)::

    v_h   = sqrt(T / (2 rho A))              induced velocity at the disk, m/s
    P_id  = T v_h = T^(3/2) / sqrt(2 rho A)  ideal induced power, W
    FM    = P_id / P                         figure of merit (P: actual rotor power)

At hover each of the ``N`` rotors carries ``T = m g / N``; the vehicle's ideal hover power is
``N P_id`` and its actual hover power ``N P_id / FM``.

Limits from the thrust-to-weight ratio ``TR = T_max / (m g)`` (all rotors at full thrust) and a
flat-plate drag ``D = 1/2 rho C_d A_top V^2`` on the vehicle's top (plan-view) area::

    v_c = sqrt(2 (TR - 1) m g / (rho C_d A_top))         maximum climb rate
    v_f = sqrt(2 m g sqrt(TR^2 - 1) / (rho C_d A_top))   maximum level forward speed

(in a vertical climb the spare thrust ``(TR - 1) m g`` balances the drag; in level flight the
full thrust, tilted by ``acos(1 / TR)``, carries the weight and its horizontal part
``m g sqrt(TR^2 - 1)`` balances the drag). Defaults: rho = 1.2 kg/m^3, C_d = 1.3,
g = 9.81 m/s^2.

Hover throttle is the fraction of the maximum thrust needed to hover, ``1 / TR``. With thrust
proportional to rotor speed squared, the matching fraction of the maximum rotor speed is
``1 / sqrt(TR)``; both are given.

Every function takes scalars or arrays (they broadcast) and is differentiable with `jax.grad`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxquad._pytree import pytree_dataclass

__all__ = [
    "RHO",
    "DRAG_COEFFICIENT",
    "GRAVITY",
    "Sizing",
    "disk_area",
    "hover_induced_velocity",
    "ideal_power",
    "figure_of_merit",
    "max_climb_rate",
    "max_forward_speed",
    "max_forward_tilt",
    "hover_throttle",
    "hover_speed_fraction",
    "size_multirotor",
]

Array = jax.Array

RHO = 1.2  #: air density, kg/m^3
DRAG_COEFFICIENT = 1.3  #: flat-plate drag coefficient of the vehicle's top area
GRAVITY = 9.81  #: m/s^2


def disk_area(rotor_radius: Array | float) -> Array:
    """Rotor disk area pi R^2, m^2, from the radius R, m."""
    rotor_radius = jnp.asarray(rotor_radius)
    return jnp.pi * rotor_radius * rotor_radius


def hover_induced_velocity(
    thrust: Array | float, area: Array | float, rho: Array | float = RHO
) -> Array:
    """Induced velocity v_h = sqrt(T / (2 rho A)) of one rotor, m/s.

    Args:
      thrust: T, that rotor's thrust, N.
      area: A, its disk area, m^2.
      rho: air density, kg/m^3.
    """
    return jnp.sqrt(jnp.asarray(thrust) / (2.0 * rho * jnp.asarray(area)))


def ideal_power(thrust: Array | float, area: Array | float, rho: Array | float = RHO) -> Array:
    """Ideal induced power T v_h = T^(3/2) / sqrt(2 rho A) of one rotor, W."""
    return jnp.asarray(thrust) * hover_induced_velocity(thrust, area, rho)


def figure_of_merit(
    thrust: Array | float, area: Array | float, power: Array | float, rho: Array | float = RHO
) -> Array:
    """Figure of merit FM = T v_h / P of one rotor that needs power P (W) for thrust T (N)."""
    return ideal_power(thrust, area, rho) / jnp.asarray(power)


def max_climb_rate(
    mass: Array | float,
    thrust_ratio: Array | float,
    top_area: Array | float,
    rho: Array | float = RHO,
    cd: Array | float = DRAG_COEFFICIENT,
    gravity: Array | float = GRAVITY,
) -> Array:
    """v_c = sqrt(2 (TR - 1) m g / (rho C_d A_top)), m/s.

    Args:
      mass: m, kg.
      thrust_ratio: TR, maximum thrust over weight (> 1).
      top_area: A_top, the vehicle's top (plan-view) area, m^2.
      rho: air density, kg/m^3.
      cd: drag coefficient of the top area.
      gravity: g, m/s^2.
    """
    weight = jnp.asarray(mass) * gravity
    return jnp.sqrt(2.0 * (jnp.asarray(thrust_ratio) - 1.0) * weight / (rho * cd * top_area))


def max_forward_speed(
    mass: Array | float,
    thrust_ratio: Array | float,
    top_area: Array | float,
    rho: Array | float = RHO,
    cd: Array | float = DRAG_COEFFICIENT,
    gravity: Array | float = GRAVITY,
) -> Array:
    """v_f = sqrt(2 m g sqrt(TR^2 - 1) / (rho C_d A_top)), m/s (arguments as `max_climb_rate`)."""
    weight = jnp.asarray(mass) * gravity
    tr = jnp.asarray(thrust_ratio)
    return jnp.sqrt(2.0 * weight * jnp.sqrt(tr * tr - 1.0) / (rho * cd * top_area))


def max_forward_tilt(thrust_ratio: Array | float) -> Array:
    """Tilt acos(1 / TR) of the thrust from vertical at the maximum forward speed, rad."""
    return jnp.arccos(1.0 / jnp.asarray(thrust_ratio))


def hover_throttle(thrust_ratio: Array | float) -> Array:
    """Fraction of the maximum thrust needed to hover, 1 / TR."""
    return 1.0 / jnp.asarray(thrust_ratio)


def hover_speed_fraction(thrust_ratio: Array | float) -> Array:
    """Fraction of the maximum rotor speed at hover, 1 / sqrt(TR) (thrust ~ speed^2)."""
    return 1.0 / jnp.sqrt(jnp.asarray(thrust_ratio))


@pytree_dataclass
class Sizing:
    """Momentum-theory figures of one multirotor (SI; leaves broadcast like the inputs).

    Attributes:
      hover_thrust_per_rotor: m g / N, N.
      disk_area: pi R^2 of one rotor, m^2.
      hover_induced_velocity: v_h of each rotor at hover, m/s.
      hover_power_ideal_per_rotor: T v_h, W.
      hover_power_ideal: the vehicle's ideal hover power, N T v_h, W.
      hover_power: the vehicle's hover power at the given figure of merit, W.
      hover_throttle: 1 / TR, fraction of the maximum thrust.
      hover_speed_fraction: 1 / sqrt(TR), fraction of the maximum rotor speed.
      max_climb_rate: v_c, m/s.
      max_forward_speed: v_f, m/s.
      max_forward_tilt: acos(1 / TR) at v_f, rad.
    """

    hover_thrust_per_rotor: Array
    disk_area: Array
    hover_induced_velocity: Array
    hover_power_ideal_per_rotor: Array
    hover_power_ideal: Array
    hover_power: Array
    hover_throttle: Array
    hover_speed_fraction: Array
    max_climb_rate: Array
    max_forward_speed: Array
    max_forward_tilt: Array


def size_multirotor(
    mass: Array | float,
    num_rotors: int,
    rotor_radius: Array | float,
    thrust_ratio: Array | float,
    top_area: Array | float,
    *,
    rho: Array | float = RHO,
    cd: Array | float = DRAG_COEFFICIENT,
    gravity: Array | float = GRAVITY,
    figure_of_merit: Array | float = 1.0,
) -> Sizing:
    """All sizing figures of a multirotor with `num_rotors` equal rotors.

    Args:
      mass: m, kg.
      num_rotors: N (static int).
      rotor_radius: R of each rotor, m.
      thrust_ratio: TR, maximum thrust over weight (> 1).
      top_area: A_top, the vehicle's top (plan-view) area, m^2.
      rho: air density, kg/m^3.
      cd: drag coefficient of the top area.
      gravity: g, m/s^2.
      figure_of_merit: FM of the rotors, for `Sizing.hover_power` (1: ideal).

    Returns:
      `Sizing`.
    """
    if isinstance(num_rotors, bool) or int(num_rotors) != num_rotors or num_rotors < 1:
        raise ValueError(f"num_rotors must be a positive integer, got {num_rotors!r}")
    thrust = jnp.asarray(mass) * gravity / num_rotors
    area = disk_area(rotor_radius)
    per_rotor = ideal_power(thrust, area, rho)
    total = num_rotors * per_rotor
    return Sizing(
        hover_thrust_per_rotor=thrust,
        disk_area=area,
        hover_induced_velocity=hover_induced_velocity(thrust, area, rho),
        hover_power_ideal_per_rotor=per_rotor,
        hover_power_ideal=total,
        hover_power=total / figure_of_merit,
        hover_throttle=hover_throttle(thrust_ratio),
        hover_speed_fraction=hover_speed_fraction(thrust_ratio),
        max_climb_rate=max_climb_rate(mass, thrust_ratio, top_area, rho, cd, gravity),
        max_forward_speed=max_forward_speed(mass, thrust_ratio, top_area, rho, cd, gravity),
        max_forward_tilt=max_forward_tilt(thrust_ratio),
    )
