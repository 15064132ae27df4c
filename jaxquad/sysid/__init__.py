"""System identification: k_thrust, k_torque, the inertia tensor (and optionally drag, rotor
drag, motor lag and mass) from flight logs, by gradients through jaxquad's own model.

The method, in three stages, all on the model code the simulator uses:

1. **Equation error** (`equation_error`): the Newton-Euler equations are linear in the
   parameters. Each is multiplied by a smooth bump ``phi(t)`` a few tenths of a second long
   and integrated by parts, so that no measured signal is differentiated numerically
   (``int phi a dt = int phi'' p dt``, ``int phi J domega = -J int phi' omega dt``); the
   rotor terms are integrated exactly over each zero-order-hold interval. Weighted least
   squares on these "modulated" residuals gives the starting point in milliseconds.
2. **Output error with multiple shooting**: the logs are cut into short windows; each is
   simulated with `jaxquad.step` (RK4) from its start state under the logged rotor speeds
   (held as in the log), and the residuals against every measured channel, each divided by
   its noise level (estimated from the log), are summed over windows (batched with
   `jax.vmap`). Positive parameters live in log space. A few Adam steps (optax) from the
   measured start states are followed by Levenberg-Marquardt Gauss-Newton on the
   parameters *and* the windows' start states, the latter eliminated per window by a Schur
   complement, so that the fit costs little more than the parameters alone.
3. **Uncertainty**: the Gauss-Newton Hessian (start states marginalised) gives standard
   errors and correlations. A parameter the data cannot fix on its own (for example Izz when
   only the ratio k_torque/Izz is seen, since yaw motion alone fixes that ratio) is held at
   its prior value and the combination that *is* identified is reported instead.

`identify` runs all three; `jaxquad identify` is its command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.errors import UserError
from jaxquad.integrate import COMPILER_OPTIONS, step
from jaxquad.multirotor.params import Params, params_to_dict, write_params_toml
from jaxquad.multirotor.rotors import body_wrench, effective_rotor_speed, hover_speed
from jaxquad.multirotor.state import (
    State,
    normalize_quat,
    quat_conjugate,
    quat_multiply,
    quat_to_matrix,
)
from jaxquad.sysid.logs import ROTOR_UNITS, FlightLog, read_log

__all__ = [
    "FIT_GROUPS",
    "SCALARS",
    "FitResult",
    "Windows",
    "identify",
    "equation_error",
    "fit_names",
    "scalar_value",
    "with_scalars",
    "shooting_loss",
    "make_windows",
    "plot_fit",
    "write_fit_json",
    "add_identify_parser",
]

Array = jax.Array

# --------------------------------------------------------------------------- parameters

# Scalar parameters that can be fitted, by their names in the fit JSON.
SCALARS = (
    "k_thrust",
    "k_torque",
    "mass",
    "Ixx",
    "Iyy",
    "Izz",
    "Ixy",
    "Ixz",
    "Iyz",
    "drag_x",
    "drag_y",
    "drag_z",
    "rotor_drag_x",
    "rotor_drag_y",
    "rotor_drag_z",
    "motor_tau",
)
# --fit names and the scalars each stands for.
FIT_GROUPS: dict[str, tuple[str, ...]] = {
    "k_thrust": ("k_thrust",),
    "k_torque": ("k_torque",),
    "inertia": ("Ixx", "Iyy", "Izz"),
    "inertia_full": ("Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz"),
    "Ixx": ("Ixx",),
    "Iyy": ("Iyy",),
    "Izz": ("Izz",),
    "drag": ("drag_x", "drag_y", "drag_z"),
    "rotor_drag": ("rotor_drag_x", "rotor_drag_y", "rotor_drag_z"),
    "motor_tau": ("motor_tau",),
    "mass": ("mass",),
}
_LOG_SPACE = ("k_thrust", "k_torque", "mass", "Ixx", "Iyy", "Izz", "motor_tau")
_INERTIA = {
    "Ixx": (0, 0),
    "Iyy": (1, 1),
    "Izz": (2, 2),
    "Ixy": (0, 1),
    "Ixz": (0, 2),
    "Iyz": (1, 2),
}
_VECTOR = {"drag": ("drag_x", "drag_y", "drag_z"), "rotor_drag": FIT_GROUPS["rotor_drag"]}
# When the data fix only a combination, hold the first of these at its prior.
_FIX_PREFERENCE = ("mass", "Izz", "motor_tau", "k_torque", "Ixy", "Ixz", "Iyz", "Iyy", "Ixx")


def fit_names(spec: str | Sequence[str]) -> tuple[str, ...]:
    """Expand a --fit list ("k_thrust,k_torque,inertia") into scalar parameter names."""
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for item in items:
        if not item:
            continue
        if item not in FIT_GROUPS and item not in SCALARS:
            raise UserError(
                f"--fit: unknown parameter '{item}' (choose from {', '.join(FIT_GROUPS)}, "
                "or single entries such as Ixy or drag_z)"
            )
        for name in FIT_GROUPS.get(item, (item,)):
            if name not in out:
                out.append(name)
    if not out:
        raise UserError("--fit: no parameter named")
    return tuple(sorted(out, key=SCALARS.index))


def scalar_value(params: Params, name: str) -> float:
    """The value of one fittable scalar of an unbatched `Params`."""
    if name in _INERTIA:
        i, j = _INERTIA[name]
        return float(np.asarray(params.inertia)[i, j])
    for vec, names in _VECTOR.items():
        if name in names:
            return float(np.asarray(getattr(params, vec))[names.index(name)])
    return float(np.asarray(getattr(params, name)))


def with_scalars(params: Params, values: dict[str, Array]) -> Params:
    """`params` with some fittable scalars replaced (traceable; switches stay as they are)."""
    changes: dict[str, Array] = {}
    inertia = params.inertia
    for name, (i, j) in _INERTIA.items():
        if name in values:
            inertia = inertia.at[i, j].set(values[name]).at[j, i].set(values[name])
    if any(n in values for n in _INERTIA):
        changes["inertia"] = inertia
    for vec, names in _VECTOR.items():
        if any(n in values for n in names):
            arr = getattr(params, vec)
            for k, n in enumerate(names):
                if n in values:
                    arr = arr.at[k].set(values[n])
            changes[vec] = arr
    for name in ("k_thrust", "k_torque", "mass", "motor_tau"):
        if name in values:
            changes[name] = values[name]
    return dataclasses.replace(params, **changes)


def _switch_terms(params: Params, names: Sequence[str]) -> Params:
    """Switch on the force terms of the parameters to fit (a zero parameter is not computed)."""
    terms = params.terms
    if any(n.startswith("drag_") for n in names):
        terms = terms.replace(drag=True)
    if any(n.startswith("rotor_drag_") for n in names):
        terms = terms.replace(rotor_drag=True)
    if "motor_tau" in names:
        terms = terms.replace(motor_lag=True)
    return dataclasses.replace(params, terms=terms)


def _nominal_scale(params: Params, name: str) -> float:
    """A typical size of a parameter, for scaling and for parameters whose prior is zero."""
    m = float(np.asarray(params.mass))
    w_h = float(np.asarray(hover_speed(params)))
    if name.startswith("drag_"):
        return 0.1 * m
    if name.startswith("rotor_drag_"):
        return 0.1 * m / max(w_h, 1.0)
    if name in ("Ixy", "Ixz", "Iyz"):
        return 0.1 * float(np.trace(np.asarray(params.inertia))) / 3.0
    if name == "motor_tau":
        return 0.02
    return abs(scalar_value(params, name))


# --------------------------------------------------------------------------- log preparation

# Residual channels of the output error, in order: position, attitude, velocity, body
# rates, accelerometer; three components each.
CHANNELS = ("position", "attitude", "velocity", "rates", "accel")
# Noise floors (a noise-free log still gets finite weights), SI units.
_NOISE_FLOOR = {"position": 1e-6, "attitude": 1e-6, "velocity": 1e-5, "rates": 1e-5, "accel": 1e-4}


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    vec = aw * bv + bw * av + np.cross(av, bv)
    return np.concatenate([vec, aw * bw - np.sum(av * bv, axis=-1, keepdims=True)], axis=-1)


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def _quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors of unit quaternions (the shorter way round)."""
    q = np.where(q[..., 3:] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:])
    scale = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * scale


def _quat_exp(rotvec: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    scale = np.where(angle > 1e-12, np.sin(0.5 * angle) / np.where(angle > 1e-12, angle, 1), 0.5)
    return np.concatenate([rotvec * scale, np.cos(0.5 * angle)], axis=-1)


def _rotmat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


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


def _prepare(log: FlightLog, timing: str) -> _Prepared:
    t = np.asarray(log.t, np.float64)
    n = t.shape[0]
    dt = float(np.median(np.diff(t)))
    half = max(3, int(round(0.03 / dt)))
    w = np.asarray(log.rotor_speed, np.float64)
    if timing == "state":
        w = np.concatenate([w[1:], w[-1:]], axis=0)
    sigma: dict[str, float] = {}
    w_val, _, w_lev = _local_fit(t, w, 3, 2)
    sigma_w = _noise(w - w_val, w_lev)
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
        rel = _quat_log(_quat_mul(_quat_conj(q)[:, None, :], q[idx]))  # (N, M, 3)
        # Fit each sample's neighbourhood in its own tangent space (local rotation vectors).
        tau = t[idx] - t[:, None]
        hh = max(float(np.max(np.abs(tau))), 1e-12)
        v = (tau / hh)[..., None] ** np.arange(4)
        ginv = np.linalg.inv(np.einsum("nmd,nme->nde", v, v))
        coef = np.einsum("nde,nme,nmc->ndc", ginv, v, rel)
        sigma["attitude"] = _noise(-coef[:, 0], ginv[:, 0, 0])
        quat = _quat_mul(q, _quat_exp(coef[:, 0]))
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


# --------------------------------------------------------------------------- equation error

# Unknowns of the linear equation-error problem, in column order.
_EE_NAMES = (
    "k_thrust",
    "k_torque",
    "Ixx",
    "Iyy",
    "Izz",
    "Ixy",
    "Ixz",
    "Iyz",
    "drag_x",
    "drag_y",
    "drag_z",
    "rotor_drag_x",
    "rotor_drag_y",
    "rotor_drag_z",
)
_BASIS = []
for _name in ("Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz"):
    _e = np.zeros((3, 3))
    _i, _j = _INERTIA[_name]
    _e[_i, _j] = _e[_j, _i] = 1.0
    _BASIS.append(_e)
_BASIS = np.stack(_BASIS)  # (6, 3, 3)


def _bump(u: np.ndarray):
    """phi(u) = (1 - u^2)^4 on [-1, 1], its first two derivatives and its antiderivative."""
    inside = np.abs(u) < 1.0
    u = np.clip(u, -1.0, 1.0)
    a = 1.0 - u * u
    phi = np.where(inside, a**4, 0.0)
    d1 = np.where(inside, -8.0 * u * a**3, 0.0)
    d2 = np.where(inside, -8.0 * a**3 + 48.0 * u * u * a**2, 0.0)
    anti = u - 4 * u**3 / 3 + 6 * u**5 / 5 - 4 * u**7 / 7 + u**9 / 9
    return phi, d1, d2, anti


def _lagged(t: np.ndarray, command: np.ndarray, tau: float) -> np.ndarray:
    """Rotor speeds of a first-order lag `tau` under zero-order-hold commands, averaged over
    each interval [t_i, t_i+1) (the commands themselves when tau is 0)."""
    if tau <= 0:
        return command
    h = np.diff(t)
    decay = np.exp(-h / tau)
    mean_gain = tau / h * (1.0 - decay)  # mean of exp(-s/tau) over the interval
    out = np.empty_like(command)
    speed = command[0].copy()
    for i in range(len(h)):
        out[i] = command[i] + (speed - command[i]) * mean_gain[i]
        speed = command[i] + (speed - command[i]) * decay[i]
    out[-1] = command[-1] + (speed - command[-1]) * mean_gain[-1]
    return out


def _ee_rows(prep: _Prepared, params: Params, bump_length: float):
    """Rows A theta = y of the equation-error problem for one log, and each row's group
    (0: translation from positions, 1: rotation, 2: accelerometer)."""
    log = prep.log
    t = prep.t
    w = _lagged(
        prep.t, prep.w, float(np.asarray(params.motor_tau)) if params.terms.motor_lag else 0.0
    )
    m = float(np.asarray(params.mass))
    g = float(np.asarray(params.gravity))
    r = np.asarray(params.rotor_positions, np.float64)  # (R, 3)
    s = np.asarray(params.rotor_directions, np.float64)
    spin_inertia = float(np.asarray(params.rotor_inertia)) if params.terms.gyroscopic else 0.0
    n_unknown = len(_EE_NAMES)
    rows, ys, groups = [], [], []

    rot = _rotmat(prep.quat)  # (N, 3, 3) smoothed attitude
    v_body = np.einsum("nji,nj->ni", rot, prep.vel)  # R^T v
    w2 = w * w
    # Air velocity at each rotor and the per-rotor drag regressors (body frame).
    v_rotor = v_body[:, None, :] + np.cross(prep.omega[:, None, :], r[None])  # (N, R, 3)
    rd_force = -np.einsum("ni,nia->na", w, v_rotor)  # (N, 3): force per unit rotor_drag_a
    rd_torque = np.zeros((t.shape[0], 3, 3))  # (N, axis a, torque component)
    for a in range(3):
        h = np.zeros(v_rotor.shape)
        h[..., a] = -w * v_rotor[..., a]
        rd_torque[:, a, :] = np.sum(np.cross(r[None], h), axis=1)
    tau_k = np.stack([w2 @ r[:, 1], -(w2 @ r[:, 0]), np.zeros(t.shape[0])], axis=1)
    tau_b = np.stack([np.zeros(t.shape[0]), np.zeros(t.shape[0]), w2 @ s], axis=1)
    spin = spin_inertia * (w @ s)
    tau_gyro = np.stack([spin * prep.omega[:, 1], -spin * prep.omega[:, 0], 0 * spin], axis=1)
    e_z_world = rot[:, :, 2]  # (N, 3) thrust direction

    # Rates for the -J int phi' omega term: measured, else from consecutive attitudes.
    if log.omega is not None:
        omega_nodes, omega_mid = np.asarray(log.omega, np.float64), None
    else:
        omega_nodes = None
        q = prep.raw_quat
        omega_mid = _quat_log(_quat_mul(_quat_conj(q[:-1]), q[1:]))  # increments (N-1, 3)

    for a, b in _segments(t):
        ts = t[a:b]
        if ts[-1] - ts[0] < bump_length:
            continue
        count = int((ts[-1] - ts[0] - bump_length) / (bump_length / 3)) + 1
        centres = ts[0] + 0.5 * bump_length + (bump_length / 3) * np.arange(count)
        for c in centres:
            lo = max(a, int(np.searchsorted(t, c - 0.5 * bump_length)) - 1)
            hi = min(b, int(np.searchsorted(t, c + 0.5 * bump_length)) + 2)
            tt = t[lo:hi]
            u = 2.0 * (tt - c) / bump_length
            phi, d1, d2, anti = _bump(u)
            d1 = d1 * 2.0 / bump_length
            d2 = d2 * (2.0 / bump_length) ** 2
            trap = np.zeros_like(tt)
            trap[1:] += 0.5 * np.diff(tt)
            trap[:-1] += 0.5 * np.diff(tt)
            interval = np.diff(anti) * 0.5 * bump_length  # int phi over [t_j, t_j+1)
            sl = slice(lo, hi)
            rows_c = np.zeros((6, n_unknown))
            y_c = np.zeros(6)
            if log.has_pose:
                # m (int phi'' p + g e_z int phi) = k X_k - D X_d - rd X_rd (world frame).
                ez = e_z_world[sl]
                mid = ez[:-1] + ez[1:]
                mid /= np.linalg.norm(mid, axis=1, keepdims=True)
                dtj = np.diff(tt)
                u_mid = 0.5 * (u[:-1] + u[1:])
                phi_mid = _bump(u_mid)[0]
                simpson = (
                    dtj[:, None]
                    / 6.0
                    * (
                        phi[:-1, None] * ez[:-1]
                        + 4 * phi_mid[:, None] * mid
                        + phi[1:, None] * ez[1:]
                    )
                )
                x_k = np.sum(w2[lo : hi - 1].sum(axis=1)[:, None] * simpson, axis=0)
                lhs = m * (np.sum((trap * d2)[:, None] * log.pos[sl], axis=0))
                lhs[2] += m * g * np.sum(interval)
                rows_c[:3, 0] = x_k
                for k in range(3):
                    # drag: world force -R e_k D_k (R^T v)_k
                    rows_c[:3, 8 + k] = -np.sum(
                        (trap * phi * v_body[sl, k])[:, None] * rot[sl, :, k], axis=0
                    )
                    rows_c[:3, 11 + k] = np.sum(
                        (trap * phi * rd_force[sl, k])[:, None] * rot[sl, :, k], axis=0
                    )
                y_c[:3] = lhs
            # J (-int phi' omega) + int phi omega x J omega = k T_k + b T_b + rd T_rd + gyro.
            if omega_nodes is not None:
                d_omega = -np.sum((trap * d1)[:, None] * omega_nodes[sl], axis=0)
            else:
                u_mid = 0.5 * (u[:-1] + u[1:])
                d1_mid = _bump(u_mid)[1] * 2.0 / bump_length
                d_omega = -np.sum(d1_mid[:, None] * omega_mid[lo : hi - 1], axis=0)
            om = prep.omega[sl]
            for k_basis in range(6):
                e = _BASIS[k_basis]
                gyro = np.cross(om, om @ e.T)
                rows_c[3:, 2 + k_basis] = e @ d_omega + np.sum((trap * phi)[:, None] * gyro, 0)
            rows_c[3:, 0] = -np.sum(interval[:, None] * tau_k[lo : hi - 1], axis=0)
            rows_c[3:, 1] = -np.sum(interval[:, None] * tau_b[lo : hi - 1], axis=0)
            if log.has_pose:
                rows_c[3:, 11:14] = -np.einsum("j,jac->ca", trap * phi, rd_torque[sl])
            y_c[3:] = np.sum((trap * phi)[:, None] * tau_gyro[sl], axis=0)
            first = 0 if log.has_pose else 3
            rows.append(rows_c[first:])
            ys.append(y_c[first:])
            groups += ([0] * 3 if log.has_pose else []) + [1] * 3
    if log.accel is not None:
        # m f_B = k sum w^2 e_z - D v_B + rotor drag (body frame), sample by sample.
        n = t.shape[0]
        acc_rows = np.zeros((n, 3, n_unknown))
        acc_rows[:, 2, 0] = w2.sum(axis=1)
        if log.has_pose:
            for k in range(3):
                acc_rows[:, k, 8 + k] = -v_body[:, k]
                acc_rows[:, k, 11 + k] = rd_force[:, k]
        rows.append(acc_rows.reshape(-1, n_unknown))
        ys.append(m * np.asarray(log.accel, np.float64).reshape(-1))
        groups += [2] * (3 * n)
    if not rows:
        return np.zeros((0, n_unknown)), np.zeros(0), np.zeros(0, int)
    return np.concatenate(rows), np.concatenate(ys), np.asarray(groups)


def _ee_solve(a_mat, y, groups, theta_prior, fitted, scales):
    """Weighted least squares for the fitted unknowns; the others are held at their prior.

    Two passes: rows are weighted by each group's residual RMS from the first. A faint ridge
    toward the prior holds directions the data do not fix. Returns (theta, chi2 per row).
    """
    free = np.array([name in fitted for name in _EE_NAMES])
    known = theta_prior * ~free
    rhs = y - a_mat @ known
    cols = a_mat[:, free] * scales[free]
    prior_s = theta_prior[free] / scales[free]
    # First-pass row scale: the size of each group's known terms.
    weights = np.ones(len(y))
    sizes = {}
    for grp in np.unique(groups):
        sel = groups == grp
        sizes[grp] = np.sqrt(np.mean((np.abs(a_mat[sel]) @ np.abs(theta_prior)) ** 2)) + 1e-300
        weights[sel] = 1.0 / sizes[grp]
    first = weights.copy()
    theta = theta_prior.copy()
    chi2 = np.inf
    for _ in range(2):
        aw = cols * weights[:, None]
        yw = rhs * weights
        gram = aw.T @ aw
        # Faint, per parameter: only directions with almost no information stay at the prior.
        ridge = 1e-8 * np.diag(gram) + 1e-300
        sol = np.linalg.solve(gram + np.diag(ridge), aw.T @ yw + ridge * prior_s)
        theta = theta_prior.copy()
        theta[free] = sol * scales[free]
        res = rhs - cols @ sol
        for grp in np.unique(groups):
            sel = groups == grp
            rms = max(float(np.sqrt(np.mean(res[sel] ** 2))), 1e-7 * sizes[grp])
            weights[sel] = 1.0 / rms
        # Misfit in the first pass's fixed scale (comparable between rotor timings).
        chi2 = float(np.mean((res * first) ** 2))
    return theta, chi2


def equation_error(
    params: Params,
    logs: FlightLog | Sequence[FlightLog],
    fit: str | Sequence[str] = ("k_thrust", "k_torque", "inertia"),
    *,
    rotor_timing: str = "zoh",
    bump_length: float = 0.3,
) -> tuple[dict[str, float], list[str]]:
    """Equation-error estimate of the fitted parameters (the start of `identify`).

    Returns (values of the fitted scalars, notes). Mass and motor lag are held at their
    prior values here (the equations are linear in everything else).
    """
    logs = [logs] if isinstance(logs, FlightLog) else list(logs)
    preps = [_prepare(log, rotor_timing) for log in logs]
    values, _, notes = _equation_error(params, preps, fit_names(fit), bump_length)
    return values, notes


def _equation_error(params, preps, names, bump_length):
    prior = np.array([scalar_value(params, n) for n in _EE_NAMES])
    scales = np.array(
        [max(abs(prior[i]), _nominal_scale(params, n)) for i, n in enumerate(_EE_NAMES)]
    )
    parts = [
        _ee_rows(p, params, max(bump_length, 12 * float(np.median(np.diff(p.t))))) for p in preps
    ]
    a_mat = np.concatenate([p[0] for p in parts])
    y = np.concatenate([p[1] for p in parts])
    groups = np.concatenate([p[2] for p in parts])
    notes: list[str] = []
    if a_mat.shape[0] < 2 * len(_EE_NAMES):
        raise UserError(
            f"{preps[0].log.source}: the log is too short for the equation-error step "
            f"(needs at least a few multiples of {bump_length:g} s)"
        )
    theta, chi2 = _ee_solve(a_mat, y, groups, prior, set(names), scales)
    values = {}
    for name in names:
        if name not in _EE_NAMES:
            values[name] = scalar_value(params, name)
            continue
        v = float(theta[_EE_NAMES.index(name)])
        p0 = scalar_value(params, name)
        if name in _LOG_SPACE and not (p0 / 50 < v < p0 * 50):
            notes.append(
                f"equation error gave {name} = {v:.4g}, implausible against the prior "
                f"{p0:.4g}: starting the output-error fit from the prior"
            )
            v = p0
        if not name.startswith(("k_", "I")) and v < 0:
            v = 0.0
        values[name] = v
    return values, chi2, notes


# --------------------------------------------------------------------------- windows


@dataclasses.dataclass(frozen=True)
class Windows:
    """Multiple-shooting windows, stacked on a leading axis W (all JAX arrays).

    Attributes:
      w: (W, K, R) rotor speeds of each row, held until the next row.
      dt: (W, K-1) step lengths, s (0 on padding rows).
      pos, vel, omega, accel: (W, K, 3) measurements (0 where missing).
      quat: (W, K, 4) measured attitude (identity where missing).
      weight: (W, K, 15) 1 / noise level of each residual (0 where missing or padding).
      pos0, vel0, quat0, omega0: (W, 3|4) reference start states (smoothed measurements).
    """

    w: Array
    dt: Array
    pos: Array
    vel: Array
    quat: Array
    omega: Array
    accel: Array
    weight: Array
    pos0: Array
    vel0: Array
    quat0: Array
    omega0: Array


jax.tree_util.register_dataclass(
    Windows, data_fields=[f.name for f in dataclasses.fields(Windows)], meta_fields=[]
)

# Units of the start-state corrections z (12,): position, velocity, attitude, rates.
_Z_SCALE = np.array([1e-3] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-2] * 3)
_Z_PRIOR = 1e-6  # a faint pull of z toward the measured start (for unobserved components)


def _window_spans(preps: list[_Prepared], window: float) -> list[tuple[int, int, int]]:
    """(log index, first row, row count) of every window; consecutive windows share a row."""
    spans = []
    for li, prep in enumerate(preps):
        dt = float(np.median(np.diff(prep.t)))
        k = max(8, int(round(window / dt)) + 1)
        for a, b in _segments(prep.t):
            for s in range(a, b - k + 1, k - 1):
                spans.append((li, s, k))
    return spans


def make_windows(
    preps_or_logs, window: float = 0.4, dtype=None, max_rows: int | None = None
) -> tuple[Windows, list]:
    """Cut logs into windows of about `window` seconds (never across a time gap).

    With `max_rows`, windows evenly spread over the logs are kept, about that many rows in
    all (the equation-error start uses every row regardless).

    Returns the stacked `Windows` and, per window, (log index, first row, row count).
    """
    preps = [p if isinstance(p, _Prepared) else _prepare(p, "zoh") for p in preps_or_logs]
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    spans = _window_spans(preps, window)
    if not spans:
        raise UserError(
            f"{preps[0].log.source}: too short for one {window:g} s window of the output-error fit"
        )
    total = sum(k for _, _, k in spans)
    if max_rows is not None and total > max_rows:
        keep = max(1, int(round(len(spans) * max_rows / total)))
        picks = np.unique(np.linspace(0, len(spans) - 1, keep).round().astype(int))
        spans = [spans[i] for i in picks]
    k_max = max(k for _, _, k in spans)
    num_w = len(spans)
    r_count = preps[0].w.shape[1]
    out = {
        "w": np.zeros((num_w, k_max, r_count)),
        "dt": np.zeros((num_w, k_max - 1)),
        "pos": np.zeros((num_w, k_max, 3)),
        "vel": np.zeros((num_w, k_max, 3)),
        "quat": np.tile([0.0, 0.0, 0.0, 1.0], (num_w, k_max, 1)),
        "omega": np.zeros((num_w, k_max, 3)),
        "accel": np.zeros((num_w, k_max, 3)),
        "weight": np.zeros((num_w, k_max, 15)),
        "pos0": np.zeros((num_w, 3)),
        "vel0": np.zeros((num_w, 3)),
        "quat0": np.zeros((num_w, 4)),
        "omega0": np.zeros((num_w, 3)),
    }
    for i, (li, s, k) in enumerate(spans):
        prep, log = preps[li], preps[li].log
        rows = slice(s, s + k)
        out["w"][i, :k] = prep.w[rows]
        out["w"][i, k:] = prep.w[s + k - 1]
        out["dt"][i, : k - 1] = np.diff(prep.t[rows])
        weight = np.zeros(15)
        if log.has_pose:
            out["pos"][i, :k] = log.pos[rows]
            out["quat"][i, :k] = prep.raw_quat[rows]
            weight[0:3] = 1.0 / prep.sigma["position"]
            weight[3:6] = 1.0 / prep.sigma["attitude"]
        if log.vel is not None:
            out["vel"][i, :k] = log.vel[rows]
            weight[6:9] = 1.0 / prep.sigma["velocity"]
        if log.omega is not None:
            out["omega"][i, :k] = log.omega[rows]
            weight[9:12] = 1.0 / prep.sigma["rates"]
        if log.accel is not None:
            out["accel"][i, :k] = log.accel[rows]
            weight[12:15] = 1.0 / prep.sigma["accel"]
        out["weight"][i, :k] = weight
        out["pos0"][i] = prep.pos[s]
        out["vel0"][i] = prep.vel[s]
        out["quat0"][i] = prep.quat[s]
        out["omega0"][i] = prep.omega[s]
    return Windows(**{k: jnp.asarray(v, dtype) for k, v in out.items()}), spans


def _start_state(win: Windows, z: Array) -> State:
    """A window's start state: the reference plus the correction z[:12] in _Z_SCALE units."""
    dz = z[:12] * jnp.asarray(_Z_SCALE, z.dtype)
    half = 0.5 * dz[6:9]
    dq = normalize_quat(jnp.concatenate([half, jnp.ones((1,), z.dtype)]))
    quat = normalize_quat(quat_multiply(win.quat0, dq))
    # With motor lag the rotors' own start speeds are unknowns too (z[12:], rad/s).
    rotor = win.w[0] if z.shape[0] == 12 else win.w[0] + z[12:]
    return State(win.pos0 + dz[0:3], win.vel0 + dz[3:6], quat, win.omega0 + dz[9:12], rotor)


def _simulate(params: Params, win: Windows, z: Array, substeps: int) -> State:
    """States at the K rows of one window, simulated from its start state (RK4)."""
    w = win.w
    state0 = _start_state(win, z)

    def one(state, inputs):
        w_k, dt_k = inputs
        h = dt_k / substeps
        for _ in range(substeps):
            state = step(params, state, w_k, h)
        return state, state

    _, traj = jax.lax.scan(one, state0, (w[:-1], win.dt))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state0, traj)


def _specific_force(params: Params, state: State, command: Array) -> Array:
    rot = quat_to_matrix(state.quat)
    rotor = effective_rotor_speed(params, state.rotor_speed, command)
    force, _ = body_wrench(params, rotor, rot.T @ state.vel, state.omega)
    return force / params.mass


def _window_residuals(params: Params, win: Windows, z: Array, substeps: int) -> Array:
    """(K, 15) weighted residuals of one window: prediction minus measurement."""
    states = _simulate(params, win, z, substeps)
    q_err = jax.vmap(lambda qm, qs: quat_multiply(quat_conjugate(qm), qs))(win.quat, states.quat)
    att = 2.0 * q_err[:, :3] * jnp.where(q_err[:, 3:] < 0, -1.0, 1.0)
    acc = jax.vmap(lambda s, c: _specific_force(params, s, c))(states, win.w)
    res = jnp.concatenate(
        [
            states.pos - win.pos,
            att,
            states.vel - win.vel,
            states.omega - win.omega,
            acc - win.accel,
        ],
        axis=-1,
    )
    return res * win.weight


def shooting_loss(params: Params, windows: Windows, z: Array | None = None, substeps: int = 1):
    """Output-error loss: half the sum of squared weighted residuals over all windows.

    Differentiable with respect to every `Params` leaf (switch on a zero-valued term first)
    and the start-state corrections `z` (W, 12), or (W, 12 + R) with the rotors' start
    speeds (rad/s, for motor lag) (None: the measured start states).
    """
    if z is None:
        z = jnp.zeros((windows.w.shape[0], 12), windows.w.dtype)
    res = jax.vmap(lambda win, zz: _window_residuals(params, win, zz, substeps))(windows, z)
    return 0.5 * jnp.sum(res**2)


# --------------------------------------------------------------------------- the fit


def _coord_values(names, log, ref, scale, u) -> dict[str, Array]:
    """Parameter values of optimiser coordinates u (traceable): log space where `log`."""
    ref = jnp.asarray(ref, u.dtype)
    scale = jnp.asarray(scale, u.dtype)
    out = {}
    for i, name in enumerate(names):
        out[name] = ref[i] * jnp.exp(u[i]) if log[i] else ref[i] + scale[i] * u[i]
    if "motor_tau" in out:
        out["motor_tau"] = jnp.maximum(out["motor_tau"], 1e-4)
    return out


def _linearize_impl(base, ref, scale, windows, u, z_all, *, names, log, substeps):
    """Residuals and their forward-mode Jacobian in (u, z), reduced per window."""
    p = len(names)

    def window(win, z):
        def f(x):
            params = with_scalars(base, _coord_values(names, log, ref, scale, x[:p]))
            return _window_residuals(params, win, x[p:], substeps)

        x = jnp.concatenate([u, z])
        r, jvp = jax.linearize(f, x)
        jac = jax.vmap(jvp, out_axes=-1)(jnp.eye(x.shape[0], dtype=x.dtype))
        r_flat = r.reshape(-1)
        jac = jac.reshape(r_flat.shape[0], -1)
        ju, jz = jac[:, :p], jac[:, p:]
        return jz.T @ jz, ju.T @ jz, ju.T @ ju, jz.T @ r_flat, ju.T @ r_flat, r

    a, b, c, gz, gu, res = jax.vmap(window)(windows, z_all)
    return a, b, jnp.sum(c, 0), gz, gu, res


# One compiled function per problem shape, shared by every fit of that shape.
_linearize = jax.jit(
    _linearize_impl,
    static_argnames=("names", "log", "substeps"),
    compiler_options=COMPILER_OPTIONS,  # called at the top level only (from NumPy code)
)


@dataclasses.dataclass(frozen=True)
class _Coords:
    """Optimiser coordinates u of the fitted scalars: log space for positive ones."""

    names: tuple[str, ...]
    ref: np.ndarray  # value at u = 0
    scale: np.ndarray  # linear ones: value = ref + scale u
    log: np.ndarray  # bool

    def values(self, u: Array) -> dict[str, Array]:
        return _coord_values(self.names, tuple(bool(b) for b in self.log), self.ref, self.scale, u)

    def values_np(self, u: np.ndarray) -> np.ndarray:
        return np.where(self.log, self.ref * np.exp(u), self.ref + self.scale * u)

    def to_u(self, values: np.ndarray) -> np.ndarray:
        ref = np.where(self.log, self.ref, 1.0)
        safe = np.where(self.log, np.maximum(values, 1e-300) / ref, 1.0)
        return np.where(self.log, np.log(safe), (values - self.ref) / self.scale)

    def lower(self) -> np.ndarray:
        """Lower bounds in u (non-negative linear parameters)."""
        nonneg = np.array([not n.startswith("I") for n in self.names]) & ~self.log
        return np.where(nonneg, -self.ref / self.scale, -np.inf)


@dataclasses.dataclass(frozen=True)
class _Linear:
    """The output-error problem linearised at (u, z), as NumPy float64 arrays.

    Per window: a = Jz^T Jz (W, nz, nz), b = Ju^T Jz (W, p, nz), gz = Jz^T r (W, nz); summed
    over windows: c = Ju^T Ju (p, p), gu = Ju^T r (p,); gu_w: Ju^T r per window (W, p);
    data = r.r / 2; res (W, K, 15).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    gz: np.ndarray
    gu: np.ndarray
    gu_w: np.ndarray
    data: float
    res: np.ndarray


class _Problem:
    """The output-error fit of one set of windows: a single compiled function (the residuals
    and their forward-mode Jacobian, reduced per window) and NumPy linear algebra around it."""

    def __init__(
        self,
        base: Params,
        coords: _Coords,
        windows: Windows,
        substeps: int,
        prior,
        rotor_states: bool = False,
    ):
        self.base, self.coords, self.windows, self.substeps = base, coords, windows, substeps
        self.u_prior, self.u_prior_weight = (np.asarray(x, np.float64) for x in prior)
        self.num_w = windows.w.shape[0]
        self.p = len(coords.names)
        self.n_residuals = int(np.count_nonzero(np.asarray(windows.weight)))
        self.dtype = windows.w.dtype
        self.lower = coords.lower()
        # Unknowns per window: the start-state corrections, and the rotor speeds at the start
        # when the rotors lag their commands.
        self.nz = 12 + (windows.w.shape[-1] if rotor_states else 0)
        self.z_prior = np.full(self.nz, _Z_PRIOR)
        self.evaluations = 0

    def params(self, u: Array) -> Params:
        return with_scalars(self.base, self.coords.values(u))

    def linearize(self, u: np.ndarray, z: np.ndarray) -> _Linear:
        self.evaluations += 1
        c = self.coords
        out = _linearize(
            self.base,
            jnp.asarray(c.ref, self.dtype),
            jnp.asarray(c.scale, self.dtype),
            self.windows,
            jnp.asarray(u, self.dtype),
            jnp.asarray(z, self.dtype),
            names=c.names,
            log=tuple(bool(b) for b in c.log),
            substeps=self.substeps,
        )
        a, b, c, gz, gu, res = (np.asarray(x, np.float64) for x in out)
        data = 0.5 * float(np.sum(res**2))
        if not np.isfinite(data):
            data = np.inf
        return _Linear(a, b, c, gz, gu.sum(0), gu, data, res)

    def loss(self, u: np.ndarray, z: np.ndarray, lin: _Linear, use_prior: bool = True) -> float:
        """Data loss plus the faint pulls on the start states and (optionally) parameters."""
        total = lin.data + 0.5 * float(np.sum(self.z_prior * z**2))
        if use_prior:
            total += 0.5 * float(np.sum(self.u_prior_weight * (u - self.u_prior) ** 2))
        return total

    def solve(self, lin: _Linear, u, z, lam: float, free: np.ndarray, use_prior: bool = True):
        """Levenberg-Marquardt step (du, dz), the start states eliminated window by window."""
        eye = np.eye(self.nz)
        a = lin.a + np.diag(self.z_prior)
        a_l = a + lam * (a * eye) + 1e-12 * eye
        gz = lin.gz + self.z_prior * z
        a_inv_bt = np.linalg.solve(a_l, np.swapaxes(lin.b, 1, 2))  # (W, nz, p)
        a_inv_gz = np.linalg.solve(a_l, gz[..., None])[..., 0]  # (W, nz)
        s = lin.c - np.einsum("wpi,wiq->pq", lin.b, a_inv_bt)
        rhs = lin.gu - np.einsum("wpi,wi->p", lin.b, a_inv_gz)
        if use_prior:
            s = s + np.diag(self.u_prior_weight)
            rhs = rhs + self.u_prior_weight * (u - self.u_prior)
        s = s + lam * np.diag(np.diag(s))
        du = np.zeros(self.p)
        idx = np.nonzero(free)[0]
        du[idx] = -np.linalg.solve(s[np.ix_(idx, idx)], rhs[idx])
        dz = -(a_inv_gz + np.einsum("wip,p->wi", a_inv_bt, du))
        return du, dz

    def hessian(self, lin: _Linear, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Data-only Gauss-Newton Hessian of u, the start states marginalised (p, p), and
        each window's score (gradient of its loss in u, window unknowns eliminated) (W, p)."""
        a = lin.a + np.diag(self.z_prior)
        a_inv_bt = np.linalg.solve(a, np.swapaxes(lin.b, 1, 2))
        hess = lin.c - np.einsum("wpi,wiq->pq", lin.b, a_inv_bt)
        gz = lin.gz + self.z_prior * z
        scores = lin.gu_w - np.einsum("wiq,wi->wq", a_inv_bt, gz)
        return hess, scores


def _levenberg_marquardt(problem, u, z, lin, free, max_iterations, report, history, tol=1e-10):
    """Levenberg-Marquardt from (u, z); returns (u, z, lin, iterations)."""
    lam = 1e-3
    loss = problem.loss(u, z, lin)
    iterations = 0
    for it in range(max_iterations):
        improved = False
        for _ in range(10):
            du, dz = problem.solve(lin, u, z, lam, free)
            u_new = np.maximum(u + du, problem.lower)
            z_new = z + dz
            lin_new = problem.linearize(u_new, z_new)
            new = problem.loss(u_new, z_new, lin_new)
            if np.isfinite(new) and new <= loss:
                improved = True
                break
            lam *= 4.0
        iterations = it + 1
        if not improved:
            break
        change = loss - new
        step_size = float(np.max(np.abs(u_new - u)))
        u, z, lin, loss = u_new, z_new, lin_new, new
        lam = max(lam / 3.0, 1e-9)
        history.append(("gauss-newton", 2.0 * lin.data / max(problem.n_residuals, 1)))
        report("gauss-newton", it + 1, max_iterations, history[-1][1])
        if (change <= tol * max(loss, 1e-300) and step_size < 1e-6) or step_size < 1e-10:
            break
    return u, z, lin, iterations


def _adam(problem, u, z, steps, report, history, learning_rate=0.01):
    """Adam (optax) on the parameters alone, windows started from the measured states."""
    import optax

    lin = problem.linearize(u, z)
    if steps <= 0:
        return u, lin, 0
    opt = optax.adam(optax.exponential_decay(learning_rate, steps, 0.1))
    state = opt.init(jnp.asarray(u))
    best = (problem.loss(u, z, lin, use_prior=False), u, lin)
    for i in range(steps):
        grad = jnp.asarray(np.where(np.isfinite(lin.gu), lin.gu, 0.0))
        updates, state = opt.update(grad, state)
        u = np.maximum(u + np.asarray(updates, np.float64), problem.lower)
        lin = problem.linearize(u, z)
        loss = problem.loss(u, z, lin, use_prior=False)
        if loss < best[0]:
            best = (loss, u, lin)
        history.append(("adam", 2.0 * lin.data / max(problem.n_residuals, 1)))
        report("adam", i + 1, steps, history[-1][1])
    return best[1], best[2], steps


# Directions of the (diagonally scaled) Hessian with less information than this, relative
# to the best determined one, carry none: their variance is reported as _NO_INFORMATION.
_NULL_RTOL = 1e-10
_NO_INFORMATION = 1e20


def _covariance(hess: np.ndarray, s2: float, meat: np.ndarray | None = None) -> np.ndarray:
    """s2 H^-1, or with `meat` M the sandwich H^-1 M H^-1, through the eigen-decomposition:
    directions with (almost) no information get a huge variance instead of a pseudo-
    inverse's zero (or the sandwich's numerical noise)."""
    d = np.sqrt(np.clip(np.diag(hess), 1e-300, None))
    evals, evecs = np.linalg.eigh(hess / np.outer(d, d))
    good = evals > _NULL_RTOL * max(evals.max(), 1e-300)
    v_good, v_null = evecs[:, good], evecs[:, ~good]
    h_inv = (v_good / evals[good]) @ v_good.T  # in the scaled coordinates
    if meat is None:
        cov = s2 * h_inv
    else:
        cov = h_inv @ (meat / np.outer(d, d)) @ h_inv
    cov = cov + _NO_INFORMATION * v_null @ v_null.T
    return cov / np.outer(d, d)


@dataclasses.dataclass
class FitResult:
    """What `identify` found.

    Attributes:
      params: the fitted vehicle (a `Params`, ready for `rollout` or `write_params_toml`).
      fitted: scalar names the fit was asked for (``Ixx``.. for the inertia entries).
      held: those held at their prior because the data fix only a combination of them.
      values: fitted value of each name in `fitted`.
      stderr: standard error of each (None where the data carry no information).
      correlation: correlation matrix of the free parameters, ``{a: {b: r_ab}}``.
      identifiable: identifiable combinations (e.g. ``"k_torque/Izz"``) and their values;
        `identifiable_stderr` their standard errors.
      notes: plain-language remarks (what was held, what was assumed, warnings).
      loss: mean squared normalised residual at the optimum (about 1 when the model and the
        estimated noise levels fit).
      iterations, seconds: optimiser iterations (Adam and Gauss-Newton) and wall time.
      history: (stage, loss) per iteration. equation_error: the starting values.
      noise: per log, the noise level estimated for each measured channel.
      rotor_timing: how rotor speed rows were aligned ("zoh" or "state").
    """

    params: Params
    fitted: tuple[str, ...]
    held: tuple[str, ...]
    values: dict[str, float]
    stderr: dict[str, float | None]
    correlation: dict[str, dict[str, float]]
    identifiable: dict[str, float]
    identifiable_stderr: dict[str, float | None]
    notes: list[str]
    loss: float
    iterations: int
    seconds: float
    history: list[tuple[str, float]]
    equation_error: dict[str, float]
    noise: list[dict[str, float]]
    rotor_timing: str
    sources: list[str]
    predictions: list[dict[str, np.ndarray]] = dataclasses.field(repr=False, default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The fit JSON of docs/identification.md (fitted keys under parameter-file names)."""
        p = params_to_dict(self.params)
        out: dict[str, Any] = {
            "k_thrust": p["k_thrust"],
            "k_torque": p["k_torque"],
            "inertia": p["inertia"],
        }
        if "mass" in self.fitted:
            out["mass"] = p["mass"]
        if any(n.startswith("drag_") for n in self.fitted):
            out["drag"] = p["drag"]
        if any(n.startswith("rotor_drag_") for n in self.fitted):
            out["rotor_drag"] = p["rotor_drag"]
        if "motor_tau" in self.fitted:
            out["motor_tau"] = p["motor_tau"]
        relative = {
            n: (None if s is None or self.values[n] == 0 else s / abs(self.values[n]))
            for n, s in self.stderr.items()
        }
        out.update(
            {
                "stderr": self.stderr,
                "relative_stderr": relative,
                "correlation": self.correlation,
                "identifiable": self.identifiable,
                "identifiable_stderr": self.identifiable_stderr,
                "held_at_prior": list(self.held),
                "fitted": list(self.fitted),
                "notes": self.notes,
                "loss": self.loss,
                "iterations": self.iterations,
                "seconds": self.seconds,
                "equation_error": self.equation_error,
                "noise": self.noise,
                "rotor_timing": self.rotor_timing,
                "logs": self.sources,
            }
        )
        return out


def _combination(a: str, b: str, ratio: float) -> tuple[str, float]:
    """Name and exponent r of the combination a / b^r (r rounded as in the name)."""
    if abs(ratio - 1.0) < 0.15:
        return f"{a}/{b}", 1.0
    if abs(ratio + 1.0) < 0.15:
        return f"{a}*{b}", -1.0
    r = float(f"{ratio:.2g}")
    return f"{a}/{b}^{r:g}", r


def identify(
    params: Params,
    logs: FlightLog | Sequence[FlightLog],
    fit: str | Sequence[str] = ("k_thrust", "k_torque", "inertia"),
    *,
    window: float = 0.4,
    rotor_timing: str = "auto",
    adam_steps: int = 10,
    max_iterations: int = 30,
    max_rows: int | None = 12000,
    identifiable_rtol: float = 0.1,
    hold_rtol: float = 0.5,
    progress: Callable[[str, int, int, float], None] | None = None,
) -> FitResult:
    """Fit vehicle parameters to flight logs (equation error, then multiple-shooting output
    error, then uncertainty); see the module docstring.

    Args:
      params: the prior vehicle: known parameters (mass, geometry, ...) and the starting
        point of the fitted ones. Computed in its dtype (float64 recommended).
      logs: one or several `FlightLog` of the same vehicle, fitted jointly.
      fit: --fit names: k_thrust, k_torque, inertia (diagonal), inertia_full, Ixx, Iyy, Izz,
        drag, rotor_drag, motor_tau, mass.
      window: multiple-shooting window length, s.
      rotor_timing: "zoh" (row i holds on [t_i, t_(i+1)), the log format's rule), "state"
        (row i is what acted over [t_(i-1), t_i), as in a simulated trajectory) or "auto"
        (whichever explains the data clearly better; "zoh" when in doubt).
      adam_steps: Adam steps on the parameters from the measured start states before
        Gauss-Newton (0 to skip).
      max_iterations: Levenberg-Marquardt iterations at most.
      max_rows: log rows used by the output-error fit at most (None: all), in windows spread
        evenly over the logs; the cost of each iteration grows with it.
      identifiable_rtol: a parameter whose relative standard error exceeds this is reported as
        poorly determined, with the combinations of parameters the data do fix.
      hold_rtol: one whose relative standard error exceeds this (the data cannot separate it
        from the others) is held at its prior value; the combination is what to use.
      progress: called as ``progress(stage, i, n, loss)`` while it runs.

    Returns:
      A `FitResult`.
    """
    start_time = time.perf_counter()
    report = progress or (lambda *a: None)
    logs = [logs] if isinstance(logs, FlightLog) else list(logs)
    names = fit_names(fit)
    if rotor_timing not in ("zoh", "state", "auto"):
        raise UserError(f"--rotor-timing {rotor_timing}: choose zoh, state or auto")
    for log in logs:
        if log.num_rotors != params.num_rotors:
            raise UserError(
                f"{log.source}: {log.num_rotors} rotor columns but the vehicle has "
                f"{params.num_rotors} rotors"
            )
        if not log.has_pose and any(n.startswith(("drag_", "rotor_drag_")) for n in names):
            raise UserError(
                f"{log.source}: --fit drag/rotor_drag needs positions and attitude in the log "
                "(an IMU alone does not show the air velocity)"
            )
    dtype = params.mass.dtype
    notes: list[str] = []
    if dtype != jnp.float64:
        notes.append("computed in float32: enable float64 (jax_enable_x64) for full precision")

    # 1. Equation error (and the rotor timing, when asked to choose).
    report("equation error", 0, 1, float("nan"))
    timing = "zoh" if rotor_timing == "auto" else rotor_timing
    preps = [_prepare(log, timing) for log in logs]
    ee_values, chi2, ee_notes = _equation_error(params, preps, names, 0.3)
    if rotor_timing == "auto":
        preps_s = [_prepare(log, "state") for log in logs]
        ee_s, chi2_s, notes_s = _equation_error(params, preps_s, names, 0.3)
        if chi2_s < 0.8 * chi2:
            timing, preps, ee_values, ee_notes = "state", preps_s, ee_s, notes_s
            notes.append(
                "rotor speeds read as the speed over the interval ending at each row (as in a "
                "simulated trajectory), which explains the data better than the zero-order "
                "hold from each row"
            )
    notes += ee_notes
    report("equation error", 1, 1, chi2)

    for v_name, v0 in ee_values.items():
        if v_name in ("k_thrust",) and not (0.05 < v0 / scalar_value(params, v_name) < 20):
            notes.append(
                f"k_thrust from the log is {v0 / scalar_value(params, v_name):.3g} x the prior: "
                "are the rotor speeds in rpm (--rotor-units rpm)?"
            )

    # 2. Output error with multiple shooting.
    base = _switch_terms(params, names)
    start = {n: ee_values[n] for n in names}
    if "motor_tau" in names and start["motor_tau"] <= 0:
        start["motor_tau"] = 0.02
    ref = np.array([start[n] if n in _LOG_SPACE else scalar_value(params, n) for n in names])
    scale = np.array([_nominal_scale(params, n) for n in names])
    coords = _Coords(names, ref, scale, np.array([n in _LOG_SPACE for n in names]))
    prior_values = np.array([scalar_value(params, n) for n in names])
    if "motor_tau" in names and prior_values[names.index("motor_tau")] <= 0:
        prior_values[names.index("motor_tau")] = 0.02
    u_prior = coords.to_u(prior_values)
    prior_sigma = np.where(coords.log, 2.0, 10.0)
    windows, spans = make_windows(preps, window, dtype, max_rows)
    num_all = len(_window_spans(preps, window))
    if len(spans) < num_all:
        notes.append(
            f"the output-error fit used {len(spans)} of the {num_all} windows of {window:g} s, "
            f"spread evenly over the logs (max_rows {max_rows})"
        )
    dt_max = float(jnp.max(windows.dt))
    substeps = max(1, int(math.ceil(dt_max / 0.005 - 1e-9)))
    problem = _Problem(
        base,
        coords,
        windows,
        substeps,
        (u_prior, 1.0 / prior_sigma**2),
        rotor_states=base.terms.motor_lag,
    )
    u = coords.to_u(np.array([start[n] for n in names]))
    z = np.zeros((problem.num_w, problem.nz))
    history: list[tuple[str, float]] = []
    u, lin, adam_iterations = _adam(problem, u, z, adam_steps, report, history)
    free = np.ones(len(names), bool)
    u, z, lin, lm_iterations = _levenberg_marquardt(
        problem, u, z, lin, free, max_iterations, report, history
    )
    iterations = adam_iterations + lm_iterations

    # 3. Uncertainty and identifiability.
    n_free_states = problem.nz * problem.num_w
    dof = max(problem.n_residuals - len(names) - n_free_states, 1)

    def covariance(lin, free):
        """Covariance of u (zero rows and columns for held parameters) and the data loss.

        The sandwich estimate H^-1 (sum_w g_w g_w^T) H^-1 over window scores g_w: residuals
        correlated within a window (rotor speed noise acts as process noise) and noise
        levels estimated from the log do not make it overconfident. With few windows, the
        Gauss-Newton estimate s^2 H^-1 instead.
        """
        sub = np.ix_(free, free)
        hess, scores = problem.hessian(lin, z)
        cov = np.zeros((len(names), len(names)))
        k = int(free.sum())
        if problem.num_w >= 2 * k + 2:
            g = scores[:, free]
            meat = g.T @ g * problem.num_w / (problem.num_w - k)
            cov[sub] = _covariance(hess[sub], 1.0, meat)
        else:
            cov[sub] = _covariance(hess[sub], 2.0 * lin.data / dof)
        return cov, lin.data

    def relative(cov, u):
        """The covariance in relative changes of every parameter (log space for positive
        ones; linear ones relative to their size or typical scale)."""
        values = coords.values_np(np.asarray(u))
        t = np.where(coords.log, 1.0, scale / np.maximum(np.abs(values), scale))
        return cov * np.outer(t, t)

    def relative_se(cov, u):
        return np.sqrt(np.clip(np.diag(relative(cov, u)), 0, None))

    cov, data_loss = covariance(lin, free)
    cov_unconstrained = cov
    held: list[str] = []
    identifiable: dict[str, float] = {}
    identifiable_se: dict[str, float | None] = {}
    order = [names.index(n) for n in _FIX_PREFERENCE if n in names]
    settled = ~free.copy()  # parameters already reported on
    combinations: dict[str, tuple[int, int, float]] = {}  # name: (i, j, r) for p_i / p_j^r
    for _ in range(len(names)):
        rse = relative_se(cov, u)
        rse[settled | ~free] = 0.0
        worst = int(np.argmax(rse))
        if rse[worst] <= identifiable_rtol:
            break
        # The least determined direction among the parameters not yet reported on, and the
        # parameters that move along it.
        open_ = free & ~settled
        cov_rel = relative(cov, u)
        _, evecs = np.linalg.eigh(cov_rel[np.ix_(open_, open_)])
        direction = np.zeros(len(names))
        direction[open_] = evecs[:, -1]
        members = [i for i in range(len(names)) if open_[i] and abs(direction[i]) > 0.25]
        if worst not in members:
            members.append(worst)
        chosen = next((i for i in order if i in members), worst)
        # Combinations are reported for positive (log-space) parameters, where the data fix
        # the combination clearly better than the parameters themselves.
        others = []
        for i in members:
            if i == chosen or not (coords.log[i] and coords.log[chosen]):
                continue
            c = np.zeros(len(names))
            c[i], c[chosen] = 1.0, -direction[i] / direction[chosen]
            combo_se = math.sqrt(max(float(c @ cov @ c), 0.0))
            if combo_se < min(0.5 * rse[i], 0.5 * rse[worst], identifiable_rtol):
                others.append(i)
        combos_of = {
            i: _combination(names[i], names[chosen], direction[i] / direction[chosen])
            for i in others
        }
        labels = {i: combos_of[i][0] for i in others}
        ratios = {i: combos_of[i][1] for i in others}
        rse_chosen = relative_se(cov, u)[chosen]
        hold = rse_chosen > hold_rtol
        group = ", ".join(names[i] for i in [chosen, *others])
        combos = ", ".join(labels.values())
        if hold:
            held.append(names[chosen])
            free[chosen] = False
            u = u.copy()
            u[chosen] = u_prior[chosen]
            lin = problem.linearize(u, z)
            u, z, lin, extra = _levenberg_marquardt(
                problem, u, z, lin, free, max_iterations, report, history
            )
            iterations += extra
            cov, data_loss = covariance(lin, free)
            what = (
                f"{group} are not separately identifiable from these logs"
                if others
                else f"{names[chosen]} is not identifiable from these logs"
            )
            notes.append(
                f"{what} (relative standard error of {names[chosen]} {rse_chosen:.2g}): "
                f"{names[chosen]} is held at its prior {prior_values[chosen]:.6g}"
                + (f"; the data fix {combos}" if others else "")
            )
        else:
            what = (
                f"{group} are only weakly separated by these logs"
                if others
                else f"{names[chosen]} is poorly determined by these logs"
            )
            notes.append(
                f"{what} (relative standard error of {names[worst]} {rse[worst]:.2g})"
                + (f"; the data fix {combos} much better" if others else "")
            )
        for i in others:
            combinations[labels[i]] = (i, chosen, ratios[i])
        # The rest of the direction's members are looked at again, on their own.
        for i in [chosen, *others]:
            settled[i] = True

    values_u = np.asarray(u)
    values = coords.values_np(values_u)
    se_u = np.sqrt(np.clip(np.diag(cov), 0, None))
    se = np.where(coords.log, values * se_u, scale * se_u)
    stderr: dict[str, float | None] = {}
    for i, n in enumerate(names):
        if free[i]:
            stderr[n] = float(se[i])
        else:
            # The data alone: the standard error before the parameter was held.
            s_u = math.sqrt(max(cov_unconstrained[i, i], 0.0))
            s = values[i] * s_u if coords.log[i] else scale[i] * s_u
            stderr[n] = float(s) if np.isfinite(s) and s_u < 1e3 else None
    fi = [i for i in range(len(names)) if free[i]]
    d = np.sqrt(np.clip(np.diag(cov)[fi], 1e-300, None))
    with np.errstate(over="ignore", invalid="ignore"):
        corr = np.nan_to_num(cov[np.ix_(fi, fi)] / np.outer(d, d))
    correlation = {
        names[i]: {names[j]: float(np.clip(corr[a, b], -1, 1)) for b, j in enumerate(fi)}
        for a, i in enumerate(fi)
    }
    # The yaw authority k_torque/Izz is always worth reporting; all from the final fit.
    if "k_torque" in names and "Izz" in names:
        combinations.setdefault("k_torque/Izz", (names.index("k_torque"), names.index("Izz"), 1.0))
    for label, (i, j, r) in combinations.items():
        c = np.zeros(len(names))
        c[i], c[j] = 1.0, -r
        identifiable[label] = float(values[i] / values[j] ** r)
        se_log = math.sqrt(max(float(c @ cov @ c), 0.0))
        # Both held at their priors: the data said nothing about this one either.
        known = free[i] or free[j]
        identifiable_se[label] = float(se_log * identifiable[label]) if known else None
    fitted_params = with_scalars(
        base, {n: jnp.asarray(values[i], dtype) for i, n in enumerate(names)}
    )
    num_rows = problem.n_residuals
    result = FitResult(
        params=fitted_params,
        fitted=names,
        held=tuple(held),
        values={n: float(values[i]) for i, n in enumerate(names)},
        stderr=stderr,
        correlation=correlation,
        identifiable=identifiable,
        identifiable_stderr=identifiable_se,
        notes=notes,
        loss=float(2.0 * data_loss / max(num_rows, 1)),
        iterations=iterations,
        seconds=0.0,
        history=history,
        equation_error={n: float(v) for n, v in ee_values.items()},
        noise=[dict(p.sigma, rotor_speed=p.sigma_w) for p in preps],
        rotor_timing=timing,
        sources=[log.source for log in logs],
    )
    result.predictions = _predictions(problem, lin, spans, preps)
    result.seconds = time.perf_counter() - start_time
    return result


def _predictions(problem, lin, spans, preps) -> list[dict[str, np.ndarray]]:
    """Per log, the windows' simulated measurements on the log's rows (NaN where the channel
    is not measured or no window covers the row): measurement plus residual."""
    win = problem.windows
    weight = np.asarray(win.weight, np.float64)
    safe = np.where(weight > 0, weight, 1.0)
    delta = np.where(weight > 0, lin.res / safe, np.nan)
    meas = {k: np.asarray(getattr(win, k), np.float64) for k in ("pos", "vel", "omega", "accel")}
    pred_q = _quat_mul(np.asarray(win.quat, np.float64), _quat_exp(delta[..., 3:6]))
    channels = {
        "pos": meas["pos"] + delta[..., 0:3],
        "quat": pred_q,
        "vel": meas["vel"] + delta[..., 6:9],
        "omega": meas["omega"] + delta[..., 9:12],
        "accel": meas["accel"] + delta[..., 12:15],
    }
    out = []
    for prep in preps:
        n = prep.t.shape[0]
        out.append({k: np.full((n, v.shape[-1]), np.nan) for k, v in channels.items()})
    for i, (li, s, k) in enumerate(spans):
        rows = slice(s, s + k - 1)  # the last row starts the next window
        for key, value in channels.items():
            out[li][key][rows] = value[i, : k - 1]
    return out


# --------------------------------------------------------------------------- output


def write_fit_json(result: FitResult, path: str | Path) -> None:
    """Write the fit JSON (atomically)."""
    path = Path(path)
    text = json.dumps(_finite(result.to_dict()), indent=2) + "\n"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        raise UserError(f"--out {path}: cannot write ({exc.strerror or exc})") from None


def _finite(obj):
    """JSON-safe copy: non-finite floats become null."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def plot_fit(result: FitResult, logs: Sequence[FlightLog], path: str | Path) -> None:
    """Measured against predicted states of the first log, and the loss per iteration."""
    from jaxquad.sysid.logs import _euler_of

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UserError("--plot needs matplotlib: pip install 'jaxquad[plot]'") from None
    log, pred = logs[0], result.predictions[0]
    t = log.t
    panels = []
    if log.has_pose:
        panels.append(("position [m]", log.pos, pred["pos"], "xyz"))
        deg = 180.0 / np.pi
        e_pred = np.full_like(pred["pos"], np.nan)
        ok = np.all(np.isfinite(pred["quat"]), axis=1)
        e_pred[ok] = _euler_of(pred["quat"][ok]) * deg
        euler = ("roll", "pitch", "yaw")
        panels.append(("roll, pitch, yaw [deg]", _euler_of(log.quat) * deg, e_pred, euler))
        panels.append(("velocity [m/s]", log.vel, pred["vel"], ("vx", "vy", "vz")))
    panels.append(("body rates [rad/s]", log.omega, pred["omega"], "pqr"))
    if log.accel is not None:
        panels.append(("specific force [m/s^2]", log.accel, pred["accel"], ("ax", "ay", "az")))
    fig, axes = plt.subplots(len(panels) + 1, 1, figsize=(12, 2.6 * (len(panels) + 1)))
    fig.set_layout_engine("constrained")
    for ax, (label, meas, prd, comps) in zip(axes, panels, strict=False):
        for c in range(3):
            color = f"C{c}"
            if meas is not None:
                ax.plot(t, meas[:, c], ".", color=color, ms=1.5, alpha=0.35)
            ax.plot(t, prd[:, c], "-", color=color, lw=1.0, label=f"{comps[c]} predicted")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small", ncol=3)
    axes[len(panels) - 1].set_xlabel("t [s]  (dots: measured; lines: each window simulated)")
    ax = axes[-1]
    losses = np.array([h[1] for h in result.history])
    stages = [h[0] for h in result.history]
    if losses.size:
        idx = np.arange(1, losses.size + 1)
        for stage, color, label in (
            ("adam", "C1", "Adam (measured start states)"),
            ("gauss-newton", "C0", "Gauss-Newton (start states fitted)"),
        ):
            sel = np.array([s == stage for s in stages])
            if sel.any():
                ax.semilogy(idx[sel], losses[sel], "o-", color=color, ms=3, label=label)
        ax.legend(fontsize="small")
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean sq. normalised residual")
    ax.grid(True, alpha=0.3)
    parts = [f"{n} = {v:.5g}" for n, v in result.values.items()]
    fig.suptitle(f"jaxquad identify: {Path(log.source).name}\n" + ", ".join(parts), fontsize=9)
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise UserError(f"--plot {path}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------- command line


class _Progress:
    """Progress on stderr: a tqdm bar on a terminal when tqdm is installed, else one line per
    stage."""

    def __init__(self, total: int, enabled: bool):
        self.enabled = enabled
        self.bar = None
        self.stage = None
        if not enabled:
            return
        try:
            from tqdm import tqdm
        except ImportError:
            tqdm = None
        if tqdm is not None and sys.stderr.isatty():
            self.bar = tqdm(total=total, file=sys.stderr, desc="identify", leave=False)

    def __call__(self, stage: str, i: int, n: int, loss: float) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            if stage != "equation error" or i == 1:
                self.bar.update(1)
            self.bar.set_description(f"identify: {stage}")
            if math.isfinite(loss):
                self.bar.set_postfix_str(f"loss {loss:.6g}")
            return
        if stage != self.stage or i == n:
            self.stage = stage
            print(f"jaxquad identify: {stage} {i}/{n} loss {loss:.6g}", file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def add_identify_parser(sub: Any) -> None:
    """Add the `identify` subcommand to an argparse subparsers object."""
    from jaxquad.cli.options import integer, number

    p = sub.add_parser(
        "identify",
        help="fit k_thrust, k_torque, the inertia (...) to flight logs",
        description="Fit vehicle parameters to one or more flight logs (CSV or NPZ with the "
        "trajectory column names: t, w1..wR and x, y, z, qx, qy, qz, qw [vx, vy, vz, p, q, r] "
        "or the IMU columns ax, ay, az, p, q, r; rotor speeds held from each row to the next) "
        "by equation error, then multiple-shooting output error through jaxquad's model, and "
        "report standard errors, correlations and which combinations the data identify. "
        "Computes in float64.",
    )
    p.add_argument("logs", metavar="LOG", nargs="+", type=Path, help="flight log, .csv or .npz")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--preset", metavar="NAME", help="prior vehicle: a preset (default seed004)")
    group.add_argument(
        "--params", metavar="FILE", type=Path, help="prior vehicle: a parameter file, TOML/JSON"
    )
    p.add_argument(
        "--fit",
        metavar="LIST",
        default="k_thrust,k_torque,inertia",
        help="comma-separated parameters to fit: " + ", ".join(FIT_GROUPS) + " (inertia is "
        "the diagonal, inertia_full all six entries; default k_thrust,k_torque,inertia); the "
        "others are known",
    )
    p.add_argument("--out", metavar="FIT.json", type=Path, required=True, help="fit JSON")
    p.add_argument(
        "--params-out", metavar="FILE.toml", type=Path, help="also write the fitted vehicle"
    )
    p.add_argument(
        "--plot", metavar="FIT.png", type=Path, help="plot measured vs predicted states and loss"
    )
    p.add_argument(
        "--rotor-units", choices=list(ROTOR_UNITS), default="rad/s", help="unit of w1..wR"
    )
    p.add_argument(
        "--rotor-timing",
        choices=["auto", "zoh", "state"],
        default="auto",
        help="zoh: row i holds on [t_i, t_i+1) (the log format); state: row i acted over "
        "[t_i-1, t_i) (a simulated trajectory); auto (default): the one that fits clearly "
        "better, else zoh",
    )
    p.add_argument(
        "--window",
        metavar="S",
        type=number("positive"),
        default=0.4,
        help="multiple-shooting window length, s (default 0.4)",
    )
    p.add_argument(
        "--max-iterations",
        metavar="N",
        type=integer(0),
        default=30,
        help="Gauss-Newton iterations at most (default 30)",
    )
    p.add_argument(
        "--adam-steps",
        metavar="N",
        type=integer(0),
        default=10,
        help="Adam steps before Gauss-Newton (default 10)",
    )
    p.add_argument(
        "--max-rows",
        metavar="N",
        type=integer(0),
        default=12000,
        help="log rows the output-error fit uses at most, in windows spread over the logs "
        "(default 12000; 0: all)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=_cmd_identify)


def _cmd_identify(args: argparse.Namespace) -> int:
    if args.out.suffix.lower() != ".json":
        raise UserError(f"--out {args.out}: the fit must end in .json")
    if args.params_out is not None and args.params_out.suffix.lower() not in (".toml", ".json"):
        raise UserError(f"--params-out {args.params_out}: must end in .toml or .json")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UserError(f"--plot {args.plot}: plot file must end in .png")
    names = fit_names(args.fit)
    jax.config.update("jax_enable_x64", True)
    from jaxquad.multirotor.params import PRESETS, load_params, preset

    if args.params is not None:
        params = load_params(args.params, dtype=jnp.float64)
    else:
        name = args.preset or "seed004"
        if name not in PRESETS:
            raise UserError(f"--preset {name}: unknown preset (available: {', '.join(PRESETS)})")
        params = preset(name, dtype=jnp.float64)
    logs = [read_log(p, params.num_rotors, rotor_units=args.rotor_units) for p in args.logs]
    progress = _Progress(1 + args.adam_steps + args.max_iterations, not args.quiet)
    try:
        result = identify(
            params,
            logs,
            names,
            window=args.window,
            rotor_timing=args.rotor_timing,
            adam_steps=args.adam_steps,
            max_iterations=args.max_iterations,
            max_rows=args.max_rows or None,
            progress=progress,
        )
    finally:
        progress.close()
    write_fit_json(result, args.out)
    if args.params_out is not None:
        try:
            if args.params_out.suffix.lower() == ".toml":
                write_params_toml(result.params, args.params_out)
            else:
                values = params_to_dict(result.params)
                if math.isinf(values["rotor_speed_max"]):
                    del values["rotor_speed_max"]  # unbounded, the default; JSON has no inf
                text = json.dumps(values, indent=2)
                args.params_out.write_text(text + "\n", encoding="utf-8")
        except OSError as exc:
            raise UserError(
                f"--params-out {args.params_out}: cannot write ({exc.strerror or exc})"
            ) from None
    if args.plot is not None:
        plot_fit(result, logs, args.plot)
    if not args.quiet:
        summary = ", ".join(
            f"{n} {v:.6g} +/- {result.stderr[n]:.2g}"
            if result.stderr[n] is not None
            else f"{n} {v:.6g}"
            for n, v in result.values.items()
        )
        print(f"jaxquad identify: {summary} ({result.seconds:.1f} s)", file=sys.stderr)
        for note in result.notes:
            print(f"jaxquad identify: note: {note}", file=sys.stderr)
    return 0
