"""`identify`: equation error, then output error with multiple shooting, then the uncertainty
of the estimate."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad import _np_quat
from jaxquad.errors import UserError
from jaxquad.multirotor.params import Params
from jaxquad.sysid.equation_error import _equation_error
from jaxquad.sysid.logs import FlightLog
from jaxquad.sysid.parameters import (
    _FIX_PREFERENCE,
    _LOG_SPACE,
    _nominal_scale,
    _switch_terms,
    fit_names,
    scalar_value,
    with_scalars,
)
from jaxquad.sysid.prepare import _prepare
from jaxquad.sysid.result import FitResult
from jaxquad.sysid.shooting import _window_spans, make_windows
from jaxquad.sysid.solver import (
    _BIAS_SCALE,
    _adam,
    _Coords,
    _covariance,
    _levenberg_marquardt,
    _Problem,
)

Array = jax.Array


HUBER_DELTA = 1.345  # noise levels: 95 % efficiency on Gaussian residuals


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
    motor_delay: float | str = 0.0,
    **options,
) -> FitResult:
    """Fit vehicle parameters to flight logs (equation error, then multiple-shooting output
    error, then uncertainty); see the module docstring and `_identify` for the options.

    motor_delay: s by which the logged rotor signal lags the other channels (ESC telemetry
    arrives late): the fit reads it that much earlier. "auto" finds it in
    [-MAX_MOTOR_DELAY, MAX_MOTOR_DELAY] by the equation error (a grid, then a golden-section
    search) and reports it as ``identifiable["motor_delay"]``.

    Logs of motor commands (`FlightLog.commands`: u1..uR, no rotor speeds) are fitted through
    the motor-command model of `jaxquad.sysid.commands`: the curve's shape first, then the
    parameters on the speeds it gives, with w_max taken as the prior's; the result's
    `identifiable` then holds what does not depend on that choice: ``hover_command``,
    ``thrust_slope_at_hover`` (N per unit command, one rotor), ``k_torque/k_thrust``, and,
    extrapolated beyond the commands flown, ``k_thrust*w_max^2`` (N) and the curve
    (``motor_curve_a``, ``idle_fraction``).
    """
    logs = [logs] if isinstance(logs, FlightLog) else list(logs)
    if motor_delay != 0.0:
        return _with_motor_delay(params, logs, fit, motor_delay, options)
    if not any(log.commands for log in logs):
        return _identify(params, logs, fit, **options)
    if not all(log.commands for log in logs):
        raise UserError(
            "logs of rotor speeds and logs of motor commands cannot be fitted together "
            "(their speed scales differ)"
        )
    from jaxquad.sysid import commands

    start_time = time.perf_counter()
    names = fit_names(fit)
    w_max = commands.speed_scale(params)
    report = options.get("progress") or (lambda *a: None)
    report("motor curve", 0, 1, float("nan"))
    a, idle, chi2 = commands.fit_motor_curve(params, logs, names, w_max)
    report("motor curve", 1, 1, chi2)
    speeds = [commands.as_speeds(log, a, idle, w_max) for log in logs]
    result = _identify(params, speeds, fit, **options)
    k = float(np.asarray(result.params.k_thrust))
    b = float(np.asarray(result.params.k_torque))
    hover = commands.hover_command(result.params, k, a, idle, w_max)
    extra = {
        "hover_command": hover,
        "thrust_slope_at_hover": commands.thrust_slope(k, a, idle, w_max, hover),
        "k_thrust*w_max^2": k * w_max**2,
        "k_torque/k_thrust": b / k,
        "motor_curve_a": a,
        "idle_fraction": idle,
    }
    result.identifiable.update(extra)
    result.identifiable_stderr.update(dict.fromkeys(extra))
    result.notes.insert(
        0,
        f"motor commands without rotor speeds: w = w_idle + (w_max - w_idle) (a u + (1 - a) "
        f"u^2) with a = {a:.3g}, w_idle = {idle:.3g} w_max, and w_max = {w_max:.6g} rad/s "
        "taken from the prior (a log of commands cannot tell k_thrust from w_max: k_thrust and "
        "k_torque are for that w_max; use the identifiable combinations)",
    )
    result.seconds = time.perf_counter() - start_time
    return result


MAX_MOTOR_DELAY = 0.1  # s


def _delayed(log: FlightLog, delay: float) -> FlightLog:
    """The log with its rotor signal read `delay` s later (linear between samples, held at
    the ends): the signal of a stream that lags the others by `delay`, realigned."""
    w = np.asarray(log.rotor_speed, np.float64)
    t = np.asarray(log.t, np.float64)
    shifted = np.column_stack([np.interp(t + delay, t, w[:, j]) for j in range(w.shape[1])])
    return log.replace(rotor_speed=shifted)


def _with_motor_delay(params, logs, fit, motor_delay, options) -> FitResult:
    from jaxquad.sysid.equation_error import _equation_error
    from jaxquad.sysid.prepare import _prepare, _with_rotor_speeds

    if motor_delay == "auto":
        names = fit_names(fit)
        bases = [_prepare(log, "zoh") for log in logs]  # a delay moves the rotor channel only

        def loss(delay: float) -> float:
            preps = [
                _with_rotor_speeds(base, _delayed(log, delay), "zoh")
                for base, log in zip(bases, logs, strict=True)
            ]
            return _equation_error(params, preps, names, 0.3)[1]

        grid = np.linspace(-MAX_MOTOR_DELAY, MAX_MOTOR_DELAY, 21)
        values = [loss(d) for d in grid]
        i = int(np.argmin(values))
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        golden = (math.sqrt(5.0) - 1.0) / 2.0
        a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
        fa, fb = loss(a), loss(b)
        while hi - lo > 2e-4:
            if fa < fb:
                hi, b, fb = b, a, fa
                a = hi - golden * (hi - lo)
                fa = loss(a)
            else:
                lo, a, fa = a, b, fb
                b = lo + golden * (hi - lo)
                fb = loss(b)
        delay = 0.5 * (lo + hi)
    else:
        if isinstance(motor_delay, bool) or not isinstance(motor_delay, (int, float)):
            raise UserError(f"--motor-delay {motor_delay!r}: a number of seconds or auto")
        delay = float(motor_delay)
        if not abs(delay) <= MAX_MOTOR_DELAY:
            raise UserError(f"--motor-delay {delay:g}: at most {MAX_MOTOR_DELAY:g} s either way")
    result = identify(params, [_delayed(log, delay) for log in logs], fit, **options)
    result.identifiable["motor_delay"] = delay
    result.identifiable_stderr["motor_delay"] = None
    result.notes.insert(0, f"rotor signal read {delay * 1e3:.1f} ms later than logged")
    return result


def _identify(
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
    loss: str = "l2",
    imu_bias: bool = False,
    progress: Callable[[str, int, int, float], None] | None = None,
) -> FitResult:
    """`identify` of logs with rotor speeds.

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
      max_iterations: Levenberg-Marquardt iterations at most (fewer once an iteration lowers
        the loss by less than 1e-8 of itself, as scipy's least_squares ftol, or once the
        data's part of the loss stays within 1e-8 of itself for two iterations while the
        parameters' faint prior alone lowers it: a direction the logs do not fix, whose
        parameter is then held at its prior; with none held, the fit goes on to the first
        rule).
      max_rows: log rows used by the output-error fit at most (None: all), in windows spread
        evenly over the logs; the cost of each iteration grows with it.
      identifiable_rtol: a parameter whose relative standard error exceeds this is reported as
        poorly determined, with the combinations of parameters the data do fix.
      hold_rtol: one whose relative standard error exceeds this (the data cannot separate it
        from the others) is held at its prior value; the combination is what to use.
      loss: "l2" (least squares) or "huber": residuals beyond HUBER_DELTA (1.345) noise
        levels count linearly, not quadratically (iteratively reweighted), so that outliers
        (glitches, dropouts of a sensor) do not pull the fit.
      imu_bias: also fit a constant accelerometer and gyroscope bias per log (reading = truth
        + bias; needs positions and attitude in every log, against which the IMU is
        calibrated), reported in `FitResult.imu_bias`.
      progress: called as ``progress(stage, i, n, loss)`` while it runs.

    Returns:
      A `FitResult`.
    """
    if loss not in ("l2", "huber"):
        raise UserError(f"--loss {loss}: choose l2 or huber")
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
        if imu_bias and not log.has_pose:
            raise UserError(
                f"{log.source}: --imu-bias needs positions and attitude in the log (the IMU's "
                "biases are found against them)"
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
    # Per log, 6 IMU biases after the parameters (held at 0 for channels not logged).
    bias_names: list[str] = []
    bias_free: list[bool] = []
    if imu_bias:
        for li, log in enumerate(logs):
            tag = "" if len(logs) == 1 else f"[{li}]"
            bias_names += [f"{s}_bias_{a}{tag}" for s in ("accel", "gyro") for a in "xyz"]
            bias_free += [log.accel is not None] * 3 + [log.omega is not None] * 3
    n_bias = len(bias_names)
    coords = _Coords(
        (*names, *bias_names),
        np.concatenate([ref, np.zeros(n_bias)]),
        np.concatenate([scale, np.tile(_BIAS_SCALE, n_bias // 6)]),
        np.array([n in _LOG_SPACE for n in names] + [False] * n_bias),
        biases=n_bias,
    )
    n_all = len(coords.names)
    prior_values = np.array([scalar_value(params, n) for n in names] + [0.0] * n_bias)
    if "motor_tau" in names and prior_values[names.index("motor_tau")] <= 0:
        prior_values[names.index("motor_tau")] = 0.02
    u_prior = coords.to_u(prior_values)
    # Biases: a faint pull toward 0 (1 m/s^2, 0.1 rad/s).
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
    u = coords.to_u(np.array([start[n] for n in names] + [0.0] * n_bias))
    z = np.zeros((problem.num_w, problem.nz))
    history: list[tuple[str, float]] = []
    u, lin, adam_iterations = _adam(problem, u, z, adam_steps, report, history)
    free = np.array([True] * len(names) + bias_free, bool)
    # settle: a fit creeping along a direction the logs do not fix stops there; the analysis
    # below holds that direction's parameter, or a strict fit finishes (`unfinished`).
    u, z, lin, lm_iterations, unfinished = _levenberg_marquardt(
        problem, u, z, lin, free, max_iterations, report, history, settle=True
    )
    iterations = adam_iterations + lm_iterations
    if loss == "huber":
        # Iteratively reweighted: each residual's weight scaled by sqrt(min(1, delta / |r|)),
        # r in noise levels of the unscaled weights; a few rounds settle the weights.
        weight0 = problem.windows.weight
        factor = np.ones(np.shape(weight0))
        for _ in range(4):
            r = np.abs(lin.res) / np.where(factor > 0, factor, 1.0)
            factor = np.sqrt(np.minimum(1.0, HUBER_DELTA / np.maximum(r, 1e-300)))
            problem.windows = dataclasses.replace(
                problem.windows, weight=weight0 * jnp.asarray(factor, weight0.dtype)
            )
            lin = problem.linearize(u, z)
            u, z, lin, more, unfinished = _levenberg_marquardt(
                problem, u, z, lin, free, max_iterations, report, history
            )
            iterations += more
        outliers = float(np.mean(factor[np.asarray(weight0) > 0] < 1.0))
        notes.append(
            f"Huber loss: {outliers:.1%} of the residuals beyond {HUBER_DELTA} noise levels"
        )

    # 3. Uncertainty and identifiability.
    n_free_states = problem.nz * problem.num_w
    dof = max(problem.n_residuals - int(free.sum()) - n_free_states, 1)

    def covariance(lin, free):
        """Covariance of u (zero rows and columns for held parameters) and the data loss.

        The sandwich estimate H^-1 (sum_w g_w g_w^T) H^-1 over window scores g_w: residuals
        correlated within a window (rotor speed noise acts as process noise) and noise
        levels estimated from the log do not make it overconfident. With few windows, the
        Gauss-Newton estimate s^2 H^-1 instead.
        """
        sub = np.ix_(free, free)
        hess, scores = problem.hessian(lin, z)
        cov = np.zeros((n_all, n_all))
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
        t = np.where(coords.log, 1.0, coords.scale / np.maximum(np.abs(values), coords.scale))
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
    settled[len(names) :] = True  # biases are nuisance parameters: never held
    combinations: dict[str, tuple[int, int, float]] = {}  # name: (i, j, r) for p_i / p_j^r
    for _ in range(n_all):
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
        direction = np.zeros(n_all)
        direction[open_] = evecs[:, -1]
        members = [i for i in range(n_all) if open_[i] and abs(direction[i]) > 0.25]
        if worst not in members:
            members.append(worst)
        chosen = next((i for i in order if i in members), worst)
        # Combinations are reported for positive (log-space) parameters, where the data fix
        # the combination clearly better than the parameters themselves.
        others = []
        for i in members:
            if i == chosen or not (coords.log[i] and coords.log[chosen]):
                continue
            c = np.zeros(n_all)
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
            u, z, lin, extra, unfinished = _levenberg_marquardt(
                problem, u, z, lin, free, max_iterations, report, history, settle=True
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

    if unfinished:  # the last fit stopped on the data alone, and nothing more was held
        u, z, lin, extra, _ = _levenberg_marquardt(
            problem, u, z, lin, free, max_iterations, report, history
        )
        iterations += extra
        cov, data_loss = covariance(lin, free)

    values_u = np.asarray(u)
    values = coords.values_np(values_u)
    se_u = np.sqrt(np.clip(np.diag(cov), 0, None))
    se = np.where(coords.log, values * se_u, coords.scale * se_u)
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
        c = np.zeros(n_all)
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
    if imu_bias:
        result.imu_bias = []
        for li, log in enumerate(logs):
            at = len(names) + 6 * li
            entry: dict[str, list[float] | None] = {}
            for key, off, logged in (("accel", 0, log.accel), ("gyro", 3, log.omega)):
                sl = slice(at + off, at + off + 3)
                entry[key] = None if logged is None else [float(v) for v in values[sl]]
                entry[f"{key}_stderr"] = None if logged is None else [float(v) for v in se[sl]]
            result.imu_bias.append(entry)
            if log.accel is not None or log.omega is not None:
                parts = [
                    f"{key} ({', '.join(f'{v:.3g}' for v in entry[key])})"
                    for key in ("accel", "gyro")
                    if entry[key] is not None
                ]
                notes.append(f"{log.source}: IMU biases fitted: " + ", ".join(parts))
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
    pred_q = _np_quat.multiply(np.asarray(win.quat, np.float64), _np_quat.exp(delta[..., 3:6]))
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
