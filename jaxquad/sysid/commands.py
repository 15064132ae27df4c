"""Logs without rotor speeds: the motor-command model and what it lets a fit find.

A log of normalised motor commands u in [0, 1] (PX4's `actuator_motors`, or scaled PWM) has
no rotor speed. The commanded speed follows PX4's thrust-model form::

    w_c = w_idle + (w_max - w_idle) (a u + (1 - a) u^2),

and the rotors follow w_c with the vehicle's first-order lag. Thrust k w^2 and torque b w^2
do not change when every speed scales by s and k, b by 1 / s^2: a log of commands cannot tell
k_thrust from w_max. The fit therefore takes w_max as given (the prior's `rotor_speed_max`,
or twice its hover speed), searches the curve's shape (a, and the idle fraction
``r = w_idle / w_max``) by the equation error of the rigid-body equations, and fits the rest
on the speeds that shape gives. What the data fix whatever w_max is reported among the
identifiable combinations: the hover command (the command at which the vehicle's thrust
equals its weight), the slope of a rotor's thrust with the command there (N per unit
command), the roll and pitch inertia, and ``k_torque/k_thrust`` with Izz where the flight
separates Izz from k_torque (otherwise the fit reports their ratio, for the assumed w_max).
The thrust at full command, ``k_thrust * w_max^2``, and the curve's shape are reported too,
but they extrapolate beyond the commands flown: a flight that hovers and manoeuvres spans a
narrow band of commands, in which the curve's shape is barely seen.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from jaxquad.multirotor.params import Params
from jaxquad.multirotor.rotors import hover_speed
from jaxquad.sysid.logs import FlightLog

__all__ = ["motor_curve", "speed_scale", "fit_motor_curve", "hover_command", "thrust_slope"]


def motor_curve(u: np.ndarray, a: float, idle: float) -> np.ndarray:
    """The commanded speed in units of w_max: ``idle + (1 - idle) (a u + (1 - a) u^2)``."""
    u = np.asarray(u, np.float64)
    return idle + (1.0 - idle) * (a * u + (1.0 - a) * u * u)


def speed_scale(params: Params) -> float:
    """w_max taken for a log of commands: the prior's `rotor_speed_max` where finite, else
    twice its hover speed, rad/s."""
    w_max = float(np.asarray(params.rotor_speed_max))
    if math.isfinite(w_max) and w_max > 0:
        return w_max
    return 2.0 * float(np.max(np.asarray(hover_speed(params))))


def hover_command(params: Params, k_thrust: float, a: float, idle: float, w_max: float) -> float:
    """The command u at which the rotors' thrust, all alike, equals the vehicle's weight."""
    weight = float(np.asarray(params.mass)) * float(np.asarray(params.gravity))
    speed = math.sqrt(weight / (params.num_rotors * k_thrust * w_max**2))  # in units of w_max
    # (1 - idle) (1 - a) u^2 + (1 - idle) a u + idle - speed = 0, the root in [0, 1].
    qa, qb, qc = (1 - idle) * (1 - a), (1 - idle) * a, idle - speed
    if abs(qa) < 1e-12:
        return (speed - idle) / qb
    return (-qb + math.sqrt(max(qb * qb - 4 * qa * qc, 0.0))) / (2 * qa)


def thrust_slope(k_thrust: float, a: float, idle: float, w_max: float, u: float) -> float:
    """dT/du of one rotor at command u, N per unit command: ``2 k w dw/du``."""
    speed = w_max * motor_curve(u, a, idle)
    return float(2.0 * k_thrust * speed * w_max * (1.0 - idle) * (a + 2.0 * (1.0 - a) * u))


def as_speeds(log: FlightLog, a: float, idle: float, w_max: float) -> FlightLog:
    """The log with its commands turned into commanded speeds, rad/s."""
    return log.replace(rotor_speed=w_max * motor_curve(log.rotor_speed, a, idle), commands=False)


def fit_motor_curve(
    params: Params, logs: Sequence[FlightLog], names: Sequence[str], w_max: float
) -> tuple[float, float, float]:
    """(a, idle, chi2): the curve's shape of least equation error, a in [0, 1] and idle in
    [0, 0.3]: a grid, then a pattern search that halves its steps."""
    from jaxquad.sysid.equation_error import _equation_error
    from jaxquad.sysid.prepare import _prepare, _with_rotor_speeds

    cache: dict[tuple[float, float], float] = {}
    bases = [_prepare(log, "zoh") for log in logs]  # the curve changes the rotor channel only

    def loss(a: float, idle: float) -> float:
        key = (round(a, 6), round(idle, 6))
        if key not in cache:
            preps = [
                _with_rotor_speeds(base, as_speeds(log, a, idle, w_max), "zoh")
                for base, log in zip(bases, logs, strict=True)
            ]
            cache[key] = _equation_error(params, preps, names, 0.3)[1]
        return cache[key]

    grid = [(a, r) for a in np.linspace(0.0, 1.0, 6) for r in (0.0, 0.1, 0.2, 0.3)]
    best = min(grid, key=lambda p: loss(*p))
    step = np.array([0.1, 0.05])
    while step[0] > 0.004:
        moved = False
        for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            a = float(np.clip(best[0] + d[0] * step[0], 0.0, 1.0))
            r = float(np.clip(best[1] + d[1] * step[1], 0.0, 0.3))
            if loss(a, r) < loss(*best):
                best, moved = (a, r), True
        if not moved:
            step = step / 2
    return float(best[0]), float(best[1]), loss(*best)
