"""Well-excited flights with known parameters, for testing system identification.

An open-loop multirotor diverges, so `generate_flight` flies the vehicle closed loop: a small
stabilising controller (`SetpointFlyer`: PD attitude, altitude and weak position hold) flies
a schedule of random position and yaw setpoints, with random piecewise-constant angular
acceleration and thrust kicks added so that every axis is excited. The command is sampled at
the log rate and held between samples (zero-order hold, as in a log), and the vehicle is
integrated with jaxquad's RK4 in `substeps` steps per sample. `add_noise` then corrupts the
measurements with a `NoiseModel`.

The logged rotor speeds are the commands held over [t_i, t_(i+1)) (the rotor speeds
themselves for instant rotors).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad import _np_quat
from jaxquad._pytree import pytree_dataclass, static_field
from jaxquad.integrate import rollout
from jaxquad.multirotor.dynamics import hover_state
from jaxquad.multirotor.params import Params
from jaxquad.multirotor.policy import Policy
from jaxquad.multirotor.rotors import (
    allocation_matrix,
    hover_speed,
)
from jaxquad.multirotor.state import quat_to_euler
from jaxquad.sysid.logs import FlightLog
from jaxquad.sysid.shooting import _specific_force

__all__ = ["NoiseModel", "SetpointFlyer", "add_noise", "generate_flight", "make_flyer"]

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """White Gaussian measurement noise, one standard deviation per channel (SI units).

    The attitude noise is a small rotation about body axes (independent per axis, rad); the
    others are added to each component. The defaults are a motion-capture system with a
    good IMU and optical rotor speed sensors.
    """

    position: float = 2e-3
    attitude: float = math.radians(0.2)
    velocity: float = 0.02
    rates: float = 0.01
    accel: float = 0.05
    rotor_speed: float = 2.0

    def scaled(self, factor: float) -> NoiseModel:
        return NoiseModel(**{f.name: getattr(self, f.name) * factor for f in _fields(self)})


def _fields(obj):
    return dataclasses.fields(obj)


def add_noise(log: FlightLog, noise: NoiseModel, seed: int = 0) -> FlightLog:
    """A copy of `log` with independent Gaussian noise on every measured channel."""
    rng = np.random.default_rng(seed)
    n = log.num_samples

    def noisy(x, sigma):
        return None if x is None else x + sigma * rng.standard_normal(x.shape)

    quat = None
    if log.quat is not None:
        delta = noise.attitude * rng.standard_normal((n, 3))
        quat = _np_quat.multiply(log.quat, _np_quat.exp(delta))
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    w = np.abs(noisy(log.rotor_speed, noise.rotor_speed))
    return log.replace(
        pos=noisy(log.pos, noise.position),
        quat=quat,
        vel=noisy(log.vel, noise.velocity),
        omega=noisy(log.omega, noise.rates),
        accel=noisy(log.accel, noise.accel),
        rotor_speed=w,
    )


@pytree_dataclass
class SetpointFlyer(Policy):
    """Flies a schedule of position and yaw setpoints with added excitation.

    Altitude and (weak) horizontal position loops give a thrust and a tilt target; a PD loop
    on roll, pitch and yaw gives angular accelerations, to which the excitation kicks are
    added; the vehicle's own inertia and allocation matrix turn them into rotor speeds. The
    command is computed at the start of every `hold`-th integration step and held.

    Attributes:
      params: the vehicle flown (its true parameters).
      setpoints: (S, 4) x, y, z (m), yaw (rad); setpoint i is flown on
        [i period, (i + 1) period).
      setpoint_period: () s.
      kicks: (E, 4) thrust fraction and roll, pitch, yaw angular accelerations (rad/s^2),
        each held for `kick_period`.
      kick_period: () s.
      mixer: (R, 4) pseudo-inverse of the allocation matrix: rotor speeds squared from
        (thrust, roll, pitch, yaw torque).
      offset: () s, added to t before indexing the schedules (half a sample, so that no
        sample time lands on a switch).
      hold: static number of integration steps per command.
    """

    params: Params
    setpoints: Array
    setpoint_period: Array
    kicks: Array
    kick_period: Array
    mixer: Array
    offset: Array
    hold: int = static_field(1)

    # Loop gains (1/s^2 and 1/s); the attitude loop is about 9 rad/s, the position loop slow.
    KP_XY, KD_XY, KP_Z, KD_Z = 1.0, 1.6, 4.0, 3.0
    KP_ATT, KD_ATT, KP_YAW, KD_YAW = 80.0, 15.0, 12.0, 6.0
    MAX_TILT, MAX_ACC_XY = 0.45, 3.0

    def command(self, t: Array, state) -> Array:
        """(R,) rotor speed command at time t for the vehicle state (no memory)."""
        p = self.params
        dtype = state.pos.dtype
        g = p.gravity.astype(dtype)
        ts = t + self.offset.astype(dtype)
        i = jnp.clip(jnp.floor(ts / self.setpoint_period), 0, self.setpoints.shape[0] - 1)
        j = jnp.clip(jnp.floor(ts / self.kick_period), 0, self.kicks.shape[0] - 1)
        target = self.setpoints[i.astype(jnp.int32)].astype(dtype)
        kick = self.kicks[j.astype(jnp.int32)].astype(dtype)
        err = target[:3] - state.pos
        acc_xy = self.KP_XY * err[:2] - self.KD_XY * state.vel[:2]
        norm = jnp.sqrt(jnp.sum(acc_xy**2) + 1e-12)
        acc_xy = acc_xy * jnp.minimum(1.0, self.MAX_ACC_XY / norm)
        acc_z = self.KP_Z * err[2] - self.KD_Z * state.vel[2]
        roll, pitch, yaw = quat_to_euler(state.quat)
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        pitch_des = jnp.clip((c * acc_xy[0] + s * acc_xy[1]) / g, -self.MAX_TILT, self.MAX_TILT)
        roll_des = jnp.clip((s * acc_xy[0] - c * acc_xy[1]) / g, -self.MAX_TILT, self.MAX_TILT)
        tilt = jnp.clip(jnp.cos(roll) * jnp.cos(pitch), 0.5, 1.0)
        thrust = p.mass * (g + acc_z) / tilt * (1.0 + kick[0])
        yaw_err = jnp.arctan2(jnp.sin(target[3] - yaw), jnp.cos(target[3] - yaw))
        alpha = jnp.stack(
            [
                self.KP_ATT * (roll_des - roll) - self.KD_ATT * state.omega[0],
                self.KP_ATT * (pitch_des - pitch) - self.KD_ATT * state.omega[1],
                self.KP_YAW * yaw_err - self.KD_YAW * state.omega[2],
            ]
        )
        alpha = alpha + kick[1:]
        inertia = p.inertia.astype(dtype)
        torque = inertia @ alpha + jnp.cross(state.omega, inertia @ state.omega)
        wrench = jnp.concatenate([thrust[None], torque])
        w2 = self.mixer.astype(dtype) @ wrench
        w_min = 0.2 * hover_speed(p).astype(dtype)
        w = jnp.sqrt(jnp.maximum(w2, w_min**2))
        if p.terms.saturation:
            w = jnp.clip(w, p.rotor_speed_min, p.rotor_speed_max)
        return w

    def init(self, state0, t0):
        return (self.command(t0, state0), jnp.zeros((), jnp.int32))

    def update(self, memory, t, state, dt):
        held, count = memory
        held = jax.lax.cond(count % self.hold == 0, lambda: self.command(t, state), lambda: held)
        return (held, count + 1)

    def __call__(self, memory, t, state):
        return memory[0]


def make_flyer(
    params: Params,
    duration: float,
    *,
    seed: int = 0,
    rate: float = 200.0,
    hold: int = 1,
    excitation: float | Sequence[float] = 1.0,
    box: Sequence[float] = (1.0, 1.0, 0.5),
    yaw_step: float = 1.2,
    setpoint_period: float = 2.0,
    kick_period: float = 0.15,
    start: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> SetpointFlyer:
    """A `SetpointFlyer` with a random schedule (NumPy generator seeded by `seed`).

    Setpoints are uniform in the box ``start +- box`` (m), yaw a random walk of steps up to
    `yaw_step` rad; kicks are Gaussian with standard deviations of 10 % thrust and
    (12, 12, 4) rad/s^2 (roll, pitch, yaw) times `excitation` (one number, or four: thrust,
    roll, pitch, yaw). Both schedules switch half a sample before a multiple of their
    period, so that no sample time sits on a switch.
    """
    rng = np.random.default_rng(seed)
    count = int(math.ceil(duration / setpoint_period)) + 1
    box = np.asarray(box, np.float64)
    pos = np.asarray(start) + rng.uniform(-1.0, 1.0, (count, 3)) * box
    pos[0] = start
    yaw = np.cumsum(rng.uniform(-yaw_step, yaw_step, count))
    yaw[0] = 0.0
    kicks_n = int(math.ceil(duration / kick_period)) + 1
    scale = np.asarray(excitation, np.float64) * np.array([0.10, 12.0, 12.0, 4.0])
    kicks = np.clip(rng.standard_normal((kicks_n, 4)), -2.5, 2.5) * scale
    kicks[0] = 0.0
    dtype = params.mass.dtype
    return SetpointFlyer(
        params=params,
        setpoints=jnp.asarray(np.concatenate([pos, yaw[:, None]], axis=1), dtype),
        setpoint_period=jnp.asarray(setpoint_period, dtype),
        kicks=jnp.asarray(kicks, dtype),
        kick_period=jnp.asarray(kick_period, dtype),
        mixer=jnp.asarray(np.linalg.pinv(np.asarray(allocation_matrix(params), np.float64)), dtype),
        offset=jnp.asarray(0.5 / rate, dtype),
        hold=hold,
    )


# One compiled program for the flight and what is read from it (op by op, the commands and
# the specific force compiled some 90 small programs per new log shape).
@functools.partial(jax.jit, static_argnames=("dt_sub", "samples", "substeps", "accel"))
def _fly(params, flyer, state0, dt_sub, *, samples, substeps, accel):
    dtype = params.mass.dtype
    states = rollout(params, state0, flyer, dt_sub, steps=samples * substeps, save=substeps)
    # The commands the flyer held: recomputed from the sampled states at the same times.
    k = jnp.arange(samples + 1) * substeps
    t = jnp.asarray(0.0, dtype) + k.astype(dtype) * jnp.asarray(dt_sub, dtype)
    w = jax.vmap(flyer.command)(t, states)
    force = jax.vmap(lambda s, c: _specific_force(params, s, c))
    return t, w, states, force(states, w) if accel else None


def generate_flight(
    params: Params,
    *,
    duration: float = 20.0,
    rate: float = 200.0,
    seed: int = 0,
    substeps: int = 4,
    excitation: float | Sequence[float] = 1.0,
    box: Sequence[float] = (1.0, 1.0, 0.5),
    yaw_step: float = 1.2,
    imu: Any = False,
    noise: NoiseModel | None = None,
) -> FlightLog:
    """A closed-loop flight of `params` with known truth, as a `FlightLog`.

    Args:
      params: the vehicle (the truth the log is made from); float64 recommended.
      duration: s. rate: log sample rate, Hz (the controller runs at the same rate).
      seed: seeds the setpoint and kick schedules (and the noise, plus one).
      substeps: RK4 steps per sample.
      excitation: scale of the random kicks (0: setpoints only), or four scales (thrust,
        roll, pitch, yaw).
      box: half-size of the setpoint box around the start (x, y, z), m.
      yaw_step: largest change of the yaw setpoint, rad.
      imu: also log the accelerometer (ax, ay, az): True for the true specific force, or a
        `jaxquad.sensors.IMU` whose readings (white noise, walking biases, low-pass) replace
        the logged specific force and body rates, drawn from the key ``PRNGKey(seed + 2)``.
      noise: measurement noise to add (None: a noise-free log).

    Returns:
      A log with t, pos, vel, quat, omega, rotor speeds (and accel), starting in hover at
      (0, 0, 1); rotor speeds are the commands held over [t_i, t_(i+1)).
    """
    samples = int(round(duration * rate))
    dtype = params.mass.dtype
    dt_sub = 1.0 / (rate * substeps)
    flyer = make_flyer(
        params,
        duration,
        seed=seed,
        rate=rate,
        hold=substeps,
        excitation=excitation,
        box=box,
        yaw_step=yaw_step,
    )
    state0 = hover_state(params).replace(pos=jnp.asarray(np.array([0.0, 0.0, 1.0], dtype)))
    t, w, states, accel = _fly(
        params, flyer, state0, dt_sub, samples=samples, substeps=substeps, accel=imu is not False
    )
    omega = states.omega
    if imu is not False and imu is not True:
        from jaxquad.sensors import IMU, measure_imu

        if not isinstance(imu, IMU):
            raise TypeError(f"imu must be True, False or a jaxquad.sensors.IMU, got {imu!r}")
        reading = measure_imu(params, states, w, 1.0 / rate, jax.random.PRNGKey(seed + 2), imu)
        accel, omega = reading["accel"], reading["gyro"]
    log = FlightLog(
        t=np.asarray(t, np.float64),
        rotor_speed=np.asarray(w, np.float64),
        pos=np.asarray(states.pos, np.float64),
        quat=np.asarray(states.quat, np.float64),
        vel=np.asarray(states.vel, np.float64),
        omega=np.asarray(omega, np.float64),
        accel=None if accel is None else np.asarray(accel, np.float64),
        source=f"generate_flight(seed={seed})",
    )
    if not np.all(np.isfinite(log.pos)) or np.max(np.abs(log.pos - log.pos[0])) > 100.0:
        raise RuntimeError("generate_flight: the flight diverged; lower `excitation`")
    if noise is not None:
        log = add_noise(log, noise, seed + 1)
    return log
