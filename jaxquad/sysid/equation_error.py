"""Equation error: the Newton-Euler equations, linear in the parameters, multiplied by smooth
bumps and integrated by parts so that no measured signal is differentiated numerically;
weighted least squares on these modulated residuals gives the fit's starting point."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from jaxquad import _np_quat
from jaxquad.errors import UserError
from jaxquad.multirotor.params import Params
from jaxquad.sysid.logs import FlightLog
from jaxquad.sysid.parameters import _INERTIA, _LOG_SPACE, _nominal_scale, fit_names, scalar_value
from jaxquad.sysid.prepare import _prepare, _Prepared, _segments

Array = jax.Array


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

    rot = _np_quat.to_matrix(prep.quat)  # (N, 3, 3) smoothed attitude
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
        increments = _np_quat.multiply(_np_quat.conjugate(q[:-1]), q[1:])
        omega_mid = _np_quat.log(increments)  # (N-1, 3)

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
