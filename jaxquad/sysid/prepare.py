"""Log preparation: the measured channels of a flight log, their noise levels estimated from the
log, and its segments (gaps in time split a log)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from jaxquad import _np_quat
from jaxquad.sysid.logs import FlightLog

Array = jax.Array


# Residual channels of the output error, in order: position, attitude, velocity, body
# rates, accelerometer; three components each.
CHANNELS = ("position", "attitude", "velocity", "rates", "accel")
# Noise floors (a noise-free log still gets finite weights), SI units.
_NOISE_FLOOR = {"position": 1e-6, "attitude": 1e-6, "velocity": 1e-5, "rates": 1e-5, "accel": 1e-4}


def _local_fit(t: np.ndarray, y: np.ndarray, half: int, order: int):
    """Local polynomial (Savitzky-Golay) fits around every sample, for any sample times.

    Returns (value (N, C), derivative (N, C), leverage (N,)) at each sample; the leverage is
    the weight of the sample itself in its fitted value (for the noise estimate).
    """
    n = t.shape[0]
    m = min(2 * half + 1, n)
    order = min(order, m - 1)
    start = np.clip(np.arange(n) - half, 0, n - m)
    idx = start[:, None] + np.arange(m)
    tau = t[idx] - t[:, None]
    h = max(float(np.max(np.abs(tau))), 1e-12)
    v = (tau / h)[..., None] ** np.arange(order + 1)  # (N, M, d)
    gram = np.einsum("nmd,nme->nde", v, v)
    ginv = np.linalg.inv(gram)
    coef = np.einsum("nde,nme,nmc->ndc", ginv, v, y[idx])
    return coef[:, 0], coef[:, 1] / h, ginv[:, 0, 0]


def _noise(residual: np.ndarray, leverage: np.ndarray) -> float:
    """Robust white-noise level from the residuals of the local fits (MAD, per component)."""
    r = residual / np.sqrt(np.clip(1.0 - leverage, 1e-3, 1.0))[:, None]
    mad = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
    return float(np.sqrt(np.mean(mad**2)))


@dataclasses.dataclass
class _Prepared:
    """One log with smoothed state estimates and noise levels (NumPy float64)."""

    log: FlightLog
    t: np.ndarray
    w: np.ndarray  # (N, R) rotor speeds held on [t_i, t_(i+1))
    pos: np.ndarray  # smoothed (N, 3); zeros without a pose
    vel: np.ndarray
    quat: np.ndarray  # smoothed, sign-continuous (N, 4); identity without a pose
    omega: np.ndarray
    raw_quat: np.ndarray | None  # sign-continuous measured attitude
    sigma: dict[str, float]  # noise level of each measured channel
    sigma_w: float  # apparent noise level of the rotor speeds, rad/s


def _rotor_channel(log: FlightLog, t: np.ndarray, timing: str) -> tuple[np.ndarray, float]:
    """The rotor speeds as the fit holds them, and their apparent noise level."""
    w = np.asarray(log.rotor_speed, np.float64)
    if timing == "state":
        w = np.concatenate([w[1:], w[-1:]], axis=0)
    w_val, _, w_lev = _local_fit(t, w, 3, 2)
    return w, _noise(w - w_val, w_lev)


def _with_rotor_speeds(prep: _Prepared, log: FlightLog, timing: str) -> _Prepared:
    """`prep` for `log`, the same flight with other rotor speeds (a motor curve, a delay):
    only the rotor channel is prepared again, the rest does not depend on it."""
    w, sigma_w = _rotor_channel(log, prep.t, timing)
    return dataclasses.replace(prep, log=log, w=w, sigma_w=sigma_w)


def _prepare(log: FlightLog, timing: str) -> _Prepared:
    t = np.asarray(log.t, np.float64)
    n = t.shape[0]
    dt = float(np.median(np.diff(t)))
    half = max(3, int(round(0.03 / dt)))
    w, sigma_w = _rotor_channel(log, t, timing)
    sigma: dict[str, float] = {}
    zeros = np.zeros((n, 3))
    pos, vel, omega = zeros, zeros, zeros
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    raw_quat = None
    if log.has_pose:
        p_val, p_der, lev = _local_fit(t, log.pos, half, 3)
        sigma["position"] = _noise(log.pos - p_val, lev)
        pos, vel = p_val, p_der
        q = np.array(log.quat, np.float64)
        flips = np.concatenate([[1.0], np.sign(np.sum(q[1:] * q[:-1], axis=1))])
        flips[flips == 0] = 1.0
        q = q * np.cumprod(flips)[:, None]
        raw_quat = q
        m = min(2 * half + 1, n)
        start = np.clip(np.arange(n) - half, 0, n - m)
        idx = start[:, None] + np.arange(m)
        relative = _np_quat.multiply(_np_quat.conjugate(q)[:, None, :], q[idx])
        rel = _np_quat.log(relative)  # (N, M, 3)
        # Fit each sample's neighbourhood in its own tangent space (local rotation vectors).
        tau = t[idx] - t[:, None]
        hh = max(float(np.max(np.abs(tau))), 1e-12)
        v = (tau / hh)[..., None] ** np.arange(4)
        ginv = np.linalg.inv(np.einsum("nmd,nme->nde", v, v))
        coef = np.einsum("nde,nme,nmc->ndc", ginv, v, rel)
        sigma["attitude"] = _noise(-coef[:, 0], ginv[:, 0, 0])
        quat = _np_quat.multiply(q, _np_quat.exp(coef[:, 0]))
        omega = coef[:, 1] / hh
        if log.vel is not None:
            v_val, _, lev = _local_fit(t, log.vel, half, 2)
            sigma["velocity"] = _noise(log.vel - v_val, lev)
            vel = v_val
    if log.omega is not None:
        o_val, _, lev = _local_fit(t, log.omega, half, 2)
        sigma["rates"] = _noise(log.omega - o_val, lev)
        omega = o_val
    if log.accel is not None:
        a_val, _, lev = _local_fit(t, log.accel, half, 2)
        sigma["accel"] = _noise(log.accel - a_val, lev)
    for key, value in sigma.items():
        sigma[key] = max(value, _NOISE_FLOOR[key])
    return _Prepared(log, t, w, pos, vel, quat, omega, raw_quat, sigma, sigma_w)


def _segments(t: np.ndarray, gap_factor: float = 4.0) -> list[tuple[int, int]]:
    """Index ranges [a, b) of the log without time gaps (a step > gap_factor x median)."""
    dt = np.diff(t)
    gaps = np.nonzero(dt > gap_factor * np.median(dt))[0]
    bounds = [0, *(gaps + 1).tolist(), t.shape[0]]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b - a >= 2]
