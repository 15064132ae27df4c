"""Reference trajectories of RotorPy's Crazyflie, for cross-checking jaxquad.

This module imports only RotorPy and NumPy/SciPy (never jaxquad). It flies RotorPy 3.0.0's
own Crazyflie model (``rotorpy.vehicles.crazyflie_params.quad_params``) open loop under a
deterministic rotor speed command sequence and returns the trajectory together with the same
vehicle written in jaxquad's parameter-file vocabulary.

The physics is RotorPy's: the state derivative is ``Multirotor._s_dot_fn`` itself. Only the
time integration is replaced. ``Multirotor.step`` integrates each step with
``scipy.integrate.solve_ivp(method="RK45")`` at SciPy's default tolerances (rtol 1e-3,
atol 1e-6); that is adaptive, with no accuracy guarantee, so it is not used as a reference
for a fixed-step RK4 (on these smooth 1 ms steps it happens to agree with the reference
below to better than 1e-12 m). Here every hold interval, on which the command is constant
and the ODE autonomous, is integrated with DOP853 at rtol = atol = 1e-12 and sampled every
``dt`` through the solver's dense output. Integrating every ``dt`` step separately instead
(at rtol = atol = 1e-13) changes the positions by less than 1e-12 m over 2 s.

What RotorPy 3.0.0 simulates (``rotorpy/vehicles/multirotor.py``, class ``Multirotor``;
line numbers of that file):

Frames and state
  * World frame z up: gravity is the constant force ``weight = (0, 0, -mass * g)`` with
    ``g = 9.81`` hard-coded (l. 157, 165); ``v_dot = (weight + R @ F_B) / mass`` (l. 306).
  * Body frame FLU: thrust along +z_B (l. 341); the Crazyflie rotors sit at
    0.043 m * (+-0.70710678118, +-0.70710678118, 0) in the order (+x,+y), (+x,-y), (-x,-y),
    (-x,+y) (``crazyflie_params.py`` l. 15, 30-35): an X layout, x forward, y left.
  * Attitude ``q = [i, j, k, w]`` (scalar last), body -> world: ``R =
    Rotation.from_quat(q).as_matrix()`` maps body to world (l. 278, 296) and the body
    airspeed is ``R.T @ (v - wind)`` (l. 290). ``from_quat`` normalises, so R is always a
    rotation.
  * ``w`` is the angular velocity in body axes; ``q_dot = 0.5 * G(q).T @ w`` (l. 24-41),
    which is ``q_dot = 0.5 * q (x) (w, 0)`` (Hamilton product, scalar last), with no
    norm-penalty term. ``Multirotor.step`` renormalises q after each step (l. 254); this
    module renormalises it at the start of each hold interval.
  * ``w_dot = J^-1 (M_B - w x J w)`` (l. 309-311), with J the full inertia tensor from
    Ixx..Iyz (l. 148-150). There is no rotor gyroscopic torque and no rotor-inertia
    reaction torque: jaxquad's ``rotor_inertia`` is 0.
  * The state vector (``_pack_state``, l. 541-553) is ``[x(3), v(3), q(4), w(3), wind(3),
    rotor_speeds(4)]``: rotor speeds are integrated together with the rigid body. The wind
    entries have zero derivative (l. 315); they are set to zero here (no wind).

Forces and moments (``compute_body_wrench``, l. 328-368), all in the body frame
  * Thrust ``T_i = k_eta * w_i**2`` along +z_B (l. 341), w_i squared without sign.
  * Reaction (yaw) moment ``rotor_directions[i] * k_m * w_i**2`` about +z_B (l. 362), with
    ``rotor_directions = (+1, -1, +1, -1)`` (``crazyflie_params.py`` l. 37).
  * Moment of the rotor forces ``sum_i r_i x (T_i + H_i)`` (l. 361; the einsum with the
    transposed hat map and the leading minus sign is exactly r_i x F_i).
  * Only with ``aero=True`` (l. 344-358): local airspeed ``v_i = v_B + w x r_i`` (l. 338);
    rotor drag ``H_i = -w_i * diag(k_d, k_d, k_z) @ v_i`` at each hub (l. 348), linear in
    airspeed and in the (unsigned) rotor speed; parasitic drag ``D = -|v_B| diag(c_Dx, c_Dy,
    c_Dz) v_B`` at the CoM (l. 346), quadratic; flapping moment ``-k_flap w_i (v_i x e_z)``
    (l. 351) and translational lift ``k_h (v_ix**2 + v_iy**2)`` added to T_i (l. 353). The
    total force is ``sum_i (T_i + H_i) + D`` (l. 365) and the moment ``sum_i r_i x (T_i +
    H_i) + sum_i (yaw_i + flap_i)`` (l. 366). With ``aero=False`` none of H, D, flap, lift
    exist. The Crazyflie has c_D* = k_h = k_flap = 0 (``crazyflie_params.py`` l. 42-53),
    so with ``aero=True`` only the rotor drag H remains; they are set to zero explicitly
    here anyway.

Motors and commands
  * Control abstraction ``'cmd_motor_speeds'``: ``control['cmd_motor_speeds']`` is used as
    the commanded rotor speeds (l. 377-379).
  * ``Multirotor.step`` clips the command to ``[rotor_speed_min, rotor_speed_max]`` (l. 234,
    also in ``statedot`` l. 211) and holds it constant over the step (l. 236-247).
  * First-order lag ``d w_i / dt = (w_cmd_i - w_i) / tau_m`` (l. 281); the Crazyflie has
    ``tau_m = 0.072`` s (``crazyflie_params.py`` l. 56). RotorPy has no instant-rotor
    option (``tau_m = 0`` divides by zero); the ``"rigid"`` variant sets ``tau_m = inf``
    (so ``1 / tau_m = 0`` and the rotor speeds are constant on each interval) and puts the
    rotor speeds equal to the clipped command at the start of each hold interval.
  * After each step ``Multirotor.step`` adds ``motor_noise_std`` Gaussian noise to the rotor
    speeds and clips them (l. 261-262). This module does not call ``step``; the noise is zero
    for the Crazyflie (``crazyflie_params.py`` l. 59) and is set to zero here, and with
    in-range commands the lagged speeds never leave ``[rotor_speed_min, rotor_speed_max]``.
  * Ground contact is disabled (``enable_ground=False``, l. 98, 257, 299), so z < 0 is free
    flight.

Variants (``crazyflie_reference(variant)``)
  * ``"rigid"``: instant rotors, ``aero=False``.
  * ``"motor_lag"``: ``tau_m = 0.072`` s, ``aero=False``.
  * ``"motor_lag_rotor_drag"``: ``tau_m = 0.072`` s, ``aero=True`` with
    ``c_Dx = c_Dy = c_Dz = k_h = k_flap = 0``: rotor drag (k_d, k_z) only.

Rotor speed samples
  ``rotor_speed[k]`` is the rotor speed state at ``t[k]``. For ``"rigid"`` the rotors start
  at the first command and ``rotor_speed[k] = commands[k - 1]`` for k >= 1 (the speed at
  the end of step k - 1, i.e. the saturated command when motors are instant); for the lagged
  variants they start at the hover speed and follow the lag ODE.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from rotorpy.vehicles.crazyflie_params import quad_params as CRAZYFLIE_PARAMS
from rotorpy.vehicles.multirotor import Multirotor
from scipy.integrate import solve_ivp

__all__ = [
    "VARIANTS",
    "crazyflie_reference",
    "crazyflie_commands",
    "crazyflie_params",
    "hover_speed",
]

VARIANTS: tuple[str, ...] = ("rigid", "motor_lag", "motor_lag_rotor_drag")

GRAVITY = 9.81  # Multirotor.__init__ hard-codes g = 9.81 m/s^2.

# Amplitudes of the command variation about hover, rad/s.
_WAVE_AMPLITUDE = 4.0
_NOISE_STD = 0.5
_NUM_WAVES = 3


def _check_variant(variant: str) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")


def _rotorpy_params(variant: str) -> tuple[dict[str, Any], bool]:
    """RotorPy's Crazyflie `quad_params`, adjusted for `variant`, and its `aero` flag."""
    _check_variant(variant)
    qp = copy.deepcopy(CRAZYFLIE_PARAMS)
    qp["motor_noise_std"] = 0.0
    # Parasitic (quadratic) drag, translational lift and flapping moment off in every variant.
    qp["c_Dx"] = qp["c_Dy"] = qp["c_Dz"] = 0.0
    qp["k_h"] = 0.0
    qp["k_flap"] = 0.0
    if variant == "rigid":
        qp["tau_m"] = np.inf  # 1 / tau_m == 0: rotor speeds are set, not integrated.
    return qp, variant == "motor_lag_rotor_drag"


def hover_speed() -> float:
    """Rotor speed at which the four Crazyflie rotors balance gravity, rad/s."""
    qp = CRAZYFLIE_PARAMS
    return float(np.sqrt(qp["mass"] * GRAVITY / (qp["num_rotors"] * qp["k_eta"])))


def crazyflie_params(variant: str) -> dict[str, Any]:
    """The vehicle RotorPy simulates for `variant`, in jaxquad's parameter-file vocabulary.

    Returns plain Python floats and lists (JSON/TOML serialisable): ``mass`` (kg),
    ``inertia`` (3x3, kg m^2), ``rotor_positions`` (R lists of [x, y, z], m, body FLU),
    ``rotor_directions`` (R of +-1), ``k_thrust``, ``k_torque``, ``drag`` ([0, 0, 0]:
    RotorPy's body drag is quadratic and is switched off), ``rotor_drag`` ([k_d, k_d, k_z]
    or zeros), ``motor_tau`` (s, 0 for instant rotors), ``rotor_inertia`` (0: RotorPy has no
    gyroscopic term), ``rotor_speed_min``, ``rotor_speed_max`` (rad/s) and ``gravity``.
    """
    qp, aero = _rotorpy_params(variant)
    inertia = [
        [qp["Ixx"], qp["Ixy"], qp["Ixz"]],
        [qp["Ixy"], qp["Iyy"], qp["Iyz"]],
        [qp["Ixz"], qp["Iyz"], qp["Izz"]],
    ]
    rotor_drag = [qp["k_d"], qp["k_d"], qp["k_z"]] if aero else [0.0, 0.0, 0.0]
    return {
        "mass": float(qp["mass"]),
        "inertia": [[float(x) for x in row] for row in inertia],
        "rotor_positions": [
            [float(x) for x in np.asarray(r, dtype=float)] for r in qp["rotor_pos"].values()
        ],
        "rotor_directions": [int(s) for s in qp["rotor_directions"]],
        "k_thrust": float(qp["k_eta"]),
        "k_torque": float(qp["k_m"]),
        "drag": [0.0, 0.0, 0.0],
        "rotor_drag": [float(x) for x in rotor_drag],
        "motor_tau": 0.0 if variant == "rigid" else float(qp["tau_m"]),
        "rotor_inertia": 0.0,
        "rotor_speed_min": float(qp["rotor_speed_min"]),
        "rotor_speed_max": float(qp["rotor_speed_max"]),
        "gravity": GRAVITY,
    }


def crazyflie_commands(num_holds: int, hold: float, seed: int = 0) -> np.ndarray:
    """A deterministic, mildly exciting rotor speed command sequence about hover.

    Each rotor's command is the hover speed plus ``sum_k a_ik (cos(2 pi f_k t) - 4 cos(4 pi
    f_k t))`` plus small white noise, all drawn from ``np.random.default_rng(seed)``:
    `_NUM_WAVES` base frequencies f_k in 0.5-2 Hz and amplitudes a_ik up to
    `_WAVE_AMPLITUDE` rad/s (peaks of a few tens of rad/s). Each term is the second
    derivative of ``cos(4 pi f t) - cos(2 pi f t)``, which starts at rest and has zero mean,
    so to first order the attitude and position it induces stay bounded instead of drifting:
    the Crazyflie tilts by a few degrees and moves by tens of centimetres in 2 s.

    Args:
      num_holds: number of hold intervals.
      hold: length of one hold interval, s.
      seed: seed of the random generator.

    Returns:
      (num_holds, R) commands, rad/s, one row per hold interval starting at ``j * hold``.
    """
    rng = np.random.default_rng(seed)
    num_rotors = CRAZYFLIE_PARAMS["num_rotors"]
    t = hold * np.arange(num_holds)
    amplitudes = rng.uniform(-_WAVE_AMPLITUDE, _WAVE_AMPLITUDE, size=(_NUM_WAVES, num_rotors))
    frequencies = rng.uniform(0.5, 2.0, size=_NUM_WAVES)
    noise = rng.normal(0.0, _NOISE_STD, size=(num_holds, num_rotors))
    phase = 2.0 * np.pi * t[:, None] * frequencies[None, :]  # (num_holds, K)
    waves = np.cos(phase) - 4.0 * np.cos(2.0 * phase)
    return hover_speed() + waves @ amplitudes + noise


def _steps_per(interval: float, dt: float, name: str) -> int:
    n = round(interval / dt)
    if n < 1 or not np.isclose(n * dt, interval, rtol=1e-9, atol=0.0):
        raise ValueError(f"{name} = {interval} must be a positive multiple of dt = {dt}")
    return n


def crazyflie_reference(
    variant: str,
    duration: float = 2.0,
    dt: float = 0.001,
    hold: float = 0.01,
    seed: int = 0,
    *,
    rtol: float = 1e-12,
    atol: float = 1e-12,
) -> dict[str, Any]:
    """Fly RotorPy's Crazyflie open loop and sample its trajectory every `dt`.

    The vehicle starts at the origin, level, at rest; the rotors start at the hover speed
    (``"rigid"``: at the first command). Commands (`crazyflie_commands`, clipped to the rotor
    speed limits as ``Multirotor.step`` does) are held for `hold` seconds each. Each hold
    interval is integrated with RotorPy's own state derivative ``Multirotor._s_dot_fn`` by
    ``solve_ivp(method="DOP853", rtol=rtol, atol=atol)``.

    Args:
      variant: ``"rigid"``, ``"motor_lag"`` or ``"motor_lag_rotor_drag"``.
      duration: flight time, s; a multiple of `hold`.
      dt: sampling step, s; `hold` must be a multiple of it.
      hold: zero-order-hold interval of the commands, s.
      seed: seed of the command sequence.
      rtol, atol: tolerances of the reference integrator.

    Returns:
      A dict of NumPy float64 arrays, with T = duration / dt:
        ``t`` (T+1,) s; ``pos``, ``vel`` (T+1, 3) world frame, z up; ``quat`` (T+1, 4)
        body -> world, scalar last (x, y, z, w); ``omega`` (T+1, 3) body rates, rad/s;
        ``rotor_speed`` (T+1, R) rad/s; ``commands`` (T, R) the command applied on each
        step ``[t[k], t[k+1])``, rad/s; and ``params``, the vehicle in jaxquad's
        parameter-file vocabulary (`crazyflie_params`).
    """
    qp, aero = _rotorpy_params(variant)
    steps_per_hold = _steps_per(hold, dt, "hold")
    num_holds = _steps_per(duration, hold, "duration")
    num_steps = num_holds * steps_per_hold

    vehicle = Multirotor(qp, control_abstraction="cmd_motor_speeds", aero=aero, enable_ground=False)
    hold_commands = np.clip(
        crazyflie_commands(num_holds, hold, seed), qp["rotor_speed_min"], qp["rotor_speed_max"]
    )

    state0 = {
        "x": np.zeros(3),
        "v": np.zeros(3),
        "q": np.array([0.0, 0.0, 0.0, 1.0]),
        "w": np.zeros(3),
        "wind": np.zeros(3),
        "rotor_speeds": (
            hold_commands[0].copy()
            if variant == "rigid"
            else np.full(qp["num_rotors"], hover_speed())
        ),
    }
    s = Multirotor._pack_state(state0)
    samples = np.empty((num_steps + 1, s.size))
    samples[0] = s
    t_local = dt * np.arange(1, steps_per_hold + 1)
    for j, cmd in enumerate(hold_commands):
        s = s.copy()
        s[6:10] /= np.linalg.norm(s[6:10])
        if variant == "rigid":
            s[16:] = cmd

        def s_dot(t: float, y: np.ndarray, cmd: np.ndarray = cmd) -> np.ndarray:
            return vehicle._s_dot_fn(t, y, cmd)

        sol = solve_ivp(
            s_dot,
            (0.0, t_local[-1]),
            s,
            method="DOP853",
            t_eval=t_local,
            rtol=rtol,
            atol=atol,
        )
        if not sol.success:
            raise RuntimeError(f"reference integration failed on hold {j}: {sol.message}")
        samples[1 + j * steps_per_hold : 1 + (j + 1) * steps_per_hold] = sol.y.T
        s = sol.y[:, -1]

    return {
        "t": dt * np.arange(num_steps + 1),
        "pos": samples[:, 0:3].copy(),
        "vel": samples[:, 3:6].copy(),
        "quat": samples[:, 6:10] / np.linalg.norm(samples[:, 6:10], axis=1, keepdims=True),
        "omega": samples[:, 10:13].copy(),
        "rotor_speed": samples[:, 16:].copy(),
        "commands": np.repeat(hold_commands, steps_per_hold, axis=0),
        "params": crazyflie_params(variant),
    }
