r"""Brushless DC motors and batteries: current, voltage and electrical power, endurance.

A brushless motor is modelled as an ideal DC machine with winding resistance and a no-load
(friction and iron loss) current::

    I = Q / K_t + I_0          current for shaft torque Q (N m), A
    U = w / K_v + I R          terminal voltage at shaft speed w (rad/s), V
    P = U I                    electrical power, W

with the speed constant ``K_v`` in rad/s per volt (SI; ``rpm/V`` times ``2 pi / 60``) and the
torque constant ``K_t = 1 / K_v`` in N m/A. The motor drives the rotor directly, so its shaft
torque is the rotor's reaction torque ``Q_i = k_torque w_i^2`` (`jaxquad.Params`). The torque
that spins a rotor up, ``rotor_inertia dw/dt``, and the speed controller's losses are not
modelled.

A battery of capacity ``C`` (Ah) at a constant voltage ``U_b`` (V) stores ``3600 C U_b`` J and
lasts ``3600 C U_b / P`` s at a constant draw of ``P`` W.

Every function works on one vehicle and broadcasts over leading axes of the speeds.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

from jaxquad._pytree import pytree_dataclass
from jaxquad.errors import UserError
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.rotors import hover_speed
from jaxquad.multirotor.state import State

__all__ = [
    "BrushlessMotor",
    "Battery",
    "RPM_PER_VOLT",
    "make_motor",
    "make_battery",
    "motor_current",
    "motor_voltage",
    "motor_electrical_power",
    "motor_efficiency",
    "battery_energy",
    "endurance",
    "rotor_torque",
    "rotor_electrical_power",
    "hover_electrical_power",
    "electrical_energy",
]

Array = jax.Array

#: One rpm/V in rad/s per volt.
RPM_PER_VOLT = 2.0 * math.pi / 60.0


@pytree_dataclass
class BrushlessMotor:
    """A brushless DC motor. SI units.

    Attributes:
      kv: () speed constant K_v, rad/s per volt (not rpm/V; see `make_motor`).
      resistance: () winding resistance R, ohm.
      no_load_current: () I_0, A.
    """

    kv: Array
    resistance: Array
    no_load_current: Array

    @property
    def kt(self) -> Array:
        """Torque constant K_t = 1 / K_v, N m/A."""
        return 1.0 / self.kv

    def replace(self, **changes: Any) -> BrushlessMotor:
        return dataclasses.replace(self, **changes)


@pytree_dataclass
class Battery:
    """A battery at constant voltage.

    Attributes:
      capacity: () charge, Ah.
      voltage: () terminal voltage, V.
    """

    capacity: Array
    voltage: Array

    def replace(self, **changes: Any) -> Battery:
        return dataclasses.replace(self, **changes)


def _checked(name: str, value: Any, *, positive: bool) -> float:
    if isinstance(value, bool):
        raise UserError(f"parameter '{name}': expected a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UserError(f"parameter '{name}': expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise UserError(f"parameter '{name}': must be finite, got {number}")
    if positive and number <= 0:
        raise UserError(f"parameter '{name}': must be positive, got {number:g}")
    if number < 0:
        raise UserError(f"parameter '{name}': must be non-negative, got {number:g}")
    return number


def make_motor(
    *,
    kv_rpm_per_volt: float,
    resistance: float,
    no_load_current: float = 0.0,
    dtype: Any = None,
) -> BrushlessMotor:
    """A `BrushlessMotor` from its datasheet figures.

    Args:
      kv_rpm_per_volt: speed constant as datasheets give it, rpm/V (stored as rad/s per V).
      resistance: winding resistance, ohm (>= 0).
      no_load_current: I_0, A (>= 0).
      dtype: floating dtype of the leaves; default JAX's default float.
    """
    kv = _checked("kv_rpm_per_volt", kv_rpm_per_volt, positive=True) * RPM_PER_VOLT
    res = _checked("resistance", resistance, positive=False)
    i0 = _checked("no_load_current", no_load_current, positive=False)
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    return BrushlessMotor(
        kv=jnp.asarray(kv, dtype),
        resistance=jnp.asarray(res, dtype),
        no_load_current=jnp.asarray(i0, dtype),
    )


def make_battery(*, capacity_ah: float, voltage: float, dtype: Any = None) -> Battery:
    """A `Battery` of `capacity_ah` Ah at `voltage` V (both positive)."""
    cap = _checked("capacity_ah", capacity_ah, positive=True)
    volt = _checked("voltage", voltage, positive=True)
    dtype = jnp.zeros(()).dtype if dtype is None else jnp.dtype(dtype)
    return Battery(capacity=jnp.asarray(cap, dtype), voltage=jnp.asarray(volt, dtype))


def motor_current(motor: BrushlessMotor, torque: Array) -> Array:
    """I = Q / K_t + I_0, A, for shaft torque Q (N m, any shape)."""
    return torque / motor.kt + motor.no_load_current


def motor_voltage(motor: BrushlessMotor, speed: Array, current: Array) -> Array:
    """U = w / K_v + I R, V, at shaft speed w (rad/s) and current I (A)."""
    return speed / motor.kv + current * motor.resistance


def motor_electrical_power(motor: BrushlessMotor, torque: Array, speed: Array) -> Array:
    """Electrical power U I, W, to deliver torque Q (N m) at speed w (rad/s)."""
    current = motor_current(motor, torque)
    return motor_voltage(motor, speed, current) * current


def motor_efficiency(motor: BrushlessMotor, torque: Array, speed: Array) -> Array:
    """Shaft power over electrical power, Q w / (U I)."""
    return torque * speed / motor_electrical_power(motor, torque, speed)


def battery_energy(battery: Battery) -> Array:
    """Stored energy 3600 C U_b, J."""
    return 3600.0 * battery.capacity * battery.voltage


def endurance(battery: Battery, power: Array) -> Array:
    """Time the battery lasts at a constant electrical draw `power` (W), s."""
    return battery_energy(battery) / power


def rotor_torque(params: Params, rotor_speed: Array) -> Array:
    """(..., R) reaction torque magnitude k_torque w_i^2 of each rotor, N m."""
    return params.k_torque * rotor_speed * rotor_speed


def rotor_electrical_power(params: Params, motor: BrushlessMotor, rotor_speed: Array) -> Array:
    """(...,) electrical power of all R motors together, W.

    Args:
      params: the vehicle (its `k_torque`).
      motor: the motor on every rotor.
      rotor_speed: (..., R) rotor speeds, rad/s (>= 0).
    """
    torque = rotor_torque(params, rotor_speed)
    return jnp.sum(motor_electrical_power(motor, torque, rotor_speed), axis=-1)


def hover_electrical_power(params: Params, motor: BrushlessMotor) -> Array:
    """() electrical power at hover, all rotors at `jaxquad.hover_speed`, W."""
    w = hover_speed(params) * jnp.ones_like(params.rotor_directions)
    return rotor_electrical_power(params, motor, w)


def electrical_energy(
    params: Params, motor: BrushlessMotor, states: State | Array, dt: Array | float
) -> Array:
    """Electrical energy drawn over saved rollout states (trapezoid rule over time), J.

    Args:
      params: the vehicle (unbatched; `jax.vmap` for one parameter set per vehicle).
      motor: the motor on every rotor.
      states: saved states whose `rotor_speed` is (..., T+1, R) (time axis second to last,
        as `rollout` and `batch_rollout` save them), or that array itself.
      dt: time between saved states, s (the step times the `save` interval).

    Returns:
      (...,) energy of each vehicle, J. Divide by the duration T dt for the mean power.
    """
    speeds = states.rotor_speed if isinstance(states, State) else states
    power = rotor_electrical_power(params, motor, speeds)  # (..., T+1)
    total = jnp.sum(power, axis=-1) - 0.5 * (power[..., 0] + power[..., -1])
    return dt * total
